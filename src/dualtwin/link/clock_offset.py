"""ClockOffsetEstimator: the peer's clock offset and the round trip from NTP's four timestamps.

Two hosts' wall clocks may be minutes apart (no PTP, no NTP between them), so a message's send time
means nothing on the receiver's clock until the offset between the clocks is known. One exchange gives
four timestamps (RFC 5905): t1 our send, t2 the peer's receive, t3 the peer's send (peer clock), t4 our
receive (our clock). Then

    offset = ((t2 − t1) + (t3 − t4)) / 2      the peer's clock minus ours
    rtt    = (t4 − t1) − (t3 − t2)            the round trip, without the peer's turnaround

and the true offset lies within offset ± rtt/2 whatever the two one-way delays are: a sample of small
RTT is a sample of small error. So, as NTP's clock filter does, the estimate is the sample of least RTT
among the recent ones (queueing only ever adds delay). Samples older than max_sample_age_s (by our
receive time) or beyond the last window_samples are forgotten, so a changed path (a longer route, a
clock that drifted) is followed within that time. A sample of negative RTT or turnaround (a clock that
stepped, a forgery) or of RTT above max_rtt_s is dropped and counted.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

from dualtwin.errors import ConfigError


@dataclass(frozen=True, kw_only=True)
class ClockOffsetConfig:
    """How many samples the filter keeps, for how long, and the largest round trip it believes."""

    window_samples: int = 8  # NTP's clock filter keeps 8
    max_sample_age_s: float = 16.0  # forget samples older than this (our receive time)
    max_rtt_s: float = 2.0  # a longer round trip is no link to teleoperate over: a sample to drop

    def __post_init__(self) -> None:
        if not 1 <= self.window_samples <= 64:
            raise ConfigError(f"window_samples must be in [1, 64], got {self.window_samples}")
        if not 0.0 < self.max_sample_age_s <= 3600.0:
            raise ConfigError(f"max_sample_age_s must be in (0, 3600] s, got {self.max_sample_age_s}")
        if not 0.0 < self.max_rtt_s <= 60.0:
            raise ConfigError(f"max_rtt_s must be in (0, 60] s, got {self.max_rtt_s}")


@dataclass(frozen=True)
class ClockSample:
    """One exchange's offset and round trip (µs), and when we received it (our clock, µs)."""

    offset_us: int
    rtt_us: int
    received_us: int


class ClockOffsetEstimator:
    """The peer's clock minus ours, and the round trip, from the sample of least RTT (module doc)."""

    def __init__(self, config: ClockOffsetConfig | None = None):
        self.config = config or ClockOffsetConfig()
        self._samples: deque[ClockSample] = deque(maxlen=self.config.window_samples)
        self._max_age_us = round(self.config.max_sample_age_s * 1e6)
        self._max_rtt_us = round(self.config.max_rtt_s * 1e6)
        self._best: ClockSample | None = None
        self.samples_taken = 0
        self.samples_rejected = 0  # negative or absurd round trip or turnaround

    def add_sample(self, t1_us: int, t2_us: int, t3_us: int, t4_us: int) -> None:
        """Take one exchange: t1 our send, t2 peer receive, t3 peer send (peer clock), t4 our receive."""
        turnaround_us = t3_us - t2_us
        rtt_us = (t4_us - t1_us) - turnaround_us
        if turnaround_us < 0 or not 0 <= rtt_us <= self._max_rtt_us:
            self.samples_rejected += 1
            return
        # Floor division: an odd sum is off by half a microsecond at most, well inside ±rtt/2.
        offset_us = ((t2_us - t1_us) + (t3_us - t4_us)) // 2
        sample = ClockSample(offset_us=offset_us, rtt_us=rtt_us, received_us=t4_us)
        # Forget the samples too old by our clock, and any "from the future" (our clock stepped back).
        kept = [s for s in self._samples if 0 <= t4_us - s.received_us <= self._max_age_us]
        self._samples.clear()
        self._samples.extend(kept)
        self._samples.append(sample)  # the deque's maxlen drops the oldest beyond the window
        # Of equal RTTs the newest: it has drifted the least since.
        self._best = min(reversed(self._samples), key=lambda s: s.rtt_us)
        self.samples_taken += 1

    @property
    def offset_us(self) -> int | None:
        """The peer's clock minus ours (µs), from the sample of least RTT; None before any sample."""
        return None if self._best is None else self._best.offset_us

    @property
    def rtt_us(self) -> int | None:
        """The round trip of that sample (µs): the offset is right within ±rtt/2; None before any."""
        return None if self._best is None else self._best.rtt_us

    def peer_to_local_us(self, peer_time_us: int) -> int | None:
        """The peer's timestamp on our clock (µs); None before any sample."""
        return None if self._best is None else peer_time_us - self._best.offset_us

    def resolved_offset_us(self) -> int:
        """The offset where it is measurably non-zero (beyond ±rtt/2), else 0; 0 before any sample.

        For figures that compare the two sides' logs: on one host (one clock) the true offset is 0 and the
        estimate is always within ±rtt/2, so those figures stay exactly as without the estimator.
        """
        best = self._best
        if best is None or 2 * abs(best.offset_us) <= best.rtt_us:
            return 0
        return best.offset_us
