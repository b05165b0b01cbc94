"""Navigate mode in the agent's loop: replan every period, execute the plan, end the run.

Each tick in navigate (:meth:`Navigator.command`): while the camera or
odometry is stale, stop and forget the plan (one made before the gap is not
trusted after it); every ``planner.period`` seconds ask the planner for a
new plan from the latest :class:`~robot_agent.modes.Observation`; then
execute the plan's command for this tick (each held ``command_dt``), or
stop when none is left. A planner that fails or returns bad commands stops
the car, not the agent (``planner_errors``, fault ``planner_error``).

After each tick (:meth:`Navigator.ended`) the run ends on the driver's
termination, on arrival within ``arrival_radius`` of the goal (by
odometry), or after ``time_limit``; :attr:`Navigator.result` says how. The
planner itself (Algorithm 2) is :mod:`robot_agent.navigation`'s.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from .control import CommandError, validate_command
from .driver import Command, Termination, VioPose
from .modes import NavigationResult, Observation, Planner, PlanResult

__all__ = ["Navigator"]

log = logging.getLogger(__name__)

EPS = 1e-6


class Navigator:
    """The planner in navigate mode, its current plan, and how the last run ended."""

    def __init__(self, planner: Planner | None, *, arrival_radius: float, time_limit: float | None):
        self.planner = planner
        self.arrival_radius = arrival_radius
        self.time_limit = time_limit
        self.plan: PlanResult | None = None
        self.plan_t = 0.0  # driver time of the plan
        self.plan_due = 0.0  # driver time of the next plan
        self.plan_latency = 0.0  # s, the last plan's computation
        self.planner_errors = 0
        self.result: NavigationResult | None = None  # how the last run ended
        self.start = 0.0
        self.fault: str | None = None  # shown in the faults until the next mode or goal request

    def begin(self, t: float) -> None:
        """Navigate entered at driver time ``t``."""
        self.plan, self.plan_due = None, t
        self.start, self.result = t, None
        reset = getattr(self.planner, "reset", None)
        if callable(reset):
            reset()

    def forget(self, t: float) -> None:
        """Drop the plan and plan again at ``t`` (a new goal, a gap in the sensors, a reset)."""
        self.plan, self.plan_due = None, t

    def command(
        self,
        t: float,
        *,
        stale: bool,
        has_goal: bool,
        observe: Callable[[], Observation],
        faults: list[str],
        publish: Callable[[Any], None],
    ) -> Command | None:
        """This tick's command (None: stop). ``observe`` builds the planner's observation;
        ``publish`` gets the plan's message."""
        if stale:
            self.forget(t)
            return None
        if self.planner is None or not has_goal:
            return None
        if t >= self.plan_due - EPS:
            self.plan_due = t + float(getattr(self.planner, "period", 0.5))
            self._replan(t, observe(), faults, publish)
        if self.plan is None:
            return None
        k = int(np.floor((t - self.plan_t) / self.plan.command_dt + EPS))
        if k >= len(self.plan.commands):
            faults.append("plan_exhausted")
            return None
        return self.plan.commands[k]

    def _replan(self, t: float, obs: Observation, faults: list[str], publish: Callable[[Any], None]) -> None:
        assert self.planner is not None
        t0 = time.perf_counter()
        try:
            result = self.planner.plan(obs)
            if not isinstance(result, PlanResult):
                result = PlanResult(commands=list(result))
            commands = [validate_command(c.speed, c.steering) for c in result.commands]
        except (CommandError, AttributeError, TypeError) as exc:
            self.planner_errors += 1
            log.error("planner returned bad commands: %s", exc)
            faults.append("planner_error")
            self.plan = None
            return
        except Exception:  # noqa: BLE001 - a failing planner stops the car, not the agent
            self.planner_errors += 1
            log.exception("planner failed")
            faults.append("planner_error")
            self.plan = None
            return
        self.plan_latency = time.perf_counter() - t0
        self.plan = dataclasses.replace(result, commands=commands)
        self.plan_t = t
        if result.message is not None:
            publish(result.message)

    def ended(
        self, t: float, *, termination: Termination | None, goal: np.ndarray | None, pose: VioPose | None
    ) -> tuple[str, bool, str] | None:
        """(outcome, success, reason) if the run ends after this tick, else None."""
        if termination is not None:
            return termination.value, False, f"termination: {termination.value}"
        d = goal_distance(goal, pose)
        if goal is not None and pose is not None and d <= self.arrival_radius:
            return "arrived", True, f"arrived: {d:.2f} m from the goal"
        limit = self.time_limit
        if limit is not None and t - self.start >= limit - EPS:
            return "timeout", False, f"timeout: goal not reached within {limit:g} s ({d:.1f} m left)"
        return None

    def finish(self, outcome: str, success: bool, reason: str, *, t: float, distance: float) -> None:
        """Record how the run ended (at driver time ``t``, ``distance`` m from the goal)."""
        self.result = NavigationResult(
            outcome=outcome, success=success, reason=reason, seconds=t - self.start, distance_to_goal=distance
        )


def goal_distance(goal: np.ndarray | None, pose: VioPose | None) -> float:
    """Horizontal distance from the pose to the goal, m (nan if either is unknown)."""
    if goal is None or pose is None:
        return float("nan")
    return float(np.hypot(*(np.asarray(pose.position[:2]) - goal[:2])))
