"""`eval foreign` with two cameras side by side in threads (each its own DT2 renderers), the first
camera's window pass and colour SSIM in threads of their own, gives the figures of one thread, key by
key; only the timings differ."""

from pathlib import Path

from dualtwin.experiments.foreign_eval import ForeignEvalConfig, run_foreign_eval
from dualtwin.twin.scene_file import load_scene_file

SCENES = Path(__file__).parents[2] / "examples" / "scenes"
SCENE = SCENES / "two_cameras.toml"
TIMINGS = {"fps", "cpu_ms_per_frame", "camera_fps"}


def test_cameras_in_threads_give_the_sequential_figures_key_by_key():
    scene = load_scene_file(SCENE)
    side_by_side = run_foreign_eval(scene, ForeignEvalConfig(frames=5, seed=4, parallel=True))
    one_after_the_other = run_foreign_eval(scene, ForeignEvalConfig(frames=5, seed=4, parallel=False))
    assert side_by_side.keys() == one_after_the_other.keys()
    assert side_by_side["foreign_objects"] == 3 and side_by_side["mask_iou_min"] > 0.5  # objects were seen
    for key in side_by_side.keys() - TIMINGS:
        assert repr(side_by_side[key]) == repr(one_after_the_other[key]), key  # NaN equal to NaN
    assert set(side_by_side["camera_fps"]) == {"d415", "d415_side"}


def test_one_cameras_threads_give_the_sequential_figures_key_by_key():
    scene = load_scene_file(SCENES / "foreign_objects.toml")
    threaded = run_foreign_eval(scene, ForeignEvalConfig(frames=4, seed=2, parallel=True))
    alone = run_foreign_eval(scene, ForeignEvalConfig(frames=4, seed=2, parallel=False))
    assert threaded["foreign_objects"] >= 1 and threaded["mask_iou_min"] > 0.5  # objects were seen
    for key in threaded.keys() - TIMINGS:
        assert repr(threaded[key]) == repr(alone[key]), key  # NaN equal to NaN
