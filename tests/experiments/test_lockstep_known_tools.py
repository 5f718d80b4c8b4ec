"""Known tools end to end in the lock-step demo: the remote's perception runs a real ONNX detector beside
the discrepancy path, its ObjectUpdates cross the authenticated link, and DT1 takes every one of them;
the detected tool is masked, so no foreign object is reported for it."""

from __future__ import annotations

import dataclasses

import pytest

from dualtwin.camera.simulated import SimulatedD415
from dualtwin.experiments.demo import DemoConfig
from dualtwin.experiments.lockstep import run_lockstep
from dualtwin.perception.live_loop import PerceptionOptions
from dualtwin.sides.operator import OperatorConfig
from dualtwin.sides.remote import RemoteConfig
from dualtwin.sim.world import PhysicalWorld
from dualtwin.twin.scene_config import SceneConfig
from dualtwin.twin.scene_objects import SceneObject
from fakes.tool_detections import detector_seeing

RETRACTOR = SceneObject(known=True, kind="retractor", pos_m=(0.20, -0.17, 0.019), euler_deg=(0, 0, 10))
SCENE = SceneConfig(objects=(RETRACTOR,))
DURATION_S = 3.0
RATE_HZ = 5.0


@pytest.fixture(scope="module")
def summary(tmp_path_factory):
    with SimulatedD415(PhysicalWorld(SCENE)) as camera:
        frame = camera.read()
    known = detector_seeing(tmp_path_factory.mktemp("detector"), frame, [RETRACTOR])
    config = DemoConfig(
        operator=OperatorConfig(scene=SCENE),
        remote=RemoteConfig(scene=SCENE),
        perception=PerceptionOptions(rate_hz=RATE_HZ, known=known),
        duration_s=DURATION_S,
    )
    assert config.security.authenticated
    return run_lockstep(config)[0]


def test_the_detected_tool_reaches_dt1_over_the_authenticated_link_and_is_not_foreign(summary):
    assert summary.perception_frames == DURATION_S * RATE_HZ
    assert summary.known_objects_seen == 1
    assert summary.foreign_objects_seen == 0  # the retractor is in DT2: masked
    # The tool as soon as the operator is heard, then the tracker's 1 Hz keepalive; none lost on the way.
    assert summary.object_updates_sent >= 2
    assert summary.object_updates_received == summary.object_updates_sent
    assert summary.detector_fps is not None and summary.detector_fps > 0


def test_the_summary_says_the_known_tool_figures_in_json_and_in_its_table(summary):
    from dualtwin.experiments.demo_summary import format_summary

    keys = summary.to_json()
    for key in ("known_objects_seen", "object_updates_sent", "detector_fps"):
        assert key in keys
    table = format_summary(summary)
    assert "known tools in view" in table and "known-tool updates sent" in table
    off = format_summary(dataclasses.replace(summary, known_objects_seen=None, detector_fps=None))
    assert "known tools in view (last frame)" in off and "off" in off
