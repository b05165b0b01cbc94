"""Navigate mode's planner: Algorithm 2 of the paper, one cycle per call, at 2 Hz.

:class:`NavigationPlanner` implements :class:`robot_agent.modes.Planner`.
Each :meth:`~NavigationPlanner.plan` (the agent calls it every ``period`` =
0.5 s with the latest :class:`~robot_agent.modes.Observation`):

1. re-expresses the goal (odom) in base_link now, from the VIO pose
   (Algorithm 2 line 2; the goal's height is dropped: goals are points on
   the ground, and the robot's own tilt must not lift them off it);
2. builds the model input exactly as in training: ``model.prepare_image``
   on the camera frame as the logs keep it and :func:`planner.labels.make_state` from the VIO
   twist and attitude;
3. runs :func:`planner.planning.plan_step`: K sampled sequences (MPPI
   shifted by the time since the last plan, or random shooting), one
   batched rollout, Eq. 4 sub-costs, argmin (lines 3-5). K is at most
   ``samples.num_samples``; with a budget (``budget_share`` of the period,
   :class:`planner.planning.SampleBudget`) it is lowered when the plans
   would take longer, so that a loaded machine plans with fewer samples,
   not less often;
4. returns the chosen sequence as 10 Hz commands (each 0.3 s step held
   three ticks) and the ``cropnav_msgs/Plan`` message (all K trajectories,
   their sub-costs, the chosen index, the goal, the latency from the camera
   frame to the chosen sequence: the frame's age at the cycle plus the
   computation, inference included; ``samples_used``, the K of this plan),
   which the agent publishes and records
   (line 6: the agent executes it). ``last_latency`` is the computation
   alone (what the evaluation applies as a delay).

Arrival (1 m), terminations and the time limit are the agent's
(:class:`robot_agent.navigator.Navigator`, ``AgentConfig.arrival_radius``
and ``navigate_time_limit``); goals are validated by ``modes.validate_goal``.

The model input is built from the frame as the logs keep it
(:func:`robot_agent.wire.as_logged`: JPEG colour, millimetre depth), so the
planner sees exactly the pixels training saw.

:func:`load_dynamics_model` loads a model by name: a model file, a shipped
model (``crop_lstm``, ``badgr_modified``, ... resolve to
``planner/weights/NAME.pt``) or ``bicycle`` (the terrain-blind kinematic
floor); :func:`robot_agent.agent_main.build_planner` makes a whole planner
from a name, ``oracle`` included (:mod:`robot_agent.oracle`, which
rolls the samples out in the simulator itself).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cropnav.planner.cost import CostWeights
from cropnav.planner.geometry import quat_to_matrix
from cropnav.planner.labels import make_state
from cropnav.planner.planning import PlanOutput, SampleBudget, plan_step
from cropnav.planner.sampler import SamplerConfig, make_sampler
from cropnav.planner.shipped import weights_dir

from .driver import Command, VioPose
from .modes import Observation, PlanResult
from .wire import as_logged, plan_message

__all__ = [
    "NavigationConfig",
    "NavigationPlanner",
    "PlanError",
    "goal_in_base",
    "weights_path",
    "load_dynamics_model",
    "SHIPPED_WEIGHTS",
    "PLANNER_NAMES",
]

log = logging.getLogger(__name__)

SHIPPED_WEIGHTS = weights_dir()
PLANNER_NAMES = ("crop_lstm", "badgr_modified", "badgr_original", "crop_image", "bicycle", "oracle")


@dataclasses.dataclass(kw_only=True)
class NavigationConfig:
    sampler: str = "mppi"  # or "random" (random shooting)
    samples: SamplerConfig = dataclasses.field(default_factory=SamplerConfig)
    weights: CostWeights = dataclasses.field(default_factory=CostWeights)
    period: float = 0.5  # s between plans (2 Hz)
    command_dt: float = 0.1  # s per command returned (the agent's tick)
    seed: int = 0  # the sampler's generator
    message_samples: int | None = None  # cap on trajectories in the Plan message (None: all K)
    reset_after: float = 2.0  # s without a plan: MPPI forgets its mean
    # Anytime planning: a plan's time budget as a share of the period (None: always samples.num_samples);
    # K is lowered to fit it, never below min_samples.
    budget_share: float | None = 0.3
    min_samples: int = 64


def goal_in_base(
    goal_odom: Sequence[float], position: Sequence[float], quat: Sequence[float], *, on_ground: bool = True
) -> np.ndarray:
    """A goal in odom, in base_link of the pose (position, quaternion xyzw): R^T (g - p).
    ``on_ground``: the height is dropped (z = 0 in base_link)."""
    g = np.asarray(goal_odom, dtype=np.float64).reshape(3)
    p = np.asarray(position, dtype=np.float64).reshape(3)
    R = quat_to_matrix(np.asarray(quat, dtype=np.float64))
    out = R.T @ (g - p)
    if on_ground:
        out[2] = 0.0
    return out


class PlanError(RuntimeError):
    """A plan refused; ``fault`` is the name the agent shows (navigator: the car stops)."""

    def __init__(self, fault: str, message: str):
        super().__init__(message)
        self.fault = fault


class NavigationPlanner:
    """A dynamics model + sampler + Eq. 4 cost, behind the agent's Planner protocol."""

    def __init__(
        self, model: Any, *, config: NavigationConfig | None = None, name: str | None = None, clock=time.perf_counter
    ):
        self.model = model
        self.config = cfg = config or NavigationConfig()
        self.name = name or str(getattr(model, "name", "model"))
        self.period = float(cfg.period)
        self.clock = clock  # the latencies' and the budget's
        if hasattr(model, "eval"):
            model.eval()
        self.needs_image = bool(getattr(model, "needs_image", True))
        self.sampler = None
        self._sampler_limits: tuple | None = None
        self._last_stamp: float | None = None
        self.last: PlanOutput | None = None
        self.last_latency = 0.0
        self.latencies: list[float] = []
        self.plans = 0
        self.budget = None
        if cfg.budget_share:
            self.budget = SampleBudget(
                seconds=cfg.budget_share * self.period, max_samples=cfg.samples.num_samples, min_samples=cfg.min_samples
            )

    # --- hooks (the oracle overrides them) ------------------------------------------
    def robot_pose(self, obs: Observation) -> tuple[np.ndarray, np.ndarray]:
        """(position, quaternion) of base_link in odom that the goal is expressed from: the VIO pose."""
        pose: VioPose = obs.pose
        return np.asarray(pose.position), np.asarray(pose.orientation)

    def model_input(self, obs: Observation):
        """(image, state) as in training."""
        image = None
        if self.needs_image:
            frame = as_logged(obs.frame)  # the pixels training read from the logs, not the raw render
            image = self.model.prepare_image(frame.rgb, frame.depth)
        pose = obs.pose
        state = make_state(
            linear_velocity=pose.linear_velocity, angular_velocity=pose.angular_velocity, quat=pose.orientation
        )
        return image, state

    # --- the protocol -----------------------------------------------------------------
    def reset(self) -> None:
        """Forget the last plan (a new goal or trial); the sampler restarts from its seed."""
        self.sampler = None
        self._last_stamp = None
        self.last = None

    def _ensure_sampler(self, obs: Observation) -> None:
        lim = obs.limits
        key = (lim.max_speed, lim.max_steering)
        if self.sampler is None or key != self._sampler_limits:
            cfg = self.config.samples.within(max_speed=lim.max_speed, max_steering=lim.max_steering)
            self.sampler = make_sampler(self.config.sampler, cfg, seed=self.config.seed)
            self._sampler_limits = key
            self._last_stamp = None

    def plan(self, observation: Observation) -> PlanResult:
        start = self.clock()
        obs = observation
        if obs.pose is None or (self.needs_image and obs.frame is None):
            return PlanResult(commands=[], command_dt=self.config.command_dt)  # nothing to plan from: stop
        self._ensure_sampler(obs)
        if self._last_stamp is not None:
            gap = obs.stamp - self._last_stamp
            if gap > self.config.reset_after or gap < 0:
                self.sampler.reset()
            else:
                self.sampler.shift(gap)
        self._last_stamp = obs.stamp
        position, quat = self.robot_pose(obs)
        goal = goal_in_base(obs.goal, position, quat)
        image, state = self.model_input(obs)
        out = plan_step(
            self.model,
            image=image,
            state=state,
            goal=goal,
            sampler=self.sampler,
            weights=self.config.weights,
            start=start,
            clock=self.clock,
            budget=self.budget,
        )
        chosen = out.chosen
        if not (np.isfinite(float(out.total[chosen])) and bool(np.isfinite(out.positions[chosen].numpy()).all())):
            # NaN/inf predictions make every cost NaN and argmin meaningless: drive on none of it
            raise PlanError("model_non_finite", "the model predicted NaN or infinite motion: no plan")
        seq = out.chosen_commands  # (H, 2)
        repeat = max(1, int(round(out.dt / self.config.command_dt)))
        commands = [Command(speed=float(s), steering=float(d)) for s, d in np.repeat(seq, repeat, axis=0)]
        latency = self.clock() - start
        out.latency = latency
        self.last, self.last_latency = out, latency
        self.latencies.append(latency)
        self.plans += 1
        # the message's latency counts from the camera frame (its age at the cycle, then the computation)
        age = max(0.0, obs.stamp - obs.frame.stamp) if obs.frame is not None else 0.0
        return PlanResult(
            commands=commands,
            command_dt=self.config.command_dt,
            message=self.message(out, obs.stamp, latency=age + latency),
        )

    def message(self, out: PlanOutput, stamp: float, *, latency: float | None = None) -> Any:
        """The cropnav_msgs/Plan of ``out`` (all K samples unless ``message_samples`` caps them:
        then the cheapest ones, the chosen first)."""
        idx = np.arange(out.num_samples)
        chosen = out.chosen
        cap = self.config.message_samples
        if cap is not None and 0 < cap < out.num_samples:
            order = np.argsort(out.total.numpy(), kind="stable")[:cap]
            idx = order
            chosen = 0  # argsort puts the argmin first
        return plan_message(
            t=stamp,
            model=self.name,
            dt=out.dt,
            positions=out.positions.numpy()[idx],
            orientations=out.rpy.numpy()[idx],
            bumpiness=out.bump.numpy()[idx],
            commands=out.commands.numpy()[idx],
            cost_names=out.cost_names,
            costs=out.costs.numpy()[idx],
            chosen=int(chosen),
            goal=out.goal.numpy().tolist(),
            latency=out.latency if latency is None else latency,
            samples_used=out.num_samples,
        )


# --- building one by name ---------------------------------------------------------------


def weights_path(spec: str, weights_dir: str | Path | None = None) -> Path:
    """A model file for ``spec``: a path, or a shipped name -> WEIGHTS_DIR/NAME.pt."""
    p = Path(spec)
    if p.suffix == ".pt" or p.exists() or "/" in spec:
        return p
    return Path(weights_dir or SHIPPED_WEIGHTS) / f"{spec}.pt"


def load_dynamics_model(
    spec: str, *, weights_dir: str | Path | None = None, wheelbase: float = 0.5, map_location: str = "cpu"
) -> Any:
    """``bicycle`` or a model file / shipped name (planner.models.load_model)."""
    if spec == "bicycle":
        from cropnav.planner.bicycle import KinematicBicycle

        return KinematicBicycle(wheelbase=wheelbase)
    path = weights_path(spec, weights_dir)
    if not path.exists():
        raise FileNotFoundError(f"no model file {path} (train one with `cropnav train`, or pass a path)")
    from cropnav.planner.models import load_model

    return load_model(path, map_location=map_location)
