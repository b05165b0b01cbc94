"""The live agent over real Zenoh sessions on free loopback ports, in real time."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from fake_driver import FakeDriver
from wire_helpers import free_endpoint, wait_for

from cropnav.robot_agent.agent import Agent, AgentConfig
from cropnav.robot_agent.wire import (
    SERVICES,
    TOPICS,
    Bus,
    LogReader,
    empty_request,
    goal_request,
    recording_request,
    reset_request,
    set_mode_request,
    teleop_message,
)

TESTS = Path(__file__).parent


@pytest.fixture
def live(tmp_path):
    endpoint = free_endpoint()
    driver = FakeDriver()
    stop = threading.Event()
    with Bus(listen=[endpoint]) as agent_bus, Bus(connect=[endpoint]) as client:
        agent = Agent(
            driver,
            bus=agent_bus,
            config=AgentConfig(record_dir=tmp_path, wall_stamps=True, write_index=True),
            clock=time.monotonic,
        )
        thread = threading.Thread(target=agent.run, kwargs={"realtime": True, "stop": stop}, daemon=True)
        thread.start()
        time.sleep(0.3)  # let the link come up
        try:
            yield agent, client, driver
        finally:
            stop.set()
            thread.join(timeout=5)
            agent.close()
    assert not thread.is_alive()


def test_every_topic_at_its_rate_and_status_at_2hz(live):
    agent, client, _ = live
    topics = [
        TOPICS.COLOR,
        TOPICS.DEPTH,
        TOPICS.CAMERA_INFO,
        TOPICS.TF_STATIC,
        TOPICS.IMU,
        TOPICS.ODOM,
        TOPICS.CMD_APPLIED,
        TOPICS.STATUS,
    ]
    subs = {t.name: client.subscribe(t) for t in topics}
    time.sleep(0.5)
    start = {name: s.received for name, s in subs.items()}
    window = 2.0
    time.sleep(window)
    rates = {name: (s.received - start[name]) / window for name, s in subs.items()}
    for topic in topics:
        # real time on a shared 2-core machine: generous bounds, but rates, not just "something came"
        assert rates[topic.name] == pytest.approx(topic.rate_hz, rel=0.25), rates
    status = subs[TOPICS.STATUS.name].latest
    assert status.mode == "idle" and status.robot == "raicart" and not status.recording
    # wall-clock stamps: Foxglove shows real dates
    assert abs(status.header.stamp.sec - time.time()) < 5


def test_requests_get_ok_or_error_replies(live, tmp_path):
    agent, client, driver = live
    req = client.request
    r = req(SERVICES.SET_MODE, set_mode_request("navigate"))
    assert not r.ok and "no planner loaded" in r.message
    r = req(SERVICES.SET_MODE, set_mode_request("teleop"))
    assert not r.ok and "client" in r.message
    assert req(SERVICES.SET_MODE, set_mode_request("teleop", client="browser-1")).ok
    assert agent.mode.value == "teleop" and agent.gate.controller == "browser-1"
    assert req(SERVICES.GOAL, goal_request(3.0, 4.0)).ok
    r = req(SERVICES.GOAL, goal_request(float("nan"), 0.0))
    assert not r.ok and "finite" in r.message
    r = req(SERVICES.GOAL, goal_request(500.0, 0.0))
    assert not r.ok and "limit" in r.message
    assert req(SERVICES.RECORDING, recording_request(True, label="bus test")).ok
    assert not req(SERVICES.RECORDING, recording_request(True)).ok  # already recording
    time.sleep(0.5)
    assert req(SERVICES.RESET, reset_request(3)).ok and driver.resets == [3]
    time.sleep(0.3)
    assert req(SERVICES.ESTOP, empty_request()).ok
    r = req(SERVICES.SET_MODE, set_mode_request("idle"))
    assert not r.ok and "latched" in r.message
    assert req(SERVICES.RELEASE, empty_request()).ok and agent.mode.value == "idle"
    assert not req(SERVICES.RELEASE, empty_request()).ok
    r = req(SERVICES.RECORDING, recording_request(False))
    assert r.ok, r.message
    assert not req(SERVICES.RECORDING, recording_request(False)).ok
    # the reset split the recording: one file per world, both indexed
    index = json.loads((tmp_path / "index.json").read_text())
    assert [(e["world_seed"], e["ended_by"]) for e in index["episodes"]] == [(0, "world_reset"), (3, "operator")]
    for e in index["episodes"]:
        log = LogReader(tmp_path / e["file"])
        assert log.metadata.label == "bus test" and not log.truncated
        assert log.start_time > 1e9  # wall-clock epoch


def test_teleop_over_the_bus_deadman_and_rejections(live):
    agent, client, driver = live
    applied = []
    client.subscribe(TOPICS.CMD_APPLIED, lambda m: applied.append((time.monotonic(), m.drive.speed)))
    status = client.subscribe(TOPICS.STATUS)
    assert client.request(SERVICES.SET_MODE, set_mode_request("teleop", client="op")).ok
    pub = client.publisher(TOPICS.CMD_TELEOP)
    time.sleep(0.2)
    seq = 0
    for _ in range(30):  # 1.5 s at 20 Hz
        seq += 1
        pub.put(teleop_message(seq=seq, client="op", speed=1.0, steering=0.0, t=time.time()))
        time.sleep(0.05)
    last_sent = time.monotonic()
    assert driver.command.speed == pytest.approx(1.0)
    # bad ones from now on: none of them may keep the car going
    raw = client._session.declare_publisher(TOPICS.CMD_TELEOP.key())
    raw.put(b"\x00\x01garbage")
    pub.put(teleop_message(seq=seq + 1, client="op", speed=float("nan"), steering=0.0, t=time.time()))
    pub.put(teleop_message(seq=seq + 2, client="intruder", speed=2.0, steering=0.0, t=time.time()))
    pub.put(teleop_message(seq=seq, client="op", speed=2.0, steering=0.0, t=time.time()))  # repeated seq
    assert wait_for(lambda: any(t > last_sent and s == 0.0 for t, s in applied), timeout=2.0)
    first_zero = min(t for t, s in applied if t > last_sent and s == 0.0)
    assert first_zero - last_sent <= 0.5 + 0.05  # the deadman (plus loopback delivery)
    time.sleep(0.6)
    assert driver.command.speed == 0.0 and driver.v == 0.0
    assert wait_for(lambda: status.latest is not None and status.latest.rejected_commands >= 4, timeout=2.0)
    assert "deadman" in status.latest.faults and status.latest.controller == "op"
    assert all(s <= 1.0 + 1e-6 for _, s in applied)  # the 2 m/s commands were never applied
    raw.undeclare()


def test_agent_command_runs_and_shuts_down_cleanly_on_sigterm(tmp_path):
    endpoint = free_endpoint()
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "cropnav.robot_agent.agent_main",
            "--driver",
            "fake_driver:FakeDriver",
            "--listen",
            endpoint,
            "--record-dir",
            str(tmp_path),
            "--world-seed",
            "4",
            "--log-level",
            "WARNING",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    try:
        line = proc.stdout.readline()
        assert "listening on" in line, line
        with Bus(connect=[endpoint]) as client:
            status = client.subscribe(TOPICS.STATUS)
            assert wait_for(lambda: status.latest is not None, timeout=5)
            assert status.latest.world_seed == 4
            assert client.request(SERVICES.RECORDING, recording_request(True), timeout=5).ok
            time.sleep(1.0)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    (run_dir,) = tmp_path.iterdir()
    (episode,) = run_dir.glob("*.mcap")
    log = LogReader(episode)
    assert not log.truncated and log.end_metadata["ended_by"] == "shutdown"
    assert 0.8 <= log.duration <= 3.0 and log.metadata.world_seed == 4
    assert json.loads((run_dir / "index.json").read_text())["count"] == 1
