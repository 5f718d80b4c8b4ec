"""The process-kill scenarios of `dualtwin eval faults`: the demo's real processes, one side SIGKILLed.

The demo's own side processes (experiments/demo.py) run on loopback on the real clock; once the operator
side has run for a while, one side is killed with SIGKILL, as a crash or an OOM kill would, and nothing
of it runs on (what it started, e.g. the operator's haptic device loop, is killed too).

- The operator side killed: the remote side goes on until it has had time to hold the robot by its
  watchdog, then is stopped and reports; the robot is judged from the true tip its world recorded.
- The remote side killed: the robot must be a process of its own (robot/sim_process.py), owned here,
  so that it outlives the remote; its controller's watchdog must stop it. The robot is judged from the
  truth the robot process hands back; the operator side runs on and reports.

Times are the wall clock's (the worlds stamp their true tip with it); speeds use the world's own time
between samples.
"""

from __future__ import annotations

import dataclasses
import inspect
import os
import queue as queue_module
import signal
from pathlib import Path

import numpy as np

from dualtwin.errors import DualTwinError
from dualtwin.experiments.demo import (
    START_TIMEOUT_S,
    DemoConfig,
    _operator_process,
    _remote_process,
    child_failed,
)
from dualtwin.experiments.fault_figures import FaultFigures, FenceBox, TipTrace, score
from dualtwin.link.udp import UdpConfig
from dualtwin.runtime.child_start import child_context
from dualtwin.runtime.children import ChildFailure, logged_target
from dualtwin.runtime.clock import REAL_CLOCK
from dualtwin.sides import runner
from dualtwin.sim.world import DEFAULT_TIP_RECORD_HZ

HOLD_ON_S = 2.0  # the surviving side runs on this long after the kill
REPORT_TIMEOUT_S = 60.0
TIP_PERIOD_S = 1.0 / DEFAULT_TIP_RECORD_HZ  # a world records its tip every this much of its own time


def robot_process_available() -> bool:
    """Whether the remote side can drive a simulated robot in a process of its own (robot/sim_process.py)."""
    try:
        import dualtwin.robot.sim_process  # noqa: F401
    except ImportError:
        return False
    return "robot_process" in inspect.signature(runner.run_remote).parameters


def _child_pids(pid: int) -> list[int]:
    """Return the ids of the processes whose parent is pid (from /proc)."""
    children = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        # The command name (field 2) is in parentheses and may hold spaces: the parent id follows it.
        if int(stat[stat.rindex(")") + 2 :].split()[1]) == pid:
            children.append(int(entry.name))
    return children


def _sigkill_with_children(pid: int) -> int:
    """SIGKILL pid and what it started (as a killed process group would die); return how many children."""
    children = _child_pids(pid)
    os.kill(pid, signal.SIGKILL)
    killed = 0
    for child in children:
        try:
            os.kill(child, signal.SIGKILL)
            killed += 1
        except ProcessLookupError:
            pass
    return killed


def _remote_on_robot_process(config: DemoConfig, robot_name: str, duration_s: float, out, stop) -> None:
    """The remote side's process, driving the robot process `robot_name` (as demo.py's, otherwise)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        report = runner.run_remote(
            config.remote,
            config.robot,
            UdpConfig(),
            runner.LinkOptions(),
            config.security,
            duration_s,
            stop=stop,
            ready=lambda address: out.put(("ready", address)),
            robot_process=robot_name,
        )
        out.put(("remote", report))
    except BaseException as exc:
        out.put(("error", ChildFailure.capture("remote side", exc)))


class _Sides:
    """The demo's two side processes, started the demo's way, with a side to kill."""

    def __init__(self, config: DemoConfig, run_s: float, remote_target, remote_args: tuple):
        self.config, self.run_s = config, run_s
        self.context = child_context()
        self.out = self.context.Queue()
        self.stop_remote, self.stop_operator = self.context.Event(), self.context.Event()
        target, args = logged_target(remote_target, config, *remote_args, self.out, self.stop_remote)
        self.remote = self.context.Process(target=target, args=args, name="dualtwin-remote")
        self.operator = None
        self.results: dict = {}

    def next(self, timeout_s: float):
        """Return the next (kind, payload) from the sides, raising a side's failure; None on timeout."""
        try:
            kind, payload = self.out.get(timeout=timeout_s)
        except queue_module.Empty:
            return None
        if kind == "error":
            raise child_failed(payload)
        if kind in ("remote", "operator"):
            self.results[kind] = payload
        return kind, payload

    def start_and_run_for(self, run_for_s: float) -> None:
        """Start both sides; return once loop 1 has run for run_for_s (from its first progress line)."""
        self.remote.start()
        deadline = REAL_CLOCK.now() + START_TIMEOUT_S
        address = None
        while address is None:
            if REAL_CLOCK.now() > deadline:
                raise DualTwinError("the remote side did not start in time")
            message = self.next(0.1)
            if message is not None and message[0] == "ready":
                address = message[1]
        target, args = logged_target(
            _operator_process,
            self.config,
            None,
            address,
            self.run_s,
            self.out,
            self.stop_operator,
            self.stop_remote,  # set when loop 1 ends: the remote stops with the pose stream
        )
        self.operator = self.context.Process(target=target, args=args, name="dualtwin-operator")
        self.operator.start()
        running_since = None
        while running_since is None or REAL_CLOCK.now() < running_since + run_for_s:
            if REAL_CLOCK.now() > deadline + START_TIMEOUT_S:
                raise DualTwinError("the operator side did not start in time")
            message = self.next(0.01)
            if message is not None and message[0] == "progress" and running_since is None:
                running_since = REAL_CLOCK.now()

    def wait(self, duration_s: float) -> None:
        """Let the sides run on for duration_s, taking in what they send."""
        until = REAL_CLOCK.now() + duration_s
        while REAL_CLOCK.now() < until:
            self.next(0.05)

    def result(self, side: str, stop) -> object:
        """Stop that side and return its report."""
        stop.set()
        deadline = REAL_CLOCK.now() + REPORT_TIMEOUT_S
        while side not in self.results:
            if REAL_CLOCK.now() > deadline:
                raise DualTwinError(f"the {side} side did not report")
            self.next(0.1)
        return self.results[side]

    def close(self) -> None:
        """Stop both sides and reap them."""
        self.stop_operator.set()
        self.stop_remote.set()
        for process in (self.operator, self.remote):
            if process is not None and process.pid is not None:
                process.join(timeout=10.0)
                if process.is_alive():
                    process.terminate()


def _resumes_wall_s(report) -> list[float]:
    """Return the wall times at which a remote report's robot went from held to following."""
    holding = report.holding
    resumed = np.flatnonzero(holding[:-1] & ~holding[1:]) + 1
    return [float(report.tick_time_s[i]) for i in resumed if i < len(report.tick_time_s)]


def run_operator_kill(
    base: DemoConfig, fence: FenceBox, kill_after_s: float, description: str
) -> tuple[FaultFigures, dict]:
    """Run the demo's processes, SIGKILL the operator side kill_after_s into its run; figures, details."""
    run_s = kill_after_s + 60.0  # the operator would run on past the kill; the remote is stopped after
    config = dataclasses.replace(base, duration_s=run_s)
    sides = _Sides(config, run_s, _remote_process, (None, run_s + 60.0))
    try:
        sides.start_and_run_for(kill_after_s)
        assert sides.operator is not None and sides.operator.pid is not None
        killed_at_wall_s = REAL_CLOCK.wall_time()
        children_killed = _sigkill_with_children(sides.operator.pid)
        sides.operator.join(timeout=10.0)
        sides.wait(HOLD_ON_S)
        report = sides.result("remote", sides.stop_remote)
    finally:
        sides.close()
    trace = TipTrace(time_s=report.time_s, position_m=report.physical_tip_m, sample_period_s=TIP_PERIOD_S)
    figures, to_rest_s = score(
        trace,
        fence,
        faults_s=[killed_at_wall_s],
        resumes_s=_resumes_wall_s(report),
        hold_delays_s=list(report.stats.hold_delays_s),
        stylus_force_max_n=None,  # the operator side died before it could report
        tracking_rms_mm=None,
    )
    details = {
        "description": description,
        "runs_on": "real processes (wall clock)",
        "killed_after_s": kill_after_s,
        "time_to_rest_ms": [None if s is None else round(1000 * s, 1) for s in to_rest_s],
        "max_outside_fence_mm": round(
            1000 * float(np.max(fence.outside_m(trace.position_m), initial=0.0)), 3
        ),
        "watchdog_holds": report.stats.watchdog_holds,
        "hold_delays_ms": [round(1000 * d, 2) for d in report.stats.hold_delays_s],
        "pose_frames_applied": report.stats.pose_frames_applied,
        "servo_missed_ratio": round(report.missed_ratio, 5),
        "children_killed": children_killed,
        "remote_errors": [],
        "remote_faults": [report.stats.fault] if report.stats.fault else [],
    }
    return figures, details


def run_remote_kill(
    base: DemoConfig, fence: FenceBox, kill_after_s: float, description: str
) -> tuple[FaultFigures, dict]:
    """Run the demo's processes on a robot process, SIGKILL the remote side kill_after_s in; figures."""
    from dualtwin.robot.sim_process import RobotProcess, RobotProcessConfig

    run_s = kill_after_s + 60.0
    config = dataclasses.replace(base, duration_s=run_s)
    robot_config = RobotProcessConfig(robot=base.robot, scene=base.remote.scene, physical=base.physical)
    with RobotProcess(robot_config) as robot:
        sides = _Sides(config, run_s, _remote_on_robot_process, (robot.name, run_s + 60.0))
        try:
            sides.start_and_run_for(kill_after_s)
            killed_at_wall_s = REAL_CLOCK.wall_time()
            children_killed = _sigkill_with_children(sides.remote.pid)
            sides.remote.join(timeout=10.0)
            sides.wait(HOLD_ON_S)
            truth = robot.truth()  # EVALUATION ONLY: the robot process's world, after the remote died
            operator = sides.result("operator", sides.stop_operator)
        finally:
            sides.close()
    assert robot.report is not None
    tip = truth.tip
    trace = TipTrace(time_s=tip.wall_time_s, position_m=tip.position_m, sample_period_s=TIP_PERIOD_S)
    figures, to_rest_s = score(
        trace,
        fence,
        faults_s=[killed_at_wall_s],
        resumes_s=[],
        hold_delays_s=[],  # the remote side died: its controller's watchdog stopped the robot, not a hold
        stylus_force_max_n=operator.stats.stylus_force_max_n,
        tracking_rms_mm=None,
    )
    details = {
        "description": description,
        "runs_on": "real processes (wall clock), the robot in a process of its own",
        "killed_after_s": kill_after_s,
        "time_to_rest_ms": [None if s is None else round(1000 * s, 1) for s in to_rest_s],
        "max_outside_fence_mm": round(
            1000 * float(np.max(fence.outside_m(trace.position_m), initial=0.0)), 3
        ),
        "robot_process": robot.report.to_json(),
        "children_killed": children_killed,
        "remote_errors": [],
        "remote_faults": [],
    }
    return figures, details
