"""One planning step, as Algorithm 2 of the paper (lines 3-5):

    sample a_{t:t+H}                       (sampler: K sequences, (K, H, 2))
    dP, dR, B = f_theta(s_t, a_{t:t+H})    (encode the image once, roll out all K in one batch)
    solve Eq. 3 with Eq. 4                 (cost: (K, 4) sub-costs, argmin of their sum)

and, for MPPI, the sampler's update with the costs. Line 2 (the goal in the
current robot frame) and line 6 (execute) belong to the caller (the agent's
navigation planner); so does the torch thread count, which plan_step gives
to the rollout alone (:func:`plan_step`).

``model`` is anything with ``encode(image, state) -> encoding`` and
``rollout(encoding, actions) -> Prediction`` (planner.models, the kinematic
bicycle, the simulator oracle); a ``plan_rollout`` (the learned models' fast
inference path, planner.models.fast) is used instead where it exists.

Anytime planning (:class:`SampleBudget`): with a time budget per plan, K is
chosen after the encoder, from the time already spent and the recent cost
per sample, so that a loaded machine plans with fewer samples instead of
less often.

``cropnav bench plan --step`` (:mod:`planner.bench_plan`) times the whole
step (sampling, encoder, rollout, cost, argmin, update).
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from .cost import COST_NAMES, CostWeights, trajectory_costs
from .sampler import MPPI, RandomShooting

__all__ = ["PlanOutput", "SampleBudget", "plan_step", "choose", "torch_threads"]


@dataclasses.dataclass
class PlanOutput:
    """Every sample of one plan and the chosen one. Tensors on the CPU."""

    commands: torch.Tensor  # (K, H, 2) speed m/s, steering rad; step h held dt seconds
    positions: torch.Tensor  # (K, H, 3) m, base_link at plan time
    rpy: torch.Tensor  # (K, H, 3) rad, roll pitch yaw in that frame
    bump: torch.Tensor  # (K, H) (m/s^2)^2
    costs: torch.Tensor  # (K, 4) weighted sub-costs, COST_NAMES order
    total: torch.Tensor  # (K,) J
    chosen: int  # argmin of total
    goal: torch.Tensor  # (3,) base_link at plan time
    dt: float  # s per step
    latency: float  # s, from ``start`` (or the call) to the chosen sequence, inference included
    timings: dict[str, float]  # s: sample, encode, rollout, cost
    cost_names: tuple[str, ...] = COST_NAMES

    @property
    def num_samples(self) -> int:
        return int(self.commands.shape[0])

    @property
    def horizon(self) -> int:
        return int(self.commands.shape[1])

    @property
    def chosen_commands(self) -> np.ndarray:
        """(H, 2) the sequence to execute."""
        return self.commands[self.chosen].numpy().astype(np.float64)


@contextlib.contextmanager
def torch_threads(n: int):
    """torch's intra-op threads set to ``n`` inside the block (the caller's count restored after)."""
    old = torch.get_num_threads()
    if old != n:
        torch.set_num_threads(n)
    try:
        yield old
    finally:
        if old != n:
            torch.set_num_threads(old)


@dataclasses.dataclass(kw_only=True)
class SampleBudget:
    """How many samples (K) fit one plan's time budget: the planner keeps its rate, K gives.

    :meth:`choose` takes the seconds this plan has already spent (the
    observation, the encoder) and returns the largest K, a multiple of
    ``quantum`` within [``min_samples``, ``max_samples``], whose sampling,
    rollout and cost should end within ``seconds`` less a ``margin`` share,
    at the seconds per sample recent plans took. :meth:`update` records what
    that part took. A slowdown counts at once; a speed-up only by
    ``recovery`` of the difference per plan, so K comes back over a few
    plans. The first plan, with nothing measured yet, uses ``max_samples``.
    Below ``min_samples`` the budget is overrun rather than K cut further.
    """

    seconds: float  # per plan, from the observation to the chosen sequence
    max_samples: int = 1024
    min_samples: int = 64
    quantum: int = 32
    margin: float = 0.1  # share of ``seconds`` kept free (timer noise, the caller's own work after the plan)
    recovery: float = 0.3
    per_sample: float | None = None  # s per sample of sampling + rollout + cost, the running estimate

    def __post_init__(self) -> None:
        if not self.seconds > 0:
            raise ValueError("the budget must be positive")
        if self.max_samples < 1 or self.min_samples < 1 or self.quantum < 1:
            raise ValueError("sample counts must be positive")

    def choose(self, elapsed: float = 0.0) -> int:
        """K for a plan that has spent ``elapsed`` seconds before sampling."""
        lo = min(self.min_samples, self.max_samples)
        if self.per_sample is None:
            return self.max_samples
        left = self.seconds * (1.0 - self.margin) - elapsed
        k = int(left / self.per_sample) // self.quantum * self.quantum if left > 0 else 0
        return max(lo, min(self.max_samples, k))

    def update(self, k: int, seconds: float) -> None:
        """A plan with ``k`` samples spent ``seconds`` sampling, rolling out and costing them."""
        per = max(float(seconds), 0.0) / max(int(k), 1)
        if self.per_sample is None or per >= self.per_sample:
            self.per_sample = per
        else:
            self.per_sample += self.recovery * (per - self.per_sample)


def choose(total: torch.Tensor) -> int:
    """Eq. 3: the index of the least total cost (non-finite costs never win unless all are)."""
    t = torch.where(torch.isfinite(total), total, torch.full_like(total, float("inf")))
    return int(torch.argmin(t))


def plan_step(
    model: Any,
    *,
    image: torch.Tensor | None,
    state: torch.Tensor | np.ndarray,
    goal: torch.Tensor | np.ndarray | Sequence[float],
    sampler: RandomShooting | MPPI,
    weights: CostWeights = CostWeights(),
    start: float | None = None,
    clock=time.perf_counter,
    budget: SampleBudget | None = None,
) -> PlanOutput:
    """Encode, sample, roll out all K in one batch, cost, choose, update the sampler.

    ``image``: the model input (``model.prepare_image``), ``state`` (S,) or
    (1, S) s_t (:func:`planner.labels.make_state`), ``goal`` (3,) in base_link
    now. ``start``: a ``clock()`` reading taken when the observation was
    received, so the latency includes the caller's preprocessing.
    ``budget``: K is the budget's choice after the encoder (the sampler's
    own K is the most it uses); without one, the sampler's K.

    Threads: the encoder (one B = 1 image), the sampler and the cost run on
    one; the rollout gets the caller's torch threads (the learned models
    split the K sequences between them, planner.models.fast.split_rollout).
    With more than one, torch's per-operation OpenMP threads wait for each
    other after every small operation, which costs little on idle cores and
    seconds per plan when other processes keep them busy.
    """
    t0 = clock()
    start = t0 if start is None else start
    state_t = torch.as_tensor(
        np.asarray(state, dtype=np.float32) if not torch.is_tensor(state) else state, dtype=torch.float32
    ).reshape(1, -1)
    goal_t = torch.as_tensor(
        np.asarray(goal, dtype=np.float32) if not torch.is_tensor(goal) else goal, dtype=torch.float32
    ).reshape(3)
    with torch.inference_mode():
        with torch_threads(1):
            encoding = model.encode(image, state_t)
            t1 = clock()
            k = None
            if budget is not None:
                k = min(budget.choose(t1 - start), int(sampler.config.num_samples))
            actions = sampler.sample(k) if k is not None else sampler.sample()
            t2 = clock()
        roll = getattr(model, "plan_rollout", None) or model.rollout  # the model's inference path
        pred = roll(encoding, actions)
        t3 = clock()
        with torch_threads(1):
            rpy = pred.rpy()
            costs = trajectory_costs(
                positions=pred.positions, orientations=rpy, bumpiness=pred.bump, goal=goal_t, weights=weights
            )
            total = costs.sum(dim=1)
            chosen = choose(total)
            sampler.update(actions, total, chosen)
            t4 = clock()
    if budget is not None:
        budget.update(int(actions.shape[0]), t4 - t1)
    return PlanOutput(
        commands=actions,
        positions=pred.positions,
        rpy=rpy,
        bump=pred.bump,
        costs=costs,
        total=total,
        chosen=chosen,
        goal=goal_t,
        dt=float(getattr(sampler.config, "dt", 0.3)),
        latency=t4 - start,
        timings={"sample": t2 - t1, "encode": t1 - t0, "rollout": t3 - t2, "cost": t4 - t3},
    )
