"""The Archimedean spiral of the drawing task: its centre line and its printed image."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dualtwin.errors import ConfigError


@dataclass(frozen=True, kw_only=True)
class SpiralConfig:
    """An Archimedean spiral r = start_radius + pitch·θ/2π, printed with a path of width path_width_m."""

    # 50 mm across: it fits the Geomagic Touch's 70 mm workspace depth at 1:1 and in micro mode (×1.3).
    turns: float = 2.5
    pitch_m: float = 0.009
    start_radius_m: float = 0.0025
    path_width_m: float = 0.004

    def __post_init__(self) -> None:
        if not 0 < self.turns <= 20:
            raise ConfigError(f"spiral.turns must be in (0, 20], got {self.turns}")
        if self.pitch_m <= 0:
            raise ConfigError(f"spiral.pitch_m must be positive, got {self.pitch_m}")
        if self.start_radius_m < 0:
            raise ConfigError(f"spiral.start_radius_m must be ≥ 0, got {self.start_radius_m}")
        if not 0 < self.path_width_m < self.pitch_m:
            raise ConfigError(
                f"spiral.path_width_m must be positive and below pitch_m ({self.pitch_m}), "
                f"got {self.path_width_m}"
            )

    @property
    def outer_radius_m(self) -> float:
        """Radius of the spiral's outer end."""
        return self.start_radius_m + self.pitch_m * self.turns


def spiral_points(spiral: SpiralConfig, spacing_m: float = 0.001) -> np.ndarray:
    """Return N×2 points along the centre line, about spacing_m apart, from the inner end outwards."""
    b = spiral.pitch_m / (2 * np.pi)
    theta_end = 2 * np.pi * spiral.turns
    # Arc length ≈ ∫ r dθ; sample θ densely, then resample to even spacing.
    theta = np.linspace(0.0, theta_end, 20000)
    r = spiral.start_radius_m + b * theta
    xy = np.stack([r * np.cos(theta), r * np.sin(theta)], axis=1)
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    s_new = np.arange(0.0, s[-1], spacing_m)
    return np.stack([np.interp(s_new, s, xy[:, 0]), np.interp(s_new, s, xy[:, 1])], axis=1)


def distance_to_spiral(spiral: SpiralConfig, xy: np.ndarray) -> np.ndarray:
    """Return each point's (…×2, spiral frame) distance to the centre line; ≈ exact for pitch ≪ radius."""
    xy = np.asarray(xy, dtype=float)
    r = np.hypot(xy[..., 0], xy[..., 1])
    phi = np.mod(np.arctan2(xy[..., 1], xy[..., 0]), 2 * np.pi)
    b = spiral.pitch_m / (2 * np.pi)
    theta_end = 2 * np.pi * spiral.turns
    best = np.full(r.shape, np.inf)
    for k in range(int(np.ceil(spiral.turns)) + 1):
        theta = phi + 2 * np.pi * k
        on_curve = theta <= theta_end
        rk = spiral.start_radius_m + b * theta
        best = np.where(on_curve, np.minimum(best, np.abs(r - rk)), best)
    # The two ends: distance to the end points where the nearest turn does not exist.
    for theta in (0.0, theta_end):
        rk = spiral.start_radius_m + b * theta
        end = np.array([rk * np.cos(theta), rk * np.sin(theta)])
        best = np.minimum(best, np.hypot(xy[..., 0] - end[0], xy[..., 1] - end[1]))
    return best


def printed_sheet_image(
    spiral: SpiralConfig, sheet_size_m: tuple[float, float], pixels_per_m: float = 3500.0
) -> np.ndarray:
    """Return the sheet as an H×W×3 uint8 image: white paper, the spiral path in dark ink, centred."""
    width_px = int(round(sheet_size_m[0] * pixels_per_m))
    height_px = int(round(sheet_size_m[1] * pixels_per_m))
    x = (np.arange(width_px) + 0.5) / pixels_per_m - sheet_size_m[0] / 2
    y = sheet_size_m[1] / 2 - (np.arange(height_px) + 0.5) / pixels_per_m
    paper = np.array([245, 244, 238], dtype=float)
    ink_rgb = np.array([25, 30, 45], dtype=float)
    image = np.full((height_px, width_px, 3), paper, dtype=np.uint8)
    # Ink only within reach of the path: a pixel farther than the outer radius + half the path + a pixel
    # from the centre is at least that far from every point of the path (all within the outer radius), so
    # its ink is 0 exactly; the rest (4 % of an A4 sheet) is computed (every process that builds a scene
    # draws the sheet: 0.17 → 0.01 s).
    reach = spiral.outer_radius_m + spiral.path_width_m / 2 + 1.0 / pixels_per_m
    cols = np.flatnonzero(np.abs(x) <= reach)
    rows = np.flatnonzero(np.abs(y) <= reach)
    if cols.size and rows.size:
        cols = slice(cols[0], cols[-1] + 1)
        rows = slice(rows[0], rows[-1] + 1)
        xx, yy = np.meshgrid(x[cols], y[rows])
        d = distance_to_spiral(spiral, np.stack([xx, yy], axis=-1))
        half = spiral.path_width_m / 2
        # Anti-aliased edge over one pixel.
        ink = np.clip((half - d) * pixels_per_m + 0.5, 0.0, 1.0)[..., None]
        image[rows, cols] = (paper * (1 - ink) + ink_rgb * ink).astype(np.uint8)
    return image
