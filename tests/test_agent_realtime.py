"""A control loop that never waits (issue #14 item 5): planning off the 10 Hz loop.

The live agent plans on a worker thread (``AgentConfig.plan_in_background``):
the loop keeps ticking while a plan computes, e-stop and the deadman act at
the next tick, and a plan older than ``max_plan_age`` stops the car.
"""

import threading
import time

import pytest
from fake_driver import FakeDriver
from wire_helpers import free_endpoint

from cropnav.robot_agent.agent import Agent, AgentConfig, status_message
from cropnav.robot_agent.driver import Command
from cropnav.robot_agent.modes import Mode, PlanResult
from cropnav.robot_agent.wire import SERVICES, TOPICS, Bus, empty_request, set_mode_request, teleop_message


class SlowPlanner:
    """Plans at once the first time, then takes ``seconds`` (or until ``gate`` opens)."""

    name = "slow"
    period = 0.5

    def __init__(self, *, seconds: float = 2.0, gate: threading.Event | None = None, speed: float = 1.0):
        self.seconds, self.gate, self.speed = seconds, gate, speed
        self.calls = 0
        self.busy = threading.Event()

    def plan(self, observation):
        self.calls += 1
        if self.calls > 1:
            self.busy.set()
            if self.gate is not None:
                self.gate.wait(30.0)
            else:
                time.sleep(self.seconds)
            self.busy.clear()
        return PlanResult(commands=[Command(speed=self.speed, steering=0.0)] * 30)


class WallDriver(FakeDriver):
    """The fake car, noting the wall time of every command sent."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.sent_wall: list[tuple[float, Command]] = []

    def send(self, command: Command) -> None:
        self.sent_wall.append((time.monotonic(), command))
        super().send(command)


def _navigating(agent, driver):
    for _ in range(3):
        agent.step()
    assert agent.set_goal((40.0, 0.0, 0.0)).ok and agent.set_mode("navigate").ok


def test_a_plan_older_than_the_limit_stops_the_car_and_a_fresh_one_drives_again():
    gate = threading.Event()
    driver = FakeDriver()
    agent = Agent(driver, config=AgentConfig(plan_in_background=True, max_plan_age=1.0), planner=SlowPlanner(gate=gate))
    _navigating(agent, driver)
    deadline = time.monotonic() + 10
    while agent.navigator.plan is None:  # the first plan ends on the worker thread
        agent.step()
        time.sleep(0.01)
        assert time.monotonic() < deadline
    made = agent.navigator.plan_t
    speeds = []
    while driver.time < made + 2.0:  # the second plan never ends: the first one ages
        speeds.append((driver.time, agent.step().speed))
    assert agent.navigator.planning
    moving = [t for t, s in speeds if s > 0]
    assert moving and max(moving) <= made + 1.0 + 1e-6  # not driven on past the limit
    assert speeds[-1][1] == 0.0 and "plan_stale" in agent.faults
    s = status_message(agent, driver.time)
    assert s.plan_age == pytest.approx(driver.time - made, abs=0.11) and s.plan_age > 1.0
    gate.set()  # the plan ends: it is taken up and the car drives on
    deadline = time.monotonic() + 10
    while agent.step().speed == 0.0:
        time.sleep(0.01)
        assert time.monotonic() < deadline
    assert "plan_stale" not in agent.faults and agent.plan_age < 2.5
    agent.close()


def test_without_background_planning_the_loop_plans_inside_the_tick():
    driver = FakeDriver()
    planner = SlowPlanner(seconds=0.05)
    agent = Agent(driver, config=AgentConfig(), planner=planner)
    _navigating(agent, driver)
    agent.step()
    assert agent.navigator.plan is not None and agent.navigator.plan_t == pytest.approx(driver.time - 0.1)


def test_estop_and_deadman_act_within_a_tick_while_a_2s_plan_computes():
    endpoint = free_endpoint()
    driver = WallDriver()
    planner = SlowPlanner(seconds=2.0)
    config = AgentConfig(plan_in_background=True, wall_stamps=True, deadman=0.5)
    with Bus(listen=[endpoint]) as agent_bus, Bus(connect=[endpoint]) as client:
        agent = Agent(driver, bus=agent_bus, config=config, clock=time.monotonic, planner=planner)
        _navigating(agent, driver)
        stop = threading.Event()
        loop = threading.Thread(target=agent.run, kwargs={"stop": stop}, daemon=True)
        ticks: list[float] = []
        step = agent.step

        def noted_step():
            ticks.append(time.monotonic())
            return step()

        agent.step = noted_step
        loop.start()
        try:
            assert planner.busy.wait(10.0), "the second plan never started"
            t0 = time.monotonic()
            time.sleep(0.35)
            reply = client.request(SERVICES.ESTOP, empty_request())
            assert reply.ok, reply.message
            stops = [t for t, c in driver.sent_wall if t >= t0 + 0.35 and c.speed == 0.0]
            estop_latency = stops[0] - (t0 + 0.35)
            assert planner.busy.is_set()  # still planning
            assert agent.mode is Mode.ESTOP and estop_latency <= 0.1 + 0.03
            gaps = [b - a for a, b in zip(ticks, ticks[1:]) if a >= t0]
            assert gaps and max(gaps) < 0.2  # the loop kept ticking at 10 Hz
            # the deadman, while a plan still computes: teleop, one command, silence
            assert client.request(SERVICES.RELEASE, empty_request()).ok
            assert client.request(SERVICES.SET_MODE, set_mode_request("teleop", client="op")).ok
            pub = client.publisher(TOPICS.CMD_TELEOP)
            sent = time.monotonic()
            pub.put(teleop_message(seq=1, client="op", speed=1.0, steering=0.0, t=time.time()))
            time.sleep(1.0)
            moving = [t for t, c in driver.sent_wall if t > sent and c.speed > 0]
            assert moving, "the teleop command was never applied"
            assert max(moving) - sent <= 0.5 + 0.02  # nothing drove on past the deadman
        finally:
            stop.set()
            loop.join(5.0)
            agent.close()
