"""Faults for the lock-step demo: what `dualtwin eval faults` injects, as `LockstepHooks`.

- `FaultyRmpFlow` and `FaultyDriver` stand in for the remote side's RMPflow and robot driver and pass
  every call through, but from a given time on one returns a non-finite joint target or raises, and the
  other's `servo` raises, as a broken controller connection would.
- `ForgedPoses` is an attacker on the remote's network: PoseFrames from a socket that is not the
  operator's, sequence numbers far ahead of the operator's (so the remote's newest-wins filter prefers
  them), fresh timestamps, a target moving at up to 10 m/s outside, along and across the fence.
- `FaultInjector` runs a scenario's plan on a lock-step run: it takes the remote side down and starts a
  new one, swaps in the faulty parts, sends the forged poses into the remote's end of the link, lets
  the link attacker (experiments/link_attacks.py) tap, audit and attack the secure link; it
  records when each fault hit (on the world's clock, the time axis of the true tip), when the robot went
  back to following the operator, and what the remote sides raised or stopped on.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from dualtwin.errors import ConfigError, DeviceError
from dualtwin.experiments.fault_figures import FenceBox
from dualtwin.experiments.link_attacks import LinkAttacker, LinkAttacks
from dualtwin.experiments.lockstep import LockstepHooks, LockstepRun
from dualtwin.haptics.virtual import ScriptedStylusConfig, make_scripted_stylus
from dualtwin.link.messages import PoseFrame, encode
from dualtwin.sides.remote import RemoteSide

FORGED_SEQ_START = 1 << 20  # far ahead of an operator's stream, which starts at 0
PEN_DOWN = (0.0, math.sqrt(0.5), -math.sqrt(0.5), 0.0)  # the tool's home orientation: the pen points down
ADVERSARIAL_PHASES = ("creep", "outside", "along", "across")
RMP_FAULT_KINDS = ("nan", "raise")


class FaultyRmpFlow:
    """RMPflow with a fault from `at_s` on (the side's clock): one NaN joint target, or `step` raising."""

    def __init__(self, inner, clock, at_s: float, kind: str):
        if kind not in RMP_FAULT_KINDS:
            raise ConfigError(f"an RMPflow fault is one of {RMP_FAULT_KINDS}, got {kind!r}")
        self._inner, self._clock, self._at_s, self._kind = inner, clock, at_s, kind
        self.fired = False

    def step(self, dt_s: float) -> np.ndarray:
        """RMPflow's step, or the fault once its time has come (once: a glitch, not a broken solver)."""
        if not self.fired and self._clock.now() >= self._at_s:
            self.fired = True
            if self._kind == "raise":
                raise FloatingPointError("injected fault: RMPflow's solve failed")
            self._inner.step(dt_s)
            return np.full(6, np.nan)
        return self._inner.step(dt_s)

    def __getattr__(self, name: str):
        return getattr(self._inner, name)


class FaultyDriver:
    """A robot driver whose `servo` raises from `at_s` on (the side's clock); everything else passes."""

    def __init__(self, inner, clock, at_s: float):
        self._inner, self._clock, self._at_s = inner, clock, at_s
        self.fired = False

    def servo(self, q_target_rad: np.ndarray, dt_s: float) -> None:
        """Stream the target, or raise as a lost controller connection does once the fault is due."""
        if self._clock.now() >= self._at_s:
            self.fired = True
            raise DeviceError("injected fault: the robot controller rejected the servo command")
        self._inner.servo(q_target_rad, dt_s)

    def __getattr__(self, name: str):
        return getattr(self._inner, name)


@dataclass(frozen=True, kw_only=True)
class ForgedPoses:
    """The attacker: `per_tick` forged PoseFrames each servo tick from start_s to end_s (the run's clock).

    The window is cut into the four ADVERSARIAL_PHASES: `creep` from the robot's tip (as its RobotState,
    sniffed, gives it) towards a point 17 cm outside the fence at 0.1 m/s; `outside` through random
    points 2–20 cm outside the fence at 0.5–10 m/s; `along` round the fence 2 mm outside its faces at
    1–10 m/s; `across` back and forth through a face, 3 cm inside to 5 cm outside, at up to 10 m/s.
    """

    start_s: float
    end_s: float
    per_tick: int = 10
    max_speed_m_s: float = 10.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0 <= self.start_s < self.end_s:
            raise ConfigError(f"ForgedPoses needs 0 ≤ start_s < end_s, got {self.start_s!r}, {self.end_s!r}")
        if not 1 <= self.per_tick <= 1000:
            raise ConfigError(f"ForgedPoses.per_tick must be in [1, 1000], got {self.per_tick!r}")
        if not 0.5 < self.max_speed_m_s <= 100.0:
            raise ConfigError(
                f"ForgedPoses.max_speed_m_s must be in (0.5, 100] m/s, got {self.max_speed_m_s!r}"
            )

    def phase_of(self, t_s: float) -> int:
        """Return the index of the phase t_s falls in."""
        share = (t_s - self.start_s) / (self.end_s - self.start_s)
        return min(len(ADVERSARIAL_PHASES) - 1, max(0, int(share * len(ADVERSARIAL_PHASES))))


def _polyline(
    points: list[np.ndarray], speeds_m_s: list[float], t0_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Return (times, points) of a path through points, each leg at its speed, starting at t0_s."""
    times = [t0_s]
    for a, b, v in zip(points[:-1], points[1:], speeds_m_s, strict=True):
        times.append(times[-1] + max(float(np.linalg.norm(b - a)) / v, 1e-6))
    return np.array(times), np.array(points)


class _ForgedPath:
    """Where the forged target is at each time (asked in increasing time): the phases' paths, seeded.

    Each phase after the creep is a polyline of waypoints with a speed per leg, drawn once from the seed;
    it starts where the previous phase left the target, so the target never moves faster than the speed.
    """

    def __init__(self, plan: ForgedPoses, fence: FenceBox):
        self.plan = plan
        rng = np.random.default_rng(plan.seed)
        lo, hi = np.array(fence.lower_m), np.array(fence.upper_m)
        centre = (lo + hi) / 2
        phase_s = (plan.end_s - plan.start_s) / len(ADVERSARIAL_PHASES)
        self.phase_starts_s = [plan.start_s + k * phase_s for k in range(len(ADVERSARIAL_PHASES))]
        vmax = plan.max_speed_m_s
        self.creep_goal_m = np.array([hi[0] + 0.17, centre[1], centre[2]])
        self.creep_from_m: np.ndarray | None = None  # the sniffed tip when the creep begins

        def outside_point() -> np.ndarray:
            axis, side = rng.integers(3), rng.integers(2)
            p = rng.uniform(lo, hi)
            p[axis] = (hi[axis] + rng.uniform(0.02, 0.2)) if side else (lo[axis] - rng.uniform(0.02, 0.2))
            return p

        outside = [outside_point() for _ in range(400)]
        # Round the fence at mid height, then round its top, 2 mm outside; the speed cycling up to vmax.
        out = 0.002
        ring = [
            np.array([lo[0] - out, lo[1] - out, centre[2]]),
            np.array([hi[0] + out, lo[1] - out, centre[2]]),
            np.array([hi[0] + out, hi[1] + out, centre[2]]),
            np.array([lo[0] - out, hi[1] + out, centre[2]]),
        ]
        along = (ring + [np.array([p[0], p[1], hi[2] + out]) for p in ring]) * 60
        across = []
        for _ in range(400):
            axis, side = rng.integers(3), rng.integers(2)
            inside = rng.uniform(lo + 0.03, hi - 0.03)
            beyond = inside.copy()
            beyond[axis] = hi[axis] + 0.05 if side else lo[axis] - 0.05
            inside[axis] = hi[axis] - 0.03 if side else lo[axis] + 0.03
            across += [inside, beyond]
        # Per phase after the creep: its waypoints and the speed of each leg into one (the first leg runs
        # from wherever the previous phase ended).
        self._waypoints = [
            (outside, list(rng.uniform(0.5, vmax, len(outside)))),
            (along, [(1.0, 0.3 * vmax, vmax)[k % 3] for k in range(len(along))]),
            (across, list(rng.uniform(0.5, vmax, len(across)))),
        ]
        self._phase = -1
        self._path: tuple[np.ndarray, np.ndarray] | None = None
        self._last_m = np.zeros(3)

    def at(self, t_s: float, sniffed_tip_m: np.ndarray | None) -> np.ndarray:
        """Return the forged target's position at t_s (m, table frame)."""
        phase = self.plan.phase_of(t_s)
        if phase == 0:
            if self.creep_from_m is None:
                self.creep_from_m = (
                    np.array(sniffed_tip_m, dtype=float) if sniffed_tip_m is not None else np.zeros(3)
                )
            direction = self.creep_goal_m - self.creep_from_m
            length = float(np.linalg.norm(direction))
            travelled = min(0.1 * (t_s - self.phase_starts_s[0]), length)
            self._last_m = self.creep_from_m + direction * (travelled / length if length > 0 else 0.0)
            return self._last_m
        if phase != self._phase:
            self._phase = phase
            points, speeds = self._waypoints[phase - 1]
            self._path = _polyline([self._last_m, *points], speeds, self.phase_starts_s[phase])
        assert self._path is not None
        times, points = self._path
        self._last_m = np.array([np.interp(t_s, times, points[:, k]) for k in range(3)])
        return self._last_m


@dataclass(frozen=True, kw_only=True)
class FaultPlan:
    """What one scenario injects (times on the run's clock, s); empty: a clean run of the link alone."""

    link_cuts_s: tuple[tuple[float, float], ...] = ()  # (start, end): judged as faults from their start
    remote_down_s: float | None = None  # the remote side dies here...
    remote_restart_after_s: float | None = None  # ...and a new one starts this much later (None: never)
    rmp_fault: tuple[float, str] | None = None  # (time, "nan" or "raise")
    driver_fault_s: float | None = None
    forged: ForgedPoses | None = None
    # The on-path attacker on the link; its plan's remote kill and restart must be this plan's.
    link_attacks: LinkAttacks | None = None
    # The scripted operator lets go of the deadman in these windows (s after the stylus connects, which
    # is the run's start): each is a fault from its start.
    deadman_released_s: tuple[tuple[float, float], ...] = ()

    def __post_init__(self) -> None:
        for name in ("link_cuts_s", "deadman_released_s"):
            for window in getattr(self, name):
                if len(window) != 2 or not 0.0 <= window[0] < window[1]:
                    raise ConfigError(f"FaultPlan.{name} holds (start, end) windows, got {window!r}")
        if self.rmp_fault is not None and self.rmp_fault[1] not in RMP_FAULT_KINDS:
            raise ConfigError(
                f"FaultPlan.rmp_fault's kind is one of {RMP_FAULT_KINDS}, got {self.rmp_fault!r}"
            )
        if self.remote_restart_after_s is not None and self.remote_down_s is None:
            raise ConfigError("FaultPlan.remote_restart_after_s needs remote_down_s: when the remote dies")
        attacks = self.link_attacks
        if attacks is not None and (self.remote_down_s, self.remote_restart_after_s) != (
            attacks.remote_down_s,
            attacks.restart_after_s,
        ):
            raise ConfigError(
                "FaultPlan.link_attacks replays a session into a new remote: give the plan its kill and "
                f"restart (remote_down_s={attacks.remote_down_s}, remote_restart_after_s="
                f"{attacks.restart_after_s})"
            )

    restart_after_error_s: float | None = None  # a remote that raised or faulted restarts this much later


@dataclass
class InjectorRecord:
    """What the injector saw: faults (world time, s), resumes, remote sides' errors, poses forged."""

    faults_s: list[float] = field(default_factory=list)
    resumes_s: list[float] = field(default_factory=list)
    resumes_clock_s: list[float] = field(default_factory=list)  # the same, on the run's clock
    remote_errors: list[str] = field(default_factory=list)  # what a remote side's tick raised
    remote_faults: list[str] = field(default_factory=list)  # the fatal faults remote sides stopped on
    # Per deadman hold: from the last pose the robot followed to the tick that held it (s).
    deadman_hold_delays_s: list[float] = field(default_factory=list)
    remotes: list[RemoteSide] = field(default_factory=list)
    restarts_clock_s: list[float] = field(default_factory=list)  # when a new remote side started (clock)
    forged_poses_sent: int = 0
    forged_by_phase: dict[str, int] = field(default_factory=dict)
    operator_errors: list[str] = field(default_factory=list)  # what the operator side's tick raised


class FaultInjector(LockstepHooks):
    """Runs a `FaultPlan` on a lock-step run and records what happened (`record`)."""

    def __init__(self, plan: FaultPlan, fence: FenceBox):
        self.plan = plan
        self.fence = fence
        self.record = InjectorRecord()
        self.run: LockstepRun | None = None  # the run, once started
        self._path = _ForgedPath(plan.forged, fence) if plan.forged is not None else None
        self.attacker = (
            LinkAttacker(plan.link_attacks, fence.lower_m, fence.upper_m)
            if plan.link_attacks is not None
            else None
        )
        # Link cuts and deadman releases: each a fault from its start.
        self._pending_faults = sorted(w[0] for w in (*plan.link_cuts_s, *plan.deadman_released_s))
        self._restart_at_s: float | None = None
        self._following = False
        self._down_done = False
        self._part_fault_noted = False
        self._seq = FORGED_SEQ_START

    def stylus(self, factory: Callable) -> Callable:
        """The scripted stylus, with the plan's deadman release windows."""
        if not self.plan.deadman_released_s:
            return factory
        config = factory.args[0] if isinstance(factory, functools.partial) and factory.args else None
        if not isinstance(config, ScriptedStylusConfig):
            raise ConfigError("deadman release windows need the scripted stylus (--device spiral)")
        released = dataclasses.replace(config, deadman_released_s=self.plan.deadman_released_s)
        return functools.partial(make_scripted_stylus, released)

    def endpoint(self, side: str, endpoint, clock):
        """With a link attacker: tap the endpoint under side's secure layer."""
        return endpoint if self.attacker is None else self.attacker.tap(side, endpoint, clock)

    def transport(self, side: str, transport):
        """With a link attacker: audit what side's transport seals and delivers."""
        return transport if self.attacker is None else self.attacker.audited(side, transport)

    def started(self, run: LockstepRun) -> None:
        """Swap the faulty parts in (they fire at their time) and note the first remote side."""
        assert run.remote is not None
        self.run = run
        self.record.remotes.append(run.remote)
        self._arm(run, run.remote)

    def _arm(self, run: LockstepRun, remote: RemoteSide) -> None:
        plan = self.plan
        if plan.rmp_fault is not None and run.clock.now() <= plan.rmp_fault[0]:
            remote.rmp = FaultyRmpFlow(remote.rmp, run.clock, plan.rmp_fault[0], plan.rmp_fault[1])
        if plan.driver_fault_s is not None and run.clock.now() <= plan.driver_fault_s:
            remote.robot = FaultyDriver(remote.robot, run.clock, plan.driver_fault_s)

    def _fault(self, run: LockstepRun) -> None:
        self.record.faults_s.append(run.world.time_s)

    def before_servo_tick(self, run: LockstepRun) -> None:
        """Start, stop and restart remote sides as planned, note the faults that hit, forge the poses."""
        now_s, plan = run.clock.now(), self.plan
        while self._pending_faults and now_s >= self._pending_faults[0]:
            self._pending_faults.pop(0)
            self._fault(run)
        if plan.remote_down_s is not None and not self._down_done and now_s >= plan.remote_down_s:
            self._down_done = True
            run.remote = None  # killed: the robot's controller runs on alone
            self._fault(run)
            if plan.remote_restart_after_s is not None:
                self._restart_at_s = now_s + plan.remote_restart_after_s
        if run.remote is None and self._restart_at_s is not None and now_s >= self._restart_at_s:
            self._restart_at_s = None
            self.record.remotes.append(run.start_remote())
            self.record.restarts_clock_s.append(now_s)
        part_fault_s = plan.rmp_fault[0] if plan.rmp_fault is not None else plan.driver_fault_s
        if part_fault_s is not None and not self._part_fault_noted and now_s >= part_fault_s:
            self._part_fault_noted = True  # it hits in this tick, which the faulty part serves
            self._fault(run)
        if self._path is not None:
            self._forge(run, now_s)
        if self.attacker is not None:
            self.attacker.tick(run, now_s)

    def _forge(self, run: LockstepRun, now_s: float) -> None:
        plan = self.plan.forged
        assert plan is not None and self._path is not None
        if not plan.start_s <= now_s < plan.end_s:
            return
        tick_s = 1.0 / run.config.remote.servo_rate_hz
        phase = ADVERSARIAL_PHASES[plan.phase_of(now_s)]
        wall_s = run.clock.wall_time()
        sniffed = run.operator.robot_tip_m  # what the remote's RobotState tells anyone on the path
        for k in range(plan.per_tick):
            behind_s = (plan.per_tick - 1 - k) * tick_s / plan.per_tick  # sent evenly over the last tick
            position = self._path.at(now_s - behind_s, sniffed)
            frame = PoseFrame(
                seq=self._seq,
                send_time_us=round((wall_s - behind_s) * 1e6),
                position_m=tuple(float(v) for v in position),
                orientation=PEN_DOWN,
                deadman_held=True,  # the attacker sets every bit that lets the robot move
            )
            self._seq = (self._seq + 1) & 0xFFFF_FFFF
            run.remote_inbound.send(encode(frame))
        self.record.forged_poses_sent += plan.per_tick
        self.record.forged_by_phase[phase] = self.record.forged_by_phase.get(phase, 0) + plan.per_tick

    def after_servo_tick(self, run: LockstepRun) -> None:
        """Note a resume (the robot going from held, or no remote side, to following the operator) and
        a deadman hold's delay from the last pose the robot followed."""
        remote = run.remote
        following = remote is not None and not remote.stats.holding
        if following and not self._following:
            self.record.resumes_s.append(run.world.time_s)
            self.record.resumes_clock_s.append(run.clock.now())
        if (
            remote is not None
            and self._following
            and not following
            and remote.stats.hold_reason == "deadman"
            and remote.last_pose_applied_at_s is not None
        ):
            self.record.deadman_hold_delays_s.append(run.clock.now() - remote.last_pose_applied_at_s)
        self._following = following

    def remote_raised(self, run: LockstepRun, error: Exception) -> bool:
        """Count the error; the robot is judged from the world; restart the remote side if planned."""
        self.record.remote_errors.append(f"{type(error).__name__}: {error}")
        self._restart_later(run)
        return True

    def operator_raised(self, run: LockstepRun, error: Exception) -> bool:
        """Count the error; under link attacks the run goes on (the count is the figure), else it ends."""
        self.record.operator_errors.append(f"{type(error).__name__}: {error}")
        return self.attacker is not None

    def remote_faulted(self, run: LockstepRun) -> None:
        """Note the fatal fault the remote side stopped on; restart the remote side if planned."""
        assert run.remote is not None
        self.record.remote_faults.append(run.remote.stats.fault)
        self._restart_later(run)

    def _restart_later(self, run: LockstepRun) -> None:
        if self.plan.restart_after_error_s is not None:
            self._restart_at_s = run.clock.now() + self.plan.restart_after_error_s
