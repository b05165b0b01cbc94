"""How long a reset to a new world keeps the 10 Hz loop from ticking, blocking
(the old path, ``reset`` builds the world on the loop) and in the background
(``driver.prepare``/``ready`` while the loop ticks with the car held still),
runs interleaved so that both see the same load.

    python -m cropnav.robot_agent.bench_reset [--runs 2] [--no-render]
"""

from __future__ import annotations

import time

import numpy as np

from .agent import Agent, AgentConfig


def one_reset(*, background: bool, render: bool, seed: int = 2) -> dict[str, float]:
    """One reset from world ``seed`` to ``seed + 1`` at 10 Hz: the longest wall
    time between two ticks and inside one tick, the time until the new world is
    in, and the ticks meanwhile."""
    from .sim import SimDriver

    driver = SimDriver(world_seed=seed, render=render)
    agent = Agent(driver, config=AgentConfig(build_in_background=background))
    try:
        for _ in range(5):  # the renderer's first frames are slow: not the reset's
            agent.step()
        starts: list[float] = []
        longest_step = 0.0
        deadline = time.monotonic()
        asked = done = 0.0
        tick = 0
        while True:
            if tick == 3:
                asked = time.monotonic()
                agent.reset_world(seed + 1)
            t = time.monotonic()
            starts.append(t)
            agent.step()
            longest_step = max(longest_step, time.monotonic() - t)
            tick += 1
            if tick > 3 and agent.world_seed == seed + 1 and agent.building_world is None:
                done = time.monotonic()
                break
            deadline += agent.config.dt
            lag = deadline - time.monotonic()
            if lag > 0:
                time.sleep(lag)
            elif lag < -1.0:
                deadline = time.monotonic()
        for _ in range(3):
            time.sleep(agent.config.dt)
            starts.append(time.monotonic())
            agent.step()
        gaps = np.diff(starts)
        return {
            "swapped_s": done - asked,
            "ticks": tick - 3,
            "longest_step_s": longest_step,
            "longest_gap_s": float(gaps.max()),
            "gaps_over_2_ticks": int((gaps > 2 * agent.config.dt).sum()),
        }
    finally:
        agent.close()
        driver.close()


def main(argv: list[str] | None = None) -> int:
    from cropnav.planner.cli_args import ArgumentParser, int_at_least

    parser = ArgumentParser(prog="python -m cropnav.robot_agent.bench_reset", description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int_at_least(1), default=2, help="pairs of runs (default 2)")
    parser.add_argument("--no-render", action="store_true", help="the sim without its camera")
    args = parser.parse_args(argv)
    render = not args.no_render
    print(f"reset to a new world at 10 Hz, full-size course, rendering {'on' if render else 'off'}")
    print(
        f"{'path':11s} {'swapped s':>9s} {'ticks':>5s} {'longest tick ms':>15s} {'longest gap ms':>14s} {'gaps > 0.2 s':>12s}"
    )
    for _ in range(args.runs):
        for background in (False, True):
            r = one_reset(background=background, render=render)
            print(
                f"{'background' if background else 'blocking':11s} {r['swapped_s']:9.2f} {r['ticks']:5.0f} "
                f"{r['longest_step_s'] * 1e3:15.0f} {r['longest_gap_s'] * 1e3:14.0f} {r['gaps_over_2_ticks']:12d}"
            )
    return 0


if __name__ == "__main__":
    import sys

    from cropnav.planner.cli_args import run_main

    sys.exit(run_main(main, prog="python -m cropnav.robot_agent.bench_reset"))
