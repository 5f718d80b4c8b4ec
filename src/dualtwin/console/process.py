"""The console's process: viser serving the page, beside the operator side and never inside it.

viser runs threads and an asyncio loop; in the operator process they would take the GIL from loop 1 for
up to the switch interval (5 ms) at a time. So the console is a spawned process placed below the loops
(`place_console`), before viser starts its threads, which inherit it:

- nice +10, and where cgroup v2 allows a low `cpu.weight` (runtime/cpu_share.py, as perception's
  process): on a busy machine it gets a bounded share below the loops, and never zero;
- SCHED_BATCH: the scheduler treats it as a batch job, so its 30 Hz wake-ups never preempt a loop that
  is running (under SCHED_OTHER a sleeper that wakes may), while it keeps its fair share;
- off the operator side's core where there are two or more (the core `dualtwin demo` pins loop 1 and
  its device loop to, runtime/affinity.py): its steps and viser's encoding then queue behind the remote
  side's servo loop, at nice +10, instead of behind loop 1.

It talks to the operator side only through the two shared-memory segments (sides/console_feed.py,
haptics/console_input.py).
A failure in it reaches the parent as a `ChildFailure` (runtime/children.py), logged with its traceback.
"""

from __future__ import annotations

import contextlib
import io
import logging
import multiprocessing
import os
import signal
from pathlib import Path
from types import TracebackType
from typing import Self

from dualtwin.console.options import ConsoleOptions
from dualtwin.errors import ConfigError, DeviceError
from dualtwin.runtime.affinity import pin_process, plan_side_cores, usable_cores
from dualtwin.runtime.child_start import child_context
from dualtwin.runtime.children import ChildFailure, logged_target
from dualtwin.runtime.clock import REAL_CLOCK
from dualtwin.runtime.cpu_share import DEFAULT_CPU_WEIGHT, lower_cgroup_weight, renice_process
from dualtwin.sides.console_feed import ConsoleChannels
from dualtwin.twin.scene_config import SceneConfig

# viser's stop waits for its server's connections: a browser's spare one ends within access.py's
# OPENING_TIMEOUT_S (3 s); a loaded machine stretches it.
STOP_TIMEOUT_S = 10.0
PROCESS_NAME = "the console process"

logger = logging.getLogger(__name__)


def lower_console_priority(niceness: int, cpu_weight: int | None = DEFAULT_CPU_WEIGHT) -> str:
    """Give this process a bounded CPU share below the loops (nice, cgroup weight); return what applied."""
    applied = [f"nice {renice_process(niceness)}"] if niceness > 0 else []
    if cpu_weight is not None and lower_cgroup_weight(cpu_weight) is not None:
        applied.append(f"cpu.weight {cpu_weight}")
    return ", ".join(applied) or "unchanged"


def console_cores(cores: tuple[int, ...]) -> tuple[int, ...]:
    """Return the cores the console may use out of `cores`: all but the operator side's (the first, as
    `plan_side_cores` gives it) where there are two or more; all of them otherwise."""
    plan = plan_side_cores(cores)
    return cores if plan is None else tuple(c for c in sorted(set(cores)) if c not in plan.operator)


def batch_scheduling() -> bool:
    """Put every thread of this process on SCHED_BATCH at its nice value; return whether the OS did."""
    if not hasattr(os, "SCHED_BATCH"):
        return False
    tasks = Path("/proc/self/task")
    threads = [int(t.name) for t in tasks.iterdir()] if tasks.is_dir() else [0]
    try:
        for tid in threads:
            with contextlib.suppress(ProcessLookupError):  # the thread has ended meanwhile
                os.sched_setscheduler(tid, os.SCHED_BATCH, os.sched_param(0))
    except OSError:
        return False
    return True


def place_console(niceness: int, cpu_weight: int | None = DEFAULT_CPU_WEIGHT) -> str:
    """Put this process below the loops (module docstring); return what applied, e.g.
    "nice 10, SCHED_BATCH, cores 1"."""
    applied = [] if (lowered := lower_console_priority(niceness, cpu_weight)) == "unchanged" else [lowered]
    if batch_scheduling():
        applied.append("SCHED_BATCH")
    cores = usable_cores()
    wanted = console_cores(cores)
    if cores and wanted != cores:
        pinned = pin_process(wanted)
        applied.append("cores " + " ".join(str(c) for c in pinned))
    return ", ".join(applied) or "unchanged"


def console_process_main(
    options: ConsoleOptions, scene: SceneConfig, channels: ConsoleChannels, conn, stop
) -> None:
    """The console process: attach the segments, serve, run the update loop until `stop` or the parent ends.

    Sends ("ready", url, priority) once it serves; ("config_error", message) for a ConfigError (a taken
    port); ("error", ChildFailure) for anything else.
    """
    from dualtwin.console.server import ConsoleServer
    from dualtwin.haptics.console_input import ConsoleInputChannel
    from dualtwin.sides.console_feed import ConsoleFeed

    # Ctrl-C reaches the whole process group: the session stops this process through `stop`, after the run.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    server = feed = inputs = None
    parent = multiprocessing.parent_process()
    try:
        priority = place_console(options.niceness)
        feed = ConsoleFeed.attach(channels.feed_name)
        inputs = ConsoleInputChannel.attach(channels.input_name)
        server = ConsoleServer(options, scene, feed, inputs)
        conn.send(("ready", server.url, priority))
        server.serve(stop, parent_alive=lambda: parent is None or parent.is_alive())
    except ConfigError as exc:
        conn.send(("config_error", str(exc)))
    except BaseException as exc:  # noqa: BLE001 - whatever it is, the parent must hear of it
        conn.send(("error", ChildFailure.capture(PROCESS_NAME, exc)))
        raise SystemExit(1) from None
    finally:
        if server is not None:
            with contextlib.redirect_stdout(io.StringIO()):  # viser prints "Server stopped" to stdout
                server.close()
        for segment in (feed, inputs):
            if segment is not None:
                segment.close()


class ConsoleProcess:
    """The parent's handle on the console process (spawned): start, wait until it serves, stop.

    Usage (console/session.py does this)::

        with ConsoleProcess(options, scene, channels) as console:
            console.wait_ready()   # DeviceError (or ConfigError: a taken port) if it does not serve
            print(console.url)

    `check()` raises DeviceError with the child's message if it failed or died meanwhile.
    """

    def __init__(self, options: ConsoleOptions, scene: SceneConfig, channels: ConsoleChannels):
        self.options = options
        context = child_context()
        self._stop = context.Event()
        self._conn, child_conn = context.Pipe(duplex=False)
        target, args = logged_target(console_process_main, options, scene, channels, child_conn, self._stop)
        self._process = context.Process(target=target, args=args, name="dualtwin-console", daemon=True)
        self._child_conn = child_conn
        self.url: str | None = None
        self.priority = ""
        self._stopped = False

    def start(self) -> None:
        """Start the process (it builds the scene and starts serving; `wait_ready` waits for that)."""
        self._process.start()
        self._child_conn.close()  # the child holds its end: EOF here when it dies

    @property
    def pid(self) -> int | None:
        """The process's id once started (None before)."""
        return self._process.pid

    def is_alive(self) -> bool:
        """Return whether the process is running."""
        return self._process.is_alive()

    def wait_ready(self) -> str:
        """Block until the console serves; return its URL. ConfigError (a taken port) or DeviceError."""
        deadline = REAL_CLOCK.now() + self.options.start_timeout_s
        while REAL_CLOCK.now() < deadline:
            if self._conn.poll(0.2):
                try:
                    message = self._conn.recv()
                except EOFError:
                    self._fail(f"it exited with code {self._process.exitcode} while starting")
                self._take(message)
                if self.url is not None:
                    return self.url
            elif not self._process.is_alive():
                self._fail(f"it exited with code {self._process.exitcode} while starting")
        self._fail(f"it was not serving within {self.options.start_timeout_s:g} s")

    def _take(self, message) -> None:
        kind = message[0]
        if kind == "ready":
            self.url, self.priority = message[1], message[2]
            logger.info("console serving at %s (%s)", self.url, self.priority)
        elif kind == "config_error":
            raise ConfigError(message[1])
        elif kind == "error":
            self._fail(message[1].exception, message[1])

    def check(self) -> None:
        """Raise DeviceError if the process failed or died (a poll, no waiting)."""
        while self._conn.poll():
            try:
                self._take(self._conn.recv())
            except EOFError:
                break
        if self._process.pid is not None and not self._process.is_alive() and self._process.exitcode != 0:
            self._fail(f"it exited with code {self._process.exitcode}")

    def _fail(self, reason: str, failure: ChildFailure | None = None):
        if failure is not None:
            failure.log(logger)
        else:
            logger.error("the console process failed: %s", reason)
        raise DeviceError(f"the console process failed: {reason}. Run with --no-console to go on without it.")

    def stop(self) -> None:
        """Stop the process and wait for it (killed after STOP_TIMEOUT_S); safe to call twice."""
        if self._stopped:
            return
        self._stopped = True
        self._stop.set()
        try:  # a console that failed during the run is logged (with its traceback), not raised
            self.check()
        except (DeviceError, ConfigError) as exc:
            logger.warning("%s", exc)
        if self._process.pid is None:  # never started
            self._conn.close()
            return
        self._process.join(STOP_TIMEOUT_S)
        if self._process.is_alive():
            self._process.kill()
            self._process.join()
            logger.warning("the console process did not stop within %g s and was killed", STOP_TIMEOUT_S)
        self._conn.close()

    def __enter__(self) -> Self:
        """Start the process and return self."""
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        """Stop the process."""
        self.stop()
