"""Shared helpers for the wire tests: free loopback ports and sample readings."""

from __future__ import annotations

import socket
import time
from pathlib import Path

import numpy as np

from cropnav.planner.geometry import CameraModel
from cropnav.robot_agent.driver import CameraFrame, ImuSample, VioPose


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def wait_for(predicate, timeout: float = 5.0, interval: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return predicate()


def camera() -> CameraModel:
    T = np.eye(4)
    # optical (z fwd, x right, y down) -> base (x fwd, y left, z up)
    T[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=float)
    T[:3, 3] = [0.2, 0.0, 0.45]
    return CameraModel(width=336, height=188, fx=180.0, fy=180.0, cx=168.0, cy=94.0, T_base_camera=T)


def frame(t: float = 1.5, seed: int = 0) -> CameraFrame:
    rng = np.random.default_rng(seed)
    rgb = np.zeros((188, 336, 3), np.uint8)
    rgb[:, :168] = (200, 180, 120)
    rgb[:, 168:] = (40, 90, 30)
    rgb[:, :, 2] = np.linspace(0, 255, 336, dtype=np.uint8)[None, :]  # a smooth ramp jpeg keeps
    depth = rng.uniform(0.3, 20.0, (188, 336)).astype(np.float32)
    depth[0, 0] = 0.0
    return CameraFrame(stamp=t, rgb=rgb, depth=depth)


def imu(t: float = 1.51) -> ImuSample:
    return ImuSample(
        stamp=t, linear_acceleration=np.array([0.1, -0.2, 9.81]), angular_velocity=np.array([0.01, 0.02, -0.3])
    )


def vio(t: float = 1.52) -> VioPose:
    return VioPose(
        stamp=t,
        position=np.array([1.0, 2.0, 0.1]),
        orientation=np.array([0.0, 0.0, np.sin(0.25), np.cos(0.25)]),
        linear_velocity=np.array([1.2, 0.0, 0.0]),
        angular_velocity=np.array([0.0, 0.0, 0.4]),
    )


def copy_log(src: Path, dst: Path, *, keep=lambda topic, t: True, metadata=dict) -> Path:
    """A byte-level copy of an MCAP log (same schemas and channels) with only the messages
    ``keep(topic, t)`` takes and each metadata record passed through ``metadata`` (a log
    "from another tool", or one from before some fields existed)."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        summary = reader.get_summary()
        w = Writer(g)
        header = reader.get_header()
        w.start(profile=header.profile, library=header.library)
        for m in reader.iter_metadata():
            w.add_metadata(m.name, metadata(m.metadata))
        schema_ids = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        channel_ids = {
            cid: w.register_channel(c.topic, c.message_encoding, schema_ids[c.schema_id], c.metadata)
            for cid, c in summary.channels.items()
        }
        for _, channel, message in reader.iter_messages(log_time_order=True):
            if keep(channel.topic, message.log_time * 1e-9):
                w.add_message(
                    channel_ids[channel.id], message.log_time, message.data, message.publish_time, message.sequence
                )
        w.finish()
    return dst
