"""`cropnav bench agent`: does the live agent keep its rates under CPU load?

Starts `cropnav agent` (real time, its own process), navigating towards a goal
ahead with a planner (``--model``, default bicycle) unless ``--no-navigate``,
then N busy-loop processes (``--load N``: each spins one core at normal
priority; at most 4 per core, all killed at the end, whatever happens). Over
``--seconds`` it counts what a bus client receives (camera frames, IMU
samples) and reads the agent's own status (control ticks per second, plan
age); then it presses e-stop ``--estops`` times and times each request until
the agent's reply, which comes after the stop has been sent to the car.

Targets (issue #14): with 2 busy loops on 2 cores, camera >= 9 Hz, IMU >= 90
Hz, ticks >= 9.5 Hz; e-stop within one tick (<= 100 ms) plus the bus's
round trip.
"""

from __future__ import annotations

import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from typing import Any

from .wire import SERVICES, TOPICS, Bus, empty_request, goal_request, set_mode_request

__all__ = ["main", "run_bench"]

BUSY_LOOP = "while True:\n    pass\n"
MAX_LOAD_PER_CORE = 4
GOAL_AHEAD = 8.0  # m, base_link: along the straw at the sim's start
TARGETS = {"camera_hz": 9.0, "imu_hz": 90.0, "tick_hz": 9.5}


class _Counter:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.times: list[float] = []

    def __call__(self, _message: Any) -> None:
        with self.lock:
            self.times.append(time.monotonic())

    def rate(self, start: float, end: float) -> float:
        with self.lock:
            n = sum(1 for t in self.times if start <= t < end)
        return n / (end - start)


def _free_endpoint() -> str:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _wait(predicate, timeout: float, interval: float = 0.1) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return predicate()


def start_load(n: int) -> list[subprocess.Popen]:
    """``n`` processes that each spin one core until killed."""
    return [subprocess.Popen([sys.executable, "-c", BUSY_LOOP]) for _ in range(n)]


def stop_load(procs: Sequence[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.kill()
    for p in procs:
        p.wait(timeout=10)


def run_bench(
    *,
    load: int = 2,
    seconds: float = 10.0,
    driver: str = "sim",
    model: str | None = "bicycle",
    estops: int = 5,
    start_timeout: float = 120.0,
    agent_args: Sequence[str] = (),
) -> dict[str, Any]:
    """Run the bench and return its figures (see the module's docstring)."""
    endpoint = _free_endpoint()
    record_dir = tempfile.mkdtemp(prefix="cropnav-bench-agent-")
    cmd = [
        sys.executable,
        "-m",
        "cropnav.robot_agent.agent_main",
        "--listen",
        endpoint,
        "--driver",
        driver,
        "--record-dir",
        record_dir,
        "--log-level",
        "WARNING",
        *(["--model", model] if model else []),
        *agent_args,
    ]
    agent = subprocess.Popen(cmd, stdout=subprocess.DEVNULL)
    procs: list[subprocess.Popen] = []
    out: dict[str, Any] = {"load": load, "cpus": os.cpu_count(), "driver": driver, "model": model, "seconds": seconds}
    try:
        with Bus(connect=[endpoint]) as bus:
            camera, imu, statuses = _Counter(), _Counter(), []
            bus.subscribe(TOPICS.COLOR, camera)
            bus.subscribe(TOPICS.IMU, imu)
            bus.subscribe(TOPICS.STATUS, lambda m: statuses.append((time.monotonic(), m)))
            if not _wait(lambda: bool(statuses) or agent.poll() is not None, start_timeout):
                raise RuntimeError(f"the agent sent no status within {start_timeout:g} s")
            if agent.poll() is not None:
                raise RuntimeError(f"the agent exited with status {agent.returncode}")
            navigate = _navigate(bus) if model else False
            procs = start_load(load)
            time.sleep(1.0)  # the scheduler settles with the load
            start = time.monotonic()
            time.sleep(seconds)
            end = time.monotonic()
            window = [m for t, m in statuses if start <= t < end]
            out.update(
                camera_hz=round(camera.rate(start, end), 2),
                imu_hz=round(imu.rate(start, end), 2),
                tick_hz=round(statistics.fmean(float(m.tick_hz) for m in window), 2) if window else None,
                agent_camera_hz=round(statistics.fmean(float(m.camera_hz) for m in window), 2) if window else None,
                plan_age_max=round(max(float(m.plan_age) for m in window), 3) if window else None,
                plan_latency_max=round(max(float(m.plan_latency) for m in window), 3) if window else None,
                navigating=bool(navigate and window and all(m.mode == "navigate" for m in window)),
                faults=sorted({f for m in window for f in m.faults}),
            )
            latencies = []
            for _ in range(estops):
                t0 = time.monotonic()
                reply = bus.request(SERVICES.ESTOP, empty_request(), timeout=5.0)
                if not reply.ok:
                    raise RuntimeError(f"e-stop refused: {reply.message}")
                latencies.append(time.monotonic() - t0)
                bus.request(SERVICES.RELEASE, empty_request(), timeout=5.0)
                if model:
                    _navigate(bus)
                time.sleep(1.0)
            out["estop_ms"] = {
                "median": round(1000 * statistics.median(latencies), 1),
                "max": round(1000 * max(latencies), 1),
                "n": len(latencies),
            }
    finally:
        stop_load(procs)
        if agent.poll() is None:
            agent.send_signal(signal.SIGTERM)
            try:
                agent.wait(timeout=20)
            except subprocess.TimeoutExpired:
                agent.kill()
                agent.wait()
    out["meets_targets"] = all(out.get(k) is not None and out[k] >= v for k, v in TARGETS.items())
    return out


def _navigate(bus: Bus) -> bool:
    if not bus.request(SERVICES.GOAL, goal_request(GOAL_AHEAD, 0.0, frame_id="base_link"), timeout=5.0).ok:
        return False
    return bus.request(SERVICES.SET_MODE, set_mode_request("navigate"), timeout=5.0).ok


def main(argv: Sequence[str] | None = None) -> int:
    from cropnav.planner.cli_args import ArgumentParser, nonnegative_int, positive_float, positive_int

    p = ArgumentParser(prog="cropnav bench agent", description=__doc__.split("\n\n")[0])
    p.add_argument("--load", type=nonnegative_int, default=2, help="busy-loop processes meanwhile (default 2; 0: none)")
    p.add_argument("--seconds", type=positive_float, default=10.0, help="measuring window, s (default 10)")
    p.add_argument("--driver", default="sim", help="the agent's --driver (default sim)")
    p.add_argument(
        "--model", default="bicycle", help="the agent's --model, planning meanwhile (default bicycle; none: idle)"
    )
    p.add_argument("--estops", type=positive_int, default=5, help="e-stops to time (default 5)")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = p.parse_args(argv)
    cap = MAX_LOAD_PER_CORE * (os.cpu_count() or 1)
    if args.load > cap:
        p.error(f"--load {args.load}: at most {cap} ({MAX_LOAD_PER_CORE} per core)")
    model = None if args.model in ("", "none") else args.model
    out = run_bench(load=args.load, seconds=args.seconds, driver=args.driver, model=model, estops=args.estops)
    if args.json:
        print(json.dumps(out))
    else:
        print(
            f"cropnav bench agent: {args.load} busy loop(s) on {out['cpus']} core(s), driver {args.driver}, "
            f"planner {model or 'none'}{' (navigating)' if out.get('navigating') else ''}"
        )
        for key, target in TARGETS.items():
            value = out.get(key)
            print(f"  {key:10s} {value if value is not None else 'n/a':>8}   (target >= {target:g})")
        print(
            f"  e-stop     median {out['estop_ms']['median']} ms, max {out['estop_ms']['max']} ms "
            f"({out['estop_ms']['n']} presses, request to reply)"
        )
        print(f"  plan age   max {out.get('plan_age_max')} s, plan latency max {out.get('plan_latency_max')} s")
        if out.get("faults"):
            print(f"  faults     {', '.join(out['faults'])}")
        print(f"  {'meets' if out['meets_targets'] else 'MISSES'} the targets")
    return 0


if __name__ == "__main__":
    from cropnav.planner.cli_args import run_main

    sys.exit(run_main(main, prog="cropnav bench agent"))
