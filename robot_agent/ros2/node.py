"""One ROS 2 node on rmw_zenoh: a Zenoh session that publishes, subscribes and
serves the way rmw_zenoh_cpp does, with the liveliness tokens that make
``ros2 node/topic/service list`` see it.

Payloads are CDR bytes (with their encapsulation header, as rmw_zenoh sends
them); the callers encode and decode with :mod:`.types`.

The session is a peer that connects to the rmw_zenohd router (loopback TCP,
``tcp/127.0.0.1:7447`` by default), learns other peers by gossip through it
and listens on an ephemeral loopback port for them, as rmw_zenoh's default
session does; multicast scouting stays off.
"""

from __future__ import annotations

import concurrent.futures
import itertools
import json
import logging
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import zenoh
import zenoh.ext

from ..wire import config_dict
from .keys import LATCHED, SENSOR, SERVICE, Attachment, Durability, EntityKind, Qos, gid, liveliness_token, topic_key
from .types import dds_type, rihs01

__all__ = ["ROUTER", "Ros2Node", "ros2_config"]

log = logging.getLogger(__name__)

ROUTER = "tcp/127.0.0.1:7447"  # rmw_zenohd's default (ros2 run rmw_zenoh_cpp rmw_zenohd)


def ros2_config(*, connect: Sequence[str] = (ROUTER,), listen: Sequence[str] = ("tcp/127.0.0.1:0",)) -> dict:
    """An rmw_zenoh-style peer: the wire's loopback-only configuration, but with gossip
    on (rmw_zenoh's peers find each other through the router) and multicast off."""
    config = config_dict(listen=listen, connect=connect)
    config["scouting"]["gossip"] = {"enabled": True}
    return config


def _now_ns() -> int:
    return time.time_ns()


class Ros2Publisher:
    def __init__(self, node: Ros2Node, publisher: Any, token: Any, gid_: bytes, name: str):
        self._node, self._pub, self._token, self.gid, self.name = node, publisher, token, gid_, name
        self._seq = itertools.count(1)
        self._lock = threading.Lock()
        self.sent = 0

    def put(self, cdr: bytes) -> None:
        with self._lock:
            attachment = Attachment(sequence_number=next(self._seq), source_timestamp=_now_ns(), gid=self.gid)
            self._pub.put(cdr, attachment=attachment.encode())
            self.sent += 1

    def close(self) -> None:
        for item in (self._token, self._pub):
            try:
                item.undeclare()
            except Exception:  # noqa: BLE001 - closing twice is fine
                pass


class Ros2Node:
    """A node ``namespace/name`` on ROS domain ``domain``. Use as a context manager."""

    def __init__(
        self,
        name: str,
        *,
        namespace: str = "/",
        domain: int = 0,
        connect: Sequence[str] = (ROUTER,),
        listen: Sequence[str] = ("tcp/127.0.0.1:0",),
    ):
        self.name, self.namespace, self.domain = (
            name,
            namespace if namespace.startswith("/") else "/" + namespace,
            domain,
        )
        self._session = zenoh.open(zenoh.Config.from_json5(json.dumps(ros2_config(connect=connect, listen=listen))))
        self.zid = str(self._session.zid())
        self._ids = itertools.count(1)
        self._closeables: list[Any] = []
        self._workers = concurrent.futures.ThreadPoolExecutor(2, thread_name_prefix=f"ros2-{name}")
        self.tokens: list[str] = []
        self._token(kind=EntityKind.NODE)

    def __enter__(self) -> Ros2Node:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _token(self, **kw: Any) -> tuple[Any, str]:
        entity_id = 0 if kw["kind"] == EntityKind.NODE else next(self._ids)
        key = liveliness_token(
            domain=self.domain,
            zid=self.zid,
            node_id=0,
            entity_id=entity_id,
            namespace=self.namespace,
            node=self.name,
            **kw,
        )
        token = self._session.liveliness().declare_token(key)
        self._closeables.append(token)
        self.tokens.append(key)
        return token, key

    def _entity(self, kind: EntityKind, name: str, typename: str, qos: Qos) -> tuple[str, Any, str]:
        name = self.resolve(name)
        dds, h = dds_type(typename), rihs01(typename)
        token, token_key = self._token(kind=kind, topic=name, dds_type=dds, type_hash=h, qos=qos)
        return topic_key(self.domain, name, dds, h), token, token_key

    def resolve(self, name: str) -> str:
        """A fully qualified name: relative names are under the node's namespace."""
        if name.startswith("/"):
            return name
        return f"{self.namespace.rstrip('/')}/{name}"

    def publisher(self, name: str, typename: str, *, qos: Qos = SENSOR) -> Ros2Publisher:
        key, token, token_key = self._entity(EntityKind.PUBLISHER, name, typename, qos)
        if qos.durability == Durability.TRANSIENT_LOCAL:
            # rmw_zenoh's transient local: an advanced publisher whose cache late subscribers query
            pub = zenoh.ext.declare_advanced_publisher(
                self._session,
                key,
                cache=zenoh.ext.CacheConfig(qos.depth),
                publisher_detection=True,
                sample_miss_detection=zenoh.ext.MissDetectionConfig(sporadic_heartbeat=0.5),
            )
        else:
            pub = self._session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP)
        publisher = Ros2Publisher(self, pub, token, gid(token_key), name)
        self._closeables.append(publisher)
        return publisher

    def subscribe(
        self,
        name: str,
        typename: str,
        callback: Callable[[bytes, Attachment | None], None],
        *,
        qos: Qos = SENSOR,
    ) -> Any:
        """``callback(cdr, attachment)`` on Zenoh's thread for each sample."""
        key, token, _ = self._entity(EntityKind.SUBSCRIPTION, name, typename, qos)

        def on_sample(sample: zenoh.Sample) -> None:
            attachment = None
            if sample.attachment is not None:
                try:
                    attachment = Attachment.decode(sample.attachment.to_bytes())
                except ValueError:
                    log.debug("sample on %s with a foreign attachment", key)
            try:
                callback(sample.payload.to_bytes(), attachment)
            except Exception:  # noqa: BLE001 - a failing consumer must not kill Zenoh's thread
                log.exception("ROS 2 subscriber on %s failed", name)

        if qos.durability == Durability.TRANSIENT_LOCAL:
            sub = zenoh.ext.declare_advanced_subscriber(
                self._session,
                key,
                on_sample,
                history=zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=qos.depth),
                subscriber_detection=True,
            )
        else:
            sub = self._session.declare_subscriber(key, on_sample)
        self._closeables.append(sub)
        return sub

    def serve(self, name: str, srv_type: str, handler: Callable[[bytes], bytes], *, qos: Qos = SERVICE) -> Any:
        """A service server: ``handler(request_cdr) -> response_cdr``; the reply carries
        the request's sequence number and client GID, as rmw_zenoh's does."""
        key, token, _ = self._entity(EntityKind.SERVICE, name, srv_type, qos)

        def answer(query: zenoh.Query) -> None:
            try:
                if query.attachment is None or query.payload is None:
                    log.warning("request on %s without attachment or payload: dropped", name)
                    return
                request = Attachment.decode(query.attachment.to_bytes())
                response = handler(query.payload.to_bytes())
                reply = Attachment(sequence_number=request.sequence_number, source_timestamp=_now_ns(), gid=request.gid)
                query.reply(key, response, attachment=reply.encode())
            except Exception:  # noqa: BLE001 - the asker times out; the node goes on
                log.exception("service %s failed", name)
            finally:
                query.drop()

        def on_query(query: zenoh.Query) -> None:
            # off Zenoh's thread: a handler may itself wait on Zenoh (the agent's bus request)
            self._workers.submit(answer, query)

        queryable = self._session.declare_queryable(key, on_query, complete=True)
        self._closeables.append(queryable)
        return queryable

    def client(self, name: str, srv_type: str, *, qos: Qos = SERVICE) -> Ros2Client:
        key, token, token_key = self._entity(EntityKind.CLIENT, name, srv_type, qos)
        client = Ros2Client(self._session, key, gid(token_key))
        self._closeables.append(client)
        return client

    def close(self) -> None:
        for item in reversed(self._closeables):
            try:
                item.close() if isinstance(item, Ros2Publisher | Ros2Client) else item.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self._closeables.clear()
        self._workers.shutdown(wait=True, cancel_futures=True)
        if not self._session.is_closed():
            self._session.close()


class Ros2Client:
    def __init__(self, session: zenoh.Session, key: str, gid_: bytes):
        self._session, self.key, self.gid = session, key, gid_
        self._seq = itertools.count(1)

    def call(self, request_cdr: bytes, *, timeout: float = 5.0) -> bytes | None:
        """The response's CDR, or None without an answer in time."""
        attachment = Attachment(sequence_number=next(self._seq), source_timestamp=_now_ns(), gid=self.gid)
        replies = self._session.get(
            self.key,
            payload=request_cdr,
            attachment=attachment.encode(),
            target=zenoh.QueryTarget.ALL_COMPLETE,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=timeout,
        )
        for reply in replies:
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
        return None

    def close(self) -> None:
        pass


__all__ += ["LATCHED", "SENSOR", "Ros2Client", "Ros2Publisher"]
