"""The records a side puts into its recording ring, and their byte layouts (the writer unpacks them).

Packing is all a loop does for a record: a few bytes of head before what it already holds (the wire
bytes it sent or took in, a batch of float64 rows). Decoding, JSON and compression happen in the
writer's process (record/process.py).
"""

from __future__ import annotations

import enum
import json
import struct

import numpy as np

from dualtwin.errors import ConfigError
from dualtwin.record.schemas import BATCHES


class RecordKind(enum.IntEnum):
    """What a ring record holds."""

    MESSAGE = 1  # a wire message the side sent or took in: direction u8, wall time µs i8, its bytes
    BATCH = 2  # per-tick samples: batch u8, rows u4, columns u4, then rows × columns float64
    EVENT = 3  # a safety or link event: wall time µs i8, then JSON {"event", "detail"}
    META = 4  # the side's metadata: JSON {"name", "data": {key: str}}


class Direction(enum.IntEnum):
    """Whether the side sent a message or took it in."""

    TX = 0
    RX = 1


BATCH_IDS = {name: i for i, name in enumerate(BATCHES)}
BATCH_NAMES = dict(enumerate(BATCHES))
_MESSAGE_HEAD = struct.Struct("<Bq")
_BATCH_HEAD = struct.Struct("<BII")
_EVENT_HEAD = struct.Struct("<q")


def message_record(direction: Direction, wall_time_us: int, data: bytes | bytearray | memoryview) -> bytes:
    """Return the payload of a MESSAGE record."""
    return _MESSAGE_HEAD.pack(direction, wall_time_us) + bytes(data)


def unpack_message(payload: bytes) -> tuple[Direction, int, bytes]:
    """Return (direction, wall time µs, the message's bytes) of a MESSAGE record."""
    direction, wall_time_us = _MESSAGE_HEAD.unpack_from(payload)
    return Direction(direction), wall_time_us, payload[_MESSAGE_HEAD.size :]


def batch_record(batch: str, rows: np.ndarray) -> bytes:
    """Return the payload of a BATCH record of rows (n, columns of that batch)."""
    columns = len(BATCHES[batch])
    if rows.ndim != 2 or rows.shape[1] != columns:
        raise ConfigError(f"a {batch} batch has {columns} columns, got rows of shape {rows.shape}")
    return (
        _BATCH_HEAD.pack(BATCH_IDS[batch], rows.shape[0], columns) + rows.astype("<f8", copy=False).tobytes()
    )


def unpack_batch(payload: bytes) -> tuple[str, np.ndarray]:
    """Return (the batch's name, its rows) of a BATCH record."""
    batch_id, n, columns = _BATCH_HEAD.unpack_from(payload)
    rows = np.frombuffer(payload, dtype="<f8", count=n * columns, offset=_BATCH_HEAD.size)
    return BATCH_NAMES[batch_id], rows.reshape(n, columns)


def event_record(wall_time_us: int, event: str, detail: str = "") -> bytes:
    """Return the payload of an EVENT record."""
    return _EVENT_HEAD.pack(wall_time_us) + json.dumps({"event": event, "detail": detail}).encode()


def unpack_event(payload: bytes) -> tuple[int, dict]:
    """Return (wall time µs, {"event", "detail"}) of an EVENT record."""
    (wall_time_us,) = _EVENT_HEAD.unpack_from(payload)
    return wall_time_us, json.loads(payload[_EVENT_HEAD.size :])


def meta_record(name: str, data: dict[str, str]) -> bytes:
    """Return the payload of a META record: a metadata record `name` of string values."""
    return json.dumps({"name": name, "data": {k: str(v) for k, v in data.items()}}).encode()


def unpack_meta(payload: bytes) -> tuple[str, dict[str, str]]:
    """Return (name, data) of a META record."""
    record = json.loads(payload)
    return record["name"], record["data"]
