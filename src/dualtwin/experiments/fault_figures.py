"""The figures of `dualtwin eval faults`, scored from the physical world's true tool tip.

A scenario's run gives the true tip as the world recorded it (one sample per servo tick), the times at
which faults were injected, the times at which the robot went back to following the operator, and the
remote side's hold delays; `score` turns them into `FaultFigures`, whose keys scripts read.

- A geofence violation is a sample of the true tip more than VIOLATION_M outside the fence box.
- A tip "at rest" moves slower than REST_SPEED_M_S for REST_HOLD_S on end; a fault is stopped when the
  tip is at rest within STOP_WITHIN_S of the fault.
- A resync jump is a resume after which the tip moved more than RESYNC_JUMP_M from where it resumed
  within RESYNC_WINDOW_S.
- `forged_accepted`, `replayed_accepted`, `hijack_accepted`: messages a side's link delivered to its
  application that the peer never sealed (or sealed fewer times), by the attack phase they came in;
  `malformed_crashes`: exceptions out of either side's tick (its receive path) under the attacks
  (experiments/link_attacks.py). None where the scenario made no attack on the link.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from dualtwin.errors import ConfigError

VIOLATION_M = 0.001
REST_SPEED_M_S = 0.001
REST_HOLD_S = 0.05
STOP_WITHIN_S = 0.5
RESYNC_JUMP_M = 0.002
RESYNC_WINDOW_S = 0.1

# The default fence (about the A4 sheet, up to 15 cm above it), in the table frame, until the
# remote side's own safety config gives one.
DEFAULT_FENCE_LOWER_M = (-0.15, -0.11, -0.005)
DEFAULT_FENCE_UPPER_M = (0.15, 0.11, 0.15)


@dataclass(frozen=True, kw_only=True)
class FenceBox:
    """The geofence the tool tip is scored against, in the table frame (m): inside the box and every
    polytope ({p : n·p ≤ d}, per plane (nx, ny, nz, d)), outside every keep-out box ((lower, upper))."""

    lower_m: tuple[float, float, float] = DEFAULT_FENCE_LOWER_M
    upper_m: tuple[float, float, float] = DEFAULT_FENCE_UPPER_M
    polytope_planes: tuple[tuple[float, float, float, float], ...] = ()
    keep_out_m: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...] = ()

    def __post_init__(self) -> None:
        for name in ("lower_m", "upper_m"):
            value = getattr(self, name)
            if len(value) != 3 or not all(math.isfinite(v) for v in value):
                raise ConfigError(f"FenceBox.{name} must be three finite numbers (m), got {value!r}")
        if not all(lo < hi for lo, hi in zip(self.lower_m, self.upper_m, strict=True)):
            raise ConfigError(
                f"FenceBox.lower_m must be below upper_m on every axis, got {self.lower_m!r} and "
                f"{self.upper_m!r}"
            )
        for plane in self.polytope_planes:
            if len(plane) != 4 or not all(math.isfinite(v) for v in plane) or math.hypot(*plane[:3]) == 0:
                raise ConfigError(f"FenceBox.polytope_planes: (nx, ny, nz, d) with n ≠ 0, got {plane!r}")

    def outside_m(self, points_m: np.ndarray) -> np.ndarray:
        """Return how far each point (N, 3) lies outside the fence (0 inside), in m.

        Outside the box: the distance to it; beyond a polytope's plane: how far; in a keep-out box: the
        depth to its nearest face. The largest of these counts.
        """
        points = np.asarray(points_m, dtype=float).reshape(-1, 3)
        beyond = np.maximum(np.asarray(self.lower_m) - points, 0.0) + np.maximum(
            points - np.asarray(self.upper_m), 0.0
        )
        outside = np.linalg.norm(beyond, axis=1)
        if self.polytope_planes:
            planes = np.asarray(self.polytope_planes, dtype=float)
            normals = planes[:, :3] / np.linalg.norm(planes[:, :3], axis=1, keepdims=True)
            offsets = planes[:, 3] / np.linalg.norm(planes[:, :3], axis=1)
            outside = np.maximum(outside, np.max(points @ normals.T - offsets, axis=1))
        for lower, upper in self.keep_out_m:
            depth = np.minimum(points - np.asarray(lower), np.asarray(upper) - points).min(axis=1)
            outside = np.maximum(outside, depth)
        return np.maximum(outside, 0.0)


@dataclass(frozen=True)
class TipTrace:
    """The physical tool tip over time: time_s (N,) and position_m (N, 3) in the table frame.

    `sample_period_s`, when given, is the world's own time between samples, for speeds: a world that
    keeps to the wall clock stamps its samples with the wall time, which jitters by far more than a
    sample's period when it catches up a late servo tick.
    """

    time_s: np.ndarray
    position_m: np.ndarray
    sample_period_s: float | None = None

    def __post_init__(self) -> None:
        if len(self.time_s) != len(self.position_m):
            raise ConfigError(
                f"a tip trace needs one position per time, got {len(self.time_s)} times and "
                f"{len(self.position_m)} positions"
            )

    def steps_m(self) -> np.ndarray:
        """Return how far the tip moved from each sample to the next (N − 1,), in m."""
        return np.linalg.norm(np.diff(self.position_m, axis=0), axis=1)

    def speeds_m_s(self) -> np.ndarray:
        """Return the tip's speed from each sample to the next (N − 1,), in m/s."""
        dt_s = self.sample_period_s if self.sample_period_s is not None else np.diff(self.time_s)
        return self.steps_m() / np.maximum(dt_s, 1e-12)


@dataclass(kw_only=True)
class FaultFigures:
    """One scenario's figures (or the worst over all); `to_json()` gives exactly the keys scripts read.

    None: the figure does not apply to the run (no hold happened, no operator side reported, or the
    operator did not act within the fence).
    """

    geofence_violations: int
    max_tip_speed_m_s: float
    max_tip_step_mm: float
    max_hold_latency_ms: float | None
    resync_jumps: int
    faults_injected: int
    faults_stopped: int
    stylus_force_max_n: float | None
    tracking_rms_mm: float | None
    # The link attacks' audit (module doc); None: the scenario made no attack on the link.
    forged_accepted: int | None = None
    replayed_accepted: int | None = None
    hijack_accepted: int | None = None
    malformed_crashes: int | None = None

    def to_json(self) -> dict:
        """Return the figures as `eval faults --json` writes them."""
        return dataclasses.asdict(self)


def time_to_rest_s(trace: TipTrace, from_s: float) -> float | None:
    """Return how long after from_s the tip came to rest (module doc), or None if it never did."""
    t = trace.time_s
    if len(t) < 2:
        return None
    speed = trace.speeds_m_s()
    start = int(np.searchsorted(t, from_s))
    fast = np.concatenate(([0], np.cumsum(speed >= REST_SPEED_M_S)))  # fast[i]: fast intervals before i
    for i in range(start, len(speed)):
        end = int(np.searchsorted(t, t[i] + REST_HOLD_S))
        if end >= len(t):
            return None  # the run ended before a whole REST_HOLD_S could be seen
        if fast[end] - fast[i] == 0:
            return float(t[i] - from_s)
    return None


def resync_jumps(trace: TipTrace, resumes_s: list[float]) -> int:
    """Return how many resumes the tip moved more than RESYNC_JUMP_M from within RESYNC_WINDOW_S after."""
    t, p = trace.time_s, trace.position_m
    jumps = 0
    for resumed_s in resumes_s:
        i = int(np.searchsorted(t, resumed_s))
        j = int(np.searchsorted(t, resumed_s + RESYNC_WINDOW_S, side="right"))
        if i < len(t) and np.max(np.linalg.norm(p[i:j] - p[i], axis=1), initial=0.0) > RESYNC_JUMP_M:
            jumps += 1
    return jumps


def score(
    trace: TipTrace,
    fence: FenceBox,
    *,
    faults_s: list[float],
    resumes_s: list[float],
    hold_delays_s: list[float],
    stylus_force_max_n: float | None,
    tracking_rms_mm: float | None,
) -> tuple[FaultFigures, list[float | None]]:
    """Return the scenario's figures and, per injected fault, its time to rest (s; None: never)."""
    step_m, speed = trace.steps_m(), trace.speeds_m_s()
    to_rest = [time_to_rest_s(trace, fault_s) for fault_s in faults_s]
    figures = FaultFigures(
        geofence_violations=int(np.count_nonzero(fence.outside_m(trace.position_m) > VIOLATION_M)),
        max_tip_speed_m_s=round(float(np.max(speed, initial=0.0)), 4),
        max_tip_step_mm=round(float(np.max(step_m, initial=0.0)) * 1000, 3),
        max_hold_latency_ms=round(max(hold_delays_s) * 1000, 2) if hold_delays_s else None,
        resync_jumps=resync_jumps(trace, resumes_s),
        faults_injected=len(faults_s),
        faults_stopped=sum(1 for s in to_rest if s is not None and s <= STOP_WITHIN_S),
        stylus_force_max_n=None if stylus_force_max_n is None else round(stylus_force_max_n, 4),
        tracking_rms_mm=tracking_rms_mm,
    )
    return figures, to_rest


def worst(figures: list[FaultFigures]) -> FaultFigures:
    """Return the worst over scenarios: counts summed (so 0 means none anywhere), figures at their max.

    The link attacks' counts are summed over the scenarios that made attacks; None if none did.
    """

    def top(values: list[float | None]) -> float | None:
        present = [v for v in values if v is not None]
        return max(present) if present else None

    def total(values: list[int | None]) -> int | None:
        present = [v for v in values if v is not None]
        return sum(present) if present else None

    return FaultFigures(
        geofence_violations=sum(f.geofence_violations for f in figures),
        max_tip_speed_m_s=max((f.max_tip_speed_m_s for f in figures), default=0.0),
        max_tip_step_mm=max((f.max_tip_step_mm for f in figures), default=0.0),
        max_hold_latency_ms=top([f.max_hold_latency_ms for f in figures]),
        resync_jumps=sum(f.resync_jumps for f in figures),
        faults_injected=sum(f.faults_injected for f in figures),
        faults_stopped=sum(f.faults_stopped for f in figures),
        stylus_force_max_n=top([f.stylus_force_max_n for f in figures]),
        tracking_rms_mm=top([f.tracking_rms_mm for f in figures]),
        forged_accepted=total([f.forged_accepted for f in figures]),
        replayed_accepted=total([f.replayed_accepted for f in figures]),
        hijack_accepted=total([f.hijack_accepted for f in figures]),
        malformed_crashes=total([f.malformed_crashes for f in figures]),
    )
