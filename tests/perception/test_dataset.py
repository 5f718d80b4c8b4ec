"""Synthetic known-tool images: labels from the visible segmentation, splits, determinism, bad arguments."""

import json

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from dualtwin.camera.simulated import SimulatedD415, SimulatedD415Config
from dualtwin.cli import app
from dualtwin.errors import ConfigError
from dualtwin.perception.dataset import (
    IMAGE_SIZE_PX,
    MIN_VISIBLE_PX,
    is_validation,
    tool_boxes,
    write_dataset,
    yolo_lines,
)
from dualtwin.perception.dataset_scene import PlacedTool, RandomisedCell, dataset_scene
from dualtwin.sim.world import PhysicalWorld
from dualtwin.twin.tool_slots import ToolHandle
from dualtwin.twin.tools import CLASS_NAMES


def _tool(class_id: int, geoms: tuple[int, ...]) -> PlacedTool:
    return PlacedTool(ToolHandle(CLASS_NAMES[class_id], 0, geoms, 0, 0), class_id)


def test_a_box_holds_exactly_the_visible_pixels_of_the_tools_geoms():
    seg = np.full((480, 640), -1, np.int32)
    seg[100:120, 200:260] = 7  # one part of a forceps
    seg[118:125, 250:300] = 8  # another part
    seg[110:115, 210:220] = 99  # something in front of it: the box is still the visible extent
    seg[0:30, 630:640] = 12  # a scalpel cut by the right and top borders
    seg[300, 300 : 300 + MIN_VISIBLE_PX - 1] = 20  # a retractor almost entirely hidden
    tools = [_tool(1, (7, 8)), _tool(0, (12, 13)), _tool(4, (20,)), _tool(5, (30, 31))]  # 5: not seen at all
    boxes = tool_boxes(seg, tools)
    assert [c for c, _ in boxes] == [1, 0]
    np.testing.assert_array_equal(boxes[0][1], [200, 100, 300, 125])
    np.testing.assert_array_equal(boxes[1][1], [630, 0, 640, 30])
    assert yolo_lines(boxes, 640, 480) == [
        f"1 {250 / 640:.6f} {112.5 / 480:.6f} {100 / 640:.6f} {25 / 480:.6f}",
        f"0 {635 / 640:.6f} {15 / 480:.6f} {10 / 640:.6f} {30 / 480:.6f}",
    ]


def _labels(path):
    return [line.split() for line in path.read_text().splitlines()]


def test_written_labels_are_the_boxes_of_each_tools_segmentation(tmp_path):
    seed, count = 5, 6
    manifest = write_dataset(tmp_path / "ds", count, seed, val_fraction=0.0, progress=False)
    assert manifest.images == {"train": count, "val": 0}
    # Image n again, in a world of its own: what the writer labelled is what the camera's truth shows.
    world = PhysicalWorld(dataset_scene(), seed=seed, keep_object_slots=True)
    with SimulatedD415(world, SimulatedD415Config(seed=seed)) as camera:
        cell = RandomisedCell(world, camera)
        seen_cut = False
        for index in range(count):
            tools = cell.dress(np.random.default_rng((seed, index)))
            camera.read()
            seg = camera.ground_truth_view().segmentation
            written = _labels(tmp_path / "ds" / "labels" / "train" / f"{index:06d}.txt")
            expected = []
            for tool in tools:
                v, u = np.nonzero(np.isin(seg, tool.handle.geom_ids))
                if len(u) >= MIN_VISIBLE_PX:
                    expected.append((tool.class_id, u.min(), v.min(), u.max() + 1, v.max() + 1))
                    seen_cut |= u.min() == 0 or v.min() == 0 or u.max() == 639 or v.max() == 479
            assert len(written) == len(expected), index
            for line, (class_id, x0, y0, x1, y1) in zip(written, expected, strict=True):
                cx, cy, w, h = map(float, line[1:])
                assert int(line[0]) == class_id
                np.testing.assert_allclose(
                    [cx * 640 - w * 320, cy * 480 - h * 240, cx * 640 + w * 320, cy * 480 + h * 240],
                    [x0, y0, x1, y1],
                    atol=1e-3,
                )
            image = cv2.imread(str(tmp_path / "ds" / "images" / "train" / f"{index:06d}.jpg"))
            assert image.shape == (IMAGE_SIZE_PX[1], IMAGE_SIZE_PX[0], 3)
    assert seen_cut, "no tool was cut by the border in these images: the randomisation lost that case"
    total = sum(len(_labels(p)) for p in (tmp_path / "ds" / "labels" / "train").iterdir())
    assert manifest.instances["train"] == total == sum(manifest.instances_per_class["train"].values())


def test_the_validation_split_is_held_out_beside_the_training_set(tmp_path):
    manifest = write_dataset(tmp_path / "ds", 7, 1, val_fraction=0.3, progress=False, command="test")
    val = sorted(p.name for p in (tmp_path / "ds" / "images" / "val").iterdir())
    train = sorted(p.name for p in (tmp_path / "ds" / "images" / "train").iterdir())
    assert len(val) == round(7 * 0.3) == manifest.images["val"] and len(train) == 5
    assert not set(val) & set(train)
    assert sorted(p.name for p in (tmp_path / "ds" / "labels" / "val").iterdir()) == [
        n.replace(".jpg", ".txt") for n in val
    ]
    yaml = (tmp_path / "ds" / "data.yaml").read_text()
    assert "train: images/train\nval: images/val\n" in yaml and "  5: suction_tip\n" in yaml
    assert f'path: "{tmp_path / "ds"}"' in yaml
    recorded = json.loads((tmp_path / "ds" / "dataset.json").read_text())
    assert recorded["seed"] == 1 and recorded["images"] == {"train": 5, "val": 2}
    assert recorded["command"] == "test" and recorded["class_names"] == list(CLASS_NAMES)
    assert recorded["camera_size_px"] == [640, 480] and recorded["image_size_px"] == [320, 240]


def test_the_split_rule_holds_out_round_n_f_images_spread_evenly():
    for n, f in ((100, 0.15), (3000, 0.15), (7, 0.3), (10, 0.0)):
        held = [i for i in range(n) if is_validation(i, f)]
        assert len(held) == round(n * f)
        if len(held) > 2:
            assert max(np.diff(held)) - min(np.diff(held)) <= 1


def _files(root):
    return {
        p.relative_to(root).as_posix(): p.read_bytes()
        for p in root.rglob("*")
        if p.suffix in (".jpg", ".txt")
    }


def test_the_same_seed_writes_the_same_files_and_image_n_does_not_depend_on_the_count(tmp_path):
    write_dataset(tmp_path / "a", 4, 11, progress=False)
    write_dataset(tmp_path / "b", 4, 11, progress=False)
    write_dataset(tmp_path / "c", 2, 11, progress=False)
    write_dataset(tmp_path / "d", 2, 12, progress=False)
    a, b, c, d = (_files(tmp_path / x) for x in "abcd")
    assert a == b
    assert c == {name: data for name, data in a.items() if name[-10:-4] in ("000000", "000001")}
    assert all(d[name] != c[name] for name in c if name.endswith(".jpg"))


@pytest.mark.parametrize(
    ("kwargs", "reason"),
    [
        ({"images": 0}, "--images must be a whole number"),
        ({"images": 2.5}, "--images must be a whole number"),
        ({"seed": -1}, "--seed must be a non-negative"),
        ({"val_fraction": 1.0}, r"--val-fraction must be in \[0, 1\)"),
        ({"val_fraction": float("nan")}, "--val-fraction"),
    ],
)
def test_bad_arguments_are_errors_that_name_the_flag(tmp_path, kwargs, reason):
    args = {"images": 2, "seed": 0} | kwargs
    with pytest.raises(ConfigError, match=reason):
        write_dataset(tmp_path / "ds", args.pop("images"), args.pop("seed"), progress=False, **args)
    assert not (tmp_path / "ds").exists()


def test_the_output_must_be_a_directory_that_holds_nothing_else(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(ConfigError, match="is a file"):
        write_dataset(tmp_path / "file", 1, 0, progress=False)
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "thesis.tex").write_text("keep me")
    with pytest.raises(ConfigError, match="not empty and holds no dataset"):
        write_dataset(tmp_path / "busy", 1, 0, progress=False)
    assert (tmp_path / "busy" / "thesis.tex").read_text() == "keep me"


def test_the_command_writes_a_dataset_with_a_progress_bar_and_rejects_bad_flags(tmp_path):
    runner = CliRunner()
    result = runner.invoke(app, ["dataset", "--images", "2", "--seed", "3", "--out", str(tmp_path / "ds")])
    assert result.exit_code == 0, result.output
    assert "dataset 2/2 [" in result.output and "images/s" in result.output  # the bar (stderr, mixed in)
    assert "wrote 2 training and 0 validation images" in result.output
    assert json.loads((tmp_path / "ds" / "dataset.json").read_text())["command"].startswith(
        "dualtwin dataset"
    )
    result = runner.invoke(app, ["dataset", "--images", "0", "--out", str(tmp_path / "bad")])
    assert result.exit_code == 2 and "--images must be a whole number" in result.output


def test_a_world_without_object_slots_is_refused_with_the_way_to_build_it():
    world = PhysicalWorld(dataset_scene())
    with SimulatedD415(world) as camera, pytest.raises(ConfigError, match="keep_object_slots=True"):
        RandomisedCell(world, camera)
