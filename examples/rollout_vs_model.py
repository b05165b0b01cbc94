"""Drive command sequences in the simulator and compare where the car went with the model's prediction.

The car drives ahead on a course for ``--warmup`` seconds; from there each
sequence (a constant command per ``--command``, and ``--random`` sampled
ones) is driven from the same snapshot of the simulator, through the agent's
command shaper at 10 Hz (each 0.3 s model step held three ticks), and the
true base_link positions at the end of each step, in base_link at the start,
are compared with what :func:`planner.predict` expects from the camera frame
and VIO state seen at the start::

    MUJOCO_GL=egl .venv/bin/python examples/rollout_vs_model.py --model crop_lstm --random 8
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from cropnav.planner.cli_args import ArgumentParser, nonnegative_int, positive_float, positive_int, run_main

if TYPE_CHECKING:
    from cropnav.robot_agent.control import CommandShaper
    from cropnav.robot_agent.sim import SimDriver

PROG = "rollout_vs_model.py"
TICK = 0.1  # s, the agent's control period


def command(text: str) -> tuple[float, float]:
    """``SPEED,STEERING`` (m/s, rad) for ``--command``."""
    try:
        speed, steering = (float(x) for x in text.split(","))
    except ValueError:
        speed = steering = math.nan
    if not (math.isfinite(speed) and math.isfinite(steering)):
        raise argparse.ArgumentTypeError(f"{text!r} is not SPEED,STEERING (two finite numbers, e.g. 1.5,0.2)")
    return speed, steering


def drive(drv: SimDriver, shaper: CommandShaper, sequence: np.ndarray, *, step: float) -> np.ndarray:
    """Drive (H, 2) commands, each held ``step`` s; (H, 3) true positions in base_link at the start."""
    from cropnav.planner.geometry import quat_to_matrix
    from cropnav.robot_agent.driver import Command

    gt = drv.ground_truth()
    p0, R0 = gt.position, quat_to_matrix(gt.orientation)
    ticks = max(1, round(step / TICK))
    out = []
    for speed, steering in sequence:
        for _ in range(ticks):
            drv.send(shaper.apply(Command(speed=float(speed), steering=float(steering))))
            drv.advance(TICK, camera=False)
        out.append(R0.T @ (drv.ground_truth().position - p0))
    return np.array(out)


def main(argv: Sequence[str] | None = None) -> int:
    p = ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default="crop_lstm", help="a shipped name, a .pt path, or bicycle")
    p.add_argument("--world-seed", type=nonnegative_int, default=1000, help="world (1000-1009: the test worlds)")
    p.add_argument("--warmup", type=positive_float, default=2.0, help="seconds driven at 1.5 m/s before the start")
    p.add_argument(
        "--command",
        type=command,
        action="append",
        default=None,
        metavar="SPEED,STEERING",
        help="a constant command over the horizon (repeatable; default 1.5,0 1.5,0.3 1.0,-0.3)",
    )
    p.add_argument("--random", type=nonnegative_int, default=2, help="also this many random-shooting sequences")
    p.add_argument("--horizon", type=positive_int, default=10, help="H, model steps of 0.3 s")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="the random sequences' seed")
    p.add_argument("--threads", type=positive_int, default=1, help="torch threads")
    args = p.parse_args(argv)
    # after parsing, so that --help and a bad argument answer at once; torch before any MuJoCo
    # renderer draws (importing it afterwards crashes the process)
    import torch

    import cropnav.planner.models  # noqa: F401
    from cropnav import planner
    from cropnav.robot_agent.control import CommandShaper
    from cropnav.robot_agent.driver import CameraFrame, Command, VioPose
    from cropnav.robot_agent.sim import SimDriver

    torch.set_num_threads(args.threads)
    model = planner.load_model(args.model)
    H = args.horizon
    consts = args.command or [(1.5, 0.0), (1.5, 0.3), (1.0, -0.3)]
    seqs = [np.tile(np.array(c, np.float32), (H, 1)) for c in consts]
    if args.random:
        smp = planner.make_sampler("random", planner.SamplerConfig(num_samples=args.random, horizon=H), seed=args.seed)
        seqs += list(smp.sample().numpy())
    commands = np.stack(seqs)  # (K, H, 2)

    drv = SimDriver(world_seed=args.world_seed)
    try:
        shaper = CommandShaper(drv.limits, dt=TICK)
        frame = pose = None
        for _ in range(max(1, round(args.warmup / TICK))):
            drv.send(shaper.apply(Command(speed=1.5, steering=0.0)))
            for r in drv.advance(TICK):
                if isinstance(r, CameraFrame):
                    frame = r
                elif isinstance(r, VioPose):
                    pose = r
        if frame is None or pose is None:
            raise RuntimeError("the warm-up produced no camera frame")
        state = planner.RobotState(
            linear_velocity=pose.linear_velocity, angular_velocity=pose.angular_velocity, orientation=pose.orientation
        )
        pred = planner.predict(model, rgb=frame.rgb, depth=frame.depth, state=state, commands=commands)
        start, last = drv.get_state(), shaper.last
        truth = []
        for seq in commands:
            drv.set_state(start)  # every sequence from the same moment, as the planner compares them
            shaper.last = last
            truth.append(drive(drv, shaper, seq, step=pred.dt))
        truth = np.stack(truth)
    finally:
        drv.close()

    err = np.linalg.norm(pred.positions - truth, axis=-1)  # (K, H) m
    print(
        f"model {args.model}, world {args.world_seed}, start at t = {frame.stamp:.1f} s "
        f"({state.linear_velocity[0]:.2f} m/s); {len(commands)} sequences of H = {H} steps of {pred.dt:g} s"
    )
    print(f"{'seq':>3s} {'commands (first step)':>22s} {'reach m':>8s} {'final error m':>13s}")
    for k, seq in enumerate(commands):
        print(
            f"{k:3d} {f'{seq[0, 0]:.2f} m/s, {seq[0, 1]:+.2f} rad':>22s} "
            f"{np.linalg.norm(truth[k, -1, :2]):8.2f} {err[k, -1]:13.3f}"
        )
    print("position error over the horizon (m, over the sequences):")
    print(f"{'step':>4s} {'t s':>5s} {'mean':>7s} {'max':>7s}")
    for h in range(H):
        print(f"{h + 1:4d} {(h + 1) * pred.dt:5.1f} {err[:, h].mean():7.3f} {err[:, h].max():7.3f}")
    print(
        f"final mean error {err[:, -1].mean():.3f} m after {H * pred.dt:g} s "
        f"(mean distance driven {np.linalg.norm(truth[:, -1, :2], axis=-1).mean():.2f} m)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main, prog=PROG))
