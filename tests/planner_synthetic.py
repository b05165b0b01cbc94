"""Synthetic episodes and data sets for the planner tests (never used in production).

Episodes come from a kinematic bicycle driven by random 10 Hz commands, with
30 Hz odometry, 100 Hz IMU and 10 Hz camera frames. The ground under the car
alternates between two terrain types every few seconds; the bumpier one has
a stronger z vibration and a different colour in the image, so that a model
can learn bumpiness from pixels, and a faster one for speed, so that it can
learn motion from actions.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cropnav.planner.data import ShardWriter, resize_rgbd
from cropnav.planner.geometry import CameraModel, matrices_to_quats, mount_transform, rpy_to_matrix
from cropnav.planner.labels import EpisodeStreams, LabelConfig, make_samples

G = 9.81


def make_camera(width: int = 336, height: int = 188) -> CameraModel:
    """Zed2-like: ~90 degree horizontal FoV, 0.45 m up, tilted 12 degrees down."""
    fx = width / 2 / np.tan(np.radians(45))
    return CameraModel(
        width=width,
        height=height,
        fx=fx,
        fy=fx,
        cx=(width - 1) / 2,
        cy=(height - 1) / 2,
        T_base_camera=mount_transform(xyz=(0.25, 0.0, 0.45), rpy=(0.0, np.radians(12), 0.0)),
    )


def poses_streams(
    *,
    duration: float,
    position_fn,
    yaw_fn,
    accel_z_fn=lambda t: np.full_like(t, G),
    cmd_fn=lambda t: (np.ones_like(t), np.zeros_like(t)),
    odom_rate: float = 30.0,
    imu_rate: float = 100.0,
    cam_rate: float = 10.0,
    t0: float = 0.0,
) -> EpisodeStreams:
    """Streams for an analytic trajectory (planar: roll = pitch = 0)."""
    ot = t0 + np.arange(int(duration * odom_rate) + 1) / odom_rate
    it = t0 + (np.arange(int(duration * imu_rate)) + 0.5) / imu_rate  # half-sample offset: no ties at window edges
    ct = t0 + np.arange(int(duration * cam_rate) + 1) / cam_rate
    yaw = yaw_fn(ot)
    R = rpy_to_matrix(np.stack([np.zeros_like(yaw), np.zeros_like(yaw), yaw], axis=1))
    speed, steer = cmd_fn(ct)
    return EpisodeStreams(
        camera_stamps=ct,
        odom_stamps=ot,
        odom_positions=position_fn(ot),
        odom_quats=matrices_to_quats(R),
        imu_stamps=it,
        imu_accel_z=accel_z_fn(it),
        cmd_stamps=ct,
        cmd_speed=speed,
        cmd_steering=steer,
    )


def simulate_episode(*, seed: int, duration: float = 12.0, wheelbase: float = 0.45, segment: float = 3.0):
    """A bicycle-model drive. Returns (streams, terrain_at(t) -> 0/1)."""
    rng = np.random.default_rng(seed)
    dt = 0.01
    n = int(duration / dt) + 1
    t = np.arange(n) * dt
    seg_types = rng.integers(0, 2, size=int(duration / segment) + 2)
    terrain = lambda tt: seg_types[np.clip((np.asarray(tt) / segment).astype(int), 0, len(seg_types) - 1)]  # noqa: E731
    ct = np.arange(int(duration * 10) + 1) / 10.0
    speed_cmd = rng.uniform(0.5, 2.0, size=len(ct))
    steer_cmd = rng.uniform(-0.4, 0.4, size=len(ct))
    x = np.zeros(n)
    y = np.zeros(n)
    yaw = np.zeros(n)
    v = 0.0
    for i in range(1, n):
        k = min(int(t[i - 1] * 10 + 1e-9), len(ct) - 1)
        slow = 0.6 if terrain(t[i - 1]) == 1 else 1.0  # bumpy ground drags
        v += (speed_cmd[k] * slow - v) * min(1.0, dt / 0.2)
        yaw[i] = yaw[i - 1] + v / wheelbase * np.tan(steer_cmd[k]) * dt
        x[i] = x[i - 1] + v * np.cos(yaw[i - 1]) * dt
        y[i] = y[i - 1] + v * np.sin(yaw[i - 1]) * dt
    amp = np.where(terrain(t) == 1, 3.0, 0.3)
    az = G + amp * np.sin(2 * np.pi * 7.0 * t + rng.uniform(0, 6)) + rng.normal(0, 0.05, n)
    odom = slice(None, None, 3)  # ~33 Hz
    R = rpy_to_matrix(np.stack([np.zeros(n), np.zeros(n), yaw], axis=1))
    streams = EpisodeStreams(
        camera_stamps=ct,
        odom_stamps=t[odom],
        odom_positions=np.stack([x, y, np.zeros(n)], axis=1)[odom],
        odom_quats=matrices_to_quats(R)[odom],
        imu_stamps=t,
        imu_accel_z=az,
        cmd_stamps=ct,
        cmd_speed=speed_cmd,
        cmd_steering=steer_cmd,
    )
    return streams, terrain


def render(terrain_type: int, *, width: int, height: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """A native-size-ish frame: sky on top, ground coloured by terrain, noise."""
    rgb = np.empty((height, width, 3), np.uint8)
    rgb[: height // 2] = (120, 160, 230)
    rgb[height // 2 :] = (200, 180, 90) if terrain_type == 0 else (110, 70, 40)
    rgb = np.clip(rgb.astype(int) + rng.integers(-20, 20, size=rgb.shape), 0, 255).astype(np.uint8)
    rows = np.arange(height)[:, None].repeat(width, 1)
    depth = np.where(rows > height // 2, 0.45 * height / np.maximum(rows - height / 2, 1) * 2, 0.0).astype(np.float32)
    return rgb, depth


def write_synthetic_dataset(
    root: str | Path,
    *,
    episodes: int = 2,
    duration: float = 12.0,
    width: int = 64,
    height: int = 36,
    shard_size: int = 32,
    seed: int = 0,
) -> Path:
    """Label synthetic episodes with the real labeller and write them with the real writer."""
    root = Path(root)
    camera = make_camera()
    rng = np.random.default_rng(seed)
    with ShardWriter(
        root,
        image_width=width,
        image_height=height,
        camera=camera,
        shard_size=shard_size,
        metadata={"source": "tests/planner_synthetic.py"},
    ) as w:
        for ep in range(episodes):
            streams, terrain = simulate_episode(seed=seed * 100 + ep, duration=duration)
            s = make_samples(streams, config=LabelConfig())
            for i in range(len(s)):
                # The terrain 1 s ahead decides what the camera sees.
                rgb, depth = render(int(terrain(s.stamp[i] + 1.0)), width=2 * width, height=2 * height, rng=rng)
                rgb_s, depth_mm = resize_rgbd(rgb, depth, width=width, height=height)
                w.add(
                    {
                        "rgb": rgb_s,
                        "depth_mm": depth_mm,
                        "state": s.state[i],
                        "actions": s.actions[i],
                        "dp": s.dp[i],
                        "dr": s.dr[i],
                        "bump": s.bump[i],
                        "positions": s.positions[i],
                        "episode": ep,
                        "stamp": s.stamp[i],
                    }
                )
    return root
