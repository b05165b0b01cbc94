"""`cropnav bench bus`: latency and loss of live sensor traffic between two
processes over loopback, and the recorder's sustained write rate.

A child process publishes 10 Hz RGB-D (jpeg colour, 16UC1 depth, camera info)
and 100 Hz IMU, each message stamped with the wall clock as it is handed to
the bus (after its jpeg and depth encoding, which the child times apart); this
process subscribes and measures receive time minus stamp: serialisation,
Zenoh, the wire and decoding.

Where stalls come from (measured, see docs/AGENT.md "The bus's latency"): the
first message of a type used to generate its CDR code on Zenoh's receive
thread (now done when the topic is declared, ``_bus.warm``); the rest are the
CPU scheduler, Zenoh's threads runnable but waiting for a core while other
jobs hold it, which ``nice -n -5`` (or a quiet machine) removes.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from ..driver import CameraFrame, ImuSample
from . import TOPICS, Bus, EpisodeMetadata, Recorder, reading_messages, stamp, stamp_seconds
from ._config import DEFAULT_ENDPOINT

_CAMERA_TOPICS = (TOPICS.COLOR, TOPICS.DEPTH)


def _sample_frame(t: float, rng: np.random.Generator) -> CameraFrame:
    # A textured frame so jpeg and depth sizes are realistic, not a flat colour.
    y, x = np.mgrid[0:188, 0:336]
    rgb = np.stack([(x * 0.7) % 255, (y * 1.3) % 255, (x + y) % 255], axis=-1).astype(np.uint8)
    rgb = np.clip(rgb.astype(np.int16) + rng.integers(-20, 20, rgb.shape), 0, 255).astype(np.uint8)
    depth = (1.0 + y / 188.0 * 10.0 + rng.normal(0, 0.05, y.shape)).astype(np.float32)
    return CameraFrame(stamp=t, rgb=rgb, depth=depth)


def _imu(t: float) -> ImuSample:
    return ImuSample(stamp=t, linear_acceleration=np.array([0.0, 0.0, 9.81]), angular_velocity=np.zeros(3))


def _camera():
    from cropnav.planner.geometry import CameraModel

    T = np.eye(4)
    T[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]
    return CameraModel(width=336, height=188, fx=180.0, fy=180.0, cx=168.0, cy=94.0, T_base_camera=T)


def publish(endpoint: str, seconds: float) -> None:
    """The child: publish at the live rates for ``seconds``, then print counts."""
    rng = np.random.default_rng(0)
    camera = _camera()
    frame = _sample_frame(0.0, rng)
    sent = {t.name: 0 for t in (*_CAMERA_TOPICS, TOPICS.IMU)}
    encode: list[float] = []  # s to build a frame's messages (jpeg, depth), before they reach the bus
    with Bus(connect=[endpoint]) as bus:
        pubs = {t: bus.publisher(t) for t in (*_CAMERA_TOPICS, TOPICS.CAMERA_INFO, TOPICS.IMU)}
        time.sleep(1.0)  # let the link and declarations settle before timing
        print("ready", flush=True)
        start = time.monotonic()
        for tick in range(int(seconds * 100)):
            target = start + tick * 0.01
            delay = target - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            if tick % 10 == 0:
                t0 = time.perf_counter()
                messages = reading_messages([CameraFrame(stamp=time.time(), rgb=frame.rgb, depth=frame.depth)], camera)
                encode.append(time.perf_counter() - t0)
                for topic, msg in messages:
                    if topic in pubs:
                        if topic in _CAMERA_TOPICS:  # the bus's latency: from the hand-over
                            msg.header.stamp = stamp(time.time())
                        pubs[topic].put(msg)
                        sent[topic.name] = sent.get(topic.name, 0) + 1
            for topic, msg in reading_messages([_imu(time.time())], camera):
                pubs[topic].put(msg)
                sent[topic.name] += 1
        time.sleep(0.5)
    print(json.dumps({"sent": sent, "encode": encode}), flush=True)


def recorder_rate(seconds_of_data: float = 20.0) -> tuple[float, float]:
    """(MB/s the recorder sustains, MB/s of live data) for the bench's message mix."""
    rng = np.random.default_rng(1)
    camera = _camera()
    frame = _sample_frame(0.0, rng)
    cam_msgs = [(t, m) for t, m in reading_messages([frame], camera)]
    imu_msgs = reading_messages([_imu(0.0)], camera)
    from ._types import serialize

    cam_raw = [(t, serialize(m, t.typename)) for t, m in cam_msgs]
    imu_raw = [(t, serialize(m, t.typename)) for t, m in imu_msgs]
    live_bytes_per_s = sum(len(b) for _, b in cam_raw) * 10 + sum(len(b) for _, b in imu_raw) * 100
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        t0 = time.perf_counter()
        with Recorder(path, metadata=EpisodeMetadata(mode="bench")) as rec:
            written = 0
            for tick in range(int(seconds_of_data * 100)):
                t = tick * 0.01
                if tick % 10 == 0:
                    for topic, data in cam_raw:
                        rec.write_raw(topic, data, log_time=t)
                        written += len(data)
                for topic, data in imu_raw:
                    rec.write_raw(topic, data, log_time=t)
                    written += len(data)
        elapsed = time.perf_counter() - t0
    return written / elapsed / 1e6, live_bytes_per_s / 1e6


MIN_FRAMES = 20  # camera frames per topic (2 s) before the latency target is judged
CAMERA_P50_MS, CAMERA_P99_MS, IMU_P99_MS = 1.0, 10.0, 5.0  # issue 15: on a quiet machine, over 60 s
TARGETS = (
    f"targets (camera p50 <= {CAMERA_P50_MS:g} ms and p99 <= {CAMERA_P99_MS:g} ms, IMU p99 <= {IMU_P99_MS:g} ms, "
    "nothing lost, recorder >= 10x live)"
)


def meets_targets(name: str, p50: float, p99: float) -> bool:
    """Whether one topic's latencies (ms) meet the targets."""
    if name == TOPICS.IMU.name:
        return bool(p99 <= IMU_P99_MS)
    return bool(p50 <= CAMERA_P50_MS and p99 <= CAMERA_P99_MS)


def verdict(ok: bool, *, seconds: float, frames: int, imu: int) -> tuple[str, int]:
    """The verdict line, saying what was measured, and the exit status (0 also when too short to judge)."""
    measured = f"{seconds:g} s streamed, {frames} frames per camera topic, {imu} IMU messages"
    if frames < MIN_FRAMES:
        return (f"{TARGETS}: too short to judge ({measured}; need >= {MIN_FRAMES} frames: --seconds 2 or more)", 0)
    return f"{TARGETS}: {'met' if ok else 'MISSED'} ({measured})", 0 if ok else 1


def main(argv: list[str] | None = None) -> int:
    from cropnav.planner.cli_args import ArgumentParser, endpoint, float_range

    parser = ArgumentParser(prog="cropnav bench bus", description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float_range(0.1), default=10.0, help="how long to stream (default 10)")
    parser.add_argument(
        "--endpoint",
        type=endpoint,
        default="tcp/127.0.0.1:7457",
        help=f"loopback endpoint to use (default tcp/127.0.0.1:7457, not {DEFAULT_ENDPOINT}, so a running agent is undisturbed)",
    )
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        publish(args.endpoint, args.seconds)
        return 0

    latencies: dict[str, list[float]] = {t.name: [] for t in (*_CAMERA_TOPICS, TOPICS.IMU)}
    lock = threading.Lock()

    def on(topic):
        def cb(msg):
            dt = time.time() - stamp_seconds(msg.header.stamp)
            with lock:
                latencies[topic.name].append(dt)

        return cb

    with Bus(listen=[args.endpoint]) as bus:
        for topic in (*_CAMERA_TOPICS, TOPICS.IMU):
            bus.subscribe(topic, on(topic))
        child = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "cropnav.robot_agent.wire.bench",
                "--child",
                "--seconds",
                str(args.seconds),
                "--endpoint",
                args.endpoint,
            ],
            stdout=subprocess.PIPE,
            text=True,
        )
        ready = child.stdout.readline().strip()
        if ready != "ready":
            print(f"cropnav bench bus: error: the publisher failed to start: {ready!r}", file=sys.stderr)
            return 1
        with lock:
            for v in latencies.values():
                v.clear()
        out = child.stdout.readline()
        child.wait(timeout=30)
        time.sleep(0.3)
    report = json.loads(out)
    sent = report["sent"]
    print(f"bus: {args.seconds:g} s of 10 Hz 336x188 RGB-D + 100 Hz IMU between two processes over loopback")
    print("latency: from the hand-over to the bus (stamp) to the decoded message in this process")
    header = f"{'topic':28s} {'sent':>6s} {'recv':>6s} {'lost':>5s} {'first ms':>9s}"
    print(header + f" {'p50 ms':>8s} {'p99 ms':>8s} {'max ms':>8s}")
    ok = True
    for name, lat in latencies.items():
        arr = np.array(lat) * 1e3
        lost = max(0, sent[name] - len(arr))
        ok &= lost == 0
        first, p50, p99, mx = (
            (arr[0], np.percentile(arr, 50), np.percentile(arr, 99), arr.max()) if len(arr) else (np.nan,) * 4
        )
        ok &= meets_targets(name, p50, p99)
        print(f"{name:28s} {sent[name]:6d} {len(arr):6d} {lost:5d} {first:9.3f} {p50:8.3f} {p99:8.3f} {mx:8.3f}")
    enc = np.array(report["encode"]) * 1e3
    if len(enc):
        print(
            f"encoding a frame's messages before the hand-over (jpeg, depth; not in the latency): "
            f"p50 {np.percentile(enc, 50):.3f} ms, p99 {np.percentile(enc, 99):.3f} ms"
        )
    rate, live = recorder_rate()
    print(f"recorder: {rate:.1f} MB/s sustained vs {live:.2f} MB/s live = {rate / live:.1f}x (target >= 10x)")
    ok &= rate / live >= 10
    line, code = verdict(
        ok, seconds=args.seconds, frames=min(sent[t.name] for t in _CAMERA_TOPICS), imu=sent[TOPICS.IMU.name]
    )
    print(line)
    return code


if __name__ == "__main__":
    from cropnav.planner.cli_args import run_main

    sys.exit(run_main(main, prog="cropnav bench bus"))
