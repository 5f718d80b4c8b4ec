"""The protective layer on the remote side: a filter between the received pose and RMPflow, and a check
between RMPflow and the driver, both from one `SafetyConfig` (motion/safety_config.py).

`SafetyFilter.filter_target` bounds what the operator asks for: the fence (box ∩ polytopes, outside the
keep-out boxes), the pen's tilt cone, the target's speed, acceleration and turn rate (as a rate limit of the
filtered target against the previous one, so a 10 m/s jump becomes an approach at the speed limit), slower
near a singularity (MoveIt Servo's rule on the Jacobian's condition number), no deeper pressing beyond the
force limit, and the gripper's rate. `SafetyFilter.check_command` bounds what goes to the robot: joint
positions, speeds and accelerations, the commanded tip inside the fence and out of the keep-out boxes with
the arm's collision spheres, and its speed. Every intervention is counted per rule. Time is always given
(`now_s`, `dt_s`): nothing here reads a clock.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, fields

import mujoco
import numpy as np
from numba import njit, types

from dualtwin.errors import ConfigError
from dualtwin.motion.safety_config import RULES, SafetyConfig, halfspace_vertices
from dualtwin.motion.safety_kernels import (
    BIT_HOLD,
    BIT_KEEP_OUT,
    BIT_NEEDS_KEEP_OUT_PROJECTION,
    BIT_NON_FINITE,
    N_PARAMS,
    N_STATE,
    P_ACCEL,
    P_ANGULAR_SPEED,
    P_COS_CONE,
    P_FORCE,
    P_FREE_SPEED,
    P_GRIPPER_RATE,
    P_LEAVING,
    P_LOWER_COND,
    P_MAX_DT,
    P_ROTATION_LENGTH,
    P_SERVO_DT,
    P_SIN_CONE,
    P_STOP_COND,
    P_TIP_SPEED,
    S_AXIS,
    S_GRIPPER,
    S_POS,
    S_TIME,
    S_VEL,
    check_step,
    condition_number,
    filter_step,
    forward_kinematics,
    limited_goal,
    project_fence,
    rate_limited_goal,
)
from dualtwin.small_vectors import VEC
from dualtwin.twin.ur3 import JOINT_NAMES

__all__ = ["Fence", "Rule", "SafeTarget", "SafetyCounts", "SafetyFilter"]

SPHERE_SITE_PREFIX = "collision_sphere_"  # RMPflow's collision spheres (motion/rmpflow.py)
_DOWN = np.array([0.0, 0.0, -1.0])


class Rule(enum.IntFlag):
    """One bit per rule of safety_config.RULES, in its order: which rules acted on a target or a command."""

    FENCE = 1 << 0
    KEEP_OUT = 1 << 1
    TILT = 1 << 2
    SPEED = 1 << 3
    ACCEL = 1 << 4
    ANGULAR_SPEED = 1 << 5
    SINGULARITY = 1 << 6
    FORCE = 1 << 7
    GRIPPER = 1 << 8
    JOINT_POSITION = 1 << 9
    JOINT_VELOCITY = 1 << 10
    JOINT_ACCEL = 1 << 11
    NON_FINITE = 1 << 12


_RULE_BITS = tuple((name, 1 << i) for i, name in enumerate(RULES))
RULE_MASK = (1 << len(RULES)) - 1
_RULES_SEEN: dict[int, Rule] = {}
_MODEST = 1e300  # a sum of fewer than 10⁸ numbers this small cannot overflow


@njit(types.boolean(VEC, VEC, VEC, types.float64, types.float64), cache=True, nogil=True)
def _modest(request, force, q, gripper, now_s):  # pragma: no cover - numba
    """Whether every number is finite and below _MODEST in magnitude (so any sum of them is finite)."""
    for values in (request, force, q):
        for i in range(len(values)):
            if not abs(values[i]) < _MODEST:  # NaN compares false
                return False
    return abs(gripper) < _MODEST and abs(now_s) < _MODEST


def _rule(bits: int) -> Rule:
    """Rule(bits), cached: an IntFlag costs about a microsecond to build, and a tick has few distinct ones."""
    rule = _RULES_SEEN.get(bits)
    if rule is None:
        rule = _RULES_SEEN[bits] = Rule(bits)
    return rule


@dataclass(slots=True)
class SafetyCounts:
    """How many targets or commands each rule changed or held (a call counts once per rule that acted)."""

    fence: int = 0
    keep_out: int = 0
    tilt: int = 0
    speed: int = 0
    accel: int = 0
    angular_speed: int = 0
    singularity: int = 0
    force: int = 0
    gripper: int = 0
    joint_position: int = 0
    joint_velocity: int = 0
    joint_accel: int = 0
    non_finite: int = 0
    holds: int = 0  # calls that answered hold

    @property
    def total(self) -> int:
        """Interventions over every rule (holds are counted by their rules, not again)."""
        return sum(getattr(self, f.name) for f in fields(self) if f.name != "holds")

    def add(self, bits: int) -> None:
        """Count one call whose rules acted as in `bits` (Rule bits, BIT_HOLD for a hold)."""
        for name, bit in _RULE_BITS:
            if bits & bit:
                setattr(self, name, getattr(self, name) + 1)
        if bits & BIT_HOLD:
            self.holds += 1

    def by_rule(self) -> dict[str, int]:
        """The rules that acted, each with its count, in RULES' order (a hold is counted by its rules)."""
        return {name: count for name, _ in _RULE_BITS if (count := getattr(self, name))}

    def to_json(self) -> dict[str, int]:
        """The counts by rule, with `total`."""
        return {**{f.name: getattr(self, f.name) for f in fields(self)}, "total": self.total}


@dataclass(frozen=True)
class SafeTarget:
    """What the filter lets RMPflow aim for; `hold`: hold the robot instead (at the last safe target)."""

    position_m: np.ndarray
    axis: np.ndarray  # unit pen axis, out of the pen (straight down is (0, 0, −1))
    velocity_m_s: np.ndarray
    gripper: int
    hold: bool
    rules: Rule  # the rules that acted on this target


class Fence:
    """Where the tool tip may be: inside the box and every polytope, outside every keep-out box."""

    def __init__(self, config: SafetyConfig):
        self.config = config
        self.normals, self.offsets = config.fence_halfspaces()
        self.lower = np.array(config.geofence.lower_m)
        self.upper = np.array(config.geofence.upper_m)
        self.polytope_planes = np.column_stack([self.normals[6:], self.offsets[6:]])  # P×4: n, d
        self.keep_lower = np.array([b.lower_m for b in config.keep_out]).reshape(-1, 3)
        self.keep_upper = np.array([b.upper_m for b in config.keep_out]).reshape(-1, 3)
        self.keep = np.column_stack([self.keep_lower, self.keep_upper]).reshape(-1, 6)  # K×6: lower, upper
        # A point well inside the convex part: where the projection's active-set search starts.
        self.interior = halfspace_vertices(self.normals, self.offsets).mean(axis=0)
        # Compile the projection (or load it from numba's cache) now: the haptic wall calls it in loop 1.
        self.project(self.upper + 1.0)

    def convex_excess(self, p: np.ndarray) -> float:
        """Metres outside box ∩ polytopes (≤ 0 inside)."""
        return float(np.max(self.normals @ p - self.offsets))

    def in_keep_out(self, p: np.ndarray, tol_m: float = 0.0) -> int:
        """The index of a keep-out box whose interior (shrunk by tol_m) holds p, or −1."""
        if len(self.keep_lower) == 0:
            return -1
        inside = np.all((p > self.keep_lower + tol_m) & (p < self.keep_upper - tol_m), axis=1)
        hits = np.flatnonzero(inside)
        return int(hits[0]) if len(hits) else -1

    def contains(self, p, tol_m: float = 0.0) -> bool:
        """Whether p is within tol_m of box ∩ polytopes and no deeper than tol_m in a keep-out box."""
        p = np.asarray(p, dtype=float)
        return self.convex_excess(p) <= tol_m and self.in_keep_out(p, tol_m) < 0

    def project(self, p) -> np.ndarray:
        """The nearest point inside box ∩ polytopes and outside the keep-out boxes.

        Exact: a clip for the box alone; with polytopes, the primal active-set method over every
        half-space (motion/safety_kernels.py `project_convex`), whose iterates all lie inside.
        Out of a keep-out box (`project_fence`, one kernel), each face is tried (moved onto, then projected
        into the convex part) and the nearest valid point wins; a tried point inside another box is
        searched on from (three levels) while it is nearer than the best valid one: the way out past an
        overlap may be the nearest. Where keep-out boxes and the fence leave no such point nearby, the
        answer may lie in a keep-out box, which `contains` then rejects: callers check it.
        """
        out = np.empty(3)
        project_fence(np.asarray(p, dtype=float), self.lower, self.upper, self.polytope_planes, self.interior,
                      self.keep, out)  # fmt: skip
        return out

    def limited_goal(
        self,
        asked_m: np.ndarray,
        last_m: np.ndarray | None,
        max_step_m: float,
        dt_s: float,
        goal: np.ndarray,
        velocity: np.ndarray,
        penetration: np.ndarray,
    ) -> None:
        """A goal that keeps to the fence and to a speed limit, for a tick of dt_s (all float 3-vectors).

        Writes project(asked_m), moved at most max_step_m from last_m (no limit for None), into goal;
        (goal − last_m) / dt_s into velocity (untouched for None); asked_m − goal into penetration (how far
        the hand asks beyond the goal: the haptic wall). goal may be last_m. One numba kernel
        (safety_kernels.limited_goal) where there are no keep-out boxes.
        """
        has_last = last_m is not None
        last = last_m if last_m is not None else goal
        if len(self.keep_lower):  # the general projection first, out of the keep-out boxes
            projected = self.project(asked_m)
            rate_limited_goal(
                asked_m, projected, last, has_last, max_step_m, dt_s, goal, velocity, penetration
            )
        else:
            limited_goal(asked_m, self.lower, self.upper, self.polytope_planes, self.interior, last, has_last,
                         max_step_m, dt_s, goal, velocity, penetration)  # fmt: skip

    def penetration(self, p) -> np.ndarray:
        """p − project(p): how far, and which way, p is beyond the fence (zero inside): the haptic wall."""
        p = np.asarray(p, dtype=float)
        return p - self.project(p)


def _arm_chain(model: mujoco.MjModel, tip_site: str) -> tuple:
    """Read the arm's kinematic chain and its sites out of the model, for the numba kernels."""
    joint_ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in JOINT_NAMES]
    if min(joint_ids) < 0:
        raise ConfigError(f"the model lacks arm joints: needs {JOINT_NAMES}")
    if any(model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE for j in joint_ids):
        raise ConfigError(f"the safety layer needs hinge joints for {JOINT_NAMES}")
    bodies = [int(model.jnt_bodyid[j]) for j in joint_ids]
    for k in range(1, len(bodies)):
        if model.body_parentid[bodies[k]] != bodies[k - 1]:
            raise ConfigError("the arm joints must form one chain, each link the child of the previous one")
    data = mujoco.MjData(model)
    data.qpos[:] = model.qpos0  # the pen at rest, spring uncompressed: the tool's nominal TCP
    mujoco.mj_kinematics(model, data)
    parent = int(model.body_parentid[bodies[0]])
    base = np.concatenate([data.xpos[parent], data.xmat[parent]])
    chain = np.zeros((6, 18))
    for k, (b, j) in enumerate(zip(bodies, joint_ids, strict=True)):
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, model.body_quat[b])
        chain[k] = np.concatenate([model.body_pos[b], rot, model.jnt_pos[j], model.jnt_axis[j]])
    q0 = data.qpos[model.jnt_qposadr[joint_ids]]
    if np.any(np.abs(q0) > 0):
        raise ConfigError("the safety layer expects qpos0 = 0 on the arm joints (the chain is read there)")

    def link_of(body: int) -> int:
        while body > 0 and body not in bodies:
            body = int(model.body_parentid[body])
        return bodies.index(body) if body in bodies else -1

    tip = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, tip_site)
    if tip < 0:
        raise ConfigError(f"the model has no site {tip_site!r} for the tool tip")
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SITE, i) or "" for i in range(model.nsite)]
    spheres = [i for i, n in enumerate(names) if n.startswith(SPHERE_SITE_PREFIX)]
    rows = []
    for i, site in enumerate([tip, *spheres]):
        link = link_of(int(model.site_bodyid[site]))
        if link < 0:
            raise ConfigError(f"site {names[site]!r} is not carried by the arm")
        frame_r = data.xmat[bodies[link]].reshape(3, 3)
        local = frame_r.T @ (data.site_xpos[site] - data.xpos[bodies[link]])
        rows.append([link, *local, 0.0 if i == 0 else model.site_size[site, 0]])
    tip_link_r = data.xmat[bodies[link_of(int(model.site_bodyid[tip]))]].reshape(3, 3)
    tip_axis_local = tip_link_r.T @ data.site_xmat[tip].reshape(3, 3)[:, 2]
    return base, chain, np.array(rows), tip_axis_local, tuple(names[s] for s in spheres)


class SafetyFilter:
    """The remote side's safety filter (targets) and command check (joints), on DT2's model (`twin.model`).

    Typical use, per servo tick: `target = filter_target(...)` for the newest pose (hold the robot when
    `target.hold`), RMPflow towards `target`, then `q = check_command(q_sent, q_rmpflow, dt)`; None means hold
    at q_sent. `reset()` at start and on every resume from a hold. `counts` and `last_rules` report.
    """

    def __init__(
        self, config: SafetyConfig, model: mujoco.MjModel, servo_dt_s: float, *, tip_site: str = "pen_tip"
    ):
        if not 0 < servo_dt_s <= 0.1:
            raise ConfigError(f"SafetyFilter: servo_dt_s must be in (0, 0.1] s, got {servo_dt_s!r}")
        self.config = config
        self.servo_dt_s = float(servo_dt_s)
        self.fence = Fence(config)
        self._base, self._chain, self._sites, self._tip_axis_local, self.sphere_names = _arm_chain(
            model, tip_site
        )
        self.sphere_radii_m = self._sites[1:, 4].copy()
        c = config
        lower = np.array([lo for lo, _ in c.joint_limits_rad]) + c.joint_limit_margin_rad
        upper = np.array([hi for _, hi in c.joint_limits_rad]) - c.joint_limit_margin_rad
        self._limits = np.column_stack([lower, upper, c.joint_speed_limit_rad_s, c.joint_accel_limit_rad_s2])
        normals, offsets = c.fence_halfspaces()
        self._planes = np.column_stack([normals, offsets + c.command_fence_margin_m])
        self._keep = self.fence.keep
        # 1 = hold, per rule in RULES order; a non-finite command always holds.
        holds = [r == "non_finite" or getattr(c.actions, r) == "hold" for r in RULES]
        self._actions = np.array(holds, dtype=np.int64)
        self._check_state = np.zeros(13)
        # Forward-kinematics scratch.
        n_sites = len(self._sites)
        self._site_pos = np.zeros((n_sites, 3))
        self._axes = np.zeros((6, 3))
        self._anchors = np.zeros((6, 3))
        self._tip_rot = np.zeros((3, 3))
        self._jac = np.zeros((6, 6))
        self._weak = np.zeros(6)
        # The target filter's state, parameters and buffers (filter_step's packed arguments).
        self._state = np.zeros(N_STATE)
        self._params = np.zeros(N_PARAMS)
        cone = math.radians(c.tilt_cone_deg)
        for row, value in (
            (P_TIP_SPEED, c.tip_speed_m_s), (P_ACCEL, c.tip_accel_m_s2),
            (P_FREE_SPEED, c.tip_accel_free_speed_m_s), (P_ANGULAR_SPEED, c.angular_speed_rad_s),
            (P_COS_CONE, math.cos(cone)), (P_SIN_CONE, math.sin(cone)),
            (P_LOWER_COND, c.singularity_lower_condition), (P_STOP_COND, c.singularity_stop_condition),
            (P_LEAVING, c.singularity_leaving_multiplier),
            (P_ROTATION_LENGTH, c.singularity_rotation_length_m),
            (P_FORCE, c.contact_force_n), (P_GRIPPER_RATE, c.gripper_rate_per_s),
            (P_MAX_DT, c.max_rate_interval_s), (P_SERVO_DT, self.servo_dt_s),
        ):  # fmt: skip
            self._params[row] = value
        self._fence_planes = np.column_stack([normals, offsets])
        self._request = np.zeros(9)
        self._force_in = np.zeros(3)
        self._q_in = np.zeros(6)
        self._out = np.zeros(11)
        self.counts = SafetyCounts()
        self.command_counts = SafetyCounts()  # what check_command did, apart from the targets
        self.last_target_rules = Rule(0)  # what acted on the last target
        self._command_bits = 0  # what acted on the last command (kernel bits)
        self.last_condition = 1.0  # the Jacobian's condition number at the last filter_target's q_now
        # Compile the kernels (or load them from numba's cache) now, not on the first servo tick.
        q = np.zeros(6)
        self._forward(q)
        check_step(q, q, self.servo_dt_s, np.zeros(13), self._limits, self._base, self._chain, self._sites,
                   self._planes, self._keep, c.tip_speed_m_s, self._actions, np.zeros(6))  # fmt: skip
        self.reset(self.tip_position(q), _DOWN, 0)
        self._filter(self._request, 0.0, self._force_in, q, 0.0)
        self.reset(self.tip_position(q), _DOWN, 0)

    # ---- kinematics ------------------------------------------------------------------------------------

    def _forward(self, q: np.ndarray) -> None:
        forward_kinematics(q, self._base, self._chain, self._sites, self._site_pos, self._axes, self._anchors,
                           self._tip_rot)  # fmt: skip

    def tip_position(self, q) -> np.ndarray:
        """The pen tip (nominal, pen at rest) at joints q, world frame (m)."""
        self._forward(np.asarray(q, dtype=float))
        return self._site_pos[0].copy()

    def tip_axis(self, q) -> np.ndarray:
        """The pen axis (out of the pen) at joints q."""
        self._forward(np.asarray(q, dtype=float))
        return self._tip_rot @ self._tip_axis_local

    def sphere_centres(self, q) -> np.ndarray:
        """The collision spheres' centres (S×3, m) at joints q; radii in `sphere_radii_m`."""
        self._forward(np.asarray(q, dtype=float))
        return self._site_pos[1:].copy()

    def condition_number(self, q) -> float:
        """The condition number of the tip's 6×6 Jacobian at q, rotation rows weighed by a length (config)."""
        q = np.asarray(q, dtype=float)
        length = self.config.singularity_rotation_length_m
        return float(condition_number(q, self._base, self._chain, self._sites, length, self._jac, self._weak))

    def check_home(self, home_joints_rad) -> None:
        """ConfigError if the fence leaves out, or a keep-out box covers, the pose at these joints."""
        q = np.asarray(home_joints_rad, dtype=float)
        self.config.check_home(
            self.tip_position(q), self.sphere_centres(q), self.sphere_radii_m, self.sphere_names
        )

    # ---- the target filter -----------------------------------------------------------------------------

    def reset(self, tip_m, axis, gripper: float, now_s: float | None = None) -> None:
        """Start from this target (the robot's tip and pen axis, at rest) at start and on every resume.

        Without now_s, the first target after it is rate-limited over one servo period.
        """
        tip = np.asarray(tip_m, dtype=float).reshape(-1)
        axis_arr = np.asarray(axis, dtype=float).reshape(-1)
        norm = float(np.linalg.norm(axis_arr)) if axis_arr.shape == (3,) else 0.0
        if tip.shape != (3,) or not np.isfinite(tip).all() or not (math.isfinite(norm) and norm > 1e-9):
            raise ConfigError(f"SafetyFilter.reset needs a finite tip and axis, got {tip_m!r}, {axis!r}")
        if not (math.isfinite(gripper) and 0 <= gripper <= 255):
            raise ConfigError(f"SafetyFilter.reset: gripper must be in 0…255, got {gripper!r}")
        state = self._state
        state[S_POS : S_POS + 3] = tip
        state[S_AXIS : S_AXIS + 3] = axis_arr / norm
        state[S_VEL : S_VEL + 3] = 0.0
        state[S_GRIPPER] = float(gripper)
        state[S_TIME] = math.nan if now_s is None else float(now_s)
        self._check_state[12] = 0.0  # the command check starts from rest

    def filter_target(
        self, position_m, axis, velocity_m_s, gripper: float, contact_force_n, q_now, now_s: float
    ) -> SafeTarget:
        """Return the target RMPflow may aim for, from the requested pose and DT2's state (module doc).

        `contact_force_n`: DT2's measured force on the pen (world frame, N); `q_now`: DT2's joints; `now_s`:
        the time of this target (e.g. the servo tick's); the rate limits measure from the previous call's.
        """
        request, force, q = self._request, self._force_in, self._q_in
        try:
            request[0:3] = position_m
            request[3:6] = axis
            request[6:9] = velocity_m_s
            force[:] = contact_force_n
            q[:] = q_now
            gripper, now_s = float(gripper), float(now_s)
        except (TypeError, ValueError):
            raise ConfigError(
                "filter_target needs 3-vectors position, axis, velocity and force, 6 joints and numbers, got "
                f"{position_m!r}, {axis!r}, {velocity_m_s!r}, {contact_force_n!r}, {q_now!r}"
            ) from None
        axis_norm = math.sqrt(request[3] ** 2 + request[4] ** 2 + request[5] ** 2)
        # The inputs' sum is finite (numpy's sums, whose overflow counts too) — certainly so, without the
        # three sums, when every input is finite and far from overflowing (_modest).
        finite = _modest(request, force, q, gripper, now_s) or math.isfinite(
            request.sum() + force.sum() + q.sum() + gripper + now_s
        )
        if not (finite and axis_norm > 1e-9):
            return self._answer(BIT_NON_FINITE | BIT_HOLD, now_s)
        request[3:6] /= axis_norm
        bits = self._filter(request, gripper, force, q, now_s)
        if bits & BIT_NEEDS_KEEP_OUT_PROJECTION:  # clip out of a keep-out box: the general projection
            request[0:3] = self.fence.project(request[0:3])
            if not self.fence.contains(request[0:3], 1e-9):
                return self._answer(BIT_KEEP_OUT | BIT_HOLD, now_s)
            bits = self._filter(request, gripper, force, q, now_s) | BIT_KEEP_OUT
        return self._answer(bits, now_s)

    def _filter(self, request, gripper, force, q, now_s) -> int:
        f = self.fence
        return filter_step(
            request, gripper, force, q, now_s, self._state, self._params, self._actions, f.lower, f.upper,
            f.polytope_planes, f.interior, self._fence_planes, self._keep, self._base, self._chain,
            self._sites, self._out,
        )  # fmt: skip

    def _answer(self, bits: int, now_s: float) -> SafeTarget:
        out = self._out
        if bits & BIT_NON_FINITE:
            out[:10] = np.concatenate([self._state[:6], np.zeros(3), self._state[S_GRIPPER : S_GRIPPER + 1]])
        rules = _rule(bits & RULE_MASK)
        self.last_target_rules = rules
        if bits:
            self.counts.add(bits & (RULE_MASK | BIT_HOLD))
        if not math.isnan(out[10]):
            self.last_condition = float(out[10])
        hold = bool(bits & BIT_HOLD)
        if hold:  # held at the last target, at rest, now: the next one starts from there, not from long ago
            self._state[S_VEL : S_VEL + 3] = 0.0
            if math.isfinite(now_s):
                self._state[S_TIME] = now_s
        return SafeTarget(out[0:3].copy(), out[3:6].copy(), out[6:9].copy(), int(round(out[9])), hold, rules)

    # ---- the command check -----------------------------------------------------------------------------

    def check_command(self, q_prev, q_new, dt_s: float) -> np.ndarray | None:
        """Return the joint command to send (q_new, or clipped), or None: hold at q_prev.

        q_prev is the command sent last tick; joint position (less the margin), speed and acceleration, the
        commanded tip inside the fence (+ command_fence_margin_m), the tip and the collision spheres out of
        the keep-out boxes, and the tip's speed; each clips or holds as configured.
        """
        out = np.empty(6)
        bits = check_step(
            np.asarray(q_prev, dtype=float), np.asarray(q_new, dtype=float), float(dt_s), self._check_state,
            self._limits, self._base, self._chain, self._sites, self._planes, self._keep,
            self.config.tip_speed_m_s, self._actions, out,
        )  # fmt: skip
        self._command_bits = bits
        if bits:
            self.command_counts.add(bits)
            self.counts.add(bits)
            if bits & BIT_HOLD:
                return None
        return out

    @property
    def last_command_rules(self) -> Rule:
        """The rules that acted on the last command."""
        return _rule(self._command_bits & RULE_MASK)

    @property
    def last_rules(self) -> Rule:
        """The rules that acted on the last target or the last command: RobotState's safety_limited bit."""
        return self.last_target_rules | self.last_command_rules
