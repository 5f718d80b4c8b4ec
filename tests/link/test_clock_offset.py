"""ClockOffsetEstimator: NTP's offset and round trip from four timestamps, the least-RTT filter, exact."""

import pytest

from dualtwin.errors import ConfigError
from dualtwin.link.clock_offset import ClockOffsetConfig, ClockOffsetEstimator

PEER_AHEAD_US = 120_000_000  # the peer's clock is 2 minutes ahead of ours


def exchange(est, t1_us, out_us, turnaround_us, back_us, offset_us=PEER_AHEAD_US):
    """One exchange sent at t1 (our clock) with these one-way delays and turnaround, on a peer clock
    offset_us ahead of ours."""
    t2 = t1_us + out_us + offset_us
    t3 = t2 + turnaround_us
    t4 = t3 - offset_us + back_us
    est.add_sample(t1_us, t2, t3, t4)


def test_no_estimate_before_a_sample():
    est = ClockOffsetEstimator()
    assert est.offset_us is None and est.rtt_us is None and est.peer_to_local_us(5) is None
    assert est.resolved_offset_us() == 0


def test_a_symmetric_path_gives_the_exact_offset_and_rtt_without_the_turnaround():
    est = ClockOffsetEstimator()
    exchange(est, 1_000_000, out_us=20_000, turnaround_us=300_000, back_us=20_000)
    assert (est.offset_us, est.rtt_us) == (PEER_AHEAD_US, 40_000)
    assert est.peer_to_local_us(PEER_AHEAD_US + 7) == 7


def test_an_asymmetric_path_errs_by_half_the_difference_within_half_the_rtt():
    est = ClockOffsetEstimator()
    exchange(est, 0, out_us=30_000, turnaround_us=1_000, back_us=10_000, offset_us=-PEER_AHEAD_US)
    assert est.rtt_us == 40_000
    assert est.offset_us == -PEER_AHEAD_US + 10_000  # (30 − 10) / 2 ms off
    assert abs(est.offset_us + PEER_AHEAD_US) <= est.rtt_us / 2


def test_the_sample_of_least_rtt_among_the_recent_ones_wins():
    est = ClockOffsetEstimator()
    exchange(est, 0, out_us=50_000, turnaround_us=0, back_us=10_000)  # queued on the way out
    exchange(est, 1_000_000, out_us=5_000, turnaround_us=0, back_us=5_000)  # the quiet path
    exchange(est, 2_000_000, out_us=5_000, turnaround_us=0, back_us=45_000)  # queued on the way back
    assert (est.offset_us, est.rtt_us) == (PEER_AHEAD_US, 10_000)
    assert est.samples_taken == 3


def test_of_equal_round_trips_the_newest_wins():
    est = ClockOffsetEstimator()
    exchange(est, 0, out_us=5_000, turnaround_us=0, back_us=5_000, offset_us=1_000)
    exchange(est, 1_000_000, out_us=5_000, turnaround_us=0, back_us=5_000, offset_us=1_200)
    assert est.offset_us == 1_200


def test_a_sample_beyond_the_window_is_forgotten_so_a_longer_path_is_followed():
    est = ClockOffsetEstimator(ClockOffsetConfig(window_samples=3))
    exchange(est, 0, out_us=1_000, turnaround_us=0, back_us=1_000)  # the best, about to leave
    for k in range(1, 3):
        exchange(est, k * 1_000_000, out_us=40_000, turnaround_us=0, back_us=40_000, offset_us=7)
    assert est.rtt_us == 2_000
    exchange(est, 3_000_000, out_us=40_000, turnaround_us=0, back_us=40_000, offset_us=7)
    assert (est.offset_us, est.rtt_us) == (7, 80_000)


def test_a_sample_older_than_the_age_limit_is_forgotten():
    est = ClockOffsetEstimator(ClockOffsetConfig(max_sample_age_s=10.0))
    exchange(est, 0, out_us=1_000, turnaround_us=0, back_us=1_000)  # received at our 2 ms
    exchange(est, 10_000_000 - 40_000, out_us=20_000, turnaround_us=0, back_us=20_002, offset_us=3)
    assert est.rtt_us == 2_000  # received 9.998 002 s later: still within 10 s
    exchange(est, 10_100_000, out_us=20_000, turnaround_us=0, back_us=30_000, offset_us=5)
    assert (est.offset_us, est.rtt_us) == (2, 40_002)  # the first is 10.148 s old now


def test_our_clock_stepping_back_forgets_the_samples_it_made_look_newer():
    est = ClockOffsetEstimator()
    exchange(est, 5_000_000, out_us=1_000, turnaround_us=0, back_us=1_000)
    exchange(est, 1_000_000, out_us=30_000, turnaround_us=0, back_us=30_000, offset_us=11)
    assert (est.offset_us, est.rtt_us) == (11, 60_000)


@pytest.mark.parametrize(
    "t1, t2, t3, t4",
    [
        (1_000, 2_000, 1_500, 3_000),  # the peer sent before it received: negative turnaround
        (1_000, 2_000, 2_500, 1_200),  # back before the turnaround was over: negative round trip
        (0, 0, 0, 2_000_001),  # a round trip over max_rtt_s (2 s)
        (0, 2**63, 2**64 - 1, 1_000),  # forged huge timestamps
    ],
)
def test_negative_or_absurd_samples_are_dropped_and_counted(t1, t2, t3, t4):
    est = ClockOffsetEstimator()
    est.add_sample(t1, t2, t3, t4)
    assert est.offset_us is None and (est.samples_rejected, est.samples_taken) == (1, 0)


def test_the_resolved_offset_is_zero_within_half_the_rtt_and_the_estimate_beyond():
    est = ClockOffsetEstimator()
    exchange(est, 0, out_us=3_000, turnaround_us=0, back_us=1_000, offset_us=0)  # one host, asymmetric
    assert (est.offset_us, est.rtt_us, est.resolved_offset_us()) == (1_000, 4_000, 0)
    exchange(est, 1_000_000, out_us=1_000, turnaround_us=0, back_us=1_000, offset_us=-5_000)
    assert est.resolved_offset_us() == -5_000


@pytest.mark.parametrize(
    "field, value",
    [("window_samples", 0), ("window_samples", 65), ("max_sample_age_s", 0.0), ("max_rtt_s", -1.0)],
)
def test_config_is_validated(field, value):
    with pytest.raises(ConfigError, match=field):
        ClockOffsetConfig(**{field: value})
