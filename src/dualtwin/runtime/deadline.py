"""A deadline schedule for the real-time loops: sleep to the next tick, count the ticks that were missed."""

from __future__ import annotations

import math

from dualtwin.errors import ConfigError
from dualtwin.runtime.clock import REAL_CLOCK, Clock

# A loop that misses more of its deadlines than this does not keep real time: the demo's summary warns,
# the operator's progress line says so, `dualtwin doctor --real-time` fails the machine.
REAL_TIME_MISSED_RATIO = 0.05


class DeadlineLoop:
    """Ticks at rate_hz on absolute deadlines (no drift); a tick more than a period late skips ahead.

    Sleeping only, never spinning: the 2-core machines this runs on host both sides and the device loop.
    """

    def __init__(self, rate_hz: float, clock: Clock = REAL_CLOCK):
        if not 1.0 <= rate_hz <= 10_000.0:
            raise ConfigError(f"loop rate must be in [1, 10000] Hz, got {rate_hz}")
        self.period_s = 1.0 / rate_hz
        self._now, self._sleep_until = clock.now, clock.sleep_until
        self._next_s: float | None = None  # the schedule starts at the first wait(), not at construction
        self.origin_s = math.nan  # the first deadline; every tick is due at origin_s + k·period_s
        self.ticks = 0
        self.missed = 0
        self.max_lateness_s = 0.0

    def wait(self) -> float:
        """Sleep until the next deadline; return how late this tick starts (s, ≥ 0)."""
        if self._next_s is None:
            self._next_s = self.origin_s = self._now()
            self.ticks += 1
            return 0.0
        self._next_s += self.period_s
        now = self._now()
        if self._next_s > now:
            self._sleep_until(self._next_s)
            now = self._now()
        lateness = max(0.0, now - self._next_s)
        if lateness > self.period_s:
            skipped = int(lateness / self.period_s)
            self.missed += skipped
            self._next_s += skipped * self.period_s
        self.max_lateness_s = max(self.max_lateness_s, lateness)
        self.ticks += 1
        return lateness

    def phase_lock(self, origin_s: float) -> None:
        """Put the schedule on another loop's grid: from the next wait(), ticks are due at origin_s + k·T.

        For a loop at the same rate that reads what another writes (loop 1 after the device loop): with
        origin_s just after the writer's deadlines, each tick finds a sample written a moment before,
        instead of one up to a period old.
        """
        if not math.isfinite(origin_s):
            raise ConfigError(f"phase_lock needs a finite origin (s), got {origin_s}")
        self.origin_s = origin_s
        now = self._now()
        due = origin_s + math.ceil((now - origin_s) / self.period_s) * self.period_s
        self._next_s = due - self.period_s  # wait() adds a period

    def missed_ratio_since(self, ticks: int, missed: int) -> float:
        """Missed deadlines per scheduled tick since the loop had run `ticks` and missed `missed`."""
        ran, late = self.ticks - ticks, self.missed - missed
        return late / (ran + late) if ran + late else 0.0

    @property
    def missed_ratio(self) -> float:
        """Missed deadlines per scheduled tick."""
        return self.missed_ratio_since(0, 0)
