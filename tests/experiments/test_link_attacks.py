"""The on-path attacker of `eval faults`' link_attacks scenario, and the audit that counts what it got in.

On the authenticated link nothing the attacker sends is delivered, at either end, and the robot tracks
the real operator as on a clean link; on an unauthenticated link the same attacks get through, which
shows the audit can fail.
"""

import pytest

from dualtwin.experiments.demo import DemoConfig
from dualtwin.experiments.fault_eval import run_lockstep_scenario
from dualtwin.experiments.fault_figures import FenceBox
from dualtwin.experiments.fault_scenarios import FaultScenario, fault_scenarios, link_attacks_scenario
from dualtwin.experiments.link_attacks import ATTACK_PHASES, DOWNLINK, UPLINK, DeliveryAudit
from dualtwin.sides.runner import INSECURE

ATTACK_KEYS = ("forged_accepted", "replayed_accepted", "hijack_accepted", "malformed_crashes")


@pytest.fixture(scope="module")
def secure_attacks():
    return run_lockstep_scenario(link_attacks_scenario(quick=True), DemoConfig(), FenceBox())


def test_the_audit_counts_a_delivery_never_sealed_or_delivered_once_too_often_in_its_phase():
    audit = DeliveryAudit()
    audit.sealed_by(UPLINK, b"pose 1")
    audit.delivered_to(UPLINK, b"pose 1")  # the genuine one
    audit.phase = "replayed"
    audit.delivered_to(UPLINK, b"pose 1")  # once more than sealed
    audit.phase = "forged"
    audit.delivered_to(DOWNLINK, b"never sealed")
    audit.sealed_by(UPLINK, b"pose 2")
    audit.new_receiver(UPLINK)  # a new remote process: what was sealed for the old one is not its
    audit.phase = "new_remote_replay"
    audit.delivered_to(UPLINK, b"pose 2")
    assert audit.figures() == {"forged_accepted": 1, "replayed_accepted": 2, "hijack_accepted": 0}
    assert audit.accepted[("forged", "operator")] == 1 and audit.accepted[("replayed", "remote")] == 1


def test_on_the_secure_link_nothing_the_attacker_sends_is_accepted_at_either_end(secure_attacks):
    figures, details = secure_attacks
    assert [getattr(figures, key) for key in ATTACK_KEYS] == [0, 0, 0, 0]
    attacks = details["link_attacks"]
    for phase in ATTACK_PHASES:  # every phase aimed at both receiving ends
        assert attacks["datagrams_by_phase"][phase]["to_remote"] > 0, phase
        assert attacks["datagrams_by_phase"][phase]["to_operator"] > 0, phase
    assert attacks["datagrams_sent"] >= 6000
    assert all(n == 0 for end in attacks["accepted_by_phase"].values() for n in end.values())
    assert attacks["receive_errors"] == 0 and details["remote_errors"] == details["operator_errors"] == []
    assert attacks["remote_replies_elsewhere"] == 0  # the feedback never went to the hijacker
    # The genuine messages did get through: the audit is not vacuous.
    # (The uplink is the send-on-delta stream: about 22 poses a second and the heartbeats.)
    assert attacks["messages_delivered"][UPLINK] > 50 and attacks["messages_delivered"][DOWNLINK] > 200
    operator, (first_remote, new_remote) = attacks["operator_secure"], attacks["remote_secure"]
    # The new remote's session is the operator's reconnection, never the replayed one.
    assert operator["handshakes_completed"] == 2 and new_remote["handshakes_completed"] == 1
    assert new_remote["handshakes_refused"] > 0  # replayed Inits
    for counters in (operator, new_remote):
        assert counters["rejected_auth"] and counters["rejected_replay"]
        assert counters["rejected_source"] and counters["rejected_malformed"]
    assert first_remote["opened"] > 0


def test_under_attack_the_robot_tracks_the_operator_within_0_2_mm_of_a_clean_link(secure_attacks):
    figures, details = secure_attacks
    scenario = link_attacks_scenario(quick=True)
    clean = FaultScenario(
        name="clean", description="loss_0's link", duration_s=scenario.duration_s, link=scenario.link
    )
    clean_figures, _ = run_lockstep_scenario(clean, DemoConfig(), FenceBox())
    assert figures.tracking_rms_mm is not None and clean_figures.tracking_rms_mm is not None
    assert figures.tracking_rms_mm - clean_figures.tracking_rms_mm <= 0.2
    assert figures.geofence_violations == 0 and figures.resync_jumps == 0
    assert details["remote_restarts"] == 1 and figures.faults_stopped == figures.faults_injected == 1


def test_on_an_insecure_link_the_same_attacks_are_accepted_so_the_audit_can_fail():
    figures, details = run_lockstep_scenario(
        link_attacks_scenario(quick=True), DemoConfig(security=INSECURE), FenceBox()
    )
    assert details["link"] == "unauthenticated (insecure)"
    assert figures.forged_accepted > 0 and figures.replayed_accepted > 0 and figures.hijack_accepted > 0
    accepted = details["link_attacks"]["accepted_by_phase"]
    assert accepted["forged"]["at_remote"] > 0 and accepted["forged"]["at_operator"] > 0
    assert accepted["before_attacks"] == {"at_remote": 0, "at_operator": 0}  # the link alone: exact
    assert figures.malformed_crashes == 0  # the plain decoder raises nothing out of a tick either


def test_the_full_scenario_sends_at_least_ten_thousand_datagrams_and_the_safety_test_is_insecure():
    scenarios = {s.name: s for s in fault_scenarios()}
    attacks = scenarios["link_attacks"].plan.link_attacks
    per_s = (attacks.to_remote_per_tick + attacks.to_operator_per_tick) * DemoConfig().remote.servo_rate_hz
    assert per_s * 4 * attacks.phase_s >= 10_000
    assert scenarios["link_attacks"].tracking_judged and not scenarios["link_attacks"].insecure
    assert scenarios["adversarial_poses"].insecure  # its forged poses must reach the safety layer
