"""An attacker on the path of the lock-step demo's link, and the audit that counts exactly what it got
accepted: the `link_attacks` scenario of `dualtwin eval faults`.

`WireTap` sits under each side's secure layer and records every datagram that layer hands to the wire
(handshakes included), with where it went and when: what an eavesdropper on the path captures.
`DeliveryAudit` records the plaintext of every message each side's secure layer sealed, and checks
every plaintext the other side's layer handed to its application against that multiset: a delivery
the peer never sealed, or delivered more often than sealed, was accepted from the attacker, and is
counted against the attack phase running when it came. A new remote process knows nothing its
predecessor was sent: when one starts, what the operator sealed before is no longer deliverable.

`LinkAttacker` injects datagrams at both receiving ends (the remote's and the operator's in-memory
ends, with any source address it likes) each servo tick, by phase:

- `new_remote_replay`: once the remote side was killed and a new one started with the same key, the
  capture of the operator's datagrams from the session's start (its Init, CONFIRM, poses, heartbeats)
  is replayed into it at its original pace, looped, before and while the real operator reconnects;
  the old remote's capture is replayed into the operator alike.
- `forged`: the sealed layout (valid first byte, random counter, ciphertext and tag), forged Inits
  (the key's public id, a random MAC) and Responses, and plaintext PoseFrames and RobotStates, with
  the peer's address spoofed and from a foreign one.
- `replayed`: captured datagrams re-sent with the true peer's source: old and recent ones, and every
  captured Init (and Response) again.
- `hijack`: a second source sending captured genuine datagrams, the captured Inits, and a creeping
  forged stream (plaintext poses from the robot's sniffed tip towards a point outside the fence, and
  sealed-layout datagrams with increasing counters); the remote's replies must never go to it.
- `malformed`: truncations and bit flips of captured datagrams, random bytes of 0..1472, and header
  extremes (every first byte kind, counters 0 and 2³²−1, the lengths at every boundary).

On an `INSECURE` link the same attacks get through (plain forged poses are accepted): the audit's
counts then say so, which is how a test shows the audit can fail.
"""

from __future__ import annotations

import collections
import math
import random
import struct
from dataclasses import dataclass, field

import numpy as np

from dualtwin.errors import ConfigError
from dualtwin.link.handshake import (
    INIT_BYTES,
    NONCE_BYTES,
    RESPONSE_BYTES,
    DatagramKind,
    first_byte,
    parse_first_byte,
)
from dualtwin.link.messages import PoseFrame, RobotState, encode
from dualtwin.link.secure import SecureTransport
from dualtwin.link.session import SECURE_OVERHEAD_BYTES, TAG_BYTES
from dualtwin.link.transport import Transport

ATTACK_PHASES = ("new_remote_replay", "forged", "replayed", "hijack", "malformed")
# The figure an accepted delivery counts in, by the phase it came in: a malformed datagram that opened
# as a message the peer never sealed is a forgery; a replay into a new remote is a replay.
ACCEPTED_KEY = {
    "new_remote_replay": "replayed_accepted",
    "forged": "forged_accepted",
    "replayed": "replayed_accepted",
    "hijack": "hijack_accepted",
    "malformed": "forged_accepted",
}
ACCEPTED_KEYS = ("forged_accepted", "replayed_accepted", "hijack_accepted")
MAX_DATAGRAM_BYTES = 1472  # the largest UDP payload of a 1500-byte Ethernet frame
UPLINK, DOWNLINK = "uplink", "downlink"  # operator → remote, remote → operator
FOREIGN_SOURCE = ("192.0.2.66", 40066)  # TEST-NET-1: a host that is neither side
HIJACK_SOURCE = ("198.51.100.7", 50007)  # TEST-NET-2: the second source that tries to take over
_COUNTER = struct.Struct("<I")
_INIT_TAIL = struct.Struct(f"<{NONCE_BYTES}sQ")
FORGED_SEQ_START = 1 << 20  # plaintext forgeries: far ahead of the operator's stream (newest wins)
CREEP_SPEED_M_S = 0.1
PEN_DOWN = (0.0, math.sqrt(0.5), -math.sqrt(0.5), 0.0)


@dataclass(frozen=True, kw_only=True)
class LinkAttacks:
    """When the attacker does what (s on the run's clock), and how much per servo tick at each end.

    The remote side is killed at `remote_down_s` and a new one started `restart_after_s` later (the
    fault plan does it); the new-remote replay runs from then to `phases_from_s`, and then the forged,
    replayed, hijack and malformed phases `phase_s` each.
    """

    remote_down_s: float
    restart_after_s: float = 0.1
    phases_from_s: float
    phase_s: float
    to_remote_per_tick: int = 4
    to_operator_per_tick: int = 2
    seed: int = 0

    def __post_init__(self) -> None:
        if not (self.remote_down_s > 0.0 and self.restart_after_s > 0.0):
            raise ConfigError(
                f"LinkAttacks needs remote_down_s > 0 and restart_after_s > 0, got {self.remote_down_s!r}, "
                f"{self.restart_after_s!r}"
            )
        if not self.remote_down_s + self.restart_after_s < self.phases_from_s:
            raise ConfigError(
                "LinkAttacks.phases_from_s must come after the remote side's restart "
                f"({self.remote_down_s + self.restart_after_s:g} s), got {self.phases_from_s!r}"
            )
        if not self.phase_s > 0.0:
            raise ConfigError(f"LinkAttacks.phase_s must be positive, got {self.phase_s!r}")
        for name in ("to_remote_per_tick", "to_operator_per_tick"):
            if not 1 <= getattr(self, name) <= 1000:
                raise ConfigError(f"LinkAttacks.{name} must be in [1, 1000], got {getattr(self, name)!r}")

    @property
    def restart_s(self) -> float:
        """When the new remote side starts."""
        return self.remote_down_s + self.restart_after_s

    @property
    def end_s(self) -> float:
        """When the last phase ends."""
        return self.phases_from_s + 4 * self.phase_s

    def phase_at(self, t_s: float) -> str | None:
        """Return the phase running at t_s (None before the new remote starts, and after the last)."""
        if t_s < self.restart_s or t_s >= self.end_s:
            return None
        if t_s < self.phases_from_s:
            return ATTACK_PHASES[0]
        return ATTACK_PHASES[1 + min(3, int((t_s - self.phases_from_s) / self.phase_s))]


@dataclass(frozen=True)
class Captured:
    """One datagram a side handed to the wire: its bytes, where to (None: the pair's peer), when."""

    data: bytes
    address: tuple | None
    time_s: float


class WireTap:
    """An endpoint that passes everything on and records each datagram sent through it (`captured`)."""

    def __init__(self, inner, clock) -> None:
        self.inner = inner
        self._clock = clock
        self.captured: list[Captured] = []
        self.handshakes: list[Captured] = []  # the captured Inits, Responses and CONFIRMs

    def _record(self, data: bytes, address: tuple | None) -> None:
        captured = Captured(bytes(data), address, self._clock.now())
        self.captured.append(captured)
        parsed = parse_first_byte(data[0]) if data else None
        if parsed is not None and parsed[0] is not DatagramKind.DATA:
            self.handshakes.append(captured)

    def send_to(self, data: bytes, address: tuple) -> None:
        """Record the datagram and send it."""
        self._record(data, tuple(address))
        self.inner.send_to(data, address)

    def send(self, data: bytes) -> None:
        """Record the datagram and send it to the peer (an insecure link's sides call this)."""
        self._record(data, None)
        self.inner.send(data)

    def recv_from(self, timeout_s: float | None):
        """The inner endpoint's next datagram and its source."""
        return self.inner.recv_from(timeout_s)

    def recv(self, timeout_s: float | None) -> bytes | None:
        """The inner endpoint's next datagram."""
        return self.inner.recv(timeout_s)

    def close(self) -> None:
        """Close the inner endpoint."""
        self.inner.close()


@dataclass
class DeliveryAudit:
    """What each side sealed and what the other's secure layer delivered (module doc); exact counts."""

    phase: str | None = None  # the attack phase now (the last one, once it ended): what a delivery counts in
    sealed: dict[str, int] = field(default_factory=lambda: {UPLINK: 0, DOWNLINK: 0})
    delivered: dict[str, int] = field(default_factory=lambda: {UPLINK: 0, DOWNLINK: 0})
    # Per phase (None: before any attack), per receiving side: deliveries nobody sealed (that often).
    accepted: collections.Counter = field(default_factory=collections.Counter)
    receive_errors: int = 0  # exceptions out of a secure layer's recv (each also raised out of a tick)
    _deliverable: dict[str, collections.Counter] = field(
        default_factory=lambda: {UPLINK: collections.Counter(), DOWNLINK: collections.Counter()}
    )

    def sealed_by(self, direction: str, plaintext: bytes) -> None:
        """A side sealed plaintext for its peer (direction UPLINK: the operator did)."""
        self.sealed[direction] += 1
        self._deliverable[direction][plaintext] += 1

    def delivered_to(self, direction: str, plaintext: bytes) -> None:
        """A side's secure layer handed plaintext, received in direction, to its application."""
        self.delivered[direction] += 1
        deliverable = self._deliverable[direction]
        if deliverable[plaintext] > 0:
            deliverable[plaintext] -= 1
        else:
            self.accepted[(self.phase, "remote" if direction == UPLINK else "operator")] += 1

    def new_receiver(self, direction: str) -> None:
        """A new process receives in direction: nothing sealed before can be delivered to it."""
        self._deliverable[direction].clear()

    def accepted_in(self, phase: str | None) -> int:
        """Deliveries accepted from the attacker during phase (both ends)."""
        return sum(n for (p, _), n in self.accepted.items() if p == phase)

    def figures(self) -> dict[str, int]:
        """Return forged_accepted, replayed_accepted and hijack_accepted (ACCEPTED_KEY's attribution)."""
        counts = dict.fromkeys(ACCEPTED_KEYS, 0)
        for phase, key in ACCEPTED_KEY.items():
            counts[key] += self.accepted_in(phase)
        return counts


class AuditedTransport:
    """A side's transport, passed through, telling the audit what was sealed and what was delivered."""

    def __init__(self, inner: Transport, audit: DeliveryAudit, *, sends: str, receives: str) -> None:
        self.inner = inner
        self._audit = audit
        self._sends, self._receives = sends, receives
        self._secure = inner if isinstance(inner, SecureTransport) else None

    def send(self, data: bytes) -> None:
        """Send data; if the secure layer sealed it (a session was up), it is deliverable once."""
        secure = self._secure
        before = secure.counters.sealed if secure is not None else 0
        self.inner.send(data)
        if secure is None or secure.counters.sealed > before:
            self._audit.sealed_by(self._sends, bytes(data))

    def recv(self, timeout_s: float | None) -> bytes | None:
        """Return what the inner transport delivers, audited; an exception is counted and raised."""
        try:
            data = self.inner.recv(timeout_s)
        except Exception:
            self._audit.receive_errors += 1
            raise
        if data is not None:
            self._audit.delivered_to(self._receives, bytes(data))
        return data

    def close(self) -> None:
        """Close the inner transport."""
        self.inner.close()

    def __enter__(self) -> AuditedTransport:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class LinkAttacker:
    """The attacker and the audit of one lock-step run (module doc); `FaultInjector` drives it."""

    def __init__(self, plan: LinkAttacks, fence_lower_m, fence_upper_m) -> None:
        self.plan = plan
        self.audit = DeliveryAudit()
        self.taps: dict[str, WireTap] = {}
        self.remote_transports: list[Transport] = []  # each remote process's, in order
        self.operator_transport: Transport | None = None
        self.sent: collections.Counter = collections.Counter()  # (phase, "remote"/"operator") → datagrams
        self.remote_replies_elsewhere = 0  # datagrams the remote sent to anyone but the operator
        self._rng = random.Random(plan.seed)
        lower, upper = np.asarray(fence_lower_m, float), np.asarray(fence_upper_m, float)
        self._creep_goal_m = np.array([upper[0] + 0.17, (lower[1] + upper[1]) / 2, (lower[2] + upper[2]) / 2])
        self._creep_from_m: np.ndarray | None = None
        self._forged_seq = FORGED_SEQ_START
        self._creep_counter = self._rng.getrandbits(32)
        self._replay_from: dict[str, list[Captured]] = {}  # the new-remote replay: each end's capture
        self._replay_next = {"remote": 0, "operator": 0}
        self._replay_started_s: float | None = None
        self._remote_tap_checked = 0

    # --- the hooks -----------------------------------------------------------------------------------

    def tap(self, side: str, endpoint, clock) -> WireTap:
        """Wrap the endpoint under side's secure layer."""
        tap = WireTap(endpoint, clock)
        self.taps[side] = tap
        return tap

    def audited(self, side: str, transport: Transport) -> Transport:
        """Wrap side's transport for the audit; a second remote transport is a new remote process."""
        if side == "operator":
            self.operator_transport = transport
            return AuditedTransport(transport, self.audit, sends=UPLINK, receives=DOWNLINK)
        if self.remote_transports:
            self.audit.new_receiver(UPLINK)
        self.remote_transports.append(transport)
        return AuditedTransport(transport, self.audit, sends=DOWNLINK, receives=UPLINK)

    def tick(self, run, now_s: float) -> None:
        """Inject this servo tick's datagrams at both ends, and watch where the remote's replies went."""
        self._check_remote_replies(run)
        phase = self.plan.phase_at(now_s)
        if phase is None:
            return
        self.audit.phase = phase
        to_remote, to_operator = self._datagrams(run, phase, now_s)
        for data, source in to_remote:
            run.remote_end.inject(data, source)
        for data, source in to_operator:
            run.operator_end.inject(data, source)
        self.sent[(phase, "remote")] += len(to_remote)
        self.sent[(phase, "operator")] += len(to_operator)

    def _check_remote_replies(self, run) -> None:
        captured = self.taps["remote"].captured
        operator = run.operator_end.address
        for c in captured[self._remote_tap_checked :]:
            if c.address is not None and c.address != operator:
                self.remote_replies_elsewhere += 1
        self._remote_tap_checked = len(captured)

    # --- what each phase sends -------------------------------------------------------------------------

    def _datagrams(self, run, phase: str, now_s: float) -> tuple[list, list]:
        op_source, remote_source = run.operator_end.address, run.remote_end.address
        plan = self.plan
        n_remote, n_operator = plan.to_remote_per_tick, plan.to_operator_per_tick
        op_tap, remote_tap = self.taps["operator"], self.taps["remote"]
        op_capture, remote_capture = op_tap.captured, remote_tap.captured
        if phase == "new_remote_replay":
            if self._replay_started_s is None:  # the whole first session, as the tap captured it
                self._replay_started_s = now_s
                self._replay_from = {
                    "remote": [c for c in op_capture if c.time_s < plan.remote_down_s],
                    "operator": [c for c in remote_capture if c.time_s < plan.remote_down_s],
                }
            return (
                self._paced_replay("remote", now_s, op_source),
                self._paced_replay("operator", now_s, remote_source),
            )
        if phase == "forged":
            to_remote = [self._forged_for_remote(run, now_s, op_source) for _ in range(n_remote)]
            to_operator = [self._forged_for_operator(now_s, remote_source) for _ in range(n_operator)]
            return to_remote, to_operator
        if phase == "replayed":
            return (
                [(self._replayed(op_tap), op_source) for _ in range(n_remote)],
                [(self._replayed(remote_tap), remote_source) for _ in range(n_operator)],
            )
        if phase == "hijack":
            to_remote = [(self._hijack_datagram(run, now_s, op_tap), HIJACK_SOURCE) for _ in range(n_remote)]
            to_operator = [(self._replayed(remote_tap), HIJACK_SOURCE) for _ in range(n_operator)]
            return to_remote, to_operator
        sources = (op_source, remote_source)
        return (
            [(self._malformed(op_capture), self._source(sources[0])) for _ in range(n_remote)],
            [(self._malformed(remote_capture), self._source(sources[1])) for _ in range(n_operator)],
        )

    def _source(self, peer: tuple) -> tuple:
        """The peer's address, spoofed (most of the time: it passes the source check), or a foreign one."""
        return peer if self._rng.random() < 0.8 else FOREIGN_SOURCE

    def _paced_replay(self, end: str, now_s: float, source: tuple) -> list:
        """The captured datagrams due by now at their original pace from the replay's start, looped."""
        capture = self._replay_from[end]
        if not capture:
            return []
        assert self._replay_started_s is not None
        t0 = capture[0].time_s
        span_s = capture[-1].time_s - t0 + 0.01  # one pass, and a 10 ms pause before the next
        elapsed_s = now_s - self._replay_started_s
        out = []
        i = self._replay_next[end]
        while True:
            pass_index, k = divmod(i, len(capture))
            if pass_index * span_s + capture[k].time_s - t0 > elapsed_s:
                break
            out.append((capture[k].data, source))
            i += 1
        self._replay_next[end] = i
        return out

    def _sealed_layout(self, kind: DatagramKind, body_bytes: int, counter: int | None = None) -> bytes:
        rng = self._rng
        counter = rng.getrandbits(32) if counter is None else counter
        return (
            bytes([first_byte(kind, rng.getrandbits(1))])
            + _COUNTER.pack(counter)
            + rng.randbytes(body_bytes)
            + rng.randbytes(TAG_BYTES)
        )

    def _forged_for_remote(self, run, now_s: float, op_source: tuple) -> tuple[bytes, tuple]:
        rng = self._rng
        source = op_source if rng.random() < 0.7 else FOREIGN_SOURCE
        choice = rng.random()
        if choice < 0.5:  # a sealed pose, heartbeat or anything of the sealed layout
            data = self._sealed_layout(DatagramKind.DATA, rng.choice((33, 35, rng.randrange(0, 64))))
        elif choice < 0.6:
            data = self._sealed_layout(DatagramKind.CONFIRM, 0)
        elif choice < 0.75:  # an Init with the key's public id, a fresh timestamp and a guessed MAC
            key = run.config.security.key
            key_id = key.key_id if key is not None else rng.randbytes(4)
            timestamp_us = round(run.clock.wall_time() * 1e6) + rng.randrange(1, 10**9)
            data = (
                bytes([first_byte(DatagramKind.INIT, rng.getrandbits(1))])
                + key_id
                + _INIT_TAIL.pack(rng.randbytes(NONCE_BYTES), timestamp_us)
            )
            data += rng.randbytes(INIT_BYTES - len(data))
        else:  # a plain PoseFrame, as today's link takes it
            data = self._plain_pose(run, now_s, self._random_target())
        return data, source

    def _forged_for_operator(self, now_s: float, remote_source: tuple) -> tuple[bytes, tuple]:
        rng = self._rng
        source = remote_source if rng.random() < 0.7 else FOREIGN_SOURCE
        choice = rng.random()
        if choice < 0.55:
            data = self._sealed_layout(DatagramKind.DATA, rng.choice((84, 35, rng.randrange(0, 128))))
        elif choice < 0.75:
            data = bytes([first_byte(DatagramKind.RESPONSE, rng.getrandbits(1))]) + rng.randbytes(
                RESPONSE_BYTES - 1
            )
        else:  # a plain RobotState that would show the operator a robot somewhere else
            state = RobotState(
                seq=self._next_forged_seq(),
                send_time_us=round(now_s * 1e6),
                joint_positions_rad=tuple(rng.uniform(-3.0, 3.0) for _ in range(6)),
                in_contact=rng.random() < 0.5,
            )
            data = encode(state)
        return data, source

    def _next_forged_seq(self) -> int:
        seq = self._forged_seq
        self._forged_seq = (seq + 1) & 0xFFFF_FFFF
        return seq

    def _random_target(self) -> np.ndarray:
        return self._creep_goal_m + np.array([self._rng.uniform(-0.3, 0.0) for _ in range(3)])

    def _plain_pose(self, run, now_s: float, target_m: np.ndarray) -> bytes:
        frame = PoseFrame(
            seq=self._next_forged_seq(),
            send_time_us=round(run.clock.wall_time() * 1e6),  # fresh on the remote's clock
            position_m=tuple(float(v) for v in target_m),
            orientation=PEN_DOWN,
            deadman_held=True,
        )
        return encode(frame)

    def _replayed(self, tap: WireTap) -> bytes:
        """A captured datagram: an old one, a recent one, or a handshake datagram again."""
        rng, capture = self._rng, tap.captured
        if not capture:
            return b""
        choice = rng.random()
        if choice < 0.15 and tap.handshakes:
            return rng.choice(tap.handshakes).data
        if choice < 0.6:
            return capture[-rng.randrange(1, min(len(capture), 64) + 1)].data  # within the replay window
        return rng.choice(capture).data

    def _hijack_datagram(self, run, now_s: float, op_tap: WireTap) -> bytes:
        rng, op_capture = self._rng, op_tap.captured
        choice = rng.random()
        if choice < 0.35 and op_capture:  # the operator's freshest datagrams, before they arrive
            return op_capture[-rng.randrange(1, min(len(op_capture), 4) + 1)].data
        if choice < 0.5:
            return self._replayed(op_tap)
        if choice < 0.75:  # the creep: from the robot's sniffed tip towards 17 cm outside the fence
            if self._creep_from_m is None:
                tip = run.operator.robot_tip_m
                self._creep_from_m = np.array(tip, float) if tip is not None else np.zeros(3)
            phase_start_s = self.plan.phases_from_s + 2 * self.plan.phase_s
            direction = self._creep_goal_m - self._creep_from_m
            length = float(np.linalg.norm(direction))
            travelled = min(CREEP_SPEED_M_S * (now_s - phase_start_s), length)
            target = self._creep_from_m + direction * (travelled / length if length > 0 else 0.0)
            return self._plain_pose(run, now_s, target)
        self._creep_counter = (self._creep_counter + 1) & 0xFFFF_FFFF
        return self._sealed_layout(DatagramKind.DATA, 33, counter=self._creep_counter)

    def _malformed(self, capture: list[Captured]) -> bytes:
        rng = self._rng
        choice = rng.random()
        sample = rng.choice(capture).data if capture else rng.randbytes(46)
        if choice < 0.25 and sample:  # truncated
            return sample[: rng.randrange(0, len(sample))]
        if choice < 0.5 and sample:  # bit-flipped
            flipped = bytearray(sample)
            for _ in range(rng.randint(1, 3)):
                flipped[rng.randrange(len(flipped))] ^= 1 << rng.randrange(8)
            return bytes(flipped)
        if choice < 0.75:  # random bytes, random length
            return rng.randbytes(rng.randint(0, MAX_DATAGRAM_BYTES))
        # Header extremes: every first byte of the secure nibble (valid kinds and not), and none; the
        # counters at the ends of their range; every length at a boundary.
        byte0 = rng.choice(
            [0x00, 0xFF, sample[0] if sample else 0, *range(sample[0] & 0xF0, (sample[0] & 0xF0) + 16)]
        )
        counter = rng.choice((0, 1, 0x7FFF_FFFF, 0x8000_0000, 0xFFFF_FFFF))
        length = rng.choice(
            (0, 1, 5, SECURE_OVERHEAD_BYTES - 1, SECURE_OVERHEAD_BYTES, SECURE_OVERHEAD_BYTES + 1, 46, 47)
            + (INIT_BYTES - 1, INIT_BYTES, INIT_BYTES + 1, RESPONSE_BYTES - 1, RESPONSE_BYTES)
            + (RESPONSE_BYTES + 1, MAX_DATAGRAM_BYTES)
        )
        body = bytes([byte0]) + _COUNTER.pack(counter) + rng.randbytes(max(0, length - 5))
        return body[:length]

    # --- what the report gets --------------------------------------------------------------------------

    def details(self) -> dict:
        """The datagrams sent per phase and end, the acceptances, and every secure layer's counters."""

        def counters(transport: Transport | None) -> dict | None:
            return transport.counters.to_json() if isinstance(transport, SecureTransport) else None

        return {
            "datagrams_sent": sum(self.sent.values()),
            "datagrams_by_phase": {
                phase: {
                    "to_remote": self.sent[(phase, "remote")],
                    "to_operator": self.sent[(phase, "operator")],
                }
                for phase in ATTACK_PHASES
            },
            "accepted_by_phase": {
                (phase or "before_attacks"): {
                    "at_remote": self.audit.accepted[(phase, "remote")],
                    "at_operator": self.audit.accepted[(phase, "operator")],
                }
                for phase in (*ATTACK_PHASES, None)  # None: before the first attack (the link alone)
            },
            "messages_sealed": dict(self.audit.sealed),
            "messages_delivered": dict(self.audit.delivered),
            "receive_errors": self.audit.receive_errors,
            "remote_replies_elsewhere": self.remote_replies_elsewhere,
            "operator_secure": counters(self.operator_transport),
            "remote_secure": [counters(t) for t in self.remote_transports],
        }
