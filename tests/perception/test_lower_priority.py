"""The perception process's priority: a bounded share below the servo loop (a nice level), never
SCHED_IDLE unless asked, since SCHED_IDLE gets no CPU at all while two busy processes want the cores."""

import multiprocessing
import os

import pytest

from dualtwin.perception.live_loop import PerceptionOptions, lower_priority


def _lower_and_report(niceness: int, idle: bool, out) -> None:
    before = os.getpriority(os.PRIO_PROCESS, 0)
    applied = lower_priority(niceness, idle, cpu_weight=None)
    out.put((before, applied, os.getpriority(os.PRIO_PROCESS, 0), os.sched_getscheduler(0)))


def _in_a_child(niceness: int, idle: bool):
    context = multiprocessing.get_context("spawn")  # a nice value cannot be lowered again: not here
    out = context.Queue()
    child = context.Process(target=_lower_and_report, args=(niceness, idle, out))
    child.start()
    try:
        return out.get(timeout=60)
    finally:
        # Killed, not awaited: a SCHED_IDLE child gets next to no CPU beside two busy processes, and its
        # interpreter's exit took ~60 s there (the test 72 s beside two `yes`, 11.5 s killed).
        child.kill()
        child.join(timeout=10)


@pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="scheduling policies need Linux")
def test_perception_runs_niced_under_the_normal_policy_by_default():
    options = PerceptionOptions()
    assert not options.sched_idle
    before, applied, after, policy = _in_a_child(options.niceness, options.sched_idle)
    assert after == min(19, before + options.niceness) > before
    assert applied == f"nice {after}"
    assert policy == os.SCHED_OTHER  # a share that never reaches zero, unlike SCHED_IDLE


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="SCHED_IDLE is Linux's")
def test_sched_idle_only_on_request():
    _, applied, _, policy = _in_a_child(10, True)
    assert applied == "SCHED_IDLE" and policy == os.SCHED_IDLE
    _, applied, _, _ = _in_a_child(0, False)
    assert applied == "unchanged"
