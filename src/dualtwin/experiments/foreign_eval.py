"""`dualtwin eval foreign`: the discrepancy pipeline on a physical world with foreign objects, scored
against the world's ground truth.

Per frame: the simulated D415 sees the physical world (the robot moving); DT2 is synced to the robot's
measured joints and renders the same view; the DiscrepancyDetector turns the difference into point
clouds. Scored, per foreign object: mask IoU against the ground-truth segmentation, and the cloud's
centroid against the centroid of the object's visible surface (noise-free depth over its true mask; a
camera sees only the near side). Clusters on no foreign object are false positives. `fps` times a
received frame to its clouds (DT2's render included; the camera's own simulation excluded, since on
real hardware the camera does that part).

Known objects (`known = true`) are placed in DT2 as a perfect known-object detector would report them
(catalogued tools, `kind = ...`, through DT2's tool slots, `twin.tools`, at the scene's poses, which are
the physical world's), so this evaluates the foreign-object pipeline alone.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from dualtwin.camera.simulated import SimulatedD415, SimulatedD415Config
from dualtwin.errors import ConfigError
from dualtwin.link.chunks import split_point_cloud
from dualtwin.link.messages import encode
from dualtwin.perception.foreign import DiscrepancyConfig, DiscrepancyDetector
from dualtwin.perception.twin_view import detect_against_twin, place_known_objects
from dualtwin.robot.simulated import SimulatedUR3
from dualtwin.sim.variant import PhysicalVariant
from dualtwin.sim.world import PhysicalWorld
from dualtwin.twin.scene_config import SceneConfig
from dualtwin.twin.twin import DigitalTwin

MATCH_IOU = 0.1  # a detected cluster overlapping a true object less than this is a false positive


@dataclass(frozen=True, kw_only=True)
class ForeignEvalConfig:
    """How many frames, how the robot moves meanwhile, the seed of the camera noise."""

    frames: int = 100
    seed: int = 0
    robot_motion_rad: float = 0.15  # amplitude of the joint sweep the robot makes during the frames
    servo_s_per_frame: float = 1 / 30  # the robot moves this long between frames (a 30 fps camera)

    def __post_init__(self) -> None:
        if not 1 <= self.frames <= 100_000:
            raise ConfigError(f"frames must be in [1, 100000], got {self.frames}")


def _visible_surface_centroid(frame, depth, mask) -> np.ndarray | None:
    """Return the mean world point of the object's visible surface (noise-free depth over its mask)."""
    v, u = np.nonzero(mask & (depth > 0))
    if len(u) == 0:
        return None
    return frame.deproject(u, v, depth[v, u]).mean(axis=0)


def run_foreign_eval(
    scene: SceneConfig,
    config: ForeignEvalConfig | None = None,
    detector_config: DiscrepancyConfig | None = None,
    progress=None,
    physical: PhysicalVariant | None = None,
) -> dict:
    """Run the pipeline for config.frames frames and return the figures (the keys of `--json`).

    The physical world has the `physical` variant (a scene file's [physical]), seeded with config.seed.
    """
    config = config or ForeignEvalConfig()
    world = PhysicalWorld(scene, physical, seed=config.seed)
    robot = SimulatedUR3(world=world)
    robot.connect()
    camera = SimulatedD415(world, SimulatedD415Config(seed=config.seed))
    camera.connect()
    dt2 = DigitalTwin(scene, name="DT2")
    ignore = place_known_objects(dt2, scene)  # as a perfect known-object detector would report them
    detector = DiscrepancyDetector(detector_config or DiscrepancyConfig())
    foreign_geoms = {obj.geom_id: k for k, obj in enumerate(world.objects) if not obj.known}
    home = robot.read_joints().position_rad.copy()
    ious: dict[int, list[float]] = {k: [] for k in foreign_geoms.values()}
    centroid_errors, cloud_bytes, pipeline_s = [], [], []
    false_positives = 0
    for frame_index in range(config.frames):
        phase = 2 * np.pi * frame_index / max(config.frames, 1)
        target = home + config.robot_motion_rad * np.array(
            [np.sin(phase), 0.5 * np.sin(2 * phase), 0, 0, 0, 0]
        )
        robot.servo(target, config.servo_s_per_frame)
        frame = camera.read()
        t0 = time.perf_counter()
        joints = robot.read_joints()
        dt2.sync_joints(joints.position_rad, gripper=joints.gripper)
        found = detect_against_twin(detector, frame, dt2, ignore)
        pipeline_s.append(time.perf_counter() - t0)
        truth_view = camera.ground_truth_view()  # evaluation only
        clean_depth, true_seg = truth_view.depth_m, truth_view.segmentation
        matched = set()
        for obj in found:
            best_iou, best_geom = 0.0, None
            for geom in foreign_geoms:
                truth = true_seg == geom
                union = np.logical_or(truth, obj.mask).sum()
                iou = float(np.logical_and(truth, obj.mask).sum() / union) if union else 0.0
                if iou > best_iou:
                    best_iou, best_geom = iou, geom
            if best_geom is None or best_iou < MATCH_IOU:
                false_positives += 1
                continue
            matched.add(best_geom)
            ious[foreign_geoms[best_geom]].append(best_iou)
            surface = _visible_surface_centroid(frame, clean_depth, true_seg == best_geom)
            if surface is not None:
                centroid_errors.append(float(np.linalg.norm(obj.centroid_m - surface)))
            cloud_bytes.append(sum(len(encode(c)) for c in split_point_cloud(obj.points_m, cloud_id=1)))
        for geom, k in foreign_geoms.items():
            if geom not in matched and (true_seg == geom).sum() > 0:
                ious[k].append(0.0)  # visible but missed
        if progress is not None and (frame_index + 1) % 10 == 0:
            progress(
                f"frame {frame_index + 1}/{config.frames}: {len(found)} cluster(s), "
                f"{1000 * pipeline_s[-1]:.1f} ms"
            )
    camera.close()
    robot.close()
    dt2.close()
    per_object = [float(np.mean(v)) for v in ious.values() if v]
    return {
        "frames": config.frames,
        "foreign_objects": len(foreign_geoms),
        "mask_iou_mean": round(float(np.mean(per_object)), 4) if per_object else float("nan"),
        "mask_iou_min": round(float(np.min(per_object)), 4) if per_object else float("nan"),
        "centroid_error_mm_median": round(1000 * float(np.median(centroid_errors)), 3)
        if centroid_errors
        else float("nan"),
        "false_positive_clusters": false_positives,
        "fps": round(1.0 / float(np.median(pipeline_s)), 1),
        "cloud_bytes_per_update": round(float(np.mean(cloud_bytes)), 1) if cloud_bytes else 0.0,
    }
