"""Pre-shared link keys: generating them, their files (mode 0600), and the observer key derived from one.

A key file is text, so an operator can see which key it is without reading the secret out loud:

    dualtwin-link-key 1
    role operator
    id 1a2b3c4d
    secret <64 hex digits>

The id is a public fingerprint of the secret (the first 4 bytes of an HMAC of it under a fixed label):
the handshake carries it so the responder knows which of its keys an initiator uses, and a typo in the
secret fails to load instead of failing every handshake. An observer key is derived from the operator
key by HKDF, one way: the remote needs only the operator key file to know both, and an observer's file
cannot be turned into the operator's.
"""

from __future__ import annotations

import enum
import hmac
import os
import stat
from dataclasses import dataclass
from pathlib import Path

from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

from dualtwin.errors import ConfigError

KEY_BYTES = 32
"""Length of a link key's secret (256 bits)."""
KEY_ID_BYTES = 4
"""Length of a key's public fingerprint."""

_FILE_MAGIC = "dualtwin-link-key 1"
_KEY_ID_LABEL = b"dualtwin link key id v1"
_OBSERVER_LABEL = b"dualtwin observer key v1"


class KeyRole(enum.Enum):
    """What a key may do: the operator key drives the robot; an observer key only reads the stream."""

    OPERATOR = "operator"
    OBSERVER = "observer"


def key_id_of(secret: bytes) -> bytes:
    """Return the public 4-byte fingerprint of a secret (one way: it tells nothing of the secret)."""
    return hmac.digest(secret, _KEY_ID_LABEL, "sha256")[:KEY_ID_BYTES]


@dataclass(frozen=True)
class LinkKey:
    """A pre-shared secret with its role and public fingerprint; the repr never shows the secret."""

    secret: bytes
    role: KeyRole
    key_id: bytes = b""
    """The secret's fingerprint (`key_id_of`); computed when left empty, checked when given."""

    def __post_init__(self) -> None:
        if not isinstance(self.secret, bytes) or len(self.secret) != KEY_BYTES:
            raise ConfigError(f"a link key's secret must be {KEY_BYTES} bytes")
        if not isinstance(self.role, KeyRole):
            raise ConfigError(f"role must be one of {[r.value for r in KeyRole]}, got {self.role!r}")
        expected = key_id_of(self.secret)
        if not self.key_id:
            object.__setattr__(self, "key_id", expected)
        elif self.key_id != expected:
            raise ConfigError(
                f"key id {self.key_id.hex()} does not match the secret (its id is {expected.hex()}): "
                "the key is corrupt; make a new one with `dualtwin keygen`"
            )

    def __repr__(self) -> str:
        return f"LinkKey(role={self.role.value}, key_id={self.key_id.hex()})"


def generate_key(role: KeyRole = KeyRole.OPERATOR) -> LinkKey:
    """Return a fresh random key (os.urandom) of the given role."""
    return LinkKey(secret=os.urandom(KEY_BYTES), role=role)


def observer_key(operator_key: LinkKey) -> LinkKey:
    """Return the observer key of an operator key (HKDF-SHA256; the operator key cannot be recovered)."""
    if operator_key.role is not KeyRole.OPERATOR:
        raise ConfigError(
            f"an observer key is derived from the operator key, and {operator_key!r} is an observer key"
        )
    hkdf = HKDF(algorithm=hashes.SHA256(), length=KEY_BYTES, salt=None, info=_OBSERVER_LABEL)
    return LinkKey(secret=hkdf.derive(operator_key.secret), role=KeyRole.OBSERVER)


def _format(key: LinkKey) -> str:
    return f"{_FILE_MAGIC}\nrole {key.role.value}\nid {key.key_id.hex()}\nsecret {key.secret.hex()}\n"


def write_key_file(path: str | os.PathLike[str], key: LinkKey, *, overwrite: bool = False) -> None:
    """Write key to path, readable and writable by its owner only (mode 0600 from its creation).

    Refuses to replace an existing file unless overwrite: a key file lost by mistake locks the operator
    out until the remote gets the new key. An overwritten file is replaced atomically by a new one
    made with mode 0600, so the secret is never readable by others, even for a moment.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise ConfigError(f"{path} exists: give --force to replace it (the old key stops working)")
    target = path if not overwrite else path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise ConfigError(
            f"{target} exists: give --force to replace it (the old key stops working)"
        ) from None
    except OSError as exc:
        raise ConfigError(f"cannot create key file {target}: {exc.strerror}") from exc
    try:
        os.fchmod(fd, 0o600)  # a umask can only take bits away: this gives the owner back read and write
        with os.fdopen(fd, "w", encoding="ascii") as file:
            file.write(_format(key))
            file.flush()
            os.fsync(file.fileno())
    except BaseException:
        target.unlink(missing_ok=True)
        raise
    if target != path:
        try:
            os.replace(target, path)
        except OSError as exc:
            target.unlink(missing_ok=True)
            raise ConfigError(f"cannot replace {path}: {exc.strerror}") from exc


def load_key_file(path: str | os.PathLike[str]) -> LinkKey:
    """Return the key in path; ConfigError saying what is wrong and what to do if it cannot be used.

    A file that its group or others may read or write is refused: the key would no longer be a secret
    between the two sides (or someone else could swap it).
    """
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        raise ConfigError(
            f"key file {path} does not exist: make one with `dualtwin keygen --out {path}`"
        ) from None
    except OSError as exc:
        raise ConfigError(f"cannot open key file {path}: {exc.strerror}") from exc
    info = os.fstat(fd)
    if not stat.S_ISREG(info.st_mode):
        os.close(fd)
        raise ConfigError(f"key file {path} is not a regular file")
    with os.fdopen(fd, "rb") as file:
        loose = info.st_mode & 0o077
        if loose:
            raise ConfigError(
                f"key file {path} has mode {stat.S_IMODE(info.st_mode):04o}: its group or others may "
                f"read or change the secret; run `chmod 600 {path}` (and make a new key if others read it)"
            )
        raw = file.read(1024)
    return _parse(raw, path)


def _parse(raw: bytes, path: Path) -> LinkKey:
    what = f"key file {path} is malformed"
    remedy = "make a new one with `dualtwin keygen`"
    try:
        lines = raw.decode("ascii").splitlines()
    except UnicodeDecodeError:
        raise ConfigError(f"{what} (not ASCII text): {remedy}") from None
    if not lines or lines[0].strip() != _FILE_MAGIC:
        raise ConfigError(f"{what}: its first line must be {_FILE_MAGIC!r}; {remedy}")
    fields: dict[str, str] = {}
    for number, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        name, _, value = line.strip().partition(" ")
        if name not in ("role", "id", "secret") or name in fields or not value:
            raise ConfigError(f"{what}: line {number} is not `role`, `id` or `secret` once each; {remedy}")
        fields[name] = value.strip()
    missing = [name for name in ("role", "id", "secret") if name not in fields]
    if missing:
        raise ConfigError(f"{what}: it lacks {', '.join(missing)}; {remedy}")
    try:
        role = KeyRole(fields["role"])
    except ValueError:
        raise ConfigError(
            f"{what}: role {fields['role']!r} is none of operator, observer; {remedy}"
        ) from None
    try:
        secret, key_id = bytes.fromhex(fields["secret"]), bytes.fromhex(fields["id"])
    except ValueError:
        raise ConfigError(f"{what}: id and secret must be hex digits; {remedy}") from None
    if len(secret) != KEY_BYTES or len(key_id) != KEY_ID_BYTES:
        raise ConfigError(
            f"{what}: the secret must be {2 * KEY_BYTES} hex digits and the id {2 * KEY_ID_BYTES}; {remedy}"
        )
    try:
        return LinkKey(secret=secret, role=role, key_id=key_id)
    except ConfigError as exc:
        raise ConfigError(f"key file {path}: {exc}") from None
