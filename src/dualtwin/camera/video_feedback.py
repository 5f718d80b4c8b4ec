"""The video-feedback baseline's frames: the remote camera's colour image, JPEG-encoded, as plain video
teleoperation would send it (the baseline the dual twin's compact messages are compared against).

`VideoFeedbackConfig` says how big, how good and how often a frame is, and how many of its datagrams the
remote's servo loop sends per tick; `encode_jpeg` makes a frame's bytes from an RGB image (cv2.imencode,
baseline JPEG, 4:2:0), `decode_jpeg` turns them back into RGB. The defaults, 640×480 at quality 80 and
15 fps, make about 20 kB a frame of the simulated D415's view (300 kB/s); what is measured on the link
is in benchmarks/video_feedback.py.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from dualtwin.errors import ConfigError

MAX_VIDEO_FRAME_BYTES = 512 * 1024
"""The largest JPEG frame that is sent and rebuilt (what the console's feed holds): 25 times the default."""


@dataclass(frozen=True, kw_only=True)
class VideoFeedbackConfig:
    """The video feedback: frame size and JPEG quality, frame rate, and the servo loop's send pacing."""

    width_px: int = 640
    height_px: int = 480
    jpeg_quality: int = 80  # cv2.IMWRITE_JPEG_QUALITY, 1..100
    fps: float = 15.0  # frames captured and sent a second, at most
    # A frame's datagrams go at most this many per servo tick, so a large frame never costs one tick more
    # than a bounded time (each chunk is sealed and sent in the tick: benchmarks/video_feedback.py measures
    # ~20 µs apiece). 4 a tick at 500 Hz is 2000 chunks/s, 2.3 MB/s: room for a 20 kB frame at 15 fps
    # many times over, so frames never queue behind each other.
    max_chunks_per_tick: int = 4

    def __post_init__(self) -> None:
        for name in ("width_px", "height_px"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 16 <= value <= 4096:
                raise ConfigError(f"video {name} must be an integer in [16, 4096] px, got {value!r}")
        quality = self.jpeg_quality
        if isinstance(quality, bool) or not isinstance(quality, int) or not 1 <= quality <= 100:
            raise ConfigError(f"video jpeg_quality must be an integer in [1, 100], got {quality!r}")
        if not (math.isfinite(self.fps) and 0.5 <= self.fps <= 60.0):
            raise ConfigError(f"video fps must be in [0.5, 60], got {self.fps!r}")
        chunks = self.max_chunks_per_tick
        if isinstance(chunks, bool) or not isinstance(chunks, int) or not 1 <= chunks <= 32:
            raise ConfigError(f"video max_chunks_per_tick must be an integer in [1, 32], got {chunks!r}")


def encode_jpeg(rgb: np.ndarray, config: VideoFeedbackConfig) -> bytes:
    """Return the JPEG bytes of an H×W×3 uint8 RGB image, resized to the config's size if it differs."""
    image = np.asarray(rgb)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ConfigError(f"a video frame must be H×W×3 uint8 RGB, got {image.shape} {image.dtype}")
    if image.shape[:2] != (config.height_px, config.width_px):
        image = cv2.resize(image, (config.width_px, config.height_px), interpolation=cv2.INTER_AREA)
    ok, encoded = cv2.imencode(
        ".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, config.jpeg_quality]
    )
    if not ok:
        raise ConfigError(f"OpenCV could not JPEG-encode a {image.shape} frame")
    return encoded.tobytes()


def decode_jpeg(data: bytes) -> np.ndarray:
    """Return the H×W×3 uint8 RGB image of JPEG bytes; ConfigError when they are not a JPEG image."""
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise ConfigError(f"{len(data)} bytes that are not a JPEG image OpenCV can decode")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
