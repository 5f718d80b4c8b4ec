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
    """Counts dropped datagrams per source and logs one audit line per source at most every
    `every_s` (and one line for the sources the bounded table could not hold)."""

    def __init__(self, logger: logging.Logger, *, every_s: float, max_sources: int, what: str) -> None:
        if not every_s > 0 or max_sources < 1:
            raise ConfigError(
                f"DropAudit needs every_s > 0 and max_sources ≥ 1, got {every_s}, {max_sources}"
            )
        self._logger = logger
        self._every_s = every_s
        self._max_sources = max_sources
        self._what = what
        # source → [dropped since its last line, time of its last line]
        self._sources: collections.OrderedDict[Hashable, list] = collections.OrderedDict()
        self._overflow_dropped = 0
        self._overflow_logged_s: float | None = None
        self.lines_logged = 0
        """Audit lines written so far."""

    def __len__(self) -> int:
        return len(self._sources)

    def dropped(self, source: Hashable, now_s: float, reason: str) -> None:
        """Count one datagram from source dropped for reason; log if its audit line is due."""
        entry = self._sources.get(source)
        if entry is None:
            if len(self._sources) >= self._max_sources:
                self._overflow_dropped += 1
                if self._overflow_logged_s is None or now_s - self._overflow_logged_s >= self._every_s:
                    self._logger.warning(
                        "link audit: %s: %d datagram(s) from further sources (more than %d at once)",
                        self._what,
                        self._overflow_dropped,
                        self._max_sources,
                    )
                    self.lines_logged += 1
                    self._overflow_dropped, self._overflow_logged_s = 0, now_s
                self._expire(now_s)
                return
            self._sources[source] = [1, now_s]
            self._logger.warning(
                "link audit: %s: dropped a datagram from %s (%s)", self._what, source, reason
            )
            self.lines_logged += 1
            return
        self._sources.move_to_end(source)
        entry[0] += 1
        if now_s - entry[1] >= self._every_s:
            self._logger.warning(
                "link audit: %s: dropped %d datagram(s) from %s in %.0f s (%s)",
                self._what,
                entry[0],
                source,
                now_s - entry[1],
                reason,
            )
            self.lines_logged += 1
            entry[0], entry[1] = 0, now_s

    def _expire(self, now_s: float) -> None:
        """Forget sources quiet for a whole audit period, oldest first, so the table makes room."""
        while self._sources:
            source, (count, logged_s) = next(iter(self._sources.items()))
            if now_s - logged_s < self._every_s:
                return
            if count:
                self._logger.warning(
                    "link audit: %s: dropped %d datagram(s) from %s (last line %.0f s ago)",
                    self._what,
                    count,
                    source,
                    now_s - logged_s,
                )
                self.lines_logged += 1
            del self._sources[source]
