"""KnownToolTracker: detected tools → the ObjectUpdates that make DT1 show them (issue 12's rules).

Per `update(observations, now_s, could_see=...)`, on the caller's clock:

- Only observations with confidence ≥ `min_confidence` (0.9) count; lower ones are the discrepancy
  path's business and change nothing here.
- Matching: an observation joins the track of the same class nearest to it within `match_distance_m`
  (greedy by distance, one observation a track); an unmatched one starts a new track with a new
  `object_id` (u16, counting up, skipping ids in use).
- An observation `at_border` (its box touches the image edge: the tool may be cut, its pose wrong)
  never moves or starts a track; a track it matches (within twice the distance) is in a blind spot.
- Sending: a new track at once; a seen track when its pose moved more than `position_change_m` (2 mm)
  or its yaw more than `yaw_change_deg` (5°, modulo the kind's symmetry) from what was last sent, or when
  it comes back from stale; every track at least every `keepalive_s` (1 s: DT1 learns the state again
  after a lost datagram).
- Not seen: where `could_see(track)` says the camera could see it (in the frame, not occluded by the
  robot, not at the border, not too close), for `remove_after_s` in a row → `removed=True` and the
  track ends. In a blind spot (could_see false, or an at-border box on it) it keeps its last pose with
  `visible=False`: stale, sent once on the change, then with the keepalive.

`camera_could_see(frame)` is a `could_see` for one RGB-D frame: the reference point projects inside the
image with a margin, lies farther than the depth camera's minimum range, and nothing in the frame's
depth is clearly in front of it (the robot's arm, another object).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from dualtwin.errors import ConfigError
from dualtwin.link.messages import ObjectUpdate
from dualtwin.perception.tool_pose import yaw_error_rad
from dualtwin.spatial import quat_from_euler_xyz

if TYPE_CHECKING:
    from dualtwin.camera.source import RgbdFrame
    from dualtwin.perception.known import ToolObservation

_MAX_OBJECT_ID = 0xFFFF


@dataclass(frozen=True, kw_only=True)
class KnownTrackerConfig:
    """The issue's rules as numbers (module doc)."""

    min_confidence: float = 0.9
    position_change_m: float = 0.002
    yaw_change_deg: float = 5.0
    keepalive_s: float = 1.0
    remove_after_s: float = 1.0
    match_distance_m: float = 0.05

    def __post_init__(self) -> None:
        if not 0.0 <= self.min_confidence <= 1.0:
            raise ConfigError(
                f"KnownTrackerConfig.min_confidence must be in [0, 1], got {self.min_confidence}"
            )
        for name in (
            "position_change_m",
            "yaw_change_deg",
            "keepalive_s",
            "remove_after_s",
            "match_distance_m",
        ):
            if not getattr(self, name) > 0:
                raise ConfigError(f"KnownTrackerConfig.{name} must be positive, got {getattr(self, name)}")


@dataclass(frozen=True)
class TrackedTool:
    """What the tracker believes of one tool: what `could_see` is asked about."""

    object_id: int
    class_id: int
    kind: str
    position_m: np.ndarray
    yaw_rad: float
    size_m: tuple[float, float, float]
    yaw_symmetry_deg: float
    visible: bool
    last_seen_s: float


@dataclass
class _Track:
    object_id: int
    class_id: int
    kind: str
    confidence: float
    position_m: np.ndarray
    yaw_rad: float
    size_m: tuple[float, float, float]
    yaw_symmetry_deg: float
    last_seen_s: float
    visible: bool = True
    sent_position_m: np.ndarray | None = None
    sent_yaw_rad: float = 0.0
    sent_visible: bool = True
    sent_s: float = -math.inf
    missing_since_s: float | None = None

    def view(self) -> TrackedTool:
        return TrackedTool(
            object_id=self.object_id,
            class_id=self.class_id,
            kind=self.kind,
            position_m=self.position_m.copy(),
            yaw_rad=self.yaw_rad,
            size_m=self.size_m,
            yaw_symmetry_deg=self.yaw_symmetry_deg,
            visible=self.visible,
            last_seen_s=self.last_seen_s,
        )


class KnownToolTracker:
    """Tracks known tools across frames and says what DT1 must be told (module doc)."""

    def __init__(self, config: KnownTrackerConfig | None = None) -> None:
        self.config = config or KnownTrackerConfig()
        self._tracks: dict[int, _Track] = {}
        self._next_id = 1

    @property
    def tracks(self) -> list[TrackedTool]:
        """The tools tracked now, by object id."""
        return [self._tracks[k].view() for k in sorted(self._tracks)]

    def _new_id(self) -> int:
        for _ in range(_MAX_OBJECT_ID):
            candidate = self._next_id
            self._next_id = self._next_id % _MAX_OBJECT_ID + 1
            if candidate not in self._tracks:
                return candidate
        raise ConfigError(f"KnownToolTracker: all {_MAX_OBJECT_ID} object ids are in use")

    def _match(
        self, observations: Sequence[ToolObservation], tracks: Sequence[_Track], max_distance_m: float
    ) -> dict[int, int]:
        """Return {observation index: track id}, greedily nearest first, same class, within max_distance_m."""
        pairs = []
        for i, obs in enumerate(observations):
            for track in tracks:
                if track.class_id != obs.class_id:
                    continue
                distance = float(np.linalg.norm(np.asarray(obs.position_m) - track.position_m))
                if distance <= max_distance_m:
                    pairs.append((distance, i, track.object_id))
        pairs.sort()
        matched: dict[int, int] = {}
        used: set[int] = set()
        for _, i, object_id in pairs:
            if i not in matched and object_id not in used:
                matched[i] = object_id
                used.add(object_id)
        return matched

    def update(
        self,
        observations: Sequence[ToolObservation],
        now_s: float,
        *,
        could_see: Callable[[TrackedTool], bool],
    ) -> list[ObjectUpdate]:
        """Fold one frame's observations in and return the ObjectUpdates to send now, by object id."""
        c = self.config
        confident = [o for o in observations if o.confidence >= c.min_confidence]
        whole = [o for o in confident if not o.at_border]
        cut = [o for o in confident if o.at_border]
        seen: set[int] = set()
        fresh: set[int] = set()
        matched = self._match(whole, list(self._tracks.values()), c.match_distance_m)
        for i, object_id in matched.items():
            self._observe(self._tracks[object_id], whole[i], now_s)
            seen.add(object_id)
        for i, obs in enumerate(whole):
            if i in matched:
                continue
            track = _Track(
                object_id=self._new_id(),
                class_id=obs.class_id,
                kind=obs.kind,
                confidence=obs.confidence,
                position_m=np.array(obs.position_m, float),
                yaw_rad=float(obs.yaw_rad),
                size_m=tuple(obs.size_m),
                yaw_symmetry_deg=float(obs.yaw_symmetry_deg),
                last_seen_s=now_s,
            )
            self._tracks[track.object_id] = track
            seen.add(track.object_id)
            fresh.add(track.object_id)
        unseen = [t for t in self._tracks.values() if t.object_id not in seen]
        blind = set(self._match(cut, unseen, 2 * c.match_distance_m).values())

        updates: list[ObjectUpdate] = []
        for object_id in sorted(self._tracks):
            track = self._tracks[object_id]
            if object_id in seen:
                track.missing_since_s = None
                track.visible = True
                if object_id in fresh or self._changed(track) or now_s - track.sent_s >= c.keepalive_s:
                    updates.append(self._send(track, now_s))
                continue
            if object_id in blind or not could_see(track.view()):
                track.missing_since_s = None
                track.visible = False
            else:
                if track.missing_since_s is None:
                    track.missing_since_s = now_s
                if now_s - track.missing_since_s >= c.remove_after_s:
                    updates.append(self._send(track, now_s, removed=True))
                    del self._tracks[object_id]
                    continue
            if track.visible != track.sent_visible or now_s - track.sent_s >= c.keepalive_s:
                updates.append(self._send(track, now_s))
        return updates

    def _observe(self, track: _Track, obs: ToolObservation, now_s: float) -> None:
        track.position_m = np.array(obs.position_m, float)
        track.yaw_rad = float(obs.yaw_rad)
        track.confidence = obs.confidence
        track.last_seen_s = now_s

    def _changed(self, track: _Track) -> bool:
        c = self.config
        if track.sent_position_m is None or not track.sent_visible:
            return True
        if float(np.linalg.norm(track.position_m - track.sent_position_m)) > c.position_change_m:
            return True
        turned = yaw_error_rad(track.yaw_rad, track.sent_yaw_rad, track.yaw_symmetry_deg)
        return math.degrees(turned) > c.yaw_change_deg

    def _send(self, track: _Track, now_s: float, *, removed: bool = False) -> ObjectUpdate:
        track.sent_position_m = track.position_m.copy()
        track.sent_yaw_rad = track.yaw_rad
        track.sent_visible = track.visible
        track.sent_s = now_s
        return ObjectUpdate(
            object_id=track.object_id,
            class_id=track.class_id,
            confidence=min(max(track.confidence, 0.0), 1.0),
            position_m=tuple(float(x) for x in track.position_m),
            orientation=tuple(float(q) for q in quat_from_euler_xyz(np.array([0.0, 0.0, track.yaw_rad]))),
            size_m=track.size_m,
            visible=track.visible,
            removed=removed,
        )


def camera_could_see(
    frame: RgbdFrame,
    *,
    border_margin_px: float = 8.0,
    min_range_m: float = 0.25,
    occlusion_margin_m: float = 0.02,
) -> Callable[[TrackedTool], bool]:
    """Return a `could_see` for this frame: whether the camera could see a tracked tool (module doc).

    The tool's extent (half its length, projected) must lie inside the image by border_margin_px; its
    reference point must be farther than min_range_m along the optical axis; and the frame's median depth
    around its projection must not be nearer than the tool by more than occlusion_margin_m.
    """
    from dualtwin.camera.source import project_points

    inverse = frame.camera_pose.inverse()
    intr = frame.intrinsics
    height, width = frame.depth_m.shape

    def could_see(track: TrackedTool) -> bool:
        optical = inverse.apply(np.asarray(track.position_m, float))
        if optical[2] < min_range_m:
            return False
        u, v = project_points(intr, optical)
        reach_px = intr.fx * max(track.size_m[0], 0.0) / 2 / optical[2]
        margin = border_margin_px + reach_px
        if not (margin <= u <= width - 1 - margin and margin <= v <= height - 1 - margin):
            return False
        ui, vi = int(round(u)), int(round(v))
        window = frame.depth_m[max(vi - 2, 0) : vi + 3, max(ui - 2, 0) : ui + 3]
        measured = window[window > 0]
        if len(measured) == 0:
            return True  # no depth there (an edge, a shadow): nothing says it is hidden
        return not float(np.median(measured)) < optical[2] - occlusion_margin_m

    return could_see
