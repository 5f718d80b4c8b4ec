"""die_with_parent: a worker ends when the process that started it is killed, and the experiment pool's
workers ask for it."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from dualtwin.runtime.parent_death import parent_death_signal

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl is Linux's")

PARENT = textwrap.dedent(
    """
    import multiprocessing, os, sys, time
    from dualtwin.runtime.parent_death import die_with_parent

    def child(parent_pid, ask):
        if ask:
            die_with_parent(parent_pid)
        print("ready", flush=True)
        time.sleep(120)

    if __name__ == "__main__":
        process = multiprocessing.get_context("spawn").Process(
            target=child, args=(os.getpid(), sys.argv[1] == "ask")
        )
        process.start()
        print(process.pid, flush=True)
        time.sleep(120)
    """
)


def gone(pid: int) -> bool:
    """True once pid has ended (gone, or a zombie nobody has reaped yet)."""
    try:
        with open(f"/proc/{pid}/status") as status:
            return any(line.startswith("State:") and "Z" in line.split()[1] for line in status)
    except FileNotFoundError:
        return True


def child_after_parent_is_killed(tmp_path, mode: str, wait_s: float) -> bool:
    """Start the parent script, SIGKILL it once its child is ready; return whether the child ended."""
    script = tmp_path / "parent.py"
    script.write_text(PARENT)
    parent = subprocess.Popen(
        [sys.executable, str(script), mode], stdout=subprocess.PIPE, text=True, cwd=tmp_path
    )
    child = None
    try:
        child = int(parent.stdout.readline())
        assert parent.stdout.readline().strip() == "ready"
        parent.kill()
        parent.wait(timeout=30)
        for _ in range(int(wait_s / 0.05)):
            if gone(child):
                return True
            time.sleep(0.05)
        return False
    finally:
        parent.kill()
        if child is not None and not gone(child):
            os.kill(child, signal.SIGKILL)


def test_a_child_that_asked_ends_when_its_parent_is_killed(tmp_path):
    assert child_after_parent_is_killed(tmp_path, "ask", wait_s=10.0)


def test_a_child_that_did_not_ask_outlives_its_killed_parent(tmp_path):
    # the failure the request prevents: pool workers computing on for a parent that is gone
    assert not child_after_parent_is_killed(tmp_path, "no", wait_s=1.0)


def test_the_experiment_pool_workers_ask_for_it():
    from dualtwin.experiments import operator_run

    try:
        assert operator_run._pool(1).submit(parent_death_signal).result(timeout=120) == signal.SIGTERM
    finally:
        operator_run.shutdown_pool()
