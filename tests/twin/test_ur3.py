"""The UR3 model: MuJoCo's kinematics equal the official DH table; limits and masses are UR's."""

import mujoco
import numpy as np
import pytest

from dualtwin.twin.scene import build_scene
from dualtwin.twin.ur3 import (
    JOINT_NAMES,
    LINK_NAMES,
    UR3_LINK_MASS_KG,
    Ur3Params,
    dh_forward_kinematics,
)


@pytest.fixture(scope="module")
def model():
    return build_scene()


def test_mujoco_flange_pose_equals_dh_forward_kinematics(model):
    data = mujoco.MjData(model)
    base = model.body("base_link").id
    site = model.site("tool0").id
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.uniform(-np.pi, np.pi, 6)
        data.qpos[:6] = q
        mujoco.mj_kinematics(model, data)
        r_base = data.xmat[base].reshape(3, 3)
        p_rel = r_base.T @ (data.site_xpos[site] - data.xpos[base])
        r_rel = r_base.T @ data.site_xmat[site].reshape(3, 3)
        t = dh_forward_kinematics(q)
        np.testing.assert_allclose(p_rel, t[:3, 3], atol=1e-12)
        np.testing.assert_allclose(r_rel, t[:3, :3], atol=1e-12)


def test_zero_pose_reach_is_the_sum_of_the_link_lengths(model):
    t = dh_forward_kinematics(np.zeros(6))
    # a2 + a3 along −x, d4 across, d1 − d5 up (UR3 DH).
    np.testing.assert_allclose(
        t[:3, 3], [-0.24365 - 0.21325, -(0.11235 + 0.0819), 0.1519 - 0.08535], atol=1e-12
    )


def test_joint_limits_are_ur_limits_in_radians(model):
    ranges = np.array([model.jnt_range[model.joint(n).id] for n in JOINT_NAMES])
    np.testing.assert_allclose(ranges[:, 1], [2 * np.pi, 2 * np.pi, np.pi, 2 * np.pi, 2 * np.pi, 2 * np.pi])
    np.testing.assert_allclose(ranges[:, 0], -ranges[:, 1])


def test_link_masses_are_ur3_masses(model):
    masses = [model.body_mass[model.body(n).id] for n in LINK_NAMES]
    np.testing.assert_allclose(masses, UR3_LINK_MASS_KG, rtol=1e-9)


def test_params_reject_wrong_lengths():
    with pytest.raises(ValueError, match="link_mass_kg"):
        Ur3Params(link_mass_kg=(1.0, 2.0))
