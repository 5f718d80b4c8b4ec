"""The foreign-object pipeline end to end on the simulated world: found, placed, and no ghosts."""

from pathlib import Path

import pytest

from dualtwin.experiments.foreign_eval import ForeignEvalConfig, run_foreign_eval
from dualtwin.twin.scene_config import SceneConfig
from dualtwin.twin.scene_file import load_scene_file

EXAMPLE = Path(__file__).parents[2] / "examples" / "scenes" / "foreign_objects.toml"


def test_foreign_objects_on_the_table_are_found_where_they_are():
    figures = run_foreign_eval(load_scene_file(EXAMPLE), ForeignEvalConfig(frames=12, seed=1))
    assert figures["foreign_objects"] == 3
    assert figures["mask_iou_min"] >= 0.8, figures  # every object, not just on average
    assert figures["centroid_error_mm_median"] <= 5.0, figures
    assert figures["false_positive_clusters"] == 0, figures
    assert 0 < figures["cloud_bytes_per_update"] < 20_000


@pytest.mark.slow
def test_a_static_scene_with_camera_noise_and_the_robot_moving_gives_no_cluster_in_300_frames():
    figures = run_foreign_eval(SceneConfig(), ForeignEvalConfig(frames=300, seed=2))
    assert figures["foreign_objects"] == 0
    assert figures["false_positive_clusters"] == 0, figures


def test_catalogued_known_tools_are_placed_in_dt2_and_give_no_clusters():
    import dataclasses

    from dualtwin.twin.scene_objects import SceneObject

    tools = load_scene_file(EXAMPLE.with_name("known_tools.toml"))
    box = SceneObject(
        shape="box", size_m=(0.04, 0.04, 0.04), pos_m=(0.09, -0.05, 0.02), rgba=(0.8, 0.2, 0.2, 1)
    )
    scene = dataclasses.replace(tools, objects=(*tools.objects, box))
    figures = run_foreign_eval(scene, ForeignEvalConfig(frames=6, seed=3))
    assert figures["foreign_objects"] == 1
    assert figures["false_positive_clusters"] == 0, figures  # six tools, each where DT2 has it
    assert figures["mask_iou_min"] >= 0.8, figures
