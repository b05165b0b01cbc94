"""The replay view in Debian's headless Chromium against the real replay server:
open a log, seek, the frame and overlays are what the log holds at that time;
the path actually driven is drawn; 'predict here' draws trajectories; play."""

from __future__ import annotations

import numpy as np
import pytest
from browser import assert_clean, chromium, eventually, offline_page, require_chromium
from dashboard_under_test import running_replay

from cropnav.dashboard.bench_replay import SPEED, log_camera, make_log
from cropnav.dashboard.logs import LogSession
from cropnav.robot_agent.wire import plan_view

pytestmark = pytest.mark.browser

T0 = 1000.0
SKY = np.array([90, 140, 210])
MAGENTA = np.array([255, 0, 170])


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    require_chromium()
    import torch

    from cropnav.planner.data import Normalization
    from cropnav.planner.models import build_model, save_model

    folder = tmp_path_factory.mktemp("replay")
    make_log(folder / "ep.mcap", seconds=6.0, t0=T0)
    # an untrained model predicts the label mean: 0.3 m forward and 0.04 m left per step
    torch.manual_seed(0)
    norm = Normalization(dp_mean=[0.3, 0.04, 0.0])
    model = build_model(
        "crop_lstm",
        camera=log_camera(),
        normalization=norm,
        image_width=64,
        image_height=36,
        hidden=32,
        image_embed=32,
        state_embed=16,
        action_embed=8,
        crop_channels=8,
        crop_embed=16,
    )
    model_path = tmp_path_factory.mktemp("models") / "tiny.pt"
    save_model(model_path, model)
    weights = tmp_path_factory.mktemp("weights")
    with running_replay(folder, models=[model_path], weights_dir=weights) as (base, app), chromium() as browser:
        yield base, app, browser, str(model_path), folder / "ep.mcap"


@pytest.fixture
def page(stack):
    base, app, browser = stack[:3]
    p = offline_page(browser)
    p.goto(base + "/?log=ep.mcap")
    p.wait_for_function("window.__replay && window.__replay.ready && window.__replay.frames >= 1", timeout=15000)
    yield p
    assert_clean(p)
    p.context.close()


def pixel(page, u: float, v: float) -> np.ndarray:
    return np.array(page.evaluate("([u, v]) => __dash.canvasPixel(...__dash.imageToCanvas(u, v))", [u, v])[:3])


def block_u(index: int) -> float:
    return 8 + 4 * (index % 80) + 2  # the white block's centre column in frame `index` (bench_replay.frame_rgb)


def seek(page, t: float) -> dict:
    assert page.evaluate(f"__replay.seek({t})") is True
    return page.evaluate("__replay.extras")


def test_the_log_list_and_the_open_log(page):
    rows = page.locator("#rp-logs tbody tr")
    assert rows.count() == 1
    text = rows.first.inner_text()
    assert "ep.mcap" in text and "navigate" in text and "7" in text and "arrived" in text
    assert "ep.mcap" in page.locator("#replay-title").inner_text()
    assert page.locator("#controls").is_hidden() and page.locator("#estop").is_hidden()


@pytest.mark.parametrize("t, index", [(T0 + 2.25, 22), (T0 + 4.05, 40), (T0 + 0.5, 5)])
def test_seek_shows_the_frame_the_log_holds_at_that_time(page, stack, t, index):
    x = seek(page, t)
    assert x["index"] == index
    # the white block of frame `index` is where the frame says, and not where frame 0 has it
    assert pixel(page, block_u(index), 40).min() > 200, pixel(page, block_u(index), 40)
    assert np.abs(pixel(page, block_u(0 if index else 40), 40) - SKY).max() < 40
    # the plan overlay is the logged plan at that time (2 Hz, first at 0.25 s) ...
    plan = page.evaluate("__dash.plan")
    assert plan["index"] == int((t - T0 - 0.25) // 0.5) and plan["K"] == 8
    # ... drawn where that plan's chosen trajectory projects (magenta); the plans
    # swing left and right, so this differs from one seek to the next
    log = LogSession(stack[4], background=False)
    view = plan_view(log.state_at(t)["plan"][2])
    assert view.chosen == plan["chosen"]
    # seen from where the car is at t (odometry), not where it was at the plan's time
    (R_p, p_p, _), (R_t, p_t, _) = log.pose_at(view.stamp), log.pose_at(t)
    at_t = (view.positions[view.chosen] @ R_p.T + p_p - p_t) @ R_t
    assert np.linalg.norm(p_t - p_p) > 0.01 or t - view.stamp < 0.05  # the car moved since the plan
    uv, ok = log_camera().project_base(at_t)
    off_path = [
        i
        for i in range(len(uv))
        if ok[i] and abs(view.positions[view.chosen][i, 1]) > 0.12 and 5 < uv[i, 0] < 330 and 100 < uv[i, 1] < 182
    ]
    assert off_path, "the chosen arc should leave the straight driven path"

    def chosen_is_magenta():
        for i in off_path[:3]:
            got = pixel(page, *uv[i])
            assert np.abs(got - MAGENTA).max() < 45, (t, i, uv[i], got)

    eventually(chosen_is_magenta)
    assert page.evaluate("document.getElementById('hud-mode').textContent") == "navigate"
    assert abs(page.evaluate("__dash.header.speed") - SPEED) < 1e-6


def test_the_actual_future_path_is_drawn(page):
    x = seek(page, T0 + 1.0)
    runs = x["future"]["runs"]
    assert runs
    cam = log_camera()
    # the driven path is straight ahead (odometry): project its points 1.5 m and 2.5 m ahead
    cyan = np.array([0, 255, 255])

    def path_is_cyan():
        for d in (1.5, 2.5):
            uv, ok = cam.project_base(np.array([[d, 0.0, 0.0]]))
            assert ok[0]
            got = pixel(page, *uv[0])
            assert np.abs(got - cyan).max() < 60, (d, uv[0], got)

    eventually(path_is_cyan)
    # turned off, the cyan line is gone
    page.locator("#rp-truth").uncheck()
    uv, _ = cam.project_base(np.array([[2.0, 0.0, 0.0]]))

    def path_is_gone():
        assert np.abs(pixel(page, *uv[0]) - cyan).max() > 80

    eventually(path_is_gone)
    page.locator("#rp-truth").check()
    info = page.locator("#rp-truth-info").inner_text()
    assert "actual path" in info and "chosen plan vs driven" in info


def test_predict_here_draws_trajectories_and_their_error(page, stack):
    model_path = stack[3]
    seek(page, T0 + 1.0)
    page.locator("#rp-truth").uncheck()
    page.select_option("#rp-model", model_path)
    page.fill("#rp-k", "6")
    page.fill("#rp-commands", "1.0 0.0; 1.0 0.1")
    page.click("#rp-predict")
    page.wait_for_function("__replay.prediction !== null", timeout=20000)
    p = page.evaluate("__replay.prediction")
    assert p["K"] == 8 and p["sources"][:2] == ["logged", "typed"]
    assert all(p["polylines"][k] for k in range(p["K"]))
    assert "mean error" in page.locator("#rp-predict-info").inner_text()
    # the best trajectory is drawn thick in its error colour (all equal here: green)
    run = p["polylines"][p["best"]][0]
    u, v = run[len(run) // 2]

    def best_is_green():
        got = pixel(page, u, v)
        assert np.abs(got - np.array([60, 220, 60])).max() < 50, (u, v, got)

    eventually(best_is_green)
    # its error is against the driven path: 0.04 m per step to the left of straight ahead
    assert 0.05 < p["ade"][p["best"]] < 0.4
    page.locator("#rp-truth").check()


def test_step_and_play(page):
    seek(page, T0 + 1.0)
    page.click("#rp-next")
    page.wait_for_function("__replay.extras.index === 11", timeout=10000)
    page.keyboard.press("ArrowLeft")
    page.wait_for_function("__replay.extras.index === 10", timeout=10000)
    page.select_option("#rp-speed", "max")
    n0 = page.evaluate("__replay.frames")
    page.click("#rp-play")
    page.wait_for_function("__replay.extras.index >= 40", timeout=15000)
    page.keyboard.press("Space")  # pause (the focused play button must not toggle it back)
    page.wait_for_timeout(200)
    assert page.evaluate("__replay.playing") is False
    assert page.evaluate("__replay.frames") - n0 >= 25  # every frame was shown, one by one
    i = page.evaluate("__replay.extras.index")
    page.wait_for_timeout(300)
    assert page.evaluate("__replay.extras.index") == i
    # the timeline moved with it
    assert abs(float(page.locator("#rp-timeline").input_value()) - page.evaluate("__replay.t")) < 0.01
