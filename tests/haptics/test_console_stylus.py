"""ConsoleStylus: the page's gizmo as a HapticDevice; its deadman lapses with the page's heartbeat."""

from __future__ import annotations

import numpy as np
import pytest

from dualtwin.errors import ConfigError, DeviceError
from dualtwin.haptics.console_input import ConsoleInputChannel
from dualtwin.haptics.console_stylus import (
    CONSOLE_STYLUS_HOME_M,
    ConsoleStylus,
    ConsoleStylusConfig,
    make_console_stylus,
)
from dualtwin.haptics.device import BUTTON_GRIPPER, HapticDevice
from dualtwin.runtime.clock import SimulatedClock

LEVEL = [1.0, 0.0, 0.0, 0.0]


@pytest.fixture
def channel():
    with ConsoleInputChannel.create() as ch:
        yield ch


def test_it_is_a_haptic_device_and_its_factory_pickles(channel):
    import pickle

    config = ConsoleStylusConfig(channel_name=channel.name)
    stylus = pickle.loads(pickle.dumps(make_console_stylus))(config)
    assert isinstance(stylus, HapticDevice)
    assert stylus.limits.peak_force_n == 3.3


def test_before_the_page_writes_the_stylus_rests_at_home_released(channel):
    clock = SimulatedClock(start_s=5.0)
    with ConsoleStylus(ConsoleStylusConfig(channel_name=channel.name), clock) as stylus:
        state = stylus.read()
    np.testing.assert_array_equal(state.position_m, CONSOLE_STYLUS_HOME_M)
    np.testing.assert_array_equal(state.orientation, LEVEL)
    assert (state.buttons, state.deadman_held, state.timestamp_s) == (0, False, 5.0)


def test_the_deadman_is_held_only_while_the_pages_heartbeat_is_at_most_the_timeout_old(channel):
    clock = SimulatedClock(start_s=0.0)
    config = ConsoleStylusConfig(channel_name=channel.name, heartbeat_timeout_s=0.5)
    beat = clock.wall_time()
    channel.write_stylus([0.01, 0.0, 0.04], LEVEL, BUTTON_GRIPPER, True, beat, 0.0)
    with ConsoleStylus(config, clock) as stylus:
        state = stylus.read()
        np.testing.assert_array_equal(state.position_m, [0.01, 0.0, 0.04])
        assert (state.buttons, state.deadman_held, state.timestamp_s) == (BUTTON_GRIPPER, True, 0.0)
        clock.advance(0.5)  # exactly the timeout: still held
        assert stylus.read().deadman_held
        clock.advance(0.001)  # past it: the page stopped answering
        late = stylus.read()
        assert not late.deadman_held
        np.testing.assert_array_equal(late.position_m, [0.01, 0.0, 0.04])  # the pose stays where it was
        assert late.timestamp_s == 0.501  # stamped now: a still page is not a silent device
        channel.write_stylus([0.01, 0.0, 0.04], LEVEL, 0, True, clock.wall_time(), 0.6)  # it answers again
        assert stylus.read().deadman_held


def test_a_released_page_deadman_reads_released_whatever_the_heartbeat(channel):
    clock = SimulatedClock()
    channel.write_stylus([0.0, 0.0, 0.0], LEVEL, 0, False, clock.wall_time(), 0.0)
    with ConsoleStylus(ConsoleStylusConfig(channel_name=channel.name), clock) as stylus:
        assert not stylus.read().deadman_held


def test_forces_are_recorded_and_use_before_connect_says_what_to_do(channel):
    stylus = ConsoleStylus(ConsoleStylusConfig(channel_name=channel.name), SimulatedClock())
    with pytest.raises(DeviceError, match="connect"):
        stylus.read()
    with stylus:
        stylus.apply_force(np.array([0.0, 0.0, 1.5]))
        np.testing.assert_array_equal(stylus.last_force_n, [0.0, 0.0, 1.5])
        assert stylus.peak_force_n == 1.5
    stylus.close()  # twice is fine


def test_a_missing_channel_and_bad_configs_fail_clearly():
    with pytest.raises(DeviceError, match="start the console first"):
        ConsoleStylus(ConsoleStylusConfig(channel_name="dualtwin-no-such-console")).connect()
    with pytest.raises(ConfigError, match="channel_name"):
        ConsoleStylusConfig(channel_name="")
    with pytest.raises(ConfigError, match="heartbeat_timeout_s"):
        ConsoleStylusConfig(channel_name="x", heartbeat_timeout_s=0.0)


def test_the_home_is_the_scripted_operators(channel):
    from dualtwin.experiments.stylus_choice import STYLUS_HOME_M

    assert CONSOLE_STYLUS_HOME_M == STYLUS_HOME_M
