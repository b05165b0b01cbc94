"""The real page in Debian's headless Chromium, against the real server and a
fake agent over real Zenoh: frames that change, the overlay where the plan
says, goals by click, keys that drive and stop, e-stop, refusals shown."""

from __future__ import annotations

import time

import numpy as np
import pytest
from browser import eventually
from dashboard_under_test import canvas_point, live_pages, live_stack, navigating, pixel
from wire_helpers import wait_for

from cropnav.dashboard.overlay import cost_colors, decode_plan, plan_arrays, plan_pixels
from cropnav.robot_agent.synthetic_driver import ground_depth
from cropnav.robot_agent.wire import plan_view

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def stack():
    with live_stack() as stack:
        yield stack


@pytest.fixture
def env(stack):
    agent, _, app, _ = stack
    with live_pages(stack) as open_page:
        yield agent, open_page, app


def wait_plan_applies(page, view) -> None:
    page.wait_for_function(
        f"__dash.plan && Math.abs(__dash.plan.stamp - {view.stamp!r}) < 1e-6 && __dash.planApplies()", timeout=10000
    )


def _close(got: np.ndarray, expected: np.ndarray, tol: float) -> None:
    assert np.abs(got - expected).max() < tol, (got, expected)


def test_the_page_shows_frames_that_change(env):
    agent, open_page, _ = env
    page = open_page()
    seq0 = page.evaluate("__dash.seq")
    shot0 = page.evaluate("document.getElementById('camera').toDataURL()")
    page.wait_for_function(
        f"__dash.seq >= {seq0 + 4}", timeout=10000
    )  # 10 Hz: 4 frames take 0.4 s; the margin is for a loaded machine
    shot1 = page.evaluate("document.getElementById('camera').toDataURL()")
    assert shot0 != shot1
    # a loaded browser may skip frames (the newest wins), but it keeps painting, in order
    page.wait_for_function("__paints.length >= 5", timeout=10000)
    paints = page.evaluate("__paints")
    assert len({p["seq"] for p in paints}) >= 3 and [p["seq"] for p in paints] == sorted(p["seq"] for p in paints)
    assert page.locator("#no-frame").is_hidden()
    # the HUD shows the agent's mode, and the agent is live
    page.wait_for_function("document.getElementById('hud-mode').textContent === 'idle'", timeout=10000)
    page.wait_for_function("document.getElementById('agent-health').textContent === 'agent: live'", timeout=10000)


def test_the_overlay_is_drawn_where_the_plan_says(env):
    agent, open_page, _ = env
    page = open_page()
    with navigating(agent) as plan:
        view = plan_view(plan)
        wait_plan_applies(page, view)
        _the_overlay_is_drawn_where_the_plan_says(agent, page, view)


def _the_overlay_is_drawn_where_the_plan_says(agent, page, view):
    cam = agent.camera
    k = view.chosen
    uv, ok = cam.project_base(view.positions[k])
    inside = [i for i in range(len(uv)) if ok[i] and 5 < uv[i, 0] < 330 and 5 < uv[i, 1] < 182]
    assert len(inside) >= 3
    magenta = np.array([255, 0, 170])

    def chosen_is_magenta():
        for i in inside[1:-1]:
            got = pixel(page, *uv[i])
            assert np.abs(got - magenta).max() < 40, (i, uv[i], got)

    eventually(chosen_is_magenta)
    # a sample far from the chosen one has its cost's colour on the viridis bar
    far = max(range(len(view.total_cost)), key=lambda j: abs(j - k))
    uvf, okf = cam.project_base(view.positions[far])
    t = (view.total_cost[far] - view.total_cost.min()) / (view.total_cost.max() - view.total_cost.min())
    expected = cost_colors(np.array([(np.floor(t * 32).clip(0, 31) + 0.5) / 32]), 0.0, 1.0)[0].astype(int)
    ends = [i for i in range(len(uvf)) if okf[i] and 5 < uvf[i, 0] < 330 and 5 < uvf[i, 1] < 182]
    assert ends
    eventually(lambda: _close(pixel(page, *uvf[ends[len(ends) // 2]]), expected, 45))
    # and where no trajectory is (the sky), there is no overlay colour
    assert np.abs(pixel(page, 20, 30) - magenta).max() > 80


def test_hovering_a_trajectory_shows_its_sub_costs(env):
    agent, open_page, _ = env
    page = open_page()
    view = plan_view(agent.last_plan)
    uv, _ = agent.camera.project_base(view.positions[view.chosen])
    page.mouse.move(*canvas_point(page, *uv[len(uv) // 2]))
    tip = page.locator("#tooltip")
    tip.wait_for(state="visible", timeout=10000)
    text = tip.inner_text()
    assert f"#{view.chosen} (chosen)" in text
    for name in view.cost_names:
        assert name in text


def test_a_click_on_the_image_sets_the_goal_the_agent_receives(env):
    agent, open_page, _ = env
    page = open_page()
    u, v = 120.0, 150.0
    page.mouse.click(*canvas_point(page, u, v))
    (goal,) = agent.wait_request("srv/goal")
    _, points = ground_depth(agent.camera)
    expected = agent.odom_from_base(points[int(v), int(u)])
    got = np.array([goal.point.x, goal.point.y, goal.point.z])
    assert goal.header.frame_id == "odom"
    assert np.linalg.norm(got - expected) < 0.05, (got, expected)
    page.locator("#notices li.ok").first.wait_for(timeout=10000)
    assert "goal set" in page.locator("#notices li.ok").first.inner_text()
    # the goal marker follows: the frame header carries its pixel once the status has it
    page.wait_for_function("__dash.header && __dash.header.goal_px !== null", timeout=10000)
    gpx = page.evaluate("__dash.header.goal_px")
    assert abs(gpx[0] - u) < 2 and abs(gpx[1] - v) < 2


def test_a_click_on_the_sky_is_refused_with_a_reason_and_sends_nothing(env):
    agent, open_page, _ = env
    page = open_page()
    page.mouse.click(*canvas_point(page, 100, 10))
    page.locator("#notices li.error").first.wait_for(timeout=10000)
    assert "no depth" in page.locator("#notices li.error").first.inner_text()
    time.sleep(0.2)
    assert agent.requests("srv/goal") == []


def test_a_bad_typed_goal_shows_the_servers_message_and_changes_nothing(env):
    agent, open_page, _ = env
    page = open_page()
    page.fill("#goal-x", "1e9")
    page.click("#goal-send")
    page.locator("#notices li.error").first.wait_for(timeout=10000)
    assert "less than or equal to 10000" in page.locator("#notices li.error").first.inner_text()
    page.fill("#goal-x", "300")
    page.click("#goal-send")
    page.wait_for_function("document.querySelectorAll('#notices li.error').length >= 2", timeout=10000)
    assert "limit of 50 m" in page.locator("#notices li.error").first.inner_text()  # the agent's refusal
    assert agent.goal is None
    page.fill("#goal-x", "4")
    page.fill("#goal-y", "1")
    page.click("#goal-send")
    agent.wait_request("srv/goal", 2)
    assert agent.goal is not None and agent.goal[:2] == pytest.approx([4.0, 1.0])


def test_keys_drive_and_their_release_stops(env):
    agent, open_page, app = env
    page = open_page()
    page.locator("#camera").click(modifiers=["Alt"])  # focus the page without setting a goal
    page.keyboard.down("w")
    assert wait_for(lambda: any(t.drive.speed > 0 for t in agent.teleops()), 3), agent.teleops()
    (mode,) = [m for m in agent.requests("srv/set_mode") if m.mode == "teleop"]  # (a closed page's idle may come late)
    assert (mode.mode, mode.client) == ("teleop", app.state.wire_client)  # the page took control itself
    assert page.evaluate("__dash.holds()")
    page.keyboard.down("a")
    assert wait_for(lambda: any(t.drive.speed > 0 and t.drive.steering_angle > 0 for t in agent.teleops()), 2)
    n_moving = len(agent.teleops())
    assert n_moving >= 2
    page.keyboard.up("a")
    page.keyboard.up("w")
    released = time.monotonic()
    assert wait_for(lambda: agent.teleops()[-1].drive.speed == 0.0, 2)
    assert time.monotonic() - released < 1.0  # at once (the margin is for a loaded CI machine)
    time.sleep(1.0)  # the page repeats the zero a few times, then goes quiet
    after = agent.teleops()
    assert after[-1].drive.speed == 0.0 and after[-1].drive.steering_angle == 0.0
    assert all(t.client == app.state.wire_client for t in after)
    assert agent.command.speed == 0.0  # the agent obeyed the last one
    # while no key is held the page stops sending
    n = len(agent.teleops())
    time.sleep(0.5)
    assert len(agent.teleops()) == n
    assert page.locator("#control-state").inner_text().startswith("you are driving")


def test_estop_button_and_space_bar(env):
    agent, open_page, _ = env
    page = open_page()
    page.click("#estop")
    agent.wait_request("srv/estop", 1)
    page.wait_for_function("document.getElementById('hud-mode').textContent === 'E-STOPPED'", timeout=10000)
    page.locator("body").click(position={"x": 5, "y": 5})
    page.keyboard.press(" ")
    agent.wait_request("srv/estop", 2)
    page.click("#release-estop")
    agent.wait_request("srv/release", 1)
    page.wait_for_function("document.getElementById('hud-mode').textContent === 'idle'", timeout=10000)


def test_one_browser_drives_the_others_watch(env):
    agent, open_page, app = env
    driver, watcher = open_page(), open_page()
    driver.click("#take")
    agent.wait_request("srv/set_mode", 1)
    watcher.wait_for_function(
        "document.getElementById('control-state').textContent.startsWith('watching')", timeout=10000
    )
    watcher.locator("#camera").click(modifiers=["Alt"])
    watcher.keyboard.down("w")
    watcher.locator("#notices li.error").first.wait_for(timeout=10000)
    assert "another browser holds control" in watcher.locator("#notices li.error").first.inner_text()
    watcher.keyboard.up("w")
    watcher.click("#take")
    watcher.wait_for_function("document.querySelectorAll('#notices li.error').length >= 2", timeout=10000)
    assert "held by another browser" in watcher.locator("#notices li.error").first.inner_text()
    assert [t for t in agent.teleops() if t.drive.speed > 0] == []
    assert len(agent.requests("srv/set_mode")) == 1
    # the holder closes its page: control is free, and the watcher can take it
    driver.context.close()
    watcher.wait_for_function(
        "document.getElementById('control-state').textContent.startsWith('nobody')", timeout=10000
    )
    watcher.click("#take")
    watcher.wait_for_function("__dash.holds()", timeout=10000)
    assert agent.mode == "teleop" and agent.controller == app.state.wire_client


def test_depth_toggle_shows_the_depth_image(env):
    agent, open_page, _ = env
    page = open_page()
    page.check("#depth-toggle")
    page.wait_for_function("__dash.header.kind === 'depth'", timeout=10000)
    seq = page.evaluate("__dash.seq")
    page.wait_for_function(f"__dash.seq > {seq} && __dash.header.kind === 'depth'", timeout=10000)
    page.uncheck("#depth-toggle")
    page.wait_for_function("__dash.header.kind === 'color'", timeout=10000)


def test_collection_panel_and_plots(env):
    agent, open_page, _ = env
    page = open_page()
    page.click("#collect-start")
    assert wait_for(lambda: agent.mode == "collect" and agent.recording, 3)
    page.wait_for_function("document.getElementById('c-rec').textContent.includes('recording')", timeout=10000)
    page.wait_for_function("parseInt(document.getElementById('c-frames').textContent) > 0", timeout=10000)
    page.click("#collect-stop")
    assert wait_for(lambda: agent.mode == "idle" and not agent.recording, 3)
    page.wait_for_function("document.getElementById('c-episodes').textContent !== '—'", timeout=10000)
    page.fill("#reset-seed", "42")
    page.click("#reset")
    agent.wait_request("srv/reset")
    assert agent.world_seed == 42
    # every plot has points
    for name in ("zacc", "bumpiness", "speed", "cost", "latency"):
        page.wait_for_function(f"__dash.series['{name}'].length > 0", timeout=10000)


# A gamepad as the Gamepad API shows one: the test moves its sticks and buttons.
FAKE_GAMEPAD = """
window.__pad = { id: "Test Pad (STANDARD GAMEPAD)", index: 0, connected: true, mapping: "standard",
                 axes: [0, 0, 0, 0], buttons: Array.from({ length: 16 }, () => ({ pressed: false, value: 0 })) };
navigator.getGamepads = () => [window.__pad];
"""


def test_gamepad_drives_its_centre_stops_and_b_is_estop(env):
    agent, open_page, _ = env
    page = open_page(FAKE_GAMEPAD)
    page.wait_for_function("document.getElementById('gamepad').textContent.includes('Test Pad')", timeout=10000)
    page.evaluate("__pad.axes[1] = -0.8; __pad.axes[2] = 0.5")  # left stick forward, right stick right
    assert wait_for(lambda: any(t.drive.speed > 0 and t.drive.steering_angle < 0 for t in agent.teleops()), 5), (
        agent.teleops()
    )
    (mode,) = [m for m in agent.requests("srv/set_mode") if m.mode == "teleop"]  # (a closed page's idle may come late)
    assert mode.mode == "teleop"
    page.evaluate("__pad.axes[1] = 0.05; __pad.axes[2] = 0")  # back to the centre (inside the dead zone)
    assert wait_for(
        lambda: agent.teleops()[-1].drive.speed == 0.0 and agent.teleops()[-1].drive.steering_angle == 0.0, 3
    )
    assert agent.requests("srv/estop") == []
    page.evaluate("__pad.buttons[1].pressed = true")
    agent.wait_request("srv/estop", 1)
    page.wait_for_function("document.getElementById('hud-mode').textContent === 'E-STOPPED'", timeout=10000)
    page.evaluate("__pad.connected = false")
    page.wait_for_function("document.getElementById('gamepad').textContent === 'gamepad disconnected'", timeout=10000)


def test_the_on_screen_stick_drives_and_its_release_stops(env):
    agent, open_page, _ = env
    page = open_page()
    page.locator("#pad").scroll_into_view_if_needed()
    box = page.locator("#pad").bounding_box()
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    page.mouse.move(cx, cy)
    page.mouse.down()
    page.mouse.move(cx, cy - 0.4 * box["height"], steps=4)  # up = forward
    assert wait_for(lambda: any(t.drive.speed > 0 for t in agent.teleops()), 5), agent.teleops()
    page.mouse.up()
    assert wait_for(lambda: agent.teleops()[-1].drive.speed == 0.0, 3)


def test_the_page_reads_the_binary_plan_message_as_the_server_does(env):
    """The plan reaches the page as one binary WebSocket message (overlay.plan_payload):
    the page's numbers and trajectories are the server's decoding of those bytes."""
    agent, open_page, app = env
    page = open_page()
    with navigating(agent) as plan:
        view = plan_view(plan)
        wait_plan_applies(page, view)
        message = app.state.live.plan_message
        header = decode_plan(message)[0]
        assert header["stamp"] == pytest.approx(view.stamp) and header["K"] == view.positions.shape[0]
        got = page.evaluate(
            """() => { const p = __dash.plan;
            return { K: p.K, chosen: p.chosen, lo: p.lo, hi: p.hi, total: p.total, costs: p.costs,
                     bump_max: p.bump_max, command0: p.command0, runs: p.planPolylines, buffers: 'buffers' in p }; }"""
        )
    want = plan_arrays(message)
    for name in ("total", "costs", "bump_max", "command0"):
        page_values = np.array(got[name], dtype=np.float64)  # null (not finite) reads as NaN
        np.testing.assert_array_equal(page_values, want[name], err_msg=name)
    assert got["runs"] == plan_pixels(message).runs()
    assert {k: got[k] for k in ("K", "chosen", "lo", "hi")} == {k: header[k] for k in ("K", "chosen", "lo", "hi")}
    assert not got["buffers"]


def test_the_overlay_stays_on_the_ground_as_the_car_drives_between_plans(env):
    agent, open_page, _ = env
    page = open_page()
    with navigating(agent) as plan:
        try:
            view = plan_view(plan)  # and no other plan: this one must move with the car
            wait_plan_applies(page, view)
            k = view.chosen
            before = page.evaluate(f"__dash.plan.polylines[{k}]")
            x, y, yaw = agent.start_pose  # the car drives 0.8 m straight on
            agent.driver.place(x=x + 0.8 * np.cos(yaw), y=y + 0.8 * np.sin(yaw), yaw=yaw)
            # seen from 0.8 m further on, every planned point is 0.8 m nearer
            expected, ok = agent.camera.project_base(view.positions[k] - np.array([0.8, 0.0, 0.0]))
            assert ok[-3:].all() and ok[ok.argmax() :].all()  # the first points may now lie behind the camera
            expected = expected[ok]

            def redrawn_from_the_new_pose():
                (run,) = page.evaluate(f"__dash.plan.polylines[{k}]")
                assert len(run) == len(expected), (run, expected)
                seen = (expected[:, 1] < 188) & (expected[:, 0] > 0) & (expected[:, 0] < 336)  # (mm-rounded positions)
                assert np.abs(np.array(run)[seen] - expected[seen]).max() < 0.6, (run, expected)

            eventually(redrawn_from_the_new_pose)
            assert np.abs(np.array(before[0][-1]) - expected[-1]).max() > 5  # it did move on the image
            inside = [i for i in range(len(expected)) if 5 < expected[i, 0] < 330 and 5 < expected[i, 1] < 182]
            assert inside
            eventually(lambda: _close(pixel(page, *expected[inside[len(inside) // 2]]), np.array([255, 0, 170]), 40))
        finally:
            x, y, yaw = agent.start_pose
            agent.driver.place(x=x, y=y, yaw=yaw)
