"""Every topic and request of the wire interface, with its ROS 2 type.

A Zenoh key is the ROS topic name without its leading slash, under the robot's
name (``raicart/imu``), so that zenoh-bridge-ros2dds shows them to ROS 2 as
they are.
"""

from __future__ import annotations

import dataclasses

__all__ = ["Service", "Topic", "TOPICS", "SERVICES", "DEFAULT_ROBOT"]

DEFAULT_ROBOT = "raicart"


@dataclasses.dataclass(frozen=True)
class Topic:
    """A stream of one message type."""

    name: str  # relative to the robot, e.g. 'camera/depth/image'
    typename: str
    rate_hz: float | None  # nominal rate; None = on demand

    def key(self, robot: str = DEFAULT_ROBOT) -> str:
        return f"{robot}/{self.name}"


@dataclasses.dataclass(frozen=True)
class Service:
    """A request that gets an ok-or-error reply (cropnav_msgs/msg/Reply)."""

    name: str  # e.g. 'srv/set_mode'
    typename: str  # the request's type
    # a driving request: while a controller holds control, only it may send one (signed with its capability)
    driving: bool = True

    def key(self, robot: str = DEFAULT_ROBOT) -> str:
        return f"{robot}/{self.name}"


class TOPICS:
    """The streams. Rates are the nominal ones the agent publishes at."""

    COLOR = Topic("camera/color/compressed", "sensor_msgs/msg/CompressedImage", 10.0)
    DEPTH = Topic("camera/depth/image", "sensor_msgs/msg/Image", 10.0)
    CAMERA_INFO = Topic("camera/camera_info", "sensor_msgs/msg/CameraInfo", 10.0)
    IMU = Topic("imu", "sensor_msgs/msg/Imu", 100.0)
    ODOM = Topic("odom", "nav_msgs/msg/Odometry", 30.0)
    TF_STATIC = Topic("tf_static", "tf2_msgs/msg/TFMessage", 10.0)
    CMD_APPLIED = Topic("cmd/applied", "ackermann_msgs/msg/AckermannDriveStamped", 10.0)
    CMD_TELEOP = Topic("cmd/teleop", "cropnav_msgs/msg/TeleopCommand", None)
    PLAN = Topic("plan", "cropnav_msgs/msg/Plan", 2.0)
    STATUS = Topic("status", "cropnav_msgs/msg/AgentStatus", 2.0)

    @classmethod
    def all(cls) -> tuple[Topic, ...]:
        return tuple(v for v in vars(cls).values() if isinstance(v, Topic))

    @classmethod
    def sensors(cls) -> tuple[Topic, ...]:
        return (cls.COLOR, cls.DEPTH, cls.CAMERA_INFO, cls.IMU, cls.ODOM, cls.TF_STATIC)

    @classmethod
    def by_name(cls, name: str) -> Topic:
        for topic in cls.all():
            if topic.name == name.strip("/") or topic.key() == name.strip("/"):
                return topic
        raise KeyError(f"no topic named {name!r}")


class SERVICES:
    """The requests, each answered by the agent with a Reply."""

    SET_MODE = Service("srv/set_mode", "cropnav_msgs/msg/SetMode")
    ESTOP = Service("srv/estop", "std_msgs/msg/Empty", driving=False)  # anyone may stop the car
    RELEASE = Service("srv/release", "std_msgs/msg/Empty")
    GOAL = Service("srv/goal", "geometry_msgs/msg/PointStamped")
    RESET = Service("srv/reset", "cropnav_msgs/msg/Reset")
    RECORDING = Service("srv/recording", "cropnav_msgs/msg/Recording")
    CONTROL = Service("srv/control", "cropnav_msgs/msg/Control", driving=False)  # take / renew / release
    IDENTIFY = Service("srv/identify", "cropnav_msgs/msg/Identify", driving=False)  # the agent proves who it is

    @classmethod
    def all(cls) -> tuple[Service, ...]:
        return tuple(v for v in vars(cls).values() if isinstance(v, Service))
