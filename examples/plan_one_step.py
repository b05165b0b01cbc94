"""Plan one step with a shipped model on the shipped sample frame, and print the choice.

What the robot's navigation planner does once per cycle (2 Hz): sample K
command sequences, predict each one's path and bumpiness from the RGB-D
frame, cost them (Eq. 4: goal, bumpiness, orientation, height) and take the
cheapest::

    .venv/bin/python examples/plan_one_step.py --samples 1024 --plot plan.png
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cropnav import planner  # lazy: torch loads with the first model
from cropnav.planner.cli_args import ArgumentParser, nonnegative_int, positive_int, run_main

PROG = "plan_one_step.py"


def save_plot(path: Path, frame: planner.Frame, plan: planner.Plan, *, top: int) -> None:
    """The camera image with the cheapest predicted paths drawn in, and the top view of all K."""
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    best = plan.cheapest(top)
    pos = plan.trajectories.positions
    fig, (ax_img, ax_top) = plt.subplots(1, 2, figsize=(11, 4.2), width_ratios=[1.8, 1], layout="constrained")
    ax_img.imshow(frame.rgb)
    for k in best[::-1]:  # the chosen one drawn last, on top
        uv, ok = frame.camera.project_base(pos[k])
        chosen = k == plan.chosen
        ax_img.plot(uv[ok, 0], uv[ok, 1], color="red" if chosen else "white", lw=2.5 if chosen else 1, alpha=0.9)
    ax_img.set_xlim(0, frame.camera.width - 1)
    ax_img.set_ylim(frame.camera.height - 1, 0)
    ax_img.set_title(f"the {len(best)} cheapest of K = {plan.samples_used} (red: chosen)")
    ax_img.axis("off")
    # top view: x forward up the page, y to the left; every sample from the robot, coloured by its cost
    order = np.argsort(-plan.total)  # the most expensive drawn first
    paths = np.concatenate([np.zeros((pos.shape[0], 1, 2)), pos[:, :, :2]], axis=1)[order][..., ::-1] * [-1, 1]
    lines = LineCollection(paths, array=plan.total[order], cmap="viridis_r", linewidths=0.6)
    ax_top.add_collection(lines)
    ax_top.plot(-plan.trajectory[:, 1], plan.trajectory[:, 0], color="red", lw=2, label="chosen")
    ax_top.plot(-frame.goal[1], frame.goal[0], marker="*", color="orange", ms=14, ls="none", label="goal")
    ax_top.set_xlabel("-y (m, right)")
    ax_top.set_ylabel("x (m, forward)")
    ax_top.set_aspect("equal")
    ax_top.autoscale()
    ax_top.legend(loc="center left", fontsize="small")
    fig.colorbar(lines, ax=ax_top, label="total cost J")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> int:
    p = ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default="crop_lstm", help="a shipped name, a .pt path, or bicycle")
    p.add_argument("--frame", type=Path, default=None, help="a sample-frame npz (default: the shipped one)")
    p.add_argument("--samples", type=positive_int, default=1024, help="K, command sequences sampled")
    p.add_argument("--horizon", type=positive_int, default=10, help="H, steps of 0.3 s")
    p.add_argument("--sampler", choices=("mppi", "random"), default="mppi")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="the sampler's seed (same seed, same plan)")
    p.add_argument("--top", type=positive_int, default=5, help="how many of the cheapest samples to list")
    p.add_argument("--threads", type=positive_int, default=1, help="torch threads for the rollout")
    p.add_argument("--plot", type=Path, default=None, help="also save a figure (PNG) here")
    args = p.parse_args(argv)
    import torch  # after parsing: --help and a bad argument answer at once

    torch.set_num_threads(args.threads)

    model = planner.load_model(args.model)
    frame = planner.load_frame(args.frame)
    plan = planner.plan(
        model,
        rgb=frame.rgb,
        depth=frame.depth,
        state=frame.state,
        goal=frame.goal,
        samples=args.samples,
        horizon=args.horizon,
        sampler=args.sampler,
        seed=args.seed,
    )

    g, tr = frame.goal, plan.trajectories
    print(
        f"model {args.model}, frame at t = {frame.stamp:.1f} s, forward speed {frame.state.linear_velocity[0]:.2f} "
        f"m/s, goal ({g[0]:.2f}, {g[1]:.2f}) m in base_link"
    )
    print(
        f"planned K = {plan.samples_used} sequences of H = {tr.horizon} steps of {tr.dt:g} s "
        f"in {plan.latency * 1e3:.0f} ms; chosen: sample {plan.chosen}"
    )
    print(f"{'step':>4s} {'t s':>5s} {'speed m/s':>9s} {'steer rad':>9s} {'x m':>6s} {'y m':>6s} {'bump':>6s}")
    for h, ((speed, steer), (x, y, _)) in enumerate(zip(plan.commands, plan.trajectory)):
        print(
            f"{h + 1:4d} {(h + 1) * tr.dt:5.1f} {speed:9.2f} {steer:9.3f} {x:6.2f} {y:6.2f} "
            f"{tr.bumpiness[plan.chosen, h]:6.2f}"
        )
    print(f"cheapest {args.top} (weighted sub-costs):")
    print(f"{'rank':>4s} {'sample':>6s} {'total':>8s} " + " ".join(f"{n:>7s}" for n in plan.cost_names))
    for rank, k in enumerate(plan.cheapest(args.top)):
        print(f"{rank + 1:4d} {k:6d} {plan.total[k]:8.3f} " + " ".join(f"{c:7.3f}" for c in plan.costs[k]))
    if args.plot is not None:
        save_plot(args.plot, frame, plan, top=args.top)
        print(f"wrote {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main, prog=PROG))
