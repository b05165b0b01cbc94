"""`cropnav bench dashboard`: from a frame's publication to its paint in the
browser, with several browsers watching, and the dashboard's CPU use.

Three processes, so that each one's CPU is its own: an agent (by default
``cropnav agent --driver synthetic``: the real agent on the light synthetic
driver, 10 Hz RGB-D paced by the wall clock and stamped with it, kept
navigating so that its bicycle planner's plans flow; or ``--agent external``
to measure against an agent that already runs), the dashboard
(``python -m dashboard.server``), and this one, which subscribes to the camera
topic itself (the reference: when each frame was on the bus) and drives N
headless Chromium pages. Each page records, for every frame it paints, the
frame's stamp and the wall clock at the paint (``window.__paints``);
latency = paint time - the time this process saw the frame on the bus.

The dashboard's CPU is read from its ``/api/debug/cpu`` (process time over
wall time), in percent of one core.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from cropnav.robot_agent.wire import (
    DEFAULT_ENDPOINT,
    SERVICES,
    TOPICS,
    Bus,
    goal_request,
    set_mode_request,
    stamp_seconds,
)

from .demo import agent_command
from .headless import CHROMIUM_ARGS, free_port

__all__ = ["main", "percentile", "latency_verdict"]

MIN_PAINTS = 20  # paints timed (all browsers) before the latency target is judged
GOAL_AHEAD = 40.0  # m: the synthetic agent's goal, ahead of the car (within its 50 m limit)


def latency_verdict(p50_ms: float, *, paints: int, clients: int, seconds: float) -> tuple[str, bool | None]:
    """The verdict on "p50 < 100 ms at 10 Hz (with 3 browsers)", saying what was measured;
    and whether it was met (None: too short to judge)."""
    browsers = f"{clients} browser{'s' if clients != 1 else ''}"
    measured = f"with {browsers} over {seconds:g} s, {paints} paints timed"
    head = "target p50 < 100 ms at 10 Hz"
    if paints < MIN_PAINTS or p50_ms != p50_ms:
        return f"{head}: too short to judge ({measured}; need >= {MIN_PAINTS})", None
    met = bool(p50_ms < 100.0)
    note = "; the target is for 3 browsers" if clients < 3 else ""
    return f"{head}: {'met' if met else 'NOT met'} (p50 {p50_ms:g} ms {measured}{note})", met


def percentile(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    xs = sorted(values)
    k = (len(xs) - 1) * q / 100.0
    lo, hi = int(k), min(int(k) + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (k - lo)


def _wait_http(url: str, timeout: float) -> None:
    import httpx

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            state = httpx.get(url + "/api/state", timeout=1).json()
            if state.get("camera") is not None and (state.get("counts") or {}).get("color", 0) > 3:
                return
        except Exception:  # noqa: BLE001 - not up yet
            pass
        time.sleep(0.2)
    raise RuntimeError(f"the dashboard at {url} did not get camera frames within {timeout:g} s")


def _keep_navigating(bus: Bus, stop: threading.Event) -> None:
    """Keep the agent in navigate (plans at 2 Hz, as on a mission): a goal
    GOAL_AHEAD m ahead of the car whenever it is idle (at the start, after arriving)."""
    status = bus.subscribe(TOPICS.STATUS)
    while not stop.wait(0.5):
        s = status.latest
        if s is None or s.mode != "idle":
            continue
        reply = bus.request(SERVICES.GOAL, goal_request(GOAL_AHEAD, 0.0, frame_id="base_link"))
        if reply.ok:
            bus.request(SERVICES.SET_MODE, set_mode_request("navigate"))


def main(argv: list[str] | None = None) -> int:
    import httpx

    from cropnav.planner.cli_args import (
        ArgumentParser,
        endpoint,
        nonnegative_float,
        positive_float,
        positive_int,
        usage_error,
    )

    p = ArgumentParser(prog="cropnav bench dashboard", description=__doc__.split("\n\n")[0])
    p.add_argument("--clients", type=positive_int, default=3, help="browser pages watching (default 3)")
    p.add_argument("--seconds", type=positive_float, default=20.0, help="measured seconds (default 20)")
    p.add_argument("--warmup", type=nonnegative_float, default=3.0, help="seconds watched before measuring (default 3)")
    p.add_argument(
        "--agent",
        choices=["synthetic", "external"],
        default="synthetic",
        help="synthetic: start `cropnav agent --driver synthetic`, navigating (default); external: one already listens on --endpoint",
    )
    p.add_argument(
        "--endpoint",
        type=endpoint,
        default=None,
        help=f"Zenoh endpoint of the agent (default: a free port for synthetic, {DEFAULT_ENDPOINT} for external)",
    )
    p.add_argument(
        "--samples",
        type=positive_int,
        default=256,
        help="plan samples K of the synthetic agent's planner (default 256)",
    )
    p.add_argument("--no-scene", action="store_true", help="run the dashboard without its 3D scene (viser)")
    p.add_argument("--chromium", default="/usr/bin/chromium")
    p.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = p.parse_args(argv)
    if not os.path.exists(args.chromium):
        return usage_error(
            "cropnav bench dashboard", f"--chromium {args.chromium}: not found (install Debian's chromium)"
        )
    from playwright.sync_api import sync_playwright

    endpoint = args.endpoint or (f"tcp/127.0.0.1:{free_port()}" if args.agent == "synthetic" else DEFAULT_ENDPOINT)
    procs: list[subprocess.Popen] = []
    env = dict(os.environ)
    logdir = Path(tempfile.mkdtemp(prefix="cropnav-bench-"))
    try:
        if args.agent == "synthetic":
            procs.append(
                subprocess.Popen(
                    agent_command(
                        "synthetic",
                        endpoint,
                        ["--samples", str(args.samples), "--threads", "1", "--record-dir", str(logdir)],
                    ),
                    env=env,
                    stdout=subprocess.DEVNULL,
                    stderr=open(logdir / "agent.err", "w"),  # noqa: SIM115
                )
            )
            time.sleep(1.0)
        port = free_port()
        cmd = [
            sys.executable,
            "-m",
            "cropnav.dashboard.server",
            "--connect",
            endpoint,
            "--port",
            str(port),
            "--host",
            "127.0.0.1",
        ]
        cmd += ["--no-scene"] if args.no_scene else ["--viser-port", "0"]
        procs.append(
            subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=open(logdir / "dashboard.err", "w"))
        )  # noqa: SIM115
        base = f"http://127.0.0.1:{port}"
        _wait_http(base, 60)  # the agent imports torch (its planner) before its first frame

        # the reference clock: when each frame was on the bus
        on_bus: dict[float, float] = {}
        lock = threading.Lock()

        def seen(msg) -> None:
            with lock:
                on_bus[round(stamp_seconds(msg.header.stamp), 6)] = time.time()

        bus = Bus(connect=[endpoint])
        bus.subscribe(TOPICS.COLOR, seen)
        navigating = threading.Event()
        keeper = threading.Thread(target=_keep_navigating, args=(bus, navigating), daemon=True)
        if args.agent == "synthetic":
            keeper.start()
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=args.chromium, args=CHROMIUM_ARGS)
            pages = []
            for _ in range(args.clients):
                page = browser.new_context(viewport={"width": 1280, "height": 900}).new_page()
                page.goto(base + "/?scene=0")
                pages.append(page)
            for page in pages:
                page.wait_for_function("window.__paints && window.__paints.length > 3", timeout=20000)
            pages[0].wait_for_timeout(args.warmup * 1000)
            t_start = time.time()
            cpu0 = httpx.get(base + "/api/debug/cpu").json()
            pages[0].wait_for_timeout(args.seconds * 1000)
            cpu1 = httpx.get(base + "/api/debug/cpu").json()
            t_end = time.time()
            paints = [
                page.evaluate(f"__paints.filter(p => p.t / 1000 >= {t_start} && p.t / 1000 <= {t_end})")
                for page in pages
            ]
            browser.close()
        navigating.set()
        if keeper.is_alive():
            keeper.join(5)
        bus.close()
        with lock:
            reference = dict(on_bus)
        published = sum(1 for t in reference.values() if t_start <= t <= t_end)
        latencies, per_client, stamp_lat = [], [], []
        for client_paints in paints:
            mine = []
            for paint in client_paints:
                key = round(float(paint["stamp"]), 6)
                if key in reference:
                    ms = paint["t"] - reference[key] * 1000.0
                    mine.append(ms)
                stamp_lat.append(paint["t"] - float(paint["stamp"]) * 1000.0)
            latencies += mine
            per_client.append({"paints": len(client_paints), "matched": len(mine), "p50_ms": percentile(mine, 50)})
        cpu = 100.0 * (cpu1["process_time"] - cpu0["process_time"]) / (cpu1["monotonic"] - cpu0["monotonic"])
        result = {
            "clients": args.clients,
            "seconds": round(t_end - t_start, 2),
            "frames_on_bus": published,
            "rate_hz": round(published / (t_end - t_start), 2),
            "paints_per_client": [c["paints"] for c in per_client],
            "latency_ms": {
                "p50": round(percentile(latencies, 50), 1),
                "p90": round(percentile(latencies, 90), 1),
                "p99": round(percentile(latencies, 99), 1),
                "max": round(max(latencies), 1) if latencies else None,
                "mean": round(statistics.fmean(latencies), 1) if latencies else None,
            },
            "latency_from_stamp_ms_p50": round(percentile(stamp_lat, 50), 1),
            "dashboard_cpu_percent_of_one_core": round(cpu, 1),
            "dropped_frames_per_client": [c["dropped_frames"] for c in cpu1.get("clients", [])],
            "scene": not args.no_scene,
            "agent": args.agent,
            "plan_samples": args.samples if args.agent == "synthetic" else None,
            "cpus": os.cpu_count(),
        }
        browsers = f"{args.clients} browser{'s' if args.clients != 1 else ''}"
        print(
            f"cropnav bench dashboard: {browsers}, {result['seconds']} s, {published} frames on the bus ({result['rate_hz']} Hz)"
        )
        print(f"  paints per browser        {result['paints_per_client']}")
        lat = result["latency_ms"]
        print(f"  bus -> paint latency (ms) p50 {lat['p50']}  p90 {lat['p90']}  p99 {lat['p99']}  max {lat['max']}")
        print(
            f"  stamp -> paint p50 (ms)   {result['latency_from_stamp_ms_p50']}  (the stamp is taken before rendering and encoding)"
        )
        print(
            f"  dashboard CPU             {result['dashboard_cpu_percent_of_one_core']} % of one core (3D scene {'on' if result['scene'] else 'off'})"
        )
        print(
            f"  frames dropped per page   {result['dropped_frames_per_client']} (latest-only: a slow page skips frames)"
        )
        verdict, result["target_p50_under_100ms"] = latency_verdict(
            lat["p50"], paints=len(latencies), clients=args.clients, seconds=result["seconds"]
        )
        print(f"  {verdict}")
        if args.json:
            Path(args.json).write_text(json.dumps(result, indent=2))
        return 0
    finally:
        for proc in reversed(procs):
            proc.terminate()
            try:
                proc.wait(5)
            except subprocess.TimeoutExpired:
                proc.kill()


if __name__ == "__main__":
    from cropnav.planner.cli_args import run_main

    raise SystemExit(run_main(main, prog="cropnav bench dashboard"))
