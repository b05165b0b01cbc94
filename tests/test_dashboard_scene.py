"""The 3D scene (viser on 127.0.0.1): built from the live state, served from the
viser package itself, embedded in the page, and a shift-click goal reaches the agent."""

from __future__ import annotations

import time

import httpx
import numpy as np
import pytest

from dashboard.scene import depth_points
from dashboard.synthetic import ground_depth, synthetic_camera

from browser import chromium, offline_page
from fake_agent import FakeAgent, running_dashboard
from wire_helpers import wait_for


def test_depth_points_land_on_the_ground():
    cam = synthetic_camera()
    depth, _ = ground_depth(cam)
    rgb = np.full((cam.height, cam.width, 3), 77, np.uint8)
    points, colors = depth_points(cam, depth, rgb, stride=4)
    assert len(points) > 1000
    assert np.abs(points[:, 2]).max() < 1e-6  # the plane z = 0 in base_link
    assert points[:, 0].min() > 0.5  # all ahead of the car
    assert (colors == 77).all()


@pytest.fixture(scope="module")
def stack():
    with FakeAgent() as agent, running_dashboard(agent.endpoint, viser_port=0) as (base, app):
        yield agent, base, app


def test_the_scene_follows_the_live_state(stack):
    agent, base, app = stack
    scene = app.state.scene
    assert scene is not None and scene.port > 0
    assert wait_for(lambda: {"camera", "plan", "depth", "status"} <= set(scene._seen), 20), scene._seen.keys()
    assert scene.robot.position == pytest.approx((1.0, 2.0, 0.0), abs=1e-6)  # the fake agent's pose
    assert httpx.get(base + "/api/config").json()["viser_port"] == scene.port
    page = httpx.get(f"http://127.0.0.1:{scene.port}/", timeout=5)
    assert page.status_code == 200 and "<html" in page.text.lower()


def test_a_shift_click_in_the_scene_sets_a_goal(stack):
    agent, base, app = stack
    agent.clear()
    scene = app.state.scene
    # a ray from above, down onto the ground at (4, 3)
    scene._clicked(np.array([4.0, 3.0, 10.0]), np.array([0.0, 0.0, -1.0]))
    (goal,) = agent.wait_request("srv/goal")
    assert goal.header.frame_id == "odom"
    assert (goal.point.x, goal.point.y, goal.point.z) == pytest.approx((4.0, 3.0, 0.0), abs=1e-6)
    # a ray into the sky sets nothing
    scene._clicked(np.array([4.0, 3.0, 10.0]), np.array([0.0, 0.0, 1.0]))
    time.sleep(0.3)
    assert len(agent.requests("srv/goal")) == 1


@pytest.mark.browser
def test_the_page_embeds_the_scene(stack):
    agent, base, app = stack
    scene = app.state.scene
    with chromium() as browser:
        page = offline_page(browser)
        page.goto(base + "/")
        page.wait_for_selector("#scene-wrap iframe", timeout=5000)
        src = page.get_attribute("#scene-wrap iframe", "src")
        assert src == f"http://127.0.0.1:{scene.port}/"
        assert wait_for(lambda: (page.wait_for_timeout(100) or True) and len(scene.server.get_clients()) >= 1, 15)
        assert page.outside == []
        page.context.close()
