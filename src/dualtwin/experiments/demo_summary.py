"""The demo's summary: tracking, lag, loop timing and link figures from both sides' reports; its table.

`summarise` is the one place a summary is built from the two sides' reports, whichever runner ran them.
A figure that a run could not give (tracking in a run shorter than the settling time, a latency when no
pose reached the servo loop) is None, and `not_computed` says why, so a short run still reports what it
has.
"""

from __future__ import annotations

import dataclasses
import math
import types
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from dualtwin.errors import ConfigError
from dualtwin.experiments.tracking import TrackingResult, best_lag_tracking
from dualtwin.link.messages import LINK_OVERHEAD_BYTES, POSE_FRAME_BYTES
from dualtwin.perception.cloud_updates import cloud_centroids
from dualtwin.runtime.deadline import REAL_TIME_MISSED_RATIO
from dualtwin.sides.reports import OperatorReport, RemoteReport

if TYPE_CHECKING:
    from dualtwin.experiments.demo import DemoConfig

IP_UDP_HEADER_BYTES = 28  # an IPv4 header (20 B, no options) and a UDP header (8 B) on every datagram
SETTLE_S = 2.0  # tracking is judged after this much of the run
MAX_LAG_S = 0.5  # the longest lag of the robot behind DT1 that the lag search tries


@dataclass(kw_only=True)
class DemoSummary:
    """The demo's figures; `to_json()` gives the keys of `dualtwin demo --json` (scripts read them).

    None: a figure this run could not give (the reason is in `not_computed`), or of perception when it
    was off (`perception` is False).
    """

    duration_s: float
    rtt_ms: float
    loss: float
    pose_frame_bytes: int
    pose_frames_sent: int
    pose_frames_applied: int
    uplink_bytes_per_s: float  # UDP payload (sealed, tags and handshakes included, where the link counts it)
    downlink_bytes_per_s: float  # the messages the operator took in (opened), the video's excluded
    tracking_rms_mm: float | None  # the robot's true pen tip against DT1's, after the best lag
    tracking_max_mm: float | None
    # The tip of the measured joints (the twins' kinematics) against DT1's tip with its pen at rest: what a
    # real deployment can compute, blind to calibration errors that tracking_rms_mm sees.
    tracking_measured_rms_mm: float | None
    lag_ms: float | None
    loop1_rate_hz: float
    loop1_p99_ms: float | None
    servo_rate_hz: float
    servo_missed_ratio: float
    servo_teleop_ticks: int  # the ticks servo_missed_ratio is over; 0: no pose came
    watchdog_holds: int
    stylus_force_max_n: float
    stylus_force_mean_n: float
    contact_time_s: float
    device: str
    loop1_p50_ms: float | None
    pose_to_servo_p50_ms: float | None
    pose_to_servo_p99_ms: float | None
    pose_rate_hz: float
    scaling: str | float
    max_tip_step_mm: float
    dropped_stale: int
    dropped_duplicate_or_old: int
    hold_delays_ms: list[float]
    reengaged: int
    pinned_cores: dict[str, list[int]] | None  # side → the cores it ran on; None: not pinned
    perception: bool
    perception_fps: float | None
    perception_frames: int
    perception_priority: str | None  # how its process was lowered below the sides
    perception_frame_ms_median: float | None
    foreign_objects_seen: int | None
    foreign_object_centroids_m: list[list[float]]  # the clouds last sent to the operator, JSON only
    clouds_sent: int
    clouds_received: int
    # The protective layer: what the remote's safety filter did, why it held, and whether a fault stopped it.
    safety_interventions: int = 0
    # The rules that acted, each with its count (SafetyCounts.by_rule).
    safety_interventions_by_rule: dict[str, int] = field(default_factory=dict)
    deadman_holds: int = 0
    perception_holds: int = 0
    fault: str | None = None  # the fatal fault that stopped the robot (remote or operator); None: none
    # The operator's drift monitor: the robot's tip against DT1 as it was when the followed pose was sent.
    drift_max_mm: float | None = None
    drift_alerts: int = 0
    pose_stream_stops: int = 0  # times the operator's stylus fell silent and its pose stream stopped
    # The video-feedback baseline (0 when off), apart from the twin's downlink: the bytes of the video
    # datagrams the operator took in (as downlink_bytes_per_s counts its own), the frames it rebuilt per
    # second, and the frames lost on the way (a chunk or the whole frame lost).
    video: bool = False
    video_bytes_per_s: float = 0.0
    video_frames_per_s: float = 0.0
    video_frames_dropped: int = 0
    # The pose stream: fixed-rate or send-on-delta, its frames per second, and the delta stream's counts
    # (pose periods without a frame; why the frames sent went: keepalive, DT1 off the remote's prediction,
    # the pen axis turned, a discrete field changed).
    fixed_rate: bool = False
    pose_frames_per_s: float = 0.0
    pose_frames_suppressed: int = 0
    pose_keepalives: int = 0
    # Of the keepalives, those sent as the small PoseKeepalive (not in pose_frames_sent), per second; and
    # those the remote took based on another frame than its last applied one (a full frame was lost).
    pose_keepalive_messages: int = 0
    pose_keepalive_messages_per_s: float = 0.0
    pose_keepalives_unmatched: int = 0
    pose_sends_position: int = 0
    pose_sends_axis: int = 0
    pose_sends_discrete: int = 0
    # The uplink on the wire: its UDP payload and the 28 B of IP and UDP headers of each datagram.
    uplink_wire_bytes_per_s: float = 0.0
    loop1_missed_ticks: int = 0  # loop 1 ticks that missed their deadline (its DeadlineLoop.missed)
    loop1_missed_ratio: float = 0.0  # of loop 1's scheduled ticks (run and missed), as servo_missed_ratio
    # The known-tool detector beside the discrepancy path (None / 0 when it is off): the tools in view in
    # its last frame, the ObjectUpdates the remote sent and the operator took in, and the frames per second
    # its cost per frame allows (1 / the median of detection, 3D and tracking), beside the servo loop.
    known_objects_seen: int | None = None
    object_updates_sent: int = 0
    object_updates_received: int = 0
    detector_fps: float | None = None
    # The twins around a foreign cloud (sides/remote.py `leave_avoidance_to_dt1`): the servo time DT2 left
    # the cloud's avoiding (all of it, or all but its new points) to DT1, and how often its guard took the
    # cloud back into DT2's RMPflow (a robot sphere within half the clearance).
    cloud_left_to_dt1_s: float = 0.0
    cloud_guard_trips: int = 0
    not_computed: dict[str, str] = field(default_factory=dict)  # figure group → why it is None
    # Each camera of perception (a scene's D415s), name → its fps (frames over the running time: every
    # camera is read each frame) and name → the fps its own reading, DT2 render and detector would allow.
    perception_camera_fps: dict[str, float] = field(default_factory=dict)
    perception_camera_alone_fps: dict[str, float] = field(default_factory=dict)

    def to_json(self) -> dict:
        """Return the summary as `dualtwin demo --json` writes it."""
        return dataclasses.asdict(self)


def _per_s(amount: float, seconds: float, digits: int) -> float:
    """Return amount per second, rounded; 0.0 for a run that ended before its first tick (nothing went)."""
    return round(amount / seconds, digits) if seconds > 0 else 0.0


def _round(value: float, digits: int) -> float | None:
    """Return value rounded, or None where it is not a number (nothing was measured)."""
    return round(value, digits) if math.isfinite(value) else None


def _tracking(
    op: OperatorReport,
    leader_tip_m: np.ndarray,
    follower_time_s: np.ndarray,
    follower_tip_m: np.ndarray,
) -> tuple[TrackingResult | None, str | None]:
    """Return follower-vs-DT1 tracking after the settling time, or None and why it could not be computed.

    The leader is DT1 on the operator's log axis (op.time_s): its tip as leader_tip_m gives it.
    """
    if len(op.time_s) < 2:
        return None, "loop 1 logged fewer than two DT1 samples"
    t0 = op.time_s[0]
    judged_s = op.time_s[-1] - t0 - SETTLE_S
    if judged_s < 0:
        return None, f"the run was shorter than the {SETTLE_S:g} s settling time"
    if judged_s < MAX_LAG_S:  # less than that leaves too few samples to tell one lag from another
        return None, (
            f"the run went on {judged_s:.2f} s past the {SETTLE_S:g} s settling time; "
            f"the lag search needs {MAX_LAG_S:g} s"
        )
    # From the settling time to the latest robot sample any lag could align with DT1's last one: the
    # remote side logs on while the operator side stops, and those samples have no DT1 pose to judge.
    settled = (follower_time_s >= t0 + SETTLE_S) & (follower_time_s <= op.time_s[-1] + MAX_LAG_S)
    if not settled.any():
        return None, f"the remote side logged no tool tip after the {SETTLE_S:g} s settling time"
    try:
        follower_t, follower_tip = follower_time_s[settled], follower_tip_m[settled]
        return best_lag_tracking(op.time_s, leader_tip_m, follower_t, follower_tip, max_lag_s=MAX_LAG_S), None
    except ConfigError as exc:  # too little overlap after the settling time to judge a lag
        return None, f"{exc} after the {SETTLE_S:g} s settling time"


def leader_tracking(
    leader_time_s: np.ndarray, leader_tip_m: np.ndarray, follower_time_s: np.ndarray, follower_m: np.ndarray
) -> tuple[TrackingResult | None, str | None]:
    """Return the summary's tracking of a follower against DT1 (leader) on DT1's time axis, or None and why
    (the same settling, overlap and lag search as `summarise`; `dualtwin report` uses it on a recording)."""
    return _tracking(types.SimpleNamespace(time_s=leader_time_s), leader_tip_m, follower_time_s, follower_m)


def summarise(
    config: DemoConfig,
    op: OperatorReport,
    rem: RemoteReport,
    pinned_cores: dict[str, list[int]] | None = None,
) -> DemoSummary:
    """Return the demo summary from both sides' reports; `pinned_cores`: side → the cores it ran on."""
    if op.remote_clock_offset_s:  # DT1's log onto the remote's clock, which the robot's logs are on
        op = dataclasses.replace(op, time_s=op.time_s + op.remote_clock_offset_s)
    tracking, why_not = _tracking(op, op.dt1_tip_m, rem.time_s, rem.physical_tip_m)
    not_computed = {} if why_not is None else {"tracking": why_not}
    measured = None
    if len(rem.tick_time_s) and len(op.dt1_rest_tip_m) == len(op.time_s):
        measured, why_not_measured = _tracking(op, op.dt1_rest_tip_m, rem.tick_time_s, rem.measured_tip_m)
        if why_not_measured is not None and why_not is None:
            not_computed["tracking_measured"] = why_not_measured
    elif why_not is None:
        not_computed["tracking_measured"] = "the remote side logged no measured-joint tip"
    if not math.isfinite(rem.pose_to_servo_p50_ms):
        not_computed["pose_to_servo"] = "no pose reached the servo loop"
    if not math.isfinite(op.latency_p50_ms):
        not_computed["loop1_latency"] = "loop 1 never ticked"
    stats, rstats = op.stats, rem.stats
    # The uplink as the network saw it (sealed datagrams, handshakes and heartbeats included) where the
    # link counts it; else (an in-memory link) the messages the operator side sent.
    sent = op.link_sent
    uplink_bytes, uplink_datagrams = (
        (sent.bytes, sent.datagrams) if sent is not None else (stats.bytes_sent, stats.datagrams_sent)
    )
    p = rem.perception
    return DemoSummary(
        duration_s=round(op.duration_s, 3),
        rtt_ms=config.link.rtt_ms,
        loss=config.link.loss,
        # A pose on the wire: sealed (its tag, counter and first byte) where the link is authenticated.
        pose_frame_bytes=POSE_FRAME_BYTES + (LINK_OVERHEAD_BYTES if op.link_security is not None else 0),
        pose_frames_sent=stats.pose_frames_sent,
        pose_frames_applied=rstats.pose_frames_applied,
        uplink_bytes_per_s=_per_s(uplink_bytes, op.duration_s, 1),
        downlink_bytes_per_s=_per_s(stats.bytes_received, op.duration_s, 1),
        tracking_rms_mm=None if tracking is None else round(tracking.rms_m * 1000, 3),
        tracking_max_mm=None if tracking is None else round(tracking.max_m * 1000, 3),
        tracking_measured_rms_mm=None if measured is None else round(measured.rms_m * 1000, 3),
        lag_ms=None if tracking is None else round(tracking.lag_s * 1000, 1),
        loop1_rate_hz=round(op.loop_rate_hz, 1),
        loop1_p99_ms=_round(op.latency_p99_ms, 3),
        servo_rate_hz=round(rem.servo_rate_hz, 1),
        servo_missed_ratio=round(rem.missed_ratio, 5),
        servo_teleop_ticks=rstats.teleop_ticks,
        watchdog_holds=rstats.watchdog_holds,
        stylus_force_max_n=round(stats.stylus_force_max_n, 4),
        stylus_force_mean_n=round(stats.stylus_force_sum_in_contact_n / max(stats.contact_ticks, 1), 4),
        contact_time_s=round(stats.contact_ticks / config.operator.loop_rate_hz, 3),
        device=config.device,
        loop1_p50_ms=_round(op.latency_p50_ms, 3),
        pose_to_servo_p50_ms=_round(rem.pose_to_servo_p50_ms, 3),
        pose_to_servo_p99_ms=_round(rem.pose_to_servo_p99_ms, 3),
        pose_rate_hz=config.operator.pose_rate_hz,
        scaling=config.operator.scaling,
        max_tip_step_mm=round(
            float(np.max(np.linalg.norm(np.diff(rem.physical_tip_m, axis=0), axis=1), initial=0.0)) * 1000, 3
        ),
        dropped_stale=rstats.dropped_stale,
        dropped_duplicate_or_old=rstats.dropped_duplicate_or_old,
        hold_delays_ms=[round(d * 1000, 2) for d in rstats.hold_delays_s],
        reengaged=stats.reengaged,
        pinned_cores=pinned_cores,
        perception=p is not None,
        perception_fps=p.fps if p else None,
        perception_frames=p.frames if p else 0,
        perception_priority=p.priority if p else None,
        perception_frame_ms_median=_round(p.frame_ms_median, 2) if p else None,
        foreign_objects_seen=p.objects_last_seen if p else None,
        foreign_object_centroids_m=(
            [[round(float(v), 3) for v in c] for c in cloud_centroids(p.last_clouds)] if p else []
        ),
        clouds_sent=p.clouds_applied if p else 0,
        clouds_received=stats.clouds_received,
        safety_interventions=rstats.safety_interventions,
        safety_interventions_by_rule=dict(rstats.safety_by_rule),
        deadman_holds=rstats.deadman_holds,
        perception_holds=rstats.perception_holds,
        fault=rstats.fault or stats.fault or None,
        drift_max_mm=round(stats.drift_max_mm, 3) if stats.robot_states_received else None,
        drift_alerts=stats.drift_alerts,
        pose_stream_stops=stats.pose_stream_stops,
        video=config.remote.video is not None,
        video_bytes_per_s=_per_s(stats.video_bytes_received, op.duration_s, 1),
        video_frames_per_s=_per_s(stats.video_frames_received, op.duration_s, 2),
        video_frames_dropped=stats.video_frames_dropped,
        fixed_rate=config.operator.fixed_rate,
        pose_frames_per_s=_per_s(stats.pose_frames_sent, op.duration_s, 2),
        pose_frames_suppressed=stats.pose_frames_suppressed,
        pose_keepalives=stats.pose_keepalives,
        pose_keepalive_messages=stats.pose_keepalive_messages,
        pose_keepalive_messages_per_s=_per_s(stats.pose_keepalive_messages, op.duration_s, 2),
        pose_keepalives_unmatched=rstats.pose_keepalives_unmatched,
        pose_sends_position=stats.pose_sends_position,
        pose_sends_axis=stats.pose_sends_axis,
        pose_sends_discrete=stats.pose_sends_discrete,
        uplink_wire_bytes_per_s=_per_s(
            uplink_bytes + IP_UDP_HEADER_BYTES * uplink_datagrams, op.duration_s, 1
        ),
        loop1_missed_ticks=stats.missed_ticks,
        loop1_missed_ratio=round(_ratio(stats.missed_ticks, stats.ticks + stats.missed_ticks), 5),
        known_objects_seen=p.known_objects_seen if p and p.known else None,
        object_updates_sent=rstats.object_updates_sent,
        object_updates_received=stats.object_updates_received,
        detector_fps=_round(p.detector_fps, 1) if p and p.known else None,
        cloud_left_to_dt1_s=round(rstats.cloud_left_to_dt1_ticks / config.remote.servo_rate_hz, 3),
        cloud_guard_trips=rstats.cloud_guard_trips,
        not_computed=not_computed,
        perception_camera_fps={c["camera"]: c["fps"] for c in p.cameras} if p else {},
        perception_camera_alone_fps={c["camera"]: c["alone_fps"] for c in p.cameras} if p else {},
    )


SUMMARY_LABELS = [
    ("duration_s", "run time", "s"),
    ("rtt_ms", "emulated round trip", "ms"),
    ("loss", "emulated loss", ""),
    ("pose_frame_bytes", "pose frame (UDP payload)", "B"),
    ("pose_frames_sent", "pose frames sent", ""),
    ("pose_frames_applied", "pose frames applied by DT2", ""),
    ("uplink_bytes_per_s", "uplink (operator → remote)", "B/s"),
    ("uplink_wire_bytes_per_s", "uplink on the wire (with IP/UDP headers)", "B/s"),
    ("pose_frames_per_s", "pose frames per second", "/s"),
    ("pose_keepalives", "pose keepalives (send-on-delta)", ""),
    ("pose_keepalive_messages_per_s", "small keepalives per second", "/s"),
    ("downlink_bytes_per_s", "downlink (remote → operator)", "B/s"),
    ("video_bytes_per_s", "video feedback (remote → operator, apart)", "B/s"),
    ("video_frames_per_s", "video frames rebuilt per second", "/s"),
    ("video_frames_dropped", "video frames lost on the way", ""),
    ("lag_ms", "robot behind DT1 (best-aligned lag)", "ms"),
    ("tracking_rms_mm", "robot vs DT1 after the lag, RMS", "mm"),
    ("tracking_max_mm", "robot vs DT1 after the lag, max", "mm"),
    ("tracking_measured_rms_mm", "measured joints vs DT1 after the lag, RMS", "mm"),
    ("loop1_rate_hz", "loop 1 rate", "Hz"),
    ("loop1_p99_ms", "loop 1 stylus → DT1 command, p99", "ms"),
    ("loop1_missed_ratio", "loop 1 ticks missed", "%"),
    ("servo_rate_hz", "servo rate", "Hz"),
    ("servo_missed_ratio", "servo ticks missed", "%"),
    ("pinned_cores", "cores the sides ran on", ""),
    ("watchdog_holds", "watchdog holds", ""),
    ("deadman_holds", "deadman holds", ""),
    ("safety_interventions", "safety interventions", ""),
    ("fault", "fatal fault", ""),
    ("drift_max_mm", "drift monitor: robot off DT1's path, max", "mm"),
    ("drift_alerts", "drift monitor alerts", ""),
    ("contact_time_s", "DT1's pen on the paper", "s"),
    ("stylus_force_mean_n", "stylus force while in contact, mean", "N"),
    ("stylus_force_max_n", "stylus force, max", "N"),
    ("perception_fps", "perception frames per second", "fps"),
    ("perception_frame_ms_median", "perception frame (camera + pipeline), median", "ms"),
    ("foreign_objects_seen", "foreign objects seen (last frame)", ""),
    ("clouds_sent", "foreign-object clouds sent (remote)", ""),
    ("clouds_received", "foreign-object clouds received (operator)", ""),
    ("cloud_left_to_dt1_s", "cloud avoided by DT1 for DT2 (guarded)", "s"),
    ("cloud_guard_trips", "cloud guard trips (DT2 avoided it again)", ""),
    ("detector_fps", "known-tool detector (its cost per frame)", "fps"),
    ("known_objects_seen", "known tools in view (last frame)", ""),
    ("object_updates_sent", "known-tool updates sent (remote)", ""),
    ("object_updates_received", "known-tool updates received (operator)", ""),
]
_PERCEPTION_KEYS = {"perception_fps", "perception_frame_ms_median", "foreign_objects_seen"}
_KNOWN_KEYS = {"detector_fps", "known_objects_seen"}
_VIDEO_KEYS = {"video_bytes_per_s", "video_frames_per_s", "video_frames_dropped"}  # shown when video is on


def _ratio(part: int, whole: int) -> float:
    return part / whole if whole else 0.0


def real_time_warnings(summary: DemoSummary) -> list[str]:
    """Return a line for each loop that missed more than REAL_TIME_MISSED_RATIO of its ticks."""
    lines = []
    if summary.loop1_missed_ratio > REAL_TIME_MISSED_RATIO:
        lines.append(
            f"warning: loop 1 missed {100 * summary.loop1_missed_ratio:.1f} % of its ticks "
            f"({summary.loop1_missed_ticks}): the operator's core was too busy for the haptic loop, so DT1 "
            "and the stylus's force were stepped less often than the hand moved; close other programs or "
            "use a faster machine"
        )
    if summary.servo_missed_ratio > REAL_TIME_MISSED_RATIO:
        perception = ", lower --perception-rate-hz" if summary.perception else ""
        lines.append(
            f"warning: the servo loop missed {100 * summary.servo_missed_ratio:.1f} % of its ticks: the "
            "remote's core was too busy, and the robot got fewer targets than its controller expects; close "
            f"other programs{perception} or use a faster machine"
        )
    return lines


def format_figure(value, unit: str) -> str:
    """A table's figure: a float to 4 significant digits, a ratio whose unit is "%" in percent."""
    if unit == "%":
        value = 100 * value
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def format_summary(summary: DemoSummary) -> str:
    """Return the summary as an aligned table, then one line per figure it could not compute, and why, and
    one per loop that did not keep real time (`real_time_warnings`)."""
    width = max(len(label) for _, label, _ in SUMMARY_LABELS)
    lines = ["Summary"]
    for key, label, unit in SUMMARY_LABELS:
        if key in _VIDEO_KEYS and not summary.video:
            continue
        value = getattr(summary, key)
        if value is None:
            # A part that did not run (perception off, no pinning), or a figure this run could not give.
            off = (
                key == "pinned_cores"
                or (key in _PERCEPTION_KEYS and not summary.perception)
                or (key in _KNOWN_KEYS and summary.known_objects_seen is None)  # the detector is off
            )
            text, unit = ("off" if off else "none" if key == "fault" else "n/a"), ""
        elif isinstance(value, dict):  # pinned_cores: side → cores
            text = ", ".join(f"{side} {','.join(map(str, cores))}" for side, cores in value.items())
        elif key == "safety_interventions" and summary.safety_interventions_by_rule:  # which rules acted
            rules = ", ".join(
                f"{rule} {count}" for rule, count in summary.safety_interventions_by_rule.items()
            )
            text = f"{value} ({rules.replace('_', ' ')})"
        else:
            text = format_figure(value, unit)
        lines.append(f"  {label:<{width}}  {text} {unit}".rstrip())
    lines.extend(
        f"{what.replace('_', ' ')}: not computed — {why}" for what, why in summary.not_computed.items()
    )
    lines.extend(real_time_warnings(summary))
    return "\n".join(lines)
