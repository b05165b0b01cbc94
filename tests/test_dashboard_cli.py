"""`cropnav dashboard`, `cropnav demo` and `cropnav bench dashboard` as a user runs them."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import httpx
import pytest
from browser import require_chromium
from fake_agent import free_port
from wire_helpers import free_endpoint, wait_for

from cropnav.dashboard.demo import agent_command
from cropnav.dashboard.server import build_parser


def test_servers_bind_loopback_by_default():
    args = build_parser().parse_args([])
    assert args.host == "127.0.0.1" and args.port == 8080 and args.viser_port == 8081
    assert args.connect is None  # -> DEFAULT_ENDPOINT, tcp/127.0.0.1:7448
    import inspect

    from cropnav.dashboard.scene import Scene

    assert inspect.signature(Scene.__init__).parameters["host"].default == "127.0.0.1"


def test_demo_starts_the_agent_command():
    assert agent_command("sim", "tcp/127.0.0.1:7448", [])[1:] == [
        "-m",
        "cropnav.robot_agent.agent_main",
        "--model",
        "crop_lstm",
    ]
    cmd = agent_command("sim", "tcp/127.0.0.1:9999", ["--world-seed", "3"])
    assert cmd[1:] == [
        "-m",
        "cropnav.robot_agent.agent_main",
        "--listen",
        "tcp/127.0.0.1:9999",
        "--model",
        "crop_lstm",
        "--world-seed",
        "3",
    ]
    cmd = agent_command("sim", "tcp/127.0.0.1:7448", ["--model", "oracle"])  # the user's model wins
    assert cmd[1:] == ["-m", "cropnav.robot_agent.agent_main", "--model", "oracle"]
    # --agent synthetic: the same agent, on the synthetic driver, planning with the bicycle
    cmd = agent_command("synthetic", "tcp/127.0.0.1:9999", [])
    assert cmd[1:9] == [
        "-m",
        "cropnav.robot_agent.agent_main",
        "--driver",
        "synthetic",
        "--listen",
        "tcp/127.0.0.1:9999",
        "--model",
        "bicycle",
    ]
    assert cmd[9] == "--record-dir" and len(cmd) == 11
    cmd = agent_command("synthetic", "tcp/127.0.0.1:7448", ["--model", "oracle", "--record-dir", "/tmp/x"])
    assert cmd[1:] == [
        "-m",
        "cropnav.robot_agent.agent_main",
        "--driver",
        "synthetic",
        "--model",
        "oracle",
        "--record-dir",
        "/tmp/x",
    ]


def test_demo_serves_and_stops_on_ctrl_c():
    endpoint, port = free_endpoint(), free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "cropnav.dashboard.demo",
            "--agent",
            "synthetic",
            "--endpoint",
            endpoint,
            "--port",
            str(port),
            "--no-scene",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    try:
        base = f"http://127.0.0.1:{port}"

        def ready() -> bool:
            try:
                return httpx.get(base + "/api/state", timeout=1).json()["camera"] is not None
            except httpx.HTTPError:
                return False

        assert wait_for(ready, 30, 0.2), "the demo did not serve frames"
        me = {"X-Client-Id": "cli-test"}
        r = httpx.post(base + "/api/control/take", json={}, headers=me, timeout=5)
        assert r.status_code == 200, r.text
        me["X-Control"] = r.json()["capability"]
        r = httpx.post(base + "/api/goal", json={"x": 3.0, "y": 0.0}, headers=me, timeout=5)
        assert r.status_code == 200, r.text
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 0, out
    assert f"open http://127.0.0.1:{port}" in out


@pytest.mark.browser
@pytest.mark.slow
def test_bench_dashboard_reports_latency_and_cpu(tmp_path):
    require_chromium()
    out = tmp_path / "bench.json"
    t0 = time.monotonic()
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "cropnav.dashboard.bench",
            "--seconds",
            "3",
            "--warmup",
            "0.5",
            "--clients",
            "2",
            "--no-scene",
            "--samples",
            "32",
            "--json",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    result = json.loads(out.read_text())
    assert result["frames_on_bus"] > 10
    assert all(n > 5 for n in result["paints_per_client"])
    assert 0 < result["latency_ms"]["p50"] < 1000
    assert result["dashboard_cpu_percent_of_one_core"] > 0
    assert "bus -> paint latency" in r.stdout
    assert time.monotonic() - t0 < 90
