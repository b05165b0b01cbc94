"""The overlay's one projection (dashboard/overlay.py) and the one frame header
(dashboard/frames.py): what the page is sent is the camera model's projection,
live and replayed frames carry the plan re-projected from the car's pose, an
exported clip draws exactly the points a frame header carries, and the page
draws exactly the points it is sent."""

from __future__ import annotations

import json

import numpy as np
import pytest
from wire_helpers import free_endpoint

from cropnav.dashboard import overlay as overlay_mod
from cropnav.dashboard import replay_clips
from cropnav.dashboard.bench_replay import SPEED, log_camera, make_log
from cropnav.dashboard.frames import attached_plan, decode_frame_header, encode_frame, frame_header
from cropnav.dashboard.logs import LogSession
from cropnav.dashboard.overlay import (
    CHOSEN_RGB,
    PIXEL_LIMIT,
    Pixels,
    decode_plan,
    frame_overlay,
    motion_between,
    plan_arrays,
    plan_payload,
    plan_pixels,
    project_polyline,
    project_trajectories,
)
from cropnav.dashboard.replay_view import Replay
from cropnav.robot_agent.driver import CameraFrame, VioPose
from cropnav.robot_agent.sim.car import CarParams, camera_model
from cropnav.robot_agent.wire import (
    camera_info_message,
    color_message,
    depth_message,
    odom_message,
    plan_message,
    plan_view,
    tf_static_message,
)

T0 = 1000.0


def _arcs(K: int, H: int = 10, *, seed: int = 0, spread: float = 0.5) -> np.ndarray:
    """K bicycle-like paths ahead of the car, (K, H, 3) in base_link."""
    rng = np.random.default_rng(seed)
    v = rng.uniform(0.5, 1.5, K)
    steer = rng.uniform(-spread, spread, (K, H))
    pos = np.zeros((K, H, 3))
    x, y, yaw = np.zeros(K), np.zeros(K), np.zeros(K)
    for h in range(H):
        yaw = yaw + v * np.tan(steer[:, h]) / 0.5 * 0.3
        x, y = x + v * np.cos(yaw) * 0.3, y + v * np.sin(yaw) * 0.3
        pos[:, h, 0], pos[:, h, 1] = x, y
    return pos


def _plan_msg(t: float, positions: np.ndarray, *, chosen: int = 0):
    K, H = positions.shape[:2]
    costs = np.stack([np.linspace(0, 3, K), np.linspace(1, 0, K)], axis=1)
    return plan_message(
        t=t,
        model="test",
        dt=0.3,
        positions=positions,
        orientations=np.zeros((K, H, 3)),
        bumpiness=np.full((K, H), 0.2),
        commands=np.ones((K, H, 2)),
        cost_names=["a", "b"],
        costs=costs,
        chosen=chosen,
        goal=(8.0, 1.0, 0.0),
        latency=0.05,
    )


# --- the projection ----------------------------------------------------------------------


def test_the_pixels_are_the_camera_models_projection_to_a_tenth_of_a_pixel():
    cam = camera_model(CarParams())
    pos = _arcs(64) + [1.0, 0.0, 0.0]  # all in front of the camera
    px = project_trajectories(cam, pos)
    uv, ok = cam.project_base(pos.reshape(-1, 3))
    assert ok.all() and px.drawn.all() and px.counts.shape == (64, 10, 2)
    np.testing.assert_array_equal(px.uv.reshape(-1, 2), np.round(uv * 10) / 10)
    # every trajectory in front of the camera is one run of all its points
    runs = px.runs()
    assert all(len(r) == 1 and len(r[0]) == 10 for r in runs)
    assert runs[5][0] == px.uv[5].tolist()


def test_points_behind_the_camera_split_a_trajectory_into_runs():
    cam = camera_model(CarParams())
    x = np.array([2.0, 1.0, -1.0, -2.0, 1.5, 3.0, np.nan, 4.0])  # behind at 2, 3; not finite at 6
    pts = np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1)
    px = project_trajectories(cam, pts)
    assert px.drawn[0].tolist() == [True, True, False, False, True, True, False, True]
    runs = project_polyline(cam, pts)
    assert [len(r) for r in runs] == [2, 2, 1]
    uv, _ = cam.project_base(pts[[0, 1, 4, 5, 7]])
    np.testing.assert_allclose(np.array([p for r in runs for p in r]), uv, atol=0.05)
    assert project_polyline(cam, np.zeros((0, 3))) == []


def test_far_points_clamp_at_the_packed_limit():
    cam = camera_model(CarParams())
    # just in front of the camera and far to the side: thousands of pixels out
    p_cam = np.array([[5.0, 0.0, 0.001, 1.0], [-5.0, 0.0, 0.001, 1.0]])
    pts = (p_cam @ cam.T_base_camera.T)[:, :3]
    (run,) = project_polyline(cam, pts)
    assert run[0][0] == PIXEL_LIMIT and run[1][0] == -PIXEL_LIMIT


def test_packing_is_lossless():
    cam = camera_model(CarParams())
    pos = _arcs(32) + [1.0, 0.0, 0.0]
    pos[3, :4, 0] = -1.0  # behind the camera
    px = project_trajectories(cam, pos, motion=None)
    packed = px.packed()
    assert packed["k"] == 32 and packed["n"] == 10 and isinstance(packed["px"], str)
    back = Pixels.from_packed(json.loads(json.dumps(packed)))
    np.testing.assert_array_equal(back.counts, px.counts)
    assert back.runs() == px.runs() and len(back.runs()[3]) == 1 and len(back.runs()[3][0]) == 6
    # any counts: far off the image, not drawn here and there, whole trajectories not drawn
    rng = np.random.default_rng(3)
    counts = rng.integers(-32767, 32768, (60, 7, 2)).astype(np.int16)
    counts[rng.random((60, 7)) < 0.3] = -32768
    counts[10] = -32768
    np.testing.assert_array_equal(Pixels.from_packed(Pixels(counts).packed()).counts, counts)


def test_motion_reprojects_from_the_later_pose():
    cam = camera_model(CarParams())
    pos = _arcs(16)
    # the car drove 0.8 m straight on and turned 0.1 rad left
    yaw = 0.1
    R_f = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    M = motion_between((np.eye(3), np.zeros(3)), (R_f, np.array([0.8, 0.0, 0.0])))
    moved = project_trajectories(cam, pos, motion=M)
    later = (pos - [0.8, 0.0, 0.0]) @ R_f  # each point in the later base_link: R_f^T (p - t)
    np.testing.assert_array_equal(moved.counts, project_trajectories(cam, later).counts)
    assert (
        motion_between((np.eye(3), np.zeros(3)), (np.eye(3), np.array([1e-4, 0, 0]))) is None
    )  # not moved: nothing to do


# --- the frame header ----------------------------------------------------------------------


def test_one_builder_makes_every_frame_header():
    M = np.eye(4)
    M[0, 3] = -0.5
    h = frame_header(
        kind="color",
        seq=7,
        stamp=12.5,
        image_format="jpeg",
        speed=1.23456,
        goal_px=[1.0, 2.0],
        motion=M,
        overlay={"plan": 12.0, "k": 0, "n": 0, "px": ""},
    )
    assert (
        h["type"] == "frame" and h["kind"] == "color" and h["seq"] == 7 and h["stamp"] == 12.5 and h["format"] == "jpeg"
    )
    assert h["speed"] == 1.235 and h["goal_px"] == [1.0, 2.0] and h["overlay"]["plan"] == 12.0
    assert h["motion"] == [1.0, 0.0, 0.0, -0.5, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0]
    assert "depth_max" not in h and "replay" not in h
    d = frame_header(
        kind="depth",
        seq=8,
        stamp=float("nan"),
        image_format="jpeg",
        speed=0.0,
        goal_px=None,
        motion=None,
        overlay=None,
        depth_max=12.0,
        replay={"t": float("inf"), "plan": {"total": [1.0, float("nan")]}},
    )
    assert d["stamp"] is None and d["motion"] is None and d["depth_max"] == 12.0
    assert d["replay"] == {"t": None, "plan": {"total": [1.0, None]}}  # JSON has no NaN: null
    header, jpeg = decode_frame_header(encode_frame(d, b"\xff\xd8jpeg"))
    assert header == d and jpeg == b"\xff\xd8jpeg"


def test_live_frames_carry_the_plan_reprojected_from_the_cars_pose():
    from cropnav.dashboard.live import LiveState

    cam = log_camera()
    live = LiveState(connect=free_endpoint())
    try:
        live._on_info(camera_info_message(cam, 10.0))
        live._on_tf(tf_static_message(cam, 10.0))
        pos = _arcs(8, spread=0.2)

        def odom(t: float, x: float):
            live._on_odom(
                odom_message(
                    VioPose(
                        stamp=t,
                        position=np.array([x, 0.0, 0.0]),
                        orientation=np.array([0.0, 0.0, 0.0, 1.0]),
                        linear_velocity=np.array([1.0, 0.0, 0.0]),
                        angular_velocity=np.zeros(3),
                    )
                )
            )

        def reading(t: float) -> CameraFrame:
            return CameraFrame(
                stamp=t,
                rgb=np.zeros((cam.height, cam.width, 3), np.uint8),
                depth=np.full((cam.height, cam.width), 3.0, np.float32),
            )

        def frame(t: float) -> dict:
            live._on_color(color_message(reading(t), frame_id=cam.frame_id))
            return live.frame_header

        odom(10.0, 0.0)
        live._on_plan(_plan_msg(10.0, pos, chosen=3))
        assert frame(10.0)["overlay"] is None and frame(10.0)["motion"] is None  # not moved: the plan's own pixels hold
        odom(10.3, 0.6)
        h = frame(10.3)
        assert h["kind"] == "color" and h["overlay"]["plan"] == decode_plan(live.plan_message)[0]["stamp"] == 10.0
        view = live.plan
        expected = project_trajectories(cam, view.positions - [0.6, 0.0, 0.0])
        np.testing.assert_array_equal(Pixels.from_packed(h["overlay"]).counts, expected.counts)
        np.testing.assert_array_equal(
            plan_pixels(live.plan_message).counts, project_trajectories(cam, view.positions).counts
        )
        assert set(h) == {"type", "kind", "seq", "stamp", "recv", "format", "speed", "goal_px", "motion", "overlay"}
        # the depth view's header comes from the same builder, with the same overlay
        live._on_depth(depth_message(reading(10.3), frame_id=cam.frame_id))
        d, jpeg = decode_frame_header(live.depth_view_frame())
        assert d["kind"] == "depth" and d["depth_max"] > 0 and jpeg[:2] == b"\xff\xd8"
        assert d["overlay"] == h["overlay"] and set(d) == set(h) | {"depth_max"}
    finally:
        live.close()


# --- replay and clips ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def replay(tmp_path_factory):
    path = tmp_path_factory.mktemp("overlay") / "ep.mcap"
    make_log(path, seconds=3.0, t0=T0)
    return Replay(LogSession(path, background=False), "ep.mcap")


def test_a_replayed_frame_carries_the_plan_reprojected_and_the_clip_draws_those_points(replay, monkeypatch):
    t = T0 + 1.1  # 0.35 s after the plan logged at T0 + 0.75: the car drove on 0.35 m
    data = replay.frame(t, seq=3)
    header, jpeg = decode_frame_header(data)
    assert jpeg[:2] == b"\xff\xd8" and jpeg[-2:] == b"\xff\xd9" and header["seq"] == 3 and "replay" in header
    live_keys = {"type", "kind", "seq", "stamp", "recv", "format", "speed", "goal_px", "motion", "overlay"}
    # the live header plus the replay's fields, and the plan message after the JPEG (the page has none yet)
    assert set(header) == live_keys | {"replay", "plan_bytes"}
    plan_bytes = attached_plan(data)
    assert len(plan_bytes) == header["plan_bytes"] and data.endswith(plan_bytes)
    plan = decode_plan(plan_bytes)[0]
    assert plan["index"] == header["replay"]["plan_index"]
    # a plan the page has is not sent again
    again = replay.frame(t, seq=4, have_plan=plan["index"])
    assert attached_plan(again) is None and "plan_bytes" not in decode_frame_header(again)[0]
    sent = Pixels.from_packed(header["overlay"])
    assert header["overlay"]["plan"] == plan["stamp"] == pytest.approx(T0 + 0.75)
    view = plan_view(replay.session.decode("plan", plan["index"]))
    # the car drove straight on between the odometry samples nearest the plan and the frame
    shift = replay.session.pose_at(t)[1][0] - replay.session.pose_at(plan["stamp"])[1][0]
    assert shift == pytest.approx(SPEED * (t - plan["stamp"]), abs=0.02)
    expected = project_trajectories(log_camera(), view.positions - [shift, 0.0, 0.0])
    assert np.abs(sent.counts.astype(int) - expected.counts).max() <= 1
    assert not np.array_equal(sent.counts, plan_pixels(plan_bytes).counts)  # it did move on the image

    drawn = []
    real = overlay_mod.draw_plan
    monkeypatch.setattr(
        "cropnav.dashboard.replay_clips.draw_plan",
        lambda img, px, colors, chosen, *, scale: (
            drawn.append((px, chosen)),
            real(img, px, colors, chosen, scale=scale),
        ),
    )
    img = replay_clips.render(replay, t, scale=2, future=False)
    ((px, chosen),) = drawn
    assert px.runs() == sent.runs() and chosen == plan["chosen"]
    # and it drew them: magenta where the chosen trajectory's middle point is
    u, v = sent.runs()[chosen][0][5]
    patch = img[int(v * 2) - 1 : int(v * 2) + 2, int(u * 2) - 1 : int(u * 2) + 2].reshape(-1, 3)
    assert (np.abs(patch.astype(int) - CHOSEN_RGB[::-1]).max(axis=1) < 40).any(), patch


def test_a_k1024_frame_header_stays_bounded():
    """With K = 1024 the plan message was ~381 kB (pixels as JSON lists and the
    positions the page re-projected) and a frame header ~230 B; then the plan
    message was ~115 kB and a frame taken after the car moved ~55 kB (int16
    pixels); then, pixels as varint steps and the numbers as base64 arrays,
    ~65 kB and ~40 kB for these paths (one that did not move stays ~250 B);
    now the plan is one binary message, ~45 kB (59 kB as base64 JSON)."""
    cam = camera_model(CarParams())
    view = plan_view(_plan_msg(12.0, _arcs(1024, spread=0.5)))
    M = np.eye(4)
    M[0, 3] = -0.3
    h = frame_header(
        kind="color",
        seq=12345,
        stamp=1712345678.123456,
        image_format="rgb8; jpeg compressed bgr8",
        speed=1.234,
        goal_px=[123.4, 56.7],
        motion=M,
        overlay=frame_overlay(view, cam, M),
    )
    size = len(json.dumps(h, separators=(",", ":")))
    assert size < 42_000, size  # the packed pixels in base64, and little else
    plan = len(plan_payload(view, cam))
    assert plan < 52_000, plan


# --- the page draws what it is sent ------------------------------------------------------------


@pytest.mark.browser
def test_the_replay_page_draws_exactly_the_points_the_frame_header_carries(tmp_path):
    import threading

    import uvicorn
    from browser import chromium, offline_page, require_chromium
    from fake_agent import free_port
    from wire_helpers import wait_for

    from cropnav.dashboard.replay import create_replay_app

    require_chromium()
    make_log(tmp_path / "ep.mcap", seconds=3.0, t0=T0)
    port = free_port()
    server = uvicorn.Server(
        uvicorn.Config(create_replay_app(tmp_path), host="127.0.0.1", port=port, log_level="warning")
    )
    thread = threading.Thread(target=server.run, name="replay-under-test", daemon=True)
    thread.start()
    try:
        assert wait_for(lambda: server.started, 20), "the replay server did not start"
        with chromium() as browser:
            page = offline_page(browser)
            page.goto(f"http://127.0.0.1:{port}/?log=ep.mcap")
            page.wait_for_function(
                "window.__replay && window.__replay.ready && window.__replay.frames >= 1", timeout=15000
            )
            replay = Replay(LogSession(tmp_path / "ep.mcap", background=False), "ep.mcap")
            for t in (T0 + 1.1, T0 + 2.4):  # between plans, the car driving on
                assert page.evaluate("t => window.__replay.seek(t)", t)
                data = replay.frame(t, seq=1)
                header = decode_frame_header(data)[0]
                drawn = page.evaluate("__dash.drawn")
                assert drawn["seq"] == page.evaluate("__dash.header.seq") and drawn["plan"] == header["overlay"]["plan"]
                assert drawn["polylines"] == Pixels.from_packed(header["overlay"]).runs()
                # the plan came after the JPEG as the live binary message, and the page read it as the server does
                plan = page.evaluate("({...__dash.plan, polylines: null})")
                assert plan["index"] == header["replay"]["plan_index"] and plan["planPolylines"] == (
                    plan_pixels(attached_plan(data)).runs()
                )
                for name, want in plan_arrays(attached_plan(data)).items():
                    np.testing.assert_array_equal(np.array(plan[name], dtype=np.float64), want, err_msg=name)
            assert page.outside == [] and not page.console_errors, (page.outside, page.console_errors)
            page.context.close()
    finally:
        server.should_exit = True
        thread.join(15)
