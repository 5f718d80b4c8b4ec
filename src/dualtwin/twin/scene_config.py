"""What the default world is made of: table, sheet and spiral, robot mount, cameras, object slots.

All positions are in the table frame, which is also MuJoCo's world frame: origin at the centre of the
table top, z up, x pointing away from the robot base.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from dualtwin.errors import ConfigError
from dualtwin.twin.cell_calibration import CellCalibration
from dualtwin.twin.scene_objects import SceneObject
from dualtwin.twin.spiral import SpiralConfig


def _check_positive(owner: str, **values: float) -> None:
    for name, value in values.items():
        if not value > 0:
            raise ConfigError(f"{owner}.{name} must be positive, got {value}")


@dataclass(frozen=True, kw_only=True)
class TableConfig:
    """The table: a top of size_m (x, y) and thickness, standing height_m above the floor."""

    size_m: tuple[float, float] = (0.9, 0.7)
    thickness_m: float = 0.03
    height_m: float = 0.75

    def __post_init__(self) -> None:
        _check_positive(
            "table", x=self.size_m[0], y=self.size_m[1], thickness_m=self.thickness_m, height_m=self.height_m
        )


@dataclass(frozen=True, kw_only=True)
class SheetConfig:
    """The paper sheet with the printed spiral, lying on the table; the spiral is centred on it."""

    size_m: tuple[float, float] = (0.297, 0.21)  # A4, landscape
    centre_m: tuple[float, float] = (0.0, 0.0)
    yaw_deg: float = 0.0
    spiral: SpiralConfig = field(default_factory=SpiralConfig)
    pixels_per_m: float = 3500.0

    def __post_init__(self) -> None:
        _check_positive("sheet", x=self.size_m[0], y=self.size_m[1], pixels_per_m=self.pixels_per_m)
        if 2 * self.spiral.outer_radius_m + self.spiral.path_width_m > min(self.size_m):
            raise ConfigError(
                f"the spiral (outer radius {self.spiral.outer_radius_m:.3f} m) does not fit on a sheet of "
                f"{self.size_m[0]} × {self.size_m[1]} m: use fewer turns, a smaller pitch or a larger sheet"
            )


@dataclass(frozen=True, kw_only=True)
class RobotMountConfig:
    """Where the UR3 base stands on the table, and which way it faces."""

    base_pos_m: tuple[float, float, float] = (-0.30, 0.0, 0.0)
    base_yaw_deg: float = 180.0


CAMERA_KINDS = ("d415", "view")
# The D415's colour/depth modes (datasheet), width × height: a `kind = "d415"` camera has one of them.
D415_SIZES_PX = ((424, 240), (480, 270), (640, 360), (640, 480), (848, 480), (1280, 720))


@dataclass(frozen=True, kw_only=True)
class CameraConfig:
    """A pinhole camera placed at pos_m looking at look_at_m; fovy_deg is the vertical field of view.

    `kind` "d415" is an RGB-D camera that perception compares with DT2's render (simulated, or a real
    RealSense selected by `serial`, its serial number as `rs-enumerate-devices` prints it); "view" is a
    camera for pictures only (the overview). A D415 that perception uses must stream a D415 mode
    (`D415_SIZES_PX`, checked there: camera/scene_cameras.py), so that scenes recorded before `kind`
    existed, whose overview is then a "d415" by default, still load.
    """

    name: str
    pos_m: tuple[float, float, float]
    look_at_m: tuple[float, float, float]
    fovy_deg: float
    width_px: int = 640
    height_px: int = 480
    kind: str = "d415"
    serial: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in CAMERA_KINDS:
            raise ConfigError(f"camera {self.name!r}: kind must be one of {CAMERA_KINDS}, got {self.kind!r}")
        if self.serial is not None and (
            self.kind != "d415" or not isinstance(self.serial, str) or not self.serial.strip()
        ):
            raise ConfigError(
                f"camera {self.name!r}: serial must be a non-empty serial number string on a D415 "
                f'(kind = "d415"), got {self.serial!r} on kind {self.kind!r}'
            )
        if not 1 <= self.fovy_deg <= 170:
            raise ConfigError(f"camera {self.name!r}: fovy_deg must be in [1, 170], got {self.fovy_deg}")
        if self.width_px < 8 or self.height_px < 8 or self.width_px > 4096 or self.height_px > 4096:
            raise ConfigError(
                f"camera {self.name!r}: size must be 8–4096 px, got {self.width_px}×{self.height_px}"
            )
        if tuple(self.pos_m) == tuple(self.look_at_m):
            raise ConfigError(f"camera {self.name!r}: pos_m and look_at_m are the same point")


# D415 at VGA: 640×480 with square pixels and a 40° vertical field of view (about 52° horizontal),
# the VGA depth FOV in hardware-facts.md; fx = fy = 240 / tan(20°) ≈ 659 px.
D415_VGA_FOVY_DEG = 40.0


def default_d415() -> CameraConfig:
    """Return the D415 on its mount: at the far corner of the table, looking down at the sheet at ~45°."""
    return CameraConfig(
        name="d415", pos_m=(0.50, 0.28, 0.58), look_at_m=(-0.04, 0.0, 0.0), fovy_deg=D415_VGA_FOVY_DEG
    )


def default_overview() -> CameraConfig:
    """Return a wide camera that shows the whole cell, for snapshots."""
    return CameraConfig(
        name="overview",
        pos_m=(0.75, -0.85, 0.75),
        look_at_m=(-0.12, 0.0, 0.12),
        fovy_deg=45.0,
        width_px=800,
        height_px=600,
        kind="view",
    )


@dataclass(frozen=True, kw_only=True)
class ObjectSlotsConfig:
    """How many objects of each shape, and known tools of each kind, can be added while running
    (pre-allocated, so no recompile). A scene file with more tools of one kind gets that many slots."""

    spheres: int = 64
    boxes: int = 8
    cylinders: int = 8
    capsules: int = 4
    tools_per_kind: int = 2  # of each kind in twin/tools.py's catalogue (twin/tool_slots.py)

    def __post_init__(self) -> None:
        for name in ("spheres", "boxes", "cylinders", "capsules", "tools_per_kind"):
            if not 0 <= getattr(self, name) <= 4096:
                raise ConfigError(f"object_slots.{name} must be in [0, 4096], got {getattr(self, name)}")

    def keeping(self, *shapes: str) -> ObjectSlotsConfig:
        """Return these slots with only the given shapes' ("sphere", "box", "cylinder", "capsule") and the
        tools': for a world whose code adds only those. Each slot is a mocap body that every physics and
        kinematics pass moves, used or not (the default 84 shape slots double the cost of an mj_step)."""
        fields = {"sphere": "spheres", "box": "boxes", "cylinder": "cylinders", "capsule": "capsules"}
        unknown = set(shapes) - set(fields)
        if unknown:
            raise ConfigError(f"object slot shapes are {', '.join(fields)}; got {', '.join(sorted(unknown))}")
        return dataclasses.replace(self, **{name: 0 for shape, name in fields.items() if shape not in shapes})


@dataclass(frozen=True, kw_only=True)
class SceneConfig:
    """The whole world of a twin (and, with differences, of the simulated physical robot)."""

    timestep_s: float = 0.001
    table: TableConfig = field(default_factory=TableConfig)
    sheet: SheetConfig = field(default_factory=SheetConfig)
    robot: RobotMountConfig = field(default_factory=RobotMountConfig)
    cameras: tuple[CameraConfig, ...] = field(default_factory=lambda: (default_d415(), default_overview()))
    object_slots: ObjectSlotsConfig = field(default_factory=ObjectSlotsConfig)
    objects: tuple[SceneObject, ...] = ()  # the physical world's extra objects (`[[object]]` in a scene file)
    # A registration's estimate of where the base and cameras really are (`dualtwin calibrate`): the twins
    # are built with it (twin/scene.py); the physical world ignores it (sim/world.py).
    calibration: CellCalibration | None = None
    # Home: pen tip 10 cm above the sheet centre, pointing straight down.
    home_joints_rad: tuple[float, float, float, float, float, float] = (
        -0.3839,
        -1.6454,
        1.7912,
        -1.7165,
        -1.5708,
        -0.3838,
    )

    def __post_init__(self) -> None:
        if not 1e-4 <= self.timestep_s <= 0.01:
            raise ConfigError(f"timestep_s must be in [0.0001, 0.01] s, got {self.timestep_s}")
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ConfigError(f"camera names must be unique, got {names}")
        serials = [c.serial for c in self.cameras if c.serial is not None]
        if len(set(serials)) != len(serials):
            raise ConfigError(f"camera serial numbers must be unique (one RealSense each), got {serials}")
        if self.calibration is not None:
            unknown = [c.name for c in self.calibration.cameras if c.name not in names]
            if unknown:
                raise ConfigError(
                    f"the calibration has cameras {unknown} that the scene does not (its cameras: {names}): "
                    "calibrate with this scene file"
                )
