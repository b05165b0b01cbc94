"""How long a reset to a new world keeps the 10 Hz loop from ticking, blocking
(the old path, ``reset`` builds the world on the loop) and in the background
(``driver.prepare``/``ready`` while the loop ticks with the car held still),
runs interleaved so that both see the same load.

    python -m cropnav.robot_agent.bench_reset [--runs 2] [--resets 3] [--no-render]
"""

from __future__ import annotations

import time

import numpy as np

from .agent import Agent, AgentConfig


def one_reset(*, background: bool, render: bool, seed: int = 2, resets: int = 1) -> list[dict[str, float]]:
    """``resets`` resets, world ``seed`` to ``seed + 1`` to ... at 10 Hz in one
    driver, each: the longest wall time between two ticks and inside one tick,
    the time until the new world is in, the ticks meanwhile, and whether its
    renderer reused a pooled context (the spare that ``Agent.warm_up`` makes
    in the background runs, then the world before last's)."""
    from .sim import SimDriver

    driver = SimDriver(world_seed=seed, render=render)
    agent = Agent(driver, config=AgentConfig(build_in_background=background))
    out = []
    try:
        if background:
            agent.warm_up()  # as run() does for the live agent
        for _ in range(5):  # the renderer's first frames are slow: not the reset's
            agent.step()
        for k in range(resets):
            target = seed + 1 + k
            starts: list[float] = []
            longest_step = 0.0
            deadline = time.monotonic()
            asked = done = 0.0
            tick = swap_ticks = 0
            after = 3  # ticks after the swap, paced the same (their gaps count too)
            while after:
                if tick == 3:
                    asked = time.monotonic()
                    agent.reset_world(target)
                t = time.monotonic()
                starts.append(t)
                agent.step()
                longest_step = max(longest_step, time.monotonic() - t)
                tick += 1
                if done:
                    after -= 1
                elif tick > 3 and agent.world_seed == target and agent.building_world is None:
                    done = time.monotonic()
                    swap_ticks = tick - 3
                deadline += agent.config.dt
                lag = deadline - time.monotonic()
                if lag > 0:
                    time.sleep(lag)
                elif lag < -1.0:
                    deadline = time.monotonic()
            gaps = np.diff(starts)
            renderer = getattr(driver, "_renderer", None)
            out.append(
                {
                    "swapped_s": done - asked,
                    "ticks": swap_ticks,
                    "longest_step_s": longest_step,
                    "longest_gap_s": float(gaps.max()),
                    "gaps_over_2_ticks": int((gaps > 2 * agent.config.dt).sum()),
                    "reused_context": bool(getattr(renderer, "reused_context", False)),
                }
            )
        return out
    finally:
        agent.close()
        driver.close()


def main(argv: list[str] | None = None) -> int:
    from cropnav.planner.cli_args import ArgumentParser, int_at_least

    parser = ArgumentParser(prog="python -m cropnav.robot_agent.bench_reset", description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int_at_least(1), default=2, help="pairs of runs (default 2)")
    parser.add_argument("--no-render", action="store_true", help="the sim without its camera")
    parser.add_argument(
        "--resets", type=int_at_least(1), default=3, help="resets per driver, one world after another (default 3)"
    )
    args = parser.parse_args(argv)
    render = not args.no_render
    print(f"reset to a new world at 10 Hz, full-size course, rendering {'on' if render else 'off'}")
    print(
        f"{'path':11s} {'reset':>5s} {'swapped s':>9s} {'ticks':>5s} {'longest tick ms':>15s} {'longest gap ms':>14s}"
        f" {'gaps > 0.2 s':>12s} {'context':>8s}"
    )
    for _ in range(args.runs):
        for background in (False, True):
            for k, r in enumerate(one_reset(background=background, render=render, resets=args.resets), start=1):
                print(
                    f"{'background' if background else 'blocking':11s} {k:5d} {r['swapped_s']:9.2f} {r['ticks']:5.0f} "
                    f"{r['longest_step_s'] * 1e3:15.0f} {r['longest_gap_s'] * 1e3:14.0f} {r['gaps_over_2_ticks']:12d}"
                    f" {'reused' if r['reused_context'] else 'fresh':>8s}"
                )
    return 0


if __name__ == "__main__":
    import sys

    from cropnav.planner.cli_args import run_main

    sys.exit(run_main(main, prog="python -m cropnav.robot_agent.bench_reset"))
