"""The ROS 2 side's types: Jazzy's messages, cropnav's, and the services as rmw_zenoh sees them.

rmw_zenoh puts a type's name and its RIHS01 hash in every key. Messages hash
as rosbags computes them; services (``pkg/srv/Name``) hash as rosidl does: a
struct with ``request_message``, ``response_message`` and ``event_message``,
the event being ``info`` (service_msgs/msg/ServiceEventInfo) plus the request
and the response as sequences of at most one. One departure from rosbags:
a ``.msg`` ``char`` is IDL ``uint8`` to rosidl (type id 3), which rosbags
hashes as a char (13); ServiceEventInfo's ``char[16] client_gid`` is in every
service's hash, so it is hashed here as rosidl does.
"""

from __future__ import annotations

import functools
import hashlib
import json
from importlib import resources
from pathlib import Path
from typing import Any

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.base import Nodetype

from ..wire import _types as wire_types

__all__ = ["SRV_DIR", "TRIGGER", "dds_type", "ros2_typestore", "rihs01", "serialize", "deserialize", "service_parts"]

SRV_DIR = Path(str(resources.files("cropnav.robot_agent.wire").joinpath("msg")))
TRIGGER = "std_srvs/srv/Trigger"
# std_srvs/srv/Trigger.srv, as the distribution ships it (rosbags' stores hold no services)
_STANDARD_SRVS = {TRIGGER: "---\nbool success\nstring message\n"}
# type ids of type_description_interfaces/msg/FieldType
_TID = {
    "int8": 2,
    "uint8": 3,
    "int16": 4,
    "uint16": 5,
    "int32": 6,
    "uint32": 7,
    "int64": 8,
    "uint64": 9,
    "float32": 10,
    "float64": 11,
    "float128": 12,
    "char": 3,  # .msg char is IDL uint8
    "bool": 15,
    "byte": 16,
    "string": 17,
    "bounded_string": 21,
}


def dds_type(typename: str) -> str:
    """The type's name as rmw_zenoh writes it in keys (its DDS name):
    ``sensor_msgs/msg/Imu`` -> ``sensor_msgs::msg::dds_::Imu_``."""
    package, kind, name = typename.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def _srv_definitions() -> dict[str, str]:
    defs = dict(_STANDARD_SRVS)
    for path in sorted(SRV_DIR.glob("*/srv/*.srv")):
        defs[f"{path.parent.parent.name}/srv/{path.stem}"] = path.read_text()
    return defs


def _rename(desc: Any) -> Any:
    """rosbags files every parsed type under ``pkg/msg/``: put services' parts back under ``pkg/srv/``."""
    kind, rest = desc
    if kind == Nodetype.NAME:
        return kind, rest.replace("/srv/msg/", "/srv/")
    if kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
        return kind, (_rename(rest[0]), rest[1])
    return desc


def _parse(text: str, name: str) -> dict[str, Any]:
    return {
        key.replace("/srv/msg/", "/srv/"): (consts, [(n, _rename(d)) for n, d in fields])
        for key, (consts, fields) in get_types_from_msg(text, name).items()
    }


def service_parts(srv: str) -> tuple[str, str]:
    """``(request type, response type)`` of a service type."""
    return f"{srv}_Request", f"{srv}_Response"


@functools.cache
def ros2_typestore() -> Any:
    """Jazzy's types (rosbags), the .msg files the wire ships, and each service's
    request, response and event (for its hash)."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types: dict[str, Any] = {}
    for name, text in wire_types._custom_definitions().items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    types = {}
    for srv, text in _srv_definitions().items():
        lines = [line.rstrip() for line in text.splitlines()]
        split = lines.index("---")
        request, response = "\n".join(lines[:split]), "\n".join(lines[split + 1 :])
        req, resp = service_parts(srv)
        types.update(_parse(request, req))
        types.update(_parse(response, resp))
        types.update(
            _parse(f"service_msgs/msg/ServiceEventInfo info\n{req}[<=1] request\n{resp}[<=1] response", f"{srv}_Event")
        )
        types.update(_parse(f"{req} request_message\n{resp} response_message\n{srv}_Event event_message", srv))
    store.register(types)
    return store


def _field(name: str, desc: Any, fielddefs: dict, seen: dict) -> dict:
    increment = capacity = string_capacity = 0
    nested = ""
    if desc[0] == Nodetype.ARRAY:
        increment, capacity, desc = 48, desc[1][1], desc[1][0]
    elif desc[0] == Nodetype.SEQUENCE:
        increment, capacity, desc = (96, desc[1][1], desc[1][0]) if desc[1][1] else (144, 0, desc[1][0])
    kind, rest = desc
    if kind == Nodetype.NAME:
        tid, nested = increment + 1, rest
        _struct(rest, fielddefs, seen)
    elif rest[0] == "string" and rest[1]:
        tid, string_capacity = increment + _TID["bounded_string"], rest[1]
    else:
        tid = increment + _TID[rest[0]]
    return {
        "name": name,
        "type": {
            "type_id": tid,
            "capacity": capacity,
            "string_capacity": string_capacity,
            "nested_type_name": nested,
        },
    }


def _struct(typename: str, fielddefs: dict, seen: dict) -> dict:
    if typename not in seen:
        seen[typename] = None  # placeholder against cycles
        fields = fielddefs[typename][1] or [("structure_needs_at_least_one_member", (Nodetype.BASE, ("uint8", 0)))]
        seen[typename] = {"type_name": typename, "fields": [_field(n, d, fielddefs, seen) for n, d in fields]}
    return seen[typename]


@functools.cache
def rihs01(typename: str) -> str:
    """The RIHS01 hash of a message (``pkg/msg/Name``) or service (``pkg/srv/Name``) type,
    as rosidl_generator_type_description computes it (REP 2016)."""
    seen: dict[str, Any] = {}
    fielddefs = ros2_typestore().fielddefs
    main = _struct(typename, fielddefs, seen)
    refs = [v for k, v in sorted(seen.items()) if k != typename]
    text = json.dumps({"type_description": main, "referenced_type_descriptions": refs})
    return f"RIHS01_{hashlib.sha256(text.encode()).hexdigest()}"


def serialize(message: Any, typename: str) -> bytes:
    return bytes(ros2_typestore().serialize_cdr(message, typename))


def deserialize(data: bytes, typename: str) -> Any:
    return ros2_typestore().deserialize_cdr(data, typename)


def msg_type(typename: str) -> type:
    return ros2_typestore().types[typename]
