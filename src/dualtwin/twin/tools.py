"""The catalogue of known surgical tools: six instruments modelled from MuJoCo primitives, true to size.

Each kind is a handful of primitive geoms (`ToolPart`, in the tool frame) that the scene builds into
hidden tool slots (twin/tool_slots.py) and scene files place by name (`known = true, kind = "forceps"`).
All share one steel-like colour (`TOOL_RGBA`) and material, as real instruments do: shape, not colour,
tells them apart.

**Tool frame** (the contract every part of issue 12 uses): origin = the tool's **reference point** = the
centre of its axis-aligned bounding box in its own frame; +x along the long axis towards the tip (the
blade, the jaws), +z up as it lies on the table, y = z × x. `dimensions_m` is that box: length (x),
width (y), height (z). A tool lying on the table at yaw ψ has the quaternion
`quat_from_euler_xyz((0, 0, ψ))` and its reference point at table height + dimensions_m[2] / 2. The
catalogue centres each kind's parts on the box, so the two agree by construction (tested).

| class | name | dimensions_m (x × y × z) | yaw symmetry | modelled on |
|---|---|---|---|---|
| 0 | scalpel | 0.156 × 0.009 × 0.0025 | 360° | #3 Bard-Parker handle with a #10 blade |
| 1 | forceps | 0.145 × 0.0136 × 0.006 | 360° | standard dressing (thumb) forceps, 5½" |
| 2 | scissors | 0.170 × 0.0508 × 0.004 | 360° | straight Mayo scissors, 6¾" |
| 3 | needle_driver | 0.152 × 0.0508 × 0.004 | 360° | Mayo-Hegar needle holder, 6" |
| 4 | retractor | 0.210 × 0.019 × 0.038 | 360° | Army-Navy retractor |
| 5 | suction_tip | 0.240 × 0.0286 × 0.012 | 360° | Yankauer suction tip (reusable, steel) |

(The exact figures are each kind's `dimensions_m`, computed from its parts.) Where the sizes come from:
the overall lengths are the nominal lengths instrument catalogues list for these patterns (a #3 handle
is 12.5 cm, a #10 blade adds about 3.5 cm; dressing forceps 14.5 cm; Mayo scissors 17 cm; Mayo-Hegar
6" = 15.2 cm; Army-Navy 21 cm; Yankauer about 24 cm without tubing). Widths, thicknesses, ring sizes
and where the pivot sits are our estimates from photographs of such instruments: each `description`
says which figure is which. MuJoCo has no torus, so a finger ring is a hexagon of six capsules.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dualtwin.errors import ConfigError
from dualtwin.spatial import quat_from_euler_xyz, quat_to_matrix
from dualtwin.twin.shapes import geom_size_from_dimensions

# Brushed stainless steel: a light, slightly blue grey (the material adds the specular highlight).
TOOL_RGBA: tuple[float, float, float, float] = (0.70, 0.72, 0.75, 1.0)
TOOL_MATERIAL = "tool_steel"
TOOL_SPECULAR = 0.6
TOOL_SHININESS = 0.7


@dataclass(frozen=True, kw_only=True)
class ToolPart:
    """One primitive geom of a tool, in the tool frame.

    `size_m` are full dimensions as in scene files (twin/shapes.py): box [x, y, z]; sphere [diameter];
    cylinder, capsule [diameter, length] (the capsule's length without its caps), along the part's z.
    `euler_deg`: extrinsic x, y, z rotations of the part.
    """

    shape: str
    size_m: tuple[float, ...]
    pos_m: tuple[float, float, float]
    euler_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        geom_size_from_dimensions(self.shape, self.size_m)  # raises with the expected layout
        if len(self.pos_m) != 3 or len(self.euler_deg) != 3:
            raise ConfigError(
                f"a tool part needs 3 pos_m and 3 euler_deg, got {self.pos_m}, {self.euler_deg}"
            )

    @property
    def quat(self) -> np.ndarray:
        """The part's orientation in the tool frame (w, x, y, z)."""
        return quat_from_euler_xyz(np.radians(self.euler_deg))

    def half_extents_m(self) -> np.ndarray:
        """Return the half sides of the part's tight axis-aligned box in the tool frame, about pos_m."""
        size = geom_size_from_dimensions(self.shape, self.size_m)  # MuJoCo's sizes (radii, half lengths)
        rotation = quat_to_matrix(self.quat)
        if self.shape == "box":
            return np.abs(rotation) @ size
        if self.shape == "sphere":
            return np.full(3, size[0])
        axis = rotation[:, 2]  # a cylinder's or capsule's axis
        radius, half_length = size[0], size[1]
        if self.shape == "cylinder":  # the rim circle's extent: r·√(1 − a_i²) on axis i
            return np.abs(axis) * half_length + radius * np.sqrt(np.clip(1.0 - axis**2, 0.0, 1.0))
        return np.abs(axis) * half_length + radius  # capsule: the segment swept by a sphere


@dataclass(frozen=True, kw_only=True)
class ToolKind:
    """One kind of known tool: its name, class id, parts (tool frame), bounding box and yaw symmetry."""

    name: str
    class_id: int
    parts: tuple[ToolPart, ...]
    dimensions_m: tuple[float, float, float]  # bounding box: length (x), width (y), height (z)
    yaw_symmetry_deg: float  # 360.0 (no symmetry) or 180.0 (looks the same turned half a turn)
    description: str  # what it is, its true size and the source of that size

    def __post_init__(self) -> None:
        if self.yaw_symmetry_deg not in (180.0, 360.0):
            raise ConfigError(f"tool {self.name!r}: yaw_symmetry_deg must be 180 or 360")
        if not self.parts:
            raise ConfigError(f"tool {self.name!r} has no parts")


def _bounds(parts: tuple[ToolPart, ...]) -> tuple[np.ndarray, np.ndarray]:
    lows = [np.asarray(p.pos_m) - p.half_extents_m() for p in parts]
    highs = [np.asarray(p.pos_m) + p.half_extents_m() for p in parts]
    return np.min(lows, axis=0), np.max(highs, axis=0)


def _kind(name: str, class_id: int, parts: list[ToolPart], description: str, symmetry: float = 360.0):
    """Build a ToolKind with its parts moved so that the bounding box is centred on the origin."""
    low, high = _bounds(tuple(parts))
    centre = (low + high) / 2
    centred = tuple(
        ToolPart(
            shape=p.shape,
            size_m=p.size_m,
            pos_m=tuple(round(float(v), 9) for v in np.asarray(p.pos_m) - centre),
            euler_deg=p.euler_deg,
        )
        for p in parts
    )
    dims = tuple(round(float(v), 9) for v in high - low)
    return ToolKind(
        name=name,
        class_id=class_id,
        parts=centred,
        dimensions_m=dims,
        yaw_symmetry_deg=symmetry,
        description=description,
    )


def _box(size, pos, yaw_deg: float = 0.0) -> ToolPart:
    return ToolPart(shape="box", size_m=tuple(size), pos_m=tuple(pos), euler_deg=(0.0, 0.0, yaw_deg))


def _bar(shape: str, diameter: float, start, end) -> ToolPart:
    """A cylinder or capsule whose axis runs from start to end in the tool's xy plane (z constant)."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    delta = end - start
    length = float(np.hypot(delta[0], delta[1]))
    yaw = math.degrees(math.atan2(delta[1], delta[0]))
    # Turn the part's z axis onto +x (y by 90°), then yaw it about z.
    return ToolPart(
        shape=shape,
        size_m=(diameter, length),
        pos_m=tuple((start + end) / 2),
        euler_deg=(0.0, 90.0, yaw),
    )


def _ring(centre_xy, radius_m: float, wire_m: float, z_m: float) -> list[ToolPart]:
    """A finger ring as a hexagon of six capsules of diameter wire_m around centre_xy (radius to the wire)."""
    cx, cy = centre_xy
    corners = [
        (
            cx + radius_m * math.cos(math.radians(30 + 60 * k)),
            cy + radius_m * math.sin(math.radians(30 + 60 * k)),
        )
        for k in range(7)
    ]
    return [_bar("capsule", wire_m, (*corners[k], z_m), (*corners[k + 1], z_m)) for k in range(6)]


def _scalpel() -> ToolKind:
    # Lies flat: handle and blade in one plane, the blade at mid-thickness of the handle.
    t = 0.0025  # handle thickness (estimate)
    z = t / 2
    return _kind(
        "scalpel",
        0,
        [
            _box((0.125, 0.009, t), (0.0625, 0.0, z)),  # #3 handle: 12.5 cm (catalogue), 9 mm wide (est.)
            _box((0.027, 0.0075, 0.0006), (0.1385, 0.0, z)),  # #10 blade body, 0.6 mm steel (estimate)
            _box((0.0053, 0.0053, 0.0006), (0.1520, 0.0, z), yaw_deg=45.0),  # the blade's point
        ],
        "Scalpel: a #3 Bard-Parker handle (12.5 cm, the catalogue length) with a #10 blade, which adds "
        "about 3.5 cm (catalogue); about 0.156 m in all. Handle width 9 mm, thickness 2.5 mm and blade "
        "width 7.5 mm are estimates from photographs.",
    )


def _forceps() -> ToolKind:
    # Dressing forceps resting on the edges of both arms, so the V of the open arms shows from above.
    height, arm_t, length = 0.006, 0.0018, 0.135
    half_angle = 2.5  # degrees: tips about 12 mm apart at rest (estimate)
    z = height / 2
    parts = [_box((0.010, 2 * arm_t + 0.0004, height), (0.005, 0.0, z))]  # the joined back end
    for side in (1, -1):
        yaw = side * half_angle
        centre = (0.010 + length / 2 * math.cos(math.radians(yaw)), length / 2 * math.sin(math.radians(yaw)))
        parts.append(_box((length, arm_t, height), (*centre, z), yaw_deg=yaw))
    return _kind(
        "forceps",
        1,
        parts,
        'Forceps: standard dressing (thumb) forceps, 5½" = 14.5 cm (catalogue length), lying on the '
        "edges of both arms with the tips about 12 mm apart. Arm width 6 mm, thickness 1.8 mm and the "
        "opening are estimates.",
    )


def _ringed(name: str, class_id: int, length: float, pivot_x: float, description: str, needle: bool):
    """Scissors and needle drivers: two finger rings, two shanks to a pivot, then blades or jaws."""
    t = 0.003  # shank and blade thickness (estimate)
    z = 0.002  # the rings' wire (4 mm) rests on the table; everything else at its height
    ring_r, ring_wire, ring_y = 0.0095, 0.004, 0.0139  # rings about 23 mm across (estimate)
    ring_x = ring_r * math.cos(math.radians(30.0)) + ring_wire / 2  # rings' end at x = 0
    parts: list[ToolPart] = []
    for side in (1, -1):
        parts += _ring((ring_x, side * ring_y), ring_r, ring_wire, z)
        shank_start = (ring_x + ring_r * math.cos(math.radians(side * 30.0)), side * (ring_y - 0.004), z)
        parts.append(_bar("cylinder", 0.004, shank_start, (pivot_x, side * 0.0015, z)))
    parts.append(ToolPart(shape="cylinder", size_m=(0.008, 0.004), pos_m=(pivot_x, 0.0, z)))  # pivot screw
    if needle:
        jaw = length - pivot_x
        parts.append(_box((0.6 * jaw, 0.0065, 0.004), (pivot_x + 0.3 * jaw, 0.0, z)))  # stout jaws
        parts.append(_box((0.4 * jaw, 0.0045, 0.004), (pivot_x + 0.8 * jaw, 0.0, z)))
        parts.append(_box((0.014, 0.012, 0.002), (ring_x + ring_r + 0.014, 0.0, z)))  # the ratchet
    else:
        blade = length - pivot_x
        parts.append(_box((0.8 * blade, 0.007, t), (pivot_x + 0.4 * blade, 0.0, z)))  # closed blades
        parts.append(_box((0.2 * blade, 0.004, t), (pivot_x + 0.9 * blade, 0.0, z)))  # blunt tips
    return _kind(name, class_id, parts, description)


def _scissors() -> ToolKind:
    return _ringed(
        "scissors",
        2,
        0.170,
        0.095,
        'Scissors: straight Mayo scissors, 6¾" = 17 cm (catalogue length), closed, lying flat. The '
        "pivot at 9.5 cm from the rings' end, blade width 7 mm and ring size (23 mm across) are "
        "estimates from photographs.",
        needle=False,
    )


def _needle_driver() -> ToolKind:
    return _ringed(
        "needle_driver",
        3,
        0.152,
        0.122,
        'Needle driver: a Mayo-Hegar needle holder, 6" = 15.2 cm (catalogue length), closed, lying '
        "flat: short stout jaws (3 cm), long shanks and a ratchet by the rings. Jaw length and width, "
        "the ratchet and ring size are estimates from photographs.",
        needle=True,
    )


def _retractor() -> ToolKind:
    # A flat band lying on the table, both blades bent up at 90° (the tip end's blade is the larger).
    band_t, band_w, length = 0.0025, 0.015, 0.21
    return _kind(
        "retractor",
        4,
        [
            _box((length, band_w, band_t), (length / 2, 0.0, band_t / 2)),
            _box((band_t, 0.019, 0.038), (length - band_t / 2, 0.0, 0.019)),  # large blade, 38 × 19 mm
            _box((band_t, 0.013, 0.025), (band_t / 2, 0.0, 0.0125)),  # small blade, 25 × 13 mm
        ],
        "Retractor: an Army-Navy retractor, 21 cm (catalogue length), lying on its band with both "
        'blades up. Blades of about 1½" × ¾" and 1" × ½" (catalogue figures, rounded), band width '
        "15 mm and thickness 2.5 mm are estimates.",
    )


def _suction_tip() -> ToolKind:
    # A Yankauer lying on its side: tubing connector, a handle, a thinner shaft bent in the table plane,
    # the bulb tip; one axis height (the handle's radius).
    z = 0.006
    bend = math.radians(12.0)
    shaft_start = np.array([0.150, 0.0, z])
    shaft_end = shaft_start + 0.087 * np.array([math.cos(bend), math.sin(bend), 0.0])
    return _kind(
        "suction_tip",
        5,
        [
            _bar("cylinder", 0.007, (0.0, 0.0, z), (0.028, 0.0, z)),  # tubing connector
            _bar("capsule", 0.012, (0.034, 0.0, z), (0.144, 0.0, z)),  # handle, 12 mm
            _bar("capsule", 0.006, tuple(shaft_start), tuple(shaft_end)),  # shaft, 6 mm
            ToolPart(shape="sphere", size_m=(0.009,), pos_m=tuple(shaft_end)),  # bulb tip
        ],
        "Suction tip: a reusable steel Yankauer, about 24 cm without tubing (catalogue lengths of "
        "Yankauer tips run 24-28 cm; ours is an estimate in that range). Handle 12 mm, shaft 6 mm, bulb "
        "9 mm and the 12° bend are estimates from photographs.",
    )


TOOL_CATALOGUE: tuple[ToolKind, ...] = (
    _scalpel(),
    _forceps(),
    _scissors(),
    _needle_driver(),
    _retractor(),
    _suction_tip(),
)
"""The known tools, by class id (0..5)."""

CLASS_NAMES: tuple[str, ...] = tuple(kind.name for kind in TOOL_CATALOGUE)
"""The kinds' names, by class id: the detector's class list."""

_BY_NAME = {kind.name: kind for kind in TOOL_CATALOGUE}


def tool_kind(name_or_class_id: str | int) -> ToolKind:
    """Return the catalogue's kind by name or class id; ConfigError listing the names otherwise."""
    if isinstance(name_or_class_id, bool):
        raise ConfigError(f"a tool kind is a name or a class id, got {name_or_class_id!r}")
    if isinstance(name_or_class_id, (int, np.integer)):
        if 0 <= int(name_or_class_id) < len(TOOL_CATALOGUE):
            return TOOL_CATALOGUE[int(name_or_class_id)]
        raise ConfigError(
            f"unknown tool class id {name_or_class_id}; class ids are 0..{len(TOOL_CATALOGUE) - 1}: "
            f"{', '.join(f'{k.class_id} {k.name}' for k in TOOL_CATALOGUE)}"
        )
    kind = _BY_NAME.get(name_or_class_id)  # type: ignore[arg-type]
    if kind is None:
        raise ConfigError(
            f"unknown tool kind {name_or_class_id!r}; the catalogue has {', '.join(CLASS_NAMES)}"
        )
    return kind
