"""One lock-step run of a simulated participant (experiments/operator_model.py), and many in a process pool.

`OperatorCondition` says what the participant sees (`twin`: DT1's tip, no link delay; `video`: the
physical tip in the newest video frame that has fully arrived), the link's RTT, the motion scaling and
the pose stream. `run_operator_condition` builds the lock-step demo with the participant as its stylus
(`LockstepHooks.stylus`), runs it until the pen is lifted at the spiral's end, and scores the physical
pen's ink (experiments/drawing_score.py).

The video view: the remote sends the camera's JPEG frames through the emulated link (`RemoteConfig.video`,
sides/video_receiver.py rebuilds them); the operator's screen shows the newest frame whose every chunk
arrived, and the tip it shows is the physical world's true tip at that frame's capture time (the hooks
record it after every servo tick). So the view is an ideal observer of the frame: no pixel error, only
its age, which is the one-way delay, the chunks' pacing and the wait for the next frame, and, on the
way back, the other one-way delay: the RTT, the video pipeline and the frame interval in all.

The link is unauthenticated here (`insecure`), as the paper's was: bytes are plain datagrams (UDP
payload), each way, as the operator side counted them (video chunks included in the downlink).
"""

from __future__ import annotations

import atexit
import bisect
import dataclasses
import functools
import logging
import multiprocessing
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass

import numpy as np

from dualtwin.camera.video_feedback import VideoFeedbackConfig
from dualtwin.errors import ConfigError
from dualtwin.experiments.demo import DemoConfig
from dualtwin.experiments.drawing_score import DrawingScore, score_drawing
from dualtwin.experiments.lockstep import LockstepHooks, LockstepRun, run_lockstep
from dualtwin.experiments.operator_model import (
    OperatorFactory,
    Participant,
    SimulatedOperator,
    TracingTask,
)
from dualtwin.experiments.spiral_trace import PRESS_DEPTH_M
from dualtwin.experiments.stylus_choice import STYLUS_HOME_M
from dualtwin.motion.mapping import resolve_scaling
from dualtwin.runtime.parent_death import die_with_parent
from dualtwin.sides.operator import OperatorConfig
from dualtwin.sides.remote import RemoteConfig
from dualtwin.sides.runner import LinkOptions, LinkSecurity
from dualtwin.twin.scene import SHEET_THICKNESS_M
from dualtwin.twin.scene_config import SceneConfig
from dualtwin.twin.spiral import spiral_points

FEEDBACKS = ("twin", "video")
PATH_SPACING_M = 0.0002  # the operator's centre line: fine beside the 4 mm width
MAX_RUN_S = 240.0  # a run that never reaches the spiral's end stops here (the figures say it did not)
AFTER_LIFT_S = 0.5  # the run goes on this long after the pen is lifted: the robot lifts it too


@dataclass(frozen=True, kw_only=True)
class OperatorCondition:
    """What one run varies: feedback, link RTT, motion scaling, the pose stream, the scene."""

    feedback: str = "twin"
    rtt_ms: float = 1.0
    scaling: str = "normal"
    fixed_rate: bool = False  # True: the paper's stream, every pose at pose_rate_hz
    pose_rate_hz: float = 100.0
    speed_mechanism: str = "hand_speed"
    practised: bool = False  # an expert who has learned the system's lag (operator_model.TracingTask)
    scene: SceneConfig = dataclasses.field(default_factory=SceneConfig)
    seed: int = 0  # the link's and the physical world's seed

    def __post_init__(self) -> None:
        if self.feedback not in FEEDBACKS:
            raise ConfigError(f"feedback must be one of {FEEDBACKS}, got {self.feedback!r}")
        if not 0.0 <= self.rtt_ms <= 2000.0:
            raise ConfigError(f"rtt_ms must be in [0, 2000], got {self.rtt_ms!r}")
        resolve_scaling(self.scaling)


@dataclass(frozen=True)
class OperatorRunResult:
    """One run's figures: the drawing's score, bytes each way, what the model did, and the ink."""

    participant: int
    condition: OperatorCondition
    score: DrawingScore
    uplink_bytes: int  # the whole run's (reach, drawing, lift)
    downlink_bytes: int
    drawing_uplink_bytes: int  # sent from the first ink to the last: the task itself, as the paper's table
    video_bytes: int
    pose_frames: int
    reached_end: bool
    waiting_s: float
    run_s: float  # simulated time the run took
    host_cpu_s: float  # this process's CPU time for the run (the one figure that is not exact)
    ink_xy_m: np.ndarray  # where the physical pen touched the paper (N×2, table frame)


class _TipHistory:
    """The physical tip after each servo tick, by wall time: what a frame captured then showed."""

    def __init__(self) -> None:
        self.times_s: list[float] = []
        self.tips_m: list[np.ndarray] = []

    def record(self, wall_s: float, tip_m: np.ndarray) -> None:
        self.times_s.append(wall_s)
        self.tips_m.append(tip_m)

    def at(self, wall_s: float) -> np.ndarray | None:
        i = bisect.bisect_right(self.times_s, wall_s + 1e-9)
        return self.tips_m[i - 1] if i else None


class _TwinView:
    """DT1's tip: what the twin condition's screen shows (DT1 is on the operator's side: no link delay)."""

    def __init__(self, run: LockstepRun):
        self.twin = run.operator.twin

    def tip_m(self) -> np.ndarray | None:
        return self.twin.tool_tip_pose().position


class _VideoView:
    """The physical tip in the newest video frame that arrived whole at the operator side."""

    def __init__(self, run: LockstepRun, history: _TipHistory):
        self.receiver = run.operator.video
        self.history = history

    def tip_m(self) -> np.ndarray | None:
        captured_us = self.receiver.last_capture_us
        return None if captured_us is None else self.history.at(captured_us / 1e6)


class _OperatorHooks(LockstepHooks):
    """Put the simulated participant in as the stylus, give it its view, and stop when it is done."""

    def __init__(self, factory: OperatorFactory, feedback: str):
        self.factory = factory
        self.feedback = feedback
        self.history = _TipHistory()
        self.sent_at_s: list[float] = []  # after each servo tick: the time and the uplink bytes so far
        self.sent_bytes: list[int] = []
        self.run: LockstepRun | None = None
        self.operator: SimulatedOperator | None = None
        self._done_at_s: float | None = None

    def stylus(self, factory: Callable) -> Callable:
        return self.factory

    def started(self, run: LockstepRun) -> None:
        self.run = run
        self.operator = self.factory.made[-1]
        view = _TwinView(run) if self.feedback == "twin" else _VideoView(run, self.history)
        self.operator.attach_view(view)

    def after_servo_tick(self, run: LockstepRun) -> None:
        self.sent_at_s.append(run.clock.now())
        self.sent_bytes.append(run.operator.stats.bytes_sent)
        if self.feedback == "video":  # SIMULATION ONLY: the truth a frame captured now shows
            self.history.record(run.clock.wall_time(), run.world.ground_truth.tool_tip_pose().position)

    def is_set(self) -> bool:
        """The run's stop flag: set AFTER_LIFT_S after the operator lifted the pen at the end."""
        if self.operator is None or self.run is None or not self.operator.finished():
            return False
        now = self.run.clock.now()
        if self._done_at_s is None:
            self._done_at_s = now
        return now - self._done_at_s >= AFTER_LIFT_S


@functools.lru_cache(maxsize=8)
def _tool_home(scene: SceneConfig) -> tuple[float, float, float]:
    """Return DT1's tool tip as it starts in `scene`: the tool home the stylus home is anchored to (a twin
    built for it costs a second; a worker runs many runs of one scene)."""
    from dualtwin.twin.twin import DigitalTwin

    with DigitalTwin(scene) as twin:
        x, y, z = (float(v) for v in twin.tool_tip_pose().position)
    return (x, y, z)


def tracing_task(condition: OperatorCondition) -> TracingTask:
    """Return the printed spiral as the operator traces it, with its hand's map onto DT1 (its anchor)."""
    scene = condition.scene
    sheet = scene.sheet
    ratio = resolve_scaling(condition.scaling)
    local = spiral_points(sheet.spiral, spacing_m=PATH_SPACING_M)
    yaw = np.radians(sheet.yaw_deg)
    rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    path = local @ rot.T + np.array(sheet.centre_m)
    tool_home = _tool_home(scene)
    return TracingTask(
        path_m=path,
        path_width_m=sheet.spiral.path_width_m,
        paper_z_m=SHEET_THICKNESS_M - PRESS_DEPTH_M,
        stylus_home_m=STYLUS_HOME_M,
        tool_home_m=tool_home,
        ratio=ratio,
        speed_mechanism=condition.speed_mechanism,
        practised=condition.practised,
    )


def demo_config(condition: OperatorCondition) -> DemoConfig:
    """Return the lock-step demo of a condition (the stylus is replaced by the participant)."""
    scene = condition.scene
    return DemoConfig(
        operator=OperatorConfig(
            scene=scene,
            scaling=condition.scaling,
            fixed_rate=condition.fixed_rate,
            pose_rate_hz=condition.pose_rate_hz,
        ),
        remote=RemoteConfig(
            scene=scene, video=VideoFeedbackConfig() if condition.feedback == "video" else None
        ),
        link=LinkOptions(rtt_ms=condition.rtt_ms, seed=condition.seed),
        security=LinkSecurity(insecure=True),
        duration_s=MAX_RUN_S,
        device="spiral",
        pin_cores=False,
    )


def run_operator_condition(participant: Participant, condition: OperatorCondition) -> OperatorRunResult:
    """Run one participant in one condition on the lock-step clock; return its figures."""
    cpu0 = time.process_time()  # the host's cost, for planning: it takes no simulated time
    factory = OperatorFactory(participant=participant, task=tracing_task(condition))
    hooks = _OperatorHooks(factory, condition.feedback)
    summary, _ = run_lockstep(demo_config(condition), stop=hooks, hooks=hooks)
    run, operator = hooks.run, hooks.operator
    assert run is not None and operator is not None
    marks = run.world.ground_truth.marks()  # SIMULATION ONLY: where the physical pen inked
    stats = run.operator.stats
    drawing_bytes = 0
    if len(marks.time_s) and hooks.sent_at_s:
        first, last = np.interp([marks.time_s.min(), marks.time_s.max()], hooks.sent_at_s, hooks.sent_bytes)
        drawing_bytes = int(round(last - first))
    return OperatorRunResult(
        participant=participant.index,
        condition=condition,
        score=score_drawing(condition.scene, marks.time_s, marks.position_m[:, :2]),
        uplink_bytes=int(stats.bytes_sent),
        downlink_bytes=int(stats.bytes_received + stats.video_bytes_received),
        drawing_uplink_bytes=drawing_bytes,
        video_bytes=int(stats.video_bytes_received),
        pose_frames=int(stats.pose_frames_sent),
        reached_end=operator.trace.trace_end_s is not None,
        waiting_s=round(operator.trace.waiting_s, 3),
        run_s=round(summary.duration_s, 3),
        host_cpu_s=round(time.process_time() - cpu0, 2),
        ink_xy_m=marks.position_m[:, :2].copy(),
    )


def _run_job(job: tuple[Participant, OperatorCondition]) -> OperatorRunResult:
    return run_operator_condition(*job)


def _quiet_worker(level: int, parent_pid: int) -> None:
    """A pool worker ends with its parent (a SIGTERM or SIGKILL of `experiment` leaves no run going on
    without it) and logs only at `level` and above (the parent's level: spawn starts it unconfigured)."""
    die_with_parent(parent_pid)
    logging.getLogger("dualtwin").setLevel(level)
    logging.getLogger("dualtwin").addHandler(logging.StreamHandler())


# Runs are deterministic for (participant, condition): one that ran already in this process is not run
# again (`experiment all` asks for the spiral's twin_1ms runs again as scaling's normal send-on-delta ones).
_DONE: dict[str, OperatorRunResult] = {}
# Runs already handed to the pool by `submit_ahead`, by job key: run_jobs waits on these, not on new ones.
_PENDING: dict[str, Future] = {}


def _job_key(job: tuple[Participant, OperatorCondition]) -> str:
    return repr(job)


def _expected_cost(job: tuple[Participant, OperatorCondition]) -> int:
    """Rank a job by its usual cost, for the pool's order: video runs (a camera frame every 1/15 s, and
    longer drawings) first, then the 1 kHz stream's runs, then the rest (longest first: the last run of a
    batch then is a short one, and no worker waits long for it)."""
    condition = job[1]
    return 2 * (condition.feedback == "video") + condition.fixed_rate


# One process pool, kept between batches (`experiment all` runs the spiral's and the scaling's): a spawned
# worker costs seconds of imports and numba cache loads, paid once a worker rather than once a batch.
_POOL: list = []  # [(workers, ProcessPoolExecutor)] or empty


def _pool(workers: int) -> ProcessPoolExecutor:
    if _POOL and _POOL[0][0] == workers:
        return _POOL[0][1]
    shutdown_pool()
    # spawn: a fresh interpreter per worker (no GL or numba state forked from the parent).
    context = multiprocessing.get_context("spawn")
    level = logging.getLogger("dualtwin").getEffectiveLevel()
    pool = ProcessPoolExecutor(
        max_workers=workers, mp_context=context, initializer=_quiet_worker, initargs=(level, os.getpid())
    )
    _POOL.append((workers, pool))
    return pool


def shutdown_pool() -> None:
    """Stop the kept process pool's workers (run_jobs starts a new one when next needed); safe to repeat."""
    while _POOL:
        _POOL.pop()[1].shutdown(wait=True)


atexit.register(shutdown_pool)


def submit_ahead(jobs: Sequence[tuple[Participant, OperatorCondition]], workers: int | None = None) -> None:
    """Hand jobs to the kept pool now, the costliest first, so later `run_jobs` calls find them running.

    `experiment all` hands the spiral's jobs, then the scaling's, before it runs either part: the pool then
    never idles at the end of one part's batch while its last run finishes. A job already done or pending
    is not handed again; with one worker nothing is (the runs go in turn).
    """
    workers = workers if workers is not None else max(1, min(os.cpu_count() or 1, len(jobs)))
    if workers <= 1:
        return
    pool = _pool(workers)
    todo = {}
    for job in jobs:
        key = _job_key(job)
        if key not in _DONE and key not in _PENDING:
            todo[key] = job
    for key in sorted(todo, key=lambda k: -_expected_cost(todo[k])):  # stable: ties keep the job order
        _PENDING[key] = pool.submit(_run_job, todo[key])


def run_jobs(
    jobs: Sequence[tuple[Participant, OperatorCondition]],
    progress: Callable[[str, float], None] | None = None,
    label: str = "runs",
    workers: int | None = None,
) -> list[OperatorRunResult]:
    """Run (participant, condition) jobs in a process pool of os.cpu_count() workers; results in job order.

    Each run is deterministic, so the pool changes the wall time only, and a job this process ran before
    is taken from then. `progress(label, fraction)` is called as runs complete. The pool is kept for the
    next batch (`shutdown_pool` stops it; it stops at exit).
    """
    keys = [_job_key(job) for job in jobs]
    todo = [k for k, key in enumerate(keys) if key not in _DONE]
    done = len(jobs) - len(todo)
    ahead = {key: _PENDING.pop(key) for key in dict.fromkeys(keys) if key in _PENDING}
    if progress is not None and done:
        progress(label, done / len(jobs))
    workers = workers if workers is not None else max(1, min(os.cpu_count() or 1, len(todo)))
    if not ahead and (workers <= 1 or len(todo) <= 1):
        for k in todo:
            _DONE[keys[k]] = _run_job(jobs[k])
            done += 1
            if progress is not None:
                progress(label, done / len(jobs))
        return [_DONE[key] for key in keys]
    # The pool the jobs handed ahead run in (a pool of another size would stop them), else one of `workers`.
    pool = _POOL[0][1] if ahead and _POOL else _pool(workers)
    order = sorted(todo, key=lambda k: -_expected_cost(jobs[k]))  # stable: ties keep the job order
    futures: dict[Future, str] = {}
    copies: dict[str, int] = {}  # a run asked for twice in one batch goes once
    for k in order:
        key = keys[k]
        if key not in copies:
            futures[ahead[key] if key in ahead else pool.submit(_run_job, jobs[k])] = key
        copies[key] = copies.get(key, 0) + 1
    for future in as_completed(futures):
        key = futures[future]
        _DONE[key] = future.result()
        done += copies[key]
        if progress is not None:
            progress(label, done / len(jobs))
    return [_DONE[key] for key in keys]
