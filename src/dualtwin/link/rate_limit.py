"""Bounded bookkeeping per source address, for what a hostile sender can make a receiver do: a token
bucket (handshake attempts) and a rate-limited audit of dropped datagrams.

Both keep at most a fixed number of sources, so a flood from random source addresses costs a fixed
amount of memory: when the table is full the least recently seen source is forgotten (an LRU), which
at worst gives a forgotten source a fresh bucket, never more than the global bucket allows.
"""

from __future__ import annotations

import collections
import logging
from collections.abc import Hashable

from dualtwin.errors import ConfigError


class TokenBucket:
    """`rate_per_s` tokens a second, at most `burst` saved up; `take` spends one if there is one."""

    def __init__(self, rate_per_s: float, burst: float, now_s: float) -> None:
        if not rate_per_s > 0 or not burst >= 1:
            raise ConfigError(f"a token bucket needs rate_per_s > 0 and burst ≥ 1, got {rate_per_s}, {burst}")
        self.rate_per_s = rate_per_s
        self.burst = burst
        self._tokens = burst
        self._at_s = now_s

    def take(self, now_s: float) -> bool:
        """Return whether a token was there (and spend it)."""
        if now_s > self._at_s:
            self._tokens = min(self.burst, self._tokens + (now_s - self._at_s) * self.rate_per_s)
            self._at_s = now_s
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            return True
        return False


class SourceBuckets:
    """A global token bucket and one per source (at most `max_sources`); both must have a token."""

    def __init__(
        self,
        *,
        rate_per_s: float,
        burst: float,
        per_source_rate_per_s: float,
        per_source_burst: float,
        max_sources: int,
        now_s: float,
    ) -> None:
        if max_sources < 1:
            raise ConfigError(f"max_sources must be ≥ 1, got {max_sources}")
        self._global = TokenBucket(rate_per_s, burst, now_s)
        self._rate, self._burst = per_source_rate_per_s, per_source_burst
        TokenBucket(self._rate, self._burst, now_s)  # validates the per-source settings once, here
        self._max_sources = max_sources
        self._sources: collections.OrderedDict[Hashable, TokenBucket] = collections.OrderedDict()

    def __len__(self) -> int:
        return len(self._sources)

    def take(self, source: Hashable, now_s: float) -> bool:
        """Return whether source may make one more attempt now (the per-source bucket is asked first,
        so one noisy source cannot drain the global bucket that the others share)."""
        bucket = self._sources.get(source)
        if bucket is None:
            if len(self._sources) >= self._max_sources:
                self._sources.popitem(last=False)
            bucket = self._sources[source] = TokenBucket(self._rate, self._burst, now_s)
        else:
            self._sources.move_to_end(source)
        return bucket.take(now_s) and self._global.take(now_s)


class DropAudit:
    """Counts dropped datagrams per source and logs an audit line per source at most every `every_s`,
    and at most `max_lines` lines (and one summary) in any `every_s` in all. At most `max_sources`
    sources are remembered: the drops of a source forgotten before a line named them are summed in the
    period's summary line. A source over the line budget keeps its count for its next line."""

    def __init__(
        self, logger: logging.Logger, *, every_s: float, max_sources: int, what: str, max_lines: int = 32
    ) -> None:
        if not every_s > 0 or max_sources < 1 or max_lines < 1:
            raise ConfigError(
                f"DropAudit needs every_s > 0, max_sources ≥ 1 and max_lines ≥ 1, got {every_s}, "
                f"{max_sources}, {max_lines}"
            )
        self._logger = logger
        self._every_s = every_s
        self._max_sources = max_sources
        self._max_lines = max_lines
        self._what = what
        # source → [dropped since its last line, time of its last line (None: none yet)]
        self._sources: collections.OrderedDict[Hashable, list] = collections.OrderedDict()
        self._period_start_s: float | None = None
        self._lines_left = max_lines
        self._unlisted = 0  # dropped datagrams of sources forgotten before a line named them
        self.lines_logged = 0
        """Audit lines written so far."""

    def __len__(self) -> int:
        return len(self._sources)

    def dropped(self, source: Hashable, now_s: float, reason: str) -> None:
        """Count one datagram from source dropped for reason; log if its audit line is due."""
        self._next_period(now_s)
        entry = self._sources.get(source)
        if entry is None:
            if len(self._sources) >= self._max_sources:
                _, (count, _) = self._sources.popitem(last=False)
                self._unlisted += count
            entry = self._sources[source] = [0, None]
        else:
            self._sources.move_to_end(source)
        entry[0] += 1
        if (entry[1] is None or now_s - entry[1] >= self._every_s) and self._lines_left > 0:
            self._lines_left -= 1
            self._log("%s: dropped %d datagram(s) from %s (%s)", self._what, entry[0], source, reason)
            entry[0], entry[1] = 0, now_s

    def _next_period(self, now_s: float) -> None:
        if self._period_start_s is None:
            self._period_start_s = now_s
        if now_s - self._period_start_s < self._every_s:
            return
        if self._unlisted:
            self._log(
                "%s: %d more dropped datagram(s) from sources not listed (at most %d lines every %g s)",
                self._what,
                self._unlisted,
                self._max_lines,
                self._every_s,
            )
            self._unlisted = 0
        self._period_start_s, self._lines_left = now_s, self._max_lines

    def _log(self, message: str, *args: object) -> None:
        self._logger.warning("link audit: " + message, *args)
        self.lines_logged += 1
