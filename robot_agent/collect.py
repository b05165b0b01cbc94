"""`cropnav collect`: headless random-command data collection, faster than real time.

No bus: each worker process runs a lockstep driver (the simulator by default)
and an :class:`~robot_agent.agent.Agent` in collect mode, which records every
topic of each episode in-process. Output::

    OUT/episodes/ep_00000.mcap ...   one MCAP episode (ros2 profile) each
    OUT/index.json                   what was collected (rewritten after every episode)
    OUT/index.csv                    the same episode table, for a spreadsheet

Episode ``i`` runs in world ``--world-seed + i // --episodes-per-world``:
the first episode of a world builds it for its seed (the simulator generates
its course, a few seconds), the next ones in that world reset the car to the
start pose (milliseconds; fresh sensor noise). Random commands are seeded by
``(command seed, i)``. A worker always takes a whole world, in order, so an
episode's data does not depend on ``--jobs``. An episode ends when the car is
stuck, flipped, collided or off the map (``driver.termination()``), or after
``--seconds``; the next one starts from a reset. The random commands are
described in :mod:`robot_agent.random_commands`. With ``--continue-after S``
the simulator goes on for S s past a collision or stall before it reports it;
each episode's end metadata says so (``continue_after_s``, written by
:mod:`robot_agent.recorder` from the driver's ``TerminationParams``), and
``cropnav dataset build`` then appends no held pose to it.

With ``--ray ADDRESS`` each world's episodes are one Ray task instead
(:mod:`robot_agent.ray_tasks`: one CPU and ``--task-memory`` each, retried
once); workers write the episodes into ``OUT`` themselves, so ``OUT`` must
be on storage every worker sees, and the index is rewritten here as each
episode is reported. A world that fails twice is listed under ``failed`` in
the index (``complete`` false) and the command exits 1 after the others.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import logging
import os
import queue
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from .agent import Agent, AgentConfig
from .modes import Mode
from .random_commands import RandomCommandConfig
from .recorder import EpisodeSummary, write_index

__all__ = ["collect", "main", "DEFAULT_DRIVER"]

log = logging.getLogger(__name__)

DEFAULT_DRIVER = "cropnav.robot_agent.sim:SimDriver"  # the installed name: found from any folder
TASK_MEMORY_MB = 2048  # what a Ray task reserves: one simulator and its renderer (1.0-1.6 GB measured, docs/SCALE.md)


def _resolve(factory: str | Callable[..., Any]) -> Callable[..., Any]:
    if not isinstance(factory, str):
        return factory
    module, _, attr = factory.partition(":")
    if not attr:
        raise ValueError(f"a driver is given as module:Name, got {factory!r}")
    return getattr(importlib.import_module(module), attr)


def _driver_factory(args: argparse.Namespace) -> str | Callable[..., Any]:
    """--driver with the learning-v2 options bound (a partial pickles for the --jobs and Ray workers)."""
    if not args.continue_after and not args.randomise_appearance:
        return args.driver
    import functools

    from .sim import AppearanceRanges, TerminationParams

    kw: dict[str, Any] = {}
    if args.continue_after:
        kw["termination_params"] = TerminationParams(continue_after=args.continue_after)
    if args.randomise_appearance:
        kw["appearance_ranges"] = AppearanceRanges()
    return functools.partial(_resolve(args.driver), **kw)


def _make_driver(factory: str | Callable[..., Any], world_seed: int) -> Any:
    return _resolve(factory)(world_seed=world_seed, realtime=False, render=True)


def _run_episode(agent: Agent, index: int, report: Callable[[float, float], None]) -> EpisodeSummary:
    """One collect episode (index ``index``) on ``agent``, stepping in lockstep.
    ``report(simulated, credit)``: seconds simulated since the last report, and
    the unused budget of an episode that ended early (for the progress bar)."""
    agent.collector.schedule(index, count=1)
    reply = agent.set_mode(Mode.COLLECT)
    if not reply.ok:
        raise RuntimeError(f"cannot collect: {reply.message}")
    dt = agent.config.dt
    pending = 0.0
    done = len(agent.episodes)
    while agent.mode is Mode.COLLECT:
        agent.step()
        pending += dt
        if pending >= 1.0 - 1e-9:
            report(pending, 0.0)
            pending = 0.0
    if len(agent.episodes) <= done:
        raise RuntimeError(f"episode {index} left collect mode without a file")
    summary = agent.episodes[-1]
    covered = round(summary.sim_seconds / dt) * dt  # steps already counted, reported or pending
    report(pending, max(0.0, agent.config.episode_seconds - covered))  # a short episode counts as its full share
    return summary


def _worker(factory: Any, world_seed: int, config: AgentConfig, tasks: Any, results: Any, worker: int) -> None:
    """A collection process: takes episode indices from ``tasks`` until None."""
    logging.basicConfig(level=logging.WARNING, format=f"worker {worker}: %(levelname)s %(name)s: %(message)s")
    driver = agent = None
    try:
        task = tasks.get()
        if task is None:
            return
        # built for its first world (a base-seed world would be rebuilt at once: the same data, seconds lost)
        driver = _make_driver(factory, world_seed + task[0] // config.episodes_per_world)
        agent = Agent(driver, config=config)
        results.put(("ready", worker, driver.name, dataclasses.asdict(driver.limits)))
        while task is not None:
            for index in task:
                summary = _run_episode(agent, index, lambda s, c: results.put(("progress", worker, (s, c))))
                results.put(("episode", worker, summary.to_dict()))
            task = tasks.get()
    except BaseException:  # noqa: BLE001 - report everything to the parent
        results.put(("error", worker, traceback.format_exc()))
    finally:
        try:
            if agent is not None:
                agent.close()
            if driver is not None:
                driver.close()
        finally:
            results.put(("done", worker, None))


@dataclasses.dataclass
class CollectResult:
    out: Path
    index: dict
    wall_seconds: float
    sim_seconds: float

    @property
    def realtime_factor(self) -> float:
        return self.sim_seconds / self.wall_seconds if self.wall_seconds > 0 else float("inf")


def _ray_world(factory: Any, world_seed: int, config: AgentConfig, indices: list[int], *, emit: Any) -> dict:
    """A Ray task: one world's episodes, in order, each emitted as its file is closed."""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    driver = _make_driver(factory, world_seed + indices[0] // config.episodes_per_world)
    agent = None
    try:
        agent = Agent(driver, config=config)
        limits = {"limits": dataclasses.asdict(driver.limits), "driver_name": driver.name}
        episodes = []
        for index in indices:
            d = _run_episode(agent, index, lambda s, c: None).to_dict()
            emit({"episode": d, **limits})
            episodes.append(d)
        return {"episodes": episodes, **limits}
    finally:
        try:
            if agent is not None:
                agent.close()
        finally:
            driver.close()


def collect(
    out: str | os.PathLike,
    *,
    episodes: int,
    seconds: float,
    world_seed: int = 0,
    episodes_per_world: int = 4,
    jobs: int = 1,
    driver: str | Callable[..., Any] = DEFAULT_DRIVER,
    commands: RandomCommandConfig | None = None,
    command_seed: int | None = None,
    progress: bool = True,
    ray: str | None = None,
    task_memory_mb: int | None = None,
    stamp_epoch: float | None = None,
) -> CollectResult:
    """Collect ``episodes`` episodes of at most ``seconds`` each into ``out``.

    ``ray``: run each world as a Ray task on that cluster (``local``, ``auto``
    or an address; see :mod:`robot_agent.ray_tasks`), ``jobs`` then sizes a
    ``local`` cluster. ``stamp_epoch``: where the stamps count from (default:
    the run's start, in whole seconds); two runs given the same one write the
    same messages."""
    if episodes < 1 or seconds <= 0:
        raise ValueError("need at least one episode of positive length")
    out = Path(out).resolve() if ray else Path(out)  # a Ray worker's cwd is not ours
    ep_dir = out / "episodes"
    config = AgentConfig(
        world_seed=world_seed,
        episodes_per_world=max(1, episodes_per_world),
        record_dir=ep_dir,
        episode_seconds=seconds,
        commands=commands or RandomCommandConfig(),
        command_seed=command_seed,
        wall_stamps=False,
        # lockstep stamps from the run's start (rosbag2 tools), not 1970
        stamp_epoch=float(int(time.time())) if stamp_epoch is None else float(stamp_epoch),
    )
    k = config.episodes_per_world
    worlds = [list(range(w, min(w + k, episodes))) for w in range(0, episodes, k)]
    jobs = max(1, min(jobs, len(worlds)))
    info: dict[str, Any] = {
        "world_seed": world_seed,
        "episodes_per_world": k,
        "seed_rule": "episode i: world seed world_seed + i // episodes_per_world, from the start pose; "
        "random commands seeded by (command_seed, i)",
        "command_seed": world_seed if command_seed is None else command_seed,
        "episodes_requested": episodes,
        "seconds": seconds,
        "dt": config.dt,
        "jobs": jobs,
        "driver": driver if isinstance(driver, str) else getattr(driver, "__qualname__", repr(driver)),
        "commands": dataclasses.asdict(config.commands),
        "complete": False,
    }
    if ray:
        info["ray"] = ray
    summaries: list[dict] = []
    t0 = time.perf_counter()

    from tqdm import tqdm

    # The bar counts the episode budget (episodes x seconds): an episode that ends
    # early counts in full. The postfix says what was really simulated.
    bar = tqdm(
        total=episodes * seconds,
        desc="collect",
        disable=not progress,
        dynamic_ncols=True,
        bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} s budget [{elapsed}<{remaining}{postfix}]",
    )
    simulated = [0.0]

    def postfix() -> str:
        elapsed = max(time.perf_counter() - t0, 1e-9)
        return f"{len(summaries)}/{episodes} episodes, {simulated[0]:.0f} s simulated, {simulated[0] / elapsed:.1f}x real time"

    def on_episode(d: dict, limits: dict | None, name: str | None) -> None:
        summaries.append(d)
        if limits is not None:
            info["limits"] = limits
            info["driver_name"] = name
        elapsed = time.perf_counter() - t0
        info["wall_seconds"] = round(elapsed, 2)
        write_index(out, summaries, info=info)
        bar.set_postfix_str(postfix())

    def advance(stepped: float, credit: float) -> None:
        simulated[0] += stepped
        bar.set_postfix_str(postfix(), refresh=False)
        bar.update(stepped + credit)

    try:
        if ray:
            _on_ray(ray, driver, world_seed, config, worlds, jobs, task_memory_mb, bar, info, advance, on_episode, out)
        elif jobs == 1:
            drv = _make_driver(driver, world_seed)
            agent = Agent(drv, config=config)
            limits = dataclasses.asdict(drv.limits)
            try:
                for i in range(episodes):
                    summary = _run_episode(agent, i, advance)
                    on_episode(summary.to_dict(), limits, drv.name)
            finally:
                agent.close()
                drv.close()
        else:
            _parallel(driver, world_seed, config, worlds, jobs, advance, on_episode)
        info["complete"] = True
    finally:
        bar.close()
        wall = time.perf_counter() - t0
        sim = sum(d["sim_seconds"] for d in summaries)
        info["wall_seconds"] = round(wall, 2)
        info["realtime_factor"] = round(sim / wall, 2) if wall > 0 else None
        index = write_index(out, summaries, info=info)
    return CollectResult(out=out, index=index, wall_seconds=wall, sim_seconds=sim)


def _on_ray(address, driver, world_seed, config, worlds, jobs, memory_mb, bar, info, advance, on_episode, out) -> None:
    from . import ray_tasks

    seen: set[int] = set()  # a retried world reports its episodes again: count each once

    def episode(key: str, item: dict) -> None:
        d = item["episode"]
        if d["index"] in seen:
            return
        seen.add(d["index"])
        sim = float(d["sim_seconds"])
        advance(sim, max(0.0, config.episode_seconds - sim))  # the budget, as the other paths count it
        on_episode(d, item["limits"], item["driver_name"])

    def result(key: str, value: dict) -> None:
        for d in value["episodes"]:
            episode(key, {"episode": d, "limits": value["limits"], "driver_name": value["driver_name"]})

    def show(s: ray_tasks.Status) -> None:
        bar.set_description_str(f"collect on Ray, worlds: {s}")

    k = config.episodes_per_world
    items = [(f"world {world_seed + w[0] // k}", (driver, world_seed, config, w)) for w in worlds]
    with ray_tasks.cluster(address, local_cpus=jobs):
        failures = ray_tasks.run(
            _ray_world,
            items,
            resources=ray_tasks.Resources(cpus=1, memory_mb=memory_mb),
            on_result=result,
            on_emit=episode,
            on_status=show,
            shared_dir=out,
        )
    if failures:
        info["failed"] = [
            {"task": f.key, "episodes": list(w), "attempts": f.attempts, "error": f.error}
            for f in failures
            for key, (*_, w) in items
            if key == f.key
        ]
        raise RuntimeError(
            f"{len(failures)} of {len(items)} worlds failed twice (listed in index.json under failed): "
            + "; ".join(f"{f.key}: {f.error}" for f in failures)
        )


def _parallel(driver, world_seed, config, worlds, jobs, advance, on_episode) -> None:
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")  # a fresh interpreter per worker: no inherited GL/zenoh state
    tasks, results = ctx.Queue(), ctx.Queue()
    for world in worlds:  # a task is one world's episodes, run in order by one worker
        tasks.put(world)
    for _ in range(jobs):
        tasks.put(None)
    procs = [
        ctx.Process(target=_worker, args=(driver, world_seed, config, tasks, results, w), daemon=True)
        for w in range(jobs)
    ]
    for p in procs:
        p.start()
    limits: dict[int, tuple[str, dict]] = {}
    done: set[int] = set()
    errors: list[str] = []
    try:
        while len(done) < jobs:
            try:
                kind, worker, payload, *rest = results.get(timeout=1.0)
            except queue.Empty:
                for w, p in enumerate(procs):
                    if w not in done and p.exitcode is not None:
                        done.add(w)
                        errors.append(f"worker {w} died (exit code {p.exitcode})")
                continue
            if kind == "ready":
                limits[worker] = (payload, rest[0])
            elif kind == "progress":
                advance(*payload)
            elif kind == "episode":
                name, lim = limits.get(worker, (None, None))
                on_episode(payload, lim, name)
            elif kind == "error":
                errors.append(f"worker {worker}:\n{payload}")
                break
            elif kind == "done":
                done.add(worker)
    finally:
        for p in procs:
            if errors and p.is_alive():
                p.terminate()
            p.join(timeout=30)
            if p.is_alive():
                p.kill()
    if errors:
        raise RuntimeError("collection failed:\n" + "\n".join(errors))


def build_parser():
    from cropnav.planner.cli_args import (
        ArgumentParser,
        nonnegative_float,
        nonnegative_int,
        positive_float,
        positive_int,
        probability,
    )

    parser = ArgumentParser(
        prog="cropnav collect",
        description="Headless random-command data collection in the simulator (lockstep, faster than real time). "
        "Writes OUT/episodes/ep_NNNNN.mcap and OUT/index.json (+ index.csv).",
    )
    parser.add_argument("--episodes", type=positive_int, default=40, help="number of episodes (default 40)")
    parser.add_argument(
        "--seconds", type=positive_float, default=60.0, help="longest episode, simulated seconds (default 60)"
    )
    parser.add_argument(
        "--world-seed",
        type=nonnegative_int,
        default=0,
        help="episode i runs in world WORLD_SEED + i // EPISODES_PER_WORLD (default 0)",
    )
    parser.add_argument(
        "--episodes-per-world",
        type=positive_int,
        default=4,
        help="episodes in one world, each from the start pose, before the next world (default 4)",
    )
    parser.add_argument(
        "--command-seed",
        type=nonnegative_int,
        default=None,
        help="seed of the random commands (default: the world seed)",
    )
    parser.add_argument("--out", default="data/collect", help="output folder (default data/collect)")
    parser.add_argument(
        "--jobs",
        type=positive_int,
        default=min(2, os.cpu_count() or 1),
        help="worker processes, one simulator each (default: min(2, CPUs))",
    )
    from . import ray_tasks

    ray_tasks.add_arguments(parser, memory_mb=TASK_MEMORY_MB)
    parser.add_argument(
        "--overwrite", action="store_true", help="write into an output folder that already holds episodes"
    )
    parser.add_argument(
        "--min-speed", type=nonnegative_float, default=RandomCommandConfig.min_speed, help="slowest random speed, m/s"
    )
    parser.add_argument(
        "--max-speed", type=positive_float, default=None, help="fastest random speed, m/s (default: the car's limit)"
    )
    parser.add_argument("--reverse-probability", type=probability, default=RandomCommandConfig.reverse_probability)
    parser.add_argument("--stop-probability", type=probability, default=RandomCommandConfig.stop_probability)
    parser.add_argument(
        "--min-hold", type=positive_float, default=RandomCommandConfig.min_hold, help="shortest hold of a command, s"
    )
    parser.add_argument(
        "--max-hold", type=positive_float, default=RandomCommandConfig.max_hold, help="longest hold of a command, s"
    )
    parser.add_argument(
        "--heading-gain",
        type=nonnegative_float,
        default=RandomCommandConfig.heading_gain,
        help="heading guard, rad of steering per rad of heading error (0: pure uniform random)",
    )
    parser.add_argument(
        "--continue-after",
        type=nonnegative_float,
        default=0.0,
        metavar="S",
        help="simulate S s past a collision or stall before the episode ends, so the data holds "
        "'throttle on, car not moving' (docs/LEARNING.md); each episode's end metadata records S "
        "(continue_after_s), so `cropnav dataset build` appends no held pose to it",
    )
    parser.add_argument(
        "--randomise-appearance",
        action="store_true",
        help="each world its own look, drawn from ranges that never come near two_months_later (docs/LEARNING.md)",
    )
    parser.add_argument("--driver", default=DEFAULT_DRIVER, help=argparse.SUPPRESS)  # module:Class, for tests
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from cropnav.planner.cli_args import debug_enabled, one_line, usage_error

    args = build_parser().parse_args(argv)
    try:
        commands = RandomCommandConfig(
            min_speed=args.min_speed,
            max_speed=args.max_speed,
            reverse_probability=args.reverse_probability,
            stop_probability=args.stop_probability,
            min_hold=args.min_hold,
            max_hold=args.max_hold,
            heading_gain=args.heading_gain,
        )
    except ValueError as exc:
        return usage_error("cropnav collect", str(exc))
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")

    out = Path(args.out)
    holds_episodes = (out / "index.json").exists() or any((out / "episodes").glob("*.mcap"))
    if holds_episodes and not args.overwrite:
        return usage_error("cropnav collect", f"--out {out} already holds episodes; pass --overwrite or another --out")
    if args.overwrite:
        for old in (out / "episodes").glob("ep_*.mcap"):
            old.unlink()
    try:
        result = collect(
            out,
            episodes=args.episodes,
            seconds=args.seconds,
            world_seed=args.world_seed,
            episodes_per_world=args.episodes_per_world,
            jobs=args.jobs,
            driver=_driver_factory(args),
            commands=commands,
            command_seed=args.command_seed,
            progress=not args.no_progress,
            ray=args.ray,
            task_memory_mb=args.task_memory,
        )
    except KeyboardInterrupt:
        print(f"cropnav collect: interrupted; {out / 'index.json'} lists the episodes finished so far", file=sys.stderr)
        return 130
    except (ValueError, RuntimeError, ImportError) as exc:
        print(f"cropnav collect: error: {exc if debug_enabled() else one_line(exc)}", file=sys.stderr)
        return 1
    idx = result.index
    ended = ", ".join(f"{k} {v}" for k, v in idx["ended_by"].items())
    continued = [e for e in idx["episodes"] if e.get("continue_after_s", 0) > 0]
    if continued:  # recorded in each episode's end metadata: `dataset build` holds no pose after them
        ended += f" (simulated {continued[0]['continue_after_s']:g} s past each collision or stall)"
    size = sum(e["bytes"] for e in idx["episodes"]) / 1e6
    print(
        f"collected {idx['count']} episodes, {result.sim_seconds:.0f} sim s ({idx['frames']} frames, {size:.0f} MB) "
        f"in {result.wall_seconds:.0f} s wall: {result.realtime_factor:.1f}x real time with {idx['jobs']} job(s)\n"
        f"ended by: {ended}\nindex: {out / 'index.json'}"
    )
    return 0


if __name__ == "__main__":
    from cropnav.planner.cli_args import run_main

    sys.exit(run_main(main, prog="cropnav collect"))
