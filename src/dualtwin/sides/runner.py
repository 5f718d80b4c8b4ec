"""Running a side as a whole program: its transport, emulator and devices, for the CLI and the demo.

`run_operator` owns the haptic device process and DT1; `run_remote` owns DT2 and the robot. Each takes
the emulator options of its end of the link. They return typed reports (sides/reports.py) of plain numbers
and arrays, so the demo can run them in separate processes and compute the summary from both.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dualtwin.camera.realsense import require_connected
from dualtwin.errors import ConfigError, DeviceError
from dualtwin.haptics.device_loop import DeviceProcess
from dualtwin.haptics.replay import StylusRecorder
from dualtwin.haptics.shm import HapticChannel
from dualtwin.link.netem import LinkImpairment, NetemConfig, NetworkEmulator
from dualtwin.link.ros2_bridge import Ros2Bridge, Ros2Options
from dualtwin.link.transport import Transport
from dualtwin.link.udp import UdpConfig, UdpTransport
from dualtwin.link.zenoh_transport import ZenohConfig, ZenohEnd, ZenohTransport, parse_endpoint
from dualtwin.perception.live_process import PerceptionOptions, PerceptionProcess
from dualtwin.robot.rtde_config import RtdeURConfig
from dualtwin.robot.rtde_process import RtdeProcessUR
from dualtwin.robot.shm_driver import ShmRobotDriver
from dualtwin.robot.sim_process import PhysicalTruth
from dualtwin.robot.simulated import SimulatedUR3, SimulatedUR3Config
from dualtwin.robot.state_record import RobotStateRecord
from dualtwin.runtime.clock import REAL_CLOCK, Clock
from dualtwin.runtime.gc_pauses import no_gc_pauses
from dualtwin.sides.console_feed import ConsoleChannels
from dualtwin.sides.console_link import ConsoleLink
from dualtwin.sides.operator import OperatorConfig, OperatorSide
from dualtwin.sides.recording import (
    RecordTo,
    SideRecorder,
    operator_end_metadata,
    recording_session,
    remote_end_metadata,
    start_metadata,
)
from dualtwin.sides.remote import RemoteConfig, RemoteSide
from dualtwin.sides.reports import OperatorReport, RemoteReport, operator_report, remote_report
from dualtwin.sides.ros2_feed import attach_operator, attach_remote, ros2_session
from dualtwin.sim.variant import PhysicalVariant
from dualtwin.sim.world import PhysicalWorld

if TYPE_CHECKING:
    from dualtwin.link.keys import LinkKey


@dataclass(frozen=True, kw_only=True)
class LinkOptions:
    """The emulated network at one end of the link (both directions), as the CLI flags give it."""

    rtt_ms: float = 0.0
    jitter_ms: float = 0.0
    loss: float = 0.0
    burst_p_good_to_bad: float = 0.0  # Gilbert–Elliott bursts on top of `loss`; 0: none
    burst_p_bad_to_good: float = 0.25  # mean burst length 1/p packets
    outages_s: tuple[tuple[float, float], ...] = ()  # cut the link in these windows (s since start)
    reorder: float = 0.0  # share of packets held back by reorder_extra_delay_ms, so later ones overtake
    reorder_extra_delay_ms: float = 5.0
    duplicate: float = 0.0  # share of delivered packets that arrive twice
    seed: int = 0

    def netem(self) -> NetemConfig | None:
        """Return the emulator config, or None when the link is not impaired at all."""
        if not (
            self.rtt_ms
            or self.jitter_ms
            or self.loss
            or self.burst_p_good_to_bad
            or self.outages_s
            or self.reorder
            or self.duplicate
        ):
            return None

        def one_way(seed: int) -> LinkImpairment:
            return LinkImpairment(
                delay_ms=self.rtt_ms / 2,
                jitter_ms=self.jitter_ms,
                loss=self.loss,
                burst_p_good_to_bad=self.burst_p_good_to_bad,
                burst_p_bad_to_good=self.burst_p_bad_to_good,
                outages_s=self.outages_s,
                reorder=self.reorder,
                reorder_extra_delay_ms=self.reorder_extra_delay_ms,
                duplicate=self.duplicate,
                seed=seed,
            )

        return NetemConfig(outgoing=one_way(self.seed), incoming=one_way(self.seed + 1))


@dataclass(frozen=True, kw_only=True)
class LinkSecurity:
    """How a side's end of the link is secured: a pre-shared key, or, only when asked, not at all.

    With a key, the side's datagrams are sealed (authenticated and encrypted) by link/secure.py's
    `SecureTransport`, and it accepts only its authenticated peer's. Without one (`insecure=True`, the
    CLI's `--insecure`), plain datagrams go both ways and any sender that reaches the port is accepted.
    Exactly one of the two must be chosen: there is no default, so that no caller is insecure by omission.
    """

    key: LinkKey | None = None
    insecure: bool = False

    def __post_init__(self) -> None:
        if (self.key is None) != self.insecure:
            raise ConfigError(
                "link security: give a key (LinkSecurity(key=load_key_file(PATH)); make one with "
                "`dualtwin keygen --out PATH`) or insecure=True for an unauthenticated link, not "
                + ("both" if self.insecure else "neither")
            )

    @property
    def authenticated(self) -> bool:
        """Whether the link authenticates its peer (a key was given)."""
        return self.key is not None


INSECURE = LinkSecurity(insecure=True)
"""An unauthenticated link: for tests on one host, and for `--insecure`."""


def open_transport(
    udp: UdpConfig | ZenohConfig,
    link: LinkOptions,
    security: LinkSecurity,
    *,
    initiator: bool | None = None,
) -> Transport:
    """Return the side's transport: UDP (or Zenoh, for a `ZenohConfig`), in the emulator when the link
    options impair it, sealed by the secure layer when the security has a key (the emulator then impairs
    sealed datagrams, as a network would). The operator initiates the handshake (udp has a remote, or is
    Zenoh's operator end); the remote side responds."""
    if security.key is not None:  # the secure layer picks the peer, from authenticated datagrams only
        udp = dataclasses.replace(udp, learn_peer=False)
    bottom: UdpTransport | ZenohTransport
    if isinstance(udp, ZenohConfig):
        bottom = ZenohTransport(udp)
        is_initiator = udp.end is ZenohEnd.OPERATOR if initiator is None else initiator
    else:
        bottom = UdpTransport(udp)
        is_initiator = udp.remote_host is not None if initiator is None else initiator
    netem = link.netem()
    transport: Transport = NetworkEmulator(bottom, netem) if netem is not None else bottom
    if security.key is None:
        return transport
    from dualtwin.link.secure import LinkRole, SecureTransport

    try:
        return SecureTransport(
            transport,  # type: ignore[arg-type]  (UdpTransport and NetworkEmulator are DatagramEndpoints)
            security.key,
            LinkRole.INITIATOR if is_initiator else LinkRole.RESPONDER,
            peer=bottom.peer_address if is_initiator else None,
        )
    except BaseException:
        transport.close()
        raise


def udp_of(transport: Transport) -> UdpTransport | None:
    """Return the UdpTransport at the bottom of a stack of wrappers (emulator, secure layer), or None."""
    while not isinstance(transport, UdpTransport):
        inner = getattr(transport, "inner", None)
        if inner is None:
            return None
        transport = inner
    return transport


def meeting_address(transport: Transport) -> tuple[str, int]:
    """Return (host, port) where the other side reaches this one: the UDP socket's bound address, or the
    endpoint a Zenoh end listens on (or the router it is a client of)."""
    udp = udp_of(transport)
    if udp is not None:
        return udp.local_address
    while not isinstance(transport, ZenohTransport):
        transport = getattr(transport, "inner", None)  # type: ignore[assignment]
        assert transport is not None, "the side runs on UDP or Zenoh"
    _, host, port = parse_endpoint(transport.endpoint)
    return host.strip("[]"), port


def run_operator(
    config: OperatorConfig,
    device_factory: Callable,
    udp: UdpConfig | ZenohConfig,
    link: LinkOptions,
    security: LinkSecurity,
    duration_s: float,
    progress: Callable[[str], None] | None = None,
    record_stylus: str | Path | None = None,
    stop=None,
    loop_done: Callable[[], None] | None = None,
    clock: Clock = REAL_CLOCK,
    console: ConsoleChannels | None = None,
    record: RecordTo | None = None,
    ros2: Ros2Options | None = None,
) -> OperatorReport:
    """Run the operator side for duration_s: device loop process, loop 1, the link; return its report.

    `clock` is the side's (the real one; an OffsetClock of it plays a host whose wall clock is off).
    With `console` (the browser console session's segments, which it created), loop 1 feeds the console
    and takes its commands (sides/console_link.py).

    With record_stylus, the stylus stream that loop 1 used is written there (haptics/replay.py's format).
    A set `stop` event ends the run early, with the report of what ran. `loop_done` is called as soon as
    loop 1 (and so the pose stream) ends, before the device process and the report are wound up.
    With `record` (`--record`), the side's session goes into an MCAP file (sides/recording.py).
    With `ros2` (`--ros2`), the side publishes to the local ROS 2 graph, read-only (sides/ros2_feed.py).
    `udp` is the socket's config, or a `ZenohConfig` (its operator end) for the link over Zenoh.
    """
    if duration_s <= 0:
        raise ConfigError(f"duration must be positive, got {duration_s} s")
    with (
        open_transport(udp, link, security) as transport,
        HapticChannel.create() as channel,
        recording_session(record, "operator", clock) as recorder,
        ros2_session(ros2, "operator", clock) as bridge,
    ):
        # DT1 (and its first compile) is built before the device starts, so a scripted or replayed
        # stylus, whose time starts at connect(), is not already seconds into its motion at calibration.
        side = OperatorSide(config, transport, channel, clock)
        if recorder is not None:
            recorder.metadata("operator", start_metadata(config, security))
            side.transport, side.recording = recorder.transport(transport), recorder
        attach_operator(side, bridge)
        if record_stylus is not None:
            side.recorder = StylusRecorder(record_stylus, capacity=int(duration_s * config.loop_rate_hz) + 2)
        try:
            if console is not None:
                side.console = ConsoleLink.attach(console)
            with DeviceProcess(device_factory, channel.name):
                report = _run_operator_side(side, transport, duration_s, progress, stop, loop_done)
            if recorder is not None:
                recorder.finish(operator_end_metadata(side))
            return report
        finally:
            side.close()
            if side.console is not None:
                side.console.close()


def _run_operator_side(
    side: OperatorSide,
    transport: Transport,
    duration_s: float,
    progress: Callable[[str], None] | None,
    stop,
    loop_done: Callable[[], None] | None = None,
) -> OperatorReport:
    """Calibrate on the first stylus sample, run loop 1 for duration_s, save any recording; the report."""
    side.calibrate()
    try:
        side.run(duration_s, progress=progress, stop=stop)
    finally:
        if loop_done is not None:
            loop_done()
    if side.recorder is not None:
        side.recorder.save()
    return operator_report(side, transport, side.stats.loop_s)


def run_remote(
    config: RemoteConfig,
    robot_config: SimulatedUR3Config,
    udp: UdpConfig | ZenohConfig,
    link: LinkOptions,
    security: LinkSecurity,
    duration_s: float,
    stop=None,
    ready: Callable[[tuple[str, int]], None] | None = None,
    perception: PerceptionOptions | None = None,
    physical: PhysicalVariant | None = None,
    robot_process: str | None = None,
    real_robot: RtdeURConfig | None = None,
    record: RecordTo | None = None,
    ros2: Ros2Options | None = None,
) -> RemoteReport:
    """Run the remote side with the simulated UR3 (or `real_robot`) until duration_s passes or stop is set.

    With `perception`, the foreign-object pipeline runs in its own process (perception/live_process.py)
    on the simulated D415 of the robot's world: each tick publishes the measured joints to it and applies
    the clouds it sends, and the known tools' updates when its `known` detector is on (loaded here first,
    so that a bad model file is an error before the robot starts). It is up before `ready` is called; if
    it fails, the run ends with a DeviceError.
    The robot's world is a PhysicalWorld of the remote's scene with the `physical` variant (a scene file's
    [physical]; the default variant if None).

    With `robot_process` (the channel name of a running robot/sim_process.py RobotProcess, which its owner
    made: the demo or an evaluation), the robot is that process, driven over shared memory as a real UR is
    over RTDE, and its own watchdog stops it if this side hangs or dies; robot_config and physical are the
    robot process's (RobotProcessConfig), so `physical` must be None. The report then has no ground truth
    (the robot process's owner has it: `with_physical_truth`). Perception needs the robot's world in this
    process for now: with robot_process it is a ConfigError.

    With `config.video` (the video-feedback baseline) the camera runs in that same process, in a
    video-only mode when perception is off, and its JPEG frames go to the servo loop, which sends them.

    With `real_robot`, the robot is a real UR through ur_rtde (robot/rtde.py `RtdeUR`, in a process of its
    own: robot/rtde_process.py, so that its crash is a fault here), served at its controller's rate;
    robot_config and physical (the simulated world's) do not apply, and the report has no ground truth.
    Perception and the video then read the cell's RealSenses (the options' cameras are
    RealSenseD415Configs, else a ConfigError): DT2, posed from the real robot's measured joints, is
    rendered at each camera's calibrated pose (the scene's) with the device's intrinsics.

    With `record` (`--record`), the side's session goes into an MCAP file (sides/recording.py).
    With `ros2` (`--ros2`), the side publishes to the local ROS 2 graph, read-only (sides/ros2_feed.py).
    `udp` is the socket's config, or a `ZenohConfig` (its remote end) for the link over Zenoh; `ready` gets
    the (host, port) where the operator reaches this side (`meeting_address`).
    """
    if perception is not None and perception.known is not None:
        perception.known.load_detector()  # a bad model or class file fails here, before any robot starts
    with (
        recording_session(record, "remote", REAL_CLOCK) as recorder,
        ros2_session(ros2, "remote", REAL_CLOCK) as bridge,
    ):
        if recorder is not None:
            recorder.metadata("remote", start_metadata(config, security))
        args = (config, robot_config, udp, link, security, duration_s, stop, ready, perception, physical)
        return _run_remote_recorded(*args, robot_process, real_robot, recorder, bridge)


def _run_remote_recorded(
    config: RemoteConfig,
    robot_config: SimulatedUR3Config,
    udp: UdpConfig | ZenohConfig,
    link: LinkOptions,
    security: LinkSecurity,
    duration_s: float,
    stop,
    ready: Callable[[tuple[str, int]], None] | None,
    perception: PerceptionOptions | None,
    physical: PhysicalVariant | None,
    robot_process: str | None,
    real_robot: RtdeURConfig | None,
    recorder: SideRecorder | None,
    bridge: Ros2Bridge | None = None,
) -> RemoteReport:
    """run_remote's body, with its recorder (None: not recording) and ROS 2 bridge (None: off)."""
    if real_robot is not None:
        return _run_remote_on_rtde(
            config, udp, link, security, duration_s, stop, ready, perception, real_robot, recorder, bridge
        )
    if robot_process is not None:
        return _run_remote_on_robot_process(
            config,
            udp,
            link,
            security,
            duration_s,
            stop,
            ready,
            perception,
            physical,
            robot_process,
            recorder,
            bridge,
        )
    with contextlib.ExitStack() as resources:
        transport = resources.enter_context(open_transport(udp, link, security))
        world = PhysicalWorld(config.scene, physical)
        world.reserve_tip_record(duration_s)
        robot = resources.enter_context(SimulatedUR3(robot_config, world))
        state_record: RobotStateRecord | None = None
        perception_process: PerceptionProcess | None = None
        camera_options = _camera_process_options(perception, config)
        if camera_options is not None:
            # Started first, so that it builds its worlds while DT2 and RMPflow load here.
            state_record = resources.enter_context(RobotStateRecord.create(sim_world_nq=world.model.nq))
            perception_process = resources.enter_context(
                PerceptionProcess(camera_options, config.scene, world.variant, state_record.name)
            )
        side = RemoteSide(config, transport, robot)
        side.start()
        if perception_process is not None and state_record is not None and side.last_joints is not None:
            state_record.publish(side.last_joints, world.data.qpos, world.time_s)  # its first frame's pose
            perception_process.wait_ready()
        report = _run_remote_side(
            side,
            transport,
            world,
            duration_s,
            stop,
            ready,
            state_record,
            perception_process,
            recorder,
            bridge,
        )
        if perception_process is not None:
            camera_report = perception_process.stop()
            report.perception = camera_report if perception is not None else None  # video only: none
        return report


def _camera_process_options(perception: PerceptionOptions | None, config: RemoteConfig):
    """The options of the remote's camera process: perception's, with the video feedback when it is on;
    video-only options when only the video is on; None when neither is."""
    if config.video is None:
        return perception
    if perception is None:
        return PerceptionOptions(detect_foreign=False, video=config.video)
    return dataclasses.replace(perception, video=config.video)


def _run_remote_on_robot_process(
    config: RemoteConfig,
    udp: UdpConfig | ZenohConfig,
    link: LinkOptions,
    security: LinkSecurity,
    duration_s: float,
    stop,
    ready: Callable[[tuple[str, int]], None] | None,
    perception: PerceptionOptions | None,
    physical: PhysicalVariant | None,
    robot_process: str,
    recorder: SideRecorder | None = None,
    bridge: Ros2Bridge | None = None,
) -> RemoteReport:
    """run_remote with the robot in its own process (robot/sim_process.py), attached by channel name."""
    if config.video is not None:
        raise ConfigError(
            "video feedback with the robot in its own process (robot_process) is not supported yet: the "
            "simulated camera needs the robot's world in the remote's process. Run without robot_process"
        )
    if perception is not None:
        raise ConfigError(
            "perception with the robot in its own process (robot_process) is not supported yet: the "
            "simulated camera needs the robot's world in the remote's process. Run without robot_process "
            "for foreign-object detection"
        )
    if physical is not None:
        raise ConfigError(
            "with robot_process the physical world is the robot process's: give its variant to "
            "RobotProcessConfig(physical=...), and physical=None here"
        )
    with contextlib.ExitStack() as resources:
        # No collection from before the robot is served until it is stopped: one after the loop's end (all
        # it kept frozen) would be a pause the robot's watchdog takes for a hung remote (_run_remote_on_rtde).
        resources.enter_context(no_gc_pauses())
        transport = resources.enter_context(open_transport(udp, link, security))
        robot = resources.enter_context(ShmRobotDriver(robot_process))
        side = RemoteSide(config, transport, robot)
        side.start()
        report = _run_remote_side(
            side, transport, None, duration_s, stop, ready, None, None, recorder, bridge
        )
        if not side.faulted:  # a fault stopped it already (or its driver failed: the watchdog is left)
            robot.stop()  # a run that ends well leaves the arm stopped on purpose, not to its watchdog
        return report


def _run_remote_on_rtde(
    config: RemoteConfig,
    udp: UdpConfig | ZenohConfig,
    link: LinkOptions,
    security: LinkSecurity,
    duration_s: float,
    stop,
    ready: Callable[[tuple[str, int]], None] | None,
    perception: PerceptionOptions | None,
    real_robot: RtdeURConfig,
    recorder: SideRecorder | None = None,
    bridge: Ros2Bridge | None = None,
) -> RemoteReport:
    """run_remote on a real UR: connected first, so that the servo loop runs at its controller's rate.

    Perception and the video feedback (their options' cameras are RealSenseD415Configs: the real cell's)
    run in the camera process, up and its devices streaming before the robot connects; it is stopped
    after the robot is closed, so that its stopping never delays the robot's.
    """
    camera_options = _real_camera_options(perception, config)
    with contextlib.ExitStack() as resources:
        # The controller's watchdog (10 Hz by default) stops the program when no input comes for 100 ms. The
        # collection the side's loop keeps out would otherwise run as that loop ends, between servoStop and
        # stopScript: measured here, that pause (all the loop kept frozen, some 100 ms) let the watchdog end
        # the program first, 1 clean stop in 8 under load. So collection stays out until the robot is closed.
        resources.enter_context(no_gc_pauses())
        transport = resources.enter_context(open_transport(udp, link, security))
        state_record, camera_process = _start_real_camera_process(resources, camera_options, config)
        # ur_rtde in a child process of its own: a crash inside it is a DeviceError here, a fault the
        # operator side is told of, not the end of this side. This thread, the servo loop's, connects it.
        robot = resources.enter_context(RtdeProcessUR(real_robot))
        rate_hz = robot.servo_rate_hz
        # The state rate must divide the servo rate: the nearest divisor of a CB3's 125 Hz to 100 Hz is 125.
        state_rate_hz = rate_hz / max(1, round(rate_hz / config.state_rate_hz))
        config = dataclasses.replace(config, servo_rate_hz=rate_hz, state_rate_hz=state_rate_hz)
        side = RemoteSide(config, transport, robot)
        side.start()
        report = _run_remote_side(
            side, transport, None, duration_s, stop, ready, state_record, camera_process, recorder, bridge
        )
        if not side.faulted:
            robot.stop()  # a run that ends well leaves the arm stopped on purpose (close() stops the script)
    # The robot is closed (its child's last status taken); the camera process stopped as the stack unwound.
    report.rtde = robot.report
    if camera_process is not None:
        report.perception = camera_process.report if camera_process.options.detect_foreign else None
    return report


def _real_camera_options(perception: PerceptionOptions | None, config: RemoteConfig):
    """The camera process's options beside a real robot (`_camera_process_options`), checked to read
    RealSense cameras: a simulated camera would see a simulated world, which a real robot has not."""
    options = _camera_process_options(perception, config)
    if options is not None and not options.real_cameras:
        raise ConfigError(
            "perception and the video feedback beside a real UR read its RealSense cameras: give "
            "PerceptionOptions RealSenseD415Configs (camera/scene_cameras.py realsense_d415_configs; the "
            "CLI's --camera realsense), not the simulated D415's"
        )
    return options


def _start_real_camera_process(resources: contextlib.ExitStack, options, config: RemoteConfig):
    """Start the camera process on the real cell's RealSenses and wait until it streams (its devices
    checked first, so that a missing one is said before anything starts); (None, None) without options."""
    if options is None:
        return None, None
    require_connected(options.cameras)
    state_record = resources.enter_context(RobotStateRecord.create(sim_world_nq=0))  # no simulated world
    process = resources.enter_context(PerceptionProcess(options, config.scene, None, state_record.name))
    process.wait_ready()  # before the robot connects: its servo loop must not wait on the camera's start
    return state_record, process


def with_physical_truth(report: RemoteReport, truth: PhysicalTruth) -> RemoteReport:
    """Return the remote's report with the ground truth of a robot process (EVALUATION ONLY) filled in.

    For the owner of a RobotProcess, whose remote ran with `robot_process`: `truth` is what the robot
    process's `stop()` (its `.truth`) or `truth()` returned.
    """
    return dataclasses.replace(
        report,
        time_s=truth.tip.wall_time_s.copy(),
        physical_tip_m=truth.tip.position_m.copy(),
        ink_xy_m=truth.marks.position_m[:, :2].copy(),
    )


def _run_remote_side(
    side: RemoteSide,
    transport: Transport,
    world: PhysicalWorld | None,
    duration_s: float,
    stop,
    ready: Callable[[tuple[str, int]], None] | None,
    state_record: RobotStateRecord | None,
    perception: PerceptionProcess | None,
    recorder: SideRecorder | None = None,
    bridge: Ros2Bridge | None = None,
) -> RemoteReport:
    """Run the servo loop for duration_s, logging the measured-joint tool tip; return the report.

    The true tip is the world's own record, copied into the report at the end: the loop never reads it
    (nor does the recording, which gets it from the report: evaluation only).
    """
    if recorder is not None:
        side.transport, side.recording = recorder.transport(side.transport), recorder
    attach_remote(side, bridge)
    log = RemoteLog(int(duration_s * side.config.servo_rate_hz) + 1, side)
    world_state = world.data if world is not None else None  # SIMULATION ONLY: for the perception camera

    def record(s: RemoteSide) -> None:
        log.record(s)
        if perception is not None and state_record is not None and s.last_joints is not None:
            if world_state is not None:
                state_record.publish(s.last_joints, world_state.qpos, world_state.time)
            else:  # a real robot: its measured joints alone (its camera is a real one)
                state_record.publish(s.last_joints)
            frames = perception.report.frames
            try:
                clouds = perception.poll()
            except DeviceError as exc:  # the perception process died: a fatal fault
                s.fault(f"perception failed: {exc}")
                return
            if perception.report.frames != frames:  # a frame was processed, new clouds or not
                s.perception_frame()
            if clouds is not None:
                s.set_foreign_clouds(clouds)
            for update in perception.take_object_updates():  # the known tools' (detector on)
                s.send_object_update(update)
            if s.config.video is not None and (video := perception.take_video()) is not None:
                s.send_video_frame(*video)

    if perception is not None and perception.options.detect_foreign:
        side.watch_perception()

    if ready is not None:
        ready(meeting_address(transport))
    t0 = side.clock.now()
    side.run(duration_s, stop=stop, on_tick=record)
    report = build_remote_report(side, transport, side.clock.now() - t0, log, world)
    if recorder is not None:
        if world is not None:
            recorder.truth(report.time_s, report.physical_tip_m)  # EVALUATION ONLY
        recorder.finish(remote_end_metadata(side))
    return report


def build_remote_report(
    side: RemoteSide, transport: Transport, elapsed_s: float, log: RemoteLog, world: PhysicalWorld | None
) -> RemoteReport:
    """Return the remote's report: its per-tick log, and (evaluation only) the world's true tip and ink.

    Without a world in this process (the robot in its own), the ground truth is left empty.
    """
    if world is not None:
        tip_record = world.ground_truth.tip_record()
        time_s, tip_m = tip_record.wall_time_s, tip_record.position_m
        ink_xy_m = world.ground_truth.marks().position_m[:, :2]
    else:
        time_s, tip_m, ink_xy_m = np.zeros(0), np.zeros((0, 3)), np.zeros((0, 2))
    return remote_report(
        side,
        transport,
        elapsed_s,
        time_s=time_s,
        physical_tip_m=tip_m,
        holding=log.holding[: log.count],
        ink_xy_m=ink_xy_m,
        tick_time_s=log.time_s[: log.count],
        measured_tip_m=log.measured_tip_m[: log.count],
    )


class RemoteLog:
    """The remote side's own log, a row per servo tick: wall time (its clock), measured-joint tip, hold.

    The measured-joint tip is DT2's pen tip, DT2 being synced to the measured joints each tick: the tip
    computed with the twins' nominal kinematics, all a real deployment can compute.
    """

    def __init__(self, capacity: int, side: RemoteSide):
        self.time_s = np.zeros(capacity)
        self.measured_tip_m = np.zeros((capacity, 3))
        self.holding = np.zeros(capacity, dtype=bool)
        self.count = 0
        self.attach(side)

    def attach(self, side: RemoteSide) -> None:
        """Log this side from the next row on (a restarted remote side, on the same robot)."""
        self._wall_time = side.clock.wall_time
        self._dt2_tip = side.twin.data.site_xpos[side.twin.model.site("pen_tip").id]  # a view

    def record(self, side: RemoteSide) -> None:
        """Append this tick's row (dropped once the log is full)."""
        i = self.count
        if i < len(self.time_s):
            self.time_s[i] = self._wall_time()
            self.measured_tip_m[i] = self._dt2_tip
            self.holding[i] = side.stats.holding
            self.count += 1
