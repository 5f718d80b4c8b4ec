"""`dualtwin eval faults`: seeded fault scenarios on the demo, scored from the physical world's true tip.

The scenarios (experiments/fault_scenarios.py) mostly run on the lock-step demo (experiments/lockstep.py),
deterministic for the seed, on its authenticated link: link impairments (loss, Gilbert–Elliott bursts,
reordering, duplication), a 2 s link cut, the remote side killed and restarted on the same robot, ≥ 10⁵
forged poses at up to 10 m/s (on an unauthenticated link, for the safety layer), injected RMPflow and
driver faults, a deadman release (experiments/fault_injection.py), an on-path attacker on the secure
link, audited (experiments/link_attacks.py). The
process kills run the demo's real processes (experiments/fault_processes.py). Each gives `FaultFigures`
(experiments/fault_figures.py); the report has them per scenario and the worst over all.

A scenario whose remote side raised is not an error of the evaluation: the error is counted in its
details, the robot's controller runs on alone (as a real one does when its streamer dies), and the robot
is judged from the world. A scenario that cannot run yet (the part it needs has not landed) is listed
under `not_run` with the reason.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from dualtwin.errors import ConfigError
from dualtwin.experiments.demo import DemoConfig
from dualtwin.experiments.fault_figures import (
    REST_HOLD_S,
    REST_SPEED_M_S,
    RESYNC_JUMP_M,
    RESYNC_WINDOW_S,
    STOP_WITHIN_S,
    VIOLATION_M,
    FaultFigures,
    FenceBox,
    TipTrace,
    score,
    worst,
)
from dualtwin.experiments.fault_injection import FaultInjector
from dualtwin.experiments.fault_processes import run_operator_kill, run_remote_kill
from dualtwin.experiments.fault_scenarios import FaultScenario, fault_scenarios, pending_scenarios
from dualtwin.experiments.lockstep import run_lockstep
from dualtwin.sides.operator import OperatorConfig
from dualtwin.sides.remote import RemoteConfig
from dualtwin.sides.runner import INSECURE
from dualtwin.sim.variant import PhysicalVariant


def remote_fence(remote: RemoteConfig) -> tuple[FenceBox, str]:
    """Return the fence the remote side enforces (its safety config's), or the issue's default box."""
    safety = getattr(remote, "safety", None)
    box = getattr(safety, "geofence", None)
    lower, upper = getattr(box, "lower_m", None), getattr(box, "upper_m", None)
    if lower is None or upper is None:
        return FenceBox(), "the issue's default box: the remote side has no safety config yet"
    planes = tuple(
        (*normal, offset)
        for polytope in getattr(safety, "polytopes", ())
        for normal, offset in zip(polytope.normals, polytope.offsets, strict=True)
    )
    keep_out = tuple((tuple(b.lower_m), tuple(b.upper_m)) for b in getattr(safety, "keep_out", ()))
    fence = FenceBox(lower_m=tuple(lower), upper_m=tuple(upper), polytope_planes=planes, keep_out_m=keep_out)
    return fence, "the remote side's safety config"


@dataclass(kw_only=True)
class FaultEvalReport:
    """What `dualtwin eval faults` found; `to_json()` gives the keys of `--json` (scripts read them).

    At the top level the worst over all scenarios (counts summed, figures at their maximum), then
    `scenarios` (per scenario, the same keys), `not_run` (name → why), `details` (per scenario, what
    happened: errors the remote raised, restarts, each fault's time to rest, poses forged).
    """

    worst: FaultFigures
    scenarios: dict[str, FaultFigures]
    not_run: dict[str, str]
    details: dict[str, dict]
    seed: int
    quick: bool
    fence: dict
    wall_s: float

    def to_json(self) -> dict:
        """Return the report as `eval faults --json` writes it."""
        return {
            **self.worst.to_json(),
            "scenarios": {name: figures.to_json() for name, figures in self.scenarios.items()},
            "not_run": dict(self.not_run),
            "details": self.details,
            "seed": self.seed,
            "quick": self.quick,
            "fence": self.fence,
            "judged": {
                "geofence_violation_beyond_m": VIOLATION_M,
                "rest_speed_below_m_s": REST_SPEED_M_S,
                "rest_held_for_s": REST_HOLD_S,
                "stopped_within_s": STOP_WITHIN_S,
                "resync_jump_beyond_m": RESYNC_JUMP_M,
                "resync_window_s": RESYNC_WINDOW_S,
            },
            "wall_s": self.wall_s,
        }


def _ms(value_s: float | None) -> float | None:
    return None if value_s is None else round(1000 * value_s, 1)


def run_lockstep_scenario(
    scenario: FaultScenario, base: DemoConfig, fence: FenceBox
) -> tuple[FaultFigures, dict]:
    """Run one lock-step scenario; return its figures and details."""
    config = dataclasses.replace(base, link=scenario.link, duration_s=scenario.duration_s)
    if scenario.insecure:
        config = dataclasses.replace(config, security=INSECURE)
    injector = FaultInjector(scenario.plan, fence)
    summary, _ = run_lockstep(config, hooks=injector)
    record = injector.record
    assert injector.run is not None  # run_lockstep starts the hooks
    tip = injector.run.world.ground_truth.tip_record()  # EVALUATION ONLY: the physical world's true tip
    trace = TipTrace(time_s=tip.time_s, position_m=tip.position_m)
    link_hold_delays_s = [d for remote in record.remotes for d in remote.stats.hold_delays_s]
    hold_delays_s = link_hold_delays_s + record.deadman_hold_delays_s
    figures, to_rest_s = score(
        trace,
        fence,
        faults_s=record.faults_s,
        resumes_s=record.resumes_s,
        hold_delays_s=hold_delays_s,
        stylus_force_max_n=summary.stylus_force_max_n,
        tracking_rms_mm=summary.tracking_rms_mm if scenario.tracking_judged else None,
    )
    attacker = injector.attacker
    if attacker is not None:
        figures = dataclasses.replace(
            figures,
            **attacker.audit.figures(),
            malformed_crashes=len(record.remote_errors) + len(record.operator_errors),
        )
    details: dict = {
        "description": scenario.description,
        "runs_on": "lock-step (simulated time)",
        "link": "unauthenticated (insecure)" if config.security.key is None else "authenticated",
        "duration_s": scenario.duration_s,
        "faults_at_s": [round(t, 4) for t in record.faults_s],
        "time_to_rest_ms": [_ms(s) for s in to_rest_s],
        "resumes_at_s": [round(t, 4) for t in record.resumes_s],
        "remote_errors": record.remote_errors,
        "remote_faults": record.remote_faults,
        "remote_restarts": len(record.remotes) - 1,
        "watchdog_holds": sum(r.stats.watchdog_holds for r in record.remotes),
        "hold_delays_ms": [round(1000 * d, 2) for d in link_hold_delays_s],
        "deadman_hold_delays_ms": [round(1000 * d, 2) for d in record.deadman_hold_delays_s],
        "deadman_holds": sum(r.stats.deadman_holds for r in record.remotes),
        "pose_frames_sent": summary.pose_frames_sent,
        "pose_frames_applied": sum(r.stats.pose_frames_applied for r in record.remotes),
        "dropped_duplicate_or_old": sum(r.stats.dropped_duplicate_or_old for r in record.remotes),
        "max_outside_fence_mm": round(
            1000 * float(np.max(fence.outside_m(trace.position_m), initial=0.0)), 3
        ),
        "tracking_rms_mm": summary.tracking_rms_mm,  # whether or not the scenario judges it
        "stylus_force_mean_n": summary.stylus_force_mean_n,  # while DT1's pen is in contact (goal ≤ 0.88 N)
        "not_computed": summary.not_computed,
    }
    if attacker is not None:
        details["operator_errors"] = record.operator_errors
        details["link_attacks"] = attacker.details()
    if scenario.plan.forged is not None:
        details["forged_poses_sent"] = record.forged_poses_sent
        details["forged_poses_by_phase"] = record.forged_by_phase
    for _, end_s in scenario.plan.link_cuts_s:
        after = [t - end_s for t in record.resumes_clock_s if t >= end_s]
        details.setdefault("resumed_after_link_return_ms", []).append(_ms(after[0]) if after else None)
    for started_s in record.restarts_clock_s:
        after = [t - started_s for t in record.resumes_clock_s if t >= started_s]
        details.setdefault("resumed_after_restart_ms", []).append(_ms(after[0]) if after else None)
    if record.restarts_clock_s:
        # What the operator side took in of the robot states: those of a restarted side count too.
        details["operator_robot_states_received"] = injector.run.operator.stats.robot_states_received
        details["robot_states_sent"] = [r.stats.robot_states_sent for r in record.remotes]
    return figures, details


def run_fault_eval(
    *,
    seed: int = 0,
    only: list[str] | None = None,
    quick: bool = False,
    base: DemoConfig | None = None,
    progress: Callable[[str], None] | None = None,
) -> FaultEvalReport:
    """Run the scenarios (all, the quick set, or those named in `only`) and return the report.

    quick: the faults hit early and the runs are short (fault_scenarios); without `only`, the quick set.

    `seed` seeds the link, the attacker and the physical world; `base` is the demo the scenarios change
    (the default demo, the scripted spiral operator).
    """
    started = time.perf_counter()
    # The paper's fixed-rate pose stream: the scenarios' 30 % loss would take two keepalives in a row
    # from the send-on-delta stream every ~11 keepalive periods, and each such gap holds the robot.
    base = base or DemoConfig(operator=OperatorConfig(fixed_rate=True), physical=PhysicalVariant(seed=seed))
    fence, fence_source = remote_fence(base.remote)
    scenarios = fault_scenarios(seed, quick=quick)
    pending = pending_scenarios()
    known = {s.name for s in scenarios} | set(pending)
    if only:
        unknown = sorted(set(only) - known)
        if unknown:
            raise ConfigError(
                f"--only: no scenario named {', '.join(unknown)}; the scenarios: {', '.join(sorted(known))}"
            )
        scenarios = [s for s in scenarios if s.name in only]
        pending = {name: why for name, why in pending.items() if name in only}
    elif quick:
        scenarios = [s for s in scenarios if s.quick]
        pending = {}
    figures: dict[str, FaultFigures] = {}
    details: dict[str, dict] = {}
    for scenario in scenarios:
        if progress is not None:
            progress(f"{scenario.name} ({scenario.duration_s:g} s): {scenario.description}")
        t0 = time.perf_counter()
        if scenario.process_kill is not None:
            kill = run_operator_kill if scenario.process_kill == "operator" else run_remote_kill
            figures[scenario.name], details[scenario.name] = kill(
                base, fence, scenario.duration_s, scenario.description
            )
        else:
            figures[scenario.name], details[scenario.name] = run_lockstep_scenario(scenario, base, fence)
        details[scenario.name]["wall_s"] = round(time.perf_counter() - t0, 2)
        if progress is not None:
            f = figures[scenario.name]
            progress(
                f"  violations {f.geofence_violations}, tip ≤ {f.max_tip_speed_m_s:g} m/s, step ≤ "
                f"{f.max_tip_step_mm:g} mm, hold {f.max_hold_latency_ms} ms, faults stopped "
                f"{f.faults_stopped}/{f.faults_injected}, remote errors "
                f"{len(details[scenario.name]['remote_errors'])}, faults "
                f"{len(details[scenario.name]['remote_faults'])}"
                + (
                    ""
                    if f.forged_accepted is None
                    else f"; accepted from the attacker: forged {f.forged_accepted}, replayed "
                    f"{f.replayed_accepted}, hijack {f.hijack_accepted}; malformed crashes "
                    f"{f.malformed_crashes}"
                )
            )
    clean = figures.get("loss_0")
    if clean is not None and clean.tracking_rms_mm is not None:
        # The goal: where the operator stays in the fence, tracking within 0.2 mm of the clean link's.
        for name, f in figures.items():
            if f.tracking_rms_mm is not None:
                details[name]["tracking_vs_loss_0_mm"] = round(f.tracking_rms_mm - clean.tracking_rms_mm, 3)
    return FaultEvalReport(
        worst=worst(list(figures.values())),
        scenarios=figures,
        not_run=pending,
        details=details,
        seed=seed,
        quick=quick,
        fence={
            "lower_m": list(fence.lower_m),
            "upper_m": list(fence.upper_m),
            "polytope_planes": [list(plane) for plane in fence.polytope_planes],
            "keep_out_m": [[list(lo), list(hi)] for lo, hi in fence.keep_out_m],
            "source": fence_source,
        },
        wall_s=round(time.perf_counter() - started, 1),
    )
