"""How a child process starts: forked from a clean fork server that has its parent's modules imported.

Every child of ours (the two sides, perception, the simulated robot, the console, the recorder, the
device loop) must start clean: no GL context, no threads and no numba state of its parent, since a
process forked from one with threads can deadlock in a lock some other thread held. `spawn` gives that
with a fresh interpreter per child, which then imports its modules: ~2–3 CPU-s a child here (numba,
MuJoCo, OpenCV and ours), paid again by each side, each perception process, each test's child.

`forkserver` gives the same clean start for a fraction of that: once per parent process, at its first
child, a fresh interpreter (the fork server) starts and imports the `dualtwin` modules the parent has
imported by then; each child is then a fork of that server, single-threaded and with no GL context,
whose imports are done. A child still imports, on start, whatever its target needs beyond them.

That pays where a process that has imported the stack starts the children that need it: the demo, the
evaluations and a test process starting the sides, the robot process, the console. A child's own
children (the operator's device loop, the remote's perception process) are spawned instead: a server
of the child's would import the whole side it has imported (~2.2 s for the operator), where the device
loop, spawned, imports only its own few modules (~0.4 s); perception's imports are its own either way.

What a child inherits from the fork server rather than from its parent at the child's start: the
environment, the working directory, the CPU affinity and the nice level, as they were when the server
started (the parent's first child). Our children set their own affinity and share (runtime/affinity.py,
cpu_share.py), and none of our code changes the environment after it has started a child. The child's
`multiprocessing.parent_process()` is still its real parent (its sentinel closes when that one ends);
`os.getppid()` is the fork server's pid, which the server's end follows: the server exits when its parent
does, so a watch on the parent pid (robot/sim_process.py) still fires.

The server takes requests on a Unix socket of mode 0600 in a folder of mode 0700 (multiprocessing's own
temporary folder): another user's process cannot reach it; one of the same user could already do whatever
the server can (ptrace, signals, the shared memory), so no one new can start code in a child.

`die_with_parent` (runtime/parent_death.py) asks the kernel to signal the child when its *parent pid*
ends, which here would be the fork server: the experiment's run pool, which relies on it, keeps `spawn`.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.context
import multiprocessing.forkserver
import sys
from collections.abc import Sequence

START_METHOD = "forkserver"
NESTED_START_METHOD = "spawn"  # a child's own children (the module doc says why)


def child_context(start_method: str | None = None) -> multiprocessing.context.BaseContext:
    """Return the multiprocessing context our child processes start from (the module doc says why).

    In a process that is not itself a multiprocessing child: the fork server's, which (started at this
    process's first child) imports the `dualtwin` modules this process has imported by the time of this
    call (the last call before that child wins). In a child: `spawn`. `start_method` names one of
    multiprocessing's methods instead.
    """
    if start_method is None and multiprocessing.parent_process() is not None:
        start_method = NESTED_START_METHOD
    if start_method is not None and start_method != START_METHOD:
        return multiprocessing.get_context(start_method)
    context = multiprocessing.get_context(START_METHOD)
    context.set_forkserver_preload(preloaded_modules())
    return context


def start_child_server(modules: Sequence[str]) -> None:
    """Start this process's fork server now, importing `modules`, while this process goes on with its own.

    A command that will start children (the demo) calls this before it imports the stack itself: the
    server's imports then run beside the command's (two cores: ~2 s sooner to the first child) instead of
    after them. The server keeps this preload: `child_context()` calls made later change nothing. In a
    multiprocessing child (whose children are spawned) it does nothing.
    """
    if multiprocessing.parent_process() is not None:
        return
    context = multiprocessing.get_context(START_METHOD)
    context.set_forkserver_preload(["__main__", *modules])
    multiprocessing.forkserver.ensure_running()


def preloaded_modules() -> list[str]:
    """Return the fork server's preload: `__main__`, then the `dualtwin` modules this process has imported.

    `__main__` is what multiprocessing itself preloads (a script run by path, imported as `__mp_main__`,
    so that its functions can be a child's target, as with `spawn`); `dualtwin.__main__` is left out (it
    runs the command line when imported).
    """
    ours = sorted(
        name
        for name in tuple(sys.modules)
        if (name == "dualtwin" or name.startswith("dualtwin.")) and name != "dualtwin.__main__"
    )
    return ["__main__", *ours]
