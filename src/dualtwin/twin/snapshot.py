"""`dualtwin snapshot`: the scene from the D415 (colour and depth) and from an overview camera, in one PNG."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from dualtwin.errors import ConfigError
from dualtwin.spatial import quat_from_euler_xyz
from dualtwin.twin.scene import WorldVariant
from dualtwin.twin.scene_config import SceneConfig
from dualtwin.twin.twin import DigitalTwin

# A perceptual blue → green → yellow ramp for depth (near is bright), written here.
_RAMP = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], float)


def colorize_depth(depth: np.ndarray, near_m: float | None = None, far_m: float | None = None) -> np.ndarray:
    """Return an H×W×3 uint8 image of metric depth (near bright, far dark, invalid black)."""
    valid = depth > 0
    if not valid.any():
        return np.zeros((*depth.shape, 3), np.uint8)
    near = near_m if near_m is not None else float(np.percentile(depth[valid], 1))
    far = far_m if far_m is not None else float(np.percentile(depth[valid], 99))
    t = np.clip((far - depth) / max(far - near, 1e-6), 0.0, 1.0) * (len(_RAMP) - 1)
    i = np.minimum(t.astype(int), len(_RAMP) - 2)
    frac = (t - i)[..., None]
    rgb = _RAMP[i] * (1 - frac) + _RAMP[i + 1] * frac
    rgb[~valid] = 0
    return rgb.astype(np.uint8)


def _caption(image: np.ndarray, text: str) -> Image.Image:
    picture = Image.fromarray(image)
    draw = ImageDraw.Draw(picture)
    draw.rectangle([0, 0, 8 + 7 * len(text), 20], fill=(0, 0, 0))
    draw.text((5, 4), text, fill=(255, 255, 255))
    return picture


def render_snapshot(
    out_path: str | Path,
    config: SceneConfig | None = None,
    *,
    show_spheres: bool = False,
    with_objects: bool = False,
    joints_rad: np.ndarray | None = None,
) -> Path:
    """Render the D415 colour and depth views and the overview at home (or joints_rad); return the path."""
    out_path = Path(out_path)
    if out_path.suffix.lower() != ".png":
        raise ConfigError(f"snapshot output must be a .png file, got {out_path}")
    # The scene file's extra objects exist in the physical world only; with_objects shows that world's view.
    with DigitalTwin(config, variant=WorldVariant(with_scene_objects=with_objects)) as twin:
        for obj in twin.config.objects if with_objects else ():
            if obj.kind:  # catalogued tools live in tool slots, as the physical world places them
                twin.tools.add(obj.kind, obj.pos_m, quat_from_euler_xyz(np.radians(obj.euler_deg)))
        if joints_rad is not None:
            twin.sync_joints(joints_rad)
        twin.render_option.sitegroup[4] = int(show_spheres)
        d415 = twin.render("d415")
        overview = twin.render("overview", depth=False)
    k = d415.intrinsics
    panels = [
        _caption(d415.rgb, f"D415 colour {k.width}x{k.height}, fx={k.fx:.0f} px"),
        _caption(
            colorize_depth(d415.depth),
            f"D415 depth {d415.depth[d415.depth > 0].min():.2f}-{d415.depth.max():.2f} m",
        ),
        _caption(overview.rgb, "overview"),
    ]
    height = max(p.height for p in panels)
    sheet = Image.new("RGB", (sum(p.width for p in panels), height), (20, 20, 20))
    x = 0
    for p in panels:
        sheet.paste(p, (x, (height - p.height) // 2))
        x += p.width
    out_path.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(out_path)
    return out_path
