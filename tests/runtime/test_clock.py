"""Clocks: the simulated one moves only when told, exactly; the real one is monotonic and sleeps."""

import pytest

from dualtwin.errors import ConfigError
from dualtwin.runtime.clock import REAL_CLOCK, SIMULATED_EPOCH_S, Clock, OffsetClock, SimulatedClock


def test_simulated_time_moves_only_when_told_and_sleeping_jumps_to_the_deadline():
    clock = SimulatedClock()
    assert clock.now() == 0.0 and clock.now() == 0.0
    clock.sleep_until(0.25)
    assert clock.now() == 0.25
    clock.sleep_until(0.1)  # in the past: no change
    assert clock.now() == 0.25
    clock.advance(0.5)
    clock.sleep(0.25)
    assert clock.now() == 1.0
    assert clock.wall_time() == SIMULATED_EPOCH_S + 1.0


def test_simulated_time_never_goes_back():
    clock = SimulatedClock(2.0)
    with pytest.raises(ConfigError, match="only moves forward"):
        clock.set(1.0)
    with pytest.raises(ConfigError, match="only moves forward"):
        clock.advance(-0.001)
    with pytest.raises(ConfigError):
        SimulatedClock(float("nan"))


def test_both_clocks_satisfy_the_protocol_and_the_real_one_is_monotonic():
    assert isinstance(REAL_CLOCK, Clock) and isinstance(SimulatedClock(), Clock)
    readings = [REAL_CLOCK.now() for _ in range(1000)]
    assert all(b >= a for a, b in zip(readings, readings[1:], strict=False))
    start = REAL_CLOCK.now()
    REAL_CLOCK.sleep_until(start + 0.002)
    assert REAL_CLOCK.now() >= start + 0.002  # it returns no earlier than asked: nothing about how late


def test_an_offset_clock_moves_only_the_wall_time_and_waits_on_the_inner_clock():
    inner = SimulatedClock(3.0)
    skewed = OffsetClock(inner, -120.0)
    assert isinstance(skewed, Clock)
    assert (skewed.now(), skewed.wall_time()) == (3.0, SIMULATED_EPOCH_S + 3.0 - 120.0)
    skewed.sleep_until(5.0)
    skewed.sleep(0.5)
    assert (inner.now(), skewed.now(), skewed.wall_time()) == (5.5, 5.5, SIMULATED_EPOCH_S + 5.5 - 120.0)
    with pytest.raises(ConfigError, match="offset"):
        OffsetClock(inner, float("nan"))
