"""GL contexts kept from closed renderers for the next renderer: a new context's first use costs ~0.25 s.

Mesa's software rasteriser pays most of a renderer's cost at a context's first MjrContext (its
per-context set-up): measured on the 2-vCPU AMD EPYC VM, creating the EGL context took 2 ms,
its first MjrContext 0.245–0.27 s, and a later MjrContext in the same context 0.012–0.022 s. A process
that makes renderers one after another (the evaluations, calibration, the tests) pays that once per
context it keeps, not once per renderer.

A context in the pool is current in no thread (it is released when its renderer closes), so any thread
may take it. Each context belongs to one renderer at a time. EGL contexts are surfaceless and any size
fits; an OSMesa context draws into a buffer of its own size, so those are kept by size. The pool holds
at most `MAX_IDLE` contexts; it frees them at the interpreter's exit, and a forked child drops (never
uses) its parent's.
"""

from __future__ import annotations

import atexit
import os
import threading

MAX_IDLE = 4  # a process rarely has more renderers open at once; each idle EGL context holds a few MB
POOLED_BACKENDS = ("egl", "osmesa")  # the MUJOCO_GL backends whose contexts it can release

_lock = threading.Lock()
_idle: list[tuple[tuple[str, int, int], object]] = []  # (key, GLContext), the most recently closed last


def _key(backend: str, width: int, height: int) -> tuple[str, int, int]:
    return (backend, width, height) if backend == "osmesa" else (backend, 0, 0)


def acquire(backend: str, width: int, height: int):
    """Return a GL context current in this thread: an idle one of this backend (and size) or a new one."""
    key = _key(backend, width, height)
    context = None
    if backend in POOLED_BACKENDS:
        with _lock:
            for i in range(len(_idle) - 1, -1, -1):
                if _idle[i][0] == key:
                    context = _idle.pop(i)[1]
                    break
    if context is None:
        from mujoco import gl_context

        context = gl_context.GLContext(width, height)
    context.make_current()
    return context


def release(context, backend: str, width: int, height: int, free_objects) -> None:
    """Give back a renderer's context: `free_objects()` frees its GL objects while it is current here.

    The context goes to the pool, or is freed: a backend the pool does not know, or a context current in
    another thread (its renderer closed from a thread that did not render), which cannot be made current
    here and goes with its objects.
    """
    try:
        context.make_current()
    except Exception:  # noqa: BLE001 - EGL raises its GLError, OSMesa a RuntimeError
        _make_none_current(backend)  # with no context current, freeing the objects' ids touches no other's
        free_objects()
        context.free()
        return
    free_objects()
    if backend not in POOLED_BACKENDS:
        context.free()
        return
    _make_none_current(backend)
    evicted = None
    with _lock:
        _idle.append((_key(backend, width, height), context))
        if len(_idle) > MAX_IDLE:
            evicted = _idle.pop(0)[1]
    if evicted is not None:
        evicted.free()


def idle_count() -> int:
    """How many contexts wait in the pool."""
    with _lock:
        return len(_idle)


def free_idle() -> None:
    """Free every idle context (at the interpreter's exit, while the GL libraries are still loaded)."""
    with _lock:
        contexts = [context for _, context in _idle]
        _idle.clear()
    for context in contexts:
        context.free()


def _make_none_current(backend: str) -> None:
    if backend == "egl":
        from mujoco import egl

        egl.EGL.eglMakeCurrent(
            egl.EGL_DISPLAY, egl.EGL.EGL_NO_SURFACE, egl.EGL.EGL_NO_SURFACE, egl.EGL.EGL_NO_CONTEXT
        )
    elif backend == "osmesa":
        from OpenGL import GL, osmesa

        osmesa.OSMesaMakeCurrent(None, None, GL.GL_FLOAT, 0, 0)


def _forget_after_fork() -> None:
    global _lock
    _lock = threading.Lock()  # the parent's may have been held by another thread at the fork
    for _, context in _idle:
        context._context = None  # mujoco's handle: its free() (and __del__) then leaves the parent's alone
    _idle.clear()


atexit.register(free_idle)
os.register_at_fork(after_in_child=_forget_after_fork)
