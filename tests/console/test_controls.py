"""The console's controls write the ConsoleCommands and the virtual stylus that loop 1 reads; only the
controlling page's count (STOP: any page's); the heartbeat stamp travels with them. Driven through the
handlers' methods on a SimulatedClock, with the real shared-memory channel, no browser."""

import numpy as np
import pytest

from dualtwin.console.arbitration import ControlArbiter
from dualtwin.console.controls import GRIPPER_PRESS_S, NUDGE_STEP_M, STYLUS_HOME_M, ConsoleControls
from dualtwin.console.heartbeat import PageHeartbeat
from dualtwin.errors import ConfigError
from dualtwin.haptics.console_input import ConsoleCommands, ConsoleInputChannel
from dualtwin.haptics.device import BUTTON_CLUTCH, BUTTON_GRIPPER, GEOMAGIC_TOUCH_LIMITS
from dualtwin.runtime.clock import SimulatedClock

OPERATOR, WATCHER = 1, 2


@pytest.fixture
def channel():
    with ConsoleInputChannel.create() as channel:
        yield channel


@pytest.fixture
def clock():
    return SimulatedClock(start_s=10.0)


@pytest.fixture
def controls(channel, clock):
    heartbeat = PageHeartbeat(0.5, clock)
    holder = {}
    arbiter = ControlArbiter(on_change=lambda old, new: holder["controls"].controller_changed(old, new))
    controls = ConsoleControls(channel, arbiter, heartbeat, clock, device_console=True)
    holder["controls"] = controls
    arbiter.connected(OPERATOR)
    arbiter.connected(WATCHER)
    return controls


def test_nothing_is_asked_before_a_control_is_used(channel, controls):
    commands = channel.read_commands()
    assert commands.scaling_preset is None
    assert (commands.home_count, commands.stop_count, commands.resume_count, commands.buttons) == (0, 0, 0, 0)
    stylus = channel.read_stylus()
    np.testing.assert_array_equal(stylus.position_m, STYLUS_HOME_M)
    assert not stylus.deadman_held


def test_scaling_dropdown_asks_for_the_preset(channel, controls):
    assert controls.set_scaling(OPERATOR, "micro")
    assert channel.read_commands().scaling_preset == "micro"
    assert controls.set_scaling(OPERATOR, "macro")
    assert channel.read_commands().scaling_preset == "macro"
    with pytest.raises(ConfigError):
        controls.set_scaling(OPERATOR, "huge")


def test_home_stop_and_resume_count_up(channel, controls):
    controls.home(OPERATOR)
    controls.home(OPERATOR)
    controls.stop(OPERATOR)
    controls.resume(OPERATOR)
    commands = channel.read_commands()
    assert (commands.home_count, commands.stop_count, commands.resume_count) == (2, 1, 1)


def test_a_watching_page_cannot_steer_but_may_stop(channel, controls):
    before = channel.read_commands()
    assert not controls.set_scaling(WATCHER, "micro")
    assert not controls.home(WATCHER)
    assert not controls.resume(WATCHER)
    assert not controls.set_clutch(WATCHER, True)
    assert not controls.set_deadman(WATCHER, True)
    assert not controls.press_gripper(WATCHER)
    assert not controls.nudge(WATCHER, "x", 1)
    assert not controls.drag_start(WATCHER, [0.0, 0.0, 0.1])
    assert channel.read_commands() == before
    assert controls.stop(WATCHER)
    assert channel.read_commands().stop_count == before.stop_count + 1
    assert not controls.stop(99)  # a page that is not connected: nothing


def test_clutch_is_held_while_ticked(channel, controls):
    controls.set_clutch(OPERATOR, True)
    assert channel.read_commands().buttons == BUTTON_CLUTCH
    assert channel.read_stylus().buttons == BUTTON_CLUTCH
    controls.set_clutch(OPERATOR, False)
    assert channel.read_commands().buttons == 0


def test_gripper_button_is_a_press_that_the_tick_releases(channel, controls, clock):
    controls.press_gripper(OPERATOR)
    assert channel.read_commands().buttons == BUTTON_GRIPPER
    clock.advance(GRIPPER_PRESS_S - 0.01)
    controls.tick()
    assert channel.read_commands().buttons == BUTTON_GRIPPER
    clock.advance(0.01)
    controls.tick()
    assert channel.read_commands().buttons == 0


def test_deadman_reaches_the_stylus_record(channel, controls):
    controls.set_deadman(OPERATOR, True)
    assert channel.read_stylus().deadman_held
    controls.set_deadman(OPERATOR, False)
    assert not channel.read_stylus().deadman_held


def test_gizmo_displacement_is_stylus_displacement(channel, controls):
    tip = np.array([0.01, -0.02, 0.1])
    controls.drag_start(OPERATOR, tip)
    controls.drag_to(OPERATOR, tip + [0.004, 0.0, -0.002])
    np.testing.assert_allclose(channel.read_stylus().position_m, np.add(STYLUS_HOME_M, [0.004, 0.0, -0.002]))
    controls.drag_end(OPERATOR, tip + [0.005, 0.001, -0.002])
    after_first = np.add(STYLUS_HOME_M, [0.005, 0.001, -0.002])
    np.testing.assert_allclose(channel.read_stylus().position_m, after_first)
    assert not controls.dragging(OPERATOR)
    # The page puts the gizmo back on DT1's tip (wherever DT1 went): the next drag continues from the stylus.
    new_tip = np.array([0.3, 0.2, 0.05])
    controls.drag_start(OPERATOR, new_tip)
    assert controls.dragging(OPERATOR)
    np.testing.assert_allclose(channel.read_stylus().position_m, after_first)
    controls.drag_to(OPERATOR, new_tip + [0.0, 0.003, 0.0])
    np.testing.assert_allclose(channel.read_stylus().position_m, after_first + [0.0, 0.003, 0.0])


def test_the_stylus_stays_in_the_touchs_workspace(channel, controls):
    controls.drag_start(OPERATOR, [0.0, 0.0, 0.0])
    controls.drag_to(OPERATOR, [1.0, -1.0, 1.0])
    half = np.asarray(GEOMAGIC_TOUCH_LIMITS.workspace_m) / 2
    np.testing.assert_allclose(channel.read_stylus().position_m, [half[0], -half[1], half[2]])


def test_keyboard_nudges_move_the_stylus_one_step(channel, controls):
    controls.nudge(OPERATOR, "x", 1)
    controls.nudge(OPERATOR, "z", -1)
    controls.nudge(OPERATOR, "z", -1)
    expected = np.add(STYLUS_HOME_M, [NUDGE_STEP_M, 0.0, -2 * NUDGE_STEP_M])
    np.testing.assert_allclose(channel.read_stylus().position_m, expected)
    with pytest.raises(ConfigError):
        controls.nudge(OPERATOR, "w", 1)


def test_a_new_controller_starts_with_deadman_clutch_and_gripper_released(channel, controls):
    controls.set_deadman(OPERATOR, True)
    controls.set_clutch(OPERATOR, True)
    controls.press_gripper(OPERATOR)
    controls.arbiter.release(OPERATOR)
    assert channel.read_commands().buttons == 0
    assert channel.read_commands().heartbeat_wall_s == 0.0  # no page controls
    assert not channel.read_stylus().deadman_held
    assert controls.arbiter.take(WATCHER)
    assert not channel.read_stylus().deadman_held
    assert controls.set_deadman(WATCHER, True)
    assert channel.read_stylus().deadman_held


def test_the_stop_counter_survives_a_change_of_controller(channel, controls):
    controls.stop(OPERATOR)
    controls.arbiter.disconnected(OPERATOR)
    controls.arbiter.take(WATCHER)
    assert channel.read_commands() == ConsoleCommands(
        stop_count=1, heartbeat_wall_s=channel.read_commands().heartbeat_wall_s
    )
