"""`dualtwin report FILE.mcap`: a session's figures recomputed from its recording (the plots:
experiments/session_plot.py).

Every figure comes from the recorded messages and samples (record/schemas.py), never from a side's live
counters, and has the demo summary's key (experiments/demo_summary.py) where the summary has one, with
the same definition, so a recorded demo's report and its live summary agree (tests/experiments/
test_session_report.py). Where they differ a little, by design:

- `uplink_bytes_per_s` and `uplink_wire_bytes_per_s` count the messages the operator sent (sealed size
  where the link is authenticated); the live figure counts at the socket, the secure link's handshake
  datagrams included, which are below the messages and not recorded: a few hundred bytes a session.
- `duration_s` runs from loop 1's first tick to its last; the live one from just before its loop
  started (its garbage collection first): some 0.1 s longer in real time, so the per-second rates are
  as much lower there. On simulated time both are the same.
- `loop1_missed_ticks`, `servo_missed_ratio`: the deadline slots between the first and the last tick's
  start less the ticks that ran (`_missed`); the loops count each skip as it happens. They agree but
  for the slot of the two end ticks (±1 tick).
- positions are recorded to 0.1 µm, times to 1 µs: the millimetre figures agree to their third decimal
  but for rounding, and the best lag may move by its 1 ms step where two lags were all but tied.

- `pose_to_servo_p50_ms`/`_p99_ms` run from a pose's receive time to the end of the servo tick that
  took it in (the tick's log time); the live ones from its decoding to the servo call in that tick.

Figures of the recording itself, beyond the summary's: the one-way pose latency (the remote's receive
time less the operator's send time, on one clock through the recorded clock offset), the heartbeats'
round trip, the measured loss per direction (messages sent by one side that the other never took in),
and the file's size and its rate per hour. A figure the file cannot give (a side missing, a file cut
short) is None, and `not_computed` says why; `missing` lists what the file lacks.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np

from dualtwin.experiments.demo_summary import IP_UDP_HEADER_BYTES, format_figure, leader_tracking
from dualtwin.link.messages import LINK_OVERHEAD_BYTES, POSE_FRAME_BYTES
from dualtwin.record import schemas
from dualtwin.record.reader import Recording

_L1 = schemas.column_index(schemas.LOOP1_COLUMNS)
_SV = schemas.column_index(schemas.SERVO_COLUMNS)
_TR = schemas.column_index(schemas.TRUTH_COLUMNS)
_HOLDS = {"watchdog_holds": 1, "deadman_holds": 2, "perception_holds": 3}


@dataclass(kw_only=True)
class SessionReport:
    """A recording's figures (the demo summary's keys where it has them), what could not be computed and
    why, and what the file lacks; `to_json()` gives `dualtwin report --json`."""

    path: str
    figures: dict = field(default_factory=dict)
    not_computed: dict[str, str] = field(default_factory=dict)
    missing: list[str] = field(default_factory=list)
    sides: list[str] = field(default_factory=list)

    def to_json(self) -> dict:
        """Return the figures with `not_computed`, `missing` (empty: a whole file) and the sides."""
        return {
            **self.figures,
            "not_computed": self.not_computed,
            "missing": self.missing,
            "sides": self.sides,
        }


def _r(value: float | None, digits: int) -> float | None:
    return None if value is None or not math.isfinite(value) else round(float(value), digits)


def _missed(tick_s: np.ndarray, period_s: float, origin_s: float | None = None) -> int:
    """Ticks missed between the first and the last recorded tick: the deadline slots they span (on the
    loop's grid from origin_s, or from the first tick) less the ticks that ran. A tick starts within its
    slot (the deadline loop skips ahead past a whole period late), so only the two ends' slots matter."""
    if len(tick_s) < 2:
        return 0
    origin = tick_s[0] if origin_s is None or not math.isfinite(origin_s) else origin_s
    first, last = np.floor((tick_s[[0, -1]] - origin) / period_s + 1e-6)
    return max(int(last - first) + 1 - len(tick_s), 0)


def _sent_bytes(messages: list, overhead: int) -> tuple[int, int]:
    return sum(m.value.get("wire_bytes", 0) + overhead for m in messages), len(messages)


class _Figures:
    """Works the figures out of one recording (each method fills its group)."""

    def __init__(self, recording: Recording):
        self.rec = recording
        self.figures: dict = {}
        self.not_computed: dict[str, str] = {}
        self.demo = _json(recording.metadata.get("demo", {}).get("config"))
        self.operator_config = recording.config("operator") or (self.demo or {}).get("operator")
        self.remote_config = recording.config("remote") or (self.demo or {}).get("remote")
        self.loop1 = recording.batch("loop1")
        self.servo = recording.batch("servo")
        self.truth = recording.batch("truth")
        self.authenticated = any(
            recording.metadata.get(s, {}).get("authenticated") == "true" for s in schemas.SIDES
        )
        self.offset_s = clock_offset_s(recording)
        self.duration_s: float | None = None

    def topic(self, side: str, way: str, message: str) -> list:
        return self.rec.messages(f"/{side}/{way}/{message}")

    def config_echo(self) -> None:
        op = self.operator_config or {}
        link = (self.demo or {}).get("link") or _json(self.rec.metadata.get("operator", {}).get("link")) or {}
        f = self.figures
        f["rtt_ms"] = link.get("rtt_ms")
        f["loss"] = link.get("loss")
        f["device"] = (self.demo or {}).get("device") or self.rec.metadata.get("operator", {}).get("device")
        f["pose_rate_hz"] = op.get("pose_rate_hz")
        f["scaling"] = op.get("scaling")
        f["fixed_rate"] = op.get("fixed_rate")
        f["pose_frame_bytes"] = POSE_FRAME_BYTES + (LINK_OVERHEAD_BYTES if self.authenticated else 0)

    def loop1_figures(self) -> None:
        rows, f = self.loop1, self.figures
        if len(rows) < 2:
            self.not_computed["loop1"] = "the file has no loop-1 samples (no operator side, or cut before)"
            return
        rate_hz = float((self.operator_config or {}).get("loop_rate_hz", 1000.0))
        tick = rows[:, _L1["tick_time_s"]]
        self.duration_s = float(tick[-1] - tick[0]) + 1.0 / rate_hz
        duration = self.duration_s
        latency_ms = (rows[:, _L1["command_time_s"]] - rows[:, _L1["stylus_time_s"]]) * 1000
        i = _L1["stylus_force_x_n"]
        force = np.linalg.norm(rows[:, i : i + 3], axis=1)
        contact = rows[:, _L1["dt1_in_contact"]] > 0.5
        f["duration_s"] = round(duration, 3)
        f["loop1_rate_hz"] = round(len(rows) / duration, 1)
        f["loop1_p50_ms"] = _r(np.percentile(latency_ms, 50), 3)
        f["loop1_p99_ms"] = _r(np.percentile(latency_ms, 99), 3)
        origin = float(self.rec.metadata.get("operator_end", {}).get("loop1_origin_s", "nan"))
        f["loop1_missed_ticks"] = _missed(tick, 1.0 / rate_hz, origin)
        f["stylus_force_max_n"] = round(float(force.max(initial=0.0)), 4)
        f["stylus_force_mean_n"] = round(float(force[contact].sum()) / max(int(contact.sum()), 1), 4)
        f["contact_time_s"] = round(int(contact.sum()) / rate_hz, 3)

    def link_figures(self) -> None:
        f, duration = self.figures, self.duration_s
        if duration is None:
            self.remote_link_figures()
            return
        overhead = LINK_OVERHEAD_BYTES if self.authenticated else 0
        tx = [m for t, ms in self.rec.topics.items() if t.startswith("/operator/tx/") for m in ms]
        uplink, datagrams = _sent_bytes(tx, overhead)
        video = self.topic("operator", "rx", "video_chunk")
        rx = [
            m
            for t, ms in self.rec.topics.items()
            if t.startswith("/operator/rx/") and t != "/operator/rx/video_chunk"
            for m in ms
        ]  # an undecodable datagram has its size as "bytes"
        downlink = sum(m.value.get("wire_bytes", m.value.get("bytes", 0)) for m in rx)
        poses = self.topic("operator", "tx", "pose_frame")
        keepalives = self.topic("operator", "tx", "pose_keepalive")
        f["link_seen_by"] = "operator"  # the uplink as it sent it, the downlink as it took it in
        f["pose_frames_sent"] = len(poses)
        f["pose_frames_per_s"] = round(len(poses) / duration, 2)
        f["pose_keepalive_messages"] = len(keepalives)
        f["pose_keepalive_messages_per_s"] = round(len(keepalives) / duration, 2)
        f["uplink_bytes_per_s"] = round(uplink / duration, 1)
        f["uplink_wire_bytes_per_s"] = round((uplink + IP_UDP_HEADER_BYTES * datagrams) / duration, 1)
        f["downlink_bytes_per_s"] = round(downlink / duration, 1)
        f["video_bytes_per_s"] = round(sum(m.value["wire_bytes"] for m in video) / duration, 1)
        f["video_frames_per_s"] = round(len(self.rec.messages("/operator/video")) / duration, 2)
        f["clouds_received"] = len(self.rec.messages("/operator/foreign_cloud"))
        self.latency_and_loss()

    def remote_link_figures(self) -> None:
        """A file with the remote side only: the link as the remote saw it, timed by its servo loop."""
        f, servo = self.figures, self.servo
        if len(servo) < 2:
            self.not_computed["link"] = "no loop-1 or servo samples to time the session by"
            return
        duration = float(servo[-1, _SV["tick_time_s"]] - servo[0, _SV["tick_time_s"]])
        got = [m for t, ms in self.rec.topics.items() if t.startswith("/remote/rx/") for m in ms]
        sent = [m for t, ms in self.rec.topics.items() if t.startswith("/remote/tx/") for m in ms]
        f["pose_frames_received"] = len(self.topic("remote", "rx", "pose_frame"))
        f["uplink_bytes_per_s"] = round(
            sum(m.value.get("wire_bytes", m.value.get("bytes", 0)) for m in got) / duration, 1
        )
        f["downlink_bytes_per_s"] = round(sum(m.value["wire_bytes"] for m in sent) / duration, 1)
        f["link_seen_by"] = "remote"  # the uplink as it took it in, the downlink as it sent it

    def latency_and_loss(self) -> None:
        f = self.figures
        rtts = []
        for m in self.topic("operator", "rx", "heartbeat"):
            v = m.value
            if v.get("origin_time_us"):
                rtts.append(
                    m.log_time_ns / 1000 - v["origin_time_us"] - (v["send_time_us"] - v["receive_time_us"])
                )
        f["heartbeat_rtt_ms_median"] = _r(np.median(rtts) / 1000, 3) if rtts else None
        if "remote" not in self.rec.sides or "operator" not in self.rec.sides:
            self.not_computed["one_way"] = "the file has one side only: one-way latency and loss need both"
            return
        sent = {m.value["seq"]: m.log_time_ns for m in self.topic("operator", "tx", "pose_frame")}
        got = {}
        for m in self.topic("remote", "rx", "pose_frame"):
            got.setdefault(m.value["seq"], m.log_time_ns)
        one_way_ms = [(got[s] - sent[s]) / 1e6 - self.offset_s * 1000 for s in sent if s in got]
        f["pose_one_way_p50_ms"] = _r(np.percentile(one_way_ms, 50), 3) if one_way_ms else None
        f["pose_one_way_p99_ms"] = _r(np.percentile(one_way_ms, 99), 3) if one_way_ms else None
        f["measured_uplink_loss"] = _loss(self.rec, "operator", "remote", _TX_UPLINK)
        f["measured_downlink_loss"] = _loss(self.rec, "remote", "operator", _TX_DOWNLINK)

    def remote_figures(self) -> None:
        rows, f = self.servo, self.figures
        if len(rows) < 2:
            self.not_computed["servo"] = "the file has no servo samples (no remote side, or cut before)"
            return
        rate_hz = float((self.remote_config or {}).get("servo_rate_hz", 500.0))
        tick = rows[:, _SV["tick_time_s"]]
        holding = rows[:, _SV["holding"]] > 0.5
        following = np.flatnonzero(~holding)
        if len(following):
            first = int(following[0])  # the tick that applied the first pose: teleoperation from the next
            ticks = len(rows) - 1 - first
            seconds = float(tick[-1] - tick[first])
            missed = _missed(tick[first:], 1.0 / rate_hz)
        else:
            ticks, seconds, missed = (
                len(rows),
                float(tick[-1] - tick[0]) + 1.0 / rate_hz,
                _missed(tick, 1 / rate_hz),
            )
        f["servo_rate_hz"] = round(ticks / seconds, 1) if seconds > 0 else 0.0
        f["servo_missed_ratio"] = round(missed / (ticks + missed), 5) if ticks + missed else 0.0
        f["servo_teleop_ticks"] = ticks if len(following) else 0
        # A pose taken in while following, to the end of the servo tick that took it (the live figure
        # runs from its decoding to the servo call inside that tick: a fraction of a tick shorter).
        wall = rows[:, _SV["wall_time_s"]]
        taken = np.array([m.log_time_ns for m in self.topic("remote", "rx", "pose_frame")], dtype=float) / 1e9
        tick_of = np.searchsorted(wall, taken - 1e-9)
        tick_of = tick_of[tick_of < len(wall)]
        following_ticks = tick_of[~holding[tick_of]]
        delays_ms = (wall[following_ticks] - taken[: len(tick_of)][~holding[tick_of]]) * 1000
        f["pose_to_servo_p50_ms"] = _r(np.percentile(delays_ms, 50), 3) if len(delays_ms) else None
        f["pose_to_servo_p99_ms"] = _r(np.percentile(delays_ms, 99), 3) if len(delays_ms) else None
        reason = rows[:, _SV["hold_reason"]].astype(int)
        starts = np.flatnonzero(holding[1:] & ~holding[:-1]) + 1
        for key, code in _HOLDS.items():
            f[key] = int(np.sum(reason[starts] == code))
        f["safety_interventions"] = int(rows[-1, _SV["safety_interventions"]])
        faults = [
            m.value["detail"] for m in self.rec.messages("/remote/events") if m.value["event"] == "hold_fault"
        ]
        faults += [
            m.value["detail"]
            for m in self.rec.messages("/operator/events")
            if m.value["event"] == "operator_fault"
        ]
        f["fault"] = faults[0] if faults else None

    def tracking_figures(self) -> None:
        f = self.figures
        loop1 = self.loop1
        if len(loop1) < 2:
            self.not_computed["tracking"] = "no loop-1 samples (DT1's path)"
            return
        t = loop1[:, _L1["wall_time_s"]] + self.offset_s  # DT1 onto the remote's clock, as the summary does
        i = _L1["dt1_tip_x_m"]
        if len(self.truth):
            j = _TR["tip_x_m"]
            truth_t, truth_tip = self.truth[:, _TR["wall_time_s"]], self.truth[:, j : j + 3]
            result, why = leader_tracking(t, loop1[:, i : i + 3], truth_t, truth_tip)
            f["tracking_rms_mm"] = None if result is None else round(result.rms_m * 1000, 3)
            f["tracking_max_mm"] = None if result is None else round(result.max_m * 1000, 3)
            f["lag_ms"] = None if result is None else round(result.lag_s * 1000, 1)
            if why is not None:
                self.not_computed["tracking"] = why
            steps = np.linalg.norm(np.diff(truth_tip, axis=0), axis=1)
            f["max_tip_step_mm"] = round(float(np.max(steps, initial=0.0)) * 1000, 3)
        else:
            self.not_computed["tracking"] = (
                "no true robot tip (/sim/robot_tip_truth: a simulated robot's evaluation only)"
            )
        if len(self.servo):
            k = _L1["dt1_rest_tip_x_m"]
            s = _SV["dt2_tip_x_m"]
            measured, why = leader_tracking(
                t, loop1[:, k : k + 3], self.servo[:, _SV["wall_time_s"]], self.servo[:, s : s + 3]
            )
            f["tracking_measured_rms_mm"] = None if measured is None else round(measured.rms_m * 1000, 3)
            if why is not None:
                self.not_computed.setdefault("tracking_measured", why)

    def file_figures(self) -> None:
        f, rec = self.figures, self.rec
        times = [m.log_time_ns for ms in rec.topics.values() for m in ms]
        span_s = (max(times) - min(times)) / 1e9 if times else 0.0
        f["recording_bytes"] = rec.size_bytes
        f["recording_s"] = round(span_s, 3)
        f["recording_mb_per_hour"] = round(rec.size_bytes / span_s * 3600 / 1e6, 2) if span_s > 0 else None


_TX_UPLINK = ("pose_frame", "pose_keepalive", "heartbeat")
_TX_DOWNLINK = (
    "robot_state",
    "safety_limits",
    "heartbeat",
    "point_cloud_chunk",
    "packed_cloud_chunk",
    "video_chunk",
)


def _loss(rec: Recording, sender: str, receiver: str, names: tuple[str, ...]) -> float | None:
    """Share of the messages `sender` sent that `receiver` never took in (by type and seq)."""
    sent = {(n, m.value["seq"]) for n in names for m in rec.messages(f"/{sender}/tx/{n}")}
    if not sent:
        return None
    got = {(n, m.value["seq"]) for n in names for m in rec.messages(f"/{receiver}/rx/{n}")}
    return round(len(sent - got) / len(sent), 5)


def clock_offset_s(recording: Recording) -> float:
    """The remote's clock less the operator's (s), as the operator resolved it (0: the same, or unknown)."""
    end = recording.metadata.get("operator_end", {})
    return float(end.get("resolved_remote_clock_offset_s", "0") or 0)


def _json(text: str | None):
    return None if not text else json.loads(text)


def session_report(recording: Recording) -> SessionReport:
    """Return the figures of a recording (the module doc says how each is computed)."""
    work = _Figures(recording)
    work.config_echo()
    work.loop1_figures()
    work.link_figures()
    work.remote_figures()
    work.tracking_figures()
    work.file_figures()
    return SessionReport(
        path=str(recording.path),
        figures=work.figures,
        not_computed=work.not_computed,
        missing=list(recording.missing),
        sides=list(recording.sides),
    )


REPORT_LABELS = (
    ("duration_s", "session (loop 1)", "s"),
    ("tracking_rms_mm", "robot vs DT1 after the lag, RMS", "mm"),
    ("tracking_max_mm", "robot vs DT1 after the lag, max", "mm"),
    ("tracking_measured_rms_mm", "measured joints vs DT1 after the lag, RMS", "mm"),
    ("lag_ms", "robot behind DT1 (best-aligned lag)", "ms"),
    ("pose_one_way_p50_ms", "pose one-way latency, median", "ms"),
    ("pose_one_way_p99_ms", "pose one-way latency, p99", "ms"),
    ("heartbeat_rtt_ms_median", "heartbeat round trip, median", "ms"),
    ("loop1_p99_ms", "loop 1 stylus → DT1 command, p99", "ms"),
    ("measured_uplink_loss", "uplink messages lost (measured)", ""),
    ("measured_downlink_loss", "downlink messages lost (measured)", ""),
    ("uplink_bytes_per_s", "uplink (operator → remote)", "B/s"),
    ("downlink_bytes_per_s", "downlink (remote → operator)", "B/s"),
    ("pose_frames_sent", "pose frames sent", ""),
    ("loop1_missed_ticks", "loop 1 ticks missed", ""),
    ("servo_missed_ratio", "servo ticks missed", "%"),
    ("watchdog_holds", "watchdog holds", ""),
    ("safety_interventions", "safety interventions", ""),
    ("fault", "fatal fault", ""),
    ("recording_bytes", "recording size", "B"),
    ("recording_mb_per_hour", "recording rate", "MB/h"),
)


def format_session_report(report: SessionReport) -> str:
    """Return the report as an aligned table, then what was not computed and what the file lacks."""
    width = max(len(label) for _, label, _ in REPORT_LABELS)
    lines = [f"Session {report.path} ({', '.join(report.sides) or 'no side'})"]
    for key, label, unit in REPORT_LABELS:
        value = report.figures.get(key)
        text = "n/a" if value is None else format_figure(value, unit)
        lines.append(f"  {label:<{width}}  {text} {unit if value is not None else ''}".rstrip())
    lines.extend(f"{k.replace('_', ' ')}: not computed — {why}" for k, why in report.not_computed.items())
    if report.missing:
        lines.append("the file is incomplete; missing:")
        lines.extend(f"  - {what}" for what in report.missing)
    return "\n".join(lines)
