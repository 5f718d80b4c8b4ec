"""RGB-D cameras: the RgbdSource protocol and RgbdFrame, the simulated D415 and the RealSense D415.

`SimulatedD415` (default) renders the simulated physical world with D415-like noise; `RealSenseD415`
reads a real D415 or a recording of one through pyrealsense2 (the `realsense` extra, imported lazily).
`VideoFeedbackConfig` and `encode_jpeg` make the video-feedback baseline's JPEG frames. A scene's D415s
(one or more, `kind = "d415"`) become configs of either through camera/scene_cameras.py.
"""

import importlib

# What each name is imported from, on first use (PEP 562): importing one of the package's modules (the
# video feedback's config, say) must not import the renderer, OpenGL and their kernels with it.
_WHERE = {
    "RealSenseD415": "realsense",
    "RealSenseD415Config": "realsense",
    "d415_camera_names": "scene_cameras",
    "realsense_d415_configs": "scene_cameras",
    "simulated_d415_configs": "scene_cameras",
    "GroundTruthView": "simulated",
    "SimulatedD415": "simulated",
    "SimulatedD415Config": "simulated",
    "EndOfStream": "source",
    "RgbdFrame": "source",
    "RgbdSource": "source",
    "default_d415_pose": "source",
    "deproject_pixels": "source",
    "optical_pose_from_camera_config": "source",
    "optical_pose_from_mujoco_camera": "source",
    "project_points": "source",
    "VideoFeedbackConfig": "video_feedback",
    "decode_jpeg": "video_feedback",
    "encode_jpeg": "video_feedback",
}


def __getattr__(name: str):
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
    globals()[name] = value
    return value


__all__ = sorted(_WHERE)  # the names __getattr__ resolves
