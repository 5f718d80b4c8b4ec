"""The controlling page's heartbeat: a ping its JavaScript must answer, or its deadman counts as released.

A websocket ping would be answered by the browser's network stack even when the page's script is hung
or its tab is frozen, so the console's ping is an application message the page's own message handler
answers (viser's localStorage read: a request the page's script answers with the value). The console
pings the controlling page every `period_s`; an answer that comes within `timeout_s` of its ping
advances `heartbeat_wall_s` to the wall time it came. The operator side and the virtual stylus compare
that stamp with their own wall clock (haptics/console_stylus.py): a page that stops answering stops
advancing it, and its deadman releases `timeout_s` later, in whichever process reads it.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor

from dualtwin.errors import ConfigError
from dualtwin.runtime.clock import Clock

NO_PAGE_WALL_S = 0.0  # heartbeat_wall_s when no page controls (ConsoleCommands: "0 = no controlling page")


class PageHeartbeat:
    """The heartbeat state of the controlling page, on an injectable clock (tests: a SimulatedClock).

    `ping_sent(client_id)` when a ping leaves, `answered(client_id, ping)` when its answer comes; the
    stamp advances only for the controlling client, and only for an answer within `timeout_s` of its
    ping. `controller_changed` restarts it for a new controller (or none).
    """

    def __init__(self, timeout_s: float, clock: Clock):
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ConfigError(f"heartbeat timeout_s must be positive, got {timeout_s!r}")
        self.timeout_s = timeout_s
        self._clock = clock
        self._lock = threading.Lock()
        self._client_id: int | None = None
        self._wall_s = NO_PAGE_WALL_S
        self.pings = 0
        self.answers = 0
        self.late_answers = 0  # answers that came after timeout_s: the page was not answering in time

    @property
    def heartbeat_wall_s(self) -> float:
        """Return the wall time of the controlling page's last answer in time (0: no controlling page)."""
        with self._lock:
            return self._wall_s

    def controller_changed(self, client_id: int | None) -> None:
        """Start over for a new controlling page: it counts as answering from now; none: stamp 0."""
        with self._lock:
            self._client_id = client_id
            self._wall_s = NO_PAGE_WALL_S if client_id is None else self._clock.wall_time()

    def ping_sent(self, client_id: int) -> float:
        """Note a ping to `client_id`; return its send time (monotonic), to give back with its answer."""
        with self._lock:
            self.pings += 1
        return self._clock.now()

    def answered(self, client_id: int, sent_s: float) -> bool:
        """Note the answer to the ping sent at `sent_s`; return whether it advanced the stamp."""
        now_s = self._clock.now()
        with self._lock:
            if client_id != self._client_id:
                return False
            if now_s - sent_s > self.timeout_s:
                self.late_answers += 1
                return False
            self.answers += 1
            self._wall_s = self._clock.wall_time()
            return True

    def alive(self) -> bool:
        """Return whether the controlling page answered within the last timeout_s (False with none)."""
        with self._lock:
            if self._client_id is None:
                return False
            return self._clock.wall_time() - self._wall_s <= self.timeout_s


def ping_loop(
    heartbeat: PageHeartbeat,
    controller: Callable[[], int | None],
    ping: Callable[[int, float], bool],
    stop: threading.Event,
    period_s: float,
) -> None:
    """Ping the controlling page every period_s until `stop`; the answers feed `heartbeat`.

    `ping(client_id, timeout_s)` blocks until the page answers (True) or timeout_s passes (False). Pings
    overlap (a pool of threads, one a ping in flight): a page that answers slowly but within the timeout
    advances the stamp every period, instead of once per round trip.
    """
    in_flight = max(1, math.ceil(heartbeat.timeout_s / period_s) + 1) if period_s > 0 else 1

    def one(client_id: int, sent_s: float) -> None:
        if ping(client_id, heartbeat.timeout_s):
            heartbeat.answered(client_id, sent_s)

    pool = ThreadPoolExecutor(max_workers=in_flight, thread_name_prefix="dualtwin-console-ping")
    pending: set[Future] = set()
    try:
        while not stop.is_set():
            pending = {future for future in pending if not future.done()}
            client_id = controller()
            if client_id is not None and len(pending) < in_flight:
                pending.add(pool.submit(one, client_id, heartbeat.ping_sent(client_id)))
            stop.wait(period_s)
    finally:
        # Waits for the pings in flight: each ends by timeout_s, at once when its page is gone.
        pool.shutdown(wait=True, cancel_futures=True)
