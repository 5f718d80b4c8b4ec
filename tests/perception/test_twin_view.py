"""DT2's side of the check: known objects placed and masked, the view rendered at the detector's size."""

from types import SimpleNamespace

import numpy as np
import pytest

from dualtwin.camera.simulated import SimulatedD415
from dualtwin.errors import ConfigError, DeviceError
from dualtwin.perception.camera_workers import WindowPassThread
from dualtwin.perception.foreign import DiscrepancyConfig, DiscrepancyDetector
from dualtwin.perception.twin_view import (
    WINDOW_MARGIN_PX,
    TwinViewRenderers,
    detect_against_twin,
    own_geoms_window,
    place_known_objects,
    render_twin_view,
)
from dualtwin.robot.simulated import SimulatedUR3
from dualtwin.sim.world import PhysicalWorld
from dualtwin.twin.scene_config import SceneConfig
from dualtwin.twin.scene_objects import SceneObject
from dualtwin.twin.twin import DigitalTwin


def test_a_known_tool_is_masked_and_an_unknown_box_is_found():
    known = SceneObject(
        shape="capsule", size_m=(0.015, 0.08), pos_m=(0.0, -0.14, 0.0075), euler_deg=(0, 90, 0), known=True
    )
    unknown = SceneObject(shape="box", size_m=(0.04, 0.04, 0.04), pos_m=(0.09, -0.05, 0.02))
    scene = SceneConfig(objects=(known, unknown))
    world = PhysicalWorld(scene)
    with SimulatedUR3(world=world) as robot, SimulatedD415(world) as camera:
        frame = camera.read()
        with DigitalTwin(scene, name="DT2") as dt2:
            ignore = place_known_objects(dt2, scene)
            assert len(dt2.objects.placed) == 1 and dt2.objects.placed[0].geom_id in ignore
            assert set(dt2.robot_geom_ids) <= set(ignore.tolist())
            joints = robot.read_joints()
            dt2.sync_joints(joints.position_rad, gripper=joints.gripper)
            for factor in (2, 1):  # the twin rendered at the SSIM's size, or at the camera's
                detector = DiscrepancyDetector(DiscrepancyConfig(ssim_downsample_factor=factor))
                found = detect_against_twin(detector, frame, dt2, ignore)
                assert len(found) == 1, factor  # the box; the known capsule is masked
                assert np.linalg.norm(found[0].centroid_m[:2] - [0.09, -0.05]) < 0.02


def test_catalogued_tools_are_placed_through_the_tool_slots_and_masked():
    tools = tuple(
        SceneObject(known=True, kind=kind, pos_m=pos, euler_deg=(0, 0, yaw))
        for kind, pos, yaw in (
            ("scissors", (0.12, 0.16, 0.002), -20.0),
            ("retractor", (0.20, -0.17, 0.019), 10.0),
        )
    )
    unknown = SceneObject(shape="box", size_m=(0.04, 0.04, 0.04), pos_m=(0.09, -0.05, 0.02))
    scene = SceneConfig(objects=(*tools, unknown))
    world = PhysicalWorld(scene)
    with SimulatedUR3(world=world) as robot, SimulatedD415(world) as camera:
        frame = camera.read()
        with DigitalTwin(scene, name="DT2") as dt2:
            ignore = place_known_objects(dt2, scene)
            assert [h.kind for h in dt2.tools.placed] == ["scissors", "retractor"]
            assert dt2.objects.placed == []
            assert set(dt2.tools.geom_ids().tolist()) <= set(ignore.tolist())
            joints = robot.read_joints()
            dt2.sync_joints(joints.position_rad, gripper=joints.gripper)
            found = detect_against_twin(DiscrepancyDetector(DiscrepancyConfig()), frame, dt2, ignore)
            assert len(found) == 1  # the box; both tools are where DT2 has them
            assert np.linalg.norm(found[0].centroid_m[:2] - [0.09, -0.05]) < 0.02


def test_the_window_holds_every_own_geom_pixel_with_its_margin_and_the_view_matches_a_full_pass():
    tool = SceneObject(known=True, kind="scissors", pos_m=(0.12, 0.16, 0.002), euler_deg=(0, 0, -20))
    scene = SceneConfig(objects=(tool,))
    with DigitalTwin(scene, name="DT2") as dt2:
        ignore = place_known_objects(dt2, scene)
        home = dt2.data.qpos[:6].copy()
        detector = DiscrepancyDetector()
        for offset_rad in ([0, 0, 0, 0, 0, 0], [0.4, -0.3, 0.3, 0.5, 0.2, 0.0], [-0.5, 0.2, -0.4, 0, 0, 1.0]):
            dt2.sync_joints(home + np.array(offset_rad), gripper=0.0)
            full = dt2.render("d415", width=640, height=480, rgb=False, segmentation=True)
            ys, xs = np.nonzero(np.isin(full.segmentation, ignore))
            x0, y0, x1, y1 = own_geoms_window(dt2, "d415", 640, 480)
            margin = WINDOW_MARGIN_PX
            assert xs.min() >= x0 + margin or x0 == 0
            assert ys.min() >= y0 + margin or y0 == 0
            assert xs.max() < x1 - margin or x1 == 640
            assert ys.max() < y1 - margin or y1 == 480
            frame = SimpleNamespace(intrinsics=full.intrinsics)
            view = render_twin_view(detector, frame, dt2)
            np.testing.assert_array_equal(
                np.isin(view.segmentation, ignore), np.isin(full.segmentation, ignore)
            )
            inside = (slice(y0, y1), slice(x0, x1))
            np.testing.assert_allclose(view.full_depth[inside], full.depth[inside], atol=1e-5)


def test_the_window_pass_in_a_thread_of_its_own_gives_the_same_view_bit_for_bit():
    tool = SceneObject(known=True, kind="forceps", pos_m=(0.1, 0.12, 0.002), euler_deg=(0, 0, 30))
    scene = SceneConfig(objects=(tool,))
    with DigitalTwin(scene, name="DT2") as dt2:
        place_known_objects(dt2, scene)
        home = dt2.data.qpos[:6].copy()
        detector = DiscrepancyDetector()
        frame = SimpleNamespace(intrinsics=dt2.render("d415", width=640, height=480, rgb=False).intrinsics)
        window_thread = WindowPassThread(dt2)
        try:
            for offset_rad in (
                [0, 0, 0, 0, 0, 0],
                [0.4, -0.3, 0.3, 0.5, 0.2, 0.0],
                [-0.5, 0.2, -0.4, 0, 0, 1],
            ):
                dt2.sync_joints(home + np.array(offset_rad), gripper=0.0)
                threaded = render_twin_view(detector, frame, dt2, window_thread=window_thread)
                alone = render_twin_view(detector, frame, dt2)
                assert (threaded.segmentation >= 0).any()  # the window was drawn
                for field in ("rgb", "depth", "segmentation", "full_depth"):
                    np.testing.assert_array_equal(
                        getattr(threaded, field), getattr(alone, field), err_msg=field
                    )
            with pytest.raises(ConfigError, match="window_thread"):  # not with a camera thread's renderers
                render_twin_view(
                    detector, frame, dt2, renderers=TwinViewRenderers(dt2), window_thread=window_thread
                )
        finally:
            window_thread.close()
            window_thread.close()  # twice is safe
        with pytest.raises(DeviceError, match="after close"):
            window_thread.submit("d415", (0, 0, 8, 8), 640, 480)
