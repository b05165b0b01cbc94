"""A fake agent for the dashboard tests: the wire interface only.

``FakeAgent`` is :class:`dashboard.synthetic.SyntheticAgent` (a Bus listening
on a free loopback port, publishing synthetic camera frames at 10 Hz with
depth, camera_info and tf_static via ``reading_messages``, odometry, IMU,
AgentStatus and Plan messages with K trajectories, and serving every request
of ``SERVICES`` with the agent's rules), pinned to a fixed, non-trivial pose
so that tests can predict where things are, with helpers to wait for and
clear what it received.
"""

from __future__ import annotations

import socket
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from dashboard.synthetic import SyntheticAgent
from planner.geometry import quat_to_matrix

from wire_helpers import free_endpoint, wait_for

__all__ = ["FakeAgent", "START_POSE", "running_dashboard", "free_port"]

START_POSE = (1.0, 2.0, 0.5)  # x, y, yaw in odom: not the identity, so frames matter


class FakeAgent(SyntheticAgent):
    def __init__(self, endpoint: str | None = None, **kw: Any):
        kw.setdefault("start_pose", START_POSE)
        kw.setdefault("move", False)  # a still robot: projections stay put
        kw.setdefault("num_samples", 16)
        super().__init__(endpoint or free_endpoint(), **kw)

    # --- what it got ----------------------------------------------------------------

    def requests(self, service_name: str) -> list[Any]:
        with self.lock:
            return self.received.of(service_name)

    def teleops(self) -> list[Any]:
        with self.lock:
            return list(self.received.teleop)

    def wait_request(self, service_name: str, count: int = 1, timeout: float = 5.0) -> list[Any]:
        assert wait_for(lambda: len(self.requests(service_name)) >= count, timeout), (
            f"agent got {len(self.requests(service_name))} {service_name} requests, expected {count}; "
            f"all: {[s for s, _ in self.received.requests]}"
        )
        return self.requests(service_name)

    def clear(self) -> None:
        """Forget what was received and put the agent back in its start state."""
        with self.lock:
            self.received.requests.clear()
            self.received.teleop.clear()
            self.refuse.clear()
            self.pause_replies = False
            self.mode = "idle"
            self.controller = ""
            self.goal = None
            self.recording = False
            self.x, self.y, self.yaw = self.start_pose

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
def running_dashboard(endpoint: str, *, wait_camera: bool = True, bind: str = "127.0.0.1", **kw: Any) -> Iterator[tuple[str, Any]]:
    """The real app under a real uvicorn on a free 127.0.0.1 port, in a thread.
    Yields (base URL, app) once it serves (and, by default, knows the camera).
    ``bind="0.0.0.0"``: the "beyond loopback" server (clients still use 127.0.0.1)."""
    import httpx
    import uvicorn

    from dashboard.server import create_app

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

            def ready() -> bool:
                state = httpx.get(base + "/api/state", timeout=2, headers=auth).json()
                return state["camera"] is not None and state["has_plan"] and state["status"] is not None
            assert wait_for(ready, 10, 0.1), "the dashboard got no camera, plan or status from the agent"
        yield base, app
    finally:
        server.should_exit = True
        thread.join(15)
