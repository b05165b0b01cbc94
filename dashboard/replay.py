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
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import math
import os
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from fastapi import FastAPI, HTTPException, Query, Request
from fastapi.responses import JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field

from cropnav.planner.geometry import CameraModel
from cropnav.planner.shipped import weights_dir
from cropnav.robot_agent.wire import camera_model_from_info, decode_color, decode_depth, plan_view, stamp_seconds

from .events import events_of
from .frames import encode_frame, frame_header
from .http_guard import (
    ConnectionLimits,
    add_entrance_args,
    allowed_hosts_for,
    entrance_from_args,
    guard,
    is_loopback,
    run_server,
)
from .live import DEPTH_VIEW_MAX, depth_view_jpeg, status_payload
from .logs import LogError, LogLibrary, LogSession
from .overlay import (
    FUTURE_BGR,
    camera_json,
    cost_colors,
    draw_plan,
    draw_runs,
    frame_overlay,
    goal_pixel,
    motion_between,
    plan_payload,
    project_polyline,
    project_trajectories,
)
from .requests import valid_client
from .server import STATIC_DIR
from .topics import RATE_WINDOW_S, cdr_stamp, field_value, message_stamp, message_tree, numeric_paths

__all__ = ["create_replay_app", "main", "ModelStore", "FUTURE_SECONDS"]

FUTURE_SECONDS = 3.0  # the actual path drawn ahead of the frame (the paper's horizon)
MAX_CLIP_FRAMES = 1200
MAX_SAMPLES = 1024
MAX_SESSIONS = 8  # open logs (one per page) kept at once
CLIP_QUEUE = 2  # clip exports waiting behind the one running; more get 503
CLIP_MEMORY = 256 << 20  # bytes a clip's frames may take while it is encoded
FIELD_MESSAGES = 6000  # messages a field plot decodes at most (evenly spread over the log)
SIZE_SAMPLES = 8  # messages read per topic to estimate its bytes/s


class Cancelled(Exception):
    """A long action (a clip export) cancelled from the page."""


class ClipJobs:
    """Progress and cancellation of clip exports, by the page's job id."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.jobs: collections.OrderedDict[str, dict[str, Any]] = collections.OrderedDict()

    def start(self, job: str) -> dict[str, Any]:
        with self.lock:
            entry = self.jobs[job] = {"done": 0, "total": 0, "state": "waiting", "cancel": False}
            while len(self.jobs) > 32:
                self.jobs.popitem(last=False)
            return entry

    def get(self, job: str) -> dict[str, Any] | None:
        with self.lock:
            e = self.jobs.get(job)
            return None if e is None else {k: v for k, v in e.items() if k != "cancel"}

    def cancel(self, job: str) -> bool:
        with self.lock:
            e = self.jobs.get(job)
            if e is None or e["state"] in ("done", "cancelled", "failed"):
                return False
            e["cancel"] = True
            return True


SHIPPED_MODELS = ("crop_lstm", "badgr_modified")
WEIGHTS_DIR = weights_dir()


# --- request bodies ---------------------------------------------------------------------


class OpenBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(min_length=1, max_length=1000)


class JobBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    job: str = Field(min_length=4, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")


class PredictBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    t: float = Field(allow_inf_nan=False)
    model: str = Field(min_length=1, max_length=200)
    commands: list[list[float]] | list[list[list[float]]] | None = Field(default=None, max_length=64)
    samples: int = Field(default=0, ge=0, le=MAX_SAMPLES)
    logged: bool = True  # include the command sequence the log says was applied
    seed: int = Field(default=0, ge=0, le=2**31 - 1)
    max_speed: float = Field(default=2.0, gt=0, le=5.0, allow_inf_nan=False)
    max_steering: float = Field(default=0.4, gt=0, le=1.0, allow_inf_nan=False)


# --- models ---------------------------------------------------------------------------


class ModelStore:
    """The models 'predict here' may run: the shipped ones (planner/weights/),
    files given with --model, and *.pt files in the log folder. The page names
    one by its id; nothing else is ever loaded."""

    def __init__(
        self, *, extra: list[str | os.PathLike] = (), folders: list[Path] = (), weights_dir: Path = WEIGHTS_DIR
    ):
        self.weights_dir = Path(weights_dir)
        given = [Path(p).resolve() for p in extra]
        self.extra = [p for p in given if not p.is_dir()]
        self.folders = [Path(f) for f in folders] + [p for p in given if p.is_dir()]
        self._cache: dict[str, tuple[float, Any]] = {}
        self.lock = threading.Lock()

    def entries(self) -> list[dict[str, Any]]:
        out = []
        for name in SHIPPED_MODELS:
            p = self.weights_dir / f"{name}.pt"
            out.append({"id": name, "label": f"{name} (shipped)", "path": str(p), "available": p.is_file()})
        seen = {str(self.weights_dir / f"{n}.pt") for n in SHIPPED_MODELS}
        files = list(self.extra)
        for folder in self.folders:
            with contextlib.suppress(OSError):
                files.extend(sorted(folder.rglob("*.pt")))
        for p in files:
            if str(p) in seen:
                continue
            seen.add(str(p))
            out.append({"id": str(p), "label": f"{p.parent.name}/{p.name}", "path": str(p), "available": p.is_file()})
        return out

    def load(self, model_id: str) -> Any:
        entry = next((e for e in self.entries() if e["id"] == model_id), None)
        if entry is None:
            raise LookupError(f"unknown model {model_id!r}: choose one of /api/replay/models")
        if not entry["available"]:
            raise LookupError(f"model {model_id!r} has no weights file yet ({entry['path']})")
        path = entry["path"]
        mtime = os.stat(path).st_mtime
        with self.lock:
            cached = self._cache.get(path)
            if cached is not None and cached[0] == mtime:
                return cached[1]
            try:
                model = _load_model_or_checkpoint(path)
            except Exception as exc:  # noqa: BLE001
                raise LookupError(f"cannot load model {entry['label']}: {type(exc).__name__}: {exc}") from None
            self._cache[path] = (mtime, model)
            return model


def _load_model_or_checkpoint(path: str) -> Any:
    """A model file (planner.models.save_model) or a training checkpoint
    (planner.train.save_checkpoint: the model under "model"), in eval mode."""
    import torch

    from cropnav.planner.models import model_from_dict

    d = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(d, dict) and d.get("format") != "cropnav-model" and isinstance(d.get("model"), dict):
        d = d["model"]
    return model_from_dict(d).eval()


# --- what a frame at time t shows -------------------------------------------------------


def _r(v: float, d: int = 4) -> float | None:
    v = float(v)
    return round(v, d) if math.isfinite(v) else None


def _status_payload(s: Any) -> dict[str, Any]:
    """The live dashboard's status message, from a logged AgentStatus (a log has no collection panel figures)."""
    return status_payload(
        s,
        collection={
            "recording": bool(s.recording),
            "episode": s.episode,
            "duration": 0.0,
            "frames": 0,
            "episodes": int(s.episodes),
            "disk_bytes": None,
            "episode_bytes": None,
        },
    )


class Replay:
    """The open log plus what the page needs from it at a time t."""

    def __init__(self, session: LogSession, name: str):
        self.session = session
        self.name = name
        self._camera: tuple[tuple[int, int], CameraModel] | None = None
        self._plans: dict[tuple[int, int], bytes] = {}  # binary plan messages by (plan index, camera)
        self.lock = threading.Lock()
        # what the 3D scene reads (the LiveState interface it uses), when there is one
        self.view = SceneView(self)
        self.scene_enabled = False
        self._sizes: dict[str, float | None] = {}
        self._events: list[dict[str, Any]] | None = None

    # --- the inspector over the log's topics ---------------------------------------------

    def topic_rows(self, t: float) -> list[dict[str, Any]]:
        """The topic list at log time t: each topic's rate over the 2 s of log time
        before t, bytes/s (its mean message size, from a few messages, times that
        rate), the stamp of its latest message at t and how old that is."""
        s = self.session
        rows = []
        for name, ti in sorted(s.topics.items()):
            n = len(ti.times)
            i = ti.at(t)
            window = ti.between(t - RATE_WINDOW_S, t)
            w = ti.times[window.start : window.stop]
            rate = (len(w) - 1) / (w[-1] - w[0]) if len(w) >= 2 and w[-1] > w[0] else (0.0 if i >= 0 else None)
            size = self._mean_size(name)
            stamp = None
            if i >= 0:
                with contextlib.suppress(Exception):
                    stamp = cdr_stamp(s.reader.read(name, i).data, ti.typename)
            rows.append(
                {
                    "name": name,
                    "type": ti.typename,
                    "count": n,
                    "hz": None if rate is None else round(rate, 2),
                    "bytes_per_s": None if rate is None or size is None else round(rate * size),
                    "last_stamp": None if stamp is None else round(stamp, 3),
                    "age": None if i < 0 else round(t - float(ti.times[i]), 2),
                    "mean_bytes": None if size is None else round(size),
                }
            )
        return rows

    def _mean_size(self, topic: str) -> float | None:
        cached = self._sizes.get(topic)
        if cached is not None or topic in self._sizes:
            return cached
        ti = self.session.topics[topic]
        idx = np.unique(np.linspace(0, len(ti.times) - 1, min(SIZE_SAMPLES, len(ti.times))).astype(int))
        sizes = []
        for i in idx.tolist():
            with contextlib.suppress(Exception):
                sizes.append(len(self.session.reader.read(topic, i).data))
        self._sizes[topic] = float(np.mean(sizes)) if sizes else None
        return self._sizes[topic]

    def topic_message(self, topic: str, t: float) -> dict[str, Any]:
        s = self.session
        ti = s.topics.get(topic)
        if ti is None:
            raise KeyError(f"no topic {topic!r} in this log: one of {', '.join(sorted(s.topics))}")
        i = ti.at(t)
        if i < 0:
            return {"name": topic, "type": ti.typename, "message": None, "stamp": None, "bytes": 0, "numeric": []}
        raw = s.reader.read(topic, i)
        message = raw.decode()
        return {
            "name": topic,
            "type": ti.typename,
            "index": i,
            "log_time": float(ti.times[i]),
            "stamp": message_stamp(message),
            "bytes": len(raw.data),
            "message": message_tree(message),
            "numeric": numeric_paths(message),
        }

    def field_series(self, topic: str, path: str) -> dict[str, Any]:
        """One numeric field over the whole log: [stamp (else log time), value] per
        message (at most FIELD_MESSAGES, evenly spread: the note says so)."""
        s = self.session
        ti = s.topics.get(topic)
        if ti is None:
            raise KeyError(f"no topic {topic!r} in this log")
        n = len(ti.times)
        idx = np.arange(n) if n <= FIELD_MESSAGES else np.unique(np.linspace(0, n - 1, FIELD_MESSAGES).astype(int))
        points, skipped, first_error = [], 0, ""
        for i in idx.tolist():
            try:
                m = s.reader.read(topic, i).decode()
            except Exception:  # noqa: BLE001 - a damaged chunk costs its points
                skipped += 1
                continue
            try:
                v = field_value(m, path)
            except ValueError as exc:
                if not points:
                    raise
                first_error = first_error or str(exc)
                continue
            if math.isfinite(v):
                st = message_stamp(m)
                points.append([round(st if st is not None else float(ti.times[i]), 4), round(v, 6)])
        note = "" if len(idx) == n else f"every {n / len(idx):.1f}th of {n} messages"
        if skipped:
            note += f"{'; ' if note else ''}{skipped} unreadable"
        return {"ok": True, "name": f"{topic}:{path}", "points": points, "note": note}

    def events(self) -> list[dict[str, Any]]:
        """The agent's events over the log (arrival, failure, e-stop, modes, faults)."""
        if self._events is None:
            s = self.session
            statuses = []
            for i in range(s.count("status")):
                with contextlib.suppress(Exception):
                    statuses.append(_status_payload(s.decode("status", i)))
            self._events = [e.as_dict() for e in events_of(statuses)]
        return self._events

    def camera_at(self, t: float) -> CameraModel | None:
        s = self.session
        i, j = s.index_at("info", t), s.index_at("tf", t)
        if i < 0:
            i = 0 if s.count("info") else -1
        if j < 0:
            j = 0 if s.count("tf") else -1
        if i < 0 or j < 0:
            return None
        key = (i, j)
        if self._camera is not None and self._camera[0] == key:
            return self._camera[1]
        try:
            cam = camera_model_from_info(s.decode("info", i), s.decode("tf", j))
        except Exception:  # noqa: BLE001 - a log without a usable camera model draws no overlay
            return None
        if self._camera is not None and _same_camera(self._camera[1], cam):
            cam = self._camera[1]
        self._camera = (key, cam)
        return cam

    def plan_at(self, t: float, cam: CameraModel | None) -> tuple[int, Any, bytes | None]:
        """The latest plan at t: its index (-1: none yet), its PlanView and its
        binary message (:func:`dashboard.overlay.plan_payload`, with the index)."""
        s = self.session
        i = s.index_at("plan", t)
        if i < 0:
            return -1, None, None
        try:
            view = plan_view(s.decode("plan", i))
        except ValueError:
            return i, None, None
        key = (i, id(cam))
        cached = self._plans.get(key)
        if cached is None:
            cached = plan_payload(view, cam, index=i)
            if len(self._plans) > 16:
                self._plans.clear()
            self._plans[key] = cached
        return i, view, cached

    def plan_motion(self, view: Any, pose: Any) -> np.ndarray | None:
        """base_link's motion from the plan's time to ``pose`` (odometry at the
        time shown): the page re-projects the plan with it, as live."""
        if view is None or pose is None:
            return None
        at_plan = self.session.pose_at(view.stamp)
        return motion_between(None if at_plan is None else at_plan[:2], pose[:2])

    def frame(self, t: float, *, seq: int, have_plan: int = -2, depth: bool = False, future: bool = True) -> bytes:
        """The binary frame message for log time t (the latest colour frame at t)."""
        s = self.session
        t = min(max(t, s.start_time), s.end_time)
        fi = s.index_at("color", t)
        if fi < 0:
            fi = 0
        t_frame = s.frame_time(fi)
        color = s.decode("color", fi)
        cam = self.camera_at(t)
        pose = s.pose_at(t)
        speed = 0.0
        if pose is not None:
            v = pose[2].twist.twist.linear
            speed = math.copysign(math.hypot(v.x, v.y), v.x) if math.isfinite(v.x) else 0.0
        status_i = s.index_at("status", t)
        status = s.decode("status", status_i) if status_i >= 0 else None
        plan_i, view, plan_message = self.plan_at(t, cam)
        extras: dict[str, Any] = {
            "t": t,
            "t_frame": t_frame,
            "index": fi,
            "frames": s.count("color"),
            "camera": camera_json(cam),
            "status": _status_payload(status) if status is not None else None,
            "plan_index": plan_i,
        }
        # the truth needs the log after t: a damaged chunk there costs only the truth
        if future:
            try:
                extras["future"] = self.future_json(t, cam)
            except Exception as exc:  # noqa: BLE001
                extras["future"] = {
                    "seconds": FUTURE_SECONDS,
                    "times": [],
                    "points": [],
                    "runs": [],
                    "complete": False,
                    "error": f"{type(exc).__name__}: {exc}",
                }
        if view is not None:
            try:
                extras["truth"] = self.plan_truth(view)
            except Exception as exc:  # noqa: BLE001
                extras["truth"] = None
                extras["truth_error"] = f"{type(exc).__name__}: {exc}"
        goal_px = None
        if status is not None and status.has_goal:
            goal_px = goal_pixel(
                cam, np.array([status.goal.x, status.goal.y, status.goal.z]), None if pose is None else pose[:2]
            )
        depth_jpeg = None
        if depth:
            di = s.index_at("depth", t_frame)
            depth_jpeg = self.depth_jpeg(di) if di >= 0 else None  # none logged: the colour frame
        color_jpeg = np.asarray(color.data, dtype=np.uint8).tobytes()
        motion = self.plan_motion(view, pose)
        header = frame_header(
            kind="color" if depth_jpeg is None else "depth",
            seq=seq,
            stamp=stamp_seconds(color.header.stamp),
            image_format=color.format,
            speed=speed,
            goal_px=goal_px,
            motion=motion,
            overlay=frame_overlay(view, cam, motion),
            depth_max=None if depth_jpeg is None else DEPTH_VIEW_MAX,
            replay=extras,
        )
        if self.scene_enabled:
            self.view.update(t, fi, color_jpeg, cam, pose, view, status)
        # the plan, when the page does not have it yet, after the JPEG (frames.attached_plan)
        plan = plan_message if plan_i != have_plan else None
        return encode_frame(header, color_jpeg if depth_jpeg is None else depth_jpeg, plan=plan)

    def depth_jpeg(self, di: int) -> bytes | None:
        return depth_view_jpeg(decode_depth(self.session.decode("depth", di)))

    def future_json(self, t: float, cam: CameraModel | None) -> dict[str, Any]:
        fut = self.session.future_path(t, horizon=FUTURE_SECONDS)
        self.view.future_odom = fut["odom"]
        pts = fut["points"]
        runs = project_polyline(cam, pts) if cam is not None and len(pts) else []
        return {
            "seconds": FUTURE_SECONDS,
            "times": np.round(fut["times"], 3).tolist(),
            "points": np.round(pts, 3).tolist(),
            "runs": runs,
            "complete": bool(len(fut["times"]) and fut["times"][-1] >= FUTURE_SECONDS - 0.1),
        }

    def plan_truth(self, view: Any) -> dict[str, Any]:
        """The logged plan against what happened after it: the actual position at
        each of its steps (odometry, base_link at the plan's time), the chosen
        trajectory's error, and the actual bumpiness beside the predicted."""
        s = self.session
        H = int(view.positions.shape[1])
        dt = float(view.dt) if view.dt > 0 else 0.3
        t_plan = view.stamp
        actual, valid = s.future_at_steps(t_plan, dt, H)
        times, bump = s.actual_bumpiness(t_plan, dt, H)
        k = int(view.chosen)
        pred = view.positions[k] if 0 <= k < view.positions.shape[0] else None
        err = None
        if pred is not None and valid.any():
            d = np.linalg.norm(pred[valid, :2] - actual[valid, :2], axis=1)
            err = {"ade": _r(d.mean()), "fde": _r(d[-1]), "steps": int(valid.sum())}
        pb = view.bumpiness[k] if view.bumpiness.size and 0 <= k < view.bumpiness.shape[0] else np.full(H, np.nan)
        return {
            "t_plan": t_plan,
            "dt": dt,
            "times": np.round(times, 3).tolist(),
            "actual_positions": [[_r(c, 3) for c in row] if v else None for row, v in zip(actual.tolist(), valid)],
            "chosen_error": err,
            "bump_actual": [_r(b) for b in bump],
            "bump_predicted": [_r(b) for b in np.asarray(pb, float)],
        }

    # --- predict here -----------------------------------------------------------------

    def predict(self, model: Any, body: PredictBody) -> dict[str, Any]:
        import torch

        from cropnav.planner.labels import make_state

        s = self.session
        if not (s.start_time - 1e-6 <= body.t <= s.end_time + 1e-6):
            raise ValueError(f"t = {body.t:.3f} is outside the log ({s.start_time:.3f} .. {s.end_time:.3f})")
        fi = s.index_at("color", body.t)
        if fi < 0:
            raise ValueError("no camera frame at or before that time")
        t_frame = s.frame_time(fi)
        di = s.index_at("depth", t_frame)
        if di < 0:
            raise ValueError("no depth image at that time: the models need RGB-D")
        pose = s.pose_at(t_frame)
        if pose is None:
            raise ValueError("no odometry at that time: the models need the robot's state")
        cam = self.camera_at(t_frame)
        if cam is None:
            raise ValueError("no camera model (camera_info + tf_static) in the log")
        rgb = decode_color(s.decode("color", fi))
        depth = decode_depth(s.decode("depth", di))
        odom = pose[2]
        lin, ang, q = odom.twist.twist.linear, odom.twist.twist.angular, odom.pose.pose.orientation
        state = make_state(
            linear_velocity=np.array([lin.x, lin.y, lin.z]),
            angular_velocity=np.array([ang.x, ang.y, ang.z]),
            quat=np.array([q.x, q.y, q.z, q.w]),
        )
        H = int(model.config.horizon)
        dt = float(model.config.dt)
        seqs, sources = [], []
        if body.logged:
            logged = self.logged_commands(t_frame, dt, H)
            if logged is not None:
                seqs.append(logged)
                sources.append("logged")
        for seq in _typed_sequences(body.commands, H):
            seqs.append(seq)
            sources.append("typed")
        if body.samples:
            rng = np.random.default_rng(body.seed)
            hold = rng.integers(1, 5, size=(body.samples, H))
            for k in range(body.samples):
                speed = rng.uniform(0.5 if body.max_speed > 0.5 else 0.0, body.max_speed, H)
                steer = rng.uniform(-body.max_steering, body.max_steering, H)
                # hold each value a random number of steps, as the sampler does
                out = np.empty((H, 2))
                h = 0
                while h < H:
                    n = int(hold[k, h])
                    out[h : h + n] = (speed[h], steer[h])
                    h += n
                seqs.append(out)
                sources.append("sampled")
        if not seqs:
            raise ValueError("no command sequences: type some, ask for samples, or keep 'logged'")
        actions = torch.tensor(np.stack(seqs), dtype=torch.float32)
        t0 = time.perf_counter()
        with torch.no_grad():
            image = model.prepare_image(rgb, depth)
            st = torch.tensor(state, dtype=torch.float32)[None].to(image.device)
            enc = model.encode(image, st)
            pred = model.rollout(enc, actions.to(image.device))
        latency = time.perf_counter() - t0
        P = pred.positions.cpu().numpy().astype(np.float64)  # (K, H, 3) base_link at t_frame
        bump = pred.bump.cpu().numpy().astype(np.float64)
        actual, valid = s.future_at_steps(t_frame, dt, H)
        _, bump_actual = s.actual_bumpiness(t_frame, dt, H)
        K = P.shape[0]
        ade = np.full(K, np.nan)
        fde = np.full(K, np.nan)
        if valid.any():
            d = np.linalg.norm(P[:, valid, :2] - actual[None, valid, :2], axis=2)
            ade, fde = d.mean(axis=1), d[:, -1]
        polylines = project_trajectories(cam, P).runs()
        best = int(np.nanargmin(ade)) if np.isfinite(ade).any() else -1
        return {
            "t": body.t,
            "t_frame": t_frame,
            "index": fi,
            "model": getattr(model, "name", "model"),
            "K": K,
            "H": H,
            "dt": dt,
            "latency": round(latency, 4),
            "sources": sources,
            "commands": np.round(actions.numpy(), 3).tolist(),
            "positions": np.round(P, 3).tolist(),
            "bump": np.round(bump, 4).tolist(),
            "polylines": polylines,
            "ade": [_r(x) for x in ade],
            "fde": [_r(x) for x in fde],
            "best": best,
            "actual": {
                "positions": [[_r(c, 3) for c in row] if v else None for row, v in zip(actual.tolist(), valid)],
                "steps": int(valid.sum()),
                "bump": [_r(b) for b in bump_actual],
            },
        }

    def logged_commands(self, t: float, dt: float, H: int) -> np.ndarray | None:
        s = self.session
        if not s.count("cmd"):
            return None
        out = np.zeros((H, 2))
        for h in range(H):
            i = s.index_at("cmd", t + dt * h)
            if i < 0:
                return None
            m = s.decode_cheap("cmd", i)
            out[h] = (m.drive.speed, m.drive.steering_angle)
        return out

    # --- export ------------------------------------------------------------------------

    def render(self, t: float, *, scale: int = 2, future: bool = True) -> np.ndarray:
        """The annotated camera view at t as a BGR image (plan, actual path, text)."""
        s = self.session
        fi = max(s.index_at("color", t), 0)
        bgr = cv2.imdecode(np.asarray(s.decode("color", fi).data, dtype=np.uint8), cv2.IMREAD_COLOR)
        img = cv2.resize(bgr, (bgr.shape[1] * scale, bgr.shape[0] * scale), interpolation=cv2.INTER_LINEAR)
        cam = self.camera_at(t)
        _, view, _ = self.plan_at(t, cam)
        if view is not None and cam is not None:
            # the pixels the page is sent for this frame: the plan's own, or re-projected (frame_overlay),
            # in the page's colours (its colour bar spans the plan's cost_range, as cost_colors' does)
            colors = cost_colors(np.asarray(view.total_cost, float))
            pixels = project_trajectories(cam, view.positions, motion=self.plan_motion(view, self.session.pose_at(t)))
            draw_plan(img, pixels, colors, int(view.chosen), scale=scale)
        if future and cam is not None:
            draw_runs(img, self.future_json(t, cam)["runs"], FUTURE_BGR, 3, scale=scale, outline=6)
        text = f"t {t - s.start_time:7.2f} s  frame {fi}"
        cv2.putText(img, text, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(img, text, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
        return img

    def clip(
        self, start: float, end: float, fmt: str, *, fps: float = 10.0, scale: int = 2, progress: Any = None
    ) -> tuple[bytes, int]:
        """The annotated frames between two log times as a GIF or MP4. ``progress(done,
        total)`` is called after each frame; it may raise :class:`Cancelled`."""
        s = self.session
        tick = progress or (lambda done, total: None)
        times = s.times("color")
        sel = times[(times >= start - 1e-9) & (times <= end + 1e-9)]
        if len(sel) == 0:
            raise ValueError(f"no frames between {start:.3f} and {end:.3f}")
        if len(sel) > MAX_CLIP_FRAMES:
            raise ValueError(f"{len(sel)} frames: a clip holds at most {MAX_CLIP_FRAMES}; choose a shorter span")
        tick(0, len(sel))
        first = self.render(float(sel[0]), scale=scale)
        tick(1, len(sel))
        h, w = first.shape[:2]
        need = len(sel) * h * w * (1 if fmt == "gif" else 0) + 8 * h * w * 3
        if need > CLIP_MEMORY:
            raise ValueError(
                f"a clip of {len(sel)} frames needs about {need >> 20} MB; the limit is {CLIP_MEMORY >> 20} MB: choose a shorter span"
            )
        # one frame rendered at a time; a GIF keeps each as a palette image (1 byte a pixel)
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / f"clip.{fmt}"
            if fmt == "mp4":
                writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
                if not writer.isOpened():
                    raise RuntimeError("OpenCV cannot write MP4 here")
                try:
                    for i, t in enumerate(sel):
                        writer.write(first if i == 0 else self.render(float(t), scale=scale))
                        if i:
                            tick(i + 1, len(sel))
                finally:
                    writer.release()
            else:
                from PIL import Image

                def palette(bgr: np.ndarray) -> Any:
                    return Image.fromarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)).quantize(
                        colors=256, method=Image.Quantize.MEDIANCUT
                    )

                images = [palette(first)]
                for i, t in enumerate(sel[1:], start=2):
                    images.append(palette(self.render(float(t), scale=scale)))
                    tick(i, len(sel))
                images[0].save(
                    path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0, optimize=False
                )
                del images
            return path.read_bytes(), len(sel)


def _same_camera(a: CameraModel, b: CameraModel) -> bool:
    return (
        a.width == b.width
        and a.height == b.height
        and np.allclose(a.K, b.K)
        and np.allclose(a.T_base_camera, b.T_base_camera)
    )


def _typed_sequences(commands: Any, H: int) -> list[np.ndarray]:
    """Typed commands: one sequence [[speed, steer], ...] or several; each padded
    to H by holding its last command (at most H are used)."""
    if not commands:
        return []
    if any(not isinstance(c, list) or not c for c in commands):
        raise ValueError(
            "each command is [speed m/s, steering rad], and a command sequence is a non-empty list of them"
        )
    nested = [isinstance(c[0], list) for c in commands]
    if any(nested) and not all(nested):
        raise ValueError("give one command sequence [[speed, steering], ...] or a list of them, not a mix")
    seqs = commands if nested[0] else [commands]
    if len(seqs) > 64:
        raise ValueError("at most 64 typed command sequences")
    out = []
    for si, seq in enumerate(seqs):
        if not seq:
            raise ValueError(f"command sequence {si} is empty")
        arr = np.asarray(seq, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != 2:
            raise ValueError(f"command sequence {si}: each command is [speed m/s, steering rad]")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"command sequence {si}: commands must be finite")
        if np.any(np.abs(arr[:, 0]) > 5.0) or np.any(np.abs(arr[:, 1]) > 1.0):
            raise ValueError(f"command sequence {si}: speed must be within ±5 m/s and steering within ±1 rad")
        arr = arr[:H]
        if len(arr) < H:
            arr = np.concatenate([arr, np.repeat(arr[-1:], H - len(arr), axis=0)])
        out.append(arr)
    return out


class SceneView:
    """What dashboard.scene.Scene reads from a LiveState, kept at the replayed time."""

    def __init__(self, replay: Replay):
        self.replay = replay
        self.lock = threading.RLock()
        self.camera: CameraModel | None = None
        self.path: list[list[float]] = []
        self.plan = None
        self.plan_pose = None  # (R, p) in odom at the plan's time: where the scene places its trajectories
        self.status = None
        self.depth_msg = None
        self.frame_jpeg: bytes | None = None
        self.future_odom: np.ndarray | None = None  # the driven path after t, in odom (cyan in the scene)
        self._pose = None
        self._depth_index = -1
        self._depth_cache: tuple[int, np.ndarray] | None = None
        self.listeners: list[Any] = []

    def update(self, t, fi, jpeg, cam, pose, plan, status) -> None:
        s = self.replay.session
        with self.lock:
            if plan is not self.plan:
                at_plan = None if plan is None else s.pose_at(plan.stamp)
                self.plan_pose = None if at_plan is None else at_plan[:2]
            self.camera, self.frame_jpeg, self.plan, self.status = cam, jpeg, plan, status
            self._pose = None if pose is None else (pose[0], pose[1])
            self._depth_index = s.index_at("depth", s.frame_time(fi))
            self.depth_msg = ("depth", self._depth_index)
            track = s.track
            if track is not None and len(track["stamps"]):
                n = int(np.searchsorted(track["stamps"], t, side="right"))
                pts = track["positions"][:n]
                self.path = pts[:: max(1, len(pts) // 4000)].tolist()

    def pose(self):
        with self.lock:
            return self._pose

    def depth_array(self):
        i = self._depth_index
        if i < 0:
            return None
        if self._depth_cache is not None and self._depth_cache[0] == i:
            return self._depth_cache[1]
        d = decode_depth(self.replay.session.decode("depth", i))
        self._depth_cache = (i, d)
        return d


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
    clip_gate = threading.BoundedSemaphore(1)
    clip_jobs = ClipJobs()
    clip_waiting = {"n": 0}
    clip_lock = threading.Lock()

    app.state.library = lib
    app.state.models = store
    app.state.clip_waiting = clip_waiting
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
        e = clip_jobs.get(job)
        if e is None:
            raise HTTPException(404, f"no clip export {job!r}")
        return e

    @app.post("/api/replay/clip/cancel")
    def clip_cancel(body: JobBody) -> dict[str, Any]:
        if not clip_jobs.cancel(body.job):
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
                return r.predict(model, body)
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
        # one export at a time; a short queue behind it; beyond that, come back later
        with clip_lock:
            if clip_waiting["n"] >= CLIP_QUEUE + 1:
                raise HTTPException(
                    503,
                    f"{clip_waiting['n']} clip exports are running or waiting: try again when one is done",
                    headers={"Retry-After": "10"},
                )
            clip_waiting["n"] += 1
        entry = clip_jobs.start(job) if job else {"cancel": False}

        def progress(done: int, total: int) -> None:
            entry.update(done=done, total=total, state="rendering")
            if entry["cancel"]:
                raise Cancelled(f"cancelled after {done} of {total} frames")

        try:
            if entry["cancel"]:
                raise Cancelled("cancelled before it started")
            with clip_gate:
                # progress and cancel only for an export the page follows (a job id)
                data, n = r.clip(start, end, format, fps=fps, **({"progress": progress} if job else {}))
            entry["state"] = "done"
        except Cancelled as exc:
            entry["state"] = "cancelled"
            raise HTTPException(409, f"clip export {exc}") from None
        except ValueError as exc:
            entry["state"] = "failed"
            raise HTTPException(422, str(exc)) from None
        except RuntimeError as exc:
            entry["state"] = "failed"
            raise HTTPException(422, str(exc)) from None
        finally:
            with clip_lock:
                clip_waiting["n"] -= 1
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
