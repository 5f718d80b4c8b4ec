"""`dualtwin demo`: both sides as separate processes on loopback, the emulator between them, a scripted
operator tracing the spiral; progress while it runs, a summary table (and JSON) at the end."""

from __future__ import annotations

import multiprocessing
import queue as queue_module
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from dualtwin.errors import DualTwinError
from dualtwin.experiments.tracking import best_lag_tracking
from dualtwin.link.messages import POSE_FRAME_BYTES
from dualtwin.link.udp import UdpConfig
from dualtwin.perception.cloud_updates import cloud_centroids
from dualtwin.robot.simulated import SimulatedUR3Config
from dualtwin.sides.operator import OperatorConfig
from dualtwin.sides.perception_process import PerceptionOptions
from dualtwin.sides.remote import RemoteConfig
from dualtwin.sides.session import (
    LinkOptions,
    OperatorReport,
    RemoteReport,
    run_operator,
    run_remote,
    stylus_device,
)

SETTLE_S = 2.0  # tracking is judged after this much of the run
START_TIMEOUT_S = 120.0  # building the worlds and loading the RMPflow kernel; the first run compiles it
STOP_POLL_S = 0.1  # how often the parent looks at its stop flag while it waits for the sides


@dataclass(frozen=True, kw_only=True)
class DemoConfig:
    """One demo run: the two sides, the link between them, the scripted operator."""

    operator: OperatorConfig = field(default_factory=OperatorConfig)
    remote: RemoteConfig = field(default_factory=RemoteConfig)
    robot: SimulatedUR3Config = field(default_factory=SimulatedUR3Config)
    link: LinkOptions = field(default_factory=LinkOptions)
    speed_m_s: float = 0.02
    duration_s: float | None = None  # None: the whole scripted spiral (or recording)
    device: str = "spiral"  # spiral, touch or replay:FILE
    record_stylus: str | None = None  # write the stylus stream loop 1 used here
    perception: PerceptionOptions | None = None  # foreign-object perception beside the servo loop; None: off

    def __post_init__(self) -> None:
        if not 0.001 <= self.speed_m_s <= 0.2:
            raise ValueError(f"speed must be in [1, 200] mm/s, got {self.speed_m_s * 1000:g} mm/s")
        if self.duration_s is not None and not 1.0 <= self.duration_s <= 3600:
            raise ValueError(f"duration must be in [1, 3600] s, got {self.duration_s}")


def _remote_process(config: DemoConfig, duration_s: float, out, stop) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's: it stops this through `stop`
    try:
        report = run_remote(
            config.remote,
            config.robot,
            UdpConfig(),
            LinkOptions(),
            duration_s,
            stop=stop,
            ready=lambda address: out.put(("ready", address)),
            perception=config.perception,
        )
        out.put(("remote", report))
    except BaseException as exc:  # report it to the parent, which prints and fails
        out.put(("error", f"remote side: {type(exc).__name__}: {exc}"))


def _operator_process(config: DemoConfig, address, duration_s: float, out, stop) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's: it stops this through `stop`
    try:
        factory, _ = stylus_device(config.device, config.operator, config.speed_m_s)
        udp = UdpConfig(remote_host=address[0], remote_port=address[1])
        report = run_operator(
            config.operator,
            factory,
            udp,
            config.link,
            duration_s,
            progress=lambda line: out.put(("progress", line)),
            record_stylus=config.record_stylus,
            stop=stop,
        )
        out.put(("operator", report))
    except BaseException as exc:
        out.put(("error", f"operator side: {type(exc).__name__}: {exc}"))


def natural_duration_s(config: DemoConfig) -> float:
    """Return how long the device's script or recording lasts (plus a second); a Touch needs --duration.

    It also checks the device can be had (SDK present, recording readable) before any process starts.
    """
    _, duration = stylus_device(config.device, config.operator, config.speed_m_s)
    if config.duration_s is not None:
        return config.duration_s
    if duration is None:
        raise DualTwinError(f"--device {config.device} has no end of its own: give --duration SECONDS")
    return duration


def run_demo(
    config: DemoConfig, report: Callable[[str], None] | None = None, stop=None
) -> tuple[dict, np.ndarray]:
    """Run the demo; return its summary (the keys of `--json`) and where the robot's pen inked the paper.

    A set `stop` (e.g. from `sides.signals.stop_on_signals`) ends the run early: the operator side stops
    at its next tick and the summary covers what ran; before the operator side has started, it aborts.
    """
    duration_s = natural_duration_s(config)
    context = multiprocessing.get_context("spawn")
    out = context.Queue()
    stop = stop if stop is not None else threading.Event()
    stop_remote, stop_operator = context.Event(), context.Event()
    remote = context.Process(
        target=_remote_process,
        args=(config, duration_s + 60.0, out, stop_remote),
        name="dualtwin-remote",
        daemon=False,
    )
    remote.start()
    results: dict = {}
    operator = None
    try:
        deadline = time.monotonic() + START_TIMEOUT_S + duration_s
        while "operator" not in results:
            if stop.is_set():
                if operator is None:
                    raise DualTwinError("stopped before the operator side had started: nothing to report")
                stop_operator.set()
            if time.monotonic() > deadline:
                raise DualTwinError("the demo's sides did not finish in time")
            try:
                kind, payload = out.get(timeout=STOP_POLL_S)
            except queue_module.Empty:
                continue
            if kind == "error":
                raise DualTwinError(payload)
            if kind == "ready":
                operator = context.Process(
                    target=_operator_process,
                    args=(config, payload, duration_s, out, stop_operator),
                    name="dualtwin-operator",
                    daemon=False,
                )
                operator.start()
            elif kind == "progress" and report is not None:
                report(payload)
            else:
                results[kind] = payload
        stop_remote.set()
        while "remote" not in results:
            kind, payload = out.get(timeout=30.0)
            if kind == "error":
                raise DualTwinError(payload)
            if kind == "remote":
                results[kind] = payload
    finally:
        stop_operator.set()
        stop_remote.set()
        for process in (operator, remote):
            if process is not None:
                process.join(timeout=10.0)
                if process.is_alive():
                    process.terminate()
    return summarise(config, results["operator"], results["remote"]), results["remote"].ink_xy_m


def summarise(config: DemoConfig, op: OperatorReport, rem: RemoteReport) -> dict:
    """Return the demo summary from both sides' reports."""
    t0 = op.time_s[0] if len(op.time_s) else 0.0
    settled = rem.time_s >= t0 + SETTLE_S
    tracking = best_lag_tracking(op.time_s, op.dt1_tip_m, rem.time_s[settled], rem.physical_tip_m[settled])
    stats, rstats = op.stats, rem.stats
    return {
        "duration_s": round(op.duration_s, 3),
        "rtt_ms": config.link.rtt_ms,
        "loss": config.link.loss,
        "pose_frame_bytes": POSE_FRAME_BYTES,
        "pose_frames_sent": stats["pose_frames_sent"],
        "pose_frames_applied": rstats["pose_frames_applied"],
        "uplink_bytes_per_s": round(stats["bytes_sent"] / op.duration_s, 1),
        "downlink_bytes_per_s": round(stats["bytes_received"] / op.duration_s, 1),
        "tracking_rms_mm": round(tracking.rms_m * 1000, 3),
        "tracking_max_mm": round(tracking.max_m * 1000, 3),
        "lag_ms": round(tracking.lag_s * 1000, 1),
        "loop1_rate_hz": round(op.loop_rate_hz, 1),
        "loop1_p99_ms": round(op.latency_p99_ms, 3),
        "servo_rate_hz": round(rem.servo_rate_hz, 1),
        "servo_missed_ratio": round(rem.missed_ratio, 5),
        "watchdog_holds": rstats["watchdog_holds"],
        "stylus_force_max_n": round(stats["stylus_force_max_n"], 4),
        "stylus_force_mean_n": round(
            stats["stylus_force_sum_in_contact_n"] / max(stats["contact_ticks"], 1), 4
        ),
        "contact_time_s": round(stats["contact_ticks"] / config.operator.loop_rate_hz, 3),
        "device": config.device,
        "loop1_p50_ms": round(op.latency_p50_ms, 3),
        "pose_to_servo_p50_ms": round(rem.pose_to_servo_p50_ms, 3),
        "pose_to_servo_p99_ms": round(rem.pose_to_servo_p99_ms, 3),
        "pose_rate_hz": config.operator.pose_rate_hz,
        "scaling": config.operator.scaling,
        "max_tip_step_mm": round(
            float(np.max(np.linalg.norm(np.diff(rem.physical_tip_m, axis=0), axis=1), initial=0.0)) * 1000, 3
        ),
        "dropped_stale": rstats["dropped_stale"],
        "dropped_duplicate_or_old": rstats["dropped_duplicate_or_old"],
        "hold_delays_ms": [round(d * 1000, 2) for d in rstats["hold_delays_s"]],
        "reengaged": stats["reengaged"],
        **_perception_summary(rem, stats),
    }


def _perception_summary(rem: RemoteReport, operator_stats: dict) -> dict:
    """Return the perception keys of the summary (None where perception was off)."""
    p = rem.perception
    return {
        "perception": p is not None,
        "perception_fps": p.fps if p else None,
        "perception_frames": p.frames if p else 0,
        "perception_frame_ms_median": p.frame_ms_median if p else None,
        "foreign_objects_seen": p.objects_last_seen if p else None,
        # The clouds last sent to the operator (world frame, mm-rounded centroids), JSON only.
        "foreign_object_centroids_m": (
            [[round(float(v), 3) for v in c] for c in cloud_centroids(p.last_clouds)] if p else []
        ),
        "clouds_sent": p.clouds_applied if p else 0,
        "clouds_received": operator_stats["clouds_received"],
    }


SUMMARY_LABELS = [
    ("duration_s", "run time", "s"),
    ("rtt_ms", "emulated round trip", "ms"),
    ("loss", "emulated loss", ""),
    ("pose_frame_bytes", "pose frame (UDP payload)", "B"),
    ("pose_frames_sent", "pose frames sent", ""),
    ("pose_frames_applied", "pose frames applied by DT2", ""),
    ("uplink_bytes_per_s", "uplink (operator → remote)", "B/s"),
    ("downlink_bytes_per_s", "downlink (remote → operator)", "B/s"),
    ("lag_ms", "robot behind DT1 (best-aligned lag)", "ms"),
    ("tracking_rms_mm", "robot vs DT1 after the lag, RMS", "mm"),
    ("tracking_max_mm", "robot vs DT1 after the lag, max", "mm"),
    ("loop1_rate_hz", "loop 1 rate", "Hz"),
    ("loop1_p99_ms", "loop 1 stylus → DT1 command, p99", "ms"),
    ("servo_rate_hz", "servo rate", "Hz"),
    ("servo_missed_ratio", "servo ticks missed", ""),
    ("watchdog_holds", "watchdog holds", ""),
    ("contact_time_s", "DT1's pen on the paper", "s"),
    ("stylus_force_mean_n", "stylus force while in contact, mean", "N"),
    ("stylus_force_max_n", "stylus force, max", "N"),
    ("perception_fps", "perception frames per second", "fps"),
    ("perception_frame_ms_median", "perception frame (camera + pipeline), median", "ms"),
    ("foreign_objects_seen", "foreign objects seen (last frame)", ""),
    ("clouds_sent", "foreign-object clouds sent (remote)", ""),
    ("clouds_received", "foreign-object clouds received (operator)", ""),
]


def format_summary(summary: dict) -> str:
    """Return the summary as an aligned table."""
    width = max(len(label) for _, label, _ in SUMMARY_LABELS)
    lines = ["Summary"]
    for key, label, unit in SUMMARY_LABELS:
        value = summary[key]
        if value is None:  # a figure of a part that did not run (perception off)
            text, unit = "off", ""
        else:
            text = f"{value:.4g}" if isinstance(value, float) else str(value)
        lines.append(f"  {label:<{width}}  {text} {unit}".rstrip())
    return "\n".join(lines)
