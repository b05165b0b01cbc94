"""Issue 17 items 3 and 4 in Debian's headless Chromium, against the real server
and the real agent: the health pill, events shown, stale plans greyed, the N
cheapest samples, a dragged heading, the waypoint queue, the inspector and
the log panel, and no spurious error after an E-STOP."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from browser import eventually
from dashboard_under_test import canvas_point, live_pages, live_stack, navigating, pixel, take_control
from wire_helpers import wait_for

from cropnav.robot_agent.wire import plan_view

pytestmark = pytest.mark.browser
MAGENTA = np.array([255, 0, 170])


@pytest.fixture(scope="module")
def stack():
    with live_stack() as stack:
        yield stack


@pytest.fixture
def env(stack):
    agent, _, app, _ = stack
    with live_pages(stack, query="?scene=0") as open_page:
        yield agent, open_page, app


def test_the_pill_is_green_when_all_is_well_and_red_with_the_reason_when_the_agent_stops(env):
    agent, open_page, _ = env
    page = open_page()
    pill = page.locator("#agent-health")
    page.wait_for_function("document.getElementById('agent-health').textContent === 'agent: live'", timeout=10000)
    assert "ok" in pill.get_attribute("class") and "all well" in pill.get_attribute("title")
    assert "camera 10" in pill.get_attribute("title") or "camera 9" in pill.get_attribute("title")
    agent._halt()  # no frames, no status: the pill must not stay green
    try:
        page.wait_for_function(
            "document.getElementById('agent-health').classList.contains('bad')"
            " && /silent|no camera/.test(document.getElementById('agent-health').textContent)",
            timeout=10000,
        )
        page.wait_for_function("document.getElementById('hud-fps').textContent.startsWith('0.0 Hz')", timeout=5000)
        assert "no camera frames" in pill.get_attribute("title")
    finally:
        agent._run()
    page.wait_for_function("document.getElementById('agent-health').textContent === 'agent: live'", timeout=10000)


def test_arrival_failure_and_estop_are_shown_as_events(env):
    agent, open_page, app = env
    page = open_page()
    take_control(page)
    # arrival: a goal within the arrival radius of the (pinned) car
    page.fill("#goal-x", "0.3")
    page.fill("#goal-y", "0")
    page.select_option("#goal-frame", "base_link")
    page.click("#goal-send")
    page.locator("#notices li.ok", has_text="goal set").first.wait_for(timeout=10000)
    # (a status must have shown the goal: the run ends within a status period, and only
    # the goal's going tells it was an arrival)
    page.wait_for_function("__dash.status.has_goal", timeout=5000)
    page.click("#modes button[data-mode=navigate]")
    page.locator("#notices li.ev-ok", has_text="arrived").first.wait_for(timeout=10000)
    banner = page.locator("#event-banner")
    assert banner.is_visible() and "arrived" in banner.inner_text()
    page.locator("#log-list li.kind-arrived").first.wait_for(timeout=5000)
    # failure, with its reason: navigate gives up after 1 s on a goal it cannot reach
    nav = agent.agent.navigator
    limit, nav.time_limit = nav.time_limit, 1.0
    try:
        page.fill("#goal-x", "6")
        page.click("#goal-send")
        page.wait_for_function("document.querySelectorAll('#notices li.ok').length >= 3", timeout=10000)
        page.click("#modes button[data-mode=navigate]")
        failed = page.locator("#notices li.ev-error", has_text="navigation failed: timeout")
        failed.first.wait_for(timeout=10000)
        assert "m from the goal" in failed.first.inner_text()
        eventually(lambda: "timeout" in banner.inner_text())
    finally:
        nav.time_limit = limit
    # e-stop
    page.keyboard.press("Space")
    page.locator("#notices li.ev-error", has_text="E-STOP latched").first.wait_for(timeout=10000)
    eventually(lambda: "E-STOP" in banner.inner_text())
    page.locator("#log-list li.kind-estop").first.wait_for(timeout=5000)


def test_a_plan_and_its_goal_grey_once_the_agent_stops_navigating(env):
    agent, open_page, _ = env
    page = open_page()
    with navigating(agent) as plan:
        view = plan_view(plan)
        page.wait_for_function(
            f"Math.abs(__dash.plan.stamp - {view.stamp!r}) < 1e-6 && __dash.planApplies()", timeout=10000
        )
        uv, ok = agent.camera.project_base(view.positions[view.chosen])
        inside = [i for i in range(len(uv)) if ok[i] and 5 < uv[i, 0] < 330 and 5 < uv[i, 1] < 182]
        mid = uv[inside[len(inside) // 2]]
        eventually(lambda: np.abs(pixel(page, *mid) - MAGENTA).max() < 40)
        assert page.evaluate("__dash.drawn.samples") == view.total_cost.size
        take_control(page)
        page.click("#modes button[data-mode=idle]")
        page.wait_for_function("!__dash.planApplies() && __dash.drawn.stale", timeout=10000)

        def grey():  # the chosen one dashed grey (some points fall in the gaps), the others gone
            seen = [pixel(page, *uv[i]) for i in inside]
            assert all(np.abs(c - MAGENTA).max() > 80 for c in seen), seen
            assert any(max(c) - min(c) < 30 and c[0] > 150 for c in seen), seen

        eventually(grey)
        assert page.evaluate("__dash.drawn.samples") == 1
        assert "greyed" in page.locator("#traj-info").inner_text()


def test_the_overlay_draws_the_chosen_and_the_n_cheapest_and_all_on_one_click(env):
    agent, open_page, _ = env
    page = open_page()
    with navigating(agent) as plan:
        view = plan_view(plan)
        page.wait_for_function(f"Math.abs(__dash.plan.stamp - {view.stamp!r}) < 1e-6", timeout=10000)
        page.fill("#overlay-n", "3")
        page.wait_for_function("__dash.drawn && __dash.drawn.samples === 4", timeout=5000)
        order = [k for k in np.argsort(view.total_cost, kind="stable") if k != view.chosen]
        shown = page.evaluate(f"[...Array({view.total_cost.size}).keys()].filter((k) => __dash.isShown(k))")
        assert sorted(shown) == sorted([view.chosen, *map(int, order[:3])])
        assert "the chosen and the 3 cheapest of 16 drawn" in page.locator("#traj-info").inner_text()
        page.check("#show-all")
        page.wait_for_function("__dash.drawn.samples === 16", timeout=5000)
        page.uncheck("#show-all")
        page.fill("#overlay-n", "0")
        page.wait_for_function("__dash.drawn.samples === 1", timeout=5000)


def test_a_drag_on_the_image_sets_a_goal_with_its_heading(env):
    agent, open_page, app = env
    page = open_page()
    take_control(page)
    n = len(agent.requests("srv/goal"))
    x0, y0 = canvas_point(page, 168, 150)
    x1, y1 = canvas_point(page, 230, 150)
    page.mouse.move(x0, y0)
    page.mouse.down()
    page.mouse.move((x0 + x1) / 2, y0, steps=3)
    page.wait_for_function("__dash.pendingGoal && __dash.pendingGoal.u2 !== undefined", timeout=5000)
    page.mouse.move(x1, y1, steps=3)
    page.mouse.up()
    agent.wait_request("srv/goal", n + 1)
    assert len(agent.requests("srv/goal")) == n + 1  # one goal: the drag's end was no second click
    page.wait_for_function(
        "__dash.status && __dash.status.goal_yaw !== null && __dash.status.goal_yaw !== undefined", timeout=10000
    )
    yaw = page.evaluate("__dash.status.goal_yaw")
    assert -1.2 < yaw < 0.5, yaw  # to the right of the car's heading (0.5 rad in odom)
    assert page.locator("#notices li.ok", has_text="heading").first.is_visible()
    page.wait_for_function(
        "__dash.header.goal_dir_px !== undefined && __dash.header.goal_dir_px !== null", timeout=5000
    )
    # a typed heading
    page.fill("#goal-x", "4")
    page.fill("#goal-y", "1")
    page.fill("#goal-yaw", "90")
    page.click("#goal-send")
    page.wait_for_function("Math.abs(__dash.status.goal_yaw - Math.PI / 2) < 1e-3", timeout=10000)


def test_waypoints_queued_on_the_page_are_visited_in_order(env):
    agent, open_page, app = env
    page = open_page()
    take_control(page)
    page.select_option("#goal-frame", "base_link")
    page.fill("#goal-yaw", "")
    for x, y in (("5", "0"), ("6", "1")):  # in view, out of reach: drawn, numbered
        page.fill("#goal-x", x)
        page.fill("#goal-y", y)
        page.click("#wp-add")
    page.wait_for_function("document.querySelectorAll('#wp-list li').length === 2", timeout=5000)
    page.wait_for_function(
        "__dash.header.waypoints_px && __dash.header.waypoints_px.filter(Boolean).length === 2", timeout=5000
    )
    page.click("#wp-clear")
    page.wait_for_function("document.querySelectorAll('#wp-list li').length === 0", timeout=5000)
    n = len(agent.requests("srv/goal"))
    for x, y in (("0.3", "0"), ("-0.2", "0.4")):  # within the arrival radius of the pinned car
        page.fill("#goal-x", x)
        page.fill("#goal-y", y)
        page.click("#wp-add")
    page.wait_for_function("document.querySelectorAll('#wp-list li').length === 2", timeout=5000)
    page.click("#wp-go")
    page.wait_for_function(
        # each waypoint is a goal, a navigate, an arrival and a status round trip: slow on a loaded machine
        "document.getElementById('wp-note').textContent === 'all 2 waypoints visited'",
        timeout=40000,
    )
    goals = [(g.point.x, g.point.y) for g in agent.requests("srv/goal")[n:]]
    expected = [agent.odom_from_base(np.array([x, y, 0.0]))[:2] for x, y in ((0.3, 0.0), (-0.2, 0.4))]
    assert np.allclose(goals, expected, atol=1e-3), (goals, expected)
    page.locator("#log-list li.kind-arrived").first.wait_for(timeout=5000)


def test_the_inspector_lists_topics_shows_a_message_and_plots_a_field(env):
    agent, open_page, app = env
    page = open_page()
    page.locator("#inspector").scroll_into_view_if_needed()
    page.wait_for_function("document.querySelectorAll('#topics tbody tr').length === 10", timeout=10000)

    def color_rate():
        row = page.locator("#topics tbody tr[data-name='camera/color/compressed']").inner_text()
        hz = float(row.split("\t")[2].split()[0])
        assert 7.0 <= hz <= 10.5, row

    eventually(color_rate)
    page.click("#topics tbody tr[data-name='imu']")
    z = page.locator("#msg-tree .num[data-path='linear_acceleration.z']")
    z.wait_for(timeout=10000)
    assert abs(float(z.inner_text()) - 9.81) < 3
    assert "sensor_msgs/msg/Imu" in page.locator("#msg-name").text_content()
    z.click()
    page.wait_for_function(
        "__inspector.fields.get('imu:linear_acceleration.z') && __inspector.fields.get('imu:linear_acceleration.z').points.length > 10",
        timeout=10000,
    )
    assert page.locator("#field-plots .plot").count() == 1
    # an image's message is its fields and a length, never the pixels
    page.click("#topics tbody tr[data-name='camera/color/compressed']")
    page.wait_for_function("document.getElementById('msg-tree').textContent.includes('bytes')", timeout=10000)
    assert len(page.locator("#msg-tree").inner_text()) < 400
    # the log panel gets the agent's events
    page.keyboard.press("Space")
    page.locator("#log-list li.kind-estop").first.wait_for(timeout=10000)
    page.select_option("#log-level", "error")
    assert page.locator("#log-list li.lv-info").count() == 0


def test_no_error_is_shown_right_after_an_estop(env):
    agent, open_page, _ = env
    page = open_page()
    page.keyboard.down("w")
    assert wait_for(lambda: any(t.drive.speed > 0 for t in agent.teleops()), 5)
    page.keyboard.press("Space")
    assert wait_for(lambda: agent.mode == "estop", 5)
    time.sleep(0.2)
    page.keyboard.up("w")
    time.sleep(1.5)  # the zeros after the release
    errors = page.locator("#notices li.error").all_inner_texts()
    assert errors == [], errors
    assert page.locator("#notices li.ev-error", has_text="E-STOP latched").count() >= 1
    assert math.isfinite(page.evaluate("__dash.seq"))
