"""The 3D scene (viser on 127.0.0.1): built from the live state, served from the
viser package itself, embedded in the page, a shift-click proposes a goal to the pages,
and on a phone viser's own panel leaves the view clear."""

from __future__ import annotations

import time

import httpx
import numpy as np
import pytest
from browser import chromium, eventually, offline_page
from fake_agent import FakeAgent, running_dashboard
from test_dashboard_mobile import PHONE, TouchScreen
from wire_helpers import wait_for

from cropnav.dashboard.scene import FOLLOW_OFFSET, SCENE_FOLDER, depth_points
from cropnav.robot_agent.synthetic_driver import ground_depth, synthetic_camera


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


def test_a_shift_click_in_the_scene_proposes_a_goal_to_the_pages(stack):
    """The click reaches no agent by itself: every page is told, and only the
    browser holding control can send it (tests/test_dashboard_security.py)."""
    import json

    from websockets.sync.client import connect

    agent, base, app = stack
    agent.clear()
    scene = app.state.scene
    with connect(base.replace("http", "ws") + "/ws?client=scenewatch1", open_timeout=5, max_size=1 << 22) as ws:
        assert wait_for(lambda: any(s.client == "scenewatch1" for s in app.state.hub.slots), 5)
        # a ray from above, down onto the ground at (4, 3)
        scene._clicked(np.array([4.0, 3.0, 10.0]), np.array([0.0, 0.0, -1.0]))
        proposal, deadline = None, time.monotonic() + 10
        while proposal is None and time.monotonic() < deadline:
            m = ws.recv(timeout=5)
            if isinstance(m, str) and json.loads(m)["type"] == "scene_goal":
                proposal = json.loads(m)
    assert proposal is not None and proposal["frame"] == "odom"
    assert (proposal["x"], proposal["y"], proposal["z"]) == pytest.approx((4.0, 3.0, 0.0), abs=1e-3)
    # a ray into the sky proposes nothing; nothing reached the agent
    scene._clicked(np.array([4.0, 3.0, 10.0]), np.array([0.0, 0.0, 1.0]))
    time.sleep(0.3)
    assert agent.requests("srv/goal") == []


@pytest.mark.browser
def test_the_page_embeds_the_scene(stack):
    agent, base, app = stack
    scene = app.state.scene
    with chromium() as browser:
        page = offline_page(browser)
        page.goto(base + "/")
        page.wait_for_selector("#scene-wrap iframe", timeout=5000)
        src = page.get_attribute("#scene-wrap iframe", "src")
        assert src == "/scene/"  # through the dashboard's entrance, not viser's port
        assert wait_for(lambda: (page.wait_for_timeout(100) or True) and len(scene.server.get_clients()) >= 1, 15)

        # the viewer looks at the robot from behind and above (viser moves
        # look_at with the position: set the other way round it looked away)
        def looks_at_the_robot() -> bool:
            page.wait_for_timeout(100)
            for client in scene.server.get_clients().values():
                try:
                    look, pos = np.asarray(client.camera.look_at), np.asarray(client.camera.position)
                except AssertionError:  # no camera reported yet
                    return False
                if not (
                    np.allclose(look, scene.robot.position, atol=0.05)
                    and abs(np.linalg.norm(pos - look) - np.linalg.norm(FOLLOW_OFFSET)) < 0.05
                ):
                    return False
            return True

        assert wait_for(looks_at_the_robot, 15), [
            (c.camera.position, c.camera.look_at) for c in scene.server.get_clients().values()
        ]
        assert page.outside == []
        page.context.close()


# Inside the scene's iframe, read with evaluate (Playwright's visibility and
# actionability waits poll on animation frames, which the software-rendered
# scene starves here): the boxes of viser's bottom sheet (position fixed, on a
# narrow scene), of its notices and their close buttons, and of a label.
VISER_BOXES_JS = """([folder, label]) => {
    const box = (e) => { const r = e.getBoundingClientRect(); return [r.left, r.top, r.width, r.height]; };
    const text = (t) => [...document.querySelectorAll('*')].find((e) => e.childNodes[0] && e.childNodes[0].nodeType === 3
        && e.childNodes[0].textContent.trim() === t);
    const folderLabel = text(folder), other = text(label);
    let sheet = folderLabel;
    while (sheet && getComputedStyle(sheet).position !== 'fixed') sheet = sheet.parentElement;
    return { view: [innerWidth, innerHeight], sheet: sheet ? box(sheet) : null, folder: folderLabel ? box(folderLabel) : null,
             label: other ? box(other) : null,
             notices: [...document.querySelectorAll('.mantine-Notification-root')].map((e) => {
                 const close = e.querySelector('button');
                 return { text: e.textContent, box: box(e), close: close ? box(close) : null }; }) };
}"""

WEBGL_RENDERER_JS = """() => {
    const gl = document.createElement('canvas').getContext('webgl2') || document.createElement('canvas').getContext('webgl');
    const info = gl && gl.getExtension('WEBGL_debug_renderer_info');
    return info ? gl.getParameter(info.UNMASKED_RENDERER_WEBGL) : null;
}"""


@pytest.mark.browser
def test_on_a_phone_the_scene_panel_leaves_the_view_clear_and_its_controls_open_with_a_tap(stack):
    """At 390x844 the scene is 360 px wide: viser draws its panel as a bottom
    sheet that ignores main_panel.minimize() and opens expanded (it covered
    266x154 px of the 360x360 view); the shut folder keeps it small."""
    agent, base, app = stack
    with chromium(webgl=True) as browser:
        page = offline_page(TouchScreen(browser), viewport=PHONE)
        page.goto(base + "/")
        iframe = page.locator("#scene-wrap iframe")
        iframe.scroll_into_view_if_needed(timeout=10000)
        assert wait_for(lambda: any(f.url.startswith(f"{base}/scene/") for f in page.frames), 10)
        scene_frame = next(f for f in page.frames if f.url.startswith(f"{base}/scene/"))

        def boxes() -> dict:
            return scene_frame.evaluate(VISER_BOXES_JS, [SCENE_FOLDER, "Follow robot"])

        def tap(inner) -> None:  # a finger on the middle of a box in the scene
            f = iframe.bounding_box()
            page.touchscreen.tap(f["x"] + inner[0] + inner[2] / 2, f["y"] + inner[1] + inner[3] / 2)

        last = [None]

        def settled() -> dict:
            m = boxes()
            assert m["sheet"] is not None and m["label"] is not None, m  # the scene's GUI has arrived, in the sheet
            same, last[0] = m["sheet"] == last[0], m["sheet"]
            assert same, m["sheet"]  # (it slides open)
            return m

        def sheet_small() -> dict:
            m = settled()
            assert m["sheet"][3] <= 0.3 * m["view"][1], m
            return m

        m = eventually(sheet_small, timeout=20, interval=0.3)
        assert m["view"][0] <= 576, m  # (viser's mobile layout, up to 36em: the case this is about)
        # viser's notice shows only where WebGL runs in software (here: SwiftShader); its x closes it
        renderer = (scene_frame.evaluate(WEBGL_RENDERER_JS) or "").lower()
        if any(s in renderer for s in ("swiftshader", "llvmpipe", "softpipe", "software")):

            def notice() -> dict:
                (n,) = boxes()["notices"]
                assert "Software WebGL rendering detected" in n["text"] and n["close"] is not None, n
                return n

            def closed() -> None:
                notices = boxes()["notices"]
                assert notices == [], notices

            tap(eventually(notice)["close"])
            eventually(closed)
        else:
            assert boxes()["notices"] == [], renderer
        last[0] = None
        m = eventually(settled, interval=0.3)
        (_, _, w, h), (vw, vh) = m["sheet"], m["view"]
        assert m["notices"] == [] and w * h <= 0.25 * vw * vh, m
        # the scene's controls are one tap away: collapsed, not removed
        assert m["label"][3] == 0, m  # "Follow robot" is in the shut folder
        tap(m["folder"])

        def follow_shown():
            m = boxes()
            assert m["label"][3] > 0 and m["label"][1] + m["label"][3] <= m["view"][1], m

        eventually(follow_shown)
        assert page.outside == []
        page.context.close()
