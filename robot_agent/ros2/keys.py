"""rmw_zenoh's key expressions, liveliness tokens, QoS strings and attachments.

Written from ros2/rmw_zenoh (rmw_zenoh_cpp/src/detail/liveliness_utils.cpp,
attachment_helpers.cpp, qos.cpp and docs/design.md, the format of the Jazzy
and Kilted releases: 0.2.x and 0.6.x, with the attachment of ros2/rmw_zenoh#601):

- data:      ``<domain>/<fully qualified name without leading slash>/<DDS type>/<RIHS01 hash>``
- liveliness: ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<NN|MP|MS|SS|SC>/<enclave>/<namespace>/<node>``
  and, for everything but a node, ``/<topic>/<DDS type>/<hash>/<qos>``, each name mangled (``/`` -> ``%``)
- qos:       ``<rel>:<dur>:<hist>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:<liveliness>,<lease s>,<ns>``,
  a field left empty where it equals rmw_zenoh's default
- attachment: int64 sequence number, int64 source time (ns since the epoch), both
  little-endian, then the 16-byte GID as zenoh-ext serialises an array (a LEB128
  length, 0x10, then the bytes): 33 bytes.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import struct

__all__ = [
    "ADMIN_SPACE",
    "Attachment",
    "Durability",
    "EntityKind",
    "History",
    "Qos",
    "Reliability",
    "gid",
    "liveliness_token",
    "mangle",
    "topic_key",
]

ADMIN_SPACE = "@ros2_lv"


class EntityKind(str, enum.Enum):
    NODE = "NN"
    PUBLISHER = "MP"
    SUBSCRIPTION = "MS"
    SERVICE = "SS"
    CLIENT = "SC"


class Reliability(enum.IntEnum):  # rmw_qos_reliability_policy_e
    RELIABLE = 1
    BEST_EFFORT = 2


class Durability(enum.IntEnum):  # rmw_qos_durability_policy_e
    TRANSIENT_LOCAL = 1
    VOLATILE = 2


class History(enum.IntEnum):  # rmw_qos_history_policy_e
    KEEP_LAST = 1
    KEEP_ALL = 2


@dataclasses.dataclass(frozen=True, kw_only=True)
class Qos:
    """The QoS of one entity. Deadline, lifespan and lease stay rmw_zenoh's
    defaults (infinite, which it does not implement); liveliness is automatic."""

    reliability: Reliability = Reliability.RELIABLE
    durability: Durability = Durability.VOLATILE
    history: History = History.KEEP_LAST
    depth: int = 10

    def keyexpr(self) -> str:
        """As qos_to_keyexpr() writes it: fields equal to rmw_zenoh's defaults
        (reliable, volatile, keep last, depth 42, infinite times, automatic) are empty."""
        rel = "" if self.reliability == Reliability.RELIABLE else str(int(self.reliability))
        dur = "" if self.durability == Durability.VOLATILE else str(int(self.durability))
        hist = "" if self.history == History.KEEP_LAST else str(int(self.history))
        depth = "" if self.depth == 42 else str(int(self.depth))
        return f"{rel}:{dur}:{hist},{depth}:,:,:,,"


SENSOR = Qos()  # reliable, volatile, keep last 10: rclcpp's default
LATCHED = Qos(durability=Durability.TRANSIENT_LOCAL, depth=1)  # tf2's static broadcaster
SERVICE = Qos()  # rmw_qos_profile_services_default


def mangle(name: str) -> str:
    return name.replace("/", "%")


def topic_key(domain: int, name: str, dds_type: str, type_hash: str) -> str:
    """The key a topic's (or service's) data travels on."""
    return f"{int(domain)}/{name.strip('/')}/{dds_type}/{type_hash}"


def liveliness_token(
    *,
    domain: int,
    zid: str,
    node_id: int,
    entity_id: int,
    kind: EntityKind,
    namespace: str,
    node: str,
    enclave: str = "/",
    topic: str | None = None,
    dds_type: str = "",
    type_hash: str = "",
    qos: Qos | None = None,
) -> str:
    parts = [
        ADMIN_SPACE,
        str(int(domain)),
        zid,
        str(node_id),
        str(entity_id),
        EntityKind(kind).value,
        mangle(enclave),
        mangle(namespace),
        mangle(node),
    ]
    if kind != EntityKind.NODE:
        if topic is None or qos is None:
            raise ValueError(f"a {EntityKind(kind).name.lower()} token needs a topic, a type and a QoS")
        parts += [mangle(topic), mangle(dds_type), mangle(type_hash), qos.keyexpr()]
    return "/".join(parts)


def gid(token: str) -> bytes:
    """The entity's 16-byte GID, from its liveliness token. rmw_zenoh hashes the token
    with XXH3-128; the GID is opaque to every receiver, so any stable 16 bytes do."""
    return hashlib.blake2b(token.encode(), digest_size=16).digest()


_ATTACHMENT = struct.Struct("<qqB16s")


@dataclasses.dataclass(frozen=True, kw_only=True)
class Attachment:
    """What rmw_zenoh attaches to every sample, query and reply."""

    sequence_number: int
    source_timestamp: int  # ns since the epoch
    gid: bytes

    def encode(self) -> bytes:
        if len(self.gid) != 16:
            raise ValueError("a GID is 16 bytes")
        return _ATTACHMENT.pack(self.sequence_number, self.source_timestamp, 16, self.gid)

    @classmethod
    def decode(cls, data: bytes) -> Attachment:
        if len(data) != _ATTACHMENT.size:
            raise ValueError(f"an rmw_zenoh attachment is {_ATTACHMENT.size} bytes, got {len(data)}")
        seq, stamp, length, gid_ = _ATTACHMENT.unpack(data)
        if length != 16:
            raise ValueError(f"GID length {length}, expected 16")
        return cls(sequence_number=seq, source_timestamp=stamp, gid=gid_)
