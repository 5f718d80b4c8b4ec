"""A worker process that ends with the process that started it, however that one ends.

A process pool's workers (`experiment`'s runs) wait for work from their parent; when the parent dies by a
signal it does not catch (SIGTERM, SIGKILL, the OOM killer), nothing tells them, and each goes on with its
run, minutes of CPU for a result nobody reads. On Linux the kernel can send a process a signal when its
parent ends (prctl PR_SET_PDEATHSIG); `die_with_parent` asks for SIGTERM. Elsewhere it does nothing.

The signal follows the *thread* that started the worker: start workers from a thread that lives as long as
the pool (the main thread).
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys

_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
_PR_GET_PDEATHSIG = 2


def _prctl():
    return ctypes.CDLL(None, use_errno=True).prctl


def die_with_parent(parent_pid: int) -> None:
    """Have the kernel send this process SIGTERM when its parent ends; exit now if it has already ended.

    parent_pid: the parent's pid as the parent saw it (os.getpid() there), to catch a parent that ended
    before the request was made (the process has then been re-parented and would never get the signal).
    """
    if not sys.platform.startswith("linux"):
        return
    if _prctl()(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
    if os.getppid() != parent_pid:
        os._exit(0)  # the parent is gone already: nobody would read this worker's work


def parent_death_signal() -> int:
    """Return the signal this process gets when its parent ends (0: none; always 0 off Linux)."""
    if not sys.platform.startswith("linux"):
        return 0
    value = ctypes.c_int(0)
    if _prctl()(_PR_GET_PDEATHSIG, ctypes.byref(value), 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_GET_PDEATHSIG) failed")
    return value.value
