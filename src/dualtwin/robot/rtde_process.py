"""RtdeProcessUR: a real UR's RobotDriver whose ur_rtde client runs in a process of its own.

ur_rtde can crash inside its C++ (a segfault when the controller is lost: robot/rtde_server.py). Run in
the remote side's process, that crash ends the remote side: the operator side loses it and its report,
and nothing says why. So `dualtwin remote --robot ur:HOST` drives the arm through this driver: connect()
spawns a child that connects RtdeUR and serves the shared-memory channel of robot/shm_channel.py, the one
the simulated robot's process serves, and this driver speaks that channel as ShmRobotDriver does:

- servo() and command_gripper() write the newest command and a wake byte, and return at once; the child
  makes the servoJ (or the gripper's command) as soon as it wakes. stop() writes a stop and waits, bounded,
  until the child's servoStop returned. read_joints() reads the state the child publishes every
  controller period and after each command.
- What RtdeUR would raise still comes as a DeviceError with RtdeUR's own text: a protective or emergency
  stop, or ur_rtde's script no longer running (the controller's watchdog or the pendant stopped it), from
  servo(), from the state the child published last; a command the child could not make, at the next call
  (its text comes over the control pipe); a device fault (a lost connection, a failed gripper) from every
  call, as RtdeUR.read_joints() keeps raising it.
- If the child dies (a segfault, a kill), the next call raises a DeviceError naming its exit signal, and
  every later one too; close() still returns. No servoJ reaches the controller any more, so its watchdog
  stops the program and the arm (RtdeURConfig.watchdog_min_frequency_hz: within 0.1 s by default), as it
  did when a crash took the whole remote. The remote side takes the DeviceError as a fatal fault, tells
  the operator side and writes its report.
- The child's loop runs with the garbage collector kept out (robot/rtde_server.py); the caller keeps it
  out of its own servo loop and of stop() to close() (sides/runner.py), as it did for RtdeUR.

The extra hop costs latency: benchmarks/rtde_process.py measures servo() to the servoJ's arrival at the
loopback fake controller, here and with RtdeUR in the loop's own process.

What the driver reports beyond the protocol (`status()`, `program_running`, `watchdog_armed`,
`speed_scaling`, `scaled_ticks`, …) is asked of the child over its control pipe: a round trip, not for
every tick.
"""

from __future__ import annotations

import contextlib
import importlib.util
import logging
import math
import os
import signal

import numpy as np

from dualtwin.errors import ConfigError, DeviceError
from dualtwin.robot.rtde import (
    UR_RTDE_MISSING,
    emergency_stop_error,
    protective_stop_error,
    script_stopped_error,
)
from dualtwin.robot.rtde_config import E_SERIES_RATE_HZ, RtdeURConfig
from dualtwin.robot.rtde_server import RtdeStatus, rtde_process_main
from dualtwin.robot.shm_channel import RobotChannel, RobotChannelState
from dualtwin.robot.shm_driver import ShmRobotDriver
from dualtwin.runtime.child_start import child_context
from dualtwin.runtime.children import ChildFailure, logged_target
from dualtwin.runtime.clock import REAL_CLOCK, Clock
from dualtwin.runtime.realtime import SchedulingGrant, request_fifo_priority, restore_scheduling

logger = logging.getLogger(__name__)

CRASH_SIGNALS = frozenset({signal.SIGSEGV, signal.SIGABRT, signal.SIGBUS, signal.SIGILL, signal.SIGFPE})
WAKE = b"\x01"
MESSAGE_WAIT_S = 1.0  # the text of an error counted in the state was sent before it: it is there at once


HUNG_WATCHDOG_PERIODS = 5  # watchdog periods without a state before the child counts as hung
MIN_STATE_TIMEOUT_S = 0.5


class RtdeProcessUR(ShmRobotDriver):
    """A real UR through ur_rtde in a child process, as a RobotDriver (module doc).

    `start_timeout_s` bounds the child's start (it imports numpy and ur_rtde, and RtdeUR connects:
    seconds); `state_timeout_s` the age of a state before the child counts as hung (default: five of the
    controller's watchdog periods, at least 0.5 s: by then the watchdog has stopped the arm, and a child
    merely kept off the CPU on a loaded machine is not mistaken for a hung one sooner than the arm is
    stopped for it); `request_timeout_s` a request's answer (the recovery waits up to twice 5 s for the
    controller).
    """

    ROBOT = "the UR"

    def __init__(
        self,
        config: RtdeURConfig,
        *,
        start_timeout_s: float = 60.0,
        state_timeout_s: float | None = None,
        stop_timeout_s: float = 10.0,
        request_timeout_s: float = 15.0,
        clock: Clock = REAL_CLOCK,
        start_method: str | None = None,
    ) -> None:
        if state_timeout_s is None:
            watchdog_period_s = 1.0 / config.watchdog_min_frequency_hz
            state_timeout_s = max(MIN_STATE_TIMEOUT_S, HUNG_WATCHDOG_PERIODS * watchdog_period_s)
        super().__init__(
            "",  # the channel is made at connect
            state_timeout_s=state_timeout_s,
            connect_timeout_s=start_timeout_s,
            stop_timeout_s=stop_timeout_s,
            clock=clock,
        )
        for name, value in (("start_timeout_s", start_timeout_s), ("request_timeout_s", request_timeout_s)):
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"RtdeProcessUR {name} must be a positive duration, got {value!r}")
        self.config = config
        self.start_timeout_s = start_timeout_s
        self.request_timeout_s = request_timeout_s
        self._context = child_context(start_method)
        self.servo_rate_hz = config.servo_rate_hz or E_SERIES_RATE_HZ
        """The controller's rate (from the child, at connect)."""
        self.polyscope_version = ""
        self.pid: int | None = None
        """The child's process id, once started."""
        self.report: RtdeStatus | None = None
        """The child's final status, once close() got it (None if the child died)."""
        self._process = None
        self._control = None
        self._wake = None
        self._wake_fd = -1
        self._own_channel: RobotChannel | None = None
        self._grant: SchedulingGrant | None = None
        self._errors_seen = 0
        self._error_texts: dict[int, str] = {}
        self._fault_text = ""
        self._death = ""

    # --- lifecycle -------------------------------------------------------------------------------
    def connect(self) -> None:
        """Start the child, which connects RtdeUR (script, TCP, payload, gripper); the arm holds."""
        if self._process is not None:
            return
        if importlib.util.find_spec("rtde_control") is None:
            raise DeviceError(UR_RTDE_MISSING)  # said here: the child would say it seconds later
        context = self._context
        self._errors_seen, self._error_texts, self._fault_text, self._death = 0, {}, "", ""
        self.report = None
        self._own_channel = RobotChannel.create(sim_world_nq=0)
        wake_reader, self._wake = context.Pipe(duplex=False)
        self._wake_fd = self._wake.fileno()
        os.set_blocking(self._wake_fd, False)  # a child that reads nothing must never block the servo loop
        self._control, child_control = context.Pipe(duplex=True)
        target, args = logged_target(
            rtde_process_main, self.config, self._own_channel.name, wake_reader, child_control
        )
        self._process = context.Process(target=target, args=args, name="dualtwin-rtde-robot", daemon=True)
        try:
            self._process.start()
            wake_reader.close()  # the child's alone now: its end closing (it died) is our EPIPE
            child_control.close()
            _, status = self._answer("start", self.start_timeout_s, ("ready",))
            self.pid, self.servo_rate_hz = status.pid, status.servo_rate_hz
            self.polyscope_version = status.polyscope_version
            self.channel_name = self._own_channel.name
            super().connect()
            # The servo loop's thread, as RtdeUR asked for its own (the child asks for its thread too).
            if self.config.realtime_priority is not None:
                self._grant = request_fifo_priority(self.config.realtime_priority)
                if not self._grant.granted:
                    logger.warning("no real-time priority for the servo thread: %s", self._grant.reason)
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Close RtdeUR in the child (stopScript: the arm stops) and end it; idempotent. A dead or hung
        child is not waited for (a hung one is killed): the controller's watchdog has stopped the arm."""
        process = self._process
        if process is not None and not self._death and process.is_alive() and self._answers():
            try:
                self._control.send("close")
                _, self.report = self._answer("close", self.request_timeout_s, ("closed",))
            except DeviceError as exc:
                logger.warning("the ur_rtde process did not close cleanly: %s", exc)
        if process is not None:
            process.join(self.request_timeout_s if self._death == "" and self.report else 0.0)
            if process.is_alive():
                process.kill()
                process.join(5.0)
        super().close()
        for end in (self._control, self._wake):
            if end is not None:
                end.close()
        self._control = self._wake = self._process = None
        self._wake_fd = -1
        if self._own_channel is not None:
            self._own_channel.close()
            self._own_channel.unlink()
            self._own_channel = None
        if self._grant is not None:
            restore_scheduling(self._grant)
            self._grant = None

    def _answers(self) -> bool:
        """Whether the child is up and still publishing (a hung one is killed, not asked to close)."""
        state = self._own_channel.read_state() if self.pid is not None and self._own_channel else None
        return state is not None and REAL_CLOCK.now() - state.published_s <= self.state_timeout_s

    # --- RobotDriver -----------------------------------------------------------------------------
    def servo(self, q_target_rad: np.ndarray, dt_s: float) -> None:
        """Stream q_target_rad (6,) for dt_s: the child makes the servoJ (held back to the speed scaling)."""
        self._require_channel()
        if self._death:
            raise DeviceError(self._death)
        state = self._state
        if state is not None:
            self._raise_for(state)
            host = self.config.host
            if state.emergency_stop:
                raise emergency_stop_error(host)
            if state.protective_stop:
                raise protective_stop_error(host)
            if state.program_stopped:
                raise script_stopped_error(host)
        super().servo(q_target_rad, dt_s)

    # --- what the controller reports, and the operator's recovery (RtdeUR's, through the child) ---
    def status(self) -> RtdeStatus:
        """Return the child's status (a round trip): RtdeUR's counters and the controller's state."""
        return self._request("status")

    @property
    def realtime_granted(self) -> bool:
        """Whether the servo loop's thread (this one) got SCHED_FIFO at connect."""
        return self._grant is not None and self._grant.granted

    @property
    def watchdog_armed(self) -> bool:
        """Whether the controller's watchdog is set (by the first servo() since connect or a recovery)."""
        return self.status().watchdog_armed

    @property
    def program_running(self) -> bool:
        """Whether ur_rtde's control script runs on the controller (False after the watchdog stopped it)."""
        return self.status().program_running

    @property
    def protective_stopped(self) -> bool:
        """Whether the controller is in a protective stop (as the child published last)."""
        return self._published_state().protective_stop

    @property
    def emergency_stopped(self) -> bool:
        """Whether the controller is in an emergency stop (as the child published last)."""
        return self._published_state().emergency_stop

    @property
    def controller_speed_scaling(self) -> float:
        """The controller's combined speed scaling now (slider × safety scaling)."""
        return self.status().controller_speed_scaling

    @property
    def speed_scaling(self) -> float:
        """The newest combined speed scaling the child's servo() read."""
        return self.status().speed_scaling

    @property
    def scaled_ticks(self) -> int:
        """servoJ calls whose step was held back to the scaled joint speed limit."""
        return self.status().scaled_ticks

    @property
    def gripper_commands_ignored(self) -> int:
        """Gripper commands ignored with gripper "none"."""
        return self.status().gripper_commands_ignored

    def kick_watchdog(self) -> None:
        """Feed the controller's watchdog on a tick that sends no servoJ (a servoJ feeds it itself)."""
        self._request("kick")

    def unlock_protective_stop(self) -> None:
        """The operator's recovery after inspecting a protective stop (RtdeUR.unlock_protective_stop)."""
        self._request("unlock")

    # --- internals -------------------------------------------------------------------------------
    def _write(self, channel: RobotChannel) -> None:
        super()._write(channel)
        try:
            os.write(self._wake_fd, WAKE)
        except BlockingIOError:
            pass  # the pipe is full of wake bytes the child has not read: it wakes anyway
        except OSError:  # EPIPE: the child's end closed, it died
            raise self._died() from None

    def _fresh_state(self) -> RobotChannelState:
        state = self._published_state()
        self._raise_for(state)
        return state

    def _published_state(self) -> RobotChannelState:
        """Return the newest state; DeviceError if the child died or hangs (its errors left for the next
        protocol call)."""
        channel = self._require_channel()
        if self._death:
            raise DeviceError(self._death)
        state = channel.read_state()
        age_s = REAL_CLOCK.now() - state.published_s if state is not None else math.inf
        if age_s > self.state_timeout_s:
            if not self._process.is_alive():
                raise self._died()
            raise DeviceError(
                f"the ur_rtde process (pid {self.pid}) driving the UR at {self.config.host} published no "
                f"state for {age_s:.2f} s (timeout {self.state_timeout_s} s): it hangs. The controller's "
                "watchdog stops the arm when no servoJ comes; check the robot, then start again"
            )
        self._state = state
        return state

    def _raise_for(self, state: RobotChannelState) -> None:
        """Raise what the child reported with this state: a device fault, or a command that failed."""
        if state.device_fault:
            self._take_messages(lambda: bool(self._fault_text))
            raise DeviceError(self._fault_text or "the ur_rtde process reported a device fault")
        failed = state.rejected_commands
        if failed > self._errors_seen:
            self._take_messages(lambda: failed in self._error_texts)
            self._errors_seen = failed
            text = self._error_texts.pop(failed, "the ur_rtde process could not make a command")
            for older in [n for n in self._error_texts if n < failed]:
                logger.info("the ur_rtde process also reported: %s", self._error_texts.pop(older))
            # A safety stop explains the refusal and says what to do; the child's control interface can
            # see the paused script a receive cycle before its receive interface sees the stop (so the
            # refusal's own text may still read safety mode normal).
            if state.emergency_stop:
                raise emergency_stop_error(self.config.host) from DeviceError(text)
            if state.protective_stop:
                raise protective_stop_error(self.config.host) from DeviceError(text)
            raise DeviceError(text)

    def _take_messages(self, done, wait_s: float = MESSAGE_WAIT_S) -> None:
        """Read the child's unasked messages (errors, a fault) until done() or wait_s passes."""
        deadline_s = REAL_CLOCK.now() + wait_s
        while not done():
            remaining_s = deadline_s - REAL_CLOCK.now()
            if remaining_s < 0:
                return
            self._next_message(remaining_s, "its error")

    def _request(self, request: str):
        self._require_channel()
        if self._death:
            raise DeviceError(self._death)
        try:
            self._control.send(request)
        except OSError:
            raise self._died() from None
        _, status = self._answer(request, self.request_timeout_s, ("answer",))
        state = self._own_channel.read_state() if self._own_channel is not None else None
        if state is not None:
            self._state = state  # the state after the request (a recovery clears the stop's flags)
        return status

    def _answer(self, what: str, timeout_s: float, kinds: tuple[str, ...]):
        """Return the child's answer to `what` (a message whose kind is in kinds), keeping unasked ones."""
        deadline_s = REAL_CLOCK.now() + timeout_s
        while True:
            message = self._next_message(max(0.0, deadline_s - REAL_CLOCK.now()), what)
            if message is None:
                if REAL_CLOCK.now() >= deadline_s:
                    raise DeviceError(
                        f"the ur_rtde process (pid {self.pid}) did not answer `{what}` within {timeout_s:g} s"
                    )
                continue
            if message[0] in kinds:
                return message
            if message[0] == "failed":
                raise DeviceError(message[1])

    def _next_message(self, timeout_s: float, what: str):
        """Return the child's next message (None if none came within timeout_s), keeping an unasked one."""
        control = self._control
        try:
            if not control.poll(timeout_s):
                return None
            message = control.recv()
        except (EOFError, OSError):
            raise self._died(f" before answering `{what}`") from None
        if isinstance(message, ChildFailure):
            message.log(logger)
            raise DeviceError(f"the ur_rtde process failed: {message.exception}")
        if message[0] == "error":
            self._error_texts[message[1]] = message[2]
        elif message[0] == "fault":
            self._fault_text = message[1]
        return message

    def _last_failure(self) -> ChildFailure | None:
        """Return the ChildFailure a child that failed left on the control pipe, if any."""
        control = self._control
        with contextlib.suppress(EOFError, OSError):
            while control is not None and control.poll(0):
                message = control.recv()
                if isinstance(message, ChildFailure):
                    return message
        return None

    def _died(self, when: str = "") -> DeviceError:
        """Return (and keep, for every later call) the DeviceError of a child that ended."""
        process = self._process
        process.join(1.0)
        code = process.exitcode
        if code is None:
            how = "closed its pipes but runs on (killed now)"
            process.kill()
        elif code < 0:
            try:
                name = signal.Signals(-code).name
            except ValueError:
                name = "a signal"
            crash = ": a crash in its native code (ur_rtde)" if -code in CRASH_SIGNALS else ""
            how = f"was ended by {name} (signal {-code}){crash}"
        else:
            how = f"exited with code {code}"
            failure = self._last_failure()
            if failure is not None:
                failure.log(logger)
                how += f" ({failure.exception})"
        self._death = (
            f"the ur_rtde process (pid {process.pid}) driving the UR at {self.config.host} {how}{when}. No "
            "servoJ reaches the controller now: its watchdog stops the program and the arm. Check the robot "
            "and the network, then start again"
        )
        return DeviceError(self._death)
