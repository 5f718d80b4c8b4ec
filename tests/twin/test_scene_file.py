"""Scene files: overrides and [[object]] tables; the physical world holds the objects, the twins do not."""

import numpy as np
import pytest

from dualtwin.errors import ConfigError
from dualtwin.sim.world import PhysicalWorld
from dualtwin.twin.scene_file import load_scene_file
from dualtwin.twin.twin import DigitalTwin

SCENE = """\
[sheet.spiral]
turns = 2.0

[[object]]
shape = "box"
size_m = [0.04, 0.04, 0.04]
pos_m = [0.05, -0.08, 0.02]
euler_deg = [0, 0, 30]
known = false

[[object]]
shape = "cylinder"
size_m = [0.03, 0.06]
pos_m = [-0.08, 0.1, 0.03]
rgba = [0.8, 0.2, 0.2, 1]
known = true
"""


def test_a_scene_file_gives_overrides_and_objects(tmp_path):
    path = tmp_path / "scene.toml"
    path.write_text(SCENE)
    scene = load_scene_file(path)
    assert scene.sheet.spiral.turns == 2.0
    assert [o.shape for o in scene.objects] == ["box", "cylinder"]
    assert scene.objects[1].known and not scene.objects[0].known


def test_only_the_physical_world_holds_the_scene_objects(tmp_path):
    path = tmp_path / "scene.toml"
    path.write_text(SCENE)
    scene = load_scene_file(path)
    world = PhysicalWorld(scene)
    geom = world.model.geom("scene_object_0_geom")
    np.testing.assert_allclose(world.data.geom_xpos[geom.id], [0.05, -0.08, 0.02], atol=1e-9)
    np.testing.assert_allclose(world.model.geom_size[geom.id], [0.02, 0.02, 0.02])
    with DigitalTwin(scene) as twin, pytest.raises(KeyError):
        twin.model.geom("scene_object_0_geom")


@pytest.mark.parametrize(
    ("body", "line", "reason"),
    [
        ('shape = "box"\nsize_m = [0.04]\npos_m = [0, 0, 0.02]\n', 4, "box size must be 3"),
        ('shape = "cone"\nsize_m = [0.04]\npos_m = [0, 0, 0.02]\n', 4, "unknown shape"),
        ('shape = "sphere"\nsize_m = [0.04]\npos = [0, 0, 0.02]\n', 4, "unknown key"),
        ('shape = "sphere"\nsize_m = [0.04]\npos_m = [0, 0]\n', 4, "pos_m"),
    ],
)
def test_a_malformed_object_is_rejected_with_its_line_and_the_reason(tmp_path, body, line, reason):
    path = tmp_path / "scene.toml"
    path.write_text("[table]\nheight_m = 0.75\n\n[[object]]\n" + body)
    with pytest.raises(ConfigError, match=rf"scene.toml:{line}: object 1.*{reason}"):
        load_scene_file(path)


TOOLS = """\
[[object]]
known = true
kind = "forceps"
pos_m = [0.10, 0.12, 0.003]
euler_deg = [0, 0, 30]

[[object]]
shape = "box"
size_m = [0.04, 0.04, 0.04]
pos_m = [0.05, -0.08, 0.02]
"""


def test_a_known_tool_of_the_catalogue_is_placed_in_the_physical_worlds_tool_slots(tmp_path):
    path = tmp_path / "scene.toml"
    path.write_text(TOOLS)
    scene = load_scene_file(path)
    assert scene.objects[0].kind == "forceps" and scene.objects[0].known
    world = PhysicalWorld(scene)
    assert [h.kind for h in world.tools.placed] == ["forceps"]
    assert [o.name for o in world.objects] == ["scene_object_1"]  # the box; the tool is not a fixed body
    (pose,) = world.ground_truth.tool_poses()
    assert pose.kind == "forceps"
    np.testing.assert_allclose(pose.position_m, [0.10, 0.12, 0.003], atol=1e-12)
    assert pose.yaw_rad == pytest.approx(np.radians(30))
    with DigitalTwin(scene) as twin:
        assert twin.tools.placed == []  # the twins learn about tools from the camera


@pytest.mark.parametrize(
    ("body", "reason"),
    [
        (
            'known = true\nkind = "clamp"\npos_m = [0, 0, 0.01]\n',
            "unknown tool kind 'clamp'.*scalpel, forceps",
        ),
        ('known = false\nkind = "forceps"\npos_m = [0, 0, 0.01]\n', "set known = true"),
        ('kind = "forceps"\npos_m = [0, 0, 0.01]\n', "set known = true"),
        (
            'known = true\nkind = "forceps"\nshape = "box"\nsize_m = [0.1, 0.01, 0.01]'
            "\npos_m = [0, 0, 0.01]\n",
            "from the tool catalogue",
        ),
        (
            'known = true\nkind = "forceps"\nrgba = [1, 0, 0, 1]\npos_m = [0, 0, 0.01]\n',
            "drop shape, size_m and rgba",
        ),
        ("known = true\npos_m = [0, 0, 0.01]\n", "needs a shape"),
    ],
)
def test_a_bad_tool_object_is_rejected_with_its_line_and_the_reason(tmp_path, body, reason):
    path = tmp_path / "scene.toml"
    path.write_text("[table]\nheight_m = 0.75\n\n[[object]]\n" + body)
    with pytest.raises(ConfigError, match=rf"scene.toml:4: object 1.*{reason}"):
        load_scene_file(path)


def test_a_scene_with_more_tools_of_a_kind_than_slots_gets_enough_slots(tmp_path):
    path = tmp_path / "scene.toml"
    path.write_text(
        "".join(
            f'[[object]]\nknown = true\nkind = "scalpel"\npos_m = [0.1, {y}, 0.00125]\n\n'
            for y in (0, 0.03, 0.06)
        )
    )
    world = PhysicalWorld(load_scene_file(path))
    assert [h.kind for h in world.tools.placed] == ["scalpel"] * 3
    assert world.tools.capacity("scalpel") == 3 and world.tools.capacity("forceps") == 2


def test_the_known_tools_example_puts_every_tool_in_view_at_04_to_08_m_from_the_d415():
    from pathlib import Path

    from dualtwin.camera.simulated import SimulatedD415

    scene = load_scene_file(Path(__file__).parents[2] / "examples" / "scenes" / "known_tools.toml")
    world = PhysicalWorld(scene)
    assert sorted(h.kind for h in world.tools.placed) == sorted(
        ["scalpel", "forceps", "scissors", "needle_driver", "retractor", "suction_tip"]
    )
    camera_at = np.array(scene.cameras[0].pos_m)
    with SimulatedD415(world) as camera:
        camera.read()
        segmentation = camera.ground_truth_view().segmentation
    height, width = segmentation.shape
    for handle, pose in zip(world.tools.placed, world.ground_truth.tool_poses(), strict=True):
        assert 0.4 <= np.linalg.norm(pose.position_m - camera_at) <= 0.8, handle.kind
        v, u = np.nonzero(np.isin(segmentation, handle.geom_ids))
        assert len(u) > 300, handle.kind  # seen, and not cut by the image border
        assert u.min() > 0 and v.min() > 0 and u.max() < width - 1 and v.max() < height - 1, handle.kind
