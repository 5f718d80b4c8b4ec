"""ForceRenderer: DT1's pen-tip contact force (table frame) → the force the stylus renders (stylus frame).

Once per loop-1 tick, `ForceRenderer.render(contact_force_table_n, stylus_position_table_m, dt_s)` returns
the stylus force, built in this order:

1. the contact force reflected directly, rotated into the stylus frame and scaled by the motion-scaling
   ratio to the power of the scaling rule (`"stiffness"`, the default, renders the surface's true
   stiffness at any scaling; `"force"` and `"power"` are the alternatives);
2. haptic walls at an optional geofence (`GeofenceBox`): a unilateral spring-damper in stylus metres;
3. the device's limits: peak force, a continuous-force burst budget (a token bucket) and a slew rate,
   which never conflict.

Why direct reflection instead of a virtual coupling, what each scaling rule feels like, how deep a wall
lets the hand go, and why a token bucket rather than a moving-average cap: docs/force-rendering.md.

`render` allocates no arrays per tick: it works in preallocated buffers and returns the same read-only
array each time (copy it to keep a value past the next call). `ForceRenderer.stats` counts what the
limits and walls did.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from dualtwin.errors import ConfigError
from dualtwin.haptics.device import GEOMAGIC_TOUCH_LIMITS, HapticLimits

ScalingRule = Literal["stiffness", "force", "power"]
SCALING_RULE_EXPONENTS: dict[str, int] = {"stiffness": 1, "force": 0, "power": -1}
_AXES = {"x": 0, "y": 1, "z": 2}


# --- pure pieces ----------------------------------------------------------------------------------------


def force_scale(rule: str, ratio: float, gain: float) -> float:
    """Return the factor gain · ratio^p that turns a rotated contact force into a stylus force (p by rule)."""
    if rule not in SCALING_RULE_EXPONENTS:
        raise ConfigError(f"force scaling rule {rule!r} is not one of {sorted(SCALING_RULE_EXPONENTS)}")
    if not (math.isfinite(ratio) and ratio > 0):
        raise ConfigError(f"motion ratio (stylus m per robot m) must be positive, got {ratio!r}")
    return gain * ratio ** SCALING_RULE_EXPONENTS[rule]


def contact_force_to_stylus(
    force_table_n: np.ndarray, r_align: np.ndarray, factor: float, out: np.ndarray | None = None
) -> np.ndarray:
    """Return factor · R_alignᵀ · force_table_n: a table-frame force as a scaled stylus-frame force."""
    out = np.matmul(force_table_n, r_align, out=out)  # f · R = Rᵀ · f for a vector f
    out *= factor
    return out


def clamp_magnitude(force_n: np.ndarray, max_n: float, out: np.ndarray | None = None) -> np.ndarray:
    """Return force_n scaled down, direction kept, to a magnitude of at most max_n (≥ 0)."""
    if out is None:
        out = np.array(force_n, dtype=float)
    else:
        np.copyto(out, force_n)
    magnitude = math.sqrt(float(out @ out))
    if magnitude > max_n:
        out *= max_n / magnitude
    return out


def slew_limit(
    previous_n: np.ndarray, target_n: np.ndarray, max_step_n: float, out: np.ndarray | None = None
) -> np.ndarray:
    """Return the point nearest target_n within max_step_n of previous_n; out must not alias previous_n."""
    out = np.subtract(target_n, previous_n, out=out)
    step = math.sqrt(float(out @ out))
    if step > max_step_n:
        out *= max_step_n / step
    out += previous_n
    return out


def burst_force_cap(budget_n_s: float, slew_n_per_s: float, dt_s: float) -> float:
    """Return the largest excess x ≥ 0 over the sustained force with x·dt + x²/(2·slew) ≤ budget_n_s.

    x²/(2·slew) is the area of a ramp from x down to zero at the slew rate, so a renderer that stays
    under this cap can always ramp back to the sustained force before its burst budget runs out.
    """
    if budget_n_s <= 0.0:
        return 0.0
    step_n = slew_n_per_s * dt_s
    return math.sqrt(step_n * step_n + 2.0 * budget_n_s * slew_n_per_s) - step_n


def burst_budget_after(
    budget_n_s: float, magnitude_n: float, sustained_n: float, dt_s: float, capacity_n_s: float
) -> float:
    """Return the burst budget after magnitude_n for dt_s: spent above sustained_n, refilled below it."""
    return min(capacity_n_s, budget_n_s - (magnitude_n - sustained_n) * dt_s)


def wall_penetration(
    position_m: np.ndarray, lower_m: np.ndarray, upper_m: np.ndarray, out: np.ndarray | None = None
) -> np.ndarray:
    """Return how far position_m lies outside the box [lower_m, upper_m] per axis (zero inside)."""
    out = np.minimum(position_m, upper_m, out=out)  # the nearest point of the box (np.clip is slower)
    np.maximum(out, lower_m, out=out)
    np.subtract(position_m, out, out=out)
    return out


def wall_force(
    penetration_m: np.ndarray,
    velocity_m_s: np.ndarray,
    stiffness_n_per_m: float,
    damping_n_s_per_m: float,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Return the unilateral spring-damper force −k·d − b·v on each penetrated axis, never into the wall."""
    if out is None:
        out = np.zeros(3)
    for axis in range(3):
        depth = float(penetration_m[axis])
        if depth == 0.0:
            out[axis] = 0.0
            continue
        push = -stiffness_n_per_m * depth - damping_n_s_per_m * float(velocity_m_s[axis])
        # A wall pushes out, never pulls in: damping may not hold a hand that is already leaving it.
        out[axis] = min(push, 0.0) if depth > 0.0 else max(push, 0.0)
    return out


# --- configuration ---------------------------------------------------------------------------------------


def _bounds(name: str, value: tuple[float, ...]) -> None:
    if len(value) != 3 or any(math.isnan(v) for v in value):
        raise ConfigError(f"GeofenceBox.{name} must be 3 numbers in metres (±inf for open), got {value!r}")


@dataclass(frozen=True, kw_only=True)
class GeofenceBox:
    """An axis-aligned box in the table frame (metres) that the mapped stylus is kept inside.

    A side left at ±inf is open, so a half-space ("vertical threshold") is a box with one finite face.
    """

    lower_m: tuple[float, float, float] = (-math.inf, -math.inf, -math.inf)
    upper_m: tuple[float, float, float] = (math.inf, math.inf, math.inf)

    def __post_init__(self) -> None:
        _bounds("lower_m", self.lower_m)
        _bounds("upper_m", self.upper_m)
        if not all(lo < hi for lo, hi in zip(self.lower_m, self.upper_m, strict=True)):
            raise ConfigError(
                f"GeofenceBox.lower_m must be below upper_m on every axis, got {self.lower_m!r} "
                f"and {self.upper_m!r}"
            )
        if not any(math.isfinite(v) for v in (*self.lower_m, *self.upper_m)):
            raise ConfigError("GeofenceBox needs at least one finite face, got an unbounded box")
        if any(v == math.inf for v in self.lower_m) or any(v == -math.inf for v in self.upper_m):
            raise ConfigError(
                f"GeofenceBox faces must face inwards: lower_m may not be +inf nor upper_m −inf, got "
                f"{self.lower_m!r} and {self.upper_m!r}"
            )

    @classmethod
    def threshold(cls, axis: str, limit_m: float, keep: Literal["below", "above"] = "below") -> GeofenceBox:
        """Return the half-space {p : p[axis] ≤ limit_m} (keep="below") or ≥ (keep="above")."""
        if axis not in _AXES:
            raise ConfigError(f"GeofenceBox.threshold axis must be one of {sorted(_AXES)}, got {axis!r}")
        if not math.isfinite(limit_m):
            raise ConfigError(f"GeofenceBox.threshold limit_m must be finite, got {limit_m!r}")
        if keep not in ("below", "above"):
            raise ConfigError(f"GeofenceBox.threshold keep must be 'below' or 'above', got {keep!r}")
        lower, upper = [-math.inf] * 3, [math.inf] * 3
        (upper if keep == "below" else lower)[_AXES[axis]] = float(limit_m)
        return cls(lower_m=tuple(lower), upper_m=tuple(upper))

    def contains(self, position_m: np.ndarray) -> bool:
        """Return whether position_m (table frame) is inside the box or on its faces."""
        p = np.asarray(position_m, dtype=float)
        return bool(np.all(p >= np.asarray(self.lower_m)) and np.all(p <= np.asarray(self.upper_m)))


def _in_range(name: str, value: float, low: float, high: float, unit: str, *, open_low: bool = False) -> None:
    ok = math.isfinite(value) and (value > low if open_low else value >= low) and value <= high
    if not ok:
        bracket = "(" if open_low else "["
        units = f" {unit}" if unit else ""
        raise ConfigError(
            f"ForceRendererConfig.{name} must be in {bracket}{low:g}, {high:g}]{units}, got {value!r}"
        )


@dataclass(frozen=True, kw_only=True)
class ForceRendererConfig:
    """How contact forces become stylus forces: scaling, walls, ramp, and the device's limits."""

    gain: float = 1.0  # on the scaled contact force; 1: a 1 N pen contact is rendered as 1 N at 1:1
    scaling_rule: ScalingRule = "stiffness"  # see the module docstring: stiffness, force or power
    slew_n_per_s: float = 100.0  # 0 → continuous force (0.88 N) in 9 ms, → peak (3.3 N) in 33 ms
    geofence: GeofenceBox | None = None  # table frame; None: no walls
    wall_stiffness_n_per_m: float = 800.0  # felt at the stylus; under the Touch's z 1.02 N/mm
    wall_damping_n_s_per_m: float = 1.0  # on the low-passed stylus velocity into the wall
    velocity_cutoff_hz: float = 30.0  # low-pass of the finite-difference velocity the damping uses
    continuous_window_s: float = 1.0  # the moving-average window the continuous limit holds for
    sustained_force_fraction: float = 0.8  # of the continuous force, always allowed; the rest is burst
    limits: HapticLimits = GEOMAGIC_TOUCH_LIMITS

    def __post_init__(self) -> None:
        _in_range("gain", self.gain, 0.0, 10.0, "")
        if self.scaling_rule not in SCALING_RULE_EXPONENTS:
            raise ConfigError(
                f"ForceRendererConfig.scaling_rule must be one of {sorted(SCALING_RULE_EXPONENTS)}, "
                f"got {self.scaling_rule!r}"
            )
        _in_range("slew_n_per_s", self.slew_n_per_s, 0.0, 100_000.0, "N/s", open_low=True)
        if self.geofence is not None and not isinstance(self.geofence, GeofenceBox):
            raise ConfigError(
                f"ForceRendererConfig.geofence must be a GeofenceBox or None, got {self.geofence!r}"
            )
        _in_range("wall_stiffness_n_per_m", self.wall_stiffness_n_per_m, 0.0, 5000.0, "N/m")
        _in_range("wall_damping_n_s_per_m", self.wall_damping_n_s_per_m, 0.0, 50.0, "N·s/m")
        _in_range("velocity_cutoff_hz", self.velocity_cutoff_hz, 0.0, 1000.0, "Hz", open_low=True)
        _in_range("continuous_window_s", self.continuous_window_s, 0.0, 60.0, "s", open_low=True)
        _in_range("sustained_force_fraction", self.sustained_force_fraction, 0.0, 1.0, "")
        if not isinstance(self.limits, HapticLimits):
            raise ConfigError(f"ForceRendererConfig.limits must be HapticLimits, got {self.limits!r}")

    @property
    def sustained_force_n(self) -> float:
        """Return the force the continuous limit always allows: sustained_force_fraction · continuous."""
        return self.sustained_force_fraction * self.limits.continuous_force_n

    @property
    def burst_budget_capacity_n_s(self) -> float:
        """Return the burst budget when full: (continuous − sustained force) · continuous_window_s."""
        return (self.limits.continuous_force_n - self.sustained_force_n) * self.continuous_window_s


@dataclass(frozen=True)
class ForceRendererStats:
    """What a ForceRenderer counted since it was built or reset (a snapshot)."""

    ticks: int
    peak_rendered_n: float  # the largest magnitude rendered
    mean_rendered_n: float  # the mean magnitude over all ticks
    clamped_ticks: int  # ticks the peak or the continuous limit cut the force
    continuous_clamped_ticks: int  # of those, the ticks the continuous limit was the binding one
    slew_limited_ticks: int  # ticks the ramp held the force back from its target
    wall_ticks: int  # ticks the mapped stylus was outside the geofence


# --- the renderer -----------------------------------------------------------------------------------------


class ForceRenderer:
    """Contact force at DT1's pen tip (table frame) → stylus force (stylus frame), once per loop-1 tick.

    r_align is the mapper's stylus → table rotation (`MotionMapper.r_align`), ratio its stylus metres per
    robot metre (`MotionMapper.ratio`); call `set_ratio` when the mapper's scaling changes.
    """

    def __init__(
        self,
        config: ForceRendererConfig | None = None,
        *,
        r_align: np.ndarray | None = None,
        ratio: float = 1.0,
    ):
        self._config = config if config is not None else ForceRendererConfig()
        c = self._config
        r = np.eye(3) if r_align is None else np.array(r_align, dtype=float)
        if r.shape != (3, 3) or not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise ConfigError(f"ForceRenderer r_align must be a 3×3 rotation matrix, got {r_align!r}")
        r.setflags(write=False)
        self._r_align = r
        self._peak_n = float(c.limits.peak_force_n)
        self._sustained_n = c.sustained_force_n
        self._budget_capacity_n_s = c.burst_budget_capacity_n_s
        self._velocity_cutoff_rad_s = 2.0 * math.pi * c.velocity_cutoff_hz
        # The wall: p → how far (and which way) p is beyond the fence, written into out. The config's box
        # by default; `set_wall` puts the remote's fence in its place.
        self._wall = None
        if c.geofence is not None:
            lower = np.array(c.geofence.lower_m, dtype=float)
            upper = np.array(c.geofence.upper_m, dtype=float)
            self._wall = lambda p, out: wall_penetration(p, lower, upper, out)
        self._ratio = 1.0
        self._factor = 1.0
        self.set_ratio(ratio)
        # Per-tick buffers: render() writes into these and allocates no arrays.
        self._desired_n = np.zeros(3)
        self._next_n = np.zeros(3)
        self._output_n = np.zeros(3)
        self._output_view = self._output_n.view()
        self._output_view.setflags(write=False)
        self._penetration_m = np.zeros(3)
        self._velocity_m_s = np.zeros(3)
        self._last_position_m = np.zeros(3)
        # The tick's arithmetic, in numba. Imported here, not with the module: the device loop's process
        # imports this module for clamp_magnitude and must stay free of numba (its load, and 0.1 s more
        # to exit, which the demo's end waits for).
        from dualtwin.haptics import force_kernels

        self._stylus_force, self._apply_limits = force_kernels.stylus_force, force_kernels.apply_limits
        self._add_wall_kernel = force_kernels.add_wall
        self.reset()

    @property
    def config(self) -> ForceRendererConfig:
        """Return the renderer's configuration."""
        return self._config

    @property
    def ratio(self) -> float:
        """Return the motion ratio in use: stylus metres per robot metre."""
        return self._ratio

    @property
    def force_n(self) -> np.ndarray:
        """Return the last rendered stylus force (read-only; the same array render() returns)."""
        return self._output_view

    @property
    def magnitude_n(self) -> float:
        """Return the last rendered force's magnitude, N, as the limits computed it (≤ the cap in force)."""
        return self._magnitude_n

    @property
    def burst_budget_n_s(self) -> float:
        """Return what is left of the continuous limit's burst budget, N·s (full at start)."""
        return self._budget_n_s

    @property
    def stats(self) -> ForceRendererStats:
        """Return a snapshot of the counters."""
        return ForceRendererStats(
            ticks=self._ticks,
            peak_rendered_n=self._peak_rendered_n,
            mean_rendered_n=self._magnitude_sum_n / self._ticks if self._ticks else 0.0,
            clamped_ticks=self._clamped_ticks,
            continuous_clamped_ticks=self._continuous_clamped_ticks,
            slew_limited_ticks=self._slew_limited_ticks,
            wall_ticks=self._wall_ticks,
        )

    def set_ratio(self, ratio: float) -> None:
        """Use a new motion ratio (after `MotionMapper.set_scaling`); the ramp smooths the change."""
        self._factor = force_scale(self._config.scaling_rule, float(ratio), self._config.gain)
        self._ratio = float(ratio)

    def reset(self) -> None:
        """Forget the force, its history and the counters: only while the device renders no force."""
        self._output_n[:] = 0.0
        self._velocity_m_s[:] = 0.0
        self._has_position = False
        self._budget_n_s = self._budget_capacity_n_s  # a cold device
        self._ticks = 0
        self._peak_rendered_n = 0.0
        self._magnitude_n = 0.0
        self._magnitude_sum_n = 0.0
        self._clamped_ticks = 0
        self._continuous_clamped_ticks = 0
        self._slew_limited_ticks = 0
        self._wall_ticks = 0

    def render(
        self,
        contact_force_table_n: np.ndarray,
        stylus_position_table_m: np.ndarray,
        dt_s: float,
        wall_penetration_m: np.ndarray | None = None,
    ) -> np.ndarray:
        """Return the stylus-frame force (3,) for this tick (read-only, reused: copy it to keep it).

        contact_force_table_n is the force on DT1's pen (`TipContact.force_vector_n`, table frame, N);
        stylus_position_table_m the mapped stylus position (the tool target, `ToolTarget.position_m`),
        used only for the walls; dt_s the time since the last call. ValueError on non-finite input.
        wall_penetration_m, where the caller has it: how far (table frame, m) and which way the stylus
        position is beyond the wall this tick, in place of the renderer's own wall (its config's box, or
        set_wall's) for this tick; the operator side gives the gap between where the hand asks and where
        DT1 may go, which it computes anyway.
        """
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ConfigError(f"dt_s must be a positive number of seconds, got {dt_s!r}")
        desired = self._desired_n
        force = np.asarray(contact_force_table_n, dtype=float)
        if force.shape == (3,):
            finite = self._stylus_force(force, self._r_align, self._factor, desired)
        else:  # contact_force_to_stylus says what is wrong with the shape
            contact_force_to_stylus(force, self._r_align, self._factor, desired)
            finite = False
        if not finite:
            raise ConfigError(
                f"contact_force_table_n must be 3 finite newtons, got {contact_force_table_n!r}"
            )
        if (wall_penetration_m is not None or self._wall is not None) and self._add_wall(
            stylus_position_table_m, dt_s, desired, wall_penetration_m
        ):
            self._wall_ticks += 1

        # The device's limits (peak, burst budget, slew), in one kernel: force_kernels.apply_limits.
        budget, magnitude, clamped, continuous_clamped, slewed = self._apply_limits(
            desired, self._output_n, self._next_n, self._peak_n, self._sustained_n, self._budget_n_s,
            self._config.slew_n_per_s, dt_s, self._budget_capacity_n_s,
        )  # fmt: skip
        self._budget_n_s = budget
        self._clamped_ticks += clamped
        self._continuous_clamped_ticks += continuous_clamped
        self._slew_limited_ticks += slewed
        self._ticks += 1
        self._magnitude_sum_n += magnitude
        self._magnitude_n = magnitude
        if magnitude > self._peak_rendered_n:
            self._peak_rendered_n = magnitude
        return self._output_view

    def set_wall(self, penetration: Callable[[np.ndarray], np.ndarray] | None) -> None:
        """Render walls at another fence: penetration(p) (table frame, m) is how far p is beyond it.

        The operator side gives the remote's fence here (`motion.safety.Fence.penetration`), so the hand
        feels the very limits the remote enforces. None: no walls.
        """
        if penetration is None:
            self._wall = None
            return

        def wall(p: np.ndarray, out: np.ndarray) -> np.ndarray:
            out[:] = penetration(p)
            return out

        self._wall = wall

    def _add_wall(
        self, position_table_m: np.ndarray, dt_s: float, desired: np.ndarray, penetration_m: np.ndarray | None
    ) -> bool:
        # Velocity first, from every sample, so the damping has a settled estimate when a wall is reached.
        p = np.asarray(position_table_m, dtype=float)
        if p.shape != (3,) or not (math.isfinite(p[0]) and math.isfinite(p[1]) and math.isfinite(p[2])):
            raise ConfigError(f"stylus_position_table_m must be 3 finite metres, got {position_table_m!r}")
        if penetration_m is None:
            penetration_m = self._wall(p, self._penetration_m)
        else:
            penetration_m = np.asarray(penetration_m, dtype=float)
        # force_kernels.add_wall: the velocity's low-pass, then the spring-damper in stylus metres (the
        # wall's stiffness is the one felt at the stylus), rotated into the stylus frame.
        touched = self._add_wall_kernel(
            p, self._last_position_m, self._has_position, self._velocity_m_s, dt_s,
            1.0 - math.exp(-self._velocity_cutoff_rad_s * dt_s), penetration_m, self._ratio,
            self._config.wall_stiffness_n_per_m, self._config.wall_damping_n_s_per_m, self._r_align, desired,
        )  # fmt: skip
        self._has_position = True
        return touched
