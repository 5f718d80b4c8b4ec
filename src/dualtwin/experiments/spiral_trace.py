"""`dualtwin trace`: DT1 draws the printed spiral with RMPflow, the simulated physical UR3 follows.

No network and no sides: DT1's joint targets go straight to the physical robot's servo stream at
500 Hz, as fast as it computes (faster than real time). The summary compares where the physical pen
inked the paper with the printed path.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from dualtwin.errors import ConfigError
from dualtwin.motion.rmpflow import RmpFlow
from dualtwin.robot.simulated import SimulatedUR3
from dualtwin.sim.variant import PhysicalVariant
from dualtwin.sim.world import PhysicalWorld
from dualtwin.twin.scene import SHEET_THICKNESS_M
from dualtwin.twin.scene_config import SceneConfig
from dualtwin.twin.spiral import distance_to_spiral, printed_sheet_image, spiral_points
from dualtwin.twin.twin import DigitalTwin

# Commanding the tip this far into the paper keeps the pen on it with about 1 N (the held pen gives
# along its axis, PEN_STIFFNESS_N_PER_M), so small tracking errors never lift it.
PRESS_DEPTH_M = 0.0025
LIFT_HEIGHT_M = 0.02


@dataclass(frozen=True, kw_only=True)
class TraceConfig:
    """How the demo draws: speed along the spiral, control rates, and how often it reports."""

    speed_m_s: float = 0.02
    control_rate_hz: float = 1000.0
    servo_rate_hz: float = 500.0
    approach_s: float = 1.5
    report_every_s: float = 2.0
    max_duration_s: float | None = None

    def __post_init__(self) -> None:
        if not 0.001 <= self.speed_m_s <= 0.25:
            raise ConfigError(f"speed_m_s must be in [0.001, 0.25] m/s, got {self.speed_m_s}")
        if self.control_rate_hz % self.servo_rate_hz:
            raise ConfigError(
                f"control_rate_hz ({self.control_rate_hz}) must be a multiple of servo_rate_hz "
                f"({self.servo_rate_hz})"
            )


@dataclass(frozen=True)
class TraceSummary:
    """What the demo measured."""

    simulated_s: float
    wall_s: float
    dt1_tracking_rms_mm: float
    dt1_tracking_max_mm: float
    robot_vs_dt1_rms_mm: float
    ink_points: int
    ink_off_centre_rms_mm: float
    ink_inside_path_ratio: float
    dt1_contact_force_mean_n: float
    control_step_us_median: float
    ink_xy_m: np.ndarray  # where the physical pen touched the paper (N×2, world frame)

    def rows(self) -> list[tuple[str, str]]:
        """Return (label, value) pairs for a table."""
        return [
            (
                "simulated time",
                f"{self.simulated_s:.1f} s (wall {self.wall_s:.1f} s, "
                f"{self.simulated_s / max(self.wall_s, 1e-9):.1f}× real time)",
            ),
            (
                "DT1 tip vs target on paper (RMS / max)",
                f"{self.dt1_tracking_rms_mm:.2f} / {self.dt1_tracking_max_mm:.2f} mm",
            ),
            ("physical tip vs DT1 tip (RMS)", f"{self.robot_vs_dt1_rms_mm:.2f} mm"),
            ("ink dots on the paper", f"{self.ink_points}"),
            ("ink off the centre line (RMS)", f"{self.ink_off_centre_rms_mm:.2f} mm"),
            ("ink inside the printed path", f"{100 * self.ink_inside_path_ratio:.1f} %"),
            ("DT1 pen force while drawing", f"{self.dt1_contact_force_mean_n:.2f} N mean"),
            ("control step (DT1 physics + RMPflow)", f"{self.control_step_us_median:.0f} µs median"),
        ]


def spiral_target_path(scene: SceneConfig, speed_m_s: float, dt_s: float) -> np.ndarray:
    """Return the pen-tip targets (N×3, world frame) along the spiral, one per control tick."""
    sheet = scene.sheet
    local = spiral_points(sheet.spiral, spacing_m=speed_m_s * dt_s)
    yaw = np.radians(sheet.yaw_deg)
    rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    xy = local @ rot.T + np.array(sheet.centre_m)
    return np.column_stack([xy, np.full(len(xy), SHEET_THICKNESS_M - PRESS_DEPTH_M)])


def run_spiral_trace(
    scene: SceneConfig | None = None,
    trace: TraceConfig | None = None,
    report: Callable[[str], None] | None = None,
    physical: PhysicalVariant | None = None,
) -> TraceSummary:
    """Draw the spiral with DT1 and the physical robot; report progress lines through `report`.

    The robot's world has the `physical` variant (the default one if None).
    """
    scene = scene or SceneConfig()
    trace = trace or TraceConfig()
    dt = 1.0 / trace.control_rate_hz
    servo_every = int(trace.control_rate_hz / trace.servo_rate_hz)
    twin = DigitalTwin(scene, name="DT1")
    world = PhysicalWorld(scene, physical)
    truth = world.ground_truth  # evaluation only: the summary's figures
    robot = SimulatedUR3(world=world)
    robot.connect()
    rmp = RmpFlow(twin.robot_model())
    rmp.reset(twin.joint_positions())

    path = spiral_target_path(scene, trace.speed_m_s, dt)
    start = path[0]
    home_tip = twin.tool_tip_pose().position
    n_approach = int(trace.approach_s / dt)
    above = start + [0, 0, LIFT_HEIGHT_M + PRESS_DEPTH_M]
    # Approach: glide above the spiral's start, then lower the pen onto the paper; then draw.
    approach = np.concatenate(
        [
            home_tip + (above - home_tip) * _smoothstep(np.linspace(0, 1, n_approach))[:, None],
            above + (start - above) * _smoothstep(np.linspace(0, 1, n_approach // 2))[:, None],
        ]
    )
    targets = np.concatenate([approach, path])
    drawing_from = len(approach)
    if trace.max_duration_s is not None:
        targets = targets[: int(trace.max_duration_s / dt)]

    errors, gaps, forces, step_us = [], [], [], []
    truth.clear_marks()
    wall0 = time.perf_counter()
    next_report = 0.0
    for k, target in enumerate(targets):
        t0 = time.perf_counter()
        velocity = (targets[min(k + 1, len(targets) - 1)] - target) / dt
        rmp.set_target(target, velocity_m_s=velocity)
        q_target = rmp.step(dt)
        twin.command_joints(q_target, rmp.qd)
        twin.step()
        step_us.append((time.perf_counter() - t0) * 1e6)
        if k % servo_every == servo_every - 1:
            robot.servo(q_target, servo_every * dt)
        tip = twin.tool_tip_pose().position
        if k >= drawing_from:
            errors.append(np.linalg.norm(tip[:2] - target[:2]))  # in the paper plane: z is pressed
            forces.append(twin.tool_tip_contact().normal_force_n)
            gaps.append(np.linalg.norm(truth.tool_tip_pose().position - tip))
        sim_t = (k + 1) * dt
        if report is not None and sim_t >= next_report:
            phase = (
                "approach" if k < drawing_from else f"drawing {100 * (k - drawing_from) / len(path):3.0f} %"
            )
            err = f"{1000 * errors[-1]:5.2f} mm" if errors else "   —    "
            report(
                f"t={sim_t:5.1f} s  {phase:<14} tip=({tip[0]:+.3f}, {tip[1]:+.3f}, {tip[2]:+.4f}) m  "
                f"error {err}  pen force {twin.tool_tip_contact().force_n:4.2f} N"
            )
            next_report += trace.report_every_s
    wall = time.perf_counter() - wall0
    marks = truth.marks().position_m[:, :2]
    robot.close()
    twin.close()
    return _summarise(scene, targets, dt, wall, errors, gaps, forces, step_us, marks)


def _summarise(scene, targets, dt, wall, errors, gaps, forces, step_us, marks) -> TraceSummary:
    errors, gaps, forces = (np.asarray(x) if len(x) else np.zeros(1) for x in (errors, gaps, forces))
    spiral = scene.sheet.spiral
    if len(marks):
        yaw = np.radians(scene.sheet.yaw_deg)
        rot = np.array([[np.cos(yaw), np.sin(yaw)], [-np.sin(yaw), np.cos(yaw)]])
        local = (np.asarray(marks) - np.array(scene.sheet.centre_m)) @ rot.T
        off = distance_to_spiral(spiral, local)
        off_rms, inside = float(np.sqrt(np.mean(off**2))), float(np.mean(off <= spiral.path_width_m / 2))
    else:
        off_rms, inside = float("nan"), 0.0
    drawing = forces[forces > 0]
    return TraceSummary(
        simulated_s=len(targets) * dt,
        wall_s=wall,
        dt1_tracking_rms_mm=1000 * float(np.sqrt(np.mean(errors**2))),
        dt1_tracking_max_mm=1000 * float(errors.max()),
        robot_vs_dt1_rms_mm=1000 * float(np.sqrt(np.mean(gaps**2))),
        ink_points=len(marks),
        ink_off_centre_rms_mm=1000 * off_rms,
        ink_inside_path_ratio=inside,
        dt1_contact_force_mean_n=float(drawing.mean()) if len(drawing) else 0.0,
        control_step_us_median=float(np.median(step_us)),
        ink_xy_m=np.asarray(marks).reshape(-1, 2),
    )


def draw_ink_on_sheet(scene: SceneConfig, ink_xy_m: np.ndarray, out_path: str | Path) -> Path:
    """Write a PNG of the printed sheet with the physical pen's ink drawn over it in red."""
    out_path = Path(out_path)
    sheet = scene.sheet
    image = printed_sheet_image(sheet.spiral, sheet.size_m, sheet.pixels_per_m).copy()
    if len(ink_xy_m):
        yaw = np.radians(sheet.yaw_deg)
        rot = np.array([[np.cos(yaw), np.sin(yaw)], [-np.sin(yaw), np.cos(yaw)]])
        local = (np.asarray(ink_xy_m) - np.array(sheet.centre_m)) @ rot.T
        cols = np.round((local[:, 0] + sheet.size_m[0] / 2) * sheet.pixels_per_m).astype(int)
        rows = np.round((sheet.size_m[1] / 2 - local[:, 1]) * sheet.pixels_per_m).astype(int)
        inside = (rows >= 1) & (rows < image.shape[0] - 1) & (cols >= 1) & (cols < image.shape[1] - 1)
        for dr in (-1, 0, 1):  # a 3-pixel (≈ 0.9 mm) line, about a fine marker's width
            for dc in (-1, 0, 1):
                image[rows[inside] + dr, cols[inside] + dc] = (220, 30, 30)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(image).save(out_path)
    return out_path


SPIRAL_PANEL_MARGIN_M = 0.006  # a figure panel shows the spiral and this much of the sheet around it


def show_spiral_panel(ax, drawing_png: str | Path, sheet, title: str) -> None:
    """Show a drawing (a `draw_ink_on_sheet` PNG) on a matplotlib axis, cropped to the spiral, titled."""
    image = Image.open(drawing_png)
    half = (sheet.spiral.outer_radius_m + SPIRAL_PANEL_MARGIN_M) * sheet.pixels_per_m
    cx, cy = image.width / 2, image.height / 2
    ax.imshow(image.crop((int(cx - half), int(cy - half), int(cx + half), int(cy + half))))
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=8)


def _smoothstep(s: np.ndarray) -> np.ndarray:
    return s * s * (3 - 2 * s)
