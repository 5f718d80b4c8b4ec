"""Blind spots: something in front of the camera too near to range, seen only as missing depth.

A D415 measures nothing nearer than its minimum range (Min-Z): "0.16 m for D415" (Intel's support,
communities.intel.com/thread/121652; the figure /work/shared/notes/hardware-facts.md and the simulated
D415, SimulatedD415Config.min_range_m, use). Min-Z scales with the depth resolution and the disparity
shift: 45 cm at 1280×720 with a disparity shift of 0, as Intel's support quotes its D400 tuning guide
(community.intel.com, "Why do the D435 has such a wide distance range", m-p/676278); set `min_range_m`
to the mode a real camera runs in. An object that near blocks the view but puts no point in any cloud.
What shows is a patch of pixels without depth where DT2 expects a surface that the camera could range
(beyond `min_range_m`), whose colour differs from DT2's render there (a stereo hole on a plain table
keeps the table's colour; the flat inside of a near face may match it, so a share `min_differing` of
the patch is enough). Such a patch, opened against the thin holes at every silhouette and at least
`min_area_px` large, outside the self-mask, is a `BlindSpot`: reported, not an obstacle (its depth is
unknown, somewhere nearer than the minimum range).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from dualtwin.errors import ConfigError


@dataclass(frozen=True, kw_only=True)
class BlindSpotConfig:
    """When missing depth is reported as a blind spot (see the module doc)."""

    min_range_m: float = 0.16  # D415 Min-Z (Intel support, see the module doc; SimulatedD415Config's)
    min_area_px: int = 400  # ~2 cm square at 0.3 m: smaller holes are the stereo camera's own
    opening_px: int = 5  # removes holes up to ~4 px wide (the silhouettes' invalid bands)
    min_differing: float = 0.1  # of the patch's pixels, those that must look unlike DT2's render

    def __post_init__(self) -> None:
        if not (np.isfinite(self.min_range_m) and 0.0 <= self.min_range_m <= 5.0):
            raise ConfigError(f"BlindSpotConfig.min_range_m must be in [0, 5] m, got {self.min_range_m!r}")
        if (
            isinstance(self.min_area_px, bool)
            or not isinstance(self.min_area_px, int)
            or self.min_area_px < 1
        ):
            raise ConfigError(f"BlindSpotConfig.min_area_px must be an integer ≥ 1, got {self.min_area_px!r}")
        if not (isinstance(self.opening_px, int) and self.opening_px % 2 == 1 and 1 <= self.opening_px <= 31):
            raise ConfigError(
                f"BlindSpotConfig.opening_px must be an odd integer in [1, 31], got {self.opening_px!r}"
            )
        if not (np.isfinite(self.min_differing) and 0.0 <= self.min_differing <= 1.0):
            raise ConfigError(f"BlindSpotConfig.min_differing must be in [0, 1], got {self.min_differing!r}")


@dataclass(frozen=True)
class BlindSpot:
    """A patch of the view hidden by something nearer than the camera's minimum range.

    `bbox_px` (x, y, width, height), `pixel_count` its area, `centre_px` its centroid (u, v), and
    `max_depth_m` how far it can be from the camera at most (the minimum range).
    """

    bbox_px: tuple[int, int, int, int]
    pixel_count: int
    centre_px: tuple[float, float]
    max_depth_m: float


def find_blind_spots(
    real_valid: np.ndarray,
    rgb_ssim: np.ndarray,
    synth_depth_m: np.ndarray,
    hidden_mask: np.ndarray,
    rgb_ssim_threshold: float,
    config: BlindSpotConfig,
) -> list[BlindSpot]:
    """Return the frame's blind spots, largest first (images H×W at the camera's size)."""
    c = config
    suspect = ~real_valid
    suspect &= synth_depth_m > c.min_range_m  # DT2 expects a surface the camera could range
    suspect &= ~hidden_mask
    if np.count_nonzero(suspect) < c.min_area_px:
        return []
    kernel = np.ones((c.opening_px, c.opening_px), np.uint8)
    # The opening in its two halves: the usual frame has thin silhouette bands only, which the erosion
    # alone empties (an opening is empty exactly when its erosion is), and the dilation is then skipped.
    eroded = cv2.erode(suspect.view(np.uint8), kernel)
    if cv2.countNonZero(eroded) == 0:
        return []
    opened = cv2.dilate(eroded, kernel)
    if cv2.countNonZero(opened) < c.min_area_px:
        return []
    # The components within the opened pixels' bounding box alone: the usual spot is a few thousand pixels
    # of a 640×480 frame, and labelling the whole frame cost ~3.5 ms where the box costs a tenth of one.
    x0, y0, box_w, box_h = cv2.boundingRect(opened)
    box = (slice(y0, y0 + box_h), slice(x0, x0 + box_w))
    n, labels, stats, centroids = cv2.connectedComponentsWithStats(
        opened[box], connectivity=8, ltype=cv2.CV_32S
    )
    if n <= 1:
        return []
    differing = np.bincount(labels[rgb_ssim[box] < rgb_ssim_threshold], minlength=n)
    spots = [
        BlindSpot(
            bbox_px=(int(stats[i, 0]) + x0, int(stats[i, 1]) + y0, int(stats[i, 2]), int(stats[i, 3])),
            pixel_count=int(stats[i, cv2.CC_STAT_AREA]),
            centre_px=(float(centroids[i, 0]) + x0, float(centroids[i, 1]) + y0),
            max_depth_m=c.min_range_m,
        )
        for i in range(1, n)
        if stats[i, cv2.CC_STAT_AREA] >= c.min_area_px
        and differing[i] >= max(1.0, c.min_differing * stats[i, cv2.CC_STAT_AREA])
    ]
    return sorted(spots, key=lambda s: -s.pixel_count)
