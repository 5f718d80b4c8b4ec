"""Pixel checks on screenshots of the console: not a blank canvas; changed pixels lie where a thing moved.

"Where the robot is drawn" comes from geometry, not from colours: the scene nodes that moved between
two screenshots (from the scene graph a `ConsoleListener` rebuilds off the wire) are projected through
the camera the page itself reported to the server (`CameraWatch`), giving their box on the screen. The
page's DOM overlays (the control panel, notifications) are masked out, so a readout that changes is
never taken for the scene.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

# Overlays: positioned elements over the WebGL canvas that paint (panel, notifications), as screen boxes.
OVERLAYS_JS = """
() => {
  const canvases = Array.from(document.querySelectorAll("canvas"));
  const positioned = (el) => {
    for (let e = el; e && e !== document.body; e = e.parentElement) {
      const p = getComputedStyle(e).position;
      if (p === "fixed" || p === "absolute") return true;
    }
    return false;
  };
  const boxes = [];
  for (const el of document.body.querySelectorAll("*")) {
    if (el.tagName === "CANVAS" || canvases.some((c) => el.contains(c))) continue;
    const style = getComputedStyle(el);
    if (style.visibility === "hidden" || style.display === "none") continue;
    // Only what paints: a background, text of its own, an image or icon.
    const paints = style.backgroundColor !== "rgba(0, 0, 0, 0)" && style.backgroundColor !== "transparent";
    const text = Array.from(el.childNodes).some((n) => n.nodeType === 3 && n.textContent.trim());
    if (!paints && !text && !["IMG", "svg", "INPUT"].includes(el.tagName)) continue;
    const r = el.getBoundingClientRect();
    if (r.width < 1 || r.height < 1 || !positioned(el)) continue;
    boxes.push([r.left, r.top, r.right, r.bottom]);
  }
  return boxes;
}
"""


@dataclass(frozen=True)
class ScreenBox:
    """An axis-aligned box on the screen, in pixels (x right, y down), inclusive bounds."""

    left: int
    top: int
    right: int
    bottom: int

    def padded(self, pixels: int, width: int, height: int) -> ScreenBox:
        """Return the box grown by `pixels` on every side, clipped to the image."""
        return ScreenBox(
            max(self.left - pixels, 0),
            max(self.top - pixels, 0),
            min(self.right + pixels, width - 1),
            min(self.bottom + pixels, height - 1),
        )

    def mask(self, shape: tuple[int, int]) -> np.ndarray:
        """Return a boolean image of `shape` true inside the box."""
        inside = np.zeros(shape, dtype=bool)
        if self.right >= self.left and self.bottom >= self.top:
            inside[self.top : self.bottom + 1, self.left : self.right + 1] = True
        return inside


def decode_png(png: bytes) -> np.ndarray:
    """Return a screenshot as an H×W×3 uint8 BGR image."""
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError("not a PNG image")
    return image


def overlay_mask(page, shape: tuple[int, int]) -> np.ndarray:
    """Return a boolean image true where the page's DOM overlays cover the canvas."""
    covered = np.zeros(shape, dtype=bool)
    for left, top, right, bottom in page.evaluate(OVERLAYS_JS):
        covered[max(int(top), 0) : int(np.ceil(bottom)), max(int(left), 0) : int(np.ceil(right))] = True
    return covered


@dataclass(frozen=True, kw_only=True)
class CanvasContent:
    """How much an image region holds: grey-level standard deviation and distinct colours."""

    std: float
    distinct_colours: int
    pixels: int

    def is_blank(self) -> bool:
        """A blank canvas: one flat colour, or nearly (a few colours of anti-aliasing, no variance)."""
        return self.std < 4.0 or self.distinct_colours < 16


def canvas_content(image: np.ndarray, exclude: np.ndarray | None = None) -> CanvasContent:
    """Return the content of an image's canvas pixels (those not `exclude`d)."""
    keep = np.ones(image.shape[:2], dtype=bool) if exclude is None else ~exclude
    pixels = image[keep]
    grey = pixels.astype(np.float64).mean(axis=1)
    # Quantised to 5 bits a channel, so sensor-like noise does not count as content.
    packed = (pixels[:, 0] >> 3).astype(np.int32) << 10 | (pixels[:, 1] >> 3).astype(np.int32) << 5
    packed |= (pixels[:, 2] >> 3).astype(np.int32)
    return CanvasContent(
        std=float(grey.std()) if len(grey) else 0.0, distinct_colours=len(np.unique(packed)), pixels=len(grey)
    )


def changed_mask(before: np.ndarray, after: np.ndarray, threshold: int = 24) -> np.ndarray:
    """Return a boolean image true where any channel changed by more than `threshold` levels."""
    return (np.abs(before.astype(np.int16) - after.astype(np.int16)).max(axis=2)) > threshold


def projected_box(pixels: np.ndarray, in_front: np.ndarray, width: int, height: int) -> ScreenBox:
    """Return the screen box of projected points (those in front of the camera), clipped to the image."""
    shown = pixels[in_front]
    if not len(shown):
        return ScreenBox(0, 0, -1, -1)
    left, top = np.floor(shown.min(axis=0)).astype(int)
    right, bottom = np.ceil(shown.max(axis=0)).astype(int)
    return ScreenBox(max(left, 0), max(top, 0), min(right, width - 1), min(bottom, height - 1))


@dataclass(frozen=True, kw_only=True)
class ChangeLocation:
    """Where the changed pixels of the canvas lie relative to a box: counts inside and in total."""

    inside: int
    total: int

    @property
    def inside_share(self) -> float:
        """The share of changed canvas pixels that lie inside the box."""
        return self.inside / self.total if self.total else 0.0


def locate_change(changed: np.ndarray, box: ScreenBox, exclude: np.ndarray) -> ChangeLocation:
    """Count the changed pixels outside the overlays, and those of them inside `box`."""
    canvas_changed = changed & ~exclude
    return ChangeLocation(
        inside=int((canvas_changed & box.mask(changed.shape)).sum()), total=int(canvas_changed.sum())
    )
