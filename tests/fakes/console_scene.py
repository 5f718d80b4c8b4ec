"""`scene_snapshot`: a SceneSnapshot as loop 1 would publish it, with any field overridden (console tests)."""

import numpy as np

from dualtwin.sides.console_feed import SceneSnapshot
from dualtwin.twin.scene import build_scene


def home_qpos(scene_config=None) -> np.ndarray:
    """Return DT1's qpos at the model's home keyframe."""
    model = build_scene(scene_config)
    return model.key("home").qpos.copy()


def scene_snapshot(**overrides) -> SceneSnapshot:
    """Return a snapshot of DT1 at home, the robot there too (fresh state), every readout plausible."""
    qpos = overrides.pop("dt1_qpos", None)
    if qpos is None:
        qpos = home_qpos()
    values = dict(
        wall_time_s=1.0,
        dt1_qpos=qpos,
        target_m=(0.0, 0.0, 0.1),
        dt1_tip_m=(0.0, 0.0, 0.1),
        robot_joints_rad=qpos[:6],
        robot_gripper=0,
        robot_state_age_s=0.002,
        robot_tip_m=(0.0, 0.0, 0.1),
        rtt_ms=12.5,
        downlink_loss=0.01,
        uplink_bytes_per_s=1090.0,
        downlink_bytes_per_s=25_000.0,
        video_bytes_per_s=0.0,
        loop_missed_ticks=0,
        remote_holding=False,
        hold_reason="",
        remote_fault=False,
        safety_interventions=0,
        drift_mm=0.4,
        drift_alerting=False,
        events=0,
        scaling_preset="normal",
        ratio=1.0,
        clutch=False,
        gripper=0,
        deadman_held=True,
        stopped=False,
        ticks=1000,
    )
    values.update(overrides)
    return SceneSnapshot(**values)
