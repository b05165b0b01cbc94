"""The agent in Foxglove: a plain WebSocket client speaking the Foxglove protocol
decodes a camera image and the plan drawn on it, with its own decoders."""

import base64
import json
import struct
import time

import cv2
import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from rosbags.typesys import Stores, get_typestore
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect
from wire_helpers import camera, frame

from cropnav.robot_agent.foxglove_bridge import SUBPROTOCOLS, FoxgloveBridge
from cropnav.robot_agent.wire import (
    TOPICS,
    Bus,
    camera_info_message,
    color_message,
    plan_message,
    tf_static_message,
)

JAZZY = get_typestore(Stores.ROS2_JAZZY)  # an independent CDR decoder for the standard types


def _plan(t=5.0):
    k, h = 3, 6
    pos = np.zeros((k, h, 3), np.float32)
    pos[..., 0] = np.linspace(0.5, 3.0, h)  # ahead of the car, in front of the camera
    pos[..., 1] = np.array([-0.5, 0.0, 0.5])[:, None]
    return pos, plan_message(
        t=t,
        model="crop_lstm",
        dt=0.3,
        positions=pos,
        orientations=np.zeros((k, h, 3)),
        bumpiness=np.zeros((k, h)),
        commands=np.zeros((k, h, 2)),
        cost_names=["goal", "bumpy"],
        costs=np.array([[3, 0], [1, 0], [2, 0]], np.float32),
        chosen=1,
        goal=(5.0, 0.0, 0.0),
        latency=0.05,
    )


def _drain(ws, until, timeout=5.0):
    """Read text ops and binary messages until ``until(state)`` holds: state holds
    the advertised channels by topic and the first payload per subscription."""
    state = {"advertised": {}, "data": {}}
    end = time.monotonic() + timeout
    while not until(state):
        assert time.monotonic() < end, f"timed out: {list(state['advertised'])}"
        try:
            raw = ws.recv(timeout=0.2)
        except TimeoutError:
            continue
        if isinstance(raw, str):
            op = json.loads(raw)
            if op["op"] == "advertise":
                state["advertised"].update({c["topic"]: c for c in op["channels"]})
        elif raw[0] == 0x01:  # messageData: opcode, uint32 subscription id, uint64 log time, payload
            sub, _log_ns = struct.unpack_from("<IQ", raw, 1)
            state["data"].setdefault(sub, raw[13:])
    return state


def _protobuf_class(channel):
    files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for f in files.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


def test_plain_client_decodes_camera_and_plan_annotations():
    cam = camera()
    with Bus() as bus:
        bridge = FoxgloveBridge(bus, port=0)
        try:
            with connect(f"ws://127.0.0.1:{bridge.port}", subprotocols=list(SUBPROTOCOLS)) as ws:
                assert ws.subprotocol in SUBPROTOCOLS
                want = ["/raicart/camera/color/compressed", "/raicart/plan/annotations", "/raicart/plan/scene"]
                state = _drain(ws, lambda s: all(t in s["advertised"] for t in want))
                adv = state["advertised"]
                assert adv[want[0]]["encoding"] == "cdr" and adv[want[0]]["schemaEncoding"] == "ros2msg"
                assert {"/raicart/tf", "/raicart/imu", "/raicart/odom", "/raicart/camera/depth/image"} <= set(adv)
                subs = [{"id": i + 1, "channelId": adv[t]["id"]} for i, t in enumerate(want)]
                ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                time.sleep(0.3)  # the subscription reaches the server
                f = frame(t=5.0)
                bus.publisher(TOPICS.CAMERA_INFO).put(camera_info_message(cam, 5.0))
                bus.publisher(TOPICS.TF_STATIC).put(tf_static_message(cam, 5.0))
                bus.publisher(TOPICS.COLOR).put(color_message(f, frame_id=cam.frame_id))
                time.sleep(0.2)  # the camera is known before the plan is drawn on it
                positions, plan = _plan()
                bus.publisher(TOPICS.PLAN).put(plan)
                data = _drain(ws, lambda s: all(i in s["data"] for i in (1, 2, 3)))["data"]
        finally:
            bridge.close()
    image = JAZZY.deserialize_cdr(data[1], "sensor_msgs/msg/CompressedImage")
    rgb = cv2.cvtColor(cv2.imdecode(np.asarray(image.data), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert image.format == "jpeg" and rgb.shape == f.rgb.shape
    assert np.abs(rgb.astype(int) - f.rgb.astype(int)).mean() < 4  # JPEG q90
    annotations = _protobuf_class(adv[want[1]]).FromString(data[2])
    assert len(annotations.points) == 3  # every trajectory in front of the camera, one line each
    chosen = annotations.points[-1]  # drawn last, on top
    uv, in_front = cam.project_base(positions[1])
    assert in_front.all()
    got = np.array([[p.x, p.y] for p in chosen.points])
    np.testing.assert_allclose(got, uv, atol=1e-3)
    assert (chosen.outline_color.r, chosen.outline_color.g) == (1.0, 0.0)  # magenta
    assert chosen.timestamp.seconds == 5 and chosen.type == 3  # LINE_STRIP
    scene = _protobuf_class(adv[want[2]]).FromString(data[3])
    (entity,) = scene.entities
    assert entity.frame_id == "base_link" and len(entity.lines) == 3
    np.testing.assert_allclose([[p.x, p.y, p.z] for p in entity.lines[-1].points], positions[1], atol=1e-6)


def test_beyond_loopback_needs_a_token():
    with Bus() as bus:
        with pytest.raises(ValueError, match="token"):
            FoxgloveBridge(bus, host="0.0.0.0", port=0)
        bridge = FoxgloveBridge(bus, host="0.0.0.0", port=0, token="s3cret")
        try:
            url = f"ws://127.0.0.1:{bridge.port}"
            with pytest.raises(InvalidStatus) as refused:
                connect(url, subprotocols=list(SUBPROTOCOLS), open_timeout=5)
            assert refused.value.response.status_code == 401
            with pytest.raises(InvalidStatus):
                connect(url + "/?token=wrong", subprotocols=list(SUBPROTOCOLS), open_timeout=5)
            with connect(url + "/?token=s3cret", subprotocols=list(SUBPROTOCOLS), open_timeout=5) as ws:
                state = _drain(ws, lambda s: "/raicart/imu" in s["advertised"])
                assert state["advertised"]["/raicart/imu"]["schemaName"] == "sensor_msgs/msg/Imu"
        finally:
            bridge.close()


def test_agent_refuses_foxglove_beyond_loopback_without_a_token(monkeypatch, capsys):
    from cropnav.robot_agent.agent_main import main

    monkeypatch.delenv("CROPNAV_TOKEN", raising=False)
    assert main(["--foxglove", "--foxglove-host", "0.0.0.0"]) == 2
    assert "beyond loopback" in capsys.readouterr().err


def test_cropnav_agent_foxglove_serves_its_camera(tmp_path):
    import socket
    import subprocess
    import sys

    from wire_helpers import free_endpoint

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cmd = [sys.executable, "-m", "cropnav.robot_agent.agent_main", "--driver", "synthetic", "--foxglove"]
    cmd += ["--foxglove-port", str(port), "--listen", free_endpoint(), "--record-dir", str(tmp_path), "--seconds", "20"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        line = ""
        while "Foxglove on" not in line:
            line = proc.stdout.readline()
            assert line or proc.poll() is None, "the agent exited before serving Foxglove"
        with connect(f"ws://127.0.0.1:{port}", subprotocols=list(SUBPROTOCOLS), open_timeout=5) as ws:
            topic = "/raicart/camera/color/compressed"
            adv = _drain(ws, lambda s: topic in s["advertised"])["advertised"]
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": adv[topic]["id"]}]}))
            data = _drain(ws, lambda s: 7 in s["data"], timeout=10)["data"]
        image = JAZZY.deserialize_cdr(data[7], "sensor_msgs/msg/CompressedImage")
        assert cv2.imdecode(np.asarray(image.data), cv2.IMREAD_COLOR) is not None
        assert image.header.stamp.sec > 1_700_000_000  # the live agent's wall-clock stamps
    finally:
        proc.terminate()
        proc.wait(10)
