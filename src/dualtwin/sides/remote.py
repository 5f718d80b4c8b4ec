"""RemoteSide: poses in, DT2 and RMPflow, the robot's servo stream at 500 Hz, robot state out, a watchdog.

Each servo tick: take every datagram that arrived; keep a PoseFrame only if it is newer than the last
one applied (duplicates and out-of-order frames are dropped) and not older than max_pose_age_ms (stale);
a PoseKeepalive (same sequence, same freshness) feeds the watchdog and carries the deadman and fault bits,
never a target nor a resume (`_take_keepalive`); RMPflow (on DT2's model) turns the newest pose into joint
targets streamed to the RobotDriver; DT2 mirrors the measured robot; every 1/state_rate_hz a RobotState
goes back. Between frames the target is
predicted (sides/pose_stream.py): the last applied pose carried along the velocity of the recent frames,
which is what the operator side's send-on-delta stream expects the remote to do, timed from the frame's
send time (a constant delay behind the operator's clock, whatever the jitter); a new frame's prediction
starts where the last one's had got to, and the difference fades out over CORRECTION_FADE_S. Every
servo tick's target, predicted or not, goes through the safety filter.

The protective layer (motion/safety.py): every applied pose goes through the SafetyFilter (geofence,
keep-out boxes, tilt cone, tip speed and acceleration, pen-axis rate, singularity slowdown, contact force,
gripper rate) before it becomes RMPflow's target, and every joint command through its command check (joint
limits, speed and acceleration, the commanded tip inside the fence and at most the tip speed) before it
goes to the driver. A rule set to `hold` holds the robot (a safety hold). Each intervention is counted
(`stats.safety_interventions`) and reported in RobotState (`safety_limited`, `safety_rules`, the count).
At the start of a session, and every SAFETY_LIMITS_EVERY_S after, the remote sends its limits
(SafetyLimits) to the operator side, so that DT1 and the haptic walls keep to the very same fence.

Freshness without synchronised clocks: the two sides exchange heartbeats (link/heartbeats.py, symmetric
NTP) once the operator's first datagram came, and a pose's age is this side's clock minus its send time
put on this clock with the estimated offset of the operator's clock (the two hosts' wall clocks may be
minutes apart). A pose older than max_pose_age_ms is stale; so is one from the future by more than the
estimate's uncertainty, half its RTT, plus pose_future_margin_ms (a forged send time of 2⁶³ is never
fresh). Until the first estimate every pose is dropped (`stats.dropped_no_clock_offset`), the robot held
(reason link), and only heartbeats go back until a pose came after it.

Holds (degraded: the robot is held at the last joint target, where it comes to rest through its servoj
smoothing, never moving back, and RMPflow stops; they clear by themselves):

- link: no valid pose for link_timeout_ms (and until the first one);
- deadman: the newest pose says the operator released the deadman (held from that very tick);
- perception: foreign-object detection is on and no frame was processed for perception_timeout_s;
- safety: a safety rule set to `hold` refused a target or a command.

A hold ends only on a fresh pose, with the deadman held, within resume_distance_m of the held tool tip and
with its pen axis within resume_axis_deg of the held one, so a restored link never makes the robot jump
to wherever the operator's twin has gone meanwhile.

Faults (fatal): an exception in the servo tick, a non-finite RMPflow output, a driver error, the perception
process dying, the operator side reporting a fault. The robot is stopped (`RobotDriver.stop`) in that very
tick, the fault bit goes to the operator, `stats.fault` says what happened, and the side ticks no more:
its runner writes the report and the command exits non-zero.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from dualtwin.camera.video_feedback import MAX_VIDEO_FRAME_BYTES, VideoFeedbackConfig
from dualtwin.errors import ConfigError, DeviceError, LinkError
from dualtwin.link.chunks import cloud_points, split_packed_cloud, video_chunk, video_chunk_count
from dualtwin.link.heartbeats import HeartbeatExchange
from dualtwin.link.messages import (
    MAX_FENCE_PLANES,
    MAX_KEEP_OUT_BOXES,
    CloudAck,
    CloudApplied,
    Heartbeat,
    HoldReason,
    ObjectUpdate,
    PoseFrame,
    PoseKeepalive,
    RobotState,
    Role,
    SafetyLimits,
    VideoCodec,
    decode,
    encode,
    now_us,
    seq_is_newer,
)
from dualtwin.link.transport import Transport
from dualtwin.motion.distance_field import CloudDistanceField
from dualtwin.motion.distance_field_builder import DistanceFieldBuilder, builds_in_background
from dualtwin.motion.rmpflow import RmpFlow
from dualtwin.motion.safety import SafetyCounts, SafetyFilter
from dualtwin.motion.safety_config import FenceBox, SafetyConfig
from dualtwin.perception.cloud_updates import points_beyond
from dualtwin.perception.tool_placement import ToolPlacement
from dualtwin.robot.driver import MAX_SERVO_DT_S, JointState, RobotDriver
from dualtwin.runtime.clock import REAL_CLOCK, Clock
from dualtwin.runtime.deadline import DeadlineLoop
from dualtwin.runtime.gc_pauses import no_gc_pauses
from dualtwin.sides.pose_stream import CORRECTION_FADE_S, FrameHistory, predict_position
from dualtwin.sides.target_shaper import TargetShaper
from dualtwin.small_vectors import all_finite
from dualtwin.spatial import quat_z_axis
from dualtwin.twin.scene_config import SceneConfig
from dualtwin.twin.twin import DigitalTwin

# The foreign-object cloud goes to the operator on change, then again every CLOUD_KEEPALIVE_S until the
# operator acknowledges it whole (a CloudAck: any of its chunks may be lost), then only every
# CLOUD_ACKED_REFRESH_S: the backstop for an ack from an operator that has since restarted and holds none.
# On a still scene the clouds were most of the coordinates' bytes when they went every second.
CLOUD_KEEPALIVE_S = 1.0
CLOUD_ACKED_REFRESH_S = 30.0
MAX_CLOUD_REPEATS_KEPT = 64  # an ack for a repeat older than the last 64 (a minute unanswered) is ignored
CLOUD_CHUNKS_PER_TICK = 4  # pace the cloud's datagrams so one update never floods a servo tick
# While DT2 leaves a cloud's avoiding to DT1 (RemoteConfig.leave_avoidance_to_dt1), a robot sphere nearer the
# cloud than this fraction of RMPflow's clearance takes the cloud back into DT2's RMPflow at once, until
# every sphere is a whole clearance away again: DT1's own avoiding keeps them about a clearance away.
CLOUD_GUARD_FRACTION = 0.5
# What DT2's RMPflow has of the foreign cloud: all of it, the points DT1 lacks for the pose followed, none.
_FULL, _NOVEL, _NONE = range(3)
# Datagrams one servo tick takes in at most: the operator sends at most 2 a tick (1 kHz poses), so this
# never delays one of its frames, and a flood of garbage costs a tick a bounded time (the socket's buffer
# overflows in the kernel instead, where dropping is free). Unbounded, 50,000/s took most of the ticks.
MAX_DATAGRAMS_PER_TICK = 32
SAFETY_LIMITS_EVERY_S = 1.0  # the limits go to the operator at the session's start and this often after
# The prediction's clock (RemoteSide._lateness_s): the least transit lately creeps up this fast (5 ms a
# second: a jittered link's floor is back within its jitter in well under a second), and a frame counts as
# this much late at most (beyond, a lasting change of the link the floor has not caught up with yet).
TRANSIT_FLOOR_CREEP = 0.005
MAX_LATENESS_S = 0.02
# The shaped target (sides/target_shaper.py) is used while it is within this of the prediction: the frames'
# own steps are a fraction of a millimetre, a target that runs away from it is no hand's.
SHAPER_REACH_M = 0.002

if TYPE_CHECKING:
    from dualtwin.sides.recording import SideRecorder
    from dualtwin.sides.ros2_feed import ToolPoseFeed

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class RemoteConfig:
    """How the remote side runs: servo and state rates, the watchdog and the pose filter."""

    scene: SceneConfig = field(default_factory=SceneConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    servo_rate_hz: float = 500.0
    state_rate_hz: float = 100.0
    link_timeout_ms: float = 100.0  # no valid pose for this long: hold the robot
    max_pose_age_ms: float = 500.0  # older poses (by their send time) are stale and dropped
    resume_distance_m: float = 0.005  # after a hold, resume only from a pose this close to the tool tip
    resume_axis_deg: float = 5.0  # ...and with its pen axis this close to the held one
    perception_timeout_s: float = 1.0  # detection on and no processed frame for this long: hold
    # A pose from the future by more than the offset's uncertainty (rtt/2) plus this is stale too: the
    # clocks' drift since the estimate and the two loops' scheduling.
    pose_future_margin_ms: float = 5.0
    # The video-feedback baseline (camera/video_feedback.py): the camera's JPEG frames go to the operator
    # too, paced per servo tick (`RemoteSide.send_video_frame`). None: off, nothing of it is sent.
    video: VideoFeedbackConfig | None = None
    # For the poses DT1 computed with a foreign cloud (the operator's CloudApplied names the first), its
    # path already goes around the cloud: DT2 then leaves the cloud out of its own RMPflow, under the
    # guard (CLOUD_GUARD_FRACTION), instead of pushing the robot off that path a second time (3.6 mm RMS
    # near a box). New clouds and the poses in flight before DT1 had one are DT2's own: safety first.
    leave_avoidance_to_dt1: bool = True
    # The predicted target follows the prediction within the filter's own rate rules (sides/target_shaper.py),
    # so the steps in the prediction at each new frame are not clipped off DT1's path by the acceleration
    # rule. False: the prediction goes to the filter as it is.
    shape_target: bool = True
    # True: for the poses in flight before DT1 had a cloud (their path went around the one before), the
    # new cloud's novel points (a re-sighting's edge, a part the arm uncovers) are DT2's to avoid only while
    # a robot sphere is within the guard of them (CLOUD_GUARD_FRACTION of the clearance), as for a cloud
    # DT1 avoids: DT1 avoids them a round trip later, and DT2's own push on those poses meanwhile takes the
    # robot off DT1's path (2.6 mm at RTT 100 ms near a box). Off by default: issue 13 asks DT2 to apply a
    # new obstacle at once, whatever the operator side knows yet.
    guard_novel_points: bool = False

    def __post_init__(self) -> None:
        if not 50.0 <= self.servo_rate_hz <= 1000.0:
            raise ConfigError(f"servo_rate_hz must be in [50, 1000] Hz, got {self.servo_rate_hz}")
        ratio = self.servo_rate_hz / self.state_rate_hz if self.state_rate_hz > 0 else 0.0
        if not (ratio >= 1 and abs(ratio - round(ratio)) < 1e-9):
            raise ConfigError(
                f"state_rate_hz ({self.state_rate_hz}) must be positive and divide servo_rate_hz "
                f"({self.servo_rate_hz})"
            )
        if not 10.0 <= self.link_timeout_ms <= 10_000.0:
            raise ConfigError(f"link_timeout_ms must be in [10, 10000] ms, got {self.link_timeout_ms}")
        if not self.max_pose_age_ms > 0:
            raise ConfigError(f"max_pose_age_ms must be positive, got {self.max_pose_age_ms}")
        if not 0.0 < self.resume_distance_m <= 0.1:
            raise ConfigError(f"resume_distance_m must be in (0, 0.1] m, got {self.resume_distance_m}")
        if not 0.0 < self.resume_axis_deg <= 90.0:
            raise ConfigError(f"resume_axis_deg must be in (0, 90] deg, got {self.resume_axis_deg}")
        if len(self.safety.keep_out) > MAX_KEEP_OUT_BOXES:
            raise ConfigError(
                f"safety: at most {MAX_KEEP_OUT_BOXES} keep-out boxes (what the operator side can be sent), "
                f"got {len(self.safety.keep_out)}"
            )
        planes = sum(len(p.offsets) for p in self.safety.polytopes)
        if planes > MAX_FENCE_PLANES:
            raise ConfigError(
                f"safety: the polytopes have {planes} faces in all, at most {MAX_FENCE_PLANES} can be sent "
                "to the operator side"
            )
        if not 0.0 <= self.pose_future_margin_ms <= 1000.0:
            raise ConfigError(
                f"pose_future_margin_ms must be in [0, 1000] ms, got {self.pose_future_margin_ms}"
            )
        if not 0.05 <= self.perception_timeout_s <= 60.0:
            raise ConfigError(
                f"perception_timeout_s must be in [0.05, 60] s, got {self.perception_timeout_s}"
            )


@dataclass
class RemoteStats:
    """What the remote side counted (plain numbers, so they travel between processes)."""

    ticks: int = 0
    missed_ticks: int = 0
    pose_frames_received: int = 0
    pose_frames_applied: int = 0
    # The small keepalives (link/messages.py PoseKeepalive): taken in; based on the frame the prediction runs
    # from (the robot follows it: applied_pose_seq names them); based on another (a full frame was lost).
    pose_keepalives_received: int = 0
    pose_keepalives_applied: int = 0
    pose_keepalives_unmatched: int = 0
    dropped_duplicate_or_old: int = 0
    dropped_stale: int = 0
    rejected_far_after_hold: int = 0
    bad_datagrams: int = 0
    bytes_received: int = 0
    bytes_sent: int = 0
    robot_states_sent: int = 0
    cloud_chunks_sent: int = 0
    cloud_acks_received: int = 0  # the operator's CloudAcks: it holds the cloud whole
    # The pose seqs from which each twin applies the cloud held now (-1: none yet; the operator's from its
    # CloudApplied), the servo ticks DT2 left the cloud's avoiding (or all but its new points) to DT1, and
    # how often the guard took it back.
    cloud_from_pose_seq: int = -1
    cloud_dt1_from_pose_seq: int = -1
    cloud_left_to_dt1_ticks: int = 0
    cloud_guard_trips: int = 0
    watchdog_holds: int = 0  # link holds (the watchdog)
    deadman_holds: int = 0
    perception_holds: int = 0
    safety_holds: int = 0
    rejected_axis_after_hold: int = 0  # near enough, but the pen axis too far from the held one
    hold_reason: str = "link"  # why the robot is held now ("" while it follows): HoldReason's name, lower
    fault: str = ""  # the fatal fault that stopped the robot ("" when none)
    safety_interventions: int = 0  # commands the safety filter clipped or refused
    # The safety filter's own counts by rule (RemoteSide shares its filter's object: nothing per tick).
    safety_counts: SafetyCounts = field(default_factory=SafetyCounts)
    # The loop while teleoperating, from the first applied pose on (not while the other side starts up):
    teleop_ticks: int = 0
    teleop_missed_ticks: int = 0
    teleop_s: float = 0.0
    holding: bool = False
    hold_delays_s: list = field(default_factory=list)  # per hold: time from the last valid pose to the hold
    # Freshness by the estimated offset of the operator's clock (link/heartbeats.py):
    dropped_no_clock_offset: int = 0  # poses before the first estimate (the robot is held meanwhile)
    dropped_from_future: int = 0  # poses sent "later" than now beyond the tolerance (in dropped_stale too)
    heartbeats_sent: int = 0
    heartbeats_received: int = 0
    clock_offset_ms: float = float("nan")  # the operator's clock minus this side's, as estimated
    clock_rtt_ms: float = float("nan")  # the round trip of that estimate: it is right within ±rtt/2
    # The video feedback, counted apart from bytes_sent (the twin's own downlink): frames whose every
    # chunk went, frames replaced by a newer one before their first chunk went, and the chunks' bytes.
    video_frames_sent: int = 0
    video_frames_skipped: int = 0
    video_chunks_sent: int = 0
    video_bytes_sent: int = 0
    video_frames_too_large: int = 0  # over MAX_VIDEO_FRAME_BYTES: not sent
    object_updates_sent: int = 0  # the known tools' ObjectUpdates sent to the operator

    @property
    def safety_by_rule(self) -> dict[str, int]:
        """The safety rules that acted, each with its count of interventions."""
        return self.safety_counts.by_rule()


class RemoteSide:
    """DT2, RMPflow and the robot's servo stream, over any Transport and RobotDriver, on a Clock.

    The clock times the servo loop, the watchdog, the pose filter's staleness, the cloud keepalive and
    the link's timestamps (the real clock by default; a simulated one in the lock-step demo, which calls
    `tick` itself).
    """

    def __init__(
        self, config: RemoteConfig, transport: Transport, robot: RobotDriver, clock: Clock = REAL_CLOCK
    ):
        self.config = config
        self.clock = clock
        self.transport = transport
        self.robot = robot
        # DT2 places known tools as the camera finds them (tool slots) and no other object: foreign ones are
        # obstacles by their clouds (ObstacleMemory). Shape slots would only slow each pass over DT2.
        self.twin = DigitalTwin(
            dataclasses.replace(config.scene, object_slots=config.scene.object_slots.keeping()), name="DT2"
        )
        self.rmp = RmpFlow(self.twin.robot_model())
        self.stats = RemoteStats()
        self.heartbeats = HeartbeatExchange(Role.REMOTE, clock)
        self._answering = False  # robot states go back from the first pose judged by the clock offset
        self._dt_s = 1.0 / config.servo_rate_hz
        self.safety = SafetyFilter(config.safety, self.twin.model, self._dt_s)
        self.stats.safety_counts = self.safety.counts
        self.safety.check_home(config.scene.home_joints_rad)  # ConfigError: a fence that leaves out home
        c = config.safety
        self._shaper = (
            TargetShaper(
                tip_speed_m_s=c.tip_speed_m_s,
                tip_accel_m_s2=c.tip_accel_m_s2,
                free_speed_m_s=c.tip_accel_free_speed_m_s,
            )
            if config.shape_target
            else None
        )
        self._safety_rules = 0  # the rules that acted since the last RobotState
        self._limits_sent_s: float | None = None
        self._state_every = round(config.servo_rate_hz / config.state_rate_hz)
        self._seq_out = 0
        self._last_pose: PoseFrame | None = None
        self._last_stream_seq: int | None = None  # the newest pose or keepalive taken: older ones are dropped
        self._anchor_seq = 0  # the applied full frame the prediction runs from
        self._last_valid_rx_s: float | None = None  # the clock's time of the last applied pose
        self._target_velocity = np.zeros(3)
        self._target_accel = np.zeros(3)
        # The last applied frame, which the target's prediction starts from, and the correction fading out.
        self._predicting = False
        self._frames = FrameHistory()  # the applied frames the velocity is taken over
        self._anchor_position = np.zeros(3)
        self._anchor_velocity = np.zeros(3)
        self._anchor_accel = np.zeros(3)
        self._anchor_axis = np.array([0.0, 0.0, -1.0])
        self._anchor_gripper = 0
        self._anchor_s = 0.0  # when the frame would have come with the least transit seen (module doc)
        self._aimed_s = float("nan")  # the tick's time the target was last aimed at
        self._transit_floor_s: float | None = None
        self._transit_floor_at_s = 0.0
        self._correction = np.zeros(3)
        self._correction_s = 0.0
        self._aim = np.zeros(3)
        self._aim_before = np.zeros(3)
        self._q_command = np.zeros(6)
        self._gripper = 0
        self._tip_site = self.twin.model.site("pen_tip").id
        self._hold_reason = HoldReason.LINK  # until the first pose
        self._cos_resume_axis = float(np.cos(np.radians(config.resume_axis_deg)))
        self._applied_seq = 0
        self._perception_watched = False
        self._last_perception_s: float | None = None
        self.last_pose_applied_at_s: float | None = None
        self.last_joints: JointState | None = None  # what the last tick measured (perception reads it)
        self._cloud_m = np.zeros((0, 3))
        self._cloud_chunks = split_packed_cloud(self._cloud_m, cloud_id=0)  # what the keepalive sends
        self._cloud_field: CloudDistanceField | None = None  # the cloud's field, once built off the tick
        self.field_builder = DistanceFieldBuilder(background=builds_in_background(clock))
        self.known_tools = ToolPlacement(self.twin)  # what perception's detector reports (send_object_update)
        self._object_seq = 0
        self._cloud_id = 0
        self._cloud_queue: list = []
        self._cloud_sent_s: float | None = None
        # The ids the cloud now held went out under (its first sending and each repeat), and whether the
        # operator acknowledged one of them.
        self._cloud_ids: list[int] = []
        self._cloud_acked = False
        # The pose seq from which DT2 applies the cloud held now, and DT1's (None until the operator says);
        # the cloud before it that DT1 avoided (from its seq, with its field), and the new cloud's points
        # beyond the guard of that one (what DT1 still lacks while it avoids the old one); what DT2's
        # RMPflow has of the cloud now (_FULL, _NOVEL, _NONE), and whether the guard holds it at _FULL.
        self._cloud_from_seq = 0
        self._cloud_dt1_from_seq: int | None = None
        self._prior_dt1_from_seq: int | None = None
        self._prior_field: CloudDistanceField | None = None
        self._cloud_novel_m: np.ndarray | None = None
        self._cloud_avoided = _FULL
        self._cloud_guarded = False
        # The video frame whose chunks are going out (its bytes, id, capture stamp, next chunk, count),
        # and the newest frame waiting for it to finish (newest wins: a frame in flight is never cut).
        self._video_frame = b""
        self._video_frame_id = 0
        self._video_stamp_us = 0
        self._video_next_chunk = 0
        self._video_chunk_count = 0
        self._video_waiting: tuple[bytes, int] | None = None
        self._video_seq = 0
        self._pose_rx_s: float | None = None  # when the pose the next servo command uses was taken in
        # Pose in → servo out, per applied pose (s): from the tick that took the pose to its servo call.
        self.pose_to_servo_s = np.zeros(200_000)
        self.pose_to_servo_count = 0
        self.tick_started_s = math.nan  # the clock's time at the last tick's start
        self.recording: SideRecorder | None = None  # --record (sides/recording.py): a row per tick
        self.ros2: ToolPoseFeed | None = None  # --ros2 (sides/ros2_feed.py): DT2's tool pose, throttled

    def start(self) -> None:
        """Connect the robot and start from where it is: DT2 and RMPflow take its measured joints."""
        self.robot.connect()
        joints = self.last_joints = self.robot.read_joints()
        self.twin.sync_joints(joints.position_rad, gripper=joints.gripper)
        self.rmp.reset(joints.position_rad)
        self._q_command = np.array(joints.position_rad, dtype=float)
        self._gripper = int(round(joints.gripper))
        self._reset_safety(self.clock.now(), start=True)
        if not self.safety.fence.contains(self.rmp.tip_position(), self.config.safety.command_fence_margin_m):
            logger.warning(
                "the robot starts outside the geofence (tip at %s m): it will be led into it",
                np.round(self.rmp.tip_position(), 4).tolist(),
            )
        # Until the first pose, the robot is held where it is.
        self.stats.holding = True
        logger.info(
            "robot connected (%s), held at its measured joints until the first pose",
            type(self.robot).__name__,
        )

    def set_foreign_clouds(self, clouds: list[np.ndarray]) -> None:
        """Take the foreign objects perception found (world-frame point clouds, m).

        DT2's RMPflow keeps the robot clear of them at once, point by point, until their distance field,
        built off the tick, swaps in at a later tick's start (motion/distance_field_builder.py); the
        operator side gets them as point-cloud chunks, now and again every CLOUD_KEEPALIVE_S until it
        acknowledges them (an empty cloud tells it they are gone). DT2 takes the cloud as those chunks
        carry it (rounded to their step): DT1 gets the same points to the bit, so both twins build the
        same field. Each sending goes with a CloudApplied: DT2 treats every pose from the first one newer
        than those it took (`stats.cloud_from_pose_seq`) with this cloud.
        """
        points = (
            np.vstack([np.asarray(c, dtype=float).reshape(-1, 3) for c in clouds])
            if clouds
            else np.zeros((0, 3))
        )
        self._cloud_chunks = split_packed_cloud(points, cloud_id=0)  # lossless, a fifth of the bytes
        carried = cloud_points(self._cloud_chunks)
        if np.array_equal(carried, self._cloud_m):
            if not self._cloud_acked:  # the operator may not hold it yet: it goes again
                self._queue_cloud()
            return  # the cloud DT2 has (and its field, built or building)
        self._cloud_ids, self._cloud_acked = [], False
        last = self._last_stream_seq
        self._cloud_from_seq = 0 if last is None else (last + 1) & 0xFFFF_FFFF
        # Until DT1 has this cloud, the poses it sends went around the last one it said it had, if any:
        # of the new cloud, DT2 then avoids at once only the points beyond that one's guard.
        old_field, self._prior_field = self._cloud_field, None
        self._prior_dt1_from_seq, self._cloud_novel_m = self._cloud_dt1_from_seq, None
        if self._prior_dt1_from_seq is not None and old_field is not None and len(carried):
            self._prior_field = old_field
            guard_m = CLOUD_GUARD_FRACTION * self.rmp.config.clearance_m
            self._cloud_novel_m = points_beyond(carried, old_field, guard_m)
        self._cloud_dt1_from_seq = None
        self.stats.cloud_from_pose_seq, self.stats.cloud_dt1_from_pose_seq = self._cloud_from_seq, -1
        self._queue_cloud()
        self._cloud_m = carried
        self._cloud_field = None
        self._cloud_avoided, self._cloud_guarded = _FULL, False
        self.rmp.set_obstacles(self.known_tools.obstacles(carried))
        self.field_builder.submit(carried)

    def send_object_update(self, update: ObjectUpdate) -> None:
        """Take a known tool's update from perception's tracker: DT2 places it (its RMPflow keeps the robot
        clear of it at once), and it goes to the operator, stamped with this side's seq and clock.

        Before the operator's first pose there is nobody to send it to: the tracker's keepalive sends the
        tool again within a second, and the operator places a tool it hears of first in a keepalive.
        """
        if self.known_tools.apply(update):
            self._set_rmp_obstacles()
        if not self._answering:
            return
        message = dataclasses.replace(update, seq=self._object_seq, send_time_us=now_us(self.clock))
        self._object_seq = (self._object_seq + 1) & 0xFFFF_FFFF
        data = encode(message)
        self.transport.send(data)
        self.stats.bytes_sent += len(data)
        self.stats.object_updates_sent += 1

    def _queue_cloud(self) -> None:
        """Queue the cloud's chunks again under a new id (the same chunks: the same points to the bit)."""
        self._cloud_id = (self._cloud_id + 1) & 0xFFFF_FFFF
        stamp_us = now_us(self.clock)
        applied = CloudApplied(
            cloud_id=self._cloud_id, from_pose_seq=self._cloud_from_seq, send_time_us=stamp_us
        )
        self._cloud_queue = [
            applied,
            *(
                dataclasses.replace(c, cloud_id=self._cloud_id, send_time_us=stamp_us)
                for c in self._cloud_chunks
            ),
        ]
        self._cloud_sent_s = self.clock.now()
        self._cloud_ids = [*self._cloud_ids[-(MAX_CLOUD_REPEATS_KEPT - 1) :], self._cloud_id]

    def _send_cloud_chunks(self) -> None:
        repeat_s = CLOUD_ACKED_REFRESH_S if self._cloud_acked else CLOUD_KEEPALIVE_S
        if self._cloud_sent_s is not None and self.clock.now() - self._cloud_sent_s > repeat_s:
            self._queue_cloud()
        for _ in range(min(CLOUD_CHUNKS_PER_TICK, len(self._cloud_queue))):
            message = self._cloud_queue.pop(0)
            data = encode(message)
            self.transport.send(data)
            self.stats.bytes_sent += len(data)
            if not isinstance(message, CloudApplied):
                self.stats.cloud_chunks_sent += 1

    def _set_rmp_obstacles(self) -> None:
        """DT2's RMPflow obstacles: the known tools, and the cloud (through its field once built) while DT2
        avoids it itself."""
        field = self._cloud_field
        if self._cloud_avoided == _NONE:
            self.rmp.set_obstacles(self.known_tools.obstacles())
        elif self._cloud_avoided == _NOVEL:
            self.rmp.set_obstacles(self.known_tools.obstacles(self._cloud_novel_m))
        elif field is not None:  # the field's own points: no copy, no comparison
            self.rmp.set_obstacles(self.known_tools.obstacles(field.points_m, field))
        else:
            self.rmp.set_obstacles(self.known_tools.obstacles(self._cloud_m))

    def _share_cloud_avoidance(self) -> None:
        """Leave the cloud's avoiding to DT1 while DT2 follows a pose DT1 computed with it, unless a robot
        sphere comes within the guard (CLOUD_GUARD_FRACTION of the clearance; `leave_avoidance_to_dt1`).

        Until DT1 says it has the cloud, and for the poses it sent before it had it, DT2 avoids the cloud
        itself (safety first), less what DT1 avoided for them: the points near the cloud before, if DT1
        had that one. The guard reads the cloud's field (or the one before, while it builds): without
        one DT2 avoids the whole cloud.
        """
        dt1_from, field = self._cloud_dt1_from_seq, self._cloud_field
        applied_seq, prior_from = self._applied_seq, self._prior_dt1_from_seq
        avoided = _FULL
        if self.stats.pose_frames_applied:
            if dt1_from is not None and not seq_is_newer(dt1_from, applied_seq):
                avoided = _NONE
            elif (
                prior_from is not None
                and self._cloud_novel_m is not None
                and not seq_is_newer(prior_from, applied_seq)
            ):
                avoided = _NOVEL
                field = field if field is not None else self._prior_field
                if self.config.guard_novel_points and not self._near_novel_points():
                    avoided = _NONE  # nothing within the guard yet beyond what DT1 went around
        if avoided != _FULL and field is None:
            avoided = _FULL
        if avoided != _FULL and field is not None:
            rmp = self.rmp
            clearance_m = rmp.config.clearance_m
            nearest_m = float(np.min(field.distances(rmp.sphere_centres(rmp.q)) - rmp.sphere_radii_m))
            if self._cloud_guarded:
                self._cloud_guarded = nearest_m < clearance_m
            elif nearest_m < CLOUD_GUARD_FRACTION * clearance_m:
                self._cloud_guarded = True
                self.stats.cloud_guard_trips += 1
                logger.warning(
                    "the robot came within %.1f mm of the foreign cloud DT1 avoids: DT2 avoids it too "
                    "until it is %.0f mm away again",
                    1000 * nearest_m,
                    1000 * clearance_m,
                )
            if self._cloud_guarded:
                avoided = _FULL
        if avoided != self._cloud_avoided:
            self._cloud_avoided = avoided
            self._set_rmp_obstacles()
        if avoided != _FULL:
            self.stats.cloud_left_to_dt1_ticks += 1

    def _near_novel_points(self) -> bool:
        """Whether a robot sphere is within the guard (CLOUD_GUARD_FRACTION of the clearance) of the new
        cloud's novel points: then DT2 avoids them itself for the poses DT1 sent without them."""
        novel = self._cloud_novel_m
        if novel is None or not len(novel):
            return False
        rmp = self.rmp
        centres = rmp.sphere_centres(rmp.q)
        gaps = np.linalg.norm(centres[:, None, :] - novel[None, :, :], axis=2) - rmp.sphere_radii_m[:, None]
        return float(gaps.min()) < CLOUD_GUARD_FRACTION * rmp.config.clearance_m

    def send_video_frame(self, jpeg: bytes, captured_wall_s: float) -> None:
        """Queue a JPEG frame of the camera for the operator (the video baseline; `config.video` on).

        captured_wall_s: when it was captured, on this side's clock's wall time; its chunks carry it as
        their send time, so the operator knows the frame's age. A frame waits until the one in flight has
        gone whole, and a newer one replaces it meanwhile (`stats.video_frames_skipped`).
        """
        if self.config.video is None:
            raise ConfigError("video feedback is off (RemoteConfig.video is None): no frame can be sent")
        if len(jpeg) > MAX_VIDEO_FRAME_BYTES:  # the operator would refuse it: never a fault of the robot's
            if not self.stats.video_frames_too_large:
                logger.warning(
                    "a %d-byte video frame is over %d bytes and is not sent: lower the video's size or "
                    "JPEG quality; further ones are only counted",
                    len(jpeg),
                    MAX_VIDEO_FRAME_BYTES,
                )
            self.stats.video_frames_too_large += 1
            return
        if self._video_waiting is not None:
            self.stats.video_frames_skipped += 1
        self._video_waiting = (bytes(jpeg), round(captured_wall_s * 1_000_000))

    def _send_video_chunks(self) -> None:
        """Send at most `video.max_chunks_per_tick` chunks of the frame in flight, starting the next."""
        stats = self.stats
        budget = self.config.video.max_chunks_per_tick  # type: ignore[union-attr]  (video is on)
        while budget > 0:
            if self._video_next_chunk >= self._video_chunk_count:
                if self._video_waiting is None:
                    return
                self._video_frame, self._video_stamp_us = self._video_waiting
                self._video_waiting = None
                self._video_frame_id = (self._video_frame_id + 1) & 0xFFFF_FFFF
                self._video_next_chunk = 0
                self._video_chunk_count = video_chunk_count(len(self._video_frame))
            chunk = video_chunk(
                self._video_frame,
                self._video_next_chunk,
                frame_id=self._video_frame_id,
                codec=VideoCodec.JPEG,
                seq=self._video_seq,
                send_time_us=self._video_stamp_us,
            )
            data = encode(chunk)
            self.transport.send(data)
            self._video_seq = (self._video_seq + 1) & 0xFFFF_FFFF
            self._video_next_chunk += 1
            stats.video_chunks_sent += 1
            stats.video_bytes_sent += len(data)
            if self._video_next_chunk == self._video_chunk_count:
                stats.video_frames_sent += 1
            budget -= 1

    @property
    def faulted(self) -> bool:
        """Whether a fatal fault stopped the robot: the side ticks no more."""
        return self._hold_reason is HoldReason.FAULT

    def fault(self, reason: str) -> None:
        """A fatal fault: stop the robot now, tell the operator side, tick no more (see the module doc)."""
        if self.faulted:
            return
        stats = self.stats
        stats.fault = reason
        self._set_hold(HoldReason.FAULT)
        logger.error("fatal fault: %s; stopping the robot", reason)
        try:
            self.robot.stop()
        except Exception:  # the driver itself failed: its controller's own watchdog is what is left
            logger.exception(
                "robot.stop() failed after the fault: the controller's own watchdog must stop it"
            )
        try:
            try:
                joints = self.last_joints = self.robot.read_joints()
            except DeviceError:
                # The driver is gone (a crashed robot process): the operator side is still told, with the
                # last joints measured.
                if self.last_joints is None:
                    raise
                joints = self.last_joints
            if stats.bytes_received:
                self._send_state(joints)
        except Exception:
            logger.exception("could not send the fault to the operator side")

    def watch_perception(self) -> None:
        """Foreign-object detection is on: hold while no frame was processed for perception_timeout_s."""
        self._perception_watched = True
        self._last_perception_s = self.clock.now()

    def perception_frame(self) -> None:
        """Perception processed a frame now (its clouds, if any, come through set_foreign_clouds)."""
        self._last_perception_s = self.clock.now()

    def _set_hold(self, reason: HoldReason) -> None:
        stats = self.stats
        if not stats.holding:
            stats.holding = True
            if reason is HoldReason.LINK:
                stats.watchdog_holds += 1
            elif reason is HoldReason.DEADMAN:
                stats.deadman_holds += 1
            elif reason is HoldReason.PERCEPTION:
                stats.perception_holds += 1
            elif reason is HoldReason.SAFETY:
                stats.safety_holds += 1
        if reason is HoldReason.FAULT or self._hold_reason is not HoldReason.FAULT:
            self._hold_reason = reason
            stats.hold_reason = reason.name.lower()

    def tick(self) -> None:
        """One servo tick (see the module doc); a fatal fault in it stops the robot instead of raising."""
        if self.faulted:
            return
        try:
            self._tick()
        except Exception as exc:
            self.fault(f"{type(exc).__name__} in the servo tick: {exc}")
        if self.recording is not None:
            self.recording.servo_tick(self)
        if self.ros2 is not None:
            self.ros2.servo_tick(self)

    def _tick(self) -> None:
        now_s = self.clock.now()
        self.tick_started_s = now_s
        if (built := self.field_builder.take()) is not None:  # between two steps, never within one
            self._cloud_field = built[1]
            self._set_rmp_obstacles()
        self._receive(now_s)
        if self.faulted:  # the operator side reported a fault
            return
        if self.config.leave_avoidance_to_dt1 and len(self._cloud_m):
            self._share_cloud_avoidance()
        stats = self.stats
        if (
            not stats.holding
            and self._last_valid_rx_s is not None
            and now_s - self._last_valid_rx_s > self.config.link_timeout_ms / 1000.0
        ):
            stats.hold_delays_s.append(now_s - self._last_valid_rx_s)
            self._set_hold(HoldReason.LINK)
            logger.warning(
                "watchdog hold: no valid pose for %.1f ms (timeout %g ms); the robot is held",
                1000 * stats.hold_delays_s[-1],
                self.config.link_timeout_ms,
            )
        if (
            self._perception_watched
            and self._last_perception_s is not None
            and now_s - self._last_perception_s > self.config.perception_timeout_s
            and self._hold_reason is not HoldReason.PERCEPTION
        ):
            was_following = not stats.holding
            self._set_hold(HoldReason.PERCEPTION)
            if was_following:
                logger.warning(
                    "perception hold: no processed camera frame for %.2f s (limit %g s); the robot is held",
                    now_s - self._last_perception_s,
                    self.config.perception_timeout_s,
                )
        if not stats.holding:
            self._predict_target(now_s)
            q = self.rmp.step(self._dt_s)
            if not all_finite(q):
                self.fault(f"RMPflow returned a non-finite joint target {q}")
                return
            checked = self.safety.check_command(self._q_command, q, self._dt_s)
            self._note_safety(self.safety.last_command_rules)
            if checked is None:
                self._set_hold(HoldReason.SAFETY)
                rules = self.safety.last_command_rules
                logger.warning("safety hold: the command check refused a joint command (%s)", rules)
                self.rmp.reset(self._q_command)
            else:
                self._q_command = checked
        self.robot.servo(self._q_command, self._dt_s)
        if self._pose_rx_s is not None and not stats.holding:
            if self.pose_to_servo_count < len(self.pose_to_servo_s):
                self.pose_to_servo_s[self.pose_to_servo_count] = self.clock.now() - self._pose_rx_s
                self.pose_to_servo_count += 1
            self._pose_rx_s = None
        joints = self.last_joints = self.robot.read_joints()
        self.twin.sync_joints(joints.position_rad, joints.velocity_rad_s, gripper=joints.gripper)
        # The state goes to whoever sends us poses: only heartbeats until a pose could be judged by the
        # operator's clock, so the first state says what became of a pose.
        answering = self._answering
        if stats.ticks % self._state_every == 0 and answering:
            self._send_state(joints)
            if self._limits_sent_s is None or self.clock.now() - self._limits_sent_s > SAFETY_LIMITS_EVERY_S:
                self._send_limits()
        if answering and (self._cloud_queue or self._cloud_sent_s is not None):
            self._send_cloud_chunks()
        if answering and self.config.video is not None:
            self._send_video_chunks()
        if stats.bytes_received and self.heartbeats.due(self.clock.now()):
            self._send_heartbeat()
        stats.ticks += 1

    def _receive(self, now_s: float) -> None:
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
            if isinstance(message, PoseFrame):
                self._take_pose(message, now_s)
            elif isinstance(message, PoseKeepalive):
                self._take_keepalive(message, now_s)
            elif isinstance(message, Heartbeat):
                self._take_heartbeat(message)
            elif isinstance(message, CloudAck):
                self._take_cloud_ack(message)
            elif isinstance(message, CloudApplied):
                self._take_cloud_applied(message)

    def _take_pose(self, frame: PoseFrame, now_s: float) -> None:
        stats = self.stats
        stats.pose_frames_received += 1
        last = self._last_pose
        if not self._take_stream_header(frame, now_s):
            return
        self._last_pose = frame
        if not frame.deadman_held:
            return
        position = np.array(frame.position_m)
        axis = quat_z_axis(np.array(frame.orientation))
        if stats.holding:
            if self._hold_reason is HoldReason.PERCEPTION and (
                self._last_perception_s is None
                or now_s - self._last_perception_s > self.config.perception_timeout_s
            ):
                return  # perception is still behind
            # Held: rmp's state is the held command (reset below from _q_command, the same joints).
            self.rmp.reset(self._q_command)
            if np.linalg.norm(position - self.rmp.tip_position()) > self.config.resume_distance_m:
                stats.rejected_far_after_hold += 1
                return
            if float(axis @ self.rmp.tip_axis()) < self._cos_resume_axis:
                stats.rejected_axis_after_hold += 1
                return
            # Resume from where the robot is commanded to be, at rest: no jump, no stored momentum.
            self._reset_safety(now_s, start=not stats.pose_frames_applied)
            reason = self._hold_reason
            stats.holding = False
            self._hold_reason = HoldReason.NONE
            stats.hold_reason = ""
            if stats.pose_frames_applied:
                logger.info("resumed after a %s hold: a pose came near the held tip", reason.name.lower())
            else:
                logger.info("first pose applied: the robot follows DT2")
            last = None
        if last is None:  # a (re)start: nothing to extrapolate from
            self._frames.clear()
        # A gap or a glitch gives no velocity either (pose_stream.frame_velocity).
        self._target_velocity = self._frames.velocity(
            position, frame.send_time_us, accel_out=self._target_accel
        )
        self._frames.push(position, frame.send_time_us)
        # The new frame's prediction starts where the last one's has got to (no step): the gap between them,
        # the correction, fades out over CORRECTION_FADE_S from now.
        continued = last is not None and self._predicting
        if continued:
            self._aim_at(now_s, out=self._aim_before)
        self._anchor_position[:] = position
        self._anchor_velocity[:] = self._target_velocity
        self._anchor_accel[:] = self._target_accel
        self._anchor_axis[:] = axis
        self._anchor_gripper = frame.gripper
        self._anchor_s = now_s - self._lateness_s(frame, now_s)
        self._correction[:] = 0.0
        self._correction_s = now_s
        if continued:
            self._correction[:] = self._aim_before - self._aim_at(now_s, out=self._aim)
        self._predicting = True
        if not self._aim_target(now_s, "the filter refused a pose"):
            return
        self._applied_seq = self._anchor_seq = frame.seq
        self.last_pose_applied_at_s = now_s
        self._pose_rx_s = self.clock.now()
        stats.pose_frames_applied += 1

    def _take_cloud_ack(self, ack: CloudAck) -> None:
        """The operator holds a cloud whole: if it is the one held now (any of its repeats), stop repeating.

        An ack of an older cloud says nothing of the newer one, which goes on being repeated until its own
        ack. Authenticated like every datagram on a keyed link, so only the operator can quiet the cloud.
        """
        self.stats.cloud_acks_received += 1
        if ack.cloud_id in self._cloud_ids:
            self._cloud_acked = True

    def _take_cloud_applied(self, applied: CloudApplied) -> None:
        """DT1 applies the cloud held now (one of its ids) from pose `from_pose_seq` on: its first word."""
        if applied.cloud_id in self._cloud_ids and self._cloud_dt1_from_seq is None:
            self._cloud_dt1_from_seq = applied.from_pose_seq
            self.stats.cloud_dt1_from_pose_seq = applied.from_pose_seq

    def _take_stream_header(self, message: PoseFrame | PoseKeepalive, now_s: float) -> bool:
        """What a pose and a keepalive share: drop one not newer in the stream or not fresh, stop on an
        operator fault, feed the watchdog, hold at once on a released deadman. False: dropped or faulted,
        nothing more to do; True: taken (with the deadman released the robot is held already)."""
        last = self._last_stream_seq
        if last is not None and not seq_is_newer(message.seq, last):
            self.stats.dropped_duplicate_or_old += 1
            return False
        if not self._fresh(message):
            return False
        if message.operator_fault:
            self.fault("the operator side reported a fault")
            return False
        # The link is alive (the watchdog counts it) whatever the message asks for.
        self._last_valid_rx_s = now_s
        self._last_stream_seq = message.seq
        if not message.deadman_held:
            if not self.stats.holding:
                logger.warning("deadman released: the robot is held")
            if self._hold_reason is not HoldReason.PERCEPTION:
                self._set_hold(HoldReason.DEADMAN)
        return True

    def _take_keepalive(self, keepalive: PoseKeepalive, now_s: float) -> None:
        """A keepalive (link/messages.py): liveness and the deadman and fault bits, never a target nor a
        resume. One based on the frame the prediction runs from names its seq as the applied one (the
        robot follows the very prediction the operator's DT1 is on); one based on another frame (a full
        frame was lost) is counted, and the prediction goes on from the last applied frame until the
        operator's next full frame, at most full_refresh_s later."""
        stats = self.stats
        stats.pose_keepalives_received += 1
        if not self._take_stream_header(keepalive, now_s) or not keepalive.deadman_held or stats.holding:
            return
        if self._predicting and keepalive.based_on_seq == self._anchor_seq:
            self._applied_seq = keepalive.seq
            stats.pose_keepalives_applied += 1
        else:
            stats.pose_keepalives_unmatched += 1

    def _lateness_s(self, frame: PoseFrame, now_s: float) -> float:
        """How much later than the quickest recent frame this one came (s, at most MAX_LATENESS_S).

        The transit (our wall clock less its send time: the link's delay, the wait for this servo tick, and
        any offset between the hosts' clocks) is compared with its floor, the least transit lately (it
        creeps up TRANSIT_FLOOR_CREEP s per s, so a lasting change of delay or clock drift is followed):
        the prediction then runs on the operator's send times, a constant delay behind, unshaken by the
        link's jitter and the servo tick's phase."""
        transit_s = self.clock.wall_time() - frame.send_time_us / 1e6
        floor = self._transit_floor_s
        if floor is not None:
            floor += (now_s - self._transit_floor_at_s) * TRANSIT_FLOOR_CREEP
        if floor is None or transit_s < floor:
            floor = transit_s
        self._transit_floor_s, self._transit_floor_at_s = floor, now_s
        return min(transit_s - floor, MAX_LATENESS_S)

    def _aim_at(self, now_s: float, out: np.ndarray) -> np.ndarray:
        """The target by now: the last frame's prediction (sides/pose_stream.py) plus what is left of the
        correction from the frame before."""
        predict_position(
            self._anchor_position,
            self._anchor_velocity,
            now_s - self._anchor_s,
            out=out,
            accel_m_s2=self._anchor_accel,
        )
        out += self._correction * math.exp(-(now_s - self._correction_s) / CORRECTION_FADE_S)
        return out

    def _aim_target(self, now_s: float, refused: str) -> bool:
        """Aim RMPflow at the target by now, through the safety filter; False: the filter held the robot.

        Every servo tick's target passes the filter, so its rate limits see the prediction's own steps
        whatever the frame rate."""
        self._aimed_s = now_s
        raw = aim = self._aim_at(now_s, out=self._aim)
        shaper = self._shaper
        if shaper is not None:
            shaped, _ = shaper.shape(raw, now_s)
            # A prediction the shaper cannot stay near (a wild target) goes to the filter as it is: taming
            # it is the filter's, and its interventions are what the operator is told.
            if math.dist(shaped.tolist(), raw.tolist()) <= SHAPER_REACH_M:  # lists: 4x quicker than arrays
                aim = shaped
        contact = self.twin.tool_tip_contact()
        safe = self.safety.filter_target(
            aim,
            self._anchor_axis,
            self._anchor_velocity,
            self._anchor_gripper,
            contact.force_vector_n,
            self.twin.joint_positions(),
            now_s,
        )
        self._note_safety(safe.rules)
        if safe.hold:
            if not self.stats.holding:
                logger.warning("safety hold: %s (%s)", refused, safe.rules)
            self._set_hold(HoldReason.SAFETY)
            return False
        if shaper is not None and aim is raw:  # the shaper goes on from the filter's target
            shaper.seat(safe.position_m, safe.velocity_m_s, raw, now_s)
        self.rmp.set_target(safe.position_m, axis=safe.axis, velocity_m_s=safe.velocity_m_s)
        if safe.gripper != self._gripper:
            self._gripper = safe.gripper
            self.robot.command_gripper(safe.gripper)
        return True

    def _predict_target(self, now_s: float) -> None:
        """Between frames: aim at the predicted target (the frame's own tick aimed in _take_pose)."""
        if self._predicting and now_s != self._aimed_s:
            self._aim_target(now_s, "the filter refused the predicted target")

    def _fresh(self, frame: PoseFrame | PoseKeepalive) -> bool:
        """Whether a pose is fresh by its send time on this clock (the operator's offset estimated); the
        drops are counted."""
        estimator = self.heartbeats.estimator
        offset_us, rtt_us = estimator.offset_us, estimator.rtt_us
        if offset_us is None or rtt_us is None:
            self.stats.dropped_no_clock_offset += 1
            return False
        self._answering = True
        age_us = now_us(self.clock) - (frame.send_time_us - offset_us)
        if age_us > self.config.max_pose_age_ms * 1000:
            self.stats.dropped_stale += 1
            return False
        if -age_us > rtt_us / 2 + self.config.pose_future_margin_ms * 1000:
            self.stats.dropped_stale += 1
            self.stats.dropped_from_future += 1
            return False
        return True

    def _take_heartbeat(self, heartbeat: Heartbeat) -> None:
        self.heartbeats.take(heartbeat, now_us(self.clock))
        stats = self.stats
        stats.heartbeats_received = self.heartbeats.received
        estimator = self.heartbeats.estimator
        if estimator.offset_us is not None and estimator.rtt_us is not None:
            if math.isnan(stats.clock_offset_ms):
                logger.info(
                    "the operator's clock is %+.3f ms from this side's (±%.3f ms): poses are judged by it",
                    estimator.offset_us / 1000,
                    estimator.rtt_us / 2000,
                )
            stats.clock_offset_ms = estimator.offset_us / 1000
            stats.clock_rtt_ms = estimator.rtt_us / 1000

    def _send_heartbeat(self) -> None:
        data = encode(self.heartbeats.make())
        self.transport.send(data)
        self.stats.bytes_sent += len(data)
        self.stats.heartbeats_sent += 1

    def _reset_safety(self, now_s: float, start: bool = False) -> None:
        """Restart the filter's rate limits from the held robot.

        At a resume the first target is the held tip itself and the next ones leave it at the limits:
        the robot starts from rest where it was (a first step of a whole pose period's 2.5 mm made a
        resync jump in eval faults). At the first pose (`start=True`) the last target counts as one pose
        period old, so the operator's first pose, micrometres and a milliradian off the robot's tip, is
        no intervention (timed from the start itself, it read as two at every demo's start)."""
        since_s = now_s - self.config.safety.max_rate_interval_s if start else now_s
        self.safety.reset(self.rmp.tip_position(), self.rmp.tip_axis(), self._gripper, since_s)
        if self._shaper is not None:
            self._shaper.reset(self.rmp.tip_position(), now_s)

    def _note_safety(self, rules) -> None:
        if rules:
            self._safety_rules |= int(rules)
            self.stats.safety_interventions = self.safety.counts.total

    def safety_limits(self) -> SafetyLimits:
        """The limits this side enforces, as the operator side is sent them."""
        c = self.config.safety

        def box(b: FenceBox) -> tuple[float, ...]:
            return tuple(v for i in range(3) for v in (b.lower_m[i], b.upper_m[i]))

        planes = tuple(
            (*normal, offset)
            for p in c.polytopes
            for normal, offset in zip(np.asarray(p.normals), np.asarray(p.offsets), strict=True)
        )
        return SafetyLimits(
            seq=0,
            send_time_us=now_us(self.clock),
            fence_box_m=box(c.geofence),
            tip_speed_m_s=c.tip_speed_m_s,
            contact_force_n=c.contact_force_n,
            tilt_cone_deg=c.tilt_cone_deg,
            keep_out_boxes_m=tuple(box(b) for b in c.keep_out),
            fence_planes=planes,
        )

    def _send_limits(self) -> None:
        data = encode(self.safety_limits())
        self.transport.send(data)
        self.stats.bytes_sent += len(data)
        self._limits_sent_s = self.clock.now()

    def _send_state(self, joints) -> None:
        contact = self.twin.tool_tip_contact()
        state = RobotState(
            seq=self._seq_out,
            send_time_us=now_us(self.clock),
            joint_positions_rad=tuple(joints.position_rad),
            joint_velocities_rad_s=tuple(joints.velocity_rad_s),
            gripper=int(round(min(max(joints.gripper, 0), 255))),
            tool_tip_force_n=tuple(contact.force_vector_n),
            in_contact=contact.in_contact,
            watchdog_holding=self.stats.holding,
            fault=self.faulted,
            hold_reason=self._hold_reason if self.stats.holding else HoldReason.NONE,
            applied_pose_seq=self._applied_seq,
            safety_limited=bool(self._safety_rules),
            safety_interventions=self.stats.safety_interventions & 0xFFFF_FFFF,
            safety_rules=self._safety_rules & 0xFFFF,
        )
        self._safety_rules = 0
        data = encode(state)
        self.transport.send(data)
        self._seq_out = (self._seq_out + 1) & 0xFFFF_FFFF
        self.stats.robot_states_sent += 1
        self.stats.bytes_sent += len(data)

    def run(self, duration_s: float, stop=None, on_tick=None) -> RemoteStats:
        """Run the servo loop on the side's clock for duration_s (or until stop.is_set())."""
        clock = self.clock
        loop = DeadlineLoop(self.config.servo_rate_hz, clock)
        start = None  # (the clock's time, ticks, missed) at the first applied pose
        # A lock-step simulated robot advances only when it is served; a real one's time goes on while
        # this loop is late. So when ticks were skipped, the simulation lets that time pass (the last
        # target held, as servoj does), and the simulated world keeps to the wall clock under load.
        catch_up = getattr(self.robot, "advance", None)
        with no_gc_pauses():
            end = clock.now() + duration_s  # after its collection (as loop 1's, sides/operator.py)
            while clock.now() < end and not (stop is not None and stop.is_set()) and not self.faulted:
                missed = loop.missed
                loop.wait()
                if catch_up is not None and loop.missed > missed:
                    # In steps a servo target may stand for: a stall of seconds (a suspended or starved
                    # process) is time the world lets pass, not a bad argument that kills the side.
                    lag_s = (loop.missed - missed) * self._dt_s
                    while lag_s > 0.0:
                        catch_up(min(lag_s, MAX_SERVO_DT_S))
                        lag_s -= MAX_SERVO_DT_S
                self.tick()
                if start is None and self.stats.pose_frames_applied:
                    start = (clock.now(), loop.ticks, loop.missed)
                if on_tick is not None:
                    try:
                        on_tick(self)
                    except Exception as exc:  # the runner's own work on the tick (log, perception)
                        self.fault(f"{type(exc).__name__} after the servo tick: {exc}")
        stats = self.stats
        stats.missed_ticks = loop.missed
        if start is not None:
            stats.teleop_s = clock.now() - start[0]
            stats.teleop_ticks = loop.ticks - start[1]
            stats.teleop_missed_ticks = loop.missed - start[2]
        return stats
