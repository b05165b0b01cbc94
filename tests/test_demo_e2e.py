"""The whole stack as a user starts it: `cropnav demo` (the MuJoCo agent
navigating with the shipped Crop-LSTM, the dashboard) and the page in
headless Chromium. A goal typed in the page, Navigate: the page draws the
real planner's trajectories, the car drives, and E-STOP stops it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import httpx
import numpy as np
import pytest
from browser import chromium, eventually, offline_page, require_chromium
from fake_agent import free_port
from wire_helpers import free_endpoint, wait_for

pytestmark = [pytest.mark.browser, pytest.mark.slow]

MAGENTA = np.array([255, 0, 170])


def test_demo_navigates_with_crop_lstm_and_the_page_draws_its_plans(tmp_path):
    require_chromium()
    endpoint, port = free_endpoint(), free_port()
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "cropnav.dashboard.demo",
            "--endpoint",
            endpoint,
            "--port",
            str(port),
            "--no-scene",
            "--agent-args",
            f"--samples 64 --threads 1 --record-dir {tmp_path}",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
        env=env,
    )
    base = f"http://127.0.0.1:{port}"
    try:

        def ready() -> bool:
            try:
                st = httpx.get(base + "/api/state", timeout=1).json()
                return st["camera"] is not None and st["counts"].get("status", 0) > 0
            except httpx.HTTPError:
                return False

        assert wait_for(ready, 90, 0.3), "the demo did not serve the simulator's frames"
        with chromium() as browser:
            page = offline_page(browser)
            page.goto(base + "/")
            page.wait_for_function("window.__dash && __dash.frames >= 2", timeout=30000)
            page.fill("#goal-x", "8")
            page.fill("#goal-y", "0")
            page.click("#goal-send")
            page.locator("#notices li.ok").first.wait_for(timeout=15000)
            page.click("button[data-mode=navigate]")
            # the plans on the page are the agent's Crop-LSTM plans, all K of them
            page.wait_for_function(
                "__dash.plan && __dash.plan.model === 'crop_lstm' && __dash.plan.K === 64", timeout=30000
            )
            page.wait_for_function("document.getElementById('hud-mode').textContent === 'navigate'", timeout=15000)
            plan = page.evaluate("__dash.plan")
            assert np.all(np.isfinite(plan["total"])) and plan["total"][plan["chosen"]] == min(plan["total"])
            assert plan["latency"] > 0
            # the car drives toward the goal
            page.wait_for_function("__dash.header && __dash.header.speed > 0.2", timeout=20000)

            def chosen_is_magenta():
                u, v, rgba = page.evaluate("""() => {
                    const p = __dash.plan, run = p.polylines[p.chosen].find(r => r.length >= 3);
                    if (!run) return [null, null, null];
                    const [u, v] = run[Math.floor(run.length / 2)];
                    return [u, v, __dash.canvasPixel(...__dash.imageToCanvas(u, v))];
                }""")
                assert rgba is not None, "the chosen trajectory is not in the image"
                assert np.abs(np.array(rgba[:3]) - MAGENTA).max() < 45, (u, v, rgba)

            eventually(chosen_is_magenta, timeout=15)
            # E-STOP: latched, and the car stops
            page.click("#estop")
            page.wait_for_function("document.getElementById('hud-mode').textContent === 'E-STOPPED'", timeout=15000)
            page.wait_for_function("Math.abs(__dash.header.speed) < 0.05", timeout=15000)
            assert page.outside == [] and not [e for e in page.console_errors if "favicon" not in e]
            page.context.close()
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 0, out
    assert "planner crop_lstm" in out
