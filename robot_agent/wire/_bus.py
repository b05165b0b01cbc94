"""Typed publish, subscribe and request/reply over a Zenoh session.

Callers hand in and get back message objects; only this module and the log
recorder see bytes. A payload that does not decode is logged, counted and
dropped: one bad sender never stops a subscriber.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import zenoh

from ..reply import Reply  # below the mode rules that decide replies and this bus that carries them
from ._config import open_session
from ._topics import DEFAULT_ROBOT, Service, Topic
from ._types import deserialize, msg_type, serialize

__all__ = ["Bus", "Publisher", "Subscription", "Reply", "Server"]

log = logging.getLogger(__name__)

REPLY_TYPE = "cropnav_msgs/msg/Reply"


class Publisher:
    """Publishes messages of one topic's type."""

    def __init__(self, publisher: zenoh.Publisher, topic: Topic):
        self._publisher = publisher
        self.topic = topic
        self.sent = 0

    def put(self, message: Any) -> None:
        self._publisher.put(_encode(message, self.topic.typename))
        self.sent += 1


class Subscription:
    """Delivers decoded messages of one topic to a callback, and keeps the latest.

    ``received`` counts good messages, ``malformed`` payloads that did not
    decode, ``errors`` exceptions raised by the callback.
    """

    def __init__(self, topic: Topic, callback: Callable[[Any], None] | None):
        self.topic = topic
        self._callback = callback
        self._lock = threading.Lock()
        self.received = 0
        self.malformed = 0
        self.errors = 0
        self._latest: Any = None
        self._latest_time: float | None = None
        self._subscriber: zenoh.Subscriber | None = None

    @property
    def latest(self) -> Any:
        """The last good message, or None."""
        return self._latest

    @property
    def latest_age(self) -> float:
        """Seconds (monotonic) since the last good message; inf when none came."""
        t = self._latest_time
        return float("inf") if t is None else time.monotonic() - t

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            message = deserialize(sample.payload.to_bytes(), self.topic.typename)
        except Exception as exc:  # noqa: BLE001 - any decode failure is a malformed payload
            with self._lock:
                self.malformed += 1
                count = self.malformed
            if count <= 10 or count % 1000 == 0:
                log.warning(
                    "malformed %s payload on %s (%d so far): %s", self.topic.typename, sample.key_expr, count, exc
                )
            return
        with self._lock:
            self.received += 1
            self._latest = message
            self._latest_time = time.monotonic()
        if self._callback is not None:
            try:
                self._callback(message)
            except Exception:  # noqa: BLE001 - a failing consumer must not kill the bus thread
                self.errors += 1
                log.exception("subscriber callback for %s failed", self.topic.name)

    def close(self) -> None:
        if self._subscriber is not None:
            self._subscriber.undeclare()
            self._subscriber = None


class Server:
    """Answers one request type; see :meth:`Bus.serve`."""

    def __init__(self, service: Service, handler: Callable[[Any], Reply]):
        self.service = service
        self._handler = handler
        self.handled = 0
        self.malformed = 0
        self._queryable: zenoh.Queryable | None = None

    def _on_query(self, query: zenoh.Query) -> None:
        reply = self._answer(query)
        try:
            query.reply(query.key_expr, _encode(_reply_msg(reply), REPLY_TYPE))
        except Exception:  # noqa: BLE001 - the asker may have gone
            log.exception("could not reply on %s", query.key_expr)
        finally:
            # Dropping the query sends the final answer; left to the garbage
            # collector (a traceback can keep it alive) the asker times out.
            query.drop()

    def _answer(self, query: zenoh.Query) -> Reply:
        payload = query.payload
        if payload is None:
            self.malformed += 1
            return Reply.error(f"empty request on {self.service.name}: expected a {self.service.typename}")
        try:
            request = deserialize(payload.to_bytes(), self.service.typename)
        except Exception as exc:  # noqa: BLE001
            self.malformed += 1
            return Reply.error(f"malformed request on {self.service.name}: expected a {self.service.typename} ({exc})")
        self.handled += 1
        try:
            reply = self._handler(request)
        except Exception as exc:  # noqa: BLE001 - report, never crash the agent
            log.exception("handler for %s failed", self.service.name)
            return Reply.error(f"internal error in {self.service.name}: {exc}")
        if not isinstance(reply, Reply):
            return Reply.error(f"internal error in {self.service.name}: handler returned {type(reply).__name__}")
        return reply

    def close(self) -> None:
        if self._queryable is not None:
            self._queryable.undeclare()
            self._queryable = None


class Bus:
    """A Zenoh session speaking the wire interface of one robot.

    The agent listens (``listen=[DEFAULT_ENDPOINT]``); everything else connects
    (``connect=[DEFAULT_ENDPOINT]``). Use as a context manager, or call
    :meth:`close`: an open session keeps threads alive.
    """

    def __init__(
        self,
        *,
        listen: Sequence[str] = (),
        connect: Sequence[str] = (),
        robot: str = DEFAULT_ROBOT,
    ):
        self.robot = robot
        self._session = open_session(listen=listen, connect=connect)
        self._closeables: list[Any] = []

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def publisher(self, topic: Topic) -> Publisher:
        pub = Publisher(self._session.declare_publisher(topic.key(self.robot)), topic)
        self._closeables.append(pub._publisher)
        return pub

    def subscribe(self, topic: Topic, callback: Callable[[Any], None] | None = None) -> Subscription:
        """Decode every message of ``topic``; ``callback`` (if any) runs on Zenoh's
        thread, so keep it short. The subscription also keeps the latest message."""
        sub = Subscription(topic, callback)
        sub._subscriber = self._session.declare_subscriber(
            topic.key(self.robot), zenoh.handlers.Callback(sub._on_sample, indirect=False)
        )
        self._closeables.append(sub)
        return sub

    def subscribe_raw(self, topic: Topic, callback: Callable[[bytes, float], None]) -> zenoh.Subscriber:
        """Deliver ``(cdr_bytes, receive_time)`` undecoded: for the recorder, which
        stores payloads as they came."""

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                callback(sample.payload.to_bytes(), time.time())
            except Exception:  # noqa: BLE001
                log.exception("raw subscriber for %s failed", topic.name)

        sub = self._session.declare_subscriber(
            topic.key(self.robot), zenoh.handlers.Callback(on_sample, indirect=False)
        )
        self._closeables.append(sub)
        return sub

    def serve(self, service: Service, handler: Callable[[Any], Reply]) -> Server:
        """Answer requests of ``service`` with ``handler(request) -> Reply``. A
        malformed request, or a handler that raises, gets an error reply."""
        server = Server(service, handler)
        server._queryable = self._session.declare_queryable(
            service.key(self.robot), zenoh.handlers.Callback(server._on_query, indirect=False)
        )
        self._closeables.append(server)
        return server

    def request(self, service: Service, message: Any, *, timeout: float = 2.0) -> Reply:
        """Send a request and wait for its reply; no answer in time is an error reply."""
        key = service.key(self.robot)
        replies = self._session.get(key, payload=_encode(message, service.typename), timeout=timeout)
        for reply in replies:
            if reply.ok is not None:
                try:
                    msg = deserialize(reply.ok.payload.to_bytes(), REPLY_TYPE)
                except Exception as exc:  # noqa: BLE001
                    return Reply.error(f"malformed reply from {key}: {exc}")
                return Reply(bool(msg.ok), str(msg.message))
            return Reply.error(f"error from {key}: {reply.err.payload.to_string()}")
        return Reply.error(f"no reply from {key} within {timeout:g} s (is the agent running?)")

    def close(self) -> None:
        for item in reversed(self._closeables):
            try:
                if hasattr(item, "close"):
                    item.close()
                else:
                    item.undeclare()
            except Exception:  # noqa: BLE001 - closing twice is fine
                pass
        self._closeables.clear()
        if not self._session.is_closed():
            self._session.close()


def _encode(message: Any, typename: str) -> bytes:
    actual = getattr(message, "__msgtype__", None)
    if actual != typename:
        raise TypeError(f"expected a {typename} message, got {actual or type(message).__name__}")
    return serialize(message, typename)


def _reply_msg(reply: Reply) -> Any:
    return msg_type(REPLY_TYPE)(ok=bool(reply.ok), message=str(reply.message))
