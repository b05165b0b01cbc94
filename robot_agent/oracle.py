"""The oracle planner: the upper bound, whose "dynamics model" is the simulator itself.

:class:`SimRollout` has the learned models' planning interface: ``encode``
takes the :class:`~robot_agent.sim.SimDriver`'s true pose and command in
effect; ``rollout`` simulates all K sampled sequences at once from the
driver's current state with :class:`robot_agent.sim.batch.BatchRollout`
(MuJoCo's native multi-threaded rollout of the same physics, 1/300 s steps,
no rendering): each 0.3 s step as three 10 Hz ticks through the agent's
clamp-and-slew shaping (:func:`~robot_agent.sim.batch.shape_commands`,
starting from the command in effect), the true pose at each step's end (in
base_link at plan time) and the bumpiness as the training labels define it
(variance of the z acceleration over the last 1 s, the second before the plan
included: measured IMU before, true acceleration after). The driver itself
is never stepped. The same sampler and the same Eq. 4 cost then choose,
through the same :func:`planner.planning.plan_step` as every other planner
(:class:`OraclePlanner` is a :class:`~robot_agent.navigation.NavigationPlanner`).

Two things differ from a model, and both favour the oracle, as an upper
bound should:

- The goal is re-expressed from the true pose, not the VIO's, and the
  navigator's arrival check reads the true pose too (:meth:`OraclePlanner.arrival_pose`).
- A sample whose rollout ends in a termination (stuck, collision, flipped,
  off the map, off the straw when the driver's protocol has it) stops there;
  its remaining points keep the last pose and get bumpiness
  ``termination_bump`` (5 (m/s^2)^2 by default, above a ditch's ~2): a car
  stuck in the leaves stops shaking, but must not look smooth.

Cost: each sample is H x 0.3 s of physics, ~300 steps of ~80 us of CPU a
second (collision with the height field is most of it), so K = 256
(``ORACLE_SAMPLES``) is ~9 s of wall time per plan on 2 cores at the models'
H = 10 and ~17 s at the H = 20 ``cropnav eval nav`` gives the oracle:
closed-loop evaluation does not charge it to the oracle (it applies a fixed
latency instead; see eval_nav).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np
import torch

from cropnav.planner.geometry import matrix_to_rotvec, quat_to_matrix
from cropnav.planner.labels import window_variance
from cropnav.planner.models.common import Prediction

from .modes import Observation
from .navigation import NavigationConfig, NavigationPlanner

__all__ = ["SimRollout", "OraclePlanner", "ORACLE_SAMPLES", "rolling_start"]

ORACLE_SAMPLES = 256


class SimRollout:
    """Roll command sequences out through a SimDriver's physics, all at once (the oracle's model)."""

    name = "oracle"
    needs_image = False

    def __init__(
        self,
        driver: Any,
        *,
        dt: float = 0.3,
        tick: float = 0.1,
        bump_window: float = 1.0,
        termination_bump: float = 5.0,
        nthread: int = 2,
    ):
        from .sim.batch import BatchRollout

        self.driver = driver
        self.dt = dt
        self.tick = tick
        self.ticks_per_step = max(1, int(round(dt / tick)))
        self.bump_window = bump_window
        self.termination_bump = termination_bump
        self.batch = BatchRollout(driver, nthread=nthread)
        self.imu_history: list[tuple[float, float]] = []  # (stamp, z acceleration) before the plan
        self.rollouts = 0
        self.seconds: list[float] = []  # wall time of each rollout call (K samples)

    def prepare_image(self, rgb=None, depth_m=None) -> None:
        return None

    def set_history(self, imu: Any) -> None:
        self.imu_history = [(float(s.stamp), float(s.linear_acceleration[2])) for s in imu]

    def bumpiness(self, t0: float, stamps: np.ndarray, acc_z: np.ndarray, horizon: int) -> np.ndarray:
        """(K, horizon) bumpiness at the end of each step after ``t0``, as the labels define it
        (planner.labels.window_variance): the measured IMU before the plan (:meth:`set_history`),
        each sample's z acceleration ``acc_z`` (K, L) on ``stamps`` (L,) after (NaN past its termination)."""
        past_t = np.array([st for st, _ in self.imu_history], np.float64)
        past_z = np.array([z for _, z in self.imu_history], np.float64)
        acc_z = np.asarray(acc_z, np.float64)
        full = np.concatenate([np.broadcast_to(past_z, (acc_z.shape[0], len(past_z))), acc_z], axis=1)
        ends = t0 + self.dt * np.arange(1, horizon + 1)
        return window_variance(np.concatenate([past_t, stamps]), full, ends, self.bump_window)[0]

    def encode(self, image: Any, state: Any) -> dict[str, Any]:
        drv = self.driver
        gt = drv.ground_truth()
        return {
            "p0": np.asarray(gt.position, dtype=np.float64),
            "R0": quat_to_matrix(gt.orientation),
            "command": drv.command,
            "t0": drv.time,
        }

    def rollout(self, encoding: dict[str, Any], actions: torch.Tensor) -> Prediction:
        from .sim.batch import shape_commands

        t_wall = time.perf_counter()
        drv = self.driver
        a = np.asarray(actions, dtype=np.float64)
        k, H = a.shape[:2]
        n = self.ticks_per_step
        p0, R0, cmd0 = encoding["p0"], encoding["R0"], encoding["command"]
        ticks = shape_commands(drv.limits, (cmd0.speed, cmd0.steering), np.repeat(a, n, axis=1), dt=self.tick)
        res = self.batch.run(ticks)
        ends = np.arange(n - 1, H * n, n)  # the tick that ends each step
        P = np.einsum("ij,khj->khi", R0.T, res.positions[:, ends] - p0)
        R = np.einsum("ij,khjl->khil", R0.T, res.rotations[:, ends])
        B = self.bumpiness(float(encoding["t0"]), res.imu_stamps, res.acc_z, H)
        stopped = res.termination >= 0
        if stopped.any():
            hs = np.minimum(res.termination_tick // n, H - 1)
            for i in np.nonzero(stopped)[0]:
                B[i, hs[i] :] = max(B[i, hs[i]], self.termination_bump)
        self.rollouts += k
        self.seconds.append(time.perf_counter() - t_wall)
        # one-step changes in the previous step's body frame (for completeness: the cost uses P, R, B)
        Pp = np.concatenate([np.zeros((k, 1, 3)), P[:, :-1]], axis=1)
        Rp = np.concatenate([np.tile(np.eye(3), (k, 1, 1, 1)), R[:, :-1]], axis=1)
        RpT = np.swapaxes(Rp, -1, -2)
        dp = np.einsum("khij,khj->khi", RpT, P - Pp)
        dr = matrix_to_rotvec((RpT @ R).reshape(-1, 3, 3)).reshape(k, H, 3)
        f = torch.float32
        return Prediction(
            dp=torch.as_tensor(dp, dtype=f),
            dr=torch.as_tensor(dr, dtype=f),
            bump=torch.as_tensor(B, dtype=f),
            positions=torch.as_tensor(P, dtype=f),
            rotations=torch.as_tensor(R, dtype=f),
        )


class OraclePlanner(NavigationPlanner):
    """The NavigationPlanner with the simulator as its model (K = ``ORACLE_SAMPLES`` by default)."""

    def __init__(
        self, driver: Any, *, config: NavigationConfig | None = None, termination_bump: float = 5.0, nthread: int = 2
    ):
        if config is None:
            config = NavigationConfig()
            config.samples = dataclasses.replace(config.samples, num_samples=ORACLE_SAMPLES)
        # the upper bound always simulates all K samples: no anytime budget (its plans take seconds)
        config = dataclasses.replace(config, budget_share=None)
        self.driver = driver
        super().__init__(
            SimRollout(driver, dt=config.samples.dt, termination_bump=termination_bump, nthread=nthread),
            config=config,
            name="oracle",
        )

    def robot_pose(self, obs: Observation) -> tuple[np.ndarray, np.ndarray]:
        gt = self.driver.ground_truth()
        return np.asarray(gt.position), np.asarray(gt.orientation)

    def arrival_pose(self, pose):
        """The pose the navigator's arrival check reads: the true one, as the goal is expressed from it
        (with the VIO's, a drifted VIO stopped the car short of a goal it was steering the truth to)."""
        return self.driver.ground_truth()

    def model_input(self, obs: Observation):
        self.model.set_history(obs.imu)
        return None, np.zeros(8, np.float32)


def rolling_start(driver: Any, *, goal_along: float, speed: float = 1.0, seconds: float = 1.0):
    """Drive ``seconds`` at ``speed`` straight on, then return a function that gives the
    planner's :class:`Observation` of that moment (goal ``goal_along`` m along the course)."""
    from .driver import Command, VioPose

    driver.send(Command(speed=speed, steering=0.0))
    readings = driver.advance(seconds, camera=False)
    pose = [r for r in readings if isinstance(r, VioPose)][-1]
    imu = tuple(r for r in readings if hasattr(r, "linear_acceleration"))
    goal = np.array([*driver.course.point_along(goal_along), 0.0])
    return lambda: Observation(
        stamp=driver.time,
        frame=None,
        pose=pose,
        imu=imu,
        goal=goal,
        last_command=driver.command,
        limits=driver.limits,
        camera=driver.camera,
    )


def main(argv: list[str] | None = None) -> int:
    """``cropnav bench oracle``: wall time of one oracle plan per K, on a test-family world."""
    import statistics

    from cropnav.planner.cli_args import ArgumentParser, nonnegative_int, positive_int

    from .sim import SimDriver, TerminationParams
    from .sim.course import FAMILIES

    p = ArgumentParser(prog="cropnav bench oracle", description=main.__doc__.split(":")[1].strip())
    p.add_argument("--ks", type=positive_int, nargs="+", default=[32, 256, 1024])
    p.add_argument("--repeats", type=positive_int, default=2)
    p.add_argument("--nthread", type=positive_int, default=2, help="MuJoCo rollout threads")
    p.add_argument("--world-seed", type=nonnegative_int, default=4000)
    args = p.parse_args(argv)
    drv = SimDriver(
        world_seed=args.world_seed,
        render=False,
        course_params=FAMILIES["test"],
        termination_params=TerminationParams.paper(),
    )
    try:
        observe = rolling_start(drv, goal_along=25.0)
        print(
            f"oracle plan, H = 10 x 0.3 s of physics per sample, {args.nthread} rollout thread(s), world {args.world_seed}"
        )
        for k in args.ks:
            cfg = NavigationConfig(samples=dataclasses.replace(NavigationConfig().samples, num_samples=k))
            oracle = OraclePlanner(drv, config=cfg, nthread=args.nthread)
            times = []
            for _ in range(args.repeats):
                t = time.perf_counter()
                oracle.plan(observe())
                times.append(time.perf_counter() - t)
            print(
                f"K = {k:5d}: {statistics.median(times):7.2f} s per plan (median of {len(times)}), "
                f"{statistics.median(times) / k * 1e3:.1f} ms per sample"
            )
    finally:
        drv.close()
    return 0


if __name__ == "__main__":
    from cropnav.planner.cli_args import run_main

    raise SystemExit(run_main(main, prog="cropnav bench oracle"))
