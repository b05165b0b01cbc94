"""Write the shipped sample frame (planner/samples/frame.npz) from the simulator.

The car starts on the course of one world, drives ahead at a constant
command through the agent's command shaper for ``--seconds``, and the last
camera frame and VIO reading of that drive, with a goal ``--distance`` metres
along the path, are saved: what :func:`planner.load_frame` reads and the
other examples plan from. Lockstep simulation, so the same arguments give the
same frame::

    MUJOCO_GL=egl .venv/bin/python examples/make_sample_frame.py --out planner/samples/frame.npz
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cropnav.planner.cli_args import ArgumentParser, finite_float, nonnegative_int, positive_float, run_main

ROOT = Path(__file__).resolve().parents[1]
TICK = 0.1  # s, the agent's control period


def make_frame(*, world_seed: int, seconds: float, speed: float, steering: float, distance: float) -> dict:
    """The npz fields (planner/samples/README.md lists them)."""
    # here, not at the top, so that --help and a bad argument answer at once; torch before any
    # MuJoCo renderer draws (importing it afterwards crashes the process)
    import cropnav.planner.models  # noqa: F401
    from cropnav.planner.geometry import camera_to_dict
    from cropnav.robot_agent.control import CommandShaper
    from cropnav.robot_agent.driver import CameraFrame, Command, VioPose
    from cropnav.robot_agent.navigation import goal_in_base
    from cropnav.robot_agent.sim import SimDriver

    drv = SimDriver(world_seed=world_seed)
    try:
        shaper = CommandShaper(drv.limits, dt=TICK)
        frame = pose = None
        for _ in range(max(1, round(seconds / TICK))):
            drv.send(shaper.apply(Command(speed=speed, steering=steering)))
            for r in drv.advance(TICK):
                if isinstance(r, CameraFrame):
                    frame = r
                elif isinstance(r, VioPose):
                    pose = r
        if frame is None or pose is None:
            raise RuntimeError("the drive produced no camera frame")
        goal_odom = np.array([*drv.course.point_along(distance)[:2], 0.0])
        depth_mm = np.round(np.where(frame.depth > 0, frame.depth, 0.0) * 1000.0).clip(0, 65535)
        return {
            "rgb": frame.rgb,
            # 16UC1 millimetres, as the wire carries depth: half the bytes of float32, 0 = no return
            "depth_mm": depth_mm.astype(np.uint16),
            "linear_velocity": np.asarray(pose.linear_velocity, np.float64),
            "angular_velocity": np.asarray(pose.angular_velocity, np.float64),
            "orientation": np.asarray(pose.orientation, np.float64),
            "position": np.asarray(pose.position, np.float64),
            "goal": goal_in_base(goal_odom, pose.position, pose.orientation),
            "goal_odom": goal_odom,
            "camera": np.array(json.dumps(camera_to_dict(drv.camera))),
            "stamp": np.array(frame.stamp),
            "world_seed": np.array(world_seed),
            "command": np.array([speed, steering]),
        }
    finally:
        drv.close()


def main(argv: Sequence[str] | None = None) -> int:
    p = ArgumentParser(prog="make_sample_frame.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=ROOT / "planner" / "samples" / "frame.npz", help="npz to write")
    p.add_argument("--world-seed", type=nonnegative_int, default=1000, help="world (1000-1009: the test worlds)")
    p.add_argument("--seconds", type=positive_float, default=2.0, help="drive before the frame")
    p.add_argument("--speed", type=finite_float, default=1.5, help="m/s")
    p.add_argument("--steering", type=finite_float, default=0.0, help="rad")
    p.add_argument("--distance", type=positive_float, default=15.0, help="goal, metres along the path")
    args = p.parse_args(argv)
    fields = make_frame(
        world_seed=args.world_seed,
        seconds=args.seconds,
        speed=args.speed,
        steering=args.steering,
        distance=args.distance,
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out, **fields)
    g = fields["goal"]
    print(
        f"wrote {args.out} ({args.out.stat().st_size / 1e3:.0f} kB): world {args.world_seed}, "
        f"t = {float(fields['stamp']):.1f} s, goal ({g[0]:.2f}, {g[1]:.2f}) m in base_link"
    )
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main, prog="make_sample_frame.py"))
