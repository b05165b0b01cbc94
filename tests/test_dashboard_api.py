"""The dashboard's server against a fake agent over real Zenoh, without a browser:
REST validation, replies passing through, goals from pixels, control, the
WebSocket stream and its latest-only fan-out."""

from __future__ import annotations

import contextlib
import json
import math
import time

import httpx
import numpy as np
import pytest
from dashboard_under_test import BROWSER_A, reset, take
from fake_agent import FakeAgent, running_dashboard
from wire_helpers import free_endpoint, wait_for

from cropnav.dashboard.live import ClientSlot, decode_frame_header
from cropnav.dashboard.overlay import cost_colors, decode_plan, plan_arrays, plan_payload, plan_pixels
from cropnav.robot_agent.synthetic_driver import ground_depth
from cropnav.robot_agent.wire import plan_view

A = BROWSER_A
B = {"X-Client-Id": "browserB2"}


@pytest.fixture(scope="module")
def stack():
    with FakeAgent() as agent, running_dashboard(agent.endpoint) as (base, app):
        with httpx.Client(base_url=base, timeout=10) as http:
            yield agent, http, app


@pytest.fixture
def env(stack):
    agent, http, app = stack
    reset(agent, app)
    yield agent, http, app
    reset(agent, app)


def post(http, path, body=None, headers=A, raw=None):
    if raw is not None:
        return http.post(path, content=raw, headers={**headers, "Content-Type": "application/json"})
    return http.post(path, json={} if body is None else body, headers=headers)


BAD = [
    ("/api/mode", {"mode": "fly"}, "mode"),
    ("/api/mode", {"mode": "idle", "extra": 1}, "extra"),
    ("/api/goal", {"x": 1e9, "y": 0}, "x"),
    ("/api/goal", {"x": "3", "y": 0}, "must be a number"),
    ("/api/goal", {"x": 1}, "needs both x and y"),
    ("/api/goal", {"x": 1, "y": 2, "u": 3, "v": 4}, "not both"),
    ("/api/goal", {"x": 1, "y": 2, "frame": "map"}, "frame"),
    ("/api/goal", {"u": -5, "v": 100}, "outside the 336x188 image"),
    ("/api/goal", {"u": 170, "v": 3}, "no depth"),  # sky
    ("/api/goal", {}, "give x and y"),
    ("/api/teleop", {"seq": 1, "speed": 9.0, "steering": 0.0}, "speed"),
    ("/api/teleop", {"seq": -1, "speed": 0.0, "steering": 0.0}, "seq"),
    ("/api/teleop", {"seq": 1, "speed": True, "steering": 0.0}, "must be a number"),
    ("/api/recording", {"start": "yes"}, "start"),
    ("/api/reset", {"world_seed": -3}, "world_seed"),
    ("/api/reset", {"world_seed": 1.5}, "integer"),
    ("/api/recording", {"start": True, "label": "x" * 500}, "label"),
    ("/api/collection", {"start": 1}, "start"),
]


@pytest.mark.parametrize("path,body,words", BAD, ids=[f"{p}:{i}" for i, (p, _, _) in enumerate(BAD)])
def test_bad_requests_get_4xx_with_a_message_and_reach_nothing(env, path, body, words):
    agent, http, app = env
    held = take(http)
    agent.received.requests.clear()
    r = post(http, path, body, headers=held)
    assert 400 <= r.status_code < 500, r.text
    detail = r.json()["detail"]
    assert isinstance(detail, str) and words.lower() in detail.lower(), detail
    time.sleep(0.15)
    assert agent.received.requests == []
    assert [t for t in agent.teleops() if t.drive.speed != 0] == []


@pytest.mark.parametrize(
    "raw", [b'{"x": NaN, "y": 0}', b'{"x": Infinity, "y": 0}', b'{"x": 1, "y": -Infinity}', b"not json"]
)
def test_non_finite_json_numbers_are_refused(env, raw):
    agent, http, _ = env
    r = post(http, "/api/goal", raw=raw, headers=take(http))
    assert r.status_code == 422
    assert r.json()["detail"]
    time.sleep(0.1)
    assert agent.requests("srv/goal") == []


def test_typed_goals_in_odom_and_base_link(env):
    agent, http, _ = env
    H = take(http)
    r = post(http, "/api/goal", {"x": 4.0, "y": -1.5}, headers=H)
    assert r.status_code == 200, r.text
    (goal,) = agent.wait_request("srv/goal")
    assert goal.header.frame_id == "odom"
    assert (goal.point.x, goal.point.y) == pytest.approx((4.0, -1.5))
    r = post(http, "/api/goal", {"x": 2.0, "y": 0.5, "frame": "base_link"}, headers=H)
    assert r.status_code == 200, r.text
    goal = agent.wait_request("srv/goal", 2)[-1]
    expected = agent.odom_from_base(np.array([2.0, 0.5, 0.0]))
    assert goal.header.frame_id == "odom"
    assert [goal.point.x, goal.point.y, goal.point.z] == pytest.approx(expected.tolist(), abs=1e-6)


def test_a_pixel_goal_is_the_point_the_depth_image_gives(env):
    agent, http, _ = env
    u, v = 200.0, 140.0
    r = post(http, "/api/goal", {"u": u, "v": v}, headers=take(http))
    assert r.status_code == 200, r.text
    (goal,) = agent.wait_request("srv/goal")
    _, points = ground_depth(agent.camera)
    expected = agent.odom_from_base(points[int(v), int(u)])
    got = np.array([goal.point.x, goal.point.y, goal.point.z])
    assert np.linalg.norm(got - expected) < 0.02, (got, expected)
    assert r.json()["source"]["depth"] > 0


def test_agent_refusals_pass_through_as_409(env):
    agent, http, _ = env
    H = take(http)
    r = post(http, "/api/goal", {"x": 500.0, "y": 0.0}, headers=H)
    assert r.status_code == 409
    assert "limit of 50 m" in r.json()["detail"]
    agent.driver.reset_error = "the simulator is busy"
    r = post(http, "/api/reset", {"world_seed": 7}, headers=H)
    assert r.status_code == 409 and r.json()["detail"] == "reset failed: the simulator is busy"


def test_no_agent_is_503():
    endpoint = free_endpoint()
    with running_dashboard(endpoint, wait_camera=False, request_timeout=0.3) as (base, _):
        r = httpx.post(base + "/api/estop", json={}, headers=A, timeout=5)
        assert r.status_code == 503
        assert "no reply from agent" in r.json()["detail"]
        r = httpx.post(base + "/api/control/take", json={}, headers=A, timeout=5)
        assert r.status_code == 503 and "no reply from agent" in r.json()["detail"]


def test_one_browser_holds_control(env):
    agent, http, app = env
    assert post(http, "/api/teleop", {"seq": 1, "speed": 1.0, "steering": 0.0}).status_code == 409  # nobody holds
    HA = take(http)
    (mode,) = agent.wait_request("srv/set_mode")
    assert (mode.mode, mode.client) == ("teleop", app.state.wire_client)  # the agent sees the dashboard, not a browser
    r = post(http, "/api/control/take", headers=B)
    assert r.status_code == 409 and "held by another browser" in r.json()["detail"]
    r = post(http, "/api/teleop", {"seq": 2, "speed": 1.0, "steering": 0.1}, headers=B)
    assert r.status_code == 409
    r = post(http, "/api/teleop", {"seq": 3, "speed": 1.0, "steering": 0.1}, headers=HA)
    assert r.status_code == 200
    r = post(http, "/api/teleop", {"seq": 3, "speed": 1.0, "steering": 0.1}, headers=HA)
    assert r.status_code == 409 and "stale" in r.json()["detail"]
    assert wait_for(lambda: any(t.drive.speed == pytest.approx(1.0) for t in agent.teleops()))
    assert {t.client for t in agent.teleops()} == {app.state.wire_client}
    assert post(http, "/api/control/release", headers=B).status_code == 409
    assert post(http, "/api/control/release", headers=HA).status_code == 200
    assert wait_for(lambda: agent.teleops()[-1].drive.speed == 0.0)  # release sends a zero
    HB = take(http, B)
    assert post(http, "/api/teleop", {"seq": 1, "speed": 0.5, "steering": 0.0}, headers=HB).status_code == 200
    assert (
        post(
            http, "/api/teleop", {"seq": 2, "speed": 0.5, "steering": 0.0}, headers={"X-Client-Id": "bad id!"}
        ).status_code
        == 400
    )


def test_estop_keeps_control_with_its_holder_and_sends_a_zero_first(env):
    agent, http, _ = env
    H = take(http)
    assert post(http, "/api/teleop", {"seq": 10, "speed": 1.2, "steering": 0.0}, headers=H).status_code == 200
    r = post(http, "/api/estop", headers=B)  # any browser may press it
    assert r.status_code == 200 and r.json()["message"] == "e-stop latched (was teleop): release to go back to idle"
    agent.wait_request("srv/estop")
    assert agent.teleops()[-1].drive.speed == 0.0
    assert agent.mode == "estop"
    r = post(http, "/api/teleop", {"seq": 11, "speed": 1.2, "steering": 0.0}, headers=H)
    assert r.status_code == 409 and "release" in r.json()["detail"]
    r = post(http, "/api/mode", {"mode": "navigate"}, headers=H)
    assert r.status_code == 409 and "release" in r.json()["detail"]
    assert post(http, "/api/release", headers=B).status_code == 409  # only the holder releases it
    assert agent.mode == "estop"
    assert post(http, "/api/release", headers=H).status_code == 200
    assert agent.mode == "idle"


def test_collection_starts_and_stops_collect_mode(env):
    agent, http, app = env
    H = take(http)
    agent.received.requests.clear()
    r = post(http, "/api/collection", {"start": True}, headers=H)
    assert r.status_code == 200, r.text
    assert agent.mode == "collect"
    assert wait_for(lambda: agent.recording, 2)  # collect mode records its own episodes (from its next tick)
    (mode,) = agent.requests("srv/set_mode")
    assert mode.mode == "collect"
    r = post(http, "/api/recording", {"start": True}, headers=H)
    assert r.status_code == 409 and "records its own episodes" in r.json()["detail"]
    r = post(http, "/api/collection", {"start": False}, headers=H)
    assert r.status_code == 200, r.text
    assert agent.mode == "idle" and not agent.recording
    assert len(agent.episodes) >= 1
    agent.clear(record_dir=None)  # an agent started without --record-dir
    app.state.control.set(None)
    r = post(http, "/api/collection", {"start": True}, headers=take(http))
    assert (
        r.status_code == 409
        and r.json()["detail"] == "cannot collect: no record directory is configured (--record-dir)"
    )


def test_recording_start_and_stop(env):
    agent, http, _ = env
    H = take(http)
    assert post(http, "/api/recording", {"start": True, "label": "by hand"}, headers=H).status_code == 200
    assert agent.recording
    r = post(http, "/api/recording", {"start": True}, headers=H)
    assert r.status_code == 409 and "already recording" in r.json()["detail"]
    assert post(http, "/api/recording", {"start": False}, headers=H).status_code == 200
    assert not agent.recording


def test_plan_payload_is_the_plan_projected(stack):
    agent, _, app = stack
    view = plan_view(agent.last_plan)
    payload = plan_payload(view, agent.camera)
    uv, ok = agent.camera.project_base(view.positions[view.chosen])
    assert ok.all()
    assert np.allclose(np.array(plan_pixels(payload).runs()[view.chosen][0]), uv, atol=0.06)
    header = decode_plan(payload)[0]
    assert header["type"] == "plan" and header["chosen"] == view.chosen and header["K"] == view.positions.shape[0]
    arrays = plan_arrays(payload)  # the page's numbers, as it reads them
    assert arrays["total"].tolist() == pytest.approx(view.total_cost.tolist(), rel=1e-4)
    assert arrays["costs"][0].tolist() == pytest.approx(view.costs[0].tolist(), rel=1e-3, abs=1e-4)
    colors = cost_colors(view.total_cost)
    assert tuple(colors[int(np.argmin(view.total_cost))]) == (0x44, 0x01, 0x54)
    assert tuple(colors[int(np.argmax(view.total_cost))]) == (0xFD, 0xE7, 0x25)
    json.dumps(header, allow_nan=False)


def test_the_websocket_streams_frames_plan_status_and_series(stack):
    from websockets.sync.client import connect

    agent, http, _ = stack
    url = str(http.base_url).replace("http", "ws") + "/ws?client=wsclient01"
    kinds, frames = set(), []
    with connect(url, max_size=1 << 22) as ws:
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not (len(frames) >= 5 and {"plan", "status", "series", "hello"} <= kinds):
            m = ws.recv(timeout=2)
            if isinstance(m, bytes):  # a camera frame or a plan: the header's type says which
                header, payload = decode_frame_header(m)
                if header["type"] == "plan":
                    kinds.add("plan")
                    assert plan_arrays(m)["total"].shape == (header["K"],)
                    continue
                assert header["type"] == "frame" and payload[:2] == b"\xff\xd8"
                frames.append(header)
            else:
                kinds.add(json.loads(m)["type"])
        ws.send(json.dumps({"type": "view", "depth": True}))
        depth_header = None
        while time.monotonic() < deadline + 3 and depth_header is None:
            m = ws.recv(timeout=2)
            if isinstance(m, bytes) and decode_frame_header(m)[0].get("kind") == "depth":
                depth_header = decode_frame_header(m)[0]
    assert {"hello", "plan", "status", "series", "camera", "control"} <= kinds
    seqs = [f["seq"] for f in frames]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert all(f["kind"] == "color" for f in frames)
    assert depth_header is not None


def test_a_slow_client_gets_the_latest_frame_not_a_queue():
    import asyncio

    async def run():
        slot = ClientSlot("slow01")
        for i in range(50):
            slot.put("frame", b"frame%d" % i)
            slot.put("status", {"type": "status", "i": i})
            slot.put("series", {"type": "series", "i": i})
        out = slot.take()
        return slot, out

    slot, out = asyncio.run(run())
    assert out[-1] == b"frame49"
    assert [m for m in out if isinstance(m, bytes)] == [b"frame49"]
    assert [m["i"] for m in out if isinstance(m, dict) and m["type"] == "status"] == [49]
    assert len([m for m in out if isinstance(m, dict) and m["type"] == "series"]) == 50
    assert slot.dropped_frames == 49
    assert slot.take() == []


def test_the_send_loop_sends_plans_as_binary_and_counts_only_camera_frames():
    import asyncio

    from cropnav.dashboard.server import _send_loop

    class Socket:  # what the loop sends through (Starlette's WebSocket has the same two methods)
        def __init__(self):
            self.sent = []

        async def send_bytes(self, data):
            self.sent.append(data)

        async def send_text(self, text):
            self.sent.append(json.loads(text))

    async def run():
        slot, ws = ClientSlot("count01"), Socket()
        sender = asyncio.create_task(_send_loop(ws, slot))
        for i in range(3):
            slot.put("plan", b"plan%d" % i)
            slot.put("frame", b"frame%d" % i)
            slot.put("status", {"type": "status", "i": i})
            await asyncio.sleep(0.02)
        sender.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await sender
        return slot, ws.sent

    slot, sent = asyncio.run(run())
    assert [m for m in sent if isinstance(m, bytes)] == [b"plan0", b"frame0", b"plan1", b"frame1", b"plan2", b"frame2"]
    assert slot.sent_frames == 3 and slot.dropped_frames == 0


def test_other_sites_cannot_drive(env):
    agent, http, _ = env
    r = http.post("/api/estop", json={})  # no X-Client-Id: a cross-site "simple" request looks like this
    assert r.status_code == 400
    r = http.post(
        "/api/estop", content=b"{}", headers={**A, "Origin": "http://evil.example", "Content-Type": "text/plain"}
    )
    assert r.status_code == 403 and "cross-origin" in r.json()["detail"]
    r = http.get("/api/state", headers={"Host": "evil.example:8080"})  # DNS rebinding
    assert r.status_code == 400
    r = http.post("/api/estop", json={}, headers={**A, "Origin": str(http.base_url).rstrip("/")})
    assert r.status_code == 200
    assert [s for s, _ in agent.received.requests] == ["srv/estop"]


def test_state_and_cpu_endpoints(stack):
    _, http, _ = stack
    s = http.get("/api/state").json()
    assert s["camera"]["width"] == 336 and s["status"]["mode"] in ("idle", "teleop", "collect", "navigate", "estop")
    assert s["counts"]["color"] > 0 and s["counts"]["imu"] > 0
    c1 = http.get("/api/debug/cpu").json()
    time.sleep(0.3)
    c2 = http.get("/api/debug/cpu").json()
    assert c2["process_time"] >= c1["process_time"] and c2["monotonic"] > c1["monotonic"]
    assert math.isfinite(c2["process_time"])
    r = http.get("/")
    assert r.status_code == 200 and "app.js" in r.text
    assert http.get("/static/app.js").status_code == 200
