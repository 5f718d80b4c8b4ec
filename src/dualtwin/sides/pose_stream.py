"""The send-on-delta pose stream: when the operator side sends a pose, and the predictor both sides share.

Both sides extrapolate the target the same way between frames (`predict_position`): from the last frame's
position along a parabola through it, a recent frame at least VELOCITY_BASELINE_S older and one as much older
again (`FrameHistory.velocity`: velocity and acceleration, from their send times; the chord's velocity alone
when there are two frames, across a gap, or for a jolt), for at most PREDICTION_HORIZON_S. A hand on a curve
(the spiral) is then followed without a correction each time the straight line leaves it. The remote aims
RMPflow at that prediction every servo tick; the operator side runs the same prediction on the frames it sent
and sends a new pose only when DT1 is off it by more than the position threshold, when the pen axis turned by
more than the axis threshold, when a discrete field (gripper, clutch, deadman, scaling preset) changed, or
when the keepalive interval passed, so the remote's watchdog always has a fresh pose. Nothing is sent faster
than the pose rate (its highest rate).

A keepalive that is due goes as the small PoseKeepalive (link/messages.py: "DT1 is where the prediction
from frame N says", no position) when three things hold, else as a full frame: a robot state said the remote
follows the last full frame (the operator side checks that: RobotState.applied_pose_seq names that frame or
a keepalive based on it), the last full frame is younger than full_refresh_s, and DT1 is within
small_keepalive_error of the threshold from the prediction (`keepalive_small` says the last two). So a full
frame lost on the way is never acknowledged: the next keepalive goes full, and corrects the remote one
keepalive later, as when every keepalive was a full frame. Meanwhile the remote predicts from its last
applied frame; the keepalives, based on another frame, keep its watchdog alive and are counted.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from dualtwin.errors import ConfigError

# A faster frame-to-frame velocity is a glitch (a jump, a resync), not a motion: predict no motion then.
MAX_TARGET_SPEED_M_S = 0.5
# Frames further apart than this span a gap (frames lost, the stream stopped): their difference is not the
# target's velocity. The remote's watchdog (100 ms by default) holds the robot after such a gap anyway;
# below it, two keepalives with one lost between (2 × 48 ms) still give the velocity.
VELOCITY_GAP_S = 0.1
# The velocity is taken over this much time at least: against the newest earlier frame sent this long
# before, so that a frame sent one pose period (10 ms) after the last does not give a velocity that a
# millisecond of the loops' timing (in the send times) throws off by a tenth.
VELOCITY_BASELINE_S = 0.02
# A faster change of velocity between frames is no steady motion of a hand's (the pen's touch-down, a
# glitch): the prediction keeps to the chord's velocity then. The spiral's tightest turn at 20 mm/s needs
# 0.04 m/s²; at 1 m/s² the lock-step demo's touch-down made 2 safety interventions, at 0.2 none.
MAX_TARGET_ACCEL_M_S2 = 0.2
HISTORY_FRAMES = 8  # the recent frames kept for that (the oldest serves when none is old enough)
# The prediction goes on this long after a frame at most, then the target waits: the watchdog's default, by
# which time a frame must have come.
PREDICTION_HORIZON_S = 0.1
# The remote starts a new frame's prediction where the last one's had got to and fades the difference (at
# most about the position threshold) out with this time constant: a step at the threshold's 0.1 mm in one
# 2 ms servo tick would be 50 mm/s on top of the motion, past the safety filter's free speed.
CORRECTION_FADE_S = 0.008


def frame_velocity(
    previous_position_m, previous_send_us: int, position_m, send_us: int, out: np.ndarray | None = None
) -> np.ndarray:
    """Return the target's velocity (m/s) between two frames from their send times; zero across a gap
    (more than VELOCITY_GAP_S, or not later) or above MAX_TARGET_SPEED_M_S."""
    velocity = np.zeros(3) if out is None else out
    dt_s = (send_us - previous_send_us) / 1e6
    if not 0.0 < dt_s <= VELOCITY_GAP_S:
        velocity[:] = 0.0
        return velocity
    for i in range(3):
        velocity[i] = (position_m[i] - previous_position_m[i]) / dt_s
    if math.sqrt(velocity @ velocity) > MAX_TARGET_SPEED_M_S:
        velocity[:] = 0.0
    return velocity


class FrameHistory:
    """The last frames' positions and send times, and the target's velocity from them (`velocity`).

    Both sides keep one over the frames the prediction runs on: the operator side over those it sent,
    the remote over those it applied."""

    def __init__(self) -> None:
        self._positions = np.zeros((HISTORY_FRAMES, 3))
        self._send_us = np.zeros(HISTORY_FRAMES, dtype=np.int64)
        self._count = 0  # frames pushed since the last clear

    def clear(self) -> None:
        """Forget every frame (a new start: the next frame predicts no motion)."""
        self._count = 0

    def velocity(
        self, position_m, send_us: int, out: np.ndarray | None = None, accel_out: np.ndarray | None = None
    ) -> np.ndarray:
        """Return the velocity from the newest kept frame sent VELOCITY_BASELINE_S or more before send_us
        (or the oldest kept) to this one, as `frame_velocity` gives it; zero with none kept.

        With accel_out, the motion is fitted with a parabola through three frames (this one, that one, and
        the newest kept frame VELOCITY_BASELINE_S or more before that): accel_out gets its acceleration,
        and the velocity returned is the parabola's at this frame, not the chord's. A spiral's curvature
        is then predicted, not left for the position threshold to catch. Without a third frame, across a
        gap, or above MAX_TARGET_ACCEL_M_S2, the acceleration is zero and the velocity the chord's."""
        velocity = np.zeros(3) if out is None else out
        if accel_out is not None:
            accel_out[:] = 0.0
        kept = min(self._count, HISTORY_FRAMES)
        if kept == 0:
            velocity[:] = 0.0
            return velocity
        back = self._back_before(send_us, 1, kept)
        slot = (self._count - back) % HISTORY_FRAMES
        frame_velocity(self._positions[slot], int(self._send_us[slot]), position_m, send_us, out=velocity)
        if accel_out is None or back == kept or not velocity.any():
            return velocity
        older_back = self._back_before(int(self._send_us[slot]), back + 1, kept)
        older = (self._count - older_back) % HISTORY_FRAMES
        if int(self._send_us[slot]) - int(self._send_us[older]) < round(VELOCITY_BASELINE_S * 1e6):
            return velocity
        earlier = frame_velocity(
            self._positions[older], int(self._send_us[older]), self._positions[slot], int(self._send_us[slot])
        )
        if not earlier.any():
            return velocity
        # The chords' velocities belong to their intervals' midpoints: the acceleration is their change
        # over the time between the midpoints, and the velocity at this frame half an interval on.
        t0, t1, t2 = (int(self._send_us[older]) / 1e6, int(self._send_us[slot]) / 1e6, send_us / 1e6)
        span_s = (t2 - t0) / 2
        for i in range(3):
            accel_out[i] = (velocity[i] - earlier[i]) / span_s
        if math.sqrt(accel_out @ accel_out) > MAX_TARGET_ACCEL_M_S2:
            accel_out[:] = 0.0
            return velocity
        half_s = (t2 - t1) / 2
        for i in range(3):
            velocity[i] += accel_out[i] * half_s
        return velocity

    def _back_before(self, send_us: int, first_back: int, kept: int) -> int:
        """How many frames back (from first_back on) the newest kept frame sent VELOCITY_BASELINE_S or
        more before send_us lies, or the oldest kept."""
        baseline_us = round(VELOCITY_BASELINE_S * 1e6)
        back = first_back
        while back < kept:
            slot = (self._count - back) % HISTORY_FRAMES
            if send_us - int(self._send_us[slot]) >= baseline_us:
                break
            back += 1
        return back

    def push(self, position_m, send_us: int) -> None:
        """Keep this frame (the newest)."""
        slot = self._count % HISTORY_FRAMES
        self._positions[slot] = position_m
        self._send_us[slot] = send_us
        self._count += 1


def predict_position(
    position_m,
    velocity_m_s,
    elapsed_s: float,
    out: np.ndarray | None = None,
    accel_m_s2: np.ndarray | None = None,
) -> np.ndarray:
    """Return the predicted target elapsed_s after its frame: along the velocity (and the acceleration,
    when given), for PREDICTION_HORIZON_S at most, and never backwards: a slowing target stops where its
    velocity along the frame's would turn, instead of coming back."""
    predicted = np.zeros(3) if out is None else out
    tau = min(max(elapsed_s, 0.0), PREDICTION_HORIZON_S)
    if accel_m_s2 is None:
        for i in range(3):
            predicted[i] = position_m[i] + velocity_m_s[i] * tau
        return predicted
    along = float(accel_m_s2 @ velocity_m_s)
    if along < 0.0:
        tau = min(tau, -float(velocity_m_s @ velocity_m_s) / along)
    for i in range(3):
        predicted[i] = position_m[i] + (velocity_m_s[i] + 0.5 * accel_m_s2[i] * tau) * tau
    return predicted


@dataclass(frozen=True, kw_only=True)
class PoseStreamConfig:
    """When the operator side sends a pose on change (see the module doc)."""

    # DT1 this far off the remote's prediction: send. On the lock-step demo's spiral (docs/architecture.md)
    # 0.07 mm gives 21.7 frames/s (mostly keepalives) and a tracking RMS of 0.162 mm, under the 0.2 mm the
    # issue asks; 0.05 mm saves little tracking for more frames, and its prediction's overshoot where the pen
    # touches down made 10 safety interventions.
    position_threshold_m: float = 7e-5
    # The pen axis turned this far from the last frame's (the remote holds the axis between frames): send.
    axis_threshold_deg: float = 0.5
    # No frame for this long: send one anyway. The remote's watchdog holds after 100 ms without a valid pose:
    # 48 ms puts two frames in each watchdog period, so one lost keepalive (a 96 ms gap) does not hold, and
    # leaves the stream at about 21 frames/s, which with 46 B sealed frames and the clock heartbeats keeps
    # the uplink under 1,100 B/s.
    keepalive_s: float = 0.048
    # A due keepalive goes as the small PoseKeepalive (31 B sealed, against 46) only while the last full
    # frame is younger than this; else as a full frame. It bounds how long the remote may run another
    # prediction than the operator's (its velocity from other frames, after a frame was lost) and keeps
    # the full frames within VELOCITY_GAP_S of each other, so the velocity survives: at 144 ms the lock-step
    # demo sent more frames (1,066 B/s, tracking 0.235 mm) than at 96 ms (953 B/s, 0.162 mm).
    full_refresh_s: float = 0.096
    # ...and only while DT1 is within this fraction of position_threshold_m of the prediction: further off,
    # a fresh full frame re-anchors the prediction before DT1 leaves it (on the lock-step demo 1.0 gave
    # 24.7 datagrams/s and 1,029 B/s, 0.5 gave 21.7 and 953 B/s at the same tracking; 0.25 as 0.5).
    small_keepalive_error: float = 0.5

    def __post_init__(self) -> None:
        if not 1e-6 <= self.position_threshold_m <= 0.01:
            raise ConfigError(
                f"position_threshold_m must be in [1e-6, 0.01] m, got {self.position_threshold_m}"
            )
        if not 0.001 <= self.axis_threshold_deg <= 10.0:
            raise ConfigError(f"axis_threshold_deg must be in [0.001, 10] deg, got {self.axis_threshold_deg}")
        if not 0.001 <= self.keepalive_s <= PREDICTION_HORIZON_S:
            raise ConfigError(
                f"keepalive_s must be in [0.001, {PREDICTION_HORIZON_S:g}] s (the prediction's horizon, "
                f"within the remote's watchdog), got {self.keepalive_s}"
            )
        if not self.keepalive_s <= self.full_refresh_s <= 1.0:
            raise ConfigError(
                f"full_refresh_s must be in [keepalive_s ({self.keepalive_s:g}), 1] s (at keepalive_s every "
                f"keepalive is a full frame), got {self.full_refresh_s}"
            )
        if not 0.0 <= self.small_keepalive_error <= 1.0:
            raise ConfigError(
                f"small_keepalive_error must be in [0, 1] (of position_threshold_m; 0: a small keepalive "
                f"only while DT1 is exactly on the prediction), got {self.small_keepalive_error}"
            )


class SendReason(enum.IntEnum):
    """Why the stream sends a pose now (NONE: it does not)."""

    NONE = 0
    FIRST = 1  # nothing sent yet
    DISCRETE = 2  # gripper, clutch, deadman or scaling preset changed
    POSITION = 3  # DT1 is off the remote's prediction by more than the threshold
    AXIS = 4  # the pen axis turned by more than the threshold
    KEEPALIVE = 5  # the keepalive interval passed


class PoseStream:
    """The operator side's send decision: `decide` each loop tick; on KEEPALIVE `keepalive_small` says
    which form; `sent` after each full frame it sends, `sent_keepalive` after each small keepalive.

    `min_interval_s` is the pose rate's period: nothing goes out faster. Times are the side's clock (s);
    send times are the frames' `send_time_us`, from which the velocity is estimated as the remote does.
    """

    def __init__(self, config: PoseStreamConfig, min_interval_s: float) -> None:
        self.config = config
        self._min_interval_s = min_interval_s
        self._cos_axis = math.cos(math.radians(config.axis_threshold_deg))
        self._sent_s: float | None = None  # the last send, full frame or keepalive
        self._full_s = 0.0  # the last full frame's: the prediction runs from it
        self._history = FrameHistory()
        self._position = np.zeros(3)
        self._velocity = np.zeros(3)
        self._accel = np.zeros(3)
        self._axis = np.zeros(3)
        self._discrete = -1
        self._predicted = np.zeros(3)
        self._error_sq = 0.0  # DT1 off the prediction at the last decision (m²)

    def reset(self) -> None:
        """Forget what was sent (the stream stopped): the next decision sends at once."""
        self._sent_s = None
        self._history.clear()

    def decide(self, now_s: float, position_m: np.ndarray, axis: np.ndarray, discrete: int) -> SendReason:
        """Return why a pose goes now: DT1 at position_m, its pen axis, its discrete fields in one int."""
        if self._sent_s is None:
            return SendReason.FIRST
        elapsed_s = now_s - self._sent_s
        # Within a microsecond of the rate's period counts as the period: clock times are floats.
        if elapsed_s < self._min_interval_s - 1e-6:
            return SendReason.NONE
        if discrete != self._discrete:
            return SendReason.DISCRETE
        # The remote predicts from the last full frame, keepalives or not.
        full_elapsed_s = now_s - self._full_s
        predicted = predict_position(
            self._position, self._velocity, full_elapsed_s, out=self._predicted, accel_m_s2=self._accel
        )
        d = position_m - predicted
        self._error_sq = float(d @ d)
        if self._error_sq > self.config.position_threshold_m**2:
            return SendReason.POSITION
        if float(axis @ self._axis) < self._cos_axis:
            return SendReason.AXIS
        if elapsed_s >= self.config.keepalive_s - 1e-6:
            return SendReason.KEEPALIVE
        return SendReason.NONE

    def keepalive_small(self, now_s: float) -> bool:
        """Whether a keepalive due now may go as the small PoseKeepalive: the last full frame is younger
        than full_refresh_s (a full frame lost before it is corrected by then)."""
        if self._sent_s is None or now_s - self._full_s >= self.config.full_refresh_s - 1e-6:
            return False
        limit_m = self.config.small_keepalive_error * self.config.position_threshold_m
        return self._error_sq <= limit_m**2

    def sent_keepalive(self, now_s: float) -> None:
        """Take the small keepalive just sent: the interval restarts, the prediction goes on as it was."""
        self._sent_s = now_s

    def sent(self, now_s: float, send_us: int, position_m, axis: np.ndarray, discrete: int) -> None:
        """Take the full frame just sent (its position as on the wire): the prediction starts from it."""
        # zero for a first frame
        self._history.velocity(position_m, send_us, out=self._velocity, accel_out=self._accel)
        self._history.push(position_m, send_us)
        self._sent_s = now_s
        self._full_s = now_s
        self._position[:] = position_m
        self._axis[:] = axis
        self._discrete = discrete
