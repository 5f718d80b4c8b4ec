"""A simulated UR3 in its own process, as a real UR is its own machine: its world and controller tick in
real time whatever the remote side does, and its watchdog stops the arm when the remote goes quiet.

In the default runs the simulated robot lives in the remote's process and moves only when served
(lock-step, robot/simulated.py). Then a remote that hangs or is killed takes its robot with it, and
nothing can show that the robot stops on its own. Here the PhysicalWorld and the SimulatedUR3 controller
run in a child process on a DeadlineLoop at the servo rate on the real clock; the remote side drives it
through a shared-memory channel (robot/shm_channel.py, robot/shm_driver.py), as a real one is driven
through RTDE. Who owns it::

    with RobotProcess(RobotProcessConfig()) as robot:       # the demo or the evaluation, not the remote
        run_remote(..., robot_process=robot.name)           # the remote attaches (in any process)
        ...                                                 # the remote may hang, die, or restart
        truth = robot.truth()                               # EVALUATION ONLY: the true tip so far
    report = robot.report                                   # stop(): the counters and the final truth

Real time on a shared machine: when this process itself falls behind, the missed ticks pass in the world
at once (it keeps to the clock), with the newest target standing through them; only a remote that wrote
nothing new trips the watchdog, never this process's own lateness.

The owner, not the remote, owns the process and the channel, so a SIGKILLed remote leaves the robot
running (braking and holding, by its watchdog) and its ground truth readable.

The child ends when told (`stop()`), or by itself when its owner dies: its end of the control pipe reads
end-of-file, or its parent pid changes (checked every PARENT_CHECK_EVERY_TICKS ticks), whichever comes
first. Every loop in it is bounded: one tick at a time, the pipe polled without blocking.

The loop body, and the truth it hands back (EVALUATION ONLY, never into the channel the remote reads),
are robot/sim_loop.py's.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
from dataclasses import dataclass, field
from types import TracebackType
from typing import Self

import numpy as np

from dualtwin.errors import ConfigError, DeviceError
from dualtwin.robot.shm_channel import RobotChannel
from dualtwin.robot.sim_loop import PhysicalTruth, RobotLoop, RobotProcessReport, physical_truth
from dualtwin.robot.simulated import SimulatedUR3
from dualtwin.robot.simulated_config import SimulatedUR3Config
from dualtwin.runtime.child_start import child_context
from dualtwin.runtime.children import ChildFailure, logged_target
from dualtwin.sim.variant import PhysicalVariant
from dualtwin.sim.world import PhysicalWorld

__all__ = [
    "PhysicalTruth",
    "RobotLoop",
    "RobotProcess",
    "RobotProcessConfig",
    "RobotProcessReport",
    "run_robot_process",
    "world_qpos_size",
]
from dualtwin.twin.scene import build_scene
from dualtwin.twin.scene_config import SceneConfig

logger = logging.getLogger(__name__)

PARENT_CHECK_EVERY_TICKS = 50  # 0.1 s at 500 Hz: os.getppid() is a system call, not needed every tick
_REQUEST_TRUTH = "truth"
_REQUEST_STOP = "stop"


@dataclass(frozen=True, kw_only=True)
class RobotProcessConfig:
    """The simulated robot's process: its controller, and the physical world it builds (scene, variant)."""

    robot: SimulatedUR3Config = field(default_factory=SimulatedUR3Config)
    scene: SceneConfig = field(default_factory=SceneConfig)
    physical: PhysicalVariant = field(default_factory=PhysicalVariant)
    tip_record_reserve_s: float = 600.0  # sized up front so that recording the true tip never reallocates
    start_timeout_s: float = 120.0  # the child imports MuJoCo and builds its world: slow on a loaded machine

    def __post_init__(self) -> None:
        if not (np.isfinite(self.tip_record_reserve_s) and 0 < self.tip_record_reserve_s <= 86_400):
            raise ConfigError(
                "RobotProcessConfig.tip_record_reserve_s must be in (0, 86400] s, "
                f"got {self.tip_record_reserve_s!r}"
            )
        if not (np.isfinite(self.start_timeout_s) and self.start_timeout_s > 0):
            raise ConfigError(
                "RobotProcessConfig.start_timeout_s must be a positive duration, "
                f"got {self.start_timeout_s!r}"
            )


def run_robot_process(config: RobotProcessConfig, channel_name: str, control) -> None:
    """The child's body: build the world and controller, tick until told to stop or the owner is gone.

    `control` is the child's end of a duplex Pipe: it sends ("ready", pid) once ticking can begin, then
    answers "truth" with a PhysicalTruth and "stop" with the final RobotProcessReport.
    """
    parent_pid = os.getppid()
    channel = RobotChannel.attach(channel_name)
    try:
        world = PhysicalWorld(config.scene, config.physical)
        world.reserve_tip_record(config.tip_record_reserve_s)
        robot = SimulatedUR3(config.robot, world)
        robot.connect()
        loop = RobotLoop(robot, channel)
        loop.publish()
        control.send(("ready", os.getpid()))
        logger.info(
            "simulated robot process ticking at %g Hz (controller watchdog %s)",
            config.robot.servo_rate_hz,
            "off" if config.robot.watchdog_s is None else f"{config.robot.watchdog_s:g} s",
        )
        tick, poll = loop.tick, control.poll
        while True:
            tick()
            if poll():
                try:
                    request = control.recv()
                except EOFError:
                    logger.warning("simulated robot process: its owner is gone (pipe closed); exiting")
                    return
                if request == _REQUEST_STOP:
                    break
                if request == _REQUEST_TRUTH:
                    control.send(physical_truth(world))
            if loop.schedule.ticks % PARENT_CHECK_EVERY_TICKS == 0 and os.getppid() != parent_pid:
                logger.warning("simulated robot process: its owner is gone (parent changed); exiting")
                return
        report = loop.report()
        logger.info(
            "simulated robot process stopped: %d ticks, %d missed, %d watchdog trips",
            report.ticks,
            report.missed_ticks,
            report.watchdog_trips,
        )
        control.send(report)
    finally:
        channel.close()


def _robot_process_main(config: RobotProcessConfig, channel_name: str, control) -> None:
    # Ctrl-C reaches the whole process group: the robot goes on (its owner, which handles the signal,
    # stops it), as a real controller does not stop because its client's terminal was interrupted.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        run_robot_process(config, channel_name, control)
    except (BrokenPipeError, ConnectionResetError):
        raise SystemExit(0) from None  # the owner went away while we answered: nobody left to tell
    except BaseException as exc:
        with contextlib.suppress(OSError):
            control.send(ChildFailure.capture("the simulated robot process", exc))
        raise SystemExit(1) from None
    finally:
        control.close()


def world_qpos_size(scene: SceneConfig, physical: PhysicalVariant) -> int:
    """Return the physical world's qpos length for this scene and variant (the channel is sized by it)."""
    return int(build_scene(scene, physical.world_variant(scene)).nq)


class RobotProcess:
    """The simulated robot in its own process (runtime/child_start.py), with the channel a remote attaches to.

    `start()` creates the channel, starts the child and returns once it ticks; `name` is the channel's
    shared-memory name (for `ShmRobotDriver(name)` or `run_remote(..., robot_process=name)`); `truth()`
    returns the world's truth so far; `stop()` ends the child and returns (and keeps, as `report`) its
    RobotProcessReport. Used as a context manager: started on entry, stopped on exit.
    """

    def __init__(self, config: RobotProcessConfig | None = None, start_method: str | None = None):
        self.config = config if config is not None else RobotProcessConfig()
        self._context = child_context(start_method)
        self._channel: RobotChannel | None = None
        self._control = None
        self._process = None
        self.pid: int | None = None
        """The child's process id, once started."""
        self.report: RobotProcessReport | None = None
        """The final report, once stop() returned it."""

    @property
    def name(self) -> str:
        """Return the channel's shared-memory name, which a remote's driver attaches to."""
        if self._channel is None:
            raise DeviceError("the robot process is not started: call start() (or use it in a `with` block)")
        return self._channel.name

    def start(self) -> None:
        """Create the channel, start the child, and wait (bounded) until it ticks; DeviceError if it fails."""
        if self._process is not None:
            raise DeviceError("the robot process was already started; make a new RobotProcess to run again")
        config = self.config
        self._channel = RobotChannel.create(sim_world_nq=world_qpos_size(config.scene, config.physical))
        self._control, child_end = self._context.Pipe(duplex=True)
        target, args = logged_target(_robot_process_main, config, self._channel.name, child_end)
        self._process = self._context.Process(
            target=target, args=args, name="dualtwin-sim-robot", daemon=True
        )
        self._process.start()
        child_end.close()  # only the child holds it now: its end-of-file tells the parent the child is gone
        try:
            message = self._receive(config.start_timeout_s, "start")
            if not (isinstance(message, tuple) and message[0] == "ready"):
                raise DeviceError(f"the simulated robot process sent {message!r} instead of starting")
        except BaseException:
            self._kill()
            raise
        self.pid = message[1]

    def is_alive(self) -> bool:
        """Return whether the child is running."""
        return self._process is not None and self._process.is_alive()

    def truth(self, timeout_s: float = 10.0) -> PhysicalTruth:
        """EVALUATION ONLY: return the world's true tip and ink so far, while the robot runs on."""
        self._request(_REQUEST_TRUTH)
        message = self._receive(timeout_s, "truth")
        if not isinstance(message, PhysicalTruth):
            raise DeviceError(f"the simulated robot process answered {type(message).__name__} to `truth`")
        return message

    def stop(self, timeout_s: float = 10.0) -> RobotProcessReport:
        """Stop the child and return its report (kept as `report`); DeviceError if it failed or hung."""
        if self.report is not None:
            return self.report
        try:
            self._request(_REQUEST_STOP)
            message = self._receive(timeout_s, "stop")
            if not isinstance(message, RobotProcessReport):
                raise DeviceError(f"the simulated robot process answered {type(message).__name__} to `stop`")
            self._process.join(timeout_s)
            self.report = message
            return message
        finally:
            self._kill()

    def _request(self, request: str) -> None:
        if self._control is None or self._process is None:
            raise DeviceError("the robot process is not started: call start() (or use it in a `with` block)")
        try:
            self._control.send(request)
        except OSError:
            raise DeviceError(
                f"the simulated robot process is gone (exit code {self._process.exitcode})"
            ) from None

    def _receive(self, timeout_s: float, what: str):
        control, process = self._control, self._process
        try:
            ready = control.poll(timeout_s)
            message = control.recv() if ready else None
        except EOFError:
            process.join(1.0)
            raise DeviceError(
                f"the simulated robot process ended (exit code {process.exitcode}) before answering `{what}`"
            ) from None
        if message is None:
            self._kill()
            raise DeviceError(
                f"the simulated robot process did not answer `{what}` within {timeout_s} s; killed"
            )
        if isinstance(message, ChildFailure):
            message.log(logger)
            self._kill()
            raise DeviceError(f"the simulated robot process failed: {message.exception}")
        return message

    def _kill(self) -> None:
        """End the child if it still runs, and release the pipe and the channel (idempotent)."""
        process = self._process
        if process is not None and process.is_alive():
            process.join(0.0)
            if process.is_alive():
                process.kill()
                process.join(5.0)
        if self._control is not None:
            self._control.close()
            self._control = None
        if self._channel is not None:
            self._channel.close()
            self._channel.unlink()
            self._channel = None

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
        """Stop the process (its report stays in `report`), whether or not the block raised."""
        if exc_type is None:
            self.stop()
        else:
            self._kill()
