"""The console's scene: a node per DT1 body at its exact pose, the robot's ghost and its STALE mark,
the cloud and the fence, all from DT1's own MuJoCo model (no browser: the server's node state)."""

import time

import mujoco
import numpy as np
import pytest

from _console_listener import ConsoleListener, quaternion_matrix
from dualtwin.console.scene_geometry import body_meshes, drawn_geoms
from dualtwin.console.scene_model import (
    GHOST_RGB,
    STALE_AFTER_S,
    STALE_RGB,
    ConsoleScene,
    box_edges,
    floor_grid_segments,
)
from dualtwin.sides.console_feed import ConsoleLimits
from dualtwin.twin.scene import build_scene
from dualtwin.twin.scene_config import SceneConfig
from dualtwin.twin.ur3 import JOINT_NAMES
from fakes.console_scene import home_qpos, scene_snapshot


@pytest.fixture(scope="module")
def server():
    import viser

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield server
    server.stop()


@pytest.fixture
def scene(server):
    server.scene.reset()
    return ConsoleScene(server.scene, SceneConfig())


def _random_qpos(model: mujoco.MjModel, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    qpos = model.key("home").qpos.copy()
    for j in range(6):
        low, high = model.jnt_range[j]
        qpos[model.jnt_qposadr[j]] = rng.uniform(max(low, -np.pi), min(high, np.pi))
    return qpos


def _kinematics(model: mujoco.MjModel, qpos: np.ndarray) -> mujoco.MjData:
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    return data


def test_scene_has_a_node_per_dt1_body_with_drawn_geoms(scene):
    model = build_scene(SceneConfig())
    expected = {model.body(b).name for b in range(1, model.nbody) if drawn_geoms(model, b)}
    assert set(scene.body_frames) == expected
    # The robot, gripper and pen are all there; the hidden object slots are not.
    for name in ("base_link", "shoulder_link", "wrist_3_link", "gripper_base", "left_finger", "pen"):
        assert name in scene.body_frames
    assert not any(name.startswith("slot_") for name in scene.body_frames)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_body_nodes_take_the_exact_poses_of_dt1s_kinematics(scene, seed):
    model = scene.model
    qpos = _random_qpos(model, seed)
    scene.show_snapshot(scene_snapshot(dt1_qpos=qpos))
    truth = _kinematics(model, qpos)
    for name in scene.body_frames:
        body = model.body(name).id
        position, wxyz = scene.pose_of(f"dt1/{name}")
        np.testing.assert_array_equal(position, truth.xpos[body])
        np.testing.assert_array_equal(wxyz, truth.xquat[body])
        # The nodes' own poses (what viser replays to a page that connects later), each in its parent's,
        # compose to the same world pose.
        rotation, translation = _composed(scene, name)
        np.testing.assert_allclose(translation, truth.xpos[body], atol=1e-9)
        np.testing.assert_allclose(rotation, truth.xmat[body].reshape(3, 3), atol=1e-9)


def _composed(scene, name: str) -> tuple[np.ndarray, np.ndarray]:
    """A DT1 frame's world pose from its own and its ancestors' node poses (viser's handles)."""
    chain = []
    body = scene.model.body(name).id
    while body in scene.dt1_tree.parent:
        chain.append(body)
        body = scene.dt1_tree.parent[body]
        if body is None:
            break
    rotation, translation = np.eye(3), np.zeros(3)
    for b in reversed(chain):
        frame = scene.body_frames[scene.model.body(b).name]
        translation = translation + rotation @ np.asarray(frame.position)
        rotation = rotation @ quaternion_matrix(frame.wxyz)
    return rotation, translation


def test_dt1_frames_nest_as_the_model_nests_its_bodies(scene):
    paths = {scene.model.body(b).name: path for b, path in scene.dt1_tree.path.items()}
    assert paths["base_link"] == "/dt1/base_link"
    assert paths["shoulder_link"] == "/dt1/base_link/shoulder_link"
    assert paths["pen"].startswith("/dt1/base_link/shoulder_link/")
    assert paths["pen"].endswith("/wrist_3_link/gripper_base/pen")
    ghost = {scene.model.body(b).name: path for b, path in scene.ghost_tree.path.items()}
    assert ghost["wrist_3_link"] == paths["wrist_3_link"].replace("/dt1/", "/ghost/", 1)


def _wait_until(condition, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "the page never received it"
        time.sleep(0.01)


def test_a_page_receives_each_moved_bodys_pose_and_nothing_for_a_still_one(server, scene):
    model = scene.model
    with ConsoleListener(f"ws://127.0.0.1:{server.get_port()}", keep_scene=True) as listener:
        listener.wait_for_scene()
        qpos = _random_qpos(model, 3)
        scene.show_snapshot(scene_snapshot(dt1_qpos=qpos))
        # The page gets the messages in order: once a marker sent after them is there, all of them are
        # (DT1's and the ghost's, which the check below does not look at), and none can count as a resend.
        scene.api.add_frame("/test_marker_first", show_axes=False)
        _wait_until(lambda: listener.node_pose("/test_marker_first") is not None)
        truth = _kinematics(model, qpos)
        paths = {b: path for b, path in scene.dt1_tree.path.items()}

        def arrived() -> bool:
            with listener._lock:
                return all(
                    np.abs(listener.scene.world_transform(path)[1] - truth.xpos[b]).max() < 1e-9
                    for b, path in paths.items()
                )

        _wait_until(arrived)
        with listener._lock:
            for b, path in paths.items():
                rotation, _ = listener.scene.world_transform(path)
                np.testing.assert_allclose(rotation, truth.xmat[b].reshape(3, 3), atol=1e-9)
        before = listener.stats().by_type
        scene.show_snapshot(scene_snapshot(dt1_qpos=qpos))  # the same pose again: nothing to send
        scene.api.add_frame("/test_marker", show_axes=False)  # a message after it, to wait for
        _wait_until(lambda: listener.node_pose("/test_marker") is not None)
        after = listener.stats().by_type
        for kind in ("SetPositionMessage", "SetOrientationMessage"):
            assert after.get(kind, 0) == before.get(kind, 0)


def test_a_sweeping_arm_sends_one_orientation_per_moving_joint(scene, monkeypatch):
    sent = []
    monkeypatch.setattr(scene.api, "_queue_scene_message", sent.append)
    model = scene.model
    qpos = model.key("home").qpos.copy()
    scene.show_snapshot(scene_snapshot(dt1_qpos=qpos))
    sent.clear()
    arm = [model.joint(name).qposadr[0] for name in JOINT_NAMES]
    qpos[arm] += 0.01  # every arm joint moves; the gripper and pen stay
    scene.pose_dt1(qpos)
    kinds = [(type(m).__name__, m.name) for m in sent]
    assert len([k for k, _ in kinds if k == "SetOrientationMessage"]) == len(JOINT_NAMES), kinds
    assert not any(name.endswith(("/gripper_base", "/pen", "_finger")) for _, name in kinds), kinds


def test_body_meshes_are_the_models_geoms_in_the_body_frame():
    model = build_scene(SceneConfig())
    pen = model.body("pen").id
    vertices = np.concatenate([mesh.vertices for mesh in body_meshes(model, pen)])
    # Every geom's centre lies within the mesh's bounds, and the mesh reaches each geom's extent.
    for geom in drawn_geoms(model, pen):
        centre = model.geom_pos[geom]
        assert np.all(vertices.min(axis=0) <= centre + 1e-9)
        assert np.all(vertices.max(axis=0) >= centre - 1e-9)
    radius = max(model.geom_size[g][0] for g in drawn_geoms(model, pen))
    assert np.isclose(np.abs(vertices[:, :2]).max(), radius, rtol=1e-6)


def test_ghost_is_hidden_before_any_robot_state(scene):
    scene.show_snapshot(scene_snapshot(robot_joints_rad=[np.nan] * 6, robot_state_age_s=np.inf))
    assert not scene.ghost_visible
    assert not any(frame.visible for frame in scene.ghost_frames.values())


def test_ghost_shows_the_measured_joints_not_dt1s(scene):
    model = scene.model
    dt1 = home_qpos()
    robot = dt1[:6] + np.array([0.2, -0.1, 0.05, 0.0, 0.1, -0.2])
    scene.show_snapshot(scene_snapshot(dt1_qpos=dt1, robot_joints_rad=robot, robot_state_age_s=0.01))
    qpos = dt1.copy()
    qpos[:6] = robot
    truth = _kinematics(model, qpos)
    assert scene.ghost_visible
    for name, frame in scene.ghost_frames.items():
        position, wxyz = scene.pose_of(f"ghost/{name}")
        np.testing.assert_array_equal(position, truth.xpos[model.body(name).id])
        np.testing.assert_array_equal(wxyz, truth.xquat[model.body(name).id])
        assert frame.visible
    # DT1's own nodes stay at DT1's pose.
    dt1_truth = _kinematics(model, dt1)
    np.testing.assert_array_equal(scene.pose_of("dt1/pen")[0], dt1_truth.xpos[model.body("pen").id])
    assert not np.allclose(scene.pose_of("ghost/pen")[0], dt1_truth.xpos[model.body("pen").id])


def test_ghost_is_marked_stale_when_robot_states_stop(scene):
    scene.show_snapshot(scene_snapshot(robot_state_age_s=STALE_AFTER_S - 0.01))
    assert scene.ghost_stale is False
    assert all(mesh.color == GHOST_RGB for mesh in scene._ghost_meshes)
    assert "STALE" not in scene.ghost_label.text
    scene.show_snapshot(scene_snapshot(robot_state_age_s=STALE_AFTER_S + 0.01))
    assert scene.ghost_stale is True
    assert all(mesh.color == STALE_RGB for mesh in scene._ghost_meshes)
    assert "STALE" in scene.ghost_label.text
    scene.show_snapshot(scene_snapshot(robot_state_age_s=0.002))  # states come again
    assert scene.ghost_stale is False
    assert all(mesh.color == GHOST_RGB for mesh in scene._ghost_meshes)


def test_target_sphere_follows_the_mapped_target(scene):
    scene.show_snapshot(scene_snapshot(target_m=(0.01, -0.02, 0.03)))
    np.testing.assert_array_equal(scene.target.position, (0.01, -0.02, 0.03))
    assert scene.target.visible


def test_cloud_is_redrawn_only_for_a_new_version(scene):
    points = np.array([[0.0, 0.0, 0.01], [0.01, 0.0, 0.02]])
    scene.show_cloud(1, points)
    first = scene._cloud
    np.testing.assert_allclose(first.points, points.astype(np.float32))
    scene.show_cloud(1, points * 2)  # same version: nothing changes
    assert scene._cloud is first
    scene.show_cloud(2, points * 2)
    np.testing.assert_allclose(scene._cloud.points, (points * 2).astype(np.float32))


def test_fence_and_keep_out_boxes_are_drawn_as_their_edges(scene):
    lower, upper = np.array([-0.15, -0.11, -0.005]), np.array([0.15, 0.11, 0.15])
    box = (np.array([0.05, 0.03, 0.0]), np.array([0.09, 0.07, 0.05]))
    scene.show_limits(
        ConsoleLimits(version=1, fence_lower_m=lower, fence_upper_m=upper, keep_out_boxes_m=(box,))
    )
    assert len(scene._limit_nodes) == 2
    edges = scene._limit_nodes[0].points
    assert edges.shape == (12, 2, 3)
    np.testing.assert_allclose(edges.reshape(-1, 3).min(axis=0), lower)
    np.testing.assert_allclose(edges.reshape(-1, 3).max(axis=0), upper)
    # Each edge runs along one axis, the whole side of the box.
    lengths = np.sort(np.abs(np.diff(box_edges(lower, upper), axis=1)).reshape(12, 3).max(axis=1))
    np.testing.assert_allclose(lengths, np.sort(np.repeat(upper - lower, 4)))


def test_a_tool_slot_is_hidden_until_dt1_places_a_tool_then_drawn_at_its_pose_and_stale_in_amber(scene):
    from dualtwin.sides.console_feed import ConsoleTools
    from dualtwin.twin.scene import tool_slot_name
    from dualtwin.twin.tool_slots import STALE_TOOL_RGBA, ToolSlots

    model = scene.model
    names = {name for name, _ in scene.tool_frames.values()}
    assert names == {model.body(b).name for b in range(model.nbody) if model.body(b).name.startswith("tool_")}
    assert all(not frame.visible for _, frame in scene.tool_frames.values())
    slot_body = model.body(tool_slot_name("scalpel", 0)).id
    assert not drawn_geoms(model, slot_body)  # it waits hidden: not one of the drawn bodies
    # Its meshes are the kind's geoms in the slot body's frame, all of them.
    vertices = np.concatenate([m.vertices for m in body_meshes(model, slot_body, any_group=True)])
    meshes = scene._tool_meshes[slot_body]
    np.testing.assert_allclose(np.concatenate([m.vertices for m in meshes]), vertices, atol=1e-6)
    slots = ToolSlots(model, mujoco.MjData(model))  # as DT1's own: same model, same slot bodies
    scalpel = slots.add("scalpel", (0.08, 0.02, 0.003), (0.9659258, 0.0, 0.0, 0.2588190))
    pos, quat = slots.pose(scalpel)

    def tools(version: int, stale: bool = False) -> ConsoleTools:
        return ConsoleTools(version, (scalpel.body_id,), (stale,), pos[None], quat[None])

    scene.show_tools(tools(1))
    name, frame = scene.tool_frames[scalpel.body_id]
    assert name == tool_slot_name("scalpel", 0) and frame.visible
    np.testing.assert_array_equal(frame.position, pos)
    np.testing.assert_allclose(frame.wxyz, quat)
    assert sum(frame.visible for _, frame in scene.tool_frames.values()) == 1
    assert scalpel.body_id == slot_body
    scene.show_tools(tools(2, stale=True))
    stale_rgb = tuple(round(255 * c) for c in STALE_TOOL_RGBA[:3])
    assert all(tuple(m.color) == stale_rgb and m.opacity == STALE_TOOL_RGBA[3] for m in meshes)
    scene.show_tools(ConsoleTools(3, (), (), np.zeros((0, 3)), np.zeros((0, 4))))
    assert not frame.visible


def test_scene_is_lit_for_software_webgl(server, monkeypatch):
    """No shadow-casting lights, no environment map, no grid shader: each multiplied the per-pixel work
    of a page without a GPU (issue 11). An ambient light fills in for the map."""
    server.scene.reset()
    interface = server.scene._websock_interface
    sent = []
    queue = interface.queue_message
    monkeypatch.setattr(interface, "queue_message", lambda message: (sent.append(message), queue(message)))
    ConsoleScene(server.scene, SceneConfig())
    kinds = [type(message).__name__ for message in sent]
    lights = [m for m in sent if type(m).__name__ == "EnableLightsMessage"]
    assert lights and lights[-1].enabled and not lights[-1].cast_shadow
    maps = [m for m in sent if type(m).__name__ == "EnvironmentMapMessage"]
    assert maps and maps[-1].hdri_data is None
    assert "AmbientLightMessage" in kinds
    assert "GridMessage" not in kinds
    floor = [type(m).__name__ for m in sent if getattr(m, "name", None) == "/cell/floor"]
    assert floor[0] == "LineSegmentsMessage"


def test_floor_grid_spans_the_square_in_cells():
    segments = floor_grid_segments(1.5, 0.25, -0.7)
    assert segments.shape == (2 * 13, 2, 3)
    np.testing.assert_array_equal(segments[..., 2], -0.7)
    assert segments[..., :2].min() == -1.5 and segments[..., :2].max() == 1.5
    along_x = segments[:13]
    np.testing.assert_allclose(along_x[:, 0, 1], np.linspace(-1.5, 1.5, 13))
