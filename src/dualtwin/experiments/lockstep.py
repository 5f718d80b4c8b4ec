"""`dualtwin demo --lockstep`: both sides, the device and the emulated link in one process, on simulated time.

The same `OperatorSide`, `RemoteSide` and `DeviceLoop` as the real processes, on one `SimulatedClock`;
the link is an in-memory pair, wrapped (at the operator's end, as in the real demo) in the
`NetworkEmulator` on that clock. A scheduler ticks each part at its own rate, in the order the real
system runs them within each millisecond:

- the device loop at k / device rate (it reads the stylus and publishes the sample);
- loop 1 SAMPLE_READ_OFFSET_S after it (phase-locked to the device, as `OperatorSide.run` is);
- the servo loop at its rate, half a servo period after loop 1's ticks: a pose then waits for the servo
  tick the mean time it waits at a random phase between two real processes;
- perception (when it is on) at its rate, synchronously on the robot's world: a frame costs no
  simulated time, and its clouds are applied after the next servo tick, as `PerceptionProcess.poll` is;
  every camera of perception is read each frame and their clouds fused, as in the perception process;
- the video feedback's camera (when `remote.video` is on) at its fps, likewise: each JPEG frame is handed
  to the remote side at once, which sends its chunks from its next servo tick on.

With a key (`config.security`, the default: an ephemeral one) each side's end is a `SecureTransport` on
the simulated clock, the operator's the initiator (over the emulator), the remote's the responder, as
the real demo's are; both sides poll them (`recv(0)`), so no call waits in real time. `--insecure`
(`INSECURE`) keeps the plain in-memory link.

After every event the emulator is pumped, so what a side sent is stamped with the time it sent it. The
run is deterministic for a config (its seeds): every figure of the summary is exact on simulated time,
but for the host's cost of a perception frame (`perception_frame_ms_median`), which is measured.

`LockstepHooks` let an experiment act on a run as it goes (experiments/fault_eval.py injects faults):
around each servo tick it may send datagrams straight into the remote's end of the link (or inject them
at either end, from any source), wrap the remote's RMPflow or driver, take the remote side down or start
a new one on the same robot; before the run it may wrap the endpoints under each side's secure layer
(to tap the wire) and the transports the sides use (to audit what they send and get). While the
remote side is down (a hook took it down, or a fatal fault ended it) the robot's own controller runs on
alone, as a real one does when its streamer dies.
"""

from __future__ import annotations

import contextlib
import heapq
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from dualtwin.camera.video_feedback import VideoFeedbackConfig, encode_jpeg
from dualtwin.errors import ConfigError
from dualtwin.experiments.demo import DemoConfig
from dualtwin.experiments.demo_recording import lockstep_recording
from dualtwin.experiments.demo_summary import DemoSummary, summarise
from dualtwin.experiments.stylus_choice import stylus_device
from dualtwin.haptics.device_loop import DeviceLoop, DeviceLoopConfig
from dualtwin.haptics.replay import StylusRecorder
from dualtwin.haptics.shm import HapticChannel
from dualtwin.link.netem import InMemoryTransport, NetworkEmulator, loopback_pair
from dualtwin.link.secure import LinkRole, SecureTransport
from dualtwin.link.transport import Transport
from dualtwin.perception.live_loop import FramePipeline, PerceptionOptions
from dualtwin.perception.live_process import PerceptionReport, camera_summaries
from dualtwin.robot.simulated import SimulatedUR3
from dualtwin.runtime.clock import OffsetClock, SimulatedClock
from dualtwin.runtime.gc_pauses import no_gc_pauses
from dualtwin.sides.operator import SAMPLE_READ_OFFSET_S, OperatorSide
from dualtwin.sides.recording import operator_end_metadata, remote_end_metadata
from dualtwin.sides.remote import RemoteSide
from dualtwin.sides.reports import operator_report
from dualtwin.sides.ros2_feed import attach_operator, attach_remote, ros2_session
from dualtwin.sides.runner import RemoteLog, build_remote_report
from dualtwin.sim.world import PhysicalWorld
from dualtwin.twin.scene_config import SceneConfig

PROGRESS_EVERY_S = 1.0  # simulated seconds between progress lines

# Event kinds in their order within one instant (a tie): the device writes before loop 1 reads, the
# servo tick applies what loop 1 sent, perception sees the world after the servo tick moved it.
_DEVICE, _OPERATOR, _REMOTE, _PERCEPTION, _VIDEO = range(5)


@dataclass(frozen=True)
class _Stream:
    """A periodic event: due at offset_s + k · period_s, k = 0, 1, …"""

    kind: int
    period_s: float
    offset_s: float

    def due_s(self, k: int) -> float:
        return self.offset_s + k * self.period_s


class _LockstepPerception:
    """Perception on the robot's own world, a frame at a time: the camera, then `FramePipeline`."""

    def __init__(self, options: PerceptionOptions, scene: SceneConfig, world: PhysicalWorld):
        from dualtwin.camera.simulated import SimulatedD415

        self.pipeline = FramePipeline(options, scene)
        # Every D415 of perception (a scene's second one too), as the real-process path reads them.
        # SIMULATION ONLY: they render the physical world.
        self.cameras = [SimulatedD415(world, c) for c in options.cameras]
        for camera in self.cameras:
            camera.connect()
        self.report = PerceptionReport(
            priority="lock-step (in-process, simulated time)", known=options.known is not None
        )
        self.pending: list[np.ndarray] | None = None  # clouds for the next servo tick to apply
        self.pending_updates: list = []  # the known tools' ObjectUpdates, likewise
        self._detector_s: list[float] = []
        self.first_frame_s: float | None = None
        self._frame_s: list[float] = []
        self._camera_s: list[float] = []
        self._pipeline_s: list[float] = []
        self._joints_age_s: list[float] = []
        self._camera_s_by_camera: dict[str, list[float]] = {c.camera: [] for c in options.cameras}
        self._pipeline_s_by_camera: dict[str, list[float]] = {c.camera: [] for c in options.cameras}

    def frame(self, side: RemoteSide, now_s: float, last_servo_s: float) -> None:
        """Take and process one frame of the world as the last servo tick left it."""
        if side.last_joints is None:
            return
        self.first_frame_s = now_s if self.first_frame_s is None else self.first_frame_s
        started = time.perf_counter()  # the host's cost of a frame: it takes no simulated time
        frames = {}
        for camera in self.cameras:
            read_started = time.perf_counter()
            frames[camera.config.camera] = camera.read()
            self._camera_s_by_camera[camera.config.camera].append(time.perf_counter() - read_started)
        camera_done = time.perf_counter()
        joints = side.last_joints
        found, due = self.pipeline.process_frames(frames, joints.position_rad, joints.gripper, now_s)
        done = time.perf_counter()
        for name, seconds in self.pipeline.camera_pipeline_s.items():
            self._pipeline_s_by_camera[name].append(seconds)
        self.pending = due if due is not None else self.pending
        side.perception_frame()
        report = self.report
        report.frames += 1
        report.objects_last_seen = len(found)
        if self.pipeline.known is not None:
            updates = self.pipeline.take_object_updates()
            self.pending_updates.extend(updates)
            report.object_updates += len(updates)
            report.known_objects_seen = self.pipeline.known_objects
            if math.isfinite(self.pipeline.detector_s):  # it ran on this frame (its rate_hz)
                report.detector_frames += 1
                self._detector_s.append(self.pipeline.detector_s)
        self._camera_s.append(camera_done - started)
        self._pipeline_s.append(done - camera_done)
        self._frame_s.append(done - started)
        self._joints_age_s.append(now_s - last_servo_s)

    def apply(self, side: RemoteSide) -> None:
        """Hand the remote side the clouds that came since its last tick."""
        if self.pending is not None:
            side.set_foreign_clouds(self.pending)
            self.report.clouds_applied += 1
            self.report.last_clouds = self.pending
            self.pending = None
        for update in self.pending_updates:
            side.send_object_update(update)
        self.pending_updates.clear()

    def finish(self, end_s: float) -> PerceptionReport:
        """Return the report: frames per simulated second, the host's frame times (medians)."""
        report = self.report
        ran_s = end_s - self.first_frame_s if self.first_frame_s is not None else 0.0
        report.fps = round(report.frames / ran_s, 2) if ran_s > 0 else 0.0
        for name, samples in (
            ("frame_ms_median", self._frame_s),
            ("camera_ms_median", self._camera_s),
            ("pipeline_ms_median", self._pipeline_s),
            ("joints_age_ms_median", self._joints_age_s),
            ("detector_ms_median", self._detector_s),
        ):
            setattr(report, name, round(1000 * float(np.median(samples)), 2) if samples else math.nan)
        if report.detector_ms_median > 0:  # NaN when it never ran
            report.detector_fps = round(1000 / report.detector_ms_median, 1)
        report.cameras = camera_summaries(
            report, self._camera_s_by_camera, self._pipeline_s_by_camera, self.pipeline.camera_objects
        )
        return report

    def close(self) -> None:
        """Release the cameras and the DT2 copy."""
        for camera in self.cameras:
            camera.close()
        self.pipeline.close()


class _LockstepVideo:
    """The video feedback's camera on the robot's own world, a frame at a time, JPEG to the remote side."""

    def __init__(self, config: VideoFeedbackConfig, world: PhysicalWorld, clock: SimulatedClock):
        from dualtwin.camera.simulated import SimulatedD415

        self.config = config
        self.clock = clock
        self.camera = SimulatedD415(world)  # SIMULATION ONLY: renders the physical world
        self.camera.connect()

    def frame(self, side: RemoteSide) -> None:
        """Capture, encode and queue one frame of the world as the last servo tick left it."""
        if side.last_joints is not None:
            side.send_video_frame(encode_jpeg(self.camera.read_colour(), self.config), self.clock.wall_time())

    def close(self) -> None:
        """Release the camera."""
        self.camera.close()


@dataclass(eq=False)
class LockstepRun:
    """The parts of a running lock-step demo, for `LockstepHooks` to act on."""

    clock: SimulatedClock
    world: PhysicalWorld  # SIMULATION ONLY: the robot's physical world (its ground truth is for scoring)
    robot: SimulatedUR3
    remote: RemoteSide | None  # None: the remote side is down and the robot's controller runs on alone
    remote_transport: Transport  # the transport the remote side uses (its secure layer, on a keyed link)
    remote_inbound: Transport  # what is sent here arrives at the remote's end at once, past the emulator
    operator: OperatorSide
    config: DemoConfig
    # The in-memory ends of the link (the wire): `inject(data, source)` there plays a host on the path.
    operator_end: InMemoryTransport | None = None
    remote_end: InMemoryTransport | None = None
    operator_transport: Transport | None = None  # the transport the operator side uses
    # Makes the transport of a new remote process on the same end (a fresh secure layer: no session).
    new_remote_transport: Callable[[], Transport] | None = None

    def start_remote(self) -> RemoteSide:
        """Start a new remote side (a restarted process) on the same robot and link; return it.

        A new process's socket starts empty: what queued for the old one is dropped. On a keyed link it
        gets a new secure layer on the same end (the old one is dropped, not closed: closing it would
        close the end), which knows no session: the operator must make a new one.
        """
        if self.remote_end is not None:
            while self.remote_end.recv_from(0.0) is not None:
                pass
        else:
            while self.remote_transport.recv(0.0) is not None:
                pass
        if self.new_remote_transport is not None:
            self.remote_transport = self.new_remote_transport()
        self.remote = RemoteSide(self.config.remote, self.remote_transport, self.robot, clock=self.clock)
        self.remote.start()
        return self.remote


class LockstepHooks:
    """What an experiment does around a lock-step run's servo ticks; each method does nothing here."""

    def stylus(self, factory: Callable) -> Callable:
        """Return the stylus factory the run uses (given the one its config names)."""
        return factory

    def endpoint(self, side: str, endpoint, clock: SimulatedClock):
        """Return what side ("operator" or "remote") sends and receives datagrams through, given its end
        of the link (the operator's in the emulator) and the run's clock: what its secure layer sits on,
        or on an insecure link the side's transport itself (a wrapper then passes `send` and `recv` on)."""
        return endpoint

    def transport(self, side: str, transport: Transport) -> Transport:
        """Return the transport side uses (called again for each restarted remote side)."""
        return transport

    def started(self, run: LockstepRun) -> None:
        """Called once every part is built, before the first event."""

    def before_servo_tick(self, run: LockstepRun) -> None:
        """Called at each servo tick's time, before the remote side ticks (whether or not it is up)."""

    def after_servo_tick(self, run: LockstepRun) -> None:
        """Called after each servo tick (the remote side's, or the robot's alone while it is down)."""

    def remote_raised(self, run: LockstepRun, error: Exception) -> bool:
        """The remote side's tick raised `error`: return True to go on with the remote side down."""
        return False

    def operator_raised(self, run: LockstepRun, error: Exception) -> bool:
        """The operator side's tick raised `error`: return True to go on (its next tick runs as due)."""
        return False

    def remote_faulted(self, run: LockstepRun) -> None:
        """The remote side met a fatal fault in this tick (it stopped the robot): it is down from now on."""


def _virtual_stylus(config: DemoConfig) -> tuple[Callable, float]:
    """Return (the stylus factory, the run's duration: --duration, else the script's or recording's)."""
    if config.device == "touch":
        raise ConfigError(
            "--lockstep runs on simulated time, and a Geomagic Touch lives in real time: use "
            "--device spiral or replay:FILE, or drop --lockstep"
        )
    factory, natural_s = stylus_device(config.device, config.operator, config.speed_m_s)
    duration_s = config.duration_s if config.duration_s is not None else natural_s
    assert duration_s is not None  # spiral and replay have an end of their own
    return factory, duration_s


def run_lockstep(
    config: DemoConfig,
    report: Callable[[str], None] | None = None,
    stop=None,
    hooks: LockstepHooks | None = None,
) -> tuple[DemoSummary, np.ndarray]:
    """Run the demo in lock-step on simulated time; return (its summary, the robot's ink on the paper).

    The summary has the keys of `run_demo`'s (experiments/demo_summary.py), its remote figures those of
    the last remote side that ran. `report` gets a progress line every simulated second; a set `stop`
    ends the run early, with the summary of what ran; `hooks` act on the run as it goes.
    """
    hooks = hooks if hooks is not None else LockstepHooks()
    factory, duration_s = _virtual_stylus(config)
    factory = hooks.stylus(factory)
    clock = SimulatedClock()
    with contextlib.ExitStack() as resources:
        operator_end, remote_end = loopback_pair()
        resources.enter_context(remote_end)
        netem = config.link.netem()
        emulator = NetworkEmulator(operator_end, netem, clock) if netem is not None else None
        resources.enter_context(emulator if emulator is not None else operator_end)
        operator_wire = hooks.endpoint("operator", emulator if emulator is not None else operator_end, clock)
        remote_wire = hooks.endpoint("remote", remote_end, clock)
        operator_clock = OffsetClock(clock, config.operator_clock_offset_s)  # the operator host's wall clock
        key = config.security.key
        operator_transport: Transport = hooks.transport(
            "operator",
            operator_wire
            if key is None
            else SecureTransport(  # on the operator host's clock: its Inits carry its wall time
                operator_wire, key, LinkRole.INITIATOR, peer=remote_end.address, clock=operator_clock
            ),
        )

        def new_remote_transport() -> Transport:
            secure = (
                remote_wire
                if key is None
                else SecureTransport(remote_wire, key, LinkRole.RESPONDER, clock=clock)
            )
            return hooks.transport("remote", secure)

        remote_transport = new_remote_transport()
        recording = None
        if config.record is not None:  # --record: both sides into one file (experiments/demo_recording.py)
            recording = resources.enter_context(lockstep_recording(config, clock, operator_clock))
            operator_transport = recording[0].transport(operator_transport)
            remote_transport = recording[1].transport(remote_transport)
        world = PhysicalWorld(config.remote.scene, config.physical, wall_time=clock.wall_time)
        world.reserve_tip_record(duration_s)
        robot = resources.enter_context(SimulatedUR3(config.robot, world))
        remote = RemoteSide(config.remote, remote_transport, robot, clock=clock)
        remote.start()
        channel = resources.enter_context(HapticChannel.create(clock=clock))
        operator = OperatorSide(config.operator, operator_transport, channel, clock=operator_clock)
        resources.callback(operator.close)
        if recording is not None:
            operator.recording, remote.recording = recording
        if config.ros2 is not None:  # --ros2: each side's bridge on its own clock (its stamps)
            attach_operator(
                operator, resources.enter_context(ros2_session(config.ros2, "operator", operator_clock))
            )
            attach_remote(remote, resources.enter_context(ros2_session(config.ros2, "remote", clock)))
        if config.record_stylus is not None:
            capacity = int(duration_s * config.operator.loop_rate_hz) + 2
            operator.recorder = StylusRecorder(config.record_stylus, capacity=capacity)
        perception = None
        if config.perception is not None:
            perception = _LockstepPerception(config.perception, config.remote.scene, world)
            resources.callback(perception.close)
            remote.watch_perception()
        video = None
        if config.remote.video is not None:
            video = _LockstepVideo(config.remote.video, world, clock)
            resources.callback(video.close)
        run = LockstepRun(
            clock=clock,
            world=world,
            robot=robot,
            remote=remote,
            remote_transport=remote_transport,
            remote_inbound=operator_end,
            operator=operator,
            config=config,
            operator_end=operator_end,
            remote_end=remote_end,
            operator_transport=operator_transport,
            new_remote_transport=new_remote_transport,
        )
        last_remote = remote
        device = factory(clock=clock)
        device_config = DeviceLoopConfig()
        device_loop = DeviceLoop(device, channel, device_config, clock)
        device.connect()
        resources.callback(device.close)
        resources.callback(device_loop.zero_force)

        log = RemoteLog(int(duration_s * config.remote.servo_rate_hz) + 1, remote)
        servo_period_s = 1.0 / config.remote.servo_rate_hz
        streams = [
            _Stream(_DEVICE, 1.0 / device_config.rate_hz, 0.0),
            _Stream(_OPERATOR, 1.0 / config.operator.loop_rate_hz, SAMPLE_READ_OFFSET_S),
            _Stream(_REMOTE, servo_period_s, SAMPLE_READ_OFFSET_S + 0.5 * servo_period_s),
        ]
        if perception is not None and config.perception is not None:
            streams.append(_Stream(_PERCEPTION, 1.0 / config.perception.rate_hz, 0.0))
        if video is not None:
            streams.append(_Stream(_VIDEO, 1.0 / video.config.fps, 0.0))
        end_s = duration_s
        counts = [0] * len(streams)
        # The next event of each stream, (due, kind, stream): the heap's smallest is the earliest, a tie
        # going to the lower kind. Kinds are unique, so the stream index never takes part in the order.
        due_heap = [(stream.due_s(0), stream.kind, j) for j, stream in enumerate(streams)]
        heapq.heapify(due_heap)
        last_servo_s = 0.0
        teleop_from_tick: int | None = None  # the servo tick count at the first applied pose
        calibrated = False
        next_progress_s = 0.0
        pump = emulator.pump if emulator is not None else None
        hooks.started(run)
        # As the real loops run: the ticks free by refcount. No collection first: on simulated time a pause
        # makes nothing late, and that one collection is some 80 ms of the default run's 4 s.
        resources.enter_context(no_gc_pauses(collect=False))
        while True:
            t, kind, i = due_heap[0]
            if t >= end_s or (stop is not None and stop.is_set()):
                break
            clock.set(t)
            if pump is not None:
                pump()
            if kind == _DEVICE:
                device_loop.tick()  # on this scheduler's time: the loop's own deadline schedule is unused
                if not calibrated:
                    operator.calibrate()  # on the first sample, as the operator process does
                    calibrated = True
            elif kind == _OPERATOR:
                try:
                    operator.tick()
                except Exception as exc:
                    if not hooks.operator_raised(run, exc):
                        raise
                if report is not None and t >= next_progress_s:
                    report(operator.progress_line(t))
                    next_progress_s += PROGRESS_EVERY_S
            elif kind == _REMOTE:
                hooks.before_servo_tick(run)
                if run.remote is not last_remote and run.remote is not None:  # restarted by a hook
                    last_remote, teleop_from_tick = run.remote, None
                    log.attach(last_remote)
                remote = run.remote
                if remote is not None:
                    try:
                        remote.tick()
                    except Exception as exc:
                        if not hooks.remote_raised(run, exc):
                            raise
                        run.remote = remote = None
                    else:
                        if remote.faulted:  # it stopped the robot and ticks no more: its process ends
                            log.record(remote)
                            hooks.remote_faulted(run)
                            run.remote = remote = None
                if remote is None:
                    robot.advance(servo_period_s)  # no streamer: the controller holds on alone
                else:
                    if teleop_from_tick is None and remote.stats.pose_frames_applied:
                        teleop_from_tick = remote.stats.ticks
                    log.record(remote)
                    if perception is not None:
                        perception.apply(remote)
                last_servo_s = t
                hooks.after_servo_tick(run)
            elif kind == _PERCEPTION and perception is not None and run.remote is not None:
                perception.frame(run.remote, t, last_servo_s)
            elif kind == _VIDEO and video is not None and run.remote is not None:
                video.frame(run.remote)
            if pump is not None:
                pump()
            counts[i] += 1
            heapq.heapreplace(due_heap, (streams[i].due_s(counts[i]), kind, i))
        ran_s = end_s if not (stop is not None and stop.is_set()) else clock.now()
        if operator.recorder is not None:
            operator.recorder.save()
        op_report = operator_report(operator, operator_transport, ran_s)
        # Every tick runs on time on simulated time (no misses); teleoperation from the first applied pose.
        remote = last_remote
        stats = remote.stats
        if teleop_from_tick is not None:
            stats.teleop_ticks = stats.ticks - teleop_from_tick
            stats.teleop_s = stats.teleop_ticks * servo_period_s
        rem_report = build_remote_report(remote, run.remote_transport, ran_s, log, world)
        if perception is not None:
            rem_report.perception = perception.finish(ran_s)
        if recording is not None:
            recording[0].finish(operator_end_metadata(operator))
            recording[1].truth(rem_report.time_s, rem_report.physical_tip_m)  # EVALUATION ONLY
            recording[1].finish(remote_end_metadata(remote))
    return summarise(config, op_report, rem_report), rem_report.ink_xy_m
