"""Navigate mode in the agent's loop: replan every period, execute the plan, end the run.

Each tick in navigate (:meth:`Navigator.command`): while the camera or
odometry is stale, stop and forget the plan (one made before the gap is not
trusted after it); every ``planner.period`` seconds ask the planner for a
new plan from the latest :class:`~robot_agent.modes.Observation`; then
execute the plan's command for this tick (each held ``command_dt``), or
stop when none is left. A planner that fails or returns bad commands stops
the car, not the agent (``planner_errors``, fault ``planner_error``, plus
the planner's own reason when it gives one, e.g. ``model_non_finite``; both
stay in the faults until a plan succeeds).

``background=True`` (the live agent) plans off the loop: the observation is
handed to one worker thread and the loop goes on ticking with the plan in
force; a finished plan is taken up at the next tick. The plan's commands are
indexed from its observation's time, so the time spent computing is skipped,
not replayed late; a plan older than ``max_plan_age`` stops the car (fault
``plan_stale``) until a fresh one arrives. E-stop, the deadman and stale
sensors therefore act at the next tick whatever the planner is doing. A plan
begun before a new goal, a sensor gap or a reset is discarded when it ends.
Without ``background`` (lockstep tests, the evaluation) the plan is computed
inside the tick, as before: results do not depend on thread timing.

After each tick (:meth:`Navigator.ended`) the run ends on the driver's
termination, on arrival within ``arrival_radius`` of the goal (by
odometry), or after ``time_limit``; :attr:`Navigator.result` says how. The
planner itself (Algorithm 2) is :mod:`robot_agent.navigation`'s.
"""

from __future__ import annotations

import concurrent.futures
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

    def __init__(
        self,
        planner: Planner | None,
        *,
        arrival_radius: float,
        time_limit: float | None,
        background: bool = False,
        max_plan_age: float = 1.0,
    ):
        self.planner = planner
        self.arrival_radius = arrival_radius
        self.time_limit = time_limit
        self.background = background
        self.max_plan_age = max_plan_age  # s: background plans older than this stop the car
        self._worker: concurrent.futures.ThreadPoolExecutor | None = None
        self._pending: tuple[concurrent.futures.Future, float, int] | None = None  # (future, obs time, generation)
        self._generation = 0  # bumped when plans in flight must be discarded
        self.problem: list[str] = []  # the last failure's faults, shown until a plan succeeds
        self.no_plan_since = 0.0  # driver time since when no plan has been in force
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
        self.forget(t)
        self.start, self.result = t, None
        self.problem = []
        self.no_plan_since = t
        reset = getattr(self.planner, "reset", None)
        if callable(reset):
            if self.background:  # after any plan in flight, on the planner's own thread
                self._executor().submit(reset)
            else:
                reset()

    def forget(self, t: float) -> None:
        """Drop the plan and plan again at ``t`` (a new goal, a gap in the sensors, a reset);
        a plan still being computed is discarded when it ends."""
        if self.plan is not None:
            self.no_plan_since = t
        self.plan, self.plan_due = None, t
        self._generation += 1

    def plan_age(self, t: float) -> float:
        """Seconds at driver time ``t`` since the observation of the plan in force, or
        since navigate has had none (a new goal, a gap, a failure)."""
        return max(0.0, t - (self.plan_t if self.plan is not None else self.no_plan_since))

    @property
    def planning(self) -> bool:
        """Whether a background plan is being computed now."""
        return self._pending is not None and not self._pending[0].done()

    def _executor(self) -> concurrent.futures.ThreadPoolExecutor:
        if self._worker is None:
            self._worker = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="planner")
        return self._worker

    def close(self) -> None:
        """Stop the planner's thread (a plan in flight finishes and is dropped)."""
        self._generation += 1
        if self._worker is not None:
            self._worker.shutdown(wait=False, cancel_futures=True)
            self._worker = None
        self._pending = None

    def command(
        self,
        t: float,
        *,
        stale: bool,
        has_goal: bool,
        observe: Callable[[], Observation],
        faults: list[str],
        publish: Callable[[Any, float], None],
    ) -> Command | None:
        """This tick's command (None: stop). ``observe`` builds the planner's observation;
        ``publish`` gets the plan's message and the driver time of its observation."""
        if stale:
            self.forget(t)
            return None
        if self.planner is None or not has_goal:
            return None
        if self.background:
            self._take_finished(faults, publish)
            if t >= self.plan_due - EPS and self._pending is None:
                self.plan_due = t + float(getattr(self.planner, "period", 0.5))
                self._submit(t, observe())
        elif t >= self.plan_due - EPS:
            self.plan_due = t + float(getattr(self.planner, "period", 0.5))
            self._replan(t, observe(), faults, publish)
        faults.extend(f for f in self.problem if f not in faults)
        if self.plan is None:
            return None
        if self.background and t - self.plan_t > self.max_plan_age + EPS:
            faults.append("plan_stale")
            return None
        k = int(np.floor((t - self.plan_t) / self.plan.command_dt + EPS))
        if k >= len(self.plan.commands):
            faults.append("plan_exhausted")
            return None
        return self.plan.commands[k]

    def _replan(self, t: float, obs: Observation, faults: list[str], publish: Callable[[Any, float], None]) -> None:
        assert self.planner is not None
        t0 = time.perf_counter()
        try:
            result: Any = self.planner.plan(obs)
        except Exception as exc:  # noqa: BLE001 - a failing planner stops the car, not the agent
            result = exc
        self._adopt(result, t, time.perf_counter() - t0, faults, publish)

    def _submit(self, t: float, obs: Observation) -> None:
        """Hand ``obs`` (driver time ``t``) to the planner's thread."""
        planner = self.planner
        assert planner is not None

        def run() -> tuple[Any, float]:
            t0 = time.perf_counter()
            try:
                return planner.plan(obs), time.perf_counter() - t0
            except Exception as exc:  # noqa: BLE001 - judged on the loop's thread
                return exc, time.perf_counter() - t0

        self._pending = (self._executor().submit(run), t, self._generation)

    def _take_finished(self, faults: list[str], publish: Callable[[Any, float], None]) -> None:
        """Take up the background plan if it has ended (the loop's thread)."""
        if self._pending is None or not self._pending[0].done():
            return
        future, t, generation = self._pending
        self._pending = None
        if future.cancelled():
            return
        result, latency = future.result()
        if generation != self._generation:  # begun before a new goal, a gap or a reset
            return
        self._adopt(result, t, latency, faults, publish)

    def _adopt(
        self, result: Any, t: float, latency: float, faults: list[str], publish: Callable[[Any, float], None]
    ) -> None:
        """Make ``result`` (a plan, or the exception the planner raised), made from the
        observation at ``t``, the plan in force; a failure stops the car."""
        try:
            if isinstance(result, BaseException):
                raise result
            if not isinstance(result, PlanResult):
                result = PlanResult(commands=list(result))
            commands = [validate_command(c.speed, c.steering) for c in result.commands]
        except Exception as exc:  # noqa: BLE001 - a failing planner stops the car, not the agent
            self.planner_errors += 1
            if isinstance(exc, (CommandError, AttributeError, TypeError)):
                log.error("planner returned bad commands: %s", exc)
            else:
                log.error("planner failed: %s", exc, exc_info=exc)
            reason = getattr(exc, "fault", None)
            self.problem = ["planner_error"] + ([str(reason)] if reason else [])
            faults.extend(f for f in self.problem if f not in faults)
            if self.plan is not None:
                self.no_plan_since = t
            self.plan = None
            return
        self.problem = []
        self.plan_latency = latency
        self.plan = dataclasses.replace(result, commands=commands)
        self.plan_t = t
        if result.message is not None:
            publish(result.message, t)

    def ended(
        self, t: float, *, termination: Termination | None, goal: np.ndarray | None, pose: VioPose | None
    ) -> tuple[str, bool, str] | None:
        """(outcome, success, reason) if the run ends after this tick, else None."""
        if termination is not None:
            return termination.value, False, f"termination: {termination.value}"
        # A planner that steers by another pose than the VIO's (the oracle: the true one) stops by it too.
        own = getattr(self.planner, "arrival_pose", None)
        if own is not None and pose is not None:
            pose = own(pose)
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
