"""What the operator side shows the browser console: DT1's scene, the clouds, the fence, the video.

Loop 1 is the one writer (sides/console_link.py: the scene at ≤ 30 Hz, the rest when it arrives); the
console process (console/) reads. Every record is newest-wins and seqlocked (runtime/shm.py): loop 1
never waits on the console, and a console that reads slowly only skips versions.

Layout (little-endian, fixed; `LAYOUT_VERSION` changes with it), each record on its own cache lines::

    record   fields                                                              size
    header   magic u4 ("DTCF"), version u4, size u4, nq u4                          16
    scene    seq u8 and SceneSnapshot's fields (`_SCENE_DTYPE`; dt1_qpos MAX_NQ×f8)  ≈ 900
    cloud    seq u8, count u4, points MAX_CLOUD_POINTS×3×f4                          ≈ 48 KiB
    limits   seq u8, fence lower/upper 3×f8 each, box count u4, boxes 8×2×3×f8     ≈ 450
    tools    seq u8, count u4, MAX_TOOLS × (slot body id i4, stale u1, pos 3×f8,     ≈ 1.5 KiB
             quat 4×f8): DT1's placed known tools (`twin.tools`), when they change
    video    seq u8, wall_time_s f8, length u4, JPEG MAX_VIDEO_BYTES×u1              512 KiB

The cloud, limits, tools and video records' version is their write count (seq // 2): a reader redraws when it
changed. Points are f4: a display needs no more, and the cloud record halves.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from multiprocessing.shared_memory import SharedMemory

import numpy as np

from dualtwin.errors import ConfigError, DeviceError
from dualtwin.haptics.console_stylus import DEFAULT_HEARTBEAT_TIMEOUT_S
from dualtwin.runtime.shm import DEFAULT_MAX_RETRIES, SeqlockRecord, SharedSegment, attach_untracked

MAGIC = 0x46435444  # b"DTCF" read as a little-endian u4
LAYOUT_VERSION = 2  # 2: the tools record
MAX_NQ = 64  # DT1's data.qpos entries the scene holds at most (the UR3 with its gripper and objects)
MAX_CLOUD_POINTS = 4096  # more are subsampled evenly
MAX_KEEP_OUT_BOXES = 8
MAX_TOOLS = 24  # DT1's tool slots the console shows at most (6 kinds × tools_per_kind 2 by default)
MAX_VIDEO_BYTES = 512 * 1024
_ALIGN = 64

# The safety events a scene reports, as bits of SceneSnapshot.events.
EVENT_FENCE_REACHED = 1  # the haptic wall is pressed (DT1 at the fence), or the remote clipped at it
EVENT_FORCE_LIMIT = 2  # the stylus force was clamped, or the remote's contact-force rule acted
EVENT_LINK_LOST = 4  # no robot state for LINK_SILENT_S
EVENT_DRIFT = 8  # the robot is off where DT1 was by more than the drift threshold
EVENT_STYLUS_LOST = 16  # no new stylus sample: the pose stream stopped
EVENT_DEADMAN_RELEASED = 32
EVENT_STOPPED = 64  # the console's stop latch holds the robot
EVENT_REMOTE_HOLDING = 128
EVENT_REMOTE_FAULT = 256
EVENT_NAMES = {
    EVENT_FENCE_REACHED: "fence reached",
    EVENT_FORCE_LIMIT: "force limit",
    EVENT_LINK_LOST: "link lost",
    EVENT_DRIFT: "drift",
    EVENT_STYLUS_LOST: "stylus lost",
    EVENT_DEADMAN_RELEASED: "deadman released",
    EVENT_STOPPED: "stopped",
    EVENT_REMOTE_HOLDING: "remote holding",
    EVENT_REMOTE_FAULT: "remote fault",
}

_TEXT = "S16"  # hold_reason and scaling_preset: short ASCII names
_HEADER_DTYPE = np.dtype([("magic", "<u4"), ("version", "<u4"), ("size", "<u4"), ("nq", "<u4")])
_SCENE_DTYPE = np.dtype(
    [
        ("seq", "<u8"),
        ("wall_time_s", "<f8"),
        ("dt1_qpos", "<f8", (MAX_NQ,)),
        ("target_m", "<f8", (3,)),
        ("dt1_tip_m", "<f8", (3,)),
        ("robot_joints_rad", "<f8", (6,)),
        ("robot_gripper", "<i8"),
        ("robot_state_age_s", "<f8"),
        ("robot_tip_m", "<f8", (3,)),
        ("rtt_ms", "<f8"),
        ("downlink_loss", "<f8"),
        ("uplink_bytes_per_s", "<f8"),
        ("downlink_bytes_per_s", "<f8"),
        ("video_bytes_per_s", "<f8"),
        ("loop_missed_ticks", "<i8"),
        ("remote_holding", "u1"),
        ("hold_reason", _TEXT),
        ("remote_fault", "u1"),
        ("safety_interventions", "<i8"),
        ("drift_mm", "<f8"),
        ("drift_alerting", "u1"),
        ("events", "<u4"),
        ("scaling_preset", _TEXT),
        ("ratio", "<f8"),
        ("clutch", "u1"),
        ("gripper", "<i8"),
        ("deadman_held", "u1"),
        ("stopped", "u1"),
        ("ticks", "<i8"),
    ]
)
_CLOUD_DTYPE = np.dtype([("seq", "<u8"), ("count", "<u4"), ("points_m", "<f4", (MAX_CLOUD_POINTS, 3))])
_LIMITS_DTYPE = np.dtype(
    [
        ("seq", "<u8"),
        ("fence_lower_m", "<f8", (3,)),
        ("fence_upper_m", "<f8", (3,)),
        ("box_count", "<u4"),
        ("boxes_m", "<f8", (MAX_KEEP_OUT_BOXES, 2, 3)),
    ]
)
_TOOLS_DTYPE = np.dtype(
    [
        ("seq", "<u8"),
        ("count", "<u4"),
        ("body_id", "<i4", (MAX_TOOLS,)),
        ("stale", "u1", (MAX_TOOLS,)),
        ("pos_m", "<f8", (MAX_TOOLS, 3)),
        ("quat", "<f8", (MAX_TOOLS, 4)),
    ]
)
_VIDEO_DTYPE = np.dtype(
    [("seq", "<u8"), ("wall_time_s", "<f8"), ("length", "<u4"), ("jpeg", "u1", (MAX_VIDEO_BYTES,))]
)


def _aligned(size: int) -> int:
    return -(-size // _ALIGN) * _ALIGN


def _layout() -> tuple[dict[str, int], int]:
    offsets, at = {}, 0
    for name, dtype in (
        ("header", _HEADER_DTYPE),
        ("scene", _SCENE_DTYPE),
        ("cloud", _CLOUD_DTYPE),
        ("limits", _LIMITS_DTYPE),
        ("tools", _TOOLS_DTYPE),
        ("video", _VIDEO_DTYPE),
    ):
        offsets[name] = at
        at += _aligned(dtype.itemsize)
    return offsets, at


OFFSETS, FEED_SIZE = _layout()


@dataclass(frozen=True)
class ConsoleChannels:
    """The names of the console's two shared-memory segments, as they travel to the operator process."""

    feed_name: str  # ConsoleFeed: operator side → console
    input_name: str  # ConsoleInputChannel: console → operator side (and the virtual stylus)
    # The console's page heartbeat timeout (ConsoleOptions'), for the virtual stylus's deadman.
    heartbeat_timeout_s: float = DEFAULT_HEARTBEAT_TIMEOUT_S

    def __post_init__(self) -> None:
        for name in ("feed_name", "input_name"):
            value = getattr(self, name)
            if not (isinstance(value, str) and value):
                raise ConfigError(f"ConsoleChannels.{name} must name a shared-memory segment, got {value!r}")
        timeout = self.heartbeat_timeout_s
        if not (isinstance(timeout, int | float) and math.isfinite(timeout) and 0.05 <= timeout <= 10.0):
            raise ConfigError(f"ConsoleChannels.heartbeat_timeout_s must be in [0.05, 10] s, got {timeout!r}")


@dataclass(frozen=True, kw_only=True)
class SceneSnapshot:
    """DT1's scene and the operator side's readouts at one instant: what the console draws and prints.

    Positions in metres (table frame), joints in radians; NaN (or inf for robot_state_age_s) where no
    robot state came yet. Rates are over the last second. scaling_preset is "micro", "normal", "macro"
    or "custom"; ratio stylus metres per robot metre; gripper 0 open to 255 closed; stopped the console's
    stop latch; events a bitmask of the EVENT_* bits; ticks loop 1's ticks so far. Arrays are read-only.
    """

    wall_time_s: float
    dt1_qpos: np.ndarray
    target_m: np.ndarray
    dt1_tip_m: np.ndarray
    robot_joints_rad: np.ndarray
    robot_gripper: int
    robot_state_age_s: float
    robot_tip_m: np.ndarray
    rtt_ms: float
    downlink_loss: float
    uplink_bytes_per_s: float
    downlink_bytes_per_s: float
    video_bytes_per_s: float
    loop_missed_ticks: int
    remote_holding: bool
    hold_reason: str
    remote_fault: bool
    safety_interventions: int
    drift_mm: float
    drift_alerting: bool
    events: int
    scaling_preset: str
    ratio: float
    clutch: bool
    gripper: int
    deadman_held: bool
    stopped: bool
    ticks: int

    def __post_init__(self) -> None:
        qpos = np.array(self.dt1_qpos, dtype=float).reshape(-1)
        if qpos.size > MAX_NQ:
            raise ConfigError(f"SceneSnapshot.dt1_qpos holds at most {MAX_NQ} entries, got {qpos.size}")
        qpos.setflags(write=False)
        object.__setattr__(self, "dt1_qpos", qpos)
        for name, size in (("target_m", 3), ("dt1_tip_m", 3), ("robot_joints_rad", 6), ("robot_tip_m", 3)):
            value = np.array(getattr(self, name), dtype=float).reshape(-1)
            if value.shape != (size,):
                raise ConfigError(f"SceneSnapshot.{name} must be {size} numbers, got {getattr(self, name)!r}")
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        for name in ("hold_reason", "scaling_preset"):
            text = getattr(self, name)
            if not (isinstance(text, str) and text.isascii() and len(text) <= 16):
                raise ConfigError(
                    f"SceneSnapshot.{name} must be ASCII of 16 characters at most, got {text!r}"
                )

    @classmethod
    def trusted(cls, **values) -> SceneSnapshot:
        """Return a snapshot of values as they are, unchecked and uncopied (arrays may be live views).

        For loop 1's write, which `ConsoleFeed.write_scene` copies into the record at once: checking and
        copying cost tens of µs there. Anything that keeps a snapshot uses the constructor.
        """
        scene = object.__new__(cls)
        for name, value in values.items():
            object.__setattr__(scene, name, value)
        return scene

    def event_names(self) -> list[str]:
        """Return the names of the events set in `events`, lowest bit first."""
        return [name for bit, name in EVENT_NAMES.items() if self.events & bit]


_SCENE_FIELDS = tuple(f.name for f in fields(SceneSnapshot))
_SCENE_TEXT = frozenset({"hold_reason", "scaling_preset"})
_SCENE_ARRAYS = frozenset({"target_m", "dt1_tip_m", "robot_joints_rad", "robot_tip_m"})


@dataclass(frozen=True)
class ConsoleLimits:
    """The fence the console draws: its box and keep-out boxes (table frame, m), and their version."""

    version: int  # the limits record's write count: redraw when it changes
    fence_lower_m: np.ndarray  # (3,)
    fence_upper_m: np.ndarray  # (3,)
    keep_out_boxes_m: tuple[tuple[np.ndarray, np.ndarray], ...]  # (lower (3,), upper (3,)) each


@dataclass(frozen=True)
class ConsoleTools:
    """DT1's placed known tools as the console draws them, and the record's version.

    A tool is named by its slot body's id in DT1's model (the console builds its scene from that model,
    so the ids agree); its pose is the body's (reference point, table frame, m; quaternion w x y z).
    """

    version: int  # the tools record's write count: redraw when it changes
    body_ids: tuple[int, ...]
    stale: tuple[bool, ...]  # shown at a remembered pose (the camera lost it)
    positions_m: np.ndarray  # (n, 3)
    quats: np.ndarray  # (n, 4)


class ConsoleFeed(SharedSegment):
    """A handle on the console's feed segment (layout in the module docstring).

    The console session creates it (`create(nq)`) and alone may `unlink()` it; the operator side attaches
    and writes every record; the console process attaches and reads.
    """

    KIND = "console feed"

    def __init__(self, shm: SharedMemory, owner: bool, nq: int, max_retries: int = DEFAULT_MAX_RETRIES):
        if max_retries < 0:
            raise ConfigError(f"ConsoleFeed max_retries must be ≥ 0, got {max_retries}")
        super().__init__(shm, owner)
        self.nq = nq
        buffer = shm.buf
        self._scene = SeqlockRecord(buffer, OFFSETS["scene"], _SCENE_DTYPE, max_retries)
        self._cloud = SeqlockRecord(buffer, OFFSETS["cloud"], _CLOUD_DTYPE, max_retries)
        self._limits = SeqlockRecord(buffer, OFFSETS["limits"], _LIMITS_DTYPE, max_retries)
        self._tools = SeqlockRecord(buffer, OFFSETS["tools"], _TOOLS_DTYPE, max_retries)
        self._video = SeqlockRecord(buffer, OFFSETS["video"], _VIDEO_DTYPE, max_retries)
        self._qpos_view = self._scene.fields["dt1_qpos"][:nq]  # the writer's slice, made once
        scene_fields = self._scene.fields
        self._scene_values = [
            (n, scene_fields[n]) for n in _SCENE_FIELDS if n != "dt1_qpos" and n not in _SCENE_TEXT
        ]
        self._scene_texts = [(n, scene_fields[n]) for n in sorted(_SCENE_TEXT)]
        self._last: dict[str, tuple[int, object]] = {}

    @classmethod
    def create(cls, nq: int, name: str | None = None, max_retries: int = DEFAULT_MAX_RETRIES) -> ConsoleFeed:
        """Create a zeroed feed (a random name if None) for a DT1 model of nq qpos entries."""
        if isinstance(nq, bool) or not isinstance(nq, int | np.integer) or not 0 < nq <= MAX_NQ:
            raise ConfigError(f"ConsoleFeed nq must be DT1's model.nq, in [1, {MAX_NQ}], got {nq!r}")
        shm = SharedMemory(name=name, create=True, size=FEED_SIZE)
        shm.buf[:FEED_SIZE] = bytes(FEED_SIZE)
        header = np.ndarray((), dtype=_HEADER_DTYPE, buffer=shm.buf, offset=OFFSETS["header"])
        header["version"], header["size"], header["nq"] = LAYOUT_VERSION, FEED_SIZE, nq
        header["magic"] = MAGIC  # last: an attacher that sees the magic sees a complete header
        del header
        return cls(shm, owner=True, nq=int(nq), max_retries=max_retries)

    @classmethod
    def attach(cls, name: str, max_retries: int = DEFAULT_MAX_RETRIES) -> ConsoleFeed:
        """Return a non-owning handle on the existing feed `name`; DeviceError if it is not one."""
        try:
            shm = attach_untracked(name)
        except FileNotFoundError:
            raise DeviceError(
                f"no console feed {name!r} in shared memory: the console session creates it first"
            ) from None
        found = None
        if shm.size >= _HEADER_DTYPE.itemsize:
            header = np.ndarray((), dtype=_HEADER_DTYPE, buffer=shm.buf, offset=OFFSETS["header"])
            found = tuple(int(header[k]) for k in ("magic", "version", "size", "nq"))
            del header
        if (
            found is None
            or found[:3] != (MAGIC, LAYOUT_VERSION, FEED_SIZE)
            or not 0 < found[3] <= MAX_NQ
            or shm.size < FEED_SIZE
        ):
            shm.close()
            raise DeviceError(
                f"shared memory {name!r} is not a DualTwin console feed of layout {LAYOUT_VERSION} "
                f"(magic, version, size, nq = {found}): check the name, or update both processes"
            )
        return cls(shm, owner=False, nq=found[3], max_retries=max_retries)

    def _fresh(self, key: str, record: SeqlockRecord) -> tuple[int, bool]:
        """Read a record into its scratch: (seq, whether it holds a sample newer than the last returned)."""
        last = self._last.get(key)
        if last is not None and record.seq() == last[0]:
            return last[0], False  # unchanged: no copy (the video record is 512 KiB)
        seq = record.read()
        if seq < 0 or (last is not None and seq == last[0]):
            return seq, False
        return seq, seq > 0

    # --- the scene: loop 1 → console, at ≤ 30 Hz --------------------------------------------------

    def write_scene(self, scene: SceneSnapshot) -> None:
        """Publish a scene (operator side); ConfigError if its dt1_qpos is not this feed's nq long."""
        if np.shape(scene.dt1_qpos) != (self.nq,):
            raise ConfigError(
                f"SceneSnapshot.dt1_qpos has {np.size(scene.dt1_qpos)} entries, the feed {self.nq}"
            )
        record = self._scene
        record.begin_write()
        self._qpos_view[...] = scene.dt1_qpos
        for name, view in self._scene_values:
            view[...] = getattr(scene, name)
        for name, view in self._scene_texts:
            view[...] = getattr(scene, name).encode("ascii")
        record.end_write()

    def scene_seq(self) -> int:
        """Return the scene record's sequence word (seq // 2 scenes were written)."""
        return self._scene.seq()

    def read_scene(self) -> SceneSnapshot | None:
        """Return the newest scene; None before the first (or the previous one if a write stalled)."""
        seq, fresh = self._fresh("scene", self._scene)
        if not fresh:
            last = self._last.get("scene")
            return None if last is None else last[1]  # type: ignore[return-value]
        s = self._scene.scratch
        values = {}
        for name in _SCENE_FIELDS:
            raw = s[name]
            if name == "dt1_qpos":
                values[name] = np.array(raw[: self.nq])
            elif name in _SCENE_TEXT:
                values[name] = raw.item().decode("ascii", errors="replace")
            elif name in _SCENE_ARRAYS:
                values[name] = np.array(raw)
            elif raw.dtype == np.uint8:
                values[name] = bool(raw)
            elif raw.dtype.kind in "iu":
                values[name] = int(raw)
            else:
                values[name] = float(raw)
        scene = SceneSnapshot(**values)
        self._last["scene"] = (seq, scene)
        return scene

    # --- foreign objects: loop 1 → console, when a cloud arrives ----------------------------------

    def write_cloud(self, points_m: np.ndarray) -> None:
        """Publish the foreign cloud (N, 3), table frame, m: at most MAX_CLOUD_POINTS, more subsampled."""
        points = np.asarray(points_m, dtype=float)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ConfigError(f"a console cloud must be N×3 points in metres, got shape {points.shape}")
        if len(points) > MAX_CLOUD_POINTS:  # evenly: the cloud's extent stays, its density drops
            points = points[np.linspace(0, len(points) - 1, MAX_CLOUD_POINTS).astype(int)]
        record = self._cloud
        record.begin_write()
        record.fields["count"][...] = len(points)
        record.fields["points_m"][: len(points)] = points
        record.end_write()

    def read_cloud(self) -> tuple[int, np.ndarray] | None:
        """Return (version, points (N, 3) float64) of the newest cloud; None before the first."""
        seq, fresh = self._fresh("cloud", self._cloud)
        if fresh:
            s = self._cloud.scratch
            count = min(int(s["count"]), MAX_CLOUD_POINTS)
            points = s["points_m"][:count].astype(float)
            points.setflags(write=False)
            self._last["cloud"] = (seq, (seq // 2, points))
        last = self._last.get("cloud")
        return None if last is None else last[1]  # type: ignore[return-value]

    # --- the fence: loop 1 → console, when the remote's limits arrive -----------------------------

    def write_limits(
        self,
        fence_lower_m: Sequence[float],
        fence_upper_m: Sequence[float],
        keep_out_boxes: Sequence[tuple[Sequence[float], Sequence[float]]] = (),
    ) -> None:
        """Publish the fence box and keep-out boxes ((lower (3,), upper (3,)) each, at most 8), m."""
        lower = np.asarray(fence_lower_m, dtype=float).reshape(-1)
        upper = np.asarray(fence_upper_m, dtype=float).reshape(-1)
        if lower.shape != (3,) or upper.shape != (3,) or np.isnan(lower).any() or np.isnan(upper).any():
            raise ConfigError(
                f"the console fence needs lower and upper corners of 3 metres each, got {fence_lower_m!r} "
                f"and {fence_upper_m!r}"
            )
        if len(keep_out_boxes) > MAX_KEEP_OUT_BOXES:
            raise ConfigError(
                f"the console draws at most {MAX_KEEP_OUT_BOXES} keep-out boxes, got {len(keep_out_boxes)}"
            )
        boxes = np.zeros((MAX_KEEP_OUT_BOXES, 2, 3))
        for i, box in enumerate(keep_out_boxes):
            corners = np.asarray(box, dtype=float)
            if corners.shape != (2, 3) or not np.isfinite(corners).all():
                raise ConfigError(f"keep-out box {i} must be (lower (3,), upper (3,)) in metres, got {box!r}")
            boxes[i] = corners
        record = self._limits
        record.begin_write()
        record.fields["fence_lower_m"][...] = lower
        record.fields["fence_upper_m"][...] = upper
        record.fields["box_count"][...] = len(keep_out_boxes)
        record.fields["boxes_m"][...] = boxes
        record.end_write()

    def read_limits(self) -> ConsoleLimits | None:
        """Return the newest fence; None before the first."""
        seq, fresh = self._fresh("limits", self._limits)
        if fresh:
            s = self._limits.scratch
            count = min(int(s["box_count"]), MAX_KEEP_OUT_BOXES)
            boxes = tuple((np.array(s["boxes_m"][i, 0]), np.array(s["boxes_m"][i, 1])) for i in range(count))
            limits = ConsoleLimits(
                version=seq // 2,
                fence_lower_m=np.array(s["fence_lower_m"]),
                fence_upper_m=np.array(s["fence_upper_m"]),
                keep_out_boxes_m=boxes,
            )
            self._last["limits"] = (seq, limits)
        last = self._last.get("limits")
        return None if last is None else last[1]  # type: ignore[return-value]

    # --- the known tools: loop 1 → console, when DT1's placed tools change -----------------------

    def write_tools(self, tools: Sequence[tuple[int, bool, Sequence[float], Sequence[float]]]) -> None:
        """Publish DT1's placed tools, each (slot body id, stale, position (3,) m, quaternion (4,))."""
        if len(tools) > MAX_TOOLS:
            raise ConfigError(f"the console shows at most {MAX_TOOLS} known tools, got {len(tools)}")
        record = self._tools
        f = record.fields
        record.begin_write()
        for i, (body_id, stale, pos_m, quat) in enumerate(tools):
            f["body_id"][i] = body_id
            f["stale"][i] = bool(stale)
            f["pos_m"][i] = pos_m
            f["quat"][i] = quat
        f["count"][...] = len(tools)
        record.end_write()

    def read_tools(self) -> ConsoleTools | None:
        """Return DT1's newest placed tools; None before the first write."""
        seq, fresh = self._fresh("tools", self._tools)
        if fresh:
            s = self._tools.scratch
            n = min(int(s["count"]), MAX_TOOLS)
            tools = ConsoleTools(
                version=seq // 2,
                body_ids=tuple(int(b) for b in s["body_id"][:n]),
                stale=tuple(bool(x) for x in s["stale"][:n]),
                positions_m=np.array(s["pos_m"][:n]),
                quats=np.array(s["quat"][:n]),
            )
            self._last["tools"] = (seq, tools)
        last = self._last.get("tools")
        return None if last is None else last[1]  # type: ignore[return-value]

    # --- video feedback: loop 1 → console, per reassembled frame ----------------------------------

    def write_video(self, jpeg: bytes, wall_time_s: float) -> None:
        """Publish a JPEG frame (at most MAX_VIDEO_BYTES) captured at wall_time_s on this side's clock."""
        size = len(jpeg)
        if not 0 < size <= MAX_VIDEO_BYTES:
            raise ConfigError(f"a console video frame must be 1 to {MAX_VIDEO_BYTES} bytes, got {size}")
        if not math.isfinite(wall_time_s):
            raise ConfigError(f"a console video frame's wall_time_s must be finite, got {wall_time_s!r}")
        record = self._video
        record.begin_write()
        record.fields["wall_time_s"][...] = wall_time_s
        record.fields["length"][...] = size
        record.fields["jpeg"][:size] = np.frombuffer(jpeg, dtype=np.uint8)
        record.end_write()

    def read_video(self) -> tuple[int, bytes, float] | None:
        """Return (version, JPEG bytes, wall_time_s) of the newest frame; None before the first."""
        seq, fresh = self._fresh("video", self._video)
        if fresh:
            s = self._video.scratch
            size = min(int(s["length"]), MAX_VIDEO_BYTES)
            self._last["video"] = (seq, (seq // 2, s["jpeg"][:size].tobytes(), float(s["wall_time_s"])))
        last = self._last.get("video")
        return None if last is None else last[1]  # type: ignore[return-value]

    def video_seq(self) -> int:
        """Return the video record's sequence word: a reader polls it before paying for a 512 KiB copy."""
        return self._video.seq()

    # --- lifecycle (close, unlink, the context manager: SharedSegment) ---------------------------

    def _release_views(self) -> None:
        for record in (self._scene, self._cloud, self._limits, self._video):
            record.release()
        self._qpos_view = None
        self._scene_values = self._scene_texts = []
