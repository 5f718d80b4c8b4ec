"""The simulated operator's tracing step (experiments/operator_model.py) as one numba kernel.

`SimulatedOperator.read()` runs at the device loop's 1 kHz in every lock-step experiment run; its tracing
step, written on numpy's 2-vectors, cost ~20 µs a tick in per-call overhead (about a tenth of a twin-
feedback run's CPU). This is the same arithmetic on scalars, operation for operation in the numpy code's
order (elementwise sums and products round alike), its dot products fma chains as small_vectors.dot's
(numpy's `@` on OpenBLAS's Haswell kernel; another CPU's BLAS may round their last bit differently).
tests/experiments/test_operator_model.py checks it against the numpy step it replaced.

Packed inputs (numba unboxes each array on every call):
- `walk` (5,), read and written: the intended tip (xy), the heading noise's drift (xy, hand space), the
  heading noise (rad).
- `geometry` (N, 6) per path point: position (xy), unit tangent (xy), unit normal (xy).
- `params` (8,): point spacing, path length, half the path's width (m), the speed with an open path (m/s),
  the crossover gain (rad/s), the heading noise's correlation time (s) and SD (rad), the motion ratio.
- `homes` (2, 3): the stylus's home and the tool's (the motion map's origins).
- `hand` (4, 3), read and written: the neuromuscular lag's two stages, the tremor's position and velocity.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types

from dualtwin.small_vectors import MAT, OUT, OUT2, VEC, fma

WALK_INTENT, WALK_DRIFT, WALK_HEADING = 0, 2, 4
P_SPACING, P_LENGTH, P_HALF_WIDTH, P_SPEED, P_CROSSOVER, P_HEADING_TAU, P_HEADING_SD, P_RATIO = range(8)
# What trace_step returns: the nearest path index, the error seen across the path (m), the room left (0–1),
# the arc length the operator believes the pen at (m), and where it moves it to (m; −1 once traced).
STEP = types.Tuple((types.int64, types.float64, types.float64, types.float64, types.float64))


def pack_geometry(path_m: np.ndarray, tangent: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Return the (N, 6) geometry array of a path's points, tangents and normals."""
    return np.ascontiguousarray(np.column_stack([path_m, tangent, normal]), dtype=float)


@njit(cache=True, nogil=True)
def _point_at(geometry, spacing_m, progress_m):  # pragma: no cover - numba
    """The path's point at arc length progress_m, linear between its points (numpy's order)."""
    f = progress_m / spacing_m
    i = min(int(f), geometry.shape[0] - 2)
    u = f - i
    x0, y0 = geometry[i, 0], geometry[i, 1]
    return x0 + u * (geometry[i + 1, 0] - x0), y0 + u * (geometry[i + 1, 1] - y0)


@njit(
    STEP(OUT, MAT, MAT, types.int64, types.int64, MAT, types.int64, types.int64, VEC, types.boolean,
         types.float64, types.float64),
    cache=True,
    nogil=True,
)  # fmt: skip
def trace_step(
    walk, shown, intentions, seen_row, before_row, geometry, last_index, window, params, tracing, dt, draw
):  # pragma: no cover - numba
    """One tick of the tracing (operator_model.py's `_trace_step`): steer from where the pen is believed
    to be, along the path and back onto it, and integrate the heading noise (its normal draw `draw`).

    seen_row: the row of `shown` with the tip seen now, −1 when none; before_row: the row of `intentions`
    at the delays the operator knows (the Smith predictor's), −1 when none is used. Writes `walk`.
    """
    ix, iy = walk[WALK_INTENT], walk[WALK_INTENT + 1]
    if seen_row >= 0 and before_row >= 0:
        px = (shown[seen_row, 0] + ix) - intentions[before_row, 0]
        py = (shown[seen_row, 1] + iy) - intentions[before_row, 1]
    else:
        px, py = ix, iy
    # The nearest path point within the window (numpy's argmin: the first of equal ones; NaN: the first).
    n = geometry.shape[0]
    lo, hi = max(0, last_index - window), min(n, last_index + window + 1)
    index, best = lo, math.inf
    for j in range(lo, hi):
        ox, oy = px - geometry[j, 0], py - geometry[j, 1]
        d = ox * ox + oy * oy
        if d < best:
            index, best = j, d
    ox, oy = px - geometry[index, 0], py - geometry[index, 1]
    tx, ty, nx, ny = geometry[index, 2], geometry[index, 3], geometry[index, 4], geometry[index, 5]
    spacing, length = params[P_SPACING], params[P_LENGTH]
    along = fma(oy, ty, fma(ox, tx, 0.0))
    believed_m = min(max(index * spacing + along, 0.0), length)
    across = fma(oy, ny, fma(ox, nx, 0.0))
    lateral_x, lateral_y = across * nx, across * ny
    seen_error = abs(across)
    room = max(0.0, 1.0 - seen_error / params[P_HALF_WIDTH])
    ahead_m = -1.0
    speed = 0.0
    if tracing:
        speed = params[P_SPEED] * room
        ahead_m = min(believed_m + speed * dt, length)
        ax, ay = _point_at(geometry, spacing, ahead_m)
        bx, by = _point_at(geometry, spacing, believed_m)
        ix, iy = (ix + ax) - bx, (iy + ay) - by
    crossover = params[P_CROSSOVER]
    walk[WALK_INTENT] = ix - crossover * lateral_x * dt
    walk[WALK_INTENT + 1] = iy - crossover * lateral_y * dt
    if dt > 0:
        tau, heading = params[P_HEADING_TAU], walk[WALK_HEADING]
        heading += -heading * dt / tau + params[P_HEADING_SD] * math.sqrt(2 * dt / tau) * draw
        walk[WALK_HEADING] = heading
        sway = speed * params[P_RATIO] * math.sin(heading)
        walk[WALK_DRIFT] += sway * nx * dt
        walk[WALK_DRIFT + 1] += sway * ny * dt
    return index, seen_error, room, believed_m, ahead_m


HAND_STAGE1, HAND_STAGE2, HAND_TREMOR_X, HAND_TREMOR_V = range(4)


@njit(
    types.void(VEC, MAT, OUT2, VEC, types.boolean, types.float64, types.float64, types.float64,
               types.boolean, types.float64, types.float64, types.float64, OUT),
    cache=True,
    nogil=True,
)  # fmt: skip
def hand_step(
    intended_m, homes, hand, noise, first, ratio, a, dt, shaking, noise_scale, damping, stiffness, out
):  # pragma: no cover - numba
    """From the intended tip (robot space) to the stylus (operator_model.py's `read`), numpy's order:
    the inverse motion map, the neuromuscular lag's two first-order stages (gain `a` a tick; on the
    `first` tick both start at the stylus) and, while `shaking`, the tremor's resonance x'' + 2ζω x' + ω² x
    = q w (damping 2ζω, stiffness ω², `noise` the tick's normal draws, noise_scale q/√dt), semi-implicit
    Euler. Writes `hand` and the stylus position into `out` (3,)."""
    for k in range(3):
        stylus = homes[0, k] + ratio * (intended_m[k] - homes[1, k])
        if first:
            hand[HAND_STAGE1, k] = stylus
            hand[HAND_STAGE2, k] = stylus
        else:
            hand[HAND_STAGE1, k] += a * (stylus - hand[HAND_STAGE1, k])
            hand[HAND_STAGE2, k] += a * (hand[HAND_STAGE1, k] - hand[HAND_STAGE2, k])
        if shaking:
            v = hand[HAND_TREMOR_V, k]
            x = hand[HAND_TREMOR_X, k]
            v += (noise[k] * noise_scale - damping * v - stiffness * x) * dt
            hand[HAND_TREMOR_V, k] = v
            hand[HAND_TREMOR_X, k] = x + v * dt
        out[k] = hand[HAND_STAGE2, k] + hand[HAND_TREMOR_X, k]
