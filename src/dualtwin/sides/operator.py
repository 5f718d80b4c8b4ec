"""OperatorSide: loop 1 (stylus → DT1 at 1 kHz, DT1's contact → stylus force) and its end of loop 2.

Each tick: read the newest stylus sample from shared memory, map it (home, clutch, scaling) to a tool
target, run RMPflow and DT1's physics one step, write DT1's pen-tip force back for the device loop; send
DT1's commanded tool pose as a PoseFrame when the send-on-delta stream says so (sides/pose_stream.py: DT1
off the remote's prediction, a discrete field changed, or the keepalive is due; at most pose_rate_hz; a due
keepalive goes as the small PoseKeepalive once a robot state acknowledged the last full frame), or with
fixed_rate every 1/pose_rate_hz; take in the RobotState that came back and keep the measured robot's
tool pose beside DT1's (the drift an operator should see). Loop 1 never waits on the network.

Re-engaging after a hold: when the remote reports that its watchdog holds the robot (the link was cut),
the operator side acts as if the clutch were pressed with DT1's target on the robot's measured tool pose:
DT1 glides back to where the robot stopped and waits there, so the poses sent come back near the robot,
which is what the remote needs to resume without a jump. Once the remote reports it follows again, the
map is re-anchored at the stylus's current pose (the hand's travel meanwhile is absorbed, as after a
clutch) and the operator is in control again. The same holds whatever the remote holds for (link,
deadman, perception).

Faults: when no new stylus sample came for stylus_timeout_s (the device process died or hangs) the pose
stream stops, so the remote holds the robot; it starts again with the samples. An exception in loop 1
sends the remote a fault (it stops the robot) before it propagates.

Drift monitor: each robot state names the newest pose the robot follows; the robot's tip (from its
joints) is compared with DT1's tip when that pose was sent, less the robot controller's own lag
(drift_lag_s), so a robot that follows its target at the expected lag reads no drift whatever the link's
delay. Over drift_threshold_mm the operator is told (a log line and the progress line) until it is back.

Clocks: this side starts the heartbeat exchange (link/heartbeats.py) at its first tick and keeps an
estimate of the remote's clock offset and the RTT (`stats.remote_clock_offset_ms`, `stats.clock_rtt_ms`).
Nothing here compares the remote's timestamps with this clock (the drift monitor goes by pose seq); the
report carries the offset where it is measurably non-zero, so the two sides' logs can be put on one time
axis (experiments/demo_summary.py).

Console: with `console` set (a ConsoleLink, sides/console_link.py), each tick takes the browser console's
commands (scaling preset, home, stop/resume, the page's buttons) before the sample is used, and every
~33 ms writes the scene for it; with None, none of it runs.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from dualtwin.errors import ConfigError, DeviceError, LinkError
from dualtwin.haptics.deadman import DeadmanConfig
from dualtwin.haptics.device import HapticState
from dualtwin.haptics.force import ForceRenderer, ForceRendererConfig, wall_penetration
from dualtwin.haptics.replay import StylusRecorder
from dualtwin.haptics.shm import HapticChannel
from dualtwin.link.chunks import PointCloudAssembler
from dualtwin.link.heartbeats import HeartbeatExchange
from dualtwin.link.messages import (
    CLOUD_CHUNKS,
    CloudAck,
    CloudApplied,
    Heartbeat,
    ObjectUpdate,
    PoseFrame,
    PoseKeepalive,
    RobotState,
    Role,
    SafetyLimits,
    VideoChunk,
    decode,
    encode,
    now_us,
    seq_is_newer,
)
from dualtwin.link.transport import Transport
from dualtwin.motion.distance_field import CloudDistanceField
from dualtwin.motion.distance_field_builder import DistanceFieldBuilder, builds_in_background
from dualtwin.motion.mapping import SCALING_PRESETS, MotionMapper, MotionMapperConfig, ToolTarget
from dualtwin.motion.rmpflow import RmpFlow
from dualtwin.motion.safety import Fence
from dualtwin.motion.safety_config import ConvexPolytope, FenceBox, SafetyConfig
from dualtwin.perception.foreign import voxel_downsample
from dualtwin.perception.tool_placement import ToolPlacement
from dualtwin.runtime.clock import REAL_CLOCK, Clock
from dualtwin.runtime.deadline import REAL_TIME_MISSED_RATIO, DeadlineLoop
from dualtwin.runtime.gc_pauses import no_gc_pauses
from dualtwin.sides.dt1_rules import (
    DT1_ACCEL_SHARE,
    angle_rad,
    change_fraction,
    glide_step_m,
    held_off_gap,
    tip_step_scale,
)
from dualtwin.sides.pose_stream import PoseStream, PoseStreamConfig, SendReason
from dualtwin.sides.video_receiver import VideoReceiver
from dualtwin.spatial import Pose, matrix_to_quat, quat_z_axis
from dualtwin.twin.scene_config import SceneConfig
from dualtwin.twin.twin import DigitalTwin

DISPLAY_VOXEL_M = 0.01  # DT1 shows the foreign cloud as spheres of this size
# Datagrams one loop-1 tick takes in at most: the remote sends a few a millisecond at most (states, cloud
# chunks, heartbeats), and a flood costs a 1 kHz tick a bounded time (the kernel drops the rest).
MAX_DATAGRAMS_PER_TICK = 32
LINK_SILENT_S = 0.3  # no robot state for this long: tell the operator
# No update for a known tool this long (its 1 Hz keepalive missed three times): DT1 shows it stale.
KNOWN_TOOL_SILENT_S = 3.0
CALIBRATED_EVENT = "calibrated"  # the recording's event of the sample the mapping was anchored to
FAULT_FRAME_COPIES = 3  # a fault is sent this many times: one lost datagram must not hide it
_TIP_RING_TICKS = 4096  # DT1's tips kept for the drift monitor: 4 s at 1 kHz, more than any lag it takes
_SEQ_RING = 1024  # pose seq → the tick that sent it, for the last 10 s at 100 Hz
# Loop 1 ticks this long after each of the device loop's deadlines (when both run at the same rate), by
# which time the device has woken and written its sample: measured wake-up + write ≈ 0.1 ms here.
SAMPLE_READ_OFFSET_S = 0.2e-3
# ...and if the device is late (a busy machine), waits for its sample this long at most, polling.
SAMPLE_WAIT_S = 0.5e-3
SAMPLE_POLL_S = 50e-6
_PRESET_INDEX = {name: i for i, name in enumerate(SCALING_PRESETS)}  # micro 0, normal 1, macro 2; 3 custom

if TYPE_CHECKING:
    from dualtwin.sides.console_link import ConsoleLink
    from dualtwin.sides.recording import SideRecorder

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class OperatorConfig:
    """How the operator side runs: loop-1 rate, pose stream, motion scaling, evaluation log size."""

    scene: SceneConfig = field(default_factory=SceneConfig)
    loop_rate_hz: float = 1000.0
    pose_rate_hz: float = 100.0  # the highest pose rate; with fixed_rate, the rate of every pose
    # Send every pose at pose_rate_hz (the paper's stream; the experiments' choice) instead of on change.
    fixed_rate: bool = False
    pose_stream: PoseStreamConfig = field(default_factory=PoseStreamConfig)  # the send-on-delta thresholds
    scaling: str | float = "normal"
    force: ForceRendererConfig = field(default_factory=ForceRendererConfig)  # its geofence stops DT1 too
    log_capacity_s: float = 900.0  # how much of the run the evaluation log keeps (DT1 tip at loop rate)
    # No new stylus sample this long: the device loop died or hangs, stop the poses. 0.2 s: 200 samples
    # missed, beyond any stall a busy laptop gives a 1 kHz loop (50 ms tripped under load on 2 cores).
    stylus_timeout_s: float = 0.2
    drift_threshold_mm: float = 3.0  # tell the operator when the robot is this far from where DT1 was
    drift_lag_s: float = 0.05  # the robot controller's lag behind its target (servoj lookahead 0.05 s)
    deadman: DeadmanConfig = field(default_factory=DeadmanConfig)  # the stylus stream's bit by default
    # DT1's tip this far (m) or less behind its goal is free space: RMPflow's own lag behind a moving goal
    # (under 1 mm at the hand's speeds). Beyond it, held off by an obstacle or by the remote's limits, the
    # hand feels the rest of the gap as the wall's spring.
    held_off_deadband_m: float = 0.002

    def __post_init__(self) -> None:
        if not 100.0 <= self.loop_rate_hz <= 2000.0:
            raise ConfigError(f"loop_rate_hz must be in [100, 2000] Hz, got {self.loop_rate_hz}")
        if not 1.0 <= self.pose_rate_hz <= min(1000.0, self.loop_rate_hz):
            raise ConfigError(
                f"pose_rate_hz must be in [1, 1000] Hz and ≤ loop_rate_hz, got {self.pose_rate_hz}"
            )
        ratio = self.loop_rate_hz / self.pose_rate_hz
        if abs(ratio - round(ratio)) > 1e-9:
            raise ConfigError(
                f"pose_rate_hz ({self.pose_rate_hz}) must divide loop_rate_hz ({self.loop_rate_hz}): "
                "e.g. 100, 125, 200, 250, 500 or 1000 at 1 kHz"
            )
        if not self.fixed_rate and 1.0 / self.pose_rate_hz > self.pose_stream.keepalive_s + 1e-9:
            raise ConfigError(
                f"at pose_rate_hz {self.pose_rate_hz:g} a pose goes at most every "
                f"{1000 / self.pose_rate_hz:g} ms, longer than the keepalive the remote's watchdog needs "
                f"({1000 * self.pose_stream.keepalive_s:g} ms): raise pose_rate_hz, or send at a fixed rate"
            )
        MotionMapperConfig(scaling=self.scaling)  # validates the scaling
        if not 0.005 <= self.stylus_timeout_s <= 1.0:
            raise ConfigError(f"stylus_timeout_s must be in [0.005, 1] s, got {self.stylus_timeout_s}")
        if not self.drift_threshold_mm > 0:
            raise ConfigError(f"drift_threshold_mm must be positive, got {self.drift_threshold_mm}")
        if not 0.0 <= self.drift_lag_s <= 1.0:
            raise ConfigError(f"drift_lag_s must be in [0, 1] s, got {self.drift_lag_s}")
        if not 0.0 <= self.held_off_deadband_m <= 0.05:
            raise ConfigError(f"held_off_deadband_m must be in [0, 0.05] m, got {self.held_off_deadband_m}")


@dataclass
class OperatorStats:
    """What the operator side counted (plain numbers, so they travel between processes)."""

    ticks: int = 0
    missed_ticks: int = 0
    pose_frames_sent: int = 0
    # The send-on-delta stream: pose periods in which no frame went (a fixed-rate stream sends one in each),
    # and why the frames that went were sent (a first frame, a fault or a fixed-rate frame is none of these).
    pose_frames_suppressed: int = 0
    pose_keepalives: int = 0  # keepalives due, in either form
    pose_keepalive_messages: int = 0  # of them, sent as the small PoseKeepalive (not in pose_frames_sent)
    pose_sends_position: int = 0  # DT1 off the remote's prediction
    pose_sends_axis: int = 0  # the pen axis turned
    pose_sends_discrete: int = 0  # gripper, clutch, deadman or scaling preset changed
    datagrams_sent: int = 0  # every datagram this side sent (the wire's per-datagram headers count these)
    bytes_sent: int = 0
    bytes_received: int = 0
    robot_states_received: int = 0
    bad_datagrams: int = 0
    stale_stylus_ticks: int = 0
    remote_holding: bool = False
    contact_ticks: int = 0  # ticks in which DT1's pen touched something
    stylus_force_max_n: float = 0.0
    stylus_force_sum_in_contact_n: float = 0.0  # for the mean force felt while in contact
    reengaged: int = 0  # times DT1 was re-anchored onto the held robot
    dt1_limited_steps: int = 0  # ticks DT1's step was scaled down to the remote's tip speed, accel, turn
    clouds_received: int = 0  # foreign-object clouds from the remote
    cloud_acks_sent: int = 0  # a CloudAck for each: the remote stops repeating it
    # The pose seqs from which DT1 and DT2 apply the cloud held now (-1: none yet; DT2's from the remote's
    # CloudApplied): the poses from DT2's up to DT1's, in flight when the cloud came, DT2 treated with the
    # cloud and DT1 without (the robot may leave DT1's path there: safety first).
    cloud_from_pose_seq: int = -1
    cloud_dt2_from_pose_seq: int = -1
    drift_mm: float = float("nan")  # DT1's tip now minus the robot's: how far the robot is behind
    drift_compensated_mm: float = float("nan")  # the drift monitor's: against DT1 as the robot should be
    drift_max_mm: float = 0.0  # the largest compensated drift while the remote followed
    drift_alerts: int = 0  # times the compensated drift went over drift_threshold_mm
    pose_stream_stops: int = 0  # times the stylus went silent and the pose stream stopped
    remote_hold_reason: str = ""  # why the remote holds, as it says ("" while it follows)
    remote_fault: bool = False  # the remote reported a fatal fault (it stopped the robot)
    safety_interventions: int = 0  # the remote's safety filter interventions, as it reports them
    loop_s: float = 0.0  # how long run() ran loop 1: from its start, after the collection before it
    fault: str = ""  # the fault loop 1 sent the remote ("" when none)
    heartbeats_sent: int = 0
    heartbeats_received: int = 0
    remote_clock_offset_ms: float = float("nan")  # the remote's clock minus this side's, as estimated
    clock_rtt_ms: float = float("nan")  # the round trip of that estimate: it is right within ±rtt/2
    # The video-feedback baseline (sides/video_receiver.py), counted apart from bytes_received (the twin's
    # own downlink): its chunks' bytes, the frames rebuilt (newest wins), the frames lost on the way.
    video_bytes_received: int = 0
    video_frames_received: int = 0
    video_frames_dropped: int = 0
    # The known tools (ObjectUpdates, perception/tool_placement.py): updates taken in, those dropped (bad:
    # an unknown class, a non-finite pose, no free slot; or older than one already applied), tools in DT1.
    object_updates_received: int = 0
    object_updates_dropped: int = 0
    known_tools_placed: int = 0


class OperatorSide:
    """Loop 1 and the operator's end of loop 2, over any Transport and a HapticChannel, on a Clock.

    The clock times loop 1, the link's timestamps, the watchdog on the robot state and the log (the
    real clock by default; a simulated one in the lock-step demo, which calls `tick` itself).
    """

    def __init__(
        self, config: OperatorConfig, transport: Transport, channel: HapticChannel, clock: Clock = REAL_CLOCK
    ):
        self.config = config
        self.clock = clock
        self.transport = transport
        self.channel = channel
        # DT1 adds spheres (the remote's foreign cloud, shown and felt) and known tools, nothing else: the
        # other shapes' slots would only slow each physics step (ObjectSlotsConfig.keeping).
        slots = config.scene.object_slots.keeping("sphere")
        self.twin = DigitalTwin(dataclasses.replace(config.scene, object_slots=slots), name="DT1")
        self.rmp = RmpFlow(self.twin.robot_model())
        self.rmp.reset(self.twin.joint_positions())
        self.mapper = MotionMapper(MotionMapperConfig(scaling=config.scaling))
        self.force = ForceRenderer(config.force, r_align=self.mapper.r_align, ratio=self.mapper.ratio)
        fence = config.force.geofence
        self._fence = None if fence is None else (np.array(fence.lower_m), np.array(fence.upper_m))
        self._outside = np.zeros(3)
        # The remote's fence, once it sent its limits: DT1 stops at it and the hand feels it as a wall.
        # Built once here on the default limits, so the projection is compiled before loop 1 runs.
        self.remote_fence: Fence | None = None
        self.remote_limits: SafetyLimits | None = None
        # This tick's goal under the remote's limits, its velocity, and how far the hand asks beyond it
        # (the haptic wall): written in place every tick.
        self._goal = np.zeros(3)
        self._goal_velocity = np.zeros(3)
        self._wall_penetration = np.zeros(3)
        # DT1's tip (RMPflow's state) last tick and its velocity: the remote's acceleration limit reads them.
        self._tip_m: np.ndarray | None = None
        self._tip_velocity_m_s = np.zeros(3)
        self._tip_axis = np.zeros(3)
        self._q_before = np.zeros(6)
        self._q_last_before = np.zeros(6)
        Fence(SafetyConfig())
        self.recorder: StylusRecorder | None = None  # set one to record the stylus stream loop 1 used
        self.stats = OperatorStats()
        self.heartbeats = HeartbeatExchange(Role.OPERATOR, clock)
        self._dt_s = 1.0 / config.loop_rate_hz
        self._pose_every = round(config.loop_rate_hz / config.pose_rate_hz)
        self._preset = _PRESET_INDEX.get(config.scaling, 3) if isinstance(config.scaling, str) else 3
        self._seq = 0
        self._full_seq = 0  # the last full PoseFrame's seq: the keepalives name it
        # A robot state said the remote follows that frame: until then a keepalive goes as a full frame, so
        # a lost full frame is corrected one keepalive later, as when every keepalive was one.
        self._full_acknowledged = False
        self._pose_stream = PoseStream(config.pose_stream, min_interval_s=1.0 / config.pose_rate_hz)
        self._sent_in_period = False  # a frame went in this pose period (the suppressed count)
        self.deadman = config.deadman.open()
        # A Touch button that is the deadman is not also the gripper or the clutch.
        self._deadman_button = config.deadman.touch_button_mask
        self._deadman_held = False
        self._last_stylus_seen = -1.0
        self._last_stylus: HapticState | None = None
        self._last_state_rx_s: float | None = None
        self._reengage_tool: Pose | None = None  # while set, DT1's target waits on the held robot
        self._clouds = PointCloudAssembler()
        self._cloud_dt2_seqs: dict[int, int] = {}  # by cloud id: the pose seq DT2 applies it from (recent)
        # The remote's known tools in DT1: rendered, RMPflow's obstacles, surfaces the pen touches.
        self.known_tools = ToolPlacement(self.twin)
        self._object_seq: dict[int, int] = {}  # by object id: the newest update's seq (newest wins)
        self.video = VideoReceiver()  # the remote's video frames, when it sends them (the video baseline)
        self.foreign_cloud_m = np.zeros((0, 3))
        self._cloud_id = 0  # the id of the latest whole cloud
        self._cloud_field: CloudDistanceField | None = None  # the cloud's field, once built off the tick
        self.field_builder = DistanceFieldBuilder(background=builds_in_background(clock))
        self._last_target: np.ndarray | None = None
        # The measured robot, posed in a scratch copy of DT1's model: its tool tip is the drift reference.
        self._robot_data = mujoco.MjData(self.twin.model)
        self._tip_site = self.twin.model.site("pen_tip").id
        self.robot_state: RobotState | None = None
        self.robot_tip_m: np.ndarray | None = None
        capacity = int(config.log_capacity_s * config.loop_rate_hz)
        self.log_time_s = np.zeros(capacity)  # the clock's wall time, comparable across processes
        self.log_dt1_tip_m = np.zeros((capacity, 3))
        self.log_dt1_rest_tip_m = np.zeros((capacity, 3))  # DT1's nominal TCP: its pen at rest
        self._dt1_rest_tip_m = np.zeros(3)
        self.log_latency_s = np.zeros(capacity)  # stylus sample → DT1 command, per tick
        self.log_count = 0
        self._tip_ring = np.zeros((_TIP_RING_TICKS, 3))  # DT1's rest tip per tick, for the drift monitor
        self._seq_tick = np.full(_SEQ_RING, -1, dtype=np.int64)
        self._seq_of = np.full(_SEQ_RING, -1, dtype=np.int64)
        self._seq_base = np.full(_SEQ_RING, -1, dtype=np.int64)  # the full frame each seq is based on
        self._lag_ticks = round(config.drift_lag_s * config.loop_rate_hz)
        self._drift_alerting = False
        self._held_seen_tick = -1  # the last tick a robot state said the robot was held
        self._last_new_sample_s: float | None = None
        self._stream_stopped = False
        self._tool_home: Pose | None = None  # DT1's tool pose the stylus was anchored to (calibrate)
        self._deadline_loop: DeadlineLoop | None = None  # run()'s, for its live missed-tick count
        self._ticks_at_line = self._missed_at_line = 0  # its counts at the last progress line
        # The browser console's end in loop 1 (sides/console_link.py), or None: then none of it runs.
        self.console: ConsoleLink | None = None
        self.recording: SideRecorder | None = None  # --record (sides/recording.py): a row per tick

    def calibrate(self, timeout_s: float = 10.0) -> HapticState:
        """Wait for the first stylus sample and anchor it to DT1's tool home (the paper's pose correction)."""
        clock = self.clock
        deadline = clock.now() + timeout_s
        while (state := self.channel.read_state()) is None:
            if clock.now() > deadline:
                raise DeviceError(
                    f"no stylus sample on the haptic channel within {timeout_s:g} s: "
                    "is the device loop running?"
                )
            clock.sleep(0.001)
        self._tool_home = self.twin.tool_tip_pose()
        self.mapper.calibrate(state.pose, self._tool_home)
        logger.info(
            "calibrated: stylus at %s m anchored to DT1's tool home, scaling %s",
            np.round(state.pose.position, 4).tolist(),
            self.config.scaling,
        )
        if self.recorder is not None:
            # The recording starts with the sample the mapping is anchored to, so a replay, which
            # calibrates on its first sample, maps the hand exactly as this run did.
            self.recorder.append(state)
        if self.recording is not None:  # the same for `dualtwin replay`: loop 1's rows start later
            self.recording.event(CALIBRATED_EVENT, calibration_detail(state))
        return state

    def tick(self) -> None:
        """One loop-1 step (see the module doc); never blocks."""
        state = self.channel.read_state()
        if state is None:
            raise DeviceError("the haptic channel has no stylus sample: call calibrate() first")
        now_s = self.clock.now()
        if state.timestamp_s == self._last_stylus_seen:
            self.stats.stale_stylus_ticks += 1
            if (
                not self._stream_stopped
                and self._last_new_sample_s is not None
                and now_s - self._last_new_sample_s > self.config.stylus_timeout_s
            ):
                self._stream_stopped = True
                self.stats.pose_stream_stops += 1
                logger.error(
                    "no new stylus sample for %.0f ms: the device loop died or hangs; the pose stream stops "
                    "and the remote holds the robot",
                    1000 * (now_s - self._last_new_sample_s),
                )
        else:
            self._last_new_sample_s = now_s
            if self._stream_stopped:
                self._stream_stopped = False
                self._pose_stream.reset()
                logger.warning("stylus samples again: the pose stream goes on")
        self._last_stylus_seen = state.timestamp_s
        console = self.console
        if console is not None:  # the page's commands; its buttons join the stylus's
            state = console.take_commands(self, state)
        self._last_stylus = state
        held = self.deadman.held(state, now_s) and not (console is not None and console.stopped)
        if held != self._deadman_held:
            self._deadman_held = held
            logger.info("deadman %s", "held: the robot may follow" if held else "released: the robot holds")
        if self._deadman_button and state.buttons & self._deadman_button:
            state = HapticState(
                state.position_m,
                state.orientation,
                state.buttons & ~self._deadman_button,
                state.timestamp_s,
                state.deadman_held,
            )
        target = self.mapper.map(state)
        if self._reengage_tool is not None:
            target = ToolTarget(
                position_m=self._reengage_tool.position,
                orientation=self._reengage_tool.quaternion,
                gripper=target.gripper,
                clutch=True,
                timestamp_s=target.timestamp_s,
            )
        axis = quat_z_axis(target.orientation)  # the pen axis
        velocity = None
        wall = None
        if self.remote_fence is not None:
            # DT1 keeps to the remote's limits: it stops at the fence and goes no faster than the tip
            # speed, and the hand feels the gap between where it asks and where DT1 may go as a wall.
            goal, velocity = self._limited_goal(target.position_m)
            wall = self._wall_penetration
        else:
            if self._last_target is not None:
                velocity = (target.position_m - self._last_target) / self._dt_s
            self._last_target = target.position_m
            goal = target.position_m
            if self._fence is not None:
                # DT1 stops at the geofence (the hand is pushed back by the renderer's wall force).
                goal = goal - wall_penetration(goal, *self._fence, out=self._outside)
        if (built := self.field_builder.take()) is not None:  # between two steps, never within one
            self._cloud_field = field = built[1]
            self.rmp.set_obstacles(self.known_tools.obstacles(field.points_m, field))
        self.rmp.set_target(goal, axis=axis, velocity_m_s=velocity)
        self._q_before[:] = self.rmp.q
        q = self._limited_step(self.rmp.step(self._dt_s), goal)
        self.twin.command_joints(q, self.rmp.qd)
        latency_s = self.clock.now() - state.timestamp_s
        self.twin.step()
        contact = self.twin.tool_tip_contact()
        # In contact, the pen's reflected force is what holds the hand; gliding back, the hand asks nothing.
        if not contact.in_contact and self._reengage_tool is None:
            wall = self._add_held_off(target.position_m, goal, wall)
        stylus_force = self.force.render(contact.force_vector_n, target.position_m, self._dt_s, wall)
        self.channel.write_force(stylus_force, self.clock.now())
        if self.recorder is not None:
            self.recorder.append(state)

        stats = self.stats
        felt_n = self.force.magnitude_n  # the limits' own figure (numpy's `@` may put it 1 ulp over the cap)
        stats.stylus_force_max_n = max(stats.stylus_force_max_n, felt_n)
        if contact.in_contact:
            stats.contact_ticks += 1
            stats.stylus_force_sum_in_contact_n += felt_n
        rest_tip = self.twin.tool_tip_rest_position(out=self._tip_ring[stats.ticks % _TIP_RING_TICKS])
        if not self._stream_stopped:
            self._stream_pose(target.gripper, target.clutch)
        self._receive()
        if self.heartbeats.due(now_s):
            self._send_heartbeat()
        if self.log_count < len(self.log_time_s):
            i = self.log_count
            self.log_time_s[i] = self.clock.wall_time()
            self.log_dt1_tip_m[i] = self.twin.data.site_xpos[self._tip_site]
            self.log_dt1_rest_tip_m[i] = rest_tip
            self.log_latency_s[i] = latency_s
            self.log_count += 1
        if self.recording is not None:
            in_contact = contact.in_contact
            self.recording.loop1_tick(self, state, now_s, latency_s, stylus_force, in_contact, rest_tip)
        if console is not None:
            console.after_tick(self)  # the scene at ≤ 30 Hz
        stats.ticks += 1

    def close(self) -> None:
        """Release what the side opened (the deadman's input device, the field builder); safe twice."""
        self.deadman.close()
        self.field_builder.close()

    def set_scaling(self, scaling: str | float) -> None:
        """Switch the motion scaling while running: the map (re-anchored, no jump), the force renderer's
        ratio and the PoseFrame's preset (a preset name, or a ratio: "custom")."""
        preset = _PRESET_INDEX.get(scaling, 3) if isinstance(scaling, str) else 3
        if preset != 3 and preset == self._preset:
            return
        self.mapper.set_scaling(scaling)
        self.force.set_ratio(self.mapper.ratio)
        self._preset = preset
        logger.info("motion scaling %s (ratio %g)", scaling, self.mapper.ratio)

    def home(self) -> None:
        """Re-anchor the stylus where it is now onto DT1's tool home: DT1 goes home (at the remote's tip
        speed once its limits came). Nothing while the remote holds: DT1 waits on the robot then."""
        if self._tool_home is None or self._last_stylus is None:
            return
        if self._reengage_tool is not None:
            logger.warning("home ignored: the remote holds the robot, DT1 waits on it")
            return
        self.mapper.calibrate(self._last_stylus.pose, self._tool_home)
        logger.info("home: the stylus is re-anchored onto DT1's tool home")

    def report_fault(self, reason: str) -> None:
        """Tell the remote that this side failed (it stops the robot); the pose stream ends here."""
        self.stats.fault = reason
        self._stream_stopped = True
        logger.error("operator fault: %s; telling the remote to stop the robot", reason)
        for _ in range(FAULT_FRAME_COPIES):
            self._send_pose(0, False, fault=True)

    def _stream_pose(self, gripper: int, clutch: bool) -> None:
        """Send this tick's pose if the stream says so: every pose period at a fixed rate, else on change."""
        stats = self.stats
        on_grid = stats.ticks % self._pose_every == 0
        if self.config.fixed_rate:
            if on_grid:
                self._send_pose(gripper, clutch)
            return
        if on_grid:
            if not self._sent_in_period and stats.pose_frames_sent:
                stats.pose_frames_suppressed += 1
            self._sent_in_period = False
        discrete = gripper | clutch << 8 | self._deadman_held << 9 | self._preset << 10
        position = self.rmp.tip_position()
        axis = self.twin.data.site_xmat[self._tip_site].reshape(3, 3)[:, 2]  # the pen axis
        now_s = self.clock.now()
        reason = self._pose_stream.decide(now_s, position, axis, discrete)
        if reason is SendReason.NONE:
            return
        if reason is SendReason.KEEPALIVE:
            stats.pose_keepalives += 1
            if self._full_acknowledged and self._pose_stream.keepalive_small(now_s):
                self._send_keepalive()
                self._pose_stream.sent_keepalive(now_s)
                self._sent_in_period = True
                return
        elif reason is SendReason.POSITION:
            stats.pose_sends_position += 1
        elif reason is SendReason.AXIS:
            stats.pose_sends_axis += 1
        elif reason is SendReason.DISCRETE:
            stats.pose_sends_discrete += 1
        frame = self._send_pose(gripper, clutch, position_m=position)
        self._pose_stream.sent(now_s, frame.send_time_us, frame.position_m, axis, discrete)
        self._sent_in_period = True

    def _note_seq(self, full: bool) -> int:
        """Take the next seq of the pose stream (full frames and keepalives share it), noting its tick for
        the drift monitor (the remote names a keepalive's seq when it follows that keepalive's frame) and
        the full frame it is based on (itself, for a full one)."""
        seq = self._seq
        slot = seq % _SEQ_RING
        self._seq_tick[slot] = self.stats.ticks
        self._seq_of[slot] = seq
        self._seq = (seq + 1) & 0xFFFF_FFFF
        if full:
            self._full_seq = seq
            self._full_acknowledged = False
        self._seq_base[slot] = self._full_seq
        return seq

    def _send_keepalive(self) -> None:
        """Send the small keepalive: DT1 is on the last full frame's prediction, nothing else changed."""
        keepalive = PoseKeepalive(
            seq=self._note_seq(full=False),
            send_time_us=now_us(self.clock),
            based_on_seq=self._full_seq,
            deadman_held=self._deadman_held,
        )
        data = encode(keepalive)
        self.transport.send(data)
        stats = self.stats
        stats.pose_keepalive_messages += 1
        stats.datagrams_sent += 1
        stats.bytes_sent += len(data)

    def _send_pose(
        self, gripper: int, clutch: bool, fault: bool = False, position_m: np.ndarray | None = None
    ) -> PoseFrame:
        seq = self._note_seq(full=True)
        frame = PoseFrame(
            seq=seq,
            send_time_us=now_us(self.clock),
            position_m=tuple(self.rmp.tip_position() if position_m is None else position_m),
            orientation=tuple(self.twin.tool_tip_pose().quaternion),
            gripper=gripper,
            clutch_engaged=clutch,
            scaling_preset=self._preset,
            deadman_held=self._deadman_held and not fault,
            operator_fault=fault,
        )
        data = encode(frame)
        self.transport.send(data)
        self.stats.pose_frames_sent += 1
        self.stats.datagrams_sent += 1
        self.stats.bytes_sent += len(data)
        return frame

    def _receive(self) -> None:
        if self.known_tools.tools and self.stats.ticks % 100 == 0:  # ~10 Hz, whether datagrams come or not
            self.known_tools.mark_unheard_stale(self.clock.now(), KNOWN_TOOL_SILENT_S)
        for _ in range(MAX_DATAGRAMS_PER_TICK):
            data = self.transport.recv(0.0)
            if data is None:
                return
            self.stats.bytes_received += len(data)
            try:
                message = decode(data)
            except LinkError as exc:
                self.stats.bad_datagrams += 1
                if self.stats.bad_datagrams == 1:  # the first only: a flood must not log per datagram
                    logger.warning("dropped an undecodable datagram (%s); further ones are only counted", exc)
                continue
            if isinstance(message, RobotState):
                self._take_robot_state(message)
            elif isinstance(message, SafetyLimits):
                self._take_limits(message)
            elif isinstance(message, CLOUD_CHUNKS):
                try:
                    cloud = self._clouds.add(message)
                except LinkError as exc:  # chunks that decoded alone but do not make a cloud together
                    self.stats.bad_datagrams += 1
                    if self.stats.bad_datagrams == 1:
                        logger.warning("dropped a malformed cloud (%s); further bad ones are counted", exc)
                    continue
                if cloud is not None:
                    self._take_foreign_cloud(cloud, message.cloud_id)
                    self._send_cloud_ack(message.cloud_id)
            elif isinstance(message, CloudApplied):
                self._take_cloud_applied(message)
            elif isinstance(message, Heartbeat):
                self._take_heartbeat(message)
            elif isinstance(message, VideoChunk):
                self._take_video_chunk(message, len(data))
            elif isinstance(message, ObjectUpdate):
                self._take_object_update(message)

    def _take_video_chunk(self, chunk: VideoChunk, datagram_bytes: int) -> None:
        """A chunk of the video baseline: counted apart from the twin's downlink; a frame it completes
        goes to the console, stamped with its capture time put on this side's clock."""
        stats, video = self.stats, self.video
        stats.bytes_received -= datagram_bytes
        frame = video.take(chunk, datagram_bytes)
        stats.video_bytes_received = video.bytes_received
        if frame is None:
            return
        stats.video_frames_received = video.frames_received
        stats.video_frames_dropped = video.frames_dropped
        console = getattr(self, "console", None)  # the browser console's link, when one is open
        if console is not None:
            console.feed.write_video(frame, chunk.send_time_us / 1e6 - self.remote_clock_offset_s())

    def _take_heartbeat(self, heartbeat: Heartbeat) -> None:
        self.heartbeats.take(heartbeat, now_us(self.clock))
        stats = self.stats
        stats.heartbeats_received = self.heartbeats.received
        estimator = self.heartbeats.estimator
        if estimator.offset_us is not None and estimator.rtt_us is not None:
            stats.remote_clock_offset_ms = estimator.offset_us / 1000
            stats.clock_rtt_ms = estimator.rtt_us / 1000

    def _send_cloud_ack(self, cloud_id: int) -> None:
        """Tell the remote this cloud came whole, so it stops repeating it (sides/remote.py), and from which
        pose DT1 applies it (a CloudApplied: an older remote drops it and takes the ack alone)."""
        stamp_us = now_us(self.clock)
        applied = CloudApplied(
            cloud_id=cloud_id, from_pose_seq=self.stats.cloud_from_pose_seq, send_time_us=stamp_us
        )
        for message in (CloudAck(cloud_id=cloud_id, send_time_us=stamp_us), applied):
            data = encode(message)
            self.transport.send(data)
            self.stats.datagrams_sent += 1
            self.stats.bytes_sent += len(data)
        self.stats.cloud_acks_sent += 1

    def _take_cloud_applied(self, applied: CloudApplied) -> None:
        """The remote's word of the pose from which DT2 applies a cloud: it comes before the cloud's chunks
        (kept by id for the few latest), or after them when reordered."""
        seqs = self._cloud_dt2_seqs
        seqs[applied.cloud_id] = applied.from_pose_seq
        while len(seqs) > 8:
            del seqs[next(iter(seqs))]
        if applied.cloud_id == self._cloud_id and self.stats.cloud_dt2_from_pose_seq < 0:
            self.stats.cloud_dt2_from_pose_seq = applied.from_pose_seq

    def _send_heartbeat(self) -> None:
        data = encode(self.heartbeats.make())
        self.transport.send(data)
        self.stats.datagrams_sent += 1
        self.stats.bytes_sent += len(data)
        self.stats.heartbeats_sent += 1

    def remote_clock_offset_s(self) -> float:
        """The remote's clock minus this side's (s) where measurably non-zero (beyond ±rtt/2), else 0."""
        return self.heartbeats.estimator.resolved_offset_us() / 1e6

    def _limited_goal(self, asked_m: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """DT1's goal under the remote's limits (inside its fence, moving at most its tip speed) and its
        velocity (None on the first tick); the haptic wall into _wall_penetration: how far the hand asks
        beyond the goal (the fence, the speed limit), zero while DT1 glides back to a held robot."""
        assert self.remote_fence is not None and self.remote_limits is not None
        last = self._last_target
        goal, velocity = self._goal, self._goal_velocity
        max_step_m = self.remote_limits.tip_speed_m_s * self._dt_s
        if self._reengage_tool is not None and last is not None:
            # The glide ramps up and brakes within DT1's acceleration: at the tip speed at once, a
            # goal DT1's kept tip cannot follow, DT1 lagged it by centimetres and crept the last
            # millimetres, so the remote resumed on a pose millimetres short of the held robot.
            c = self.remote_fence.config
            distance_m = math.dist(asked_m, last)
            toward_m_s = float(velocity @ (asked_m - last)) / distance_m if distance_m > 0.0 else 0.0
            max_step_m = glide_step_m(
                distance_m, max(toward_m_s, 0.0), self._dt_s,
                tip_speed_m_s=min(c.tip_speed_m_s, self.remote_limits.tip_speed_m_s),
                tip_accel_m_s2=DT1_ACCEL_SHARE * c.tip_accel_m_s2,
                free_speed_m_s=DT1_ACCEL_SHARE * c.tip_accel_free_speed_m_s,
            )  # fmt: skip
        self.remote_fence.limited_goal(
            asked_m, last, max_step_m, self._dt_s, goal, velocity, self._wall_penetration
        )
        if self._reengage_tool is not None:  # the hand asks nothing then
            self._wall_penetration[:] = 0.0
        self._last_target = goal  # goal is written in place each tick: the kernel reads last before
        return goal, (velocity if last is not None else None)

    def _limited_step(self, q: np.ndarray, goal_m: np.ndarray) -> np.ndarray:
        """RMPflow's step q, its joint step blended with the step before where a fast DT1 would brake or
        turn harder than DT1_ACCEL_SHARE of the filter's acceleration with room to brake before goal_m
        (`change_fraction`), and scaled down where its tip would go faster, speed up faster or turn faster
        than that share of the filter's rules (`tip_step_scale`): what DT1 does, the robot can do and
        follow. Before the remote's limits came, q as it is."""
        tip = self.rmp.tip_position()
        axis = self.rmp.tip_axis()
        if self.remote_fence is not None and self._tip_m is not None:
            c = self.remote_fence.config
            step_before = self._q_before - self._q_last_before  # the joint step DT1 took the tick before
            accel_m_s2 = DT1_ACCEL_SHARE * c.tip_accel_m_s2
            change = change_fraction(
                tip - self._tip_m, self._tip_velocity_m_s, self._dt_s,
                accel_m_s2=accel_m_s2, free_speed_m_s=DT1_ACCEL_SHARE * c.tip_accel_free_speed_m_s,
            )  # fmt: skip
            speed_sq = float(self._tip_velocity_m_s @ self._tip_velocity_m_s)
            if change < 1.0 and speed_sq < 2.0 * accel_m_s2 * math.dist(goal_m, self._tip_m):
                # Fast, braking or turning harder than the acceleration, with room to brake before the
                # goal: part of it. A goal nearer than that (the hand stopped) DT1 stops at as RMPflow does.
                self.stats.dt1_limited_steps += 1
                q = self._q_before + step_before + change * (q - self._q_before - step_before)
                self.rmp.reset(q, (q - self._q_before) / self._dt_s)
                tip = self.rmp.tip_position()
                axis = self.rmp.tip_axis()
            scale = tip_step_scale(
                tip - self._tip_m, self._tip_velocity_m_s, angle_rad(self._tip_axis, axis), self._dt_s,
                tip_speed_m_s=c.tip_speed_m_s, tip_accel_m_s2=DT1_ACCEL_SHARE * c.tip_accel_m_s2,
                free_speed_m_s=DT1_ACCEL_SHARE * c.tip_accel_free_speed_m_s,
                angular_speed_rad_s=c.angular_speed_rad_s,
            )  # fmt: skip
            if scale < 1.0:
                self.stats.dt1_limited_steps += 1
                q = self._q_before + scale * (q - self._q_before)
                self.rmp.reset(q, (q - self._q_before) / self._dt_s)
                tip = self.rmp.tip_position()
                axis = self.rmp.tip_axis()
        if self._tip_m is not None:
            np.subtract(tip, self._tip_m, out=self._tip_velocity_m_s)
            self._tip_velocity_m_s /= self._dt_s
        self._tip_m = tip
        self._q_last_before[:] = self._q_before
        self._tip_axis[:] = axis
        return q

    def _add_held_off(
        self, asked_m: np.ndarray, goal_m: np.ndarray, wall: np.ndarray | None
    ) -> np.ndarray | None:
        """The haptic wall with DT1's gap added: where an obstacle's avoidance or the remote's limits hold
        DT1's tip more than held_off_deadband_m off its goal, the hand feels the rest as the wall's spring
        (the renderer's wall path: its stiffness, damping and the device's force limits). None: no gap and
        no wall (the renderer's own walls then)."""
        gap = held_off_gap(goal_m, self._tip_m, self.config.held_off_deadband_m)
        if gap is None:
            return wall
        if wall is None:  # the renderer's own wall, which a given penetration replaces, plus the gap
            wall = self._wall_penetration
            if self._fence is not None:
                wall_penetration(asked_m, *self._fence, out=wall)
            else:
                wall[:] = 0.0
        wall += gap
        return wall

    def _take_limits(self, limits: SafetyLimits) -> None:
        """The remote's limits: DT1 and the haptic walls keep to its fence from now on."""
        if self.remote_limits is not None and _same_limits(limits, self.remote_limits):
            return
        try:
            fence = Fence(limits_config(limits))
        except ConfigError as exc:  # a remote's fence this side cannot build: keep the last one
            logger.error("the remote's safety limits were refused (%s); DT1 keeps its last fence", exc)
            return
        self.remote_limits = limits
        self.remote_fence = fence
        b = limits.fence_box_m
        logger.info(
            "the remote's fence: x %.3f…%.3f, y %.3f…%.3f, z %.3f…%.3f m, %d keep-out boxes, %d planes; "
            "tip speed %g m/s",
            *b,
            len(limits.keep_out_boxes_m),
            len(limits.fence_planes),
            limits.tip_speed_m_s,
        )

    def _take_foreign_cloud(self, points_m: np.ndarray, cloud_id: int = 0) -> None:
        """The remote's foreign objects: DT1 keeps clear of them too, and shows them (and feels them).

        As DT2 does: point by point at once, through their distance field once it is built off the tick.
        The next pose this side sends is the first DT1 computed with the cloud (`stats.cloud_from_pose_seq`).
        """
        stats = self.stats
        stats.clouds_received += 1
        self._cloud_id = cloud_id
        same = np.array_equal(points_m, self.foreign_cloud_m)
        if same and stats.cloud_from_pose_seq >= 0:
            return  # the remote's keepalive of the cloud DT1 has (and its field, built or building)
        stats.cloud_from_pose_seq = self._seq
        stats.cloud_dt2_from_pose_seq = self._cloud_dt2_seqs.get(cloud_id, -1)
        if same:
            return  # the first word, "nothing there": what DT1 had
        self.foreign_cloud_m = points_m
        self._cloud_field = None
        self.rmp.set_obstacles(self.known_tools.obstacles(points_m))
        self.field_builder.submit(points_m)
        shown = voxel_downsample(points_m, DISPLAY_VOXEL_M)[: self.twin.objects.capacity("sphere")]
        self.twin.set_obstacle_spheres(shown, DISPLAY_VOXEL_M / 2)

    def _take_object_update(self, update: ObjectUpdate) -> None:
        """A known tool the remote detected: DT1 places, moves, removes or marks it stale (newest wins
        per tool; a remote silent for LINK_SILENT_S may have restarted its seq). Bad ones are counted."""
        stats = self.stats
        stats.object_updates_received += 1
        if self._remote_silent():
            self._object_seq.clear()
        last = self._object_seq.get(update.object_id)
        if last is not None and not seq_is_newer(update.seq, last):
            stats.object_updates_dropped += 1
            return
        self._object_seq[update.object_id] = update.seq
        tools = self.known_tools
        if tools.apply(update, self.clock.now()):
            self.rmp.set_obstacles(tools.obstacles(self.foreign_cloud_m, self._cloud_field))
        stats.object_updates_dropped = tools.counts.dropped + (
            stats.object_updates_received - tools.counts.updates
        )
        stats.known_tools_placed = len(tools.tools)

    def _take_robot_state(self, state: RobotState) -> None:
        if (
            self.robot_state is not None
            and not seq_is_newer(state.seq, self.robot_state.seq)
            and not self._remote_silent()
        ):
            return  # newest wins: an old state arriving late tells nothing new
        # ...unless the remote was silent for LINK_SILENT_S: a remote restarted since counts from 0 again.
        self.robot_state = state
        self._last_state_rx_s = self.clock.now()
        self.stats.robot_states_received += 1
        self._robot_data.qpos[:6] = state.joint_positions_rad
        mujoco.mj_kinematics(self.twin.model, self._robot_data)
        self.robot_tip_m = self._robot_data.site_xpos[self._tip_site].copy()
        if state.watchdog_holding and self._reengage_tool is None and self._last_stylus is not None:
            rotation = self._robot_data.site_xmat[self._tip_site].reshape(3, 3)
            self._reengage_tool = Pose(self.robot_tip_m, matrix_to_quat(rotation))
            self.stats.reengaged += 1
            logger.warning("the remote holds the robot: DT1 glides back to it to re-engage")
        elif not state.watchdog_holding and self._reengage_tool is not None and self._last_stylus is not None:
            self.mapper.calibrate(self._last_stylus.pose, self._reengage_tool)
            self._reengage_tool = None
            logger.info("the remote follows again: the stylus is re-anchored, the operator in control")
        stats = self.stats
        stats.remote_holding = state.watchdog_holding
        stats.remote_hold_reason = state.hold_reason.name.lower() if state.watchdog_holding else ""
        stats.safety_interventions = state.safety_interventions
        if state.fault and not stats.remote_fault:
            stats.remote_fault = True
            logger.error("the remote reports a fatal fault: it stopped the robot")
        # Like with like: the robot's tip from its joints has the pen at rest, so DT1's is taken so too (a
        # pressed pen gives millimetres that no joint shows).
        dt1_tip = self.twin.tool_tip_rest_position(out=self._dt1_rest_tip_m)
        stats.drift_mm = float(np.linalg.norm(dt1_tip - self.robot_tip_m) * 1000)
        self._note_acknowledged(state)
        self._monitor_drift(state)

    def _note_acknowledged(self, state: RobotState) -> None:
        """The remote follows the last full frame's prediction when its applied seq is that frame or a
        keepalive based on it (it names a keepalive's seq only then): keepalives may go small from now."""
        if state.watchdog_holding:
            return
        slot = state.applied_pose_seq % _SEQ_RING
        if self._seq_of[slot] == state.applied_pose_seq and self._seq_base[slot] == self._full_seq:
            self._full_acknowledged = True

    def _remote_silent(self) -> bool:
        """Whether no robot state came for LINK_SILENT_S (the remote is gone, or restarting)."""
        last = self._last_state_rx_s
        return last is not None and self.clock.now() - last > LINK_SILENT_S

    def _monitor_drift(self, state: RobotState) -> None:
        """Compare the robot with DT1 as it was when the pose the robot follows was sent (module doc)."""
        if state.watchdog_holding:
            self._held_seen_tick = self.stats.ticks
            return  # the robot is held: DT1 re-engages it, nothing to compare
        slot = state.applied_pose_seq % _SEQ_RING
        if self._seq_of[slot] != state.applied_pose_seq:
            return  # not a pose this side sent lately
        tick = int(self._seq_tick[slot]) - self._lag_ticks
        if tick <= self._held_seen_tick or self.stats.ticks - tick >= _TIP_RING_TICKS:
            return  # DT1 then was gliding back to a held robot, or it is too long ago
        assert self.robot_tip_m is not None
        stats = self.stats
        drift_mm = float(np.linalg.norm(self._tip_ring[tick % _TIP_RING_TICKS] - self.robot_tip_m) * 1000)
        stats.drift_compensated_mm = drift_mm
        stats.drift_max_mm = max(stats.drift_max_mm, drift_mm)
        threshold = self.config.drift_threshold_mm
        if drift_mm > threshold and not self._drift_alerting:
            self._drift_alerting = True
            stats.drift_alerts += 1
            logger.warning(
                "the robot is %.1f mm from where DT1 was (threshold %g mm): it is not where DT1 is",
                drift_mm,
                threshold,
            )
        elif drift_mm < 0.8 * threshold and self._drift_alerting:  # hysteresis: one alert per episode
            self._drift_alerting = False
            logger.info("the robot is back within %.1f mm of DT1", drift_mm)

    def run(
        self, duration_s: float, progress=None, progress_every_s: float = 1.0, stop=None
    ) -> OperatorStats:
        """Run loop 1 on the side's clock for duration_s (or until stop.is_set()); report progress lines."""
        clock = self.clock
        loop = self._deadline_loop = DeadlineLoop(self.config.loop_rate_hz, clock)
        device = self.channel.read_loop_stats()
        wait_for_sample_s = 0.0  # off the device's grid (another rate): take the newest sample as it is
        # The run and its schedule start after no_gc_pauses's collection, which took 0.1–0.16 s here
        # (seconds more on a loaded machine): else its ticks are missed and its time is the run's.
        with no_gc_pauses():
            if (
                device is not None
                and device.rate_hz == self.config.loop_rate_hz
                and math.isfinite(device.schedule_origin_s)
            ):
                loop.phase_lock(device.schedule_origin_s + SAMPLE_READ_OFFSET_S)
                wait_for_sample_s = SAMPLE_WAIT_S
            start = clock.now()
            end = start + duration_s
            next_report = start
            while clock.now() < end and not (stop is not None and stop.is_set()):
                loop.wait()
                if wait_for_sample_s:
                    self._await_new_sample(wait_for_sample_s)
                try:
                    self.tick()
                except Exception as exc:
                    self.report_fault(f"{type(exc).__name__} in loop 1: {exc}")
                    raise
                if progress is not None and clock.now() >= next_report:
                    progress(self.progress_line(duration_s - (end - clock.now())))
                    next_report += progress_every_s
            self.stats.loop_s = clock.now() - start
        self.stats.missed_ticks = loop.missed
        return self.stats

    def _await_new_sample(self, limit_s: float) -> None:
        """Sleep in short steps until the device loop wrote a sample loop 1 has not read (limit_s at most)."""
        clock = self.clock
        give_up = clock.now() + limit_s
        while not self.channel.has_new_state() and clock.now() < give_up:
            clock.sleep(SAMPLE_POLL_S)

    def progress_line(self, elapsed_s: float) -> str:
        """One status line: what the operator side sees right now (and loop 1's missed ticks since the
        last line, where they were over REAL_TIME_MISSED_RATIO)."""
        s = self.stats
        tip = self.twin.data.site_xpos[self._tip_site]
        holding = f"  REMOTE HOLDING ({s.remote_hold_reason}): re-engaging" if s.remote_holding else ""
        if self._remote_silent():
            holding = "  LINK SILENT: no robot state"
        if s.remote_fault:
            holding = "  REMOTE FAULT: the robot was stopped"
        elif self._stream_stopped:
            holding = "  NO STYLUS: pose stream stopped"
        if not self._deadman_held and not s.remote_fault:
            holding = "  DEADMAN RELEASED: the robot holds"
            if self.console is not None and self.console.stopped:
                holding = "  STOPPED from the console: the robot holds until resume"
        if self._drift_alerting:
            holding += f"  ROBOT OFF DT1 by {s.drift_compensated_mm:.1f} mm"
        if s.safety_interventions:
            holding += f"  safety {s.safety_interventions}"
        loop = self._deadline_loop  # run()'s: none on simulated time, where no tick is late
        if loop is not None:
            # Not on the first line: its window is the loop's first tick, not its pace.
            first = self._ticks_at_line == 0
            late = loop.missed_ratio_since(self._ticks_at_line, self._missed_at_line)
            self._ticks_at_line, self._missed_at_line = loop.ticks, loop.missed
            if late > REAL_TIME_MISSED_RATIO and not first:
                holding += f"  LOOP 1 LATE: {100 * late:.0f} % of its ticks missed since the last line"
        drift = f"{s.drift_mm:5.2f} mm" if np.isfinite(s.drift_mm) else "   —    "
        return (
            f"t={elapsed_s:5.1f} s  DT1 tip=({tip[0]:+.3f}, {tip[1]:+.3f}, {tip[2]:+.4f}) m  "
            f"poses sent {s.pose_frames_sent:6d}  robot states {s.robot_states_received:5d}  "
            f"robot behind DT1 by {drift}{holding}"
        )


def calibration_detail(state: HapticState) -> str:
    """Return the sample the mapping was anchored to as the recording's event detail (JSON, exact)."""
    return json.dumps(
        {
            "position_m": state.position_m.tolist(),
            "orientation": state.orientation.tolist(),
            "buttons": state.buttons,
            "timestamp_s": state.timestamp_s,
            "deadman_held": state.deadman_held,
        }
    )


def _same_limits(a: SafetyLimits, b: SafetyLimits) -> bool:
    return (a.fence_box_m, a.keep_out_boxes_m, a.fence_planes, a.tip_speed_m_s) == (
        b.fence_box_m,
        b.keep_out_boxes_m,
        b.fence_planes,
        b.tip_speed_m_s,
    )


def limits_config(limits: SafetyLimits) -> SafetyConfig:
    """The SafetyConfig of the fence a remote sent (its box, keep-out boxes and planes; defaults beside)."""

    def box(values, name: str) -> FenceBox:
        return FenceBox(lower_m=tuple(values[0::2]), upper_m=tuple(values[1::2]), name=name)

    polytopes = ()
    if limits.fence_planes:
        planes = np.array(limits.fence_planes)
        polytopes = (ConvexPolytope(normals=tuple(map(tuple, planes[:, :3])), offsets=tuple(planes[:, 3])),)
    return SafetyConfig(
        geofence=box(limits.fence_box_m, "geofence"),
        polytopes=polytopes,
        keep_out=tuple(box(b, f"keep_out[{i}]") for i, b in enumerate(limits.keep_out_boxes_m)),
        tip_speed_m_s=limits.tip_speed_m_s,
        contact_force_n=limits.contact_force_n,
        tilt_cone_deg=limits.tilt_cone_deg,
    )
