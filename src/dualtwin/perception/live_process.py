"""Foreign-object perception live, in its own process beside the remote side's servo loop.

Perception is ~100 ms of Python and numpy per frame; in the remote process it would hold the GIL for
milliseconds at a time and delay 500 Hz servo ticks. So it runs in a spawned process at a lower
priority (a bounded share below the servo loop, see `lower_priority`), and the two talk only through:

- a `RobotStateRecord` (shared memory, seqlock): the servo loop publishes the measured joints and
  gripper every tick (and, SIMULATION ONLY, the physical world's qpos); the perception process reads the
  newest once a frame and never blocks the writer;
- a bounded result queue: one message per frame (counters, timing, and the clouds when they are to be
  sent on, see perception/cloud_updates.py), and one per video frame when the video feedback is on
  (its JPEG bytes); the servo loop polls it without blocking each tick.

This module is the remote side's handle (`PerceptionProcess`) and what it reports; the process's own
loop is perception/live_loop.py.
"""

from __future__ import annotations

import dataclasses
import logging
import queue as queue_module
from dataclasses import dataclass, field
from types import TracebackType
from typing import Self

import numpy as np

from dualtwin.errors import DeviceError
from dualtwin.perception.live_loop import (
    PerceptionFrame,
    PerceptionOptions,
    ResultChannel,
    lower_priority,
    perception_process_main,
)
from dualtwin.runtime.child_start import child_context
from dualtwin.runtime.children import ChildFailure, logged_target
from dualtwin.runtime.clock import REAL_CLOCK
from dualtwin.sim.variant import PhysicalVariant
from dualtwin.twin.scene_config import SceneConfig

__all__ = ["PerceptionOptions", "PerceptionProcess", "PerceptionReport", "lower_priority"]

LIVENESS_CHECK_POLLS = 250  # the servo loop checks the process is alive every this many polls (0.5 s)

logger = logging.getLogger(__name__)


@dataclass
class PerceptionReport:
    """What the remote side saw of its perception process (plain numbers, to travel between processes).

    fps is frames over the process's own running time; the medians are over the frames whose messages
    arrived. `last_clouds` are the clouds last applied to the remote side (world frame, m).
    """

    frames: int = 0
    fps: float = 0.0
    frame_ms_median: float = float("nan")
    camera_ms_median: float = float("nan")
    pipeline_ms_median: float = float("nan")
    joints_age_ms_median: float = float("nan")
    objects_last_seen: int = 0
    clouds_applied: int = 0
    results_dropped: int = 0
    priority: str = ""  # how the process was lowered: its nice value (and cgroup cpu.weight), or SCHED_IDLE
    last_clouds: list = field(default_factory=list)
    # The known-tool detector (perception/live_known.py; off: known False, the rest 0 or NaN): the tools in
    # view in the last frame, the updates it made, the frames it ran on, its cost per frame (detection,
    # 3D, tracking), and the rate that cost allows (1 / the median), measured beside the servo loop.
    known: bool = False
    known_objects_seen: int = 0
    object_updates: int = 0
    detector_frames: int = 0
    detector_ms_median: float = float("nan")
    detector_fps: float = float("nan")
    # Each camera (PerceptionOptions.cameras, a scene's D415s), one object each: camera, frames read,
    # fps (frames over the running time: every camera is read each frame), camera_ms_median (reading
    # it), pipeline_ms_median (its DT2 render and detector, side by side with the others'),
    # alone_fps (the rate its own reading and pipeline would allow) and objects_last_seen (its own,
    # before fusion).
    cameras: list = field(default_factory=list)

    def to_json(self) -> dict:
        """Return the report as the `perception` object of `dualtwin remote --json` (clouds as lists)."""
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        fields["last_clouds"] = [np.asarray(cloud).tolist() for cloud in self.last_clouds]
        return fields


def _median_ms(samples_s: list[float]) -> float:
    return round(1000 * float(np.median(samples_s)), 2) if samples_s else float("nan")


def camera_summaries(
    report: PerceptionReport,
    camera_s: dict[str, list[float]],
    pipeline_s: dict[str, list[float]],
    objects_last_seen: dict[str, int],
) -> list[dict]:
    """Return `PerceptionReport.cameras`: per camera its reading and pipeline times (lists of seconds),
    the rate those alone would allow, and its own objects in the last frame it detected on."""
    summaries = []
    for name, reads_s in camera_s.items():
        runs_s = pipeline_s.get(name, [])
        alone_s = sum(float(np.median(samples)) for samples in (reads_s, runs_s) if samples)
        summaries.append(
            {
                "camera": name,
                "frames": report.frames,
                "fps": report.fps,
                "camera_ms_median": _median_ms(reads_s),
                "pipeline_ms_median": _median_ms(runs_s),
                "alone_fps": round(1.0 / alone_s, 1) if alone_s > 0 else float("nan"),
                "objects_last_seen": objects_last_seen.get(name, 0),
            }
        )
    return summaries


class PerceptionProcess:
    """The remote side's handle on its perception process (spawned): start, poll each tick, stop.

    Usage::

        with RobotStateRecord.create(nq) as record:
            with PerceptionProcess(options, scene, world.variant, record.name) as perception:
                perception.wait_ready()
                ...  # each tick: record.publish(...); if (clouds := perception.poll()) is not None: apply
                report = perception.stop()

    `poll()` raises DeviceError with the child's message when the process failed or died. `physical` is
    the simulated world's variant, which the process mirrors for its simulated cameras; None with
    RealSense cameras (a real robot).
    """

    def __init__(
        self,
        options: PerceptionOptions,
        scene: SceneConfig,
        physical: PhysicalVariant | None,
        record_name: str,
    ):
        self.options = options
        context = child_context()
        self._stop = context.Event()
        self._results = ResultChannel(context)
        target, args = logged_target(
            perception_process_main, options, scene, physical, record_name, self._results, self._stop
        )
        self._process = context.Process(
            target=target,
            args=args,
            name="dualtwin-perception",
            daemon=True,  # never outlives the remote side
        )
        self.report = PerceptionReport()
        self._frame_s: list[float] = []
        self._camera_s: list[float] = []
        self._pipeline_s: list[float] = []
        self._joints_age_s: list[float] = []
        self._detector_s: list[float] = []
        self._camera_s_by_camera: dict[str, list[float]] = {c.camera: [] for c in options.cameras}
        self._pipeline_s_by_camera: dict[str, list[float]] = {c.camera: [] for c in options.cameras}
        self._camera_objects: dict[str, int] = {}
        self._loop_s = 0.0
        self._object_updates: list = []  # come with the frames' messages, until taken
        self.report.known = options.known is not None
        self._polls = 0
        self._video: tuple[bytes, float] | None = None
        self.video_frames = 0  # JPEG frames that came (the video feedback)
        self._failure: str | None = None
        self._stopped = False

    def start(self) -> None:
        """Start the process (it builds its worlds; `wait_ready` waits for that)."""
        self._process.start()

    def is_alive(self) -> bool:
        """Return whether the process is running."""
        return self._process.is_alive()

    def wait_ready(self) -> None:
        """Block until the process has built its worlds; DeviceError if it fails or takes too long."""
        # The child process runs in real time, whatever clock the caller's loops are on.
        deadline = REAL_CLOCK.now() + self.options.start_timeout_s
        while REAL_CLOCK.now() < deadline:
            try:
                kind, payload = self._results.get(timeout_s=0.2)
            except queue_module.Empty:
                if not self._process.is_alive():
                    self._fail(f"it exited with code {self._process.exitcode} while starting")
                continue
            if kind == "ready":
                self.report.priority = str(payload)
                logger.info(
                    "perception process ready (%s), at most %g frames a second", payload, self.options.rate_hz
                )
                return
            self._take(kind, payload)
        self._fail(f"it was not ready within {self.options.start_timeout_s:g} s")

    def poll(self) -> list[np.ndarray] | None:
        """Drain the result queue without blocking; return the newest clouds to apply, or None.

        One shared-memory read when nothing came, so a servo tick may call it every tick. The caller
        applies what it returns: it counts as applied.
        """
        clouds = self._drain()
        self._polls += 1
        if self._polls % LIVENESS_CHECK_POLLS == 0 and not self._process.is_alive():
            self._fail(f"it exited with code {self._process.exitcode}")
        if clouds is not None:
            self.report.clouds_applied += 1
            self.report.last_clouds = clouds
        return clouds

    def take_object_updates(self) -> list:
        """Return the known-tool ObjectUpdates that the polls brought since the last call, oldest first."""
        updates, self._object_updates = self._object_updates, []
        return updates

    def take_video(self) -> tuple[bytes, float] | None:
        """Return the newest JPEG frame that the polls brought since the last call, with the real clock's
        wall time of what it shows; None if none came (or the video feedback is off)."""
        video, self._video = self._video, None
        return video

    def _drain(self) -> list[np.ndarray] | None:
        clouds = None
        while self._results.pending():
            try:
                kind, payload = self._results.get()
            except queue_module.Empty:  # put, but not yet through the pipe: next time
                return clouds
            new = self._take(kind, payload)
            clouds = new if new is not None else clouds
        return clouds

    def _take(self, kind: str, payload) -> list[np.ndarray] | None:
        if kind == "error":
            self._fail(payload.exception, payload)
        if kind == "video":
            self._video = payload
            self.video_frames += 1
            return None
        if kind != "frame":
            return None
        frame: PerceptionFrame = payload
        report = self.report
        report.frames = frame.frames
        report.results_dropped = frame.results_dropped
        report.objects_last_seen = frame.objects
        report.fps = round(frame.frames / frame.loop_s, 2) if frame.loop_s > 0 else 0.0
        self._frame_s.append(frame.camera_s + frame.pipeline_s)
        self._camera_s.append(frame.camera_s)
        self._pipeline_s.append(frame.pipeline_s)
        self._joints_age_s.append(frame.joints_age_s)
        if frame.object_updates:
            self._object_updates.extend(frame.object_updates)
            report.object_updates += len(frame.object_updates)
        report.known_objects_seen = frame.known_objects
        if np.isfinite(frame.detector_s):
            self._detector_s.append(frame.detector_s)
            report.detector_frames += 1
        self._loop_s = frame.loop_s
        for timing in frame.cameras:
            self._camera_s_by_camera.setdefault(timing.camera, []).append(timing.camera_s)
            if np.isfinite(timing.pipeline_s):
                self._pipeline_s_by_camera.setdefault(timing.camera, []).append(timing.pipeline_s)
                self._camera_objects[timing.camera] = timing.objects
        return frame.clouds

    def _fail(self, reason: str, failure: ChildFailure | None = None) -> None:
        """Log the failure (with the child's traceback, when it sent one) and raise it as a DeviceError."""
        self._failure = reason
        if failure is not None:
            failure.log(logger)
        else:
            logger.error("the perception process failed: %s", reason)
        raise DeviceError(
            f"the perception process failed: {reason}. Run without it (--camera none, or demo "
            "--no-perception) to teleoperate meanwhile."
        )

    def stop(self) -> PerceptionReport:
        """Stop the process and wait for it (draining the queue meanwhile); return the report.

        DeviceError if it failed (and that was not raised yet) or did not stop in time (then it is
        killed). Clouds still in the queue are not applied. Safe to call twice.
        """
        if self._stopped:
            return self.report
        self._stopped = True
        self._stop.set()
        deadline = REAL_CLOCK.now() + self.options.stop_timeout_s
        error = None
        while True:
            alive = self._process.is_alive()
            try:
                self._drain()  # the child's queue feeder flushes before it exits: keep the pipe moving
            except DeviceError as exc:
                error = error or exc
            if not alive or REAL_CLOCK.now() > deadline:
                break
            self._process.join(0.05)
        self._finish_report()
        if self._process.is_alive():
            self._process.kill()
            self._process.join()
            raise DeviceError(
                f"the perception process did not stop within {self.options.stop_timeout_s:g} s and was killed"
            )
        if error is not None:
            raise error
        if self._process.exitcode != 0 and self._failure is None:
            self._fail(f"it exited with code {self._process.exitcode}")
        report = self.report
        logger.info(
            "perception process stopped: %d frames at %g fps, %d cloud update(s) applied",
            report.frames,
            report.fps,
            report.clouds_applied,
        )
        return report

    def _finish_report(self) -> None:
        report = self.report
        report.frame_ms_median = _median_ms(self._frame_s)
        report.camera_ms_median = _median_ms(self._camera_s)
        report.pipeline_ms_median = _median_ms(self._pipeline_s)
        report.joints_age_ms_median = _median_ms(self._joints_age_s)
        report.detector_ms_median = _median_ms(self._detector_s)
        if np.isfinite(report.detector_ms_median) and report.detector_ms_median > 0:
            report.detector_fps = round(1000 / report.detector_ms_median, 1)
        report.cameras = camera_summaries(
            report, self._camera_s_by_camera, self._pipeline_s_by_camera, self._camera_objects
        )

    def __enter__(self) -> Self:
        """Start the process and return self."""
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        """Stop the process; its own errors are raised only when the block did not already raise."""
        try:
            self.stop()
        except DeviceError:
            if exc_type is None:
                raise
