"""Configuration of the simulated physical UR3: how its world differs from the twins; its servoj tuning."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dualtwin.errors import ConfigError
from dualtwin.robot.driver import ARM_DOF
from dualtwin.spatial import Pose, quat_from_euler_xyz
from dualtwin.twin.scene import WorldVariant
from dualtwin.twin.scene_config import SceneConfig
from dualtwin.twin.ur3 import UR3_JOINT_SPEED_RAD_S, UR3_LINK_MASS_KG, Ur3Params

# UR servoj ranges (UR script manual; shared/notes/hardware-facts.md).
LOOKAHEAD_RANGE_S = (0.03, 0.2)
GAIN_RANGE = (100.0, 2000.0)


def _invalid(name: str, allowed: str, value: object) -> ConfigError:
    return ConfigError(f"SimulatedUR3Config.{name} must be {allowed}, got {value!r}")


def _check_six(name: str, value: tuple[float, ...], low: float, high: float) -> None:
    if len(value) != ARM_DOF or not all(np.isfinite(v) and low <= v <= high for v in value):
        raise _invalid(name, f"{ARM_DOF} numbers in [{low:g}, {high:g}]", value)


def _check_range(name: str, value: float, low: float, high: float, unit: str, note: str = "") -> None:
    if not low <= value <= high:  # also rejects NaN
        raise _invalid(name, f"in [{low:g}, {high:g}]{unit}{note}", value)


@dataclass(frozen=True, kw_only=True)
class SimulatedUR3Config:
    """How the simulated physical UR3 differs from the twins, and how its servoj controller is tuned."""

    scene: SceneConfig = field(default_factory=SceneConfig)
    seed: int = 0
    mass_spread: float = 0.10  # each link mass × a seeded factor in [1 − s, 1 + s]
    joint_friction_nm: tuple[float, ...] = (0.8, 0.8, 0.5, 0.2, 0.2, 0.15)  # Coulomb, per joint
    actuator_lag_s: float = 0.004  # first-order lag of the joint drives
    base_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # in the nominal base frame
    base_offset_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # about the nominal base axes x, y, z
    servo_rate_hz: float = 500.0  # the controller's rate (e-Series); physics runs at scene.timestep_s
    lookahead_time_s: float = 0.05
    gain: float = 1600.0  # with lookahead 0.05 s: damping ratio 1
    joint_speed_limit_rad_s: tuple[float, ...] = UR3_JOINT_SPEED_RAD_S
    joint_accel_limit_rad_s2: tuple[float, ...] = (30.0, 30.0, 30.0, 60.0, 60.0, 60.0)
    encoder_resolution_rad: float = 0.0  # 0: no quantisation of read_joints()
    gravcomp_uses_true_masses: bool = False
    mark_force_threshold_n: float = 0.02  # pen–sheet contacts above this normal force leave a mark

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise _invalid("seed", "a non-negative integer", self.seed)
        if not 0.0 <= self.mass_spread < 0.5:
            raise _invalid("mass_spread", "in [0, 0.5)", self.mass_spread)
        _check_six("joint_friction_nm", self.joint_friction_nm, 0.0, 10.0)
        _check_range("actuator_lag_s", self.actuator_lag_s, 0.0, 0.05, " s")
        if len(self.base_offset_m) != 3 or not all(
            np.isfinite(v) and abs(v) <= 0.1 for v in self.base_offset_m
        ):
            raise _invalid("base_offset_m", "3 numbers within ±0.1 m", self.base_offset_m)
        rpy = self.base_offset_rpy_deg
        if len(rpy) != 3 or not all(np.isfinite(v) and abs(v) <= 10.0 for v in rpy):
            raise _invalid("base_offset_rpy_deg", "3 numbers within ±10°", rpy)
        _check_range("lookahead_time_s", self.lookahead_time_s, *LOOKAHEAD_RANGE_S, " s", " (UR servoj)")
        _check_range("gain", self.gain, *GAIN_RANGE, "", " (UR servoj)")
        physics_rate_hz = 1.0 / self.scene.timestep_s
        substeps = physics_rate_hz / self.servo_rate_hz if self.servo_rate_hz > 0 else 0.0
        if not (substeps >= 1.0 - 1e-9 and abs(substeps - round(substeps)) < 1e-6):
            raise _invalid(
                "servo_rate_hz",
                f"positive and divide the physics rate {physics_rate_hz:g} Hz (e.g. 500 or 125 at 1 kHz)",
                self.servo_rate_hz,
            )
        speeds = self.joint_speed_limit_rad_s
        if len(speeds) != ARM_DOF or not all(
            0 < v <= r for v, r in zip(speeds, UR3_JOINT_SPEED_RAD_S, strict=False)
        ):
            rated = tuple(round(r, 3) for r in UR3_JOINT_SPEED_RAD_S)
            raise _invalid(
                "joint_speed_limit_rad_s",
                f"{ARM_DOF} positive numbers within the UR3 ratings {rated}",
                speeds,
            )
        _check_six("joint_accel_limit_rad_s2", self.joint_accel_limit_rad_s2, 0.1, 200.0)
        _check_range("encoder_resolution_rad", self.encoder_resolution_rad, 0.0, 0.01, " rad")
        if not 0.0 < self.mark_force_threshold_n <= 10.0:
            raise _invalid("mark_force_threshold_n", "in (0, 10] N", self.mark_force_threshold_n)

    def link_mass_factors(self) -> np.ndarray:
        """Return the seeded per-link mass factors, each in [1 − mass_spread, 1 + mass_spread]."""
        rng = np.random.default_rng(self.seed)
        return rng.uniform(1.0 - self.mass_spread, 1.0 + self.mass_spread, ARM_DOF)

    def world_variant(self) -> WorldVariant:
        """Return how this robot's world differs from the nominal twin (masses, friction, base offset)."""
        masses = tuple(float(m) for m in np.array(UR3_LINK_MASS_KG) * self.link_mass_factors())
        params = Ur3Params(link_mass_kg=masses, joint_friction_nm=tuple(self.joint_friction_nm))
        if not any(self.base_offset_m) and not any(self.base_offset_rpy_deg):
            return WorldVariant(robot_params=params, with_scene_objects=True)
        nominal = self.nominal_base_pose()
        rotation = quat_from_euler_xyz(np.radians(self.base_offset_rpy_deg))
        delta = Pose(np.array(self.base_offset_m, float), rotation)
        # build_scene applies the offset in the world frame (real = offset ∘ nominal); ours is expressed in
        # the nominal base frame, the frame a calibration reports (real = nominal ∘ delta).
        return WorldVariant(
            robot_params=params,
            base_offset=nominal.compose(delta).compose(nominal.inverse()),
            with_scene_objects=True,
        )

    def nominal_base_pose(self) -> Pose:
        """Return where the twins believe the robot base is, in the world frame."""
        mount = self.scene.robot
        yaw = quat_from_euler_xyz(np.radians([0.0, 0.0, mount.base_yaw_deg]))
        return Pose(np.array(mount.base_pos_m, float), yaw)
