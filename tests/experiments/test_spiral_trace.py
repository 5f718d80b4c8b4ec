"""The foundation demo: DT1 draws the spiral and the physical robot's pen inks the printed path."""

import numpy as np
import pytest
from PIL import Image

from dualtwin.experiments.spiral_trace import TraceConfig, draw_ink_on_sheet, run_spiral_trace
from dualtwin.twin.scene_config import SceneConfig


def test_dt1_draws_the_spiral_and_the_physical_pen_stays_inside_the_printed_path(tmp_path):
    lines = []
    summary = run_spiral_trace(trace=TraceConfig(max_duration_s=5.0, report_every_s=1.0), report=lines.append)
    assert len(lines) >= 5 and any("drawing" in line for line in lines)
    assert summary.dt1_tracking_rms_mm < 1.0
    assert summary.ink_points > 1000  # the pen stays on the paper (1 mark per 1 ms physics step)
    assert summary.ink_inside_path_ratio > 0.95
    assert 0.3 < summary.dt1_contact_force_mean_n < 3.0  # a light, steady touch
    # The physical robot lags DT1 by its servoj lookahead (50 ms at 40 mm/s ≈ 2 mm), never by more.
    assert summary.robot_vs_dt1_rms_mm < 4.0
    # The drawing shows the ink in red on the sheet.
    image = np.asarray(Image.open(draw_ink_on_sheet(SceneConfig(), summary.ink_xy_m, tmp_path / "ink.png")))
    red = (image[..., 0] > 200) & (image[..., 1] < 60)
    assert red.sum() > 100


def test_trace_config_rejects_impossible_values():
    with pytest.raises(ValueError, match="speed_m_s"):
        TraceConfig(speed_m_s=2.0)
    with pytest.raises(ValueError, match="multiple"):
        TraceConfig(control_rate_hz=1000, servo_rate_hz=300)
