"""The agent on the bus: its publishers, the teleop subscription, and requests handed to its loop.

The agent's state belongs to the thread that steps it. A request that
arrives over the bus (set_mode, estop, release, goal, reset, recording) is
queued by the bus thread and run by the loop at its next tick
(:meth:`BusAdapter.drain`); the bus thread waits for the reply (at most
``request_timeout``). A request on the loop's own thread runs at once. Once
the loop has stopped, or the agent is closing, requests get an error reply
instead of racing with the shutdown.
"""

from __future__ import annotations

import concurrent.futures
import logging
import queue
import threading
from collections.abc import Callable
from typing import Any

from .wire import TOPICS, Bus, Reply, Service

__all__ = ["BusAdapter"]

log = logging.getLogger(__name__)


class BusAdapter:
    """Declares the agent's topics and services on ``bus``; ``handlers`` answer the services."""

    def __init__(
        self,
        bus: Bus,
        *,
        handlers: dict[Service, Callable[[Any], Reply]],
        on_teleop: Callable[[Any], None],
        request_timeout: float,
    ):
        self.request_timeout = request_timeout
        self.loop_thread: int | None = None  # the thread that steps the agent, while it runs
        self.accepting = True  # False once the loop has stopped or the agent closes
        self._requests: queue.SimpleQueue = queue.SimpleQueue()
        self._pubs = {topic.name: bus.publisher(topic) for topic in TOPICS.all() if topic is not TOPICS.CMD_TELEOP}
        self._teleop = bus.subscribe(TOPICS.CMD_TELEOP, on_teleop)
        self._servers = [bus.serve(service, self._queued(handler)) for service, handler in handlers.items()]

    @property
    def malformed_teleop(self) -> int:
        """Teleop payloads that did not decode (dropped by the subscription)."""
        return self._teleop.malformed if self._teleop is not None else 0

    def publish(self, topic: Any, message: Any) -> None:
        pub = self._pubs.get(topic.name)
        if pub is not None:
            pub.put(message)

    def _queued(self, handler: Callable[[Any], Reply]) -> Callable[[Any], Reply]:
        """``handler`` run by the loop's next :meth:`drain`, its reply awaited."""

        def run(request: Any) -> Reply:
            if not self.accepting:
                return Reply.error("the agent is shutting down")
            if self.loop_thread == threading.get_ident():
                return handler(request)
            future: concurrent.futures.Future = concurrent.futures.Future()
            self._requests.put((handler, request, future))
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
                future.set_result(handler(request))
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
