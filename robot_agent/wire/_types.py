"""The message types of the wire interface: ROS 2 Humble's, plus the .msg
files beside this module (ackermann_msgs, cropnav_msgs), in one rosbags
typestore shared by the bus and the logs."""

from __future__ import annotations

import functools
from importlib import resources
from pathlib import Path
from typing import Any

from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

MSG_DIR = Path(str(resources.files(__package__).joinpath("msg")))  # package data, in a checkout and a wheel


def _custom_definitions() -> dict[str, str]:
    """{'pkg/msg/Name': definition text} for every .msg file we ship."""
    defs = {}
    for path in sorted(MSG_DIR.glob("*/msg/*.msg")):
        package = path.parent.parent.name
        defs[f"{package}/msg/{path.stem}"] = path.read_text()
    return defs


@functools.cache
def typestore() -> Any:
    """The typestore: ROS 2 Humble plus our registered definitions."""
    store = get_typestore(Stores.ROS2_HUMBLE)
    types: dict = {}
    for name, text in _custom_definitions().items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def msg_type(typename: str) -> type:
    """The message class for a type name such as 'sensor_msgs/msg/Imu'."""
    try:
        return typestore().types[typename]
    except KeyError:
        raise KeyError(f"unknown message type {typename!r}") from None


def serialize(message: Any, typename: str) -> bytes:
    return bytes(typestore().serialize_cdr(message, typename))


# Fields appended to a message after logs were recorded with it: CDR bytes of the
# older definition end that many bytes early, and read with the fields zero.
# Fields appended at different times: each multiple of 4 bytes up to it is tried.
# Plan: samples_used, then the compact layout; AgentStatus: 4 health floats.
APPENDED_BYTES = {"cropnav_msgs/msg/Plan": 40, "cropnav_msgs/msg/AgentStatus": 16}


def deserialize(data: bytes | memoryview, typename: str) -> Any:
    try:
        return typestore().deserialize_cdr(data, typename)
    except SerdeError:
        pad = APPENDED_BYTES.get(typename)
        if not pad:
            raise
        for extra in range(4, pad, 4):
            try:
                return typestore().deserialize_cdr(bytes(data) + bytes(extra), typename)
            except SerdeError:
                continue
        return typestore().deserialize_cdr(bytes(data) + bytes(pad), typename)


@functools.cache
def msgdef(typename: str) -> str:
    """The ros2msg schema text (dependencies appended) that MCAP's ros2 profile wants."""
    text, _ = typestore().generate_msgdef(typename, ros_version=2)
    return text
