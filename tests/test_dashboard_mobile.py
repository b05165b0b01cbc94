"""The page on a phone and a tablet: real Chromium with touch emulation
(Playwright ``has_touch``, ``is_mobile``) against the real server and the fake
agent. No sideways scrolling at any width from 360 px; the E-STOP always on
screen and latched by a touch; the stick driven by a finger (a second finger
changes nothing, lifting stops at once); a tap on the image only proposes a
goal; a drag or a pinch on the 3D scene leaves the page where it is; the HUD's
frame rate is the camera's, even after the page stalled."""

from __future__ import annotations

import re
import time

import numpy as np
import pytest
from browser import assert_clean, eventually, offline_page
from dashboard_under_test import canvas_point, live_pages, live_stack, running_replay
from wire_helpers import wait_for

from cropnav.dashboard.bench_replay import make_log
from cropnav.robot_agent.synthetic_driver import ground_depth

pytestmark = pytest.mark.browser

PHONE = (390, 844)
TABLET = (820, 1180)
DEVICES = [pytest.param(PHONE, id="phone"), pytest.param(TABLET, id="tablet")]


class TouchScreen:
    """``browser`` whose new contexts are touch screens: ``offline_page`` makes
    its context through it, so its checks (nothing beyond 127.0.0.1, no script
    errors) hold here too."""

    def __init__(self, browser):
        self.browser = browser

    def new_context(self, **kw):
        return self.browser.new_context(has_touch=True, is_mobile=True, **kw)


class Fingers:
    """Touches through the DevTools protocol (Playwright has only tap): each
    event lists the fingers down, by id; a finger left out has lifted."""

    def __init__(self, page):
        self.page = page
        self.cdp = page.context.new_cdp_session(page)
        self.down_at: dict[int, tuple[float, float]] = {}

    def _send(self, kind: str) -> None:
        points = [
            {"x": x, "y": y, "id": i, "radiusX": 8, "radiusY": 8, "force": 1} for i, (x, y) in self.down_at.items()
        ]
        self.cdp.send("Input.dispatchTouchEvent", {"type": kind, "touchPoints": points})

    def down(self, finger: int, x: float, y: float) -> None:
        self.down_at[finger] = (x, y)
        self._send("touchStart")

    def move(self, finger: int, x: float, y: float, steps: int = 6) -> None:
        x0, y0 = self.down_at[finger]
        for i in range(1, steps + 1):
            self.down_at[finger] = (x0 + (x - x0) * i / steps, y0 + (y - y0) * i / steps)
            self._send("touchMove")
            time.sleep(0.02)

    def up(self, finger: int) -> None:
        del self.down_at[finger]
        self._send("touchMove" if self.down_at else "touchEnd")

    def drag(self, x: float, y: float, dx: float, dy: float) -> None:
        self.down(9, x, y)
        self.move(9, x + dx, y + dy)
        self.up(9)

    def pinch(self, x: float, y: float, spread: float = 100.0) -> None:
        self.down_at = {7: (x - 20, y), 8: (x + 20, y)}
        self._send("touchStart")
        for i in range(1, 9):
            d = 20 + spread * i / 8
            self.down_at = {7: (x - d, y), 8: (x + d, y)}
            self._send("touchMove")
            time.sleep(0.02)
        self.down_at = {}
        self._send("touchEnd")


@pytest.fixture(scope="module")
def stack():
    with live_stack() as stack:
        yield stack


@pytest.fixture
def touch(stack):
    """open_page(viewport): the live page in a fresh touch-screen context of that size."""
    with live_pages(stack, browser=TouchScreen(stack[3])) as open_page:
        yield stack[0], lambda viewport: open_page(viewport=viewport)


def layout(page) -> dict:
    return page.evaluate(
        """() => {
        const d = document.documentElement, e = document.getElementById('estop').getBoundingClientRect();
        // inside a box that scrolls or clips (the log table) an element may be wider: its box is checked instead
        const clipped = (el) => {
            for (let a = el.parentElement; a && a !== document.body; a = a.parentElement)
                if (getComputedStyle(a).overflowX !== 'visible') return true;
            return false;
        };
        const wide = [...document.querySelectorAll('body *')].filter((el) => {
            const r = el.getBoundingClientRect();
            return r.width > 0 && r.height > 0 && (r.right > d.clientWidth + 0.5 || r.left < -0.5) && !clipped(el);
        }).map((el) => el.id || el.tagName + '.' + el.className);
        return { scrollWidth: d.scrollWidth, clientWidth: d.clientWidth, innerWidth: innerWidth, innerHeight: innerHeight,
                 scrollY: scrollY, maxScrollY: d.scrollHeight - innerHeight, wide,
                 estop: { left: e.left, top: e.top, right: e.right, bottom: e.bottom, height: e.height } };
    }"""
    )


def settle(page) -> None:
    """Wait until the page has stopped scrolling (a drag may fling it on)."""
    last = [None]

    def still():
        y = page.evaluate("scrollY")
        same, last[0] = y == last[0], y
        assert same, y

    eventually(still, interval=0.25)


def scroll_to(page, y: float) -> None:
    page.evaluate(f"window.scrollTo(0, {y})")
    page.wait_for_function(
        f"Math.abs(scrollY - Math.min({y}, document.documentElement.scrollHeight - innerHeight)) < 2", timeout=5000
    )


def estop_on_screen(m: dict, viewport) -> None:
    e, (w, h) = m["estop"], viewport
    assert e["height"] >= 56, e
    assert 0 <= e["left"] and e["right"] <= w and 0 <= e["top"] and e["bottom"] <= h, (e, viewport, m["scrollY"])


@pytest.mark.parametrize(
    "viewport", [pytest.param((360, 740), id="phone-360"), *DEVICES, pytest.param((1024, 768), id="tablet-1024")]
)
def test_no_sideways_scrolling_and_the_estop_always_on_screen(touch, viewport):
    agent, open_page = touch
    page = open_page(viewport)
    w, h = viewport
    top = layout(page)
    # the page is as wide as the screen: a phone does not zoom it out, nothing sticks out
    assert top["innerWidth"] == w and top["scrollWidth"] <= top["clientWidth"] == w, top
    assert top["wide"] == [], top["wide"]
    estop_on_screen(top, viewport)
    # the mode buttons are on screen too (they wrap), big enough for a finger
    for b in page.locator("#modes button").all():
        box = b.bounding_box()
        assert (
            box["x"] >= 0 and box["x"] + box["width"] <= w and box["y"] + box["height"] <= h and box["height"] >= 36
        ), box
    # the camera comes first; below 1000 px it takes the width, keeping the image's shape
    cam = page.locator("#camera").bounding_box()
    assert cam["y"] < min(page.locator(s).bounding_box()["y"] for s in ("#pad", "#scene-wrap", "#plots"))
    assert cam["height"] == pytest.approx(cam["width"] * 188 / 336, abs=1.5)
    if w <= 1000:
        assert cam["width"] >= 0.9 * w, cam
    # and at the bottom of the page, and half-way, the E-STOP has not moved off
    assert top["maxScrollY"] > h / 2, "the page should be taller than the screen"
    for y in (top["maxScrollY"] // 2, top["maxScrollY"]):
        scroll_to(page, y)
        m = layout(page)
        assert m["scrollY"] > 0
        estop_on_screen(m, viewport)
        assert m["scrollWidth"] <= m["clientWidth"] == w, m
    # nothing sits under it at the very bottom: the end of the page scrolls out from under the button
    last = page.locator("#plots").bounding_box()
    assert last["y"] + last["height"] <= m["estop"]["top"], (last, m["estop"])


@pytest.mark.parametrize("viewport", DEVICES)
def test_a_touch_on_the_estop_latches_it_on_the_agent(touch, viewport):
    agent, open_page = touch
    page = open_page(viewport)
    scroll_to(page, 600)  # wherever the operator has scrolled to
    box = page.locator("#estop").bounding_box()
    page.touchscreen.tap(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    agent.wait_request("srv/estop", 1)
    assert wait_for(lambda: agent.mode == "estop", 3)
    page.wait_for_function("document.getElementById('hud-mode').textContent === 'E-STOPPED'", timeout=10000)
    page.wait_for_function("document.getElementById('estop').classList.contains('engaged')", timeout=10000)
    assert len(agent.requests("srv/estop")) == 1  # the touch and the click after it are one press
    # released from the phone as well
    page.locator("#release-estop").tap()
    agent.wait_request("srv/release", 1)
    assert wait_for(lambda: agent.mode == "idle", 3)


@pytest.mark.parametrize("viewport", DEVICES)
def test_a_finger_on_the_stick_drives_a_second_changes_nothing_and_lifting_stops(touch, viewport):
    agent, open_page = touch
    page = open_page(viewport)
    page.locator("#pad").scroll_into_view_if_needed()
    pad_top = page.evaluate("document.getElementById('pad').getBoundingClientRect().top")
    box = page.locator("#pad").bounding_box()
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    fingers = Fingers(page)
    fingers.down(1, cx, cy)
    fingers.move(1, cx, cy - 0.4 * box["height"])  # up = forward
    assert wait_for(lambda: any(t.drive.speed > 0 for t in agent.teleops()), 5), agent.teleops()
    (mode,) = [m for m in agent.requests("srv/set_mode") if m.mode == "teleop"]  # (a closed page's idle may come late)
    assert (
        mode.mode == "teleop" and mode.client.startswith("dash-") and page.evaluate("__dash.holds()")
    )  # the touch took control
    # a second finger on the stick, dragged to the right and lifted, neither steers nor stops
    fingers.down(2, cx + 0.4 * box["width"], cy)
    fingers.move(2, cx + 0.45 * box["width"], cy + 0.3 * box["height"])
    fingers.up(2)
    n = len(agent.teleops())
    assert wait_for(lambda: len(agent.teleops()) >= n + 3, 5)  # still driving at 10 Hz
    assert all(t.drive.speed > 0 and abs(t.drive.steering_angle) < 0.05 for t in agent.teleops()[n - 1 :]), (
        agent.teleops()[n - 1 :]
    )
    # dragging the stick does not scroll the page: the stick stays under the finger. (Not scrollY: a notice
    # added above it, such as the one for taking control, moves scrollY by its height through scroll anchoring.)
    assert page.evaluate("document.getElementById('pad').getBoundingClientRect().top") == pytest.approx(pad_top, abs=1)
    # lifting the driving finger stops: the zero goes in the same event, and the agent has it within its deadman
    page.evaluate("""() => { window.__lift = null;
        document.getElementById('pad').addEventListener('pointerup', () => {
            const s = __dash.teleopSent; window.__lift = s[s.length - 1]; }, { once: true }); }""")
    lifted = time.monotonic()
    fingers.up(1)
    assert wait_for(lambda: agent.teleops()[-1].drive.speed == 0.0, 3), agent.teleops()[-3:]
    assert time.monotonic() - lifted < agent.deadman_s  # (about 30 ms here under load)
    lift = page.evaluate("window.__lift")  # the last command the page had sent when the lift's event was handled
    assert (lift["speed"], lift["steering"]) == (0, 0), lift
    assert wait_for(lambda: agent.command.speed == 0.0, 1.5)  # the agent obeys: its command slews to 0 at 2 m/s^2
    # and it stays stopped: a few repeated zeros, then silence
    time.sleep(0.8)
    n = len(agent.teleops())
    assert all(t.drive.speed == 0.0 for t in agent.teleops()[-2:])
    time.sleep(0.5)
    assert len(agent.teleops()) == n


@pytest.mark.parametrize("viewport", DEVICES)
def test_a_tap_on_the_image_sets_a_goal_only_once_confirmed(touch, viewport):
    agent, open_page = touch
    page = open_page(viewport)
    confirm = page.locator("#goal-confirm")
    u, v = 120.0, 150.0
    # a drag that starts on the image scrolls the page and proposes nothing
    fingers = Fingers(page)
    x, y = canvas_point(page, u, v)
    fingers.drag(x, y, 0, -150)
    page.wait_for_function("scrollY > 50", timeout=5000)
    settle(page)
    scroll_to(page, 0)
    assert confirm.is_hidden()
    # a tap only proposes the goal: a marker and a confirm step
    page.touchscreen.tap(*canvas_point(page, u, v))
    confirm.wait_for(state="visible", timeout=10000)
    assert page.evaluate("__dash.pendingGoal") == {"u": pytest.approx(u, abs=1), "v": pytest.approx(v, abs=1)}
    time.sleep(0.5)
    assert agent.requests("srv/goal") == []
    page.locator("#goal-confirm-no").tap()
    confirm.wait_for(state="hidden", timeout=10000)
    assert page.evaluate("__dash.pendingGoal") is None
    # tapped again and confirmed, the goal is the point under the finger
    page.touchscreen.tap(*canvas_point(page, u, v))
    confirm.wait_for(state="visible", timeout=10000)
    assert agent.requests("srv/goal") == []
    page.locator("#goal-confirm-yes").tap()
    (goal,) = agent.wait_request("srv/goal")
    _, points = ground_depth(agent.camera)
    expected = agent.odom_from_base(points[int(v), int(u)])
    got = np.array([goal.point.x, goal.point.y, goal.point.z])
    assert goal.header.frame_id == "odom" and np.linalg.norm(got - expected) < 0.05, (got, expected)
    assert confirm.is_hidden()
    page.locator("#notices li.ok", has_text="goal set").first.wait_for(timeout=10000)  # the agent's reply, shown


def test_a_drag_or_a_pinch_in_the_3d_scene_does_not_move_the_page_and_zoomed_the_estop_stays(touch):
    agent, open_page = touch
    page = open_page(PHONE)
    fingers = Fingers(page)

    def centre(selector):
        page.locator(selector).scroll_into_view_if_needed()
        box = page.locator(selector).bounding_box()
        return box["x"] + box["width"] / 2, box["y"] + min(box["height"] / 2, 200)

    def view():
        return page.evaluate("[scrollY, visualViewport.scale]")

    x, y = centre("#scene-wrap")
    before = view()
    fingers.drag(x, y, 0, -200)
    fingers.drag(x, y, 0, 200)
    fingers.pinch(x, y)
    time.sleep(0.5)  # (a page that moved would have by now; the same gestures elsewhere move it at once)
    assert view() == before
    # the same drag and pinch on the collection panel scroll and zoom the page
    x, y = centre("#collection")
    before = view()
    fingers.drag(x, y, 0, -150)
    page.wait_for_function(f"scrollY > {before[0] + 50}", timeout=5000)
    fingers.pinch(x, y)
    page.wait_for_function("visualViewport.scale > 1.2", timeout=5000)
    settle(page)

    # and zoomed in, the E-STOP is still on screen, at its size, and a touch on it still stops
    def estop_in_the_zoomed_view():
        e, v = page.evaluate("""() => { const r = document.getElementById('estop').getBoundingClientRect();
            return [[r.left, r.top, r.right, r.bottom],
                    [visualViewport.offsetLeft, visualViewport.offsetTop, visualViewport.width, visualViewport.height, visualViewport.scale]]; }""")
        left, top, width, height, scale = v
        assert left - 0.5 <= e[0] and e[2] <= left + width + 0.5 and top - 0.5 <= e[1] and e[3] <= top + height + 0.5, (
            e,
            v,
        )
        assert (e[3] - e[1]) * scale >= 56, (e, v)
        return e, v

    e, (left, top, _, _, _) = eventually(estop_in_the_zoomed_view)
    page.touchscreen.tap(
        (e[0] + e[2]) / 2 - left, (e[1] + e[3]) / 2 - top
    )  # (touches are placed in the zoomed view's CSS pixels)
    agent.wait_request("srv/estop", 1)


def test_the_hud_frame_rate_is_the_cameras_even_after_the_page_stalled(touch):
    agent, open_page = touch
    page = open_page(PHONE)

    def hz() -> float | None:
        text = page.locator("#hud-fps").inner_text()  # "10.0 Hz #123"; "— Hz #4" until 0.5 s of frames came
        assert re.fullmatch(r"(\d+\.\d|—) Hz #\d+", text), text
        return None if text[0] == "—" else float(text.split()[0])

    def about_ten():
        assert 3.0 <= (hz() or 0) <= agent.rate_hz * 1.1

    eventually(about_ten)
    # the page is busy for 3 s (a slow phone, a long paint): frames queue up and then arrive together
    page.evaluate("() => { const t = performance.now(); while (performance.now() - t < 3000) {} }")
    seen = []
    for _ in range(25):  # counting arrivals per second read up to 23 Hz here
        seen.append(hz())
        time.sleep(0.12)
    rates = [r for r in seen if r is not None]
    assert rates and max(rates) <= agent.rate_hz * 1.1, seen
    assert max(rates) > 3.0, seen


def test_the_replay_page_fits_a_phone(stack, tmp_path):
    browser = stack[3]
    make_log(tmp_path / "ep.mcap", seconds=3.0, t0=1000.0)
    with running_replay(tmp_path) as (base, _):
        page = offline_page(TouchScreen(browser), viewport=PHONE)
        page.goto(base + "/?log=ep.mcap")
        page.wait_for_function("window.__replay && window.__replay.ready && window.__replay.frames >= 1", timeout=15000)
        m = layout(page)
        assert m["innerWidth"] == PHONE[0] and m["scrollWidth"] <= m["clientWidth"] == PHONE[0], m
        assert m["wide"] == [], m["wide"]
        assert page.locator("#estop").is_hidden()
        for selector in ("#camera", "#rp-timeline", "#rp-play"):
            box = page.locator(selector).bounding_box()
            assert box["x"] >= 0 and box["x"] + box["width"] <= PHONE[0], (selector, box)
        assert_clean(page)
        page.context.close()


@pytest.mark.parametrize("viewport", [pytest.param((360, 740), id="phone-360"), *DEVICES])
def test_what_the_agent_reports_never_moves_the_page(touch, viewport):
    """The texts that change with the agent (the health pill, who holds control, the
    notices) keep the layout where it is: the stick stays under the finger."""
    agent, open_page = touch
    page = open_page(viewport)
    where = "() => [document.getElementById('topbar').offsetHeight, document.getElementById('pad').offsetTop]"
    before = page.evaluate(where)
    page.evaluate("""() => {
        document.getElementById('agent-health').textContent = 'agent: camera 6.2 Hz (expected 10), plan 3.2 s old';
        document.getElementById('control-state').textContent = 'you are driving (this browser holds control)';
        for (let i = 0; i < 5; i++) __cropnav.notify('info', 'a notice that is long enough to wrap on a phone screen ' + i);
    }""")
    assert page.evaluate(where) == before
