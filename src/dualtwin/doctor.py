"""`dualtwin doctor`: what this machine can do, and what to do about each missing piece."""

from __future__ import annotations

import ctypes
import ctypes.util
import importlib
import os
import subprocess
import sys
from dataclasses import dataclass


@dataclass(frozen=True)
class Check:
    """One capability: whether it works, what was found, and what to do when it does not."""

    name: str
    ok: bool
    detail: str
    fix: str = ""
    required: bool = False


_PROBE_GL = """
import mujoco
from mujoco import gl_context
ctx = gl_context.GLContext(64, 64)
ctx.make_current()
model = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size="1"/></worldbody></mujoco>')
mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
from OpenGL import GL
print(GL.glGetString(GL.GL_RENDERER).decode())
"""


def check_gl_backend(backend: str) -> Check:
    """Try to create an offscreen MuJoCo context with MUJOCO_GL=backend, in a child process."""
    library = {"egl": "EGL", "osmesa": "OSMesa"}[backend]
    if ctypes.util.find_library(library) is None:
        return Check(f"rendering ({backend})", False, f"lib{library} not found", _gl_fix(backend))
    env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
    try:
        out = subprocess.run(
            [sys.executable, "-c", _PROBE_GL], env=env, capture_output=True, text=True, timeout=60
        )
    except subprocess.TimeoutExpired:
        return Check(f"rendering ({backend})", False, "timed out creating a context", _gl_fix(backend))
    if out.returncode == 0:
        return Check(f"rendering ({backend})", True, out.stdout.strip().splitlines()[-1])
    last = (out.stderr.strip().splitlines() or ["unknown error"])[-1]
    return Check(f"rendering ({backend})", False, last[:120], _gl_fix(backend))


def _gl_fix(backend: str) -> str:
    if backend == "egl":
        return "apt-get install libegl1 libgl1-mesa-dri (then MUJOCO_GL=egl)"
    return "apt-get install libosmesa6 (then MUJOCO_GL=osmesa)"


def _import(module: str) -> tuple[object | None, str]:
    try:
        return importlib.import_module(module), ""
    except Exception as exc:  # vendor modules fail in many ways (ImportError, OSError for native libraries)
        return None, f"{type(exc).__name__}: {exc}"[:120]


def check_openhaptics() -> Check:
    """The OpenHaptics SDK (libHD.so) that pyOpenHaptics loads at import."""
    path = ctypes.util.find_library("HD")
    try:
        ctypes.CDLL(path or "libHD.so")
        found = True
    except OSError:
        found = False
    if not found:
        return Check(
            "OpenHaptics SDK (Geomagic Touch)",
            False,
            "libHD.so not found",
            "install the OpenHaptics SDK for Linux from 3D Systems, or use a virtual stylus",
        )
    module, err = _import("pyOpenHaptics.hd")
    if module is None:
        return Check(
            "OpenHaptics SDK (Geomagic Touch)",
            False,
            f"libHD.so found; pyOpenHaptics: {err}",
            "pip install 'dualtwin[touch]'",
        )
    return Check("OpenHaptics SDK (Geomagic Touch)", True, f"libHD.so at {path or 'libHD.so'}")


def check_realsense() -> Check:
    """pyrealsense2 and the RealSense devices it sees."""
    rs, err = _import("pyrealsense2")
    if rs is None:
        return Check("RealSense (pyrealsense2)", False, err, "pip install 'dualtwin[realsense]'")
    try:
        devices = [d.get_info(rs.camera_info.name) for d in rs.context().query_devices()]
    except Exception as exc:  # librealsense raises its own error type
        return Check(
            "RealSense (pyrealsense2)",
            False,
            f"cannot query devices: {exc}"[:120],
            "check the USB 3 connection and udev rules (librealsense's setup_udev_rules.sh)",
        )
    if not devices:
        return Check(
            "RealSense (pyrealsense2)", True, "library present, no device connected (recordings still play)"
        )
    return Check("RealSense (pyrealsense2)", True, ", ".join(devices))


def check_module(name: str, module: str, extra: str) -> Check:
    """A Python package that an extra installs."""
    mod, err = _import(module)
    if mod is None:
        return Check(name, False, err, f"pip install 'dualtwin[{extra}]'")
    return Check(name, True, f"version {getattr(mod, '__version__', 'unknown')}")


def check_onnxruntime() -> Check:
    """onnxruntime, which runs the known-object detector."""
    ort, err = _import("onnxruntime")
    if ort is None:
        return Check("onnxruntime (known-object detector)", False, err, "pip install onnxruntime")
    return Check(
        "onnxruntime (known-object detector)",
        True,
        f"version {ort.__version__}, providers {', '.join(ort.get_available_providers())}",
    )


# The real-time check's demo: long enough that its first second's start-up weighs little.
REAL_TIME_DEMO_S = 6.0


def check_real_time(run_demo=None, duration_s: float = REAL_TIME_DEMO_S) -> Check:
    """Whether this machine keeps the demo's loops in real time: a default demo of duration_s, both sides'
    processes as `dualtwin demo` runs them, judged as its summary judges a run (REAL_TIME_MISSED_RATIO of
    each loop's ticks missed at most). `run_demo` (experiments/demo.py's by default) runs it."""
    from dualtwin.experiments.demo import DemoConfig
    from dualtwin.runtime.deadline import REAL_TIME_MISSED_RATIO

    if run_demo is None:
        from dualtwin.experiments.demo import run_demo
    name = "real time (loop 1 1 kHz, servo 500 Hz)"
    summary, _ = run_demo(DemoConfig(duration_s=duration_s))
    loop1, servo = summary.loop1_missed_ratio, summary.servo_missed_ratio
    p99 = f"{summary.loop1_p99_ms:.2f} ms" if summary.loop1_p99_ms is not None else "n/a"
    detail = (
        f"a {duration_s:g} s demo missed {100 * loop1:.1f} % of loop 1's ticks (stylus → DT1 p99 {p99}) "
        f"and {100 * servo:.1f} % of the servo loop's"
    )
    late = [
        f"{what} missed over {100 * REAL_TIME_MISSED_RATIO:g} % of its ticks ({effect})"
        for what, ratio, effect in (
            ("loop 1", loop1, "a missed tick steps DT1 and the stylus's force late"),
            ("the servo loop", servo, "a missed tick leaves the robot without a new target"),
        )
        if ratio > REAL_TIME_MISSED_RATIO
    ]
    if not late:
        return Check(name, True, detail)
    return Check(name, False, detail, "; ".join(late) + ": close other programs or use a faster machine")


def run_checks(real_time: bool = False) -> list[Check]:
    """Return every check, rendering first; with real_time, the real-time check last (a demo's seconds)."""
    checks = [check_gl_backend("egl"), check_gl_backend("osmesa")]
    if not any(c.ok for c in checks):
        checks[0] = Check(checks[0].name, False, checks[0].detail, checks[0].fix, required=True)
    checks += [
        check_openhaptics(),
        check_realsense(),
        check_module("ur_rtde (real UR robot)", "rtde_control", "ur"),
        check_module("zenoh (multi-site link)", "zenoh", "zenoh"),
        check_module("rosbags (--ros2, --record-ros2)", "rosbags", "ros2"),
        check_onnxruntime(),
        check_module("ultralytics (detector training)", "ultralytics", "train"),
    ]
    if real_time and any(c.ok for c in checks if c.name.startswith("rendering")):
        checks.append(check_real_time())
    return checks


def format_report(checks: list[Check]) -> str:
    """Return the checks as an aligned table with a what-to-do line under each missing piece."""
    width = max(len(c.name) for c in checks)
    lines = ["DualTwin doctor: what this machine can do", ""]
    for c in checks:
        lines.append(f"  {'ok ' if c.ok else '-- '} {c.name:<{width}}  {c.detail}")
        if not c.ok and c.fix:
            lines.append(f"  {'':3} {'':<{width}}  → {c.fix}")
    render_ok = any(c.ok for c in checks if c.name.startswith("rendering"))
    lines += [
        "",
        "Without hardware, `dualtwin demo` needs only rendering "
        + ("(available)." if render_ok else "(missing: see above)."),
    ]
    return "\n".join(lines)
