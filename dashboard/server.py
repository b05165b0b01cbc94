"""`cropnav dashboard`: the browser dashboard's server (FastAPI + uvicorn).

It talks to the agent only over Zenoh (``robot_agent.wire.Bus``): topics come
in through :class:`dashboard.live.LiveState` and go out to every browser over
one WebSocket (``/ws``); the browser's requests come in over REST, are
validated (:mod:`dashboard.requests`) and forwarded as the wire's requests,
whose replies pass through: ok -> 200, refused -> 409 with the agent's
message, no answer -> 503. See docs/DASHBOARD.md for the protocol.

Only one browser holds control at a time: ``/api/control/take`` answers it
with a capability (a secret never shown to other clients) that every request
with authority must carry (``X-Control``); the others watch, and any of them
may press e-stop. Control goes when its holder's page closes or it releases
it. The whole app sits behind :mod:`dashboard.http_guard`'s entrance (token
beyond loopback). See docs/SAFETY.md.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import math
import os
import secrets
import threading
import time
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from fastapi import FastAPI, Header, HTTPException, Query, WebSocket, WebSocketDisconnect
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles

from cropnav.robot_agent.wire import (
    DEFAULT_ENDPOINT,
    FROM_ENV,
    INVALID_CAPABILITY,
    SERVICES,
    TOPICS,
    BusSecretError,
    Reply,
    check_endpoints,
    control_request,
    empty_request,
    goal_request,
    recording_request,
    reset_request,
    set_mode_request,
    teleop_message,
)
from cropnav.robot_agent.wire import bus_secret as read_bus_secret

from .http_guard import (
    ConnectionLimits,
    add_entrance_args,
    allowed_hosts_for,
    entrance_from_args,
    guard,
    is_loopback,
    run_server,
)
from .live import GoalError, Hub, LiveState
from .requests import (
    MAX_GOAL_COORD,
    CollectionBody,
    EmptyBody,
    GoalBody,
    ModeRequest,
    PlotBody,
    RecordingBody,
    ResetBody,
    TeleopBody,
    WaypointIndexBody,
    valid_client,
)
from .topics import message_tree, numeric_paths
from .waypoints import Waypoint, WaypointQueue

__all__ = ["create_app", "main", "Control", "STATIC_DIR"]

log = logging.getLogger(__name__)

STATIC_DIR = Path(os.environ.get("CROPNAV_STATIC") or str(resources.files("cropnav.static")))  # package data
RESET_TIMEOUT_S = 30.0  # building a new simulated world takes seconds
CONTROL_LEASE_S = 5.0  # a holder with no page open keeps control this long after its last request
AGENT_SILENT_S = 2.0  # no status for this long: control requests get 503
HEARTBEAT_S = 3.0  # an idle holder's dashboard sends a zero this often, so the agent keeps it as controller


class Control:
    """Which browser may drive, and its capability. Thread-safe.

    ``holder`` is the holder's public client id (shown to everyone); the
    capability, returned only to the holder by :meth:`grant`, is what proves
    it. ``seq`` is the last browser seq accepted under this capability: a new
    take starts it afresh. ``teleop`` says whether the agent has this
    dashboard as its teleop controller now (a mode change or an e-stop ends it)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.take_lock = threading.Lock()  # one take at a time (it waits for the agent)
        self.holder: str | None = None
        self.since: float | None = None
        self.capability: str | None = None
        self.seq: int | None = None
        self.teleop = False
        self.slots: set[Any] = set()  # the holder's page(s): WebSockets that showed the capability
        self.last_seen = -math.inf
        self.last_publish = -math.inf
        # this dashboard's own capability at the agent (srv/control): it signs what it sends there;
        # browsers never see it
        self.agent_cap: str | None = None
        self.last_signed = -math.inf  # when something signed with it last went to the agent

    def check(self, capability: str | None) -> bool:
        cap = self.capability
        return bool(capability) and cap is not None and secrets.compare_digest(str(capability).encode(), cap.encode())

    def alive(self) -> bool:
        return bool(self.slots) or time.monotonic() - self.last_seen < CONTROL_LEASE_S

    def holder_alive(self) -> str | None:
        with self.lock:
            if self.holder is not None and not self.alive():
                self._clear()
            return self.holder

    def grant(self, client: str, *, teleop: bool, keep_slots: bool = False) -> str:
        with self.lock:
            self.holder = client
            self.since = time.time()
            self.capability = secrets.token_urlsafe(32)
            self.seq = None
            self.teleop = teleop
            if not keep_slots:
                self.slots = set()
            self.last_seen = time.monotonic()
            return self.capability

    def _clear(self) -> None:
        self.holder, self.since, self.capability, self.seq, self.teleop = None, None, None, None, False
        self.slots = set()
        self.last_seen = -math.inf

    def set(self, client: str | None) -> None:
        """Free control (``None``); tests use it to start clean."""
        with self.lock:
            if client is None:
                self._clear()
            else:
                self.holder, self.since = client, time.time()

    def seen(self) -> None:
        with self.lock:
            self.last_seen = time.monotonic()

    def as_dict(self) -> dict[str, Any]:
        return {"type": "control", "holder": self.holder, "since": self.since}


def _reply_response(reply: Reply, **extra: Any) -> JSONResponse:
    if reply.ok:
        return JSONResponse({"ok": True, "message": reply.message, **extra})
    if reply.message.startswith("no reply from"):
        return JSONResponse({"ok": False, "detail": f"no reply from agent: {reply.message}"}, status_code=503)
    if reply.message.startswith("error from") and "timeout" in reply.message.lower():
        return JSONResponse(
            {"ok": False, "detail": f"the agent did not answer in time: {reply.message}"}, status_code=504
        )
    return JSONResponse({"ok": False, "detail": reply.message or "refused by the agent"}, status_code=409)


def create_app(
    *,
    connect: str | list[str] = DEFAULT_ENDPOINT,
    robot: str = "raicart",
    viser_port: int | None = None,
    static_dir: str | os.PathLike | None = None,
    request_timeout: float = 2.0,
    allowed_hosts: list[str] | None = None,
    token: str | None = None,
    secure: bool = False,
    max_ws_clients: int = 32,
    max_ws_per_address: int = 8,
    bus_secret: str | None = FROM_ENV,
) -> FastAPI:
    """The dashboard app. The bus session opens when the app starts (lifespan).

    ``viser_port``: serve the 3D scene with viser on 127.0.0.1 at that port
    (0 = any free port; None = no 3D scene), reached through ``/scene/``.
    ``allowed_hosts``: the Host names the app answers (default the loopback
    names; ``["*"]`` for any, with a token only). ``token``: the entrance's
    secret (None: none needed, for loopback). WebSockets (``/ws`` and the
    scene's together) are capped at ``max_ws_clients``, ``max_ws_per_address``
    from one address. ``bus_secret``: the bus's (the environment's by default;
    required for an agent beyond loopback).
    """
    static = Path(static_dir) if static_dir else STATIC_DIR
    hub = Hub()
    control = Control()
    limits = ConnectionLimits(total=max_ws_clients, per_address=max_ws_per_address)
    wire_client = "dash-" + secrets.token_hex(6)  # this dashboard, as the agent's teleop controller

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        hub.bind(asyncio.get_running_loop())
        live = await asyncio.to_thread(LiveState, connect=connect, robot=robot, hub=hub, secret=bus_secret)
        app.state.live = live
        app.state.teleop_pub = live.bus.publisher(TOPICS.CMD_TELEOP)

        def waypoints_changed(message: dict[str, Any]) -> None:
            queue = app.state.waypoints
            with live.lock:
                live.waypoints = [w.point for w in queue.items]
            hub.post("waypoints", message)

        app.state.waypoints = WaypointQueue(
            send=lambda w: _send_waypoint(app, w),
            changed=waypoints_changed,
            notify=lambda level, text: hub.post("notice", {"type": "notice", "level": level, "text": text}),
            may_continue=lambda: control.holder_alive() is not None,
            event=lambda e: live.post_event(e),
        )
        live.event_listeners.append(app.state.waypoints.on_status)
        scene = None
        if viser_port is not None:
            from .scene import Scene

            scene = await asyncio.to_thread(Scene, live, port=viser_port, on_goal=lambda p: _scene_goal(app, p))
            scene.start()
        app.state.scene = scene
        tasks = [asyncio.create_task(_periodic(app))]
        try:
            yield
        finally:
            for task in tasks:
                task.cancel()
            for task in tasks:
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task
            if scene is not None:
                await asyncio.to_thread(scene.close)
            if control.agent_cap is not None:  # let another dashboard take control at once
                with contextlib.suppress(Exception):
                    await asyncio.to_thread(release_agent)
            await asyncio.to_thread(live.close)

    app = FastAPI(
        title="cropnav dashboard",
        lifespan=lifespan,
        docs_url="/api/docs",
        redoc_url=None,
        openapi_url="/api/openapi.json",
    )
    if token is None and allowed_hosts and "*" in allowed_hosts:
        raise ValueError("answering any Host needs a token: without one a DNS-rebinding page could drive the robot")
    guard(app, allowed_hosts=allowed_hosts, require_client_id=True, token=token, secure=secure)

    from .scene import mount_scene_proxy

    mount_scene_proxy(app, lambda: getattr(app.state, "scene", None), limits=limits)

    app.state.hub = hub
    app.state.control = control
    app.state.limits = limits
    app.state.wire_client = wire_client
    app.state.robot = robot
    app.state.request_timeout = request_timeout
    app.state.cpu0 = (time.process_time(), time.monotonic())

    def live_of() -> LiveState:
        live = getattr(app.state, "live", None)
        if live is None:
            raise HTTPException(503, "the dashboard is starting")
        return live

    def agent_request(service, message, timeout: float | None = None) -> Reply:
        """A request to the agent, signed with this dashboard's capability if it holds one.
        Only the verified agent is asked (e-stop goes to whoever answers: stopping is always safe)."""
        live = live_of()
        if service is not SERVICES.ESTOP and live.identity["state"] != "waiting":  # waiting: nobody to tell
            refusal = live.identity_refusal()
            if refusal is not None:
                raise HTTPException(503, refusal)
        cap = control.agent_cap
        reply = live.bus.request(service, message, timeout=timeout or app.state.request_timeout, capability=cap)
        if cap is not None:
            control.last_signed = time.monotonic()
        return reply

    def take_agent() -> Reply:
        """Take control at the agent (afresh, if this dashboard holds it: signed with the old capability)."""
        reply = agent_request(SERVICES.CONTROL, control_request("take", client=wire_client))
        if reply.ok and reply.data:
            control.agent_cap = reply.data
            control.last_signed = time.monotonic()
        return reply

    def release_agent() -> None:
        if control.agent_cap is not None:
            agent_request(SERVICES.CONTROL, control_request("release"))
            control.agent_cap = None

    def ask(service, message, timeout: float | None = None) -> Reply:
        reply = agent_request(service, message, timeout)
        if not reply.ok and reply.message.startswith(INVALID_CAPABILITY) and control.holder_alive() is not None:
            # the agent no longer knows our capability (it restarted): take control again, once
            if take_agent().ok:
                reply = agent_request(service, message, timeout)
        return reply

    def renew_agent() -> None:
        """Keep this dashboard the agent's controller while its browser holds control."""
        if control.agent_cap is None:
            return
        reply = agent_request(SERVICES.CONTROL, control_request("renew"))
        if not reply.ok and reply.message.startswith(INVALID_CAPABILITY):
            control.agent_cap = None
            take_agent()

    def client_of(x_client_id: str | None) -> str:
        client = valid_client(x_client_id)
        if client is None:
            raise HTTPException(400, "missing or malformed X-Client-Id header (4-64 letters, digits, - or _)")
        return client

    def broadcast_control() -> None:
        hub.post("control", control.as_dict())

    # The seq on the wire is the dashboard's own counter (it starts from the
    # clock, so it keeps increasing across dashboard restarts); the browser's
    # seq only orders its holder's requests, and starts afresh with each take.
    wire = {"seq": int(time.time() * 20) % (2**31)}
    seq_lock = threading.Lock()

    def publish_teleop(speed: float, steering: float) -> None:
        with seq_lock:
            wire["seq"] += 1
            seq = wire["seq"]
        control.last_publish = time.monotonic()
        app.state.teleop_pub.put(
            teleop_message(seq=seq, client=wire_client, speed=speed, steering=steering, t=time.time()),
            capability=control.agent_cap,  # signed: the agent obeys only its controller's commands
        )
        if control.agent_cap is not None:
            control.last_signed = control.last_publish

    def zero_teleop(client: str | None = None) -> None:
        with contextlib.suppress(Exception):
            publish_teleop(0.0, 0.0)

    def require_holder(capability: str | None, what: str) -> str:
        """The holder's client id if ``capability`` is the current one, else 409."""
        holder = control.holder_alive()
        if holder is not None and control.check(capability):
            control.seen()
            return holder
        if holder is None:
            raise HTTPException(409, f"take control first: only the browser holding control may {what}")
        raise HTTPException(409, f"control is held by another browser ({holder[:8]}): only it may {what}")

    def require_agent() -> LiveState:
        live = live_of()
        refusal = live.identity_refusal()
        if refusal is not None and live.identity["state"] == "refused":
            raise HTTPException(503, refusal)
        age = live.agent_age()
        if age > AGENT_SILENT_S:
            said = "nothing heard from it yet" if math.isinf(age) else f"nothing heard from it for {age:.1f} s"
            raise HTTPException(503, f"no agent answers ({said}): nothing was sent")
        return live

    def free_control(reason: str | None = None) -> None:
        """Control goes: a zero first, and the agent leaves teleop if it was ours."""
        queue = getattr(app.state, "waypoints", None)
        if queue is not None:
            queue.stop("control was released")
        had_teleop = control.teleop
        if control.holder is not None and had_teleop:
            zero_teleop()
        control.set(None)
        broadcast_control()
        if had_teleop:
            with contextlib.suppress(Exception):
                ask(SERVICES.SET_MODE, set_mode_request("idle", client=wire_client))
        with contextlib.suppress(Exception):
            release_agent()
        if reason:
            hub.post("notice", {"type": "notice", "level": "info", "text": reason})

    app.state.free_control = free_control
    app.state.ask = ask
    app.state.renew_agent = renew_agent
    app.state.release_agent = release_agent
    app.state.publish_teleop = publish_teleop
    app.state.zero_teleop = zero_teleop
    app.state.broadcast_control = broadcast_control

    # --- pages ------------------------------------------------------------------

    @app.get("/", include_in_schema=False)
    async def index() -> FileResponse:
        return FileResponse(static / "index.html", headers={"Cache-Control": "no-store"})

    if static.is_dir():
        app.mount("/static", StaticFiles(directory=static), name="static")
    else:
        log.warning("static directory %s not found: the page will not load", static)

    @app.get("/api/config")
    async def config() -> dict[str, Any]:
        scene = getattr(app.state, "scene", None)
        live = live_of()
        return {
            "robot": robot,
            "viser_port": scene.port if scene is not None else None,
            "camera": live.camera_json(),
            "limits": {"max_goal_coord": MAX_GOAL_COORD},
        }

    @app.get("/api/state")
    async def state() -> dict[str, Any]:
        live = live_of()
        out = live.summary()
        out["control"] = control.as_dict()
        return out

    @app.get("/api/debug/cpu")
    async def debug_cpu() -> dict[str, Any]:
        """Cumulative CPU seconds of this process (all threads) and a monotonic
        clock: the difference of two readings is the CPU use meanwhile."""
        t = os.times()
        return {
            "process_time": time.process_time(),
            "user": t.user,
            "system": t.system,
            "monotonic": time.monotonic(),
            "threads": threading.active_count(),
            "clients": [
                {
                    "client": s.client,
                    "sent_frames": s.sent_frames,
                    "dropped_frames": s.dropped_frames,
                    "depth": s.want_depth,
                }
                for s in list(hub.slots)
            ],
        }

    # --- requests to the agent -------------------------------------------------------

    Cap = Header(default=None, alias="X-Control", description="the capability /api/control/take returned")

    @app.post("/api/mode")
    def set_mode(body: ModeRequest, x_control: str | None = Cap) -> JSONResponse:
        require_holder(x_control, "change the mode")
        if body.mode == "teleop":
            reply = ask(SERVICES.SET_MODE, set_mode_request("teleop", client=wire_client))
            if reply.ok:
                control.teleop = True
            return _reply_response(reply, mode=body.mode)
        if control.teleop:
            zero_teleop()
        reply = ask(SERVICES.SET_MODE, set_mode_request(body.mode, client=wire_client))
        if reply.ok:
            control.teleop = False
        return _reply_response(reply, mode=body.mode)

    @app.post("/api/control/take")
    def take_control(x_client_id: str | None = Header(default=None), x_control: str | None = Cap) -> JSONResponse:
        """Take control (or, for its holder, take it afresh: a new capability, seq from 0)."""
        client = client_of(x_client_id)
        with control.take_lock:
            holder = control.holder_alive()
            mine = holder is not None and control.check(x_control)
            if holder is not None and not mine:
                raise HTTPException(409, f"control is held by another browser ({holder[:8]}); it must release it first")
            live = live_of()
            reply = take_agent()  # the agent's own grant: one controller per agent, however many dashboards
            if not reply.ok:
                return _reply_response(reply, holder=control.holder)
            status = live.status_json or {}
            if status.get("connected") and status.get("mode") == "estop" and live.agent_age() <= AGENT_SILENT_S:
                # the agent takes no teleop while latched: hold control to release it
                cap = control.grant(client, teleop=False, keep_slots=mine)
                broadcast_control()
                return JSONResponse(
                    {
                        "ok": True,
                        "message": "control taken; the e-stop is latched: release it to drive",
                        "holder": client,
                        "capability": cap,
                    }
                )
            reply = ask(SERVICES.SET_MODE, set_mode_request("teleop", client=wire_client))
            if not reply.ok:
                return _reply_response(reply, holder=control.holder)
            cap = control.grant(client, teleop=True, keep_slots=mine)
            broadcast_control()
        return JSONResponse({"ok": True, "message": reply.message, "holder": client, "capability": cap})

    @app.post("/api/control/release")
    def release_control(x_control: str | None = Cap) -> JSONResponse:
        require_holder(x_control, "release control")
        had_teleop = control.teleop
        if had_teleop:
            zero_teleop()
        control.set(None)
        broadcast_control()
        app.state.waypoints.stop("control was released")
        if not had_teleop:
            with contextlib.suppress(Exception):
                release_agent()
            return JSONResponse({"ok": True, "message": "control released", "holder": None})
        reply = ask(SERVICES.SET_MODE, set_mode_request("idle", client=wire_client))
        with contextlib.suppress(Exception):
            release_agent()
        return _reply_response(reply, holder=None)

    @app.post("/api/teleop")
    async def teleop(body: TeleopBody, x_control: str | None = Cap) -> JSONResponse:
        require_agent()  # no agent: 503, whoever asks
        require_holder(x_control, "drive")
        with seq_lock:
            last = control.seq
            if last is not None and body.seq <= last:
                raise HTTPException(
                    409, f"stale teleop command: seq {body.seq} after {last} (take control again to start afresh)"
                )
            control.seq = body.seq
        if not control.teleop and body.speed == 0 and body.steering == 0:
            # a stop while the agent obeys nobody here (after an e-stop, in navigate):
            # nothing to stop, and asking for teleop would be refused or take over
            publish_teleop(0.0, 0.0)
            return JSONResponse({"ok": True, "seq": body.seq, "message": "zero: the agent is not in teleop"})
        if not control.teleop:
            reply = await asyncio.to_thread(ask, SERVICES.SET_MODE, set_mode_request("teleop", client=wire_client))
            if not reply.ok:
                return _reply_response(reply)
            control.teleop = True
        publish_teleop(body.speed, body.steering)
        return JSONResponse({"ok": True, "seq": body.seq})

    @app.post("/api/estop")
    def estop() -> JSONResponse:
        """Any browser may press it; the holder keeps control (to release it)."""
        if control.teleop:
            zero_teleop()  # belt and braces: the holder's last word is zero
        reply = ask(SERVICES.ESTOP, empty_request())
        live = live_of()
        if live.identity["state"] == "refused":
            # sent all the same (a wrongly refused agent must still stop), but an
            # "ok" from a process that is not the agent proves nothing
            return JSONResponse(
                {"ok": False, "detail": f"e-stop sent, but the robot may not have stopped: {live.not_the_agent()}"},
                status_code=503,
            )
        if reply.ok:
            control.teleop = False
        return _reply_response(reply)

    @app.post("/api/release")
    def release(x_control: str | None = Cap) -> JSONResponse:
        require_holder(x_control, "release the e-stop")
        return _reply_response(ask(SERVICES.RELEASE, empty_request()))

    @app.post("/api/goal")
    def goal(body: GoalBody, x_control: str | None = Cap) -> JSONResponse:
        require_holder(x_control, "set a goal")
        p_odom, yaw, source = _resolve_goal(live_of(), body)
        app.state.waypoints.stop("a goal was set by hand")
        return _send_goal(app, p_odom, source, yaw=yaw)

    # --- the waypoint queue (dashboard/waypoints.py) ------------------------------------

    @app.get("/api/waypoints")
    def waypoints_list() -> dict[str, Any]:
        return app.state.waypoints.as_dict()

    @app.post("/api/waypoints")
    def waypoint_add(body: GoalBody, x_control: str | None = Cap) -> JSONResponse:
        """Add a waypoint (a goal body: a point or a pixel, with or without a heading)."""
        require_holder(x_control, "queue waypoints")
        p_odom, yaw, source = _resolve_goal(live_of(), body)
        if not np.all(np.isfinite(p_odom)) or np.any(np.abs(p_odom) > MAX_GOAL_COORD):
            raise HTTPException(422, "the waypoint is not a finite point within 10 km")
        try:
            out = app.state.waypoints.add(Waypoint(point=np.asarray(p_odom, float), yaw=yaw))
        except ValueError as exc:
            raise HTTPException(409, str(exc)) from None
        return JSONResponse({"ok": True, "message": out["note"], "waypoints": out, "source": source})

    @app.post("/api/waypoints/remove")
    def waypoint_remove(body: WaypointIndexBody, x_control: str | None = Cap) -> JSONResponse:
        require_holder(x_control, "change the waypoints")
        try:
            out = app.state.waypoints.remove(body.index)
        except (IndexError, ValueError) as exc:
            raise HTTPException(409, str(exc)) from None
        return JSONResponse({"ok": True, "message": out["note"], "waypoints": out})

    @app.post("/api/waypoints/clear")
    def waypoint_clear(body: EmptyBody, x_control: str | None = Cap) -> JSONResponse:
        require_holder(x_control, "change the waypoints")
        out = app.state.waypoints.clear()
        return JSONResponse({"ok": True, "message": out["note"], "waypoints": out})

    @app.post("/api/waypoints/go")
    def waypoint_go(body: EmptyBody, x_control: str | None = Cap) -> JSONResponse:
        """Navigate to the waypoints in order, from the first one left."""
        require_holder(x_control, "navigate")
        require_agent()
        reply = app.state.waypoints.go()
        return _reply_response(reply, waypoints=app.state.waypoints.as_dict())

    @app.post("/api/waypoints/stop")
    def waypoint_stop(body: EmptyBody, x_control: str | None = Cap) -> JSONResponse:
        """Pause the queue (the robot goes on to the goal it has; Idle stops it)."""
        require_holder(x_control, "change the waypoints")
        app.state.waypoints.stop("stopped by the operator")
        return JSONResponse({"ok": True, "message": "waypoints paused", "waypoints": app.state.waypoints.as_dict()})

    # --- the inspector (dashboard/topics.py): topics, the latest message, plots ------------

    @app.get("/api/topics")
    def topics() -> dict[str, Any]:
        """Every topic of the wire: type, rate (from the stamps), bytes/s, last stamp."""
        live = live_of()
        return {"topics": live.topics.table(), "watches": sorted(live.topics.history())}

    @app.get("/api/topics/message")
    def topic_message(name: str = Query(..., min_length=1, max_length=200)) -> dict[str, Any]:
        """The latest message of one topic as a tree (long arrays cut to their head),
        with the paths of its numeric fields (what the plot takes)."""
        live = live_of()
        try:
            message, stamp, size = live.topics.latest(name)
        except KeyError as exc:
            raise HTTPException(404, str(exc.args[0])) from None
        if message is None:
            return {"name": name, "message": None, "stamp": None, "bytes": 0, "numeric": []}
        return {
            "name": name,
            "type": live.topics.topic(name).topic.typename,
            "stamp": stamp,
            "bytes": size,
            "message": message_tree(message),
            "numeric": numeric_paths(message),
        }

    @app.post("/api/plot")
    def plot(body: PlotBody) -> JSONResponse:
        """Plot a numeric field of a topic from now on (or stop: ``remove``); every page
        gets its points in the ``fields`` message. Read-only: no control needed."""
        live = live_of()
        try:
            if body.remove:
                live.topics.unwatch(body.topic, body.path)
                return JSONResponse({"ok": True, "message": f"{body.topic}:{body.path} no longer plotted"})
            name = live.topics.watch(body.topic, body.path)
        except KeyError as exc:
            raise HTTPException(404, str(exc.args[0])) from None
        except ValueError as exc:
            raise HTTPException(422, str(exc)) from None
        return JSONResponse({"ok": True, "message": f"plotting {name}", "series": name})

    @app.post("/api/recording")
    def recording(body: RecordingBody, x_control: str | None = Cap) -> JSONResponse:
        require_holder(x_control, "record")
        return _reply_response(ask(SERVICES.RECORDING, recording_request(body.start, label=body.label)))

    @app.post("/api/collection")
    def collection(body: CollectionBody, x_control: str | None = Cap) -> JSONResponse:
        """Random-command collection: mode collect (start) or idle (stop). The
        agent records its own episodes in collect mode (one file each)."""
        require_holder(x_control, "collect")
        if control.teleop:
            zero_teleop()
        reply = ask(SERVICES.SET_MODE, set_mode_request("collect" if body.start else "idle", client=wire_client))
        if reply.ok:
            control.teleop = False
        return _reply_response(reply)

    @app.post("/api/reset")
    def reset(body: ResetBody, x_control: str | None = Cap) -> JSONResponse:
        require_holder(x_control, "reset the world")
        # a new world is built before the agent answers (seconds in the simulator)
        reply = ask(
            SERVICES.RESET, reset_request(body.world_seed), timeout=max(app.state.request_timeout, RESET_TIMEOUT_S)
        )
        if reply.ok:
            live = live_of()
            with live.lock:
                live.path.clear()
        return _reply_response(reply)

    # --- the live stream ------------------------------------------------------------

    @app.websocket("/ws")
    async def ws(websocket: WebSocket, client: str = Query(default="")) -> None:
        if valid_client(client) is None:
            await websocket.close(code=1008, reason="malformed client id")
            return
        origin = websocket.headers.get("origin")
        if origin and origin.split("://", 1)[-1] != websocket.headers.get("host", ""):
            await websocket.close(code=1008, reason="cross-origin")
            return
        live = getattr(app.state, "live", None)
        if live is None:
            await websocket.close(code=1013, reason="starting")
            return
        release_slot = limits.admit(websocket)
        if release_slot is None:
            await websocket.close(code=1013, reason="too many connections: close another page")
            return
        await websocket.accept()
        slot = hub.add(client)
        try:
            scene = getattr(app.state, "scene", None)
            await websocket.send_text(
                _dumps({"type": "hello", "client": client, "robot": robot, "viser_port": scene.port if scene else None})
            )
            slot.put("control", control.as_dict())
            for message in (live.camera_json(), live.status_json):
                if message is not None:
                    slot.put(message["type"], message)
            if live.plan_message is not None:
                slot.put("plan", live.plan_message)  # binary (overlay.plan_payload)
            slot.put("series", {"type": "series", "reset": True, "data": live.series_history()})
            with live.lock:
                entries = list(live.log)
            slot.put("log", {"type": "log", "entries": entries})
            slot.put("waypoints", app.state.waypoints.as_dict())
            slot.put("fields", {"type": "fields", "reset": True, "data": live.topics.history()})
            slot.put("health", _health_message(app))
            with live.lock:
                header, jpeg = live.frame_header, live.frame_jpeg
            if header is not None and jpeg is not None:
                from .live import encode_frame

                slot.put("frame", encode_frame(header, jpeg))
            sender = asyncio.create_task(_send_loop(websocket, slot))
            receiver = asyncio.create_task(_receive_loop(websocket, slot, app))
            done, pending = await asyncio.wait({sender, receiver}, return_when=asyncio.FIRST_COMPLETED)
            for task in pending:
                task.cancel()
            for task in (*done, *pending):
                with contextlib.suppress(asyncio.CancelledError, WebSocketDisconnect, Exception):
                    await task
        finally:
            release_slot()
            hub.remove(slot)
            with control.lock:
                was_holders = slot in control.slots
                control.slots.discard(slot)
                gone = was_holders and not control.slots
            if gone:
                await asyncio.to_thread(free_control, "the browser holding control left; control is free")

    return app


def _dumps(message: Any) -> str:
    try:
        return json.dumps(message, separators=(",", ":"), allow_nan=False)
    except ValueError:
        return json.dumps(_sanitize(message), separators=(",", ":"))


def _sanitize(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _sanitize(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_sanitize(v) for v in value]
    return value


async def _send_loop(websocket: WebSocket, slot) -> None:
    while True:
        await slot.event.wait()
        for kind, message in slot.take_kinds():
            if isinstance(message, (bytes, bytearray)):  # a camera frame or a plan
                await websocket.send_bytes(message)
                if kind == "frame":
                    slot.sent_frames += 1
            else:
                await websocket.send_text(_dumps(message))


async def _receive_loop(websocket: WebSocket, slot, app: FastAPI) -> None:
    live: LiveState = app.state.live
    while True:
        text = await websocket.receive_text()
        try:
            message = json.loads(text)
        except ValueError:
            continue
        if not isinstance(message, dict):
            continue
        kind = message.get("type")
        if kind == "view":
            want = bool(message.get("depth"))
            if want != slot.want_depth:
                slot.want_depth = want
                if want:
                    frame = await asyncio.to_thread(live.depth_view_frame)
                    if frame is not None:
                        slot.put("frame", frame)
                else:
                    from .live import encode_frame

                    with live.lock:
                        header, jpeg = live.frame_header, live.frame_jpeg
                    if header is not None:
                        slot.put("frame", encode_frame(header, jpeg))
        elif kind == "hold":
            # the holder's page shows its capability: control lasts while this page is open
            control: Control = app.state.control
            if control.check(message.get("capability")):
                with control.lock:
                    control.slots.add(slot)
                    control.last_seen = time.monotonic()
        elif kind == "ping":
            await websocket.send_text(_dumps({"type": "pong", "t": message.get("t"), "server": time.time()}))


async def _periodic(app: FastAPI) -> None:
    """Plot points at 2 Hz and a health line at 1 Hz to every browser."""
    hub: Hub = app.state.hub
    control: Control = app.state.control
    tick = 0
    while True:
        await asyncio.sleep(0.5)
        tick += 1
        live: LiveState = app.state.live
        data = live.flush_series()
        if any(data.values()):
            hub.post("series", {"type": "series", "data": data})
        fields = live.topics.flush()
        if fields:
            hub.post("fields", {"type": "fields", "data": fields})
        if tick % 2 == 0:
            before = control.holder
            holder = control.holder_alive()
            if before is not None and holder is None:
                app.state.broadcast_control()
            quiet = time.monotonic() - max(control.last_publish, control.last_signed) > HEARTBEAT_S
            if holder is not None and control.teleop and quiet:
                with contextlib.suppress(Exception):
                    app.state.publish_teleop(0.0, 0.0)  # keeps this dashboard the agent's controller
            elif holder is not None and control.agent_cap is not None and quiet:
                with contextlib.suppress(Exception):
                    await asyncio.to_thread(app.state.renew_agent)  # not driving (navigate, e-stop): renew
            elif holder is None and control.agent_cap is not None and not control.take_lock.locked():
                with contextlib.suppress(Exception):
                    await asyncio.to_thread(app.state.release_agent)  # its holder went: free it at the agent
            hub.post("health", _health_message(app, holder=holder))


def _health_message(app: FastAPI, *, holder: str | None = None) -> dict[str, Any]:
    """The pill: the agent's liveness, the camera's rate, the plan's age, the faults
    (LiveState.health), with the ages the page showed before."""
    live: LiveState = app.state.live
    agent_age, frame_age = live.agent_age(), live.frame_age()
    return {
        "type": "health",
        "agent_age": None if math.isinf(agent_age) else round(agent_age, 2),
        "frame_age": None if math.isinf(frame_age) else round(frame_age, 2),
        "clients": len(app.state.hub.slots),
        "holder": holder if holder is not None else app.state.control.holder,
        **live.health(),
    }


def _resolve_goal(live: LiveState, body: GoalBody) -> tuple[np.ndarray, float | None, dict[str, Any]]:
    """A goal body as (odom point, heading in odom or None, where it came from)."""
    yaw = None
    try:
        if body.is_pixel:
            p_odom, p_base, depth = live.pixel_to_goal(float(body.u), float(body.v))
            source = {
                "pixel": [body.u, body.v],
                "depth": round(depth, 3),
                "base_link": [round(float(c), 3) for c in p_base],
            }
            if body.u2 is not None and body.v2 is not None:
                yaw = live.pixel_heading(p_base, float(body.u2), float(body.v2))
                source["drag"] = [body.u2, body.v2]
        else:
            p = np.array([body.x, body.y, body.z if body.z is not None else 0.0], dtype=float)
            p_odom = live.base_to_odom(p) if body.frame == "base_link" else p
            source = {"frame": body.frame, "point": p.tolist()}
            if body.yaw is not None:
                yaw = live.base_yaw_to_odom(float(body.yaw)) if body.frame == "base_link" else float(body.yaw)
    except GoalError as exc:
        raise HTTPException(exc.status, exc.message) from None
    if yaw is not None:
        yaw = math.atan2(math.sin(yaw), math.cos(yaw))
    return p_odom, yaw, source


def _request_goal(app: FastAPI, p_odom: np.ndarray, yaw: float | None) -> Reply:
    live: LiveState = app.state.live
    reply = app.state.ask(SERVICES.GOAL, goal_request(*p_odom.tolist(), frame_id="odom", t=time.time()))
    if reply.ok:
        with live.lock:
            live.goal_heading = (p_odom.copy(), yaw)
    return reply


def _send_goal(app: FastAPI, p_odom: np.ndarray, source: dict[str, Any], *, yaw: float | None = None) -> JSONResponse:
    p_odom = np.asarray(p_odom, dtype=float)
    if not np.all(np.isfinite(p_odom)) or np.any(np.abs(p_odom) > MAX_GOAL_COORD):
        raise HTTPException(422, "the goal is not a finite point within 10 km")
    reply = _request_goal(app, p_odom, yaw)
    goal = {"x": p_odom[0], "y": p_odom[1], "z": p_odom[2], "frame": "odom", "yaw": yaw}
    return _reply_response(reply, goal=goal, source=source)


def _send_waypoint(app: FastAPI, w: Waypoint) -> Reply:
    """The queue's next waypoint: the agent's goal, then navigate (as this dashboard)."""
    reply = _request_goal(app, np.asarray(w.point, float), w.yaw)
    if not reply.ok:
        return reply
    control: Control = app.state.control
    if control.teleop:
        with contextlib.suppress(Exception):
            app.state.publish_teleop(0.0, 0.0)
    reply = app.state.ask(SERVICES.SET_MODE, set_mode_request("navigate", client=app.state.wire_client))
    if reply.ok:
        control.teleop = False
    return reply


def _scene_goal(app: FastAPI, p_odom: np.ndarray) -> None:
    """A shift-click in the 3D scene proposes a goal: every page is told, and only
    the browser holding control can send it (``POST /api/goal`` with its capability)."""
    p = [round(float(c), 3) for c in np.asarray(p_odom, dtype=float)]
    if not all(math.isfinite(c) and abs(c) <= MAX_GOAL_COORD for c in p):
        return
    hub: Hub = app.state.hub
    hub.post("scene_goal", {"type": "scene_goal", "x": p[0], "y": p[1], "z": p[2], "frame": "odom"})


# --- command line ------------------------------------------------------------------


def build_parser(prog: str = "cropnav dashboard", *, connect: bool = True) -> argparse.ArgumentParser:
    from cropnav.planner.cli_args import ArgumentParser, any_port, endpoint, port

    p = ArgumentParser(prog=prog, description="Serve the browser dashboard; it talks to the agent over Zenoh.")
    if connect:
        p.add_argument(
            "--connect",
            action="append",
            type=endpoint,
            default=None,
            help=f"Zenoh endpoint of the agent (default {DEFAULT_ENDPOINT}); repeatable",
        )
    p.add_argument("--robot", default="raicart", help="robot name, the first part of every key (default raicart)")
    if connect:
        p.add_argument(
            "--bus-secret-file",
            default=None,
            metavar="PATH",
            help="the bus secret (a file only you may read; default $CROPNAV_BUS_SECRET or $CROPNAV_BUS_SECRET_FILE): "
            "required for an agent beyond loopback",
        )
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to bind (default 127.0.0.1; anything else exposes the robot's controls)",
    )
    p.add_argument("--port", type=port, default=8080, help="HTTP port (default 8080)")
    p.add_argument(
        "--viser-port",
        type=any_port,
        default=8081,
        help="port of the 3D scene (viser, 127.0.0.1; 0 = any free port; default 8081)",
    )
    p.add_argument("--no-scene", action="store_true", help="do not start the 3D scene")
    add_entrance_args(p)
    p.add_argument("--log-level", default="warning", choices=["debug", "info", "warning", "error"])
    return p


def serve(args: argparse.Namespace, *, on_ready=None) -> int:
    from cropnav.planner.cli_args import usage_error

    token, tls = entrance_from_args(args, "cropnav dashboard")
    try:
        secret = read_bus_secret(file=getattr(args, "bus_secret_file", None))
        check_endpoints(args.connect or [DEFAULT_ENDPOINT], secret)
    except (BusSecretError, ValueError) as exc:
        return usage_error("cropnav dashboard", str(exc))
    if not is_loopback(args.host):
        print(
            f"binding {args.host}: every request needs the token (in the URL below; keep it secret)"
            + ("" if tls else "; without --tls-cert/--tls-key it travels unencrypted"),
            flush=True,
        )
    hosts = allowed_hosts_for(args.host)
    app = create_app(
        connect=args.connect or [DEFAULT_ENDPOINT],
        robot=args.robot,
        viser_port=None if args.no_scene else args.viser_port,
        allowed_hosts=hosts,
        token=token,
        secure=bool(tls),
        bus_secret=secret,
    )
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")

    def started(url: str) -> None:
        print(f"dashboard: {url}  (agent at {', '.join(args.connect or [DEFAULT_ENDPOINT])})", flush=True)
        if on_ready is not None:
            on_ready(url)

    return run_server(
        app,
        host=args.host,
        port=args.port,
        log_level=args.log_level,
        on_started=started,
        token=token,
        ws_max_size=1 << 20,
        **tls,
    )


def main(argv: list[str] | None = None) -> int:
    return serve(build_parser().parse_args(argv))


if __name__ == "__main__":
    from cropnav.planner.cli_args import run_main

    raise SystemExit(run_main(main, prog="cropnav dashboard"))
