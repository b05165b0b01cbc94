"""What happened, read from the agent's status stream: arrival, failure (with its
reason), e-stop, mode changes and faults, as events for the page's notices and
its log panel (live), and for the replay's log panel (over a log's statuses).

The agent says how a navigate run ended only through its status (2 Hz): on
arrival it leaves navigate for idle and drops the goal (nothing else drops it,
so a goal gone while idle is an arrival too: a run shorter than one status
period shows no navigate status); on a failure it goes
idle, keeps the goal and raises the fault ``navigate_failed:<outcome>``; the
driver's own end shows as ``termination:<what>``. :class:`StatusEvents` turns
consecutive statuses into those events.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

__all__ = ["Event", "StatusEvents", "events_of"]

# faults that come and go with every teleop pause or plan: logged, not raised as warnings
QUIET_FAULTS = ("deadman", "plan_exhausted")


@dataclasses.dataclass(frozen=True)
class Event:
    stamp: float  # the status's stamp, s
    kind: str  # arrived, failed, estop, released, cancelled, mode, fault, fault_cleared
    level: str  # ok, info, warn, error
    text: str

    def as_dict(self) -> dict[str, Any]:
        return {
            "type": "event",
            "stamp": round(self.stamp, 3),
            "kind": self.kind,
            "level": self.level,
            "text": self.text,
        }


def _xy(v: Sequence[float | None] | None) -> tuple[float, float] | None:
    if not v or v[0] is None or v[1] is None:
        return None
    return float(v[0]), float(v[1])


class StatusEvents:
    """Feed statuses (the page's status payload: mode, has_goal, goal, pose,
    faults, stamp) in order; each call returns the events since the previous."""

    def __init__(self) -> None:
        self.prev: dict[str, Any] | None = None

    def feed(self, s: dict[str, Any]) -> list[Event]:
        prev, self.prev = self.prev, s
        if prev is None:
            return []
        t = float(s.get("stamp") or 0.0)
        out: list[Event] = []
        mode, old = s.get("mode"), prev.get("mode")
        faults, old_faults = list(s.get("faults") or ()), set(prev.get("faults") or ())
        new_faults = [f for f in faults if f not in old_faults]
        failed = next((f for f in new_faults if f.startswith("navigate_failed:")), None)
        goal = _xy(prev.get("goal")) if prev.get("has_goal") else None
        dropped = bool(prev.get("has_goal")) and not s.get("has_goal")
        pose = _xy(s.get("pose"))
        left = None if goal is None or pose is None else math.hypot(goal[0] - pose[0], goal[1] - pose[1])
        where = "" if goal is None else f" ({goal[0]:.2f}, {goal[1]:.2f})"
        if mode != old:
            if mode == "estop":
                out.append(Event(t, "estop", "error", f"E-STOP latched (was {old})"))
            elif old == "estop":
                out.append(Event(t, "released", "info", f"e-stop released: {mode}"))
            elif old == "navigate" and failed is not None:
                outcome = failed.split(":", 1)[1]
                dist = "" if left is None else f", {left:.1f} m from the goal"
                out.append(Event(t, "failed", "error", f"navigation failed: {outcome}{dist}"))
            elif mode == "idle" and failed is None and (old == "navigate" or dropped):
                dist = "" if left is None else f" ({left:.2f} m from it)"
                out.append(Event(t, "arrived", "ok", f"arrived at the goal{where}{dist}"))
            elif old == "navigate":
                out.append(Event(t, "cancelled", "info", f"navigation stopped: mode {old} -> {mode}"))
            else:
                out.append(Event(t, "mode", "info", f"mode {old} -> {mode}"))
        elif failed is not None:  # the failure seen without the navigate status before it
            out.append(Event(t, "failed", "error", f"navigation failed: {failed.split(':', 1)[1]}"))
        elif mode == "idle" and dropped:
            # only an arrival drops the goal: a run shorter than a status period ends unseen
            dist = "" if left is None else f" ({left:.2f} m from it)"
            out.append(Event(t, "arrived", "ok", f"arrived at the goal{where}{dist}"))
        for f in new_faults:
            if f == failed:
                continue
            level = "info" if f in QUIET_FAULTS else "warn"
            out.append(Event(t, "fault", level, f"fault: {f}"))
        for f in sorted(old_faults - set(faults)):
            out.append(Event(t, "fault_cleared", "info", f"fault cleared: {f}"))
        return out


def events_of(statuses: Sequence[dict[str, Any]]) -> list[Event]:
    """Every event of a sequence of statuses (a log's)."""
    ev = StatusEvents()
    out: list[Event] = []
    for s in statuses:
        out.extend(ev.feed(s))
    return out
