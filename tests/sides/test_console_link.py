"""OperatorSide with the browser console attached (sides/console_link.py), ticked on simulated time.

The console process is played by the test: it writes the command record and reads the feed, through
handles of its own on the same segments, as the console process does.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from dualtwin.haptics.console_input import ConsoleCommands, ConsoleInputChannel
from dualtwin.haptics.device import BUTTON_GRIPPER, HapticState
from dualtwin.haptics.shm import HapticChannel
from dualtwin.link.messages import PoseFrame, RobotState, SafetyLimits, decode, encode
from dualtwin.link.netem import loopback_pair
from dualtwin.motion.mapping import GRIPPER_CLOSED, GRIPPER_OPEN
from dualtwin.runtime.clock import SimulatedClock
from dualtwin.sides.console_feed import EVENT_DEADMAN_RELEASED, EVENT_LINK_LOST, EVENT_STOPPED, ConsoleFeed
from dualtwin.sides.console_link import ConsoleLink
from dualtwin.sides.operator import OperatorConfig, OperatorSide

LEVEL = np.array([1.0, 0.0, 0.0, 0.0])


class Rig:
    """One operator side with a console, its remote end of the link, and the console's own handles."""

    def __init__(self, channel: HapticChannel, config: OperatorConfig | None = None):
        self.channel = channel
        self.clock = SimulatedClock(start_s=10.0)
        self.operator_end, self.remote_end = loopback_pair()
        channel.write_state(HapticState(np.zeros(3), LEVEL, 0, self.clock.now()))
        self.side = OperatorSide(config or OperatorConfig(), self.operator_end, channel, self.clock)
        self.feed = ConsoleFeed.create(self.side.twin.model.nq)  # the console session's, owning
        self.inputs = ConsoleInputChannel.create()
        self.side.console = ConsoleLink(
            ConsoleFeed.attach(self.feed.name), ConsoleInputChannel.attach(self.inputs.name)
        )
        self.side.calibrate()
        self.frames: list[PoseFrame] = []

    def run(self, ticks: int, position=(0.0, 0.0, 0.0), buttons: int = 0, states_every: int = 0, skip=1):
        """Tick loop 1 with the stylus held at position; the remote end sends a robot state every
        states_every ticks (0: none), its seq advancing by `skip` each."""
        side = self.side
        for _ in range(ticks):
            self.clock.advance(0.001)
            self.channel.write_state(
                HapticState(np.asarray(position, float), LEVEL, buttons, self.clock.now())
            )
            if states_every and side.stats.ticks % states_every == 0:
                self._seq = getattr(self, "_seq", -skip) + skip
                joints = tuple(float(q) for q in side.twin.joint_positions())
                self.remote_end.send(
                    encode(RobotState(seq=self._seq, send_time_us=0, joint_positions_rad=joints))
                )
            side.tick()
            while (data := self.remote_end.recv(0.0)) is not None:
                if isinstance(message := decode(data), PoseFrame):
                    self.frames.append(message)

    def command(self, **fields):
        self.inputs.write_commands(ConsoleCommands(**fields))

    def close(self):
        self.side.console.close()
        self.side.close()
        for segment in (self.feed, self.inputs):
            segment.close()
            segment.unlink()


@pytest.fixture
def rig():
    with HapticChannel.create() as channel:
        rig = Rig(channel)
        try:
            yield rig
        finally:
            rig.close()


def test_the_scene_is_written_every_34th_tick_at_1_khz_so_at_most_30_hz(rig):
    link = rig.side.console
    rig.run(100)
    assert link.scene_every_ticks == 34  # 1000 / 34 = 29.4 Hz
    assert rig.feed.scene_seq() // 2 == 3  # ticks 0, 34, 68
    scene = ConsoleFeed.attach(rig.feed.name)
    try:
        first = scene.read_scene()
        assert first.ticks == 68
        rig.run(1)  # tick 100: none
        rig.run(1)  # tick 101: none
        rig.run(1)  # tick 102: the fourth
        assert rig.feed.scene_seq() // 2 == 4 and scene.read_scene().ticks == 102
        latest = scene.read_scene()
        np.testing.assert_array_equal(latest.dt1_qpos, rig.side.twin.data.qpos)  # no step since it
        assert (latest.scaling_preset, latest.ratio, latest.stopped, latest.deadman_held) == (
            "normal",
            1.0,
            False,
            True,
        )
        assert latest.wall_time_s == rig.clock.wall_time()
        assert math.isinf(latest.robot_state_age_s) and np.isnan(latest.robot_joints_rad).all()
    finally:
        scene.close()


def test_a_preset_command_switches_the_ratio_the_force_renderer_and_the_poseframes_preset(rig):
    rig.run(50)
    assert {f.scaling_preset for f in rig.frames} == {1}  # normal
    rig.command(scaling_preset="micro")
    rig.run(20)
    side = rig.side
    assert (side.mapper.ratio, side.force.ratio) == (1.3, 1.3)
    assert rig.frames[-1].scaling_preset == 0  # micro, sent at once: a discrete field changed
    rig.command(scaling_preset="macro", heartbeat_wall_s=1.0)
    rig.run(20)
    assert (side.mapper.ratio, side.force.ratio, rig.frames[-1].scaling_preset) == (0.7, 0.7, 2)
    scene = rig.side.console.snapshot(side)
    assert (scene.scaling_preset, scene.ratio) == ("macro", 0.7)


def test_a_preset_switch_moves_dt1_by_the_new_ratio_without_a_jump(rig):
    rig.run(300)
    start = rig.side.twin.tool_tip_pose().position.copy()
    rig.command(scaling_preset="micro")
    rig.run(100)
    np.testing.assert_allclose(rig.side.twin.tool_tip_pose().position, start, atol=1e-4)  # no jump
    rig.run(1500, position=(0.013, 0.0, 0.0))
    np.testing.assert_allclose(rig.side.twin.tool_tip_pose().position - start, [0.010, 0, 0], atol=3e-4)


def test_stop_holds_the_robot_through_the_deadman_until_resume(rig):
    rig.run(50)
    assert rig.frames and all(f.deadman_held for f in rig.frames)
    rig.command(stop_count=1)
    rig.frames.clear()
    rig.run(200)
    assert rig.frames and not any(f.deadman_held for f in rig.frames)  # the remote holds the robot
    scene = rig.side.console.snapshot(rig.side)
    assert scene.stopped and scene.events & EVENT_STOPPED and scene.events & EVENT_DEADMAN_RELEASED
    assert "STOPPED from the console" in rig.side.progress_line(0.25)
    rig.command(stop_count=1, heartbeat_wall_s=5.0)  # another record, no new stop: still stopped
    rig.run(50)
    assert rig.side.console.stopped
    rig.command(stop_count=1, resume_count=1)
    rig.frames.clear()
    rig.run(200)
    assert rig.frames and all(f.deadman_held for f in rig.frames)
    assert not rig.side.console.snapshot(rig.side).events & EVENT_STOPPED


def test_a_stop_and_a_resume_read_in_one_record_leave_the_robot_stopped(rig):
    rig.command(stop_count=1, resume_count=1)
    rig.run(5)
    assert rig.side.console.stopped


def test_home_re_anchors_the_stylus_where_it_is_onto_dt1s_tool_home(rig):
    side = rig.side
    home = side.twin.tool_tip_pose().position.copy()
    rig.run(1500, position=(0.02, 0.01, 0.0))
    np.testing.assert_allclose(side.twin.tool_tip_pose().position - home, [0.02, 0.01, 0.0], atol=3e-4)
    rig.command(home_count=1)
    rig.run(1500, position=(0.02, 0.01, 0.0))  # the hand stays: DT1 goes home
    np.testing.assert_allclose(side.twin.tool_tip_pose().position, home, atol=3e-4)
    rig.run(1500, position=(0.03, 0.01, 0.0))  # and follows from there
    np.testing.assert_allclose(side.twin.tool_tip_pose().position - home, [0.01, 0.0, 0.0], atol=3e-4)
    rig.command(home_count=1, heartbeat_wall_s=2.0)  # the same count again: no second home
    rig.run(10, position=(0.03, 0.01, 0.0))
    np.testing.assert_allclose(side.twin.tool_tip_pose().position - home, [0.01, 0.0, 0.0], atol=3e-4)


def test_the_pages_gripper_button_toggles_the_gripper_as_the_stylus_button_does(rig):
    rig.run(50)
    assert rig.side.mapper.gripper == GRIPPER_OPEN
    rig.command(buttons=BUTTON_GRIPPER)  # pressed on the page
    rig.run(50)
    assert rig.side.mapper.gripper == GRIPPER_CLOSED and rig.frames[-1].gripper == GRIPPER_CLOSED
    rig.command(buttons=0)  # released: no toggle
    rig.run(50)
    assert rig.side.mapper.gripper == GRIPPER_CLOSED
    rig.command(buttons=BUTTON_GRIPPER)
    rig.run(50)
    assert rig.side.mapper.gripper == GRIPPER_OPEN and rig.frames[-1].gripper == GRIPPER_OPEN
    rig.command(buttons=0)
    rig.run(50)
    rig.run(50, buttons=BUTTON_GRIPPER)  # the stylus's own button still works beside the page's
    assert rig.side.mapper.gripper == GRIPPER_CLOSED


def test_the_downlinks_loss_and_byte_rates_are_over_the_last_second_of_robot_states(rig):
    # A state every 2 ms whose seq goes up by 2: every other state the remote sent was lost.
    reader = ConsoleFeed.attach(rig.feed.name)
    try:
        rig.run(1497, states_every=2, skip=2)  # the last tick (1496) writes the 45th scene
        scene = reader.read_scene()
    finally:
        reader.close()
    assert scene.ticks == 1496
    assert scene.downlink_loss == pytest.approx(0.5, abs=1e-12)
    size = len(encode(RobotState(seq=0, send_time_us=0, joint_positions_rad=(0.0,) * 6)))
    # Against the scene 29 writes before (tick 510): 493 states in 986 ms, 500 a second.
    assert scene.downlink_bytes_per_s == pytest.approx(500 * size, rel=1e-9)
    assert scene.robot_state_age_s == 0.0  # one came in this very tick
    assert not scene.events & EVENT_LINK_LOST
    assert scene.uplink_bytes_per_s > 0 and scene.video_bytes_per_s == 0.0


def test_no_robot_state_for_0_3_s_is_a_lost_link(rig):
    rig.run(300)
    assert not rig.side.console.snapshot(rig.side).events & EVENT_LINK_LOST
    rig.run(2)
    assert rig.side.console.snapshot(rig.side).events & EVENT_LINK_LOST


def test_the_remotes_fence_and_a_foreign_cloud_reach_the_feed_with_the_next_scene(rig):
    reader = ConsoleFeed.attach(rig.feed.name)
    try:
        rig.run(10)
        assert reader.read_limits() is None and reader.read_cloud() is None
        limits = SafetyLimits(
            fence_box_m=(-0.3, 0.3, -0.25, 0.25, 0.0, 0.45), tip_speed_m_s=0.25, contact_force_n=10.0,
            tilt_cone_deg=60.0, keep_out_boxes_m=((0.1, 0.2, 0.1, 0.2, 0.0, 0.1),),
        )  # fmt: skip
        rig.remote_end.send(encode(limits))
        rig.side._take_foreign_cloud(np.array([[0.05, 0.0, 0.02], [0.06, 0.0, 0.02]]))
        rig.run(24)  # tick 33: not yet
        assert reader.read_limits() is None
        rig.run(1)  # tick 34
        got = reader.read_limits()
        np.testing.assert_allclose(got.fence_lower_m, [-0.3, -0.25, 0.0], rtol=1e-6)
        np.testing.assert_allclose(got.keep_out_boxes_m[0][1], [0.2, 0.2, 0.1], rtol=1e-6)
        version, points = reader.read_cloud()
        assert version == 1 and points.shape == (2, 3)
        rig.remote_end.send(encode(limits))  # the same limits again: not written again
        rig.run(68)
        assert reader.read_limits().version == 1
    finally:
        reader.close()


def test_a_feed_for_another_model_is_refused_saying_how_to_make_it(rig):
    from dualtwin.errors import ConfigError

    with ConsoleFeed.create(3) as small, ConsoleInputChannel.create() as inputs:
        rig.side.console = ConsoleLink(small, inputs)
        with pytest.raises(ConfigError, match="model.nq"):
            rig.run(1)


def test_the_sides_own_fence_is_drawn_and_pressing_it_is_an_event():
    from dualtwin.haptics.force import ForceRendererConfig, GeofenceBox
    from dualtwin.sides.console_feed import EVENT_FENCE_REACHED

    with HapticChannel.create() as channel:
        probe = OperatorSide(OperatorConfig(), loopback_pair()[0], channel)
        home_x = float(probe.twin.tool_tip_pose().position[0])
        probe.close()
        fence = GeofenceBox.threshold("x", home_x + 0.005)
        rig = Rig(channel, OperatorConfig(force=ForceRendererConfig(geofence=fence)))
        reader = ConsoleFeed.attach(rig.feed.name)
        try:
            rig.run(1)
            limits = reader.read_limits()  # the side's own fence, until the remote sends its limits
            assert limits.fence_upper_m[0] == home_x + 0.005 and np.isinf(limits.fence_lower_m).all()
            rig.run(300)
            assert not reader.read_scene().events & EVENT_FENCE_REACHED
            rig.run(1000, position=(0.02, 0.0, 0.0))  # the hand asks 15 mm beyond the fence
            assert reader.read_scene().events & EVENT_FENCE_REACHED
            assert rig.side.twin.tool_tip_pose().position[0] < home_x + 0.006  # DT1 stopped at it
        finally:
            reader.close()
            rig.close()


def test_the_remotes_force_rule_acting_is_a_force_limit_event(rig):
    from dualtwin.motion.safety import Rule
    from dualtwin.sides.console_feed import EVENT_FORCE_LIMIT

    rig.run(10)
    assert not rig.side.console.snapshot(rig.side).events & EVENT_FORCE_LIMIT
    joints = tuple(float(q) for q in rig.side.twin.joint_positions())
    state = RobotState(seq=1, send_time_us=0, joint_positions_rad=joints, safety_rules=int(Rule.FORCE))
    rig.remote_end.send(encode(state))
    rig.run(1)
    scene = rig.side.console.snapshot(rig.side)
    assert scene.events & EVENT_FORCE_LIMIT
    np.testing.assert_allclose(scene.robot_joints_rad, joints, atol=1e-6)  # float32 on the wire
    assert scene.robot_state_age_s == 0.0 and np.isfinite(scene.robot_tip_m).all()


def test_dt1s_known_tools_reach_the_feed_with_the_next_scene_when_they_change(rig):
    tools = rig.side.twin.tools
    reader = ConsoleFeed.attach(rig.feed.name)
    try:
        rig.run(1)  # tick 0: a scene, and DT1's tools (none) with it
        assert reader.read_tools().body_ids == ()
        forceps = tools.add("forceps", (0.05, -0.04, 0.004), (0.9238795, 0.0, 0.0, 0.3826834))
        rig.run(33)  # ticks 1..33: no scene
        assert reader.read_tools().version == 1
        rig.run(1)  # tick 34
        got = reader.read_tools()
        assert (got.version, got.body_ids, got.stale) == (2, (forceps.body_id,), (False,))
        np.testing.assert_array_equal(got.positions_m[0], tools.pose(forceps)[0])
        np.testing.assert_array_equal(got.quats[0], tools.pose(forceps)[1])
        rig.run(34)  # nothing changed: not written again
        assert reader.read_tools().version == 2
        tools.set_stale(forceps, True)
        rig.run(34)
        assert reader.read_tools().stale == (True,)
        tools.remove(forceps)
        rig.run(34)
        assert reader.read_tools().body_ids == () and reader.read_tools().version == 4
    finally:
        reader.close()
