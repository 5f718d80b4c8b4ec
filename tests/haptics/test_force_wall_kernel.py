"""The renderer's wall step (force_kernels.add_wall) equals the numpy code it replaces to the bit: the
velocity's low-pass, then wall_force in stylus metres, rotated by r_align, added to the desired force."""

import math

import numpy as np

from dualtwin.haptics.force import ForceRenderer, ForceRendererConfig, wall_force
from dualtwin.spatial import quat_from_axis_angle, quat_to_matrix
from fakes.exact_fma import fma_vec_mat


class NumpyWall:
    """The wall step as numpy did it (ForceRenderer._add_wall before its kernel)."""

    def __init__(self, config: ForceRendererConfig, r_align: np.ndarray, ratio: float):
        self.config, self.r_align, self.ratio = config, r_align, ratio
        self.cutoff_rad_s = 2.0 * math.pi * config.velocity_cutoff_hz
        self.velocity, self.last, self.has_position = np.zeros(3), np.zeros(3), False

    def add(self, p: np.ndarray, dt_s: float, desired: np.ndarray, penetration: np.ndarray) -> bool:
        if self.has_position:
            scratch = np.subtract(p, self.last)
            scratch /= dt_s
            scratch -= self.velocity
            scratch *= 1.0 - math.exp(-self.cutoff_rad_s * dt_s)
            self.velocity += scratch
        self.last[:] = p
        self.has_position = True
        if not (penetration[0] or penetration[1] or penetration[2]):
            return False
        c = self.config
        table = wall_force(
            penetration * self.ratio,
            self.velocity * self.ratio,
            c.wall_stiffness_n_per_m,
            c.wall_damping_n_s_per_m,
        )
        desired += fma_vec_mat(table, self.r_align)  # numpy's `table @ r_align` on the Haswell BLAS
        return True


def test_the_wall_step_is_the_numpy_one_to_the_bit():
    rng = np.random.default_rng(3)
    r_align = quat_to_matrix(
        quat_from_axis_angle(np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8]), 0.7)
    )
    config = ForceRendererConfig()
    renderer = ForceRenderer(config, r_align=r_align, ratio=0.5)
    reference = NumpyWall(config, renderer._r_align, renderer.ratio)
    p = np.zeros(3)
    touched_ticks = 0
    for i in range(5000):
        p = p + rng.normal(size=3) * 1e-3
        penetration = rng.normal(size=3) * 5e-3
        penetration[rng.uniform(size=3) < 0.4] = 0.0  # axes inside the wall, or all of them
        if i % 7 == 0:
            penetration[:] = 0.0
        dt_s = 0.001 if i % 5 else 0.0013
        desired = rng.normal(size=3)
        expected = desired.copy()
        touched = renderer._add_wall(p, dt_s, desired, penetration)
        assert touched == reference.add(p, dt_s, expected, penetration)
        assert desired.tobytes() == expected.tobytes()
        assert renderer._velocity_m_s.tobytes() == reference.velocity.tobytes()
        touched_ticks += touched
    assert 1000 < touched_ticks < 5000
