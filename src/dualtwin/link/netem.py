"""`NetworkEmulator`: delay, jitter, loss (random and bursty), reordering, duplication and a rate limit
around any `Transport`, in-process and seeded; plus `loopback_pair`, two connected in-memory transports.

The fate of each packet (lost or not, its delay, duplicated or not) is decided by `ImpairmentModel` from
six random draws per packet of a seeded generator, so a seed gives the same pattern on every run and
for every setting of the other knobs. Time comes from the emulator's `Clock`: on the real clock, threads
release packets at their due times (to within the OS timer); on a simulated clock nothing runs in the
background and delivery is exact, packets moving when `send`, `recv` or `pump` is called.
"""

from __future__ import annotations

import collections
import dataclasses
import heapq
import itertools
import random
import threading
from dataclasses import dataclass, field
from types import TracebackType
from typing import Self

from dualtwin.errors import ConfigError, LinkError
from dualtwin.link.transport import Transport
from dualtwin.runtime.clock import REAL_CLOCK, Clock, MonotonicClock

_INNER_POLL_S = 0.02  # how long the receiver thread blocks in the inner transport: bounds close()'s wait


def _check_probability(value: float, name: str) -> None:
    if not 0.0 <= value <= 1.0:
        raise ConfigError(f"{name} must be a probability in 0..1, got {value}")


@dataclass(frozen=True, kw_only=True)
class LinkImpairment:
    """What the emulated network does to one direction of traffic.

    Delays add up as: wait for the link (rate limit) → one-way delay ± jitter → reorder extra delay.
    """

    delay_ms: float = 0.0
    """One-way propagation delay."""
    jitter_ms: float = 0.0
    """Delay varies uniformly within ±jitter_ms (like Linux netem without a distribution), floored at 0."""
    allow_reorder: bool = False
    """False keeps delivery times monotone, so jitter never reorders (as on one real path): a packet whose
    draw would overtake the one ahead waits for it, which lifts the mean delay a little."""
    loss: float = 0.0
    """Probability that a packet is lost, independently of the others."""
    burst_p_good_to_bad: float = 0.0
    """Gilbert–Elliott: chance per packet to enter the bad state; 0 turns bursty loss off."""
    burst_p_bad_to_good: float = 1.0
    """Chance per packet to leave the bad state: bad runs last 1/burst_p_bad_to_good packets on average."""
    burst_loss_in_bad: float = 1.0
    """Probability of loss while in the bad state."""
    reorder: float = 0.0
    """Probability that a packet is held back by reorder_extra_delay_ms, so later packets overtake it."""
    reorder_extra_delay_ms: float = 5.0
    duplicate: float = 0.0
    """Probability that a delivered packet arrives twice."""
    rate_limit_bps: float | None = None
    """Link rate in bits per second (None: unlimited); packets wait for the link to be free."""
    per_packet_overhead_bytes: int = 0
    """Bytes the rate limit adds to each payload, e.g. 28 for IPv4 + UDP headers, 66 with Ethernet."""
    queue_limit_bytes: int = 65536
    """Bytes that may be on or waiting for the rate-limited link; more are dropped at the tail."""
    max_in_flight_packets: int = 10000
    """Packets held by the emulator at once, whatever the settings; more are dropped at the tail."""
    seed: int | None = None
    """Seed of this direction's random generator (None: a fresh one per run)."""
    outages_s: tuple[tuple[float, float], ...] = ()
    """Windows (start, end), in seconds since the emulator was made (on its clock), in which every packet
    is lost: a cut cable on a schedule, so a test of the watchdog repeats exactly."""

    def __post_init__(self) -> None:
        for name in ("delay_ms", "jitter_ms", "reorder_extra_delay_ms"):
            value = getattr(self, name)
            if not 0.0 <= value < 3.6e6:
                raise ConfigError(f"{name} must be in 0..3600000 ms, got {value}")
        for name in (
            "loss",
            "burst_p_good_to_bad",
            "burst_p_bad_to_good",
            "burst_loss_in_bad",
            "reorder",
            "duplicate",
        ):
            _check_probability(getattr(self, name), name)
        if self.burst_p_good_to_bad > 0 and self.burst_p_bad_to_good == 0:
            raise ConfigError(
                "burst_p_bad_to_good must be > 0 when bursty loss is on, or the link dies for good"
            )
        if self.rate_limit_bps is not None and not self.rate_limit_bps > 0:
            raise ConfigError(f"rate_limit_bps must be positive or None, got {self.rate_limit_bps}")
        for window in self.outages_s:
            if len(window) != 2 or not 0.0 <= window[0] < window[1]:
                raise ConfigError(f"outages_s must hold (start, end) pairs, 0 ≤ start < end, got {window!r}")
        if self.per_packet_overhead_bytes < 0:
            raise ConfigError(f"per_packet_overhead_bytes must be ≥ 0, got {self.per_packet_overhead_bytes}")
        if self.queue_limit_bytes < 1 or self.max_in_flight_packets < 1:
            raise ConfigError("queue_limit_bytes and max_in_flight_packets must be ≥ 1")


@dataclass(frozen=True, kw_only=True)
class NetemConfig:
    """Impairments of both directions: outgoing is what `send` sends, incoming what `recv` returns."""

    outgoing: LinkImpairment = field(default_factory=LinkImpairment)
    incoming: LinkImpairment = field(default_factory=LinkImpairment)

    @staticmethod
    def symmetric(
        *,
        rtt_ms: float,
        jitter_ms: float = 0.0,
        loss: float = 0.0,
        rate_limit_bps: float | None = None,
        seed: int | None = None,
    ) -> NetemConfig:
        """Return a config with half of rtt_ms each way; the directions get seeds seed and seed + 1."""
        if not rtt_ms >= 0:
            raise ConfigError(f"rtt_ms must be ≥ 0, got {rtt_ms}")

        def one_way(direction_seed: int | None) -> LinkImpairment:
            return LinkImpairment(
                delay_ms=rtt_ms / 2,
                jitter_ms=jitter_ms,
                loss=loss,
                rate_limit_bps=rate_limit_bps,
                seed=direction_seed,
            )

        return NetemConfig(outgoing=one_way(seed), incoming=one_way(None if seed is None else seed + 1))


@dataclass(kw_only=True)
class LinkCounters:
    """What happened to the packets of one direction."""

    offered: int = 0
    bytes_offered: int = 0
    dropped_loss: int = 0
    dropped_burst: int = 0
    dropped_queue: int = 0
    dropped_outage: int = 0
    duplicated: int = 0
    reordered: int = 0
    delivered: int = 0
    """Copies handed on, duplicates included."""
    bytes_delivered: int = 0
    errors: int = 0
    """Inner transport failures while delivering."""

    @property
    def dropped(self) -> int:
        """All packets lost, whatever the cause."""
        return self.dropped_loss + self.dropped_burst + self.dropped_queue + self.dropped_outage


class ImpairmentModel:
    """Decides, packet by packet, whether and when a packet arrives; pure bookkeeping, no clock of its own."""

    def __init__(self, impairment: LinkImpairment, origin_s: float = 0.0) -> None:
        self.impairment = impairment
        self.origin_s = origin_s  # outages_s count from here
        self.counters = LinkCounters()
        self._rng = random.Random(impairment.seed)
        self._bad = False
        self._link_free_s = float("-inf")
        self._last_due_s = float("-inf")

    def admit(self, size_bytes: int, now_s: float, in_flight: int = 0) -> tuple[float, ...]:
        """Return the due times of the copies of a packet offered at now_s: () lost, 2 values duplicated."""
        imp = self.impairment
        c = self.counters
        u_state, u_burst, u_loss, u_jitter, u_reorder, u_duplicate = (self._rng.random() for _ in range(6))
        c.offered += 1
        c.bytes_offered += size_bytes
        if imp.burst_p_good_to_bad > 0:
            self._bad = u_state >= imp.burst_p_bad_to_good if self._bad else u_state < imp.burst_p_good_to_bad
        since_s = now_s - self.origin_s
        if any(start <= since_s < end for start, end in imp.outages_s):
            c.dropped_outage += 1
            return ()
        if in_flight >= imp.max_in_flight_packets:
            c.dropped_queue += 1
            return ()
        depart_s = now_s
        if imp.rate_limit_bps is not None:
            wire_bits = 8 * (size_bytes + imp.per_packet_overhead_bytes)
            start_s = max(now_s, self._link_free_s)
            backlog_bytes = (start_s - now_s) * imp.rate_limit_bps / 8
            if backlog_bytes + size_bytes > imp.queue_limit_bytes:
                c.dropped_queue += 1
                return ()
            # A lost packet still used the link: loss happens on the wire, after the queue.
            self._link_free_s = depart_s = start_s + wire_bits / imp.rate_limit_bps
        if self._bad and u_burst < imp.burst_loss_in_bad:
            c.dropped_burst += 1
            return ()
        if u_loss < imp.loss:
            c.dropped_loss += 1
            return ()
        delay_s = max(0.0, imp.delay_ms + (2.0 * u_jitter - 1.0) * imp.jitter_ms) / 1000.0
        due_s = depart_s + delay_s
        if u_reorder < imp.reorder:
            c.reordered += 1
            due_s += imp.reorder_extra_delay_ms / 1000.0  # and it does not hold back those behind it
        elif not imp.allow_reorder:
            due_s = max(due_s, self._last_due_s)
            self._last_due_s = due_s
        if u_duplicate < imp.duplicate:
            c.duplicated += 1
            return (due_s, due_s)
        return (due_s,)


class NetworkEmulator:
    """A `Transport` that impairs the traffic of the transport it wraps, in both directions.

    On the real clock (a `MonotonicClock`, the default), outgoing packets wait in a heap until a daemon
    thread hands them to the inner transport at their due time, and incoming packets are read by a
    second daemon thread (started by the first `recv`), stamped on arrival and held until due. An error
    of the inner `send` in the background is counted and raised by the next `send`, as a socket reports
    an asynchronous error. Packets still held at `close` are lost.

    On any other clock (a `SimulatedClock`), there are no threads: `send` releases what is due at once,
    `recv` and `pump` release what is due and take in what the inner transport holds, stamped with the
    clock's time. A lock-step driver calls `pump()` after each event so that what a peer sent during it
    is stamped with the time it was sent.
    """

    def __init__(
        self, inner: Transport, config: NetemConfig | None = None, clock: Clock = REAL_CLOCK
    ) -> None:
        self.inner = inner
        self.config = config or NetemConfig()
        self._clock = clock
        self._threaded = isinstance(clock, MonotonicClock)  # its Condition waits are real time too
        origin_s = clock.now()
        self._out_model = ImpairmentModel(self.config.outgoing, origin_s)
        self._in_model = ImpairmentModel(self.config.incoming, origin_s)
        self._order = itertools.count()  # ties in due time keep sending order
        # (due time, order, datagram, address): the destination of a send_to (None: the inner's own
        # peer, a plain send) or the source an incoming datagram came from (None: the inner names none).
        self._out_heap: list[tuple[float, int, bytes, tuple | None]] = []
        self._in_heap: list[tuple[float, int, bytes, tuple | None]] = []
        self._out_cond = threading.Condition()
        self._in_cond = threading.Condition()
        self._closed = False
        self._send_error: LinkError | None = None
        self._recv_error: LinkError | None = None
        self._sender: threading.Thread | None = None
        self._receiver: threading.Thread | None = None
        if self._threaded:
            self._sender = threading.Thread(target=self._release_outgoing, name="netem-out", daemon=True)
            self._sender.start()

    @property
    def outgoing_counters(self) -> LinkCounters:
        """A snapshot of what happened to sent packets."""
        with self._out_cond:
            return dataclasses.replace(self._out_model.counters)

    @property
    def incoming_counters(self) -> LinkCounters:
        """A snapshot of what happened to received packets."""
        with self._in_cond:
            return dataclasses.replace(self._in_model.counters)

    def send(self, data: bytes) -> None:
        """Queue data through the outgoing impairment; returns at once."""
        self._queue_outgoing(data, None)

    def send_to(self, data: bytes, address: tuple) -> None:
        """Queue data for address through the outgoing impairment (the inner's `send_to` delivers it)."""
        self._queue_outgoing(data, address)

    def _queue_outgoing(self, data: bytes, address: tuple | None) -> None:
        with self._out_cond:
            if self._closed:
                raise LinkError("send on a closed NetworkEmulator")
            if self._send_error is not None:
                error, self._send_error = self._send_error, None
                raise error
            data = bytes(data)
            for due_s in self._out_model.admit(len(data), self._clock.now(), len(self._out_heap)):
                heapq.heappush(self._out_heap, (due_s, next(self._order), data, address))
            if self._threaded:
                self._out_cond.notify()
            else:
                self._deliver_due_outgoing()

    def pump(self) -> None:
        """On a simulated clock: hand on what is due, take in what arrived (stamped now); else nothing."""
        if self._threaded:
            return
        with self._out_cond:
            if self._closed:
                raise LinkError("pump on a closed NetworkEmulator")
            self._deliver_due_outgoing()
        with self._in_cond:
            self._take_incoming()

    def _deliver_due_outgoing(self) -> None:
        """Hand every outgoing packet that is due to the inner transport (under _out_cond)."""
        counters, now_s = self._out_model.counters, self._clock.now()
        while self._out_heap and self._out_heap[0][0] <= now_s:
            _, _, data, address = heapq.heappop(self._out_heap)
            try:
                self._inner_send(data, address)
            except LinkError:
                counters.errors += 1
                raise
            counters.delivered += 1
            counters.bytes_delivered += len(data)

    def _inner_send(self, data: bytes, address: tuple | None) -> None:
        if address is None:
            self.inner.send(data)
        else:
            self.inner.send_to(data, address)  # type: ignore[attr-defined]

    def _inner_recv(self, timeout_s: float | None) -> tuple[bytes, tuple | None] | None:
        """The inner's next datagram and its source (None where the inner transport names none)."""
        recv_from = getattr(self.inner, "recv_from", None)
        if recv_from is not None:
            return recv_from(timeout_s)
        data = self.inner.recv(timeout_s)
        return None if data is None else (data, None)

    def _take_incoming(self) -> None:
        """Admit every packet the inner transport holds, at the clock's time (under _in_cond)."""
        now_s = self._clock.now()
        while (got := self._inner_recv(0.0)) is not None:
            data, source = got
            for due_s in self._in_model.admit(len(data), now_s, len(self._in_heap)):
                heapq.heappush(self._in_heap, (due_s, next(self._order), data, source))

    def _release_outgoing(self) -> None:
        counters = self._out_model.counters
        with self._out_cond:
            while not self._closed:
                if not self._out_heap:
                    self._out_cond.wait()
                    continue
                wait_s = self._out_heap[0][0] - self._clock.now()
                if wait_s > 0:
                    self._out_cond.wait(wait_s)
                    continue
                _, _, data, address = heapq.heappop(self._out_heap)
                # Sending under the lock keeps the inner transport's order the heap's order.
                try:
                    self._inner_send(data, address)
                except LinkError as exc:
                    counters.errors += 1
                    self._send_error = exc
                    continue
                counters.delivered += 1
                counters.bytes_delivered += len(data)

    def _pull_incoming(self) -> None:
        while not self._closed:
            try:
                got = self._inner_recv(_INNER_POLL_S)
            except LinkError as exc:
                with self._in_cond:
                    if not self._closed:
                        self._in_model.counters.errors += 1
                        self._recv_error = exc
                    self._in_cond.notify_all()
                return
            if got is None:
                continue
            data, source = got
            with self._in_cond:
                for due_s in self._in_model.admit(len(data), self._clock.now(), len(self._in_heap)):
                    heapq.heappush(self._in_heap, (due_s, next(self._order), data, source))
                self._in_cond.notify_all()

    def _pop_incoming(self) -> tuple[bytes, tuple | None]:
        _, _, data, source = heapq.heappop(self._in_heap)
        self._in_model.counters.delivered += 1
        self._in_model.counters.bytes_delivered += len(data)
        return data, source

    def recv(self, timeout_s: float | None) -> bytes | None:
        """Return the next incoming packet that is due, or None after timeout_s.

        On a simulated clock the wait is on that clock: if the next packet held falls due within
        timeout_s, the clock sleeps until then and it is returned; otherwise the clock sleeps timeout_s
        (none when it is None: nothing else can arrive while this caller waits) and None is returned.
        """
        got = self.recv_from(timeout_s)
        return None if got is None else got[0]

    def recv_from(self, timeout_s: float | None) -> tuple[bytes, tuple | None] | None:
        """Return the next incoming packet that is due and the address it came from (kept through the
        delay queue; None if the inner transport names none), or None after timeout_s, as `recv`."""
        if not self._threaded:
            return self._recv_simulated(timeout_s)
        deadline_s = None if timeout_s is None else self._clock.now() + max(0.0, timeout_s)
        with self._in_cond:
            if self._receiver is None and not self._closed:
                self._receiver = threading.Thread(target=self._pull_incoming, name="netem-in", daemon=True)
                self._receiver.start()
            while True:
                if self._closed:
                    raise LinkError("recv on a closed NetworkEmulator")
                now_s = self._clock.now()
                if self._in_heap and self._in_heap[0][0] <= now_s:
                    return self._pop_incoming()
                if self._recv_error is not None and not self._in_heap:
                    raise LinkError(f"inner transport failed: {self._recv_error}") from self._recv_error
                waits = [] if deadline_s is None else [deadline_s - now_s]
                if self._in_heap:
                    waits.append(self._in_heap[0][0] - now_s)
                if waits and min(waits) <= 0:
                    return None
                self._in_cond.wait(min(waits) if waits else None)

    def _recv_simulated(self, timeout_s: float | None) -> tuple[bytes, tuple | None] | None:
        clock = self._clock
        deadline_s = None if timeout_s is None else clock.now() + max(0.0, timeout_s)
        with self._in_cond:
            if self._closed:
                raise LinkError("recv on a closed NetworkEmulator")
            self._take_incoming()
            if self._in_heap and self._in_heap[0][0] <= clock.now():
                return self._pop_incoming()
            if self._in_heap and (deadline_s is None or self._in_heap[0][0] <= deadline_s):
                clock.sleep_until(self._in_heap[0][0])
                return self._pop_incoming()
            if deadline_s is not None:
                clock.sleep_until(deadline_s)
            return None

    def close(self) -> None:
        """Stop both threads (if any), drop what is still held, and close the inner transport."""
        with self._out_cond:
            if self._closed:
                return
            self._closed = True
            self._out_cond.notify_all()
        with self._in_cond:
            self._in_cond.notify_all()
        if self._sender is not None:
            self._sender.join(timeout=1.0)
        if self._receiver is not None:
            self._receiver.join(timeout=1.0)
        self.inner.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class InMemoryTransport:
    """One end of an in-process link made by `loopback_pair`: FIFO, no loss unless its queue is full.

    Each end has a fixed pseudo-address, `address` (("in-memory", n)), which `recv_from` reports as the
    source of what the other end sent, and which `send_to` takes: a datagram sent to any other address
    goes nowhere (as UDP to a host that is not there). An end of an `InMemoryNetwork` reaches every
    other end of it by address instead. `inject` plays a host on the path that forges its source.
    """

    _addresses = itertools.count(1)

    def __init__(self, *, max_queued: int = 4096) -> None:
        if max_queued < 1:
            raise ConfigError(f"max_queued must be ≥ 1, got {max_queued}")
        self._max_queued = max_queued
        self._queue: collections.deque[tuple[bytes, tuple]] = collections.deque()
        self._cond = threading.Condition()
        self._closed = False
        self._peer: InMemoryTransport | None = None
        self._network: dict[tuple, InMemoryTransport] | None = None
        self.address: tuple = ("in-memory", next(self._addresses))
        """This end's pseudo-address: the source its datagrams carry to the other end."""
        self.datagrams_sent = 0
        self.bytes_sent = 0
        """Payload bytes of the datagrams sent (as a socket's UDP payload)."""
        self.datagrams_received = 0
        self.datagrams_dropped = 0
        """Arrived while this end's queue was full or it was closed (a full socket buffer drops too)."""
        self.datagrams_unroutable = 0
        """Sent with `send_to` to an address that is not the other end's."""

    @property
    def local_address(self) -> tuple:
        """This end's pseudo-address (what a socket's bound address is to `UdpTransport`)."""
        return self.address

    def _deliver(self, data: bytes, source: tuple) -> None:
        with self._cond:
            if self._closed or len(self._queue) >= self._max_queued:
                self.datagrams_dropped += 1
                return
            self._queue.append((data, source))
            self._cond.notify()

    def send(self, data: bytes) -> None:
        """Put data into the peer's queue."""
        if self._closed:
            raise LinkError("send on a closed InMemoryTransport")
        if self._peer is None:
            raise LinkError("InMemoryTransport has no peer: make pairs with loopback_pair()")
        self.datagrams_sent += 1
        self.bytes_sent += len(data)
        self._peer._deliver(bytes(data), self.address)

    def send_to(self, data: bytes, address: tuple) -> None:
        """Put data into the peer's queue if address is the peer's; otherwise it goes nowhere (counted)."""
        if self._closed:
            raise LinkError("send on a closed InMemoryTransport")
        address = tuple(address)
        if self._network is not None:
            peer = self._network.get(address)
        else:
            peer = self._peer if self._peer is not None and address == self._peer.address else None
        if peer is None:
            self.datagrams_unroutable += 1
            return
        self.datagrams_sent += 1
        self.bytes_sent += len(data)
        peer._deliver(bytes(data), self.address)

    def inject(self, data: bytes, source: tuple) -> None:
        """Queue data at this end as if it came from source (a test's attacker or a third host)."""
        self._deliver(bytes(data), tuple(source))

    def recv(self, timeout_s: float | None) -> bytes | None:
        """Return the oldest queued datagram, or None after timeout_s."""
        got = self.recv_from(timeout_s)
        return None if got is None else got[0]

    def recv_from(self, timeout_s: float | None) -> tuple[bytes, tuple] | None:
        """Return the oldest queued datagram and its source address, or None after timeout_s."""
        if timeout_s == 0 and not self._queue and not self._closed:
            return None  # a poll of an empty queue, every tick of a loop: no lock needed to see it empty
        with self._cond:
            if not self._cond.wait_for(lambda: self._queue or self._closed, timeout=timeout_s):
                return None
            if self._closed:
                raise LinkError("recv on a closed InMemoryTransport")
            self.datagrams_received += 1
            return self._queue.popleft()

    def close(self) -> None:
        """Close this end; a blocked `recv` wakes with LinkError, the peer's sends are dropped."""
        with self._cond:
            self._closed = True
            self._queue.clear()
            self._cond.notify_all()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class InMemoryNetwork:
    """In-memory ends that reach each other by address (`send_to`): an operator, a remote, an observer
    and an attacker in one process. `send` needs a pair (`loopback_pair`); here every send names its
    destination."""

    def __init__(self, *, max_queued: int = 4096) -> None:
        self._max_queued = max_queued
        self._ends: dict[tuple, InMemoryTransport] = {}

    def endpoint(self) -> InMemoryTransport:
        """Return a new end on the network, with an address of its own."""
        end = InMemoryTransport(max_queued=self._max_queued)
        end._network = self._ends
        self._ends[end.address] = end
        return end


def loopback_pair(*, max_queued: int = 4096) -> tuple[InMemoryTransport, InMemoryTransport]:
    """Return two connected in-memory transports: what one sends, the other receives, in order."""
    a, b = InMemoryTransport(max_queued=max_queued), InMemoryTransport(max_queued=max_queued)
    a._peer, b._peer = b, a
    return a, b
