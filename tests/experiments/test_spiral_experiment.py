"""The spiral and scaling experiments on quick-sized runs: exact figures on the lock-step clock; then
`dualtwin experiment all --quick`: every part runs, into one report.md and one results.json.

`experiment all` comes last in this file: its spiral and scaling runs are those the tests before it ran
(a run this process made is not run again, experiments/operator_run.py), so it runs only what they did
not (the video at 1 ms, macro scaling, the bandwidth part).
"""

import json
import re

import pytest
from typer.testing import CliRunner

from dualtwin.cli import app
from dualtwin.experiments.operator_model import draw_participants
from dualtwin.experiments.operator_run import OperatorCondition, run_jobs
from dualtwin.experiments.scaling import ScalingOptions, run_scaling
from dualtwin.experiments.spiral import SPIRAL_METRICS, SpiralOptions, quick_scene, run_spiral
from dualtwin.twin.scene_config import SceneConfig


@pytest.fixture(scope="module")
def twin_spiral():
    options = SpiralOptions(quick=True, participants=1, feedbacks=("twin",), workers=1)
    return run_spiral(options)


def test_twin_feedback_draws_the_same_at_1_and_100_ms(twin_spiral):
    figures = twin_spiral.to_json()
    assert set(figures) >= {"twin_1ms", "twin_100ms", "goals", "participants"}
    for key in ("twin_1ms", "twin_100ms"):
        assert set(SPIRAL_METRICS) <= set(figures[key])
        assert figures[key]["participants"] == 1 and figures[key]["reached_end"] == 1
    assert figures["goals"]["twin_within_20_percent"] is True
    near, far = twin_spiral.runs
    # DT1 is on the operator's side: the operator's hand does the same at both RTTs, to the tick.
    assert near.score.completion_s == pytest.approx(far.score.completion_s, abs=0.01)
    # Exact on the lock-step clock (participant 0 of seed 0, the quick spiral).
    assert near.score.to_json() == {
        "deviation_rms_mm": 0.34,
        "deviation_max_mm": 0.6221,
        "strays": 0,
        "overshoots": 0,
        "completion_s": 2.483,
        "ink_marks": 2484,
        "inside_ratio": 1.0,
    }
    assert (near.uplink_bytes, near.downlink_bytes, near.pose_frames) == (7885, 41110, 229)
    json.dumps(figures)  # all of it is JSON


def test_the_spiral_result_writes_a_png_per_drawing_and_its_report_section(twin_spiral, tmp_path):
    paths = twin_spiral.figures(tmp_path)
    assert len(paths) == 3 and all(p.exists() and p.stat().st_size > 1000 for p in paths)
    assert (tmp_path / "spiral_conditions.png").exists()
    text = twin_spiral.markdown()
    assert "| twin, 1 ms |" in text and "spiral_conditions.png" in text


def test_video_feedback_is_seen_through_the_link_and_takes_longer(twin_spiral):
    participant = draw_participants(1, 0)[0]
    scene = quick_scene(SceneConfig())
    # Through run_jobs, as the experiments run it (one worker: here): `experiment all` below reuses the run.
    (video,) = run_jobs(
        [(participant, OperatorCondition(feedback="video", rtt_ms=100.0, scene=scene))], workers=1
    )
    twin = twin_spiral.runs[1]  # the same participant with the twin at 100 ms: the module's run of it
    assert twin.condition == OperatorCondition(feedback="twin", rtt_ms=100.0, scene=scene)
    assert twin.participant == participant.index
    assert video.reached_end and twin.reached_end
    assert video.video_bytes > 100 * twin.downlink_bytes / 10  # the frames came down the link
    # Behind the pen by the video's delay, it strays on the tight inner turn, and slows where it sees that.
    assert video.score.completion_s > twin.score.completion_s
    assert video.score.strays > twin.score.strays == 0
    assert round(video.score.completion_s, 3) == 4.568
    assert (video.score.ink_marks, video.uplink_bytes) == (4568, 10505)
    assert (video.downlink_bytes, video.waiting_s) == (2210250, 0.016)
    assert (video.score.strays, round(video.score.deviation_max_mm, 4)) == (3, 3.7512)


def test_micro_scaling_is_slower_than_normal_and_the_1khz_stream_costs_more(twin_spiral):
    options = ScalingOptions(quick=True, participants=1, modes=("micro", "normal"), workers=1)
    result = run_scaling(options)
    figures = result.to_json()
    micro, normal = figures["micro"], figures["normal"]
    for mode in (micro, normal):
        assert {"completion_s", "bytes", "bytes_send_on_delta", "deviation_rms_mm"} <= set(mode)
        assert mode["bytes"] > 3 * mode["bytes_send_on_delta"]  # a pose a millisecond against on change
    assert figures["goals"]["micro_slower"] is True
    ratio = figures["ratios"]["micro"]
    assert ratio["hand_speed_predicts"] == 1.3 and ratio["visual_width_predicts"] == 1.0
    assert ratio["bytes_ratio"] == pytest.approx(ratio["time_ratio"], rel=0.1)
    assert "| micro |" in result.markdown()
    assert figures["goals"]["micro_more_accurate"] is True
    # The paper's expert has learned the system's lag: its normal send-on-delta run is not the spiral's twin
    # at 1 ms (a participant new to it), and a run this process made already is not run again.
    assert result.runs_of("normal", False)[0].condition.practised
    assert not twin_spiral.runs[0].condition.practised
    assert run_scaling(options).runs[0] is result.runs[0]
    # Exact on the lock-step clock (participant 0 of seed 0, the quick spiral, the drawing's uplink).
    assert (micro["completion_s"], micro["bytes"], micro["bytes_send_on_delta"]) == (3.042, 100476, 3624)
    assert (normal["completion_s"], normal["bytes"], normal["bytes_send_on_delta"]) == (2.424, 80055, 3312)


# --- `dualtwin experiment all --quick` ---------------------------------------------------------------

SPIRAL_KEYS = {
    "deviation_rms_mm",
    "deviation_max_mm",
    "strays",
    "overshoots",
    "completion_s",
    "uplink_bytes",
    "downlink_bytes",
}


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("all")
    result = CliRunner().invoke(
        app, ["experiment", "all", "--quick", "--participants", "1", "--workers", "1", "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    return out, result.output


@pytest.mark.slow
def test_results_json_holds_every_part_under_the_keys_scripts_read(report_dir):
    out, _ = report_dir
    results = json.loads((out / "results.json").read_text())
    for feedback in ("video", "twin"):
        for rtt in (1, 100):
            condition = results["spiral"][f"{feedback}_{rtt}ms"]
            assert condition.keys() >= SPIRAL_KEYS
    for mode in ("micro", "normal", "macro"):
        assert {"completion_s", "bytes", "deviation_rms_mm"} <= results["scaling"][mode].keys()
    bandwidth = results["bandwidth"]
    assert bandwidth["ratio"] == pytest.approx(
        bandwidth["video_bytes"] / bandwidth["coordinate_bytes"], rel=1e-3
    )
    run = results["run"]
    assert run["options"]["quick"] is True and run["options"]["participants"] == 1
    assert set(run["wall_s"]) == {"spiral", "scaling", "bandwidth"}
    # One worker: the parts ran in turn, so the run's own wall time holds theirs (with a pool they overlap).
    assert run["total_wall_s"] >= sum(run["wall_s"].values()) - 0.3


@pytest.mark.slow
def test_report_md_has_each_section_once_and_every_figure_it_names_exists(report_dir):
    out, output = report_dir
    text = (out / "report.md").read_text()
    for heading in ("## Spiral task", "## Motion scaling", "## Bandwidth"):
        assert text.count(heading + "\n") == 1, heading
    figures = re.findall(r"!\[[^]]*\]\(([^)]+)\)", text)
    assert len(figures) >= 3
    for name in figures:
        assert (out / name).is_file(), name
    assert "wrote" in output and "report.md" in output
