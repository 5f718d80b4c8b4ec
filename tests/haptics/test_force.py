"""ForceRenderer: contact reflection and scaling, the ramp and the device limits, haptic walls, counters."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dualtwin.errors import ConfigError
from dualtwin.haptics.device import GEOMAGIC_TOUCH_LIMITS, HapticLimits
from dualtwin.haptics.force import (
    ForceRenderer,
    ForceRendererConfig,
    GeofenceBox,
    burst_budget_after,
    burst_force_cap,
    clamp_magnitude,
    contact_force_to_stylus,
    force_scale,
    slew_limit,
    wall_force,
    wall_penetration,
)
from dualtwin.spatial import quat_from_axis_angle, quat_to_matrix
from dualtwin.twin.twin import DigitalTwin

DT_S = 0.001
PEAK_N = GEOMAGIC_TOUCH_LIMITS.peak_force_n
CONTINUOUS_N = GEOMAGIC_TOUCH_LIMITS.continuous_force_n
ORIGIN = np.zeros(3)


def render_for(renderer: ForceRenderer, force_table_n, ticks: int, position_m=ORIGIN) -> np.ndarray:
    """Render the same input for `ticks` ticks; return the magnitudes (ticks,)."""
    force = np.asarray(force_table_n, dtype=float)
    position = np.asarray(position_m, dtype=float)
    return np.array([np.linalg.norm(renderer.render(force, position, DT_S)) for _ in range(ticks)])


def moving_average(values: np.ndarray, window: int) -> np.ndarray:
    """Return the trailing moving average of `values` over `window` samples, zeros before the start."""
    padded = np.cumsum(np.concatenate([np.zeros(window), values]))
    return (padded[window:] - padded[:-window]) / window


def solve_pen_down_ik(twin: DigitalTwin, target: np.ndarray) -> np.ndarray:
    """Damped least squares on the pen tip's position and axis (as in tests/twin/test_twin.py)."""
    m = twin.model
    data = mujoco.MjData(m)
    data.qpos[:6] = twin.joint_positions()
    site = m.site("pen_tip").id
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for _ in range(200):
        mujoco.mj_kinematics(m, data)
        mujoco.mj_comPos(m, data)
        mujoco.mj_jacSite(m, data, jp, jr, site)
        axis = data.site_xmat[site].reshape(3, 3)[:, 2]
        err = np.concatenate([target - data.site_xpos[site], np.cross(axis, [0, 0, -1])])
        jac = np.vstack([jp[:, :6], jr[:, :6]])
        data.qpos[:6] += jac.T @ np.linalg.solve(jac @ jac.T + 1e-6 * np.eye(6), err)
    return data.qpos[:6].copy()


# --- contact reflection ----------------------------------------------------------------------------------


def test_pen_pressed_into_the_table_pushes_the_stylus_up_within_limits():
    with DigitalTwin() as twin:
        twin.command_joints(solve_pen_down_ik(twin, np.array([0.03, 0.02, -0.005])))
        twin.step(1500)
        contact = twin.tool_tip_contact()
        assert contact.in_contact
        renderer = ForceRenderer()
        tip = twin.tool_tip_pose().position
        for _ in range(60):  # 60 ms: past the ramp (2 N at 100 N/s takes 21 ms), within the burst budget
            twin.step(1)
            force = renderer.render(twin.tool_tip_contact().force_vector_n, tip, DT_S)
    pushed_n = contact.force_vector_n[2]
    assert pushed_n > 1.0  # the pen's spring, 5.2 mm compressed
    assert force[2] > 0.95 * np.linalg.norm(force)  # up, as the table pushes the pen up
    assert np.linalg.norm(force) <= PEAK_N
    assert force[2] == pytest.approx(pushed_n, rel=0.05)  # 1:1, gain 1: a 2 N press feels like 2 N


def test_synthetic_press_is_rendered_one_to_one_after_the_ramp():
    renderer = ForceRenderer()
    magnitudes = render_for(renderer, [0.0, 0.0, 0.5], 20)
    np.testing.assert_allclose(magnitudes[:5], [0.1, 0.2, 0.3, 0.4, 0.5])  # 100 N/s at 1 kHz
    np.testing.assert_allclose(renderer.force_n, [0.0, 0.0, 0.5])


def test_free_space_renders_exactly_zero_once_the_ramp_settles():
    renderer = ForceRenderer()
    render_for(renderer, [0.3, 0.0, 1.5], 30)
    magnitudes = render_for(renderer, ORIGIN, 40)
    assert np.all(np.diff(magnitudes) <= 0)  # ramps down, never jumps
    assert magnitudes[-1] == 0.0
    np.testing.assert_array_equal(renderer.force_n, [0.0, 0.0, 0.0])


def test_contact_is_rotated_into_the_stylus_frame():
    r_align = quat_to_matrix(quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), math.pi / 2))
    renderer = ForceRenderer(r_align=r_align)
    render_for(renderer, [0.5, 0.0, 0.0], 10)  # table +x is stylus −y when the stylus is turned 90°
    np.testing.assert_allclose(renderer.force_n, [0.0, -0.5, 0.0], atol=1e-12)


@pytest.mark.parametrize(("rule", "expected_n"), [("stiffness", 0.65), ("force", 0.5), ("power", 0.5 / 1.3)])
def test_micro_scaling_follows_the_chosen_rule(rule, expected_n):
    renderer = ForceRenderer(ForceRendererConfig(scaling_rule=rule), ratio=1.3)
    render_for(renderer, [0.0, 0.0, 0.5], 20)
    assert renderer.force_n[2] == pytest.approx(expected_n)


def test_stiffness_rule_keeps_the_felt_stiffness_at_any_scaling():
    # A surface of stiffness k pushed by a stylus travel Δs: the pen goes Δs/ratio deep.
    k_n_per_m, travel_m = 400.0, 0.001
    felt = []
    for ratio in (0.7, 1.0, 1.3):
        renderer = ForceRenderer(ratio=ratio)
        render_for(renderer, [0.0, 0.0, k_n_per_m * travel_m / ratio], 20)
        felt.append(renderer.force_n[2] / travel_m)
    np.testing.assert_allclose(felt, k_n_per_m)


def test_gain_scales_and_set_ratio_changes_smoothly():
    renderer = ForceRenderer(ForceRendererConfig(gain=0.5))
    render_for(renderer, [0.0, 0.0, 1.0], 20)
    assert renderer.force_n[2] == pytest.approx(0.5)
    renderer.set_ratio(1.3)
    magnitudes = render_for(renderer, [0.0, 0.0, 1.0], 20)
    assert magnitudes[0] - 0.5 <= 0.1 + 1e-12
    assert magnitudes[-1] == pytest.approx(0.65)


# --- limits ----------------------------------------------------------------------------------------------


def test_sustained_hard_push_bursts_then_settles_below_the_continuous_force():
    renderer = ForceRenderer()
    magnitudes = render_for(renderer, [0.0, 0.0, 5.0], 4000)
    assert magnitudes.max() == pytest.approx(PEAK_N)  # the peak, briefly
    assert np.all(magnitudes <= PEAK_N + 1e-12)
    assert moving_average(magnitudes, 1000).max() <= CONTINUOUS_N + 1e-9
    sustained_n = renderer.config.sustained_force_n
    np.testing.assert_allclose(magnitudes[500:], sustained_n)  # no gap: it settles, it does not pulse
    assert np.all(np.abs(np.diff(magnitudes)) <= 0.1 + 1e-12)
    stats = renderer.stats
    assert stats.peak_rendered_n == pytest.approx(PEAK_N)
    assert stats.clamped_ticks >= 3900 and stats.continuous_clamped_ticks >= 3800
    assert stats.mean_rendered_n == pytest.approx(magnitudes.mean())


def test_burst_budget_refills_when_the_force_drops():
    renderer = ForceRenderer()
    render_for(renderer, [0.0, 0.0, 5.0], 1000)
    assert renderer.burst_budget_n_s < 1e-3
    render_for(renderer, ORIGIN, 1000)
    assert renderer.burst_budget_n_s == pytest.approx(renderer.config.burst_budget_capacity_n_s)


segments = st.lists(
    st.tuples(
        st.tuples(*[st.floats(-8.0, 8.0, allow_nan=False, allow_infinity=False)] * 3),
        st.integers(20, 1200),
    ),
    min_size=1,
    max_size=6,
)


@settings(max_examples=25, deadline=None)
@given(
    segments=segments,
    ratio=st.sampled_from([0.7, 1.0, 1.3]),
    wall=st.booleans(),
    jitter=st.floats(0.0, 0.5),
)
def test_output_never_exceeds_peak_continuous_or_ramp(segments, ratio, wall, jitter):
    config = ForceRendererConfig(geofence=GeofenceBox.threshold("x", 0.0) if wall else None)
    renderer = ForceRenderer(config, ratio=ratio)
    rng = np.random.default_rng(len(segments))
    outputs = []
    position = np.zeros(3)
    for force, ticks in segments:
        base = np.array(force)
        for _ in range(ticks):
            contact = base * (1.0 + jitter * rng.standard_normal())  # contact chatter
            position[0] = 0.004 * math.sin(len(outputs) * 0.01)  # in and out through the wall
            outputs.append(renderer.render(contact, position, DT_S).copy())
    forces = np.array(outputs)
    magnitudes = np.linalg.norm(forces, axis=1)
    assert magnitudes.max() <= PEAK_N * (1 + 1e-12)
    assert moving_average(magnitudes, 1000).max() <= CONTINUOUS_N * (1 + 1e-9)
    steps = np.linalg.norm(np.diff(np.vstack([np.zeros(3), forces]), axis=0), axis=1)
    assert steps.max() <= config.slew_n_per_s * DT_S * (1 + 1e-9)


def test_limits_hold_at_an_irregular_tick_rate():
    renderer = ForceRenderer()
    rng = np.random.default_rng(3)
    times, magnitudes = [], []
    t = 0.0
    for _ in range(5000):
        dt = float(rng.uniform(0.0002, 0.003))
        previous = renderer.force_n.copy()
        force = renderer.render(np.array([0.0, 0.0, 4.0 * rng.random()]), ORIGIN, dt)
        assert np.linalg.norm(force - previous) <= 100.0 * dt * (1 + 1e-9)
        t += dt
        times.append(t)
        magnitudes.append((np.linalg.norm(force), dt))
    # The force's integral over every 1 s span stays within 1 s × the continuous force.
    impulse = np.cumsum([m * dt for m, dt in magnitudes])
    ends = np.array(times)
    starts_index = np.searchsorted(ends, ends - 1.0)
    window_impulse = impulse - np.where(starts_index > 0, impulse[starts_index - 1], 0.0)
    assert window_impulse.max() <= CONTINUOUS_N * (1.0 + 1e-9) + 0.003 * PEAK_N  # + one tick's slop


def test_a_device_with_other_limits_is_respected():
    limits = HapticLimits(workspace_m=(0.1, 0.1, 0.1), peak_force_n=1.0, continuous_force_n=0.5)
    renderer = ForceRenderer(ForceRendererConfig(limits=limits))
    magnitudes = render_for(renderer, [0.0, 0.0, 5.0], 3000)
    assert magnitudes.max() == pytest.approx(1.0)
    assert moving_average(magnitudes, 1000).max() <= 0.5 + 1e-9


# --- walls -----------------------------------------------------------------------------------------------


def test_wall_pushes_back_towards_the_threshold_harder_with_depth():
    fence = GeofenceBox.threshold("x", 0.05)  # the paper's vertical threshold: keep x ≤ 5 cm
    pushes = []
    for depth_m in (0.0, 0.0005, 0.001, 0.002, 0.003, 0.006):
        renderer = ForceRenderer(ForceRendererConfig(geofence=fence))
        render_for(renderer, ORIGIN, 50, position_m=[0.05 + depth_m, 0.01, 0.02])
        force = renderer.force_n
        assert force[1] == 0.0 and force[2] == 0.0
        assert force[0] <= 0.0  # back towards the boundary, never further in
        pushes.append(-force[0])
    assert pushes[0] == 0.0  # on the boundary: no force
    assert np.all(np.diff(pushes) > 0)
    np.testing.assert_allclose(pushes[1:4], [0.4, 0.8, 1.6])  # 800 N/m
    assert max(pushes) <= PEAK_N + 1e-12
    assert pushes[-1] == pytest.approx(PEAK_N)


def test_wall_stops_a_pushing_hand_at_the_threshold():
    # A hand that would move at 0.1 m/s, pushing 0.5 N against a damped arm (5 N·s/m), towards x = 5 cm.
    fence = GeofenceBox.threshold("x", 0.05)
    renderer = ForceRenderer(ForceRendererConfig(geofence=fence))
    hand_n, arm_damping_n_s_per_m = 0.5, 5.0
    position = np.array([0.04, 0.0, 0.0])
    deepest_m = 0.0
    trace = []
    for _ in range(2000):
        force = renderer.render(ORIGIN, position, DT_S)
        position[0] += (hand_n + force[0]) / arm_damping_n_s_per_m * DT_S
        deepest_m = max(deepest_m, position[0] - 0.05)
        trace.append(position[0])
    rest_depth_m = hand_n / renderer.config.wall_stiffness_n_per_m  # F_hand / k
    assert position[0] - 0.05 == pytest.approx(rest_depth_m, rel=0.05)
    assert deepest_m < 2 * rest_depth_m  # the ramp lets it overshoot a little, not pass
    assert abs(trace[-1] - trace[-500]) < 1e-6  # arrested
    assert renderer.stats.wall_ticks > 1000


def test_wall_stiffness_is_felt_at_the_stylus_whatever_the_scaling():
    fence = GeofenceBox(upper_m=(math.inf, math.inf, 0.1))
    renderer = ForceRenderer(ForceRendererConfig(geofence=fence), ratio=2.0)
    render_for(renderer, ORIGIN, 50, position_m=[0.0, 0.0, 0.1005])  # 0.5 mm of table = 1 mm of stylus
    assert renderer.force_n[2] == pytest.approx(-0.8)


def test_wall_never_pulls_a_hand_that_leaves_it():
    penetration = np.array([0.001, 0.0, 0.0])
    leaving_fast = np.array([-2.0, 0.0, 0.0])
    np.testing.assert_array_equal(wall_force(penetration, leaving_fast, 800.0, 1.0), [0.0, 0.0, 0.0])
    entering = np.array([0.1, 0.0, 0.0])
    np.testing.assert_allclose(wall_force(penetration, entering, 800.0, 1.0), [-0.9, 0.0, 0.0])


# --- pure pieces -----------------------------------------------------------------------------------------


def test_pure_pieces():
    assert force_scale("stiffness", 1.3, 2.0) == pytest.approx(2.6)
    assert force_scale("power", 2.0, 1.0) == pytest.approx(0.5)
    with pytest.raises(ConfigError, match="rule"):
        force_scale("loud", 1.0, 1.0)
    r = quat_to_matrix(quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), math.pi / 2))
    np.testing.assert_allclose(
        contact_force_to_stylus(np.array([1.0, 0.0, 0.0]), r, 2.0), [0, -2, 0], atol=1e-12
    )
    np.testing.assert_allclose(clamp_magnitude(np.array([3.0, 4.0, 0.0]), 1.0), [0.6, 0.8, 0.0])
    np.testing.assert_allclose(clamp_magnitude(np.array([0.3, 0.4, 0.0]), 1.0), [0.3, 0.4, 0.0])
    np.testing.assert_allclose(slew_limit(np.zeros(3), np.array([0.0, 3.0, 4.0]), 0.5), [0.0, 0.3, 0.4])
    np.testing.assert_allclose(slew_limit(np.ones(3), np.array([1.0, 1.0, 1.2]), 0.5), [1.0, 1.0, 1.2])
    box_lower, box_upper = np.array([-1.0, -1.0, 0.0]), np.array([1.0, 1.0, math.inf])
    np.testing.assert_allclose(
        wall_penetration(np.array([1.5, 0.0, -0.2]), box_lower, box_upper), [0.5, 0, -0.2]
    )
    np.testing.assert_array_equal(
        wall_penetration(np.array([0.5, 0.0, 9.0]), box_lower, box_upper), [0, 0, 0]
    )
    # The cap x satisfies x·dt + x²/(2·slew) = budget, so ramping from x to 0 stays in budget.
    x = burst_force_cap(0.2, 100.0, 0.001)
    assert x * 0.001 + x * x / 200.0 == pytest.approx(0.2)
    assert burst_force_cap(0.0, 100.0, 0.001) == 0.0
    assert burst_budget_after(0.1, 1.0, 0.5, 0.01, 1.0) == pytest.approx(0.095)
    assert burst_budget_after(0.999, 0.0, 0.5, 0.01, 1.0) == 1.0


# --- configuration and errors -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("gain", -1.0),
        ("gain", math.nan),
        ("scaling_rule", "loud"),
        ("slew_n_per_s", 0.0),
        ("wall_stiffness_n_per_m", 1e6),
        ("wall_damping_n_s_per_m", -1.0),
        ("velocity_cutoff_hz", 0.0),
        ("continuous_window_s", 0.0),
        ("sustained_force_fraction", 1.5),
        ("geofence", (0.0, 0.0, 0.0)),
    ],
)
def test_bad_config_names_the_field(field, value):
    with pytest.raises(ConfigError, match=field):
        ForceRendererConfig(**{field: value})


def test_bad_geofences_are_refused():
    with pytest.raises(ConfigError, match="below"):
        GeofenceBox(lower_m=(0.0, 0.0, 0.0), upper_m=(1.0, -1.0, 1.0))
    with pytest.raises(ConfigError, match="finite face"):
        GeofenceBox()
    with pytest.raises(ConfigError, match="axis"):
        GeofenceBox.threshold("w", 0.1)
    fence = GeofenceBox.threshold("z", 0.02, keep="above")
    assert fence.contains(np.array([5.0, -5.0, 0.03])) and not fence.contains(np.array([0.0, 0.0, 0.01]))


def test_bad_inputs_raise():
    renderer = ForceRenderer(ForceRendererConfig(geofence=GeofenceBox.threshold("x", 0.0)))
    with pytest.raises(ValueError, match="contact_force_table_n"):
        renderer.render(np.array([math.nan, 0.0, 0.0]), ORIGIN, DT_S)
    with pytest.raises(ValueError, match="stylus_position_table_m"):
        renderer.render(ORIGIN, np.array([0.0, math.inf, 0.0]), DT_S)
    with pytest.raises(ValueError, match="dt_s"):
        renderer.render(ORIGIN, ORIGIN, 0.0)
    with pytest.raises(ConfigError, match="rotation"):
        ForceRenderer(r_align=np.diag([1.0, 1.0, -1.0]))


def test_render_returns_the_same_read_only_array():
    renderer = ForceRenderer()
    first = renderer.render(np.array([0.0, 0.0, 0.2]), ORIGIN, DT_S)
    second = renderer.render(np.array([0.0, 0.0, 0.2]), ORIGIN, DT_S)
    assert first is second and not first.flags.writeable
    renderer.reset()
    np.testing.assert_array_equal(renderer.force_n, 0.0)
    assert renderer.stats.ticks == 0
