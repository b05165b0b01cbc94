"""The agent on the bus: its publishers, the teleop subscription, and requests handed to its loop.

The agent's state belongs to the thread that steps it. A request that
arrives over the bus (set_mode, estop, release, goal, reset, recording) is
queued by the bus thread and run by the loop at its next tick
(:meth:`BusAdapter.drain`); the bus thread waits for the reply (at most
``request_timeout``). A request on the loop's own thread runs at once. Once
the loop has stopped, or the agent is closing, requests get an error reply
instead of racing with the shutdown.

Every request and teleop command reaches the agent with the
``wire.Signed`` of its attachment (who may drive is the agent's to judge).
``immediate`` handlers (srv/identify, which reads no agent state) answer on
the bus thread. Without a bus secret, the adapter makes the agent's per-run
identity key and leaves it for this user's dashboards beside each loopback
endpoint it listens on (``wire.agent_key_path``); it removes them on close.
"""

from __future__ import annotations

import concurrent.futures
import logging
import queue
import secrets
import threading
from collections.abc import Callable
from typing import Any

from .wire import TOPICS, Bus, Reply, Service, remove_agent_key, write_agent_key

__all__ = ["BusAdapter"]

log = logging.getLogger(__name__)


class BusAdapter:
    """Declares the agent's topics and services on ``bus``; ``handlers`` answer the services."""

    def __init__(
        self,
        bus: Bus,
        *,
        handlers: dict[Service, Callable[[Any, Any], Reply]],
        on_teleop: Callable[[Any, Any], None],
        request_timeout: float,
        immediate: dict[Service, Callable[[Any, Any], Reply]] | None = None,
    ):
        self.request_timeout = request_timeout
        self.zid = bus.zid
        # the identity proof's key: from the bus secret, else this run's own, left for the dashboards
        self.identity_key = bus.identity_key or secrets.token_bytes(32)
        self.identity_source = "bus secret" if bus.identity_key else "agent key"
        self.key_files: dict[str, Any] = {}
        if bus.identity_key is None:
            for endpoint in bus.listen:
                path = write_agent_key(endpoint, self.identity_key)
                if path is not None:
                    self.key_files[endpoint] = path
                else:
                    log.warning("no agent key file for %s: dashboards cannot verify this agent there", endpoint)
        self.loop_thread: int | None = None  # the thread that steps the agent, while it runs
        self.accepting = True  # False once the loop has stopped or the agent closes
        self._requests: queue.SimpleQueue = queue.SimpleQueue()
        self._pubs = {topic.name: bus.publisher(topic) for topic in TOPICS.all() if topic is not TOPICS.CMD_TELEOP}
        self._teleop = bus.subscribe(TOPICS.CMD_TELEOP, on_teleop, signed=True)
        self._servers = [bus.serve(service, self._queued(h), signed=True) for service, h in handlers.items()]
        self._servers += [bus.serve(service, h, signed=True) for service, h in (immediate or {}).items()]

    @property
    def malformed_teleop(self) -> int:
        """Teleop payloads that did not decode (dropped by the subscription)."""
        return self._teleop.malformed if self._teleop is not None else 0

    def publish(self, topic: Any, message: Any) -> None:
        pub = self._pubs.get(topic.name)
        if pub is not None:
            pub.put(message)

    def _queued(self, handler: Callable[[Any, Any], Reply]) -> Callable[[Any, Any], Reply]:
        """``handler`` run by the loop's next :meth:`drain`, its reply awaited."""

        def run(request: Any, signed: Any) -> Reply:
            if not self.accepting:
                return Reply.error("the agent is shutting down")
            if self.loop_thread == threading.get_ident():
                return handler(request, signed)
            future: concurrent.futures.Future = concurrent.futures.Future()
            self._requests.put((handler, (request, signed), future))
            try:
                return future.result(timeout=self.request_timeout)
            except concurrent.futures.TimeoutError:
                return Reply.error(f"the agent did not answer within {self.request_timeout:g} s")

        return run

    def drain(self) -> None:
        """Run the queued requests (the loop's thread)."""
        while True:
            try:
                handler, request, future = self._requests.get_nowait()
            except queue.Empty:
                return
            try:
                future.set_result(handler(*request))
            except Exception as exc:  # noqa: BLE001 - report it to the asker, keep driving
                log.exception("request failed")
                future.set_result(Reply.error(f"internal error: {exc}"))

    def close(self) -> None:
        """Refuse what is still queued, withdraw the services, the subscription and the publishers."""
        self.accepting = False
        while True:
            try:
                _, _, future = self._requests.get_nowait()
            except queue.Empty:
                break
            future.set_result(Reply.error("the agent is shutting down"))
        for item in [*self._servers, self._teleop]:
            if item is not None:
                item.close()
        for pub in self._pubs.values():
            try:
                pub._publisher.undeclare()
            except Exception:  # noqa: BLE001 - the bus may be closed already
                pass
        self._servers, self._teleop, self._pubs = [], None, {}
        for endpoint in list(self.key_files):
            remove_agent_key(endpoint, self.identity_key)
        self.key_files.clear()
