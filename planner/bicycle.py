"""A kinematic-bicycle dynamics model: the planner's floor, blind to the terrain.

It has the learned models' planning interface (``prepare_image``, ``encode``
once, ``rollout`` of K action sequences, a :class:`planner.models.Prediction`
in the start base_link frame) but never looks at the image: the ground is
flat, nothing is bumpy (bumpiness 0), nothing tilts. The reference point is
base_link, the centre of the rear axle, where a kinematic bicycle's velocity
points along the body:

    yaw' = v tan(steering) / wheelbase,   x' = v cos(yaw),   y' = v sin(yaw)

integrated exactly over ``substeps`` per model step (constant speed and
curvature within a substep: circular arcs). The speed starts at
the state's forward velocity and follows the command, rising at most
``max_accel`` (the agent's slew limit) and falling at once (the agent never
slew-limits slowing down); ``max_accel=None`` follows commands at once.

The wheelbase is a number given by the caller (planner never imports
robot_agent; the simulator's is ``CarParams().wheelbase`` = 0.50 m).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from torch import nn

from .models.common import Prediction

__all__ = ["BicycleConfig", "KinematicBicycle"]


@dataclasses.dataclass(kw_only=True)
class BicycleConfig:
    wheelbase: float = 0.50  # m
    dt: float = 0.3  # s per model step
    horizon: int = 10
    substeps: int = 3  # integration steps per model step (0.1 s each: the agent's tick)
    max_accel: float | None = 2.0  # m/s^2 on speed increases; None: no lag

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


class KinematicBicycle(nn.Module):
    """Terrain-blind kinematic bicycle with the DynamicsModel planning API."""

    name = "bicycle"
    needs_image = False

    def __init__(self, config: BicycleConfig | None = None, *, wheelbase: float | None = None):
        super().__init__()
        cfg = config or BicycleConfig()
        if wheelbase is not None:
            cfg = dataclasses.replace(cfg, wheelbase=float(wheelbase))
        if cfg.wheelbase <= 0 or cfg.dt <= 0 or cfg.substeps < 1:
            raise ValueError("wheelbase, dt and substeps must be positive")
        self.config = cfg

    def prepare_image(self, rgb: np.ndarray | None = None, depth_m: np.ndarray | None = None) -> None:
        """The image is not used."""
        return None

    def encode(self, image: torch.Tensor | None, state: torch.Tensor) -> dict[str, torch.Tensor]:
        """Only the forward velocity (state[..., 0], :data:`planner.labels.STATE_NAMES`) is kept."""
        state = torch.as_tensor(state, dtype=torch.float32)
        return {"v0": state.reshape(-1, state.shape[-1])[:, 0].clamp_min(0.0)}

    def rollout(self, encoding: dict[str, torch.Tensor], actions: torch.Tensor) -> Prediction:
        c = self.config
        actions = torch.as_tensor(actions, dtype=torch.float32)
        n, H = actions.shape[:2]
        v0 = encoding["v0"]
        v = v0.expand(n).clone() if v0.shape[0] == 1 else v0.clone()
        x = actions.new_zeros(n)
        y = actions.new_zeros(n)
        yaw = actions.new_zeros(n)
        h_dt = c.dt / c.substeps
        dv = None if c.max_accel is None else c.max_accel * h_dt
        xs, ys, yaws = [], [], []
        for h in range(H):
            speed, steer = actions[:, h, 0], actions[:, h, 1]
            curv = torch.tan(steer) / c.wheelbase
            for _ in range(c.substeps):
                if dv is None:
                    v = speed
                else:
                    v = torch.where(speed > v, torch.minimum(v + dv, speed), speed)
                dyaw = v * curv * h_dt
                half = 0.5 * dyaw
                # the exact arc: chord = v dt sin(half) / half, along the mid heading
                chord = (
                    v
                    * h_dt
                    * torch.where(
                        half.abs() < 1e-4, 1 - half * half / 6, torch.sin(half) / torch.where(half == 0, 1.0, half)
                    )
                )
                mid = yaw + half
                x = x + chord * torch.cos(mid)
                y = y + chord * torch.sin(mid)
                yaw = yaw + dyaw
            xs.append(x)
            ys.append(y)
            yaws.append(yaw)
        X, Y, W = torch.stack(xs, 1), torch.stack(ys, 1), torch.stack(yaws, 1)  # (n, H)
        positions = torch.stack([X, Y, torch.zeros_like(X)], dim=-1)
        cos, sin = torch.cos(W), torch.sin(W)
        zero, one = torch.zeros_like(W), torch.ones_like(W)
        rotations = torch.stack([cos, -sin, zero, sin, cos, zero, zero, zero, one], dim=-1).reshape(n, H, 3, 3)
        # one-step changes, body frame of the previous step
        Xp = torch.cat([X.new_zeros(n, 1), X[:, :-1]], 1)
        Yp = torch.cat([Y.new_zeros(n, 1), Y[:, :-1]], 1)
        Wp = torch.cat([W.new_zeros(n, 1), W[:, :-1]], 1)
        ddx, ddy = X - Xp, Y - Yp
        dp = torch.stack(
            [
                torch.cos(Wp) * ddx + torch.sin(Wp) * ddy,
                -torch.sin(Wp) * ddx + torch.cos(Wp) * ddy,
                torch.zeros_like(X),
            ],
            dim=-1,
        )
        dr = torch.stack([torch.zeros_like(W), torch.zeros_like(W), W - Wp], dim=-1)
        return Prediction(dp=dp, dr=dr, bump=torch.zeros(n, H), positions=positions, rotations=rotations)

    def forward(self, image, state, actions) -> Prediction:
        return self.rollout(self.encode(image, state), actions)
