"""A "ROS 2 robot" for the tests: the synthetic driver wrapped as a robot whose own
stack speaks ROS 2 on rmw_zenoh, through tests/ros2_peer.py (written from
rmw_zenoh's sources), not through cropnav's own encoder (robot_agent/ros2).

It publishes what a real robot's drivers would, with wall-clock header stamps:

- ``<ns>/camera/color/image_raw/compressed`` (CompressedImage JPEG) or
  ``<ns>/camera/color/image_raw`` (Image rgb8 or bgr8, rows padded to a
  multiple of 64 bytes as some drivers do);
- ``<ns>/camera/depth/image_rect_raw`` (Image 16UC1 mm or 32FC1 m) and
  ``<ns>/camera/color/camera_info``, in ``camera_color_optical_frame``;
- ``<ns>/imu/data`` in ``imu_link``, mounted turned half round (x backwards),
  so a driver that ignores the frame reads the acceleration backwards;
- ``<ns>/odom`` (odom -> base_link);
- ``/tf_static`` (latched): base_link -> camera_link -> camera_color_optical_frame
  and base_link -> imu_link, unless ``--no-tf-static``;

and drives on ``<ns>/cmd_ackermann`` (AckermannDriveStamped) or ``<ns>/cmd_vel``
(Twist: steering = atan(wheelbase * angular.z / linear.x), none at rest).

    python tests/ros2_robot.py --port PORT [--command twist] [--color bgr8]

Prints ``ready`` once its publishers are declared; exits after ``--seconds``
or on SIGTERM/SIGINT.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
import time

import cv2
import numpy as np
from ros2_peer import JAZZY, RosEndpoint, cropnav_store, peer

from cropnav.robot_agent.driver import CameraFrame, Command, ImuSample, VioPose
from cropnav.robot_agent.synthetic_driver import WHEELBASE, SyntheticDriver

CAMERA_FRAME = "camera_color_optical_frame"
IMU_FRAME = "imu_link"
# the synthetic camera's mount: 0.2 m ahead, 0.45 m up, pitched 0.2 rad down
CAMERA_XYZ, CAMERA_PITCH = (0.2, 0.0, 0.45), 0.2
IMU_XYZ = (-0.1, 0.0, 0.1)


def _q(x, y, z, w):
    return JAZZY.types["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w)


def _v(x, y, z):
    return JAZZY.types["geometry_msgs/msg/Vector3"](x=float(x), y=float(y), z=float(z))


def _header(t: float, frame: str):
    T = JAZZY.types
    sec = int(t)
    return T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=int((t - sec) * 1e9)), frame_id=frame
    )


def _static(parent: str, child: str, xyz, quat):
    T = JAZZY.types
    return T["geometry_msgs/msg/TransformStamped"](
        header=_header(time.time(), parent),
        child_frame_id=child,
        transform=T["geometry_msgs/msg/Transform"](translation=_v(*xyz), rotation=_q(*quat)),
    )


def tf_static_message():
    """tf2's static broadcaster's message: the camera as a chain through camera_link, the IMU."""
    pitch = (0.0, math.sin(CAMERA_PITCH / 2), 0.0, math.cos(CAMERA_PITCH / 2))
    optical = (-0.5, 0.5, -0.5, 0.5)  # REP 103: camera_link (x forward) -> optical (z forward, x right)
    yaw_pi = (0.0, 0.0, 1.0, 0.0)
    return JAZZY.types["tf2_msgs/msg/TFMessage"](
        transforms=[
            _static("base_link", "camera_link", CAMERA_XYZ, pitch),
            _static("camera_link", CAMERA_FRAME, (0.0, 0.0, 0.0), optical),
            _static("base_link", IMU_FRAME, IMU_XYZ, yaw_pi),
        ]
    )


class Robot:
    def __init__(self, ros: RosEndpoint, *, ns: str, command: str, color: str, depth: str, tf_static: bool):
        self.driver = SyntheticDriver(realtime=True, render=True)
        self.camera = self.driver.camera
        self.store = cropnav_store()
        self.color, self.depth = color, depth
        self.epoch = 0.0  # the synthetic clock's 0 on the wall clock (set as it starts)
        self.received: list[tuple[float, float, float]] = []  # (wall time, speed, steering)
        self.lock = threading.Lock()
        if color == "compressed":
            self.pub_color = ros.publisher(f"{ns}/camera/color/image_raw/compressed", "sensor_msgs/msg/CompressedImage")
        else:
            self.pub_color = ros.publisher(f"{ns}/camera/color/image_raw", "sensor_msgs/msg/Image")
        self.pub_depth = ros.publisher(f"{ns}/camera/depth/image_rect_raw", "sensor_msgs/msg/Image")
        self.pub_info = ros.publisher(f"{ns}/camera/color/camera_info", "sensor_msgs/msg/CameraInfo")
        self.pub_imu = ros.publisher(f"{ns}/imu/data", "sensor_msgs/msg/Imu")
        self.pub_odom = ros.publisher(f"{ns}/odom", "nav_msgs/msg/Odometry")
        if tf_static:
            ros.latched_publisher("/tf_static", "tf2_msgs/msg/TFMessage")(self._cdr(tf_static_message()))
        if command == "ackermann":
            typename = "ackermann_msgs/msg/AckermannDriveStamped"
            ros.subscribe(f"{ns}/cmd_ackermann", typename, lambda cdr, _a, _k: self._on_ackermann(cdr, typename))
        else:
            ros.subscribe(f"{ns}/cmd_vel", "geometry_msgs/msg/Twist", lambda cdr, _a, _k: self._on_twist(cdr))

    def _cdr(self, message) -> bytes:
        return bytes(self.store.serialize_cdr(message, message.__msgtype__))

    def _drive(self, speed: float, steering: float) -> None:
        with self.lock:
            self.received.append((time.time(), speed, steering))
        self.driver.send(Command(speed=speed, steering=steering))

    def _on_ackermann(self, cdr: bytes, typename: str) -> None:
        m = self.store.deserialize_cdr(cdr, typename)
        self._drive(float(m.drive.speed), float(m.drive.steering_angle))

    def _on_twist(self, cdr: bytes) -> None:
        m = self.store.deserialize_cdr(cdr, "geometry_msgs/msg/Twist")
        v = float(m.linear.x)
        steering = math.atan(WHEELBASE * float(m.angular.z) / v) if abs(v) > 1e-6 else 0.0
        self._drive(v, steering)

    def step(self, seconds: float) -> None:
        for r in self.driver.advance(seconds):
            t = r.stamp + self.epoch
            if isinstance(r, CameraFrame):
                self._frame(r, t)
            elif isinstance(r, ImuSample):
                self._imu(r, t)
            elif isinstance(r, VioPose):
                self._odom(r, t)

    def _frame(self, frame: CameraFrame, t: float) -> None:
        T = JAZZY.types
        cam = self.camera
        head = _header(t, CAMERA_FRAME)
        if self.color == "compressed":
            ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
            assert ok
            msg = T["sensor_msgs/msg/CompressedImage"](header=head, format="jpeg", data=np.frombuffer(jpeg, np.uint8))
        else:
            pixels = frame.rgb if self.color == "rgb8" else cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR)
            step = -(-cam.width * 3 // 64) * 64  # rows padded, as some camera drivers align them
            rows = np.zeros((cam.height, step), np.uint8)
            rows[:, : cam.width * 3] = pixels.reshape(cam.height, -1)
            msg = T["sensor_msgs/msg/Image"](
                header=head,
                height=cam.height,
                width=cam.width,
                encoding=self.color,
                is_bigendian=0,
                step=step,
                data=rows.reshape(-1),
            )
        self.pub_color(self._cdr(msg))
        if self.depth != "none":
            if self.depth == "16UC1":
                data = np.round(frame.depth * 1000).astype("<u2").reshape(-1).view(np.uint8)
                step = cam.width * 2
            else:
                data = frame.depth.astype("<f4").reshape(-1).view(np.uint8)
                step = cam.width * 4
            depth = T["sensor_msgs/msg/Image"](
                header=head,
                height=cam.height,
                width=cam.width,
                encoding=self.depth,
                is_bigendian=0,
                step=step,
                data=data,
            )
            self.pub_depth(self._cdr(depth))
        K = np.array([cam.fx, 0, cam.cx, 0, cam.fy, cam.cy, 0, 0, 1], np.float64)
        P = np.array([cam.fx, 0, cam.cx, 0, 0, cam.fy, cam.cy, 0, 0, 0, 1, 0], np.float64)
        info = T["sensor_msgs/msg/CameraInfo"](
            header=head,
            height=cam.height,
            width=cam.width,
            distortion_model="plumb_bob",
            d=np.zeros(5),
            k=K,
            r=np.eye(3).reshape(-1),
            p=P,
            binning_x=0,
            binning_y=0,
            roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
        )
        self.pub_info(self._cdr(info))

    def _imu(self, s: ImuSample, t: float) -> None:
        # in imu_link, turned half round about z: x and y change sign
        a, w = s.linear_acceleration, s.angular_velocity
        msg = JAZZY.types["sensor_msgs/msg/Imu"](
            header=_header(t, IMU_FRAME),
            orientation=_q(0.0, 0.0, 0.0, 1.0),
            orientation_covariance=np.array([-1.0] + [0.0] * 8),
            angular_velocity=_v(-w[0], -w[1], w[2]),
            angular_velocity_covariance=np.zeros(9),
            linear_acceleration=_v(-a[0], -a[1], a[2]),
            linear_acceleration_covariance=np.zeros(9),
        )
        self.pub_imu(self._cdr(msg))

    def _odom(self, p: VioPose, t: float) -> None:
        T = JAZZY.types
        pose = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=p.position[0], y=p.position[1], z=p.position[2]),
            orientation=_q(*(float(x) for x in p.orientation)),
        )
        msg = T["nav_msgs/msg/Odometry"](
            header=_header(t, "odom"),
            child_frame_id="base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](linear=_v(*p.linear_velocity), angular=_v(*p.angular_velocity)),
                covariance=np.zeros(36),
            ),
        )
        self.pub_odom(self._cdr(msg))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--port", type=int, required=True, help="the router's (rmw_zenohd's stand-in) port on 127.0.0.1")
    p.add_argument("--namespace", default="/rover")
    p.add_argument("--command", choices=("ackermann", "twist"), default="ackermann")
    p.add_argument("--color", choices=("compressed", "rgb8", "bgr8"), default="compressed")
    p.add_argument("--depth", choices=("16UC1", "32FC1", "none"), default="16UC1")
    p.add_argument("--no-tf-static", action="store_true")
    p.add_argument("--seconds", type=float, default=120.0)
    p.add_argument("--clock-offset", type=float, default=0.0, help="s: the robot's clock this far off (no sync)")
    args = p.parse_args(argv)
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    session = peer(args.port)
    ros = RosEndpoint(session, node="synthetic_robot", namespace=args.namespace)
    try:
        robot = Robot(
            ros,
            ns=args.namespace.rstrip("/"),
            command=args.command,
            color=args.color,
            depth=args.depth,
            tf_static=not args.no_tf_static,
        )
        robot.epoch = time.time() - robot.driver.time + args.clock_offset  # its clock starts now
        print("ready", flush=True)
        end = time.monotonic() + args.seconds
        while not stop.is_set() and time.monotonic() < end:
            robot.step(0.02)
    finally:
        ros.close()
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
