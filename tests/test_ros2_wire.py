"""The agent's ROS 2 traffic decoded as rmw_zenoh would decode it (issue 16 item 3).

The decoding side is tests/ros2_peer.py, written from ros2/rmw_zenoh's sources
(its docstring quotes the grammar): the keys are rebuilt from the topic names
with its own mangling, message hashes come from rosbags' Jazzy typestore,
service hashes from its own REP 2016 type descriptions, attachments from
zenoh-ext's deserialiser, liveliness tokens from the grammar's regular
expression. A Zenoh router on loopback stands in for rmw_zenohd; the bridge
and the peer are peers connecting to it, with gossip and without multicast.
"""

import math
import socket
import time

import numpy as np
import pytest
import ros2_peer
from ros2_peer import JAZZY, Graph, RosEndpoint, cropnav_store, dds_name, decode_attachment, service_hash
from rosbags.typesys import get_types_from_msg

from cropnav.robot_agent.driver import ImuSample, VioPose
from cropnav.robot_agent.ros2.bridge import ROS_SERVICES, Ros2Bridge
from cropnav.robot_agent.synthetic_driver import synthetic_camera
from cropnav.robot_agent.wire import (
    SERVICES,
    TOPICS,
    Bus,
    Reply,
    imu_message,
    odom_message,
    tf_static_message,
)

ROBOT = "raicart"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(cond, timeout=5.0, what="condition"):
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, f"timed out waiting for {what}"
        time.sleep(0.02)


@pytest.fixture
def graph():
    """(router port, bus, bridge, peer session, requests seen by the fake agent)"""
    port = _free_port()
    router = ros2_peer.router(port)
    bus = Bus()  # isolated: the bridge and the "agent" share it, as in the agent's process
    seen = []

    def handler(name):
        def handle(request):
            seen.append((name, request))
            return Reply(True, f"{name} done")

        return handle

    for service in SERVICES.all():
        bus.serve(service, handler(service.name))
    bridge = Ros2Bridge(bus, connect=[f"tcp/127.0.0.1:{port}"], wheelbase=0.5)
    peer = ros2_peer.peer(port)
    try:
        yield port, bus, bridge, peer, seen
    finally:
        peer.close()
        bridge.close()
        bus.close()
        router.close()


def test_service_hashes_as_rosidl_computes_them():
    # docs/design.md's example key for demo_nodes_cpp's add_two_ints service
    assert service_hash("example_interfaces/srv/AddTwoInts") == (
        "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a"
    )
    from cropnav.robot_agent.ros2.types import rihs01

    assert rihs01("std_msgs/msg/String") == (  # design.md's chatter example
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
    )


def test_liveliness_tokens_describe_the_node_and_every_endpoint(graph):
    _port, _bus, bridge, peer, _ = graph
    g = Graph(peer)
    try:
        n_expected = 1 + len(TOPICS.all()) - 1 + 1 + 3 + len(ROS_SERVICES)  # node, pubs (+tf), teleop subs, services
        _wait(lambda: len(g.entities()) >= n_expected, what="the tokens")
        entities = g.entities()
    finally:
        g.close()
    assert len(entities) == n_expected
    assert {e.zid for e in entities} == {bridge.node.zid}
    assert all(e.domain == 0 and e.namespace == f"/{ROBOT}" and e.node == "cropnav_agent" for e in entities)
    assert all(e.enclave == "/" for e in entities)
    by_kind = {}
    for e in entities:
        by_kind.setdefault(e.kind, {})[e.topic] = e
    assert list(by_kind["NN"]) == [None]
    store = cropnav_store()
    for topic in TOPICS.all():
        name = f"/{ROBOT}/{topic.name}"
        kind = "MS" if topic == TOPICS.CMD_TELEOP else "MP"
        e = by_kind[kind][name]
        assert e.dds_type == dds_name(topic.typename)
        # standard types: rosbags' own Jazzy typestore; cropnav's and ackermann's: their .msg files
        source = JAZZY if topic.typename in JAZZY.types else store
        assert e.type_hash == source.hash_rihs01(topic.typename), topic.name
        want = (1, 1) if topic == TOPICS.TF_STATIC else (2, 10)  # transient local depth 1 (latched)
        assert (e.qos["reliability"], e.qos["history"]) == (1, 1)
        assert (e.qos["durability"], e.qos["depth"]) == want
    tf = by_kind["MP"][f"/{ROBOT}/tf"]
    assert tf.dds_type == "tf2_msgs::msg::dds_::TFMessage_" and tf.qos["depth"] == 100
    assert by_kind["MS"][f"/{ROBOT}/cmd_vel"].dds_type == "geometry_msgs::msg::dds_::Twist_"
    assert by_kind["MS"][f"/{ROBOT}/cmd_vel"].type_hash == JAZZY.hash_rihs01("geometry_msgs/msg/Twist")
    ack = by_kind["MS"][f"/{ROBOT}/cmd/ackermann"]
    assert ack.dds_type == "ackermann_msgs::msg::dds_::AckermannDriveStamped_"
    assert set(by_kind["SS"]) == {f"/{ROBOT}/{n}" for n in ROS_SERVICES}
    for name, (_service, srv) in ROS_SERVICES.items():
        e = by_kind["SS"][f"/{ROBOT}/{name}"]
        assert e.dds_type == dds_name(srv) and e.type_hash == service_hash(srv), name
    assert by_kind["SS"][f"/{ROBOT}/estop"].dds_type == "std_srvs::srv::dds_::Trigger_"


def test_tokens_go_when_the_bridge_closes(graph):
    _port, _bus, bridge, peer, _ = graph
    g = Graph(peer)
    try:
        _wait(lambda: len(g.entities()) > 10, what="the tokens")
        bridge.close()
        _wait(lambda: not g.entities(), what="the tokens to go")
    finally:
        g.close()


def test_topics_carry_cdr_and_the_attachment(graph):
    _port, bus, _bridge, peer, _ = graph
    ros = RosEndpoint(peer, node="listener")
    got = {"imu": [], "tf": [], "tf_static": []}
    for name, typename in (
        ("imu", TOPICS.IMU.typename),
        ("tf", "tf2_msgs/msg/TFMessage"),
        ("tf_static", "tf2_msgs/msg/TFMessage"),
    ):
        ros.subscribe(f"/{ROBOT}/{name}", typename, lambda cdr, att, key, name=name: got[name].append((cdr, att, key)))
    time.sleep(0.5)  # the subscriptions reach the bridge's session through the router
    imu = bus.publisher(TOPICS.IMU)
    odom = bus.publisher(TOPICS.ODOM)
    before = time.time_ns()
    for i in range(3):
        imu.put(
            imu_message(
                ImuSample(
                    stamp=10.0 + i,
                    linear_acceleration=np.array([0, 0, 9.81]),
                    angular_velocity=np.array([0, 0, 0.1 * i]),
                )
            )
        )
    z = np.zeros(3)
    odom.put(
        odom_message(
            VioPose(
                stamp=11.0,
                position=np.array([1.0, 2.0, 0]),
                orientation=np.array([0, 0, 0, 1.0]),
                linear_velocity=z,
                angular_velocity=z,
            )
        )
    )
    _wait(lambda: len(got["imu"]) == 3 and got["tf"], what="imu and tf")
    for i, (cdr, att, key) in enumerate(got["imu"]):
        assert key == f"0/{ROBOT}/imu/sensor_msgs::msg::dds_::Imu_/{JAZZY.hash_rihs01('sensor_msgs/msg/Imu')}"
        msg = JAZZY.deserialize_cdr(cdr, "sensor_msgs/msg/Imu")
        assert msg.header.stamp.sec == 10 + i and msg.angular_velocity.z == pytest.approx(0.1 * i)
        assert att is not None and len(att.to_bytes()) == 33
        seq, stamp, gid = decode_attachment(att.to_bytes())
        assert seq == i + 1 and before <= stamp <= time.time_ns() and len(gid) == 16
    assert len({decode_attachment(a.to_bytes())[2] for _c, a, _k in got["imu"]}) == 1  # one publisher, one GID
    tf = JAZZY.deserialize_cdr(got["tf"][0][0], "tf2_msgs/msg/TFMessage").transforms[0]
    assert (tf.header.frame_id, tf.child_frame_id) == ("odom", "base_link")
    assert (tf.transform.translation.x, tf.transform.translation.y) == (1.0, 2.0)
    ros.close()


def test_tf_static_is_latched_for_a_late_subscriber(graph):
    """rmw_zenoh's transient local: an advanced publisher's cache that a late
    advanced subscriber queries (design.md, Quality of Service)."""
    import zenoh.ext

    _port, bus, _bridge, peer, _ = graph
    bus.publisher(TOPICS.TF_STATIC).put(tf_static_message(synthetic_camera(), 1.0))
    time.sleep(0.5)
    key = f"0/{ROBOT}/tf_static/tf2_msgs::msg::dds_::TFMessage_/{JAZZY.hash_rihs01('tf2_msgs/msg/TFMessage')}"
    got = []
    sub = zenoh.ext.declare_advanced_subscriber(
        peer,
        key,
        lambda s: got.append(s.payload.to_bytes()),
        history=zenoh.ext.HistoryConfig(detect_late_publishers=True),
    )
    try:
        _wait(lambda: got, what="the cached tf_static")
    finally:
        sub.undeclare()
    msg = JAZZY.deserialize_cdr(got[0], "tf2_msgs/msg/TFMessage")
    assert msg.transforms[0].child_frame_id == "camera_color_optical_frame"


def _response(cdr, fields):
    store = cropnav_store()
    store.register(get_types_from_msg(fields, "test_msgs/msg/Response"))
    return store.deserialize_cdr(cdr, "test_msgs/msg/Response")


def test_requests_are_ros2_services(graph):
    _port, _bus, _bridge, peer, seen = graph
    ros = RosEndpoint(peer, node="ros2cli")
    time.sleep(0.3)
    empty = bytes(JAZZY.serialize_cdr(JAZZY.types["std_msgs/msg/Empty"](), "std_msgs/msg/Empty"))
    cdr, (seq, _stamp, gid), (sent_seq, sent_gid) = ros.call(f"/{ROBOT}/estop", "std_srvs/srv/Trigger", empty)
    assert (seq, gid) == (sent_seq, sent_gid)  # the reply names the request it answers
    r = _response(cdr, "bool success\nstring message")
    assert r.success and r.message == "srv/estop done"
    store = cropnav_store()
    mode = store.types["cropnav_msgs/msg/SetMode"](mode="teleop", client="ros2")  # SetMode_Request's fields
    cdr, _att, _ = ros.call(
        f"/{ROBOT}/set_mode", "cropnav_msgs/srv/SetMode", bytes(store.serialize_cdr(mode, "cropnav_msgs/msg/SetMode"))
    )
    assert _response(cdr, "bool ok\nstring message").ok
    goal = JAZZY.types["geometry_msgs/msg/PointStamped"](
        header=JAZZY.types["std_msgs/msg/Header"](
            stamp=JAZZY.types["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="odom"
        ),
        point=JAZZY.types["geometry_msgs/msg/Point"](x=4.0, y=-1.0, z=0.0),
    )
    ros.call(
        f"/{ROBOT}/goal", "cropnav_msgs/srv/Goal", bytes(JAZZY.serialize_cdr(goal, "geometry_msgs/msg/PointStamped"))
    )
    names = [n for n, _ in seen]
    assert names == ["srv/estop", "srv/set_mode", "srv/goal"]
    assert (seen[1][1].mode, seen[1][1].client) == ("teleop", "ros2")
    assert (seen[2][1].point.x, seen[2][1].point.y, seen[2][1].header.frame_id) == (4.0, -1.0, "odom")
    ros.close()


def test_teleop_from_twist_and_ackermann(graph):
    _port, bus, _bridge, peer, _ = graph
    got = []
    bus.subscribe(TOPICS.CMD_TELEOP, got.append)
    ros = RosEndpoint(peer, node="teleop_twist_keyboard")
    twist = ros.publisher(f"/{ROBOT}/cmd_vel", "geometry_msgs/msg/Twist")
    ack = ros.publisher(f"/{ROBOT}/cmd/ackermann", "ackermann_msgs/msg/AckermannDriveStamped")
    time.sleep(0.5)
    T = JAZZY.types
    v3 = T["geometry_msgs/msg/Vector3"]
    twist(
        bytes(
            JAZZY.serialize_cdr(
                T["geometry_msgs/msg/Twist"](linear=v3(1.0, 0, 0), angular=v3(0, 0, 0.5)), "geometry_msgs/msg/Twist"
            )
        )
    )
    twist(
        bytes(
            JAZZY.serialize_cdr(
                T["geometry_msgs/msg/Twist"](linear=v3(0.0, 0, 0), angular=v3(0, 0, -1.0)), "geometry_msgs/msg/Twist"
            )
        )
    )
    store = cropnav_store()
    S = store.types
    drive = S["ackermann_msgs/msg/AckermannDriveStamped"](
        header=S["std_msgs/msg/Header"](stamp=S["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="base_link"),
        drive=S["ackermann_msgs/msg/AckermannDrive"](
            steering_angle=-0.2, steering_angle_velocity=0.0, speed=0.7, acceleration=0.0, jerk=0.0
        ),
    )
    ack(bytes(store.serialize_cdr(drive, "ackermann_msgs/msg/AckermannDriveStamped")))
    _wait(lambda: len(got) == 3, what="three teleop commands")
    speeds = [(m.drive.speed, m.drive.steering_angle) for m in got]
    assert speeds[0] == pytest.approx((1.0, math.atan(0.5 * 0.5 / 1.0)))
    assert speeds[1] == pytest.approx((0.0, math.atan(0.5 * -1.0 / 0.2)))  # at rest: as if rolling at 0.2 m/s
    assert speeds[2] == pytest.approx((0.7, -0.2))
    assert [m.client for m in got] == ["ros2"] * 3
    assert np.all(np.diff([m.seq for m in got]) > 0)
    ros.close()
