"""The perception process's side of live perception: its options, its frame loop, its messages.

The loop (in a spawned process, see perception/live_process.py for the remote side's handle and why a
process): each frame, at most `rate_hz`, pose the mirror of the physical world from the published robot
state (the simulated D415 must render what a real camera would see; SIMULATION ONLY), read the camera
(in a thread of its own, `CameraThread`), sync the perception's copy of DT2 to the measured joints and
render it (with `read_beside_render`, while the camera renders: `FramePipeline.prerender`, the two renders
overlap, MuJoCo's renderer releases the GIL), run the `DiscrepancyDetector`, and put one message
on the bounded result queue. With `video` (the video-feedback baseline), frames are JPEG-encoded too, at
the video's fps, each put on the queue in a message of its own as soon as it is
encoded (before detection, which would delay it ~0.1 s); with `detect_foreign=False` the process only
feeds the video (no DT2 copy, no detector): the camera's rendering then still never runs in the servo
loop's process. With `known` (the known-tool detector, perception/live_known.py), the detector and its
tracker run at the detector's rate, before the discrepancy check of the frame (in a thread of its own
where the process has a second core: then a later frame places what it found), and the tools they
report are placed in that DT2 copy, so they are masked like the robot; foreign objects are what is left.
The scene file's `known` objects are never read here: tools come from the camera only.

With `extra_cameras` (a scene's second D415, camera/scene_cameras.py) every camera is read each frame,
DT2 renders each from its own pose, each extra camera's render and detector in a thread of its own
beside the first camera's (perception/camera_workers.py), and their clouds are fused, one per object
(perception/fusion.py); the known-tool detector and the video use the first camera. The message carries
each camera's own timing (`CameraTiming`).

With RealSense cameras (`RealSenseD415Config`s: a real robot's cell) there is no world to mirror: each
frame is the devices' newest, DT2 is posed from the real robot's measured joints (what the servo loop
publishes) and rendered at the pose the scene file gives that camera (its calibration applied) with the
intrinsics the device reports (perception/twin_view.py).

The queue holds at most `QUEUE_FRAMES` messages, with a shared count of the messages put in it (the
remote side's poll each tick is then one memory read, and touches the queue, a lock and a syscall of
~10-40 µs on the 2-core VM, only when something came). When the remote side does not drain it (a
stalled loop), a frame's message is dropped (counted), and clouds that were due are carried to the next
frame that fits: the newest clouds always get through and the queue never grows.
"""

from __future__ import annotations

import contextlib
import logging
import math
import multiprocessing
import os
import queue as queue_module
import signal
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dualtwin.camera.realsense import RealSenseD415, RealSenseD415Config
from dualtwin.camera.simulated import SimulatedD415, SimulatedD415Config
from dualtwin.camera.video_feedback import VideoFeedbackConfig, encode_jpeg
from dualtwin.errors import ConfigError, DeviceError
from dualtwin.perception.cloud_updates import CloudUpdateConfig, CloudUpdates
from dualtwin.perception.foreign import DiscrepancyConfig, DiscrepancyDetector
from dualtwin.perception.fusion import CloudFusion, FusionConfig
from dualtwin.perception.live_known import KnownToolOptions
from dualtwin.perception.obstacle_memory import ObstacleMemory
from dualtwin.runtime.affinity import usable_cores
from dualtwin.runtime.children import ChildFailure
from dualtwin.runtime.clock import REAL_CLOCK, Clock
from dualtwin.runtime.cpu_share import DEFAULT_CPU_WEIGHT, lower_cgroup_weight, renice_process
from dualtwin.sim.variant import PhysicalVariant
from dualtwin.twin.scene_config import SceneConfig

QUEUE_FRAMES = 2
FIRST_SAMPLE_POLL_S = 0.01

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class PerceptionOptions:
    """How the perception process runs: its rate, priority, camera, detector and update policy.

    The cameras are the simulated D415s of the simulated robot's world, or RealSense D415s beside a real
    robot (`RealSenseD415Config`s, each naming its scene camera: DT2 renders that camera, at the pose its
    frames carry and the device's intrinsics); never a mix of the two.
    """

    rate_hz: float = 15.0  # at most this many frames a second; fewer when a frame takes longer
    # Below the servo loop, with a share that never reaches zero (see lower_priority); SCHED_IDLE only
    # on request, as it starves the process on a busy machine.
    sched_idle: bool = False
    niceness: int = 10
    camera: SimulatedD415Config | RealSenseD415Config = field(default_factory=SimulatedD415Config)
    # More D415s of the scene (each its own camera name and noise seed, or serial); their clouds are fused.
    extra_cameras: tuple[SimulatedD415Config | RealSenseD415Config, ...] = ()
    fusion: FusionConfig = field(default_factory=FusionConfig)
    detector: DiscrepancyConfig = field(default_factory=DiscrepancyConfig)
    updates: CloudUpdateConfig = field(default_factory=CloudUpdateConfig)
    start_timeout_s: float = 120.0  # spawning, building the worlds and the GL contexts
    # The frame in hand, then the exit; a process lowered below a loaded machine's other work takes longer.
    stop_timeout_s: float = 10.0
    detect_foreign: bool = True  # False: the camera only feeds the video (video-only mode)
    video: VideoFeedbackConfig | None = None  # JPEG frames for the video-feedback baseline; None: none
    known: KnownToolOptions | None = None  # the known-tool detector beside the discrepancy path; None: off
    # The cameras read (in their own thread) while DT2 renders the first camera's view for the same frame
    # (FramePipeline.prerender), the perception process then busy on both cores at once; off by default
    # until benchmarks/perception.py shows the servo loop's misses unchanged beside it (on the loaded
    # 2-core VM they rose: 13-15 % → 24-54 %, against 6-22 % read then rendered).
    read_beside_render: bool = False

    def __post_init__(self) -> None:
        if not self.detect_foreign and self.video is None:
            raise ConfigError("perception with detect_foreign=False and no video has nothing to do")
        if not self.detect_foreign and self.known is not None:
            raise ConfigError("the known-tool detector runs beside foreign-object detection: detect_foreign")
        if len({type(c) for c in self.cameras}) != 1:
            raise ConfigError(
                "perception cameras are all simulated D415s (the simulated robot's world) or all RealSense "
                f"D415s (a real robot's cell), got {[type(c).__name__ for c in self.cameras]}"
            )
        names = [c.camera for c in self.cameras]
        if len(set(names)) != len(names):
            raise ConfigError(f"perception cameras must be distinct scene cameras, got {names}")
        if not (np.isfinite(self.rate_hz) and 0.1 <= self.rate_hz <= 60.0):
            raise ConfigError(f"perception rate_hz must be in [0.1, 60] Hz, got {self.rate_hz!r}")
        if not (isinstance(self.niceness, int) and 0 <= self.niceness <= 19):
            raise ConfigError(f"perception niceness must be an integer in [0, 19], got {self.niceness!r}")
        if not (np.isfinite(self.start_timeout_s) and self.start_timeout_s > 0):
            raise ConfigError(f"perception start_timeout_s must be positive, got {self.start_timeout_s!r}")
        if not (np.isfinite(self.stop_timeout_s) and self.stop_timeout_s > 0):
            raise ConfigError(f"perception stop_timeout_s must be positive, got {self.stop_timeout_s!r}")

    @property
    def cameras(self) -> tuple[SimulatedD415Config | RealSenseD415Config, ...]:
        """Every camera perception reads: the first (`camera`), then the extra ones."""
        return (self.camera, *self.extra_cameras)

    @property
    def real_cameras(self) -> bool:
        """Whether the cameras are RealSense devices (no simulated world to mirror) rather than simulated."""
        return isinstance(self.camera, RealSenseD415Config)

    @property
    def frame_rate_hz(self) -> float:
        """The camera's frame rate: the faster of detection's and the video's (of those that are on)."""
        rates = [self.rate_hz] if self.detect_foreign else []
        return max([*rates, self.video.fps] if self.video is not None else rates)


@dataclass(frozen=True)
class CameraTiming:
    """One camera's share of a perception frame: reading it, and its DT2 render and detector (s)."""

    camera: str
    camera_s: float
    pipeline_s: float  # NaN on a frame that ran no detection (the video's alone)
    objects: int  # its own foreign objects in this frame, before fusion


@dataclass(frozen=True)
class PerceptionFrame:
    """The perception process's message for one frame (counters are cumulative since its start)."""

    frames: int
    results_dropped: int
    loop_s: float  # since the first frame began
    objects: int  # foreign objects seen in this frame
    clouds: list[np.ndarray] | None  # world-frame N×3 clouds to send on; None: nothing new to send
    camera_s: float  # posing the world mirror and reading the cameras (DT2's first render runs meanwhile)
    pipeline_s: float  # DT2 sync and render, the detector, the update policy
    joints_age_s: float  # how old the robot state was that posed DT2
    # The known-tool detector (empty, 0 and NaN when it is off): the updates to send on (since the last
    # message that went: the newest per object), the tools in view, its cost on this frame (s).
    object_updates: list = field(default_factory=list)
    known_objects: int = 0
    detector_s: float = float("nan")
    cameras: tuple[CameraTiming, ...] = ()  # each camera's share, in PerceptionOptions.cameras' order


def lower_priority(niceness: int, idle: bool = False, cpu_weight: int | None = DEFAULT_CPU_WEIGHT) -> str:
    """Give this process a bounded CPU share below the servo loop's, never zero; return what was applied.

    Its nice value goes up by `niceness` (every thread; threads started afterwards inherit it) and, where
    cgroup v2 lets it, it moves into a cgroup of its own with `cpu.weight` = cpu_weight (see
    runtime/cpu_share.py). `idle` asks for SCHED_IDLE instead (Linux), only for a machine that runs
    nothing else: such a process gets no CPU at all while two busy processes want the cores.
    """
    if idle and hasattr(os, "SCHED_IDLE"):
        tasks = Path("/proc/self/task")
        for tid in [int(t.name) for t in tasks.iterdir()] if tasks.is_dir() else [0]:
            with contextlib.suppress(ProcessLookupError):  # the thread has ended meanwhile
                os.sched_setscheduler(tid, os.SCHED_IDLE, os.sched_param(0))
        return "SCHED_IDLE"
    applied = [f"nice {renice_process(niceness)}"] if niceness > 0 else []
    if cpu_weight is not None and lower_cgroup_weight(cpu_weight) is not None:
        applied.append(f"cpu.weight {cpu_weight}")
    return ", ".join(applied) or "unchanged"


class ResultChannel:
    """The bounded result queue, and a shared count of the messages put in it (one writer: the child)."""

    def __init__(self, context):
        self.queue = context.Queue(maxsize=QUEUE_FRAMES)
        self.sent = context.RawValue("Q", 0)  # no lock: one writer, and an aligned u8 is read whole
        self.dropped = 0  # the child's: frames whose message did not fit
        self.video_dropped = 0  # the child's: video frames whose message did not fit (newer ones follow)
        self.received = 0  # the parent's

    # --- the child's end ---
    def put(self, kind: str, payload, timeout_s: float | None = None) -> None:
        """Put a message that must arrive (ready, error), waiting for room."""
        self.queue.put((kind, payload), timeout=timeout_s)
        self.sent.value += 1

    def offer(self, frame: PerceptionFrame) -> bool:
        """Put a frame's message if there is room; return whether it went in (else count it dropped)."""
        try:
            self.queue.put_nowait(("frame", frame))
        except queue_module.Full:
            self.dropped += 1
            return False
        self.sent.value += 1
        return True

    def offer_video(self, jpeg: bytes, captured_wall_s: float) -> bool:
        """Put a video frame's message ("video", (JPEG bytes, wall time of what it shows)) if there is
        room; return whether it went in (else count it dropped)."""
        try:
            self.queue.put_nowait(("video", (jpeg, captured_wall_s)))
        except queue_module.Full:
            self.video_dropped += 1
            return False
        self.sent.value += 1
        return True

    # --- the parent's end ---
    def pending(self) -> bool:
        """Return whether a message was put that this end has not taken yet (one memory read)."""
        return self.sent.value != self.received

    def get(self, timeout_s: float | None = None) -> tuple[str, object]:
        """Take the next message (block up to timeout_s; 0: not at all); queue.Empty if none."""
        message = self.queue.get(timeout=timeout_s) if timeout_s else self.queue.get_nowait()
        self.received += 1
        return message


class FramePipeline:
    """What perception does with one camera frame: sync its copy of DT2, detect, decide what to send on.

    The perception process runs it on each frame of its mirror of the physical world; the lock-step demo
    runs it synchronously, on simulated time, on the robot's world itself. With `options.known`, the
    known-tool detector runs first, and the tools it reports are placed in the DT2 copy, so they are
    masked (perception/live_known.py); `take_object_updates` hands its updates over. `timer` measures the
    detector's cost on the host. DT2's render is kept while the copy renders the same (`render_inputs`:
    the robot still, no tool placed or moved), so a still robot costs no render, and `prerender` renders
    it ahead of a frame (the perception process does while its cameras render). With extra cameras, each
    extra camera's render and detector run in a thread of their own (perception/camera_workers.py) beside
    the first camera's, which runs in the caller's thread, and the first camera's full-size window pass of
    DT2 runs in a thread of its own beside its small render (perception/twin_view.py), its colour SSIM in
    another beside its depth steps (perception/foreign.py), unless `first_camera_threads` is False;
    `parallel=False` runs them all one after the other (the same results: tested). The known-tool
    detector runs at its `rate_hz`; `known_in_thread` runs it in a thread of its own, a later frame
    placing what it found (`_known_tools`).
    """

    def __init__(
        self,
        options: PerceptionOptions,
        scene: SceneConfig,
        timer: Clock = REAL_CLOCK,
        parallel: bool = True,
        known_in_thread: bool = False,
        first_camera_threads: bool = True,
    ):
        from dualtwin.perception.camera_workers import CameraWorkers, WindowPassThread
        from dualtwin.perception.live_known import LiveKnownTools
        from dualtwin.perception.tool_placement import ToolPlacement
        from dualtwin.twin.twin import DigitalTwin

        self.twin = DigitalTwin(scene, name="DT2 (perception)")
        self.tools = ToolPlacement(self.twin)
        self.known = LiveKnownTools(options.known, self.tools) if options.known is not None else None
        helpers = parallel and first_camera_threads  # the first camera's window pass and colour SSIM
        self.detector = DiscrepancyDetector(options.detector, parallel=helpers)  # the first camera's own
        self.updates = CloudUpdates(options.updates)
        self.memory = ObstacleMemory()  # obstacles stay while hidden, until a camera sees them gone
        self._camera_name = options.camera.camera
        # More cameras: a detector each (it keeps its buffers), fused clouds, each in a thread of its own.
        self._detectors = {c.camera: DiscrepancyDetector(options.detector) for c in options.extra_cameras}
        self._detectors[self._camera_name] = self.detector
        self.fusion = CloudFusion(options.fusion) if options.extra_cameras else None
        extra_names = [c.camera for c in options.extra_cameras]
        self._workers = (
            CameraWorkers(self.twin, extra_names, "dualtwin-detect") if extra_names and parallel else None
        )
        # The first camera's DT2 window pass beside its small render (perception/twin_view.py).
        self._window_thread = WindowPassThread(self.twin, "dualtwin-window") if helpers else None
        self._views: dict[str, tuple] = {}  # each camera's last DT2 render and its key
        self.camera_pipeline_s: dict[str, float] = {}  # each camera's render + detector, last frame
        self.camera_objects: dict[str, int] = {}  # each camera's own objects, last frame
        self._timer = timer
        self._object_updates: dict[int, object] = {}  # the newest per object id, until taken
        self.detector_s = float("nan")  # the known-tool detector's cost on the last frame (NaN: none ran)
        self._known_due_s = -math.inf  # when the known-tool detector may run next (its rate_hz)
        # With known_in_thread, the detector's thread and the frame it works on (_KnownJob).
        self._known_thread = (
            ThreadPoolExecutor(1, "dualtwin-known") if self.known is not None and known_in_thread else None
        )
        self._known_job: _KnownJob | None = None
        self._prerender_s = 0.0  # the first camera's render ahead of this frame (prerender), if any
        self._renders: dict[str, int] = {}  # DT2's renders by camera

    def warm_up(self, intrinsics: dict) -> None:
        """Make DT2's renderers for every camera (camera name → its frames' `CameraIntrinsics`) before the
        first frame, each in the thread that will render with it, so that the first frame costs what the
        others do. A renderer's first GL context costs ~0.25 s (twin/gl_context_pool.py); made in the first
        frame, two or three of them took ~0.5 s alone and over a second in the niced process beside the
        servo loop, whose perception watchdog then held the robot (1 s without a frame). Nothing is kept:
        the frames render afresh (`views_rendered` counts theirs only)."""
        from dualtwin.perception.twin_view import match_frame_intrinsics

        for name, k in intrinsics.items():
            match_frame_intrinsics(self.twin, name, k)  # in this thread, before renders run side by side
        jobs = []
        for name, k in intrinsics.items():
            if self._workers is not None and name != self._camera_name:
                jobs.append(self._workers.submit(name, self._make_renderers, name, k))
            else:
                self._make_renderers(name, k)
        for job in jobs:
            job.result()

    def _make_renderers(self, camera: str, intrinsics, renderers=None) -> None:
        """Render DT2's view of `camera` once, a whole-size segmentation window too (its own renderer)."""
        from types import SimpleNamespace

        from dualtwin.perception.twin_view import render_twin_view

        frame = SimpleNamespace(intrinsics=intrinsics)  # all a render needs of a frame
        window_thread = self._window_thread if renderers is None else None
        render_twin_view(self._detectors[camera], frame, self.twin, camera, renderers, window_thread)
        size = (intrinsics.width, intrinsics.height)
        if window_thread is not None:
            window_thread.submit(camera, (0, 0, 1, 1), *size).result()
        else:
            source = renderers if renderers is not None else self.twin
            source.render_segmentation_window(camera, (0, 0, 1, 1), *size)

    def prerender(self, intrinsics, joint_position_rad: np.ndarray, gripper: float) -> None:
        """Sync the DT2 copy to the robot and render its view of the first camera for a frame with these
        pinhole `intrinsics`, ahead of the frame: `process_frames` with the same joints then finds it
        rendered (a frame with other intrinsics is rendered anew). The results are those without it."""
        started_s = self._timer.now()
        self.twin.sync_joints(joint_position_rad, gripper=gripper)
        self._twin_view(intrinsics)
        self._prerender_s = self._timer.now() - started_s

    def process(self, frame, joint_position_rad: np.ndarray, gripper: float, now_s: float):
        """Return (the frame's foreign objects, the clouds due to be sent now or None) for a camera frame.

        joint_position_rad and gripper: the measured robot when the frame was taken; now_s: the time on
        the caller's clock, for the update policies.
        """
        from dualtwin.perception.twin_view import detect_in_view

        twin = self.twin
        twin.sync_joints(joint_position_rad, gripper=gripper)
        view = self._twin_view(frame.intrinsics)
        if self.known is not None:
            view = self._known_tools(frame, view, now_s)
        ignore = np.concatenate([twin.robot_geom_ids, self.tools.geom_ids()]).astype(int)
        found = detect_in_view(self.detector, frame, view, ignore)
        return found, self.updates.update(self._obstacles(found), now_s)

    def process_frames(self, frames: dict, joint_position_rad: np.ndarray, gripper: float, now_s: float):
        """Return (the fused foreign objects, the clouds due or None) for one frame of every camera.

        frames: camera name → RgbdFrame, the first camera's first (PerceptionOptions.cameras); one camera
        is `process` exactly. Each camera is compared with DT2's render from its own pose; their clouds
        are fused (perception/fusion.py), one per object, ids kept across frames.
        """
        from dualtwin.perception.twin_view import match_frame_intrinsics

        prerender_s, self._prerender_s = self._prerender_s, 0.0
        if len(frames) == 1 or self.fusion is None:
            (name, frame), *_ = frames.items()
            started_s = self._timer.now()
            found, due = self.process(frame, joint_position_rad, gripper, now_s)
            self.camera_pipeline_s = {name: prerender_s + self._timer.now() - started_s}
            self.camera_objects = {name: len(found)}
            return found, due
        primary = frames[self._camera_name]
        self.twin.sync_joints(joint_position_rad, gripper=gripper)
        extras = {name: frame for name, frame in frames.items() if name != self._camera_name}
        view, render_s = None, 0.0
        if self.known is not None:  # the tools it places show in every camera's render: first
            view, render_s = self._timed_view(primary.intrinsics)
            view = self._known_tools(primary, view, now_s)  # its cost is detector_s, apart from the camera's
        ignore = np.concatenate([self.twin.robot_geom_ids, self.tools.geom_ids()]).astype(int)
        futures = {}
        if self._workers is not None:  # the extra cameras in their threads, beside the first camera here
            for name, frame in extras.items():
                match_frame_intrinsics(self.twin, name, frame.intrinsics)
            futures = {
                name: self._workers.submit(name, self._camera_share, name, frame, ignore)
                for name, frame in extras.items()
            }
        if view is None:
            view, render_s = self._timed_view(primary.intrinsics)
        found, detect_s = self._camera_share(self._camera_name, primary, ignore, view=view)
        shares = {self._camera_name: (found, prerender_s + render_s + detect_s)}
        if self._workers is None:
            shares |= {name: self._camera_share(name, frame, ignore) for name, frame in extras.items()}
        shares |= {name: future.result() for name, future in futures.items()}
        per_camera = {name: shares[name][0] for name in frames}  # in the cameras' order
        self.camera_pipeline_s = {name: shares[name][1] for name in frames}
        self.camera_objects = {name: len(found) for name, found in per_camera.items()}
        fused = self.fusion.fuse(per_camera)
        return fused, self.updates.update(self._obstacles(fused), now_s)

    def _obstacles(self, found) -> list[np.ndarray]:
        """The clouds to avoid: the objects' obstacles (unseen volume included) and those still hidden."""
        views = [d.last_seen for d in self._detectors.values() if d.last_seen is not None]
        return self.memory.update([obj.obstacle_m for obj in found], views)

    def _camera_share(self, name: str, frame, ignore: np.ndarray, renderers=None, view=None):
        """One camera's (render and) detector: (its objects, seconds); in its own thread with `renderers`."""
        from dualtwin.perception.twin_view import detect_in_view

        started_s = self._timer.now()
        if view is None:
            view = self._twin_view(frame.intrinsics, name, renderers)
        found = detect_in_view(self._detectors[name], frame, view, ignore)
        return found, self._timer.now() - started_s

    def _timed_view(self, intrinsics):
        started_s = self._timer.now()
        view = self._twin_view(intrinsics)
        return view, self._timer.now() - started_s

    def _known_tools(self, frame, view, now_s: float):
        """Run the known-tool detector when it is due; return DT2's view with the tools it placed.

        Due: at most `rate_hz` times a second on now_s's clock. In the caller's thread, on this frame:
        detection, tracking and placement, so a tool found now is masked in this frame. With a thread of
        its own (`known_in_thread`), the detection of an earlier frame, once finished, is tracked and
        placed here, and this frame goes to the thread when it is due and the thread is free: a tool is
        masked from the first frame after its detection, and the frames never wait for the detector.
        """
        self.detector_s = float("nan")
        if self._known_thread is None:
            if not self._known_due(now_s):
                return view
            started_s = self._timer.now()
            object_updates, changed = self.known.update(
                frame, view.segmentation, self.twin.robot_geom_ids, now_s
            )
            self.detector_s = self._timer.now() - started_s
        else:
            object_updates, changed = self._known_from_thread(frame, view, now_s)
        for update in object_updates:
            self._object_updates.pop(update.object_id, None)  # newest last, in the order they came
            self._object_updates[update.object_id] = update
        # DT2 shows a tool found or moved in this frame: compare against that.
        return self._twin_view(frame.intrinsics) if changed else view

    def _known_due(self, now_s: float) -> bool:
        """Whether the detector may run at now_s; if so, the next time it may (its rate over time)."""
        rate_hz = self.known.options.rate_hz
        if rate_hz is None:
            return True
        if now_s < self._known_due_s - 1e-9:
            return False
        period_s = 1.0 / rate_hz
        # On time, the next is a period after this one was due; after a gap, a period from now.
        behind = now_s - self._known_due_s > period_s
        self._known_due_s = now_s + period_s if behind else self._known_due_s + period_s
        return True

    def _known_from_thread(self, frame, view, now_s: float) -> tuple[list, bool]:
        """Place the thread's finished detection, if any; hand it this frame when due (see _known_tools)."""
        object_updates, changed = [], False
        job = self._known_job
        if job is not None and job.result.done():
            self._known_job = None
            observations, detect_s = job.result.result()  # the detector's error, if any, raises here
            started_s = self._timer.now()
            object_updates, changed = self.known.apply(
                observations, job.frame, job.segmentation, self.twin.robot_geom_ids, job.now_s
            )
            self.detector_s = detect_s + self._timer.now() - started_s
        if self._known_job is None and self._known_due(now_s):
            result = self._known_thread.submit(self._timed_detection, frame)
            self._known_job = _KnownJob(result, frame, view.segmentation, now_s)
        return object_updates, changed

    def _timed_detection(self, frame) -> tuple[list, float]:
        """The detector's thread's job: the frame's tools, and the thread's CPU time for them (its cost:
        beside the frame's own work on one core, its wall time would count the other's share too)."""
        started_s = time.thread_time()
        observations = self.known.detect(frame)
        return observations, time.thread_time() - started_s

    def _twin_view(self, intrinsics, camera: str | None = None, renderers=None):
        """DT2's render for a frame with these intrinsics: the last one while DT2 renders the same.

        With `renderers` (a camera's thread's own, synced to DT2), rendered by them.
        """
        from types import SimpleNamespace

        from dualtwin.perception.twin_view import render_twin_view
        from dualtwin.twin.render import render_inputs

        name = camera or self._camera_name
        data = renderers.data if renderers is not None else self.twin.data
        inputs = render_inputs(self.twin.model, data)
        view, key = self._views.get(name, (None, None))
        if view is None or key is None or key[0] != intrinsics or not np.array_equal(key[1], inputs):
            frame = SimpleNamespace(intrinsics=intrinsics)  # all a render needs of the frame
            window_thread = self._window_thread if renderers is None else None
            view = render_twin_view(self._detectors[name], frame, self.twin, name, renderers, window_thread)
            self._views[name] = (view, (intrinsics, inputs))
            self._renders[name] = self._renders.get(name, 0) + 1  # each camera's own thread counts its own
        return view

    @property
    def views_rendered(self) -> int:
        """DT2's renders so far, every camera's (a kept render is not counted again)."""
        return sum(self._renders.values())

    def take_object_updates(self) -> list:
        """Return the known-tool updates since the last call (the newest per object), oldest first."""
        updates = list(self._object_updates.values())
        self._object_updates.clear()
        return updates

    @property
    def known_objects(self) -> int:
        """The known tools in view (placed in the DT2 copy and not stale); 0 with the detector off."""
        return self.known.tools_in_view if self.known is not None else 0

    def close(self) -> None:
        """Release the DT2 copy, the cameras' threads (their GL contexts) and the detector's thread."""
        if self._known_thread is not None:
            self._known_thread.shutdown(cancel_futures=True)  # waits for a detection under way
            self._known_thread = None
        if self._workers is not None:
            self._workers.close()
        if self._window_thread is not None:
            self._window_thread.close()
        self.detector.close()
        self.twin.close()


@dataclass(frozen=True)
class _KnownJob:
    """A frame the known-tool detector's thread works on: its result, the frame, DT2's segmentation of it
    (for the tracker's blind spots) and its time."""

    result: Future
    frame: object
    segmentation: np.ndarray | None
    now_s: float


def run_perception_loop(
    options: PerceptionOptions,
    scene: SceneConfig,
    physical: PhysicalVariant | None,
    record_name: str,
    results: ResultChannel,
    stop,
    priority: str = "unchanged",
) -> None:
    """The perception process's body: build the worlds, say ready, run frames until `stop` is set.

    Ends as well when the parent process is gone. `physical` is the simulated world's variant, None with
    RealSense cameras (no world to mirror). `priority` (what lower_priority applied) goes to the
    parent with the ready message. The process runs on the real clock, which the robot-state record's
    stamps share with the servo loop; frame timings are the host's.
    """
    from dualtwin.robot.state_record import RobotStateRecord
    from dualtwin.runtime.deadline import DeadlineLoop
    from dualtwin.sim.world import PhysicalWorld

    clock: Clock = REAL_CLOCK

    record = RobotStateRecord.attach(record_name)
    world = None  # RealSense cameras see the real cell: there is no simulated world to mirror
    if not options.real_cameras:
        world = PhysicalWorld(scene, physical)  # the physical world's mirror: posed, never stepped
        if world.model.nq != record.sim_world_nq:
            record.close()
            raise DeviceError(
                f"the robot-state record carries {record.sim_world_nq} world qpos entries, the mirror of the "
                f"physical world has {world.model.nq}: both sides must build the same scene and variant"
            )
    # The known-tool detector in a thread of its own where this process has a second core to run it on:
    # the frames then do not wait for it. On one core (the demo on a 2-core machine pins the remote side,
    # this process with it, to one) the thread only adds a runnable thread beside the servo loop: measured
    # there, the servo's missed ticks rose (1-3 % → 3-5 %) for no more frames. The same for the first
    # camera's window pass and colour SSIM threads: there, four demo runs on foreign_objects at 30 Hz
    # missed 1.2–2.6 % of the servo's ticks with them against 0.6–1.2 % without, for 3.5–3.8 fps
    # against 3.0–3.4.
    second_core = len(usable_cores()) > 1
    pipeline = (
        FramePipeline(options, scene, known_in_thread=second_core, first_camera_threads=second_core)
        if options.detect_foreign
        else None
    )
    # The video alone needs the first camera only.
    cameras = [
        SimulatedD415(world, c) if world is not None else RealSenseD415(c)
        for c in (options.cameras if pipeline is not None else (options.camera,))
    ]
    video = options.video
    # Each frame earns each task its rate's share of the frame rate; a task runs when it has earned one.
    detect_share = options.rate_hz / options.frame_rate_hz if pipeline is not None else 0.0
    video_share = video.fps / options.frame_rate_hz if video is not None else 0.0
    detect_credit = video_credit = 1.0
    reader = CameraThread(cameras, clock)
    try:
        reader.connect()
        if pipeline is not None:  # DT2's renderers before "ready": the watchdog counts from there
            pipeline.warm_up({c.config.camera: c.intrinsics for c in cameras})
        parent = multiprocessing.parent_process()
        results.put("ready", priority)
        loop = DeadlineLoop(options.frame_rate_hz, clock)
        frames, first_s, pending, found = 0, None, None, []
        object_updates: dict[int, object] = {}  # not sent yet (a dropped message's): the newest per object
        while not stop.is_set() and (parent is None or parent.is_alive()):
            sample = record.read()
            if sample is None:  # the servo loop has not published yet
                clock.sleep(FIRST_SAMPLE_POLL_S)
                continue
            loop.wait()
            start_s = clock.now()
            first_s = start_s if first_s is None else first_s
            if world is not None:
                world.follow_state(sample.sim_world_qpos, sample.sim_world_time_s)
            reading = reader.read()  # in the cameras' thread; the mirror stays as posed until it is done
            if options.read_beside_render and pipeline is not None and detect_credit >= 1.0 - 1e-9:
                # DT2's view of the first camera meanwhile (GL and the detector's kernels release the GIL).
                pipeline.prerender(cameras[0].intrinsics, sample.joint_position_rad, sample.gripper)
            camera_frames, read_s = reading.result()
            frame = camera_frames[options.camera.camera]
            camera_done_s = clock.now()
            if video is not None and video_credit >= 1.0 - 1e-9:
                video_credit -= 1.0
                # What the frame shows: the world state published (simulated), or the moment of the read.
                shown_s = sample.published_s if world is not None else start_s
                captured_wall_s = clock.wall_time() - (start_s - shown_s)
                results.offer_video(encode_jpeg(frame.rgb, video), captured_wall_s)
            detector_s = float("nan")  # this frame's, when the known-tool detector ran on it
            detected = False
            if pipeline is not None and detect_credit >= 1.0 - 1e-9:
                detect_credit -= 1.0
                detected = True
                found, due = pipeline.process_frames(
                    camera_frames, sample.joint_position_rad, sample.gripper, start_s
                )
                pending = due if due is not None else pending
                detector_s = pipeline.detector_s if pipeline.known is not None else detector_s
                for update in pipeline.take_object_updates():
                    object_updates.pop(update.object_id, None)
                    object_updates[update.object_id] = update
            detect_credit, video_credit = detect_credit + detect_share, video_credit + video_share
            frames += 1
            end_s = clock.now()
            message = PerceptionFrame(
                frames=frames,
                results_dropped=results.dropped,
                loop_s=end_s - first_s,
                objects=len(found),
                clouds=pending,
                camera_s=camera_done_s - start_s,
                pipeline_s=end_s - camera_done_s,
                joints_age_s=start_s - sample.published_s,
                object_updates=list(object_updates.values()),
                known_objects=pipeline.known_objects if pipeline is not None else 0,
                detector_s=detector_s,
                cameras=_camera_timings(read_s, pipeline if detected else None),
            )
            if results.offer(message):
                pending = None  # sent; a dropped message keeps its clouds and updates for the next frame
                object_updates.clear()
        if parent is not None and not parent.is_alive():
            results.queue.cancel_join_thread()  # nobody will read: do not wait on the queue at exit
    finally:
        reader.close()
        if pipeline is not None:
            pipeline.close()
        record.close()


class CameraThread:
    """The perception process's cameras, connected, read and closed in one thread of their own.

    A simulated D415 renders with a GL context, which is current in the thread that made it: here, that
    thread. Each frame's read then runs beside DT2's render of the frame in the perception's own thread
    (`FramePipeline.prerender`); MuJoCo's renderer releases the GIL while it draws.
    """

    def __init__(self, cameras: list, clock: Clock):
        self.cameras = cameras
        self._clock = clock
        self._executor = ThreadPoolExecutor(1, "dualtwin-camera")

    def connect(self) -> None:
        """Connect every camera (in the thread); raises what a camera's connect raises."""
        self._executor.submit(lambda: [camera.connect() for camera in self.cameras]).result()

    def read(self) -> Future:
        """Start reading one frame of every camera; the future's result is (frames by camera name, each
        camera's reading time in s)."""
        return self._executor.submit(self._read)

    def _read(self) -> tuple[dict, dict[str, float]]:
        frames, read_s = {}, {}
        for camera in self.cameras:
            started_s = self._clock.now()
            frames[camera.config.camera] = camera.read()
            read_s[camera.config.camera] = self._clock.now() - started_s
        return frames, read_s

    def close(self) -> None:
        """Close every camera (in the thread) and end the thread; safe to call twice."""
        if self._executor is None:
            return
        try:
            self._executor.submit(lambda: [camera.close() for camera in self.cameras]).result()
        finally:
            self._executor.shutdown()
            self._executor = None


def _camera_timings(read_s: dict[str, float], pipeline: FramePipeline | None) -> tuple[CameraTiming, ...]:
    """Each camera's share of a frame; pipeline: the one that detected on it, None if none did."""
    return tuple(
        CameraTiming(
            camera=name,
            camera_s=seconds,
            pipeline_s=pipeline.camera_pipeline_s.get(name, float("nan")) if pipeline else float("nan"),
            objects=pipeline.camera_objects.get(name, 0) if pipeline else 0,
        )
        for name, seconds in read_s.items()
    )


def perception_process_main(options, scene, physical, record_name, results, stop) -> None:
    """The spawned process's entry: lower its priority, run the loop, report an error to the parent."""
    # Ctrl-C reaches the whole process group: the owner, which handles it, stops this through `stop`.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    priority = lower_priority(options.niceness, options.sched_idle)  # first: later threads inherit it
    try:
        run_perception_loop(options, scene, physical, record_name, results, stop, priority)
    except BaseException as exc:  # to the parent, which logs its traceback and fails with its line
        failure = ChildFailure.capture("the perception process", exc)
        try:
            results.put("error", failure, timeout_s=5.0)
        except queue_module.Full:  # nobody drains it: the traceback goes to the log from here
            failure.log(logger)
        raise SystemExit(1) from None
