"""A simulated human operator who traces the printed spiral with the stylus, as a participant would.

It is a `HapticDevice` on the lock-step clock (a stylus whose hand is a model), so it plugs into
`run_lockstep` in place of the scripted stylus (experiments/operator_run.py). The hand:

1. holds the stylus at its home (`MotionMapper.calibrate` anchors it there), reaches above the spiral's
   inner end and puts the pen down, in minimum-jerk movements (Flash & Hogan 1985);
2. traces the spiral by steering the pen along the printed path from where it believes the pen is: the tool
   tip *as it sees it* (`TipView`: DT1's tip in the twin condition, the last video frame's in the video
   condition), seen through its own visuomotor delay and carried forward by a Smith predictor over the
   delays it is used to (its own), plus an integral correction across the path at the crossover frequency
   of human manual control. A delay it does not know (the link's, the video pipeline's, the robot's lag)
   leaves its belief behind the pen; on a curve the path's direction there points out of the curve by the
   angle the path turns in that delay, so the pen drifts outwards, faster as the curve tightens and the
   speed grows (∝ κ·v²·delay), and the correction, seen that delay late too, overshoots: how a stale
   picture of a curved path makes the video condition stray (Beech, Stanton Fraser & Gilchrist 2025, J Vis
   25(6):8: people first exposed to a feedback delay often overshoot);
3. moves at its steering-law speed (Accot & Zhai 1997: the local form, speed ∝ the width across the path),
   slowed as the error it sees across the path grows (the room left to the nearer edge), and stopped,
   waiting, while it sees the pen outside the path (move-and-wait, Ferrell 1965);
4. lifts the pen at the outer end.

Between intention and stylus: a critically damped second-order neuromuscular lag, the hand's heading noise
(the direction of a drawn stroke wanders by a few degrees), and physiological tremor at 8–12 Hz.

Scaling: the operator keeps the hand speed at which it would trace the printed path by hand (W/b in hand
space, the "preferred hand speed" mechanism): at a ratio k (stylus m per robot m) the robot moves at 1/k of
it, so the time goes as k. The alternative, `visual_width`, keeps the steering-law speed of the path as seen
on the screen (robot space): the steering law is scale invariant, so the time does not change with k. Both
are here (`speed_mechanism`); docs/architecture.md shows what each predicts.

Practice (`TracingTask.practised`): an expert, as the paper's scaling table was drawn by, has learned the
system's lag: its Smith predictor holds the lag it sees between its hand and the screen, estimated as it
traces (Foulkes & Miall 2000, Exp Brain Res 131:101: people tracking with a delayed view adapt to the
delay; Jackson & Miall 2006, Exp Brain Res 172:77, read the adaptation as a change of the feed-forward
rather than of a Smith predictor: either way, the expert no longer acts on the pen as it was that lag
ago). The spiral task's participants met each condition once, so they have not (the default).

Every constant is taken from the literature named beside it and drawn per participant from the range
there (`draw_participants`); none is fitted to the paper's results.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from dualtwin.errors import ConfigError, DeviceError
from dualtwin.experiments.operator_kernels import (
    WALK_DRIFT,
    WALK_INTENT,
    hand_step,
    pack_geometry,
    trace_step,
)
from dualtwin.haptics.device import GEOMAGIC_TOUCH_LIMITS, HapticLimits, HapticState
from dualtwin.runtime.clock import Clock

# --- the population: each range from its source; a participant draws uniformly within it --------------
# Visuomotor delay: corrections of a seen error of the hand's path begin about 100–200 ms later (Saunders &
# Knill 2005, Exp Brain Res 162:458: corrections of a displaced virtual fingertip within 117 ms across the
# movement, 130–200 ms along it; Keele & Posner 1968, J Exp Psychol 77:155, not checked here;
# notes/operator-model.md: 100–200 ms).
VISUOMOTOR_DELAY_S = (0.10, 0.20)
# Neuromuscular lag, a critically damped second-order low-pass (two first-order stages of τ each): muscle
# activation dynamics are first order (Winters 1995; Thelen 2003, as OpenSim implements them), and a twitch
# reaches its peak force 5 ms (ocular muscles) to 40–50 ms (slow-twitch ones) after the action potential,
# relaxing more slowly (OpenSim's "First-Order Activation Dynamics" page); "tens of ms" (notes). The range
# 20–40 ms is within that; Zajac 1989 (Crit Rev Biomed Eng 17:359) and Winters & Stark 1985 (IEEE TBME
# 32:826), cited before, were not checked here.
NEUROMUSCULAR_TAU_S = (0.02, 0.04)
# Physiological tremor: 8–12 Hz (a distinct spectral peak in 6–12 Hz in vitreoretinal surgeons' pointing,
# and "50–200 µm RMS at 8–12 Hz" in the studies that paper reviews: PMC3989364, 2013; Riviere, Rader &
# Khosla 1997, "Characteristics of hand motion of eye surgeons": 49 µm RMS holding an instrument still, most
# of it below 2 Hz). Per axis, 20–60 µm is 35–104 µm in 3-D: the steady hands' end of those figures (an
# earlier "38 µm per axis, Riviere et al. 1998" could not be checked and is not relied on). A half-power
# bandwidth of about 2 Hz around the peak (Elble & Koller 1990, "Tremor"; not checked here).
TREMOR_HZ = (8.0, 12.0)
TREMOR_RMS_M = (20e-6, 60e-6)
TREMOR_BANDWIDTH_HZ = 2.0
# Steering law T = a + b ∫ ds / W (Accot & Zhai 1997, CHI '97: in its local form "the speed of movement is
# linearly related to the normal constraint", Zhai's own summary); the instantaneous speed is W / b. b, the
# time per unit of the steering index, is taken as 0.1–0.2 s for a stylus; NOT VERIFIED: the figures of
# Accot & Zhai 1997/1999 could not be read here (only the law's form was), so this range is the one number
# of the model's speed that stands on memory. It sets the absolute times and, through the speed, how far an
# unknown delay carries the pen off a curve (∝ v²); the ratios between the scaling modes do not depend on it.
STEERING_B_S = (0.10, 0.20)
# Crossover model of human manual control (McRuer & Jex 1967, IEEE Trans HFE-8:231): around the crossover
# frequency the operator and the controlled element together act as an integrator with a delay, ωc e^(-sτ)/s
# (the form checked here); ωc ~ 3–5 rad/s for a position-controlled element is NOT VERIFIED here (the
# papers' tables could not be read).
CROSSOVER_RAD_S = (3.0, 5.0)
# Direction noise of a drawn stroke, a few degrees SD: in planar reaching the directional variability is
# constant in angle, independent of the movement's extent (Gordon, Ghilardi & Ghez 1994, Exp Brain Res
# 99:97, checked); the 2–4° SD is NOT VERIFIED here (the paper's figures could not be read). It wanders with
# a correlation time of one visuomotor delay: a heading is kept until what it did is seen (Craik 1947).
HEADING_SD_RAD = (math.radians(2.0), math.radians(4.0))
# The hand's movements around the trace, minimum-jerk (Flash & Hogan 1985, J Neurosci 5:1688), with
# durations of an unhurried reach of a few centimetres (~ 0.5–1 s, Flash & Hogan's own).
REACH_S = 1.0
PEN_DOWN_S = 0.5
PEN_UP_S = 0.3
HOLD_S = 0.3  # at the stylus home first: the mapper anchors to the first sample
# The operator's screen refreshes at 60 Hz: what it shows (DT1 or the last frame) is sampled there.
DISPLAY_REFRESH_HZ = 60.0

SPEED_MECHANISMS = ("hand_speed", "visual_width")
# An expert's lag estimate (`TracingTask.practised`): the lags looked through, from intention to screen
# (the largest loop of the experiments, video at 100 ms RTT, is some 250 ms), and the span over which the
# hand's own movement weighs an estimate.
LAG_SEARCH_TICKS = 600
LAG_WEIGHT_S = 0.1
_NO_NOISE = np.zeros(3)  # the tremor's draws on a tick it holds still (no time passed, or no tremor)
_NO_NOISE.setflags(write=False)


@dataclass(frozen=True, kw_only=True)
class Participant:
    """One simulated participant's constants (each drawn from its literature range, module constants)."""

    index: int
    visuomotor_delay_s: float
    neuromuscular_tau_s: float
    tremor_hz: float
    tremor_rms_m: float
    steering_b_s: float
    crossover_rad_s: float
    heading_sd_rad: float
    noise_seed: int  # the seed of this participant's own noise (tremor, heading)

    def __post_init__(self) -> None:
        checks = {
            "visuomotor_delay_s": (0.0, 1.0),
            "neuromuscular_tau_s": (0.001, 0.2),
            "tremor_hz": (1.0, 30.0),
            "tremor_rms_m": (0.0, 1e-3),
            "steering_b_s": (0.01, 2.0),
            "crossover_rad_s": (0.1, 30.0),
            "heading_sd_rad": (0.0, 0.5),
        }
        for name, (low, high) in checks.items():
            value = getattr(self, name)
            if not (math.isfinite(value) and low <= value <= high):
                raise ConfigError(f"Participant.{name} must be in [{low}, {high}], got {value!r}")

    def to_json(self) -> dict:
        """Return the constants as a JSON object."""
        return {
            "index": self.index,
            "visuomotor_delay_ms": round(1000 * self.visuomotor_delay_s, 1),
            "neuromuscular_tau_ms": round(1000 * self.neuromuscular_tau_s, 1),
            "tremor_hz": round(self.tremor_hz, 2),
            "tremor_rms_um": round(1e6 * self.tremor_rms_m, 1),
            "steering_b_s": round(self.steering_b_s, 3),
            "crossover_rad_s": round(self.crossover_rad_s, 2),
            "heading_sd_deg": round(math.degrees(self.heading_sd_rad), 2),
        }


def draw_participants(count: int, seed: int) -> list[Participant]:
    """Return `count` participants, each constant drawn uniformly from its range (seeded: (seed, index))."""
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ConfigError(f"participants must be a positive integer, got {count!r}")
    people = []
    for index in range(count):
        rng = np.random.default_rng((seed, index))

        def draw(bounds: tuple[float, float], rng=rng) -> float:
            return float(rng.uniform(*bounds))

        people.append(
            Participant(
                index=index,
                visuomotor_delay_s=draw(VISUOMOTOR_DELAY_S),
                neuromuscular_tau_s=draw(NEUROMUSCULAR_TAU_S),
                tremor_hz=draw(TREMOR_HZ),
                tremor_rms_m=draw(TREMOR_RMS_M),
                steering_b_s=draw(STEERING_B_S),
                crossover_rad_s=draw(CROSSOVER_RAD_S),
                heading_sd_rad=draw(HEADING_SD_RAD),
                noise_seed=int(rng.integers(2**31)),
            )
        )
    return people


class TipView(Protocol):
    """The tool tip as the operator's screen shows it now (table frame, m), or None while it shows none."""

    def tip_m(self) -> np.ndarray | None:
        """Return the tip shown now (3,), or None."""
        ...


@dataclass(frozen=True, kw_only=True)
class TracingTask:
    """What the operator traces and how its hand maps onto the robot (the MotionMapper's anchor).

    `path_m` is the printed centre line (N×2, table frame, from the inner end outwards, evenly spaced);
    `paper_z_m` the tip height that presses the pen on the paper; `stylus_home_m` the stylus at calibration
    and `tool_home_m` DT1's tip it is anchored to; `ratio` stylus m per robot m; `lift_m` the pen-up height
    above the paper (robot space).
    """

    path_m: np.ndarray
    path_width_m: float
    paper_z_m: float
    stylus_home_m: tuple[float, float, float]
    tool_home_m: tuple[float, float, float]
    ratio: float = 1.0
    lift_m: float = 0.01
    speed_mechanism: str = "hand_speed"
    practised: bool = False  # an expert: its internal model has learned the system's lag (see the module doc)

    def __post_init__(self) -> None:
        path = np.array(self.path_m, dtype=float)
        if path.ndim != 2 or path.shape[1] != 2 or len(path) < 3 or not np.isfinite(path).all():
            raise ConfigError(f"TracingTask.path_m must be N×2 finite points (N ≥ 3), got {path.shape}")
        path.setflags(write=False)
        object.__setattr__(self, "path_m", path)
        if not self.path_width_m > 0:
            raise ConfigError(f"TracingTask.path_width_m must be positive, got {self.path_width_m!r}")
        if not (math.isfinite(self.ratio) and 0.01 <= self.ratio <= 100):
            raise ConfigError(f"TracingTask.ratio must be in [0.01, 100], got {self.ratio!r}")
        if self.speed_mechanism not in SPEED_MECHANISMS:
            raise ConfigError(
                f"TracingTask.speed_mechanism must be one of {SPEED_MECHANISMS}, got {self.speed_mechanism!r}"
            )

    @property
    def spacing_m(self) -> float:
        """Return the distance between two points of the path."""
        return float(np.linalg.norm(self.path_m[1] - self.path_m[0]))

    @property
    def length_m(self) -> float:
        """Return the path's length."""
        return self.spacing_m * (len(self.path_m) - 1)

    def to_stylus(self, robot_m: np.ndarray) -> np.ndarray:
        """Return the stylus position whose target is robot_m (the MotionMapper's map, inverted, with its
        default identity alignment: the experiments' operator stands behind the robot)."""
        return np.asarray(self.stylus_home_m) + self.ratio * (robot_m - np.asarray(self.tool_home_m))

    def robot_speed_m_s(self, participant: Participant) -> float:
        """Return the pen's steering-law speed on the paper with no error seen (see the module doc)."""
        seen_width_speed = self.path_width_m / participant.steering_b_s  # W / b in the space of the width
        if self.speed_mechanism == "visual_width":
            return seen_width_speed  # the path as seen: robot space, whatever the ratio
        return seen_width_speed / self.ratio  # the hand keeps the speed it traces the print with


@dataclass
class OperatorTrace:
    """What the model did, for the experiment's report (simulated time, s)."""

    trace_start_s: float | None = None  # the pen came down and tracing began
    trace_end_s: float | None = None  # the end of the path was reached
    waiting_s: float = 0.0  # time spent stopped, seeing the pen outside the path
    seen_error_max_m: float = 0.0
    views: int = 0  # screen refreshes that showed a tip


def _min_jerk(u: float) -> float:
    """Return the minimum-jerk profile 10u³ − 15u⁴ + 6u⁵ at u in [0, 1] (Flash & Hogan 1985)."""
    u = min(max(u, 0.0), 1.0)
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


class SimulatedOperator:
    """A HapticDevice whose hand is the model of the module doc, on `clock` (the lock-step one).

    `attach_view(view)` gives it what it looks at (before the first read; with none it draws blind: feed-
    forward only). It integrates its dynamics at each `read()` (the device loop's 1 kHz).
    """

    def __init__(
        self,
        participant: Participant,
        task: TracingTask,
        clock: Clock,
        limits: HapticLimits = GEOMAGIC_TOUCH_LIMITS,
    ):
        self.participant = participant
        self.task = task
        self._clock = clock
        self._limits = limits
        self._view: TipView | None = None
        self.trace = OperatorTrace()
        self._orientation = np.array([1.0, 0.0, 0.0, 0.0])
        self._orientation.setflags(write=False)
        self._t0: float | None = None
        self._reset()

    def _reset(self) -> None:
        p, task = self.participant, self.task
        self._rng = np.random.default_rng(p.noise_seed)
        self._last_s: float | None = None
        self._progress_m = 0.0
        # The tracing's state (operator_kernels.py): the intended tip (xy, robot space, from the first
        # tracing tick), the heading noise's lateral displacement (hand space) and the heading noise.
        self._walk = np.zeros(5)
        self._intending = False
        # The hand (operator_kernels.hand_step): the neuromuscular lag's two stages (hand space, from the
        # first read), the tremor's position and velocity.
        self._hand_state = np.zeros((4, 3))
        self._hand_first = True
        self._homes = np.array([task.stylus_home_m, task.tool_home_m], dtype=float)
        # The screen's samples and the corrections issued, one per ms, for the delays looked back over.
        self._ring = 4096
        self._shown = np.full((self._ring, 2), np.nan)
        self._intentions = np.zeros((self._ring, 2))  # the noise-free intended tip, xy
        self._tick = 0
        self._tau_ticks = int(round(p.neuromuscular_tau_s * 1000.0))
        # Per participant, not per tick: the delays in ticks, the heading noise's correlation time, and the
        # tremor's resonance (x'' + 2ζω x' + ω² x = q w: stationary variance q² / (4ζω³)).
        self._delay_ticks = int(round(p.visuomotor_delay_s * 1000.0))
        # The delays the operator's internal model knows: its own (seeing, and the muscles' two stages).
        self._own_delay_ticks = int(round((p.visuomotor_delay_s + 2 * p.neuromuscular_tau_s) * 1000.0))
        self._heading_tau_s = max(p.visuomotor_delay_s, 1e-3)
        omega = 2 * math.pi * p.tremor_hz
        zeta = TREMOR_BANDWIDTH_HZ / (2 * p.tremor_hz)  # half-power bandwidth 2ζf
        self._tremor_damping, self._tremor_stiffness = 2 * zeta * omega, omega * omega
        self._tremor_q = p.tremor_rms_m * math.sqrt(4 * zeta * omega**3)
        self._lag_sum = 0.0  # an expert's estimate of the lag from intention to screen (ticks), weighted
        self._lag_weight = 0.0
        self._next_refresh_s = 0.0
        self._shown_now: tuple[float, float] | None = None
        self._done_s: float | None = None
        path = task.path_m
        self._path = path
        self._spacing_m = task.spacing_m
        self._length_m = task.length_m
        # The nearest-point search: 5 mm either side of the last (the adjacent turn is a turn's length away).
        self._window = int(0.005 / self._spacing_m) + 1
        self._nearest_index = 0
        tangent = np.gradient(path, axis=0)
        tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
        self._geometry = pack_geometry(path, tangent, np.column_stack([-tangent[:, 1], tangent[:, 0]]))
        self._speed_m_s = task.robot_speed_m_s(p)
        self._walk_params = np.array([
            self._spacing_m, self._length_m, task.path_width_m / 2, self._speed_m_s, p.crossover_rad_s,
            self._heading_tau_s, p.heading_sd_rad, task.ratio,
        ])  # fmt: skip
        start = np.array([path[0, 0], path[0, 1], task.paper_z_m])
        self._start_m = start
        self._above_m = start + np.array([0.0, 0.0, task.lift_m])
        self._reach_from_s = HOLD_S
        self._down_from_s = HOLD_S + REACH_S
        self._trace_from_s = HOLD_S + REACH_S + PEN_DOWN_S

    # --- HapticDevice ----------------------------------------------------------------------------
    @property
    def limits(self) -> HapticLimits:
        """Return the limits of the device the hand holds (the Touch's)."""
        return self._limits

    def attach_view(self, view: TipView) -> None:
        """Give the operator what its screen shows."""
        self._view = view

    def connect(self) -> None:
        """Start: the hand's time zero is now, at the stylus home."""
        self._t0 = self._clock.now()
        self.trace = OperatorTrace()
        self._reset()

    def close(self) -> None:
        """Let go of the stylus; safe to call twice."""
        self._t0 = None

    def apply_force(self, force_n: np.ndarray) -> None:
        """Take the rendered force; the model's hand does not yield to it (as a firm grip would not)."""
        if self._t0 is None:
            raise DeviceError("SimulatedOperator.apply_force() before connect(): call connect() first")
        force = np.asarray(force_n, dtype=float)
        if force.shape != (3,) or not np.isfinite(force).all():
            raise ConfigError(f"force_n must be 3 finite numbers in newtons, got {force_n!r}")

    def finished(self) -> bool:
        """Return whether the hand traced the whole path and lifted the pen."""
        return self._done_s is not None

    def read(self) -> HapticState:
        """Advance the hand to the clock's time and return the stylus sample there."""
        if self._t0 is None:
            raise DeviceError("SimulatedOperator.read() before connect(): call connect() first")
        now = float(self._clock.now())
        elapsed = now - self._t0
        dt = 0.0 if self._last_s is None else elapsed - self._last_s
        self._last_s = elapsed
        self._look(elapsed)
        intended = self._intended_tip(elapsed, dt)  # robot space (3,)
        hand = self._hand(intended, dt)
        self._tick += 1
        return HapticState.owning(hand, self._orientation, 0, now, True)

    # --- the model -------------------------------------------------------------------------------
    def _look(self, elapsed: float) -> None:
        """Sample the screen at its refresh (the tip it shows, xy); keep one sample a ms for the delay."""
        if self._view is not None and elapsed >= self._next_refresh_s:
            tip = self._view.tip_m()
            self._shown_now = None if tip is None else (float(tip[0]), float(tip[1]))
            self._next_refresh_s += 1.0 / DISPLAY_REFRESH_HZ
            if self._shown_now is not None:
                self.trace.views += 1
                if self.task.practised and self.trace.trace_start_s is not None:
                    self._learn_lag(np.array(self._shown_now))
        row = self._shown[self._tick % self._ring]
        if self._shown_now is None:
            row[:] = np.nan
        else:
            row[:] = self._shown_now

    def _learn_lag(self, shown: np.ndarray) -> None:
        """An expert's internal model holds the lag it has seen between its hand and the screen (Foulkes &
        Miall 2000, Exp Brain Res 131:101: people tracking with a delayed view adapt to the delay, as a
        delay inside a Smith predictor): at each refresh, the lag at which its own recent intentions best
        match the tip shown, averaged over the trace, each estimate weighted by how far the hand went in
        the last LAG_WEIGHT_S (a hand at rest says nothing of the lag)."""
        n = min(LAG_SEARCH_TICKS, self._tick - 1)
        back = int(LAG_WEIGHT_S * 1000)
        if n <= back:
            return
        rows = (self._tick - 1 - np.arange(n)) % self._ring
        offsets = self._intentions[rows] - shown
        lag = int(np.argmin(np.einsum("ij,ij->i", offsets, offsets)))
        moved = float(np.linalg.norm(self._intentions[rows[0]] - self._intentions[rows[back]]))
        self._lag_sum += moved * lag
        self._lag_weight += moved

    def _seen_row(self, ticks_back: int) -> int:
        """Return the row of the screen's ring with the tip the operator sees now, ticks_back ms ago (−1:
        none shown)."""
        if ticks_back >= self._tick or ticks_back >= self._ring:
            return -1
        row = (self._tick - ticks_back) % self._ring
        return -1 if math.isnan(self._shown[row, 0]) else row

    def _intended_tip(self, elapsed: float, dt: float) -> np.ndarray:
        """Return where the operator means the tip to be now (robot space), advancing the trace; its xy,
        without the hand's noise, goes into the intention ring (what the internal model knows it did)."""
        task = self.task
        if elapsed < self._reach_from_s:
            intended = np.asarray(task.tool_home_m, dtype=float)
        elif elapsed < self._down_from_s:
            u = _min_jerk((elapsed - self._reach_from_s) / REACH_S)
            intended = np.asarray(task.tool_home_m) + u * (self._above_m - np.asarray(task.tool_home_m))
        elif elapsed < self._trace_from_s:
            u = _min_jerk((elapsed - self._down_from_s) / PEN_DOWN_S)
            intended = self._above_m + u * (self._start_m - self._above_m)
        else:
            if self.trace.trace_start_s is None:
                self.trace.trace_start_s = elapsed
            aim = self._trace_step(elapsed, dt)
            self._intentions[self._tick % self._ring] = aim
            noisy = aim + self._walk[WALK_DRIFT : WALK_DRIFT + 2] / task.ratio
            z = task.paper_z_m
            if self.trace.trace_end_s is not None:
                u = _min_jerk((elapsed - self.trace.trace_end_s) / PEN_UP_S)
                if u >= 1.0 and self._done_s is None:
                    self._done_s = elapsed
                z += u * task.lift_m
            return np.array([noisy[0], noisy[1], z])
        self._intentions[self._tick % self._ring] = intended[:2]
        return intended

    def _trace_step(self, elapsed: float, dt: float) -> np.ndarray:
        """Steer along the path from where the pen is seen; return the intended tip (xy, noise-free).

        The arithmetic is operator_kernels.trace_step's (one kernel a tick); what it models:
        - Where the pen is: a Smith predictor (Miall, Weir, Wolpert & Stein 1993, J Motor Behav 25:203):
          the tip now is the tip seen plus what the hand did since, over the delays the operator knows (its
          own, and an expert's learned lag). A delay it does not know (the link's, the video's) leaves the
          prediction that much behind the pen. Nothing seen yet: its own intention is all it knows.
        - Where on the path it believes the pen is (the nearest point within a few mm of the last: its arc
          length), and how far off the path across it.
        - The steering law's local form (Accot & Zhai 1997): the speed is proportional to the width across
          the path, here the room the operator sees left to the nearer edge; stopped while it sees the pen
          outside (move and wait, Ferrell 1965). It moves the pen along the path as it runs from where it
          believes the pen is: behind the pen by a delay it does not know, on a curve that direction points
          out of the curve by the angle the path turns in that delay (κ·v·delay), and the pen drifts that
          way until it is seen off the path; the correction then comes that delay late too.
        - The integral correction of the crossover model (McRuer & Jex 1967) on the error across the path.
        - Heading noise (hand space): an Ornstein–Uhlenbeck heading error, correlation time one delay.
        """
        task, walk = self.task, self._walk
        if not self._intending:
            walk[WALK_INTENT : WALK_INTENT + 2] = self._path[0]
            self._intending = True
        predicted_ticks = self._own_delay_ticks
        if task.practised and self._lag_weight > 0:  # and, an expert, the system's lag it has learned
            predicted_ticks += max(0, int(round(self._lag_sum / self._lag_weight)) - 2 * self._tau_ticks)
        seen_row = self._seen_row(self._delay_ticks)
        before_row = (self._tick - predicted_ticks) % self._ring if predicted_ticks < self._tick else -1
        trace = self.trace
        tracing = trace.trace_end_s is None
        draw = float(self._rng.standard_normal()) if dt > 0 else 0.0
        index, seen_error, room, believed_m, ahead_m = trace_step(
            walk, self._shown, self._intentions, seen_row, before_row, self._geometry, self._nearest_index,
            self._window, self._walk_params, tracing, dt, draw,
        )  # fmt: skip
        self._nearest_index = index
        trace.seen_error_max_m = max(trace.seen_error_max_m, seen_error)
        if tracing:
            if room == 0.0:
                trace.waiting_s += dt
            self._progress_m = believed_m
            if ahead_m >= self._length_m:
                trace.trace_end_s = elapsed
        return walk[WALK_INTENT : WALK_INTENT + 2].copy()

    def _hand(self, intended_m: np.ndarray, dt: float) -> np.ndarray:
        """Return the stylus position for the intended tip (robot space): through the inverse motion map,
        two first-order stages of τ (the critically damped second-order lag from intention to hand), and
        a narrow-band (resonant) noise per axis at the participant's tremor frequency and RMS
        (operator_kernels.hand_step)."""
        p = self.participant
        a = 1.0 - math.exp(-dt / p.neuromuscular_tau_s) if dt > 0 else 0.0
        shaking = dt > 0 and p.tremor_rms_m != 0
        noise, scale = (
            (self._rng.standard_normal(3), self._tremor_q / math.sqrt(dt)) if shaking else (_NO_NOISE, 0.0)
        )
        out = np.empty(3)
        hand_step(
            intended_m, self._homes, self._hand_state, noise, self._hand_first, self.task.ratio, a, dt,
            shaking, scale, self._tremor_damping, self._tremor_stiffness, out,
        )  # fmt: skip
        self._hand_first = False
        return out


@dataclass(frozen=True, kw_only=True)
class OperatorFactory:
    """A picklable stylus factory for `LockstepHooks.stylus`: factory(clock) → SimulatedOperator.

    The operator it made last is `made` (the hooks give it its view once the run is built).
    """

    participant: Participant
    task: TracingTask
    made: list = field(default_factory=list, compare=False)

    def __call__(self, clock: Clock) -> SimulatedOperator:
        """Return a new operator on `clock`."""
        operator = SimulatedOperator(self.participant, self.task, clock)
        self.made.append(operator)
        return operator
