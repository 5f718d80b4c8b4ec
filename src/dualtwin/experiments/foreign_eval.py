"""`dualtwin eval foreign`: the discrepancy pipeline on a physical world with foreign objects, scored
against the world's ground truth.

Per frame: the simulated D415 sees the physical world (the robot moving); DT2 is synced to the robot's
measured joints and renders the same view; the DiscrepancyDetector turns the difference into point
clouds. Scored, per foreign object: mask IoU against the ground-truth segmentation, and the cloud's
centroid against the centroid of the object's visible surface (noise-free depth over its true mask; a
camera sees only the near side). Clusters on no foreign object are false positives. `fps` times a
received frame to its clouds (DT2's render included; the camera's own simulation excluded, since on
real hardware the camera does that part); `cpu_ms_per_frame` the process's CPU time over the same span
(median; every thread's, the renderer's included), which a loaded machine inflates far less than the
wall time.

With several cameras (`cameras`: by default every D415 of the scene, `kind = "d415"`), each camera is
compared with DT2's render from its own pose and scored against its own ground truth as above (the
IoU, centroid and false-positive figures pool the cameras), and their clouds are fused, one per object
(perception/fusion.py). The fused clouds are scored against the objects' true surfaces
(experiments/foreign_surface.py): the coverage of what either camera sees, and the points off the
surface. `fps` then times all the cameras' frames of one moment to the fused clouds; `camera_fps` each
camera's own share (DT2's render and its detector). The threads are FramePipeline's: every camera but the
first renders and detects in a thread of its own (perception/camera_workers.py: DT2's renderers of its
own), the first in this one, with DT2's window pass and its colour SSIM in threads of their own
(perception/twin_view.py, foreign.py); the figures are those of one thread, `parallel=False`, key by key
(tested).

Also per frame: the self-mask's widening each camera measured (perception/self_mask.py: the error
between DT2's silhouette and the camera, in px and mm), frames with a blind spot (something nearer than
the camera's minimum range), and the obstacles RMPflow would get (perception/obstacle_memory.py): of the
frames in which an object that had been seen is hidden from every camera (below the detector's minimum
area), the share in which an obstacle still lies on it.

Known objects (`known = true`) are placed in DT2 as a perfect known-object detector would report them
(catalogued tools, `kind = ...`, through DT2's tool slots, `twin.tools`, at the scene's poses, which are
the physical world's), so this evaluates the foreign-object pipeline alone.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from dualtwin.camera.scene_cameras import perception_camera_names, simulated_d415_configs
from dualtwin.camera.simulated import SimulatedD415
from dualtwin.errors import ConfigError
from dualtwin.experiments.foreign_surface import SurfaceTally, geom_surface_distance_m, score_fused_frame
from dualtwin.link.chunks import split_point_cloud
from dualtwin.link.messages import encode
from dualtwin.perception.camera_workers import CameraWorkers, WindowPassThread
from dualtwin.perception.foreign import DiscrepancyConfig, DiscrepancyDetector
from dualtwin.perception.fusion import CloudFusion, FusionConfig
from dualtwin.perception.obstacle_memory import ObstacleMemory
from dualtwin.perception.twin_view import (
    detect_in_view,
    match_frame_intrinsics,
    place_known_objects,
    render_twin_view,
)
from dualtwin.robot.simulated import SimulatedUR3
from dualtwin.sim.variant import PhysicalVariant
from dualtwin.sim.world import PhysicalWorld
from dualtwin.twin.scene_config import SceneConfig
from dualtwin.twin.twin import DigitalTwin

MATCH_IOU = 0.1  # a detected cluster overlapping a true object less than this is a false positive


@dataclass(frozen=True, kw_only=True)
class ForeignEvalConfig:
    """How many frames, how the robot moves meanwhile, the seed of the camera noise, which cameras."""

    frames: int = 100
    seed: int = 0
    robot_motion_rad: float = 0.15  # amplitude of the joint sweep the robot makes during the frames
    servo_s_per_frame: float = 1 / 30  # the robot moves this long between frames (a 30 fps camera)
    cameras: tuple[str, ...] | None = None  # scene D415s to use; None: all of them
    parallel: bool = True  # threads: each other camera's render and detector, the first's helpers

    def __post_init__(self) -> None:
        if not 1 <= self.frames <= 100_000:
            raise ConfigError(f"frames must be in [1, 100000], got {self.frames}")
        if self.cameras is not None and not self.cameras:
            raise ConfigError("cameras must name at least one D415 of the scene, or be None (all of them)")


def _visible_surface_centroid(frame, depth, mask) -> np.ndarray | None:
    """Return the mean world point of the object's visible surface (noise-free depth over its mask)."""
    v, u = np.nonzero(mask & (depth > 0))
    if len(u) == 0:
        return None
    return frame.deproject(u, v, depth[v, u]).mean(axis=0)


def _median_fps(samples_s: list[float]) -> float:
    return round(1.0 / float(np.median(samples_s)), 1)


def _rounded(value: float, digits: int = 4) -> float:
    return round(float(value), digits) if np.isfinite(value) else float("nan")


def run_foreign_eval(
    scene: SceneConfig,
    config: ForeignEvalConfig | None = None,
    detector_config: DiscrepancyConfig | None = None,
    progress=None,
    physical: PhysicalVariant | None = None,
    fusion_config: FusionConfig | None = None,
) -> dict:
    """Run the pipeline for config.frames frames and return the figures (the keys of `--json`).

    The physical world has the `physical` variant (a scene file's [physical]), seeded with config.seed.
    """
    config = config or ForeignEvalConfig()
    names = perception_camera_names(scene, config.cameras)
    world = PhysicalWorld(scene, physical, seed=config.seed)
    robot = SimulatedUR3(world=world)
    robot.connect()
    cameras = {c.camera: SimulatedD415(world, c) for c in simulated_d415_configs(scene, config.seed, names)}
    for camera in cameras.values():
        camera.connect()
    dt2 = DigitalTwin(scene, name="DT2")
    ignore = place_known_objects(dt2, scene)  # as a perfect known-object detector would report them
    detector_config = detector_config or DiscrepancyConfig()
    # As FramePipeline runs them: the first camera in this thread, DT2's window pass and its colour SSIM
    # in threads of their own beside it; every other camera in a thread of its own (camera_workers.py).
    first, others = names[0], names[1:]
    detectors = {
        name: DiscrepancyDetector(detector_config, parallel=config.parallel and name == first)
        for name in names
    }
    fusion = CloudFusion(fusion_config)
    workers = CameraWorkers(dt2, others, "foreign-eval") if config.parallel and others else None
    window_thread = WindowPassThread(dt2, "foreign-window") if config.parallel else None
    foreign_geoms = {obj.geom_id: k for k, obj in enumerate(world.objects) if not obj.known}
    home = robot.read_joints().position_rad.copy()
    ious: dict[int, list[float]] = {k: [] for k in foreign_geoms.values()}
    centroid_errors, cloud_bytes, pipeline_s, pipeline_cpu_s = [], [], [], []
    camera_s: dict[str, list[float]] = {name: [] for name in names}
    tallies = {geom: SurfaceTally() for geom in foreign_geoms}
    false_positives = fused_false_positives = 0
    memory = ObstacleMemory()
    widening_px, residual_mm, blind_spot_frames = [], [], 0
    seen_before: set[int] = set()
    hidden_frames = hidden_kept_frames = 0
    object_centroid_errors: dict[int, list[float]] = {k: [] for k in foreign_geoms.values()}

    def camera_share(name, frame, renderers=None):
        started = time.perf_counter()
        view = render_twin_view(
            detectors[name], frame, dt2, name, renderers, window_thread if renderers is None else None
        )
        found = detect_in_view(detectors[name], frame, view, ignore)
        return found, time.perf_counter() - started

    for frame_index in range(config.frames):
        phase = 2 * np.pi * frame_index / max(config.frames, 1)
        target = home + config.robot_motion_rad * np.array(
            [np.sin(phase), 0.5 * np.sin(2 * phase), 0, 0, 0, 0]
        )
        robot.servo(target, config.servo_s_per_frame)
        frames = {name: camera.read() for name, camera in cameras.items()}
        t0, cpu0 = time.perf_counter(), time.process_time()
        joints = robot.read_joints()
        dt2.sync_joints(joints.position_rad, gripper=joints.gripper)
        if workers is None:
            shares = {name: camera_share(name, frame) for name, frame in frames.items()}
        else:
            # The other cameras' renders and detectors in their threads, with DT2's renderers of their own.
            for name, frame in frames.items():
                match_frame_intrinsics(dt2, name, frame.intrinsics)
            futures = {name: workers.submit(name, camera_share, name, frames[name]) for name in others}
            shares = {first: camera_share(first, frames[first])}
            shares |= {name: f.result() for name, f in futures.items()}
        per_camera = {name: found for name, (found, _) in shares.items()}
        fused = fusion.fuse(per_camera) if len(names) > 1 else None
        pipeline_s.append(time.perf_counter() - t0)
        pipeline_cpu_s.append(time.process_time() - cpu0)
        for name, (_, seconds) in shares.items():
            camera_s[name].append(seconds)
        # Evaluation only: the noise-free views, right after the frames and before the world moves.
        truth_views = {name: camera.ground_truth_view() for name, camera in cameras.items()}
        for name, found in per_camera.items():
            frame, truth_view = frames[name], truth_views[name]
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
                    object_centroid_errors[foreign_geoms[best_geom]].append(centroid_errors[-1])
                if fused is None:
                    cloud_bytes.append(_cloud_bytes(obj.points_m))
            for geom, k in foreign_geoms.items():
                if geom not in matched and (true_seg == geom).sum() > 0:
                    ious[k].append(0.0)  # visible but missed
        scored = fused if fused is not None else per_camera[names[0]]
        clouds = [obj.points_m for obj in scored]
        for detector in detectors.values():
            if detector.last_residual is not None:
                widening_px.append(detector.last_residual.widening_px)
                if np.isfinite(detector.last_residual.residual_m):
                    residual_mm.append(1000 * detector.last_residual.residual_m)
        blind_spot_frames += any(detector.last_blind_spots for detector in detectors.values())
        obstacles = memory.update(
            [obj.obstacle_m for obj in scored], [d.last_seen for d in detectors.values() if d.last_seen]
        )
        for geom in foreign_geoms:
            seen_pixels = sum(
                int(np.count_nonzero((v.segmentation == geom) & (v.depth_m > 0)))
                for v in truth_views.values()
            )
            if seen_pixels >= detector_config.min_component_area_px:
                seen_before.add(geom)
            elif geom in seen_before:  # hidden from every camera now: is it still an obstacle?
                hidden_frames += 1
                hidden_kept_frames += any(
                    np.any(geom_surface_distance_m(world, geom, cloud, signed=True) <= 0.005)
                    for cloud in obstacles
                    if len(cloud)
                )
        fused_false_positives += score_fused_frame(
            world,
            list(truth_views.values()),
            clouds,
            list(foreign_geoms),
            tallies,
            detector_config.min_component_area_px,
        )
        if fused is not None:
            cloud_bytes.extend(_cloud_bytes(obj.points_m) for obj in fused)
        if progress is not None and (frame_index + 1) % 10 == 0:
            counts = ", ".join(f"{name} {len(found)}" for name, found in per_camera.items())
            progress(
                f"frame {frame_index + 1}/{config.frames}: cluster(s) {counts}"
                + (f", {len(fused)} fused" if fused is not None else "")
                + f", {1000 * pipeline_s[-1]:.1f} ms"
            )
    if workers is not None:
        workers.close()
    if window_thread is not None:
        window_thread.close()
    for detector in detectors.values():
        detector.close()
    for camera in cameras.values():
        camera.close()
    robot.close()
    dt2.close()
    per_object = [float(np.mean(v)) for v in ious.values() if v]
    coverage = [t.coverage for t in tallies.values() if t.surface_points]
    off = [t.off_surface_fraction for t in tallies.values() if t.cloud_points]
    cloud_points = sum(t.cloud_points for t in tallies.values())
    return {
        "frames": config.frames,
        "foreign_objects": len(foreign_geoms),
        "mask_iou_mean": round(float(np.mean(per_object)), 4) if per_object else float("nan"),
        "mask_iou_min": round(float(np.min(per_object)), 4) if per_object else float("nan"),
        "centroid_error_mm_median": round(1000 * float(np.median(centroid_errors)), 3)
        if centroid_errors
        else float("nan"),
        "false_positive_clusters": false_positives,
        "fps": _median_fps(pipeline_s),
        "cpu_ms_per_frame": round(1000 * float(np.median(pipeline_cpu_s)), 2),
        "cloud_bytes_per_update": round(float(np.mean(cloud_bytes)), 1) if cloud_bytes else 0.0,
        "cameras": list(names),
        "camera_fps": {name: _median_fps(samples) for name, samples in camera_s.items()},
        "fused_surface_coverage_min": _rounded(min(coverage)) if coverage else float("nan"),
        "fused_surface_coverage_mean": _rounded(np.mean(coverage)) if coverage else float("nan"),
        "fused_points_off_surface_fraction_max": _rounded(max(off)) if off else float("nan"),
        "fused_points_off_surface_fraction": _rounded(
            sum(t.off_surface_points for t in tallies.values()) / cloud_points
        )
        if cloud_points
        else float("nan"),
        "fused_false_positive_clouds": fused_false_positives,
        "fused_split_object_frames": sum(t.split_frames for t in tallies.values()),
        "mask_iou_per_object": [round(float(np.mean(v)), 4) if v else float("nan") for v in ious.values()],
        "centroid_error_mm_per_object": [
            round(1000 * float(np.median(v)), 3) if v else float("nan")
            for v in object_centroid_errors.values()
        ],
        "centroid_error_mm_max": round(1000 * float(np.max(centroid_errors)), 3)
        if centroid_errors
        else float("nan"),
        "self_mask_px_median": float(np.median(widening_px)) if widening_px else float("nan"),
        "self_mask_px_max": int(np.max(widening_px)) if widening_px else 0,
        "silhouette_residual_mm_median": round(float(np.median(residual_mm)), 3)
        if residual_mm
        else float("nan"),
        "silhouette_residual_mm_max": round(float(np.max(residual_mm)), 3) if residual_mm else float("nan"),
        "blind_spot_frames": blind_spot_frames,
        "hidden_object_frames": hidden_frames,
        "hidden_object_kept_fraction": round(hidden_kept_frames / hidden_frames, 4)
        if hidden_frames
        else float("nan"),
    }


def _cloud_bytes(points_m: np.ndarray) -> int:
    return sum(len(encode(c)) for c in split_point_cloud(points_m, cloud_id=1))
