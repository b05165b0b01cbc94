"""The navigation cost, Eq. 4 of the paper.

For every predicted point of a trajectory (positions and orientations in
base_link at plan time):

    J_goal  = ||P_goal - e_pos|| / ||P_goal||
    J_bumpy = e_bumpy
    J_ori   = |roll| + |pitch| + |yaw|
    J_z     = |e_pos_z|

and a sequence costs the weighted sum over its points (Eq. 3). Every
sub-cost of every sample is kept: the dashboard shows them.
"""

from __future__ import annotations

import dataclasses

import torch

__all__ = ["CostWeights", "COST_NAMES", "trajectory_costs"]

COST_NAMES = ("goal", "bumpy", "ori", "z")


@dataclasses.dataclass(frozen=True, kw_only=True)
class CostWeights:
    goal: float = 1.0
    bumpy: float = 1.0
    ori: float = 0.5
    z: float = 1.0

    def as_tensor(self, device: torch.device | str = "cpu") -> torch.Tensor:
        return torch.tensor([self.goal, self.bumpy, self.ori, self.z], dtype=torch.float32, device=device)


def trajectory_costs(
    *,
    positions: torch.Tensor,
    orientations: torch.Tensor,
    bumpiness: torch.Tensor,
    goal: torch.Tensor,
    weights: CostWeights = CostWeights(),
) -> torch.Tensor:
    """Weighted sub-costs, (K, 4) in the order of COST_NAMES.

    positions (K, H, 3), orientations (K, H, 3) roll/pitch/yaw, bumpiness
    (K, H), goal (3,): all in base_link at plan time.
    """
    goal = goal.to(positions)
    goal_norm = torch.linalg.norm(goal).clamp_min(1e-3)  # a goal on the robot: avoid 0/0
    j_goal = torch.linalg.norm(goal - positions, dim=-1) / goal_norm
    j_bumpy = bumpiness
    j_ori = orientations.abs().sum(dim=-1)
    j_z = positions[..., 2].abs()
    per_point = torch.stack([j_goal, j_bumpy, j_ori, j_z], dim=-1)  # (K, H, 4)
    return per_point.sum(dim=1) * weights.as_tensor(positions.device)
