"""HeartbeatExchange: symmetric NTP between two sides on clocks minutes apart, its schedule, and what a
stray heartbeat cannot do; on simulated time, exact."""

import pytest

from dualtwin.link.heartbeats import FAST_PERIOD_S, PERIOD_S, REPLY_MIN_INTERVAL_S, HeartbeatExchange
from dualtwin.link.messages import Heartbeat, Role, decode, encode, now_us
from dualtwin.runtime.clock import OffsetClock, SimulatedClock

ONE_WAY_S = 0.025


def carry(sender: HeartbeatExchange, receiver: HeartbeatExchange, clock: SimulatedClock) -> Heartbeat:
    """Send one heartbeat over a link of ONE_WAY_S each way (through the wire format); return it."""
    heartbeat = decode(encode(sender.make()))
    clock.advance(ONE_WAY_S)
    receiver.take(heartbeat, now_us(receiver.clock))
    return heartbeat


@pytest.mark.parametrize("skew_s", [120.0, -120.0])
def test_three_heartbeats_give_both_sides_the_exact_offset_and_rtt(skew_s):
    clock = SimulatedClock(5.0)
    operator = HeartbeatExchange(Role.OPERATOR, OffsetClock(clock, skew_s))
    remote = HeartbeatExchange(Role.REMOTE, clock)
    first = carry(operator, remote, clock)  # echoes nothing: no sample yet
    assert (first.origin_time_us, first.receive_time_us, first.has_estimate) == (0, 0, False)
    assert remote.estimator.offset_us is None and remote.due(clock.now())  # it answers soon
    clock.advance(0.003)  # the remote's turnaround: not part of the round trip
    carry(remote, operator, clock)
    assert (operator.estimator.offset_us, operator.estimator.rtt_us) == (round(-skew_s * 1e6), 50_000)
    assert operator.due(clock.now())  # at once: the remote's estimate waits on it
    carry(operator, remote, clock)
    assert (remote.estimator.offset_us, remote.estimator.rtt_us) == (round(skew_s * 1e6), 50_000)


def test_five_a_second_until_an_estimate_and_for_the_first_second_then_one():
    clock = SimulatedClock()
    operator = HeartbeatExchange(Role.OPERATOR, clock)
    remote = HeartbeatExchange(Role.REMOTE, clock)
    sent_s = []
    for k in range(3001):  # 3 s at 1 kHz; the remote answers every heartbeat after 1 ms
        clock.set(k / 1000)
        if operator.due(clock.now()):
            sent_s.append(clock.now())
            heartbeat = operator.make()
            remote.take(heartbeat, now_us(clock))
            operator.take(remote.make(), now_us(clock))
    # The first answer gives the operator its estimate: its next heartbeat goes at once (the remote's
    # estimate), then every 0.2 s within the first second, then every second.
    assert sent_s == pytest.approx([0.0, 0.001, 0.201, 0.401, 0.601, 0.801, 1.801, 2.801])
    assert (FAST_PERIOD_S, PERIOD_S) == (0.2, 1.0)


def test_a_peer_without_an_estimate_is_answered_soon_but_at_most_20_times_a_second():
    clock = SimulatedClock()
    remote = HeartbeatExchange(Role.REMOTE, clock)
    remote.make()
    forged = Heartbeat(seq=0, send_time_us=1, role=Role.OPERATOR)  # no estimate: asks for an answer
    remote.take(forged, now_us(clock))
    clock.advance(REPLY_MIN_INTERVAL_S - 0.001)
    assert not remote.due(clock.now())
    clock.advance(0.001)
    assert remote.due(clock.now())


def test_an_echo_of_a_time_never_sent_or_used_already_gives_no_sample():
    clock = SimulatedClock(1.0)
    operator = HeartbeatExchange(Role.OPERATOR, clock)
    mine = operator.make()
    t = now_us(clock)
    stray = Heartbeat(seq=1, send_time_us=t + 10, role=Role.REMOTE, origin_time_us=t + 1, receive_time_us=t)
    operator.take(stray, t + 20)
    assert operator.estimator.offset_us is None and operator.unmatched_echoes == 1
    echo = Heartbeat(
        seq=2, send_time_us=t + 10, role=Role.REMOTE, origin_time_us=mine.send_time_us, receive_time_us=t + 5
    )
    operator.take(echo, t + 20)
    assert (operator.estimator.offset_us, operator.estimator.rtt_us) == (-3, 15)  # −2.5 µs, floored
    operator.take(echo, t + 30)  # a duplicate, or a replay
    assert operator.estimator.samples_taken == 1 and operator.unmatched_echoes == 2


def test_a_sides_own_heartbeat_sent_back_or_an_observers_is_not_the_peers():
    clock = SimulatedClock(1.0)
    remote = HeartbeatExchange(Role.REMOTE, clock)
    reflected = remote.make()
    remote.take(reflected, now_us(clock))
    remote.take(Heartbeat(seq=0, send_time_us=5, role=Role.OBSERVER), now_us(clock))
    assert (remote.not_from_peer, remote.received) == (2, 0)
    clock.advance(0.01)
    nothing_of_theirs = remote.make()
    assert (nothing_of_theirs.origin_time_us, nothing_of_theirs.receive_time_us) == (0, 0)
