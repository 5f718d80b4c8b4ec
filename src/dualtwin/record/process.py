"""The recorder's process: drains each side's ring into one MCAP file, out of the loops' way.

`RecorderProcess(path, sides)` makes one ring per side (record/ring.py) and starts the writer process
on them; a side, in this process or another, attaches its ring by name (`ring_name(side)`) and puts its
records there (sides/recording.py). `close()` lets the writer drain what is left, finish the file
(its summary and footer) and report what it wrote.

The writer runs on SCHED_IDLE (`WriterPriority`, runtime/cpu_share.py): a loop that wakes while it
runs takes the CPU at once. At nice +10 alone it did not: a loop woken on the writer's core waited until
the writer's slice ran out, up to a millisecond (measured with the scheduler's trace points beside the
demo: 77 loop wake-ups in 10 s delayed > 0.5 ms by the writer at nice +10, 10 on SCHED_IDLE, with the
same writer CPU time on the operator's core). SCHED_IDLE alone has no floor, though: a machine busy with
normal tasks would starve the writer until its rings overflow. So once a ring is `floor_fill` full the
writer leaves SCHED_IDLE for nice +10 (~1/10 of a nice-0 loop's weight: it gets the CPU the loops
leave, and never none) until the rings are nearly empty again, and it drains the last records at nice
+10 too. Where the OS would not let it leave SCHED_IDLE (no CAP_SYS_NICE, RLIMIT_NICE too low) it stays at
nice +10 throughout, and its report says so. A ring that fills all the same drops records (counted),
never a loop's tick. The report has each ring's high-water mark.
"""

from __future__ import annotations

import contextlib
import logging
import os
import resource
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Self

from dualtwin.errors import ConfigError, DualTwinError
from dualtwin.record.ring import RecordRing
from dualtwin.record.schemas import SIDES
from dualtwin.runtime.child_start import child_context

RING_BYTES = 8 * 1024 * 1024  # per side: minutes of a side's records (benchmarks/recording.py: headroom)
DRAIN_EVERY_S = 0.02  # how often the writer looks at the rings
DRAIN_BYTES = 64 * 1024  # records taken at a time: between two takes the writer looks at the rings' fill
WRITER_NICENESS = 10
CLOSE_TIMEOUT_S = 120.0  # the writer's last drain and the summary (a long session's indexes)

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class WriterPriority:
    """How the writer's process stays out of the loops' way (module doc).

    idle: SCHED_IDLE while every ring is less than floor_fill full (where the OS lets it leave SCHED_IDLE
    again; else nice alone); niceness: its nice value, its policy above floor_fill (and without idle);
    floor_fill: the fraction of a ring at which it leaves SCHED_IDLE, back once all are under a quarter
    of it; cores: the cores it runs on (None: its parent's).
    """

    idle: bool = True
    niceness: int = WRITER_NICENESS
    floor_fill: float = 0.25
    cores: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        if not 0 <= self.niceness <= 19:
            raise ConfigError(f"the writer's niceness must be in [0, 19], got {self.niceness}")
        if not 0.0 < self.floor_fill < 1.0:
            raise ConfigError(f"floor_fill is a fraction of a ring in (0, 1), got {self.floor_fill}")
        if self.cores is not None and not self.cores:
            raise ConfigError("the writer's cores: None (its parent's) or at least one")


@dataclass
class RecorderReport:
    """What the writer did: the file, its size, the messages written, the records each side put and
    dropped, each ring's high-water mark (bytes waiting at the fullest moment the writer saw), and how
    it ran (its policy, how often it left SCHED_IDLE to catch up, its CPU time)."""

    path: str
    bytes: int = 0
    messages: int = 0
    dropped: dict[str, int] = field(default_factory=dict)
    records: dict[str, int] = field(default_factory=dict)
    high_water_bytes: dict[str, int] = field(default_factory=dict)
    ring_bytes: int = 0
    policy: str = ""
    floor_entries: int = 0
    cpu_s: float = 0.0


class _WriterScheduling:
    """The writer's policy as it goes: SCHED_IDLE below the floor, nice above it (module doc)."""

    def __init__(self, priority: WriterPriority):
        from dualtwin.runtime.cpu_share import may_leave_idle_policy, renice_process, set_idle_policy

        self._set_idle = set_idle_policy
        self.floor_fill = priority.floor_fill
        self.floor_entries = 0
        self.idle = False
        if priority.cores is not None:
            with contextlib.suppress(OSError):
                os.sched_setaffinity(0, priority.cores)
        nice = os.getpriority(os.PRIO_PROCESS, 0)
        with contextlib.suppress(OSError):
            nice = renice_process(priority.niceness)
        if priority.idle and may_leave_idle_policy():
            with contextlib.suppress(OSError):
                set_idle_policy(True)
                self.idle = True
        self.uses_idle = self.idle
        if self.idle:
            self.policy = f"SCHED_IDLE, nice {nice} above {priority.floor_fill:.0%} of a ring"
        elif priority.idle:
            self.policy = f"nice {nice} (SCHED_IDLE not used: leaving it needs CAP_SYS_NICE or RLIMIT_NICE)"
        else:
            self.policy = f"nice {nice}"

    def fill(self, fill: float) -> None:
        """Follow the fullest ring's fill (a fraction of it): leave SCHED_IDLE above the floor, come back
        well under it."""
        if not self.uses_idle:
            return
        if self.idle and fill >= self.floor_fill:
            self.catch_up()
            self.floor_entries += not self.idle
        elif not self.idle and fill < self.floor_fill / 4:
            self._set_idle(True)
            self.idle = True

    def catch_up(self) -> None:
        """Leave SCHED_IDLE for the nice level (at the floor, or for the last drain)."""
        if self.idle and self.uses_idle:
            try:
                self._set_idle(False)
            except OSError as exc:  # refused after all: stay, and say so (the report's policy)
                self.uses_idle = False
                self.policy += f"; could not leave SCHED_IDLE ({exc}): no floor"
                return
            self.idle = False


def _writer_main(
    path: str,
    ring_names: dict[str, str],
    metadata: dict,
    stop,
    out,
    ros2: bool = False,
    priority: WriterPriority | None = None,
) -> None:
    from dualtwin.record.writer import SessionWriter

    scheduling = _WriterScheduling(priority or WriterPriority())
    rings = {side: RecordRing.attach(name) for side, name in ring_names.items()}
    writer = SessionWriter(path, ros2=ros2)
    try:
        for name, data in metadata.items():
            writer.metadata(name, data)
        while True:
            stopping = stop.is_set()  # read before the drain: a record put before stop is drained
            took = 0
            for side, ring in rings.items():
                while True:
                    if stop.is_set():
                        scheduling.catch_up()  # the last records at nice: close() waits on them
                    else:
                        scheduling.fill(max(r.pending_bytes / r.capacity_bytes for r in rings.values()))
                    records = ring.drain(max_bytes=DRAIN_BYTES)
                    for kind, payload in records:
                        writer.take(side, kind, payload)
                    took += len(records)
                    if not records or ring.pending_bytes < DRAIN_BYTES:
                        break
            if stopping and not took:
                break
            # On a timer, records or not: some 50 wake-ups a second, not one per record that came while
            # the last ones were written (a ring with more than DRAIN_BYTES waiting is drained on above).
            stop.wait(DRAIN_EVERY_S)
        dropped = {side: ring.dropped for side, ring in rings.items()}
        put = {side: ring.records_put for side, ring in rings.items()}
        high_water = {side: ring.high_water_bytes for side, ring in rings.items()}
        usage = resource.getrusage(resource.RUSAGE_SELF)
        report = RecorderReport(
            path,
            dropped=dropped,
            records=put,
            high_water_bytes=high_water,
            ring_bytes=min(ring.capacity_bytes for ring in rings.values()),
            policy=scheduling.policy,
            floor_entries=scheduling.floor_entries,
            cpu_s=round(usage.ru_utime + usage.ru_stime, 3),
        )
        writer.metadata(
            "recorder",
            {
                **{f"{side}_records_dropped": str(n) for side, n in dropped.items()},
                **{f"{side}_records": str(n) for side, n in put.items()},
                **{f"{side}_ring_high_water_bytes": str(n) for side, n in high_water.items()},
                **{f"{side}_ring_bytes_put": str(ring.bytes_put) for side, ring in rings.items()},
                "ring_bytes": str(report.ring_bytes),
                "writer_policy": report.policy,
                "writer_floor_entries": str(report.floor_entries),
                "writer_cpu_s": str(report.cpu_s),
                "writer_pid": str(os.getpid()),  # to find it in a scheduler trace
            },
        )
        writer.close()
        report.bytes, report.messages = Path(path).stat().st_size, writer.messages_written
        out.send(report)
    except BaseException as exc:
        out.send(exc)
        raise
    finally:
        writer.close()
        for ring in rings.values():
            ring.close()


class RecorderProcess:
    """One MCAP file of a session: a ring per side and the writer process draining them."""

    def __init__(
        self,
        path: str | Path,
        sides: tuple[str, ...] = SIDES,
        ring_bytes: int = RING_BYTES,
        metadata: dict[str, dict[str, str]] | None = None,
        ros2: bool = False,
        priority: WriterPriority | None = None,
    ):
        """Start the writer on path; metadata: records written first (name → string values); ros2
        (`--record-ros2`): the ROS 2 channels too; priority: how the writer yields to the loops (None:
        `WriterPriority()`)."""
        unknown = set(sides) - set(SIDES)
        if unknown or not sides:
            raise ConfigError(f"a recording's sides are among {SIDES}, got {sides}")
        self.path = Path(path)
        if self.path.suffix != ".mcap":
            raise ConfigError(f"a recording is an .mcap file, got {self.path}")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._rings = {side: RecordRing.create(ring_bytes) for side in sides}
        context = child_context()
        self._stop = context.Event()
        self._reader, writer_end = context.Pipe(duplex=False)
        names = {side: ring.name for side, ring in self._rings.items()}
        self._process = context.Process(
            target=_writer_main,
            args=(str(self.path), names, dict(metadata or {}), self._stop, writer_end, ros2, priority),
            name="dualtwin-recorder",
            daemon=True,
        )
        self._process.start()
        writer_end.close()
        self.report: RecorderReport | None = None

    def ring_name(self, side: str) -> str:
        """Return the name of the side's ring, for `RecordRing.attach` in the side's process."""
        return self._rings[side].name

    def ring(self, side: str) -> RecordRing:
        """Return the side's ring (for a side in this process)."""
        return self._rings[side]

    def close(self, timeout_s: float = CLOSE_TIMEOUT_S) -> RecorderReport:
        """Let the writer drain the rings and finish the file; return its report (idempotent)."""
        if self.report is not None:
            return self.report
        self._stop.set()
        try:
            if not self._reader.poll(timeout_s):
                raise DualTwinError(
                    f"the recorder did not finish {self.path} within {timeout_s:g} s: the file may lack its "
                    "summary (`dualtwin report` says what is missing)"
                )
            result = self._reader.recv()
            if isinstance(result, BaseException):
                raise DualTwinError(f"the recorder failed writing {self.path}: {result}") from result
            self.report = result
            return result
        finally:
            self._process.join(timeout=10.0)
            if self._process.is_alive():
                self._process.terminate()
            for ring in self._rings.values():
                ring.close()
                with contextlib.suppress(FileNotFoundError):
                    ring.unlink()

    def __enter__(self) -> Self:
        """Return the recorder."""
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        """Finish the file (also after an error: what was recorded is kept)."""
        try:
            self.close()
        except DualTwinError:
            if exc is None:
                raise
            logger.exception("the recording could not be finished")
