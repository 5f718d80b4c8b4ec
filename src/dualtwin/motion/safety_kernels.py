"""The safety layer's per-tick arithmetic, in numba: the arm's forward kinematics and the command check.

`SafetyFilter.check_command` runs once per servo tick between RMPflow and the driver, with a budget of a
few microseconds: `mj_kinematics` on DT2's whole scene costs ~4 µs alone (97 bodies, most of them object
slots), and numpy spends ~1 µs per small-array call. These kernels walk only the six arm links, from a chain
that motion/safety.py reads out of the MuJoCo model once, with the pen at rest (its spring uncompressed).

Packed inputs (few arguments: numba unboxes each array on every call):
- `base` (12,): the world position (3) and rotation (9, row-major) of the first arm link's parent.
- `chain` (6, 18) per arm link: body position (3) and rotation (9) in its parent, hinge anchor (3) and
  axis (3) in the body.
- `sites` (S, 5) per point: arm link index, position in that link (3), radius; row 0 is the pen tip.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types

from dualtwin.small_vectors import MAT, OUT, VEC, dot3

N_JOINTS = 6
# Bits of the rules the command check can trip, as in safety_config.RULES.
BIT_FENCE, BIT_KEEP_OUT, BIT_SPEED = 1 << 0, 1 << 1, 1 << 3
BIT_JOINT_POSITION, BIT_JOINT_VELOCITY, BIT_JOINT_ACCEL, BIT_NON_FINITE = 1 << 9, 1 << 10, 1 << 11, 1 << 12
BIT_HOLD = 1 << 20
# Rows of the `actions` array the check reads (1 = hold, 0 = clip), in RULES order.
RULE_FENCE, RULE_KEEP_OUT, RULE_SPEED = 0, 1, 3
RULE_JOINT_POSITION, RULE_JOINT_VELOCITY, RULE_JOINT_ACCEL = 9, 10, 11
_BISECTIONS = 12  # a clipped step within 1/4096 of the largest safe one


@njit(cache=True, nogil=True)
def forward_kinematics(q, base, chain, sites, site_pos, axes, anchors, tip_rot) -> None:
    """Write every site's world position (S×3), each hinge's world axis and anchor (6×3) and the tip link's
    world rotation (3×3) at joints q."""
    r = np.empty((3, 3))
    p = np.empty(3)
    for i in range(3):
        p[i] = base[i]
        for j in range(3):
            r[i, j] = base[3 + 3 * i + j]
    link_r = np.empty((N_JOINTS, 3, 3))
    link_p = np.empty((N_JOINTS, 3))
    tmp = np.empty((3, 3))
    rot = np.empty((3, 3))
    for k in range(N_JOINTS):
        c = chain[k]
        # The body frame in its parent: p += R·pos, R = R·rot.
        for i in range(3):
            p[i] += r[i, 0] * c[0] + r[i, 1] * c[1] + r[i, 2] * c[2]
        for i in range(3):
            for j in range(3):
                tmp[i, j] = r[i, 0] * c[3 + j] + r[i, 1] * c[6 + j] + r[i, 2] * c[9 + j]
        ax, ay, az = c[15], c[16], c[17]
        cx, cy, cz = c[12], c[13], c[14]
        # World hinge axis and anchor (before the joint turns: both lie on the axis).
        for i in range(3):
            axes[k, i] = tmp[i, 0] * ax + tmp[i, 1] * ay + tmp[i, 2] * az
            anchors[k, i] = p[i] + tmp[i, 0] * cx + tmp[i, 1] * cy + tmp[i, 2] * cz
        # Rodrigues' rotation by q about the unit axis, in the body frame.
        s, co = math.sin(q[k]), math.cos(q[k])
        v = 1.0 - co
        rot[0, 0], rot[0, 1], rot[0, 2] = co + ax * ax * v, ax * ay * v - az * s, ax * az * v + ay * s
        rot[1, 0], rot[1, 1], rot[1, 2] = ay * ax * v + az * s, co + ay * ay * v, ay * az * v - ax * s
        rot[2, 0], rot[2, 1], rot[2, 2] = az * ax * v - ay * s, az * ay * v + ax * s, co + az * az * v
        # Turning about the anchor c: x ↦ c + Rot·(x − c), so p += R·(c − Rot·c).
        ox = cx - (rot[0, 0] * cx + rot[0, 1] * cy + rot[0, 2] * cz)
        oy = cy - (rot[1, 0] * cx + rot[1, 1] * cy + rot[1, 2] * cz)
        oz = cz - (rot[2, 0] * cx + rot[2, 1] * cy + rot[2, 2] * cz)
        for i in range(3):
            p[i] += tmp[i, 0] * ox + tmp[i, 1] * oy + tmp[i, 2] * oz
        for i in range(3):
            for j in range(3):
                r[i, j] = tmp[i, 0] * rot[0, j] + tmp[i, 1] * rot[1, j] + tmp[i, 2] * rot[2, j]
        link_r[k] = r
        link_p[k] = p
    for s_i in range(sites.shape[0]):
        k = int(sites[s_i, 0])
        lx, ly, lz = sites[s_i, 1], sites[s_i, 2], sites[s_i, 3]
        for i in range(3):
            site_pos[s_i, i] = (
                link_p[k, i] + link_r[k, i, 0] * lx + link_r[k, i, 1] * ly + link_r[k, i, 2] * lz
            )
    tip_link = int(sites[0, 0])
    tip_rot[:, :] = link_r[tip_link]


@njit(cache=True, nogil=True)
def tip_jacobian(site_pos, axes, anchors, jac) -> None:
    """Write the pen tip's 6×6 Jacobian (rows: linear velocity, angular velocity) from the hinge axes."""
    t = site_pos[0]
    for j in range(N_JOINTS):
        a, o = axes[j], anchors[j]
        r0, r1, r2 = t[0] - o[0], t[1] - o[1], t[2] - o[2]
        jac[0, j] = a[1] * r2 - a[2] * r1
        jac[1, j] = a[2] * r0 - a[0] * r2
        jac[2, j] = a[0] * r1 - a[1] * r0
        jac[3, j], jac[4, j], jac[5, j] = a[0], a[1], a[2]


@njit(cache=True, nogil=True)
def fence_excess(p, planes) -> float:
    """Return max_i (n_i·p − d_i) over the planes (P×4: normal, offset): ≤ 0 inside, else metres outside."""
    worst = -np.inf
    for i in range(planes.shape[0]):
        e = planes[i, 0] * p[0] + planes[i, 1] * p[1] + planes[i, 2] * p[2] - planes[i, 3]
        if e > worst:
            worst = e
    return worst


@njit(cache=True, nogil=True)
def keep_out_depth(site_pos, sites, keep) -> float:
    """Return how deep (m) the deepest site sphere reaches into a keep-out box (K×6: lower, upper)."""
    worst = -np.inf
    for b in range(keep.shape[0]):
        for s in range(site_pos.shape[0]):
            outside_sq = 0.0
            inside = np.inf
            for i in range(3):
                low, high, c = keep[b, i], keep[b, 3 + i], site_pos[s, i]
                if c < low:
                    outside_sq += (low - c) ** 2
                elif c > high:
                    outside_sq += (c - high) ** 2
                else:
                    inside = min(inside, c - low, high - c)
            # Signed distance from the box: positive outside, minus the depth inside.
            dist = math.sqrt(outside_sq) if outside_sq > 0.0 else -inside
            depth = sites[s, 4] - dist
            if depth > worst:
                worst = depth
    return worst


@njit(cache=True, nogil=True)
def _pose_excess(q, base, chain, sites, planes, keep, site_pos, axes, anchors, tip_rot, out2) -> None:
    forward_kinematics(q, base, chain, sites, site_pos, axes, anchors, tip_rot)
    out2[0] = fence_excess(site_pos[0], planes)
    out2[1] = keep_out_depth(site_pos, sites, keep) if keep.shape[0] else -np.inf


@njit(cache=True, nogil=True)
def check_step(
    q_prev, q_new, dt_s, state, limits, base, chain, sites, planes, keep, tip_speed_m_s, actions, out_q
) -> int:  # fmt: skip
    """Check one joint command against every joint and tip rule; write the (clipped) command to out_q.

    `state` (13,): the last command this check returned (6), its joint velocity (6), 1 if valid; updated
    here. `limits` (6×4): lower and upper position (margin applied), speed, acceleration. Returns the
    rule bits that acted, with BIT_HOLD where the robot must hold at q_prev instead.
    """
    bits = 0
    for j in range(N_JOINTS):
        if not (math.isfinite(q_new[j]) and math.isfinite(q_prev[j])):
            state[12] = 0.0
            return BIT_NON_FINITE | BIT_HOLD
    step = np.empty(N_JOINTS)
    # Joint positions: outside the margin band and moving further out.
    for j in range(N_JOINTS):
        low, high, target = limits[j, 0], limits[j, 1], q_new[j]
        if (target > high and target > q_prev[j]) or (target < low and target < q_prev[j]):
            bits |= BIT_JOINT_POSITION
            if actions[RULE_JOINT_POSITION]:
                state[12] = 0.0
                return bits | BIT_HOLD
            target = min(max(target, min(low, q_prev[j])), max(high, q_prev[j]))
        step[j] = target - q_prev[j]
    # Joint speed: the whole step scaled, so the tool keeps its direction.
    scale = 1.0
    for j in range(N_JOINTS):
        allowed = limits[j, 2] * dt_s
        if abs(step[j]) > allowed:
            scale = min(scale, allowed / abs(step[j]))
    if scale < 1.0:
        bits |= BIT_JOINT_VELOCITY
        if actions[RULE_JOINT_VELOCITY]:
            state[12] = 0.0
            return bits | BIT_HOLD
        for j in range(N_JOINTS):
            step[j] *= scale
    # Joint acceleration against the last command's velocity (at rest after a reset or a hold).
    continuing = state[12] > 0.0
    for j in range(N_JOINTS):
        if state[j] != q_prev[j]:
            continuing = False
    scale = 1.0
    for j in range(N_JOINTS):
        qd_last = state[6 + j] if continuing else 0.0
        change = step[j] / dt_s - qd_last
        allowed = limits[j, 3] * dt_s
        if abs(change) > allowed:
            scale = min(scale, allowed / abs(change))
    if scale < 1.0:
        bits |= BIT_JOINT_ACCEL
        if actions[RULE_JOINT_ACCEL]:
            state[12] = 0.0
            return bits | BIT_HOLD
        for j in range(N_JOINTS):
            qd_last = state[6 + j] if continuing else 0.0
            step[j] = (qd_last + scale * (step[j] / dt_s - qd_last)) * dt_s
    # The tip: speed, fence, keep-out boxes.
    n_sites = sites.shape[0]
    pos_prev = np.empty((n_sites, 3))
    pos_new = np.empty((n_sites, 3))
    axes = np.empty((N_JOINTS, 3))
    anchors = np.empty((N_JOINTS, 3))
    tip_rot = np.empty((3, 3))
    excess_prev = np.empty(2)
    excess = np.empty(2)
    candidate = np.empty(N_JOINTS)
    _pose_excess(q_prev, base, chain, sites, planes, keep, pos_prev, axes, anchors, tip_rot, excess_prev)
    for j in range(N_JOINTS):
        candidate[j] = q_prev[j] + step[j]
    _pose_excess(candidate, base, chain, sites, planes, keep, pos_new, axes, anchors, tip_rot, excess)
    allowed = tip_speed_m_s * dt_s
    for _ in range(3):  # the step scales the tip's path only to first order: check again
        d0, d1, d2 = (
            pos_new[0, 0] - pos_prev[0, 0],
            pos_new[0, 1] - pos_prev[0, 1],
            pos_new[0, 2] - pos_prev[0, 2],
        )
        moved = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        if moved <= allowed * (1.0 + 1e-9):
            break
        bits |= BIT_SPEED
        if actions[RULE_SPEED]:
            state[12] = 0.0
            return bits | BIT_HOLD
        for j in range(N_JOINTS):
            step[j] *= allowed / moved
            candidate[j] = q_prev[j] + step[j]
        _pose_excess(candidate, base, chain, sites, planes, keep, pos_new, axes, anchors, tip_rot, excess)
    fence_bad = excess[0] > 0.0 and excess[0] > excess_prev[0]
    keep_bad = excess[1] > 0.0 and excess[1] > excess_prev[1]
    if fence_bad or keep_bad:
        if fence_bad:
            bits |= BIT_FENCE
        if keep_bad:
            bits |= BIT_KEEP_OUT
        if (fence_bad and actions[RULE_FENCE]) or (keep_bad and actions[RULE_KEEP_OUT]):
            state[12] = 0.0
            return bits | BIT_HOLD
        # Clip: the largest fraction of the step that goes no further out than q_prev was.
        fence_ok, keep_ok = max(0.0, excess_prev[0]), max(0.0, excess_prev[1])
        low_s, high_s = 0.0, 1.0
        for _ in range(_BISECTIONS):
            mid = 0.5 * (low_s + high_s)
            for j in range(N_JOINTS):
                candidate[j] = q_prev[j] + mid * step[j]
            _pose_excess(candidate, base, chain, sites, planes, keep, pos_new, axes, anchors, tip_rot, excess)
            if excess[0] <= fence_ok and excess[1] <= keep_ok:
                low_s = mid
            else:
                high_s = mid
        for j in range(N_JOINTS):
            step[j] *= low_s
    for j in range(N_JOINTS):
        out_q[j] = q_prev[j] + step[j]
        state[j] = out_q[j]
        state[6 + j] = step[j] / dt_s
    state[12] = 1.0
    return bits


# ---- the target filter's kernels --------------------------------------------------------------------

# More bits of safety_config.RULES the target filter sets.
BIT_TILT, BIT_ACCEL, BIT_ANGULAR_SPEED, BIT_SINGULARITY = 1 << 2, 1 << 4, 1 << 5, 1 << 6
BIT_FORCE, BIT_GRIPPER = 1 << 7, 1 << 8
BIT_NEEDS_KEEP_OUT_PROJECTION = 1 << 21  # a target in a keep-out box to be clipped: the caller projects it
RULE_TILT, RULE_ACCEL, RULE_ANGULAR_SPEED, RULE_SINGULARITY, RULE_FORCE, RULE_GRIPPER = 2, 4, 5, 6, 7, 8
# Rows of the `params` array of filter_step.
(P_TIP_SPEED, P_ACCEL, P_FREE_SPEED, P_ANGULAR_SPEED, P_COS_CONE, P_SIN_CONE, P_LOWER_COND, P_STOP_COND,
 P_LEAVING, P_ROTATION_LENGTH, P_FORCE, P_GRIPPER_RATE, P_MAX_DT, P_SERVO_DT) = range(14)  # fmt: skip
N_PARAMS = 14
# Rows of the `state` array: the previous filtered target.
S_POS, S_AXIS, S_VEL, S_GRIPPER, S_TIME = 0, 3, 6, 9, 10  # time NaN: none yet (the servo period is used)
N_STATE = 11
_ACTIVE_SET_ITERATIONS = 100  # a handful suffice: each adds or drops one face (at most 3 are active in 3-D)


@njit(cache=True, nogil=True)
def _solve_small(g, rhs, size, out) -> bool:
    """Solve g·out = rhs for the leading size×size block (size ≤ 3; g and rhs destroyed): Gaussian
    elimination with partial pivoting; False where g is singular."""
    for c in range(size):
        pivot = c
        for r in range(c + 1, size):
            if abs(g[r, c]) > abs(g[pivot, c]):
                pivot = r
        if abs(g[pivot, c]) < 1e-14:
            return False
        if pivot != c:
            for j in range(size):
                g[c, j], g[pivot, j] = g[pivot, j], g[c, j]
            rhs[c], rhs[pivot] = rhs[pivot], rhs[c]
        for r in range(c + 1, size):
            f = g[r, c] / g[c, c]
            for j in range(c, size):
                g[r, j] -= f * g[c, j]
            rhs[r] -= f * rhs[c]
    for c in range(size - 1, -1, -1):
        acc = rhs[c]
        for j in range(c + 1, size):
            acc -= g[c, j] * out[j]
        out[c] = acc / g[c, c]
    return True


@njit(cache=True, nogil=True)
def project_convex(p, lower, upper, poly, interior, out) -> None:
    """Write the nearest point of the box ∩ {n·x ≤ d for each row (n, d) of poly} to p into out.

    A clip for the box alone (or where the clip lies in every polytope: then it is the intersection's
    nearest point too). Otherwise the primal active-set method for min ½‖x − p‖² over the half-spaces
    (Nocedal & Wright, Numerical Optimization, 2nd ed., algorithm 16.3), from `interior` (a point inside):
    each iterate stays inside; it moves towards p's projection onto the faces held active, stopping at the
    first face it meets (added), or drops the face whose multiplier says p pulls away from it; it ends at
    the exact nearest point (the KKT conditions), a vertex, edge or face point of the set. An iteration
    limit (degenerate cycling, never seen) leaves the last iterate: inside, though maybe not nearest.
    """
    for i in range(3):
        out[i] = min(max(p[i], lower[i]), upper[i])
    inside = True
    for k in range(poly.shape[0]):
        if poly[k, 0] * out[0] + poly[k, 1] * out[1] + poly[k, 2] * out[2] > poly[k, 3]:
            inside = False
            break
    if inside:
        return
    faces = 6 + poly.shape[0]
    # Every half-space as a row (n, d), n·x ≤ d: the box's upper faces, its lower ones, then poly's.
    planes = np.zeros((faces, 4))
    for i in range(3):
        planes[i, i], planes[i, 3] = 1.0, upper[i]
        planes[3 + i, i], planes[3 + i, 3] = -1.0, -lower[i]
    planes[6:] = poly
    scratch = np.empty(30)  # x, d, λ, rhs, the active faces' normals (row by row) and their Gram matrix
    x, d, lam, rhs = scratch[0:3], scratch[3:6], scratch[6:9], scratch[9:12]
    normals = scratch[12:21].reshape(3, 3)
    g = scratch[21:30].reshape(3, 3)
    x[:] = interior
    active = np.full(3, -1, dtype=np.int64)  # the faces held active (linearly independent: ≤ 3 in 3-D)
    n_active = 0
    scale = 1.0 + abs(p[0] - x[0]) + abs(p[1] - x[1]) + abs(p[2] - x[2])
    for _ in range(_ACTIVE_SET_ITERATIONS):
        # The step to p's projection onto the active faces' planes through x: d = (p − x) − Aᵀλ with
        # A·Aᵀ·λ = A·(p − x); λ are the faces' multipliers (≥ 0 for all at the nearest point).
        for i in range(3):
            d[i] = p[i] - x[i]
        if n_active:
            for a in range(n_active):
                rhs[a] = normals[a, 0] * d[0] + normals[a, 1] * d[1] + normals[a, 2] * d[2]
                for b in range(n_active):
                    g[a, b] = (
                        normals[a, 0] * normals[b, 0]
                        + normals[a, 1] * normals[b, 1]
                        + normals[a, 2] * normals[b, 2]
                    )
            if not _solve_small(g, rhs, n_active, lam):
                break  # faces within ~1e-7 rad of parallel: x stays where it is, inside (not seen)
            for a in range(n_active):
                for i in range(3):
                    d[i] -= lam[a] * normals[a, i]
        if n_active == 3 or abs(d[0]) + abs(d[1]) + abs(d[2]) <= 1e-12 * scale:  # at the planes' point
            weakest, weakest_lam = -1, 0.0
            for a in range(n_active):
                if lam[a] < weakest_lam:
                    weakest, weakest_lam = a, lam[a]
            if weakest < 0:
                break  # every multiplier ≥ 0: x is the nearest point
            n_active -= 1  # p pulls x off this face: drop it
            for a in range(weakest, n_active):
                active[a] = active[a + 1]
                for i in range(3):
                    normals[a, i] = normals[a + 1, i]
            continue
        # Move along d as far as the inactive faces allow (the first face met blocks, and becomes active).
        step, blocking = 1.0, -1
        for k in range(faces):
            held = False
            for a in range(n_active):
                if active[a] == k:
                    held = True
            if held:
                continue
            n = planes[k]
            rate = n[0] * d[0] + n[1] * d[1] + n[2] * d[2]
            if rate <= 0.0:
                continue
            slack = max(n[3] - (n[0] * x[0] + n[1] * x[1] + n[2] * x[2]), 0.0)
            if slack < step * rate:
                step, blocking = slack / rate, k
        for i in range(3):
            x[i] += step * d[i]
        if blocking < 0:
            continue  # reached p's projection onto the active planes: the multipliers decide next
        active[n_active] = blocking
        for i in range(3):
            normals[n_active, i] = planes[blocking, i]
        n_active += 1
    # On a face, rounding may leave x an ulp outside it (fence_excess ~1e-17 > 0): the least step towards
    # the interior that puts it inside by the callers' own test (`_excess(p, planes) > 0.0`).
    t = 0.0
    for _ in range(64):
        for i in range(3):
            out[i] = x[i] + t * (interior[i] - x[i])
        if fence_excess(out, planes) <= 0.0:
            return
        t = 2.0**-52 if t == 0.0 else min(2.0 * t, 1.0)


_KEEP_OUT_LEVELS = 3  # a face of one keep-out box may lie in another: this many levels reach past overlaps
_KEEP_OUT_FRONTIER = 36  # points searched on from, per level (the nearest to p)


@njit(cache=True, nogil=True)
def project_fence(p, lower, upper, poly, interior, keep, out) -> None:
    """Write the nearest point to p inside box ∩ polytopes and outside every keep-out box (K×6: lower,
    upper; open boxes) into out: `project_convex` where that point is in no box; else each face of the box
    it is in is tried (moved onto, then projected into the convex part) and the nearest point in no box
    wins; a tried point inside another box is searched on from, level by level, while it is nearer than
    the best found (the way out past an overlap may be the nearest). Where no level finds a point in no
    box, out is the convex projection, in a box: the caller's test (`contains`) rejects it."""
    project_convex(p, lower, upper, poly, interior, out)
    if not _in_keep_out(out, keep):
        return
    cap = _KEEP_OUT_FRONTIER
    frontier = np.empty((cap, 3))
    frontier[0] = out
    size = 1
    tried = np.empty((6 * cap, 3))
    tried_dist = np.empty(6 * cap)
    best = out.copy()
    best_dist = np.inf
    candidate = np.empty(3)
    moved = np.empty(3)
    for _ in range(_KEEP_OUT_LEVELS):
        n_tried = 0
        for f in range(size):
            box = _keep_out_box(frontier[f], keep)
            if box < 0:
                continue
            for face in range(6):
                for i in range(3):
                    moved[i] = frontier[f, i]
                axis = face // 2  # x lower, x upper, y lower, …: ties go to the first
                moved[axis] = keep[box, axis + 3 * (face % 2)]
                project_convex(moved, lower, upper, poly, interior, candidate)
                dist = math.sqrt(
                    (candidate[0] - p[0]) ** 2 + (candidate[1] - p[1]) ** 2 + (candidate[2] - p[2]) ** 2
                )
                if not _in_keep_out(candidate, keep):
                    if dist < best_dist:
                        best_dist = dist
                        for i in range(3):
                            best[i] = candidate[i]
                elif dist < best_dist:
                    tried[n_tried] = candidate
                    tried_dist[n_tried] = dist
                    n_tried += 1
        # Search on from the nearest points in a box that are still nearer than the best way out.
        order = np.argsort(tried_dist[:n_tried])
        size = 0
        for j in order[:cap]:
            if tried_dist[j] < best_dist:
                frontier[size] = tried[j]
                size += 1
        if size == 0:
            break
    if best_dist < np.inf:
        for i in range(3):
            out[i] = best[i]


@njit(cache=True, nogil=True)
def _symmetric_eigen(a, values, vectors) -> None:
    """Cyclic Jacobi: eigenvalues (ascending) and unit eigenvectors (columns) of symmetric a (destroyed)."""
    n = a.shape[0]
    for i in range(n):
        for j in range(n):
            vectors[i, j] = 1.0 if i == j else 0.0
    for _ in range(60):
        off, diag = 0.0, 0.0
        for i in range(n):
            diag += a[i, i] * a[i, i]
            for j in range(i + 1, n):
                off += a[i, j] * a[i, j]
        if off <= 1e-32 * diag or off == 0.0:
            break
        for p in range(n - 1):
            for q in range(p + 1, n):
                apq = a[p, q]
                if apq == 0.0:
                    continue
                theta = (a[q, q] - a[p, p]) / (2.0 * apq)
                t = (1.0 if theta >= 0.0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1.0))
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                for k in range(n):
                    akp, akq = a[k, p], a[k, q]
                    a[k, p], a[k, q] = c * akp - s * akq, s * akp + c * akq
                for k in range(n):
                    apk, aqk = a[p, k], a[q, k]
                    a[p, k], a[q, k] = c * apk - s * aqk, s * apk + c * aqk
                for k in range(n):
                    vkp, vkq = vectors[k, p], vectors[k, q]
                    vectors[k, p], vectors[k, q] = c * vkp - s * vkq, s * vkp + c * vkq
    # Sort ascending (selection sort on six values), the vectors with them.
    for i in range(n):
        values[i] = a[i, i]
    for i in range(n):
        best = i
        for j in range(i + 1, n):
            if values[j] < values[best]:
                best = j
        if best != i:
            values[i], values[best] = values[best], values[i]
            for k in range(n):
                vectors[k, i], vectors[k, best] = vectors[k, best], vectors[k, i]


@njit(cache=True, nogil=True)
def condition_number(q, base, chain, sites, rotation_length_m, jac, weak) -> float:
    """Return the condition number of the tip's 6×6 Jacobian at q (rotation rows × rotation_length_m);
    write the weighted Jacobian into jac and the unit task-space direction it moves least into weak."""
    n_sites = sites.shape[0]
    site_pos = np.empty((n_sites, 3))
    axes = np.empty((N_JOINTS, 3))
    anchors = np.empty((N_JOINTS, 3))
    tip_rot = np.empty((3, 3))
    forward_kinematics(q, base, chain, sites, site_pos, axes, anchors, tip_rot)
    tip_jacobian(site_pos, axes, anchors, jac)
    for i in range(3, 6):
        for j in range(N_JOINTS):
            jac[i, j] *= rotation_length_m
    gram = np.empty((6, 6))
    for i in range(6):
        for j in range(6):
            s = 0.0
            for k in range(N_JOINTS):
                s += jac[i, k] * jac[j, k]
            gram[i, j] = s
    values = np.empty(6)
    vectors = np.empty((6, 6))
    _symmetric_eigen(gram, values, vectors)
    for i in range(6):
        weak[i] = vectors[i, 0]
    smallest = max(values[0], 0.0)
    if smallest <= values[5] * 1e-24:
        return np.inf
    return math.sqrt(values[5] / smallest)


@njit(cache=True, nogil=True)
def _norm3(x) -> float:
    return math.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2])


@njit(cache=True, nogil=True)
def _excess(p, planes) -> float:
    return fence_excess(p, planes) if planes.shape[0] else -np.inf


@njit(cache=True, nogil=True)
def _in_keep_out(p, keep) -> bool:
    return _keep_out_box(p, keep) >= 0


@njit(cache=True, nogil=True)
def _keep_out_box(p, keep) -> int:
    """The index of the first keep-out box (K×6: lower, upper) whose open interior holds p, or −1."""
    for b in range(keep.shape[0]):
        if (
            keep[b, 0] < p[0] < keep[b, 3]
            and keep[b, 1] < p[1] < keep[b, 4]
            and keep[b, 2] < p[2] < keep[b, 5]
        ):
            return b
    return -1


@njit(cache=True, nogil=True)
def filter_step(
    request, gripper, force, q, now_s, state, params, actions, lower, upper, poly, interior, planes, keep,
    base, chain, sites, out,
) -> int:  # fmt: skip
    """One target through every target rule (motion/safety.py's module doc), against `state`.

    `request` (9,): position, axis (unit), velocity. `planes`: the fence's half-spaces (box and polytopes);
    `poly`: the polytopes' alone; `keep` (K×6) the keep-out boxes. Writes `out` (11,): position, axis,
    velocity, gripper, condition number; updates `state` unless it holds. Returns the rule bits, with
    BIT_HOLD for a hold (out then holds the previous target) and BIT_NEEDS_KEEP_OUT_PROJECTION where a
    keep-out box is to be clipped (the caller projects and calls again; state is untouched).
    """
    bits = 0
    p = request[0:3].copy()
    ax = request[3:6].copy()
    v = request[6:9].copy()
    scratch = np.empty(3)
    for i in range(3):
        out[i] = state[S_POS + i]
        out[3 + i] = state[S_AXIS + i]
        out[6 + i] = 0.0
    out[9] = state[S_GRIPPER]
    out[10] = np.nan
    # The fence (box ∩ polytopes): clip onto the boundary, without the velocity's outward part.
    if _excess(p, planes) > 0.0:
        bits |= BIT_FENCE
        if actions[RULE_FENCE]:
            return bits | BIT_HOLD
        project_convex(p, lower, upper, poly, interior, scratch)
        for i in range(3):
            scratch[i] = p[i] - scratch[i]  # outward
        n = _norm3(scratch)
        outward_speed = 0.0
        if n > 0.0:
            outward_speed = (v[0] * scratch[0] + v[1] * scratch[1] + v[2] * scratch[2]) / n
        for i in range(3):
            if outward_speed > 0.0:
                v[i] -= outward_speed * scratch[i] / n
            p[i] -= scratch[i]
    if _in_keep_out(p, keep):
        bits |= BIT_KEEP_OUT
        if actions[RULE_KEEP_OUT]:
            return bits | BIT_HOLD
        return bits | BIT_NEEDS_KEEP_OUT_PROJECTION
    # The tilt cone: the axis turned onto the cone, in the plane through straight down.
    cos_cone, sin_cone = params[P_COS_CONE], params[P_SIN_CONE]
    if -ax[2] < cos_cone:
        bits |= BIT_TILT
        if actions[RULE_TILT]:
            return bits | BIT_HOLD
        hx, hy = ax[0], ax[1]
        h = math.sqrt(hx * hx + hy * hy)
        if h < 1e-9:  # straight up: tilt towards the previous axis's side
            hx, hy = state[S_AXIS], state[S_AXIS + 1]
            h = math.sqrt(hx * hx + hy * hy)
            if h < 1e-9:
                hx, hy, h = 1.0, 0.0, 1.0
        ax[0], ax[1], ax[2] = sin_cone * hx / h, sin_cone * hy / h, -cos_cone
    # The rate limits, against the previous filtered target and the time since it.
    t_prev = state[S_TIME]
    dt = params[P_SERVO_DT] if math.isnan(t_prev) else now_s - t_prev
    dt = min(max(dt, 0.0), params[P_MAX_DT])
    jac = np.empty((6, 6))
    weak = np.empty(6)
    cond = condition_number(q, base, chain, sites, params[P_ROTATION_LENGTH], jac, weak)
    out[10] = cond
    step = np.empty(3)
    for i in range(3):
        step[i] = p[i] - state[S_POS + i]
    cos_turn = ax[0] * state[S_AXIS] + ax[1] * state[S_AXIS + 1] + ax[2] * state[S_AXIS + 2]
    turn = math.acos(min(max(cos_turn, -1.0), 1.0))
    scale = 1.0
    lower_c = params[P_LOWER_COND]
    if cond > lower_c:
        stop_c = params[P_STOP_COND]
        # Which way along the weakest direction leads into the singularity: a small probe step (MoveIt).
        toward = 1.0
        if math.isfinite(cond):
            # pinv(J)·u = Jᵀu / σ², for the weakest singular pair (σ² = |Jᵀu|²); MoveIt probes u / 100.
            probe = np.empty(N_JOINTS)
            sigma_sq = 0.0
            for k in range(N_JOINTS):
                s = 0.0
                for i in range(6):
                    s += jac[i, k] * weak[i]
                probe[k] = s
                sigma_sq += s * s
            if sigma_sq > 0.0:
                for k in range(N_JOINTS):
                    probe[k] = q[k] + probe[k] * 1e-3 / sigma_sq
                jac_probe = np.empty((6, 6))
                weak_probe = np.empty(6)
                length = params[P_ROTATION_LENGTH]
                if condition_number(probe, base, chain, sites, length, jac_probe, weak_probe) < cond:
                    toward = -1.0
        # The commanded twist (rotation weighed like the Jacobian) against the direction into it.
        a0, a1, a2 = state[S_AXIS], state[S_AXIS + 1], state[S_AXIS + 2]
        length = params[P_ROTATION_LENGTH]
        omega0, omega1, omega2 = a1 * ax[2] - a2 * ax[1], a2 * ax[0] - a0 * ax[2], a0 * ax[1] - a1 * ax[0]
        dot = toward * (step[0] * weak[0] + step[1] * weak[1] + step[2] * weak[2]
                        + length * (omega0 * weak[3] + omega1 * weak[4] + omega2 * weak[5]))  # fmt: skip
        if dot <= 0.0:  # leaving (or across): MoveIt's multiplier moves the stop out
            stop_c = lower_c + (stop_c - lower_c) * params[P_LEAVING]
        scale = min(max(1.0 - (cond - lower_c) / (stop_c - lower_c), 0.0), 1.0)
        if scale < 1.0:
            bits |= BIT_SINGULARITY
            if scale <= 0.0 and actions[RULE_SINGULARITY]:
                return bits | BIT_HOLD
    speed_cap = params[P_TIP_SPEED] * scale
    distance = _norm3(step)
    heading = 0.0
    if distance > 0.0:
        heading = (
            state[S_VEL] * step[0] + state[S_VEL + 1] * step[1] + state[S_VEL + 2] * step[2]
        ) / distance
    # Speeding up is limited by the acceleration; slowing down never (stopping is always safe).
    accel_cap = max(max(heading, 0.0) + params[P_ACCEL] * dt, params[P_FREE_SPEED])
    allowed = min(speed_cap, accel_cap) * dt
    limited = False
    if distance > allowed:
        limited = True
        by_speed = speed_cap <= accel_cap
        bits |= BIT_SPEED if by_speed else BIT_ACCEL
        if (by_speed and actions[RULE_SPEED]) or (not by_speed and actions[RULE_ACCEL]):
            return bits | BIT_HOLD
        for i in range(3):
            p[i] = state[S_POS + i] + step[i] * (allowed / distance)
    turn_allowed = params[P_ANGULAR_SPEED] * scale * dt
    if turn > turn_allowed:
        bits |= BIT_ANGULAR_SPEED
        if actions[RULE_ANGULAR_SPEED]:
            return bits | BIT_HOLD
        # Slerp from the previous axis by the allowed fraction of the turn.
        fraction = turn_allowed / turn
        ortho = np.empty(3)
        for i in range(3):
            ortho[i] = ax[i] - cos_turn * state[S_AXIS + i]
        n = _norm3(ortho)
        if n < 1e-12:  # opposite: any perpendicular will do
            a0, a1, a2 = state[S_AXIS], state[S_AXIS + 1], state[S_AXIS + 2]
            if abs(a0) < 0.9:
                ortho[0], ortho[1], ortho[2] = 0.0, a2, -a1
            else:
                ortho[0], ortho[1], ortho[2] = -a2, 0.0, a0
            n = _norm3(ortho)
        c, s = math.cos(fraction * turn), math.sin(fraction * turn)
        for i in range(3):
            ax[i] = c * state[S_AXIS + i] + s * ortho[i] / n
    # The previous target may have been outside (a reset where the robot was): never aim outside.
    if _excess(p, planes) > 0.0:
        bits |= BIT_FENCE
        project_convex(p.copy(), lower, upper, poly, interior, p)
    # A keep-out box may lie across the straight path from the previous target.
    if _in_keep_out(p, keep):
        return bits | BIT_KEEP_OUT | BIT_HOLD
    # Contact force: over the limit, no deeper along the force than the tip is now.
    force_mag = _norm3(force)
    if force_mag > params[P_FORCE]:
        n_sites = sites.shape[0]
        site_pos = np.empty((n_sites, 3))
        axes = np.empty((N_JOINTS, 3))
        anchors = np.empty((N_JOINTS, 3))
        tip_rot = np.empty((3, 3))
        forward_kinematics(q, base, chain, sites, site_pos, axes, anchors, tip_rot)
        shortfall = 0.0
        for i in range(3):
            shortfall += (site_pos[0, i] - p[i]) * force[i] / force_mag
        if shortfall > 0.0:
            bits |= BIT_FORCE
            if actions[RULE_FORCE]:
                return bits | BIT_HOLD
            into = 0.0
            for i in range(3):
                p[i] += shortfall * force[i] / force_mag
                into += v[i] * force[i] / force_mag
            if into < 0.0:
                for i in range(3):
                    v[i] -= into * force[i] / force_mag
            if _excess(p, planes) > 0.0:  # backing off out of the fence: the fence wins
                project_convex(p.copy(), lower, upper, poly, interior, p)
    # The gripper's rate.
    g = min(max(gripper, 0.0), 255.0)
    g_step = params[P_GRIPPER_RATE] * dt
    if abs(g - state[S_GRIPPER]) > g_step:
        bits |= BIT_GRIPPER
        if actions[RULE_GRIPPER]:
            return bits | BIT_HOLD
        g = state[S_GRIPPER] + (g_step if g > state[S_GRIPPER] else -g_step)
    # The velocity RMPflow tracks: the filtered target's own where a rate limit acted, else the estimate.
    if limited and dt > 0.0:
        for i in range(3):
            v[i] = (p[i] - state[S_POS + i]) / dt
    v_norm = _norm3(v)
    if v_norm > speed_cap:
        for i in range(3):
            v[i] *= speed_cap / v_norm
    for i in range(3):
        if dt > 0.0:
            state[S_VEL + i] = (p[i] - state[S_POS + i]) / dt
        state[S_POS + i] = p[i]
        state[S_AXIS + i] = ax[i]
        out[i], out[3 + i], out[6 + i] = p[i], ax[i], v[i]
    state[S_GRIPPER] = g
    state[S_TIME] = now_s
    out[9] = g
    return bits


# ---- the operator side's goal (sides/operator.py), every loop-1 tick -----------------------------------


@njit(
    types.void(VEC, VEC, VEC, types.boolean, types.float64, types.float64, OUT, OUT, OUT),
    cache=True,
    nogil=True,
)
def rate_limited_goal(
    asked, projected, last, has_last, max_step_m, dt_s, goal, velocity, penetration
):  # pragma: no cover - numba
    """DT1's goal from the fenced point `projected`: at most max_step_m from `last` (when has_last).

    The numpy it equals: ``step = projected - last; d = sqrt(step @ step); goal = last + step * (max_step_m
    / d) if d > max_step_m else projected``, then ``velocity = (goal - last) / dt_s`` (when has_last) and
    ``penetration = asked - goal`` (the haptic wall). `goal` may be `last` (each is read before written).
    """
    g0, g1, g2 = projected[0], projected[1], projected[2]
    if has_last:
        l0, l1, l2 = last[0], last[1], last[2]
        s0, s1, s2 = g0 - l0, g1 - l1, g2 - l2
        distance = math.sqrt(dot3(s0, s1, s2, s0, s1, s2))
        if distance > max_step_m:
            scale = max_step_m / distance
            g0, g1, g2 = l0 + s0 * scale, l1 + s1 * scale, l2 + s2 * scale
        velocity[0], velocity[1], velocity[2] = (g0 - l0) / dt_s, (g1 - l1) / dt_s, (g2 - l2) / dt_s
    goal[0], goal[1], goal[2] = g0, g1, g2
    penetration[0], penetration[1], penetration[2] = asked[0] - g0, asked[1] - g1, asked[2] - g2


@njit(
    types.void(VEC, VEC, VEC, MAT, VEC, VEC, types.boolean, types.float64, types.float64, OUT, OUT, OUT),
    cache=True,
    nogil=True,
)
def limited_goal(
    asked, lower, upper, poly, interior, last, has_last, max_step_m, dt_s, goal, velocity, penetration
):  # pragma: no cover - numba
    """`rate_limited_goal` of asked's nearest point in box ∩ polytopes (`project_convex`): `Fence.project`
    for a fence without keep-out boxes, then the speed limit, in one call."""
    projected = np.empty(3)
    project_convex(asked, lower, upper, poly, interior, projected)
    rate_limited_goal(asked, projected, last, has_last, max_step_m, dt_s, goal, velocity, penetration)
