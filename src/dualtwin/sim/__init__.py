"""The simulated physical world (`PhysicalWorld`): the "real" cell the twins do not share, with its
variant (masses, friction, drive lag, base offset, encoder resolution), its objects and its ground truth.

The simulated robot (robot/simulated.py) and camera (camera/simulated.py) attach to a world; only the
world, and evaluation code (experiments/), reads its ground truth.
"""

from dualtwin.sim.ground_truth import GroundTruth, PenMarks, TipRecord, ToolPose
from dualtwin.sim.physical_file import load_physical_file, physical_variant_from_text
from dualtwin.sim.variant import UR3_ENCODER_RESOLUTION_RAD, PhysicalVariant, nominal_base_pose
from dualtwin.sim.world import PhysicalWorld, WorldObject

__all__ = [
    "UR3_ENCODER_RESOLUTION_RAD",
    "GroundTruth",
    "PenMarks",
    "PhysicalVariant",
    "PhysicalWorld",
    "TipRecord",
    "ToolPose",
    "WorldObject",
    "load_physical_file",
    "nominal_base_pose",
    "physical_variant_from_text",
]
