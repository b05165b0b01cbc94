"""`cropnav bench sim`: how fast the simulator runs in lockstep.

Drives the course with a path follower at 10 Hz, every sensor on (RGB-D at
10 Hz, IMU at 100 Hz, VIO at 30 Hz), and prints the real-time factor (sim
seconds per wall second of ``advance``) and the time per rendered frame,
colour and depth separately; then the same without the camera. On a shared
machine the wall-clock figures depend on the other jobs, so it also prints
the CPU time (all threads, llvmpipe's included) per simulated second: its
inverse estimates the real-time factor on otherwise idle cores.

``--worlds N`` times instead N new worlds built one after another as the
agent builds them (``SimDriver.prepare`` on its background thread, the
renderer included, each swapped in when done): each stage's wall and CPU time
(medians), the first world of the process apart (it also pays the one-off
costs: MuJoCo's processing of the tile meshes, a new GL context).
"""

from __future__ import annotations

import os
import statistics
import sys
import time

from .driver import SimDriver
from .scenarios import follow_command


def _run(seed: int, seconds: float, render: bool) -> dict:
    t0 = time.perf_counter()
    drv = SimDriver(world_seed=seed, render=render)
    build = time.perf_counter() - t0
    if render:  # the first frame creates the GL context: not part of the rate
        drv.advance(0.1)
        r = drv._renderer
        r.time_rgb = r.time_depth = 0.0
        r.frames = 0
    n_read = 0
    adv = 0.0
    cpu = 0.0
    steps = int(round(seconds * 10))
    for k in range(steps):
        drv.send(follow_command(drv, 0.0, 1.0 + 0.8 * ((k // 30) % 2)))
        t, c = time.perf_counter(), time.process_time()
        n_read += len(drv.advance(0.1))
        adv += time.perf_counter() - t
        cpu += time.process_time() - c
        if drv.termination() is not None:
            drv.reset()
    out = {
        "build_s": build,
        "sim_s": steps * 0.1,
        "wall_s": adv,
        "rtf": steps * 0.1 / adv,
        "cpu_per_sim_s": cpu / (steps * 0.1),
        "readings": n_read,
    }
    if render:
        r = drv._renderer
        out["rgb_ms"] = 1e3 * r.time_rgb / max(r.frames, 1)
        out["depth_ms"] = 1e3 * r.time_depth / max(r.frames, 1)
        out["frames"] = r.frames
    drv.close()
    return out


# stages of a world build, in order (SimDriver._make_world): on the building
# thread unless said; "total": wall time and the whole process's CPU time
STAGES = (
    ("course", "course (height field, terrain types, trees)"),
    ("noise", "texture noise (thread, during the course)"),
    ("physics", "physics model"),
    ("render_model", "render model (compile, tiles)"),
    ("texture", "texture (thread, during the model)"),
    ("texture_wait", "wait for the texture"),
    ("renderer", "renderer (GL context, MjrContext)"),
    ("total", "total (CPU: all threads)"),
)


def build_worlds(seed: int, n: int, course_params=None) -> tuple[dict, list[dict]]:
    """Build world ``seed`` (the process's first), then worlds ``seed + 1`` ..
    ``seed + n`` one after another in the background (``prepare``, waited
    for), each swapped in and drawn once; their stage times ``{stage: (wall s,
    CPU s)}`` (the first's without the renderer: made at its first frame)."""
    drv = SimDriver(world_seed=seed, course_params=course_params)
    try:
        first = dict(drv.build_timing)
        drv.advance(0.1)
        out = []
        for s in range(seed + 1, seed + 1 + n):
            drv.prepare(s)
            drv._pending[1].result()
            drv.reset(seed=s)
            out.append(dict(drv.build_timing))
            drv.advance(0.1)
        return first, out
    finally:
        drv.close()


def _print_builds(first: dict, builds: list[dict]) -> None:
    print(f"{'stage':44s} {'wall s':>7s} {'CPU s':>7s}   (medians of {len(builds)} worlds; first world wall / CPU)")
    for key, label in STAGES:
        rows = [b[key] for b in builds if key in b]
        if not rows:
            continue
        w, c = statistics.median(r[0] for r in rows), statistics.median(r[1] for r in rows)
        f = first.get(key)
        tail = f"   {f[0]:.3f} / {f[1]:.3f}" if f else ""
        print(f"  {label:42s} {w:7.3f} {c:7.3f}{tail}")
    walls = sorted(b["total"][0] for b in builds)
    print(f"  total wall per world: {', '.join(f'{w:.2f}' for w in walls)} s")


def main(argv: list[str] | None = None) -> int:
    from cropnav.planner.cli_args import ArgumentParser, float_range, nonnegative_int

    ap = ArgumentParser(prog="cropnav bench sim", description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float_range(0.1), default=20.0, help="simulated seconds per run")
    ap.add_argument("--world-seed", type=nonnegative_int, default=0)
    ap.add_argument(
        "--worlds",
        type=nonnegative_int,
        default=0,
        help="instead: time N new worlds' builds, stage by stage (seeds world-seed + 1 ..)",
    )
    ap.add_argument("--course", choices=("train", "test"), default="train", help="course family (with --worlds)")
    args = ap.parse_args(argv)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    if args.worlds:
        from .course import FAMILIES

        print(
            f"cropnav bench sim --worlds: seeds {args.world_seed + 1}-{args.world_seed + args.worlds} "
            f"({args.course} courses), {cores} cores, load {load:.1f}, MUJOCO_GL={os.environ.get('MUJOCO_GL')}"
        )
        _print_builds(*build_worlds(args.world_seed, args.worlds, FAMILIES[args.course]))
        return 0
    print(
        f"cropnav bench sim: world seed {args.world_seed}, {args.seconds:g} s simulated, "
        f"{cores} cores, load {load:.1f}, MUJOCO_GL={os.environ.get('MUJOCO_GL')}"
    )
    full = _run(args.world_seed, args.seconds, render=True)
    print(
        f"all sensors on : real-time factor {full['rtf']:.2f}x "
        f"({full['sim_s']:.1f} s simulated in {full['wall_s']:.2f} s, {full['readings']} readings)"
    )
    print(
        f"  per rendered frame (336x188): RGB {full['rgb_ms']:.1f} ms, depth {full['depth_ms']:.1f} ms "
        f"({full['frames']} frames)"
    )
    print(
        f"  CPU time {full['cpu_per_sim_s']:.3f} s per simulated second (all threads): about "
        f"{1 / full['cpu_per_sim_s']:.1f}x real time on otherwise idle cores"
    )
    print(
        f"  world build {full['build_s']:.2f} s (course, texture, models; the process's first world; "
        "--worlds N: stage by stage)"
    )
    blind = _run(args.world_seed, args.seconds, render=False)
    print(
        f"camera off     : real-time factor {blind['rtf']:.1f}x (physics, IMU, VIO; "
        f"CPU {blind['cpu_per_sim_s']:.3f} s per simulated second)"
    )
    return 0


if __name__ == "__main__":
    from cropnav.planner.cli_args import run_main

    sys.exit(run_main(main, prog="cropnav bench sim"))
