"""The video-feedback baseline: a JPEG frame through its chunks, the remote's per-tick send budget, the
operator's newest-wins reassembly under a scripted loss pattern, and its figures in the lock-step demo
(counted apart from the twin's downlink, which it leaves exactly as it was)."""

from __future__ import annotations

import numpy as np
import pytest

from dualtwin.camera.video_feedback import (
    MAX_VIDEO_FRAME_BYTES,
    VideoFeedbackConfig,
    decode_jpeg,
    encode_jpeg,
)
from dualtwin.errors import ConfigError
from dualtwin.experiments.demo import DemoConfig
from dualtwin.experiments.demo_summary import format_summary
from dualtwin.experiments.lockstep import LockstepHooks, run_lockstep
from dualtwin.link.chunks import split_video_frame
from dualtwin.link.messages import (
    MAX_VIDEO_CHUNK_BYTES,
    PoseFrame,
    VideoChunk,
    VideoCodec,
    decode,
    encode,
    now_us,
)
from dualtwin.link.netem import loopback_pair
from dualtwin.perception.live_loop import PerceptionOptions
from dualtwin.robot.simulated import SimulatedUR3
from dualtwin.runtime.clock import SimulatedClock
from dualtwin.runtime.deadline import DeadlineLoop
from dualtwin.sides.operator import OperatorConfig
from dualtwin.sides.remote import RemoteConfig, RemoteSide
from dualtwin.sides.runner import LinkOptions
from dualtwin.sides.video_receiver import VideoReceiver
from fakes.clock_peer import sync_clocks

DOWN = (0.0, 1.0, 0.0, 0.0)  # pen pointing down: 180° about x
VIDEO = VideoFeedbackConfig()
FIXED_RATE = OperatorConfig(fixed_rate=True)


def test_a_camera_frame_round_trips_through_its_chunks_exactly():
    rng = np.random.default_rng(0)
    # A textured frame at another size than the video's: it is resized, then encoded.
    rgb = rng.integers(0, 256, size=(600, 800, 3), dtype=np.uint8)
    jpeg = encode_jpeg(rgb, VIDEO)
    sent = decode_jpeg(jpeg)
    assert sent.shape == (480, 640, 3) and sent.dtype == np.uint8
    chunks = split_video_frame(jpeg, frame_id=1, codec=VideoCodec.JPEG)
    assert len(chunks) == -(-len(jpeg) // MAX_VIDEO_CHUNK_BYTES) > 40  # noise: a frame of many chunks
    receiver = VideoReceiver()
    frames = [receiver.take(decode(encode(c)), len(encode(c))) for c in reversed(chunks)]  # any order
    assert frames[:-1] == [None] * (len(chunks) - 1)
    assert frames[-1] == jpeg
    np.testing.assert_array_equal(decode_jpeg(frames[-1]), sent)
    assert receiver.frames_received == 1 and receiver.frames_dropped == 0


def chunks_of(frame_id: int, captured_us: int) -> list[VideoChunk]:
    """A frame of three chunks, each byte its id; its chunks carry its capture time as their send time."""
    data = bytes([frame_id]) * (3 * MAX_VIDEO_CHUNK_BYTES)
    return split_video_frame(data, frame_id=frame_id, codec=VideoCodec.JPEG, send_time_us=captured_us)


def test_frames_with_a_lost_chunk_are_dropped_and_counted_and_a_late_frame_never_replaces_a_newer_one():
    receiver = VideoReceiver()
    f1, f2, f3, f4, f5, f6 = (chunks_of(i, captured_us=i * 66_667) for i in range(1, 7))
    shown = []

    def deliver(chunks):
        for chunk in chunks:
            frame = receiver.take(chunk, len(encode(chunk)))
            if frame is not None:
                shown.append(frame[0])

    deliver(f1)
    deliver(f2[:1] + f2[2:])  # chunk 1 of frame 2 lost
    deliver(f3 + f3[:1])  # a duplicate chunk: ignored
    # frame 4 lost whole; frame 6 overtakes frame 5, whose chunks come late
    deliver(f5[:2] + f6 + f5[2:])
    assert shown == [1, 3, 6]
    assert receiver.frames_received == 3
    assert receiver.frames_dropped == 3  # 2 (a chunk lost), 4 (all lost), 5 (overtaken)
    delivered = f1 + f2[:1] + f2[2:] + f3 + f3[:1] + f5 + f6
    assert receiver.bytes_received == sum(len(encode(c)) for c in delivered)
    deliver(f2[1:2] + f5[:1])  # later still: frames dropped or shown already
    assert shown == [1, 3, 6]
    # A restarted remote numbers its frames from 1 again, captured later: shown, counted afresh.
    deliver(chunks_of(1, captured_us=10**6) + chunks_of(3, captured_us=10**6 + 133_333))
    assert shown == [1, 3, 6, 1, 3] and receiver.frames_dropped == 4


@pytest.fixture
def video_link():
    """A remote side with the video on, answering an operator (its clock estimated, a pose taken)."""
    operator_end, remote_end = loopback_pair()
    robot = SimulatedUR3()
    side = RemoteSide(RemoteConfig(video=VIDEO), remote_end, robot, clock=SimulatedClock(10.0))
    side.start()
    sync_clocks(operator_end, side.clock, side.tick)
    tip = tuple(side.rmp.tip_position())
    frame = PoseFrame(
        seq=1, send_time_us=now_us(side.clock), position_m=tip, orientation=DOWN, deadman_held=True
    )
    operator_end.send(encode(frame))
    side.tick()
    while operator_end.recv(0.0) is not None:  # what it answered so far
        pass
    yield side, operator_end
    robot.close()


def video_chunks_per_tick(side, operator_end, ticks: int) -> list[list[VideoChunk]]:
    loop = DeadlineLoop(side.config.servo_rate_hz, side.clock)
    per_tick = []
    for _ in range(ticks):
        loop.wait()
        side.tick()
        got = []
        while (data := operator_end.recv(0.0)) is not None:
            message = decode(data)
            if isinstance(message, VideoChunk):
                got.append(message)
        per_tick.append(got)
    return per_tick


def test_the_servo_loop_sends_at_most_its_budget_of_chunks_a_tick_and_never_cuts_a_frame_in_flight(
    video_link,
):
    side, operator_end = video_link
    big = bytes(range(256)) * (40 * MAX_VIDEO_CHUNK_BYTES // 256)  # 40 chunks
    side.send_video_frame(big, captured_wall_s=side.clock.wall_time())
    per_tick = video_chunks_per_tick(side, operator_end, 3)
    assert [len(c) for c in per_tick] == [VIDEO.max_chunks_per_tick] * 3
    # Two newer frames come while the first is in flight: the newest waits, the other is skipped.
    side.send_video_frame(b"second", captured_wall_s=0.0)
    side.send_video_frame(b"third", captured_wall_s=side.clock.wall_time())
    per_tick += video_chunks_per_tick(side, operator_end, 10)
    assert max(len(c) for c in per_tick) == VIDEO.max_chunks_per_tick
    chunks = [c for tick in per_tick for c in tick]
    assert [(c.frame_id, c.chunk_index) for c in chunks] == [(1, i) for i in range(40)] + [(2, 0)]
    receiver = VideoReceiver()
    frames = [f for c in chunks if (f := receiver.take(c, len(encode(c)))) is not None]
    assert frames == [big, b"third"]
    stats = side.stats
    assert (stats.video_frames_sent, stats.video_frames_skipped, stats.video_chunks_sent) == (2, 1, 41)
    assert stats.video_bytes_sent == sum(len(encode(c)) for c in chunks)
    assert len(per_tick) == 13 and per_tick[-1] == []  # then nothing more goes


def test_a_remote_without_video_refuses_a_frame_and_one_with_it_never_sends_a_frame_too_large(video_link):
    side, operator_end = video_link
    side.send_video_frame(b"x" * (MAX_VIDEO_FRAME_BYTES + 1), captured_wall_s=side.clock.wall_time())
    assert video_chunks_per_tick(side, operator_end, 2) == [[], []]
    assert side.stats.video_frames_too_large == 1 and side.stats.video_chunks_sent == 0
    operator_end, remote_end = loopback_pair()
    with SimulatedUR3() as robot:
        side = RemoteSide(RemoteConfig(), remote_end, robot, clock=SimulatedClock(10.0))
        with pytest.raises(ConfigError, match="video feedback is off"):
            side.send_video_frame(b"jpeg", captured_wall_s=0.0)


class _CountTypes(LockstepHooks):
    """Counts the messages each side's transport sends, by type."""

    def __init__(self):
        self.sent: dict[str, dict[str, int]] = {"operator": {}, "remote": {}}

    def transport(self, side, transport):
        counts = self.sent[side]

        class Counting:
            def __getattr__(self, name):
                return getattr(transport, name)

            def send(self, data):
                kind = type(decode(data)).__name__
                counts[kind] = counts.get(kind, 0) + 1
                transport.send(data)

        return Counting()


@pytest.fixture(scope="module")
def clean_runs():
    """The lock-step demo on a clean link, 3 s, without and with the video (and who sent what)."""
    runs = {}
    for video in (None, VIDEO):
        hooks = _CountTypes()
        summary, _ = run_lockstep(
            DemoConfig(operator=FIXED_RATE, remote=RemoteConfig(video=video), duration_s=3.0), hooks=hooks
        )
        runs[video is not None] = summary, hooks.sent
    return runs


def test_with_the_video_off_nothing_of_it_is_sent_and_on_it_leaves_the_twins_bytes_exactly_as_they_were(
    clean_runs,
):
    (off, off_sent), (on, on_sent) = clean_runs[False], clean_runs[True]
    assert "VideoChunk" not in off_sent["remote"]
    assert (off.video, off.video_bytes_per_s, off.video_frames_per_s, off.video_frames_dropped) == (
        False,
        0.0,
        0.0,
        0,
    )
    assert "video" not in format_summary(off)
    # The twin's figures do not move when the video rides along: same messages, same bytes, same robot.
    assert on_sent["remote"].pop("VideoChunk") > 0 and on_sent == off_sent
    for key in (
        "uplink_bytes_per_s",
        "downlink_bytes_per_s",
        "tracking_rms_mm",
        "lag_ms",
        "pose_frames_applied",
    ):
        assert getattr(on, key) == getattr(off, key), key
    # 15 fps from the first servo answer (after the handshake and the first pose) to the end.
    assert on.video and 14.0 <= on.video_frames_per_s <= 15.0 and on.video_frames_dropped == 0
    assert on.video_bytes_per_s > 20 * on.downlink_bytes_per_s
    assert "video feedback" in format_summary(on)


def test_on_a_lossy_link_frames_that_lost_a_chunk_are_dropped_and_counted_and_the_others_arrive():
    config = DemoConfig(
        operator=FIXED_RATE,
        remote=RemoteConfig(video=VIDEO),
        link=LinkOptions(rtt_ms=40.0, loss=0.02, seed=5),
        duration_s=3.0,
    )
    summary, _ = run_lockstep(config)
    received = round(summary.video_frames_per_s * summary.duration_s)
    assert received > 10 and summary.video_frames_dropped > 0
    # A frame of ~18 chunks survives 2 % loss with p ≈ 0.98^18 ≈ 0.7: both kinds in their share.
    assert 0.1 < summary.video_frames_dropped / (received + summary.video_frames_dropped) < 0.6


def test_perception_options_for_video_only_need_the_video():
    with pytest.raises(ConfigError, match="nothing to do"):
        PerceptionOptions(detect_foreign=False)
    both = PerceptionOptions(rate_hz=5.0, video=VideoFeedbackConfig(fps=15.0))
    assert both.frame_rate_hz == 15.0
    assert PerceptionOptions(detect_foreign=False, video=VIDEO).frame_rate_hz == VIDEO.fps
    assert PerceptionOptions(rate_hz=20.0).frame_rate_hz == 20.0
