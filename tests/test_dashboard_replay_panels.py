"""Issue 17 items 4 and 5 in the replay, in Debian's headless Chromium: the page
lands on the log list; opening a second log resets every view; predict and
clip exports show progress and can be cancelled; the inspector and the log
panel work on the log's own topics and statuses."""

from __future__ import annotations

import httpx
import pytest
from browser import assert_clean, chromium, offline_page, require_chromium
from dashboard_under_test import running_replay

from cropnav.dashboard.bench_replay import make_log
from cropnav.robot_agent.wire import TOPICS, agent_status_message

pytestmark = pytest.mark.browser
T0 = 1000.0


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    require_chromium()
    folder = tmp_path_factory.mktemp("replay-panels")
    make_log(folder / "a.mcap", seconds=6.0, t0=T0)
    # b: ends arrived (navigate -> idle, the goal gone) then e-stopped
    rec = make_log(folder / "b.mcap", seconds=4.0, t0=T0 + 100, close=False)
    for dt, mode, goal in ((4.1, "idle", None), (4.6, "estop", None)):
        t = T0 + 100 + dt
        msg = agent_status_message(t=t, robot="raicart", mode=mode, speed=0.0, position=(4.0, 0.0, 0.0), goal=goal)
        rec.write(TOPICS.STATUS, msg, log_time=t)
    rec.close(ended_by="arrived")
    weights = tmp_path_factory.mktemp("weights")
    with running_replay(folder, weights_dir=weights) as (base, app), chromium() as browser:
        yield base, app, browser


@pytest.fixture
def page(stack):
    base, app, browser = stack
    p = offline_page(browser)
    p.goto(base + "/")
    p.wait_for_function("window.__replay && window.__replay.ready", timeout=15000)
    yield p
    assert_clean(p)
    p.context.close()


def test_the_replay_lands_on_the_log_list(page):
    assert page.evaluate("document.body.classList.contains('no-log')")
    rows = page.locator("#rp-logs tbody tr")
    rows.first.wait_for(timeout=5000)
    assert rows.count() == 2
    box = page.locator("#rp-library").bounding_box()
    assert box["y"] < 120 and box["height"] > 60  # at the top, not below the fold
    for hidden in ("#live", "#no-frame", "#replay", "#plots", "#inspector"):
        assert page.locator(hidden).is_hidden(), hidden
    rows.nth(0).click()
    page.wait_for_function("__replay.log && __replay.frames >= 1", timeout=15000)
    assert not page.evaluate("document.body.classList.contains('no-log')")
    assert page.locator("#live").is_visible() and page.locator("#rp-library").is_visible()


def test_opening_another_log_resets_every_view(page):
    assert page.evaluate("__replay.open('a.mcap')")
    page.wait_for_function("__replay.series !== null", timeout=20000)
    page.evaluate("__replay.seek(1003.0)")
    page.evaluate(
        "__replay.prediction = {t_frame: __replay.extras.t_frame, K: 0, ade: [], best: -1, sources: [], polylines: []}"
    )
    page.evaluate("__dash.pinned = 1")
    plan_a = page.evaluate("__dash.plan.stamp")
    zacc_a = page.evaluate("__dash.series.zacc.length")
    assert zacc_a > 0 and plan_a > T0
    page.evaluate(
        "__inspector.refresh().then(() => __inspector.select(__inspector.rows.find((r) => r.name.endsWith('imu')).name))"
    )
    page.wait_for_function("document.querySelector('#msg-tree .num')", timeout=10000)
    assert page.evaluate("__replay.open('b.mcap')")
    # nothing of a: its plan, plots, prediction, pin, inspector and log are gone
    assert page.evaluate("__replay.prediction") is None and page.evaluate("__dash.pinned") == -1
    assert page.evaluate("__dash.plan === null || __dash.plan.stamp > 1100")
    assert page.evaluate("__dash.series.zacc.every((p) => p[0] > 1099)")
    assert page.evaluate("__inspector.selected") is None
    assert "b.mcap" in page.locator("#replay-title").inner_text()
    # b's own log panel: the arrival and the e-stop read from its statuses
    page.locator("#log-list li.kind-arrived").first.wait_for(timeout=10000)
    page.locator("#log-list li.kind-estop").first.wait_for(timeout=10000)
    page.locator("#log-list li.kind-estop").first.click()  # seeks there
    page.wait_for_function("Math.abs(__replay.t - 1104.6) < 0.2", timeout=10000)
    assert page.evaluate("__dash.status.mode") == "estop"


def test_the_inspector_works_on_the_logs_topics(page, stack):
    base = stack[0]
    assert page.evaluate("__replay.open('a.mcap')")
    page.evaluate("__replay.seek(1002.5)")
    page.locator("#inspector").scroll_into_view_if_needed()
    page.wait_for_function("document.querySelectorAll('#topics tbody tr').length >= 8", timeout=10000)
    row = page.locator("#topics tbody tr", has_text="imu").first.inner_text()
    assert "100.0 Hz" in row, row  # the log's IMU rate at that time
    page.locator("#topics tbody tr", has_text="imu").first.click()
    z = page.locator("#msg-tree .num[data-path='linear_acceleration.z']")
    z.wait_for(timeout=10000)
    z.click()
    page.wait_for_function("[...__inspector.fields.values()].some((f) => f.points.length > 100)", timeout=10000)
    # the same as the server's field, over the whole log; a message at t is small
    client = page.evaluate("__dash.client")
    with httpx.Client(base_url=base, timeout=10) as http:
        topic = page.evaluate("__inspector.rows.find((r) => r.name.endsWith('imu')).name")
        r = http.get("/api/replay/field", params={"topic": topic, "path": "linear_acceleration.z", "client": client})
        assert r.status_code == 200 and len(r.json()["points"]) == 600  # 6 s at 100 Hz
        color = page.evaluate("__inspector.rows.find((r) => r.name.endsWith('compressed')).name")
        m = http.get("/api/replay/message", params={"topic": color, "t": 1002.5, "client": client})
        assert m.status_code == 200 and len(m.content) < 2000
        bad = http.get("/api/replay/field", params={"topic": topic, "path": "header.frame_id", "client": client})
        assert bad.status_code == 422


def test_predict_and_clip_show_progress_and_can_be_cancelled(page, stack):
    app = stack[1]
    assert page.evaluate("__replay.open('a.mcap')")
    # a clip of the whole log, slowed so that its progress can be seen and cancelled
    from cropnav.dashboard import replay_clips

    original = replay_clips.render

    def slow(*a, **kw):
        import time

        time.sleep(0.05)
        return original(*a, **kw)

    replay_clips.render = slow
    try:
        page.evaluate("document.getElementById('rp-export').open = true")
        page.fill("#rp-clip-start", "0")
        page.fill("#rp-clip-end", "5.5")
        page.click("#rp-clip")
        page.wait_for_function(
            "!document.getElementById('rp-clip-progress').hidden && document.getElementById('rp-clip-progress').value > 2",
            timeout=15000,
        )
        assert "frame" in page.locator("#rp-clip-info").inner_text()
        page.click("#rp-clip-cancel")
        page.wait_for_function(
            "document.getElementById('rp-clip-info').textContent === 'clip export cancelled'", timeout=10000
        )
        assert page.locator("#rp-clip-progress").is_hidden()
    finally:
        replay_clips.render = original
    # predict here, with a model that takes 3 s to load: progress, then Cancel drops it
    store = app.state.models

    def slow_load(model_id):
        import time

        time.sleep(3)
        raise LookupError("too slow")

    store.load = slow_load
    try:
        page.evaluate("document.getElementById('rp-model').innerHTML = '<option value=\"slow\">slow</option>'")
        page.click("#rp-predict")
        page.wait_for_function(
            "!document.getElementById('rp-predict-progress').hidden"
            " && /predicting… [0-9.]+ s/.test(document.getElementById('rp-predict-info').textContent)",
            timeout=5000,
        )
        page.click("#rp-predict-cancel")
        page.wait_for_function(
            "document.getElementById('rp-predict-info').textContent === 'prediction cancelled'", timeout=5000
        )
        assert page.locator("#rp-predict-progress").is_hidden() and page.evaluate("__replay.prediction") is None
        assert not page.locator("#rp-predict").is_disabled()
    finally:
        del store.load
