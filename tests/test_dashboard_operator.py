"""Issue 17 items 3 and 4 without a browser: the health verdict, rates that cannot
exceed the sensor's, the agent's events, goal headings, the waypoint queue and
the inspector's topics, messages and field plots, against the real agent."""

from __future__ import annotations

import json
import math
import time

import httpx
import numpy as np
import pytest
from dashboard_under_test import reset, take
from fake_agent import FakeAgent, running_dashboard
from wire_helpers import wait_for

from cropnav.dashboard.events import StatusEvents, events_of
from cropnav.dashboard.live import health_of
from cropnav.dashboard.topics import TopicMonitor, cdr_stamp, field_value, message_tree, numeric_paths, stamp_rate
from cropnav.dashboard.waypoints import Waypoint, WaypointQueue
from cropnav.robot_agent.driver import CameraFrame, ImuSample, VioPose
from cropnav.robot_agent.synthetic_driver import ground_depth
from cropnav.robot_agent.wire import (
    TOPICS,
    Reply,
    agent_status_message,
    reading_messages,
    serialize,
    teleop_message,
)

A = {"X-Client-Id": "operator1"}


# --- pure parts -------------------------------------------------------------------------


def _readings(camera, t: float):
    rgb = np.zeros((camera.height, camera.width, 3), np.uint8)
    depth = np.full((camera.height, camera.width), 3.0, np.float32)
    return [
        CameraFrame(stamp=t, rgb=rgb, depth=depth),
        ImuSample(stamp=t, linear_acceleration=np.array([0.0, 0.0, 9.81]), angular_velocity=np.zeros(3)),
        VioPose(
            stamp=t,
            position=np.array([1.0, 2.0, 0.0]),
            orientation=np.array([0.0, 0.0, 0.0, 1.0]),
            linear_velocity=np.zeros(3),
            angular_velocity=np.zeros(3),
        ),
    ]


def test_the_header_stamp_is_read_from_the_bytes_of_every_topic():
    from cropnav.robot_agent.synthetic_driver import SyntheticDriver

    cam = SyntheticDriver(start_pose=(0.0, 0.0, 0.0)).camera
    t = 1234.5678
    messages = reading_messages(_readings(cam, t), cam)
    messages.append((TOPICS.STATUS, agent_status_message(t=t, robot="r", mode="idle", speed=0.0)))
    messages.append((TOPICS.CMD_TELEOP, teleop_message(seq=1, client="c", speed=0.0, steering=0.0, t=t)))
    assert {topic for topic, _ in messages} >= {TOPICS.COLOR, TOPICS.DEPTH, TOPICS.TF_STATIC, TOPICS.IMU, TOPICS.ODOM}
    for topic, message in messages:
        assert cdr_stamp(serialize(message, topic.typename), topic.typename) == pytest.approx(t, abs=1e-6), topic


def test_a_burst_of_late_messages_reads_at_the_rate_they_were_stamped():
    """A 10 Hz camera whose frames reach the dashboard together after a 3 s stall
    reads 10 Hz (counting arrivals per second read 22-33 Hz)."""
    from cropnav.robot_agent.synthetic_driver import SyntheticDriver

    cam = SyntheticDriver(start_pose=(0.0, 0.0, 0.0)).camera
    callbacks = {}
    mon = TopicMonitor(lambda topic, cb: callbacks.setdefault(topic.name, cb), topics=[TOPICS.COLOR])
    now = time.time()
    for i in range(31):  # 3 s of frames, all received within 20 ms
        (_, color), *_ = reading_messages([_readings(cam, 100.0 + 0.1 * i)[0]], cam)
        callbacks[TOPICS.COLOR.name](serialize(color, TOPICS.COLOR.typename), now + 0.02 * i / 30)
    assert mon.rate(TOPICS.COLOR.name, now=now + 0.05) == pytest.approx(10.0, abs=0.01)
    (row,) = mon.table(now=now + 0.05)
    assert (
        row["hz"] == pytest.approx(10.0, abs=0.01) and row["count"] == 31 and row["last_stamp"] == pytest.approx(103.0)
    )
    assert row["bytes_per_s"] > 0
    # and once they stop for more than 2.5 intervals the rate is 0, not the last figure
    assert mon.rate(TOPICS.COLOR.name, now=now + 1.5) == 0.0
    assert stamp_rate([0.0, 0.1, 0.2, 0.3]) == pytest.approx(10.0) and stamp_rate([5.0]) is None


def test_a_message_tree_is_bounded_and_its_numbers_have_paths():
    from cropnav.robot_agent.synthetic_driver import SyntheticDriver

    cam = SyntheticDriver(start_pose=(0.0, 0.0, 0.0)).camera
    (_, color), (_, depth), *_ = reading_messages([_readings(cam, 7.0)[0]], cam)
    for m in (color, depth):
        text = json.dumps(message_tree(m))
        assert len(text) < 600, text  # the pixels are a length, never the bytes
        assert '"bytes":' in text
    imu = reading_messages(_readings(cam, 7.0)[1:2], cam)[0][1]
    tree = message_tree(imu)
    assert tree["linear_acceleration"]["z"] == pytest.approx(9.81)
    assert tree["orientation_covariance"] == {"array": "float64", "len": 9, "head": [-1.0] + [0.0] * 7}
    paths = numeric_paths(imu)
    assert "linear_acceleration.z" in paths and "header.stamp.sec" in paths and "orientation_covariance[0]" in paths
    assert field_value(imu, "linear_acceleration.z") == pytest.approx(9.81)
    assert field_value(imu, "orientation_covariance[0]") == -1.0
    for bad in ("linear_acceleration.q", "header.frame_id", "orientation_covariance[99]", "__class__", "a..b"):
        with pytest.raises(ValueError):
            field_value(imu, bad)


def _status(mode, *, goal=None, faults=(), stamp=0.0, pose=(0.0, 0.0, 0.0)):
    return {
        "mode": mode,
        "has_goal": goal is not None,
        "goal": list(goal or (0, 0, 0)),
        "faults": list(faults),
        "stamp": stamp,
        "pose": list(pose),
    }


def test_events_say_how_a_run_ended():
    ev = events_of(
        [
            _status("idle", goal=(3, 4, 0)),
            _status("navigate", goal=(3, 4, 0), stamp=1),
            _status("idle", stamp=2, pose=(3.2, 4.0, 0)),  # arrived: the goal is dropped
            _status("navigate", goal=(10, 0, 0), stamp=3),
            _status("idle", goal=(10, 0, 0), faults=["navigate_failed:stuck"], stamp=4, pose=(4, 0, 0)),
            _status("teleop", goal=(10, 0, 0), stamp=5),
            _status("estop", goal=(10, 0, 0), stamp=6),
            _status("idle", goal=(10, 0, 0), stamp=7),
            _status("navigate", goal=(10, 0, 0), stamp=8),
            _status("teleop", goal=(10, 0, 0), faults=["deadman"], stamp=9),
            _status("idle", goal=(1, 0, 0), stamp=10),
            _status("idle", stamp=10.5),  # a run too short to be seen: the goal went
            _status("teleop", goal=(1, 0, 0), stamp=11),
            _status("idle", stamp=11.5),  # teleop -> navigate -> arrived, between two statuses
        ]
    )
    kinds = [(e.kind, e.level) for e in ev]
    assert kinds == [
        ("mode", "info"),
        ("arrived", "ok"),
        ("mode", "info"),
        ("failed", "error"),
        ("mode", "info"),
        ("fault_cleared", "info"),
        ("estop", "error"),
        ("released", "info"),
        ("mode", "info"),
        ("cancelled", "info"),
        ("fault", "info"),
        ("mode", "info"),
        ("fault_cleared", "info"),
        ("arrived", "ok"),
        ("mode", "info"),
        ("arrived", "ok"),
    ], kinds
    assert ev[1].text == "arrived at the goal (3.00, 4.00) (0.20 m from it)"
    assert ev[3].text == "navigation failed: stuck, 6.0 m from the goal" and ev[3].stamp == 4
    assert "E-STOP" in ev[6].text
    assert StatusEvents().feed(_status("estop")) == []  # the first status is where we start, no event


def test_health_combines_liveness_camera_rate_plan_age_and_faults():
    ok = dict(agent_age=0.3, camera_hz=10.0, camera_nominal=10.0, mode="idle", plan_age=math.inf, faults=[])
    assert health_of(**ok) == {"level": "ok", "text": "agent: live", "reasons": [], "camera_hz": 10.0}
    h = health_of(**{**ok, "camera_hz": 0.0})
    assert h["level"] == "bad" and h["text"] == "agent: no camera frames for over a second"
    h = health_of(**{**ok, "camera_hz": 3.0})
    assert h["level"] == "warn" and "camera at 3.0 Hz (expected 10 Hz)" in h["reasons"]
    h = health_of(**{**ok, "mode": "navigate", "plan_age": 4.2})
    assert h["level"] == "warn" and h["text"] == "agent: last plan 4.2 s old"
    assert health_of(**{**ok, "mode": "navigate", "plan_age": 0.4})["level"] == "ok"
    h = health_of(**{**ok, "faults": ["stale_camera"], "agent_age": 3.4})
    assert h["level"] == "bad" and h["text"] == "agent: silent 3 s" and "fault stale_camera" in h["reasons"]
    assert health_of(**{**ok, "faults": ["deadman"]})["level"] == "warn"
    assert health_of(**{**ok, "mode": "estop"})["reasons"] == ["e-stop latched"]
    # the agent's own loop and IMU rates (its status): 0 means it does not count them
    rates = dict(imu_hz=100.0, imu_nominal=100.0, tick_hz=10.0, tick_nominal=10.0)
    assert health_of(**ok, **rates)["level"] == "ok"
    assert health_of(**ok, **{**rates, "tick_hz": 0.0, "imu_hz": 0.0})["level"] == "ok"
    h = health_of(**ok, **{**rates, "tick_hz": 3.2})
    assert h["level"] == "warn" and h["text"] == "agent: loop at 3.2 Hz (expected 10 Hz)"
    h = health_of(**ok, **{**rates, "imu_hz": 20.0})
    assert h["level"] == "warn" and h["reasons"] == ["IMU at 20 Hz (expected 100 Hz)"]


def test_the_queue_visits_in_order_and_pauses_on_a_failure():
    sent, messages, events = [], [], []
    q = WaypointQueue(
        send=lambda w: sent.append(w.as_dict()) or Reply(True, "ok"),
        changed=messages.append,
        notify=lambda *a: None,
        event=events.append,
    )
    for x in (1.0, 2.0, 3.0):
        q.add(Waypoint(point=np.array([x, 0.0, 0.0]), yaw=0.5 if x == 2 else None))
    assert q.go().ok and [s["x"] for s in sent] == [1.0]
    q.armed_at -= 1.0  # the navigate reply came a while ago
    arrived = StatusEvents()
    arrived.feed(_status("navigate", goal=(1, 0, 0)))
    (ev,) = arrived.feed(_status("idle", pose=(1, 0, 0)))
    q.on_status(ev, _status("idle"))
    assert wait_for(lambda: len(sent) == 2, 2) and sent[1] == {"x": 2.0, "y": 0.0, "z": 0.0, "yaw": 0.5}
    assert [w.point[0] for w in q.items] == [2.0, 3.0]
    q.armed_at -= 1.0
    failed = StatusEvents()
    failed.feed(_status("navigate", goal=(2, 0, 0)))
    (ev,) = failed.feed(_status("idle", goal=(2, 0, 0), faults=["navigate_failed:collision"]))
    q.on_status(ev, _status("idle", goal=(2, 0, 0), faults=["navigate_failed:collision"]))
    d = q.as_dict()
    assert not d["running"] and len(d["items"]) == 2 and "collision" in d["note"]
    # a run too short for any navigate status to be seen still advances it
    assert q.go().ok and sent[-1]["x"] == 2.0
    q.armed_at -= 1.0
    q.on_status(None, _status("idle"))
    assert wait_for(lambda: sent[-1]["x"] == 3.0, 2)
    q.armed_at -= 1.0
    q.on_status(None, _status("idle"))
    assert q.as_dict()["note"] == "all 2 waypoints visited" and not q.items  # since it went on
    assert [e["text"] for e in events] == ["arrived at waypoint 1 (2.00, 0.00)", "arrived at waypoint 2 (3.00, 0.00)"]
    # a status that may predate the navigate reply counts for nothing
    q.add(Waypoint(point=np.array([5.0, 0.0, 0.0])))
    assert q.go().ok
    q.on_status(None, _status("idle"))
    assert q.active and len(q.items) == 1


# --- against the real agent -------------------------------------------------------------------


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


def test_every_topic_is_listed_with_its_rate_and_the_inspector_stays_small(env):
    agent, http, app = env
    time.sleep(2.5)
    rows = {r["name"]: r for r in http.get("/api/topics").json()["topics"]}
    assert set(rows) == {t.name for t in TOPICS.all()}
    color = rows[TOPICS.COLOR.name]
    assert (
        7.0 <= color["hz"] <= 10.5
        and color["type"] == "sensor_msgs/msg/CompressedImage"
        and color["bytes_per_s"] > 1000
    )
    assert 70 <= rows[TOPICS.IMU.name]["hz"] <= 105 and rows[TOPICS.STATUS.name]["hz"] == pytest.approx(2.0, abs=0.3)
    assert rows[TOPICS.CMD_TELEOP.name]["count"] == 0 and rows[TOPICS.CMD_TELEOP.name]["hz"] is None
    r = http.get("/api/topics/message", params={"name": TOPICS.COLOR.name})
    assert r.status_code == 200 and len(r.content) < 2000, len(r.content)  # the JPEG is a length
    m = r.json()
    assert m["message"]["format"] == "jpeg" and m["message"]["data"]["bytes"] > 1000
    imu = http.get("/api/topics/message", params={"name": "imu"}).json()
    assert imu["message"]["linear_acceleration"]["z"] == pytest.approx(9.81, abs=2.0)  # the driver's bumps
    assert "linear_acceleration.z" in imu["numeric"]
    assert http.get("/api/topics/message", params={"name": "nope"}).status_code == 404
    # a numeric field picked from it is plotted from then on; a bad path is refused with the reason
    r = http.post("/api/plot", json={"topic": "imu", "path": "linear_acceleration.z"}, headers=A)
    assert r.status_code == 200 and r.json()["series"] == "imu:linear_acceleration.z"
    live = app.state.live
    assert wait_for(lambda: len(live.topics.history().get("imu:linear_acceleration.z", [])) > 50, 5)
    pts = live.topics.history()["imu:linear_acceleration.z"]
    assert all(abs(v - 9.81) < 3.0 for _, v in pts) and len({v for _, v in pts}) > 5
    r = http.post("/api/plot", json={"topic": "imu", "path": "header.frame_id"}, headers=A)
    assert r.status_code == 422 and "not a number" in r.json()["detail"]
    assert (
        http.post(
            "/api/plot", json={"topic": "imu", "path": "linear_acceleration.z", "remove": True}, headers=A
        ).status_code
        == 200
    )
    assert "imu:linear_acceleration.z" not in live.topics.history()


def test_the_health_message_has_a_level_its_reasons_and_the_cameras_rate(env):
    agent, http, app = env
    from websockets.sync.client import connect

    time.sleep(2.5)  # two seconds of frames for the rate
    url = str(http.base_url).replace("http", "ws") + "/ws?client=operator1"
    h = None
    with connect(url, max_size=None) as ws:
        deadline = time.time() + 5
        while h is None and time.time() < deadline:
            m = ws.recv(timeout=5)
            if isinstance(m, str) and json.loads(m)["type"] == "health":
                h = json.loads(m)
    assert h["level"] == "ok" and h["text"] == "agent: live" and h["reasons"] == []
    assert 7.0 <= h["camera_hz"] <= 10.5


def test_a_goal_keeps_its_heading_on_the_dashboard(env):
    agent, http, app = env
    H = take(http, A)
    r = http.post("/api/goal", json={"x": 4.0, "y": 3.0, "yaw": math.pi / 2}, headers=H)
    assert r.status_code == 200 and r.json()["goal"]["yaw"] == pytest.approx(math.pi / 2)
    live = app.state.live
    assert wait_for(lambda: (live.status_json or {}).get("goal_yaw") == pytest.approx(math.pi / 2, abs=1e-3), 5)
    # base_link: the heading turns with the car (yaw 0.5 in odom)
    r = http.post("/api/goal", json={"x": 3.0, "y": 0.0, "frame": "base_link", "yaw": 0.25}, headers=H)
    assert r.json()["goal"]["yaw"] == pytest.approx(0.75)
    # a pixel goal dragged to the right of where it was pressed: the heading from the ground under both pixels
    cam = agent.camera
    u, v, u2, v2 = 168.0, 150.0, 230.0, 150.0
    r = http.post("/api/goal", json={"u": u, "v": v, "u2": u2, "v2": v2}, headers=H)
    assert r.status_code == 200, r.text
    p = np.array(r.json()["source"]["base_link"])  # the goal, from the depth under (u, v)
    assert np.abs(p - ground_depth(cam)[1][int(v), int(u)]).max() < 0.1
    o, ray = cam.unproject(u2, v2, 0.0), cam.unproject(u2, v2, 1.0) - cam.unproject(u2, v2, 0.0)
    end = o + ray * (p[2] - o[2]) / ray[2]
    expected = math.atan2(end[1] - p[1], end[0] - p[0]) + 0.5  # base_link -> odom
    assert r.json()["goal"]["yaw"] == pytest.approx(expected, abs=0.02)
    assert expected < 0.5  # to the right of the car's heading
    # the frame header draws its arrow
    assert wait_for(lambda: (live.frame_header or {}).get("goal_dir_px") is not None, 5)
    # a point with u2 and a pixel with yaw are refused
    assert http.post("/api/goal", json={"x": 1, "y": 1, "u2": 3, "v2": 4}, headers=H).status_code == 422
    assert http.post("/api/goal", json={"u": 1, "v": 1, "yaw": 0.1}, headers=H).status_code == 422


def test_waypoints_are_visited_in_order_by_navigate(env):
    agent, http, app = env
    H = take(http, A)
    # the car is pinned: waypoints within its arrival radius (1 m) are reached at once
    for x, y in ((0.3, 0.0), (-0.2, 0.4)):
        r = http.post("/api/waypoints", json={"x": x, "y": y, "frame": "base_link"}, headers=H)
        assert r.status_code == 200, r.text
    assert len(http.get("/api/waypoints").json()["items"]) == 2
    n0 = len(agent.requests("srv/goal"))
    assert http.post("/api/waypoints/go", json={}, headers=H).status_code == 200
    assert wait_for(lambda: http.get("/api/waypoints").json()["note"] == "all 2 waypoints visited", 15), http.get(
        "/api/waypoints"
    ).json()
    goals = [(g.point.x, g.point.y) for g in agent.requests("srv/goal")[n0:]]
    expected = [agent.odom_from_base(np.array([x, y, 0.0]))[:2] for x, y in ((0.3, 0.0), (-0.2, 0.4))]
    assert np.allclose(goals, expected, atol=1e-3), (goals, expected)
    navs = [m.mode for m in agent.requests("srv/set_mode")]
    assert navs.count("navigate") >= 2
    assert wait_for(lambda: any(e["kind"] == "arrived" for e in app.state.live.log), 5)


def test_the_queue_pauses_on_estop_and_keeps_its_waypoints(env):
    agent, http, app = env
    H = take(http, A)
    for x in (5.0, 6.0):  # out of reach of the pinned car
        assert http.post("/api/waypoints", json={"x": x, "y": 0.0, "frame": "base_link"}, headers=H).status_code == 200
    assert http.post("/api/waypoints/go", json={}, headers=H).status_code == 200
    assert wait_for(lambda: agent.mode == "navigate", 5)
    assert http.post("/api/estop", json={}, headers=A).status_code == 200
    assert wait_for(lambda: not http.get("/api/waypoints").json()["running"], 5)
    d = http.get("/api/waypoints").json()
    assert len(d["items"]) == 2 and "E-STOP" in d["note"], d
    # watchers may not touch the queue
    r = http.post("/api/waypoints/clear", json={}, headers={"X-Client-Id": "watcher99"})
    assert r.status_code == 409 and len(http.get("/api/waypoints").json()["items"]) == 2
    assert http.post("/api/waypoints/remove", json={"index": 5}, headers=H).status_code == 409
    assert http.post("/api/waypoints/remove", json={"index": 1}, headers=H).json()["waypoints"]["items"][0][
        "x"
    ] == pytest.approx(agent.odom_from_base(np.array([5.0, 0, 0]))[0], abs=1e-3)


def test_a_zero_after_an_estop_is_no_error(env):
    """The page sends zeros after its keys let go; after an e-stop the agent obeys
    nobody here, and a zero must not ask for teleop (the refusal was shown as an error)."""
    agent, http, app = env
    H = take(http, A)
    assert http.post("/api/teleop", json={"seq": 1, "speed": 0.5, "steering": 0.0}, headers=H).status_code == 200
    assert http.post("/api/estop", json={}, headers=H).status_code == 200
    n = len(agent.requests("srv/set_mode"))
    for seq in (2, 3, 4):
        r = http.post("/api/teleop", json={"seq": seq, "speed": 0.0, "steering": 0.0}, headers=H)
        assert r.status_code == 200, r.text
    assert len(agent.requests("srv/set_mode")) == n and agent.mode == "estop"
    # a real drive command is still refused with the agent's reason
    r = http.post("/api/teleop", json={"seq": 5, "speed": 0.5, "steering": 0.0}, headers=H)
    assert r.status_code == 409 and "e-stop" in r.json()["detail"]
