"""DualTwin: robot teleoperation through a dual digital twin (the RoboTwin architecture)."""

import os

# MuJoCo picks its OpenGL backend when it is first imported: default to headless EGL before any
# submodule imports mujoco (MUJOCO_GL=osmesa or glfw still win when the user sets them).
os.environ.setdefault("MUJOCO_GL", "egl")

from dualtwin.errors import (  # noqa: E402
    ConfigError,
    DeviceError,
    DualTwinError,
    LinkError,
    SafetyViolation,
)
from dualtwin.spatial import Pose  # noqa: E402

__version__ = "0.1.0"

__all__ = [
    "ConfigError",
    "DeviceError",
    "DualTwinError",
    "LinkError",
    "Pose",
    "SafetyViolation",
    "__version__",
]
