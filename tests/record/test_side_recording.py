"""A side's recording on its own (`operator --record` / `remote --record`): its recorder process, the
transport tap, events, metadata; and the writer and reader's round trip of a batch."""

import numpy as np

from dualtwin.experiments.session_report import session_report
from dualtwin.link.keys import generate_key
from dualtwin.link.messages import Heartbeat, PoseFrame, Role, encode
from dualtwin.link.netem import loopback_pair
from dualtwin.record import schemas
from dualtwin.record.process import RecorderProcess
from dualtwin.record.reader import read_recording
from dualtwin.record.records import RecordKind, batch_record
from dualtwin.runtime.clock import SimulatedClock
from dualtwin.sides.recording import RecordTo, config_json, recording_session, start_metadata
from dualtwin.sides.remote import RemoteConfig
from dualtwin.sides.runner import LinkSecurity


def test_a_side_recording_on_its_own_keeps_what_went_through_its_transport(tmp_path):
    path = tmp_path / "remote.mcap"
    clock = SimulatedClock()
    near, far = loopback_pair()
    key = generate_key()
    with recording_session(RecordTo(path=str(path)), "remote", clock) as recorder:
        recorder.metadata("remote", start_metadata(RemoteConfig(), LinkSecurity(key=key)))
        transport = recorder.transport(near)
        clock.set(1.0)
        far.send(encode(PoseFrame(seq=7, send_time_us=5, position_m=(0.1, 0.2, 0.3), deadman_held=True)))
        assert transport.recv(0.0) is not None
        clock.set(1.5)
        transport.send(encode(Heartbeat(seq=1, send_time_us=9, role=Role.REMOTE)))
        far.send(b"\x00garbage")
        transport.recv(0.0)
        recorder.event("hold_link", "no valid pose for 100 ms")
        recorder.finish({"fault": ""})
    recording = read_recording(path)
    assert recording.missing == [] and recording.sides == ("remote",)
    (pose,) = recording.messages("/remote/rx/pose_frame")
    assert pose.value["seq"] == 7 and pose.value["position_m"] == [0.1, 0.2, 0.3]
    assert pose.value["deadman_held"] is True and pose.value["wire_bytes"] == 33
    assert pose.log_time_ns == round((clock.wall_time() - 0.5) * 1e9, -3)  # when it was taken in
    assert pose.publish_time_ns == 5000  # its send time, the sender's clock
    (heartbeat,) = recording.messages("/remote/tx/heartbeat")
    assert heartbeat.value["role"] == "remote"
    (garbage,) = recording.messages("/remote/rx/undecodable")
    assert garbage.value["bytes"] == 8 and garbage.value["error"]
    (event,) = recording.messages("/remote/events")
    assert event.value["event"] == "hold_link"
    assert recording.metadata["remote"]["key_fingerprint"] == key.key_id.hex()
    assert key.secret.hex() not in recording.metadata["remote"]["config"]
    report = session_report(recording)  # one side, no samples: reported, with the reasons
    assert report.sides == ["remote"] and "link" in report.not_computed and "loop1" in report.not_computed


def test_a_batch_comes_back_to_its_resolution(tmp_path):
    path = tmp_path / "batch.mcap"
    rng = np.random.default_rng(1)
    n = 250
    rows = np.zeros((n, len(schemas.LOOP1_COLUMNS)))
    index = schemas.column_index(schemas.LOOP1_COLUMNS)
    rows[:, index["tick_time_s"]] = 100.0 + np.arange(n) * 0.001 + rng.uniform(0, 2e-4, n)
    rows[:, index["wall_time_s"]] = 1.7e9 + rows[:, index["tick_time_s"]] + 3e-4
    rows[:, index["stylus_time_s"]] = rows[:, index["tick_time_s"]] - 2e-4
    rows[:, index["command_time_s"]] = rows[:, index["stylus_time_s"]] + rng.uniform(1e-4, 3e-3, n)
    for a in "xyz":
        rows[:, index[f"dt1_tip_{a}_m"]] = 0.1 * np.sin(np.arange(n) * 0.01) + rng.normal(0, 1e-6, n)
    with RecorderProcess(path, sides=("operator",)) as process:
        ring = process.ring("operator")
        for start in range(0, n, 100):
            assert ring.put(RecordKind.BATCH, batch_record("loop1", rows[start : start + 100]))
    back = read_recording(path).batch("loop1")
    assert back.shape == rows.shape
    bound = {}
    for column in schemas.LOOP1_COLUMNS:  # its own rounding, and that of the column it is relative to
        bound[column.name] = column.scale / 2 + (bound[column.relative_to] if column.relative_to else 0.0)
        i = index[column.name]
        assert np.max(np.abs(back[:, i] - rows[:, i])) <= bound[column.name] + 1e-9, column.name
    latency = back[:, index["command_time_s"]] - back[:, index["stylus_time_s"]]
    true_latency = rows[:, index["command_time_s"]] - rows[:, index["stylus_time_s"]]
    assert np.max(np.abs(latency - true_latency)) <= 5e-7 + 1e-9  # to the microsecond


def test_config_json_leaves_the_key_out():
    key = generate_key()
    text = config_json({"security": LinkSecurity(key=key), "nested": [key]})
    assert key.secret.hex() not in text and "<left out>" in text
