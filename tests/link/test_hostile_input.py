"""Hostile input at each receiving socket of the secure link: ≥ 10⁵ forged, replayed, reflected, truncated,
bit-flipped, random and mutated datagrams, none accepted, none raising, in bounded memory, while the real
peers' frames interleaved with them still get through (≥ 99.9 %); and `messages.decode`, the insecure
path, raises nothing but LinkError on the same datagrams.

The two sides' endpoints are a `loopback_pair` of in-memory transports: the test takes each real sealed
frame out of the receiving end's queue before its side reads it, `inject`s its hostile datagrams there
(from any source address it names), then the real frame, so each datagram goes straight into the
receiving side's `SecureTransport`, one at a time, no socket in the loop, on a simulated clock. Both
sides are attacked in the same run: the responder (the remote's socket) and the initiator (the
operator's socket). The choices are seeded; the sealed bytes also depend on the session keys, which the
handshake draws afresh each run, so each run makes the same changes to other bytes.

Kinds (what each stands for):

- mutated: a fresh sealed frame of the real peer, not yet delivered, with one systematic change: each
  byte position xor 0x01 / 0xFF or set to 0x00 / 0xFF, each header window of 1, 2, 4 or 8 bytes set to
  extremes (0, 0x7F.., 0x80.., 0xFF.., so a counter 0xFFFFFFFF), every first-byte (kind/version) value,
  every byte deleted, bytes appended or prepended. The genuine frame comes after its mutations and must
  still be accepted: a mutation must not use up its place in the replay window.
- bitflip: a fresh frame with 1 to 8 random bits flipped. truncated: a fresh frame cut at a random length.
- forged: a fresh frame's first bytes (a valid-looking header) and a random rest (the tag included).
- foreign: datagrams of a session under another key (handshake and sealed frames): the layout exactly.
- replayed: genuine frames of this session delivered before; replayed_old_session: a whole capture of an
  earlier session under the same key (handshake included).
- reflected: the receiving side's own sealed frames (and handshake datagrams) sent back to it.
- random: random bytes of random length, 0 to 1500 (and a few up to 65,507).

Half of the hostile datagrams claim the real peer's address as their source (UDP source addresses are
forged at will), the rest come from many other addresses. Before the handshake the responder also gets
a flood of its own; the operator must still connect through it.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import logging
import random
import tracemalloc
from collections.abc import Callable, Iterable, Iterator

import pytest

from dualtwin.errors import LinkError
from dualtwin.link import messages
from dualtwin.link.keys import generate_key
from dualtwin.link.messages import Heartbeat, PoseFrame, RobotState, Role, encode
from dualtwin.link.netem import InMemoryTransport, loopback_pair
from dualtwin.link.secure import LinkRole, SecureTransport
from dualtwin.runtime.clock import SimulatedClock

SEED = 10
STEPS = 5000  # real frames each way; each step attacks both sides
HOSTILE_PER_STEP = 10  # hostile datagrams into each side per real frame: 2 × 5000 × 10 = 10⁵
PRE_SESSION_FLOOD = 2000  # into the responder before the operator's handshake
STEP_S = 0.002  # simulated time per step (a 500 Hz stream each way, a hostile datagram every 0.2 ms)
MIN_REAL_ACCEPTED = 0.999
# Memory, as tracemalloc counts it, above the start of the run: the peak, what is left at the end (the
# transports' bounded tables, 1024 sources each, and this test's own: the replay and reflection rings and
# the mutation functions), and what the second half added (nothing grows with the datagrams' number).
MEMORY_PEAK_BOUND_BYTES = 4 * 1024 * 1024
MEMORY_RETAINED_BOUND_BYTES = 3 * 1024 * 1024
MEMORY_GROWTH_BOUND_BYTES = 256 * 1024  # a leaked object per datagram would be megabytes
OLD_SESSION_FRAMES = 300
HANDSHAKE_ROUNDS = 50


@dataclasses.dataclass(kw_only=True)
class Tally:
    """What one receiving side did with what it was given."""

    hostile: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    hostile_accepted: int = 0
    exceptions: list = dataclasses.field(default_factory=list)
    real_sent: int = 0
    real_accepted: int = 0
    replies_to_others: int = (
        0  # datagrams the side sent, in answer to hostile ones, to an address not its peer's
    )


def pose_plaintext(seq: int) -> bytes:
    # Every third a keepalive, as in the send-on-delta stream: both kinds are mutated at the remote's socket.
    if seq % 3 == 2:
        return encode(
            messages.PoseKeepalive(
                seq=seq, send_time_us=1_000_000 + seq, based_on_seq=seq - 1, deadman_held=True
            )
        )
    return encode(
        PoseFrame(
            seq=seq, send_time_us=1_000_000 + seq, position_m=(0.3, 0.01 * (seq % 7), 0.2), deadman_held=True
        )
    )


def state_plaintext(seq: int) -> bytes:
    return encode(
        RobotState(seq=seq, send_time_us=2_000_000 + seq, joint_positions_rad=(0.1 * (seq % 5),) * 6)
    )


def _set(offset: int, value: bytes) -> Callable[[bytes], bytes]:
    return lambda frame: frame[:offset] + value + frame[offset + len(value) :]


def _xor(offset: int, mask: int) -> Callable[[bytes], bytes]:
    return lambda frame: frame[:offset] + bytes([frame[offset] ^ mask]) + frame[offset + 1 :]


def _delete(offset: int) -> Callable[[bytes], bytes]:
    return lambda frame: frame[:offset] + frame[offset + 1 :]


def _append(tail: bytes) -> Callable[[bytes], bytes]:
    return lambda frame: frame + tail


def _prepend(head: bytes) -> Callable[[bytes], bytes]:
    return lambda frame: head + frame


@functools.cache
def mutation_ops(n: int) -> tuple[Callable[[bytes], bytes], ...]:
    """Return the systematic changes of an n-byte frame (see the module doc), as functions of the frame."""
    ops: list[Callable[[bytes], bytes]] = []
    for i in range(n):
        ops += [_xor(i, 0x01), _xor(i, 0xFF), _set(i, b"\x00"), _set(i, b"\xff")]
    for width in (2, 4, 8):  # header fields: counters, lengths, ids at their extremes
        extremes = (
            b"\x00" * width,
            b"\xff" * width,
            b"\xff" * (width - 1) + b"\x7f",  # little-endian 0x7FFF...
            b"\x00" * (width - 1) + b"\x80",  # little-endian 0x8000...
            b"\x7f" + b"\xff" * (width - 1),
            b"\x80" + b"\x00" * (width - 1),
            b"\x01" + b"\x00" * (width - 1),
        )
        ops += [_set(offset, value) for offset in range(min(16, n - width + 1)) for value in extremes]
    ops += [_set(0, bytes([first])) for first in range(256)]  # every kind/version byte
    ops += [_delete(i) for i in range(n)]
    for extra in (1, 2, 8, 16, 64):
        ops += [_append(bytes(extra)), _append(b"\xff" * extra), _prepend(bytes(extra))]
    ops += [lambda frame: frame + frame, lambda frame: frame[: len(frame) // 2], lambda frame: b""]
    return tuple(ops)


def systematic_mutations(frame: bytes) -> Iterator[bytes]:
    """Yield every systematic change of frame that differs from it."""
    for op in mutation_ops(len(frame)):
        mutated = op(frame)
        if mutated != frame:
            yield mutated


class Corpus:
    """Seeded hostile datagrams for one receiving side, made from what the link really carried."""

    def __init__(
        self,
        rng: random.Random,
        peer_address: tuple,
        foreign: list[bytes],
        old_session: list[bytes],
    ) -> None:
        self.rng = rng
        self.peer_address = peer_address
        self.foreign = foreign
        self.old_session = old_session
        self.delivered: collections.deque[bytes] = collections.deque(maxlen=256)  # genuine, for replay
        self.peer_own: collections.deque[bytes] = collections.deque(maxlen=256)  # what the peer sent here
        self.own: collections.deque[bytes] = collections.deque(maxlen=256)  # the side's own, to reflect
        self._next_op = 0

    def source(self) -> tuple:
        """Half the time the real peer's address (forged), else one of many others."""
        rng = self.rng
        if rng.random() < 0.5:
            return self.peer_address
        return (
            f"10.{rng.randrange(256)}.{rng.randrange(256)}.{rng.randrange(1, 255)}",
            rng.randrange(1, 65536),
        )

    def systematic(self, fresh: bytes) -> bytes:
        """The next systematic change, made to this fresh frame: over the run each is made to many."""
        ops = mutation_ops(len(fresh))
        while True:
            op = ops[self._next_op % len(ops)]
            self._next_op += 1
            mutated = op(fresh)
            if mutated != fresh:
                return mutated

    def hostile(self, fresh: bytes | None, count: int) -> Iterator[tuple[str, bytes]]:
        """Yield count (kind, datagram), mutations of fresh (the real peer's next frame) among them."""
        rng = self.rng
        for _ in range(count):
            roll = rng.random()
            if fresh is not None and roll < 0.35:
                yield "mutated", self.systematic(fresh)
            elif fresh is not None and roll < 0.45:
                flipped = bytearray(fresh)
                for bit in rng.sample(range(8 * len(fresh)), rng.randint(1, 8)):
                    flipped[bit // 8] ^= 1 << (bit % 8)
                yield "bitflip", bytes(flipped)
            elif fresh is not None and roll < 0.52:
                yield "truncated", fresh[: rng.randrange(len(fresh))]
            elif fresh is not None and roll < 0.62:
                keep = rng.randint(1, max(1, len(fresh) - 8))
                yield "forged", fresh[:keep] + rng.randbytes(len(fresh) - keep)
            elif roll < 0.70:
                yield "foreign", rng.choice(self.foreign)
            elif roll < 0.78 and self.delivered:
                yield "replayed", rng.choice(self.delivered)
            elif roll < 0.84:
                yield "replayed_old_session", rng.choice(self.old_session)
            elif roll < 0.92 and self.own:
                yield "reflected", rng.choice(self.own)
            elif roll < 0.9995:
                yield "random", rng.randbytes(rng.choice((rng.randrange(1500), rng.randrange(64))))
            else:
                yield "random", rng.randbytes(rng.choice((0, 9000, 65507)))


@dataclasses.dataclass
class Link:
    """Both sides of one session on a simulated clock, over a loopback pair of in-memory endpoints."""

    clock: SimulatedClock
    operator_end: InMemoryTransport
    remote_end: InMemoryTransport
    operator: SecureTransport
    remote: SecureTransport

    @classmethod
    def open(cls, key, clock: SimulatedClock) -> Link:
        operator_end, remote_end = loopback_pair()
        operator = SecureTransport(
            operator_end, key, LinkRole.INITIATOR, peer=remote_end.address, clock=clock
        )
        remote = SecureTransport(remote_end, key, LinkRole.RESPONDER, clock=clock)
        return cls(clock, operator_end, remote_end, operator, remote)

    def connect(self, tap: Callable[[bytes, InMemoryTransport], None] | None = None) -> None:
        """Run the handshake until both sides have a session (tap sees every datagram on the way)."""
        for _ in range(HANDSHAKE_ROUNDS):
            self.operator.send(pose_plaintext(0))  # before the session: dropped; it (re)starts the handshake
            self.pass_on(self.remote_end, self.remote, tap)
            self.pass_on(self.operator_end, self.operator, tap)
            if self.operator.connected and self.remote.connected:
                return
            self.clock.advance(0.05)
        raise AssertionError(
            f"no session in {HANDSHAKE_ROUNDS} rounds: {self.operator.counters} {self.remote.counters}"
        )

    @staticmethod
    def pass_on(
        end: InMemoryTransport, side: SecureTransport, tap: Callable[[bytes, InMemoryTransport], None] | None
    ) -> list[bytes]:
        """Let side read what is queued at its end (seen by tap first, with the end); return what it took."""
        if tap is not None:
            for data, source in take_queued(end):
                tap(data, end)
                end.inject(data, source)
        accepted = []
        while (plain := side.recv(0.0)) is not None:
            accepted.append(plain)
        return accepted


def take_queued(end: InMemoryTransport) -> list[tuple[bytes, tuple]]:
    """Take what is queued at end, before its side reads it."""
    queued = []
    while (got := end.recv_from(0.0)) is not None:
        queued.append(got)
    return queued


def capture_session(key, clock: SimulatedClock, frames: int) -> list[bytes]:
    """Return every datagram of a short whole session under key (handshake, poses, states): a capture."""
    link = Link.open(key, clock)
    captured: list[bytes] = []

    def tap(data: bytes, end: InMemoryTransport) -> None:
        captured.append(data)

    link.connect(tap)
    for seq in range(1, frames + 1):
        link.operator.send(pose_plaintext(seq))
        link.pass_on(link.remote_end, link.remote, tap)
        if seq % 5 == 0:
            link.remote.send(state_plaintext(seq))
            link.pass_on(link.operator_end, link.operator, tap)
        clock.advance(STEP_S)
    link.operator.close()
    link.remote.close()
    return captured


@dataclasses.dataclass
class Receiver:
    """One receiving socket under attack: its side, its endpoint, its corpus and tally; and its peer's."""

    side: SecureTransport
    end: InMemoryTransport
    peer: SecureTransport
    peer_end: InMemoryTransport
    corpus: Corpus
    tally: Tally
    decode_check: Callable[[bytes], None]

    def feed(self, hostile: Iterable[tuple[str, bytes]], source: Callable[[], tuple] | None = None) -> None:
        """Give the side the hostile datagrams one at a time, each from corpus.source() (or source()):
        nothing may come out of it. What it sends in answer to one (a handshake reply to a replayed
        handshake, say) reaches its real peer when addressed there, as the network would take it: nothing
        may come out of the peer either."""
        tally, source = self.tally, source or self.corpus.source
        for kind, data in hostile:
            tally.hostile[kind] += 1
            self.decode_check(data)
            unroutable = self.end.datagrams_unroutable
            self.end.inject(data, source())
            try:
                if self.side.recv(0.0) is not None:
                    tally.hostile_accepted += 1
                tally.replies_to_others += self.end.datagrams_unroutable - unroutable
                while self.peer.recv(0.0) is not None:
                    tally.hostile_accepted += 1
            except Exception as exc:  # counted, and the test shows the first
                tally.exceptions.append((kind, data.hex(), repr(exc)))

    def real(self, plain: bytes) -> None:
        """The peer sends plain: its sealed frame is attacked (mutations first), then delivered."""
        tally = self.tally
        self.peer.send(plain)
        queued = take_queued(self.end)
        self.corpus.peer_own.extend(data for data, _ in queued)
        for data, source in queued[:-1]:  # anything the peer sent first (a rekey) goes as it would
            self.end.inject(data, source)
            self.side.recv(0.0)
        tally.real_sent += 1
        if not queued:
            return
        fresh, source = queued[-1]
        self.feed(self.corpus.hostile(fresh, HOSTILE_PER_STEP))
        self.end.inject(fresh, source)
        try:
            while (out := self.side.recv(0.0)) is not None:
                if out == plain:
                    tally.real_accepted += 1
                else:
                    tally.hostile_accepted += 1  # a plaintext the peer did not send now
        except Exception as exc:
            tally.exceptions.append(("real", fresh.hex(), repr(exc)))
        self.corpus.delivered.append(fresh)
        while self.peer.recv(0.0) is not None:  # whatever the side answered (its part of a rekey)
            tally.hostile_accepted += 1  # the real frames here carry no message back


def insecure_decode_check(counter: collections.Counter) -> Callable[[bytes], None]:
    """Return a check that messages.decode raises only LinkError on a datagram (it may also decode)."""

    def check(data: bytes) -> None:
        try:
            messages.decode(data)
            counter["decoded"] += 1
        except LinkError:
            counter["link_error"] += 1
        except Exception as exc:
            counter["other"] += 1
            counter.setdefault("first_other", f"{type(exc).__name__}: {exc} on {data.hex()}")  # type: ignore[arg-type]

    return check


@pytest.mark.slow  # some 15 s here: 10⁵ datagrams through Python, under tracemalloc
def test_hostile_datagrams_are_all_dropped_at_both_sockets_and_the_real_frames_get_through(caplog):
    # The audit lines (one per new source, rate-limited) are the transport's; kept here they would be
    # memory this test counts.
    caplog.set_level(logging.ERROR, logger="dualtwin.link")
    rng = random.Random(SEED)
    clock = SimulatedClock()
    key = generate_key()
    old_session = capture_session(key, clock, OLD_SESSION_FRAMES)  # the same key, an earlier session
    foreign = capture_session(generate_key(), clock, OLD_SESSION_FRAMES)  # another key: the layout only
    link = Link.open(key, clock)
    operator_address, remote_address = link.operator_end.address, link.remote_end.address
    decoded: collections.Counter = collections.Counter()
    check = insecure_decode_check(decoded)
    at_remote = Receiver(
        link.remote,
        link.remote_end,
        link.operator,
        link.operator_end,
        Corpus(random.Random(rng.random()), operator_address, foreign, old_session),
        Tally(),
        check,
    )
    at_operator = Receiver(
        link.operator,
        link.operator_end,
        link.remote,
        link.remote_end,
        Corpus(random.Random(rng.random()), remote_address, foreign, old_session),
        Tally(),
        check,
    )
    # What one side sends, the other reflects back at it.
    at_remote.corpus.own, at_operator.corpus.own = at_operator.corpus.peer_own, at_remote.corpus.peer_own

    tracemalloc.start()
    start_bytes, _ = tracemalloc.get_traced_memory()

    # Before any session: the whole earlier session is replayed into the new responder, in order, from
    # the operator's address; then a flood; then the real operator connects through it.
    at_remote.feed((("replayed_old_session", data) for data in old_session), lambda: operator_address)
    for _ in range(PRE_SESSION_FLOOD // HOSTILE_PER_STEP):
        at_remote.feed(at_remote.corpus.hostile(None, HOSTILE_PER_STEP))
        clock.advance(STEP_S)
    # The handshake's datagrams join the reflection rings: an Init sent back to the operator, say.
    link.connect(
        lambda data, end: (at_remote if end is link.remote_end else at_operator).corpus.peer_own.append(data)
    )
    assert link.remote.peer_address == operator_address

    for step in range(1, STEPS + 1):
        at_remote.real(pose_plaintext(step))  # operator → remote, attacked at the remote's socket
        at_operator.real(state_plaintext(step))  # remote → operator, attacked at the operator's
        clock.advance(STEP_S)
        if step == STEPS // 2:  # every table is full by now: the second half must not add to them
            half_bytes, _ = tracemalloc.get_traced_memory()

    end_bytes, peak_bytes = tracemalloc.get_traced_memory()
    tracemalloc.stop()

    remote_tally, operator_tally = at_remote.tally, at_operator.tally
    hostile_total = sum(remote_tally.hostile.values()) + sum(operator_tally.hostile.values())
    print(
        f"\nhostile datagrams: {hostile_total} (remote {dict(remote_tally.hostile)}, "
        f"operator {dict(operator_tally.hostile)})\n"
        f"real accepted: remote {remote_tally.real_accepted}/{remote_tally.real_sent}, "
        f"operator {operator_tally.real_accepted}/{operator_tally.real_sent}\n"
        f"memory: peak +{(peak_bytes - start_bytes) / 1024:.0f} KiB, "
        f"retained +{(end_bytes - start_bytes) / 1024:.0f} KiB, "
        f"of which in the second half +{(end_bytes - half_bytes) / 1024:.0f} KiB\n"
        f"replies to others: remote {remote_tally.replies_to_others}, "
        f"operator {operator_tally.replies_to_others}\n"
        f"remote counters {link.remote.counters}\noperator counters {link.operator.counters}\n"
        f"insecure decode {dict(decoded)}"
    )
    assert hostile_total >= 100_000
    for tally in (remote_tally, operator_tally):
        assert tally.exceptions == [], f"{len(tally.exceptions)} exceptions, the first: {tally.exceptions[0]}"
        assert tally.hostile_accepted == 0
        assert tally.real_accepted >= MIN_REAL_ACCEPTED * tally.real_sent
        for kind in (
            "mutated",
            "bitflip",
            "truncated",
            "forged",
            "foreign",
            "replayed",
            "reflected",
            "random",
        ):
            assert tally.hostile[kind] > 1000, kind
    assert link.remote.peer_address == operator_address  # the flood never moved the responder's peer
    assert peak_bytes - start_bytes < MEMORY_PEAK_BOUND_BYTES
    assert end_bytes - start_bytes < MEMORY_RETAINED_BOUND_BYTES
    assert end_bytes - half_bytes < MEMORY_GROWTH_BOUND_BYTES
    assert decoded["other"] == 0, decoded.get("first_other")


PLAIN_MESSAGES = (
    PoseFrame(seq=7, send_time_us=123, position_m=(0.3, 0.0, 0.2), deadman_held=True),
    RobotState(seq=0xFFFF_FFFF, send_time_us=2**63, joint_positions_rad=(0.1,) * 6),
    Heartbeat(
        seq=1, send_time_us=1, role=Role.OPERATOR, origin_time_us=5, receive_time_us=3, has_estimate=True
    ),
    messages.ObjectUpdate(
        object_id=1, class_id=2, confidence=0.5, position_m=(0.1, 0.2, 0.3), size_m=(0.01,) * 3
    ),
    messages.PoseKeepalive(seq=8, send_time_us=124, based_on_seq=7, deadman_held=True),
)


@pytest.mark.parametrize("message", PLAIN_MESSAGES, ids=lambda m: type(m).__name__)
def test_decode_raises_only_link_error_on_mutations_of_every_plain_message(message):
    counter = collections.Counter()
    check = insecure_decode_check(counter)
    frame = encode(message)
    rng = random.Random(SEED)
    for mutated in systematic_mutations(frame):
        check(mutated)
    for _ in range(5000):
        flipped = bytearray(frame)
        for bit in rng.sample(range(8 * len(frame)), rng.randint(1, 8)):
            flipped[bit // 8] ^= 1 << (bit % 8)
        check(bytes(flipped))
        check(frame[: rng.randrange(len(frame))])
        # The header intact, a random body of a random length: decode goes as far as the body.
        check(frame[: messages.HEADER_BYTES] + rng.randbytes(rng.randrange(64)))
    assert counter["other"] == 0, counter.get("first_other")
    assert counter["link_error"] > 0


def test_systematic_mutations_cover_the_counter_extremes_and_every_byte():
    frame = bytes(range(1, 40))
    mutations = set(systematic_mutations(frame))
    assert frame not in mutations
    assert frame[:4] + b"\xff\xff\xff\xff" + frame[8:] in mutations
    assert all(frame[:i] + bytes([frame[i] ^ 0xFF]) + frame[i + 1 :] in mutations for i in range(len(frame)))
    assert all(bytes([b]) + frame[1:] in mutations for b in range(256) if b != frame[0])
