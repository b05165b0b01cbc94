"""`cropnav agent`: the onboard process, on the simulator by default.

Listens on the wire interface (tcp/127.0.0.1:7448 unless told otherwise),
publishes every sensor topic and a 2 Hz status, answers mode, e-stop,
release, goal, reset and recording requests, and drives at 10 Hz in real
time (``--lockstep``: as fast as the CPU allows, for tests). SIGINT and
SIGTERM stop the car, close the episode file and the bus, and exit 0.
"""

from __future__ import annotations

import argparse
import datetime
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .agent import Agent, AgentConfig
from .collect import DEFAULT_DRIVER, _resolve
from .wire import DEFAULT_ENDPOINT, Bus, BusSecretError, bus_secret, check_endpoints

log = logging.getLogger("cropnav.robot_agent.agent_main")

DRIVERS = {  # --driver's names
    "sim": DEFAULT_DRIVER,
    "synthetic": "cropnav.robot_agent.synthetic_driver:SyntheticDriver",
    "ros2": "cropnav.robot_agent.ros2.driver:Ros2Driver",  # built from --robot-config (_ros2_driver)
}


def build_parser() -> argparse.ArgumentParser:
    from cropnav.planner.cli_args import ArgumentParser, endpoint, nonnegative_int, port, positive_float, positive_int

    p = ArgumentParser(prog="cropnav agent", description=__doc__.split("\n\n")[0])
    p.add_argument("--world-seed", type=nonnegative_int, default=0, help="the simulated world (default 0)")
    p.add_argument(
        "--listen",
        action="append",
        type=endpoint,
        default=None,
        metavar="ENDPOINT",
        help=f"Zenoh endpoint to listen on (repeatable; default {DEFAULT_ENDPOINT}); beyond loopback it needs "
        "the bus secret",
    )
    p.add_argument(
        "--bus-secret-file",
        default=None,
        metavar="PATH",
        help="the bus secret, in a file only you may read (default $CROPNAV_BUS_SECRET or "
        "$CROPNAV_BUS_SECRET_FILE): Zenoh user/password authentication on the bus, and the key of "
        "the agent's identity proof",
    )
    p.add_argument("--lockstep", action="store_true", help="run as fast as possible instead of in real time (tests)")
    p.add_argument(
        "--record-dir", default="recordings", help="episode files go to RECORD_DIR/<start time>/ (default recordings)"
    )
    p.add_argument(
        "--deadman", type=positive_float, default=0.5, help="teleop: stop after this long without a valid command, s"
    )
    p.add_argument(
        "--sensor-timeout", type=positive_float, default=0.5, help="navigate: stop when the camera is this stale, s"
    )
    p.add_argument(
        "--max-goal-distance", type=positive_float, default=50.0, help="farthest accepted goal from the robot, m"
    )
    p.add_argument("--episode-seconds", type=positive_float, default=60.0, help="collect mode: longest episode, s")
    p.add_argument(
        "--episodes-per-world",
        type=positive_int,
        default=4,
        help="collect mode: episodes from the start pose of one world before the next world (default 4)",
    )
    p.add_argument("--mode", default="idle", choices=("idle", "collect"), help="mode at start (default idle)")
    p.add_argument(
        "--model",
        default=None,
        metavar="PATH|NAME",
        help="navigate with this dynamics model: a model file, a shipped name (crop_lstm, badgr_modified: "
        "planner/weights/NAME.pt), bicycle (terrain-blind) or oracle (the simulator itself)",
    )
    p.add_argument(
        "--samples", type=positive_int, default=None, help="navigate: sampled sequences K (default 1024; oracle 256)"
    )
    p.add_argument("--sampler", default="mppi", choices=("mppi", "random"), help="navigate: sampler (default mppi)")
    p.add_argument(
        "--cost-weights",
        default="",
        metavar="goal=12,bumpy=1,ori=0.5,z=1",
        help="navigate: Eq. 4 weights (unnamed ones keep their defaults)",
    )
    p.add_argument(
        "--navigate-time-limit",
        type=positive_float,
        default=None,
        help="navigate: give up (failure 'timeout') after this many seconds",
    )
    p.add_argument(
        "--plan-samples",
        type=positive_int,
        default=None,
        help="navigate: trajectories per Plan message, the cheapest (default: all K)",
    )
    p.add_argument(
        "--max-plan-age",
        type=positive_float,
        default=1.0,
        help="navigate: stop the car when the plan in force is older than this, s (default 1)",
    )
    p.add_argument(
        "--threads",
        type=nonnegative_int,
        default=2,
        help="torch CPU threads for the planner (0: torch's default; default 2)",
    )
    p.add_argument(
        "--seconds", type=positive_float, default=None, help="exit after this many seconds of driving (tests)"
    )
    p.add_argument(
        "--driver",
        default="sim",
        metavar="sim|synthetic|ros2|MODULE:CLASS",
        help="the robot: sim (MuJoCo, the default), synthetic (a flat course drawn without a simulator, "
        "robot_agent.synthetic_driver: light, for the dashboard), ros2 (a robot whose own stack speaks "
        "ROS 2 on rmw_zenoh, named by --robot-config), or a Driver class",
    )
    p.add_argument(
        "--foxglove",
        action="store_true",
        help="also serve the Foxglove WebSocket protocol (camera, depth, IMU, odometry, tf, the plan drawn)",
    )
    p.add_argument("--foxglove-host", default="127.0.0.1", help="Foxglove: address to bind (default 127.0.0.1)")
    p.add_argument("--foxglove-port", type=port, default=8765, help="Foxglove: port (default 8765)")
    p.add_argument(
        "--foxglove-token",
        default=None,
        help="Foxglove: the token a client must give (?token=) beyond loopback (default $CROPNAV_TOKEN)",
    )
    p.add_argument(
        "--ros2",
        action="store_true",
        help="also be a ROS 2 node on rmw_zenoh (topics, teleop from Twist/Ackermann, services; docs/ROS2.md)",
    )
    p.add_argument(
        "--ros2-connect",
        action="append",
        type=endpoint,
        default=None,
        metavar="ENDPOINT",
        help="ROS 2: the rmw_zenohd router to connect to (repeatable; default tcp/127.0.0.1:7447)",
    )
    p.add_argument(
        "--ros-domain-id",
        type=nonnegative_int,
        default=None,
        help="ROS 2: the domain (default $ROS_DOMAIN_ID, else 0)",
    )
    p.add_argument(
        "--robot-config",
        default=None,
        metavar="FILE",
        help="--driver ros2: the robot's topics, frames, command and limits (YAML; docs/robot_config.example.yaml)",
    )
    p.add_argument("--log-level", default="INFO", type=str.upper, choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    return p


def main(argv: Sequence[str] | None = None) -> int:
    from cropnav.planner.cli_args import one_line, usage_error
    from cropnav.planner.cost import CostWeights

    args = build_parser().parse_args(argv)
    try:
        CostWeights.parse(args.cost_weights)
    except (TypeError, ValueError) as exc:
        return usage_error("cropnav agent", f"--cost-weights {args.cost_weights!r}: {exc}")
    robot_config = None
    if (args.driver == "ros2") != (args.robot_config is not None):
        return usage_error("cropnav agent", "--driver ros2 and --robot-config FILE go together")
    if args.robot_config is not None:
        from .ros2.config import RobotConfigError, load_robot_config

        if args.lockstep or args.mode == "collect":  # collect resets the robot between episodes
            return usage_error(
                "cropnav agent", "a real robot runs in real time and cannot be reset: no --lockstep or --mode collect"
            )
        try:
            robot_config = load_robot_config(args.robot_config)
        except RobotConfigError as exc:
            return usage_error("cropnav agent", str(exc))
    from .foxglove_bridge import is_loopback

    try:
        secret = bus_secret(file=args.bus_secret_file)
        check_endpoints(args.listen or [DEFAULT_ENDPOINT], secret)
    except (BusSecretError, ValueError) as exc:
        return usage_error("cropnav agent", str(exc))
    foxglove_token = args.foxglove_token or os.environ.get("CROPNAV_TOKEN") or None
    if args.foxglove and not is_loopback(args.foxglove_host) and not foxglove_token:
        return usage_error(
            "cropnav agent", f"--foxglove-host {args.foxglove_host} is beyond loopback: give --foxglove-token"
        )
    logging.basicConfig(
        level=getattr(logging, args.log_level.upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    listen = args.listen or [DEFAULT_ENDPOINT]
    run_dir = Path(args.record_dir) / datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    model = None
    if args.model is not None:
        # torch/torchvision before the renderer draws its first frame (importing them later crashes)
        try:
            model = _load_model(args)
        except Exception as exc:  # noqa: BLE001 - a file that is no model (pickle, zip, format errors)
            print(f"cropnav agent: error: cannot load the model {args.model}: {one_line(exc)}", file=sys.stderr)
            return 1
    try:
        if robot_config is not None:
            driver = _ros2_driver(args, robot_config)
        else:
            driver = _resolve(DRIVERS.get(args.driver, args.driver))(
                world_seed=args.world_seed, realtime=not args.lockstep, render=True
            )
    except Exception as exc:  # noqa: BLE001 - say why there is no robot
        print(f"cropnav agent: error: cannot start the driver {args.driver}: {one_line(exc)}", file=sys.stderr)
        return 1
    planner = None
    if args.model is not None:
        try:
            planner = _make_planner(args, model, driver)
        except (ValueError, TypeError) as exc:
            print(f"cropnav agent: error: cannot build the planner: {one_line(exc)}", file=sys.stderr)
            driver.close()
            return 1
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    agent = None
    try:
        with Bus(listen=listen, secret=secret) as bus:
            config = AgentConfig(
                world_seed=args.world_seed,
                record_dir=run_dir,
                deadman=args.deadman,
                sensor_timeout=args.sensor_timeout,
                max_goal_distance=args.max_goal_distance,
                episode_seconds=args.episode_seconds,
                episodes_per_world=args.episodes_per_world,
                navigate_time_limit=args.navigate_time_limit,
                wall_stamps=not args.lockstep,
                stamp_epoch=float(int(time.time())),  # --lockstep: driver time from the run's start
                # real time: plan off the loop, which never waits for it; lockstep keeps plans in the
                # tick (reproducible), and so does the oracle, which reads the simulator the loop steps
                plan_in_background=not args.lockstep and args.model != "oracle",
                max_plan_age=args.max_plan_age,
                write_index=True,
            )
            agent = Agent(driver, bus=bus, config=config, clock=time.monotonic, planner=planner)
            bridge = None
            if args.foxglove:  # reads the agent's own topics from its bus
                from .foxglove_bridge import FoxgloveBridge

                bridge = FoxgloveBridge(bus, host=args.foxglove_host, port=args.foxglove_port, token=foxglove_token)
                print(f"cropnav agent: Foxglove on ws://{args.foxglove_host}:{bridge.port}", flush=True)
            ros2 = _ros2_bridge(args, bus, driver) if args.ros2 else None  # reads and writes the agent's bus
            if args.mode != "idle":
                reply = agent.set_mode(args.mode)
                if not reply.ok:
                    print(f"cropnav agent: {reply.message}", file=sys.stderr)
                    return 1
            print(
                f"cropnav agent: {driver.name} world {args.world_seed}, listening on {', '.join(listen)}, "
                f"{'lockstep' if args.lockstep else 'real time'}, mode {agent.mode.value}"
                f"{', planner ' + planner.name if planner is not None else ''}",
                flush=True,
            )
            try:
                agent.run(seconds=args.seconds, realtime=not args.lockstep, stop=stop)
            finally:
                agent.close()
                if bridge is not None:
                    bridge.close()
                if ros2 is not None:
                    ros2.close()
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        driver.close()
    print(
        f"cropnav agent: stopped after {agent.steps if agent else 0} ticks; "
        f"{len(agent.episodes) if agent else 0} episode(s) in {run_dir}",
        flush=True,
    )
    return 0


def _ros2_driver(args: argparse.Namespace, robot_config: Any):
    """The robot of --robot-config over ROS 2 (robot_agent/ros2/driver.py); waits for its camera."""
    driver_class = _resolve(DRIVERS["ros2"])
    domain = args.ros_domain_id
    if domain is None and robot_config.domain is None:
        domain = int(os.environ.get("ROS_DOMAIN_ID") or 0)
    return driver_class(robot_config, connect=args.ros2_connect, domain=domain)


def _ros2_bridge(args: argparse.Namespace, bus: Bus, driver: Any):
    """The agent as a ROS 2 node on rmw_zenoh (robot_agent/ros2/bridge.py)."""
    from .ros2.bridge import Ros2Bridge
    from .ros2.node import ROUTER

    domain = args.ros_domain_id if args.ros_domain_id is not None else int(os.environ.get("ROS_DOMAIN_ID") or 0)
    wheelbase = float(getattr(getattr(driver, "car_params", None), "wheelbase", getattr(driver, "wheelbase", 0.5)))
    connect = args.ros2_connect or [ROUTER]
    bridge = Ros2Bridge(bus, domain=domain, connect=connect, wheelbase=wheelbase)
    print(
        f"cropnav agent: ROS 2 node /{bridge.robot}/cropnav_agent, domain {domain}, via {', '.join(connect)}",
        flush=True,
    )
    return bridge


def _load_model(args: argparse.Namespace):
    """The dynamics model (None for the oracle, whose model is the driver); imports torch."""
    # OpenMP's workers spin after each parallel region by default, taking the cores the
    # 10 Hz loop and the renderer need; passive ones sleep (read when torch loads OpenMP)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import torch

    import cropnav.planner.models  # noqa: F401  (torchvision now, before any rendering)

    from .navigation import load_dynamics_model

    if args.threads:
        torch.set_num_threads(args.threads)
    return None if args.model == "oracle" else load_dynamics_model(args.model)


def build_planner(
    spec: str, *, config=None, driver: Any = None, weights_dir: str | Path | None = None, wheelbase: float | None = None
):
    """A navigation planner by name (see ``--model``): ``oracle`` needs the SimDriver
    (``driver``); ``bicycle`` takes the wheelbase from ``driver.car_params`` when given."""
    # torch is imported only when a planner is wanted
    from .navigation import PLANNER_NAMES, NavigationPlanner, load_dynamics_model
    from .oracle import OraclePlanner

    if wheelbase is None:
        wheelbase = float(getattr(getattr(driver, "car_params", None), "wheelbase", 0.5))
    if spec == "oracle":
        if driver is None:
            raise ValueError("the oracle planner needs the simulator (driver=SimDriver)")
        return OraclePlanner(driver, config=config)
    model = load_dynamics_model(spec, weights_dir=weights_dir, wheelbase=wheelbase)
    name = spec if spec in PLANNER_NAMES else str(getattr(model, "name", Path(spec).stem))
    return NavigationPlanner(model, config=config, name=name)


def _make_planner(args: argparse.Namespace, model, driver):
    import dataclasses

    from cropnav.planner.cost import CostWeights

    from .navigation import NavigationConfig, NavigationPlanner

    config = NavigationConfig(
        sampler=args.sampler, weights=CostWeights.parse(args.cost_weights), message_samples=args.plan_samples
    )
    if args.model == "oracle":
        from .oracle import ORACLE_SAMPLES

        if not hasattr(driver, "get_state"):
            raise ValueError("the oracle needs the simulator driver")
        config.samples = dataclasses.replace(config.samples, num_samples=args.samples or ORACLE_SAMPLES)
        return build_planner("oracle", config=config, driver=driver)
    if args.samples:
        config.samples = dataclasses.replace(config.samples, num_samples=args.samples)
    wheelbase = getattr(getattr(driver, "car_params", None), "wheelbase", getattr(driver, "wheelbase", None))
    if getattr(model, "name", "") == "bicycle" and wheelbase is not None:  # the sim's car, a ROS 2 robot's config
        model.config = dataclasses.replace(model.config, wheelbase=float(wheelbase))
    name = args.model if "/" not in args.model and not args.model.endswith(".pt") else getattr(model, "name", "model")
    return NavigationPlanner(model, config=config, name=name)


if __name__ == "__main__":
    from cropnav.planner.cli_args import run_main

    sys.exit(run_main(main, prog="cropnav agent"))
