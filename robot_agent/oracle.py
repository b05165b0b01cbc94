"""The oracle planner: the upper bound, whose "dynamics model" is the simulator itself.

:class:`SimRollout` has the learned models' planning interface: ``encode``
snapshots the :class:`~robot_agent.sim.SimDriver` (``get_state``);
``rollout`` drives each of the K sampled sequences through the simulator
(physics only, ``camera=False``, each 0.3 s step as three 10 Hz ticks through
the agent's own clamp-and-slew :class:`~robot_agent.control.CommandShaper`,
starting from the command in effect), records the true pose at each step
(``ground_truth()``, in base_link at plan time) and the bumpiness as the
training labels define it (variance of the IMU's z acceleration over the last
1 s, the second before the plan included), and restores the snapshot
(``set_state``) after each sample and at the end. The same sampler and the
same Eq. 4 cost then choose, through the same :func:`planner.planning.plan_step`
as every other planner (:class:`OraclePlanner` is a
:class:`~robot_agent.navigation.NavigationPlanner`).

Two things differ from a model, and both favour the oracle, as an upper
bound should:

- The goal is re-expressed from the true pose, not the VIO's.
- A sample whose rollout ends in a termination (stuck, collision, flipped,
  off the map) stops there; its remaining points keep the last pose and get
  bumpiness ``termination_bump`` (5 (m/s^2)^2 by default, above a ditch's
  ~2): a car stuck in the leaves stops shaking, but must not look smooth.

Cost: one sample is 3 s of physics (~0.1 s of CPU on a free core), so K must
be small: 32 by default (``ORACLE_SAMPLES``) against the models' 1024 -- a
plan takes seconds of wall time, which closed-loop evaluation does not
charge to the oracle (it applies a fixed latency instead; see eval_nav).
"""

from __future__ import annotations

import collections
import dataclasses
from typing import Any

import numpy as np
import torch

from planner.geometry import matrix_to_rotvec, quat_to_matrix
from planner.models.common import Prediction

from .control import CommandShaper
from .driver import Command
from .modes import Observation
from .navigation import NavigationConfig, NavigationPlanner

__all__ = ["SimRollout", "OraclePlanner", "ORACLE_SAMPLES"]

ORACLE_SAMPLES = 32


class SimRollout:
    """Roll command sequences out through a SimDriver and come back (the oracle's model)."""

    name = "oracle"
    needs_image = False

    def __init__(self, driver: Any, *, dt: float = 0.3, tick: float = 0.1, bump_window: float = 1.0,
                 termination_bump: float = 5.0):
        self.driver = driver
        self.dt = dt
        self.tick = tick
        self.ticks_per_step = max(1, int(round(dt / tick)))
        self.bump_window = bump_window
        self.termination_bump = termination_bump
        self.imu_history: list[tuple[float, float]] = []  # (stamp, z acceleration) before the plan
        self.rollouts = 0

    def prepare_image(self, rgb=None, depth_m=None) -> None:
        return None

    def set_history(self, imu: Any) -> None:
        self.imu_history = [(float(s.stamp), float(s.linear_acceleration[2])) for s in imu]

    def encode(self, image: Any, state: Any) -> dict[str, Any]:
        drv = self.driver
        gt = drv.ground_truth()
        return {"state": drv.get_state(), "p0": np.asarray(gt.position, dtype=np.float64),
                "R0": quat_to_matrix(gt.orientation), "command": drv.command, "t0": drv.time}

    def rollout(self, encoding: dict[str, Any], actions: torch.Tensor) -> Prediction:
        drv = self.driver
        a = np.asarray(actions, dtype=np.float64)
        k, H = a.shape[:2]
        snap, p0, R0, cmd0 = encoding["state"], encoding["p0"], encoding["R0"], encoding["command"]
        P = np.zeros((k, H, 3))
        R = np.tile(np.eye(3), (k, H, 1, 1))
        B = np.zeros((k, H))
        try:
            for i in range(k):
                drv.set_state(snap)
                shaper = CommandShaper(drv.limits, dt=self.tick)
                shaper.last = cmd0
                imu = collections.deque(self.imu_history)
                for h in range(H):
                    for _ in range(self.ticks_per_step):
                        drv.send(shaper.apply(Command(speed=float(a[i, h, 0]), steering=float(a[i, h, 1]))))
                        for r in drv.advance(self.tick, camera=False):
                            acc = getattr(r, "linear_acceleration", None)
                            if acc is not None:
                                imu.append((float(r.stamp), float(acc[2])))
                    gt = drv.ground_truth()
                    P[i, h] = R0.T @ (np.asarray(gt.position) - p0)
                    R[i, h] = R0.T @ quat_to_matrix(gt.orientation)
                    t = drv.time
                    while imu and imu[0][0] <= t - self.bump_window + 1e-9:
                        imu.popleft()
                    B[i, h] = float(np.var([z for _, z in imu])) if len(imu) > 1 else 0.0
                    if drv.termination() is not None:
                        P[i, h + 1:] = P[i, h]
                        R[i, h + 1:] = R[i, h]
                        B[i, h:] = max(B[i, h], self.termination_bump)
                        break
                self.rollouts += 1
        finally:
            drv.set_state(snap)
        # one-step changes in the previous step's body frame (for completeness: the cost uses P, R, B)
        Pp = np.concatenate([np.zeros((k, 1, 3)), P[:, :-1]], axis=1)
        Rp = np.concatenate([np.tile(np.eye(3), (k, 1, 1, 1)), R[:, :-1]], axis=1)
        RpT = np.swapaxes(Rp, -1, -2)
        dp = np.einsum("khij,khj->khi", RpT, P - Pp)
        dr = matrix_to_rotvec((RpT @ R).reshape(-1, 3, 3)).reshape(k, H, 3)
        f = torch.float32
        return Prediction(dp=torch.as_tensor(dp, dtype=f), dr=torch.as_tensor(dr, dtype=f),
                          bump=torch.as_tensor(B, dtype=f), positions=torch.as_tensor(P, dtype=f),
                          rotations=torch.as_tensor(R, dtype=f))


class OraclePlanner(NavigationPlanner):
    """The NavigationPlanner with the simulator as its model (K = ``ORACLE_SAMPLES`` by default)."""

    def __init__(self, driver: Any, *, config: NavigationConfig | None = None, termination_bump: float = 5.0):
        if config is None:
            config = NavigationConfig()
            config.samples = dataclasses.replace(config.samples, num_samples=ORACLE_SAMPLES)
        self.driver = driver
        super().__init__(SimRollout(driver, dt=config.samples.dt, termination_bump=termination_bump),
                         config=config, name="oracle")

    def robot_pose(self, obs: Observation) -> tuple[np.ndarray, np.ndarray]:
        gt = self.driver.ground_truth()
        return np.asarray(gt.position), np.asarray(gt.orientation)

    def model_input(self, obs: Observation):
        self.model.set_history(obs.imu)
        return None, np.zeros(8, np.float32)
