"""End to end on the real MuJoCo simulator (a short course, to keep the world build quick)."""

import functools
import threading
import time

import numpy as np
import pytest
from wire_helpers import free_endpoint, wait_for

from cropnav.robot_agent.agent import Agent, AgentConfig
from cropnav.robot_agent.collect import collect
from cropnav.robot_agent.modes import Mode
from cropnav.robot_agent.sim import CourseParams, SimDriver
from cropnav.robot_agent.wire import (
    SERVICES,
    TOPICS,
    Bus,
    LogReader,
    decode_color,
    decode_depth,
    set_mode_request,
    teleop_message,
)

pytestmark = pytest.mark.slow

SMALL = CourseParams(length=20.0, behind=3.0, margin=5.0)


@pytest.fixture(scope="module")
def sim():
    driver = SimDriver(world_seed=2, course_params=SMALL)
    yield driver
    driver.close()


def test_teleop_deadman_on_the_sim_car(sim, monkeypatch):
    sim.reset(seed=2)
    sent = []
    send = sim.send
    monkeypatch.setattr(sim, "send", lambda c: (sent.append((sim.time, c.speed)), send(c)))
    agent = Agent(sim, config=AgentConfig())
    assert agent.set_mode("teleop", client="op").ok
    last = None
    for seq in range(1, 21):  # 2 s at 1.5 m/s
        last = sim.time
        agent.offer_teleop(teleop_message(seq=seq, client="op", speed=1.5, steering=0.0, t=sim.time))
        agent.step()
    moving = sim.ground_truth().linear_velocity[0]
    assert moving > 0.8  # the car really drives
    speeds = []
    for _ in range(20):
        agent.step()
        speeds.append(sim.ground_truth().linear_velocity[0])
    first_stop = min(t for t, v in sent if t > last and v == 0.0)
    assert first_stop - last <= 0.5 + 1e-6
    assert all(v == 0.0 for t, v in sent if t >= first_stop)
    assert speeds[-1] < 0.1  # and the car has come to a stop 2 s later
    agent.close()


def test_collect_on_the_sim_records_every_topic_and_goes_on_after_resets(tmp_path):
    factory = functools.partial(SimDriver, course_params=SMALL)
    result = collect(
        tmp_path, episodes=2, seconds=2.0, world_seed=3, episodes_per_world=2, driver=factory, progress=False
    )
    idx = result.index
    assert idx["count"] == 2 and [e["world_seed"] for e in idx["episodes"]] == [3, 3]
    for e in idx["episodes"]:
        log = LogReader(tmp_path / e["file"])
        assert log.duration == pytest.approx(e["sim_seconds"], abs=0.011)
        assert e["ended_by"] in ("time_limit", "stuck", "collision", "flipped", "off_map")
        if e["ended_by"] == "time_limit":
            assert log.duration == pytest.approx(2.0, abs=0.011)
        counts = {}
        for m in log.messages():
            counts[m.topic] = counts.get(m.topic, 0) + 1
        n = e["frames"]
        assert counts["/raicart/camera/color/compressed"] == counts["/raicart/camera/depth/image"] == n
        assert counts["/raicart/imu"] == pytest.approx(10 * n, abs=2)
        assert counts["/raicart/odom"] == pytest.approx(3 * n, abs=2)
        color = next(log.messages(topics=["raicart/camera/color/compressed"])).decode()
        depth = next(log.messages(topics=["raicart/camera/depth/image"])).decode()
        assert decode_color(color).shape == (188, 336, 3) and decode_depth(depth).shape == (188, 336)
        assert np.isfinite(decode_depth(depth)).all() and decode_depth(depth).max() > 0.5
    assert result.realtime_factor > 0


def test_live_agent_on_the_sim_over_the_bus(sim, tmp_path):
    # The loop runs on this thread: the sim's GL context belongs to the thread that made it.
    sim.reset(seed=2)
    endpoint = free_endpoint()
    stop = threading.Event()
    seen = {}

    def operator(client):
        try:
            color = client.subscribe(TOPICS.COLOR)
            status = client.subscribe(TOPICS.STATUS)
            seen["frames"] = wait_for(lambda: color.received >= 5 and status.latest is not None, timeout=10)
            seen["shape"] = decode_color(color.latest).shape
            seen["teleop"] = client.request(SERVICES.SET_MODE, set_mode_request("teleop", client="op"))
            pub = client.publisher(TOPICS.CMD_TELEOP)
            for seq in range(1, 21):
                pub.put(teleop_message(seq=seq, client="op", speed=1.0, steering=0.0, t=time.time()))
                time.sleep(0.05)
            seen["moving"] = wait_for(lambda: status.latest.mode == "teleop" and status.latest.speed > 0.3, timeout=3)
            seen["deadman"] = wait_for(lambda: "deadman" in status.latest.faults, timeout=3)
            seen["navigate"] = client.request(SERVICES.SET_MODE, set_mode_request("navigate"))
        finally:
            stop.set()

    with Bus(listen=[endpoint]) as agent_bus, Bus(connect=[endpoint]) as client:
        agent = Agent(
            sim, bus=agent_bus, config=AgentConfig(record_dir=tmp_path, wall_stamps=True), clock=time.monotonic
        )
        thread = threading.Thread(target=operator, args=(client,), daemon=True)
        thread.start()
        try:
            agent.run(realtime=True, stop=stop, seconds=30)
        finally:
            agent.close()
        thread.join(timeout=5)
    assert seen["frames"] and seen["shape"] == (188, 336, 3)
    assert seen["teleop"].ok and seen["moving"] and seen["deadman"]
    assert not seen["navigate"].ok and "no planner loaded" in seen["navigate"].message
    assert agent.mode is Mode.TELEOP
