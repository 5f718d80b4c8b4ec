"""Synthetic training images for the known-tool detector (`dualtwin dataset`), in ultralytics' YOLO format.

Each image is the physical world's D415 (`SimulatedD415`, its noise model included) looking at the cell
re-dressed at random (perception/dataset_scene.py: tools, distractors, sheet, lighting, colours, robot,
camera mount), then colour-jittered. Labels come from the camera's ground-truth segmentation of each
tool's geoms, so they hold the *visible* pixels only: a tool fully hidden by the robot or a distractor
gets no label, a tool cut by the image border gets the box of its part inside the image, and a tool with
fewer than `MIN_VISIBLE_PX` visible pixels (at 640×480) gets none (nothing a detector could learn from).

Layout (`write_dataset`):

```
DIR/images/{train,val}/NNNNNN.jpg   320×240: the 640×480 frame resized with INTER_AREA (what the
                                    detector sees after letterboxing to 320)
DIR/labels/{train,val}/NNNNNN.txt   one line a tool: `class cx cy w h`, normalised to [0, 1]; empty for
                                    an image without tools (a background image)
DIR/data.yaml                       path, train, val, names (class id: name, twin/tools.py's order)
DIR/dataset.json                    DatasetManifest: seed, counts, instances per class, sizes, command
```

Image n (0-based, over both splits) is drawn from a generator seeded with (seed, n) and the camera's
noise of frame n from (seed, n): the same seed writes the same files. The validation split is spread
evenly over the indices (image n is in it when ⌊(n+1)·f + ½⌋ > ⌊n·f + ½⌋, f the fraction: round(N·f)
of N images), so it is a held-out sample of the same distribution, and image n is the same image in
a dataset of any size.
"""

from __future__ import annotations

import json
import math
import shutil
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TextIO

import cv2
import numpy as np

from dualtwin.camera.simulated import SimulatedD415, SimulatedD415Config
from dualtwin.errors import ConfigError
from dualtwin.perception.dataset_scene import PlacedTool, RandomisedCell, dataset_scene, jitter_colour
from dualtwin.runtime.clock import REAL_CLOCK, Clock
from dualtwin.sim.world import PhysicalWorld
from dualtwin.twin.scene_config import SceneConfig
from dualtwin.twin.tools import CLASS_NAMES

IMAGE_SIZE_PX = (320, 240)  # width, height of the written images
CAMERA_SIZE_PX = (640, 480)  # the D415's frame the images are made from
MIN_VISIBLE_PX = 40  # at 640×480 (10 at 320×240): fewer visible pixels of a tool and it gets no label
JPEG_QUALITY = 92
MAX_IMAGES = 1_000_000
SPLITS = ("train", "val")


@dataclass(frozen=True, kw_only=True)
class DatasetManifest:
    """What `write_dataset` wrote (DIR/dataset.json): enough to say what a model was trained on."""

    out_dir: str
    seed: int
    images: dict[str, int]  # per split
    instances: dict[str, int]  # labelled tools per split
    instances_per_class: dict[str, dict[str, int]]  # split → class name → labelled tools
    background_images: dict[str, int]  # images without a label, per split
    val_fraction: float
    class_names: tuple[str, ...]
    camera_size_px: tuple[int, int]
    image_size_px: tuple[int, int]
    min_visible_px: int
    images_per_s: float
    command: str
    generator: str = "dualtwin.perception.dataset"

    def to_json(self) -> str:
        """Return the manifest as indented JSON."""
        return json.dumps(asdict(self), indent=2)


def is_validation(index: int, val_fraction: float) -> bool:
    """Whether image `index` belongs to the validation split (spread evenly, see the module doc)."""
    return math.floor((index + 1) * val_fraction + 0.5) > math.floor(index * val_fraction + 0.5)


def tool_boxes(segmentation: np.ndarray, tools: list[PlacedTool]) -> list[tuple[int, np.ndarray]]:
    """Return (class id, box x0 y0 x1 y1 in pixels, exclusive ends) of each tool's visible pixels.

    A tool with fewer than MIN_VISIBLE_PX visible pixels is left out.
    """
    boxes = []
    for tool in tools:
        v, u = np.nonzero(np.isin(segmentation, tool.handle.geom_ids))
        if len(u) < MIN_VISIBLE_PX:
            continue
        boxes.append((tool.class_id, np.array([u.min(), v.min(), u.max() + 1, v.max() + 1], float)))
    return boxes


def yolo_lines(boxes: list[tuple[int, np.ndarray]], width: int, height: int) -> list[str]:
    """Return YOLO label lines (`class cx cy w h`, normalised) for pixel boxes of a width × height image."""
    lines = []
    for class_id, (x0, y0, x1, y1) in boxes:
        cx, cy = (x0 + x1) / 2 / width, (y0 + y1) / 2 / height
        w, h = (x1 - x0) / width, (y1 - y0) / height
        lines.append(f"{class_id} {cx:.6f} {cy:.6f} {w:.6f} {h:.6f}")
    return lines


def _check(out_dir: Path, images: int, seed: int, val_fraction: float) -> None:
    if isinstance(images, bool) or not isinstance(images, int) or not 1 <= images <= MAX_IMAGES:
        raise ConfigError(f"--images must be a whole number in [1, {MAX_IMAGES}], got {images!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"--seed must be a non-negative whole number, got {seed!r}")
    if not (math.isfinite(val_fraction) and 0.0 <= val_fraction < 1.0):
        raise ConfigError(f"--val-fraction must be in [0, 1), got {val_fraction!r}")
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError(f"--out {out_dir} is a file: give a directory")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not (out_dir / "dataset.json").exists():
        raise ConfigError(
            f"--out {out_dir} is not empty and holds no dataset: give a new or empty directory "
            "(an earlier dataset there is replaced)"
        )


class _Progress:
    """A one-line progress bar on a text stream: count, bar, rate and time left."""

    def __init__(self, total: int, stream: TextIO, clock: Clock) -> None:
        self._total, self._stream, self._clock = total, stream, clock
        self._start = clock.now()
        self._last = -1.0

    def update(self, done: int) -> None:
        now = self._clock.now()
        if done < self._total and now - self._last < 0.5:
            return
        self._last = now
        rate = done / max(now - self._start, 1e-9)
        left = (self._total - done) / rate if rate > 0 else float("inf")
        filled = int(30 * done / self._total)
        self._stream.write(
            f"\rdataset {done}/{self._total} [{'#' * filled}{'.' * (30 - filled)}] "
            f"{rate:.1f} images/s, {left:.0f} s left "
        )
        if done == self._total:
            self._stream.write("\n")
        self._stream.flush()


def write_dataset(
    out_dir: str | Path,
    images: int,
    seed: int,
    *,
    val_fraction: float = 0.15,
    progress: bool = True,
    scene: SceneConfig | None = None,
    command: str = "",
    clock: Clock = REAL_CLOCK,
    progress_stream: TextIO | None = None,
    on_image: Callable[[int, np.ndarray, list[str]], None] | None = None,
) -> DatasetManifest:
    """Render `images` randomised frames into out_dir in YOLO format (module doc); return the manifest.

    `scene` is the cell (default: the default scene; its `[[object]]`s are not used); `command` is
    recorded in the manifest; `on_image(index, rgb 320×240, label lines)` sees each image as written.
    """
    out = Path(out_dir)
    _check(out, images, seed, val_fraction)
    for sub in ("images", "labels"):
        shutil.rmtree(out / sub, ignore_errors=True)
    for split in SPLITS:
        (out / "images" / split).mkdir(parents=True, exist_ok=True)
        (out / "labels" / split).mkdir(parents=True, exist_ok=True)

    world = PhysicalWorld(dataset_scene(scene), seed=seed, keep_object_slots=True)  # the distractors'
    camera = SimulatedD415(world, SimulatedD415Config(seed=seed))
    camera.connect()
    intrinsics = camera.intrinsics
    if (intrinsics.width, intrinsics.height) != CAMERA_SIZE_PX:
        raise ConfigError(
            f"the scene's D415 renders {intrinsics.width}×{intrinsics.height}; the dataset needs "
            f"{CAMERA_SIZE_PX[0]}×{CAMERA_SIZE_PX[1]} (the size the detector's images are made from)"
        )
    cell = RandomisedCell(world, camera)
    counts = {split: 0 for split in SPLITS}
    instances = {split: dict.fromkeys(CLASS_NAMES, 0) for split in SPLITS}
    background = {split: 0 for split in SPLITS}
    bar = _Progress(images, progress_stream or sys.stderr, clock) if progress else None
    start = clock.now()
    try:
        for index in range(images):
            rng = np.random.default_rng((seed, index))
            tools = cell.dress(rng)
            frame = camera.read()  # frame `index`: the camera's noise is seeded with (seed, index)
            truth = camera.ground_truth_view()
            boxes = tool_boxes(truth.segmentation, tools)
            rgb = jitter_colour(frame.rgb, rng)
            small = cv2.resize(rgb, IMAGE_SIZE_PX, interpolation=cv2.INTER_AREA)
            lines = yolo_lines(boxes, intrinsics.width, intrinsics.height)
            split = "val" if is_validation(index, val_fraction) else "train"
            name = f"{index:06d}"
            cv2.imwrite(
                str(out / "images" / split / f"{name}.jpg"),
                cv2.cvtColor(small, cv2.COLOR_RGB2BGR),
                [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY],
            )
            (out / "labels" / split / f"{name}.txt").write_text("".join(line + "\n" for line in lines))
            counts[split] += 1
            background[split] += not lines
            for class_id, _ in boxes:
                instances[split][CLASS_NAMES[class_id]] += 1
            if on_image is not None:
                on_image(index, small, lines)
            if bar is not None:
                bar.update(index + 1)
    finally:
        camera.close()
    elapsed = max(clock.now() - start, 1e-9)
    manifest = DatasetManifest(
        out_dir=str(out.resolve()),
        seed=seed,
        images=counts,
        instances={split: sum(instances[split].values()) for split in SPLITS},
        instances_per_class=instances,
        background_images=background,
        val_fraction=val_fraction,
        class_names=CLASS_NAMES,
        camera_size_px=CAMERA_SIZE_PX,
        image_size_px=IMAGE_SIZE_PX,
        min_visible_px=MIN_VISIBLE_PX,
        images_per_s=round(images / elapsed, 2),
        command=command,
    )
    (out / "data.yaml").write_text(data_yaml(out.resolve()))
    (out / "dataset.json").write_text(manifest.to_json() + "\n")
    return manifest


def data_yaml(root: Path) -> str:
    """Return ultralytics' data.yaml for a dataset at root (absolute path, the two splits, the names)."""
    names = "".join(f"  {class_id}: {name}\n" for class_id, name in enumerate(CLASS_NAMES))
    return f"path: {json.dumps(str(root))}\ntrain: images/train\nval: images/val\nnames:\n{names}"
