"""HeartbeatExchange: the heartbeats a side sends and takes in, and its estimate of the peer's clock.

Symmetric NTP (RFC 5905's symmetric mode, on our own small message): each `Heartbeat` carries its
transmit time (the header's send_time_us), the transmit time of the peer's latest heartbeat (origin) and
when it arrived (receive). A side that gets a heartbeat echoing one of its own recent transmit times has
the four timestamps of one exchange and gives them to its ClockOffsetEstimator. An echo of a transmit
time it never sent, or one it already used (a duplicate, a replay), gives no sample.

Schedule: a heartbeat every FAST_PERIOD_S while the side has no estimate and for STARTUP_S after its
first one, then every PERIOD_S. A side also answers soon (at most every REPLY_MIN_INTERVAL_S) when the
peer's heartbeat says it has no estimate yet (it has just started, or restarted), and at once when it has
just got its first sample (once in its life), so the exchange completes one and a half round trips after
the first heartbeat (plus a tick of each side), and a restarted peer has its estimate one round trip after
its first heartbeat.

Every heartbeat that arrives is taken, in whatever order: an old or duplicated one only makes our next
echo name an older transmit time or a later receive time, which the peer's sample then accounts for (a
larger RTT, an offset still within ±rtt/2), and its echo of ours was used already.
At ~30 B per heartbeat that is ~30 B/s in steady state in each direction.

The exchange only builds and reads messages: the side sends them on its own transport and counts bytes.
"""

from __future__ import annotations

from collections import deque

from dualtwin.link.clock_offset import ClockOffsetConfig, ClockOffsetEstimator
from dualtwin.link.messages import U32_MASK, Heartbeat, Role, now_us
from dualtwin.runtime.clock import Clock

FAST_PERIOD_S = 0.2  # 5 Hz while there is no estimate, and for the first second
STARTUP_S = 1.0
PERIOD_S = 1.0  # then 1 Hz: the offset moves by clock drift only (tens of µs per second at most)
REPLY_MIN_INTERVAL_S = 0.05  # an early answer, at most this often: a stream of forged heartbeats
# cannot make a side send more than 20 a second
_SLACK_S = 1e-9  # a loop that ticks on the period's grid is due on it, float rounding or not
_SENT_KEPT = 16  # our transmit times a peer's echo may name: several periods of heartbeats in flight


class HeartbeatExchange:
    """One side's heartbeats: when to send, what to send, what a received one tells (module doc)."""

    def __init__(self, role: Role, clock: Clock, config: ClockOffsetConfig | None = None):
        self.role = role
        # The operator's peer is the remote and the remote's the operator: a side's own heartbeats sent
        # back to it, or an observer's, tell nothing of the peer's clock.
        self.peer_role = Role.OPERATOR if role is Role.REMOTE else Role.REMOTE
        self.clock = clock
        self.estimator = ClockOffsetEstimator(config)
        self._seq = 0
        self._first_sent_s: float | None = None
        self._last_sent_s: float | None = None
        self._reply_soon = False
        self._reply_now = False
        self._sent_us: deque[int] = deque(maxlen=_SENT_KEPT)  # our transmit times not yet echoed
        self._peer_transmit_us = 0  # the peer's latest heartbeat: its transmit time (peer clock)...
        self._peer_received_us = 0  # ...and when it came (our clock)
        self.sent = 0
        self.received = 0
        self.not_from_peer = 0  # heartbeats of another role than the peer's
        self.unmatched_echoes = 0  # echoes of a transmit time we did not send lately, or used already

    def due(self, now_s: float) -> bool:
        """Whether a heartbeat should go out now (the clock's monotonic time)."""
        last = self._last_sent_s
        if last is None:
            return True
        since_s = now_s - last
        if self._reply_now:
            return True
        if self._reply_soon and since_s >= REPLY_MIN_INTERVAL_S - _SLACK_S:
            return True
        assert self._first_sent_s is not None
        fast = self.estimator.offset_us is None or now_s - self._first_sent_s < STARTUP_S - _SLACK_S
        return since_s >= (FAST_PERIOD_S if fast else PERIOD_S) - _SLACK_S

    def make(self) -> Heartbeat:
        """Return the next heartbeat, stamped now, and note it as sent."""
        now_s = self.clock.now()
        transmit_us = now_us(self.clock)
        heartbeat = Heartbeat(
            seq=self._seq,
            send_time_us=transmit_us,
            role=self.role,
            origin_time_us=self._peer_transmit_us,
            receive_time_us=self._peer_received_us,
            has_estimate=self.estimator.offset_us is not None,
        )
        self._seq = (self._seq + 1) & U32_MASK
        self._sent_us.append(transmit_us)
        if self._first_sent_s is None:
            self._first_sent_s = now_s
        self._last_sent_s = now_s
        self._reply_soon = self._reply_now = False
        self.sent += 1
        return heartbeat

    def take(self, heartbeat: Heartbeat, received_us: int) -> None:
        """Take a heartbeat from the peer that arrived at received_us (our clock, `now_us`)."""
        if heartbeat.role is not self.peer_role:
            self.not_from_peer += 1
            return
        self.received += 1
        self._peer_transmit_us = heartbeat.send_time_us
        self._peer_received_us = received_us
        if not heartbeat.has_estimate:
            self._reply_soon = True  # the peer needs our next heartbeat for its estimate
        origin_us = heartbeat.origin_time_us
        if not origin_us:
            return  # the peer has nothing of ours yet
        if origin_us not in self._sent_us:
            self.unmatched_echoes += 1
            return
        self._sent_us.remove(origin_us)  # one sample per heartbeat of ours
        had_estimate = self.estimator.offset_us is not None
        self.estimator.add_sample(origin_us, heartbeat.receive_time_us, heartbeat.send_time_us, received_us)
        if not had_estimate and self.estimator.offset_us is not None:
            self._reply_now = True  # the peer completes its first exchange with our next heartbeat
