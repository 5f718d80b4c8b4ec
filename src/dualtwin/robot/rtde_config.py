"""Configuration of RtdeUR (robot/rtde.py): how to reach and drive a real UR, and the figures behind the
defaults (UR's servoj ranges, the controllers' rates, the pen's TCP and payload from the twin's model).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Literal

from dualtwin.errors import ConfigError, DeviceError
from dualtwin.robot.driver import ARM_DOF, GRIPPER_MAX, validate_gripper_command
from dualtwin.robot.robotiq import RobotiqSocketConfig
from dualtwin.twin.gripper import GRIPPER_MASS_KG, PEN_MASS_KG, PEN_TIP_M
from dualtwin.twin.ur3 import UR3_JOINT_SPEED_RAD_S

# UR servoj ranges (URScript manual; shared/notes/hardware-facts.md), as ur_rtde checks them.
LOOKAHEAD_RANGE_S = (0.03, 0.2)
GAIN_RANGE = (100.0, 2000.0)
E_SERIES_RATE_HZ = 500.0
CB3_RATE_HZ = 125.0
# The pen tip in the flange (tool0) frame: on the tool axis, PEN_TIP_M out (twin/gripper.py); the pen axis
# is the flange's z, so no rotation.
PEN_TCP_OFFSET = (0.0, 0.0, PEN_TIP_M, 0.0, 0.0, 0.0)
# The 2F-85 and its pen: their mass (twin/gripper.py), and their centre of mass in the flange frame, which
# the twin's model puts on the tool axis 73.4 mm out (tests/robot/test_rtde.py checks both against it).
PEN_PAYLOAD_KG = GRIPPER_MASS_KG + PEN_MASS_KG
PEN_PAYLOAD_COG_M = (0.0, 0.0, 0.0734)


def _invalid(name: str, allowed: str, value: object) -> ConfigError:
    return ConfigError(f"RtdeURConfig.{name} must be {allowed}, got {value!r}")


def _check_range(name: str, value: float, low: float, high: float, unit: str, note: str = "") -> None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not low <= value <= high:
        raise _invalid(name, f"a number in [{low:g}, {high:g}]{unit}{note}", value)


@dataclass(frozen=True, kw_only=True)
class RtdeURConfig:
    """How to reach and drive a real UR: its address, the servoj tuning, the watchdog, tool and gripper."""

    host: str
    # None: the controller's own rate (500 Hz e-Series, 125 Hz CB3), which is what the arm is served at.
    servo_rate_hz: float | None = None
    # The simulated UR3's tuning (robot/simulated_config.py: damping ratio 1), so the twins' figures hold.
    lookahead_time_s: float = 0.05
    gain: float = 1600.0
    # 10 Hz: no input update for 0.1 s stops the program, as the simulated UR3's watchdog_s does.
    watchdog_min_frequency_hz: float = 10.0
    stop_deceleration_m_s2: float = 10.0  # servoStop's tool deceleration (ur_rtde's default)
    joint_speed_limit_rad_s: tuple[float, ...] = UR3_JOINT_SPEED_RAD_S  # scaled by the speed scaling
    tcp_offset: tuple[float, ...] = PEN_TCP_OFFSET  # x, y, z (m), rotation vector (rad) in the flange frame
    payload_kg: float = PEN_PAYLOAD_KG
    payload_cog_m: tuple[float, ...] = PEN_PAYLOAD_COG_M
    gripper: Literal["robotiq", "none"] = "robotiq"
    gripper_speed: int = 255
    gripper_force: int = 100
    # Held while the gripper is "none": the position the twins are given (a pen held in closed jaws).
    fixed_gripper: float = GRIPPER_MAX
    realtime_priority: int | None = 80  # SCHED_FIFO for the servo thread where granted; None: do not ask

    def __post_init__(self) -> None:
        if not isinstance(self.host, str) or not self.host.strip():
            raise _invalid("host", "the robot's address (a host name or IP)", self.host)
        if self.servo_rate_hz is not None and self.servo_rate_hz not in (CB3_RATE_HZ, E_SERIES_RATE_HZ):
            raise _invalid(
                "servo_rate_hz", "None (the controller's), 125 (CB3) or 500 (e-Series)", self.servo_rate_hz
            )
        _check_range("lookahead_time_s", self.lookahead_time_s, *LOOKAHEAD_RANGE_S, " s", " (UR servoj)")
        _check_range("gain", self.gain, *GAIN_RANGE, "", " (UR servoj)")
        _check_range("watchdog_min_frequency_hz", self.watchdog_min_frequency_hz, 1.0, 125.0, " Hz")
        _check_range("stop_deceleration_m_s2", self.stop_deceleration_m_s2, 0.5, 40.0, " m/s²")
        speeds = self.joint_speed_limit_rad_s
        if len(speeds) != ARM_DOF or not all(
            math.isfinite(v) and 0 < v <= r for v, r in zip(speeds, UR3_JOINT_SPEED_RAD_S, strict=False)
        ):
            rated = tuple(round(r, 3) for r in UR3_JOINT_SPEED_RAD_S)
            raise _invalid("joint_speed_limit_rad_s", f"{ARM_DOF} positive numbers within {rated}", speeds)
        tcp = self.tcp_offset
        if len(tcp) != 6 or not all(math.isfinite(v) for v in tcp) or max(abs(v) for v in tcp[:3]) > 0.5:
            raise _invalid("tcp_offset", "6 finite numbers (x, y, z within 0.5 m; a rotation vector)", tcp)
        _check_range("payload_kg", self.payload_kg, 0.0, 3.0, " kg", " (the UR3's payload)")
        cog = self.payload_cog_m
        if len(cog) != 3 or not all(math.isfinite(v) and abs(v) <= 0.5 for v in cog):
            raise _invalid("payload_cog_m", "3 numbers within 0.5 m of the flange", cog)
        if self.gripper not in ("robotiq", "none"):
            raise _invalid("gripper", "'robotiq' (its URCap's socket) or 'none'", self.gripper)
        validate_gripper_command(self.fixed_gripper)
        if self.realtime_priority is not None:
            _check_range("realtime_priority", self.realtime_priority, 1, 99, "", " (SCHED_FIFO), or None")
        for name in ("gripper_speed", "gripper_force"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= 255:
                raise _invalid(name, "an integer in [0, 255] (Robotiq's scale)", value)

    def gripper_config(self) -> RobotiqSocketConfig:
        """The Robotiq socket's config for this robot."""
        return RobotiqSocketConfig(host=self.host, speed=self.gripper_speed, force=self.gripper_force)


def controller_rate_hz(polyscope_version: str) -> float:
    """Return the controller's servo rate from its PolyScope version: 500 Hz for 5.x, 125 Hz for 3.x."""
    match = re.search(r"(\d+)\.(\d+)", polyscope_version)
    if match is None:
        raise DeviceError(f"the UR dashboard server gave no PolyScope version: {polyscope_version!r}")
    return E_SERIES_RATE_HZ if int(match.group(1)) >= 5 else CB3_RATE_HZ
