"""Haptics: the HapticDevice protocol, the shared-memory channel and 1 kHz device loop, virtual styluses.

Vendor backends (the Geomagic Touch through pyOpenHaptics) import their SDK lazily in their own module,
so importing this package needs none of them.
"""

from dualtwin.haptics.device import (
    BUTTON_CLUTCH,
    BUTTON_GRIPPER,
    GEOMAGIC_TOUCH_LIMITS,
    OPENHAPTICS_TO_STYLUS,
    HapticDevice,
    HapticLimits,
    HapticState,
)
from dualtwin.haptics.device_loop import DeviceLoopConfig, DeviceProcess, run_device_loop
from dualtwin.haptics.shm import ChannelCounters, DeviceLoopStats, HapticChannel
from dualtwin.haptics.virtual import ScriptedStylus, ScriptedStylusConfig, make_scripted_stylus, scripted_path

__all__ = [
    "BUTTON_CLUTCH",
    "BUTTON_GRIPPER",
    "GEOMAGIC_TOUCH_LIMITS",
    "OPENHAPTICS_TO_STYLUS",
    "ChannelCounters",
    "DeviceLoopConfig",
    "DeviceLoopStats",
    "DeviceProcess",
    "HapticChannel",
    "HapticDevice",
    "HapticLimits",
    "HapticState",
    "ScriptedStylus",
    "ScriptedStylusConfig",
    "make_scripted_stylus",
    "run_device_loop",
    "scripted_path",
]
