"""The stylus a run uses, chosen by name (`--device`): the scripted spiral operator, a Touch, a replay, or
the browser console's gizmo."""

from __future__ import annotations

import functools
from collections.abc import Callable

from dualtwin.errors import ConfigError
from dualtwin.experiments.spiral_trace import PRESS_DEPTH_M
from dualtwin.haptics.console_stylus import DEFAULT_HEARTBEAT_TIMEOUT_S
from dualtwin.haptics.replay import ReplayStylus, make_replay_stylus
from dualtwin.haptics.virtual import ScriptedStylus, ScriptedStylusConfig, make_scripted_stylus
from dualtwin.sides.operator import OperatorConfig
from dualtwin.twin.scene import SHEET_THICKNESS_M

STYLUS_HOME_M = (0.0, 0.0, 0.045)  # in the Touch's workspace (±60 mm high): room to go down 100 mm


def spiral_stylus_config(
    operator: OperatorConfig, speed_m_s: float, hold_s: float = 1.0
) -> ScriptedStylusConfig:
    """Return the scripted operator: from the stylus home, down onto the paper, then along the spiral.

    The stylus home maps onto DT1's tool home (the pen 10 cm above the sheet centre), so the pen reaches
    the paper when the stylus has come down by (home height − paper height) × scaling ratio.
    """
    from dualtwin.motion.mapping import resolve_scaling
    from dualtwin.twin.twin import DigitalTwin

    ratio = resolve_scaling(operator.scaling)
    with DigitalTwin(operator.scene) as twin:
        tool_home_z = twin.tool_tip_pose().position[2]
    paper_z = SHEET_THICKNESS_M - PRESS_DEPTH_M
    centre = operator.scene.sheet.centre_m
    return ScriptedStylusConfig(
        spiral=operator.scene.sheet.spiral,
        speed_m_s=speed_m_s * ratio,
        centre_xy_m=(STYLUS_HOME_M[0] + ratio * centre[0], STYLUS_HOME_M[1] + ratio * centre[1]),
        trace_z_m=STYLUS_HOME_M[2] - ratio * (tool_home_z - paper_z),
        lift_m=0.01 * ratio,
        home_m=STYLUS_HOME_M,
        hold_s=hold_s,
    )


DEVICE_CHOICES = "spiral, touch, replay:FILE or console"


def stylus_device(
    spec: str,
    operator: OperatorConfig,
    speed_m_s: float,
    console_input_name: str | None = None,
    console_heartbeat_timeout_s: float = DEFAULT_HEARTBEAT_TIMEOUT_S,
) -> tuple[Callable, float | None]:
    """Return (a picklable device factory, its natural duration in s or None) for --device SPEC.

    `spiral`: the scripted operator tracing the sheet's spiral; `touch`: a Geomagic Touch (extra `touch`
    and the OpenHaptics SDK); `replay:FILE`: a recorded stylus stream (`--record-stylus` writes one);
    `console`: the browser console's draggable gizmo, read from its input channel `console_input_name`
    (the console session's), with no end of its own.
    """
    if spec == "spiral":
        config = spiral_stylus_config(operator, speed_m_s)
        return functools.partial(make_scripted_stylus, config), ScriptedStylus(config).duration_s + 1.0
    if spec == "touch":
        from dualtwin.haptics.touch import TouchDeviceConfig, check_openhaptics_sdk, make_touch_device

        check_openhaptics_sdk()  # fail here, with what to install, not in the device process
        return functools.partial(make_touch_device, TouchDeviceConfig()), None
    if spec.startswith("replay:") and len(spec) > len("replay:"):
        path = spec[len("replay:") :]
        return functools.partial(make_replay_stylus, path), ReplayStylus(path).duration_s + 1.0
    if spec == "console":
        if console_input_name is None:
            raise ConfigError("--device console needs the console: drop --no-console")
        from dualtwin.haptics.console_stylus import ConsoleStylusConfig, make_console_stylus

        return functools.partial(
            make_console_stylus,
            ConsoleStylusConfig(
                channel_name=console_input_name, heartbeat_timeout_s=console_heartbeat_timeout_s
            ),
        ), None
    raise ConfigError(f"--device must be {DEVICE_CHOICES}, got {spec!r}")
