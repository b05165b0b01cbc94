"""What the replay page shows of an open log at a log time t: the frame message
(camera, overlay, status, the driven path ahead and the plan's truth), the
topic inspector, field plots, the event list, and the 3D scene's view.

:class:`Replay` is one page's open log; the app (dashboard/replay.py) serves
it, and "predict here" (replay_predict.py) and clip export (replay_clips.py)
read it.
"""

from __future__ import annotations

import contextlib
import math
import threading
from typing import Any

import numpy as np

from cropnav.planner.geometry import CameraModel
from cropnav.robot_agent.wire import camera_model_from_info, decode_depth, plan_view, stamp_seconds

from .events import events_of
from .frames import encode_frame, frame_header
from .live import DEPTH_VIEW_MAX, depth_view_jpeg, status_payload
from .logs import LogSession
from .overlay import camera_json, frame_overlay, goal_pixel, motion_between, plan_payload, project_polyline
from .topics import RATE_WINDOW_S, cdr_stamp, field_value, message_stamp, message_tree, numeric_paths

__all__ = ["Replay", "SceneView", "FUTURE_SECONDS", "rounded"]

FUTURE_SECONDS = 3.0  # the actual path drawn ahead of the frame (the paper's horizon)
FIELD_MESSAGES = 6000  # messages a field plot decodes at most (evenly spread over the log)
SIZE_SAMPLES = 8  # messages read per topic to estimate its bytes/s


def rounded(v: float, d: int = 4) -> float | None:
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
            err = {"ade": rounded(d.mean()), "fde": rounded(d[-1]), "steps": int(valid.sum())}
        pb = view.bumpiness[k] if view.bumpiness.size and 0 <= k < view.bumpiness.shape[0] else np.full(H, np.nan)
        return {
            "t_plan": t_plan,
            "dt": dt,
            "times": np.round(times, 3).tolist(),
            "actual_positions": [[rounded(c, 3) for c in row] if v else None for row, v in zip(actual.tolist(), valid)],
            "chosen_error": err,
            "bump_actual": [rounded(b) for b in bump],
            "bump_predicted": [rounded(b) for b in np.asarray(pb, float)],
        }


def _same_camera(a: CameraModel, b: CameraModel) -> bool:
    return (
        a.width == b.width
        and a.height == b.height
        and np.allclose(a.K, b.K)
        and np.allclose(a.T_base_camera, b.T_base_camera)
    )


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
