"""How far a driver who keeps to the straw strays from it: the figures behind ``off_path``.

``python -m robot_agent.sim.path_check [--worlds 10] [--world-seed 4000] [--course test]``
(``cropnav bench offpath``) drives each world's first 45 m three ways, with
the off_path termination off, and prints how far the car's centre (the
ground point halfway between the axles, the point ``TerminationParams.off_path``
watches) went beyond the straw edge:

- ``careful``: pure pursuit of the centreline (1.5 m lookahead) at 1.5 m/s,
  the stand-in for a human driving with care;
- ``sloppy``: the same driver with a 0.3 s reaction delay (a human's),
  steering noise (0.05 rad, held 0.5 s) and 2 m/s;
- ``straight``: aiming at the 25 m and then the 45 m goal in a straight
  line, as a terrain-blind planner does.

The margin and grace of ``TerminationParams`` are chosen so that the first
two never trigger and the third does (docs/NAVIGATION.md).
"""

from __future__ import annotations

import collections
import math
from collections.abc import Sequence

import numpy as np

from ..driver import Command
from .course import FAMILIES
from .driver import SimDriver, TerminationParams
from .scenarios import follow_command


def _aim_command(driver, goals: np.ndarray, speed: float) -> Command:
    gt = driver.ground_truth()
    goal = goals[0] if gt.s < 24.0 else goals[1]
    alpha = math.atan2(goal[1] - gt.position[1], goal[0] - gt.position[0]) - gt.yaw
    alpha = math.atan2(math.sin(alpha), math.cos(alpha))
    steer = math.atan2(2.0 * driver.car_params.wheelbase * math.sin(alpha), 2.0)
    return driver.limits.clamp(Command(speed=speed, steering=steer))


def drive_and_measure(driver: SimDriver, style: str, *, length: float = 45.0, seed: int = 0) -> dict:
    """Drive ``length`` m along the course in ``style``; the offsets of the car's centre beyond the straw."""
    driver.reset(seed=driver.world_seed)
    rng = np.random.default_rng(seed)
    L = 0.5 * driver.car_params.wheelbase
    queue: collections.deque = collections.deque()
    noise, noise_left = 0.0, 0.0
    beyond, ends = [], "ok"
    goals = driver.course.goals((25.0, 45.0))
    t_end = length / 1.0 + 20.0
    while driver.time < t_end:
        if style == "careful":
            cmd = follow_command(driver, 0.0, 1.5)
        elif style == "sloppy":
            if noise_left <= 0:
                noise, noise_left = float(rng.normal(0.0, 0.05)), 0.5
            noise_left -= 0.1
            c = follow_command(driver, 0.0, 2.0)
            queue.append(Command(speed=c.speed, steering=c.steering + noise))
            cmd = queue.popleft() if len(queue) > 3 else Command(speed=0.0, steering=0.0)
        else:
            cmd = _aim_command(driver, goals, 1.5)
        driver.send(driver.limits.clamp(cmd))
        driver.advance(0.1, camera=False)
        gt = driver.ground_truth()
        mid = gt.position[:2] + L * np.array([math.cos(gt.yaw), math.sin(gt.yaw)])
        beyond.append(float(driver.course.beyond_straw(mid[0], mid[1])))
        if driver.termination() is not None:
            ends = driver.termination().value
            break
        if gt.s >= length:
            break
    b = np.array(beyond)
    return {
        "max_beyond": float(b.max()),
        "p99_beyond": float(np.percentile(b, 99)),
        "end": ends,
        "along": float(driver.ground_truth().s),
    }


def main(argv: Sequence[str] | None = None) -> int:
    from cropnav.planner.cli_args import ArgumentParser, nonnegative_int, positive_int

    p = ArgumentParser(prog="cropnav bench offpath", description=__doc__.splitlines()[0])
    p.add_argument("--worlds", type=positive_int, default=10)
    p.add_argument("--world-seed", type=nonnegative_int, default=4000, help="first world (4000...: tuning worlds)")
    p.add_argument("--course", default="test", choices=sorted(FAMILIES))
    args = p.parse_args(argv)
    tp = TerminationParams.paper()
    rows = collections.defaultdict(list)
    driver = SimDriver(
        world_seed=args.world_seed,
        render=False,
        course_params=FAMILIES[args.course],
        termination_params=TerminationParams(),
    )
    try:
        for i in range(args.worlds):
            driver.reset(seed=args.world_seed + i)
            for style in ("careful", "sloppy", "straight"):
                r = drive_and_measure(driver, style, seed=i)
                rows[style].append(r)
                print(
                    f"world {args.world_seed + i} {style:8s}: centre beyond the straw edge max {r['max_beyond']:+.2f} m "
                    f"(p99 {r['p99_beyond']:+.2f}), reached s = {r['along']:.1f} m, end {r['end']}",
                    flush=True,
                )
    finally:
        driver.close()
    print(
        f"\noff_path fires when the centre is > {tp.off_path_margin:.2f} m beyond the straw edge for "
        f"{tp.off_path_grace:.1f} s"
    )
    for style, rs in rows.items():
        mx = np.array([r["max_beyond"] for r in rs])
        print(
            f"{style:8s}: max beyond the edge over {len(rs)} worlds: median {np.median(mx):+.2f} m, "
            f"worst {mx.max():+.2f} m; worlds past the margin {int(np.sum(mx > tp.off_path_margin))}/{len(rs)}"
        )
    return 0


if __name__ == "__main__":
    from cropnav.planner.cli_args import run_main

    raise SystemExit(run_main(main, prog="cropnav bench offpath"))
