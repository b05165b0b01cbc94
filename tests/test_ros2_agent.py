"""`cropnav agent --ros2` end to end: a ROS 2 node on rmw_zenoh (tests/ros2_peer.py,
written from rmw_zenoh's sources) drives the real agent process through a
loopback router: it finds the node by its liveliness token, takes teleop with
the set_mode service, drives with geometry_msgs/Twist (what teleop_twist_keyboard
sends), sees the deadman stop the car when the Twists stop, and stops it with
the estop service (std_srvs/Trigger)."""

import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import ros2_peer
from ros2_peer import JAZZY, Graph, RosEndpoint, cropnav_store
from wire_helpers import free_endpoint

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(cond, timeout, what):
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, f"timed out waiting for {what}"
        time.sleep(0.05)


def test_ros2_node_drives_the_agent_with_twist_and_stops_it(tmp_path):
    port = _free_port()
    router = ros2_peer.router(port)
    cmd = [sys.executable, "-m", "cropnav.robot_agent.agent_main", "--driver", "synthetic", "--ros2"]
    cmd += ["--ros2-connect", f"tcp/127.0.0.1:{port}", "--listen", free_endpoint(), "--record-dir", str(tmp_path)]
    cmd += ["--log-level", "WARNING", "--seconds", "120"]
    agent = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL)
    peer = ros2_peer.peer(port)
    graph = Graph(peer)
    ros = RosEndpoint(peer, node="teleop_twist_keyboard")
    store = cropnav_store()
    applied, status = [], []
    stop_twist = threading.Event()
    try:
        _wait(
            lambda: any(e.kind == "NN" and e.node == "cropnav_agent" for e in graph.entities()), 60, "the agent's node"
        )
        ros.subscribe(
            "/raicart/cmd/applied",
            "ackermann_msgs/msg/AckermannDriveStamped",
            lambda cdr, _a, _k: applied.append(
                (time.monotonic(), store.deserialize_cdr(cdr, "ackermann_msgs/msg/AckermannDriveStamped").drive.speed)
            ),
        )
        ros.subscribe(
            "/raicart/status",
            "cropnav_msgs/msg/AgentStatus",
            lambda cdr, _a, _k: status.append(store.deserialize_cdr(cdr, "cropnav_msgs/msg/AgentStatus").mode),
        )
        _wait(lambda: applied and status, 30, "the agent's topics over ROS 2")
        mode = store.types["cropnav_msgs/msg/SetMode"](mode="teleop", client="ros2")
        cdr, _att, _ = ros.call(
            "/raicart/set_mode",
            "cropnav_msgs/srv/SetMode",
            bytes(store.serialize_cdr(mode, "cropnav_msgs/msg/SetMode")),
        )
        assert cdr[4] == 1  # SetMode_Response: bool ok first

        T = JAZZY.types
        v3 = T["geometry_msgs/msg/Vector3"]
        twist = bytes(
            JAZZY.serialize_cdr(
                T["geometry_msgs/msg/Twist"](linear=v3(1.0, 0, 0), angular=v3(0, 0, 0.3)), "geometry_msgs/msg/Twist"
            )
        )
        put = ros.publisher("/raicart/cmd_vel", "geometry_msgs/msg/Twist")

        def keyboard():
            while not stop_twist.wait(0.05):  # 20 Hz, as teleop_twist_joy repeats
                put(twist)

        sender = threading.Thread(target=keyboard, daemon=True)
        sender.start()
        _wait(lambda: applied[-1][1] > 0.3, 15, "the car to drive on Twist")
        stop_twist.set()
        sender.join()
        stopped_at = time.monotonic()
        _wait(lambda: applied[-1][1] == 0.0, 5, "the deadman to stop the car")
        first_zero = next(t for t, v in applied if t > stopped_at and v == 0.0)
        assert first_zero - stopped_at <= 1.0  # deadman 0.5 s, plus a tick and the trip

        stop_twist.clear()
        sender = threading.Thread(target=keyboard, daemon=True)
        sender.start()
        _wait(lambda: applied[-1][1] > 0.3, 15, "the car to drive again")
        empty = bytes(JAZZY.serialize_cdr(T["std_msgs/msg/Empty"](), "std_msgs/msg/Empty"))
        cdr, _att, _ = ros.call("/raicart/estop", "std_srvs/srv/Trigger", empty)
        assert cdr[4] == 1  # Trigger_Response: bool success first
        called = time.monotonic()
        _wait(lambda: applied[-1][1] == 0.0 and status[-1] == "estop", 5, "the e-stop")
        time.sleep(0.5)  # Twists keep coming: the car stays stopped
        assert all(v == 0.0 for t, v in applied if t > called + 0.4)
    finally:
        stop_twist.set()
        ros.close()
        graph.close()
        peer.close()
        agent.terminate()
        try:
            agent.wait(timeout=20)
        finally:
            router.close()
    assert agent.returncode == 0
