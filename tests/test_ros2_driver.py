"""`cropnav agent --driver ros2 --robot-config FILE` (issue 16 item 2): the agent drives a
robot whose own stack speaks ROS 2 on rmw_zenoh.

The robot is tests/ros2_robot.py: the synthetic driver wrapped as a ROS 2 robot that
speaks through tests/ros2_peer.py (written from rmw_zenoh's sources, not cropnav's
encoder), through a loopback Zenoh router standing in for rmw_zenohd. End to end, with
the real `cropnav agent` process: teleop, the deadman, the e-stop and a short navigate
run (bicycle planner), the commands read where the robot reads them (its command topic),
its camera, IMU and odometry recorded. In process: the driver's readings against what
the robot published (camera model from CameraInfo and tf_static or the config's
transforms, images and depth, frames of the IMU), Twist commands, the config's errors.
"""

from __future__ import annotations

import math
import re
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import ros2_peer
import yaml
from ros2_peer import RosEndpoint, cropnav_store
from wire_helpers import free_endpoint, wait_for

from cropnav.planner.geometry import mount_transform
from cropnav.robot_agent.agent import Agent, AgentConfig
from cropnav.robot_agent.driver import CameraFrame, Command, ImuSample, VioPose
from cropnav.robot_agent.ros2.bridge import twist_to_command
from cropnav.robot_agent.ros2.config import RobotConfigError, load_robot_config, parse_robot_config
from cropnav.robot_agent.ros2.driver import RobotCannotReset, Ros2Driver, command_to_twist, decode_image, odom_in_base
from cropnav.robot_agent.synthetic_driver import ground_depth, synthetic_camera

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "docs" / "robot_config.example.yaml"
ACKERMANN = "ackermann_msgs/msg/AckermannDriveStamped"

# the fixture robot's topics (tests/ros2_robot.py), as a robot config names them
ROBOT = {
    "name": "rover",
    "camera": {
        "color": {"topic": "/rover/camera/color/image_raw/compressed", "type": "sensor_msgs/msg/CompressedImage"},
        "depth": "/rover/camera/depth/image_rect_raw",
        "info": "/rover/camera/color/camera_info",
    },
    "imu": "/rover/imu/data",
    "odom": "/rover/odom",
    "command": {"topic": "/rover/cmd_ackermann", "type": ACKERMANN},
    "limits": {"max_speed": 2.0, "min_speed": -1.0, "max_steering": 0.45, "max_accel": 2.0, "max_steering_rate": 2.0},
}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _World:
    """A loopback router (rmw_zenohd's stand-in) and the fixture robot process."""

    def __init__(self, *robot_args: str):
        self.port = _free_port()
        self.router = ros2_peer.router(self.port)
        self.robot = subprocess.Popen(
            [sys.executable, str(ROOT / "tests" / "ros2_robot.py"), "--port", str(self.port), *robot_args],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert self.robot.stdout.readline().strip() == "ready"
        self.connect = f"tcp/127.0.0.1:{self.port}"

    def close(self) -> None:
        self.robot.terminate()
        try:
            assert self.robot.wait(timeout=20) == 0
        finally:
            self.router.close()


# --- the config ---------------------------------------------------------------------------


def test_the_example_config_loads_and_places_the_camera_as_the_mount_says():
    cfg = load_robot_config(EXAMPLE)
    assert cfg.color.type == "sensor_msgs/msg/CompressedImage" and cfg.depth.type == "sensor_msgs/msg/Image"
    assert cfg.command.type == ACKERMANN and cfg.limits.max_speed == 1.5 and cfg.limits.min_speed == -0.5
    (mount,) = cfg.static_transforms
    assert (mount.parent, mount.child) == ("base_link", "camera_color_optical_frame")
    np.testing.assert_allclose(mount.matrix, mount_transform(xyz=(0.2, 0.0, 0.45), rpy=(0.0, 0.2, 0.0)), atol=1e-12)


@pytest.mark.parametrize(
    ("change", "says"),
    [
        (lambda c: c["camera"].pop("info"), "camera.info: missing"),
        (lambda c: c.pop("limits"), "limits: missing"),
        (lambda c: c["command"].update(type="std_msgs/msg/String"), "command.type: unknown type 'std_msgs/msg/String'"),
        (lambda c: c["camera"]["color"].update(type="sensor_msgs/Imu"), "camera.color.type: unknown type"),
        (lambda c: c.update(odometry="/odom"), "odometry: unknown key"),
        (lambda c: c["limits"].update(max_speed=-1), "limits.max_speed: must be positive"),
        (lambda c: c["limits"].update(max_steering="wide"), "limits.max_steering: expected a finite number"),
        (lambda c: c.update(static_transforms=[{"parent": "base_link", "xyz": [0, 0]}]), "static_transforms[0].child"),
        (lambda c: c.update(stamps="robot"), "stamps: expected header or arrival"),
    ],
)
def test_a_bad_config_is_one_line_naming_the_file_and_the_key(tmp_path, change, says):
    config = yaml.safe_load(yaml.safe_dump(ROBOT))
    change(config)
    path = tmp_path / "robot.yaml"
    path.write_text(yaml.safe_dump(config))
    with pytest.raises(RobotConfigError) as err:
        load_robot_config(path)
    message = str(err.value)
    assert message.startswith(f"robot config {path}: ") and says in message and "\n" not in message


def test_a_file_that_is_no_yaml_or_no_mapping_is_one_line(tmp_path):
    (tmp_path / "a.yaml").write_text("camera: [unclosed\n")
    (tmp_path / "b.yaml").write_text("- just\n- a list\n")
    for name, says in (("a.yaml", "not YAML (line"), ("b.yaml", "expected a mapping"), ("none.yaml", "cannot read")):
        with pytest.raises(RobotConfigError, match=r"robot config .*" + says.replace("(", r"\(")):
            load_robot_config(tmp_path / name)


def test_cropnav_agent_refuses_a_bad_robot_config_and_a_lone_driver_in_one_line(tmp_path, capsys):
    from cropnav.robot_agent import agent_main

    bad = tmp_path / "robot.yaml"
    bad.write_text(yaml.safe_dump({k: v for k, v in ROBOT.items() if k != "imu"}))
    out = subprocess.run(
        [sys.executable, "-m", "cropnav.robot_agent.agent_main", "--driver", "ros2", "--robot-config", str(bad)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2 and out.stderr.strip() == f"cropnav agent: error: robot config {bad}: imu: missing"
    for args, says in (
        (["--driver", "ros2"], "--driver ros2 and --robot-config FILE go together"),
        (["--robot-config", str(EXAMPLE)], "--driver ros2 and --robot-config FILE go together"),
        (["--driver", "ros2", "--robot-config", str(EXAMPLE), "--lockstep"], "cannot be reset"),
        (["--driver", "ros2", "--robot-config", str(EXAMPLE), "--mode", "collect"], "cannot be reset"),
    ):
        assert agent_main.main(args) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and says in lines[0], lines


# --- conversions ------------------------------------------------------------------------


def test_twist_commands_are_the_bicycle_model_the_agent_reads_twist_teleop_with():
    for speed, steering in ((1.0, 0.3), (0.5, -0.2), (-0.8, 0.1), (1.7, 0.0)):
        linear_x, angular_z = command_to_twist(Command(speed=speed, steering=steering), wheelbase=0.6)
        assert linear_x == speed and angular_z == pytest.approx(speed * math.tan(steering) / 0.6)
        assert twist_to_command(linear_x, angular_z, wheelbase=0.6) == pytest.approx((speed, steering))
    assert command_to_twist(Command(speed=0.0, steering=0.4), wheelbase=0.5) == (0.0, 0.0)  # at rest, no yaw


def test_images_decode_in_each_encoding_with_padded_rows():
    T = cropnav_store().types
    rgb = np.random.default_rng(0).integers(0, 255, (5, 7, 3), dtype=np.uint8)

    def image(pixels, encoding, pad=3):
        h, w = pixels.shape[:2]
        rows = np.zeros((h, pixels[0].size + pad), np.uint8)
        rows[:, : pixels[0].size] = pixels.reshape(h, -1)
        return T["sensor_msgs/msg/Image"](
            header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id=""),
            height=h,
            width=w,
            encoding=encoding,
            is_bigendian=0,
            step=rows.shape[1],
            data=rows.reshape(-1),
        )

    np.testing.assert_array_equal(decode_image(image(rgb, "rgb8")), rgb)
    np.testing.assert_array_equal(decode_image(image(rgb[..., ::-1], "bgr8")), rgb)
    rgba = np.concatenate([rgb, np.full((5, 7, 1), 9, np.uint8)], axis=2)
    np.testing.assert_array_equal(decode_image(image(rgba, "rgba8")), rgb)
    np.testing.assert_array_equal(decode_image(image(rgba[..., [2, 1, 0, 3]], "bgra8")), rgb)
    np.testing.assert_array_equal(decode_image(image(rgb[..., :1], "mono8")), np.repeat(rgb[..., :1], 3, axis=2))
    with pytest.raises(ValueError, match="unsupported colour encoding 'yuv422'"):
        decode_image(image(rgb, "yuv422"))


def test_odometry_of_a_child_frame_becomes_base_links():
    """base_footprint 0.2 m behind and 0.1 m below base_link, the robot turning on the spot
    about base_link at 1 rad/s, heading 90 degrees: base_link stands still."""
    T_base_child = np.eye(4)
    T_base_child[:3, 3] = [-0.2, 0.0, -0.1]
    T_odom_base = np.eye(4)
    T_odom_base[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    T_odom_base[:3, 3] = [3.0, 1.0, 0.1]
    w = np.array([0.0, 0.0, 1.0])
    v_child = np.cross(w, T_base_child[:3, 3])  # the child circles base_link's origin
    T, v, w_base = odom_in_base(T_odom_base @ T_base_child, v_child, w, T_base_child=T_base_child)
    np.testing.assert_allclose(T, T_odom_base, atol=1e-12)
    np.testing.assert_allclose(v, 0.0, atol=1e-12)
    np.testing.assert_allclose(w_base, w)
    # driving straight at 1 m/s: every point of the robot moves alike
    _, v, _ = odom_in_base(T_odom_base @ T_base_child, np.array([1.0, 0, 0]), np.zeros(3), T_base_child=T_base_child)
    np.testing.assert_allclose(v, [1.0, 0, 0])


# --- the driver against the robot, in process -----------------------------------------------


def test_the_driver_reads_a_twist_robot_with_raw_images_and_no_tf_static(tmp_path):
    """bgr8 images, 32FC1 depth, Twist commands; no /tf_static: the config places the camera
    (a body-frame mount, optical: true) and the IMU (turned half round)."""
    world = _World("--command", "twist", "--color", "bgr8", "--depth", "32FC1", "--no-tf-static")
    config = yaml.safe_load(yaml.safe_dump(ROBOT))
    config["camera"]["color"] = {"topic": "/rover/camera/color/image_raw", "type": "sensor_msgs/Image"}
    config["command"] = {"topic": "/rover/cmd_vel", "type": "geometry_msgs/msg/Twist"}
    config["tf_static"] = None
    config["static_transforms"] = [
        {"parent": "base_link", "child": "camera_color_optical_frame", "xyz": [0.2, 0, 0.45], "rpy": [0, 0.2, 0]}
        | {"optical": True},
        {"parent": "base_link", "child": "imu_link", "xyz": [-0.1, 0, 0.1], "quaternion": [0, 0, 1, 0]},
    ]
    driver = None
    try:
        driver = Ros2Driver(parse_robot_config(config), connect=[world.connect])
        expected = synthetic_camera()
        cam = driver.camera
        assert (cam.width, cam.height, cam.frame_id) == (336, 188, "camera_color_optical_frame")
        np.testing.assert_allclose(
            [cam.fx, cam.fy, cam.cx, cam.cy], [expected.fx, expected.fy, expected.cx, expected.cy]
        )
        np.testing.assert_allclose(cam.T_base_camera, expected.T_base_camera, atol=1e-9)
        with pytest.raises(RobotCannotReset, match="a real robot cannot be reset"):
            driver.reset(seed=3)
        assert driver.termination() is None
        # the agent answers a reset with the driver's reason, and refuses collect (it resets each episode)
        agent = Agent(driver, config=AgentConfig(record_dir=tmp_path))
        reply = agent.reset_world(3)
        assert not reply.ok and "a real robot cannot be reset" in reply.message
        reply = agent.set_mode("collect")
        assert not reply.ok and "cannot collect: collect resets the robot" in reply.message
        assert agent.mode.value == "idle"

        readings = []
        start = time.monotonic()
        for _ in range(30):
            driver.send(Command(speed=1.0, steering=0.3))  # a left turn
            readings += driver.advance(0.1)
        assert time.monotonic() - start >= 2.9  # real time: advance paces to the wall clock
        frames = [r for r in readings if isinstance(r, CameraFrame)]
        imu = [r for r in readings if isinstance(r, ImuSample)]
        poses = [r for r in readings if isinstance(r, VioPose)]
        assert len(frames) >= 15 and len(imu) >= 150 and len(poses) >= 45, (len(frames), len(imu), len(poses))
        assert set(driver.dropped) <= {"color_unpaired"} and driver.dropped["color_unpaired"] <= 1, driver.dropped
        stamps = [r.stamp for r in readings]
        assert stamps == sorted(stamps) and abs(stamps[-1] - driver.time) < 0.5  # the robot's header stamps
        depth, _ = ground_depth(expected)
        np.testing.assert_allclose(frames[-1].depth, depth, rtol=1e-6)  # 32FC1, paired with its colour image
        assert frames[-1].rgb.shape == (188, 336, 3) and frames[-1].rgb.dtype == np.uint8
        sky, straw = frames[-1].rgb[5, 100], frames[-1].rgb[180, 168]  # blue sky up, straw below: RGB, not BGR
        assert sky[2] > sky[0] and straw[0] > straw[2]
        # turning left at 1 m/s: the robot's yaw rate and centripetal acceleration, back in base_link
        turning = [s for s in imu if s.stamp > poses[0].stamp + 1.0]
        assert np.mean([s.angular_velocity[2] for s in turning]) == pytest.approx(math.tan(0.3) / 0.5, rel=0.1)
        assert np.mean([s.linear_acceleration[1] for s in turning]) > 0.4
        assert poses[-1].position[1] > 0.2 and poses[-1].linear_velocity[0] == pytest.approx(1.0, abs=0.05)
        driver.send(Command(speed=0.0, steering=0.0))
        driver.advance(0.5)
        still = driver.advance(0.3)
        assert all(abs(p.linear_velocity[0]) < 1e-9 for p in still if isinstance(p, VioPose))
    finally:
        if driver is not None:
            driver.close()
        world.close()


def test_a_robot_clock_out_of_sync_falls_back_to_arrival_times(caplog):
    world = _World("--clock-offset", "-5", "--seconds", "30")
    driver = None
    try:
        driver = Ros2Driver(parse_robot_config(ROBOT), connect=[world.connect])
        readings = []
        for _ in range(10):
            readings += driver.advance(0.1)
        now = driver.time
        stamps = [r.stamp for r in readings]
        assert stamps == sorted(stamps) and all(now - 1.5 < t <= now + 0.01 for t in stamps), (stamps[0], now)
        # still paired, by the camera's own stamps (arrival times of colour and depth differ under load)
        assert sum(isinstance(r, CameraFrame) for r in readings) >= 7 and set(driver.dropped) <= {"color_unpaired"}
        assert driver.dropped["color_unpaired"] <= 1, driver.dropped  # a depth image lost on a loaded machine
        assert re.search(r"header stamp -5\.\d s from this machine's clock: arrival times from now on", caplog.text)
    finally:
        if driver is not None:
            driver.close()
        world.close()


def test_the_driver_says_which_topic_never_came():
    world = _World("--seconds", "30")
    config = yaml.safe_load(yaml.safe_dump(ROBOT))
    config["camera"]["info"] = "/rover/camera/colour/camera_info"
    config["startup_timeout"] = 1.0
    try:
        with pytest.raises(TimeoutError, match=r"no sensor_msgs/msg/CameraInfo on /rover/camera/colour/camera_info"):
            Ros2Driver(parse_robot_config(config), connect=[world.connect])
        config["camera"]["info"] = ROBOT["camera"]["info"]
        config["tf_static"] = None  # and no transform in the config: the camera cannot be placed
        with pytest.raises(TimeoutError, match="no static transform from base_link to the camera frame"):
            Ros2Driver(parse_robot_config(config), connect=[world.connect])
    finally:
        world.close()


# --- the agent drives the robot, end to end -----------------------------------------------


def test_cropnav_agent_drives_a_ros2_robot_teleop_deadman_estop_and_navigate(tmp_path):
    from cropnav.robot_agent.wire import (
        SERVICES,
        TOPICS,
        Bus,
        LogReader,
        goal_request,
        recording_request,
        set_mode_request,
        teleop_message,
    )

    world = _World("--seconds", "240")
    config = tmp_path / "robot.yaml"
    config.write_text(yaml.safe_dump(ROBOT))
    endpoint = free_endpoint()
    cmd = [sys.executable, "-m", "cropnav.robot_agent.agent_main", "--driver", "ros2", "--robot-config", str(config)]
    cmd += ["--ros2-connect", world.connect, "--listen", endpoint, "--record-dir", str(tmp_path / "rec")]
    cmd += ["--model", "bicycle", "--samples", "256", "--threads", "1", "--log-level", "WARNING", "--seconds", "200"]
    agent = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, text=True)
    # what the robot is told (its own command topic) and where it is (its own odometry)
    session = ros2_peer.peer(world.port)
    watcher = RosEndpoint(session, node="watcher")
    store = cropnav_store()
    commands: list[tuple[float, float]] = []
    pose = [0.0, 0.0]
    watcher.subscribe(
        "/rover/cmd_ackermann",
        ACKERMANN,
        lambda cdr, _a, _k: commands.append((time.monotonic(), store.deserialize_cdr(cdr, ACKERMANN).drive.speed)),
    )

    def on_odom(cdr, _a, _k):
        p = store.deserialize_cdr(cdr, "nav_msgs/msg/Odometry").pose.pose.position
        pose[:] = [p.x, p.y]

    watcher.subscribe("/rover/odom", "nav_msgs/msg/Odometry", on_odom)
    bus = Bus(connect=[endpoint])
    status = []
    bus.subscribe(TOPICS.STATUS, lambda s: status.append(s))
    teleop = bus.publisher(TOPICS.CMD_TELEOP)
    driving = threading.Event()

    def joystick():
        seq = 0
        while not stop.is_set():
            if not driving.wait(0.5):
                continue
            seq += 1
            teleop.put(teleop_message(seq=seq, client="op", speed=1.0, steering=0.0, t=time.time()))
            time.sleep(0.05)

    stop = threading.Event()
    sender = threading.Thread(target=joystick, daemon=True)
    try:
        assert wait_for(lambda: status, 90), "no status from the agent"
        assert status[-1].mode == "idle" and wait_for(lambda: commands, 10)  # it commands the robot: a stop
        assert commands[-1][1] == 0.0
        assert wait_for(lambda: status[-1].camera_hz > 5 and status[-1].imu_hz > 50, 10), status[-1]

        # teleop: the robot is told to drive, and drives
        assert bus.request(SERVICES.SET_MODE, set_mode_request("teleop", client="op"), timeout=10).ok
        assert bus.request(SERVICES.RECORDING, recording_request(True, label="ros2"), timeout=10).ok
        x0 = pose[0]
        driving.set()
        sender.start()
        assert wait_for(lambda: commands[-1][1] > 0.5 and pose[0] > x0 + 0.5, 15), (commands[-1], pose)

        # the deadman: the joystick stops, the robot is told to stop within 0.5 s
        driving.clear()
        stopped = time.monotonic()
        assert wait_for(lambda: commands[-1][1] == 0.0, 3, 0.01)
        first_zero = next(t for t, v in commands if t > stopped and v == 0.0)
        assert first_zero - stopped <= 0.5 + 0.1, f"stopped {first_zero - stopped:.2f} s after teleop stopped"
        print(f"deadman: the robot told to stop {first_zero - stopped:.3f} s after the last teleop command")
        assert wait_for(lambda: "deadman" in status[-1].faults, 2)

        # the e-stop: stops it while the joystick goes on, and it stays stopped
        driving.set()
        assert wait_for(lambda: commands[-1][1] > 0.5, 10)
        called = time.monotonic()
        assert bus.request(SERVICES.ESTOP, bus_empty(), timeout=10).ok
        assert wait_for(lambda: commands[-1][1] == 0.0, 1, 0.01)
        first_zero = next(t for t, v in commands if t > called and v == 0.0)
        assert first_zero - called <= 0.3
        print(f"e-stop: the robot told to stop {first_zero - called:.3f} s after the request")
        time.sleep(0.6)
        assert all(v == 0.0 for t, v in commands if t > called + 0.2) and status[-1].mode == "estop"
        driving.clear()
        assert bus.request(SERVICES.RELEASE, bus_empty(), timeout=10).ok

        # navigate: the bicycle planner to a goal 4 m ahead of the robot
        goal = (pose[0] + 4.0, pose[1] + 0.3)
        assert bus.request(SERVICES.GOAL, goal_request(*goal), timeout=10).ok
        assert bus.request(SERVICES.SET_MODE, set_mode_request("navigate"), timeout=10).ok
        assert wait_for(lambda: status[-1].mode == "navigate", 5)
        began = time.monotonic()
        assert wait_for(lambda: status[-1].mode == "idle", 60), status[-1]
        assert not any(f.startswith("navigate_failed") for f in status[-1].faults), status[-1].faults
        assert math.dist(pose, goal) < 1.0 + 0.3, (pose, goal)  # arrival radius 1 m, plus the stop
        print(f"navigate: arrived in {time.monotonic() - began:.1f} s, {math.dist(pose, goal):.2f} m from the goal")
        assert wait_for(lambda: commands[-1][1] == 0.0, 2)
        assert bus.request(SERVICES.RECORDING, recording_request(False), timeout=10).ok
    finally:
        stop.set()
        driving.set()
        if sender.is_alive():
            sender.join(timeout=5)  # before the bus it publishes on closes
        bus.close()
        watcher.close()
        session.close()
        agent.terminate()
        try:
            out, _ = agent.communicate(timeout=30)
        finally:
            world.close()
    assert agent.returncode == 0
    assert "cropnav agent: rover world 0" in out  # the driver's name, from the config
    (log,) = sorted((tmp_path / "rec").glob("*/*.mcap"))
    reader = LogReader(log)
    n = {topic.removeprefix("/raicart/"): len(index) for topic, index in reader.index.items()}
    assert reader.metadata.driver == "rover"
    seconds = reader.duration
    assert seconds > 3.0 and n["plan"] >= 2, (seconds, n)
    # the robot's rates (camera 10 Hz, IMU 100 Hz, odometry 30 Hz), all recorded
    assert min(n["camera/color/compressed"], n["camera/depth/image"]) >= 0.8 * 10 * seconds, (seconds, n)
    assert n["imu"] >= 0.8 * 100 * seconds and n["odom"] >= 0.8 * 30 * seconds, (seconds, n)


def bus_empty():
    from cropnav.robot_agent.wire import empty_request

    return empty_request()
