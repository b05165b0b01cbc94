"""The dashboard under test, as its HTTP and browser tests share it: the live
server against the fake agent with Chromium beside it, the replay server, the
live page's fixtures (each test starts from an idle agent nobody controls)
and the helpers that read and click the page."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
from browser import assert_clean, chromium, offline_page, require_chromium
from fake_agent import FakeAgent, free_port, running_dashboard
from wire_helpers import wait_for

__all__ = [
    "BROWSER_A",
    "LIVE_READY",
    "canvas_point",
    "live_pages",
    "live_stack",
    "navigating",
    "pixel",
    "reset",
    "running_replay",
    "take",
    "take_control",
]

# the live page has drawn frames and holds a plan: what every live test waits for first
LIVE_READY = "window.__dash && window.__dash.frames >= 2 && window.__dash.plan !== null"


# --- servers -----------------------------------------------------------------------------


@contextmanager
def live_stack(**dashboard: Any) -> Iterator[tuple[FakeAgent, str, Any, Any]]:
    """(agent, base URL, app, browser): the fake agent, the live dashboard on it, Chromium."""
    require_chromium()
    with FakeAgent() as agent, running_dashboard(agent.endpoint, **dashboard) as (base, app), chromium() as browser:
        yield agent, base, app, browser


@contextlib.contextmanager
def running_replay(folder, **kw):
    """The replay app on a free 127.0.0.1 port under a real uvicorn, in a thread: (base URL, app)."""
    import uvicorn

    from cropnav.dashboard.replay import create_replay_app

    app = create_replay_app(folder, **kw)
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, name="replay-under-test", daemon=True)
    thread.start()
    try:
        assert wait_for(lambda: server.started, 20), "the replay server did not start"
        yield f"http://127.0.0.1:{port}", app
    finally:
        server.should_exit = True
        thread.join(15)


BROWSER_A = {"X-Client-Id": "browserA1"}  # a browser's id: readable by anyone, so never authority


def take(http, headers: dict = BROWSER_A) -> dict:
    """Take control over HTTP: the headers that carry the capability from now on."""
    r = http.post("/api/control/take", json={}, headers=headers)
    assert r.status_code == 200, r.text
    cap = r.json()["capability"]
    assert isinstance(cap, str) and len(cap) >= 32
    return {**headers, "X-Control": cap}


def reset(agent: FakeAgent, app: Any) -> None:
    """The start state for a test: the agent idle with no goal, nobody in control, no waypoints."""
    agent.clear()
    app.state.control.set(None)
    app.state.waypoints.clear()


# --- the live page -----------------------------------------------------------------------


@contextmanager
def live_pages(stack, *, query: str = "", browser: Any = None, ready: str = LIVE_READY) -> Iterator[Callable]:
    """``open_page(init_script=None, **offline_page_kw)``: the live page in a fresh context,
    ready. Before and after: :func:`reset`; after: each page checked (nothing beyond
    127.0.0.1, no script errors) and closed. ``browser``: another context maker
    (a touch screen, say) in place of the stack's."""
    agent, base, app, default_browser = stack
    reset(agent, app)
    pages = []

    def open_page(init_script: str | None = None, **kw: Any):
        page = offline_page(browser or default_browser, **kw)
        if init_script:
            page.add_init_script(init_script)
        page.goto(base + "/" + query)
        page.wait_for_function(ready, timeout=10000)
        pages.append(page)
        return page

    try:
        yield open_page
        for page in pages:
            assert_clean(page)
    finally:
        for page in pages:
            page.context.close()
        reset(agent, app)


@contextmanager
def navigating(agent: FakeAgent, goal=(8.0, 0.0, 0.0)):
    """The agent navigates towards ``goal`` (base_link) on one plan and makes no
    other (its planner's period made endless), so that the page draws that plan
    as the one that applies while a test may move the car under it. Yields the
    plan; afterwards the agent is idle with no goal."""
    agent._halt()
    period = agent.planner.period
    try:
        a, before = agent.agent, agent.last_plan
        a.step()  # a pose first: the goal is given in base_link
        assert a.set_goal(goal, frame_id="base_link").ok
        agent.planner.period = 1e6
        assert a.set_mode("navigate").ok
        a.step()
        assert agent.last_plan is not before, "the agent published no plan"
    finally:
        agent._run()
    try:
        yield agent.last_plan
    finally:
        agent.planner.period = period
        agent._halt()
        try:
            agent.agent.set_mode("idle")
            agent.agent.goal = None
        finally:
            agent._run()


def canvas_point(page, u: float, v: float) -> tuple[float, float]:
    """Viewport coordinates of image pixel (u, v) on the camera canvas, scrolled into
    view first (a click elsewhere may have scrolled the page)."""
    page.evaluate("document.getElementById('camera').scrollIntoView({ block: 'nearest' })")  # wholly in view
    box = page.locator("#camera").bounding_box()
    return box["x"] + (u + 0.5) / 336 * box["width"], box["y"] + (v + 0.5) / 188 * box["height"]


def pixel(page, u: float, v: float) -> np.ndarray:
    """The RGB the page's camera canvas shows at image pixel (u, v)."""
    return np.array(page.evaluate("([u, v]) => __dash.canvasPixel(...__dash.imageToCanvas(u, v))", [u, v])[:3])


def take_control(page) -> None:
    page.click("#take")
    page.wait_for_function("__dash.holds()", timeout=10000)
