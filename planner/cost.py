"""The navigation cost, Eq. 3-4 of the paper.

For every predicted point of a trajectory (positions and orientations in
base_link at plan time, so the robot is at the origin):

    J_goal  = ||P_goal - e_pos|| / ||P_goal||
    J_bumpy = e_bumpy
    J_ori   = |roll| + |pitch| + |yaw|
    J_z     = |e_pos_z|

A sequence costs the sum over its H points (Eq. 3) of the weighted sum of
the four; :func:`trajectory_costs` keeps each weighted sub-cost of each
sample, (K, 4) in the order of :data:`COST_NAMES` (the dashboard shows
them), and their row sum is the total J.

Two guards that do not change the cost of any physically sensible
prediction: a predicted bumpiness below zero (a regression can undershoot;
a variance cannot) counts as zero, and ||P_goal|| is at least
``CostWeights.min_goal_norm`` (1 cm) so a goal on the robot does not divide
by zero.
"""

from __future__ import annotations

import dataclasses

import torch

__all__ = ["CostWeights", "COST_NAMES", "trajectory_costs", "point_costs"]

COST_NAMES = ("goal", "bumpy", "ori", "z")


@dataclasses.dataclass(frozen=True, kw_only=True)
class CostWeights:
    # The paper gives no weights. J_goal is divided by the goal's distance, so
    # with goal = 1 a 15 m goal pulls 1/15 per metre while slower driving cuts
    # the predicted bumpiness of every point: the car crawled at the minimum
    # speed into the ditch (0/3). goal = 12 was the best of 4, 6, 8, 12 on the
    # tuning worlds 2000-2011 (docs/NAVIGATION.md), never the test worlds.
    goal: float = 12.0
    bumpy: float = 1.0
    ori: float = 0.5
    z: float = 1.0
    min_goal_norm: float = 0.01  # m

    def as_tensor(self, device: torch.device | str = "cpu") -> torch.Tensor:
        return torch.tensor([self.goal, self.bumpy, self.ori, self.z], dtype=torch.float32, device=device)

    @classmethod
    def parse(cls, text: str) -> CostWeights:
        """``"goal=1,bumpy=2"`` (names of COST_NAMES; others keep their default)."""
        kw: dict[str, float] = {}
        for item in filter(None, (s.strip() for s in text.split(","))):
            name, sep, value = item.partition("=")
            name = name.strip()
            if not sep or name not in COST_NAMES:
                raise ValueError(f"bad cost weight {item!r}: expected NAME=VALUE with NAME in {', '.join(COST_NAMES)}")
            kw[name] = float(value)
        return cls(**kw)

    def to_dict(self) -> dict[str, float]:
        return {n: getattr(self, n) for n in COST_NAMES}


def point_costs(
    *,
    positions: torch.Tensor,
    orientations: torch.Tensor,
    bumpiness: torch.Tensor,
    goal: torch.Tensor,
    min_goal_norm: float = 0.01,
) -> torch.Tensor:
    """Unweighted Eq. 4 at every point, (K, H, 4) in the order of COST_NAMES."""
    goal = goal.to(positions)
    goal_norm = torch.linalg.norm(goal).clamp_min(min_goal_norm)
    j_goal = torch.linalg.norm(goal - positions, dim=-1) / goal_norm
    j_bumpy = bumpiness.to(positions).clamp_min(0.0)
    j_ori = orientations.to(positions).abs().sum(dim=-1)
    j_z = positions[..., 2].abs()
    return torch.stack([j_goal, j_bumpy, j_ori, j_z], dim=-1)


def trajectory_costs(
    *,
    positions: torch.Tensor,
    orientations: torch.Tensor,
    bumpiness: torch.Tensor,
    goal: torch.Tensor,
    weights: CostWeights = CostWeights(),
) -> torch.Tensor:
    """Weighted sub-costs summed over each trajectory's points, (K, 4) in the order of COST_NAMES.

    positions (K, H, 3), orientations (K, H, 3) roll/pitch/yaw, bumpiness
    (K, H), goal (3,): all in base_link at plan time. ``.sum(1)`` is J.
    """
    per_point = point_costs(
        positions=positions,
        orientations=orientations,
        bumpiness=bumpiness,
        goal=goal,
        min_goal_norm=weights.min_goal_norm,
    )
    return per_point.sum(dim=1) * weights.as_tensor(positions.device).to(positions.dtype)
