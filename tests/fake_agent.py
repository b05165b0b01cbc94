"""The real agent for the dashboard tests, over the light synthetic driver.

``FakeAgent`` runs :class:`robot_agent.agent.Agent` (its mode machine, teleop
gate, recording and bus adapter) as ``cropnav agent --driver synthetic``
does: a Bus listening on a free loopback port, ``wall_stamps``, the wall
clock's deadman, ``Agent.run`` in real time on its own thread. The driver is
:class:`robot_agent.synthetic_driver.SyntheticDriver` pinned to a fixed,
non-trivial pose (commands are taken, the car stays put), so that tests can
predict where things are in the image.

What the tests assert on comes from the real agent: its state (``mode``,
``goal``, ``recording``, ...) and, through :class:`RecordingBus` (the agent's
own Bus, which notes what passes through it), every request and teleop
command it was sent, the frames it published and its last plan. Plans come
from :class:`ArcPlanner`, a cheap fan of bicycle arcs, run by the agent's
navigate mode (:meth:`FakeAgent.fresh_plan`).
"""

from __future__ import annotations

import dataclasses
import math
import socket
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
from wire_helpers import free_endpoint, wait_for

from cropnav.planner.geometry import quat_to_matrix, yaw_of_quat
from cropnav.robot_agent.agent import Agent, AgentConfig
from cropnav.robot_agent.driver import Command
from cropnav.robot_agent.modes import Mode, Observation, PlanResult
from cropnav.robot_agent.synthetic_driver import PATH_HALF_WIDTH, SyntheticDriver
from cropnav.robot_agent.wire import SERVICES, TOPICS, Bus, plan_message

__all__ = ["ArcPlanner", "FakeAgent", "RecordingBus", "START_POSE", "running_dashboard", "free_port"]

START_POSE = (1.0, 2.0, 0.5)  # x, y, yaw in odom: not the identity, so frames matter
_LIVE: dict[str, FakeAgent] = {}  # endpoint -> the running FakeAgent (running_dashboard asks it for a plan)


# who holds control and who the agent is: the dashboards' own housekeeping (take, renew,
# release, the identity challenge), noted apart from the requests a browser causes
HOUSEKEEPING = (SERVICES.CONTROL.name, SERVICES.IDENTIFY.name)


@dataclasses.dataclass
class Received:
    """What the agent was sent, in order of arrival: ``requests`` the driving ones
    and e-stops, ``control`` the srv/control and srv/identify ones."""

    requests: list[tuple[str, Any]] = dataclasses.field(default_factory=list)
    teleop: list[Any] = dataclasses.field(default_factory=list)
    control: list[tuple[str, Any]] = dataclasses.field(default_factory=list)

    def of(self, service_name: str) -> list[Any]:
        return [m for s, m in self.requests if s == service_name]


class RecordingBus(Bus):
    """The agent's Bus, noting what passes through it: each request (once the
    agent has answered it), each teleop command as it arrives, how many colour
    frames were published and the last plan."""

    def __init__(self, endpoint: str):
        super().__init__(listen=[endpoint])
        self.lock = threading.Lock()
        self.received = Received()
        self.frames_published = 0
        self.last_plan: Any = None

    def serve(self, service, handler, *, signed=False):
        def noted(request: Any, *signature: Any):
            reply = handler(request, *signature)  # the agent's loop answers it at its next tick
            with self.lock:  # noted once answered, so a test that saw it sees its effect too
                where = self.received.control if service.name in HOUSEKEEPING else self.received.requests
                where.append((service.name, request))
            return reply

        return super().serve(service, noted, signed=signed)

    def subscribe(self, topic, callback=None, *, signed=False):
        if topic is not TOPICS.CMD_TELEOP or callback is None:
            return super().subscribe(topic, callback, signed=signed)

        def noted(message: Any, *signature: Any) -> None:
            with self.lock:
                self.received.teleop.append(message)
            callback(message, *signature)

        return super().subscribe(topic, noted, signed=signed)

    def publisher(self, topic):
        pub = super().publisher(topic)
        if topic in (TOPICS.COLOR, TOPICS.PLAN):
            put = pub.put

            def noted(message: Any) -> None:
                put(message)
                with self.lock:
                    if topic is TOPICS.PLAN:
                        self.last_plan = message
                    else:
                        self.frames_published += 1

            pub.put = noted
        return pub


class ArcPlanner:
    """A cheap planner for the tests: K constant-command bicycle arcs from the
    pose (a fan of steering angles at one speed), with four sub-costs (goal
    distance, bumpiness off the straw path, roll, height); the cheapest is
    driven. Its Plan message is what the overlay tests project."""

    name = "arcs"
    period = 0.5

    def __init__(
        self, *, num_samples: int = 16, horizon: int = 10, dt: float = 0.3, speed: float = 1.2, wheelbase: float = 0.5
    ):
        self.K, self.H, self.dt, self.speed, self.wheelbase = num_samples, horizon, dt, speed, wheelbase

    def plan(self, observation: Observation) -> PlanResult:
        K, H, dt = self.K, self.H, self.dt
        max_steering = observation.limits.max_steering
        steer = np.linspace(-max_steering, max_steering, K)
        speed = np.full(K, self.speed)
        pos = np.zeros((K, H, 3), np.float32)
        ori = np.zeros((K, H, 3), np.float32)
        x, y, yaw = np.zeros(K), np.zeros(K), np.zeros(K)
        for h in range(H):
            x = x + speed * np.cos(yaw) * dt
            y = y + speed * np.sin(yaw) * dt
            yaw = yaw + speed / self.wheelbase * np.tan(steer) * dt
            pos[:, h, 0], pos[:, h, 1] = x, y
            ori[:, h, 2] = yaw
        pose = observation.pose
        p0 = np.zeros(3) if pose is None else np.asarray(pose.position, float)
        yaw0 = 0.0 if pose is None else yaw_of_quat(pose.orientation)
        c, s = math.cos(yaw0), math.sin(yaw0)
        d = np.asarray(observation.goal, float) - p0
        goal_base = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]])
        odom_y = p0[1] + s * pos[..., 0] + c * pos[..., 1]
        bump = (0.05 + 0.8 * np.clip(np.abs(odom_y) - PATH_HALF_WIDTH, 0, None)).astype(np.float32)
        costs = np.stack(
            [
                np.hypot(pos[:, -1, 0] - goal_base[0], pos[:, -1, 1] - goal_base[1]),
                2.0 * bump.mean(axis=1),
                0.1 * np.abs(ori[:, -1, 0]),
                0.05 * np.abs(pos[:, -1, 2]),
            ],
            axis=1,
        )
        commands = np.stack([np.repeat(speed[:, None], H, 1), np.repeat(steer[:, None], H, 1)], axis=-1)
        chosen = int(np.argmin(costs.sum(axis=1)))
        message = plan_message(
            t=observation.stamp,
            model=self.name,
            dt=dt,
            positions=pos,
            orientations=ori,
            bumpiness=bump,
            commands=commands,
            cost_names=("goal", "bumpy", "ori", "z"),
            costs=costs,
            chosen=chosen,
            goal=goal_base,
            latency=0.01,
        )
        drive = Command(speed=float(speed[chosen]), steering=float(steer[chosen]))
        return PlanResult(commands=[drive] * H, command_dt=dt, message=message)


class PinnedDriver(SyntheticDriver):
    """The synthetic driver at START_POSE, still; ``reset_error`` makes a
    world reset fail with that message (the agent must say why)."""

    def __init__(self, **kw: Any):
        kw.setdefault("start_pose", START_POSE)
        kw.setdefault("move", False)
        super().__init__(**kw)
        self.reset_error: str | None = None

    def reset(self, *, seed: int | None = None) -> None:
        if self.reset_error is not None:
            raise RuntimeError(self.reset_error)
        super().reset(seed=seed)


class FakeAgent:
    """The real Agent on :class:`RecordingBus` over a :class:`PinnedDriver`, run
    as ``cropnav agent`` runs it; the helpers the dashboard's tests need."""

    rate_hz = 10.0  # the agent's tick, and its camera's rate

    def __init__(self, endpoint: str | None = None, *, num_samples: int = 16, deadman: float = 0.5):
        self.endpoint = endpoint or free_endpoint()
        self.deadman_s = deadman
        self._records = tempfile.TemporaryDirectory(prefix="cropnav-fake-agent-")
        self.bus = RecordingBus(self.endpoint)
        self.driver = PinnedDriver(realtime=True)
        self.camera = self.driver.camera
        self.start_pose = self.driver.start_pose
        self.planner = ArcPlanner(num_samples=num_samples)
        self.agent: Agent | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    # --- life -----------------------------------------------------------------------

    def _run(self) -> None:
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self.agent.run, kwargs=dict(realtime=True, stop=self._stop), name="agent-under-test", daemon=True
        )
        self._thread.start()

    def _halt(self) -> None:
        """Stop the loop (the agent stays open): its methods may then be called here."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(10)
            assert not self._thread.is_alive(), "the agent's loop did not stop"
            self._thread = None

    def start(self) -> FakeAgent:
        # as robot_agent.agent_main builds and runs a live (not lockstep) agent
        config = AgentConfig(record_dir=self._records.name, deadman=self.deadman_s, wall_stamps=True, write_index=True)
        self._defaults = dataclasses.replace(config)
        self.agent = Agent(self.driver, bus=self.bus, config=config, clock=time.monotonic, planner=self.planner)
        _LIVE[self.endpoint] = self
        self._run()
        return self

    def close(self) -> None:
        _LIVE.pop(self.endpoint, None)
        self._halt()
        if self.agent is not None:
            self.agent.close()
        self.bus.close()
        self._records.cleanup()

    def __enter__(self) -> FakeAgent:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def clear(self, **config: Any) -> None:
        """Forget what was received and put the agent back in its start state
        (idle, no goal, no controller, not recording, world 0, the start pose),
        through its own requests. ``config``: AgentConfig fields that differ
        until the next clear (e.g. ``record_dir=None``)."""
        self._halt()
        agent = self.agent
        agent.config = dataclasses.replace(self._defaults, **config)
        if agent.mode is not Mode.IDLE:
            agent.estop("test reset")  # leaves any mode, ends a collect episode, revokes teleop control
        if agent.mode is Mode.ESTOP:
            assert agent.release().ok
        if agent.recording:
            assert agent.stop_recording().ok
        agent.goal = None  # no request clears a goal
        agent.control.release()  # nobody holds control (a dashboard takes it afresh)
        self.driver.reset_error = None
        assert agent.reset_world(0).ok
        with self.bus.lock:
            self.bus.received.requests.clear()
            self.bus.received.teleop.clear()
            self.bus.received.control.clear()
        self._run()

    def fresh_plan(self) -> Any:
        """A new plan on the wire: the agent navigates for a tick towards a goal
        8 m ahead, then idles without a goal (no plans until the next call, so a
        test may move the car under the last one). Returns it."""
        self._halt()
        agent, before = self.agent, self.bus.last_plan
        agent.step()  # a pose first: the goal is given in base_link
        assert agent.set_goal((8.0, 0.0, 0.0), frame_id="base_link").ok
        assert agent.set_mode("navigate").ok
        agent.step()
        assert self.bus.last_plan is not before, "the agent published no plan"
        assert agent.set_mode("idle").ok
        agent.goal = None
        self._run()
        return self.bus.last_plan

    # --- the real agent's state -------------------------------------------------------

    @property
    def mode(self):  # a robot_agent.modes.Mode, a str: compares equal to "idle", ...
        return self.agent.mode

    @property
    def goal(self) -> np.ndarray | None:
        return self.agent.goal

    @property
    def recording(self) -> bool:
        return self.agent.recording

    @property
    def episodes(self) -> list:
        return self.agent.episodes

    @property
    def world_seed(self) -> int:
        return self.agent.world_seed

    @property
    def controller(self) -> str:
        return self.agent.gate.controller

    @property
    def command(self) -> Command:
        """The command the agent last sent to the driver."""
        return self.driver.command

    # --- what it got and sent -----------------------------------------------------------

    @property
    def received(self) -> Received:
        return self.bus.received

    @property
    def last_plan(self) -> Any:
        return self.bus.last_plan

    @property
    def frames_published(self) -> int:
        return self.bus.frames_published

    def requests(self, service_name: str) -> list[Any]:
        with self.bus.lock:
            return self.bus.received.of(service_name)

    def teleops(self) -> list[Any]:
        with self.bus.lock:
            return list(self.bus.received.teleop)

    def wait_request(self, service_name: str, count: int = 1, timeout: float = 5.0) -> list[Any]:
        assert wait_for(lambda: len(self.requests(service_name)) >= count, timeout), (
            f"agent got {len(self.requests(service_name))} {service_name} requests, expected {count}; "
            f"all: {[s for s, _ in self.received.requests]}"
        )
        return self.requests(service_name)

    # --- geometry the tests predict with ---------------------------------------------

    def odom_from_base(self, p_base: np.ndarray) -> np.ndarray:
        x, y, yaw = self.start_pose
        R = quat_to_matrix(np.array([0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)]))
        return R @ np.asarray(p_base, float) + np.array([x, y, 0.0])

    def wait_frames(self, n: int = 3, timeout: float = 5.0) -> None:
        start = self.frames_published
        assert wait_for(lambda: self.frames_published >= start + n, timeout)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def running_dashboard(
    endpoint: str, *, wait_camera: bool = True, bind: str = "127.0.0.1", **kw: Any
) -> Iterator[tuple[str, Any]]:
    """The real app under a real uvicorn on a free 127.0.0.1 port, in a thread.
    Yields (base URL, app) once it serves (and, by default, knows the camera).
    ``bind="0.0.0.0"``: the "beyond loopback" server (clients still use 127.0.0.1)."""
    import httpx
    import uvicorn

    from cropnav.dashboard.server import create_app

    app = create_app(connect=endpoint, **kw)
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host=bind, port=port, log_level="warning", ws_max_size=1 << 20))
    thread = threading.Thread(target=server.run, name="dashboard-under-test", daemon=True)
    thread.start()
    base = f"http://127.0.0.1:{port}"
    try:
        assert wait_for(lambda: server.started, 20), "the dashboard did not start"
        if wait_camera:
            auth = {"Authorization": f"Bearer {kw['token']}"} if kw.get("token") else {}

            def state() -> dict:
                return httpx.get(base + "/api/state", timeout=2, headers=auth).json()

            assert wait_for(lambda: state()["camera"] is not None and state()["status"] is not None, 10, 0.1), (
                "the dashboard got no camera or status from the agent"
            )
            if not state()["has_plan"] and endpoint in _LIVE:
                _LIVE[endpoint].fresh_plan()  # the agent plans only while it navigates
            assert wait_for(lambda: state()["has_plan"], 10, 0.1), "the dashboard got no plan from the agent"
        yield base, app
    finally:
        server.should_exit = True
        thread.join(15)
