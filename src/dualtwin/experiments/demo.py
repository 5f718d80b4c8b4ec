"""`dualtwin demo`: both sides as separate processes on loopback, the emulator between them, a scripted
operator tracing the spiral; progress while it runs, a summary table (and JSON) at the end."""

from __future__ import annotations

import logging
import queue as queue_module
import signal
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from dualtwin.camera.video_feedback import VideoFeedbackConfig
from dualtwin.errors import ConfigError, DualTwinError
from dualtwin.experiments.demo_recording import demo_recorder
from dualtwin.experiments.demo_summary import DemoSummary, summarise
from dualtwin.experiments.stylus_choice import stylus_device
from dualtwin.link.ros2_bridge import Ros2Options
from dualtwin.link.udp import UdpConfig
from dualtwin.link.zenoh_transport import ZenohConfig, parse_endpoint
from dualtwin.perception.live_process import PerceptionOptions
from dualtwin.record.process import WriterPriority
from dualtwin.robot.simulated import SimulatedUR3Config
from dualtwin.runtime.affinity import pin_process, plan_side_cores, usable_cores
from dualtwin.runtime.child_start import child_context
from dualtwin.runtime.children import ChildFailure, logged_target
from dualtwin.runtime.clock import REAL_CLOCK, OffsetClock
from dualtwin.sides.console_feed import ConsoleChannels
from dualtwin.sides.operator import OperatorConfig
from dualtwin.sides.recording import RecordTo
from dualtwin.sides.remote import RemoteConfig
from dualtwin.sides.runner import LinkOptions, LinkSecurity, run_operator, run_remote
from dualtwin.sim.variant import PhysicalVariant

START_TIMEOUT_S = 120.0  # building the worlds and loading the RMPflow kernel; the first run compiles it
CONSOLE_DURATION_S = 3600.0  # --device console without --duration: until Ctrl-C, an hour at most
STOP_POLL_S = 0.1  # how often the parent looks at its stop flag while it waits for the sides
REMOTE_REPORT_TIMEOUT_S = 30.0  # the remote's report after its stop, on top of its perception's stop bound

logger = logging.getLogger(__name__)


def ephemeral_security() -> LinkSecurity:
    """A fresh key for one demo's two processes: it lives in their memory only, never on disk."""
    from dualtwin.link.keys import generate_key

    return LinkSecurity(key=generate_key())


@dataclass(frozen=True, kw_only=True)
class DemoConfig:
    """One demo run: the two sides, the link between them, the scripted operator."""

    operator: OperatorConfig = field(default_factory=OperatorConfig)
    remote: RemoteConfig = field(default_factory=RemoteConfig)
    robot: SimulatedUR3Config = field(default_factory=SimulatedUR3Config)
    physical: PhysicalVariant = field(default_factory=PhysicalVariant)  # the robot's world (scene: remote's)
    link: LinkOptions = field(default_factory=LinkOptions)
    # The demo's link is authenticated like any other, with a key made for the run (`--insecure`: none).
    security: LinkSecurity = field(default_factory=ephemeral_security)
    speed_m_s: float = 0.02
    duration_s: float | None = None  # None: the whole scripted spiral (or recording)
    device: str = "spiral"  # spiral, touch, replay:FILE or console (the browser console's gizmo)
    record_stylus: str | None = None  # write the stylus stream loop 1 used here
    record: str | None = None  # --record: both sides' session into this MCAP file (demo_recording.py)
    perception: PerceptionOptions | None = None  # foreign-object perception beside the servo loop; None: off
    # Each side on a core of its own where the machine has two or more, as two machines would run them;
    # the device loop shares the operator's, perception the remote's (started from it, it inherits it).
    pin_cores: bool = True
    # The operator host's wall clock this far off the remote's (s), as on two hosts without PTP: the
    # heartbeats' offset estimate must make up for it (a test of freshness without synchronised clocks).
    operator_clock_offset_s: float = 0.0
    # The browser console's segments (console/session.py made them): the operator process feeds it and
    # takes its commands; None: no console.
    console: ConsoleChannels | None = None
    # The link over Zenoh (`--transport zenoh`): the remote end's config (ZenohConfig.remote, port 0: a
    # free one); the operator connects where it listens (or to the same router). None: over UDP.
    zenoh: ZenohConfig | None = None
    # `--ros2`: both sides publish to the local ROS 2 graph, read-only (sides/ros2_feed.py); None: off.
    ros2: Ros2Options | None = None
    record_ros2: bool = False  # `--record-ros2`: the ROS 2 messages into the --record file too
    # How --record's writer yields to the loops (SCHED_IDLE with a floor; benchmarks/recording.py compares).
    record_writer: WriterPriority = field(default_factory=WriterPriority)

    @property
    def video(self) -> VideoFeedbackConfig | None:
        """The video-feedback baseline's config (the remote's, `remote.video`); None: off."""
        return self.remote.video

    def __post_init__(self) -> None:
        if not 0.001 <= self.speed_m_s <= 0.2:
            raise ConfigError(f"speed must be in [1, 200] mm/s, got {self.speed_m_s * 1000:g} mm/s")
        if self.duration_s is not None and not 1.0 <= self.duration_s <= 3600:
            raise ConfigError(f"duration must be in [1, 3600] s, got {self.duration_s}")
        if self.record_ros2 and self.record is None:
            raise ConfigError(
                "record_ros2 (--record-ros2) adds ROS 2 channels to a recording: give record too"
            )
        if not abs(self.operator_clock_offset_s) <= 86_400.0:
            raise ConfigError(
                f"operator_clock_offset_s must be within ±86400 s, got {self.operator_clock_offset_s}"
            )


def _pin(side: str, cores: tuple[int, ...] | None, out) -> None:
    """Pin this side's process (and what it starts later) to its cores; tell the parent where it runs."""
    if cores:
        out.put(("pinned", (side, list(pin_process(cores)))))


def _remote_process(
    config: DemoConfig, cores: tuple[int, ...] | None, duration_s: float, out, stop, record_ring=None
) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's: it stops this through `stop`
    try:
        _pin("remote", cores, out)
        report = run_remote(
            config.remote,
            config.robot,
            UdpConfig() if config.zenoh is None else config.zenoh,
            LinkOptions(),
            config.security,
            duration_s,
            stop=stop,
            ready=lambda address: out.put(("ready", address)),
            perception=config.perception,
            physical=config.physical,
            record=None if record_ring is None else RecordTo(ring_name=record_ring),
            ros2=config.ros2,
        )
        out.put(("remote", report))
    except BaseException as exc:  # to the parent, which logs its traceback and fails with its line
        out.put(("error", ChildFailure.capture("remote side", exc)))


def _operator_process(
    config: DemoConfig,
    cores: tuple[int, ...] | None,
    address,
    duration_s: float,
    out,
    stop,
    stop_remote,
    record_ring=None,
) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's: it stops this through `stop`
    try:
        _pin("operator", cores, out)  # before the device loop starts, so that it shares this core
        factory, _ = stylus_device(
            config.device, config.operator, config.speed_m_s, **_console_stylus(config)
        )
        report = run_operator(
            config.operator,
            factory,
            _operator_end(config, address),
            config.link,
            config.security,
            duration_s,
            progress=lambda line: out.put(("progress", line)),
            record_stylus=config.record_stylus,
            stop=stop,
            # The remote stops with the pose stream, not after this side's report has travelled: a remote
            # left running on a silent link would hold the robot on its watchdog at every demo's end.
            loop_done=stop_remote.set,
            clock=OffsetClock(REAL_CLOCK, config.operator_clock_offset_s),
            console=config.console,
            record=None if record_ring is None else RecordTo(ring_name=record_ring),
            ros2=config.ros2,
        )
        out.put(("operator", report))
    except BaseException as exc:
        out.put(("error", ChildFailure.capture("operator side", exc)))


def _operator_end(config: DemoConfig, address: tuple[str, int]) -> UdpConfig | ZenohConfig:
    """The operator's end of the link: to the address the remote said it is ready on."""
    if config.zenoh is None:
        return UdpConfig(remote_host=address[0], remote_port=address[1])
    remote = config.zenoh
    if remote.mode == "client":  # both are clients of one router
        endpoint = remote.connect[0]
    else:
        protocol = parse_endpoint(remote.listen[0], any_port=True)[0]
        host = f"[{address[0]}]" if ":" in address[0] else address[0]
        endpoint = f"{protocol}/{host}:{address[1]}"
    return ZenohConfig.operator(endpoint, session_name=remote.session_name, router=remote.mode == "client")


def _console_stylus(config: DemoConfig) -> dict:
    """stylus_device's console arguments: the input channel and the page heartbeat's timeout."""
    if config.console is None:
        return {}
    return {
        "console_input_name": config.console.input_name,
        "console_heartbeat_timeout_s": config.console.heartbeat_timeout_s,
    }


def child_failed(failure: ChildFailure) -> DualTwinError:
    """Log a side's failure with its traceback (ERROR) and return the error naming it, to raise."""
    failure.log(logger)
    return DualTwinError(f"{failure.process}: {failure.exception}")


def natural_duration_s(config: DemoConfig) -> float:
    """Return how long the device's script or recording lasts (plus a second); a Touch needs --duration;
    the console's gizmo, driven by a person at the page, runs until Ctrl-C (CONSOLE_DURATION_S at most).

    It also checks the device can be had (SDK present, recording readable) before any process starts.
    """
    _, duration = stylus_device(config.device, config.operator, config.speed_m_s, **_console_stylus(config))
    if config.duration_s is not None:
        return config.duration_s
    if config.device == "console":
        return CONSOLE_DURATION_S
    if duration is None:
        raise DualTwinError(f"--device {config.device} has no end of its own: give --duration SECONDS")
    return duration


def run_demo(
    config: DemoConfig, report: Callable[[str], None] | None = None, stop=None
) -> tuple[DemoSummary, np.ndarray]:
    """Run the demo; return its summary and where the robot's pen inked the paper.

    A set `stop` (e.g. from `runtime.signals.stop_on_signals`) ends the run early: the operator side stops
    at its next tick and the summary covers what ran; before the operator side has started, it aborts.
    """
    duration_s = natural_duration_s(config)
    cores = plan_side_cores(usable_cores()) if config.pin_cores else None
    pinned: dict[str, list[int]] = {}
    context = child_context()
    out = context.Queue()
    stop = stop if stop is not None else threading.Event()
    stop_remote, stop_operator = context.Event(), context.Event()
    recorder = demo_recorder(config) if config.record is not None else None  # --record: one file
    rings = {side: recorder.ring_name(side) if recorder else None for side in ("operator", "remote")}
    target, args = logged_target(
        _remote_process, config, cores and cores.remote, duration_s + 60.0, out, stop_remote, rings["remote"]
    )
    remote = context.Process(
        target=target,
        args=args,
        name="dualtwin-remote",
        daemon=False,
    )
    remote.start()
    results: dict = {}
    operator = None
    try:
        deadline = REAL_CLOCK.now() + START_TIMEOUT_S + duration_s  # the sides' processes: real time
        while "operator" not in results:
            if stop.is_set():
                if operator is None:
                    raise DualTwinError("stopped before the operator side had started: nothing to report")
                stop_operator.set()
            if REAL_CLOCK.now() > deadline:
                raise DualTwinError("the demo's sides did not finish in time")
            try:
                kind, payload = out.get(timeout=STOP_POLL_S)
            except queue_module.Empty:
                continue
            if kind == "error":
                raise child_failed(payload)
            if kind == "ready":
                logger.info("remote side ready on %s:%d: starting the operator side", *payload)
                target, args = logged_target(
                    _operator_process,
                    config,
                    cores and cores.operator,
                    payload,
                    duration_s,
                    out,
                    stop_operator,
                    stop_remote,
                    rings["operator"],
                )
                operator = context.Process(
                    target=target,
                    args=args,
                    name="dualtwin-operator",
                    daemon=False,
                )
                operator.start()
            elif kind == "progress" and report is not None:
                report(payload)
            elif kind == "pinned":
                side, side_cores = payload
                pinned[side] = side_cores
            else:
                results[kind] = payload
        stop_remote.set()
        # The remote stops its perception process first, which may take that process's whole stop bound.
        report_timeout_s = REMOTE_REPORT_TIMEOUT_S + (
            config.perception.stop_timeout_s if config.perception else 0.0
        )
        while "remote" not in results:
            kind, payload = out.get(timeout=report_timeout_s)
            if kind == "error":
                raise child_failed(payload)
            if kind == "remote":
                results[kind] = payload
    finally:
        stop_operator.set()
        stop_remote.set()
        for process in (operator, remote):
            if process is not None:
                process.join(timeout=10.0)
                if process.is_alive():
                    process.terminate()
        if recorder is not None:
            recorder.close()
    pinned_cores = dict(sorted(pinned.items())) or None
    summary = summarise(config, results["operator"], results["remote"], pinned_cores=pinned_cores)
    return summary, results["remote"].ink_xy_m
