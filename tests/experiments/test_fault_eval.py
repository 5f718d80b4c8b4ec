"""`dualtwin eval faults`: the scenarios on the lock-step demo, scored from the world's true tip.

On simulated time the figures are exact: the link cut's hold comes on the servo tick the link timeout
ends on, a NaN from RMPflow is one injected fault, and the JSON has exactly the keys scripts read.
"""

import dataclasses
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from dualtwin.cli import app
from dualtwin.errors import ConfigError
from dualtwin.experiments.demo import DemoConfig
from dualtwin.experiments.fault_eval import run_fault_eval, run_lockstep_scenario
from dualtwin.experiments.fault_figures import (
    REST_SPEED_M_S,
    FaultFigures,
    FenceBox,
    TipTrace,
    resync_jumps,
    score,
    time_to_rest_s,
    worst,
)
from dualtwin.experiments.fault_injection import ADVERSARIAL_PHASES, FaultPlan, ForgedPoses, _ForgedPath
from dualtwin.experiments.fault_scenarios import FaultScenario, fault_scenarios
from dualtwin.sides.operator import OperatorConfig
from dualtwin.sides.remote import RemoteConfig
from dualtwin.sides.runner import LinkOptions

FIGURE_KEYS = {
    "geofence_violations",
    "max_tip_speed_m_s",
    "max_tip_step_mm",
    "max_hold_latency_ms",
    "resync_jumps",
    "faults_injected",
    "faults_stopped",
    "stylus_force_max_n",
    "tracking_rms_mm",
    "forged_accepted",
    "replayed_accepted",
    "hijack_accepted",
    "malformed_crashes",
}


@pytest.fixture(scope="module")
def quick():
    return run_fault_eval(quick=True)


def test_the_json_has_exactly_the_figures_at_the_top_and_per_scenario(quick):
    report = quick.to_json()
    assert set(report) >= FIGURE_KEYS
    assert set(report) - FIGURE_KEYS == {
        "scenarios",
        "not_run",
        "details",
        "seed",
        "quick",
        "fence",
        "judged",
        "wall_s",
    }
    assert set(report["scenarios"]) == {"link_cut_2s", "rmpflow_nan"}
    for figures in report["scenarios"].values():
        assert set(figures) == FIGURE_KEYS
    assert report["quick"] is True and report["not_run"] == {}


def test_a_cut_link_holds_the_robot_one_link_timeout_after_the_last_pose_and_it_stops(quick):
    cut = quick.scenarios["link_cut_2s"]
    # The goal: the link timeout (100 ms) and at most one servo tick.
    assert 100.0 <= cut.max_hold_latency_ms <= 102.0
    assert cut.faults_injected == cut.faults_stopped == 1
    assert cut.geofence_violations == 0 and cut.resync_jumps == 0
    details = quick.details["link_cut_2s"]
    assert details["hold_delays_ms"] == [cut.max_hold_latency_ms]
    assert details["time_to_rest_ms"][0] <= 500
    # The operator re-engages once robot states come back: the robot follows within 0.5 s of the link.
    assert details["resumed_after_link_return_ms"][0] <= 500
    assert cut.tracking_rms_mm is None  # DT1 goes on while the robot holds: not a tracking figure


def test_the_hold_comes_on_the_first_servo_tick_past_the_link_timeout():
    # 101 ms: off the 2 ms servo grid (poses land on it), so the holding tick is unambiguous.
    scenario = next(s for s in fault_scenarios(quick=True) if s.name == "link_cut_2s")
    base = DemoConfig(remote=RemoteConfig(link_timeout_ms=101.0))
    figures, details = run_lockstep_scenario(scenario, base, FenceBox())
    assert figures.max_hold_latency_ms == 102.0 and details["hold_delays_ms"] == [102.0]


def test_a_nan_from_rmpflow_is_one_injected_fault_judged_from_the_world(quick):
    nan = quick.scenarios["rmpflow_nan"]
    assert nan.faults_injected == 1
    assert nan.faults_stopped == 1
    assert quick.details["rmpflow_nan"]["faults_at_s"] == [1.5]  # the world's time as that servo tick begins
    details = quick.details["rmpflow_nan"]
    # The remote side either raised or stopped on it as a fatal fault: once, either way.
    assert len(details["remote_errors"]) + len(details["remote_faults"]) == 1


def test_the_worst_sums_the_counts_and_takes_the_largest_figure(quick):
    top = quick.worst
    assert top.faults_injected == 2
    assert top.max_tip_step_mm == max(f.max_tip_step_mm for f in quick.scenarios.values())
    assert top.max_hold_latency_ms == quick.scenarios["link_cut_2s"].max_hold_latency_ms
    # No scenario of the quick set attacks the link: the attack counts are None, not 0.
    assert top.forged_accepted is None and top.malformed_crashes is None


def test_a_restarted_remote_side_takes_over_the_same_robot():
    scenario = next(s for s in fault_scenarios(quick=True) if s.name == "remote_restart")
    figures, details = run_lockstep_scenario(scenario, DemoConfig(), FenceBox())
    assert details["remote_restarts"] == 1
    assert figures.faults_injected == figures.faults_stopped == 1  # the controller holds on alone
    assert figures.resync_jumps == 0  # the new side resumes only from a pose near the held robot
    assert details["robot_states_sent"][1] > 0  # the new side reports to the operator
    assert len(details["resumed_after_restart_ms"]) == 1


def test_forged_poses_are_sent_into_the_remotes_end_and_counted_per_phase():
    scenario = FaultScenario(
        name="forged",
        description="a short attack",
        duration_s=2.2,
        link=LinkOptions(rtt_ms=20.0),
        plan=FaultPlan(forged=ForgedPoses(start_s=1.5, end_s=2.0, per_tick=10), restart_after_error_s=0.2),
        tracking_judged=False,
        insecure=True,  # authenticated, the forged poses never reach the safety layer under test
    )
    figures, details = run_lockstep_scenario(scenario, DemoConfig(), FenceBox())
    assert details["link"] == "unauthenticated (insecure)"
    # They reached the remote side: it took far more poses than the operator sent.
    assert details["pose_frames_applied"] > details["pose_frames_sent"]
    assert details["forged_poses_sent"] == 2500  # 0.5 s of 500 Hz ticks, 10 each
    assert sum(details["forged_poses_by_phase"].values()) == 2500
    assert set(details["forged_poses_by_phase"]) == set(ADVERSARIAL_PHASES)
    assert figures.tracking_rms_mm is None
    # The remote's protective layer keeps the true tip in the fence, under its speed limit (+5 %).
    assert figures.geofence_violations == 0
    assert figures.max_tip_speed_m_s <= 0.25 * 1.05 and figures.max_tip_step_mm <= 2.0


def test_the_forged_target_moves_no_faster_than_the_attackers_speed():
    plan = ForgedPoses(start_s=0.0, end_s=20.0, per_tick=10)
    path = _ForgedPath(plan, FenceBox())
    t = np.arange(0.0, 20.0, 0.0002)
    points = np.array([path.at(s, np.zeros(3)) for s in t])
    speed = np.linalg.norm(np.diff(points, axis=0), axis=1) / 0.0002
    assert speed.max() <= plan.max_speed_m_s * 1.001
    outside = FenceBox().outside_m(points)
    # Outside, along and across: most of the attack aims beyond the fence.
    assert np.mean(outside > 0.001) > 0.5


def test_the_command_writes_the_json_of_the_scenarios_it_was_told(tmp_path):
    out = tmp_path / "faults.json"
    result = CliRunner().invoke(
        app, ["eval", "faults", "--quick", "--only", "driver_fault", "--json", str(out), "--seed", "3"]
    )
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    assert list(report["scenarios"]) == ["driver_fault"] and report["seed"] == 3
    assert report["faults_injected"] == report["faults_stopped"] == 1
    assert "worst over all scenarios" in result.output


def test_only_names_the_scenarios_it_knows():
    with pytest.raises(ConfigError, match="no scenario named nonsense"):
        run_fault_eval(only=["nonsense"])
    result = CliRunner().invoke(app, ["eval", "faults", "--json", "/dev/null", "--only", "nonsense"])
    assert result.exit_code == 2


def test_the_fence_box_measures_how_far_a_point_is_outside():
    fence = FenceBox()
    points = np.array([[0.0, 0.0, 0.05], [0.16, 0.0, 0.05], [0.16, 0.12, 0.05], [0.0, 0.0, -0.006]])
    np.testing.assert_allclose(fence.outside_m(points), [0.0, 0.01, np.hypot(0.01, 0.01), 0.001], atol=1e-12)
    # A polytope's plane (x + z ≤ 0.1) and a keep-out box in the middle cut into the box.
    cut = FenceBox(
        polytope_planes=((1.0, 0.0, 1.0, 0.1),), keep_out_m=(((-0.02, -0.02, 0.0), (0.02, 0.02, 0.05)),)
    )
    inside_keep_out, beyond_plane = [0.0, 0.0, 0.04], [0.1, 0.0, 0.1]
    np.testing.assert_allclose(
        cut.outside_m(np.array([inside_keep_out, beyond_plane])), [0.01, 0.1 / np.sqrt(2)]
    )
    with pytest.raises(ConfigError, match="lower_m must be below upper_m"):
        FenceBox(lower_m=(0.1, 0.0, 0.0), upper_m=(0.0, 1.0, 1.0))
    with pytest.raises(ConfigError, match="finite"):
        FenceBox(lower_m=(float("nan"), 0.0, 0.0))


def _trace(speed_m_s: np.ndarray, dt_s: float = 0.002) -> TipTrace:
    x = np.concatenate(([0.0], np.cumsum(speed_m_s * dt_s)))
    return TipTrace(time_s=np.arange(len(x)) * dt_s, position_m=np.column_stack([x, 0 * x, 0 * x]))


def test_a_tip_is_at_rest_once_it_stays_slower_than_the_rest_speed():
    # 0.2 s at 20 mm/s, then still: at rest from the first still sample, 0.2 s after the start.
    speed = np.concatenate((np.full(100, 0.02), np.zeros(200)))
    assert time_to_rest_s(_trace(speed), 0.0) == pytest.approx(0.2)
    # Creeping at twice the rest speed never counts as at rest.
    assert time_to_rest_s(_trace(np.full(300, 2 * REST_SPEED_M_S)), 0.0) is None


def test_a_resume_that_moves_the_tip_more_than_2_mm_in_100_ms_is_a_jump():
    trace = _trace(np.concatenate((np.zeros(100), np.full(100, 0.05))))  # 50 mm/s from 0.2 s: 5 mm/100 ms
    assert resync_jumps(trace, [0.2]) == 1
    assert resync_jumps(trace, [0.0]) == 0  # still for the first 100 ms after it


def test_figures_count_violations_and_faults_stopped():
    trace = _trace(np.concatenate((np.full(100, 0.9), np.zeros(300))))  # out to 0.18 m in x, then still
    figures, to_rest = score(
        trace,
        FenceBox(),
        faults_s=[0.0, 0.5],
        resumes_s=[],
        hold_delays_s=[0.102],
        stylus_force_max_n=1.0,
        tracking_rms_mm=None,
    )
    assert figures.faults_injected == 2 and figures.faults_stopped == 2
    assert to_rest[0] == pytest.approx(0.2) and to_rest[1] == 0.0
    assert figures.geofence_violations == int(np.sum(trace.position_m[:, 0] > 0.151))
    assert figures.max_tip_speed_m_s == pytest.approx(0.9)
    assert figures.max_hold_latency_ms == 102.0
    both = worst([figures, dataclasses.replace(figures, max_hold_latency_ms=None, tracking_rms_mm=0.1)])
    assert isinstance(both, FaultFigures)
    assert both.faults_injected == 4 and both.max_hold_latency_ms == 102.0 and both.tracking_rms_mm == 0.1
    assert both.forged_accepted is None  # neither attacked the link
    attacked = dataclasses.replace(figures, forged_accepted=2, replayed_accepted=0, hijack_accepted=1)
    attacked = dataclasses.replace(attacked, malformed_crashes=0)
    summed = worst([figures, attacked, attacked])  # summed over the scenarios that attacked
    assert (summed.forged_accepted, summed.replayed_accepted, summed.hijack_accepted) == (4, 0, 2)
    assert summed.malformed_crashes == 0


def test_a_released_deadman_holds_the_robot_one_pose_after_the_last_it_followed_and_it_resumes():
    scenario = next(s for s in fault_scenarios(quick=True) if s.name == "deadman_release")
    # The evaluation's own stream, the fixed-rate one (run_fault_eval's base).
    base = DemoConfig(operator=OperatorConfig(fixed_rate=True))
    figures, details = run_lockstep_scenario(scenario, base, FenceBox())
    # The first pose with the deadman released comes one pose period (10 ms) after the last followed.
    assert details["deadman_hold_delays_ms"] == [10.0] and figures.max_hold_latency_ms == 10.0
    assert details["deadman_holds"] == 1
    assert figures.faults_injected == figures.faults_stopped == 1
    assert len(details["resumes_at_s"]) == 2 and figures.resync_jumps == 0  # held again: it follows


def test_a_bad_plan_is_a_config_error_naming_the_field():
    with pytest.raises(ConfigError, match="link_cuts_s"):
        FaultPlan(link_cuts_s=((2.0, 1.0),))
    with pytest.raises(ConfigError, match="rmp_fault"):
        FaultPlan(rmp_fault=(1.0, "melt"))
    with pytest.raises(ConfigError, match="per_tick"):
        ForgedPoses(start_s=1.0, end_s=2.0, per_tick=0)


def test_a_sigkilled_operator_side_leaves_the_robot_held_by_the_remotes_watchdog():
    # Real processes: the demo's sides, the operator killed 1.5 s into loop 1.
    report = run_fault_eval(quick=True, only=["operator_sigkill"])
    figures, details = report.scenarios["operator_sigkill"], report.details["operator_sigkill"]
    assert figures.faults_injected == figures.faults_stopped == 1
    # The remote's watchdog held the robot (a loaded machine may add a hold on a late pose before).
    assert details["watchdog_holds"] >= 1 and details["children_killed"] == 1  # its device loop died too
    assert figures.stylus_force_max_n is None  # the operator side never reported
