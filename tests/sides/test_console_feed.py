"""The console feed: scene, cloud, fence and video records round-trip, operator side → console."""

from __future__ import annotations

import math
from multiprocessing.shared_memory import SharedMemory

import numpy as np
import pytest

from dualtwin.errors import ConfigError, DeviceError
from dualtwin.sides.console_feed import (
    EVENT_LINK_LOST,
    EVENT_STOPPED,
    MAX_CLOUD_POINTS,
    MAX_VIDEO_BYTES,
    ConsoleChannels,
    ConsoleFeed,
    SceneSnapshot,
)

NQ = 9


@pytest.fixture
def feeds():
    with ConsoleFeed.create(NQ) as writer:
        reader = ConsoleFeed.attach(writer.name)
        try:
            yield writer, reader
        finally:
            reader.close()


def scene(**overrides) -> SceneSnapshot:
    values = dict(
        wall_time_s=1_767_225_600.5,
        dt1_qpos=np.arange(NQ) * 0.1,
        target_m=[0.1, 0.2, 0.3],
        dt1_tip_m=[0.11, 0.21, 0.31],
        robot_joints_rad=[math.nan] * 6,
        robot_gripper=0,
        robot_state_age_s=math.inf,
        robot_tip_m=[math.nan] * 3,
        rtt_ms=20.5,
        downlink_loss=0.25,
        uplink_bytes_per_s=1090.0,
        downlink_bytes_per_s=30_000.0,
        video_bytes_per_s=0.0,
        loop_missed_ticks=3,
        remote_holding=True,
        hold_reason="deadman",
        remote_fault=False,
        safety_interventions=7,
        drift_mm=1.5,
        drift_alerting=False,
        events=EVENT_LINK_LOST | EVENT_STOPPED,
        scaling_preset="micro",
        ratio=1.3,
        clutch=True,
        gripper=255,
        deadman_held=False,
        stopped=True,
        ticks=12_345,
    )
    values.update(overrides)
    return SceneSnapshot(**values)


def test_nothing_written_reads_none_on_every_record(feeds):
    _, reader = feeds
    assert reader.nq == NQ
    assert (
        reader.read_scene(),
        reader.read_cloud(),
        reader.read_limits(),
        reader.read_tools(),
        reader.read_video(),
    ) == (None,) * 5


def test_a_scene_round_trips_field_for_field(feeds):
    writer, reader = feeds
    sent = scene()
    writer.write_scene(sent)
    got = reader.read_scene()
    for name in SceneSnapshot.__dataclass_fields__:
        a, b = getattr(sent, name), getattr(got, name)
        if isinstance(a, np.ndarray):
            np.testing.assert_array_equal(a, b, err_msg=name)
        else:
            assert a == b and type(a) is type(b), name
    assert got.event_names() == ["link lost", "stopped"]
    assert reader.read_scene() is got  # nothing new: the same snapshot
    writer.write_scene(scene(ticks=12_346, hold_reason="", scaling_preset="custom"))
    newer = reader.read_scene()
    assert (newer.ticks, newer.hold_reason, newer.scaling_preset) == (12_346, "", "custom")
    assert reader.scene_seq() == 4


def test_a_scene_of_another_models_size_is_refused(feeds):
    writer, _ = feeds
    with pytest.raises(ConfigError, match="9"):
        writer.write_scene(scene(dt1_qpos=np.zeros(NQ + 1)))
    with pytest.raises(ConfigError, match="at most 64"):
        scene(dt1_qpos=np.zeros(65))
    with pytest.raises(ConfigError, match="target_m"):
        scene(target_m=[0.0, 0.0])


def test_a_cloud_round_trips_and_a_large_one_is_subsampled_evenly(feeds):
    writer, reader = feeds
    writer.write_cloud(np.array([[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]]))
    version, points = reader.read_cloud()
    assert version == 1
    np.testing.assert_allclose(points, [[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]], rtol=1e-6)  # f4 on the way
    big = np.column_stack([np.arange(10_000) * 1e-4, np.zeros(10_000), np.zeros(10_000)])
    writer.write_cloud(big)
    version, points = reader.read_cloud()
    assert version == 2 and points.shape == (MAX_CLOUD_POINTS, 3)
    assert points[0, 0] == 0.0 and points[-1, 0] == pytest.approx(0.9999, rel=1e-6)  # the extent stays
    writer.write_cloud(np.zeros((0, 3)))
    assert reader.read_cloud()[1].shape == (0, 3)


def test_the_fence_and_keep_out_boxes_round_trip(feeds):
    writer, reader = feeds
    writer.write_limits((-0.2, -0.3, 0.0), (0.2, 0.3, 0.4), [((0.0, 0.0, 0.0), (0.05, 0.05, 0.05))])
    limits = reader.read_limits()
    assert limits.version == 1
    np.testing.assert_array_equal(limits.fence_lower_m, [-0.2, -0.3, 0.0])
    np.testing.assert_array_equal(limits.fence_upper_m, [0.2, 0.3, 0.4])
    assert len(limits.keep_out_boxes_m) == 1
    np.testing.assert_array_equal(limits.keep_out_boxes_m[0][1], [0.05, 0.05, 0.05])
    with pytest.raises(ConfigError, match="at most 8"):
        writer.write_limits((0, 0, 0), (1, 1, 1), [((0, 0, 0), (1, 1, 1))] * 9)
    writer.write_limits((-math.inf, -math.inf, 0.0), (math.inf, math.inf, math.inf))  # open sides
    assert reader.read_limits().fence_lower_m[2] == 0.0 and reader.read_limits().version == 2


def test_a_video_frame_round_trips_with_its_time_and_size_limits(feeds):
    writer, reader = feeds
    jpeg = bytes(range(256)) * 40
    writer.write_video(jpeg, 1_767_225_601.25)
    assert reader.read_video() == (1, jpeg, 1_767_225_601.25)
    writer.write_video(b"\xff\xd8\xff", 1_767_225_601.5)
    assert reader.read_video() == (2, b"\xff\xd8\xff", 1_767_225_601.5)  # a shorter one: no tail of the last
    with pytest.raises(ConfigError, match="bytes"):
        writer.write_video(bytes(MAX_VIDEO_BYTES + 1), 0.0)
    with pytest.raises(ConfigError, match="bytes"):
        writer.write_video(b"", 0.0)


def test_attaching_a_missing_or_foreign_segment_says_what_to_do():
    with pytest.raises(DeviceError, match="console session creates it"):
        ConsoleFeed.attach("dualtwin-no-such-console-feed")
    other = SharedMemory(create=True, size=4096)
    try:
        with pytest.raises(DeviceError, match="not a DualTwin console feed"):
            ConsoleFeed.attach(other.name)
    finally:
        other.close()
        other.unlink()
    with pytest.raises(ConfigError, match="nq"):
        ConsoleFeed.create(0)


def test_channels_name_both_segments():
    channels = ConsoleChannels("feed", "input")
    assert channels == ConsoleChannels(feed_name="feed", input_name="input")
    with pytest.raises(ConfigError, match="input_name"):
        ConsoleChannels("feed", "")


def test_known_tools_round_trip_with_a_version_per_write(feeds):
    writer, reader = feeds
    writer.write_tools(
        [
            (40, False, (0.1, -0.05, 0.004), (1.0, 0.0, 0.0, 0.0)),
            (41, True, (0.0, 0.1, 0.01), (0.0, 0.0, 0.0, 1.0)),
        ]
    )
    tools = reader.read_tools()
    assert (tools.version, tools.body_ids, tools.stale) == (1, (40, 41), (False, True))
    np.testing.assert_array_equal(tools.positions_m, [[0.1, -0.05, 0.004], [0.0, 0.1, 0.01]])
    np.testing.assert_array_equal(tools.quats[1], [0.0, 0.0, 0.0, 1.0])
    assert reader.read_tools() is tools  # unchanged: the same object, no copy
    writer.write_tools([])
    assert (reader.read_tools().version, reader.read_tools().body_ids) == (2, ())
    with pytest.raises(ConfigError, match="at most 24"):
        writer.write_tools([(1, False, (0, 0, 0), (1, 0, 0, 0))] * 25)
