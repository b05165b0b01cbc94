"""The operator's waypoint queue: navigate visits the points in order.

The agent knows one goal at a time, and says through its status when a run
ended (:mod:`dashboard.events`). The queue lives here, in the dashboard: "Go"
sends the first waypoint as the goal and asks for navigate; when the agent
reports arrival, the reached waypoint leaves the queue and the next one is
sent the same way, so the agent needs no request of its own for a list. A
failure, an e-stop, another mode or control changing hands pauses the queue
(the waypoints stay, "Go" goes on from the first one left).

A waypoint may carry a heading (rad, odom). The wire's goal is a point
(``geometry_msgs/PointStamped``), so the heading stays with the dashboard: it
is drawn on the page as an arrow at the goal and shown in the list; the agent
arrives at the point whatever its heading.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from cropnav.robot_agent.wire import Reply

from .events import Event

__all__ = ["MAX_WAYPOINTS", "Waypoint", "WaypointQueue"]

log = logging.getLogger(__name__)

MAX_WAYPOINTS = 50
SETTLE_S = 0.3  # statuses received this soon after the navigate reply may predate it


@dataclasses.dataclass(frozen=True)
class Waypoint:
    point: np.ndarray  # (3,) odom, m
    yaw: float | None = None  # heading in odom, rad

    def as_dict(self) -> dict[str, Any]:
        x, y, z = (round(float(c), 3) for c in self.point)
        return {"x": x, "y": y, "z": z, "yaw": None if self.yaw is None else round(float(self.yaw), 4)}


class WaypointQueue:
    """Waypoints in odom, visited in order by navigate. Thread-safe.

    ``send`` sends one waypoint as the agent's goal and asks for navigate (a
    Reply: refused, the queue pauses). ``changed`` gets the queue's message
    for the pages, ``notify`` (level, text) a notice."""

    def __init__(
        self,
        *,
        send: Callable[[Waypoint], Reply],
        changed: Callable[[dict[str, Any]], None],
        notify: Callable[[str, str], None],
        may_continue: Callable[[], bool] = lambda: True,
        event: Callable[[dict[str, Any]], None] = lambda e: None,
    ):
        self._send, self._changed, self._notify, self._may_continue = send, changed, notify, may_continue
        self._event = event  # an arrival the status stream showed no navigate for goes to the log this way
        self.lock = threading.RLock()
        self.items: list[Waypoint] = []
        self.running = False
        self.active = False  # the head was sent and its run has not ended
        self.armed_at = math.inf  # monotonic time of the navigate reply for the head
        self.visited = 0
        self.note = ""

    # --- the operator's requests --------------------------------------------------

    def add(self, waypoint: Waypoint) -> dict[str, Any]:
        with self.lock:
            if len(self.items) >= MAX_WAYPOINTS:
                raise ValueError(f"the queue holds {MAX_WAYPOINTS} waypoints at most")
            self.items.append(waypoint)
            self.note = f"waypoint {len(self.items)} added"
        return self._publish()

    def remove(self, index: int) -> dict[str, Any]:
        with self.lock:
            if not 0 <= index < len(self.items):
                raise IndexError(f"no waypoint {index + 1}: the queue holds {len(self.items)}")
            if index == 0 and self.active:
                raise ValueError("waypoint 1 is being driven to: stop the queue first")
            del self.items[index]
            self.note = f"waypoint {index + 1} removed"
        return self._publish()

    def clear(self) -> dict[str, Any]:
        with self.lock:
            self.items.clear()
            self.running = self.active = False
            self.note = "queue cleared"
        return self._publish()

    def go(self) -> Reply:
        """Start (or go on): the first waypoint becomes the goal, then navigate."""
        with self.lock:
            if not self.items:
                return Reply.error("no waypoints: add some first")
            self.running, self.visited = True, 0
        return self._send_head()

    def stop(self, reason: str = "stopped") -> None:
        with self.lock:
            was = self.running
            self.running = self.active = False
            self.note = f"paused: {reason}" if self.items else reason
        if was:
            self._notify("info", f"waypoints {self.note}")
            self._publish()

    # --- the agent's side ----------------------------------------------------------

    def on_status(self, event: Event | None, status: dict[str, Any]) -> None:
        """LiveState's listener: an event (or None: every status) from the agent."""
        with self.lock:
            if not (self.running and self.active):
                return
            # a status received this soon after the navigate reply may predate it: no
            # arrival is read from it (an e-stop, a failure, another mode always count)
            settled = time.monotonic() - self.armed_at > SETTLE_S
            unseen = False
            if event is None:
                # a run shorter than one status period ends unseen: idle, no goal, no failure
                faults = status.get("faults") or ()
                ended = (
                    settled
                    and status.get("mode") == "idle"
                    and not status.get("has_goal")
                    and not any(str(f).startswith("navigate_failed:") for f in faults)
                )
                if not ended:
                    return
                kind, unseen = "arrived", True
            else:
                kind = event.kind
                if kind not in ("arrived", "failed", "estop", "cancelled", "mode"):
                    return
                if kind in ("arrived", "cancelled", "mode") and not settled:
                    return  # e.g. the idle -> teleop of taking control, seen late
        if kind == "arrived":
            self._arrived(status if unseen else None)
        elif kind == "mode" and status.get("mode") == "navigate":
            return
        else:
            self.stop(event.text if event is not None else kind)

    def _arrived(self, unseen_status: dict[str, Any] | None) -> None:
        with self.lock:
            if not self.active:
                return
            self.active = False
            reached = self.items.pop(0) if self.items else None
            self.visited += 1
            if unseen_status is not None and reached is not None:
                x, y = reached.point[:2]
                stamp = float(unseen_status.get("stamp") or 0.0)
                text = f"arrived at waypoint {self.visited} ({x:.2f}, {y:.2f})"
                self._event(Event(stamp, "arrived", "ok", text).as_dict())
            if not self.items:
                self.running = False
                self.note = f"all {self.visited} waypoints visited"
                self._notify("ok", f"waypoints: {self.note}")
                self._publish()
                return
            if not self._may_continue():
                self.running = False
                self.note = "paused: control was released"
                self._publish()
                return
        # the next goal is a request to the agent: not on Zenoh's callback thread
        threading.Thread(target=self._send_head, name="waypoint-next", daemon=True).start()

    def _send_head(self) -> Reply:
        with self.lock:
            if not self.items or not self.running:
                return Reply.error("no waypoints left")
            head = self.items[0]
            self.active, self.armed_at = True, math.inf
        try:
            reply = self._send(head)
        except Exception as exc:  # noqa: BLE001 - a failed request pauses the queue
            reply = Reply.error(f"{type(exc).__name__}: {exc}")
        with self.lock:
            if reply.ok and not (self.running and self.active):
                return reply  # stopped (an e-stop, another mode) while the request was out
            if reply.ok:
                self.armed_at = time.monotonic()
                self.note = f"driving to waypoint {self.visited + 1} of {self.visited + len(self.items)}"
            else:
                self.running = self.active = False
                self.note = f"paused: {reply.message}"
        if not reply.ok:
            self._notify("error", f"waypoints {self.note}")
        self._publish()
        return reply

    def as_dict(self) -> dict[str, Any]:
        with self.lock:
            return {
                "type": "waypoints",
                "items": [w.as_dict() for w in self.items],
                "running": self.running,
                "active": self.active,
                "visited": self.visited,
                "note": self.note,
            }

    def _publish(self) -> dict[str, Any]:
        message = self.as_dict()
        self._changed(message)
        return message
