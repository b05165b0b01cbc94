"""The `cropnav` command: one entry point over every layer.

It lives in the top layer because it reaches all of them. Each subcommand is
a module with ``main(argv) -> int`` that parses its own arguments; modules are
imported only when their command runs, so `cropnav --help` is instant, and a
command is listed only once its module exists.

Every command runs through :func:`planner.cli_args.run_main`: an uncaught
exception becomes one line ``cropnav CMD: error: ...`` and exit 1, unless
``cropnav --debug CMD ...`` (or ``CMD ... --debug``, or ``CROPNAV_DEBUG=1``)
asks for the traceback. Bad arguments exit 2 with one line.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys

from cropnav.planner.cli_args import ArgumentParser, run_main, set_debug, usage_error

# name -> (module with main(argv), one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("cropnav.dashboard.demo", "start the simulated agent and the dashboard, print the URL"),
    "agent": ("cropnav.robot_agent.agent_main", "run the onboard agent (simulator by default)"),
    "dashboard": ("cropnav.dashboard.server", "serve the browser dashboard"),
    "collect": ("cropnav.robot_agent.collect", "headless random-command data collection in the simulator"),
    "dataset": ("cropnav.robot_agent.dataset", "build a labelled dataset from recorded episodes"),
    "train": ("cropnav.planner.train", "train Crop-LSTM or a baseline"),
    "replay": ("cropnav.dashboard.replay", "open a log in the dashboard's replay view"),
    "logs": ("cropnav.robot_agent.logs_recover", "logs recover FILE: make a log cut short by a kill readable"),
}

# cropnav eval NAME -> module
EVALS: dict[str, tuple[str, str]] = {
    "offline": ("cropnav.planner.evaluate", "prediction error of the models on a data set (Table 1)"),
    "nav": ("cropnav.robot_agent.eval_nav", "closed-loop point-goal trials in the simulator (Tables 2-3)"),
}

# cropnav bench NAME -> module
BENCHES: dict[str, tuple[str, str]] = {
    "bus": ("cropnav.robot_agent.wire.bench", "latency and loss of live sensor traffic; recorder write rate"),
    "sim": ("cropnav.robot_agent.sim.bench", "simulator real-time factor and time per rendered frame"),
    "terrain": ("cropnav.robot_agent.sim.terrain_check", "z-acceleration variance per terrain type"),
    "offpath": (
        "cropnav.robot_agent.sim.path_check",
        "how far careful, sloppy and straight-line drives stray off the straw",
    ),
    "oracle": ("cropnav.robot_agent.oracle", "seconds per oracle plan (batched MuJoCo rollouts) for K = 32, 256, 1024"),
    "plan": ("cropnav.planner.bench_plan", "plan latency for K = 256, 1024, 4096 samples"),
    "plan-size": (
        "cropnav.dashboard.bench_plan_size",
        "bytes of one K = 1024 plan: bus message, page JSON, page binary",
    ),
    "dashboard": ("cropnav.dashboard.bench", "frame publication to browser paint latency"),
    "replay": ("cropnav.dashboard.bench_replay", "opening and seeking a 10-minute log"),
    "agent": (
        "cropnav.robot_agent.bench_agent",
        "the live agent's camera, IMU and tick rates and e-stop under CPU load",
    ),
    "reset": (
        "cropnav.robot_agent.bench_reset",
        "the control loop while a world is rebuilt: longest tick gap, blocking vs background",
    ),
}


def _available(table: dict[str, tuple[str, str]]) -> dict[str, tuple[str, str]]:
    out = {}
    for name, (module, help_) in table.items():
        try:
            found = importlib.util.find_spec(module) is not None
        except ModuleNotFoundError:
            found = False
        if found:
            out[name] = (module, help_)
    return out


def _run(prog: str, module: str, argv: list[str]) -> int:
    """The command's ``main(argv)``; an exception (its import's included) is one line and exit 1."""
    return run_main(lambda a: importlib.import_module(module).main(a), argv, prog=prog)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    while argv and argv[0] == "--debug":
        set_debug(True)
        argv = argv[1:]
    commands = _available(COMMANDS)
    parser = ArgumentParser(
        prog="cropnav",
        description="Learn an off-road car's dynamics from cropped image features and drive it safely.",
        epilog="Run `cropnav COMMAND --help` for a command's options.\n"
        "Bad arguments exit 2, a failure exits 1, each with one line on stderr;\n"
        "--debug (before or after COMMAND) shows the traceback instead.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_) in commands.items():
        sub.add_parser(name, help=help_, add_help=False)
    groups = {
        "eval": (_available(EVALS), "evaluations that print their tables"),
        "bench": (_available(BENCHES), "benchmarks that print their figures"),
    }
    for name, (members, help_) in groups.items():
        if members:
            sub.add_parser(name, help=help_, add_help=False)

    args, _ = parser.parse_known_args(argv[:1])
    rest = argv[1:]
    if args.command is None:
        if argv:
            return usage_error("cropnav", f"unknown option {argv[0]!r} (see cropnav --help)")
        parser.print_help()
        return 0
    if args.command in groups:
        members = groups[args.command][0]
        listing = "\n".join(f"  {n:10s} {h}" for n, (_, h) in members.items())
        if not rest or rest[0] in ("-h", "--help"):
            print(f"usage: cropnav {args.command} NAME [options]\n\n{args.command}:\n{listing}")
            return 0
        if rest[0] not in members:
            return usage_error(
                f"cropnav {args.command}", f"no {args.command} named {rest[0]!r} (choose from {', '.join(members)})"
            )
        return _run(f"cropnav {args.command} {rest[0]}", members[rest[0]][0], rest[1:])
    return _run(f"cropnav {args.command}", commands[args.command][0], rest)


if __name__ == "__main__":
    sys.exit(main())
