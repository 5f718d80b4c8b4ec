"""The console's readouts: what the operator side measures, as the page's text (Markdown).

Units are converted here, at the edge: the snapshot is SI (s, m, bytes a second), the page shows ms,
mm, kB/s and percent.
"""

from __future__ import annotations

import math

WAITING = "Waiting for loop 1: the operator side has not published its scene yet."


def snapshot_text(text: str) -> str:
    """Return a snapshot's short text field without the NUL padding of its fixed-size record field."""
    return text.rstrip("\x00")


def _number(value: float, unit: str, digits: int = 1) -> str:
    return f"{value:.{digits}f} {unit}" if math.isfinite(value) else "—"


def _rate(bytes_per_s: float) -> str:
    if not math.isfinite(bytes_per_s):
        return "—"
    return f"{bytes_per_s / 1000:.1f} kB/s" if bytes_per_s >= 1000 else f"{bytes_per_s:.0f} B/s"


def link_lines(snapshot) -> list[str]:
    """Return the link's readouts: RTT, loss, the bytes a second each way and of the video."""
    return [
        f"**RTT** {_number(snapshot.rtt_ms, 'ms')} · **loss** {_number(100 * snapshot.downlink_loss, '%')}",
        f"**up** {_rate(snapshot.uplink_bytes_per_s)} · **down** {_rate(snapshot.downlink_bytes_per_s)}"
        f" · **video** {_rate(snapshot.video_bytes_per_s)}",
    ]


def robot_lines(snapshot) -> list[str]:
    """Return the servo's health and the drift between DT1 and the robot."""
    age = snapshot.robot_state_age_s
    state = "no robot state yet" if not math.isfinite(age) else f"state age {1000 * age:.0f} ms"
    if snapshot.remote_fault:
        servo = "**FAULT**: the remote stopped the robot"
    elif snapshot.remote_holding:
        servo = f"holding ({snapshot_text(snapshot.hold_reason) or 'held'})"
    else:
        servo = "following"
    drift = _number(snapshot.drift_mm, "mm")
    return [
        f"**servo** {servo} · {state} · missed ticks {snapshot.loop_missed_ticks}",
        f"**drift** {'**' + drift + '** ⚠' if snapshot.drift_alerting else drift}"
        f" · safety interventions {snapshot.safety_interventions}",
    ]


def operator_lines(snapshot) -> list[str]:
    """Return the operator's own state: scaling, clutch, gripper, deadman, the stop latch."""
    return [
        f"**scaling** {snapshot_text(snapshot.scaling_preset)} ({snapshot.ratio:.2f}:1) · clutch "
        f"{'held' if snapshot.clutch else 'free'} · gripper {'closed' if snapshot.gripper else 'open'}",
        f"**deadman** {'held' if snapshot.deadman_held else 'released'}"
        + (" · **STOPPED** (resume to move)" if snapshot.stopped else ""),
    ]


def event_line(snapshot) -> str:
    """Return the safety events now set (fence reached, force limit, link lost, …), or that there are none."""
    names = snapshot.event_names()
    return "**events** " + (", ".join(f"**{name}**" for name in names) if names else "none")


def readout_markdown(snapshot, role: str) -> str:
    """Return the whole readout panel for one page; `role` says whether it controls or watches."""
    if snapshot is None:
        return f"{role}\n\n{WAITING}"
    lines = [
        role,
        *link_lines(snapshot),
        *robot_lines(snapshot),
        *operator_lines(snapshot),
        event_line(snapshot),
    ]
    return "\n\n".join(lines)
