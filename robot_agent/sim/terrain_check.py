"""`cropnav bench terrain`: evidence that the terrain matters.

Drives the car along lanes of each terrain type and prints the mean 1-s
variance of the IMU's z acceleration (the paper's bumpiness label) per type,
then drives into a tree and prints the spike.

Lanes run on a course with wide dirt margins and no trees (so that each lane
stays on one type): three straw lanes (crossing roots), the
dirt lane between the straw and the road edge (with rocks), the grass lane
beyond the ditch, and entries into the ditch from the road at 35 degrees.
The tree hit uses the default course of the same seed. A window's type is the
highest-priority type any wheel touched (straw < dirt < grass < rock < root <
ditch), so "straw" windows never touched anything else.
"""

from __future__ import annotations

import math
import sys

import numpy as np

from ..driver import Command, ImuSample
from .course import TERRAIN_TYPES, CourseParams
from .driver import SimDriver
from .scenarios import drive, follow_command, labelled_windows, place_on_course

LANE_PARAMS = CourseParams(dirt_margin=(1.1, 1.1), trees=False, rock_density=3.0)


def run_lanes(seed: int, speed: float, seconds: float) -> dict[str, list[float]]:
    drv = SimDriver(world_seed=seed, render=False, course_params=LANE_PARAMS)
    p = LANE_PARAMS
    half = 0.5 * p.path_width
    dirt_d = half + 0.5 * p.dirt_margin[0]
    grass_d = half + p.dirt_margin[0] + p.edge_slope + p.ditch_width + p.outer_slope + 1.2
    per: dict[str, list[float]] = {k: [] for k in TERRAIN_TYPES}
    lanes = [
        ("straw", 0.0),
        ("straw", 0.25),
        ("straw", -0.25),
        ("dirt", dirt_d),
        ("dirt", -dirt_d),
        ("grass", grass_d),
        ("grass", -grass_d),
    ]
    for _, d_off in lanes:
        drv.reset()
        place_on_course(drv, 3.0, d_off)
        r = drive(drv, seconds, lambda d_off=d_off: follow_command(drv, d_off, speed), stop_on_termination=False)
        for typ, var, _ in labelled_windows(r, drv.ground_truth_trace()):
            per[typ].append(var)
    # ditch entries: from the dirt margin, 35 degrees towards the ditch, at speed
    for k in range(8):
        side = 1.0 if k % 2 == 0 else -1.0
        drv.reset()
        place_on_course(drv, 5.0 + 7.0 * k, side * (half + 0.3), heading_offset=side * math.radians(35))
        r = drive(drv, 4.0, lambda: Command(speed=speed, steering=0.0), stop_on_termination=False)
        for typ, var, _ in labelled_windows(r, drv.ground_truth_trace(), skip=0.5, min_speed=0.0):
            if typ == "ditch":
                per[typ].append(var)
    drv.close()
    return per


def run_tree(seed: int, speed: float) -> dict:
    drv = SimDriver(world_seed=seed, render=False)
    c = drv.course
    # the first tree at the road edge ahead of the start
    best = None
    for t in c.trees:
        s, d = c.frenet(t.x, t.y)
        if 8.0 < s < 60.0 and abs(d) < 2.5 and (best is None or s < best[0]):
            best = (float(s), t)
    if best is None:
        drv.close()
        return {}
    s, t = best
    # 4 m before the trunk on the path centreline, heading for the trunk
    p0 = c.point_along(s - 4.0)
    yaw = math.atan2(t.y - p0[1], t.x - p0[0])
    drv.place(p0[0] - 0.25 * math.cos(yaw), p0[1] - 0.25 * math.sin(yaw), yaw)
    r = drive(drv, 4.0, lambda: Command(speed=speed, steering=0.0), stop_on_termination=False)
    imu = [x for x in r if isinstance(x, ImuSample)]
    ts = np.array([x.stamp for x in imu])
    az = np.array([x.linear_acceleration[2] for x in imu])
    ax = np.array([x.linear_acceleration[0] for x in imu])
    term = drv.termination()
    drv.close()
    # the highest 1-s variance over sliding windows
    best_var = max(az[i : i + 100].var() for i in range(0, len(az) - 100, 5))
    return {
        "termination": term.value if term else None,
        "max_window_var": float(best_var),
        "peak_abs_az_minus_g": float(np.abs(az - 9.81).max()),
        "peak_decel_x": float(-ax.min()),
        "t": ts,
    }


MIN_WINDOWS = 5  # of each of straw, root and ditch before the ratio is judged


def verdict(per: dict[str, list[float]], *, seconds: float, speed: float) -> tuple[str, int]:
    """The verdict on 'ditch and roots >= 3x straw', saying what was measured, and the exit
    status (0 also when there are too few windows to judge)."""
    counts = {k: len(per.get(k, [])) for k in ("straw", "root", "ditch")}
    measured = (
        f"{', '.join(f'{k} {n}' for k, n in counts.items())} windows from {seconds:g} s per lane at {speed:g} m/s"
    )
    head = "ditch and roots >= 3x straw"
    if min(counts.values()) < MIN_WINDOWS:
        return (f"{head}: too short to judge ({measured}; need >= {MIN_WINDOWS} windows of each: try --seconds 10)", 0)
    straw, root, ditch = (float(np.mean(per[k])) for k in ("straw", "root", "ditch"))
    ok = ditch >= 3 * straw and root >= 3 * straw
    return (
        f"{head}: {'yes' if ok else 'NO'} (ditch {ditch / straw:.1f}x, root {root / straw:.1f}x straw; {measured})",
        0 if ok else 1,
    )


def main(argv: list[str] | None = None) -> int:
    from cropnav.planner.cli_args import ArgumentParser, nonnegative_int, positive_float

    ap = ArgumentParser(prog="cropnav bench terrain", description=__doc__.split("\n")[0])
    ap.add_argument("--world-seed", type=nonnegative_int, default=0)
    ap.add_argument("--speed", type=positive_float, default=1.5, help="m/s")
    ap.add_argument("--seconds", type=positive_float, default=10.0, help="per lane")
    args = ap.parse_args(argv)
    per = run_lanes(args.world_seed, args.speed, args.seconds)
    print(
        f"bumpiness = variance of IMU z acceleration over 1 s windows, (m/s^2)^2, "
        f"world seed {args.world_seed}, {args.speed} m/s, {args.seconds:g} s per lane"
    )
    print(f"{'terrain':<8} {'windows':>7} {'mean':>8} {'median':>8} {'x straw':>8}")
    straw = float(np.mean(per["straw"])) if per["straw"] else float("nan")
    for typ in ("straw", "dirt", "grass", "rock", "root", "ditch"):
        v = per[typ]
        if not v:
            print(f"{typ:<8} {0:>7} {'-':>8} {'-':>8} {'-':>8}")
            continue
        m = float(np.mean(v))
        ratio = f"{m / straw:>8.1f}" if straw == straw else f"{'-':>8}"
        print(f"{typ:<8} {len(v):>7} {m:>8.3f} {float(np.median(v)):>8.3f} {ratio}")
    tree = run_tree(args.world_seed, 2.0)
    if tree:
        times = f" ({tree['max_window_var'] / straw:.0f}x straw)" if straw == straw else ""
        print(
            f"tree hit at 2.0 m/s: termination={tree['termination']}, highest 1-s variance "
            f"{tree['max_window_var']:.2f}{times}, "
            f"peak |a_z - g| {tree['peak_abs_az_minus_g']:.1f} m/s^2, "
            f"peak deceleration {tree['peak_decel_x']:.1f} m/s^2"
        )
    line, code = verdict(per, seconds=args.seconds, speed=args.speed)
    print(line)
    return code


if __name__ == "__main__":
    from cropnav.planner.cli_args import run_main

    sys.exit(run_main(main, prog="cropnav bench terrain"))
