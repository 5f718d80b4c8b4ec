"""The replay window and the index a 32-bit counter stands for."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from dualtwin.errors import ConfigError
from dualtwin.link.replay_window import ReplayWindow, reconstruct_index


def test_each_index_is_accepted_once():
    window = ReplayWindow(128)
    assert [window.accept(i) for i in (0, 1, 2, 1, 2, 3)] == [True, True, True, False, False, True]
    assert window.highest == 3


def test_late_datagrams_within_the_window_are_accepted_once_and_older_ones_never():
    window = ReplayWindow(128)
    assert window.accept(1000)
    assert window.accept(1000 - 127)  # the oldest the window still holds
    assert not window.accept(1000 - 127)
    assert not window.accept(1000 - 128)  # older than the window: refused even though never seen
    assert window.accept(999) and not window.accept(999)


def test_a_jump_ahead_forgets_what_falls_out_of_the_window():
    window = ReplayWindow(128)
    for i in range(10):
        assert window.accept(i)
    assert window.accept(10_000)
    assert not window.accept(9)
    assert window.accept(10_000 - 1)
    assert not window.check(10_000)


def test_check_decides_without_recording():
    window = ReplayWindow(128)
    assert window.check(5) and window.check(5)
    assert window.accept(5) and not window.check(5)


def test_a_window_narrower_than_128_is_refused():
    with pytest.raises(ConfigError, match="128"):
        ReplayWindow(64)


def test_the_counter_rebuilds_the_index_nearest_the_highest_seen_across_a_rollover():
    span = 1 << 32
    assert reconstruct_index(5, None) == 5
    assert reconstruct_index(5, span - 3) == span + 5  # just past the rollover
    assert reconstruct_index(span - 3, span + 5) == span - 3  # a late one from before it
    assert reconstruct_index(7, 3 * span + 100) == 3 * span + 7
    assert reconstruct_index(span - 1, 0) == span - 1  # never below 0


@given(st.integers(0, (1 << 64) - 1 - (1 << 31)), st.integers(-(1 << 31) + 1, (1 << 31) - 1))
def test_any_index_within_half_a_rollover_of_the_highest_is_rebuilt_exactly(highest, delta):
    index = highest + delta
    if index < 0:
        return
    assert reconstruct_index(index & 0xFFFF_FFFF, highest) == index


def test_a_stream_that_crosses_the_32_bit_rollover_keeps_being_accepted():
    window = ReplayWindow(256)
    start = (1 << 32) - 50
    window.accept(start)
    for index in range(start + 1, start + 100):
        assert window.accept(window.index_of(index & 0xFFFF_FFFF))
    assert window.highest == start + 99
    assert not window.accept(window.index_of((start + 60) & 0xFFFF_FFFF))  # a replay from after the wrap
