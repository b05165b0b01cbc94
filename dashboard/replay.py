"""`cropnav replay LOG_OR_FOLDER`: the dashboard's page over recorded logs.

No Zenoh bus: the replay reads files only. The page is the live dashboard's
(static/index.html, app.js) with ``<body class="replay">``: app.js then opens
no WebSocket, and static/replay.js drives it: it asks the server for the frame
at a log time (``GET /api/replay/frame?t=``), which answers with the same
binary frame message the live stream sends, its JSON header carrying the
latest status and camera at that time, the path actually driven in the next
3 s (projected into the image, the paper's Fig. 7) and the actual bumpiness
beside the plan's predicted, and the latest plan, when the page does not have
it yet, as the live binary plan message after the JPEG
(:func:`dashboard.frames.attached_plan`). Play, pause, step and speed live in
the browser, which asks for frames by time ("as fast as possible" asks for
the next frame as soon as the previous one is painted).

Only files listed by the library (``*.mcap`` under the folder given on the
command line) can be opened from the page, and only model files listed by
``/api/replay/models`` can be run.

This module is the HTTP app and the command line; what a frame at t shows is
replay_view.py, "predict here" replay_predict.py, clip export replay_clips.py.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import math
import os
import threading
from pathlib import Path
from typing import Any

import numpy as np
from fastapi import FastAPI, HTTPException, Query, Request
from fastapi.responses import JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field

from .http_guard import (
    ConnectionLimits,
    add_entrance_args,
    allowed_hosts_for,
    entrance_from_args,
    guard,
    is_loopback,
    run_server,
)
from .logs import LogError, LogLibrary, LogSession
from .replay_clips import Busy, Cancelled, ClipQueue
from .replay_predict import WEIGHTS_DIR, ModelStore, PredictBody, predict_at
from .replay_view import FUTURE_SECONDS, Replay
from .requests import valid_client
from .server import STATIC_DIR

__all__ = ["create_replay_app", "main", "build_parser"]

MAX_SESSIONS = 8  # open logs (one per page) kept at once


# --- request bodies ---------------------------------------------------------------------


class OpenBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(min_length=1, max_length=1000)


class JobBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    job: str = Field(min_length=4, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")


# --- the app ----------------------------------------------------------------------------


def create_replay_app(
    library: str | os.PathLike,
    *,
    static_dir: str | os.PathLike | None = None,
    models: list[str | os.PathLike] = (),
    weights_dir: str | os.PathLike | None = None,
    viser_port: int | None = None,
    allowed_hosts: list[str] | None = None,
    open_name: str | None = None,
    token: str | None = None,
    secure: bool = False,
) -> FastAPI:
    """The replay app over the logs under ``library`` (a folder, or one file),
    behind the same entrance as the live dashboard (``token``; the 3D scene at
    ``/scene/``)."""
    static = Path(static_dir) if static_dir else STATIC_DIR
    lib = LogLibrary(library)
    store = ModelStore(
        extra=list(models),
        folders=[lib.root] if lib.single is None else [],
        weights_dir=Path(weights_dir) if weights_dir else WEIGHTS_DIR,
    )
    holder: dict[str, Any] = {"replay": None, "scene": None}
    open_lock = threading.Lock()

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        if viser_port is not None:
            from .scene import Scene

            class _Proxy:  # the Scene reads whichever log is open now
                def __getattr__(self, name):
                    r = holder["replay"]
                    if r is None:
                        if name == "pose":
                            return lambda: None
                        if name == "lock":
                            return threading.RLock()
                        return None
                    return getattr(r.view, name)

            class ReplayScene(Scene):
                """The live scene, plus the path driven in the next 3 s (cyan)."""

                def update(self) -> None:
                    super().update()
                    fut = self.live.future_odom
                    if fut is not None and self._seen.get("future") is not fut:
                        self._seen["future"] = fut
                        if len(fut) >= 2:
                            segs = np.stack([fut[:-1], fut[1:]], axis=1).astype(np.float32)
                            self.server.scene.add_line_segments(
                                "/future", segs, colors=(0, 255, 255), thickness=4.0, thickness_units="screen"
                            )

            scene = await asyncio.to_thread(ReplayScene, _Proxy(), port=viser_port)
            scene.start()
            holder["scene"] = scene
        try:
            yield
        finally:
            if holder["scene"] is not None:
                await asyncio.to_thread(holder["scene"].close)
            for r in list(sessions.values()):
                r.session.close()

    app = FastAPI(
        title="cropnav replay", lifespan=lifespan, docs_url="/api/docs", redoc_url=None, openapi_url="/api/openapi.json"
    )
    if token is None and allowed_hosts and "*" in allowed_hosts:
        raise ValueError("answering any Host needs a token")
    guard(app, allowed_hosts=allowed_hosts, token=token, secure=secure)
    from .scene import mount_scene_proxy

    mount_scene_proxy(app, lambda: holder["scene"], limits=ConnectionLimits(total=16, per_address=8))
    clips = ClipQueue()

    app.state.library = lib
    app.state.models = store
    app.state.clips = clips
    app.state.holder = holder

    # Each page (X-Client-Id header on POSTs, ?client= on GETs) has its own open
    # log, so two tabs can replay two logs; the 3D scene shows the last one used.
    sessions: collections.OrderedDict[str, Replay] = collections.OrderedDict()

    def client_of(request: Request) -> str:
        return valid_client(request.headers.get("x-client-id") or request.query_params.get("client")) or ""

    def current(request: Request) -> Replay:
        r = sessions.get(client_of(request))
        if r is None:
            raise HTTPException(409, "no log is open: open one from the list first")
        holder["replay"] = r
        return r

    def check_t(r: Replay, t: float, what: str = "t") -> float:
        s = r.session
        if not math.isfinite(t):
            raise HTTPException(422, f"{what} must be a finite number of seconds")
        if not (s.start_time - 1.0 <= t <= s.end_time + 1.0):
            raise HTTPException(422, f"{what} = {t:.3f} is outside the log ({s.start_time:.3f} .. {s.end_time:.3f})")
        return t

    @app.get("/", include_in_schema=False)
    async def index() -> Response:
        html = (static / "index.html").read_text()
        html = html.replace("<body>", '<body class="replay">', 1).replace(
            "<title>cropnav dashboard</title>", "<title>cropnav replay</title>", 1
        )
        return Response(html, media_type="text/html", headers={"Cache-Control": "no-store"})

    if static.is_dir():
        app.mount("/static", StaticFiles(directory=static), name="static")

    @app.get("/api/config")
    async def config() -> dict[str, Any]:
        scene = holder["scene"]
        return {
            "mode": "replay",
            "root": str(lib.root),
            "viser_port": scene.port if scene is not None else None,
            "open": open_name,
            "future_seconds": FUTURE_SECONDS,
        }

    @app.get("/api/logs")
    def logs() -> dict[str, Any]:
        return {"root": str(lib.root), "logs": [i.as_dict() for i in lib.list()]}

    @app.post("/api/replay/open")
    def open_log(body: OpenBody, request: Request) -> dict[str, Any]:
        try:
            path = lib.resolve(body.name)
        except LogError as exc:
            raise HTTPException(404, str(exc)) from None
        with open_lock:
            try:
                session = LogSession(path)
            except LogError as exc:
                raise HTTPException(422, f"cannot open {body.name}: {exc}") from None
            except Exception as exc:  # noqa: BLE001 - a corrupt file must give a clear answer
                raise HTTPException(422, f"cannot open {body.name}: {type(exc).__name__}: {exc}") from None
            client = client_of(request)
            old = sessions.pop(client, None)
            replay = Replay(session, body.name)
            replay.scene_enabled = holder["scene"] is not None
            sessions[client] = holder["replay"] = replay
            while len(sessions) > MAX_SESSIONS:
                sessions.popitem(last=False)[1].session.close()
            if old is not None:
                old.session.close()
        out = session.summary()
        out["name"] = body.name
        out["frame_times"] = np.round(session.times("color"), 4).tolist()
        out["plan_times"] = np.round(session.times("plan"), 4).tolist()
        out["ok"] = True
        if session.truncated:
            out["notice"] = f"{body.name} is truncated: read up to its last complete chunk ({session.damage})"
        return out

    @app.get("/api/replay/frame")
    def frame(
        request: Request,
        t: float = Query(...),
        seq: int = Query(0, ge=0),
        have_plan: int = Query(-2),
        depth: bool = False,
        future: bool = True,
    ) -> Response:
        r = current(request)
        check_t(r, t)
        try:
            with r.lock:
                data = r.frame(t, seq=seq, have_plan=have_plan, depth=depth, future=future)
        except Exception as exc:  # noqa: BLE001 - a damaged chunk: say so, keep serving
            raise HTTPException(422, f"cannot read the log at t = {t:.3f}: {type(exc).__name__}: {exc}") from None
        return Response(data, media_type="application/octet-stream", headers={"Cache-Control": "no-store"})

    @app.get("/api/replay/state")
    def state(request: Request, t: float = Query(...)) -> dict[str, Any]:
        """Which message of every topic is the latest at t (index, log time)."""
        r = current(request)
        check_t(r, t)
        s = r.session
        out = {}
        for role in s.roles:
            i = s.index_at(role, t)
            out[role] = {
                "index": i,
                "t": float(s.roles[role].times[i]) if i >= 0 else None,
                "topic": s.roles[role].topic,
            }
        return {"t": t, "topics": out}

    @app.get("/api/replay/series")
    def series(
        request: Request, format: str = Query("json", pattern="^(json|csv)$"), wait: float = Query(0.0, ge=0.0, le=30.0)
    ) -> Response:
        r = current(request)
        s = r.session
        if format == "csv":
            name = Path(r.name).stem
            return Response(
                s.series_csv(),
                media_type="text/csv",
                headers={"Content-Disposition": f'attachment; filename="{name}_series.csv"'},
            )
        if wait:
            s._series_done.wait(wait)
        if s.series is None:
            return JSONResponse(
                {
                    "ready": s._series_done.is_set(),
                    "progress": round(s.series_progress, 3),
                    "error": s.series_error,
                    "data": {},
                }
            )
        data = {k: np.round(v, 5).tolist() for k, v in s.series.items() if k != "zacc_raw"}
        return JSONResponse(
            {"ready": True, "progress": 1.0, "seconds": s.series_seconds, "error": s.series_error, "data": data}
        )

    @app.get("/api/replay/topics")
    def replay_topics(request: Request, t: float = Query(...)) -> dict[str, Any]:
        """The inspector's topic list at log time t (every topic of the file)."""
        r = current(request)
        check_t(r, t)
        with r.lock:
            rows = r.topic_rows(t)
        return {"t": t, "topics": rows, "note": f"{len(rows)} topics in {Path(r.name).name}"}

    @app.get("/api/replay/message")
    def replay_message(
        request: Request, topic: str = Query(..., min_length=1, max_length=300), t: float = Query(...)
    ) -> dict[str, Any]:
        """The latest message of ``topic`` at log time t, as a tree."""
        r = current(request)
        check_t(r, t)
        try:
            with r.lock:
                return r.topic_message(topic, t)
        except KeyError as exc:
            raise HTTPException(404, str(exc.args[0])) from None
        except (LogError, ValueError) as exc:
            raise HTTPException(422, f"cannot read {topic} at t = {t:.3f}: {exc}") from None

    @app.get("/api/replay/field")
    def replay_field(
        request: Request,
        topic: str = Query(..., min_length=1, max_length=300),
        path: str = Query(..., min_length=1, max_length=300),
    ) -> dict[str, Any]:
        """A numeric field of a topic over the whole log, for the field plot."""
        r = current(request)
        try:
            return r.field_series(topic, path)
        except KeyError as exc:
            raise HTTPException(404, str(exc.args[0])) from None
        except ValueError as exc:
            raise HTTPException(422, str(exc)) from None

    @app.get("/api/replay/events")
    def replay_events(request: Request) -> dict[str, Any]:
        """The log panel: the agent's events over the log, from its statuses."""
        r = current(request)
        with r.lock:
            return {"events": r.events()}

    @app.get("/api/replay/clip/progress")
    def clip_progress(
        job: str = Query(..., min_length=4, max_length=64, pattern=r"^[A-Za-z0-9_-]+$"),
    ) -> dict[str, Any]:
        e = clips.jobs.get(job)
        if e is None:
            raise HTTPException(404, f"no clip export {job!r}")
        return e

    @app.post("/api/replay/clip/cancel")
    def clip_cancel(body: JobBody) -> dict[str, Any]:
        if not clips.jobs.cancel(body.job):
            raise HTTPException(409, f"clip export {body.job!r} is not running")
        return {"ok": True, "message": "cancelling the clip export"}

    @app.get("/api/replay/models")
    def models_list() -> dict[str, Any]:
        return {"models": store.entries()}

    @app.post("/api/replay/predict")
    def predict(body: PredictBody, request: Request) -> dict[str, Any]:
        r = current(request)
        check_t(r, body.t)
        try:
            model = store.load(body.model)
        except LookupError as exc:
            raise HTTPException(404, str(exc)) from None
        try:
            with store.lock:
                return predict_at(r, model, body)
        except ValueError as exc:
            raise HTTPException(422, str(exc)) from None
        except (LogError, OSError, RuntimeError) as exc:
            raise HTTPException(422, f"cannot predict at t = {body.t:.3f}: {type(exc).__name__}: {exc}") from None

    @app.get("/api/replay/clip")
    def clip(
        request: Request,
        start: float = Query(...),
        end: float = Query(...),
        format: str = Query("gif", pattern="^(gif|mp4)$"),
        fps: float = Query(10.0, gt=0, le=60),
        job: str | None = Query(None, min_length=4, max_length=64, pattern=r"^[A-Za-z0-9_-]+$"),
    ) -> Response:
        r = current(request)
        check_t(r, start, "start")
        check_t(r, end, "end")
        if end <= start:
            raise HTTPException(422, "end must be after start")
        try:
            data, n = clips.export(r, start, end, format, fps=fps, job=job)
        except Busy as exc:
            raise HTTPException(503, str(exc), headers={"Retry-After": "10"}) from None
        except Cancelled as exc:
            raise HTTPException(409, f"clip export {exc}") from None
        except (ValueError, RuntimeError) as exc:
            raise HTTPException(422, str(exc)) from None
        name = f"{Path(r.name).stem}_{start - r.session.start_time:.1f}-{end - r.session.start_time:.1f}.{format}"
        return Response(
            data,
            media_type="image/gif" if format == "gif" else "video/mp4",
            headers={"Content-Disposition": f'attachment; filename="{name}"', "X-Frames": str(n)},
        )

    return app


# --- command line ----------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    from cropnav.planner.cli_args import ArgumentParser, any_port, port

    p = ArgumentParser(
        prog="cropnav replay",
        description="Open recorded logs (MCAP) in the dashboard's replay view. No bus: files only.",
    )
    p.add_argument("log", help="an episode file (.mcap) or a folder of them (searched 4 levels deep)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=port, default=8080, help="HTTP port (default 8080)")
    p.add_argument(
        "--viser-port", type=any_port, default=8081, help="port of the 3D scene (viser, 127.0.0.1; 0 = any free port)"
    )
    p.add_argument("--no-scene", action="store_true", help="do not start the 3D scene")
    add_entrance_args(p)
    p.add_argument(
        "--model",
        action="append",
        default=[],
        help="a model file or training checkpoint 'predict here' may run, or a folder of them (repeatable)",
    )
    p.add_argument("--log-level", default="warning", choices=["debug", "info", "warning", "error"])
    return p


def main(argv: list[str] | None = None) -> int:
    from cropnav.planner.cli_args import usage_error

    args = build_parser().parse_args(argv)
    target = Path(args.log)
    if not target.exists():
        print(
            f"cropnav replay: {target}: no such file or folder"
        )  # stdout too: tests/test_replay_logs.py reads it there
        return usage_error("cropnav replay", f"{target}: no such file or folder")
    open_name = target.name if target.is_file() else None
    token, tls = entrance_from_args(args, "cropnav replay")
    if not is_loopback(args.host):
        print(
            f"binding {args.host}: every request needs the token (in the URL below; keep it secret)"
            + ("" if tls else "; without --tls-cert/--tls-key it travels unencrypted"),
            flush=True,
        )
    hosts = allowed_hosts_for(args.host)
    try:
        app = create_replay_app(
            target,
            models=args.model,
            viser_port=None if args.no_scene else args.viser_port,
            allowed_hosts=hosts,
            open_name=open_name,
            token=token,
            secure=bool(tls),
        )
    except LogError as exc:
        return usage_error("cropnav replay", str(exc))
    return run_server(
        app,
        host=args.host,
        port=args.port,
        log_level=args.log_level,
        token=token,
        on_started=lambda url: print(f"replay: {url}  (logs in {app.state.library.root})", flush=True),
        **tls,
    )


if __name__ == "__main__":
    from cropnav.planner.cli_args import run_main

    raise SystemExit(run_main(main, prog="cropnav replay"))
