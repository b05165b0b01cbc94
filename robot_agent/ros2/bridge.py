"""The agent as a ROS 2 node on rmw_zenoh (``cropnav agent --ros2``).

Like the Foxglove bridge, it reads and writes the agent's own bus (no hook in
the loop): every topic the agent publishes is republished, bytes unchanged,
on its rmw_zenoh key with an attachment; ``/<robot>/tf`` is made from
odometry; teleop comes in from ROS 2 publishers of
``cropnav_msgs/TeleopCommand``, ``geometry_msgs/Twist`` (teleop_twist_keyboard,
teleop_twist_joy) and ``ackermann_msgs/AckermannDriveStamped``; the requests
are ROS 2 services.

Twist to the car's command: ``speed = linear.x`` and the bicycle model's
steering for the asked yaw rate, ``steering = atan(wheelbase * angular.z / v)``
with ``v = linear.x`` held at least ``TWIST_MIN_SPEED`` away from zero (a car
cannot turn on the spot: at rest it steers as if rolling slowly, so the
wheels point where the stick says). The agent clamps to its limits.
"""

from __future__ import annotations

import itertools
import logging
import math
import time
from collections.abc import Sequence
from typing import Any

from ..wire import (
    DEFAULT_ROBOT,
    SERVICES,
    TF,
    TOPICS,
    Bus,
    Service,
    Topic,
    deserialize,
    odom_tf_message,
    serialize,
    teleop_message,
)
from . import types as ros2_types
from .keys import LATCHED, SENSOR, Qos
from .node import ROUTER, Ros2Node

__all__ = ["NODE_NAME", "ROS_SERVICES", "ROS_TELEOP", "Ros2Bridge", "TWIST_CLIENT", "twist_to_command"]

log = logging.getLogger(__name__)

NODE_NAME = "cropnav_agent"
TWIST_CLIENT = "ros2"  # the teleop client name of commands from Twist and AckermannDriveStamped
TWIST_MIN_SPEED = 0.2  # m/s: below it, Twist steering is computed as if at this speed
# The requests as ROS 2 services: name under the robot -> (bus request, service type). Each
# request's fields are the bus request's (Trigger's empty one is std_msgs/Empty's), each
# response is (bool, string): ok (Trigger: success) and the Reply's message.
ROS_SERVICES: dict[str, tuple[Service, str]] = {
    "set_mode": (SERVICES.SET_MODE, "cropnav_msgs/srv/SetMode"),
    "estop": (SERVICES.ESTOP, ros2_types.TRIGGER),
    "release": (SERVICES.RELEASE, ros2_types.TRIGGER),
    "goal": (SERVICES.GOAL, "cropnav_msgs/srv/Goal"),
    "reset": (SERVICES.RESET, "cropnav_msgs/srv/Reset"),
    "recording": (SERVICES.RECORDING, "cropnav_msgs/srv/Recording"),
}
# Teleop inputs: name under the robot -> type
ROS_TELEOP = {
    TOPICS.CMD_TELEOP.name: TOPICS.CMD_TELEOP.typename,
    "cmd_vel": "geometry_msgs/msg/Twist",
    "cmd/ackermann": "ackermann_msgs/msg/AckermannDriveStamped",
}


def twist_to_command(linear_x: float, angular_z: float, *, wheelbase: float) -> tuple[float, float]:
    """``(speed, steering)`` for a Twist (see the module's docstring)."""
    v = float(linear_x)
    rolling = math.copysign(max(abs(v), TWIST_MIN_SPEED), v if v != 0 else 1.0)
    return v, math.atan(wheelbase * float(angular_z) / rolling)


def topic_qos(topic: Topic) -> Qos:
    """What the logs offer (wire._rosbag.offered_qos): tf_static latched, /tf depth 100."""
    if topic.name == TOPICS.TF_STATIC.name:
        return LATCHED
    if topic.name == TF.name:
        return Qos(depth=100)
    return SENSOR


class Ros2Bridge:
    """The agent's bus <-> a ROS 2 node ``/<robot>/cropnav_agent`` on rmw_zenoh."""

    def __init__(
        self,
        bus: Bus,
        *,
        domain: int = 0,
        connect: Sequence[str] = (ROUTER,),
        robot: str = DEFAULT_ROBOT,
        wheelbase: float = 0.5,
        request_timeout: float = 2.0,
    ):
        self.robot, self.wheelbase, self._bus, self._timeout = robot, float(wheelbase), bus, request_timeout
        self.node = Ros2Node(NODE_NAME, namespace=f"/{robot}", domain=domain, connect=connect)
        self._subs: list[Any] = []
        self._seq = itertools.count(1)
        try:
            for topic in TOPICS.all():
                if topic.name in ROS_TELEOP:
                    continue
                pub = self.node.publisher(self._name(topic.name), topic.typename, qos=topic_qos(topic))
                self._subs.append(bus.subscribe_raw(topic, lambda data, _t, pub=pub: pub.put(data)))
            tf = self.node.publisher(self._name(TF.name), TF.typename, qos=topic_qos(TF))
            self._subs.append(
                bus.subscribe(TOPICS.ODOM, lambda odom: tf.put(serialize(odom_tf_message(odom), TF.typename)))
            )
            self._teleop = bus.publisher(TOPICS.CMD_TELEOP)
            for name, typename in ROS_TELEOP.items():
                self.node.subscribe(
                    self._name(name), typename, lambda data, _a, typename=typename: self._on_teleop(data, typename)
                )
            for name, (service, srv_type) in ROS_SERVICES.items():
                self.node.serve(
                    self._name(name),
                    srv_type,
                    lambda data, service=service, srv_type=srv_type: self._on_request(data, service, srv_type),
                )
        except Exception:
            self.close()
            raise

    def _name(self, name: str) -> str:
        return f"/{self.robot}/{name}"

    @property
    def tokens(self) -> list[str]:
        return list(self.node.tokens)

    def _on_teleop(self, data: bytes, typename: str) -> None:
        message = ros2_types.deserialize(data, typename)
        if typename == TOPICS.CMD_TELEOP.typename:
            self._teleop.put(deserialize(data, typename))
            return
        if typename == "geometry_msgs/msg/Twist":
            speed, steering = twist_to_command(message.linear.x, message.angular.z, wheelbase=self.wheelbase)
        else:  # AckermannDriveStamped
            speed, steering = float(message.drive.speed), float(message.drive.steering_angle)
        if not (math.isfinite(speed) and math.isfinite(steering)):
            log.warning("non-finite %s dropped", typename)
            return
        self._teleop.put(
            teleop_message(seq=next(self._seq), client=TWIST_CLIENT, speed=speed, steering=steering, t=time.time())
        )

    def _on_request(self, data: bytes, service: Service, srv_type: str) -> bytes:
        reply = self._bus.request(service, deserialize(data, service.typename), timeout=self._timeout)
        _, response = ros2_types.service_parts(srv_type)
        first = "success" if srv_type == ros2_types.TRIGGER else "ok"
        fields = {first: bool(reply.ok), "message": str(reply.message)}
        return ros2_types.serialize(ros2_types.msg_type(response)(**fields), response)

    def close(self) -> None:
        for sub in self._subs:
            try:
                sub.close() if hasattr(sub, "close") else sub.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self._subs.clear()
        self.node.close()
