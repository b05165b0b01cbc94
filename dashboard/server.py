"""`cropnav dashboard`: the browser dashboard's server (FastAPI + uvicorn).

It talks to the agent only over Zenoh (``robot_agent.wire.Bus``): topics come
in through :class:`dashboard.live.LiveState` and go out to every browser over
one WebSocket (``/ws``); the browser's requests come in over REST, are
validated (:mod:`dashboard.requests`) and forwarded as the wire's requests,
whose replies pass through: ok -> 200, refused -> 409 with the agent's
message, no answer -> 503. See docs/DASHBOARD.md for the protocol.

Only one browser holds teleop control at a time (``/api/control/take``); the
others watch. Control goes when its holder's page closes, and on e-stop.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import math
import os
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
from fastapi import FastAPI, Header, HTTPException, Query, WebSocket, WebSocketDisconnect
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles

from robot_agent.wire import (
    DEFAULT_ENDPOINT,
    SERVICES,
    TOPICS,
    Reply,
    empty_request,
    goal_request,
    recording_request,
    reset_request,
    set_mode_request,
    teleop_message,
)

from .http_guard import allowed_hosts_for, guard, is_loopback, run_server
from .live import GoalError, Hub, LiveState
from .requests import (
    MAX_GOAL_COORD,
    CollectionBody,
    GoalBody,
    ModeRequest,
    RecordingBody,
    ResetBody,
    TeleopBody,
    valid_client,
)

__all__ = ["create_app", "main", "Control", "STATIC_DIR"]

log = logging.getLogger(__name__)

STATIC_DIR = Path(os.environ.get("CROPNAV_STATIC", Path(__file__).resolve().parent.parent / "static"))
RESET_TIMEOUT_S = 30.0  # building a new simulated world takes seconds
CONTROL_LEASE_S = 5.0  # a holder with no page open keeps control this long after its last command


class Control:
    """Which browser may drive. Thread-safe."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.take_lock = threading.Lock()  # one take at a time (it waits for the agent)
        self.holder: str | None = None
        self.since: float | None = None
        self.pages: Counter[str] = Counter()  # open WebSockets per client
        self.last_seen: dict[str, float] = {}

    def alive(self, client: str) -> bool:
        return self.pages[client] > 0 or time.monotonic() - self.last_seen.get(client, -math.inf) < CONTROL_LEASE_S

    def holder_alive(self) -> str | None:
        with self.lock:
            if self.holder is not None and not self.alive(self.holder):
                self.holder, self.since = None, None
            return self.holder

    def set(self, client: str | None) -> None:
        with self.lock:
            self.holder = client
            self.since = time.time() if client else None
            if client:
                self.last_seen[client] = time.monotonic()

    def seen(self, client: str) -> None:
        with self.lock:
            self.last_seen[client] = time.monotonic()

    def as_dict(self) -> dict[str, Any]:
        return {"type": "control", "holder": self.holder, "since": self.since}


def _reply_response(reply: Reply, **extra: Any) -> JSONResponse:
    if reply.ok:
        return JSONResponse({"ok": True, "message": reply.message, **extra})
    if reply.message.startswith("no reply from"):
        return JSONResponse({"ok": False, "detail": f"no reply from agent: {reply.message}"}, status_code=503)
    if reply.message.startswith("error from") and "timeout" in reply.message.lower():
        return JSONResponse({"ok": False, "detail": f"the agent did not answer in time: {reply.message}"}, status_code=504)
    return JSONResponse({"ok": False, "detail": reply.message or "refused by the agent"}, status_code=409)


def create_app(
    *,
    connect: str | list[str] = DEFAULT_ENDPOINT,
    robot: str = "raicart",
    viser_port: int | None = None,
    static_dir: str | os.PathLike | None = None,
    request_timeout: float = 2.0,
    allowed_hosts: list[str] | None = None,
) -> FastAPI:
    """The dashboard app. The bus session opens when the app starts (lifespan).

    ``viser_port``: serve the 3D scene with viser on 127.0.0.1 at that port
    (0 = any free port; None = no 3D scene). ``allowed_hosts``: the Host
    names the app answers (default the loopback names; ``["*"]`` for any),
    which keeps DNS-rebinding pages away from the robot's controls.
    """
    static = Path(static_dir) if static_dir else STATIC_DIR
    hub = Hub()
    control = Control()

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        hub.bind(asyncio.get_running_loop())
        live = await asyncio.to_thread(LiveState, connect=connect, robot=robot, hub=hub)
        app.state.live = live
        app.state.teleop_pub = live.bus.publisher(TOPICS.CMD_TELEOP)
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
            await asyncio.to_thread(live.close)

    app = FastAPI(title="cropnav dashboard", lifespan=lifespan, docs_url="/api/docs", redoc_url=None, openapi_url="/api/openapi.json")
    guard(app, allowed_hosts=allowed_hosts, require_client_id=True)

    app.state.hub = hub
    app.state.control = control
    app.state.robot = robot
    app.state.request_timeout = request_timeout
    app.state.cpu0 = (time.process_time(), time.monotonic())


    def live_of() -> LiveState:
        live = getattr(app.state, "live", None)
        if live is None:
            raise HTTPException(503, "the dashboard is starting")
        return live

    def ask(service, message, timeout: float | None = None) -> Reply:
        return live_of().bus.request(service, message, timeout=timeout or app.state.request_timeout)

    def client_of(x_client_id: str | None) -> str:
        client = valid_client(x_client_id)
        if client is None:
            raise HTTPException(400, "missing or malformed X-Client-Id header (4-64 letters, digits, - or _)")
        return client

    def broadcast_control() -> None:
        hub.post("control", control.as_dict())

    # The seq on the wire is the dashboard's own per-client counter (it starts
    # from the clock, so it keeps increasing across dashboard restarts); the
    # browser's seq only orders that browser's requests.
    wire_seq: dict[str, int] = {}
    browser_seq: dict[str, int] = {}
    seq_lock = threading.Lock()

    def next_wire_seq(client: str) -> int:
        with seq_lock:
            seq = wire_seq.get(client, int(time.time() * 20) % (2**31)) + 1
            wire_seq[client] = seq
            return seq

    def publish_teleop(client: str, speed: float, steering: float) -> None:
        seq = next_wire_seq(client)
        app.state.teleop_pub.put(teleop_message(seq=seq, client=client, speed=speed, steering=steering, t=time.time()))

    def zero_teleop(client: str) -> None:
        with contextlib.suppress(Exception):
            publish_teleop(client, 0.0, 0.0)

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
                {"client": s.client, "sent_frames": s.sent_frames, "dropped_frames": s.dropped_frames, "depth": s.want_depth}
                for s in list(hub.slots)
            ],
        }

    # --- requests to the agent -------------------------------------------------------

    @app.post("/api/mode")
    def set_mode(body: ModeRequest, x_client_id: str | None = Header(default=None)) -> JSONResponse:
        if body.mode == "teleop":
            return take_control(x_client_id)
        client = valid_client(x_client_id) or ""
        reply = ask(SERVICES.SET_MODE, set_mode_request(body.mode, client=client))
        if reply.ok and control.holder is not None:
            holder = control.holder
            control.set(None)
            zero_teleop(holder)
            broadcast_control()
        return _reply_response(reply, mode=body.mode)

    @app.post("/api/control/take")
    def take_control(x_client_id: str | None = Header(default=None)) -> JSONResponse:
        client = client_of(x_client_id)
        with control.take_lock:
            holder = control.holder_alive()
            if holder is not None and holder != client:
                raise HTTPException(409, f"control is held by another browser ({holder[:8]}); it must release it first")
            reply = ask(SERVICES.SET_MODE, set_mode_request("teleop", client=client))
            if reply.ok:
                control.set(client)
                broadcast_control()
        return _reply_response(reply, holder=control.holder)

    @app.post("/api/control/release")
    def release_control(x_client_id: str | None = Header(default=None)) -> JSONResponse:
        client = client_of(x_client_id)
        holder = control.holder_alive()
        if holder != client:
            raise HTTPException(409, "this browser does not hold control" + (f" ({holder[:8]} does)" if holder else ""))
        zero_teleop(client)
        control.set(None)
        broadcast_control()
        reply = ask(SERVICES.SET_MODE, set_mode_request("idle", client=client))
        return _reply_response(reply, holder=None)

    @app.post("/api/teleop")
    async def teleop(body: TeleopBody, x_client_id: str | None = Header(default=None)) -> JSONResponse:
        client = client_of(x_client_id)
        holder = control.holder_alive()
        if holder != client:
            msg = "take control first" if holder is None else f"control is held by another browser ({holder[:8]})"
            raise HTTPException(409, msg)
        live_of()
        with seq_lock:
            last = browser_seq.get(client)
            if last is not None and body.seq <= last:
                raise HTTPException(409, f"stale teleop command: seq {body.seq} after {last}")
            browser_seq[client] = body.seq
        control.seen(client)
        publish_teleop(client, body.speed, body.steering)
        return JSONResponse({"ok": True, "seq": body.seq})

    @app.post("/api/estop")
    def estop(x_client_id: str | None = Header(default=None)) -> JSONResponse:
        holder = control.holder
        if holder is not None:
            zero_teleop(holder)  # belt and braces: the holder's last word is zero
        reply = ask(SERVICES.ESTOP, empty_request())
        if reply.ok and control.holder is not None:
            control.set(None)
            broadcast_control()
        return _reply_response(reply)

    @app.post("/api/release")
    def release() -> JSONResponse:
        return _reply_response(ask(SERVICES.RELEASE, empty_request()))

    @app.post("/api/goal")
    def goal(body: GoalBody) -> JSONResponse:
        live = live_of()
        try:
            if body.is_pixel:
                p_odom, p_base, depth = live.pixel_to_goal(float(body.u), float(body.v))
                source = {"pixel": [body.u, body.v], "depth": round(depth, 3), "base_link": [round(float(c), 3) for c in p_base]}
            else:
                p = np.array([body.x, body.y, body.z if body.z is not None else 0.0], dtype=float)
                p_odom = live.base_to_odom(p) if body.frame == "base_link" else p
                source = {"frame": body.frame, "point": p.tolist()}
        except GoalError as exc:
            raise HTTPException(exc.status, exc.message) from None
        return _send_goal(app, p_odom, source)

    @app.post("/api/recording")
    def recording(body: RecordingBody) -> JSONResponse:
        return _reply_response(ask(SERVICES.RECORDING, recording_request(body.start, label=body.label)))

    @app.post("/api/collection")
    def collection(body: CollectionBody, x_client_id: str | None = Header(default=None)) -> JSONResponse:
        """Random-command collection: mode collect (start) or idle (stop). The
        agent records its own episodes in collect mode (one file each)."""
        client = valid_client(x_client_id) or ""
        reply = ask(SERVICES.SET_MODE, set_mode_request("collect" if body.start else "idle", client=client))
        if reply.ok and body.start and control.holder is not None:
            control.set(None)
            broadcast_control()
        return _reply_response(reply)

    @app.post("/api/reset")
    def reset(body: ResetBody) -> JSONResponse:
        # a new world is built before the agent answers (seconds in the simulator)
        reply = ask(SERVICES.RESET, reset_request(body.world_seed), timeout=max(app.state.request_timeout, RESET_TIMEOUT_S))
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
        await websocket.accept()
        slot = hub.add(client)
        with control.lock:
            control.pages[client] += 1
        try:
            scene = getattr(app.state, "scene", None)
            await websocket.send_text(
                _dumps({"type": "hello", "client": client, "robot": robot, "viser_port": scene.port if scene else None})
            )
            slot.put("control", control.as_dict())
            for message in (live.camera_json(), live.status_json, live.plan_json):
                if message is not None:
                    slot.put(message["type"], message)
            slot.put("series", {"type": "series", "reset": True, "data": live.series_history()})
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
            hub.remove(slot)
            with control.lock:
                control.pages[client] -= 1
                gone = control.pages[client] <= 0
                if gone:
                    del control.pages[client]
                    control.last_seen.pop(client, None)
            if gone and control.holder == client:
                zero_teleop(client)
                control.set(None)
                broadcast_control()
                hub.post("notice", {"type": "notice", "level": "info", "text": "the browser holding control left; control is free"})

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
        for message in slot.take():
            if isinstance(message, (bytes, bytearray)):
                await websocket.send_bytes(message)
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
        elif kind == "ping":
            app.state.control.seen(slot.client)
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
        if tick % 2 == 0:
            before = control.holder
            holder = control.holder_alive()
            if before is not None and holder is None:
                app.state.broadcast_control()
            agent_age, frame_age = live.agent_age(), live.frame_age()
            hub.post(
                "health",
                {
                    "type": "health",
                    "agent_age": None if math.isinf(agent_age) else round(agent_age, 2),
                    "frame_age": None if math.isinf(frame_age) else round(frame_age, 2),
                    "clients": len(hub.slots),
                    "holder": holder,
                },
            )


def _send_goal(app: FastAPI, p_odom: np.ndarray, source: dict[str, Any]) -> JSONResponse:
    p_odom = np.asarray(p_odom, dtype=float)
    if not np.all(np.isfinite(p_odom)) or np.any(np.abs(p_odom) > MAX_GOAL_COORD):
        raise HTTPException(422, "the goal is not a finite point within 10 km")
    live: LiveState = app.state.live
    reply = live.bus.request(
        SERVICES.GOAL, goal_request(*p_odom.tolist(), frame_id="odom", t=time.time()), timeout=app.state.request_timeout
    )
    return _reply_response(reply, goal={"x": p_odom[0], "y": p_odom[1], "z": p_odom[2], "frame": "odom"}, source=source)


def _scene_goal(app: FastAPI, p_odom: np.ndarray) -> None:
    """A click in the 3D scene: send the goal, tell every page what the agent said."""
    hub: Hub = app.state.hub
    try:
        response = _send_goal(app, p_odom, {"scene": [round(float(c), 3) for c in p_odom]})
        body = json.loads(response.body)
        ok = response.status_code == 200
        text = body.get("message") if ok else body.get("detail")
    except HTTPException as exc:
        ok, text = False, str(exc.detail)
    hub.post("notice", {"type": "notice", "level": "ok" if ok else "error", "text": f"3D goal: {text}"})


# --- command line ------------------------------------------------------------------


def build_parser(prog: str = "cropnav dashboard", *, connect: bool = True) -> argparse.ArgumentParser:
    from planner.cli_args import ArgumentParser, any_port, endpoint, port

    p = ArgumentParser(prog=prog, description="Serve the browser dashboard; it talks to the agent over Zenoh.")
    if connect:
        p.add_argument("--connect", action="append", type=endpoint, default=None,
                       help=f"Zenoh endpoint of the agent (default {DEFAULT_ENDPOINT}); repeatable")
    p.add_argument("--robot", default="raicart", help="robot name, the first part of every key (default raicart)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1; anything else exposes the robot's controls)")
    p.add_argument("--port", type=port, default=8080, help="HTTP port (default 8080)")
    p.add_argument("--viser-port", type=any_port, default=8081, help="port of the 3D scene (viser, 127.0.0.1; 0 = any free port; default 8081)")
    p.add_argument("--no-scene", action="store_true", help="do not start the 3D scene")
    p.add_argument("--log-level", default="warning", choices=["debug", "info", "warning", "error"])
    return p


def serve(args: argparse.Namespace, *, on_ready=None) -> int:
    if not is_loopback(args.host):
        print(f"warning: binding {args.host}: anyone who can reach it can drive the robot", flush=True)
    hosts = allowed_hosts_for(args.host)
    app = create_app(
        connect=args.connect or [DEFAULT_ENDPOINT],
        robot=args.robot,
        viser_port=None if args.no_scene else args.viser_port,
        allowed_hosts=hosts,
    )
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")

    def started(url: str) -> None:
        print(f"dashboard: {url}  (agent at {', '.join(args.connect or [DEFAULT_ENDPOINT])})", flush=True)
        if on_ready is not None:
            on_ready(url)

    return run_server(app, host=args.host, port=args.port, log_level=args.log_level, on_started=started,
                      ws_max_size=1 << 20)


def main(argv: list[str] | None = None) -> int:
    return serve(build_parser().parse_args(argv))


if __name__ == "__main__":
    from planner.cli_args import run_main

    raise SystemExit(run_main(main, prog="cropnav dashboard"))
