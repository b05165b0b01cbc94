"""The robot config of ``cropnav agent --driver ros2 --robot-config FILE`` (YAML).

It names what the robot's own ROS 2 stack offers: its camera (colour as
sensor_msgs/Image or CompressedImage, depth as sensor_msgs/Image, CameraInfo),
IMU and odometry topics, the frames, the static transforms the stack does not
publish on tf_static, the command topic and its type, and the actuators'
limits. docs/robot_config.example.yaml is a commented example; docs/ROS2.md
explains each key. A bad file is one line: ``robot config FILE: KEY: why``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from cropnav.planner.geometry import quat_to_matrix, rpy_to_matrix

from ..driver import CommandLimits

__all__ = [
    "ACKERMANN",
    "COLOR_TYPES",
    "COMMAND_TYPES",
    "COMPRESSED_IMAGE",
    "IMAGE",
    "RobotConfig",
    "RobotConfigError",
    "StaticTransform",
    "TWIST",
    "TopicSpec",
    "load_robot_config",
    "parse_robot_config",
]

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
IMU = "sensor_msgs/msg/Imu"
ODOMETRY = "nav_msgs/msg/Odometry"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
ACKERMANN = "ackermann_msgs/msg/AckermannDriveStamped"
TWIST = "geometry_msgs/msg/Twist"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
COLOR_TYPES = (IMAGE, COMPRESSED_IMAGE)
COMMAND_TYPES = (ACKERMANN, TWIST, TWIST_STAMPED)


# the optical frame (z forward, x right, y down) in a body frame (x forward, y left, z up), REP 103
BODY_TO_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


class RobotConfigError(ValueError):
    """A robot config that cannot be used; the message is one line."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class TopicSpec:
    topic: str
    type: str


@dataclasses.dataclass(frozen=True, kw_only=True)
class StaticTransform:
    """``child`` in ``parent``: a point p in child is ``matrix @ [p, 1]`` in parent."""

    parent: str
    child: str
    matrix: np.ndarray


@dataclasses.dataclass(frozen=True, kw_only=True)
class RobotConfig:
    name: str
    namespace: str
    domain: int | None
    connect: tuple[str, ...]
    color: TopicSpec
    depth: TopicSpec | None
    camera_info: TopicSpec
    intrinsics: str  # "k" (CameraInfo.k) or "p" (CameraInfo.p: rectified images)
    imu: TopicSpec
    odom: TopicSpec
    tf_static: TopicSpec | None
    base_frame: str
    odom_frame: str
    static_transforms: tuple[StaticTransform, ...]
    command: TopicSpec
    wheelbase: float
    limits: CommandLimits
    stamps: str  # "header" (the messages' stamps) or "arrival" (when they arrived here)
    sync_slop: float  # s: a depth image pairs with the colour image nearest in stamp within this
    startup_timeout: float  # s to wait for CameraInfo and the camera's transform
    path: str = ""


_TOP_KEYS = {
    "name",
    "namespace",
    "domain",
    "connect",
    "camera",
    "imu",
    "odom",
    "tf_static",
    "frames",
    "static_transforms",
    "command",
    "wheelbase",
    "limits",
    "stamps",
    "startup_timeout",
}
_CAMERA_KEYS = {"color", "depth", "info", "intrinsics", "sync_slop"}
_LIMIT_KEYS = {"max_speed", "min_speed", "max_steering", "max_accel", "max_steering_rate"}


def _normalise_type(name: str) -> str:
    """``sensor_msgs/Image`` and ``sensor_msgs/msg/Image`` alike -> ``sensor_msgs/msg/Image``."""
    parts = name.strip().split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return "/".join(parts)


class _Reader:
    @staticmethod
    def fail(key: str, why: str) -> RobotConfigError:
        return RobotConfigError(f"{key}: {why}")

    def section(self, value: Any, key: str, allowed: set[str]) -> Mapping[str, Any]:
        if not isinstance(value, Mapping):
            raise self.fail(key, f"expected a mapping, got {type(value).__name__}")
        unknown = sorted(set(value) - allowed)
        if unknown:
            raise self.fail(
                f"{key}.{unknown[0]}" if key else unknown[0], f"unknown key (known: {', '.join(sorted(allowed))})"
            )
        return value

    def topic(self, value: Any, key: str, *, default_type: str | None, types: tuple[str, ...]) -> TopicSpec:
        """A topic entry: ``TOPIC`` (its default type) or ``{topic: TOPIC, type: TYPE}``."""
        if isinstance(value, str):
            value = {"topic": value}
        m = self.section(value, key, {"topic", "type"})
        topic = m.get("topic")
        if not isinstance(topic, str) or not topic.strip():
            raise self.fail(f"{key}.topic", "missing (a ROS 2 topic name)")
        if "type" not in m and default_type is None:
            raise self.fail(f"{key}.type", f"missing (one of {', '.join(types)})")
        typename = _normalise_type(str(m.get("type", default_type)))
        if typename not in types:
            raise self.fail(f"{key}.type", f"unknown type {m.get('type')!r} (one of {', '.join(types)})")
        return TopicSpec(topic=topic.strip(), type=typename)

    def number(
        self, m: Mapping[str, Any], key: str, path: str, default: float | None = None, *, positive=False
    ) -> float:
        if key not in m:
            if default is None:
                raise self.fail(path, "missing")
            return default
        v = m[key]
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise self.fail(path, f"expected a finite number, got {v!r}")
        if positive and v <= 0:
            raise self.fail(path, f"must be positive, got {v!r}")
        return float(v)

    def vector(self, value: Any, path: str, n: int) -> np.ndarray:
        if (
            not isinstance(value, list | tuple)
            or len(value) != n
            or not all(isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in value)
        ):
            raise self.fail(path, f"expected {n} finite numbers, got {value!r}")
        return np.asarray(value, dtype=np.float64)

    def transform(self, value: Any, path: str) -> StaticTransform:
        m = self.section(value, path, {"parent", "child", "xyz", "rpy", "quaternion", "optical"})
        for key in ("parent", "child"):
            if not isinstance(m.get(key), str) or not m[key].strip():
                raise self.fail(f"{path}.{key}", "missing (a frame name)")
        if "rpy" in m and "quaternion" in m:
            raise self.fail(path, "give rpy or quaternion, not both")
        T = np.eye(4)
        T[:3, 3] = self.vector(m.get("xyz", [0.0, 0.0, 0.0]), f"{path}.xyz", 3)
        if "quaternion" in m:
            q = self.vector(m["quaternion"], f"{path}.quaternion", 4)  # x, y, z, w as ROS writes it
            if np.linalg.norm(q) < 1e-9:
                raise self.fail(f"{path}.quaternion", "is zero")
            T[:3, :3] = quat_to_matrix(q / np.linalg.norm(q))
        else:
            T[:3, :3] = rpy_to_matrix(self.vector(m.get("rpy", [0.0, 0.0, 0.0]), f"{path}.rpy", 3))
        if not isinstance(m.get("optical", False), bool):
            raise self.fail(f"{path}.optical", f"expected true or false, got {m['optical']!r}")
        if m.get("optical", False):  # rpy/quaternion is the mount as a body frame (x forward): REP 103's optical turn
            T[:3, :3] = T[:3, :3] @ BODY_TO_OPTICAL
        return StaticTransform(parent=m["parent"].strip().lstrip("/"), child=m["child"].strip().lstrip("/"), matrix=T)


def parse_robot_config(data: Any, *, path: str = "") -> RobotConfig:
    """A :class:`RobotConfig` from the file's parsed YAML. Raises :class:`RobotConfigError`."""
    r = _Reader()
    top = r.section({} if data is None else data, "", _TOP_KEYS)
    if "camera" not in top:
        raise r.fail("camera", "missing (color, info and optionally depth)")
    cam = r.section(top["camera"], "camera", _CAMERA_KEYS)
    if "color" not in cam:
        raise r.fail("camera.color", "missing")
    if "info" not in cam:
        raise r.fail("camera.info", "missing (the sensor_msgs/CameraInfo topic)")
    for key in ("imu", "odom", "command", "limits"):
        if key not in top:
            raise r.fail(key, "missing")
    intrinsics = str(cam.get("intrinsics", "k")).lower()
    if intrinsics not in ("k", "p"):
        raise r.fail("camera.intrinsics", f"expected k or p, got {cam['intrinsics']!r}")
    frames = r.section(top.get("frames", {}), "frames", {"base", "odom"})
    limits = r.section(top["limits"], "limits", _LIMIT_KEYS)
    stamps = str(top.get("stamps", "header"))
    if stamps not in ("header", "arrival"):
        raise r.fail("stamps", f"expected header or arrival, got {stamps!r}")
    connect = top.get("connect", [])
    if isinstance(connect, str):
        connect = [connect]
    if not isinstance(connect, list) or not all(isinstance(c, str) for c in connect):
        raise r.fail("connect", f"expected endpoints (tcp/HOST:PORT), got {connect!r}")
    domain = top.get("domain")
    if domain is not None and (isinstance(domain, bool) or not isinstance(domain, int) or not 0 <= domain <= 232):
        raise r.fail("domain", f"expected a ROS domain id 0-232, got {domain!r}")
    transforms = top.get("static_transforms", [])
    if not isinstance(transforms, list):
        raise r.fail("static_transforms", "expected a list of {parent, child, xyz, rpy|quaternion}")
    max_speed = r.number(limits, "max_speed", "limits.max_speed", positive=True)
    min_speed = r.number(limits, "min_speed", "limits.min_speed", 0.0)
    if min_speed > 0:
        raise r.fail("limits.min_speed", f"must be <= 0 (negative: reverse allowed), got {min_speed}")
    tf_static = top.get("tf_static", "/tf_static")
    namespace = str(top.get("namespace", "/"))
    return RobotConfig(
        name=str(top.get("name", "ros2")),
        namespace=namespace if namespace.startswith("/") else "/" + namespace,
        domain=domain,
        connect=tuple(connect),
        color=r.topic(cam["color"], "camera.color", default_type=IMAGE, types=COLOR_TYPES),
        depth=None
        if cam.get("depth") is None
        else r.topic(cam["depth"], "camera.depth", default_type=IMAGE, types=(IMAGE,)),
        camera_info=r.topic(cam["info"], "camera.info", default_type=CAMERA_INFO, types=(CAMERA_INFO,)),
        intrinsics=intrinsics,
        imu=r.topic(top["imu"], "imu", default_type=IMU, types=(IMU,)),
        odom=r.topic(top["odom"], "odom", default_type=ODOMETRY, types=(ODOMETRY,)),
        tf_static=None
        if tf_static is None
        else r.topic(tf_static, "tf_static", default_type=TF_MESSAGE, types=(TF_MESSAGE,)),
        base_frame=str(frames.get("base", "base_link")).lstrip("/"),
        odom_frame=str(frames.get("odom", "odom")).lstrip("/"),
        static_transforms=tuple(r.transform(t, f"static_transforms[{i}]") for i, t in enumerate(transforms)),
        command=r.topic(top["command"], "command", default_type=None, types=COMMAND_TYPES),
        wheelbase=r.number(top, "wheelbase", "wheelbase", 0.5, positive=True),
        limits=CommandLimits(
            max_speed=max_speed,
            min_speed=min_speed,
            max_steering=r.number(limits, "max_steering", "limits.max_steering", positive=True),
            max_accel=r.number(limits, "max_accel", "limits.max_accel", 1.0, positive=True),
            max_steering_rate=r.number(limits, "max_steering_rate", "limits.max_steering_rate", 1.0, positive=True),
        ),
        stamps=stamps,
        sync_slop=r.number(cam, "sync_slop", "camera.sync_slop", 0.05, positive=True),
        startup_timeout=r.number(top, "startup_timeout", "startup_timeout", 10.0, positive=True),
        path=path,
    )


def load_robot_config(path: str | Path) -> RobotConfig:
    """Read and check a robot config file; every error names the file and the key."""
    import yaml

    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text())
    except OSError as exc:
        raise RobotConfigError(f"robot config {p}: cannot read it: {exc.strerror or exc}") from None
    except yaml.YAMLError as exc:
        where = getattr(exc, "problem_mark", None)
        line = f" (line {where.line + 1})" if where is not None else ""
        raise RobotConfigError(f"robot config {p}: not YAML{line}: {getattr(exc, 'problem', exc)}") from None
    if not isinstance(data, Mapping):
        raise RobotConfigError(f"robot config {p}: expected a mapping of keys, got {type(data).__name__}")
    try:
        return parse_robot_config(data, path=str(p))
    except RobotConfigError as exc:
        raise RobotConfigError(f"robot config {p}: {exc}") from None
