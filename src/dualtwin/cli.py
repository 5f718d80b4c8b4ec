"""The `dualtwin` command. A thin edge: parse, build configs, call one function."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from dualtwin.errors import DualTwinError

app = typer.Typer(
    name="dualtwin",
    help="DualTwin: robot teleoperation through a dual digital twin (UR3, Geomagic Touch, RealSense).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

SceneOption = Annotated[
    Path | None,
    typer.Option(
        "--scene",
        help="A TOML file overriding the default scene (table, sheet, spiral, cameras).",
        exists=True,
        dir_okay=False,
    ),
]


def _load_scene(path: Path | None):
    from dualtwin.config import load_toml
    from dualtwin.twin.scene_config import SceneConfig

    return load_toml(SceneConfig, path) if path else SceneConfig()


def _fail(exc: Exception) -> None:
    typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
    raise typer.Exit(2)


@app.command()
def doctor() -> None:
    """Report what this machine can do: rendering backend and each hardware extra, with what to do."""
    from dualtwin.doctor import format_report, run_checks

    checks = run_checks()
    typer.echo(format_report(checks))
    if any(c.required and not c.ok for c in checks):
        raise typer.Exit(1)


@app.command()
def snapshot(
    out: Annotated[Path, typer.Option("--out", help="PNG file to write.")] = Path("snapshot.png"),
    scene: SceneOption = None,
    spheres: Annotated[bool, typer.Option("--spheres", help="Draw RMPflow's collision spheres.")] = False,
) -> None:
    """Render the scene from the D415 (colour and depth) and an overview camera into one PNG."""
    from dualtwin.twin.snapshot import render_snapshot

    try:
        path = render_snapshot(out, _load_scene(scene), show_spheres=spheres)
    except (DualTwinError, ValueError) as exc:
        _fail(exc)
    typer.echo(f"wrote {path} (D415 colour | D415 depth | overview)")


@app.command()
def demo(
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
) -> None:
    """Draw the printed spiral: DT1 runs RMPflow at 1 kHz and the simulated physical UR3 follows at 500 Hz.

    No hardware needed. The network between the two sides comes with the next release of the demo.
    """
    from dualtwin.experiments.spiral_trace import TraceConfig, draw_ink_on_sheet, run_spiral_trace

    try:
        scene_config = _load_scene(scene)
        trace = TraceConfig(speed_m_s=speed_mm_s / 1000, max_duration_s=duration_s)
    except (DualTwinError, ValueError) as exc:
        _fail(exc)
    typer.echo(
        "DualTwin demo: DT1 (the operator's twin) draws the spiral; the physical UR3 follows its joints."
    )
    summary = run_spiral_trace(scene_config, trace, report=typer.echo)
    typer.echo("")
    rows = summary.rows()
    width = max(len(label) for label, _ in rows)
    typer.echo("Summary")
    for label, value in rows:
        typer.echo(f"  {label:<{width}}  {value}")
    if drawing is not None:
        path = draw_ink_on_sheet(scene_config, summary.ink_xy_m, drawing)
        typer.echo(f"\nwrote {path}: the printed spiral with the physical pen's ink in red")


def main() -> None:
    """Entry point for `python -m dualtwin`."""
    sys.exit(app())


if __name__ == "__main__":
    main()
