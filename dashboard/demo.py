"""`cropnav demo`: the simulated agent and the dashboard, with one command.

Starts the agent as a child process (``python -m robot_agent.agent_main``,
the MuJoCo simulator, listening on tcp/127.0.0.1:7448, navigating with the
shipped Crop-LSTM unless ``--agent-args`` names another ``--model``; or, with ``--agent
synthetic``, the same agent on the light synthetic driver, ``--driver synthetic``: a flat
course drawn without a simulator, navigating with the kinematic bicycle), then serves the
dashboard in this process and prints its URL. Ctrl-C stops both.
"""

from __future__ import annotations

import os
import shlex
import signal
import subprocess
import sys
import tempfile
import threading
import time

from cropnav.robot_agent.wire import DEFAULT_ENDPOINT

from .server import build_parser, serve

__all__ = ["main", "agent_command"]


DEMO_MODEL = "crop_lstm"  # the shipped weights, so that the demo navigates out of the box
SYNTHETIC_MODEL = "bicycle"  # --agent synthetic: the flat course needs no terrain model


def agent_command(kind: str, endpoint: str, extra: list[str]) -> list[str]:
    if kind == "sim":
        cmd = [sys.executable, "-m", "cropnav.robot_agent.agent_main"]
        if endpoint != DEFAULT_ENDPOINT:
            cmd += ["--listen", endpoint]
        if not _given("--model", extra):
            cmd += ["--model", DEMO_MODEL]
        return cmd + extra
    if kind == "synthetic":
        # the same agent on the light synthetic driver; the terrain-blind bicycle plans (no MuJoCo, no weights)
        cmd = [sys.executable, "-m", "cropnav.robot_agent.agent_main", "--driver", "synthetic"]
        if endpoint != DEFAULT_ENDPOINT:
            cmd += ["--listen", endpoint]
        if not _given("--model", extra):
            cmd += ["--model", SYNTHETIC_MODEL]
        if not _given("--record-dir", extra):
            cmd += ["--record-dir", tempfile.mkdtemp(prefix="cropnav-demo-")]
        return cmd + extra
    raise ValueError(f"unknown agent kind {kind!r}")


def _given(option: str, args: list[str]) -> bool:
    return any(a == option or a.startswith(option + "=") for a in args)


def _stop(proc: subprocess.Popen, timeout: float = 6.0) -> int | None:
    if proc.poll() is not None:
        return proc.returncode
    try:
        proc.send_signal(signal.SIGINT)
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.terminate()
        try:
            return proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            return proc.wait()


def main(argv: list[str] | None = None) -> int:
    from cropnav.planner.cli_args import endpoint, usage_error

    parser = build_parser("cropnav demo", connect=False)
    parser.description = "Start the simulated agent and the dashboard on 127.0.0.1; print the URL. Ctrl-C stops both."
    parser.add_argument(
        "--agent",
        choices=["sim", "synthetic"],
        default="sim",
        help="sim: robot_agent.agent_main with MuJoCo (default); synthetic: the same agent on a light synthetic driver, without a simulator",
    )
    parser.add_argument(
        "--endpoint",
        type=endpoint,
        default=DEFAULT_ENDPOINT,
        help=f"Zenoh endpoint the agent listens on and the dashboard connects to (default {DEFAULT_ENDPOINT})",
    )
    parser.add_argument("--agent-args", default="", help="extra arguments for the agent, as one quoted string")
    parser.add_argument("--no-agent", action="store_true", help="do not start an agent (one already runs)")
    args = parser.parse_args(argv)
    args.connect = [args.endpoint]
    try:
        agent_args = shlex.split(args.agent_args)
    except ValueError as exc:
        return usage_error("cropnav demo", f"--agent-args {args.agent_args!r}: {exc}")

    proc: subprocess.Popen | None = None
    if not args.no_agent:
        cmd = agent_command(args.agent, args.endpoint, agent_args)
        print("starting the agent:", " ".join(shlex.quote(c) for c in cmd), flush=True)
        env = dict(os.environ)
        env.setdefault("MUJOCO_GL", "egl")
        proc = subprocess.Popen(cmd, env=env)
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.1)
        if proc.poll() is not None:
            print(
                f"cropnav demo: error: the agent exited at once (code {proc.returncode}; its message is above)",
                file=sys.stderr,
                flush=True,
            )
            return 1

        def watch() -> None:
            code = proc.wait()
            if code not in (0, -signal.SIGINT, 130):
                print(
                    f"\nthe agent exited with code {code}; the dashboard keeps running (Ctrl-C to stop)",
                    file=sys.stderr,
                    flush=True,
                )

        threading.Thread(target=watch, daemon=True).start()

    def ready(url: str) -> None:
        print(f"\ncropnav demo: open {url} in a browser (Ctrl-C stops the dashboard and the agent)\n", flush=True)

    try:
        code = serve(args, on_ready=ready)
    except KeyboardInterrupt:
        code = 0
    finally:
        if proc is not None:
            print("stopping the agent...", flush=True)
            _stop(proc)
    return code


if __name__ == "__main__":
    from cropnav.planner.cli_args import run_main

    raise SystemExit(run_main(main, prog="cropnav demo"))
