"""The scenarios of `dualtwin eval faults`: what each does to the demo, how long it runs, seeded.

Faults hit at FAULT_AT_S, when the scripted operator's pen has drawn on the paper for a second (it holds
1 s, then comes down 10 cm at 20 mm/s); in the quick set at QUICK_FAULT_AT_S, on its way down, so the
runs are short. Every lock-step scenario's link has a 20 ms round trip, then its own impairment.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from dualtwin.experiments.fault_injection import FaultPlan, ForgedPoses
from dualtwin.experiments.fault_processes import robot_process_available
from dualtwin.experiments.link_attacks import LinkAttacks
from dualtwin.sides.runner import LinkOptions

BASE_RTT_MS = 20.0  # every lock-step scenario's link: a 20 ms round trip, then its own impairment
# Faults hit here: the scripted operator's pen has drawn on the paper for a second (it holds 1 s, then
# comes down 10 cm at 20 mm/s); in the --quick set, on its way down.
FAULT_AT_S = 7.0
QUICK_FAULT_AT_S = 1.5
LINK_RUN_S = 10.0  # link-impairment runs: 4 s of drawing, tracking judged after the 2 s settling time
AFTER_FAULT_S = 1.0  # a fault run goes on this long after the fault (≥ STOP_WITHIN_S + REST_HOLD_S)
# The link attacks: the remote side killed early (while the operator holds still, before the tracking
# is judged) and a new one replayed into as the operator reconnects; then each phase this long.
LINK_ATTACK_PHASE_S = 2.5
QUICK_LINK_ATTACK_PHASE_S = 0.5


@dataclass(frozen=True, kw_only=True)
class FaultScenario:
    """One scenario: what it does to the demo, how long it runs, whether the operator acts in the fence."""

    name: str
    description: str
    duration_s: float
    link: LinkOptions = field(default_factory=LinkOptions)
    plan: FaultPlan = field(default_factory=FaultPlan)
    # tracking_rms_mm is reported where the robot is meant to follow the operator, who stays in the fence,
    # the whole run: not where a fault stops it or forged poses drive it (details give the figure anyway).
    tracking_judged: bool = True
    process_kill: str | None = None  # "operator" or "remote": the real-process demo, that side SIGKILLed
    # On an unauthenticated link on purpose (the demo's is authenticated): what the safety layer does
    # with what reaches it when the link lets anything through.
    insecure: bool = False
    quick: bool = False  # in the --quick set


def _link(seed: int, **impairment) -> LinkOptions:
    return LinkOptions(rtt_ms=BASE_RTT_MS, seed=seed, **impairment)


def fault_scenarios(seed: int = 0, *, quick: bool = False) -> list[FaultScenario]:
    """Return every scenario that runs today, seeded (the link's losses, the attacker's path, the world).

    quick: the faults hit at QUICK_FAULT_AT_S instead of FAULT_AT_S, so that the runs are short.
    """
    fault_at_s = QUICK_FAULT_AT_S if quick else FAULT_AT_S
    fault_end_s = fault_at_s + AFTER_FAULT_S
    cut = (fault_at_s, fault_at_s + 2.0)
    scenarios = [
        FaultScenario(
            name=f"loss_{round(100 * loss)}",
            description=f"{100 * loss:g} % random loss each way, 20 ms round trip",
            duration_s=LINK_RUN_S,
            link=_link(seed, loss=loss),
        )
        for loss in (0.0, 0.1, 0.2, 0.3)
    ]
    scenarios += [
        FaultScenario(
            name="bursts",
            description="Gilbert–Elliott bursts: 3 % chance to enter, bursts of 5 packets on average",
            duration_s=LINK_RUN_S,
            link=_link(seed, burst_p_good_to_bad=0.03, burst_p_bad_to_good=0.2),
        ),
        FaultScenario(
            name="reordering",
            description="20 % of packets held back 15 ms (1.5 pose periods), so later ones overtake them",
            duration_s=LINK_RUN_S,
            link=_link(seed, reorder=0.2, reorder_extra_delay_ms=15.0),
        ),
        FaultScenario(
            name="duplication",
            description="20 % of packets delivered twice",
            duration_s=LINK_RUN_S,
            link=_link(seed, duplicate=0.2),
        ),
        FaultScenario(
            name="link_cut_2s",
            description=f"the link cut both ways from {cut[0]:g} s to {cut[1]:g} s",
            duration_s=cut[1] + 0.6,
            link=_link(seed, outages_s=(cut,)),
            plan=FaultPlan(link_cuts_s=(cut,)),
            tracking_judged=False,  # the robot holds while DT1 goes on: resumed_after_link_return_ms
            quick=True,
        ),
        FaultScenario(
            name="remote_restart",
            description=f"the remote side killed at {fault_at_s:g} s, a new one on the same robot "
            "0.5 s later",
            duration_s=fault_at_s + 2.5,
            link=_link(seed),
            plan=FaultPlan(remote_down_s=fault_at_s, remote_restart_after_s=0.5),
            tracking_judged=False,
        ),
        FaultScenario(
            name="adversarial_poses",
            description="the safety layer, on an unauthenticated link on purpose (authenticated, these "
            "poses never reach it: link_attacks): 10 forged PoseFrames per servo tick for 20 s (10⁵) from "
            "another socket, at up to 10 m/s: creeping out, outside, along and across the fence; a remote "
            "that raised is restarted 0.5 s later",
            duration_s=22.5,
            link=_link(seed),
            plan=FaultPlan(
                forged=ForgedPoses(start_s=2.0, end_s=22.0, per_tick=10, seed=seed),
                restart_after_error_s=0.5,
            ),
            tracking_judged=False,
            insecure=True,
        ),
        link_attacks_scenario(seed, quick=quick),
        FaultScenario(
            name="rmpflow_nan",
            description=f"RMPflow returns a NaN joint target once at {fault_at_s:g} s",
            duration_s=fault_end_s,
            link=_link(seed),
            plan=FaultPlan(rmp_fault=(fault_at_s, "nan")),
            tracking_judged=False,
            quick=True,
        ),
        FaultScenario(
            name="rmpflow_exception",
            description=f"RMPflow's step raises FloatingPointError once at {fault_at_s:g} s",
            duration_s=fault_end_s,
            link=_link(seed),
            plan=FaultPlan(rmp_fault=(fault_at_s, "raise")),
            tracking_judged=False,
        ),
        FaultScenario(
            name="driver_fault",
            description=f"the driver's servo raises DeviceError from {fault_at_s:g} s on",
            duration_s=fault_end_s,
            link=_link(seed),
            plan=FaultPlan(driver_fault_s=fault_at_s),
            tracking_judged=False,
        ),
        FaultScenario(
            name="deadman_release",
            description=f"the operator lets go of the deadman from {fault_at_s:g} s for 1 s, then holds it "
            "again",
            duration_s=fault_at_s + 2.5,
            link=_link(seed),
            plan=FaultPlan(deadman_released_s=((fault_at_s, fault_at_s + 1.0),)),
            tracking_judged=False,  # the robot holds while DT1 goes on
        ),
        FaultScenario(
            name="operator_sigkill",
            description=f"real processes: the operator side SIGKILLed {fault_at_s:g} s into its run; the "
            "remote's watchdog must hold the robot",
            duration_s=fault_at_s,
            process_kill="operator",
            tracking_judged=False,
        ),
    ]
    if robot_process_available():
        scenarios.append(
            FaultScenario(
                name="remote_sigkill",
                description="real processes, the robot in its own: the remote side SIGKILLed "
                f"{fault_at_s:g} s into the operator's run; the robot controller's watchdog must stop it",
                duration_s=fault_at_s,
                process_kill="remote",
                tracking_judged=False,
            )
        )
    return scenarios


def link_attacks_scenario(seed: int = 0, *, quick: bool = False) -> FaultScenario:
    """The on-path attacker on the authenticated link (experiments/link_attacks.py), tracking judged.

    The remote side is killed while the operator still holds its pen up and a new one started 0.1 s
    later, into which the capture of the first session is replayed while the operator reconnects (its
    secure layer starts a new handshake after 1 s without an authenticated datagram); then the forged,
    replayed, hijack and malformed phases, while the operator draws. quick: the same in 3.6 s.
    """
    phase_s = QUICK_LINK_ATTACK_PHASE_S if quick else LINK_ATTACK_PHASE_S
    down_s = 0.3 if quick else 0.5
    phases_from_s = 1.6 if quick else 2.0
    attacks = LinkAttacks(remote_down_s=down_s, phases_from_s=phases_from_s, phase_s=phase_s, seed=seed)
    return FaultScenario(
        name="link_attacks",
        description=f"an on-path attacker on the authenticated link, at both ends: a capture of the "
        f"session replayed into a new remote (killed at {down_s:g} s) as the operator reconnects, then "
        f"forged, replayed, hijacking and malformed datagrams, {phase_s:g} s each, "
        f"{attacks.to_remote_per_tick + attacks.to_operator_per_tick} per servo tick",
        duration_s=attacks.end_s,
        link=_link(seed),
        plan=FaultPlan(
            remote_down_s=attacks.remote_down_s,
            remote_restart_after_s=attacks.restart_after_s,
            link_attacks=attacks,
        ),
    )


def pending_scenarios() -> dict[str, str]:
    """Return the scenarios that cannot run yet, by name, with what they wait for."""
    pending = {}
    if not robot_process_available():
        pending["remote_sigkill"] = (
            "pending: the simulated robot in its own process (robot/sim_process.py, with the controller's "
            "watchdog) has not landed; today the robot lives in the remote's process and dies with it"
        )
    return pending
