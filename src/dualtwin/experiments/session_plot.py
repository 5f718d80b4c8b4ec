"""The plots of `dualtwin report`: DT1's and the robot's paths, the tracking error, the one-way pose
latency and the link's bytes per second, from a recording (its figures: experiments/session_report.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dualtwin.experiments.demo_summary import SETTLE_S
from dualtwin.experiments.session_report import SessionReport, clock_offset_s
from dualtwin.record import schemas
from dualtwin.record.reader import Recording

_L1 = schemas.column_index(schemas.LOOP1_COLUMNS)
_SV = schemas.column_index(schemas.SERVO_COLUMNS)
_TR = schemas.column_index(schemas.TRUTH_COLUMNS)


def plot_session(recording: Recording, report: SessionReport, path: str | Path) -> Path:
    """Plot the session (DT1's and the robot's paths, the tracking error, the latency, the bytes) to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    offset_s = clock_offset_s(recording)
    fig, axes = plt.subplots(2, 2, figsize=(12, 8))
    path_ax, error_ax, latency_ax, bytes_ax = axes.ravel()
    loop1, servo, truth = recording.batch("loop1"), recording.batch("servo"), recording.batch("truth")
    t0 = _start_s(loop1, servo)
    if len(loop1):
        i = _L1["dt1_tip_x_m"]
        path_ax.plot(loop1[:, i] * 1000, loop1[:, i + 1] * 1000, lw=1, label="DT1")
    if len(servo):
        s = _SV["dt2_tip_x_m"]
        path_ax.plot(servo[:, s] * 1000, servo[:, s + 1] * 1000, lw=1, label="robot (measured joints)")
    if len(truth):
        j = _TR["tip_x_m"]
        path_ax.plot(truth[:, j] * 1000, truth[:, j + 1] * 1000, lw=1, label="robot (true tip)")
    path_ax.set(title="tool tip, top view", xlabel="x (mm)", ylabel="y (mm)", aspect="equal")
    path_ax.legend(fontsize=8)
    lag_s = (report.figures.get("lag_ms") or 0.0) / 1000
    if len(loop1) > 1 and len(truth):
        t_lead = loop1[:, _L1["wall_time_s"]] + offset_s
        i, j = _L1["dt1_tip_x_m"], _TR["tip_x_m"]
        t = truth[:, _TR["wall_time_s"]]
        lead = np.column_stack([np.interp(t - lag_s, t_lead, loop1[:, i + k]) for k in range(3)])
        inside = (t - lag_s >= t_lead[0]) & (t - lag_s <= t_lead[-1])
        error_ax.plot(
            t[inside] - t0, np.linalg.norm(truth[inside, j : j + 3] - lead[inside], axis=1) * 1000, lw=1
        )
        error_ax.axvline(SETTLE_S, color="grey", ls=":", lw=1)
    error_ax.set(title=f"robot vs DT1 after a {lag_s * 1000:.0f} ms lag", xlabel="s", ylabel="mm")
    sent = {m.value["seq"]: m.log_time_ns for m in recording.messages("/operator/tx/pose_frame")}
    pairs = [
        ((m.log_time_ns - sent[m.value["seq"]]) / 1e6 - offset_s * 1000, m.log_time_ns)
        for m in recording.messages("/remote/rx/pose_frame")
        if m.value["seq"] in sent
    ]
    if pairs:
        latency_ax.plot([(ns / 1e9) - t0 for _, ns in pairs], [ms for ms, _ in pairs], ".", ms=2)
    latency_ax.set(title="pose one-way latency", xlabel="s", ylabel="ms")
    for side, way, label in (("operator", "tx", "uplink"), ("operator", "rx", "downlink")):
        times = [
            m.log_time_ns / 1e9 - t0
            for t, ms in recording.topics.items()
            if t.startswith(f"/{side}/{way}/")
            for m in ms
        ]
        sizes = [
            m.value.get("wire_bytes", 0)
            for t, ms in recording.topics.items()
            if t.startswith(f"/{side}/{way}/")
            for m in ms
        ]
        if times:
            edges = np.arange(0.0, max(times) + 1.0, 1.0)
            bytes_ax.stairs(np.histogram(times, bins=edges, weights=sizes)[0], edges, label=label)
    bytes_ax.set(title="link bytes per second (messages)", xlabel="s", ylabel="B/s")
    bytes_ax.legend(fontsize=8)
    fig.suptitle(Path(recording.path).name)
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def _start_s(loop1: np.ndarray, servo: np.ndarray) -> float:
    """The plots' time 0: loop 1's first tick (the settling time counts from it), else the servo's."""
    if len(loop1):
        return float(loop1[0, _L1["wall_time_s"]])
    return float(servo[0, _SV["wall_time_s"]]) if len(servo) else 0.0
