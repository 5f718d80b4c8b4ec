"""What the browser console sends the operator side: the page's stylus (`--device console`) and its commands.

The console process (console/, viser) is the one writer; the virtual stylus in the device loop process
(haptics/console_stylus.py) reads the stylus record, the operator side (sides/console_link.py) the command
record. Each record is newest-wins and seqlocked (runtime/shm.py), so neither reader ever waits on the
console and a page that stops answering only stops the records from changing.

Layout (little-endian, fixed; `LAYOUT_VERSION` changes with it)::

    offset  size  record      fields
         0    16  header      magic u4 ("DTCI"), version u4, size u4, pad u4
        64    96  stylus      seq u8, timestamp_s f8, heartbeat_wall_s f8, position_m 3×f8,
                              orientation 4×f8 (w,x,y,z), buttons u4, flags u4 (bit 0: deadman held)
       192    48  commands    seq u8, heartbeat_wall_s f8, home_count u8, stop_count u8, resume_count u8,
                              buttons u4, scaling_preset u4 (0 none, 1 micro, 2 normal, 3 macro)
       256           end

`heartbeat_wall_s` is the console's wall clock (`REAL_CLOCK.wall_time()`) when the controlling page last
answered its heartbeat; 0 means no page controls. A zeroed record (nothing written yet) reads as None.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from multiprocessing.shared_memory import SharedMemory

import numpy as np

from dualtwin.errors import ConfigError, DeviceError
from dualtwin.haptics.device import BUTTON_CLUTCH, BUTTON_GRIPPER, frozen_copy
from dualtwin.runtime.shm import DEFAULT_MAX_RETRIES, SeqlockRecord, SharedSegment, attach_untracked

MAGIC = 0x49435444  # b"DTCI" read as a little-endian u4
LAYOUT_VERSION = 1
FLAG_DEADMAN_HELD = 1 << 0
PAGE_BUTTONS = BUTTON_GRIPPER | BUTTON_CLUTCH  # the only buttons a page has
# The presets a page may ask for, as the command record numbers them (0: no request).
CONSOLE_PRESETS = ("micro", "normal", "macro")

_HEADER_DTYPE = np.dtype([("magic", "<u4"), ("version", "<u4"), ("size", "<u4"), ("pad", "<u4")])
_STYLUS_DTYPE = np.dtype(
    [
        ("seq", "<u8"),
        ("timestamp_s", "<f8"),
        ("heartbeat_wall_s", "<f8"),
        ("position_m", "<f8", (3,)),
        ("orientation", "<f8", (4,)),
        ("buttons", "<u4"),
        ("flags", "<u4"),
    ]
)
_COMMANDS_DTYPE = np.dtype(
    [
        ("seq", "<u8"),
        ("heartbeat_wall_s", "<f8"),
        ("home_count", "<u8"),
        ("stop_count", "<u8"),
        ("resume_count", "<u8"),
        ("buttons", "<u4"),
        ("scaling_preset", "<u4"),
    ]
)
HEADER_OFFSET, STYLUS_OFFSET, COMMANDS_OFFSET, CHANNEL_SIZE = 0, 64, 192, 256
assert _HEADER_DTYPE.itemsize <= STYLUS_OFFSET - HEADER_OFFSET
assert _STYLUS_DTYPE.itemsize <= COMMANDS_OFFSET - STYLUS_OFFSET
assert _COMMANDS_DTYPE.itemsize <= CHANNEL_SIZE - COMMANDS_OFFSET


def _count(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not 0 <= value < 2**63:
        raise ConfigError(f"ConsoleCommands.{name} must be a count ≥ 0, got {value!r}")
    return int(value)


def _page_buttons(owner: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value & ~PAGE_BUTTONS:
        raise ConfigError(
            f"{owner}.buttons must be a bitmask of BUTTON_GRIPPER | BUTTON_CLUTCH ({PAGE_BUTTONS} at most), "
            f"got {value!r}"
        )
    return int(value)


def _heartbeat(owner: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ConfigError(f"{owner}.heartbeat_wall_s must be a wall time in s, got {value!r}")
    if not (math.isfinite(value) and value >= 0.0):
        raise ConfigError(f"{owner}.heartbeat_wall_s must be a finite wall time ≥ 0 s, got {value!r}")
    return float(value)


@dataclass(frozen=True, kw_only=True)
class ConsoleCommands:
    """The console's controls as the operator side acts on them (any device, not only the page's stylus).

    scaling_preset: the preset the page asks for ("micro", "normal", "macro"; None: no request).
    home_count, stop_count, resume_count: how often each button was pressed since the console started;
    the side acts when one grows. buttons: `BUTTON_GRIPPER | BUTTON_CLUTCH` held on the page, OR'd into
    the stylus's. heartbeat_wall_s: the console's wall clock when the controlling page last answered
    (0: no page controls).
    """

    scaling_preset: str | None = None
    home_count: int = 0
    stop_count: int = 0
    resume_count: int = 0
    buttons: int = 0
    heartbeat_wall_s: float = 0.0

    def __post_init__(self) -> None:
        if self.scaling_preset is not None and self.scaling_preset not in CONSOLE_PRESETS:
            raise ConfigError(
                f"ConsoleCommands.scaling_preset must be one of {list(CONSOLE_PRESETS)} or None, "
                f"got {self.scaling_preset!r}"
            )
        for name in ("home_count", "stop_count", "resume_count"):
            object.__setattr__(self, name, _count(name, getattr(self, name)))
        object.__setattr__(self, "buttons", _page_buttons("ConsoleCommands", self.buttons))
        object.__setattr__(self, "heartbeat_wall_s", _heartbeat("ConsoleCommands", self.heartbeat_wall_s))


@dataclass(frozen=True, kw_only=True)
class ConsoleStylusSample:
    """One sample of the page's stylus (the gizmo and its keyboard nudges), in the stylus frame.

    position_m (3,) metres, orientation the unit quaternion (w, x, y, z); buttons `BUTTON_GRIPPER |
    BUTTON_CLUTCH`; deadman_held the page's deadman control; heartbeat_wall_s the console's wall clock
    when the controlling page last answered; timestamp_s when the console wrote it (its clock's now());
    sample_count how many samples the console wrote so far (this one included). Arrays are read-only.
    """

    position_m: np.ndarray
    orientation: np.ndarray
    buttons: int
    deadman_held: bool
    heartbeat_wall_s: float
    timestamp_s: float
    sample_count: int = 0


class ConsoleInputChannel(SharedSegment):
    """A handle on the console's input segment (layout in the module docstring).

    The console session creates it (`create`) and alone may `unlink()` it; the console process writes
    both records; the virtual stylus and the operator side `attach` and read.
    """

    KIND = "console input channel"

    def __init__(self, shm: SharedMemory, owner: bool, max_retries: int = DEFAULT_MAX_RETRIES):
        if max_retries < 0:
            raise ConfigError(f"ConsoleInputChannel max_retries must be ≥ 0, got {max_retries}")
        super().__init__(shm, owner)
        buffer = shm.buf
        self._stylus = SeqlockRecord(buffer, STYLUS_OFFSET, _STYLUS_DTYPE, max_retries)
        self._commands = SeqlockRecord(buffer, COMMANDS_OFFSET, _COMMANDS_DTYPE, max_retries)
        self._last_stylus: ConsoleStylusSample | None = None
        self._last_stylus_seq = 0
        self._last_commands: ConsoleCommands | None = None
        self._last_commands_seq = 0

    @classmethod
    def create(cls, name: str | None = None, max_retries: int = DEFAULT_MAX_RETRIES) -> ConsoleInputChannel:
        """Create a new zeroed segment (a random name if None) and return its owning handle."""
        shm = SharedMemory(name=name, create=True, size=CHANNEL_SIZE)
        shm.buf[:CHANNEL_SIZE] = bytes(CHANNEL_SIZE)
        header = np.ndarray((), dtype=_HEADER_DTYPE, buffer=shm.buf, offset=HEADER_OFFSET)
        header["version"], header["size"] = LAYOUT_VERSION, CHANNEL_SIZE
        header["magic"] = MAGIC  # last: an attacher that sees the magic sees a complete header
        del header
        return cls(shm, owner=True, max_retries=max_retries)

    @classmethod
    def attach(cls, name: str, max_retries: int = DEFAULT_MAX_RETRIES) -> ConsoleInputChannel:
        """Return a non-owning handle on the existing segment `name`; DeviceError if it is not one."""
        try:
            shm = attach_untracked(name)
        except FileNotFoundError:
            raise DeviceError(
                f"no console input channel {name!r} in shared memory: start the console first "
                "(or run with --no-console and another --device)"
            ) from None
        found = None
        if shm.size >= _HEADER_DTYPE.itemsize:
            header = np.ndarray((), dtype=_HEADER_DTYPE, buffer=shm.buf, offset=HEADER_OFFSET)
            found = (int(header["magic"]), int(header["version"]), int(header["size"]))
            del header
        if found != (MAGIC, LAYOUT_VERSION, CHANNEL_SIZE) or shm.size < CHANNEL_SIZE:
            shm.close()
            raise DeviceError(
                f"shared memory {name!r} is not a DualTwin console input channel of layout {LAYOUT_VERSION} "
                f"(magic, version, size = {found}): check the name, or update both processes"
            )
        return cls(shm, owner=False, max_retries=max_retries)

    # --- the page's stylus: console → virtual stylus ---------------------------------------------

    def write_stylus(
        self,
        position_m: np.ndarray,
        orientation: np.ndarray,
        buttons: int,
        deadman_held: bool,
        heartbeat_wall_s: float,
        timestamp_s: float,
    ) -> None:
        """Publish the page's stylus (console side); ConfigError on a value a HapticState could not hold."""
        position = np.asarray(position_m, dtype=float).reshape(-1)
        if position.shape != (3,) or not np.isfinite(position).all():
            raise ConfigError(f"the console stylus position_m must be 3 finite metres, got {position_m!r}")
        q = np.asarray(orientation, dtype=float).reshape(-1)
        norm = float(np.sqrt(q @ q)) if q.shape == (4,) else math.nan
        if not 0.5 < norm < 1.5:  # HapticState's tolerance: the reader trusts what was written here
            raise ConfigError(
                f"the console stylus orientation must be a unit quaternion (w, x, y, z), got {orientation!r}"
            )
        buttons = _page_buttons("console stylus", buttons)
        heartbeat = _heartbeat("console stylus", heartbeat_wall_s)
        if not math.isfinite(timestamp_s):
            raise ConfigError(f"the console stylus timestamp_s must be finite, got {timestamp_s!r}")
        fields = self._stylus.fields
        self._stylus.begin_write()
        fields["timestamp_s"][...] = timestamp_s
        fields["heartbeat_wall_s"][...] = heartbeat
        fields["position_m"][...] = position
        fields["orientation"][...] = q / norm
        fields["buttons"][...] = buttons
        fields["flags"][...] = FLAG_DEADMAN_HELD if deadman_held else 0
        self._stylus.end_write()

    def stylus_seq(self) -> int:
        """Return the stylus record's sequence word (it changes with every write)."""
        return self._stylus.seq()

    def read_stylus(self) -> ConsoleStylusSample | None:
        """Return the page's newest stylus sample; None until the first one is written."""
        seq = self._stylus.read()
        if seq < 0 or seq == self._last_stylus_seq:
            return self._last_stylus  # retries ran out, or nothing new: the previous sample
        if seq == 0:
            return None
        s = self._stylus.scratch
        self._last_stylus = ConsoleStylusSample(
            position_m=frozen_copy(s["position_m"]),
            orientation=frozen_copy(s["orientation"]),
            buttons=int(s["buttons"]),
            deadman_held=bool(int(s["flags"]) & FLAG_DEADMAN_HELD),
            heartbeat_wall_s=float(s["heartbeat_wall_s"]),
            timestamp_s=float(s["timestamp_s"]),
            sample_count=seq // 2,
        )
        self._last_stylus_seq = seq
        return self._last_stylus

    # --- the page's commands: console → operator side -------------------------------------------

    def write_commands(self, commands: ConsoleCommands) -> None:
        """Publish the page's controls (console side)."""
        fields = self._commands.fields
        preset = 0 if commands.scaling_preset is None else CONSOLE_PRESETS.index(commands.scaling_preset) + 1
        self._commands.begin_write()
        fields["heartbeat_wall_s"][...] = commands.heartbeat_wall_s
        fields["home_count"][...] = commands.home_count
        fields["stop_count"][...] = commands.stop_count
        fields["resume_count"][...] = commands.resume_count
        fields["buttons"][...] = commands.buttons
        fields["scaling_preset"][...] = preset
        self._commands.end_write()

    def commands_seq(self) -> int:
        """Return the command record's sequence word: a reader compares it to act only on a change."""
        return self._commands.seq()

    def read_commands(self) -> ConsoleCommands | None:
        """Return the page's newest commands; None until the first are written."""
        seq = self._commands.read()
        if seq < 0 or seq == self._last_commands_seq:
            return self._last_commands
        if seq == 0:
            return None
        s = self._commands.scratch
        preset = int(s["scaling_preset"])
        self._last_commands = ConsoleCommands(
            scaling_preset=CONSOLE_PRESETS[preset - 1] if 1 <= preset <= len(CONSOLE_PRESETS) else None,
            home_count=int(s["home_count"]),
            stop_count=int(s["stop_count"]),
            resume_count=int(s["resume_count"]),
            buttons=int(s["buttons"]) & PAGE_BUTTONS,
            heartbeat_wall_s=max(0.0, float(s["heartbeat_wall_s"])),
        )
        self._last_commands_seq = seq
        return self._last_commands

    # --- lifecycle (close, unlink, the context manager: SharedSegment) ---------------------------

    def _release_views(self) -> None:
        self._stylus.release()
        self._commands.release()
