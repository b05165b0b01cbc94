"""An independent rmw_zenoh peer for the tests, written from ros2/rmw_zenoh's
sources (docs/design.md, rmw_zenoh_cpp/src/detail/liveliness_utils.cpp,
attachment_helpers.cpp, qos.cpp; the Jazzy/Kilted format), not from cropnav's
encoder (robot_agent/ros2): it parses what rmw_zenoh would parse, and speaks
as an rmw_zenoh node would.

Grammar (design.md, "Graph Cache" and "Topic and Service name mapping")::

    data key:  <domain_id>/<fully_qualified_name>/<type_name>/<type_hash>
    node:      @ros2_lv/<domain_id>/<session_id>/<node_id>/<node_id>/NN/<mangled_enclave>/<mangled_namespace>/<node_name>
    endpoint:  @ros2_lv/<domain_id>/<session_id>/<node_id>/<entity_id>/<MP|MS|SS|SC>/<mangled_enclave>/
               <mangled_namespace>/<node_name>/<mangled_qualified_name>/<type_name>/<type_hash>/<qos>
    mangled:   every '/' replaced by '%'
    type_name: the DDS name, e.g. std_msgs::msg::dds_::String_
    qos:       <reliability>:<durability>:<history>,<depth>:<deadline sec>,<nsec>:<lifespan sec>,<nsec>:
               <liveliness>,<lease sec>,<nsec>   (an empty field is rmw_zenoh's default:
               reliable, volatile, keep_last, 42, infinite, automatic, infinite)
    attachment (AttachmentData::serialize_to_zbytes, zenoh::ext::Serializer):
               int64 sequence_number, int64 source_timestamp, std::array<uint8_t, 16> source_gid
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
import threading
import time

import zenoh
import zenoh.ext
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

JAZZY = get_typestore(Stores.ROS2_JAZZY)
DEFAULT_QOS = {"reliability": 1, "durability": 2, "history": 1, "depth": 42}  # qos.cpp

TOKEN = re.compile(
    r"^@ros2_lv/(?P<domain>\d+)/(?P<zid>[0-9a-f]+)/(?P<nid>\d+)/(?P<id>\d+)/(?P<kind>NN|MP|MS|SS|SC)"
    r"/(?P<enclave>[^/]+)/(?P<namespace>[^/]+)/(?P<node>[^/]+)"
    r"(?:/(?P<topic>[^/]+)/(?P<type>[^/]+)/(?P<hash>[^/]+)/(?P<qos>[^/]+))?$"
)
QOS = re.compile(r"^(\d*):(\d*):(\d*),(\d*):(\d*),(\d*):(\d*),(\d*):(\d*),(\d*),(\d*)$")


def demangle(s: str) -> str:
    return s.replace("%", "/")


def dds_name(typename: str) -> str:
    pkg, kind, name = typename.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


@dataclasses.dataclass
class Entity:
    kind: str
    domain: int
    zid: str
    namespace: str
    node: str
    enclave: str
    topic: str | None = None
    dds_type: str | None = None
    type_hash: str | None = None
    qos: dict | None = None


def parse_token(key: str) -> Entity:
    m = TOKEN.match(key)
    assert m, f"not an rmw_zenoh liveliness token: {key}"
    e = Entity(
        kind=m["kind"],
        domain=int(m["domain"]),
        zid=m["zid"],
        namespace=demangle(m["namespace"]),
        node=demangle(m["node"]),
        enclave=demangle(m["enclave"]),
    )
    if m["kind"] != "NN":
        assert m["topic"], key
        q = QOS.match(m["qos"])
        assert q, f"bad qos {m['qos']}"
        rel, dur, hist, depth = (int(x) if x else None for x in q.groups()[:4])
        assert all(x == "" for x in q.groups()[4:8]) and q.group(9) == "", "deadline/lifespan/liveliness default"
        e.topic, e.dds_type, e.type_hash = demangle(m["topic"]), demangle(m["type"]), demangle(m["hash"])
        e.qos = {
            "reliability": rel or DEFAULT_QOS["reliability"],
            "durability": dur or DEFAULT_QOS["durability"],
            "history": hist or DEFAULT_QOS["history"],
            "depth": DEFAULT_QOS["depth"] if depth is None else depth,
        }
    else:
        assert m["topic"] is None
    return e


def decode_attachment(data: bytes) -> tuple[int, int, bytes]:
    """With zenoh-ext's own deserialiser, the one rmw_zenoh's serialiser pairs with."""
    seq, stamp, gid = zenoh.ext.z_deserialize(
        tuple[zenoh.ext.Int64, zenoh.ext.Int64, list[zenoh.ext.UInt8]], zenoh.ZBytes(data)
    )
    return int(seq), int(stamp), bytes(gid)


def encode_attachment(seq: int, gid: bytes) -> bytes:
    return zenoh.ext.z_serialize(
        (zenoh.ext.Int64(seq), zenoh.ext.Int64(time.time_ns()), [zenoh.ext.UInt8(b) for b in gid])
    ).to_bytes()


# --- type hashes, services by hand (REP 2016; .msg char is IDL uint8) ---------------------


def _f(name, tid, cap=0, nested=""):
    return {"name": name, "type": {"type_id": tid, "capacity": cap, "string_capacity": 0, "nested_type_name": nested}}


_SRV_FIELDS = {  # the fields of the services cropnav offers, as their .srv files say
    "std_srvs/srv/Trigger": ([], [("success", 15), ("message", 17)]),
    "cropnav_msgs/srv/SetMode": ([("mode", 17), ("client", 17)], [("ok", 15), ("message", 17)]),
    "cropnav_msgs/srv/Reset": ([("use_seed", 15), ("world_seed", 7)], [("ok", 15), ("message", 17)]),
    "cropnav_msgs/srv/Recording": ([("start", 15), ("label", 17)], [("ok", 15), ("message", 17)]),
    "example_interfaces/srv/AddTwoInts": ([("a", 8), ("b", 8)], [("sum", 8)]),
}


def _msg_struct(typename):
    """A message's type description and its references, from rosbags' hash input."""
    out = {}

    def walk(t):
        if t in out:
            return
        consts, fields = JAZZY.fielddefs[t]
        desc = []
        for name, d in fields:
            kind, rest = d
            if kind == 2:  # nested
                walk(rest)
                desc.append(_f(name, 1, 0, rest))
            elif kind == 1:
                ids = {"uint32": 7, "int32": 6, "string": 17, "float64": 11, "uint8": 3, "bool": 15}
                desc.append(_f(name, ids[rest[0]]))
            else:
                raise NotImplementedError(name)
        out[t] = {"type_name": t, "fields": desc}

    walk(typename)
    return out


def service_hash(srv: str) -> str:
    if srv == "cropnav_msgs/srv/Goal":  # geometry_msgs/PointStamped goal
        req_fields, nested = (
            [_f("goal", 1, 0, "geometry_msgs/msg/PointStamped")],
            _msg_struct("geometry_msgs/msg/PointStamped"),
        )
        resp_fields = [_f("ok", 15), _f("message", 17)]
    else:
        req, resp = _SRV_FIELDS[srv]
        req_fields = [_f(n, t) for n, t in req] or [_f("structure_needs_at_least_one_member", 3)]
        resp_fields = [_f(n, t) for n, t in resp]
        nested = {}
    R, S, E = f"{srv}_Request", f"{srv}_Response", f"{srv}_Event"
    refs = {
        **nested,
        R: {"type_name": R, "fields": req_fields},
        S: {"type_name": S, "fields": resp_fields},
        E: {
            "type_name": E,
            "fields": [
                _f("info", 1, 0, "service_msgs/msg/ServiceEventInfo"),
                _f("request", 97, 1, R),
                _f("response", 97, 1, S),
            ],
        },
        "builtin_interfaces/msg/Time": {
            "type_name": "builtin_interfaces/msg/Time",
            "fields": [_f("sec", 6), _f("nanosec", 7)],
        },
        "service_msgs/msg/ServiceEventInfo": {
            "type_name": "service_msgs/msg/ServiceEventInfo",
            "fields": [
                _f("event_type", 3),
                _f("stamp", 1, 0, "builtin_interfaces/msg/Time"),
                _f("client_gid", 48 + 3, 16),  # char[16]: uint8 in IDL
                _f("sequence_number", 8),
            ],
        },
    }
    main = {
        "type_name": srv,
        "fields": [_f("request_message", 1, 0, R), _f("response_message", 1, 0, S), _f("event_message", 1, 0, E)],
    }
    text = json.dumps({"type_description": main, "referenced_type_descriptions": [refs[k] for k in sorted(refs)]})
    return "RIHS01_" + hashlib.sha256(text.encode()).hexdigest()


def cropnav_store():
    """Jazzy plus cropnav's and ackermann's .msg files (read from the package folder)."""
    from cropnav.robot_agent.wire import _types

    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for path in sorted(_types.MSG_DIR.glob("*/msg/*.msg")):
        types.update(get_types_from_msg(path.read_text(), f"{path.parent.parent.name}/msg/{path.stem}"))
    store.register(types)
    return store


# --- a peer -------------------------------------------------------------------------------


def router(port: int) -> zenoh.Session:
    """A Zenoh router on loopback, standing in for rmw_zenohd."""
    cfg = {
        "mode": "router",
        "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": True}},
    }
    return zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))


def peer(port: int) -> zenoh.Session:
    """A session configured as rmw_zenoh's default one: a peer connecting to the router."""
    cfg = {
        "mode": "peer",
        "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
        "listen": {"endpoints": ["tcp/127.0.0.1:0"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": True}},
    }
    return zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))


class Graph:
    """The graph cache: every liveliness token under @ros2_lv/<domain>/**."""

    def __init__(self, session: zenoh.Session, domain: int = 0):
        self.tokens: set[str] = set()
        self._lock = threading.Lock()

        def on(sample):
            with self._lock:
                key = str(sample.key_expr)
                if sample.kind == zenoh.SampleKind.PUT:
                    self.tokens.add(key)
                else:
                    self.tokens.discard(key)

        self._sub = session.liveliness().declare_subscriber(f"@ros2_lv/{domain}/**", on, history=True)

    def entities(self) -> list[Entity]:
        with self._lock:
            return [parse_token(t) for t in sorted(self.tokens)]

    def close(self):
        self._sub.undeclare()


class RosEndpoint:
    """Publisher, subscription and service client as an rmw_zenoh node makes them."""

    def __init__(self, session: zenoh.Session, *, node: str, namespace: str = "/", domain: int = 0):
        self.s, self.node, self.ns, self.domain = session, node, namespace, domain
        self.zid = str(session.zid())
        self._n = 0
        self._keep = []
        self._token("NN")

    def _token(self, kind, topic=None, typ=None, h=None, qos="::,10:,:,:,,"):
        eid = 0 if kind == "NN" else len(self._keep) + 1
        parts = ["@ros2_lv", str(self.domain), self.zid, "0", str(eid), kind, "%", self.ns.replace("/", "%"), self.node]
        if topic:
            parts += [topic.replace("/", "%"), typ, h, qos]
        key = "/".join(parts)
        self._keep.append(self.s.liveliness().declare_token(key))
        return key

    def key(self, name, typ, h):
        return f"{self.domain}/{name.strip('/')}/{typ}/{h}"

    def publisher(self, name, typename):
        typ, h = dds_name(typename), cropnav_store().hash_rihs01(typename)
        token = self._token("MP", name, typ, h)
        pub = self.s.declare_publisher(self.key(name, typ, h))
        self._keep.append(pub)
        gid = hashlib.md5(token.encode()).digest()
        seq = iter(range(1, 1 << 62))
        return lambda cdr: pub.put(cdr, attachment=encode_attachment(next(seq), gid))

    def latched_publisher(self, name, typename, *, depth=1):
        """A transient local publisher (tf2's static broadcaster: depth 1), as
        rmw_publisher_data.cpp makes one: an advanced publisher with publisher
        detection, a cache of ``depth`` samples and, being reliable, sample miss
        detection by sporadic heartbeats every 500 ms; congestion control drop."""
        typ, h = dds_name(typename), cropnav_store().hash_rihs01(typename)
        token = self._token("MP", name, typ, h, qos=f":1:,{depth}:,:,:,,")
        pub = zenoh.ext.declare_advanced_publisher(
            self.s,
            self.key(name, typ, h),
            cache=zenoh.ext.CacheConfig(depth),
            publisher_detection=True,
            sample_miss_detection=zenoh.ext.MissDetectionConfig(sporadic_heartbeat=0.5),
            congestion_control=zenoh.CongestionControl.DROP,
        )
        self._keep.append(pub)
        gid = hashlib.md5(token.encode()).digest()
        seq = iter(range(1, 1 << 62))
        return lambda cdr: pub.put(cdr, attachment=encode_attachment(next(seq), gid))

    def subscribe(self, name, typename, callback, *, hash_=None):
        typ, h = dds_name(typename), hash_ or cropnav_store().hash_rihs01(typename)
        self._token("MS", name, typ, h)
        sub = self.s.declare_subscriber(
            self.key(name, typ, h),
            lambda sample: callback(sample.payload.to_bytes(), sample.attachment, str(sample.key_expr)),
        )
        self._keep.append(sub)
        return sub

    def call(self, name, srv, request_cdr, *, timeout=5.0):
        """``ros2 service call``: the response CDR and the reply's attachment."""
        typ, h = dds_name(srv), service_hash(srv)
        token = self._token("SC", name, typ, h)
        gid = hashlib.md5(token.encode()).digest()
        self._n += 1
        replies = self.s.get(
            self.key(name, typ, h),
            payload=request_cdr,
            attachment=encode_attachment(self._n, gid),
            target=zenoh.QueryTarget.ALL_COMPLETE,
            timeout=timeout,
        )
        for reply in replies:
            assert reply.ok is not None, reply.err.payload.to_string()
            return reply.ok.payload.to_bytes(), decode_attachment(reply.ok.attachment.to_bytes()), (self._n, gid)
        raise TimeoutError(f"no reply from {name}")

    def close(self):
        for item in reversed(self._keep):
            try:
                item.undeclare()
            except Exception:  # noqa: BLE001
                pass
