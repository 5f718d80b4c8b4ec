"""`Session`: one handshake's keys, and the sealed data datagram they make and open.

Sealed datagram (DATA, or CONFIRM with an empty plaintext), 13 bytes more than its plaintext:

    0       first byte (handshake.first_byte: LINK_MAGIC, kind, key phase)
    1-4     counter, u32 little-endian: the low 32 bits of the sender's 64-bit packet index
    5..n-9  ciphertext, as long as the plaintext: ChaCha20 (RFC 8439) under the direction's cipher
            key, nonce = the 64-bit index as u64 ‖ 4 zero bytes, block counter from 1 (each index is
            sealed once per key, so a keystream is never reused)
    n-8..   tag: HMAC-SHA256(direction's MAC key, index as u64 ‖ bytes 0..n-9), its first 8 bytes

Encrypt-then-MAC: the receiver checks the tag (constant time) over the ciphertext before it decrypts or
parses anything, and only then asks the replay window; the tag covers the full index, so a datagram
can authenticate only at the index it was sealed with.

Why an 8-byte tag: a forger gets one guess per datagram, so with a t-bit tag, R forged datagrams a
second over T seconds succeed with P ≈ R·T / 2^t. At R = 50,000/s for T = 86,400 s (24 h), R·T ≈
4.3·10⁹ and a 64-bit tag gives P ≈ 4.3·10⁹ / 1.8·10¹⁹ ≈ 2.3·10⁻¹⁰; a 32-bit tag would give about 1.
HMAC-SHA256 truncated to its first 64 bits is what RFC 2104 §5 and SRTP's truncation allow (SRTP's
default is 80 bits, its short option 32). Eight bytes, not ten, keep a sealed PoseFrame at 46 bytes.
"""

from __future__ import annotations

import hmac
import struct

from cryptography.hazmat.primitives.ciphers.aead import ChaCha20Poly1305

from dualtwin.link.handshake import DatagramKind, SessionKeys, first_byte
from dualtwin.link.replay_window import MAX_INDEX, ReplayWindow

DATA_HEADER_BYTES = 5
TAG_BYTES = 8
SECURE_OVERHEAD_BYTES = DATA_HEADER_BYTES + TAG_BYTES
"""13: the bytes sealing adds to a plaintext."""

_DATA_HEADER = struct.Struct("<BI")
_INDEX = struct.Struct("<Q")
_COUNTER = struct.Struct("<I")
_COUNTER_MASK = 0xFFFF_FFFF
_NONCE_PAD = b"\x00" * 4
_POLY1305_TAG_BYTES = 16


class _ChaCha20:
    """ChaCha20 (RFC 8439 §2.4, block counter from 1) under one key, one 12-byte nonce per message.

    It is the ciphertext of `cryptography`'s ChaCha20-Poly1305 with the Poly1305 tag cut off: RFC 8439
    §2.8 defines that ciphertext as exactly this ChaCha20, and one AEAD object per key encrypts a
    datagram three times faster than a cipher context built per datagram. The Poly1305 tag is not
    used (its 16 bytes do not fit a 46-byte pose); the HMAC tag authenticates instead. XOR with the
    same keystream decrypts.
    """

    def __init__(self, key: bytes) -> None:
        self._aead = ChaCha20Poly1305(key)

    def apply(self, nonce: bytes, data: bytes) -> bytes:
        """Return data XOR the keystream of nonce (encrypts and decrypts)."""
        return self._aead.encrypt(nonce, data, None)[:-_POLY1305_TAG_BYTES]


class Session:
    """The keys and packet counters of one session, as one side sees it.

    `seal` numbers datagrams 0, 1, 2, ... with a 64-bit index; `authenticate` checks a received
    datagram's tag at the index its counter reconstructs to; `accept` asks the replay window;
    `decrypt` returns the plaintext. Not thread-safe: `SecureTransport` serialises calls.
    """

    def __init__(
        self,
        keys: SessionKeys,
        *,
        is_initiator: bool,
        phase: int,
        address: tuple,
        observer: bool,
        created_s: float,
        window_size: int,
    ) -> None:
        if is_initiator:
            send_cipher, self._send_mac = keys.initiator_cipher, keys.initiator_mac
            recv_cipher, self._recv_mac = keys.responder_cipher, keys.responder_mac
        else:
            send_cipher, self._send_mac = keys.responder_cipher, keys.responder_mac
            recv_cipher, self._recv_mac = keys.initiator_cipher, keys.initiator_mac
        self._send_stream, self._recv_stream = _ChaCha20(send_cipher), _ChaCha20(recv_cipher)
        self.phase = phase & 1
        self.address = address
        """Where the peer of this session sends from and is sent to."""
        self.source = tuple(address[:2])
        """The address as (host, port), the form source checks compare."""
        self.observer = observer
        """The session was made with the observer key: it reads, it never commands."""
        self.created_s = created_s
        self.last_authenticated_s: float | None = None
        """When the newest datagram from the peer authenticated (None: none yet)."""
        self.next_index = 0
        self.window = ReplayWindow(window_size)

    def seal(self, plaintext: bytes, kind: DatagramKind = DatagramKind.DATA) -> bytes:
        """Return plaintext sealed as the session's next datagram."""
        index = self.next_index
        if index > MAX_INDEX:
            raise OverflowError("a session's 64-bit packet index is spent")  # 584,000 years at 1 MHz
        self.next_index = index + 1
        index_bytes = _INDEX.pack(index)
        header = _DATA_HEADER.pack(first_byte(kind, self.phase), index & _COUNTER_MASK)
        body = header + self._send_stream.apply(index_bytes + _NONCE_PAD, plaintext)
        return body + hmac.digest(self._send_mac, index_bytes + body, "sha256")[:TAG_BYTES]

    def authenticate(self, data: bytes) -> int | None:
        """Return the index data was sealed at if its tag verifies (constant time), else None.

        data must be at least SECURE_OVERHEAD_BYTES long (the caller's length check).
        """
        (counter,) = _COUNTER.unpack_from(data, 1)
        index = self.window.index_of(counter)
        expected = hmac.digest(self._recv_mac, _INDEX.pack(index) + data[:-TAG_BYTES], "sha256")[:TAG_BYTES]
        return index if hmac.compare_digest(expected, data[-TAG_BYTES:]) else None

    def decrypt(self, data: bytes, index: int) -> bytes:
        """Return the plaintext of an authenticated datagram sealed at index."""
        return self._recv_stream.apply(_INDEX.pack(index) + _NONCE_PAD, data[DATA_HEADER_BYTES:-TAG_BYTES])
