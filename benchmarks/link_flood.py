"""Flood benchmark: garbage at 50,000 datagrams/s into a running remote side while a real operator drives.

The demo's two side processes (experiments/demo.py's, pinned a core each where there are two), the
scripted operator tracing the spiral, and a third process, the flooder, that sends garbage datagrams to
the remote's UDP socket on loopback at --rate-hz for --duration s, from its own socket. It starts once
the operator has driven for --warmup-s and stops --tail-s before the operator ends. The flooder's
datagrams are random bytes of random length and forged frames: real frames of the link's layout sealed
with a key the remote does not have (secure runs), or plain frames cut short (insecure runs), so that a
receiver has to look at each one.

Reported, beside the goals: servo missed ticks (the remote's own count, from the first pose on), what the
flooder sent and at what rate it managed, what the remote counted as rejected, the kernel's UDP receive
buffer drops on this machine while it ran, the real operator's pose frames sent and applied, tracking of
the robot's true pen tip against DT1, the holds and their reasons, and how far the robot moved while held
(after a settle time): the robot must either hold or follow the real operator, never move otherwise.
With --baseline the same run without the flood comes first, for comparison.

The flooder shares the two cores with the sides: what it costs them is part of what is measured (on two
machines it would cost the remote only the receiving). `--probe-s` first measures how many datagrams per
second this machine can send into a socket that nobody reads (the flooder's ceiling here).

Run: .venv/bin/python benchmarks/link_flood.py [--duration 30] [--insecure | --key FILE] [--json PATH]
     →   benchmarks/results/link_flood.json (and PATH with --json)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing
import os
import queue as queue_module
import random
import signal
import socket
import struct
import sys
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, os.path.dirname(__file__))
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from _common import print_table, write_results  # noqa: E402
from dualtwin.errors import DualTwinError  # noqa: E402
from dualtwin.experiments.demo import (  # noqa: E402
    START_TIMEOUT_S,
    DemoConfig,
    _operator_process,
    _remote_process,
    child_failed,
)
from dualtwin.experiments.demo_summary import summarise  # noqa: E402
from dualtwin.link.messages import PoseFrame, encode  # noqa: E402
from dualtwin.runtime.affinity import plan_side_cores, usable_cores  # noqa: E402
from dualtwin.runtime.children import logged_target  # noqa: E402
from dualtwin.runtime.clock import REAL_CLOCK  # noqa: E402
from dualtwin.runtime.logs import LogSettings, configure_logging  # noqa: E402

CORPUS_SIZE = 4096  # distinct garbage datagrams the flooder cycles through
MAX_BURST = 256  # datagrams sent back to back before the flooder looks at the clock again
HOLD_SETTLE_S = 0.2  # a held robot comes to rest through its servoj smoothing within this
REPORT_TIMEOUT_S = 60.0
GOAL_MISSED_RATIO = 0.01


@dataclass(frozen=True, kw_only=True)
class FloodConfig:
    """What the flooder sends, how fast, and from when to when (seconds after it is told to start)."""

    rate_hz: float = 50_000.0
    duration_s: float = 30.0
    seed: int = 0
    secure: bool = False  # the remote speaks the secure link: forge frames of its layout

    def __post_init__(self) -> None:
        if not 0 < self.rate_hz <= 10_000_000:
            raise ValueError(f"rate_hz must be in (0, 1e7], got {self.rate_hz}")
        if not 0 < self.duration_s <= 3600:
            raise ValueError(f"duration_s must be in (0, 3600], got {self.duration_s}")


@dataclass(kw_only=True)
class FloodResult:
    """What the flooder did."""

    datagrams_sent: int
    bytes_sent: int
    seconds: float
    send_errors: int
    corpus: dict  # kind → how many of the corpus's datagrams are of that kind

    @property
    def rate_hz(self) -> float:
        """Datagrams per second it achieved."""
        return self.datagrams_sent / self.seconds if self.seconds > 0 else 0.0


def _forged_secure_frames(rng: random.Random, count: int) -> list[bytes]:
    """Return sealed datagrams of the secure link's own layout, made under a key the remote does not have.

    A SecureTransport pair in memory, with a fresh key, runs a handshake and seals pose frames: what
    travels between them has every field a real datagram has, only the key (and so every tag) is wrong.
    """
    from dualtwin.link.keys import generate_key
    from dualtwin.link.netem import loopback_pair
    from dualtwin.link.secure import LinkRole, SecureTransport

    key = generate_key()
    a, b = loopback_pair(max_queued=count + 64)
    captured: list[bytes] = []

    class Tap:
        """Records what the initiator's endpoint sends (the handshake and the sealed frames)."""

        def __init__(self, inner) -> None:
            self.inner = inner

        def send_to(self, data: bytes, address: tuple) -> None:
            captured.append(bytes(data))
            self.inner.send_to(data, address)

        def recv_from(self, timeout_s: float | None):
            return self.inner.recv_from(timeout_s)

        def close(self) -> None:
            self.inner.close()

    initiator = SecureTransport(Tap(a), key, LinkRole.INITIATOR, peer=b.address)
    responder = SecureTransport(b, key, LinkRole.RESPONDER)
    frame = PoseFrame(position_m=(0.3, 0.0, 0.2), deadman_held=True)
    for _ in range(200):
        initiator.send(encode(frame))
        responder.recv(0.0)
        initiator.recv(0.0)
        if initiator.connected:
            break
    for seq in range(count):
        initiator.send(encode(dataclasses.replace(frame, seq=seq, send_time_us=rng.getrandbits(40))))
    initiator.close()
    responder.close()
    return captured[-count:]


def _make_corpus(config: FloodConfig) -> tuple[list[bytes], dict]:
    """Return the flooder's garbage datagrams (seeded) and how many there are of each kind."""
    rng = random.Random(config.seed)
    random_count = CORPUS_SIZE // 2
    corpus = [rng.randbytes(rng.randint(1, 96)) for _ in range(random_count)]
    kinds = {"random": random_count}
    rest = CORPUS_SIZE - random_count
    if config.secure:
        forged = _forged_secure_frames(rng, rest)
        kinds["forged_foreign_key"] = len(forged)
    else:
        # A plain pose frame cut short: it passes the version and type checks, so it is decoded far.
        whole = encode(PoseFrame(position_m=(0.3, 0.0, 0.2), deadman_held=True))
        forged = []
        for _ in range(rest):
            frame = bytearray(whole)
            struct.pack_into("<I", frame, 2, rng.getrandbits(32))
            forged.append(bytes(frame[: rng.randint(1, len(whole) - 1)]))
        kinds["plain_pose_truncated"] = len(forged)
    corpus.extend(forged)
    rng.shuffle(corpus)
    return corpus, kinds


def _flood(address: tuple[str, int], config: FloodConfig, start, stop, out) -> None:
    """The flooder's process: wait for start, send garbage to address at config.rate_hz until stop."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        corpus, kinds = _make_corpus(config)
        out.put(("flooder_ready", None))
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        start.wait()
        sent = sent_bytes = errors = 0
        n = len(corpus)
        t0 = REAL_CLOCK.now()
        end = t0 + config.duration_s
        while not stop.is_set():
            now = REAL_CLOCK.now()
            if now >= end:
                break
            burst = min(int((now - t0) * config.rate_hz) - sent, MAX_BURST)
            if burst <= 0:
                REAL_CLOCK.sleep(min(0.0005, end - now))
                continue
            for _ in range(burst):
                data = corpus[sent % n]
                try:
                    sock.sendto(data, address)
                except OSError:  # ENOBUFS under load: the datagram is lost, as on a real network
                    errors += 1
                sent += 1
                sent_bytes += len(data)
        seconds = REAL_CLOCK.now() - t0
        sock.close()
        out.put(
            (
                "flood",
                FloodResult(
                    datagrams_sent=sent,
                    bytes_sent=sent_bytes,
                    seconds=seconds,
                    send_errors=errors,
                    corpus=kinds,
                ),
            )
        )
    except BaseException as exc:
        from dualtwin.runtime.children import ChildFailure

        out.put(("error", ChildFailure.capture("flooder", exc)))


def probe_send_rate(seconds: float) -> float:
    """Return how many small datagrams per second one process sends here into a socket nobody reads."""
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    address = sink.getsockname()
    data = bytes(46)
    sent = 0
    t0 = REAL_CLOCK.now()
    while REAL_CLOCK.now() - t0 < seconds:
        for _ in range(1000):
            sock.sendto(data, address)
        sent += 1000
    rate = sent / (REAL_CLOCK.now() - t0)
    sock.close()
    sink.close()
    return rate


def udp_rcvbuf_errors() -> int | None:
    """Return the kernel's count of UDP datagrams dropped for a full receive buffer (all sockets)."""
    try:
        lines = [
            line.split()
            for line in Path("/proc/net/snmp").read_text().splitlines()
            if line.startswith("Udp:")
        ]
        header, values = lines[0], lines[1]
        return int(values[header.index("RcvbufErrors")])
    except (OSError, IndexError, ValueError):
        return None


def held_motion_mm(tick_time_s: np.ndarray, tip_m: np.ndarray, holding: np.ndarray) -> float:
    """Return the farthest the tip got from where it was HOLD_SETTLE_S into a hold, over all holds."""
    worst = 0.0
    n = min(len(tick_time_s), len(tip_m), len(holding))
    i = 0
    while i < n:
        if not holding[i]:
            i += 1
            continue
        j = i
        while j < n and holding[j]:
            j += 1
        settled = i + int(np.searchsorted(tick_time_s[i:j], tick_time_s[i] + HOLD_SETTLE_S))
        if settled < j:
            segment = tip_m[settled:j]
            worst = max(worst, float(np.max(np.linalg.norm(segment - segment[0], axis=1))))
        i = j
    return 1000 * worst


def rejected_counts(remote_json: dict) -> dict[str, int]:
    """Return every counter of the remote's report whose name says it dropped or rejected datagrams."""
    found: dict[str, int] = {}

    def walk(prefix: str, value) -> None:
        if isinstance(value, dict):
            for key, inner in value.items():
                walk(f"{prefix}{key}.", inner)
        elif isinstance(value, int) and not isinstance(value, bool):
            name = prefix[:-1]
            leaf = name.rsplit(".", 1)[-1]
            if leaf.startswith(("rejected", "dropped", "bad_datagrams", "handshakes_refused")) or (
                "rate_limited" in leaf
            ):
                found[name] = value

    walk("", remote_json)
    return found


def run_once(demo: DemoConfig, flood: FloodConfig | None, warmup_s: float, tail_s: float, progress) -> dict:
    """Run the two sides (and the flooder, unless flood is None); return the run's figures."""
    run_s = warmup_s + (flood.duration_s if flood is not None else 30.0) + tail_s
    cores = plan_side_cores(usable_cores()) if demo.pin_cores else None
    context = multiprocessing.get_context("spawn")
    out = context.Queue()
    stop_remote, stop_operator = context.Event(), context.Event()
    start_flood, stop_flood = context.Event(), context.Event()
    target, args = logged_target(
        _remote_process, demo, cores and cores.remote, run_s + 60.0, out, stop_remote
    )
    remote = context.Process(target=target, args=args, name="dualtwin-remote")
    operator = flooder = None
    results: dict = {}
    pinned: dict = {}
    remote.start()
    rcvbuf_before = rcvbuf_after = None
    try:
        start_deadline = REAL_CLOCK.now() + 2 * START_TIMEOUT_S  # the remote, then the operator, starts
        address = None
        running_since = None
        flood_started = False
        while "operator" not in results:
            now = REAL_CLOCK.now()
            if running_since is None and now > start_deadline:
                raise DualTwinError("the sides did not start in time")
            if running_since is not None and now > running_since + run_s + REPORT_TIMEOUT_S:
                raise DualTwinError("the operator side did not finish in time")
            if (
                flooder is not None
                and not flood_started
                and running_since is not None
                and REAL_CLOCK.now() >= running_since + warmup_s
                and "flooder_ready" in results
            ):
                rcvbuf_before = udp_rcvbuf_errors()
                start_flood.set()
                flood_started = True
                progress(f"flooding {address[0]}:{address[1]} at {flood.rate_hz:g} datagrams/s")
            try:
                kind, payload = out.get(timeout=0.05)
            except queue_module.Empty:
                continue
            if kind == "error":
                raise child_failed(payload)
            if kind == "ready":
                address = tuple(payload)
                target, args = logged_target(
                    _operator_process,
                    demo,
                    cores and cores.operator,
                    address,
                    run_s,
                    out,
                    stop_operator,
                    stop_remote,
                )
                operator = context.Process(target=target, args=args, name="dualtwin-operator")
                operator.start()
                if flood is not None:
                    flooder = context.Process(
                        target=_flood, args=(address, flood, start_flood, stop_flood, out), name="flooder"
                    )
                    flooder.start()
            elif kind == "progress":
                if running_since is None:
                    running_since = REAL_CLOCK.now()
                progress(payload)
            elif kind == "pinned":
                pinned[payload[0]] = payload[1]
            else:
                results[kind] = payload
                if kind == "flood":
                    rcvbuf_after = udp_rcvbuf_errors()
        stop_remote.set()
        stop_flood.set()
        report_deadline = REAL_CLOCK.now() + REPORT_TIMEOUT_S
        while "remote" not in results or (flooder is not None and "flood" not in results):
            if REAL_CLOCK.now() > report_deadline:
                raise DualTwinError("the remote side or the flooder did not report")
            try:
                kind, payload = out.get(timeout=0.1)
            except queue_module.Empty:
                continue
            if kind == "error":
                raise child_failed(payload)
            results[kind] = payload
            if kind == "flood" and rcvbuf_after is None:
                rcvbuf_after = udp_rcvbuf_errors()
    finally:
        stop_flood.set()
        start_flood.set()  # a flooder still waiting to start ends at once
        stop_operator.set()
        stop_remote.set()
        for process in (flooder, operator, remote):
            if process is not None and process.pid is not None:
                process.join(timeout=10.0)
                if process.is_alive():
                    process.terminate()
    op, rem = results["operator"], results["remote"]
    summary = summarise(demo, op, rem, pinned_cores=dict(sorted(pinned.items())) or None)
    remote_json = rem.to_json()
    figures = {
        "servo_missed_ratio": summary.servo_missed_ratio,
        "servo_teleop_ticks": summary.servo_teleop_ticks,
        "servo_rate_hz": summary.servo_rate_hz,
        "pose_frames_sent": summary.pose_frames_sent,
        "pose_frames_received": rem.stats.pose_frames_received,
        "pose_frames_applied": summary.pose_frames_applied,
        "robot_states_received_by_operator": op.stats.robot_states_received,
        "tracking_rms_mm": summary.tracking_rms_mm,
        "tracking_max_mm": summary.tracking_max_mm,
        "tracking_measured_rms_mm": summary.tracking_measured_rms_mm,
        "lag_ms": summary.lag_ms,
        "held_motion_max_mm": round(held_motion_mm(rem.tick_time_s, rem.measured_tip_m, rem.holding), 3),
        "watchdog_holds": summary.watchdog_holds,
        "deadman_holds": summary.deadman_holds,
        "safety_holds": rem.stats.safety_holds,
        "hold_reason_at_end": rem.stats.hold_reason,
        "hold_delays_ms": summary.hold_delays_ms,
        "fault": summary.fault,
        "remote_rejected": rejected_counts(remote_json),
        "remote_bytes_received": rem.stats.bytes_received,
        "pinned_cores": summary.pinned_cores,
        "not_computed": summary.not_computed,
    }
    if flood is not None:
        result: FloodResult = results["flood"]
        figures["flood"] = {
            "target_rate_hz": flood.rate_hz,
            "achieved_rate_hz": round(result.rate_hz, 1),
            "datagrams_sent": result.datagrams_sent,
            "bytes_sent": result.bytes_sent,
            "seconds": round(result.seconds, 3),
            "send_errors": result.send_errors,
            "corpus": result.corpus,
            "kernel_udp_rcvbuf_errors": (
                None if rcvbuf_before is None or rcvbuf_after is None else rcvbuf_after - rcvbuf_before
            ),
        }
    return figures


def verdict(flooded: dict, baseline: dict | None) -> dict:
    """Return the checks of the issue's goal on a flooded run: each a bool (None: not computable)."""
    tracking = flooded["tracking_max_mm"]
    limit = (
        None if baseline is None or baseline["tracking_max_mm"] is None else baseline["tracking_max_mm"] + 1.0
    )
    return {
        "servo_missed_below_1_percent": flooded["servo_missed_ratio"] < GOAL_MISSED_RATIO,
        "no_fault": not flooded["fault"],
        "held_still": flooded["held_motion_max_mm"] < 1.0,
        "tracked_operator": None if tracking is None else tracking < (limit if limit is not None else 5.0),
        "operator_frames_applied": flooded["pose_frames_applied"] > 0.5 * flooded["pose_frames_sent"],
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=30.0, help="seconds of flood (default 30)")
    parser.add_argument("--rate-hz", type=float, default=50_000.0, help="garbage datagrams per second")
    parser.add_argument("--warmup-s", type=float, default=4.0, help="operator driving before the flood")
    parser.add_argument("--tail-s", type=float, default=2.0, help="operator driving after the flood")
    parser.add_argument("--seed", type=int, default=0)
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--key", help="key file of a secure link (both sides use it)")
    mode.add_argument("--insecure", action="store_true", help="flood the unauthenticated link (default)")
    parser.add_argument("--baseline", action="store_true", help="first run the same without the flood")
    parser.add_argument("--probe-s", type=float, default=2.0, help="measure the send ceiling first (0: no)")
    parser.add_argument("--no-pin", action="store_true", help="do not pin the sides to a core each")
    parser.add_argument("--json", help="also write the results here")
    args = parser.parse_args(argv)
    configure_logging(LogSettings(level="warning"))
    secure = args.key is not None
    demo = secure_demo_config(args.key, args.warmup_s + args.duration + args.tail_s, not args.no_pin)
    flood = FloodConfig(rate_hz=args.rate_hz, duration_s=args.duration, seed=args.seed, secure=secure)
    results: dict = {
        "link": "secure" if secure else "insecure",
        "duration_s": args.duration,
        "warmup_s": args.warmup_s,
        "load_1min_before": round(os.getloadavg()[0], 2),
    }
    if args.probe_s > 0:
        results["probe_send_rate_hz"] = round(probe_send_rate(args.probe_s), 1)
    baseline = None
    if args.baseline:
        print("baseline: the same run without the flood")
        baseline = results["baseline"] = run_once(
            demo, None, args.warmup_s, args.duration + args.tail_s, lambda line: None
        )
    flooded = results["flooded"] = run_once(demo, flood, args.warmup_s, args.tail_s, lambda line: None)
    results["checks"] = verdict(flooded, baseline)
    f = flooded["flood"]
    rows = [
        ("flood achieved (datagrams/s)", f"{f['achieved_rate_hz']:g}", f"{args.rate_hz:g}"),
        ("flood datagrams sent", str(f["datagrams_sent"]), ""),
        ("kernel UDP rcvbuf drops", str(f["kernel_udp_rcvbuf_errors"]), ""),
        ("remote rejected (all counters)", str(sum(flooded["remote_rejected"].values())), ""),
        ("servo missed ratio", f"{flooded['servo_missed_ratio']:.5f}", "< 0.01"),
        (
            "operator pose frames sent/applied",
            f"{flooded['pose_frames_sent']}/{flooded['pose_frames_applied']}",
            "",
        ),
        ("tracking RMS / max (mm)", f"{flooded['tracking_rms_mm']} / {flooded['tracking_max_mm']}", ""),
        ("robot moved while held (mm)", f"{flooded['held_motion_max_mm']:g}", "< 1"),
        (
            "watchdog / deadman / safety holds",
            f"{flooded['watchdog_holds']} / {flooded['deadman_holds']} / {flooded['safety_holds']}",
            "",
        ),
        ("fault", str(flooded["fault"] or "none"), "none"),
    ]
    if "probe_send_rate_hz" in results:
        rows.insert(0, ("send ceiling, one process (datagrams/s)", f"{results['probe_send_rate_hz']:g}", ""))
    if baseline is not None:
        rows.append(
            (
                "baseline missed / tracking max (mm)",
                f"{baseline['servo_missed_ratio']:.5f} / {baseline['tracking_max_mm']}",
                "",
            )
        )
    print_table(f"Link flood, {results['link']} link, {args.duration:g} s at {args.rate_hz:g}/s", rows)
    for name, value in results["flooded"]["remote_rejected"].items():
        print(f"  remote {name}: {value}")
    print("checks:", json.dumps(results["checks"]))
    path = write_results("link_flood" if secure else "link_flood_insecure", results)
    print(f"wrote {path}")
    if args.json:
        with open(args.json, "w") as out:
            json.dump(results, out, indent=2)


def secure_demo_config(key_file: str | None, run_s: float, pin_cores: bool) -> DemoConfig:
    """Return the demo config of the run: the secure link with key_file, or the insecure one (None)."""
    speed_m_s = 0.02 if run_s <= 18 else max(0.001, round(0.02 * 17.0 / run_s, 4))  # the spiral lasts the run
    if key_file is None:
        return DemoConfig(speed_m_s=speed_m_s, pin_cores=pin_cores)
    fields = {f.name for f in dataclasses.fields(DemoConfig)}
    if "key_file" not in fields:
        raise SystemExit(
            "this build's demo has no secure link yet (DemoConfig has no key_file): run with --insecure"
        )
    return DemoConfig(speed_m_s=speed_m_s, pin_cores=pin_cores, key_file=key_file)  # type: ignore[call-arg]


if __name__ == "__main__":
    main()
