"""The leaf RMPs of RMPflow: each returns a desired acceleration a and a metric M (Lula's forms).

Formulas are in shared/notes/rmpflow.md §2. The leaves are numba-compiled so the tree kernel
(`rmp_pullback.py`) can call them per pair without Python overhead. Compiled code cannot read a config
object cheaply, so each leaf takes its gains as a float array; the `*_gains(config)` function beside each
leaf builds that array and is the one place its order is written down.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

if TYPE_CHECKING:
    from dualtwin.motion.rmpflow_config import RmpFlowConfig


@njit(cache=True, nogil=True)
def sigmoid(z: float) -> float:
    """Return the logistic function 1/(1+exp(−z)), overflow-safe."""
    return 0.5 * (1.0 + math.tanh(0.5 * z))


def target_gains(c: RmpFlowConfig) -> np.ndarray:
    """Return the gains of `target_leaf`."""
    return np.array([
        c.target_accel_p_gain_m_s2, c.target_accel_d_gain_per_s, c.target_accel_norm_eps_m,
        c.target_metric_alpha_length_scale_m, c.target_min_metric_alpha, c.target_max_metric_scalar,
        c.target_min_metric_scalar, c.target_proximity_metric_boost_scalar,
        c.target_proximity_metric_boost_length_scale_m,
    ])  # fmt: skip


@njit(cache=True, nogil=True)
def target_leaf(
    error_m: np.ndarray, velocity_rel_m_s: np.ndarray, gains: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Return (a, M) of the position target for error x₀ − x and velocity ẋ − ẋ₀ (Lula's form)."""
    kp, kd, eps, alpha_length, alpha_min = gains[0], gains[1], gains[2], gains[3], gains[4]
    mu_max, mu_min, boost_scalar, boost_length = gains[5], gains[6], gains[7], gains[8]
    d2 = error_m[0] * error_m[0] + error_m[1] * error_m[1] + error_m[2] * error_m[2]
    d = math.sqrt(d2)
    a = (kp / (d + eps)) * error_m - kd * velocity_rel_m_s
    alpha = (1.0 - alpha_min) * math.exp(-d2 / (2 * alpha_length**2)) + alpha_min
    beta = math.exp(-d2 / (2 * boost_length**2))
    boost = beta * boost_scalar + 1.0 - beta
    # Far away only the direction to the goal is weighted; at the goal (n undefined) the metric is isotropic.
    along = boost * (1.0 - alpha) * mu_min / d2 if d2 > 1e-18 else 0.0
    metric = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            metric[i, j] = error_m[i] * (along * error_m[j])
        metric[i, i] += boost * alpha * mu_max
    return a, metric


def axis_gains(c: RmpFlowConfig) -> np.ndarray:
    """Return the gains of `axis_leaf`."""
    return np.array(
        [
            c.axis_accel_p_gain_per_s2,
            c.axis_accel_d_gain_per_s,
            c.axis_metric_scalar,
            c.axis_proximity_metric_boost_scalar,
            c.axis_proximity_metric_boost_length_scale_m,
        ]
    )


@njit(cache=True, nogil=True)
def axis_leaf(
    axis: np.ndarray,
    axis_rate: np.ndarray,
    axis_target: np.ndarray,
    target_distance_m: float,
    gains: np.ndarray,
) -> tuple[np.ndarray, float]:
    """Return (a, scalar metric μ·boost) of the pen-axis target; M = scalar·I."""
    kp, kd, mu, boost_scalar, boost_length = gains[0], gains[1], gains[2], gains[3], gains[4]
    a = kp * (axis_target - axis) - kd * axis_rate
    beta = math.exp(-(target_distance_m**2) / (2 * boost_length**2))
    return a, mu * (beta * boost_scalar + 1.0 - beta)


def damping_gains(c: RmpFlowConfig) -> np.ndarray:
    """Return the gains of `damping_leaf`."""
    return np.array([c.damping_accel_d_gain_per_m, c.damping_metric_scalar_s_per_m, c.damping_inertia])


@njit(cache=True, nogil=True)
def damping_leaf(velocity_rel_m_s: np.ndarray, gains: np.ndarray) -> tuple[np.ndarray, float]:
    """Return (f = M·a, scalar metric) of the damping a = −k_d‖v‖v, M = (μ‖v‖ + m)·I; m has a = 0."""
    kd, mu, inertia = gains[0], gains[1], gains[2]
    v = velocity_rel_m_s
    speed = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    metric = mu * speed
    return -(metric * kd * speed) * v, metric + inertia


def collision_gains(c: RmpFlowConfig) -> np.ndarray:
    """Return the gains of `collision_leaf`, the clearance first."""
    return np.array([
        c.clearance_m, c.collision_damping_gain_per_s, c.collision_damping_std_dev_m,
        c.collision_damping_robustness_eps, c.collision_damping_velocity_gate_length_scale_m_s,
        c.collision_repulsion_gain_m_s2, c.collision_repulsion_std_dev_m,
        c.collision_metric_modulation_radius_m, c.collision_metric_scalar,
        c.collision_metric_exploder_std_dev_m, c.collision_metric_exploder_eps, c.collision_metric_max,
    ])  # fmt: skip


@njit(cache=True, nogil=True)
def collision_leaf(distance_m: float, rate_m_s: float, gains: np.ndarray) -> tuple[float, float]:
    """Return (a, m) of one 1-D collision leaf, distance measured from the clearance (Lula)."""
    clearance, kd, damping_length, damping_eps, gate_length = gains[0], gains[1], gains[2], gains[3], gains[4]
    kp, repulsion_length, radius, mu = gains[5], gains[6], gains[7], gains[8]
    metric_length, metric_eps, metric_max = gains[9], gains[10], gains[11]
    x = max(distance_m - clearance, 0.0)
    # 1 − σ(ẋ/v) = (1 − tanh(ẋ/2v))/2: ≈1 approaching, ≈0 receding.
    gate = 0.5 - 0.5 * math.tanh(rate_m_s * (0.5 / gate_length))
    damping = (kd * gate * rate_m_s) / (x * (1.0 / damping_length) + damping_eps)
    a = kp * math.exp(x * (-1.0 / repulsion_length)) - damping
    g = max(1.0 - x * (1.0 / radius), 0.0)
    m = (gate * g * g * mu) / (x * (1.0 / metric_length) + metric_eps)
    return a, min(m, metric_max)


def joint_limit_gains(c: RmpFlowConfig) -> np.ndarray:
    """Return the gains of `joint_limit_leaf`."""
    return np.array([
        c.joint_limit_accel_potential_gain, c.joint_limit_accel_potential_exploder_length_scale,
        c.joint_limit_accel_potential_exploder_eps, c.joint_limit_accel_damper_gain_per_s,
        c.joint_limit_metric_velocity_gate_length_scale, c.joint_limit_metric_scalar,
        c.joint_limit_metric_length_scale, c.joint_limit_metric_exploder_eps,
    ])  # fmt: skip


@njit(cache=True, nogil=True)
def joint_limit_leaf(x: float, xd: float, gains: np.ndarray) -> tuple[float, float]:
    """Return (a, m) of a 1-D joint-limit leaf at normalised distance x to the limit, rate ẋ (Lula)."""
    kp, potential_length, potential_eps, kd = gains[0], gains[1], gains[2], gains[3]
    gate_length, mu, metric_length, metric_eps = gains[4], gains[5], gains[6], gains[7]
    x = max(x, 0.0)
    a = kp / ((x / potential_length) ** 2 + potential_eps) - kd * xd
    m = (1.0 - sigmoid(xd / gate_length)) * mu / (x / metric_length + metric_eps)
    return a, m


def velocity_cap_gains(c: RmpFlowConfig) -> np.ndarray:
    """Return the gains of `velocity_cap_leaf`."""
    return np.array(
        [
            c.joint_velocity_damping_region_rad_s,
            c.joint_velocity_cap_damping_gain_per_s,
            c.joint_velocity_cap_metric_weight,
        ]
    )


@njit(cache=True, nogil=True)
def velocity_cap_leaf(qd: float, cap_rad_s: float, gains: np.ndarray) -> tuple[float, float]:
    """Return (a, m) of one joint's velocity cap: zero unless within v_r of the cap (Lula)."""
    region, kd, mu = gains[0], gains[1], gains[2]
    excess = abs(qd) - cap_rad_s + region
    if excess <= 0.0:
        return 0.0, 0.0
    ratio = min(excess / region, 0.99)  # 0.99: the metric stays finite
    return -kd * np.sign(qd) * excess, mu / (1.0 - ratio * ratio)


def cspace_gains(c: RmpFlowConfig) -> np.ndarray:
    """Return the gains of `cspace_leaf`, then its metric μ and inertia m (M = (μ + m)·I, f = μ·a)."""
    return np.array(
        [
            c.cspace_robust_position_term_thresh_rad,
            c.cspace_position_gain_per_s2,
            c.cspace_damping_gain_per_s,
            c.cspace_metric_scalar,
            c.cspace_inertia,
        ]
    )


@njit(cache=True, nogil=True)
def cspace_leaf(q: np.ndarray, qd: np.ndarray, q_target: np.ndarray, gains: np.ndarray) -> np.ndarray:
    """Return the posture-target acceleration k_p·r(q₀ − q) − k_d·q̇, ‖r(p)‖ capped at θ."""
    thresh, kp, kd = gains[0], gains[1], gains[2]
    p = q_target - q
    norm = math.sqrt(np.sum(p * p))
    if norm > thresh:
        p = p * (thresh / norm)
    return kp * p - kd * qd
