"""Typed publish, subscribe and request/reply over a Zenoh session.

Callers hand in and get back message objects; only this module and the log
recorder see bytes. A payload that does not decode is logged, counted and
dropped: one bad sender never stops a subscriber.

A controller's driving messages carry a signature in their Zenoh attachment
(``capability=`` on :meth:`Publisher.put` and :meth:`Bus.request`, see
:mod:`._auth`); the agent's side asks for it with ``signed=True`` and gets a
:class:`~._auth.Signed` beside each message.
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import zenoh

from ..reply import Reply  # below the mode rules that decide replies and this bus that carries them
from ._auth import Signed, bus_secret, identity_key_from_secret, sign
from ._config import open_session
from ._topics import DEFAULT_ROBOT, Service, Topic
from ._types import deserialize, msg_type, serialize, typestore

__all__ = [
    "Bus",
    "Publisher",
    "Subscription",
    "Reply",
    "Server",
    "FROM_ENV",
    "control_request",
    "identify_request",
    "warm",
]

log = logging.getLogger(__name__)

REPLY_TYPE = "cropnav_msgs/msg/Reply"


def warm(*typenames: str) -> None:
    """Generate the CDR codecs of ``typenames`` now. rosbags builds its typestore
    (~1 s) and each type's code (5-30 ms, 10x that under load) at first use: on
    the first message that would happen on Zenoh's receive thread, which then
    holds up every topic of the link (measured: the first frame 345 ms, the IMU
    behind it 250 ms). Declaring a publisher, subscription or server calls this."""
    store = typestore()
    for name in typenames:
        store.get_msgdef(name)


class _FromEnv:
    def __repr__(self) -> str:
        return "FROM_ENV"


#: ``Bus(secret=FROM_ENV)`` (the default): the bus secret from the environment, if any (``._auth.bus_secret``).
FROM_ENV: Any = _FromEnv()


class Publisher:
    """Publishes messages of one topic's type."""

    def __init__(self, publisher: zenoh.Publisher, topic: Topic, signer: Callable[[str, str, bytes], bytes]):
        self._publisher = publisher
        self.topic = topic
        self.sent = 0
        self._signer = signer
        self._key = str(publisher.key_expr)

    def put(self, message: Any, *, capability: str | None = None) -> None:
        """Publish ``message``; with ``capability``, signed by its holder."""
        payload = _encode(message, self.topic.typename)
        if capability is None:
            self._publisher.put(payload)
        else:
            self._publisher.put(payload, attachment=self._signer(capability, self._key, payload))
        self.sent += 1


class Subscription:
    """Delivers decoded messages of one topic to a callback, and keeps the latest.

    ``received`` counts good messages, ``malformed`` payloads that did not
    decode, ``errors`` exceptions raised by the callback.
    """

    def __init__(self, topic: Topic, callback: Callable[..., None] | None, *, signed: bool = False):
        self.topic = topic
        self._callback = callback
        self._signed = signed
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
        payload = sample.payload.to_bytes()
        try:
            message = deserialize(payload, self.topic.typename)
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
                if self._signed:
                    attachment = sample.attachment
                    signed = Signed.of(
                        str(sample.key_expr), payload, None if attachment is None else attachment.to_bytes()
                    )
                    self._callback(message, signed)
                else:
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

    def __init__(self, service: Service, handler: Callable[..., Reply], *, signed: bool = False):
        self.service = service
        self._handler = handler
        self._signed = signed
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
        data = payload.to_bytes()
        try:
            request = deserialize(data, self.service.typename)
        except Exception as exc:  # noqa: BLE001
            self.malformed += 1
            return Reply.error(f"malformed request on {self.service.name}: expected a {self.service.typename} ({exc})")
        self.handled += 1
        try:
            if self._signed:
                attachment = query.attachment
                signed = Signed.of(str(query.key_expr), data, None if attachment is None else attachment.to_bytes())
                reply = self._handler(request, signed)
            else:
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

    ``secret``: the bus secret (Zenoh usrpwd on; required beyond loopback);
    by default the environment's (``$CROPNAV_BUS_SECRET`` or the file in
    ``$CROPNAV_BUS_SECRET_FILE``), None for none.
    """

    def __init__(
        self,
        *,
        listen: Sequence[str] = (),
        connect: Sequence[str] = (),
        robot: str = DEFAULT_ROBOT,
        secret: str | None = FROM_ENV,
    ):
        self.robot = robot
        self.listen, self.connect = list(listen), list(connect)
        secret = bus_secret() if secret is FROM_ENV else secret
        self.authenticated = secret is not None  # usrpwd on
        # the key of the agent's identity proof, when the bus has a secret (else the agent's own key)
        self.identity_key: bytes | None = None if secret is None else identity_key_from_secret(secret)
        self._session = open_session(listen=listen, connect=connect, secret=secret)
        warm(REPLY_TYPE)  # the typestore too, here rather than on the first message (see warm)
        self.zid = str(self._session.info.zid())
        self._closeables: list[Any] = []
        self._counter = itertools.count(1)  # signatures' counters: strictly increasing (next() is atomic)

    def peers(self) -> set[str]:
        """The Zenoh ids of the sessions linked to this one now."""
        try:
            return {str(z) for z in self._session.info.peers_zid()}
        except Exception:  # noqa: BLE001 - a closed session has none
            return set()

    def _sign(self, capability: str, key: str, payload: bytes) -> bytes:
        return sign(capability, key=key, counter=next(self._counter), payload=payload)

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def publisher(self, topic: Topic) -> Publisher:
        warm(topic.typename)
        pub = Publisher(self._session.declare_publisher(topic.key(self.robot)), topic, self._sign)
        self._closeables.append(pub._publisher)
        return pub

    def subscribe(
        self, topic: Topic, callback: Callable[..., None] | None = None, *, signed: bool = False
    ) -> Subscription:
        """Decode every message of ``topic``; ``callback`` (if any) runs on Zenoh's
        thread, so keep it short. The subscription also keeps the latest message.
        ``signed``: the callback gets ``(message, Signed)``."""
        warm(topic.typename)
        sub = Subscription(topic, callback, signed=signed)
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

    def serve(self, service: Service, handler: Callable[..., Reply], *, signed: bool = False) -> Server:
        """Answer requests of ``service`` with ``handler(request) -> Reply``
        (``signed``: ``handler(request, Signed)``). A malformed request, or a
        handler that raises, gets an error reply."""
        warm(service.typename, REPLY_TYPE)  # the request it decodes and the reply it encodes
        server = Server(service, handler, signed=signed)
        server._queryable = self._session.declare_queryable(
            service.key(self.robot), zenoh.handlers.Callback(server._on_query, indirect=False)
        )
        self._closeables.append(server)
        return server

    def request(self, service: Service, message: Any, *, timeout: float = 2.0, capability: str | None = None) -> Reply:
        """Send a request and wait for its reply; no answer in time is an error reply.
        ``capability``: signed as the controller that holds it."""
        key = service.key(self.robot)
        warm(service.typename, REPLY_TYPE)  # a no-op after the first
        payload = _encode(message, service.typename)
        attachment = None if capability is None else self._sign(capability, key, payload)
        replies = self._session.get(key, payload=payload, timeout=timeout, attachment=attachment)
        for reply in replies:
            if reply.ok is not None:
                try:
                    msg = deserialize(reply.ok.payload.to_bytes(), REPLY_TYPE)
                except Exception as exc:  # noqa: BLE001
                    return Reply.error(f"malformed reply from {key}: {exc}")
                return Reply(bool(msg.ok), str(msg.message), str(msg.data))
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
    return msg_type(REPLY_TYPE)(ok=bool(reply.ok), message=str(reply.message), data=str(reply.data))


def control_request(action: str, *, client: str = "") -> Any:
    """A cropnav_msgs/msg/Control: take (as ``client``), renew or release."""
    return msg_type("cropnav_msgs/msg/Control")(action=action, client=client)


def identify_request(nonce: str) -> Any:
    return msg_type("cropnav_msgs/msg/Identify")(nonce=nonce)
