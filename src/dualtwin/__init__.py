"""DualTwin: robot teleoperation through a dual digital twin (the RoboTwin architecture)."""

from dualtwin.errors import ConfigError, DeviceError, DualTwinError, LinkError, SafetyViolation
from dualtwin.spatial import Pose

__version__ = "0.1.0"

__all__ = ["ConfigError", "DeviceError", "DualTwinError", "LinkError", "Pose", "SafetyViolation", "__version__"]
