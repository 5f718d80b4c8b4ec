"""The Robotiq 2F-85 (simple shapes, parallel jaws, one 0–255 command) holding a marker pen.

Frame: z along the tool axis, away from the flange; jaws close along x. The pen is fixed to the
gripper between the jaws: its tip carries the site `pen_tip` (z out of the tip) and a touch sensor.
"""

from __future__ import annotations

import mujoco
import numpy as np

from dualtwin.twin.ur3 import ROBOT_CONAFFINITY, ROBOT_CONTYPE, add_collision_sphere

# Robotiq 2F-85: 85 mm stroke, position register 0 (open) – 255 (closed) (hardware-facts.md).
STROKE_M = 0.085
JAW_TRAVEL_M = STROKE_M / 2
GRIPPER_COMMAND_MAX = 255
# Datasheet mass 0.925 kg (unverified); the shapes below share it.
GRIPPER_MASS_KG = 0.925
PEN_DIAMETER_M = 0.014
PEN_MASS_KG = 0.015

COUPLING_LENGTH_M = 0.011
HOUSING_END_M = 0.12
FINGER_LENGTH_M = 0.037
FINGERTIP_M = HOUSING_END_M + FINGER_LENGTH_M
# The pen sticks out 25 mm past the fingertips; its tip is this far from the flange.
PEN_TIP_M = FINGERTIP_M + 0.025
PEN_TIP_RADIUS_M = 0.0015
# Axial compliance of the held pen: 1 N per 2.5 mm, up to 6 mm (then the pen meets the jaws' stop).
PEN_STIFFNESS_N_PER_M = 400.0
PEN_DAMPING_NS_PER_M = 4.0
PEN_TRAVEL_M = 0.006

_BLACK = (0.08, 0.08, 0.09, 1.0)
_DARK = (0.22, 0.22, 0.24, 1.0)
_PAD = (0.35, 0.35, 0.37, 1.0)
_PEN_BODY = (0.1, 0.2, 0.75, 1.0)
_PEN_TIP = (0.05, 0.05, 0.1, 1.0)


def _geom(body, gtype, size, pos, rgba, mass, name="", fromto=None):
    geom = body.add_geom()
    if name:
        geom.name = name
    geom.type = gtype
    geom.size = list(size) + [0.0] * (3 - len(size))
    if fromto is not None:
        geom.fromto = np.array(fromto, dtype=float)
    else:
        geom.pos = list(pos)
    geom.rgba = rgba
    geom.mass = mass
    geom.contype = ROBOT_CONTYPE
    geom.conaffinity = ROBOT_CONAFFINITY
    return geom


def add_gripper_with_pen(flange_body: mujoco.MjsBody, flange_pos: list[float]) -> None:
    """Add the 2F-85 and its pen to `flange_body`, with the gripper's base at `flange_pos`."""
    cyl, box, sph = mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_SPHERE
    gripper = flange_body.add_body()
    gripper.name = "gripper_base"
    gripper.pos = flange_pos
    gripper.gravcomp = 1.0
    m = GRIPPER_MASS_KG - 2 * 0.04
    _geom(gripper, cyl, [0.0375], None, _BLACK, 0.1 * m, fromto=[0, 0, 0, 0, 0, COUPLING_LENGTH_M])
    _geom(gripper, cyl, [0.036], None, _BLACK, 0.3 * m, fromto=[0, 0, COUPLING_LENGTH_M, 0, 0, 0.062])
    _geom(gripper, box, [0.046, 0.029, 0.029], [0, 0, 0.091], _DARK, 0.6 * m, name="gripper_housing")

    # Collision spheres for RMPflow (the table is not checked against these: it is the drawing surface).
    add_collision_sphere(gripper, "collision_sphere_tool_0", [0, 0, 0.05], 0.045)
    add_collision_sphere(gripper, "collision_sphere_tool_1", [0, 0, 0.095], 0.052)
    add_collision_sphere(gripper, "collision_sphere_tool_2", [0.03, 0, 0.14], 0.02)
    add_collision_sphere(gripper, "collision_sphere_tool_3", [-0.03, 0, 0.14], 0.02)

    # Jaws: slide joints whose coordinate is the closure of each jaw, 0 (open) to where it meets the pen.
    closure_max = JAW_TRAVEL_M - PEN_DIAMETER_M / 2
    for side, sign in (("left", 1.0), ("right", -1.0)):
        finger = gripper.add_body()
        finger.name = f"{side}_finger"
        finger.pos = [sign * (JAW_TRAVEL_M + 0.007), 0, HOUSING_END_M + FINGER_LENGTH_M / 2]
        finger.gravcomp = 1.0
        joint = finger.add_joint()
        joint.name = f"{side}_finger_closure"
        joint.type = mujoco.mjtJoint.mjJNT_SLIDE
        joint.axis = [-sign, 0, 0]
        joint.range = [0.0, closure_max]
        joint.limited = mujoco.mjtLimited.mjLIMITED_TRUE
        joint.damping = [5.0, 0.0, 0.0]
        joint.armature = 0.01
        _geom(finger, box, [0.007, 0.012, FINGER_LENGTH_M / 2], [0, 0, 0], _DARK, 0.03)
        _geom(finger, box, [0.002, 0.011, 0.011], [-sign * 0.008, 0, 0.007], _PAD, 0.01)

    pen = gripper.add_body()
    pen.name = "pen"
    pen.gravcomp = 1.0
    # The pen gives along its axis (felt nib, soft finger pads, a little slip in the grip): without this a
    # position-controlled arm presses either not at all or with tens of newtons.
    spring = pen.add_joint()
    spring.name = "pen_spring"
    spring.type = mujoco.mjtJoint.mjJNT_SLIDE
    spring.axis = [0, 0, -1]  # pushed back towards the flange
    spring.range = [0.0, PEN_TRAVEL_M]
    spring.limited = mujoco.mjtLimited.mjLIMITED_TRUE
    spring.stiffness = [PEN_STIFFNESS_N_PER_M, 0.0, 0.0]
    spring.damping = [PEN_DAMPING_NS_PER_M, 0.0, 0.0]
    spring.armature = 0.002
    r = PEN_DIAMETER_M / 2
    _geom(
        pen,
        cyl,
        [r],
        None,
        _PEN_BODY,
        0.8 * PEN_MASS_KG,
        name="pen_body",
        fromto=[0, 0, 0.07, 0, 0, PEN_TIP_M - 0.014],
    )
    _geom(
        pen,
        cyl,
        [0.003],
        None,
        _PEN_TIP,
        0.15 * PEN_MASS_KG,
        fromto=[0, 0, PEN_TIP_M - 0.0145, 0, 0, PEN_TIP_M - PEN_TIP_RADIUS_M],
    )
    tip = _geom(
        pen,
        sph,
        [PEN_TIP_RADIUS_M],
        [0, 0, PEN_TIP_M - PEN_TIP_RADIUS_M],
        _PEN_TIP,
        0.05 * PEN_MASS_KG,
        name="pen_tip_geom",
    )
    tip.condim = 3
    # The nib's friction rules every contact it makes (highest priority). A felt nib glides; and MuJoCo's
    # soft contact makes a compliant nib sliding at μ ≥ 0.1 chatter at ~100 Hz, losing contact 5–10 % of
    # the time (measured at 40 mm/s); μ = 0.05 keeps it steadily on the paper.
    tip.priority = 3
    tip.friction = [0.05, 0.005, 0.0001]
    tip.solref = [0.004, 1.0]  # a stiff contact: the give is in the pen's spring, not in the contact
    site = pen.add_site()
    site.name = "pen_tip"
    site.pos = [0, 0, PEN_TIP_M]
    site.size = [0.002, 0, 0]
    site.group = 4
    touch = pen.add_site()
    touch.name = "pen_tip_touch_zone"
    touch.pos = [0, 0, PEN_TIP_M - PEN_TIP_RADIUS_M]
    touch.size = [PEN_TIP_RADIUS_M * 2.5, 0, 0]
    touch.group = 5
    add_collision_sphere(pen, "collision_sphere_pen_0", [0, 0, PEN_TIP_M - 0.02], 0.01)
    add_collision_sphere(pen, "collision_sphere_pen_1", [0, 0, PEN_TIP_M - 0.006], 0.006)


def add_gripper_actuator(spec: mujoco.MjSpec) -> None:
    """Add the jaw actuator (ctrl 0 open … 255 closed, like the Robotiq register) and the jaw coupling."""
    gear = GRIPPER_COMMAND_MAX / JAW_TRAVEL_M
    jaw_stiffness_n_per_m = 3000.0
    act = spec.add_actuator()
    act.name = "gripper"
    act.target = "left_finger_closure"
    act.trntype = mujoco.mjtTrn.mjTRN_JOINT
    act.gear = [gear, 0, 0, 0, 0, 0]
    act.set_to_position(kp=jaw_stiffness_n_per_m / gear**2, dampratio=1.0)
    act.ctrlrange = [0, GRIPPER_COMMAND_MAX]
    act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    max_grip_n = 100.0
    act.forcerange = [-max_grip_n / gear, max_grip_n / gear]
    act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE

    eq = spec.add_equality()
    eq.name = "jaws_move_together"
    eq.type = mujoco.mjtEq.mjEQ_JOINT
    eq.name1 = "right_finger_closure"
    eq.name2 = "left_finger_closure"
    eq.data[:5] = [0, 1, 0, 0, 0]

    sensor = spec.add_sensor()
    sensor.name = "pen_tip_touch"
    sensor.type = mujoco.mjtSensor.mjSENS_TOUCH
    sensor.objtype = mujoco.mjtObj.mjOBJ_SITE
    sensor.objname = "pen_tip_touch_zone"
