"""The console's input channel: the page's stylus and commands round-trip, checked, newest-wins."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from dualtwin.errors import ConfigError, DeviceError
from dualtwin.haptics.console_input import ConsoleCommands, ConsoleInputChannel
from dualtwin.haptics.device import BUTTON_CLUTCH, BUTTON_GRIPPER


@pytest.fixture
def channel():
    with ConsoleInputChannel.create() as ch:
        yield ch


def test_nothing_written_reads_none_on_both_records(channel):
    reader = ConsoleInputChannel.attach(channel.name)
    try:
        assert reader.read_stylus() is None
        assert reader.read_commands() is None
        assert reader.commands_seq() == 0
    finally:
        reader.close()


def test_a_stylus_sample_round_trips_through_another_handle(channel):
    reader = ConsoleInputChannel.attach(channel.name)
    try:
        channel.write_stylus([0.01, -0.02, 0.03], [1.2, 0.0, 0.0, 0.0], BUTTON_CLUTCH, True, 1234.5, 7.25)
        sample = reader.read_stylus()
        np.testing.assert_array_equal(sample.position_m, [0.01, -0.02, 0.03])
        np.testing.assert_array_equal(sample.orientation, [1.0, 0.0, 0.0, 0.0])  # normalised on write
        assert (sample.buttons, sample.deadman_held) == (BUTTON_CLUTCH, True)
        assert (sample.heartbeat_wall_s, sample.timestamp_s, sample.sample_count) == (1234.5, 7.25, 1)
        assert not sample.position_m.flags.writeable
        assert reader.read_stylus() is sample  # nothing new: the same sample, not a new copy
        channel.write_stylus([0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], 0, False, 1235.0, 8.0)
        newer = reader.read_stylus()
        assert (newer.deadman_held, newer.sample_count, newer.timestamp_s) == (False, 2, 8.0)
    finally:
        reader.close()


def test_commands_round_trip_and_their_seq_changes_only_with_a_write(channel):
    commands = ConsoleCommands(
        scaling_preset="micro", home_count=2, stop_count=1, resume_count=0, buttons=BUTTON_GRIPPER,
        heartbeat_wall_s=99.5,
    )  # fmt: skip
    channel.write_commands(commands)
    seq = channel.commands_seq()
    assert seq == 2
    assert channel.read_commands() == commands
    assert channel.commands_seq() == seq
    channel.write_commands(ConsoleCommands())
    assert channel.commands_seq() == 4
    assert channel.read_commands() == ConsoleCommands()  # no preset request, no page


@pytest.mark.parametrize(
    "kwargs",
    [
        {"scaling_preset": "tiny"},
        {"home_count": -1},
        {"stop_count": 1.5},
        {"buttons": 4},
        {"buttons": True},
        {"heartbeat_wall_s": float("nan")},
    ],
)
def test_bad_commands_are_refused_saying_what(kwargs):
    with pytest.raises(ConfigError, match="ConsoleCommands"):
        ConsoleCommands(**kwargs)


@pytest.mark.parametrize(
    "position, orientation, buttons",
    [
        ([0.0, 0.0], [1, 0, 0, 0], 0),
        ([0.0, float("inf"), 0.0], [1, 0, 0, 0], 0),
        ([0.0, 0.0, 0.0], [0, 0, 0, 0], 0),
        ([0.0, 0.0, 0.0], [1, 0, 0, 0], 8),
    ],
)
def test_a_stylus_sample_a_haptic_state_could_not_hold_is_refused_at_the_writer(
    channel, position, orientation, buttons
):
    with pytest.raises(ConfigError):
        channel.write_stylus(position, orientation, buttons, True, 0.0, 0.0)
    assert channel.read_stylus() is None


def test_attaching_a_missing_or_foreign_segment_says_what_to_do():
    from multiprocessing.shared_memory import SharedMemory

    with pytest.raises(DeviceError, match="start the console first"):
        ConsoleInputChannel.attach("dualtwin-no-such-console-input")
    other = SharedMemory(create=True, size=256)
    try:
        with pytest.raises(DeviceError, match="not a DualTwin console input channel"):
            ConsoleInputChannel.attach(other.name)
    finally:
        other.close()
        other.unlink()


@given(
    preset=st.sampled_from([None, "micro", "normal", "macro"]),
    counts=st.tuples(*[st.integers(0, 2**63 - 1)] * 3),
    buttons=st.integers(0, 3),
    heartbeat=st.floats(0.0, 4e9),
)
def test_any_valid_commands_round_trip_exactly(preset, counts, buttons, heartbeat):
    sent = ConsoleCommands(
        scaling_preset=preset, home_count=counts[0], stop_count=counts[1], resume_count=counts[2],
        buttons=buttons, heartbeat_wall_s=heartbeat,
    )  # fmt: skip
    with ConsoleInputChannel.create() as channel:
        channel.write_commands(sent)
        assert channel.read_commands() == sent
