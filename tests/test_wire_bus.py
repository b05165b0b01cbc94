"""Real Zenoh sessions pass typed messages, in one process and across two."""

import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest
from wire_helpers import camera, frame, free_endpoint, imu, wait_for

from cropnav.robot_agent.wire import (
    SERVICES,
    TOPICS,
    Bus,
    Reply,
    decode_color,
    decode_depth,
    imu_message,
    reading_messages,
    set_mode_request,
)


@pytest.fixture
def pair():
    endpoint = free_endpoint()
    with Bus(listen=[endpoint]) as server, Bus(connect=[endpoint]) as client:
        time.sleep(0.3)  # let the link come up
        yield server, client


def test_publish_subscribe_in_process(pair):
    server, client = pair
    got = []
    sub = client.subscribe(TOPICS.IMU, got.append)
    time.sleep(0.2)
    pub = server.publisher(TOPICS.IMU)
    for i in range(5):
        pub.put(imu_message(imu(1.0 + i * 0.01)))
    assert wait_for(lambda: len(got) == 5)
    assert sub.received == 5 and sub.malformed == 0
    assert got[-1].linear_acceleration.z == pytest.approx(9.81)
    assert sub.latest is got[-1]


def test_camera_frames_survive_the_bus(pair):
    server, client = pair
    color = client.subscribe(TOPICS.COLOR)
    depth = client.subscribe(TOPICS.DEPTH)
    time.sleep(0.2)
    pubs = {t: server.publisher(t) for t in TOPICS.sensors()}
    f = frame()
    for topic, msg in reading_messages([f], camera()):
        pubs[topic].put(msg)
    assert wait_for(lambda: color.latest is not None and depth.latest is not None)
    rgb = decode_color(color.latest)
    assert rgb.shape == (188, 336, 3)
    assert np.abs(rgb.astype(int) - f.rgb.astype(int)).mean() < 8  # jpeg, lossy
    d = decode_depth(depth.latest)
    assert np.abs(d - f.depth).max() < 0.0006  # mm resolution (float32 rounding on top)


def test_malformed_payload_is_counted_and_the_subscriber_goes_on(pair):
    server, client = pair
    got = []
    sub = client.subscribe(TOPICS.IMU, got.append)
    time.sleep(0.2)
    raw = server._session.declare_publisher(TOPICS.IMU.key())  # a misbehaving sender
    raw.put(b"\x00\x01garbage")
    server.publisher(TOPICS.IMU).put(imu_message(imu()))
    assert wait_for(lambda: sub.received == 1)
    assert sub.malformed == 1
    assert len(got) == 1


def test_publisher_refuses_the_wrong_type(pair):
    server, _ = pair
    with pytest.raises(TypeError, match="sensor_msgs/msg/Imu"):
        server.publisher(TOPICS.IMU).put(set_mode_request("idle"))


def test_request_reply_ok_error_and_malformed(pair):
    server, client = pair
    seen = []

    def handle(req):
        seen.append(req.mode)
        return Reply(True, "ok") if req.mode == "idle" else Reply.error(f"unknown mode {req.mode!r}")

    srv = server.serve(SERVICES.SET_MODE, handle)
    time.sleep(0.2)
    assert client.request(SERVICES.SET_MODE, set_mode_request("idle")) == Reply(True, "ok")
    r = client.request(SERVICES.SET_MODE, set_mode_request("fly"))
    assert not r.ok and "unknown mode 'fly'" in r.message
    # a raw malformed query gets an error reply and never reaches the handler
    replies = list(client._session.get(SERVICES.SET_MODE.key(), payload=b"\x07", timeout=2.0))
    assert replies and replies[0].ok is not None
    assert seen == ["idle", "fly"] and srv.malformed == 1


def test_request_without_server_times_out_with_a_clear_error(pair):
    _, client = pair
    r = client.request(
        SERVICES.ESTOP, __import__("cropnav.robot_agent.wire", fromlist=["x"]).empty_request(), timeout=0.3
    )
    assert not r.ok and "no reply" in r.message


def test_handler_exception_becomes_an_error_reply(pair):
    server, client = pair
    server.serve(SERVICES.SET_MODE, lambda req: 1 / 0)
    time.sleep(0.2)
    r = client.request(SERVICES.SET_MODE, set_mode_request("idle"))
    assert not r.ok and "internal error" in r.message


def test_codecs_are_generated_when_declared_not_on_zenohs_thread(pair, monkeypatch):
    """rosbags generates a type's CDR code at first use; on the first message that
    would run on Zenoh's receive thread and hold up every topic of the link."""
    from cropnav.robot_agent.wire._types import typestore

    server, client = pair
    store = typestore()
    store.cache.clear()  # every type cold, nested ones too
    made: list[tuple[str, str]] = []
    real = store.get_msgdef

    def spy(name):
        if name not in store.cache:
            made.append((name, threading.current_thread().name))
        return real(name)

    monkeypatch.setattr(store, "get_msgdef", spy)
    got = []
    client.subscribe(TOPICS.IMU, got.append)
    server.serve(SERVICES.SET_MODE, lambda req: Reply(True, req.mode))
    declared = list(made)
    assert {"sensor_msgs/msg/Imu", "cropnav_msgs/msg/SetMode"} <= {name for name, _ in declared}
    time.sleep(0.2)
    server.publisher(TOPICS.IMU).put(imu_message(imu()))
    assert wait_for(lambda: len(got) == 1)
    assert client.request(SERVICES.SET_MODE, set_mode_request("idle")) == Reply(True, "idle")
    main = threading.main_thread().name
    assert [m for m in made if m[1] != main] == []  # nothing generated on a Zenoh thread


def test_across_two_processes():
    endpoint = free_endpoint()
    child = textwrap.dedent(
        f"""
        import sys, time
        sys.path.insert(0, {str(__import__("pathlib").Path(__file__).parent)!r})
        from robot_agent.wire import Bus, TOPICS, SERVICES, Reply, imu_message
        from wire_helpers import imu
        with Bus(listen=[{endpoint!r}]) as bus:
            bus.serve(SERVICES.SET_MODE, lambda req: Reply(True, "child saw " + req.mode))
            pub = bus.publisher(TOPICS.IMU)
            print("ready", flush=True)
            for i in range(200):
                pub.put(imu_message(imu(2.0 + i * 0.01)))
                time.sleep(0.01)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        with Bus(connect=[endpoint]) as bus:
            sub = bus.subscribe(TOPICS.IMU)
            assert wait_for(lambda: sub.received >= 20, timeout=10)
            assert sub.latest.header.stamp.sec == 2 or sub.latest.header.stamp.sec == 3
            reply = bus.request(SERVICES.SET_MODE, set_mode_request("teleop"), timeout=5)
            assert reply == Reply(True, "child saw teleop")
    finally:
        proc.wait(timeout=20)
    assert proc.returncode == 0


def test_bench_bus_judges_each_topic_by_the_issues_targets():
    from cropnav.robot_agent.wire.bench import meets_targets

    camera, imu_topic = TOPICS.COLOR.name, TOPICS.IMU.name
    assert meets_targets(camera, 0.4, 9.9) and not meets_targets(camera, 1.2, 3.0)
    assert not meets_targets(camera, 0.4, 10.5)
    assert meets_targets(imu_topic, 3.0, 4.9) and not meets_targets(imu_topic, 0.2, 5.5)  # the IMU: p99 only
