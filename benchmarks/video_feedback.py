"""Video feedback benchmark: what the video baseline costs on the link, against the dual twin's own bytes,
and what its chunks cost the servo loop.

- bandwidth: the lock-step demo (simulated time, so the figures are exact and repeatable) on a clean
  link, --duration s, the default operator (send-on-delta poses), with and without `--video-feedback`
  (640×480, JPEG quality 80, 15 fps): the twin's uplink + downlink against the video's bytes per second.
  Uplink as the summary counts it (sealed datagrams); downlink and video as the operator took them in
  (opened messages); the video on the wire adds each chunk's 13 B of sealing and 28 B of IP/UDP headers,
  given as video_wire_bytes_per_s. The JPEG size of the D415's view at a few qualities, beside it.
- chunk cost: one VideoChunk of full size (1165 B of JPEG) built, encoded, sealed and sent over
  SecureTransport on UDP 127.0.0.1, as the servo loop does it, timed per chunk (the receiver drains
  between blocks); the per-tick budget (max_chunks_per_tick) times the p99 is the most a tick spends.

Run: .venv/bin/python benchmarks/video_feedback.py [--duration 10] [--chunks 20000]
     →   benchmarks/results/video_feedback.json (about a minute)
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(__file__))
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from _common import print_table, write_results  # noqa: E402
from dualtwin.camera.video_feedback import VideoFeedbackConfig, encode_jpeg  # noqa: E402
from dualtwin.link.chunks import video_chunk  # noqa: E402
from dualtwin.link.messages import (  # noqa: E402
    LINK_OVERHEAD_BYTES,
    MAX_VIDEO_CHUNK_BYTES,
    VIDEO_CHUNK_HEADER_BYTES,
    VideoCodec,
    encode,
)
from dualtwin.runtime.clock import REAL_CLOCK  # noqa: E402
from dualtwin.runtime.gc_pauses import no_gc_pauses  # noqa: E402

IP_UDP_HEADER_BYTES = 28
HANDSHAKE_TIMEOUT_S = 5.0
BLOCK = 64  # chunks sent between two drains of the receiver


def bandwidth(duration_s: float) -> dict:
    """Run the lock-step demo without and with the video; return both summaries' link figures."""
    from dualtwin.experiments.demo import DemoConfig
    from dualtwin.experiments.lockstep import run_lockstep
    from dualtwin.sides.remote import RemoteConfig

    video = VideoFeedbackConfig()
    figures = {}
    for name, config in (("twin", None), ("twin+video", video)):
        summary, _ = run_lockstep(DemoConfig(remote=RemoteConfig(video=config), duration_s=duration_s))
        figures[name] = {
            "uplink_bytes_per_s": summary.uplink_bytes_per_s,
            "downlink_bytes_per_s": summary.downlink_bytes_per_s,
            "video_bytes_per_s": summary.video_bytes_per_s,
            "video_frames_per_s": summary.video_frames_per_s,
            "video_frames_dropped": summary.video_frames_dropped,
            "tracking_rms_mm": summary.tracking_rms_mm,
        }
    on = figures["twin+video"]
    twin_bytes_per_s = figures["twin"]["uplink_bytes_per_s"] + figures["twin"]["downlink_bytes_per_s"]
    frame_bytes = on["video_bytes_per_s"] / on["video_frames_per_s"] if on["video_frames_per_s"] else 0.0
    # A frame's chunks: all full but its last (the frames' sizes vary a little: this is about right).
    chunks_per_frame = math.ceil(frame_bytes / (VIDEO_CHUNK_HEADER_BYTES + MAX_VIDEO_CHUNK_BYTES))
    wire = on["video_bytes_per_s"] + (LINK_OVERHEAD_BYTES + IP_UDP_HEADER_BYTES) * (
        chunks_per_frame * on["video_frames_per_s"]
    )
    return {
        "duration_s": duration_s,
        "video": {
            "width_px": video.width_px,
            "height_px": video.height_px,
            "jpeg_quality": video.jpeg_quality,
        }
        | {"fps": video.fps, "max_chunks_per_tick": video.max_chunks_per_tick},
        "runs": figures,
        "twin_bytes_per_s": twin_bytes_per_s,
        "video_bytes_per_frame": round(frame_bytes, 1),
        "video_chunks_per_frame": chunks_per_frame,
        "video_wire_bytes_per_s": round(wire, 1),
        "video_over_twin": round(on["video_bytes_per_s"] / twin_bytes_per_s, 1),
        "twin_unchanged_by_video": all(
            figures["twin"][k] == on[k]
            for k in ("uplink_bytes_per_s", "downlink_bytes_per_s", "tracking_rms_mm")
        ),
    }


def jpeg_sizes() -> dict[str, int]:
    """Return the JPEG bytes of the simulated D415's first frame of the default scene, per quality."""
    from dualtwin.camera.simulated import SimulatedD415
    from dualtwin.sim.world import PhysicalWorld
    from dualtwin.twin.scene_config import SceneConfig

    with SimulatedD415(PhysicalWorld(SceneConfig())) as camera:
        rgb = camera.read().rgb
    return {str(q): len(encode_jpeg(rgb, VideoFeedbackConfig(jpeg_quality=q))) for q in (50, 60, 70, 80, 90)}


def chunk_costs_us(count: int) -> tuple[np.ndarray, np.ndarray]:
    """Return per-chunk times (µs) of build + encode + seal + send over SecureTransport on UDP loopback,
    and of the receiving end's recv + open + decode + reassembly (`VideoReceiver.take`), as loop 1 does."""
    from dualtwin.link.keys import generate_key
    from dualtwin.link.messages import decode
    from dualtwin.link.secure import LinkRole, SecureTransport
    from dualtwin.link.udp import UdpConfig, UdpTransport
    from dualtwin.sides.video_receiver import VideoReceiver

    key = generate_key()
    receiver_udp, sender_udp = UdpTransport(UdpConfig()), UdpTransport(UdpConfig())
    responder = SecureTransport(receiver_udp, key, LinkRole.RESPONDER)
    sender = SecureTransport(sender_udp, key, LinkRole.INITIATOR, peer=receiver_udp.local_address)
    frame = np.random.default_rng(0).integers(0, 256, 40 * MAX_VIDEO_CHUNK_BYTES, dtype=np.uint8).tobytes()
    deadline = REAL_CLOCK.now() + HANDSHAKE_TIMEOUT_S
    while not sender.connected:
        if REAL_CLOCK.now() > deadline:
            raise RuntimeError(f"the secure handshake did not complete in {HANDSHAKE_TIMEOUT_S:g} s")
        sender.send(b"")  # dropped before the session: it starts the handshake
        responder.recv(0.001)
        sender.recv(0.005)
    while responder.recv(0.0) is not None:  # what the handshake left
        pass
    send, receive, received = np.zeros(count), np.zeros(count), 0
    receiver = VideoReceiver()
    try:
        with no_gc_pauses():
            for i in range(count):
                start = time.perf_counter()
                chunk = video_chunk(frame, i % 40, frame_id=1 + i // 40, codec=VideoCodec.JPEG, seq=i)
                sender.send(encode(chunk))
                send[i] = time.perf_counter() - start
                if i % BLOCK == BLOCK - 1 or i == count - 1:
                    while True:
                        start = time.perf_counter()
                        data = responder.recv(0.0)
                        if data is None:
                            break
                        receiver.take(decode(data), len(data))  # type: ignore[arg-type]
                        receive[received] = time.perf_counter() - start
                        received += 1
    finally:
        for transport in (sender, responder):
            transport.close()
    return send * 1e6, receive[:received] * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=10.0, help="seconds of each lock-step run")
    parser.add_argument("--chunks", type=int, default=20_000, help="chunks timed")
    parser.add_argument("--json", type=Path, default=None, help="results file (default: results/)")
    args = parser.parse_args()
    band = bandwidth(args.duration)
    sizes = jpeg_sizes()
    costs, receive = chunk_costs_us(args.chunks)
    budget = band["video"]["max_chunks_per_tick"]
    chunk = {
        "count": args.chunks,
        "median_us": round(float(np.median(costs)), 2),
        "p99_us": round(float(np.percentile(costs, 99)), 2),
        "max_us": round(float(costs.max()), 2),
        "received": len(receive),
        "receive_median_us": round(float(np.median(receive)), 2),
        "receive_p99_us": round(float(np.percentile(receive, 99)), 2),
    }
    chunk["tick_budget_p99_us"] = round(budget * chunk["p99_us"], 1)
    twin, on = band["runs"]["twin"], band["runs"]["twin+video"]
    print_table(
        f"Video feedback (lock-step demo, {args.duration:g} s, clean link; chunk cost on 127.0.0.1)",
        [
            ("twin uplink + downlink", f"{band['twin_bytes_per_s']:.0f} B/s", ""),
            ("video (640×480 JPEG q80, 15 fps)", f"{on['video_bytes_per_s']:.0f} B/s", ""),
            ("video on the wire (seal + IP/UDP)", f"{band['video_wire_bytes_per_s']:.0f} B/s", ""),
            ("video ÷ twin", f"{band['video_over_twin']:.1f}×", ""),
            ("video frame", f"{band['video_bytes_per_frame']:.0f} B", ""),
            ("video frames per second", f"{on['video_frames_per_s']:.2f}", "15"),
            ("twin's figures unchanged by it", str(band["twin_unchanged_by_video"]), "True"),
            (
                "twin uplink / downlink",
                f"{twin['uplink_bytes_per_s']:.0f} / {twin['downlink_bytes_per_s']:.0f} B/s",
                "",
            ),
            ("chunk build+seal+send, median", f"{chunk['median_us']:.1f} µs", ""),
            ("chunk build+seal+send, p99", f"{chunk['p99_us']:.1f} µs", ""),
            (f"a tick's {budget} chunks at p99", f"{chunk['tick_budget_p99_us']:.0f} µs", "≪ 2000 µs tick"),
            ("chunk recv+open+decode+rebuild, median", f"{chunk['receive_median_us']:.1f} µs", ""),
            ("chunk recv+open+decode+rebuild, p99", f"{chunk['receive_p99_us']:.1f} µs", ""),
        ]
        + [(f"JPEG of the D415 view, q{q}", f"{n} B", "") for q, n in sizes.items()],
    )
    results = {"bandwidth": band, "jpeg_bytes_by_quality": sizes, "chunk": chunk}
    path = write_results("video_feedback", results) if args.json is None else args.json
    if args.json is not None:
        import json

        args.json.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
