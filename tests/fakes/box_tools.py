"""Tools made of scene objects laid out as a kind's parts, and a rendered frame of them with the true box.

For tests of the tool pose that must not depend on the catalogue's shapes: `Kind` and `Part` have the
fields perception/tool_pose.py reads of twin/tools.py's ToolKind and ToolPart. `SCALPEL` is an 8 mm
handle with a 1 mm blade (too thin for the depth), `BAR` a forceps-like bar symmetric under a half turn.
`placed(kind, reference_m, yaw_deg)` gives the scene objects of a kind lying on the table;
`frame_and_box(objects)` renders them through the SimulatedD415 and returns the frame and their true
image box (x1, y1, x2, y2) from the ground-truth segmentation.
"""

import math
from dataclasses import dataclass

import numpy as np

from dualtwin.camera.simulated import SimulatedD415
from dualtwin.sim.world import PhysicalWorld
from dualtwin.twin.scene_config import SceneConfig
from dualtwin.twin.scene_objects import SceneObject


@dataclass(frozen=True)
class Part:
    shape: str
    size_m: tuple
    pos_m: tuple
    euler_deg: tuple = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Kind:
    name: str
    parts: tuple
    dimensions_m: tuple
    yaw_symmetry_deg: float


# A scalpel-like kind: an 8 mm handle and a 1 mm blade, too thin to rise out of the depth noise.
SCALPEL = Kind(
    "test_scalpel",
    (
        Part("box", (0.08, 0.012, 0.008), (-0.02, 0.0, 0.0)),
        Part("box", (0.04, 0.008, 0.001), (0.04, 0.0, -0.0035)),
    ),
    (0.12, 0.012, 0.008),
    360.0,
)
# A forceps-like bar, the same under a half turn.
BAR = Kind("test_bar", (Part("box", (0.14, 0.012, 0.006), (0.0, 0.0, 0.0)),), (0.14, 0.012, 0.006), 180.0)


def placed(kind: Kind, reference_m, yaw_deg: float) -> list[SceneObject]:
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    objects = []
    for part in kind.parts:
        x, y, z = part.pos_m
        pos = (reference_m[0] + c * x - s * y, reference_m[1] + s * x + c * y, reference_m[2] + z)
        objects.append(
            SceneObject(shape=part.shape, size_m=part.size_m, pos_m=pos, euler_deg=(0, 0, yaw_deg))
        )
    return objects


def frame_and_box(objects):
    world = PhysicalWorld(SceneConfig(objects=tuple(objects)))
    with SimulatedD415(world) as camera:
        frame = camera.read()
        truth = camera.ground_truth_view()
    v, u = np.nonzero(np.isin(truth.segmentation, [o.geom_id for o in world.objects]))
    return frame, np.array([u.min(), v.min(), u.max() + 1, v.max() + 1], float)
