"""`python -m dashboard.screenshots`: the screenshots in docs/screenshots/.

Starts the agent on the synthetic driver (``cropnav agent --driver synthetic``,
planning with the kinematic bicycle) and the dashboard with
its 3D scene on free loopback ports, queues three waypoints with headings and
navigates through them (live-navigating.png, the README's picture), so that
there is a path and a plan, photographs each view, the inspector (the IMU's
message, its z acceleration plotted) and an e-stop as an event and in the
log panel, in Debian's headless Chromium (WebGL
through SwiftShader for the 3D scene), on a desktop window and on a phone
(390x844) and a tablet (820x1180) with touch. Nothing is downloaded.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

from .demo import agent_command
from .headless import CHROMIUM_ARGS, WEBGL_ARGS, free_port

# the screenshots include the 3D scene
CHROMIUM_ARGS = CHROMIUM_ARGS + WEBGL_ARGS


PHONE = (390, 844)
TABLET = (820, 1180)
HIDE_VISER_NOTICE = "[class*=Notifications-root], [class*=mantine-Notification] { display: none !important; }"


def _hide_viser_notice(page) -> None:
    for frame in page.frames:  # viser's "software WebGL" notice: true here, noise in a picture
        if frame is not page.main_frame:
            frame.add_style_tag(content=HIDE_VISER_NOTICE)


def _mobile_shots(browser, base: str, out: Path) -> None:
    """The page on a phone and a tablet (touch, mobile viewport): phone.png (the
    top, a tapped goal waiting for its confirm), phone-teleop.png (a finger on
    the stick, the E-STOP beside it), tablet.png."""
    for name, (w, h) in (("phone", PHONE), ("tablet", TABLET)):
        context = browser.new_context(
            viewport={"width": w, "height": h},
            has_touch=True,
            is_mobile=True,
            device_scale_factor=2 if name == "phone" else 1,
        )
        page = context.new_page()
        page.goto(base + "/")
        page.wait_for_function("window.__dash && __dash.frames > 3 && __dash.plan && __dash.status", timeout=15000)
        page.wait_for_timeout(2500)  # the HUD's frame rate settles, plots fill
        _hide_viser_notice(page)
        width = page.evaluate("document.documentElement.scrollWidth")
        if width > w:
            print(f"warning: the page is {width} px wide on a {w} px {name}")
        if name == "phone":
            box = page.locator("#camera").bounding_box()
            page.touchscreen.tap(box["x"] + box["width"] * 0.62, box["y"] + box["height"] * 0.72)  # the ground ahead
            page.locator("#goal-confirm").wait_for(state="visible", timeout=5000)
            page.wait_for_timeout(300)
            page.screenshot(path=str(out / "phone.png"))
            page.locator("#goal-confirm-no").tap()
            page.locator("#take").tap()
            page.wait_for_function("__dash.control.holder === __dash.client", timeout=5000)
            page.wait_for_timeout(300)
            page.evaluate(
                "window.scrollBy(0, document.getElementById('pad').getBoundingClientRect().bottom - innerHeight + 16)"
            )  # the stick at the bottom, the HUD above
            page.wait_for_timeout(300)
            # a finger on the stick, forward and a little left (Playwright has only tap: the DevTools protocol's touches)
            box = page.locator("#pad").bounding_box()
            cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
            cdp = context.new_cdp_session(page)
            for kind, (x, y) in (
                ("touchStart", (cx, cy)),
                ("touchMove", (cx - 0.12 * box["width"], cy - 0.2 * box["height"])),
                ("touchMove", (cx - 0.2 * box["width"], cy - 0.33 * box["height"])),
            ):
                cdp.send("Input.dispatchTouchEvent", {"type": kind, "touchPoints": [{"x": x, "y": y, "id": 1}]})
                page.wait_for_timeout(100)
            page.wait_for_timeout(1500)  # the car turns; the HUD shows its speed
            page.screenshot(path=str(out / "phone-teleop.png"))
            cdp.send("Input.dispatchTouchEvent", {"type": "touchEnd", "touchPoints": []})
            page.wait_for_timeout(300)
        else:
            page.screenshot(path=str(out / "tablet.png"))
        context.close()


def _hover(page) -> None:
    """Put the mouse on a sample that is not the chosen one, so the tooltip shows."""
    for _ in range(10):
        plan = page.evaluate("__dash.plan")
        k = (plan["chosen"] + plan["K"] // 3) % plan["K"]
        runs = plan["polylines"][k]
        if runs and len(runs[0]) >= 2:
            u, v = runs[0][len(runs[0]) // 2]
            box = page.locator("#camera").bounding_box()
            page.mouse.move(box["x"] + (u + 0.5) / 336 * box["width"], box["y"] + (v + 0.5) / 188 * box["height"])
            try:
                page.locator("#tooltip").wait_for(state="visible", timeout=500)
                return
            except Exception:  # noqa: BLE001 - the plan moved under the mouse: again
                pass
        page.wait_for_timeout(200)


def _sim_shots(args, out: Path) -> None:
    """The real agent on the simulator, navigating with the shipped Crop-LSTM: real plans on the page."""
    import os
    import subprocess
    import sys
    import tempfile

    import httpx
    import uvicorn
    from playwright.sync_api import sync_playwright

    from .server import create_app

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    rec = tempfile.mkdtemp(prefix="cropnav-shots-sim-")
    env = dict(os.environ)
    env.setdefault("MUJOCO_GL", "egl")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "cropnav.robot_agent.agent_main",
            "--listen",
            endpoint,
            "--record-dir",
            rec,
            "--model",
            "crop_lstm",
            "--samples",
            str(args.samples),
            "--log-level",
            "WARNING",
        ],
        env=env,
    )
    app = create_app(connect=endpoint, viser_port=0)
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                if httpx.get(base + "/api/state", timeout=1).json()["camera"]:
                    break
            except Exception:  # noqa: BLE001
                pass
            time.sleep(0.5)
        H = _take_control(httpx.Client(base_url=base, timeout=10))
        httpx.post(base + "/api/goal", json={"x": 12.0, "y": 0.0}, headers=H, timeout=10).raise_for_status()
        httpx.post(base + "/api/mode", json={"mode": "navigate"}, headers=H, timeout=10).raise_for_status()
        time.sleep(3.0)
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=args.chromium, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1500, "height": 1000})
            page.goto(base + "/")
            page.wait_for_function("window.__dash && __dash.frames > 3 && __dash.plan", timeout=20000)
            page.wait_for_timeout(4000)
            _hide_viser_notice(page)
            _hover(page)
            page.screenshot(path=str(out / "sim-dashboard.png"))
            box = page.locator("#scene-panel").bounding_box()
            page.screenshot(path=str(out / "sim-scene-3d.png"), clip=box)
            box = page.locator("#live").bounding_box()
            page.screenshot(path=str(out / "sim-live-overlay.png"), clip=box)
            browser.close()
        httpx.post(base + "/api/mode", json={"mode": "idle"}, headers=H, timeout=10)
    finally:
        server.should_exit = True
        thread.join(10)
        proc.terminate()
        proc.wait(15)


def _take_control(http, held: dict | None = None) -> dict:
    """Headers that carry a controller's capability (only the holder may set goals, modes, recording);
    ``held``: the headers of an earlier take, to take it afresh (control lapses when its holder is quiet)."""
    head = {"X-Client-Id": "screenshots"}
    r = http.post("/api/control/take", json={}, headers=held or head)
    r.raise_for_status()
    return {**head, "X-Control": r.json()["capability"]}


def main(argv: list[str] | None = None) -> int:
    import httpx
    import uvicorn
    from playwright.sync_api import sync_playwright

    from cropnav.planner.cli_args import ArgumentParser, positive_int

    from .server import create_app

    p = ArgumentParser(prog="python -m cropnav.dashboard.screenshots", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="docs/screenshots", help="folder for the PNGs (default docs/screenshots)")
    p.add_argument("--chromium", default="/usr/bin/chromium")
    p.add_argument("--samples", type=positive_int, default=64, help="plan samples K (default 64)")
    p.add_argument(
        "--sim",
        action="store_true",
        help="also photograph the MuJoCo agent (robot_agent.agent_main) navigating with the shipped Crop-LSTM: sim-*.png",
    )
    p.add_argument(
        "--only",
        choices=("desktop", "mobile"),
        help="only the desktop window's shots, or only the phone's and the tablet's (phone*.png, tablet.png)",
    )
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    if args.sim:
        _sim_shots(args, out)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    import subprocess
    import tempfile

    agent = subprocess.Popen(
        agent_command(
            "synthetic",
            endpoint,
            [
                "--samples",
                str(args.samples),
                "--log-level",
                "WARNING",
                "--record-dir",
                tempfile.mkdtemp(prefix="cropnav-shots-"),
            ],
        )
    )
    app = create_app(connect=endpoint, viser_port=0)
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60  # the agent imports torch (its planner) before its first frame
        while time.monotonic() < deadline and not (server.started and app.state.live.seq > 3):
            time.sleep(0.1)
        http = httpx.Client(base_url=base, timeout=5)
        H = _take_control(http)
        http.post("/api/recording", json={"start": True, "label": "screenshot"}, headers=H)
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=args.chromium, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1500, "height": 1000})
            page.goto(base + "/")
            page.wait_for_function("window.__dash && __dash.frames > 3", timeout=15000)
            page.wait_for_timeout(3000)  # the 3D scene loads, plots fill
            # three waypoints with headings, visited in order (the dashboard's queue): the
            # first is the goal (its heading an arrow), the others numbered beyond it; a
            # zero now and then keeps this (page-less) holder's control, so the queue goes on
            H = _take_control(http, H)
            for x, y, yaw in ((25.0, -0.6, 0.0), (38.0, 0.8, 0.26), (52.0, -0.5, -0.17)):
                body = {"x": x, "y": y, "yaw": yaw, "frame": "base_link"}
                http.post("/api/waypoints", json=body, headers=H).raise_for_status()
            http.post("/api/waypoints/go", json={}, headers=H).raise_for_status()
            keep = threading.Event()

            def keep_control() -> None:
                seq = 0
                while not keep.wait(2.0):
                    seq += 1
                    http.post("/api/teleop", json={"seq": seq, "speed": 0.0, "steering": 0.0}, headers=H)

            threading.Thread(target=keep_control, daemon=True).start()
            page.wait_for_function("__dash.plan && __dash.planApplies()", timeout=15000)  # plans while it navigates
            page.wait_for_timeout(2500)  # a path behind the robot
            _hide_viser_notice(page)
            box = page.locator("#live").bounding_box()
            page.screenshot(path=str(out / "live-navigating.png"), clip=box)  # the README's picture
            if args.only == "mobile":
                keep.set()
                http.post("/api/control/release", json={}, headers=H)
                page.close()
                _mobile_shots(browser, base, out)
                browser.close()
                return _done(agent, app, http, H, out)
            _hide_viser_notice(page)
            _hover(page)

            def shot(selector: str, name: str) -> None:
                box = page.locator(selector).bounding_box()  # in the viewport; the clip is in the page
                box["x"] += page.evaluate("scrollX")
                box["y"] += page.evaluate("scrollY")
                page.screenshot(path=str(out / name), clip=box, full_page=True)

            page.screenshot(path=str(out / "dashboard.png"))
            shot("#live", "live-overlay.png")
            shot("#scene-panel", "scene-3d.png")
            shot("#plots", "plots.png")
            shot("#controls", "controls.png")
            # the inspector: the IMU's latest message, its z acceleration plotted
            page.locator("#inspector").scroll_into_view_if_needed()
            page.wait_for_function("document.querySelectorAll('#topics tbody tr').length > 5", timeout=10000)
            # (the inspector's own functions: its table and tree are rebuilt each second under a click)
            page.evaluate("__inspector.select('imu').then(() => __inspector.addPlot('imu', 'linear_acceleration.z'))")
            page.wait_for_function("__inspector.fields.size === 1", timeout=10000)
            page.wait_for_timeout(3500)
            shot("#inspector", "inspector.png")
            page.mouse.move(5, 5)
            page.evaluate("window.scrollTo(0, 0)")  # scrolled down to the inspector, the header would cover it
            page.check("#depth-toggle")
            page.wait_for_function("__dash.header.kind === 'depth'", timeout=5000)
            page.wait_for_timeout(300)
            shot("#camera-wrap", "depth.png")
            page.uncheck("#depth-toggle")
            # an event: the E-STOP, on the image and in the log panel
            page.locator("#estop").click()
            page.locator("#event-banner").wait_for(state="visible", timeout=5000)
            page.wait_for_timeout(600)
            page.evaluate("window.scrollTo(0, 0)")
            shot("#camera-wrap", "event-estop.png")
            page.locator("#log-panel").scroll_into_view_if_needed()
            shot("#log-panel", "log-panel.png")
            keep.set()
            http.post("/api/release", json={}, headers=H)  # idle: the phone drives next
            http.post("/api/control/release", json={}, headers=H)
            page.close()
            if args.only != "desktop":
                _mobile_shots(browser, base, out)
            browser.close()
        return _done(agent, app, http, H, out)
    finally:
        server.should_exit = True
        thread.join(10)
        agent.terminate()
        agent.wait(15)


def _done(agent, app, http, H, out: Path) -> int:
    live = app.state.live
    status = live.status
    print(f"the dashboard got {live.seq} frames; agent mode {status.mode if status is not None else '?'}")
    http.post("/api/recording", json={"start": False}, headers=H)
    http.post("/api/mode", json={"mode": "idle"}, headers=H)
    print("\n".join(str(p) for p in sorted(out.glob("*.png"))))
    return 0


if __name__ == "__main__":
    from cropnav.planner.cli_args import run_main

    raise SystemExit(run_main(main, prog="python -m cropnav.dashboard.screenshots"))
