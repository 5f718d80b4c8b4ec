"""The `dualtwin` command. A thin edge: parse, build configs, call one function."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer
from typer.core import TyperGroup

from dualtwin.errors import ConfigError, DualTwinError


class _DualTwinGroup(TyperGroup):
    """The command group: an error DualTwin raises on purpose ends the command as one red line, exit 2."""

    def invoke(self, ctx):
        """Run the command; a DualTwinError becomes `error: ...` on stderr and exit code 2, no traceback."""
        try:
            return super().invoke(ctx)
        except DualTwinError as exc:
            typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
            raise typer.Exit(2) from None


app = typer.Typer(
    cls=_DualTwinGroup,
    name="dualtwin",
    help="DualTwin: robot teleoperation through a dual digital twin (UR3, Geomagic Touch, RealSense).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="markdown",
)

SceneOption = Annotated[
    Path | None,
    typer.Option(
        "--scene",
        help="A TOML file overriding the default scene (table, sheet, spiral, cameras); its [physical] "
        "table sets how the simulated physical world differs from the twins (e.g. base_offset_m).",
        exists=True,
        dir_okay=False,
    ),
]


LogLevel = Annotated[
    str,
    typer.Option(
        "--log-level",
        help="Log events (connect, hold, resume, faults, perception and device loop start/stop) at this "
        "level and above: debug, info, warning or error.",
    ),
]
LogFile = Annotated[
    Path | None,
    typer.Option(
        "--log-file",
        help="Append the log of every process of the run to this file, instead of writing it to stderr.",
        dir_okay=False,
    ),
]


def _start_logging(level: str, file: Path | None) -> None:
    from dualtwin.runtime.logs import LogSettings, configure_logging

    configure_logging(LogSettings(level=level, file=None if file is None else str(file.resolve())))


def _load_scene(path: Path | None):
    from dualtwin.twin.scene_config import SceneConfig
    from dualtwin.twin.scene_file import load_scene_file

    return load_scene_file(path) if path else SceneConfig()


def _load_physical(path: Path | None, seed: int | None = None):
    """Return the physical world's variant (the scene file's [physical] or the default), seeded by `seed`."""
    import dataclasses

    from dualtwin.sim.physical_file import load_physical_file
    from dualtwin.sim.variant import PhysicalVariant

    variant = load_physical_file(path) if path else PhysicalVariant()
    return variant if seed is None else dataclasses.replace(variant, seed=seed)


CalibrateFlag = Annotated[
    bool,
    typer.Option(
        "--calibrate",
        help="Register the cell at start (as `dualtwin calibrate` does: a board on the table, the robot "
        "moving in view) and build the twins with the estimate. The simulated cell only.",
    ),
]
CalibrationFile = Annotated[
    Path | None,
    typer.Option(
        "--calibration",
        help="Build the twins with this registration (`dualtwin calibrate --json`'s file); give the "
        "operator side the file its remote side used.",
        dir_okay=False,
    ),
]


def _calibrated_scene(scene_config, physical, calibrate: bool, calibration: Path | None, seed: int = 0):
    """Return the scene the twins use: with the registration --calibrate runs now or --calibration reads."""
    import dataclasses
    import json

    if calibrate and calibration is not None:
        raise ConfigError(
            "--calibrate registers the cell now and --calibration reads a registration: give one"
        )
    if calibration is not None:
        from dualtwin.twin.cell_calibration import CellCalibration

        try:
            document = json.loads(calibration.read_text())
        except OSError as exc:
            raise ConfigError(f"cannot read calibration file {calibration}: {exc.strerror}") from exc
        except json.JSONDecodeError as exc:
            raise ConfigError(
                f"{calibration}: not JSON ({exc}); write it with `dualtwin calibrate --json`"
            ) from exc
        return dataclasses.replace(
            scene_config, calibration=CellCalibration.from_json(document, str(calibration))
        )
    if not calibrate:
        return scene_config
    from dualtwin.perception.calibration import format_calibration
    from dualtwin.perception.calibration_sim import calibrate_simulated_cell

    names = tuple(c.name for c in scene_config.cameras)
    physical.world_variant(scene_config)  # a [physical.cameras] name the scene lacks fails here, clearly
    typer.echo("registering the cell (a ChArUco board on the table, the robot moving in view)…")
    result = calibrate_simulated_cell(scene_config, physical, seed=seed)
    typer.echo(format_calibration(result, physical.as_calibration(names)))
    return dataclasses.replace(scene_config, calibration=result.calibration)


@app.command()
def doctor(
    real_time: Annotated[
        bool,
        typer.Option(
            "--real-time",
            help="Also run a 6-second demo (both sides' processes, no hardware) and say whether this machine "
            "keeps loop 1 at 1 kHz and the servo loop at 500 Hz: at most 5 % of each loop's ticks missed.",
        ),
    ] = False,
) -> None:
    """Report what this machine can do: rendering backend and each hardware extra, with what to do."""
    from dualtwin.doctor import format_report, run_checks

    if real_time:
        typer.echo("running a 6 s demo to time the loops (about 15 s)…")
    checks = run_checks(real_time=real_time)
    typer.echo(format_report(checks))
    if any(c.required and not c.ok for c in checks):
        raise typer.Exit(1)


@app.command()
def keygen(
    out: Annotated[Path, typer.Option("--out", help="Key file to write (mode 0600).", dir_okay=False)],
    observer: Annotated[
        bool,
        typer.Option(
            "--observer", help="Write the read-only observer key of the operator key given by --from."
        ),
    ] = False,
    from_key: Annotated[
        Path | None,
        typer.Option("--from", help="The operator key file an observer key is derived from.", dir_okay=False),
    ] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace --out if it exists.")] = False,
) -> None:
    """Write a link key: the operator key both sides share, or (--observer) an observer's read-only key."""
    from dualtwin.link.keys import generate_key, load_key_file, observer_key, write_key_file

    if observer != (from_key is not None):
        raise ConfigError(
            "--observer and --from go together: `dualtwin keygen --observer --from OPERATOR_KEY`"
        )
    key = observer_key(load_key_file(from_key)) if from_key is not None else generate_key()
    write_key_file(out, key, overwrite=force)
    typer.echo(f"wrote {key.role.value} key {key.key_id.hex()} to {out} (mode 0600)")
    if observer:
        typer.echo(
            f"give {out} to the observer (`--key {out}`): it reads the stream and cannot command; the remote "
            "knows it from the operator key"
        )
    else:
        typer.echo(
            f"copy {out} to the operator and remote hosts over a secure channel (scp), keep it mode 0600, "
            f"and run both with `--key {out}`"
        )


@app.command()
def snapshot(
    out: Annotated[Path, typer.Option("--out", help="PNG file to write.")] = Path("snapshot.png"),
    scene: SceneOption = None,
    spheres: Annotated[bool, typer.Option("--spheres", help="Draw RMPflow's collision spheres.")] = False,
    objects: Annotated[
        bool,
        typer.Option(
            "--objects", help="Show the scene file's extra objects (the physical world; twins lack them)."
        ),
    ] = False,
    log_level: LogLevel = "warning",
    log_file: LogFile = None,
) -> None:
    """Render the scene from the D415 (colour and depth) and an overview camera into one PNG."""
    _start_logging(log_level, log_file)
    from dualtwin.twin.snapshot import render_snapshot

    path = render_snapshot(out, _load_scene(scene), show_spheres=spheres, with_objects=objects)
    typer.echo(f"wrote {path} (D415 colour | D415 depth | overview)")


@app.command()
def dataset(
    images: Annotated[int, typer.Option("--images", help="How many images to write (both splits).")],
    out: Annotated[
        Path,
        typer.Option(
            "--out", help="Directory to write into (new or empty, or an earlier dataset: replaced)."
        ),
    ],
    seed: Annotated[int, typer.Option("--seed", help="Seed: the same seed writes the same images.")] = 0,
    val_fraction: Annotated[
        float, typer.Option("--val-fraction", help="Share of the images held out as the validation split.")
    ] = 0.15,
    scene: SceneOption = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress bar on stderr.")] = False,
) -> None:
    """Write synthetic known-tool training images in YOLO format (ultralytics), from the simulated D415.

    Each image is the physical world's D415 (with its noise model) looking at the cell dressed at random:
    tools of the catalogue (none to eight, some cut by the image border), foreign objects and the spiral
    sheet as distractors, lighting, table and sheet colours, the robot in view and in the way, then
    colour jitter. Labels are the boxes of each tool's visible pixels. Writes DIR/images/{train,val},
    DIR/labels/{train,val}, DIR/data.yaml and DIR/dataset.json (seed, counts, the command).
    """
    from dualtwin.perception.dataset import write_dataset

    command = "dualtwin dataset " + " ".join(sys.argv[2:]) if len(sys.argv) > 2 else "dualtwin dataset"
    manifest = write_dataset(
        out,
        images,
        seed,
        val_fraction=val_fraction,
        progress=not quiet,
        scene=_load_scene(scene) if scene else None,
        command=command,
    )
    typer.echo(
        f"wrote {manifest.images['train']} training and {manifest.images['val']} validation images "
        f"({manifest.instances['train']} + {manifest.instances['val']} tools) to {out}, "
        f"{manifest.images_per_s:.1f} images/s"
    )


@app.command()
def trace(
    scene: SceneOption = None,
    speed_mm_s: Annotated[float, typer.Option("--speed-mm-s", help="Pen speed along the spiral.")] = 20.0,
    drawing: Annotated[
        Path | None, typer.Option("--drawing", help="Write a PNG of the sheet with the physical pen's ink.")
    ] = None,
    duration_s: Annotated[
        float | None,
        typer.Option(
            "--duration", help="Stop after this many simulated seconds (default: the whole spiral)."
        ),
    ] = None,
    log_level: LogLevel = "warning",
    log_file: LogFile = None,
) -> None:
    """DT1 alone draws the spiral (RMPflow, 1 kHz) and the simulated UR3 follows its joints directly.

    No network and no operator: a quick look at the twin, the controller and the physical robot, faster
    than real time. `dualtwin demo` runs the whole system.
    """
    _start_logging(log_level, log_file)
    from dualtwin.experiments.spiral_trace import TraceConfig, draw_ink_on_sheet, run_spiral_trace

    scene_config = _load_scene(scene)
    physical = _load_physical(scene)
    trace = TraceConfig(speed_m_s=speed_mm_s / 1000, max_duration_s=duration_s)
    typer.echo(
        "DualTwin trace: DT1 (the operator's twin) draws the spiral; the physical UR3 follows its joints."
    )
    summary = run_spiral_trace(scene_config, trace, report=typer.echo, physical=physical)
    typer.echo("")
    rows = summary.rows()
    width = max(len(label) for label, _ in rows)
    typer.echo("Summary")
    for label, value in rows:
        typer.echo(f"  {label:<{width}}  {value}")
    if drawing is not None:
        path = draw_ink_on_sheet(scene_config, summary.ink_xy_m, drawing)
        typer.echo(f"\nwrote {path}: the printed spiral with the physical pen's ink in red")


@app.command("train-detector")
def train_detector_command(
    data: Annotated[
        list[Path],
        typer.Option(
            "--data",
            help="A `dualtwin dataset` folder (images/, labels/, data.yaml); repeat it to train on several "
            "together (their held-out splits validate together).",
            file_okay=False,
        ),
    ],
    out: Annotated[
        Path,
        typer.Option(
            "--out",
            help="Folder for the run: run/weights/last.pt (the checkpoint), known_tools.onnx and "
            "known_tools.json (the model card).",
            file_okay=False,
        ),
    ],
    epochs: Annotated[
        int, typer.Option("--epochs", help="Epochs planned in all, over every session (resumed ones too).")
    ],
    resume: Annotated[
        bool,
        typer.Option("--resume", help="Go on from --out's run/weights/last.pt (needed when it exists)."),
    ] = False,
    imgsz: Annotated[int, typer.Option("--imgsz", help="Training and export size (a multiple of 32).")] = 320,
    batch: Annotated[int, typer.Option("--batch", help="Images per batch.")] = 16,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the initial weights and augmentation.")] = 0,
    workers: Annotated[
        int, typer.Option("--workers", help="Data-loader processes (0: load in the training process).")
    ] = 2,
    stop_after_min: Annotated[
        float | None,
        typer.Option(
            "--stop-after-min",
            help="Stop at the end of the epoch in which this many minutes have passed; the run stays "
            "resumable (--resume) and what it has is exported.",
        ),
    ] = None,
    init_weights: Annotated[
        Path | None,
        typer.Option(
            "--init-weights",
            help="Start a new run from this exported YOLOv8n ONNX model (the shipped "
            "src/dualtwin/assets/detector/known_tools.onnx, or an earlier run's) instead of random weights, "
            "at a lower learning rate; its classes must be the data's. Ignored when the run resumes.",
            dir_okay=False,
        ),
    ] = None,
    lr0: Annotated[
        float | None,
        typer.Option(
            "--lr0",
            help="AdamW's initial learning rate (it falls linearly to 1 % over --epochs). Default: 0.001 "
            "from scratch, 0.0005 with --init-weights. Ignored when the run resumes (the checkpoint's).",
        ),
    ] = None,
    log_level: LogLevel = "warning",
    log_file: LogFile = None,
) -> None:
    """Train the known-tool detector (YOLOv8n, from scratch or an ONNX model, offline); export ONNX.

    Needs the `train` extra: pip install 'dualtwin[train]'. SIGINT or SIGTERM stops at the next batch,
    keeps the last completed epoch resumable, and validates and exports it. Writes --out/known_tools.onnx
    and --out/known_tools.json (classes, data seed, image counts, epochs, this command, validation mAP50
    and mAP50-95, the commit); `dualtwin remote --detector FILE.onnx --classes FILE.json` uses them.
    """
    _start_logging(log_level, log_file)
    from dualtwin.perception.train import train_detector

    result = train_detector(
        data,
        out,
        epochs=epochs,
        imgsz=imgsz,
        batch=batch,
        resume=resume,
        seed=seed,
        workers=workers,
        stop_after_s=None if stop_after_min is None else stop_after_min * 60.0,
        init_weights=init_weights,
        learning_rate=lr0,
        progress=typer.echo,
    )
    card = result.card
    typer.echo(
        f"{card.epochs} epochs ({result.epochs_this_session} this session, stopped by {result.stopped_by}): "
        f"mAP50 {card.map50:.3f}, mAP50-95 {card.map50_95:.3f} on {card.images_val} held-out images"
    )
    typer.echo(f"wrote {result.onnx_path} and {result.card_path}; resume with: {card.resume_command}")


Rtt = Annotated[float, typer.Option("--rtt-ms", help="Emulated round-trip time (half each way).")]
Jitter = Annotated[
    float, typer.Option("--jitter-ms", help="Emulated delay jitter, ± each way (no reordering).")
]
Loss = Annotated[float, typer.Option("--loss", help="Emulated random packet loss, 0–1, each way.")]
Burst = Annotated[
    float,
    typer.Option("--burst", help="Mean length (packets) of Gilbert–Elliott loss bursts; 0: no bursts."),
]
BurstRate = Annotated[
    float, typer.Option("--burst-rate", help="Chance per packet that a loss burst starts (with --burst).")
]
Seed = Annotated[
    int, typer.Option("--seed", help="Seed of the emulated losses: the same seed, the same pattern.")
]
DemoSeed = Annotated[
    int,
    typer.Option(
        "--seed",
        help="Seed of everything random: the emulated losses, the physical world's variant (its link "
        "masses), the camera noise. With --lockstep, the same seed gives the same summary.",
    ),
]
Scaling = Annotated[
    str, typer.Option("--scaling", help="Motion scaling: micro (1.3:1), normal, macro (0.7:1) or a ratio.")
]
PoseRate = Annotated[
    float,
    typer.Option(
        "--pose-rate-hz",
        help="The highest pose rate, 1–1000 frames per second; with --fixed-rate, the rate of every pose.",
    ),
]
FixedRate = Annotated[
    bool,
    typer.Option(
        "--fixed-rate",
        help="Send every pose at --pose-rate-hz (the paper's stream) instead of the default send-on-delta "
        "stream (a pose when DT1 leaves what the remote predicts, or a keepalive every 48 ms).",
    ),
]
Duration = Annotated[
    float | None, typer.Option("--duration", help="Seconds to run (default: the whole scripted spiral).")
]


DeviceOption = Annotated[
    str,
    typer.Option(
        "--device",
        help="The stylus: spiral (a scripted operator), touch (a Geomagic Touch), replay:FILE "
        "(a recording made with --record-stylus) or console (the browser console's draggable gizmo and "
        "keyboard nudges; runs until Ctrl-C or --duration).",
    ),
]
DeadmanOption = Annotated[
    str | None,
    typer.Option(
        "--deadman",
        help="What the operator holds for the robot to move: stylus (the stylus stream's own bit: the "
        "scripted and replayed styluses hold it), touch:gripper or touch:clutch (that Touch button "
        "becomes the deadman only), or evdev:/dev/input/eventN[:KEY] (a key or a foot pedal, KEY_SPACE "
        "by default; `evtest` shows what a pedal sends). Default: stylus, except with --device touch, "
        "which needs one of the others.",
        show_default=False,
    ),
]


def _deadman(text: str | None, device: str, lockstep: bool = False):
    """Return the DeadmanConfig for --deadman, refusing a Touch without a deadman of its own.

    A missing Touch SDK is said first (it is the first thing to fix), and the lock-step demo refuses a
    Touch on its own terms.
    """
    from dualtwin.haptics.deadman import parse_deadman

    config = parse_deadman(text or "stylus")
    if device == "touch" and config.kind == "stylus" and not lockstep:
        from dualtwin.haptics.touch import check_openhaptics_sdk

        check_openhaptics_sdk()
        raise ConfigError(
            "--device touch needs a deadman: the Touch's samples have none of their own. Give --deadman "
            "evdev:/dev/input/eventN[:KEY] (a key or a foot pedal) or --deadman touch:clutch (that "
            "button is then the deadman, not the clutch)"
        )
    return config


RecordStylus = Annotated[
    Path | None,
    typer.Option(
        "--record-stylus", help="Record the stylus stream to this CSV (replay it with --device replay:FILE)."
    ),
]
RecordOption = Annotated[
    Path | None,
    typer.Option(
        "--record",
        help="Record the session into this MCAP file: every message sent and received (with receive "
        "times), the stylus stream, safety events, the tool poses (Foxglove and Lichtblick open it; "
        "`dualtwin report FILE` gives its figures). Written by a process of its own, at a loop's cost "
        "of nothing.",
        dir_okay=False,
    ),
]
ConsoleFlag = Annotated[
    bool | None,
    typer.Option(
        "--console/--no-console",
        help="Serve the operator console in the browser (DT1's scene live, controls, readouts; a "
        "virtual stylus with --device console) and print its URL. Default: on, except with --headless "
        "or --lockstep.",
        show_default=False,
    ),
]
ConsoleHost = Annotated[
    str,
    typer.Option(
        "--console-host",
        help="Where the console listens. Any host but loopback needs the token the printed URL carries.",
    ),
]
ConsolePort = Annotated[int, typer.Option("--console-port", help="The console's port (the URL shows it).")]
CONSOLE_PORT = 8090  # console/options.py DEFAULT_CONSOLE_PORT, without importing the console for --help
ConsoleHeartbeat = Annotated[
    float,
    typer.Option(
        "--console-heartbeat-ms",
        help="How long the controlling page may go without answering its heartbeat before its deadman "
        "counts as released (the robot holds). Raise it where the browser renders slowly (software WebGL).",
    ),
]
CONSOLE_HEARTBEAT_MS = 1000.0  # haptics/console_stylus.py DEFAULT_HEARTBEAT_TIMEOUT_S


def _console_session(
    enabled: bool | None,
    headless: bool,
    host: str,
    port: int,
    device: str,
    scene,
    video_panel: bool = False,
    heartbeat_ms: float = CONSOLE_HEARTBEAT_MS,
):
    """Return the ConsoleSession to wrap the run in (not yet entered), or None without a console.

    --headless (scripts) implies --no-console unless --console is given; --device console needs one;
    video_panel shows the video feedback's frames beside the scene (with --video-feedback).
    """
    from dualtwin.console import ConsoleOptions, ConsoleSession

    use = enabled if enabled is not None else not headless
    if device == "console" and not use:
        raise ConfigError("--device console is steered from the browser console: drop --no-console")
    if not use:
        return None
    options = ConsoleOptions(
        host=host,
        port=port,
        device_console=device == "console",
        video_panel=video_panel,
        heartbeat_timeout_s=heartbeat_ms / 1000,
    )
    return ConsoleSession(options, scene)


def _console_started(session) -> None:
    typer.echo(f"console: open {session.url} (one page controls, others watch; --no-console runs without it)")


GeofenceOption = Annotated[
    str | None,
    typer.Option(
        "--geofence",
        help="The tool tip's box the remote enforces, x0,x1,y0,y1,z0,z1 in metres (table frame). It "
        "replaces the scene file's [safety] geofence; default: about the A4 sheet, up to 15 cm above it "
        "(-0.15,0.15,-0.11,0.11,-0.005,0.15). Polytopes, keep-out boxes and limits come from [safety].",
        show_default=False,
    ),
]


def _safety(scene: Path | None, geofence: str | None):
    """Return the remote's SafetyConfig: the scene file's [safety] table, then --geofence over it."""
    from dualtwin.motion.safety_config import SafetyConfig, load_safety, parse_geofence

    config = load_safety(scene) if scene is not None else SafetyConfig()
    return config if geofence is None else config.with_geofence(parse_geofence(geofence))


def _print_safety(config) -> None:
    """Print the limits the remote enforces, as it starts."""
    typer.echo("the remote enforces:")
    for line in config.describe().splitlines():
        typer.echo(f"  {line}")


Insecure = Annotated[
    bool,
    typer.Option(
        "--insecure",
        help="Run the link unauthenticated and unencrypted: any sender that reaches the port can command "
        "the robot, and anyone on the path reads the stream. Only on a network you control, for tests; "
        "each side that uses it says so as it starts.",
    ),
]
KeyOption = Annotated[
    Path | None,
    typer.Option(
        "--key",
        help="The link's pre-shared key file (make one with `dualtwin keygen --out FILE`; the same file on "
        "both machines, mode 0600). Every datagram is then authenticated and encrypted, and the remote "
        "serves only the operator that holds the key.",
        show_default=False,
    ),
]


def _link_security(side: str, key: Path | None, insecure: bool, ephemeral: bool = False):
    """Return the side's LinkSecurity from --key / --insecure; refuse neither (and both) with what to do.

    With `ephemeral` (the demo, whose two processes are both here), no flag means a key made for the run.
    """
    from dualtwin.link.keys import load_key_file
    from dualtwin.sides.runner import INSECURE, LinkSecurity

    if key is not None and insecure:
        raise ConfigError("--key and --insecure contradict each other: give one")
    if key is not None:
        security = LinkSecurity(key=load_key_file(key))
        typer.echo(
            f"{side}: the link is authenticated and encrypted with key {security.key.key_id.hex()} ({key})"
        )
        return security
    if insecure:
        typer.secho(
            f"warning: {side}: --insecure: the link is not authenticated nor encrypted; any sender that "
            "reaches the port can command the robot, and the stream can be read on the way",
            fg=typer.colors.YELLOW,
            err=True,
        )
        return INSECURE
    if ephemeral:
        from dualtwin.experiments.demo import ephemeral_security

        return ephemeral_security()
    raise ConfigError(
        f"{side}: the link needs a key: make one with `dualtwin keygen --out link.key`, put the same file "
        "on both machines (mode 0600) and give --key link.key to `operator` and `remote`; or --insecure "
        "for an unauthenticated link on a network you control"
    )


TransportOption = Annotated[
    str,
    typer.Option(
        "--transport",
        help="The link: udp, or zenoh (eclipse-zenoh, pip install 'dualtwin[zenoh]': the same "
        "authenticated datagrams as Zenoh publications under dualtwin/<--zenoh-session>/..., for sites "
        "behind NAT, routers between sites and observers; the remote listens on --zenoh-endpoint and the "
        "operator connects there, both Zenoh peers with multicast scouting off).",
    ),
]
ZenohEndpoint = Annotated[
    str | None,
    typer.Option(
        "--zenoh-endpoint",
        help="With --transport zenoh: PROTO/HOST:PORT where the remote listens and the operator connects "
        "(default tcp/127.0.0.1:7447; loopback unless told), or the router's with --zenoh-router.",
        show_default=False,
    ),
]
ZenohRouter = Annotated[
    bool,
    typer.Option(
        "--zenoh-router",
        help="With --transport zenoh: --zenoh-endpoint is a Zenoh router's (zenohd), which both sides "
        "reach as its clients (how two sites behind NAT meet); the remote then listens nowhere itself.",
    ),
]
ZenohSession = Annotated[
    str,
    typer.Option(
        "--zenoh-session",
        help="With --transport zenoh: the link session's name, in its key expressions "
        "(dualtwin/NAME/to_remote/<id>, dualtwin/NAME/from_remote/<id>); one remote per name.",
    ),
]


ZENOH_ENDPOINT = "tcp/127.0.0.1:7447"  # link/zenoh_transport.py's DEFAULT_ENDPOINT (cli.py imports lazily)


def _zenoh_end(transport: str, endpoint: str | None, router: bool, session: str, end: str, default: str):
    """Return the side's ZenohConfig for --transport zenoh (end: "remote" or "operator"); None for udp,
    refusing the Zenoh options there."""
    from dualtwin.link.zenoh_transport import ZenohConfig, import_zenoh

    if transport not in ("udp", "zenoh"):
        raise ConfigError(f"--transport must be udp or zenoh, got {transport!r}")
    if transport == "udp":
        if endpoint is not None or router or session != "default":
            raise ConfigError("--zenoh-endpoint, --zenoh-router and --zenoh-session need --transport zenoh")
        return None
    import_zenoh()  # not installed: say what to install before anything starts
    make = ZenohConfig.remote if end == "remote" else ZenohConfig.operator
    return make(endpoint or default, session_name=session, router=router)


JsonOut = Annotated[Path | None, typer.Option("--json", help="Write the side's counters and timing as JSON.")]
LogOut = Annotated[
    Path | None, typer.Option("--log", help="Write the tool-tip trajectory (time_s, tip) as a .npz file.")
]


def _mcap_path(path: Path) -> Path:
    if path.suffix != ".mcap":
        raise ConfigError(f"--record writes an MCAP file: name it FILE.mcap, not {path}")
    return path


def _record_to(path: Path | None, ros2: bool = False):
    """The side's --record: its own recorder on that file (sides/recording.py), or None; ros2:
    --record-ros2."""
    if path is None:
        return None
    from dualtwin.sides.recording import RecordTo

    return RecordTo(path=str(_mcap_path(path)), ros2=ros2)


# --- ROS 2 without ROS 2 (--ros2, --record-ros2: link/ros2_bridge.py, record/ros2_channels.py) ---------
Ros2Flag = Annotated[
    bool,
    typer.Option(
        "--ros2",
        help="Publish to the local ROS 2 graph, read-only, as a node running rmw_zenoh does (extra ros2: "
        "no ROS 2 install): the remote its measured JointState, DT2's tool PoseStamped and the foreign "
        "clouds (PointCloud2) under /dualtwin/remote/; the operator the pose it sends and the joints it "
        "receives under /dualtwin/operator/. In PLAINTEXT, outside the link's encryption; nothing is "
        "taken from ROS 2. Off by default.",
    ),
]
Ros2DomainId = Annotated[
    int | None,
    typer.Option(
        "--ros2-domain-id",
        help="With --ros2: ROS_DOMAIN_ID of the graph (0..232; default 0).",
        show_default=False,
    ),
]
Ros2Endpoint = Annotated[
    str | None,
    typer.Option(
        "--ros2-endpoint",
        help="With --ros2: the rmw_zenoh router to connect to (`ros2 run rmw_zenoh_cpp rmw_zenohd`), "
        "PROTO/HOST:PORT (default tcp/127.0.0.1:7447, its port on loopback).",
        show_default=False,
    ),
]
RecordRos2 = Annotated[
    bool,
    typer.Option(
        "--record-ros2",
        help="With --record: the same ROS 2 messages as --ros2 publishes into the MCAP file too (cdr, "
        "ros2msg schemas), for RViz and `ros2 bag` users; the Foxglove and JSON channels stay.",
    ),
]


def _ros2_options(ros2: bool, domain_id: int | None, endpoint: str | None, link_endpoint: str | None):
    """The sides' Ros2Options for --ros2 (None without it, refusing its options then); the notice is
    printed: it publishes in plaintext. link_endpoint: the Zenoh link's, which the bridge must not reach."""
    if not ros2:
        if domain_id is not None or endpoint is not None:
            raise ConfigError("--ros2-domain-id and --ros2-endpoint need --ros2")
        return None
    from dualtwin.link.ros2_bridge import DEFAULT_ROS2_ENDPOINT, Ros2Options, check_installed

    options = Ros2Options(
        domain_id=0 if domain_id is None else domain_id, endpoint=endpoint or DEFAULT_ROS2_ENDPOINT
    )
    if link_endpoint is not None and link_endpoint == options.endpoint:
        raise ConfigError(
            f"--ros2-endpoint {options.endpoint} is the link's --zenoh-endpoint: the ROS 2 graph's router "
            "and the link are kept apart (the link is encrypted, ROS 2 is not): give them different ports"
        )
    check_installed()  # not installed: say what to install before anything starts
    typer.secho(options.notice(), fg=typer.colors.YELLOW, err=True)
    return options


def _record_ros2(record: Path | None, record_ros2: bool) -> bool:
    if record_ros2 and record is None:
        raise ConfigError("--record-ros2 adds ROS 2 channels to a recording: give --record FILE.mcap too")
    if record_ros2:
        from dualtwin.link.ros2_bridge import check_installed

        check_installed(zenoh=False)
    return record_ros2


def _write_report(report, json_out: Path | None, log_out: Path | None) -> None:
    """Write a side's report: its `to_json()` to json_out, its `log_arrays()` to log_out (.npz)."""
    import json

    import numpy as np

    if json_out is not None:
        json_out.write_text(json.dumps(report.to_json(), indent=2) + "\n")
        typer.echo(f"wrote {json_out}")
    if log_out is not None:
        np.savez(log_out, **report.log_arrays())
        typer.echo(f"wrote {log_out}")


def _link_options(rtt_ms, jitter_ms, loss, burst, burst_rate, seed):
    from dualtwin.sides.runner import LinkOptions

    if burst < 0 or (burst and burst < 1):
        raise ConfigError(f"--burst is a mean burst length in packets (≥ 1), got {burst}")
    return LinkOptions(
        rtt_ms=rtt_ms,
        jitter_ms=jitter_ms,
        loss=loss,
        burst_p_good_to_bad=burst_rate if burst else 0.0,
        burst_p_bad_to_good=1.0 / burst if burst else 0.25,
        seed=seed,
    )


def _scaling(text: str) -> str | float:
    from dualtwin.motion.mapping import SCALING_PRESETS

    if text in SCALING_PRESETS:
        return text
    try:
        return float(text)
    except ValueError:
        raise ConfigError(
            f"--scaling must be one of {sorted(SCALING_PRESETS)} or a number, got {text!r}"
        ) from None


def _address(text: str, flag: str, any_port: bool = False) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    lowest = 0 if any_port else 1
    if not sep or not host or not port.isdigit() or not lowest <= int(port) < 65536:
        raise ConfigError(f"{flag} must be HOST:PORT (e.g. 127.0.0.1:47000), got {text!r}")
    return host, int(port)


PerceptionRate = Annotated[
    float,
    typer.Option(
        "--perception-rate-hz",
        help="At most this many perception frames a second (fewer when a frame takes longer).",
    ),
]
CAMERA_CHOICES = ("auto", "sim", "none", "realsense")
DetectorModel = Annotated[
    Path | None,
    typer.Option(
        "--detector",
        help="The known-tool detector, a YOLOv8 ONNX export (any user-trained one, with --classes), run "
        "beside foreign-object perception on the same frame; the tools it finds go to both twins as "
        "coordinates. Default: the shipped model (src/dualtwin/assets/detector/known_tools.onnx) where "
        "present, else off.",
        dir_okay=False,
        show_default=False,
    ),
]
DetectorClasses = Annotated[
    Path | None,
    typer.Option(
        "--classes",
        help='The detector\'s class list: a .json model card with "classes", or a .txt with one name a line '
        "(catalogue names). Default: the model card beside the model.",
        dir_okay=False,
        show_default=False,
    ),
]
NoDetector = Annotated[
    bool,
    typer.Option(
        "--no-detector",
        help="No known-tool detection: known tools the camera sees are then foreign objects to perception.",
    ),
]
DetectorRate = Annotated[
    float,
    typer.Option(
        "--detector-rate-hz",
        help="At most this many known-tool detections a second, each on a perception frame (in a thread of "
        "its own where the perception process has a second core: the frames then never wait for it). "
        "Between detections the foreign-object path, at the full frame rate, covers a tool that is new or "
        "has moved. Range 1–60.",
    ),
]
VideoFeedback = Annotated[
    bool,
    typer.Option(
        "--video-feedback",
        help="Also send the remote camera's colour image as the video baseline would: 640×480 JPEG "
        "(quality 80) at 15 fps, over the same secure link, delayed and impaired by it; its bytes are "
        "counted apart (video_bytes_per_s). The camera renders in the perception process, beside the "
        "servo loop.",
    ),
]


def _video_config(enabled: bool):
    """Return the video feedback's config (camera/video_feedback.py defaults), or None when off."""
    from dualtwin.camera.video_feedback import VideoFeedbackConfig

    return VideoFeedbackConfig() if enabled else None


def _has_objects(scene_config) -> bool:
    """Whether the scene file puts objects in view: foreign ones, or known tools for the detector."""
    return bool(scene_config.objects)


def _perception_options(
    enabled: bool | None, scene_config, rate_hz: float, seed: int = 0, known=None, known_given: bool = False
):
    """Return the perception options, or None for off; enabled None: on when the scene has objects.

    seed: the simulated camera's noise; known: the known-tool detector's options (None: off), which run
    only with perception; known_given: the user named the detector (then perception off is an error).
    """
    from dualtwin.camera.scene_cameras import simulated_d415_configs
    from dualtwin.perception.live_process import PerceptionOptions

    if enabled is None:
        enabled = _has_objects(scene_config)
    if not enabled and known_given:
        raise ConfigError(
            "--detector runs in the perception process, which is off: turn it on (--camera sim, --perception)"
        )
    if not enabled:
        return None
    # Every D415 of the scene (a second one: its clouds are fused with the first's).
    first, *more = simulated_d415_configs(scene_config, seed)
    return PerceptionOptions(rate_hz=rate_hz, camera=first, extra_cameras=tuple(more), known=known)


def _known_tools(
    detector: Path | None,
    classes: Path | None,
    no_detector: bool,
    perception_on: bool,
    rate_hz: float | None = None,
):
    """The known-tool detector's options (None: off, or perception off); says once when the shipped
    model is absent. It runs in the perception process, so without perception nothing is loaded.
    rate_hz: --detector-rate-hz (None: the default, DEFAULT_DETECTOR_RATE_HZ)."""
    from dualtwin.perception.live_known import DEFAULT_DETECTOR_RATE_HZ, known_tool_options

    rate_hz = DEFAULT_DETECTOR_RATE_HZ if rate_hz is None else rate_hz

    if no_detector and (detector is not None or classes is not None):
        known_tool_options(detector, classes, enabled=False)  # the error: one or the other
    if not perception_on:
        return None
    options, line = known_tool_options(detector, classes, enabled=not no_detector, rate_hz=rate_hz)
    if line is not None:
        typer.echo(line)
    return options


def _camera_choice(camera: str) -> tuple[str, str | None]:
    """Return (the --camera choice, the serial of `realsense:SERIAL` or None); ConfigError for others."""
    choice, colon, serial = camera.partition(":")
    if choice not in CAMERA_CHOICES or (colon and (choice != "realsense" or not serial.strip())):
        raise ConfigError(
            f"--camera must be one of {', '.join(CAMERA_CHOICES)} or realsense:SERIAL, got {camera!r}"
        )
    return choice, serial.strip() or None


def _camera_perception(camera: str, scene_config, rate_hz: float, known=None, known_given: bool = False):
    """Return the perception options for `remote --camera CAMERA` (the simulated UR3), or None for none."""
    camera, _ = _camera_choice(camera)
    if camera == "realsense":
        raise ConfigError(
            "--camera realsense reads a real cell's RealSense: it goes with a real UR (--robot ur:HOST). "
            "The simulated UR3's world only the simulated camera sees: use --camera sim (or none)."
        )
    enabled = {"auto": None, "sim": True, "none": False}[camera]
    return _perception_options(enabled, scene_config, rate_hz, known=known, known_given=known_given)


def _real_cell_perception(
    camera: str, video: bool, scene: Path | None, scene_config, rate_hz: float, known=None, known_given=False
):
    """Return the camera process's options beside a real UR (`--robot ur:HOST`), or None for none.

    `--camera realsense[:SERIAL]`: perception on the scene's D415s as RealSense devices (SERIAL is the
    first one's; with several, each scene entry gives its serial); with `--video-feedback` and `--camera
    none` the first one feeds the video alone. Each camera's pose must be the scene file's own entry (the
    built-in pose is the simulated cell's mount, not a measurement), with --calibration's correction.
    """
    from dualtwin.camera.scene_cameras import perception_camera_names, realsense_d415_configs
    from dualtwin.perception.live_process import PerceptionOptions

    camera, serial = _camera_choice(camera)
    if camera == "sim":
        raise ConfigError(
            "--camera sim with --robot ur: the simulated camera sees the simulated UR3's world, not the "
            "real cell. Use --camera realsense[:SERIAL] (its RealSense) or --camera none"
        )
    perceiving = camera == "realsense"  # auto: none beside a real UR
    if not perceiving and known_given:
        raise ConfigError("--detector runs in the perception process, which is off: add --camera realsense")
    if not perceiving and not video:
        return None
    names = perception_camera_names(scene_config)
    names = names if perceiving else names[:1]  # the video alone: the first D415's colour
    _require_camera_extrinsics(scene, names)
    first, *more = realsense_d415_configs(scene_config, names, serial=serial)
    if not perceiving:
        from dualtwin.camera.video_feedback import VideoFeedbackConfig

        return PerceptionOptions(detect_foreign=False, video=VideoFeedbackConfig(), camera=first)
    return PerceptionOptions(rate_hz=rate_hz, camera=first, extra_cameras=tuple(more), known=known)


def _require_camera_extrinsics(scene: Path | None, names: tuple[str, ...]) -> None:
    """ConfigError unless the scene file lists each camera in `names` itself (its pose: the extrinsics)."""
    from dualtwin.twin.scene_file import listed_camera_names

    listed = listed_camera_names(scene) if scene is not None else ()
    missing = [name for name in names if name not in listed]
    if missing:
        where = f"the scene file {scene} lists no camera {missing[0]!r}" if scene else "no --scene FILE"
        raise ConfigError(
            f"a RealSense beside a real UR needs its extrinsics, and {where}: DT2 is rendered at the "
            f'camera\'s pose, so give --scene FILE with a [[cameras]] entry name = "{missing[0]}" '
            '(kind = "d415", pos_m, look_at_m, and serial with several cameras; '
            "examples/scenes/two_cameras.toml) measured on the cell, and --calibration FILE for a "
            "registration's correction. The built-in pose is the simulated cell's mount"
        )


def _robot_choice(robot: str):
    """Return the RtdeURConfig for `remote --robot ur:HOST[,gripper=none][,watchdog_hz=F]` (None: `sim`)."""
    from dualtwin.robot.rtde_config import RtdeURConfig

    if robot == "sim":
        return None
    kind, _, rest = robot.partition(":")
    host, *options = rest.split(",")
    settings = {}
    takes = "gripper=robotiq|none and watchdog_hz=F (the controller's watchdog, 1-125 Hz; default 10)"
    for option in options:
        name, _, value = option.partition("=")
        if name == "gripper" and value in ("robotiq", "none"):
            settings["gripper"] = value
        elif name == "watchdog_hz":
            try:
                settings["watchdog_min_frequency_hz"] = float(value)
            except ValueError:
                raise ConfigError(
                    f"--robot ur:HOST,watchdog_hz=F takes a number (Hz), got {value!r}"
                ) from None
        else:
            raise ConfigError(f"--robot ur:HOST takes the options {takes}; got {option!r}")
    if kind != "ur" or not host:
        raise ConfigError(f"--robot must be sim or ur:HOST (a real UR through ur_rtde), got {robot!r}")
    return RtdeURConfig(host=host, **settings)


def _perception_line(perception) -> str:
    if perception is None:
        return "perception off"
    return (
        f"perception: {perception.frames} frames at {perception.fps:g} fps "
        f"({perception.frame_ms_median:g} ms median), {perception.objects_last_seen} foreign object(s) in "
        f"the last frame, {perception.clouds_applied} cloud update(s) sent"
        + (
            f"; known tools: {perception.known_objects_seen} in view, {perception.object_updates} update(s), "
            f"detector {perception.detector_ms_median:g} ms a frame ({perception.detector_fps:g} fps)"
            if perception.known
            else ""
        )
    )


@app.command()
def demo(
    rtt_ms: Rtt = 0.0,
    jitter_ms: Jitter = 0.0,
    loss: Loss = 0.0,
    burst: Burst = 0.0,
    burst_rate: BurstRate = 0.01,
    seed: DemoSeed = 0,
    duration_s: Duration = None,
    scaling: Scaling = "normal",
    pose_rate_hz: PoseRate = 100.0,
    fixed_rate: FixedRate = False,
    speed_mm_s: Annotated[
        float, typer.Option("--speed-mm-s", help="Scripted pen speed on the paper.")
    ] = 20.0,
    device: DeviceOption = "spiral",
    record_stylus: RecordStylus = None,
    record: RecordOption = None,
    lockstep: Annotated[
        bool,
        typer.Option(
            "--lockstep",
            help="Run both sides, the device and the emulated link in this one process on simulated "
            "time, with the same side classes: deterministic for a --seed, and faster than real time. "
            "Perception, when on, runs in step at its rate. Needs a virtual stylus (spiral or replay).",
        ),
    ] = False,
    headless: Annotated[
        bool, typer.Option("--headless", help="No live progress lines: only the summary (for scripts).")
    ] = False,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the summary as JSON here.")] = None,
    drawing: Annotated[
        Path | None, typer.Option("--drawing", help="Write a PNG of the sheet with the robot's ink.")
    ] = None,
    scene: SceneOption = None,
    perception: Annotated[
        bool | None,
        typer.Option(
            "--perception/--no-perception",
            help="Run foreign-object perception (the simulated D415 against DT2's render) in its own "
            "process beside the servo loop; its clouds become DT2's obstacles and go to DT1. "
            "Default: on when the scene file has foreign objects ([[object]] with known = false).",
            show_default=False,
        ),
    ] = None,
    perception_rate_hz: PerceptionRate = 15.0,
    detector: DetectorModel = None,
    classes: DetectorClasses = None,
    no_detector: NoDetector = False,
    detector_rate_hz: DetectorRate = 5.0,
    video_feedback: VideoFeedback = False,
    pin: Annotated[
        bool,
        typer.Option(
            "--pin/--no-pin",
            help="Give each side a CPU core of its own where the machine has two or more (as two machines "
            "would); --no-pin lets them share every core.",
        ),
    ] = True,
    deadman: DeadmanOption = None,
    geofence: GeofenceOption = None,
    key: KeyOption = None,
    insecure: Insecure = False,
    transport: Annotated[
        str,
        typer.Option(
            "--transport",
            help="The link between the two processes: udp, or zenoh (as `remote --transport zenoh`, pip "
            "install 'dualtwin[zenoh]'; the remote listens on --zenoh-endpoint, default tcp/127.0.0.1:0, a "
            "free port). --lockstep's link is in memory, always.",
        ),
    ] = "udp",
    zenoh_endpoint: ZenohEndpoint = None,
    zenoh_router: ZenohRouter = False,
    zenoh_session: ZenohSession = "default",
    console: ConsoleFlag = None,
    console_host: ConsoleHost = "127.0.0.1",
    console_port: ConsolePort = CONSOLE_PORT,
    console_heartbeat_ms: ConsoleHeartbeat = CONSOLE_HEARTBEAT_MS,
    log_level: LogLevel = "warning",
    log_file: LogFile = None,
    calibrate: CalibrateFlag = False,
    calibration: CalibrationFile = None,
    ros2: Ros2Flag = False,
    ros2_domain_id: Ros2DomainId = None,
    ros2_endpoint: Ros2Endpoint = None,
    record_ros2: RecordRos2 = False,
) -> None:
    """The whole system on this machine: operator and remote sides as two processes on 127.0.0.1.

    A scripted operator traces the spiral with the stylus; DT1 follows at 1 kHz and streams its pose over
    UDP through the network emulator; the remote side's DT2 and RMPflow drive the simulated UR3 at
    500 Hz and stream its state back. With a scene file's foreign objects, perception finds them with
    the simulated camera in a third process. Prints progress, then a summary of tracking, timing,
    bandwidth and perception. The browser console shows DT1 live (its URL is printed; --no-console).
    """
    _start_logging(log_level, log_file)
    if lockstep and console:
        raise ConfigError(
            "--lockstep runs on simulated time, faster than a page could follow: drop --console"
        )
    if lockstep and transport != "udp":
        raise ConfigError("--lockstep runs the link in memory, on simulated time: drop --transport")
    zenoh = _zenoh_end(transport, zenoh_endpoint, zenoh_router, zenoh_session, "remote", "tcp/127.0.0.1:0")
    ros2_options = _ros2_options(
        ros2, ros2_domain_id, ros2_endpoint, None if zenoh is None else zenoh_endpoint
    )
    record_ros2 = _record_ros2(record, record_ros2)
    if not lockstep:  # the sides' processes will fork from it: its imports go beside this process's
        from dualtwin.runtime.child_start import start_child_server

        start_child_server(["dualtwin.experiments.demo"])
    import contextlib
    import dataclasses
    import json

    from dualtwin.experiments.demo import DemoConfig, run_demo
    from dualtwin.experiments.demo_summary import format_summary
    from dualtwin.experiments.lockstep import run_lockstep
    from dualtwin.experiments.spiral_trace import draw_ink_on_sheet
    from dualtwin.robot.simulated import SimulatedUR3Config
    from dualtwin.runtime.signals import stop_on_signals
    from dualtwin.sides.operator import OperatorConfig
    from dualtwin.sides.remote import RemoteConfig

    physical = _load_physical(scene, seed)
    # Both twins use one registration: the demo's two sides share the scene, as two hosts share the file.
    scene_config = _calibrated_scene(_load_scene(scene), physical, calibrate, calibration, seed)
    config = DemoConfig(
        operator=OperatorConfig(
            scene=scene_config,
            scaling=_scaling(scaling),
            pose_rate_hz=pose_rate_hz,
            fixed_rate=fixed_rate,
            deadman=_deadman(deadman, device, lockstep),
        ),
        remote=RemoteConfig(
            scene=scene_config, safety=_safety(scene, geofence), video=_video_config(video_feedback)
        ),
        robot=SimulatedUR3Config(),
        physical=physical,
        link=_link_options(rtt_ms, jitter_ms, loss, burst, burst_rate, seed),
        security=_link_security("demo", key, insecure, ephemeral=True),
        speed_m_s=speed_mm_s / 1000,
        duration_s=duration_s,
        device=device,
        record=None if record is None else str(_mcap_path(record)),
        record_stylus=None if record_stylus is None else str(record_stylus),
        perception=_perception_options(
            perception,
            scene_config,
            perception_rate_hz,
            seed,
            known=_known_tools(
                detector,
                classes,
                no_detector,
                perception if perception is not None else _has_objects(scene_config),
                detector_rate_hz,
            ),
            known_given=detector is not None,
        ),
        pin_cores=pin,
        zenoh=zenoh,
        ros2=ros2_options,
        record_ros2=record_ros2,
    )
    looking = (
        f", perception at ≤ {perception_rate_hz:g} fps"
        if config.perception is not None
        else ", perception off"
    )
    if config.perception is not None and config.perception.known is not None:
        known = config.perception.known
        at = f" at ≤ {known.rate_hz:g} Hz" if known.rate_hz is not None else ""
        looking += f" with the known-tool detector {known.model_path.name}{at}"
    where = (
        "lock-step: both sides, the device and the link in one process on simulated time"
        if lockstep
        else "operator and remote sides on 127.0.0.1"
        + ("" if zenoh is None else f" over Zenoh ({zenoh.endpoint_text()})")
    )
    typer.echo(
        f"DualTwin demo: {where}, RTT {rtt_ms:g} ms, loss {loss:g}, "
        f"poses {'at' if fixed_rate else 'on change, at most'} {pose_rate_hz:g} Hz, "
        f"scaling {scaling}{looking}. Starting: building the twins (the "
        "first run also compiles the RMPflow kernel, ~20 s)…"
    )
    typer.echo(f"the remote enforces a {config.remote.safety.describe().splitlines()[0]}")
    if not lockstep:
        how = "an ephemeral key" if key is None else f"the key {key}"
        typer.echo(
            "the link is authenticated and encrypted with " + how
            if config.security.authenticated
            else "the link is NOT authenticated (--insecure)"
        )
    session = (
        None
        if lockstep
        else _console_session(
            console,
            headless,
            console_host,
            console_port,
            device,
            scene_config,
            video_panel=video_feedback,
            heartbeat_ms=console_heartbeat_ms,
        )
    )
    run = run_lockstep if lockstep else run_demo
    with contextlib.ExitStack() as stack:
        if session is not None:
            stack.enter_context(session)
            _console_started(session)
            config = dataclasses.replace(config, console=session.channels)
        with stop_on_signals() as stop:
            summary, ink = run(config, report=None if headless else typer.echo, stop=stop)
    typer.echo("")
    if stop.is_set():
        typer.echo(f"stopped early: the summary covers the {summary.duration_s:.1f} s that ran")
    typer.echo(format_summary(summary))
    if record_stylus is not None:
        typer.echo(f"wrote {record_stylus}: the stylus stream (replay: --device replay:{record_stylus})")
    if record is not None:
        typer.echo(f"wrote {record}: the session (its figures: dualtwin report {record})")
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(summary.to_json(), indent=2) + "\n")
        typer.echo(f"wrote {json_out}")
    if drawing is not None:
        path = draw_ink_on_sheet(scene_config, ink, drawing)
        typer.echo(f"wrote {path}: the printed spiral with the robot's ink in red")
    if summary.fault:
        typer.secho(f"fault: {summary.fault}; the robot was stopped", fg=typer.colors.RED, err=True)
        raise typer.Exit(3)


@app.command()
def operator(
    remote: Annotated[
        str | None,
        typer.Option("--remote", help="HOST:PORT of the remote side (UDP; needed with --transport udp)."),
    ] = None,
    bind: Annotated[str, typer.Option("--bind", help="HOST:PORT to bind (port 0: any).")] = "127.0.0.1:0",
    rtt_ms: Rtt = 0.0,
    jitter_ms: Jitter = 0.0,
    loss: Loss = 0.0,
    burst: Burst = 0.0,
    burst_rate: BurstRate = 0.01,
    seed: Seed = 0,
    duration_s: Duration = None,
    scaling: Scaling = "normal",
    pose_rate_hz: PoseRate = 100.0,
    fixed_rate: FixedRate = False,
    speed_mm_s: Annotated[
        float, typer.Option("--speed-mm-s", help="Scripted pen speed on the paper.")
    ] = 20.0,
    device: DeviceOption = "spiral",
    record_stylus: RecordStylus = None,
    record: RecordOption = None,
    json_out: JsonOut = None,
    log_out: LogOut = None,
    scene: SceneOption = None,
    deadman: DeadmanOption = None,
    key: KeyOption = None,
    insecure: Insecure = False,
    transport: TransportOption = "udp",
    zenoh_endpoint: ZenohEndpoint = None,
    zenoh_router: ZenohRouter = False,
    zenoh_session: ZenohSession = "default",
    headless: Annotated[
        bool, typer.Option("--headless", help="No live progress lines (for scripts); implies --no-console.")
    ] = False,
    console: ConsoleFlag = None,
    console_host: ConsoleHost = "127.0.0.1",
    console_port: ConsolePort = CONSOLE_PORT,
    console_heartbeat_ms: ConsoleHeartbeat = CONSOLE_HEARTBEAT_MS,
    log_level: LogLevel = "warning",
    log_file: LogFile = None,
    calibration: CalibrationFile = None,
    ros2: Ros2Flag = False,
    ros2_domain_id: Ros2DomainId = None,
    ros2_endpoint: Ros2Endpoint = None,
    record_ros2: RecordRos2 = False,
) -> None:
    """Run the operator side (stylus, DT1, loop 1) against a remote side on another machine.

    The emulator options impair this end of the link (both directions), like those of `dualtwin remote`.
    The browser console shows DT1 live (its URL is printed; --no-console).
    """
    _start_logging(log_level, log_file)
    import contextlib

    from dualtwin.experiments.stylus_choice import stylus_device
    from dualtwin.link.udp import UdpConfig
    from dualtwin.runtime.signals import stop_on_signals
    from dualtwin.sides.operator import OperatorConfig
    from dualtwin.sides.runner import run_operator

    zenoh = _zenoh_end(transport, zenoh_endpoint, zenoh_router, zenoh_session, "operator", ZENOH_ENDPOINT)
    ros2_options = _ros2_options(
        ros2, ros2_domain_id, ros2_endpoint, None if zenoh is None else zenoh.endpoint_text()
    )
    record_ros2 = _record_ros2(record, record_ros2)
    if zenoh is None and remote is None:
        raise ConfigError("--remote HOST:PORT is needed: where the remote side listens (or use Zenoh)")
    if zenoh is not None and (remote is not None or bind != "127.0.0.1:0"):
        raise ConfigError("--remote and --bind are UDP addresses: over Zenoh give --zenoh-endpoint")
    host, port = _address(remote, "--remote") if zenoh is None else ("", 0)
    bind_host, bind_port = _address(bind, "--bind", any_port=True)
    config = OperatorConfig(
        scene=_calibrated_scene(_load_scene(scene), None, False, calibration),
        scaling=_scaling(scaling),
        pose_rate_hz=pose_rate_hz,
        fixed_rate=fixed_rate,
        deadman=_deadman(deadman, device),
    )
    link = _link_options(rtt_ms, jitter_ms, loss, burst, burst_rate, seed)
    udp = (
        UdpConfig(bind_host=bind_host, bind_port=bind_port, remote_host=host, remote_port=port)
        if zenoh is None
        else zenoh
    )
    security = _link_security("operator side", key, insecure)
    session = _console_session(
        console, headless, console_host, console_port, device, config.scene, heartbeat_ms=console_heartbeat_ms
    )
    with contextlib.ExitStack() as stack:
        if session is not None:
            stack.enter_context(session)
        channels = None if session is None else session.channels
        factory, natural_s = stylus_device(
            device,
            config,
            speed_mm_s / 1000,
            console_input_name=None if channels is None else channels.input_name,
            **({} if channels is None else {"console_heartbeat_timeout_s": channels.heartbeat_timeout_s}),
        )
        duration = duration_s or natural_s
        if duration is None and device == "console":
            from dualtwin.experiments.demo import CONSOLE_DURATION_S

            duration = CONSOLE_DURATION_S  # a person at the page: until Ctrl-C (an hour at most)
        if duration is None:
            raise ConfigError(f"--device {device} has no end of its own: give --duration SECONDS")
        typer.echo(
            f"operator side ({device}, deadman {config.deadman.to_text()}) → "
            + (f"{host}:{port}" if zenoh is None else f"Zenoh {zenoh.endpoint_text()}")
            + ", "
            f"running {duration:.1f} s"
        )
        if session is not None:
            _console_started(session)
        with stop_on_signals() as stop:
            report = run_operator(
                config,
                factory,
                udp,
                link,
                security,
                duration,
                None if headless else typer.echo,
                record_stylus=record_stylus,
                stop=stop,
                console=channels,
                record=_record_to(record, record_ros2),
                ros2=ros2_options,
            )
    if stop.is_set():
        typer.echo("stopped early: writing what was measured")
    stats = report.stats
    _write_report(report, json_out, log_out)
    typer.echo(
        f"done: {stats.pose_frames_sent} poses sent"
        + (
            ""
            if fixed_rate
            else f" ({stats.pose_keepalives} keepalives, {stats.pose_frames_suppressed} suppressed)"
        )
        + f", {stats.robot_states_received} robot states received, "
        f"loop 1 at {report.loop_rate_hz:.0f} Hz (stylus → DT1 p99 {report.latency_p99_ms:.2f} ms)"
    )
    if stats.remote_fault:
        typer.secho(
            "fault: the remote reported a fatal fault and stopped the robot", fg=typer.colors.RED, err=True
        )
        raise typer.Exit(3)


@app.command()
def remote(
    listen: Annotated[str, typer.Option("--listen", help="HOST:PORT to listen on.")] = "127.0.0.1:47000",
    rtt_ms: Rtt = 0.0,
    jitter_ms: Jitter = 0.0,
    loss: Loss = 0.0,
    burst: Burst = 0.0,
    burst_rate: BurstRate = 0.01,
    seed: Seed = 0,
    duration_s: Annotated[float, typer.Option("--duration", help="Seconds to run.")] = 600.0,
    record: RecordOption = None,
    json_out: JsonOut = None,
    log_out: LogOut = None,
    scene: SceneOption = None,
    camera: Annotated[
        str,
        typer.Option(
            "--camera",
            help="The camera of foreign-object perception, which runs in its own process beside the "
            "servo loop: sim (the simulated D415 of the simulated robot's world), none (no "
            "perception), auto (sim when the scene file has foreign objects, else none; none with --robot "
            "ur) or realsense[:SERIAL] (with --robot ur: the scene file's D415s as RealSense devices, "
            "SERIAL the first one's, else its entry's serial or the first connected; DT2 is rendered at "
            "each camera's pose in the scene file, --calibration applied, with the device's intrinsics; "
            "pip install 'dualtwin[realsense]'). With --robot ur, --video-feedback sends the first "
            "RealSense's colour stream.",
        ),
    ] = "auto",
    perception_rate_hz: PerceptionRate = 15.0,
    detector: DetectorModel = None,
    classes: DetectorClasses = None,
    no_detector: NoDetector = False,
    detector_rate_hz: DetectorRate = 5.0,
    video_feedback: VideoFeedback = False,
    geofence: GeofenceOption = None,
    key: KeyOption = None,
    insecure: Insecure = False,
    transport: TransportOption = "udp",
    zenoh_endpoint: ZenohEndpoint = None,
    zenoh_router: ZenohRouter = False,
    zenoh_session: ZenohSession = "default",
    log_level: LogLevel = "warning",
    log_file: LogFile = None,
    robot: Annotated[
        str,
        typer.Option(
            "--robot",
            help="The arm: sim (the simulated UR3) or ur:HOST (a real UR at HOST through ur_rtde, served at "
            "its controller's rate; pip install 'dualtwin[ur]'; add ,gripper=none without the Robotiq "
            "URCap, ,watchdog_hz=F for the controller's watchdog: the program stops when no command came for "
            "1/F s, default 10 Hz). With ur, --camera auto means none, and --camera realsense reads the "
            "cell's RealSense.",
        ),
    ] = "sim",
    calibrate: CalibrateFlag = False,
    calibration: CalibrationFile = None,
    calibration_json: Annotated[
        Path | None,
        typer.Option(
            "--calibration-json",
            help="With --calibrate, write the estimate here (the operator side's --calibration file).",
        ),
    ] = None,
    ros2: Ros2Flag = False,
    ros2_domain_id: Ros2DomainId = None,
    ros2_endpoint: Ros2Endpoint = None,
    record_ros2: RecordRos2 = False,
) -> None:
    """Run the remote side (DT2, RMPflow, the simulated UR3 or a real UR) and wait for an operator's poses.

    Binds 127.0.0.1 unless told otherwise: give the machine's address (or 0.0.0.0) to accept operators
    from the network. With a camera, foreign-object perception runs beside it (it is up before the side
    listens). Beside a real UR (--robot ur:HOST), --camera realsense[:SERIAL] runs it on the cell's
    RealSense D415s, whose poses the --scene file's [[cameras]] entries give (with --calibration), and
    --video-feedback sends the first one's colour stream. Ctrl-C (or SIGTERM) stops it and still writes
    --json and --log.
    """
    _start_logging(log_level, log_file)
    from dualtwin.link.udp import UdpConfig
    from dualtwin.robot.simulated import SimulatedUR3Config
    from dualtwin.runtime.signals import stop_on_signals
    from dualtwin.sides.remote import RemoteConfig
    from dualtwin.sides.runner import run_remote

    zenoh = _zenoh_end(transport, zenoh_endpoint, zenoh_router, zenoh_session, "remote", ZENOH_ENDPOINT)
    ros2_options = _ros2_options(
        ros2, ros2_domain_id, ros2_endpoint, None if zenoh is None else zenoh.endpoint_text()
    )
    record_ros2 = _record_ros2(record, record_ros2)
    host, port = _address(listen, "--listen")
    if zenoh is not None and listen != "127.0.0.1:47000":
        raise ConfigError("--listen is the UDP address: over Zenoh give --zenoh-endpoint")
    if zenoh is not None:
        from dualtwin.link.zenoh_transport import endpoint_host

        host = endpoint_host(zenoh.endpoint_text())
    scene_config = _load_scene(scene)
    physical = _load_physical(scene)
    link = _link_options(rtt_ms, jitter_ms, loss, burst, burst_rate, seed)
    real_robot = _robot_choice(robot)
    if calibrate and real_robot is not None:
        raise ConfigError(
            "--calibrate registers the simulated cell; with --robot ur, calibrate the real cell with its "
            "own tools and give the result as --calibration FILE"
        )
    if calibration_json is not None and not calibrate:
        raise ConfigError("--calibration-json writes the estimate of --calibrate: add --calibrate")
    scene_config = _calibrated_scene(scene_config, physical, calibrate, calibration, seed)
    if calibration_json is not None and scene_config.calibration is not None:
        import json

        calibration_json.parent.mkdir(parents=True, exist_ok=True)
        calibration_json.write_text(json.dumps(scene_config.calibration.to_json(), indent=2) + "\n")
        typer.echo(f"wrote {calibration_json}: give it to the operator side as --calibration")
    choice, _ = _camera_choice(camera)
    if real_robot is not None:
        looking = choice == "realsense"
        known = _known_tools(detector, classes, no_detector, looking, detector_rate_hz)
        perception = _real_cell_perception(
            camera, video_feedback, scene, scene_config, perception_rate_hz, known, detector is not None
        )
    else:
        looking = choice == "sim" or (choice == "auto" and _has_objects(scene_config))
        known = _known_tools(detector, classes, no_detector, looking, detector_rate_hz)
        perception = _camera_perception(
            camera, scene_config, perception_rate_hz, known=known, known_given=detector is not None
        )
    remote_config = RemoteConfig(
        scene=scene_config, safety=_safety(scene, geofence), video=_video_config(video_feedback)
    )
    _print_safety(remote_config.safety)
    security = _link_security("remote side", key, insecure)
    if not security.authenticated and not host.startswith("127.") and host != "localhost":
        typer.secho(
            f"warning: listening on {host}, beyond this machine, with no authentication: any host that "
            "reaches it can command the robot. Use it only on a network you control.",
            fg=typer.colors.YELLOW,
            err=True,
        )

    def listening(address: tuple[str, int]) -> None:
        where = f"{address[0]}:{address[1]}"
        if zenoh is not None and zenoh.mode == "client":
            where = f"the Zenoh router at {zenoh.endpoint_text()} (session {zenoh.session_name})"
        elif zenoh is not None:
            protocol = zenoh.endpoint_text().partition("/")[0]
            where = f"Zenoh {protocol}/{where} (session {zenoh.session_name})"
        typer.echo(f"remote side listening on {where} for {duration_s:g} s (Ctrl-C stops)")

    with stop_on_signals() as stop:
        report = run_remote(
            remote_config,
            SimulatedUR3Config(),
            UdpConfig(bind_host=host, bind_port=port) if zenoh is None else zenoh,
            link,
            security,
            duration_s,
            stop=stop,
            ready=listening,
            perception=perception,
            physical=physical,
            real_robot=real_robot,
            record=_record_to(record, record_ros2),
            ros2=ros2_options,
        )
    if stop.is_set():
        typer.echo("stopped: writing what was measured")
    stats = report.stats
    _write_report(report, json_out, log_out)
    typer.echo(
        f"done: {stats.pose_frames_applied} poses applied of {stats.pose_frames_received} received, "
        f"servo at {report.servo_rate_hz:.0f} Hz, {stats.watchdog_holds} watchdog holds; "
        + _perception_line(report.perception)
        + (
            f"; video: {stats.video_frames_sent} frames, {stats.video_bytes_sent} B sent"
            if remote_config.video is not None
            else ""
        )
    )
    if stats.fault:
        typer.secho(f"fault: {stats.fault}; the robot was stopped", fg=typer.colors.RED, err=True)
        raise typer.Exit(3)


@app.command()
def report(
    recording: Annotated[
        Path, typer.Argument(help="A session recording (--record FILE.mcap).", exists=True, dir_okay=False)
    ],
    json_out: Annotated[
        Path | None, typer.Option("--json", help="Write the figures as JSON (the demo summary's keys).")
    ] = None,
    plot: Annotated[
        Path | None,
        typer.Option("--plot", help="Where the PNG of the plots goes (default: beside the file, .png)."),
    ] = None,
    no_plot: Annotated[bool, typer.Option("--no-plot", help="Only the figures, no PNG.")] = False,
) -> None:
    """A recorded session's figures (latency, loss, tracking, bytes), recomputed from its messages, and plots.

    A file cut short (its recorder killed) is read as far as it goes, and the report says what is missing.
    """
    import json

    from dualtwin.experiments.session_report import format_session_report, session_report
    from dualtwin.record.reader import read_recording

    recorded = read_recording(recording)
    figures = session_report(recorded)
    typer.echo(format_session_report(figures))
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(figures.to_json(), indent=2) + "\n")
        typer.echo(f"wrote {json_out}")
    if no_plot:
        return
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        message = "the plots need matplotlib: pip install 'dualtwin[report]'"
        if plot is not None:
            raise ConfigError(message) from None
        typer.echo(f"no plot: {message}")
        return
    from dualtwin.experiments.session_plot import plot_session

    out = plot_session(recorded, figures, plot if plot is not None else recording.with_suffix(".png"))
    typer.echo(f"wrote {out}")


eval_app = typer.Typer(
    help="Evaluations of the pipeline against the simulated world's ground truth.",
    no_args_is_help=True,
    rich_markup_mode="markdown",
)
app.add_typer(eval_app, name="eval")


FiguresJson = Annotated[Path | None, typer.Option("--json", help="Write the figures as JSON here.")]
DetectorFile = Annotated[
    Path | None, typer.Option("--detector", help="A YOLOv8 ONNX model (default: the shipped one).")
]
ClassesFile = Annotated[
    Path | None,
    typer.Option("--classes", help="Its class list: a .json model card or a .txt, one name a line."),
]


def _echo_figures(figures: dict, json_out: Path | None) -> None:
    """Print an evaluation's figures, one a line, and write them as JSON where asked."""
    import json

    width = max(len(k) for k in figures)
    for key, value in figures.items():
        typer.echo(f"  {key:<{width}}  {value}")
    if json_out is not None:
        json_out.write_text(json.dumps(figures, indent=2) + "\n")
        typer.echo(f"wrote {json_out}")


@eval_app.command("foreign")
def eval_foreign(
    scene: Annotated[
        Path,
        typer.Option(
            "--scene",
            help="Scene file with [[object]] tables (the foreign objects).",
            exists=True,
            dir_okay=False,
        ),
    ],
    frames: Annotated[int, typer.Option("--frames", help="Camera frames to run.")] = 100,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the camera noise and the robot's world.")] = 0,
    json_out: FiguresJson = None,
    cameras: Annotated[
        str | None,
        typer.Option(
            "--cameras",
            help="The scene's D415 cameras to use, comma-separated (e.g. d415,d415_side). Default: every "
            'camera of kind "d415" in the scene; with several, their clouds are fused, one per object.',
            show_default=False,
        ),
    ] = None,
    robot_motion_rad: Annotated[
        float,
        typer.Option(
            "--robot-motion-rad",
            help="Amplitude of the joint sweep the robot makes during the frames (rad); small for objects "
            "a few cm from the tool, which a large sweep would hit.",
        ),
    ] = 0.15,
    log_level: LogLevel = "warning",
    log_file: LogFile = None,
) -> None:
    """Run the foreign-object pipeline (simulated D415 vs DT2's render) and score it.

    Writes mask_iou_mean, mask_iou_min, centroid_error_mm_median, false_positive_clusters, fps,
    cpu_ms_per_frame (the process's CPU time a frame, median) and cloud_bytes_per_update; cameras, camera_fps
    (each camera's render and detector), and the fused clouds against the true surfaces:
    fused_surface_coverage_min/_mean (of what some camera sees, the part within 5 mm of the object's cloud),
    fused_points_off_surface_fraction_max/(all) (cloud points more than 5 mm off the object),
    fused_false_positive_clouds, fused_split_object_frames; mask_iou_per_object,
    centroid_error_mm_per_object/_max, the self-mask's measured widening (self_mask_px_median/_max) and
    silhouette residual (silhouette_residual_mm_median/_max), blind_spot_frames, hidden_object_frames and
    hidden_object_kept_fraction (of the frames an object was hidden from every camera, those it stayed an
    obstacle).
    """
    _start_logging(log_level, log_file)

    from dualtwin.experiments.foreign_eval import ForeignEvalConfig, run_foreign_eval

    scene_config = _load_scene(scene)
    physical = _load_physical(scene)
    names = tuple(n.strip() for n in cameras.split(",")) if cameras is not None else None
    config = ForeignEvalConfig(frames=frames, seed=seed, cameras=names, robot_motion_rad=robot_motion_rad)
    if not any(not o.known for o in scene_config.objects):
        raise ConfigError(f"{scene} has no foreign object ([[object]] with known = false) to look for")
    figures = run_foreign_eval(scene_config, config, progress=typer.echo, physical=physical)
    _echo_figures(figures, json_out)


@eval_app.command("known")
def eval_known(
    images: Annotated[
        int, typer.Option("--images", help="Frames to render, each with tools placed afresh.")
    ] = 200,
    seed: Annotated[
        int,
        typer.Option("--seed", help="Seed of the placements and the camera noise (not the training set's)."),
    ] = 7001,
    json_out: FiguresJson = None,
    detector_path: DetectorFile = None,
    classes_path: ClassesFile = None,
    scene: Annotated[
        Path | None, typer.Option("--scene", help="Scene file (default: the built-in scene).", dir_okay=False)
    ] = None,
    perfect_boxes: Annotated[
        bool,
        typer.Option(
            "--perfect-boxes", help="Use the true boxes instead of the model's: score the 3D pose alone."
        ),
    ] = False,
    log_level: LogLevel = "warning",
    log_file: LogFile = None,
) -> None:
    """Score the known-tool detector on freshly rendered frames of randomly placed catalogue tools.

    Writes map50, map50_95, ap50_per_class, position_error_mm_median, position_error_mm_p95,
    yaw_error_deg_median, fps and update_bytes_per_s.
    """
    _start_logging(log_level, log_file)

    from dualtwin.experiments.known_eval import KnownEvalConfig, run_known_eval
    from dualtwin.perception.known import KnownToolDetector

    detector = KnownToolDetector.from_files(detector_path, classes_path)
    config = KnownEvalConfig(images=images, seed=seed, perfect_boxes=perfect_boxes)
    report = run_known_eval(
        _load_scene(scene), detector, config, physical=_load_physical(scene), progress=typer.echo
    )
    figures = report.to_json()
    typer.echo(f"{report.images} images, {report.truth_boxes} true boxes, {report.matched} matched at ≥ 0.9")
    _echo_figures(figures, json_out)


@eval_app.command("dataset")
def eval_dataset(
    data: Annotated[
        Path,
        typer.Option(
            "--data", help="A `dualtwin dataset` folder (images/, labels/, dataset.json).", file_okay=False
        ),
    ],
    split: Annotated[
        str, typer.Option("--split", help="Which split to score: val (the held-out one) or train.")
    ] = "val",
    json_out: FiguresJson = None,
    detector_path: DetectorFile = None,
    classes_path: ClassesFile = None,
    log_level: LogLevel = "warning",
    log_file: LogFile = None,
) -> None:
    """Score the known-tool detector on a dataset folder's labelled images, as training validates.

    Runs the model on onnxruntime (no torch): writes images, truth_boxes, map50, map50_95, ap50_per_class,
    map50_class_agnostic (the wrong tool's name forgiven: what confusion costs) and by_size (mAP50 of the
    boxes whose side is under 16, 16 to 32, and 32 pixels or more, the others ignored).
    """
    _start_logging(log_level, log_file)

    from dualtwin.experiments.dataset_eval import run_dataset_eval
    from dualtwin.perception.known import KnownToolDetector

    if split not in ("val", "train"):
        raise ConfigError(f"--split must be val or train, got {split!r}")
    detector = KnownToolDetector.from_files(detector_path, classes_path)
    report = run_dataset_eval(data, detector, split=split, progress=typer.echo)
    figures = report.to_json()
    typer.echo(f"{report.images} images, {report.truth_boxes} true boxes ({split} split of {data})")
    _echo_figures(figures, json_out)


@eval_app.command("faults")
def eval_faults(
    json_out: Annotated[Path, typer.Option("--json", help="Write the figures as JSON here.", dir_okay=False)],
    seed: Annotated[
        int, typer.Option("--seed", help="Seed of the link's losses, the forged poses and the robot's world.")
    ] = 0,
    only: Annotated[
        str | None,
        typer.Option(
            "--only", help="Run only these scenarios, comma-separated (e.g. link_cut_2s,rmpflow_nan)."
        ),
    ] = None,
    quick: Annotated[
        bool,
        typer.Option(
            "--quick",
            help="Short runs, the faults early; without --only, the short set (a link cut, an RMPflow NaN).",
        ),
    ] = False,
    log_level: LogLevel = "error",
    log_file: LogFile = None,
) -> None:
    """Inject faults into the demo and score the robot from the simulated world's ground truth.

    Scenarios: loss 0–30 %, bursts, reordering, duplication, a 2 s link cut, the remote side restarted,
    10⁵ forged poses at up to 10 m/s (on an unauthenticated link on purpose: they test the safety
    layer), an on-path attacker on the authenticated link (link_attacks: forged, replayed, hijacking and
    malformed datagrams at both ends, and the whole session replayed into a restarted remote), RMPflow
    and driver faults, a deadman release (on the lock-step demo, seeded), and the operator side or the
    remote side SIGKILLed (real processes, the robot in a process of its own). Per scenario under
    `scenarios.NAME`, and the worst over all at the top level: geofence_violations, max_tip_speed_m_s,
    max_tip_step_mm, max_hold_latency_ms, resync_jumps, faults_injected, faults_stopped,
    stylus_force_max_n, tracking_rms_mm, forged_accepted, replayed_accepted, hijack_accepted,
    malformed_crashes (null where no scenario attacked the link); `not_run` lists the scenarios that
    cannot run yet, and why.
    """
    _start_logging(log_level, log_file)
    import json

    from dualtwin.experiments.fault_eval import run_fault_eval

    names = [name.strip() for name in only.split(",") if name.strip()] if only else None
    report = run_fault_eval(seed=seed, only=names, quick=quick, progress=typer.echo)
    figures = report.worst.to_json()
    width = max(len(k) for k in figures)
    typer.echo("worst over all scenarios:")
    for key, value in figures.items():
        typer.echo(f"  {key:<{width}}  {value}")
    for name, why in report.not_run.items():
        typer.echo(f"not run: {name}: {why}")
    json_out.write_text(json.dumps(report.to_json(), indent=2) + "\n")
    typer.echo(f"wrote {json_out} ({report.wall_s:g} s)")


# --- issue 14: the paper's experiments (`dualtwin experiment ...`) -------------------------------------
experiment_app = typer.Typer(
    help="The paper's experiments on simulated participants, on the lock-step clock (faster than real time).",
    no_args_is_help=True,
    rich_markup_mode="markdown",
)
app.add_typer(experiment_app, name="experiment")

ExperimentJson = Annotated[Path | None, typer.Option("--json", help="Write the results as JSON here.")]
ExperimentOut = Annotated[
    Path | None, typer.Option("--out", help="Write the figures (PNG) and report.md section here.")
]
ExperimentQuick = Annotated[
    bool,
    typer.Option("--quick", help="The short variant: the spiral's first turn, 2 participants (scaling: 1)."),
]
ExperimentParticipants = Annotated[
    int, typer.Option("--participants", help="Simulated participants (constants drawn from the literature).")
]
ExperimentSeed = Annotated[
    int, typer.Option("--seed", help="Seed of the participants, the link and the world.")
]
ExperimentWorkers = Annotated[
    int | None, typer.Option("--workers", help="Processes running the runs (default: the machine's cores).")
]


def _experiment_progress(label: str, fraction: float) -> None:
    typer.echo(f"{label}: {100 * fraction:5.1f} % of the runs done")


def _experiment_outputs(result, json_out: Path | None, out: Path | None, name: str) -> None:
    import json

    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(result.to_json(), indent=2) + "\n")
        typer.echo(f"wrote {json_out}")
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        figures = result.figures(out)
        (out / f"{name}.md").write_text(result.markdown())
        typer.echo(f"wrote {len(figures)} figure(s) and {name}.md under {out}")


@experiment_app.command("spiral")
def experiment_spiral(
    json_out: ExperimentJson = None,
    out: ExperimentOut = None,
    quick: ExperimentQuick = False,
    participants: ExperimentParticipants = 10,
    seed: ExperimentSeed = 0,
    workers: ExperimentWorkers = None,
    scene: SceneOption = None,
    log_level: LogLevel = "error",
    log_file: LogFile = None,
) -> None:
    """The spiral task: video or twin feedback × RTT 1 or 100 ms, each simulated participant once in each.

    Per condition (means and 95 % intervals): deviation_rms_mm, deviation_max_mm, strays, overshoots,
    completion_s, uplink_bytes, downlink_bytes; a PNG of every drawing with --out.
    """
    _start_logging(log_level, log_file)
    from dualtwin.experiments.spiral import SpiralOptions, condition_key, run_spiral

    options = SpiralOptions(
        participants=participants, seed=seed, quick=quick, workers=workers, scene=_load_scene(scene)
    )
    result = run_spiral(options, progress=_experiment_progress)
    summary = result.to_json()
    for feedback in options.feedbacks:
        for rtt in options.rtts_ms:
            c = summary[condition_key(feedback, rtt)]
            typer.echo(
                f"{condition_key(feedback, rtt):>12}: RMS {c['deviation_rms_mm']:.3f} mm, max "
                f"{c['deviation_max_mm']:.2f} mm, strays {c['strays']:.1f}, "
                f"overshoots {c['overshoots']:.1f}, "
                f"{c['completion_s']:.1f} s, up {c['uplink_bytes']:,.0f} B, down {c['downlink_bytes']:,.0f} B"
            )
    typer.echo(f"goals: {summary['goals']} ({result.wall_s:.0f} s)")
    _experiment_outputs(result, json_out, out, "spiral")


@experiment_app.command("scaling")
def experiment_scaling(
    json_out: ExperimentJson = None,
    out: ExperimentOut = None,
    quick: ExperimentQuick = False,
    participants: ExperimentParticipants = 10,
    seed: ExperimentSeed = 0,
    workers: ExperimentWorkers = None,
    mechanism: Annotated[
        str,
        typer.Option(
            "--mechanism",
            help="What sets the operator's speed: hand_speed (it keeps its hand speed: time ∝ ratio) or "
            "visual_width (the path's width as seen: no change).",
        ),
    ] = "hand_speed",
    practised: Annotated[
        bool,
        typer.Option(
            "--practised/--novice",
            help="The operator has learned the system's lag, as the paper's expert had (default), or not, "
            "as the spiral task's participants.",
        ),
    ] = True,
    scene: SceneOption = None,
    log_level: LogLevel = "error",
    log_file: LogFile = None,
) -> None:
    """Motion scaling: micro, normal and macro, with the paper's 1 kHz pose stream and with send-on-delta.

    Per mode: completion_s, bytes (the 1 kHz stream's uplink), bytes_send_on_delta, deviation_rms_mm, and
    the ratios over normal beside the paper's table.
    """
    _start_logging(log_level, log_file)
    from dualtwin.experiments.scaling import PAPER_TABLE, ScalingOptions, run_scaling

    options = ScalingOptions(
        participants=participants,
        seed=seed,
        quick=quick,
        workers=workers,
        speed_mechanism=mechanism,
        practised=practised,
        scene=_load_scene(scene),
    )
    result = run_scaling(options, progress=_experiment_progress)
    summary = result.to_json()
    for mode in options.modes:
        m, paper = summary[mode], PAPER_TABLE[mode]
        typer.echo(
            f"{mode:>7}: {m['completion_s']:.2f} s, {m['bytes']:,.0f} B at 1 kHz, "
            f"{m.get('bytes_send_on_delta') or 0:,.0f} B send-on-delta, RMS {m['deviation_rms_mm']:.3f} mm "
            f"(paper: {paper['completion_s']} s, {paper['kilobytes']} KB)"
        )
    typer.echo(f"goals: {summary['goals']} ({result.wall_s:.0f} s)")
    _experiment_outputs(result, json_out, out, "scaling")


@experiment_app.command("all")
def experiment_all(
    out: Annotated[
        Path, typer.Option("--out", help="Write report.md, results.json and the figures (PNG) here.")
    ],
    quick: Annotated[
        bool, typer.Option("--quick", help="The short variant of every part (the tests' run: ~80 CPU-s).")
    ] = False,
    participants: Annotated[
        int | None,
        typer.Option(
            "--participants", help="Simulated participants per condition (default: each part's, 10)."
        ),
    ] = None,
    seed: ExperimentSeed = 0,
    workers: ExperimentWorkers = None,
    tlx_db: Annotated[
        Path | None,
        typer.Option(
            "--tlx-db",
            help="A NASA-TLX study's database (dualtwin tlx --db): its report goes beside the model's.",
            dir_okay=False,
        ),
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress bar on stderr.")] = False,
    log_level: LogLevel = "error",
    log_file: LogFile = None,
) -> None:
    """Every experiment in turn (spiral, scaling, bandwidth), with a progress bar, into one report.

    Writes `OUT/report.md` (the tables and figures), `OUT/results.json` (`spiral.<feedback>_<rtt>ms.*`,
    `scaling.<mode>.*`, `bandwidth.*`, and `run`: the commit, the options, each part's wall time) and each
    part's PNGs. The full run: about 1,100 CPU-s (9 min 27 s on two quiet cores of a 2.45 GHz AMD EPYC
    VM); `--quick` about 80 CPU-s (47 s).
    """
    _start_logging(log_level, log_file)
    from dualtwin.experiments.report import AllOptions, ProgressBar, run_all

    options = AllOptions(quick=quick, seed=seed, participants=participants, tlx_db=tlx_db, workers=workers)
    report = run_all(options, progress=None if quiet else ProgressBar())
    written = report.write(out)
    data = report.to_json()
    for key in report.results:
        part = data[key]
        found = part["goals"] if "goals" in part else part.get("ratio")
        what = "goals" if "goals" in part else "video/coordinates" if "ratio" in part else ""
        typer.echo(f"{key}: {report.wall_s[key]:.0f} s" + (f"; {what} {found}" if what else ""))
    total_s = report.total_wall_s
    typer.echo(
        f"wrote {len(written)} files under {out}: report.md, results.json and figures ({total_s:.0f} s)"
    )


# -- NASA-TLX (`dualtwin tlx`, `tlx plan`, `tlx report`) ----------------------------------------------

tlx_app = typer.Typer(rich_markup_mode="markdown")  # its help is the callback's docstring
app.add_typer(tlx_app, name="tlx")

TlxDb = Annotated[
    Path | None,
    typer.Option(
        "--db",
        help="The study's SQLite file (created on first use). Default: $XDG_DATA_HOME/dualtwin/tlx.sqlite "
        "(~/.local/share/dualtwin/tlx.sqlite).",
        dir_okay=False,
    ),
]
TLX_PORT = 8091  # console/tlx_server.py DEFAULT_TLX_PORT, without importing the console for --help


def _tlx_store(db: Path | None):
    from dualtwin.experiments.tlx_store import TlxStore, default_db_path

    return TlxStore(db if db is not None else default_db_path())


def _tlx_ask(prompt: str, parse):
    def value_proc(text: str):
        try:
            return parse(text)
        except ConfigError as exc:
            raise typer.BadParameter(str(exc)) from None

    return typer.prompt(prompt, value_proc=value_proc)


def _tlx_scores_line(stored) -> str:
    weighted = "" if stored.weighted_score is None else f", weighted {stored.weighted_score:.2f}"
    return (
        f"stored {stored.participant} / {stored.condition} (position {stored.position}, scale "
        f"{stored.scale.low}–{stored.scale.high}): raw {stored.raw_score:.2f}{weighted}"
    )


def _tlx_form(participant: str, condition: str, weights: bool, scale):
    from dualtwin.console.tlx_page import TlxForm
    from dualtwin.experiments.tlx import (
        PAIR_QUESTION,
        SUBSCALES,
        pair_field,
        presentation_order,
        rating_field,
    )

    pairs = presentation_order(participant, condition) if weights else None
    return TlxForm(
        heading=f"NASA-TLX: participant {participant}, condition {condition}",
        subscales=SUBSCALES,
        values=scale.values,
        rating_fields={s.key: rating_field(s.key) for s in SUBSCALES},
        pairs=pairs,
        pair_fields=tuple(pair_field(p) for p in pairs or ()),
        pair_question=PAIR_QUESTION,
    )


@tlx_app.callback(invoke_without_command=True)
def tlx(
    ctx: typer.Context,
    participant: Annotated[
        str | None,
        typer.Option(
            "--participant", "-p", help="The participant's pseudonymous id (e.g. P07; never a name)."
        ),
    ] = None,
    condition: Annotated[
        str | None,
        typer.Option(
            "--condition",
            "-c",
            help="The condition just done (e.g. twin_100ms). Default: the next one of the participant's "
            "plan (`tlx plan --db`) not yet answered.",
        ),
    ] = None,
    scale: Annotated[
        int, typer.Option("--scale", help="100: the standard 0–100 in steps of 5; 7: the paper's 1–7.")
    ] = 100,
    weights: Annotated[
        bool,
        typer.Option("--weights/--no-weights", help="Also ask the 15 pairwise comparisons (weighted TLX)."),
    ] = False,
    db: TlxDb = None,
    position: Annotated[
        int | None,
        typer.Option(
            "--position",
            help="The order in which the participant met this condition (1 = first). Default: the plan's, "
            "else one after the participant's questionnaires so far.",
        ),
    ] = None,
    replace: Annotated[
        bool, typer.Option("--replace", help="Replace a stored questionnaire without asking.")
    ] = False,
    console: Annotated[
        bool,
        typer.Option("--console", help="Serve the questionnaire in the browser (print its URL) instead."),
    ] = False,
    console_host: ConsoleHost = "127.0.0.1",
    console_port: Annotated[int, typer.Option("--console-port", help="The page's port.")] = TLX_PORT,
) -> None:
    """NASA-TLX: ask a participant after a condition (`tlx -p P07 -c twin_100ms`), plan the order of
    the conditions (`tlx plan`), report the scores and tests (`tlx report`).

    The six ratings in the terminal (typer prompts; answers may come from a pipe, one a line), or with
    --console on a web page; with --weights the 15 pairwise comparisons too. A bad answer is asked
    again. The answers are committed to the SQLite file (--db) when the questionnaire completes.
    """
    if ctx.invoked_subcommand is not None:
        return
    import dataclasses

    from dualtwin.experiments.tlx import TlxAnswers, TlxScale, check_name
    from dualtwin.experiments.tlx_store import TlxExists

    if participant is None:
        raise ConfigError(
            "give --participant ID (a pseudonym such as P07), or a command: tlx plan, tlx report"
        )
    check_name("participant id", participant)
    tlx_scale = TlxScale(points=scale)
    if position is not None and position < 1:
        raise ConfigError(f"--position counts from 1 (the first condition met), got {position}")
    store = _tlx_store(db)
    typer.echo(f"database: {store.path}")
    if condition is None:
        condition = store.next_condition(participant)
        if condition is None:
            raise ConfigError(
                f"give --condition: {participant} has no planned condition left to answer in {store.path}"
            )
        typer.echo(f"condition: {condition} (the next of {participant}'s plan)")
    check_name("condition", condition)
    if store.exists(participant, condition) and not replace:
        try:
            replace = typer.confirm(
                f"{participant} has already answered for {condition}. Replace those answers?", default=False
            )
        except typer.Abort:
            raise ConfigError("no answer to the question whether to replace: nothing changed") from None
        if not replace:
            typer.echo("kept the stored answers; nothing changed")
            return
    if position is None:
        position = store.position_for(participant, condition)
    taken = store.position_taken_by(participant, position, condition)
    if taken is not None:  # said now, before the participant answers in vain
        raise ConfigError(
            f"{participant} met {taken} at position {position} already: give the position at which they met "
            f"{condition} with --position"
        )
    unfinished = f"nothing was stored for {participant} / {condition}"
    if console:
        from dualtwin.console.tlx_server import TlxPageOptions, TlxPageServer
        from dualtwin.experiments.tlx import answers_from_fields

        stored_box: list[TlxAnswers] = []

        def submit(fields: dict[str, str]) -> str:
            answers = answers_from_fields(
                fields, participant=participant, condition=condition, scale=tlx_scale, weights=weights
            )
            answers = dataclasses.replace(answers, position=position)
            stored_box.append(store.save(answers, replace=replace))
            return "Your answers are saved. You may close this page."

        options = TlxPageOptions(host=console_host, port=console_port)
        with TlxPageServer(options, _tlx_form(participant, condition, weights, tlx_scale), submit) as server:
            typer.echo(f"questionnaire: open {server.url} (waiting for it to be submitted; Ctrl-C stops)")
            try:
                server.wait()
            except KeyboardInterrupt:
                raise ConfigError(f"stopped before the questionnaire was submitted: {unfinished}") from None
        stored = stored_box[0]
    else:
        from dualtwin.experiments.tlx_terminal import ask_questionnaire

        try:
            answers = ask_questionnaire(participant, condition, tlx_scale, weights, _tlx_ask, typer.echo)
        except typer.Abort:
            raise ConfigError(
                f"the questionnaire was not finished (input ended or interrupted): {unfinished}"
            ) from None
        try:
            stored = store.save(dataclasses.replace(answers, position=position), replace=replace)
        except TlxExists as exc:
            raise ConfigError(str(exc)) from None
    typer.echo(_tlx_scores_line(stored))


@tlx_app.command("plan")
def tlx_plan(
    participants: Annotated[int, typer.Option("--participants", "-n", help="How many participants.")],
    conditions: Annotated[
        str, typer.Option("--conditions", help="The conditions, comma-separated (e.g. video_1ms,twin_1ms).")
    ],
    prefix: Annotated[
        str, typer.Option("--prefix", help="The participant ids' prefix (P → P01, P02, …).")
    ] = "P",
    db: Annotated[
        Path | None,
        typer.Option(
            "--db", help="Also store the plan here, so `dualtwin tlx` knows each order.", dir_okay=False
        ),
    ] = None,
    replace: Annotated[
        bool, typer.Option("--replace", help="Replace a participant's stored plan that differs.")
    ] = False,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the plan as JSON here.")] = None,
) -> None:
    """Print a counterbalanced order of the conditions per participant (a balanced Latin square).

    Even n: n orders, each condition in each position once and after each other condition once. Odd n:
    the square and its mirror image, 2n orders. Participants take the orders in turn; the plan is fully
    balanced when their number is a multiple of the orders', and says so when it is not.
    """
    import json

    from dualtwin.experiments.tlx_plan import make_plan

    plan = make_plan([c.strip() for c in conditions.split(",") if c.strip()], participants, prefix)
    typer.echo(plan.table())
    typer.echo(plan.note())
    if db is not None:
        store = _tlx_store(db)
        store.save_plan(plan, replace=replace)
        typer.echo(f"stored the plan in {store.path}")
    if json_out is not None:
        json_out.write_text(json.dumps(plan.to_json(), indent=2) + "\n")
        typer.echo(f"wrote {json_out}")


@tlx_app.command("report")
def tlx_report(
    db: TlxDb = None,
    json_out: Annotated[
        Path | None, typer.Option("--json", help="Write the scores and tests as JSON here.", dir_okay=False)
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            help="Write the radar chart, the paired plot and report.md in this folder.",
            file_okay=False,
        ),
    ] = None,
    scale: Annotated[
        int | None,
        typer.Option("--scale", help="Report this scale's questionnaires (100 or 7) where both are stored."),
    ] = None,
    conditions: Annotated[
        str | None,
        typer.Option("--conditions", help="Report these conditions, in this order (comma-separated)."),
    ] = None,
) -> None:
    """Report the stored questionnaires: raw and weighted TLX per participant and condition, paired
    Wilcoxon signed-rank tests between conditions (exact p, Holm-adjusted), the radar chart per condition.

    JSON keys: scale, participants, conditions.<name>.{n, raw_mean, raw_sd, weighted_mean, weighted_sd,
    n_weighted, subscales}, scores[], comparisons[] (a, b, measure, mean_a, mean_b, n_pairs, n_nonzero,
    w_plus, w_minus, statistic, p_exact, median_difference, ties, p_holm), raw_by_position.
    """
    import json

    from dualtwin.experiments.tlx_report import build_tlx_report

    store = _tlx_store(db)
    names = [c.strip() for c in conditions.split(",") if c.strip()] if conditions else None
    report = build_tlx_report(store.questionnaires(), scale=scale, conditions=names)
    typer.echo(report.summary_text())
    if json_out is not None:
        json_out.write_text(json.dumps(report.to_json(), indent=2) + "\n")
        typer.echo(f"wrote {json_out}")
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        for path in report.figures(out):
            typer.echo(f"wrote {path}")
        (out / "report.md").write_text(report.markdown())
        typer.echo(f"wrote {out / 'report.md'}")


# --- `dualtwin experiment bandwidth` (experiments/bandwidth.py) ------------------------------------------


def experiment_bandwidth(
    json_out: Annotated[
        Path | None, typer.Option("--json", help="Write the figures as JSON here.", dir_okay=False)
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            help="Write the figures (bandwidth.png, bandwidth_bytes.png; matplotlib) and bandwidth.md here.",
            file_okay=False,
        ),
    ] = None,
    quick: Annotated[
        bool, typer.Option("--quick", help="A 2 s run, perception at 5 Hz (the tests' variant).")
    ] = False,
    seed: Annotated[
        int, typer.Option("--seed", help="Seed of the cameras' noise and the robot's world.")
    ] = 0,
    duration_s: Annotated[
        float | None,
        typer.Option("--duration", help="Simulated seconds to run (default 20, or 2 with --quick).", min=1.0),
    ] = None,
    scene: Annotated[
        Path | None,
        typer.Option(
            "--scene",
            help="A scene file (table, sheet, cameras, [[object]] tables) instead of the built-in scene "
            "(three known tools and two foreign objects in the camera's view); its [physical] table sets "
            "the robot's world.",
            exists=True,
            dir_okay=False,
        ),
    ] = None,
    encoder: Annotated[
        str | None,
        typer.Option(
            "--encoder",
            help="The video's FFmpeg encoder: libx264, libvpx-vp9 or libsvtav1. Default: the first of "
            "them that PyAV's FFmpeg has.",
        ),
    ] = None,
    detector: DetectorModel = None,
    classes: DetectorClasses = None,
    no_detector: NoDetector = False,
    log_level: LogLevel = "warning",
    log_file: LogFile = None,
) -> None:
    """Send the same scene two ways and count the bytes: as video, and as coordinates.

    One lock-step run, the robot tracing the spiral, with known tools and foreign objects in the D415's
    view. Video: its colour frames (640×480, 30 fps) through H.264 (PyAV; CRF 23, zerolatency, a keyframe
    a second) and as JPEG frames, cut into 1,500 B packets. Coordinates: the object updates and point
    clouds the remote side sent on the link. Sizes per packet on the wire: UDP payload + 28 B (IPv4 and
    UDP headers), at least 46 B (Ethernet's minimum payload). Writes video_bytes, coordinate_bytes and
    ratio (video over coordinates), with each approach's packets, sizes and inter-arrival times.
    """
    _start_logging(log_level, log_file)
    import json

    from dualtwin.experiments.bandwidth import BANDWIDTH_SCENE, BandwidthOptions, run_bandwidth

    scene_config = _load_scene(scene) if scene is not None else BANDWIDTH_SCENE
    known = _known_tools(detector, classes, no_detector, perception_on=True)
    options = BandwidthOptions(
        quick=quick,
        duration_s=duration_s,
        seed=seed,
        scene=scene_config,
        physical=_load_physical(scene),
        known_tools=known,
        encoder=encoder,
    )
    shown = [-1.0]

    def progress(label: str, fraction: float) -> None:
        if fraction - shown[0] >= 0.1 or fraction >= 1.0:
            shown[0] = fraction
            typer.echo(f"  {label}: {100 * fraction:.0f} %")

    result = run_bandwidth(options, progress=progress)
    figures = result.to_json()
    for stream in (result.video, result.jpeg, result.coordinates):
        s = stream.stats
        typer.echo(
            f"  {stream.label:<40} {s.packets:>7} packets  {s.size_mean_bytes:>7.1f} B mean  "
            f"{s.bytes:>10} B  {s.rate_kbit_s:>9.1f} kbit/s"
        )
    ratio = figures["ratio"]
    typer.echo(
        f"ratio (video over coordinates, wire bytes): {'none sent' if ratio is None else f'{ratio:g}×'}"
    )
    typer.echo("sizes: UDP payload + 28 B (IPv4 + UDP headers), at least 46 B (Ethernet's minimum payload)")
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(figures, indent=2) + "\n")
        typer.echo(f"wrote {json_out}")
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "bandwidth.md").write_text(result.markdown())
        for path in result.figures(out):
            typer.echo(f"wrote {path}")
        typer.echo(f"wrote {out / 'bandwidth.md'}")


experiment_app.command("bandwidth")(experiment_bandwidth)
# --- end of `dualtwin experiment bandwidth` ---------------------------------------------------------------


@app.command()
def replay(
    recording: Annotated[
        Path, typer.Argument(help="A session recording (--record FILE.mcap).", exists=True, dir_okay=False)
    ],
    speed: Annotated[
        float,
        typer.Option("--speed", help="Times the recorded pace (2: twice as fast; 0: as fast as it runs)."),
    ] = 1.0,
    start_s: Annotated[
        float,
        typer.Option(
            "--start-s",
            help="Show the session from this many seconds in (DT1 is re-run up to there, unpaced).",
        ),
    ] = 0.0,
    loop: Annotated[bool, typer.Option("--loop", help="Start again at the end, until Ctrl-C.")] = False,
    scene: Annotated[
        Path | None,
        typer.Option(
            "--scene",
            help="The scene file the session ran on, instead of the recorded scene (needed where the file "
            "holds no operator config).",
            exists=True,
            dir_okay=False,
        ),
    ] = None,
    headless: Annotated[
        bool, typer.Option("--headless", help="No console: replay, check DT1, print the summary.")
    ] = False,
    console: ConsoleFlag = None,
    console_host: ConsoleHost = "127.0.0.1",
    console_port: ConsolePort = CONSOLE_PORT,
    json_out: Annotated[
        Path | None, typer.Option("--json", help="Write the replay's report as JSON.")
    ] = None,
) -> None:
    """Replay a recorded session into the browser console: DT1, the robot, clouds, tools, video, readouts.

    The operator side is run again on what it recorded (the stylus samples of loop 1, every datagram at
    the tick it came in), so the console shows what the operator saw. Read-only: the console's controls
    move nothing, and nothing is sent. At the end it prints how far the re-run DT1 is from the recorded
    one (a fraction of a micrometre when the file holds all the session's inputs). A file cut short
    replays what it has.
    """
    import contextlib
    import json

    from dualtwin.record.reader import read_recording
    from dualtwin.runtime.signals import stop_on_signals
    from dualtwin.sides.replay_inputs import operator_config
    from dualtwin.sides.session_replay import ReplayOptions, loop1_rows, replay_recording
    from dualtwin.twin.scene_file import load_scene_file

    recorded = read_recording(recording)
    loop1_rows(recorded)  # a file with nothing to replay says so before a console starts
    options = ReplayOptions(
        speed=speed, start_s=start_s, scene=load_scene_file(scene) if scene is not None else None
    )
    config, _ = operator_config(recorded, options.scene)
    session = None
    if console if console is not None else not headless:
        from dualtwin.console import ConsoleOptions, ConsoleSession

        session = ConsoleSession(
            ConsoleOptions(
                host=console_host,
                port=console_port,
                replay_of=recording.name,
                video_panel="/operator/video" in recorded.topics,
            ),
            config.scene,
        )
    with contextlib.ExitStack() as stack:
        if session is not None:
            stack.enter_context(session)
            typer.echo(f"console: open {session.url} (a replay: read-only)")
        stop = stack.enter_context(stop_on_signals())
        while True:
            report = replay_recording(
                recorded,
                options,
                console=session.channels if session is not None else None,
                stop=stop,
                progress=None if headless else typer.echo,
            )
            if not loop or stop.is_set():
                break
    typer.echo("")
    for line in report.lines():
        typer.echo(line)
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(report.to_json(), indent=2) + "\n")
        typer.echo(f"wrote {json_out}")


@app.command()
def calibrate(
    json_out: Annotated[
        Path,
        typer.Option("--json", help="Write the estimate here (base_offset_m, base_offset_deg, cameras)."),
    ],
    scene: SceneOption = None,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the simulated cameras' noise.")] = 0,
    log_level: LogLevel = "warning",
    log_file: LogFile = None,
) -> None:
    """Register the cell: estimate the robot base's offset and each camera's extrinsics.

    A ChArUco board is laid on the table; the cameras find it (their poses, by PnP), then the robot moves
    through a few poses and DT2's rendered robot is fitted to the cameras' depth (the base, by ICP). On
    the simulated cell the scene file's [physical] offsets are the truth, and the errors are shown. The
    JSON has exactly base_offset_m, base_offset_deg (table frame) and cameras.<name>.{pose_offset_m,
    pose_offset_deg}; `remote --calibration`, `operator --calibration` read it.
    """
    _start_logging(log_level, log_file)
    import json

    from dualtwin.perception.calibration import format_calibration
    from dualtwin.perception.calibration_sim import calibrate_simulated_cell

    scene_config = _load_scene(scene)
    physical = _load_physical(scene)
    names = tuple(c.name for c in scene_config.cameras)
    physical.world_variant(scene_config)  # a [physical.cameras] name the scene lacks fails here, clearly
    typer.echo(
        f"DualTwin calibrate: the simulated cell, cameras {', '.join(names)}, a ChArUco board on the table"
    )
    result = calibrate_simulated_cell(scene_config, physical, seed=seed)
    typer.echo(format_calibration(result, physical.as_calibration(names)))
    json_out.parent.mkdir(parents=True, exist_ok=True)
    json_out.write_text(json.dumps(result.to_json(), indent=2) + "\n")
    typer.echo(f"wrote {json_out}")


def main() -> None:
    """Entry point for `python -m dualtwin`."""
    sys.exit(app())


if __name__ == "__main__":
    main()
