"""The light synthetic driver (robot_agent/synthetic_driver.py) and `cropnav agent --driver synthetic`."""

from __future__ import annotations

import math
import subprocess
import sys
import time

import numpy as np
import pytest
from wire_helpers import free_endpoint

from cropnav.robot_agent.driver import CameraFrame, Command, ImuSample, VioPose
from cropnav.robot_agent.synthetic_driver import SyntheticDriver, ground_depth


def split(readings):
    return (
        [r for r in readings if isinstance(r, CameraFrame)],
        [r for r in readings if isinstance(r, ImuSample)],
        [r for r in readings if isinstance(r, VioPose)],
    )


def test_rates_order_and_the_depth_of_the_ground():
    d = SyntheticDriver()
    readings = d.advance(1.0)
    frames, imu, vio = split(readings)
    assert (len(frames), len(imu), len(vio)) == (10, 100, 30)
    stamps = [r.stamp for r in readings]
    assert stamps == sorted(stamps) and stamps[-1] == pytest.approx(1.0) and d.time == pytest.approx(1.0)
    depth, _ = ground_depth(d.camera)
    f = frames[0]
    assert f.rgb.shape == (188, 336, 3) and f.rgb.dtype == np.uint8 and np.array_equal(f.depth, depth)
    assert (depth == 0).any() and (depth > 0).any()  # sky and ground
    assert not np.array_equal(frames[0].rgb, frames[1].rgb)  # the clock in the picture: frames always differ
    assert all(abs(s.linear_acceleration[2] - 9.81) < 2.0 for s in imu)


def test_the_bicycle_follows_the_command_and_reset_puts_it_back():
    d = SyntheticDriver(start_pose=(1.0, -0.5, 0.3))
    d.send(Command(speed=1.0, steering=0.0))
    _, _, vio = split(d.advance(1.0))
    x, y, yaw = d.pose
    assert (x, y, yaw) == pytest.approx((1.0 + math.cos(0.3), -0.5 + math.sin(0.3), 0.3), abs=1e-6)
    assert vio[-1].position[:2] == pytest.approx([x, y]) and vio[-1].linear_velocity[0] == pytest.approx(1.0)
    d.send(Command(speed=1.0, steering=0.3))
    d.advance(1.0)
    assert d.pose[2] == pytest.approx(0.3 + 1.0 / 0.5 * math.tan(0.3), rel=1e-6)  # yaw rate v / L tan(steering)
    d.reset(seed=7)
    assert d.pose == pytest.approx((1.0, -0.5, 0.3)) and d.world_seed == 7 and d.termination() is None
    assert [c for _, c in d.sent] == [Command(speed=1.0, steering=0.0), Command(speed=1.0, steering=0.3)]


def test_pinned_the_car_takes_commands_but_stays_put():
    d = SyntheticDriver(start_pose=(1.0, 2.0, 0.5), move=False)
    d.send(Command(speed=1.5, steering=0.2))
    _, _, vio = split(d.advance(0.5))
    assert d.pose == (1.0, 2.0, 0.5) and d.command.speed == 1.5
    assert vio[-1].position[:2] == pytest.approx([1.0, 2.0]) and vio[-1].linear_velocity[0] == 0.0
    d.place(x=1.8, y=2.0, yaw=0.5)
    _, _, vio = split(d.advance(0.1))
    assert vio[-1].position[0] == pytest.approx(1.8)


def test_realtime_returns_readings_only_once_their_time_has_passed():
    d = SyntheticDriver(realtime=True)
    t0 = time.perf_counter()
    d.advance(0.1)  # the first call anchors the pace
    for _ in range(3):
        d.advance(0.1)
    elapsed = time.perf_counter() - t0
    assert 0.38 <= elapsed < 1.5, elapsed


def test_cropnav_agent_runs_on_the_synthetic_driver(tmp_path):
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "cropnav.robot_agent.agent_main",
            "--driver",
            "synthetic",
            "--lockstep",
            "--seconds",
            "0.5",
            "--listen",
            free_endpoint(),
            "--record-dir",
            str(tmp_path),
            "--mode",
            "collect",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert "cropnav agent: synthetic world 0" in r.stdout and "stopped after 5 ticks; 1 episode(s)" in r.stdout
    assert list(tmp_path.glob("*/ep_00000.mcap"))
