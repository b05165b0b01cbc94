"""The planner sees exactly the pixels training saw: a recorded frame, read back by the
dataset builder, equals what the navigation planner handed its model for that frame."""

import cropnav.planner.models  # noqa: F401  isort: skip  (torchvision before any renderer)

import json

import numpy as np
import torch
from fake_driver import FakeDriver

from cropnav.planner.bicycle import KinematicBicycle
from cropnav.planner.data import resize_rgbd
from cropnav.planner.sampler import SamplerConfig
from cropnav.robot_agent.agent import Agent, AgentConfig
from cropnav.robot_agent.dataset import BuildConfig, build
from cropnav.robot_agent.modes import Mode
from cropnav.robot_agent.navigation import NavigationConfig, NavigationPlanner
from cropnav.robot_agent.wire import as_logged

torch.set_num_threads(1)


class SeeingBicycle(KinematicBicycle):
    """The kinematic bicycle, made to take images: it keeps every frame the planner prepares."""

    needs_image = True

    def __init__(self):
        super().__init__(wheelbase=0.5)
        self.seen: list[tuple[np.ndarray, np.ndarray]] = []

    def prepare_image(self, rgb=None, depth_m=None):
        self.seen.append((np.array(rgb), np.array(depth_m)))
        return None


def _camera_image(h: int, w: int) -> np.ndarray:
    """A render-like image: smooth gradients, an edge and a little noise (JPEG changes it)."""
    y, x = np.mgrid[0:h, 0:w]
    img = np.stack([x * 255 / w, y * 255 / h, 128 + 60 * np.sin(x / 5.0)], axis=-1)
    img[:, w // 2 :] *= 0.5
    img += np.random.default_rng(0).normal(0, 6, img.shape)
    return img.clip(0, 255).astype(np.uint8)


def test_the_planner_is_given_the_pixels_the_dataset_builder_reads_back(tmp_path):
    driver = FakeDriver()
    driver._rgb = _camera_image(driver.camera.height, driver.camera.width)
    model = SeeingBicycle()
    planner = NavigationPlanner(model, config=NavigationConfig(samples=SamplerConfig(num_samples=32)), name="seeing")
    agent = Agent(driver, config=AgentConfig(record_dir=tmp_path / "rec"), planner=planner)
    try:
        agent.step()
        assert agent.start_recording("pixels").ok
        for _ in range(12):  # the 1 s of IMU history the first label needs
            agent.step()
        assert agent.set_goal((40.0, 0.0, 0.0)).ok and agent.set_mode("navigate").ok
        plan_stamps = []
        for _ in range(60):
            agent.step()
            if len(model.seen) > len(plan_stamps):
                plan_stamps.append(agent.last_frame.stamp)
        assert agent.mode is Mode.NAVIGATE
        agent.stop_recording()
    finally:
        agent.close()
    assert len(plan_stamps) >= 5

    # the builder at the camera's own resolution: its pixels are the decoded log itself
    cfg = BuildConfig(width=driver.camera.width, height=driver.camera.height, test_episode="none")
    out = tmp_path / "data"
    build([agent.episodes[0].file], out, config=cfg, progress=False, echo=lambda *_: None)
    info = json.loads((out / "index.json").read_text())
    data = {
        f: np.concatenate([np.load(out / s["dir"] / f"{f}.npy") for s in info["shards"]])
        for f in ("rgb", "depth_mm", "stamp")
    }
    row = {int(round(t * 1000)): i for i, t in enumerate(data["stamp"])}

    raw = resize_rgbd(driver._rgb, driver._depth, width=cfg.width, height=cfg.height, depth_max=cfg.depth_max)
    compared = 0
    for (rgb, depth), stamp in zip(model.seen, plan_stamps):
        i = row.get(int(round(stamp * 1000)))
        if i is None:  # a frame too close to the log's end to be a sample
            continue
        planner_rgb, planner_depth = resize_rgbd(
            rgb, depth, width=cfg.width, height=cfg.height, depth_max=cfg.depth_max
        )
        # identical: one round trip, shared by the recorder, the builder and the planner
        assert np.array_equal(planner_rgb, data["rgb"][i]), np.abs(planner_rgb.astype(int) - data["rgb"][i]).max()
        assert np.array_equal(planner_depth, data["depth_mm"][i])
        # ... and the raw render is not what training saw (the test would notice the planner using it)
        assert np.abs(raw[0].astype(int) - data["rgb"][i]).max() > 0
        compared += 1
    assert compared >= 3


def test_as_logged_is_the_log_round_trip_and_costs_little():
    import time

    from cropnav.robot_agent.driver import CameraFrame
    from cropnav.robot_agent.wire import (
        color_message,
        decode_color,
        decode_depth,
        depth_message,
        deserialize,
        serialize,
    )

    rgb = _camera_image(188, 336)
    depth = np.random.default_rng(1).uniform(0.3, 12.0, (188, 336)).astype(np.float32)
    depth[:10] = np.nan  # sky: no return
    frame = CameraFrame(stamp=1.0, rgb=rgb, depth=depth)
    logged = as_logged(frame)
    # what a log hands back: the messages through CDR bytes, decoded
    color = deserialize(
        serialize(color_message(frame, frame_id="cam"), "sensor_msgs/msg/CompressedImage"),
        "sensor_msgs/msg/CompressedImage",
    )
    dmsg = deserialize(
        serialize(depth_message(frame, frame_id="cam"), "sensor_msgs/msg/Image"), "sensor_msgs/msg/Image"
    )
    assert np.array_equal(logged.rgb, decode_color(color)) and np.array_equal(logged.depth, decode_depth(dmsg))
    assert logged.stamp == frame.stamp and 0 < np.abs(logged.rgb.astype(int) - rgb).mean() < 8  # JPEG q90
    t0 = time.perf_counter()
    for _ in range(20):
        as_logged(frame)
    assert (time.perf_counter() - t0) / 20 < 0.05  # ~1 ms at 336x188; a generous bound for a busy machine
