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

Run: .venv/bin/python benchmarks/link_flood.py [--duration 30] [--insecure | --secure | --key FILE]
     [--spoof-share 0.5] [--baseline] [--json PATH]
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
PATH_WINDOW_S = 3.0  # the robot is on the operator's path if DT1's tip passed near it this recently
SETTLE_S = 2.0  # the robot is led onto the operator's first pose meanwhile
RESUME_SETTLE_S = 1.0  # and catches up with DT1 within this of a resume (the operator's twin glides back)
REPORT_TIMEOUT_S = 60.0
GOAL_MISSED_RATIO = 0.01


@dataclass(frozen=True, kw_only=True)
class FloodConfig:
    """What the flooder sends, how fast, and from when to when (seconds after it is told to start)."""

    rate_hz: float = 50_000.0
    duration_s: float = 30.0
    seed: int = 0
    secure: bool = False  # the remote speaks the secure link: forge frames of its layout
    spoof_share: float = 0.0  # this share of the datagrams claims the operator's address (a raw socket)
    nice: int = 0  # the flooder's nice level: above 0 it yields the cores to the sides (another host's CPU)
    core: int | None = None  # pin the flooder to this core (None: the OS places it)

    def __post_init__(self) -> None:
        if not 0 < self.rate_hz <= 10_000_000:
            raise ValueError(f"rate_hz must be in (0, 1e7], got {self.rate_hz}")
        if not 0 < self.duration_s <= 3600:
            raise ValueError(f"duration_s must be in (0, 3600], got {self.duration_s}")
        if not 0 <= self.spoof_share <= 1:
            raise ValueError(f"spoof_share must be in [0, 1], got {self.spoof_share}")
        if not 0 <= self.nice <= 19:
            raise ValueError(f"nice must be in 0..19, got {self.nice}")


@dataclass(kw_only=True)
class FloodResult:
    """What the flooder did."""

    datagrams_sent: int
    bytes_sent: int
    seconds: float
    send_errors: int
    corpus: dict  # kind → how many of the corpus's datagrams are of that kind
    spoofed_sent: int = 0  # of datagrams_sent, those sent from the operator's address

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


def _spoofed_packet(payload: bytes, source: tuple[str, int], destination: tuple[str, int]) -> bytes:
    """Return an IPv4 + UDP packet of payload from source to destination, for a raw socket.

    The kernel fills in the IP checksum, total length and id (raw(7)); a UDP checksum of 0 means none.
    """
    udp = struct.pack("!HHHH", source[1], destination[1], 8 + len(payload), 0) + payload
    ip = struct.pack(
        "!BBHHHBBH4s4s",
        0x45,
        0,
        20 + len(udp),
        0,
        0,
        64,
        socket.IPPROTO_UDP,
        0,
        socket.inet_aton(source[0]),
        socket.inet_aton(destination[0]),
    )
    return ip + udp


def _flood(address: tuple[str, int], config: FloodConfig, start, stop, operator_port, out) -> None:
    """The flooder's process: wait for start, send garbage to address at config.rate_hz until stop.

    With a spoof share, that share of the corpus goes through a raw socket (root only) with the
    operator's address (127.0.0.1 and operator_port's value) as its source.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        if config.nice:
            os.nice(config.nice)
        if config.core is not None:
            os.sched_setaffinity(0, {config.core})
        corpus, kinds = _make_corpus(config)
        out.put(("flooder_ready", None))
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        raw = (
            socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_RAW) if config.spoof_share else None
        )
        start.wait()
        # (datagram, raw packet or None) per corpus entry: the spoofed ones are built once, here.
        rng = random.Random(config.seed + 1)
        source = ("127.0.0.1", operator_port.value)
        plan = [
            (
                data,
                _spoofed_packet(data, source, address)
                if raw is not None and source[1] and rng.random() < config.spoof_share
                else None,
            )
            for data in corpus
        ]
        sent = sent_bytes = errors = spoofed = 0
        n = len(plan)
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
                data, packet = plan[sent % n]
                try:
                    if packet is None:
                        sock.sendto(data, address)
                    else:
                        raw.sendto(packet, (address[0], 0))  # type: ignore[union-attr]
                        spoofed += 1
                except OSError:  # ENOBUFS under load: the datagram is lost, as on a real network
                    errors += 1
                sent += 1
                sent_bytes += len(data)
        seconds = REAL_CLOCK.now() - t0
        sock.close()
        if raw is not None:
            raw.close()
        result = FloodResult(
            datagrams_sent=sent,
            bytes_sent=sent_bytes,
            seconds=seconds,
            send_errors=errors,
            corpus=kinds,
            spoofed_sent=spoofed,
        )
        out.put(("flood", result))
    except BaseException as exc:
        from dualtwin.runtime.children import ChildFailure

        out.put(("error", ChildFailure.capture("flooder", exc)))


def _wrap_open_transport(key, role_name: str, out):
    """Wrap runner.open_transport so that the side's link is a SecureTransport under key (None: as it
    is), and the operator side tells the parent its address (what a spoofing flooder claims to be).

    For a build whose sides do not take a key yet: the side's own UDP socket (or emulator) is the
    SecureTransport's endpoint, the operator initiating to the remote's address; a link the sides made
    secure themselves is left alone. The transports are kept, so that their counters can be sent to the
    parent once the side has reported.
    """
    from dualtwin.link.secure import LinkRole, SecureTransport
    from dualtwin.sides import runner

    original = runner.open_transport
    opened: list = []

    def open_transport(udp, *args, **kwargs):
        inner = original(udp, *args, **kwargs)
        if key is None or isinstance(inner, SecureTransport):
            transport = inner
        elif role_name == "operator":
            peer = (udp.remote_host, udp.remote_port)
            transport = SecureTransport(inner, key, LinkRole.INITIATOR, peer=peer)
        else:
            transport = SecureTransport(inner, key, LinkRole.RESPONDER)
        if isinstance(transport, SecureTransport):
            opened.append(transport)
        if role_name == "operator":
            out.put(("operator_address", tuple(transport.local_address)))
        return transport

    runner.open_transport = open_transport
    return opened


def _side(role_name: str, key, side_process, *args) -> None:
    """Run demo.py's side process (side_process, args), over the secure link under key unless it is
    None; then send the secure transport's counters."""
    out = args[-3] if role_name == "operator" else args[-2]
    opened = _wrap_open_transport(key, role_name, out)
    side_process(*args)
    if opened:
        out.put((f"{role_name}_secure", dataclasses.asdict(opened[-1].counters)))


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


def following_error_mm(op, rem, lag_ms: float | None) -> tuple[float | None, int]:
    """Return the largest distance (mm) of the robot's measured-joint tip from DT1's tip (at rest, lag_ms
    earlier) over the ticks it followed, RESUME_SETTLE_S past the start and past each hold; and how many
    ticks that was. None when no tick qualifies. The robot moved only to track the operator when this is
    small and it held still while held."""
    times, tips, holding = rem.tick_time_s, rem.measured_tip_m, rem.holding
    n = min(len(times), len(tips), len(holding))
    if n == 0 or len(op.time_s) < 2 or len(op.dt1_rest_tip_m) != len(op.time_s):
        return None, 0
    lag_s = (lag_ms or 0.0) / 1000
    last_held_s = times[0]  # the run's start counts as a hold: the robot is led onto the first pose
    worst, count = 0.0, 0
    for i in range(n):
        if holding[i]:
            last_held_s = times[i]
            continue
        t = times[i] - lag_s
        if times[i] - last_held_s < RESUME_SETTLE_S or not op.time_s[0] <= t <= op.time_s[-1]:
            continue
        dt1 = [np.interp(t, op.time_s, op.dt1_rest_tip_m[:, k]) for k in range(3)]
        worst = max(worst, float(np.linalg.norm(tips[i] - dt1)))
        count += 1
    return (round(1000 * worst, 3) if count else None), count


def off_path_mm(op, rem, window_s: float = PATH_WINDOW_S) -> float | None:
    """Return the farthest (mm) the robot's measured-joint tip got from the path DT1's tip (at rest)
    drew in the window_s before each tick it followed (every 5th tick looked at), whatever its lag: the
    robot stayed on the real operator's path, however late, when this is small. None: no such tick."""
    times, tips, holding = rem.tick_time_s, rem.measured_tip_m, rem.holding
    n = min(len(times), len(tips), len(holding))
    if n == 0 or len(op.time_s) < 2 or len(op.dt1_rest_tip_m) != len(op.time_s):
        return None
    worst, seen = 0.0, False
    for i in range(0, n, 5):
        if holding[i] or times[i] - times[0] < SETTLE_S:
            continue
        lo, hi = np.searchsorted(op.time_s, (times[i] - window_s, times[i] + 0.05))
        if hi <= lo:
            continue
        distance = float(np.min(np.linalg.norm(op.dt1_rest_tip_m[lo:hi] - tips[i], axis=1)))
        worst, seen = max(worst, distance), True
    return round(1000 * worst, 3) if seen else None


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


def run_once(
    demo: DemoConfig,
    flood: FloodConfig | None,
    warmup_s: float,
    tail_s: float,
    progress,
    secure: bool = False,
    wrap_key=None,
) -> dict:
    """Run the two sides (and the flooder, unless flood is None); return the run's figures.

    `secure`: the link is the secure one, made by the sides from the demo config, or, for a build whose
    sides take no key, by wrapping their transports under wrap_key."""
    run_s = warmup_s + (flood.duration_s if flood is not None else 0.0) + tail_s
    cores = plan_side_cores(usable_cores()) if demo.pin_cores else None
    context = multiprocessing.get_context("spawn")
    out = context.Queue()
    stop_remote, stop_operator = context.Event(), context.Event()
    start_flood, stop_flood = context.Event(), context.Event()
    remote_args = (demo, cores and cores.remote, run_s + 60.0, out, stop_remote)
    target, args = logged_target(_side, "remote", wrap_key, _remote_process, *remote_args)
    operator_port = context.Value("i", 0)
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
                operator_args = (
                    demo,
                    cores and cores.operator,
                    address,
                    run_s,
                    out,
                    stop_operator,
                    stop_remote,
                )
                target, args = logged_target(_side, "operator", wrap_key, _operator_process, *operator_args)
                operator = context.Process(target=target, args=args, name="dualtwin-operator")
                operator.start()
                if flood is not None:
                    flooder = context.Process(
                        target=_flood,
                        args=(address, flood, start_flood, stop_flood, operator_port, out),
                        name="flooder",
                    )
                    flooder.start()
            elif kind == "progress":
                if running_since is None:
                    running_since = REAL_CLOCK.now()
                progress(payload)
            elif kind == "pinned":
                pinned[payload[0]] = payload[1]
            elif kind == "operator_address":
                operator_port.value = payload[1]
            else:
                results[kind] = payload
                if kind == "flood":
                    rcvbuf_after = udp_rcvbuf_errors()
        stop_remote.set()
        stop_flood.set()
        report_deadline = REAL_CLOCK.now() + REPORT_TIMEOUT_S
        awaited = ["remote"] + (["flood"] if flooder is not None else [])
        awaited += ["remote_secure", "operator_secure"] if secure else []
        while any(kind not in results for kind in awaited):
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
    following = following_error_mm(op, rem, summary.lag_ms)
    remote_json = rem.to_json()
    listed = rejected_counts(remote_json)
    if secure and not any(name.endswith("rejected_auth") for name in listed):  # the report lacks them
        listed |= rejected_counts({"secure": results["remote_secure"]})
    if secure:
        counters = results["remote_secure"]
        rejected_total = sum(v for k, v in counters.items() if k.startswith("rejected_")) + sum(
            counters.get(k, 0)
            for k in ("handshakes_refused", "handshakes_rate_limited", "dropped_before_session")
        )
    else:
        rejected_total = rem.stats.bad_datagrams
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
        "following_error_max_mm": following[0],
        "following_ticks": following[1],
        "off_operator_path_max_mm": off_path_mm(op, rem),
        "held_ticks": int(np.count_nonzero(rem.holding)),
        "watchdog_holds": summary.watchdog_holds,
        "deadman_holds": summary.deadman_holds,
        "safety_holds": rem.stats.safety_holds,
        "hold_reason_at_end": rem.stats.hold_reason,
        "hold_delays_ms": summary.hold_delays_ms,
        "fault": summary.fault,
        "remote_rejected": listed,
        "remote_rejected_total": rejected_total,
        "remote_bytes_received": rem.stats.bytes_received,
        "remote_secure_counters": results.get("remote_secure"),
        "operator_secure_counters": results.get("operator_secure"),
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
            "spoofed_sent": result.spoofed_sent,
            "flooder_nice": flood.nice,
            "flooder_core": flood.core,
            "corpus": result.corpus,
            "kernel_udp_rcvbuf_errors": (
                None if rcvbuf_before is None or rcvbuf_after is None else rcvbuf_after - rcvbuf_before
            ),
        }
    return figures


def verdict(flooded: dict, baseline: dict | None) -> dict:
    """Return the checks of the issue's goal on a flooded run: each a bool (None: not computable).

    The robot either holds (still, after its servoj settles) or follows the real operator (its tip near
    DT1's, at the run's lag); following_error_max_mm's limit is the baseline's plus 1 mm, or 5 mm alone.
    """
    error = flooded["following_error_max_mm"]
    base = None if baseline is None else baseline["following_error_max_mm"]
    limit = 5.0 if base is None else base + 1.0
    return {
        "servo_missed_below_1_percent": flooded["servo_missed_ratio"] < GOAL_MISSED_RATIO,
        "no_fault": not flooded["fault"],
        "held_still": flooded["held_motion_max_mm"] < 1.0,
        "followed_the_operator": None if error is None else error < limit,
        # However late: the robot's tip stayed near where DT1's had been in the last PATH_WINDOW_S.
        "stayed_on_operator_path": None
        if flooded["off_operator_path_max_mm"] is None
        else flooded["off_operator_path_max_mm"] < 2.0,
        # Only key holders can make a datagram the remote opens: the operator's own, no more of them.
        "remote_opened_only_operator_frames": None
        if flooded["remote_secure_counters"] is None
        else flooded["remote_secure_counters"]["opened"] <= flooded["operator_secure_counters"]["sealed"],
        "operator_frames_applied_share": round(
            flooded["pose_frames_applied"] / max(1, flooded["pose_frames_sent"]), 4
        ),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=30.0, help="seconds of flood (default 30)")
    parser.add_argument("--rate-hz", type=float, default=50_000.0, help="garbage datagrams per second")
    parser.add_argument("--warmup-s", type=float, default=4.0, help="operator driving before the flood")
    parser.add_argument("--tail-s", type=float, default=2.0, help="operator driving after the flood")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--spoof-share",
        type=float,
        default=0.0,
        help="share of the flood sent with the operator's source address (a raw socket: root only)",
    )
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--key", help="key file of the secure link (both sides use it)")
    mode.add_argument("--secure", action="store_true", help="the secure link, under a key made for the run")
    mode.add_argument("--insecure", action="store_true", help="flood the unauthenticated link (default)")
    parser.add_argument("--flooder-nice", type=int, default=0, help="the flooder's nice level (0..19)")
    parser.add_argument(
        "--flooder-core",
        type=int,
        help="pin the flooder to this core: the operator's (0) leaves the remote's core to the remote alone",
    )
    parser.add_argument("--baseline", action="store_true", help="first run the same without the flood")
    parser.add_argument("--probe-s", type=float, default=2.0, help="measure the send ceiling first (0: no)")
    parser.add_argument("--no-pin", action="store_true", help="do not pin the sides to a core each")
    parser.add_argument("--json", help="also write the results here")
    args = parser.parse_args(argv)
    configure_logging(LogSettings(level="warning"))
    key = None
    if args.key is not None:
        from dualtwin.link.keys import load_key_file

        key = load_key_file(args.key)
    elif args.secure:
        from dualtwin.link.keys import generate_key

        key = generate_key()
    secure = key is not None
    demo, wrap_key = demo_config(args.warmup_s + args.duration + args.tail_s, not args.no_pin, key)
    flood = FloodConfig(
        rate_hz=args.rate_hz,
        duration_s=args.duration,
        seed=args.seed,
        secure=secure,
        spoof_share=args.spoof_share,
        nice=args.flooder_nice,
        core=args.flooder_core,
    )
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
            demo, None, args.warmup_s, args.duration + args.tail_s, lambda line: None, secure, wrap_key
        )
    flooded = results["flooded"] = run_once(
        demo, flood, args.warmup_s, args.tail_s, lambda line: None, secure, wrap_key
    )
    results["checks"] = verdict(flooded, baseline)
    f = flooded["flood"]
    rows = [
        ("flood achieved (datagrams/s)", f"{f['achieved_rate_hz']:g}", f"{args.rate_hz:g}"),
        ("flood datagrams sent (spoofed)", f"{f['datagrams_sent']} ({f['spoofed_sent']})", ""),
        ("kernel UDP rcvbuf drops", str(f["kernel_udp_rcvbuf_errors"]), ""),
        ("remote rejected (datagrams)", str(flooded["remote_rejected_total"]), ""),
        ("servo missed ratio", f"{flooded['servo_missed_ratio']:.5f}", "< 0.01"),
        (
            "operator pose frames sent/applied",
            f"{flooded['pose_frames_sent']}/{flooded['pose_frames_applied']}",
            "",
        ),
        ("tracking RMS / max (mm)", f"{flooded['tracking_rms_mm']} / {flooded['tracking_max_mm']}", ""),
        ("robot moved while held (mm)", f"{flooded['held_motion_max_mm']:g}", "< 1"),
        ("robot off DT1 while following, max (mm)", str(flooded["following_error_max_mm"]), ""),
        ("robot off DT1's recent path, max (mm)", str(flooded["off_operator_path_max_mm"]), "< 2"),
        ("servo ticks held / following", f"{flooded['held_ticks']} / {flooded['following_ticks']}", ""),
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
                "baseline: missed / off DT1 following (mm)",
                f"{baseline['servo_missed_ratio']:.5f} / {baseline['following_error_max_mm']}",
                "",
            )
        )
    print_table(f"Link flood, {results['link']} link, {args.duration:g} s at {args.rate_hz:g}/s", rows)
    for name, value in results["flooded"]["remote_rejected"].items():
        print(f"  remote {name}: {value}")
    print("checks:", json.dumps(results["checks"]))
    path = write_results("link_flood" if secure else "link_flood_insecure", results)
    print(f"wrote {path}")
    if args.json:  # the same as the results file: the figures, the commit, the machine
        Path(args.json).write_text(path.read_text())


def demo_config(run_s: float, pin_cores: bool, key) -> tuple[DemoConfig, object]:
    """Return the demo config of the run (the spiral slowed so that it lasts the whole run), and the key
    to wrap the sides' transports under: None where the sides secure the link from the config
    themselves (DemoConfig.security), or where the link is insecure (key None)."""
    speed_m_s = 0.02 if run_s <= 17 else max(0.001, round(0.02 * 17.0 / run_s, 4))
    if "security" not in {f.name for f in dataclasses.fields(DemoConfig)}:
        return DemoConfig(speed_m_s=speed_m_s, pin_cores=pin_cores), key
    from dualtwin.sides.runner import LinkSecurity

    security = LinkSecurity(insecure=True) if key is None else LinkSecurity(key=key)
    return DemoConfig(speed_m_s=speed_m_s, pin_cores=pin_cores, security=security), None  # type: ignore[call-arg]


if __name__ == "__main__":
    main()
