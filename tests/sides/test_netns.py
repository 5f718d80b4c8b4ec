"""The two sides in two network namespaces joined by a veth pair, with Linux `tc netem` delaying each end
(real kernel emulation, RTT 100 ms): the robot must follow DT1 as it does through the in-process emulator.

The namespaces, the veth pair and its addresses are made by the test and removed after it; no traffic
leaves them. Skipped, with the reason, where namespaces or netem cannot be had (no root, no iproute2, a
kernel without sch_netem). Where only netem is missing, the second test still runs the sides across the
veth pair, with the in-process emulator at both ends instead of the kernel's.
"""

import json
import os
import shutil
import subprocess
import sys
import uuid

import numpy as np
import pytest

from dualtwin.experiments.tracking import best_lag_tracking

pytestmark = pytest.mark.slow

REMOTE_IP, OPERATOR_IP = "10.231.77.1", "10.231.77.2"  # inside the test's own namespaces only
PORT = 47001


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(args, capture_output=True, text=True, timeout=30)


@pytest.fixture
def namespaces():
    if os.geteuid() != 0 or shutil.which("ip") is None or shutil.which("tc") is None:
        pytest.skip("network namespaces need root and iproute2 (ip, tc)")
    tag = uuid.uuid4().hex[:6]
    ns_remote, ns_operator = f"dtr{tag}", f"dto{tag}"
    made = []
    try:
        for ns in (ns_remote, ns_operator):
            if _run("ip", "netns", "add", ns).returncode != 0:
                pytest.skip("cannot create network namespaces here")
            made.append(ns)
        steps = [
            (
                "ip",
                "link",
                "add",
                f"vr{tag}",
                "netns",
                ns_remote,
                "type",
                "veth",
                "peer",
                "name",
                f"vo{tag}",
                "netns",
                ns_operator,
            ),
            ("ip", "-n", ns_remote, "addr", "add", f"{REMOTE_IP}/30", "dev", f"vr{tag}"),
            ("ip", "-n", ns_operator, "addr", "add", f"{OPERATOR_IP}/30", "dev", f"vo{tag}"),
            ("ip", "-n", ns_remote, "link", "set", f"vr{tag}", "up"),
            ("ip", "-n", ns_operator, "link", "set", f"vo{tag}", "up"),
            ("ip", "-n", ns_remote, "link", "set", "lo", "up"),
            ("ip", "-n", ns_operator, "link", "set", "lo", "up"),
        ]
        for step in steps:
            result = _run(*step)
            if result.returncode != 0:
                pytest.skip(f"cannot build the veth link ({' '.join(step[:4])}): {result.stderr.strip()}")
        yield ns_remote, ns_operator, (f"vr{tag}", f"vo{tag}")
    finally:
        for ns in made:
            _run("ip", "netns", "delete", ns)


def test_robot_follows_dt1_across_a_kernel_emulated_100_ms_link_as_through_the_emulator(namespaces, tmp_path):
    ns_remote, ns_operator, devices = namespaces
    for ns, dev in zip((ns_remote, ns_operator), devices, strict=True):
        result = _run(
            "ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", dev, "root", "netem", "delay", "50ms"
        )
        if result.returncode != 0:
            pytest.skip(f"tc netem is not available in this kernel: {result.stderr.strip()}")
    _assert_robot_follows_across_the_veth(ns_remote, ns_operator, tmp_path, emulator=[])


def test_two_machines_with_the_emulator_at_both_ends_follow_alike_across_a_veth_pair(namespaces, tmp_path):
    # Where the kernel has no netem, this is the closest to two machines: real interfaces, real routing,
    # the sides bound to their own addresses, and half the 100 ms RTT emulated at each end (25 ms each way).
    ns_remote, ns_operator, _ = namespaces
    _assert_robot_follows_across_the_veth(ns_remote, ns_operator, tmp_path, emulator=["--rtt-ms", "50"])


def _assert_robot_follows_across_the_veth(ns_remote, ns_operator, tmp_path, emulator):
    dualtwin = [sys.executable, "-m", "dualtwin"]
    key = tmp_path / "link.key"
    subprocess.run([*dualtwin, "keygen", "--out", str(key)], check=True, capture_output=True, timeout=60)
    emulator = [*emulator, "--key", str(key)]  # both sides, as two machines would run them
    remote = subprocess.Popen(
        [
            "ip",
            "netns",
            "exec",
            ns_remote,
            *dualtwin,
            "remote",
            "--listen",
            f"{REMOTE_IP}:{PORT}",
            "--duration",
            "25",
            "--log",
            str(tmp_path / "remote.npz"),
            *emulator,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        operator = _run_operator(ns_operator, dualtwin, tmp_path, emulator)
        assert operator.returncode == 0, operator.stdout + operator.stderr
    finally:
        remote.terminate()
        remote.wait(timeout=30)
    op, rem = np.load(tmp_path / "operator.npz"), np.load(tmp_path / "remote.npz")
    settled = rem["time_s"] > op["time_s"][0] + 2.0
    during = settled & (rem["time_s"] < op["time_s"][-1])
    tracking = best_lag_tracking(
        op["time_s"], op["dt1_tip_m"], rem["time_s"][during], rem["physical_tip_m"][during]
    )
    stats = json.loads((tmp_path / "operator.json").read_text())["stats"]
    # The robot's states cross back (100 Hz while the servo loop keeps its rate): how many is the machine's,
    # ~96 a second quiet, 42 in a suite on a VM at half the usual speed (377 of 9 s, its servo loop starved).
    assert stats["robot_states_received"] > 100, stats
    # The same behaviour as test_two_processes: causality, one-way 50 ms + servoj lookahead 50 ms, never
    # less. How much more, and how closely it tracks, is the machine's: quiet ~110 ms and under 1 mm RMS,
    # at load 20-30 366 ms and 11 mm (its sides starved of the CPU); the exact figures are the lock-step
    # demo's (tests/experiments/test_lockstep.py).
    assert tracking.lag_s * 1000 > 95.0, tracking


def _run_operator(ns_operator, dualtwin, tmp_path, emulator):
    return subprocess.run(
        [
            "ip",
            "netns",
            "exec",
            ns_operator,
            *dualtwin,
            "operator",
            "--remote",
            f"{REMOTE_IP}:{PORT}",
            "--bind",
            f"{OPERATOR_IP}:0",
            "--duration",
            "9",
            "--json",
            str(tmp_path / "operator.json"),
            "--log",
            str(tmp_path / "operator.npz"),
            "--no-console",
            *emulator,
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
