"""The secure link's wire: the first byte every datagram starts with, the one-round-trip handshake from
a pre-shared key (Init, Response), and the per-session keys it derives.

First byte of every secure datagram:

    bits 7-4  LINK_MAGIC (0xA): never a plain message's version nibble (messages.WIRE_VERSION), so a
              receiver tells a peer in --insecure mode from a sealed one, and says so
    bits 3-1  DatagramKind
    bit 0     key phase: which session's keys sealed it (it flips at every rekey)

Init, initiator → responder, 45 bytes:

    0       first byte (kind INIT, the phase of the session it opens)
    1-4     key id (the public fingerprint of the initiator's key: operator or observer)
    5-20    initiator nonce (16 random bytes)
    21-28   initiator timestamp, u64 µs of its wall clock, strictly increasing per initiator
    29-44   MAC: HMAC-SHA256(handshake key, bytes 0-28), first 16 bytes

Response, responder → initiator, 49 bytes:

    0       first byte (kind RESPONSE, the Init's phase)
    1-16    responder nonce (16 random bytes)
    17-24   u64 µs of the responder's wall clock when the Init arrived (NTP's t2)
    25-32   u64 µs of the responder's wall clock when it sent the Response (NTP's t3)
    33-48   MAC: HMAC-SHA256(handshake key, the whole Init ‖ bytes 0-32), first 16 bytes

The handshake key is HKDF-SHA256(pre-shared secret, info "dualtwin handshake v1"); the session keys are
HKDF-SHA256(pre-shared secret, salt = initiator nonce ‖ responder nonce, info with the key id), 128
bytes: encryption and MAC keys of each direction apart, so a datagram reflected back to its sender
fails its tag. Fresh nonces on both sides make every session's keys new: a capture of a whole session
replays into nothing, because the responder answers a replayed Init with a nonce of its own.

The initiator's timestamps need no synchronised clocks: the responder only compares an initiator's
Init with the newest it accepted from that key (WireGuard's TAI64N rule), so a replayed Init is refused.
The Response's two timestamps and the initiator's own send and receive times are the four of NTP: the
initiator gets a first clock-offset and RTT sample from the handshake (`HandshakeTiming`).
"""

from __future__ import annotations

import enum
import hmac
import struct
from dataclasses import dataclass

from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

from dualtwin.link.keys import KEY_BYTES, KEY_ID_BYTES, LinkKey
from dualtwin.link.messages import SECURE_LINK_NIBBLE

LINK_MAGIC = SECURE_LINK_NIBBLE
"""The high nibble of every secure datagram's first byte."""
NONCE_BYTES = 16
HANDSHAKE_MAC_BYTES = 16
"""A handshake MAC is never on the fast path, so it can afford 128 bits."""

_INIT_BODY = struct.Struct(f"<B{KEY_ID_BYTES}s{NONCE_BYTES}sQ")
_RESPONSE_BODY = struct.Struct(f"<B{NONCE_BYTES}sQQ")
INIT_BYTES = _INIT_BODY.size + HANDSHAKE_MAC_BYTES
"""45."""
RESPONSE_BYTES = _RESPONSE_BODY.size + HANDSHAKE_MAC_BYTES
"""49."""

_HANDSHAKE_LABEL = b"dualtwin handshake v1"
_SESSION_LABEL = b"dualtwin session v1 "


class DatagramKind(enum.IntEnum):
    """Bits 3-1 of a secure datagram's first byte."""

    DATA = 0
    """A sealed application message."""
    CONFIRM = 1
    """A sealed empty message the initiator sends when its session is up: key confirmation."""
    INIT = 2
    RESPONSE = 3


def first_byte(kind: DatagramKind, phase: int) -> int:
    """Return the first byte of a secure datagram of kind, sealed under key phase phase (0 or 1)."""
    return LINK_MAGIC << 4 | int(kind) << 1 | (phase & 1)


def parse_first_byte(byte: int) -> tuple[DatagramKind, int] | None:
    """Return (kind, phase) of a secure datagram's first byte, or None if it is none."""
    if byte >> 4 != LINK_MAGIC:
        return None
    kind = (byte >> 1) & 0x7
    if kind > DatagramKind.RESPONSE:
        return None
    return DatagramKind(kind), byte & 1


def handshake_key(key: LinkKey) -> bytes:
    """Return the key that MACs the handshakes made with key."""
    return HKDF(algorithm=hashes.SHA256(), length=KEY_BYTES, salt=None, info=_HANDSHAKE_LABEL).derive(
        key.secret
    )


def _mac(key: bytes, data: bytes) -> bytes:
    return hmac.digest(key, data, "sha256")[:HANDSHAKE_MAC_BYTES]


@dataclass(frozen=True, kw_only=True)
class Init:
    """An initiator's handshake message (its fields, once its MAC verified)."""

    phase: int
    key_id: bytes
    nonce: bytes
    timestamp_us: int


def encode_init(init: Init, hs_key: bytes) -> bytes:
    """Return the Init datagram, MACed under hs_key."""
    body = _INIT_BODY.pack(
        first_byte(DatagramKind.INIT, init.phase), init.key_id, init.nonce, init.timestamp_us
    )
    return body + _mac(hs_key, body)


def init_key_id(data: bytes) -> bytes | None:
    """Return the key id an Init claims (unauthenticated: only for choosing which key to verify with)."""
    if len(data) != INIT_BYTES:
        return None
    return bytes(data[1 : 1 + KEY_ID_BYTES])


def init_timestamp_us(data: bytes) -> int | None:
    """Return the timestamp an Init claims (unauthenticated: only for refusing a replay before any work)."""
    if len(data) != INIT_BYTES:
        return None
    return _INIT_BODY.unpack_from(data)[3]


def verify_init(data: bytes, hs_key: bytes) -> Init | None:
    """Return the Init in data if it is one and its MAC verifies under hs_key (constant time), else None."""
    if len(data) != INIT_BYTES:
        return None
    body, mac = data[: _INIT_BODY.size], data[_INIT_BODY.size :]
    if not hmac.compare_digest(_mac(hs_key, body), mac):
        return None
    byte0, key_id, nonce, timestamp_us = _INIT_BODY.unpack(body)
    parsed = parse_first_byte(byte0)
    if parsed is None or parsed[0] is not DatagramKind.INIT:
        return None
    return Init(phase=parsed[1], key_id=key_id, nonce=nonce, timestamp_us=timestamp_us)


@dataclass(frozen=True, kw_only=True)
class Response:
    """A responder's handshake answer (its fields, once its MAC verified)."""

    phase: int
    nonce: bytes
    init_received_us: int
    """NTP's t2: the responder's wall clock when the Init arrived."""
    sent_us: int
    """NTP's t3: the responder's wall clock when it sent the Response."""


def encode_response(response: Response, init_datagram: bytes, hs_key: bytes) -> bytes:
    """Return the Response datagram to init_datagram, MACed under hs_key (bound to that very Init)."""
    body = _RESPONSE_BODY.pack(
        first_byte(DatagramKind.RESPONSE, response.phase),
        response.nonce,
        response.init_received_us,
        response.sent_us,
    )
    return body + _mac(hs_key, bytes(init_datagram) + body)


def verify_response(data: bytes, init_datagram: bytes, hs_key: bytes) -> Response | None:
    """Return the Response in data if it answers init_datagram and its MAC verifies, else None."""
    if len(data) != RESPONSE_BYTES:
        return None
    body, mac = data[: _RESPONSE_BODY.size], data[_RESPONSE_BODY.size :]
    if not hmac.compare_digest(_mac(hs_key, bytes(init_datagram) + body), mac):
        return None
    byte0, nonce, received_us, sent_us = _RESPONSE_BODY.unpack(body)
    parsed = parse_first_byte(byte0)
    if parsed is None or parsed[0] is not DatagramKind.RESPONSE:
        return None
    return Response(phase=parsed[1], nonce=nonce, init_received_us=received_us, sent_us=sent_us)


@dataclass(frozen=True)
class SessionKeys:
    """The four keys of one session: encryption and MAC, each direction apart."""

    initiator_cipher: bytes
    initiator_mac: bytes
    responder_cipher: bytes
    responder_mac: bytes

    def __repr__(self) -> str:
        return "SessionKeys(...)"


def derive_session_keys(key: LinkKey, initiator_nonce: bytes, responder_nonce: bytes) -> SessionKeys:
    """Return the session keys of a handshake: HKDF(secret, salt = both nonces, info = label ‖ key id)."""
    okm = HKDF(
        algorithm=hashes.SHA256(),
        length=4 * KEY_BYTES,
        salt=initiator_nonce + responder_nonce,
        info=_SESSION_LABEL + key.key_id,
    ).derive(key.secret)
    return SessionKeys(*(okm[i * KEY_BYTES : (i + 1) * KEY_BYTES] for i in range(4)))


@dataclass(frozen=True, kw_only=True)
class HandshakeTiming:
    """The four NTP timestamps of a handshake, µs of wall clocks: t1 and t4 the initiator's, t2 and t3
    the responder's. offset_us = ((t2 − t1) + (t3 − t4)) / 2 is the responder's clock minus the
    initiator's; rtt_us = (t4 − t1) − (t3 − t2)."""

    t1_us: int
    t2_us: int
    t3_us: int
    t4_us: int

    @property
    def offset_us(self) -> int:
        """The responder's clock minus the initiator's, in µs (to within half the RTT's asymmetry)."""
        return ((self.t2_us - self.t1_us) + (self.t3_us - self.t4_us)) // 2

    @property
    def rtt_us(self) -> int:
        """Round-trip time of the handshake minus the responder's processing, in µs."""
        return (self.t4_us - self.t1_us) - (self.t3_us - self.t2_us)
