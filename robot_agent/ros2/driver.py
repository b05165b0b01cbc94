"""A robot whose own stack speaks ROS 2, behind the :class:`~robot_agent.driver.Driver`
interface (``cropnav agent --driver ros2 --robot-config FILE``).

The driver is a ROS 2 node on rmw_zenoh (:class:`~.node.Ros2Node`, node
``cropnav_driver``) that subscribes to the robot's topics named in the robot
config (:mod:`.config`) and publishes its commands; the agent's loop, safety,
planner and recording run on it unchanged.

Readings:

- colour: ``sensor_msgs/Image`` (rgb8, bgr8, rgba8, bgra8, mono8; rows padded
  to ``step`` are fine) or ``sensor_msgs/CompressedImage`` (JPEG or PNG);
  depth: ``sensor_msgs/Image`` 16UC1 (mm) or 32FC1 (m), registered to the
  colour camera (resized, nearest, when its size differs). A colour image and
  the depth image nearest in header stamp within ``camera.sync_slop`` make one
  :class:`CameraFrame` at the colour image's stamp; without a depth topic the
  depth is 0 (no return).
- the camera model: the first ``CameraInfo`` (``k``, or ``p`` for rectified
  images; distortion is not applied: use a rectified image) placed in
  base_link by the static transforms of the config and of ``/tf_static``
  (chains composed), waited for at start (``startup_timeout``).
- ``sensor_msgs/Imu`` and ``nav_msgs/Odometry``, turned into base_link by the
  static transforms when they are given in another frame (odometry of a
  ``base_footprint`` child is moved to base_link, its twist included).

Stamps: the messages' header stamps (``stamps: header``), on the driver's
clock (seconds since the driver started, on the wall clock), so the agent's
logs carry the robot's own stamps. A stamp more than ``MAX_SKEW`` from this
machine's clock (a robot without time sync, a zero stamp) is replaced by the
arrival time, with a warning; ``stamps: arrival`` always uses arrival times.

Commands: each :meth:`send` publishes one message on the command topic:
``ackermann_msgs/AckermannDriveStamped`` (speed, steering_angle) as is;
``geometry_msgs/Twist`` (or TwistStamped) by the kinematic bicycle,
``linear.x = speed``, ``angular.z = speed * tan(steering) / wheelbase``
(the inverse of the agent's own Twist teleop mapping; at rest no yaw rate).
The agent sends every tick (10 Hz), so a base controller's command timeout
stops the robot if the agent dies.

Real time: :meth:`advance` waits on the wall clock and returns what arrived
meanwhile. :meth:`termination` is always None: a real robot does not report
collisions or being stuck; its own stack's safety does (and the agent's
watchdog stops it when the camera or odometry goes stale). :meth:`reset`
refuses: a real robot cannot be put back at its start.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cropnav.planner.geometry import CameraModel, matrix_to_quat, quat_to_matrix

from ..driver import CameraFrame, Command, Driver, ImuSample, Reading, Termination, VioPose
from ..wire import decode_color, decode_depth
from . import types as ros2_types
from .config import (
    ACKERMANN,
    COMPRESSED_IMAGE,
    TWIST,
    TWIST_STAMPED,
    RobotConfig,
    StaticTransform,
    load_robot_config,
)
from .keys import LATCHED
from .node import ROUTER, Ros2Node

__all__ = [
    "DRIVER_NODE",
    "MAX_SKEW",
    "RobotCannotReset",
    "Ros2Driver",
    "command_to_twist",
    "decode_image",
    "odom_in_base",
]

log = logging.getLogger(__name__)

DRIVER_NODE = "cropnav_driver"
MAX_SKEW = 1.0  # s: a header stamp farther than this from the wall clock is not the robot's time of capture
CATCH_UP_S = 1.0  # s: an advance this late (a slow tick) starts the pace afresh instead of bursting
PENDING_S = 1.0  # s: a colour image still without its depth after this long is dropped
_QUEUE = {"color": 30, "depth": 30, "imu": 1000, "odom": 300}  # bounded: a stalled loop must not grow memory


class RobotCannotReset(RuntimeError):
    """A real robot cannot be put back at its start (world reset, collect episodes)."""


def command_to_twist(command: Command, *, wheelbase: float) -> tuple[float, float]:
    """``(linear.x, angular.z)`` for a command: the kinematic bicycle's yaw rate."""
    v = float(command.speed)
    return v, v * math.tan(float(command.steering)) / float(wheelbase)


def decode_image(message: Any) -> np.ndarray:
    """(H, W, 3) uint8 RGB from a sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8)."""
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1, "8uc3": 3}
    encoding = str(message.encoding).lower()
    if encoding not in channels:
        raise ValueError(f"unsupported colour encoding {message.encoding!r} (rgb8, bgr8, rgba8, bgra8, mono8)")
    h, w, c = int(message.height), int(message.width), channels[encoding]
    data = np.asarray(message.data, dtype=np.uint8)
    step = int(message.step) or w * c
    if step < w * c or data.size < h * step:
        raise ValueError(f"a {w}x{h} {encoding} image needs {h * w * c} bytes, got {data.size} (step {step})")
    pixels = data[: h * step].reshape(h, step)[:, : w * c].reshape(h, w, c)
    if encoding in ("bgr8", "8uc3"):
        return cv2.cvtColor(pixels, cv2.COLOR_BGR2RGB)
    if encoding == "bgra8":
        return cv2.cvtColor(pixels, cv2.COLOR_BGRA2RGB)
    if encoding == "rgba8":
        return np.ascontiguousarray(pixels[..., :3])
    if c == 1:
        return np.repeat(pixels, 3, axis=2)
    return np.ascontiguousarray(pixels)


def odom_in_base(
    T_odom_child: np.ndarray, v_child: np.ndarray, w_child: np.ndarray, *, T_base_child: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Odometry of a frame rigidly on the robot (``child``, placed in base_link by
    ``T_base_child``) as base_link's: its pose in odom, and its twist in base_link
    (REP 105: a twist is in the child frame; base_link's origin moves at v + w x r)."""
    T_child_base = np.linalg.inv(T_base_child)
    r = T_child_base[:3, 3]  # base_link's origin in the child frame
    R = T_base_child[:3, :3]  # child -> base_link
    return T_odom_child @ T_child_base, R @ (v_child + np.cross(w_child, r)), R @ w_child


def _transform_matrix(tr: Any) -> np.ndarray:
    T = np.eye(4)
    r = tr.rotation
    T[:3, :3] = quat_to_matrix(np.array([r.x, r.y, r.z, r.w], dtype=np.float64))
    T[:3, 3] = [tr.translation.x, tr.translation.y, tr.translation.z]
    return T


def _seconds(header: Any) -> float:
    return header.stamp.sec + header.stamp.nanosec * 1e-9


def _vec(v: Any) -> np.ndarray:
    return np.array([v.x, v.y, v.z], dtype=np.float64)


class _StaticTree:
    """The static transforms: the config's, then /tf_static's (which win: the robot knows itself)."""

    def __init__(self, transforms: Sequence[StaticTransform]):
        self._lock = threading.Lock()
        self._configured = {t.child: (t.parent, t.matrix) for t in transforms}
        self._published: dict[str, tuple[str, np.ndarray]] = {}

    def add_message(self, message: Any) -> None:
        with self._lock:
            for ts in message.transforms:
                self._published[ts.child_frame_id.lstrip("/")] = (
                    ts.header.frame_id.lstrip("/"),
                    _transform_matrix(ts.transform),
                )

    def lookup(self, base: str, frame: str) -> np.ndarray | None:
        """``frame`` in ``base`` (4x4), through the chain of parents; None when there is none."""
        with self._lock:
            parents = {**self._configured, **self._published}
        T = np.eye(4)
        f = frame.lstrip("/") or base
        for _ in range(32):
            if f == base:
                return T
            if f not in parents:
                return None
            parent, T_pf = parents[f]
            T = T_pf @ T
            f = parent
        return None


class Ros2Driver(Driver):
    """The robot of a :class:`RobotConfig`, over ROS 2 on rmw_zenoh (see the module's docstring).

    ``connect`` and ``domain`` override the config's (``--ros2-connect``, ``--ros-domain-id``).
    """

    def __init__(
        self,
        config: RobotConfig,
        *,
        connect: Sequence[str] | None = None,
        domain: int | None = None,
        node_name: str = DRIVER_NODE,
    ):
        self.config = cfg = config
        self.name = cfg.name
        # the agent refuses collect mode with this (each episode resets the robot)
        self.cannot_collect = "collect resets the robot between episodes: a real robot cannot be reset"
        self.limits = cfg.limits
        self.wheelbase = cfg.wheelbase
        self.connect = tuple(connect or cfg.connect or (ROUTER,))
        self.domain = int(domain if domain is not None else cfg.domain if cfg.domain is not None else 0)
        self._epoch = time.time()  # driver time 0, on the wall clock
        self._lock = threading.Lock()
        self._queue: dict[str, collections.deque[tuple[float, bytes]]] = {
            kind: collections.deque(maxlen=n) for kind, n in _QUEUE.items()
        }
        self._tree = _StaticTree(cfg.static_transforms)
        self._info: Any = None
        self._info_event = threading.Event()
        # decoded, waiting for their pair: (camera's header stamp, reading stamp, image)
        self._colors: list[tuple[float, float, np.ndarray]] = []
        self._depths: list[tuple[float, float, np.ndarray]] = []
        self._due: float | None = None
        self._header_stamps = cfg.stamps == "header"
        self._warned: set[str] = set()
        self.dropped: collections.Counter[str] = collections.Counter()  # readings dropped, by why
        self.sent = 0
        self.node = Ros2Node(node_name, namespace=cfg.namespace, domain=self.domain, connect=self.connect)
        try:
            self._command = self.node.publisher(cfg.command.topic, cfg.command.type)
            for kind, spec in (("color", cfg.color), ("depth", cfg.depth), ("imu", cfg.imu), ("odom", cfg.odom)):
                if spec is not None:
                    self.node.subscribe(spec.topic, spec.type, self._enqueue(kind))
            self.node.subscribe(cfg.camera_info.topic, cfg.camera_info.type, self._on_camera_info)
            if cfg.tf_static is not None:
                # latched: tf2's static broadcaster is transient local, depth 1; late joiners query its cache
                self.node.subscribe(cfg.tf_static.topic, cfg.tf_static.type, self._on_tf_static, qos=LATCHED)
            self.camera = self._wait_for_camera(cfg.startup_timeout)
            with self._lock:  # what came while the subscriptions were being declared may lack its pair
                for q in self._queue.values():
                    q.clear()
        except Exception:
            self.node.close()
            raise
        log.info(
            "ROS 2 robot %s: camera %dx%d (%s), command %s on %s, domain %d via %s",
            self.name,
            self.camera.width,
            self.camera.height,
            self.camera.frame_id,
            cfg.command.type,
            self.node.resolve(cfg.command.topic),
            self.domain,
            ", ".join(self.connect),
        )

    @classmethod
    def from_file(cls, path: str | Path, **kw: Any) -> Ros2Driver:
        return cls(load_robot_config(path), **kw)

    # --- subscriptions (Zenoh's threads) ------------------------------------------------

    def _enqueue(self, kind: str):
        queue = self._queue[kind]

        def on(cdr: bytes, _attachment: Any) -> None:
            with self._lock:
                queue.append((time.time(), cdr))

        return on

    def _on_camera_info(self, cdr: bytes, _attachment: Any) -> None:
        if self._info is None:
            self._info = ros2_types.deserialize(cdr, self.config.camera_info.type)
            self._info_event.set()

    def _on_tf_static(self, cdr: bytes, _attachment: Any) -> None:
        self._tree.add_message(ros2_types.deserialize(cdr, self.config.tf_static.type))  # type: ignore[union-attr]

    # --- start ------------------------------------------------------------------------

    def _camera_model(self, info: Any) -> CameraModel | None:
        frame = info.header.frame_id.lstrip("/")
        T = self._tree.lookup(self.config.base_frame, frame)
        if T is None:
            return None
        if self.config.intrinsics == "p":
            p = np.asarray(info.p, dtype=np.float64).reshape(-1)
            fx, fy, cx, cy = p[0], p[5], p[2], p[6]
        else:
            k = np.asarray(info.k, dtype=np.float64).reshape(-1)
            fx, fy, cx, cy = k[0], k[4], k[2], k[5]
        if not (fx > 0 and fy > 0 and int(info.width) > 0 and int(info.height) > 0):
            raise ValueError(
                f"{self.node.resolve(self.config.camera_info.topic)}: no usable intrinsics "
                f"(fx {fx}, fy {fy}, {info.width}x{info.height})"
            )
        if self.config.intrinsics == "k" and np.any(np.abs(np.asarray(info.d, dtype=np.float64)) > 1e-6):
            log.warning("the camera's distortion is not applied: use a rectified image (and intrinsics: p)")
        return CameraModel(
            width=int(info.width),
            height=int(info.height),
            fx=float(fx),
            fy=float(fy),
            cx=float(cx),
            cy=float(cy),
            T_base_camera=T,
            frame_id=frame,
        )

    def _wait_for_camera(self, timeout: float) -> CameraModel:
        end = time.monotonic() + timeout
        info_topic = self.node.resolve(self.config.camera_info.topic)
        if not self._info_event.wait(timeout):
            raise TimeoutError(
                f"no {self.config.camera_info.type} on {info_topic} within {timeout:g} s "
                f"(domain {self.domain}, via {', '.join(self.connect)}): is the robot's stack up?"
            )
        while True:
            camera = self._camera_model(self._info)
            if camera is not None:
                return camera
            if time.monotonic() >= end:
                where = f"on {self.node.resolve(self.config.tf_static.topic)} or " if self.config.tf_static else ""
                raise TimeoutError(
                    f"no static transform from {self.config.base_frame} to the camera frame "
                    f"{self._info.header.frame_id!r} {where}in the config's static_transforms within {timeout:g} s"
                )
            time.sleep(0.05)

    # --- the Driver interface ---------------------------------------------------------

    @property
    def time(self) -> float:
        return time.time() - self._epoch

    def reset(self, *, seed: int | None = None) -> None:
        raise RobotCannotReset("a real robot cannot be reset: drive it back to its start (teleop)")

    def send(self, command: Command) -> None:
        cfg = self.config.command
        T = ros2_types.msg_type
        ns = time.time_ns()
        stamp = T("builtin_interfaces/msg/Time")(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        head = T("std_msgs/msg/Header")(stamp=stamp, frame_id=self.config.base_frame)
        if cfg.type == ACKERMANN:
            drive = T("ackermann_msgs/msg/AckermannDrive")(
                steering_angle=float(command.steering),
                steering_angle_velocity=0.0,
                speed=float(command.speed),
                acceleration=0.0,
                jerk=0.0,
            )
            message = T(ACKERMANN)(header=head, drive=drive)
        else:
            linear_x, angular_z = command_to_twist(command, wheelbase=self.wheelbase)
            v3 = T("geometry_msgs/msg/Vector3")
            twist = T(TWIST)(linear=v3(x=linear_x, y=0.0, z=0.0), angular=v3(x=0.0, y=0.0, z=angular_z))
            message = twist if cfg.type == TWIST else T(TWIST_STAMPED)(header=head, twist=twist)
        self._command.put(ros2_types.serialize(message, cfg.type))
        self.sent += 1

    def advance(self, seconds: float) -> list[Reading]:
        now = time.monotonic()
        if self._due is None or now - self._due > CATCH_UP_S:
            self._due = now
        self._due += float(seconds)
        wait = self._due - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        return self._drain()

    def termination(self) -> Termination | None:
        return None  # a real robot reports no collision; its own stack and the agent's watchdog stop it

    def close(self) -> None:
        try:
            self.send(Command(speed=0.0, steering=0.0))  # the last word is a stop
        except Exception:  # noqa: BLE001 - closing a node that went away
            pass
        self.node.close()

    # --- readings ---------------------------------------------------------------------

    def _warn_once(self, key: str, message: str, *args: Any) -> None:
        if key not in self._warned:
            self._warned.add(key)
            log.warning(message, *args)

    def _stamp(self, header: Any, arrival: float, what: str) -> float:
        if self._header_stamps:
            t = _seconds(header)
            if abs(t - arrival) <= MAX_SKEW:
                return t - self._epoch
            # every topic from now on, so that colour and depth (and the IMU) stay on one clock
            self._header_stamps = False
            log.warning(
                "%s: a header stamp %.1f s from this machine's clock: arrival times from now on "
                "(sync the clocks, or stamps: arrival)",
                what,
                t - arrival,
            )
        return arrival - self._epoch

    def _drain(self) -> list[Reading]:
        with self._lock:
            batches = {kind: list(q) for kind, q in self._queue.items()}
            for q in self._queue.values():
                q.clear()
        cfg = self.config
        out: list[Reading] = []
        for arrival, cdr in batches["imu"]:
            self._read(out, "imu", arrival, cdr, self._imu)
        for arrival, cdr in batches["odom"]:
            self._read(out, "odom", arrival, cdr, self._odom)
        for arrival, cdr in batches["depth"]:
            self._read(self._depths, "depth", arrival, cdr, self._depth)  # type: ignore[arg-type]
        for arrival, cdr in batches["color"]:
            self._read(self._colors, "color", arrival, cdr, self._color)  # type: ignore[arg-type]
        self._colors.sort(key=lambda c: c[0])
        self._depths.sort(key=lambda d: d[0])
        out += self._pair(depth_topic=cfg.depth is not None)
        out.sort(key=lambda r: r.stamp)
        return out

    def _read(self, out: list, kind: str, arrival: float, cdr: bytes, convert: Any) -> None:
        spec = getattr(self.config, kind)
        try:
            item = convert(ros2_types.deserialize(cdr, spec.type), arrival)
        except Exception as exc:  # noqa: BLE001 - one bad message must not stop the loop
            self.dropped[kind] += 1
            self._warn_once(f"bad:{kind}", "%s: message dropped: %s", self.node.resolve(spec.topic), exc)
            return
        if item is not None:
            out.append(item)

    def _rotation_to_base(self, frame: str, what: str) -> np.ndarray | None:
        frame = frame.lstrip("/") or self.config.base_frame
        T = self._tree.lookup(self.config.base_frame, frame)
        if T is None:
            self.dropped[what] += 1
            self._warn_once(f"frame:{what}:{frame}", "%s in frame %r: no static transform to base_link", what, frame)
        return T

    def _imu(self, message: Any, arrival: float) -> ImuSample | None:
        T = self._rotation_to_base(message.header.frame_id, "imu")
        if T is None:
            return None
        a, w = T[:3, :3] @ _vec(message.linear_acceleration), T[:3, :3] @ _vec(message.angular_velocity)
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(w))):
            raise ValueError("non-finite IMU values")
        return ImuSample(stamp=self._stamp(message.header, arrival, "imu"), linear_acceleration=a, angular_velocity=w)

    def _odom(self, message: Any, arrival: float) -> VioPose | None:
        cfg = self.config
        parent = message.header.frame_id.lstrip("/")
        if parent and parent != cfg.odom_frame:
            self._warn_once(
                "odom:parent", "odometry in frame %r, the config says %r: taken as is", parent, cfg.odom_frame
            )
        p, q = message.pose.pose.position, message.pose.pose.orientation
        T_odom_child = np.eye(4)
        T_odom_child[:3, :3] = quat_to_matrix(np.array([q.x, q.y, q.z, q.w], dtype=np.float64))
        T_odom_child[:3, 3] = [p.x, p.y, p.z]
        v_child, w_child = _vec(message.twist.twist.linear), _vec(message.twist.twist.angular)
        child = message.child_frame_id.lstrip("/") or cfg.base_frame
        if child == cfg.base_frame:
            T, v, w = T_odom_child, v_child, w_child
        else:
            T_base_child = self._rotation_to_base(child, "odom")
            if T_base_child is None:
                return None
            T, v, w = odom_in_base(T_odom_child, v_child, w_child, T_base_child=T_base_child)
        if not (np.all(np.isfinite(T)) and np.all(np.isfinite(v)) and np.all(np.isfinite(w))):
            raise ValueError("non-finite odometry")
        return VioPose(
            stamp=self._stamp(message.header, arrival, "odom"),
            position=T[:3, 3].copy(),
            orientation=matrix_to_quat(T[:3, :3]),
            linear_velocity=v,
            angular_velocity=w,
        )

    def _color(self, message: Any, arrival: float) -> tuple[float, float, np.ndarray] | None:
        rgb = decode_color(message) if self.config.color.type == COMPRESSED_IMAGE else decode_image(message)
        if rgb.shape[:2] != (self.camera.height, self.camera.width):
            self.dropped["color_size"] += 1
            self._warn_once(
                "color:size",
                "colour images are %dx%d, the CameraInfo says %dx%d: dropped",
                rgb.shape[1],
                rgb.shape[0],
                self.camera.width,
                self.camera.height,
            )
            return None
        return _seconds(message.header), self._stamp(message.header, arrival, "color"), rgb

    def _depth(self, message: Any, arrival: float) -> tuple[float, float, np.ndarray]:
        depth = decode_depth(message)
        if depth.shape != (self.camera.height, self.camera.width):
            depth = cv2.resize(depth, (self.camera.width, self.camera.height), interpolation=cv2.INTER_NEAREST)
        return _seconds(message.header), self._stamp(message.header, arrival, "depth"), depth

    def _pair(self, *, depth_topic: bool) -> list[CameraFrame]:
        """Each colour image with the depth image nearest in header stamp (the camera's own
        clock, whatever the readings are stamped with) within the slop."""
        frames: list[CameraFrame] = []
        now = self.time
        if not depth_topic:
            no_return = np.zeros((self.camera.height, self.camera.width), np.float32)
            frames = [CameraFrame(stamp=t, rgb=rgb, depth=no_return) for _, t, rgb in self._colors]
            self._colors.clear()
            return frames
        slop = self.config.sync_slop
        waiting: list[tuple[float, float, np.ndarray]] = []
        for key, t, rgb in self._colors:
            near = [(abs(kd - key), i) for i, (kd, _, _) in enumerate(self._depths) if abs(kd - key) <= slop]
            if near:
                _, i = min(near)
                frames.append(CameraFrame(stamp=t, rgb=rgb, depth=self._depths[i][2]))
                del self._depths[: i + 1]  # older depths can pair with no later colour image
            elif now - t > PENDING_S or any(kd > key + slop for kd, _, _ in self._depths):
                self.dropped["color_unpaired"] += 1  # its depth will not come
            else:
                waiting.append((key, t, rgb))
        self._colors = waiting
        self._depths = [d for d in self._depths if now - d[1] <= PENDING_S]
        return frames
