"""RtdeUR: the RobotDriver of a real UR arm, through ur_rtde (SDU Robotics; pip extra `ur`).

ur_rtde uploads its control script to the controller and then speaks to it over RTDE (port 30004): a
receive interface reads the robot's state at the controller's rate, a control interface writes commands
into the script's input registers. On top of it, this driver:

- streams `servoJ` with the given lookahead and gain (UR's servoj ranges: lookahead 0.03–0.2 s, gain
  100–2000) at the controller's rate: 500 Hz on an e-Series, 125 Hz on a CB3 (PolyScope 5 and 3, read from
  the dashboard server at connect); the remote side's servo loop runs at `servo_rate_hz`;
- respects the controller's speed scaling (the pendant's slider times the safety system's scaling, with
  ur_rtde's ramp after a pause): each target moves at most scaling × the joint speed limit × dt from the
  last one, so a slowed controller is never asked to catch up (0: the arm holds);
- sets the controller-side watchdog (`setWatchdog(min_frequency)`: URScript's
  `rtde_set_watchdog("input_int_register_0", f, "stop")`), so the program and the arm stop when no input
  update arrives for 1/f s: this process hung, died, or lost the network. It is armed by the first
  servo(), not at connect: the remote side builds its twin and RMPflow between the two (seconds, longer
  than 1/f), and until a target is streamed the arm stands still anyway. Each servoJ writes that register,
  so each tick's servoJ is the tick's kick; `kick_watchdog()` is for ticks that send none. A separate
  kick after a servoJ would be wrong: it writes command 0 into the same register before the script's next
  cycle reads it, and that cycle's target is lost;
- sets the TCP (the pen tip) and the payload (gripper and pen) from the twin's model;
- asks for SCHED_FIFO for the servo thread (the one that connects) where the OS grants it
  (runtime/realtime.py), and passes the priority to ur_rtde, which gives it to its own threads on a
  real-time kernel; `close()` gives the thread its old policy back. ur_rtde waits for the controller's answer
  to a command in a busy loop that reads what its receive thread (normal policy) took in: a SCHED_FIFO
  thread spinning there keeps that thread off a loaded machine's CPUs, and the controller's watchdog,
  hearing nothing, ends the program (measured with the loopback fake, one other busy process on the 2
  cores: 4 runs in 40 ended by the watchdog at servoStop, stopScript or the first servoJ, 0 in 40 on the
  normal policy). So every command that waits for the controller (setWatchdog, servoStop, stopScript)
  runs on the normal policy, followed by a watchdog kick that waits there for the script to be ready
  again; the servoJ of each tick finds it ready and does not wait;
- on `stop()` calls servoStop; on `close()` stopScript;
- raises a DeviceError on a protective or emergency stop from servo(), which the remote side calls every
  tick (holding too): it takes a driver error as a fatal fault, stops, and sends the operator side a
  state with the fault bit, read with read_joints(), which therefore still answers in a safety stop (the
  joints are still measured); the operator's run then ends with the fault. Recovering is an explicit
  operator action: inspect the cause, then clear it on the pendant or with `unlock_protective_stop()`,
  and start again;
- drives the Robotiq gripper through its URCap's socket (robot/robotiq.py), or, with `gripper="none"`,
  says at connect that gripper commands are not supported and ignores them.

ur_rtde is imported inside connect(), so `import dualtwin` needs none of it.
"""

from __future__ import annotations

import contextlib
import logging
from types import TracebackType
from typing import Self

import numpy as np

from dualtwin.errors import DeviceError
from dualtwin.robot.driver import (
    ARM_DOF,
    JointState,
    validate_gripper_command,
    validate_servo_target,
)
from dualtwin.robot.robotiq import RobotiqSocketGripper
from dualtwin.robot.rtde_config import E_SERIES_RATE_HZ, RtdeURConfig, controller_rate_hz
from dualtwin.runtime.clock import REAL_CLOCK, Clock
from dualtwin.runtime.realtime import SchedulingGrant, request_fifo_priority, restore_scheduling

logger = logging.getLogger(__name__)

SCRIPT_START_TIMEOUT_S = 5.0  # ur_rtde's own wait for its script to play; the recovery's waits
# servoj's speed and acceleration "are not used in current version" (URScript manual, servoj); ur_rtde still
# checks them against its joint ranges, so these are values inside them, ur_rtde's examples' own.
SERVOJ_SPEED_RAD_S = 0.5
SERVOJ_ACCELERATION_RAD_S2 = 0.5
# What the receive interface reads: the joints, the scaling, and the safety and program state.
RECEIVE_VARIABLES = (
    "timestamp",
    "actual_q",
    "actual_qd",
    "speed_scaling",
    "target_speed_fraction",
    "robot_mode",
    "safety_mode",
    "runtime_state",
    "robot_status_bits",
    "safety_status_bits",
)
UR_RTDE_MISSING = (
    "ur_rtde is not installed: install the UR extra with `pip install 'dualtwin[ur]'` (it brings ur_rtde), "
    "or run the remote side with the simulated UR3 (--robot sim)"
)

SCRIPT_STOPPED = "control script not running (the watchdog or the pendant stopped it)"


def protective_stop_error(host: str) -> DeviceError:
    """The DeviceError of a protective stop on the UR at host: what to do to recover."""
    return DeviceError(
        f"protective stop on the UR at {host} (a collision or a safety limit): the arm is stopped. Inspect "
        "the cause, then clear it on the pendant (or RtdeUR.unlock_protective_stop()) and start again"
    )


def emergency_stop_error(host: str) -> DeviceError:
    """The DeviceError of an emergency stop on the UR at host: what to do to recover."""
    return DeviceError(
        f"emergency stop on the UR at {host}: the arm is stopped. Find the cause, release the emergency "
        "stop, power on and release the brakes on the pendant, then start again"
    )


def script_stopped_error(host: str) -> DeviceError:
    """The DeviceError of a servoJ the UR at host refused because ur_rtde's script no longer runs."""
    return DeviceError(f"the UR at {host} refused servoJ: {SCRIPT_STOPPED}")


class RtdeUR:
    """A real UR through ur_rtde, as a RobotDriver (module doc)."""

    def __init__(self, config: RtdeURConfig, clock: Clock = REAL_CLOCK) -> None:
        self.config = config
        self._clock = clock  # what the recovery's wait for the script sleeps on
        self._control = None
        self._receive = None
        self._dashboard = None
        self._gripper: RobotiqSocketGripper | None = None
        self._grant: SchedulingGrant | None = None
        self._watchdog_armed = False
        self._q_command = np.zeros(ARM_DOF)
        self._step_limit = np.zeros(ARM_DOF)
        self._speed_limit = np.array(config.joint_speed_limit_rad_s, dtype=float)
        self.servo_rate_hz = config.servo_rate_hz or E_SERIES_RATE_HZ
        self.polyscope_version = ""
        self.speed_scaling = 1.0  # the newest combined speed scaling servo() read
        self.scaled_ticks = 0  # servo() calls whose step was held back to the scaled joint speed limit
        self.gripper_commands_ignored = 0

    @property
    def realtime_granted(self) -> bool:
        """Whether the servo thread got SCHED_FIFO at connect."""
        return self._grant is not None and self._grant.granted

    # --- lifecycle -------------------------------------------------------------------------------
    def connect(self) -> None:
        """Reach the controller, upload ur_rtde's script, set watchdog, TCP and payload; the arm holds."""
        if self._control is not None:
            return
        try:
            import dashboard_client
            import rtde_control
            import rtde_receive
        except ImportError as exc:
            raise DeviceError(UR_RTDE_MISSING) from exc
        c = self.config
        host = c.host
        rt_priority = c.realtime_priority or 0
        try:
            try:
                self._dashboard = dashboard_client.DashboardClient(host)
                self._dashboard.connect()
                self.polyscope_version = self._dashboard.polyscopeVersion()
            except RuntimeError as exc:
                raise DeviceError(
                    f"no UR dashboard server answers on {host}:29999 ({exc}): check the address, that the "
                    "robot is on, and that this machine reaches it"
                ) from exc
            rate_hz = controller_rate_hz(self.polyscope_version)
            if c.servo_rate_hz is not None and c.servo_rate_hz > rate_hz:
                raise DeviceError(
                    f"the UR at {host} (PolyScope {self.polyscope_version}) runs at {rate_hz:g} Hz, slower "
                    f"than servo_rate_hz {c.servo_rate_hz:g}: leave servo_rate_hz None (the controller's)"
                )
            self.servo_rate_hz = c.servo_rate_hz or rate_hz
            try:
                self._receive = rtde_receive.RTDEReceiveInterface(
                    host, self.servo_rate_hz, list(RECEIVE_VARIABLES), False, False, rt_priority
                )
                self._check_safety()
                flags = rtde_control.RTDEControlInterface.FLAG_UPLOAD_SCRIPT
                self._control = rtde_control.RTDEControlInterface(
                    host, self.servo_rate_hz, flags, 50002, rt_priority
                )
            except RuntimeError as exc:  # ur_rtde's std::runtime_error and std::logic_error
                raise DeviceError(
                    f"ur_rtde could not take control of the UR at {host} ({exc}): put the robot in remote "
                    "control (e-Series), power it on and release the brakes, and free the RTDE input "
                    "registers (EtherNet/IP, PROFINET, MODBUS)"
                ) from exc
            control = self._control
            self._watchdog_armed = False
            for what, done in (
                ("set the TCP", lambda: control.setTcp(list(c.tcp_offset))),
                ("set the payload", lambda: control.setPayload(c.payload_kg, list(c.payload_cog_m))),
            ):
                if not done():
                    raise DeviceError(f"the UR at {host} did not {what}: {self._program_state()}")
            if c.gripper == "robotiq":
                self._gripper = RobotiqSocketGripper(c.gripper_config())
                self._gripper.connect()
            else:
                logger.warning(
                    "the UR at %s runs with no gripper interface: gripper commands are not supported and are "
                    "ignored (the jaws stay as they are; the twins are told %g)",
                    host,
                    c.fixed_gripper,
                )
            self._q_command[:] = self._receive.getActualQ()
            # Asked for last: threads inherit their creator's policy, and ur_rtde's own (which wait in busy
            # loops) take the priority from ur_rtde itself, on a real-time kernel only.
            if c.realtime_priority is not None:
                self._grant = request_fifo_priority(c.realtime_priority)
                if not self._grant.granted:
                    logger.warning("no real-time priority for the servo thread: %s", self._grant.reason)
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Stop ur_rtde's script (the arm stops), disconnect everything; idempotent."""
        control, receive, dashboard, gripper = self._control, self._receive, self._dashboard, self._gripper
        self._control = self._receive = self._dashboard = self._gripper = None
        if self._grant is not None:  # first: stopScript waits for the controller (see the module doc)
            restore_scheduling(self._grant)
            self._grant = None
        if gripper is not None:
            gripper.close()
        if control is not None:
            with contextlib.suppress(RuntimeError):
                if control.isConnected() and control.isProgramRunning():  # else it stopped already
                    control.stopScript()
        # The interfaces disconnect in their destructors (ur_rtde 1.6: each `disconnect()` ends with a 500 ms
        # sleep, and a destructor after an explicit disconnect() sleeps again): dropping the last reference
        # is the disconnect, once, on a live connection or a lost one alike (tested with the fake).
        del control
        del receive
        if dashboard is not None:
            with contextlib.suppress(RuntimeError):
                dashboard.disconnect()

    def __enter__(self) -> Self:
        self.connect()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, traceback: TracebackType | None
    ) -> None:
        self.close()

    # --- RobotDriver -----------------------------------------------------------------------------
    def read_joints(self) -> JointState:
        """Return the measured joints (in a safety stop too: they are still measured); DeviceError on a lost
        connection."""
        receive = self._require()[1]
        self._check_connection()
        gripper = self._gripper.position if self._gripper is not None else self.config.fixed_gripper
        return JointState(
            position_rad=np.array(receive.getActualQ()),
            velocity_rad_s=np.array(receive.getActualQd()),
            gripper=gripper,
            timestamp_s=receive.getTimestamp(),
        )

    def servo(self, q_target_rad: np.ndarray, dt_s: float) -> None:
        """Stream q_target_rad (6,) for dt_s with servoJ, held back to the controller's speed scaling."""
        control, receive = self._require()
        q = validate_servo_target(q_target_rad, dt_s)
        self._check_safety()
        if not self._watchdog_armed:
            self._arm_watchdog(control)
        scaling = min(1.0, max(0.0, self._ur("read the speed scaling", receive.getSpeedScalingCombined)))
        self.speed_scaling = scaling
        step = q - self._q_command
        np.multiply(self._speed_limit, scaling * dt_s, out=self._step_limit)
        if np.any(np.abs(step) > self._step_limit):
            self.scaled_ticks += 1
            np.clip(step, -self._step_limit, self._step_limit, out=step)
        self._q_command += step
        c = self.config
        # ur_rtde notices a lost controller on its receive thread; a servoJ on the control interface's dead
        # socket can then crash inside the library (a segfault seen once in CI), so its own link is asked.
        if not control.isConnected():
            raise DeviceError(
                f"lost the RTDE control connection to the UR at {c.host}: the controller's watchdog stops "
                "the arm; check the network, then start again"
            )
        sent = self._ur(
            "servoJ",
            control.servoJ,
            self._q_command.tolist(),
            SERVOJ_SPEED_RAD_S,
            SERVOJ_ACCELERATION_RAD_S2,
            float(dt_s),
            c.lookahead_time_s,
            c.gain,
        )
        if not sent:
            self._check_safety()
            raise DeviceError(f"the UR at {c.host} refused servoJ: {self._program_state()}")

    def command_gripper(self, value: float) -> None:
        """Command the gripper, 0 (open) – 255 (closed): its worker sends it; ignored with gripper none."""
        position = round(validate_gripper_command(value))
        self._require()
        if self._gripper is None:
            self.gripper_commands_ignored += 1
            return
        self._gripper.command(position)

    def stop(self) -> None:
        """servoStop: the arm decelerates and holds (ur_rtde waits for the script's stopl to finish)."""
        control, receive = self._require()
        if receive.isProtectiveStopped() or receive.isEmergencyStopped() or not control.isProgramRunning():
            return  # the controller stopped the arm already (a safety stop, or the program's end)
        with self._normal_policy():
            if not self._ur("servoStop", control.servoStop, self.config.stop_deceleration_m_s2):
                self._check_safety()
                raise DeviceError(f"the UR at {self.config.host} did not servoStop: {self._program_state()}")
            self._wait_until_ready(control, "stopped servoing")
        self._q_command[:] = receive.getActualQ()

    # --- what the controller reports, and the operator's recovery ----------------------------------
    def kick_watchdog(self) -> None:
        """Feed the controller's watchdog on a tick that sends no servoJ (a servoJ feeds it itself)."""
        control, _ = self._require()
        if not self._ur("kick the watchdog", control.kickWatchdog):
            raise DeviceError(
                f"the UR at {self.config.host} refused the watchdog kick: {self._program_state()}"
            )

    @property
    def watchdog_armed(self) -> bool:
        """Whether the controller's watchdog is set (by the first servo() since connect or a recovery)."""
        return self._watchdog_armed

    @property
    def program_running(self) -> bool:
        """Whether ur_rtde's control script runs on the controller (False after the watchdog stopped it)."""
        control, _ = self._require()
        return bool(control.isProgramRunning())

    @property
    def protective_stopped(self) -> bool:
        """Whether the controller is in a protective stop (as its receive interface read last)."""
        return bool(self._require()[1].isProtectiveStopped())

    @property
    def emergency_stopped(self) -> bool:
        """Whether the controller is in an emergency stop (as its receive interface read last)."""
        return bool(self._require()[1].isEmergencyStopped())

    @property
    def controller_speed_scaling(self) -> float:
        """The controller's combined speed scaling now (slider × safety scaling), whether or not servoing."""
        return float(self._ur("read the speed scaling", self._require()[1].getSpeedScalingCombined))

    def unlock_protective_stop(self) -> None:
        """The operator's recovery after inspecting a protective stop: unlock it, restart the script.

        The controller refuses within 5 s of the stop (a DeviceError with its answer). The arm holds; the
        remote side must be started again, since it faulted.
        """
        control, receive = self._require()
        assert self._dashboard is not None
        if receive.isProtectiveStopped():
            try:
                self._dashboard.unlockProtectiveStop()  # raises unless "Protective stop releasing"
            except RuntimeError as exc:
                raise DeviceError(
                    f"the UR at {self.config.host} did not unlock its protective stop: {exc}"
                ) from exc
        self._dashboard.closeSafetyPopup()
        self._wait_for("the protective stop to clear", lambda: not receive.isProtectiveStopped())
        if not control.isProgramRunning():
            if not control.reuploadScript():
                raise DeviceError(f"the UR at {self.config.host} did not restart ur_rtde's script")
            self._wait_for("ur_rtde's script to start", control.isProgramRunning)  # reupload does not wait
        c = self.config
        self._watchdog_armed = False  # the new script's: armed again by the next servo()
        for done in (
            lambda: control.setTcp(list(c.tcp_offset)),
            lambda: control.setPayload(c.payload_kg, list(c.payload_cog_m)),
        ):
            if not done():
                raise DeviceError(f"the UR at {c.host} did not take its setup again: {self._program_state()}")
        self._q_command[:] = receive.getActualQ()

    # --- internals -------------------------------------------------------------------------------
    def _wait_for(self, what: str, condition) -> None:
        deadline_s = self._clock.now() + SCRIPT_START_TIMEOUT_S
        while not condition():
            if self._clock.now() > deadline_s:
                raise DeviceError(
                    f"waited {SCRIPT_START_TIMEOUT_S:g} s for {what} on the UR at {self.config.host}: "
                    f"{self._program_state()}"
                )
            self._clock.sleep(0.01)

    def _require(self):
        if self._control is None or self._receive is None:
            raise DeviceError("RtdeUR is not connected: call connect() first, or use it in a `with` block.")
        return self._control, self._receive

    def _arm_watchdog(self, control) -> None:
        with self._normal_policy():
            if not self._ur("set the watchdog", control.setWatchdog, self.config.watchdog_min_frequency_hz):
                self._check_safety()
                raise DeviceError(
                    f"the UR at {self.config.host} did not set its watchdog: {self._program_state()}"
                )
            self._wait_until_ready(control, "set the watchdog")
        self._watchdog_armed = True

    def _wait_until_ready(self, control, after: str) -> None:
        # After a command the controller answers, its script takes a cycle to be ready for the next: a kick
        # (a real-time command, which waits for that) absorbs the wait here, on the normal policy.
        if not self._ur("kick the watchdog", control.kickWatchdog):
            self._check_safety()
            raise DeviceError(
                f"the UR at {self.config.host} was not ready again after it {after}: {self._program_state()}"
            )

    @contextlib.contextmanager
    def _normal_policy(self):
        # ur_rtde's busy wait for the controller, on the normal policy (see the module doc); real time after.
        grant = self._grant
        if grant is None or not grant.granted:
            yield
            return
        restore_scheduling(grant)
        self._grant = None
        try:
            yield
        finally:
            self._grant = request_fifo_priority(self.config.realtime_priority)

    def _ur(self, what: str, call, *args):
        # ur_rtde raises RuntimeError (std::runtime_error, std::logic_error) when it lost the controller and
        # its own reconnection failed.
        try:
            return call(*args)
        except RuntimeError as exc:
            raise DeviceError(
                f"ur_rtde could not {what} on the UR at {self.config.host} ({exc}): the connection is lost "
                "and the controller's watchdog stops the arm; check the network, then start again"
            ) from exc

    def _check_connection(self) -> None:
        receive = self._receive
        assert receive is not None
        if not receive.isConnected():
            raise DeviceError(
                f"lost the RTDE connection to the UR at {self.config.host}: the controller's watchdog stops "
                "the arm; check the network, then start again"
            )

    def _check_safety(self) -> None:
        self._check_connection()
        receive = self._receive
        assert receive is not None
        if receive.isEmergencyStopped():
            raise emergency_stop_error(self.config.host)
        if receive.isProtectiveStopped():
            raise protective_stop_error(self.config.host)

    def _program_state(self) -> str:
        receive = self._receive
        if receive is None:
            return "not connected"
        running = self._control is not None and self._control.isProgramRunning()
        script = "control script running" if running else SCRIPT_STOPPED
        return f"{script}, robot mode {receive.getRobotMode()}, safety mode {receive.getSafetyMode()}"
