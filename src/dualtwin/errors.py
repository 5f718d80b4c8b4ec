"""The exceptions DualTwin raises: one base class and a few kinds a caller may want to catch."""


class DualTwinError(Exception):
    """Base class of every error DualTwin raises on purpose."""


class ConfigError(DualTwinError, ValueError):
    """A configuration value is invalid; the message names the field, the value and what is allowed."""


class LinkError(DualTwinError):
    """A network message could not be decoded or the link is broken."""


class DeviceError(DualTwinError):
    """A device (haptic stylus, robot, camera, renderer) is missing or failed; the message says what to do."""


class SafetyViolation(DualTwinError):
    """A command was refused because it would break a safety limit."""
