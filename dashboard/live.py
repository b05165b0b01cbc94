"""What the dashboard knows about the robot, kept live from the bus.

:class:`LiveState` subscribes to the agent's topics through
``robot_agent.wire.Bus`` and keeps the latest of each (frame, depth, camera
model, plan, status, odometry) plus the path and the plot series. It turns
them into the messages the page draws and hands them to a :class:`Hub`,
which keeps, for every browser, only the latest message of each kind: a slow
browser skips frames, it never makes a queue grow.

Zenoh delivers on its own threads; the hub hops onto the asyncio loop with
``call_soon_threadsafe``.
"""

from __future__ import annotations

import asyncio
import bisect
import collections
import dataclasses
import logging
import math
import os
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cropnav.planner.geometry import CameraModel, quat_to_matrix
from cropnav.robot_agent.wire import (
    DEFAULT_ENDPOINT,
    FROM_ENV,
    SERVICES,
    TOPICS,
    Bus,
    agent_key_path,
    camera_model_from_info,
    decode_depth,
    identify_request,
    new_nonce,
    plan_view,
    read_agent_key,
    stamp_seconds,
    verify_identity,
)

from .events import StatusEvents
from .frames import decode_frame_header, encode_frame, frame_header
from .overlay import camera_json, frame_overlay, goal_pixel, motion_between, plan_payload
from .topics import TopicMonitor

__all__ = [
    "Hub",
    "ClientSlot",
    "LiveState",
    "GoalError",
    "Series",
    "encode_frame",
    "decode_frame_header",
    "status_payload",
    "depth_view_jpeg",
    "health_of",
]

log = logging.getLogger(__name__)

SERIES = ("zacc", "bumpiness", "speed", "cost", "latency")
SERIES_SECONDS = 120.0
PATH_MAX = 20000
PATH_STEP = 0.05  # m between path points
ODOM_HISTORY = 300  # odometry samples kept (10 s at 30 Hz) to find the pose at a plan's time
DEPTH_VIEW_MAX = 12.0  # m at the end of the depth colour map
LOG_MAX = 300  # events kept for the log panel of a page that opens later
GOAL_ARROW_M = 1.5  # length of the drawn goal heading, m
IDENTITY_POLL_S = 0.1  # how often the linked sessions are looked at (a new one is challenged at once)
IDENTITY_RECHECK_S = 10.0  # a verified agent is challenged again this often
IDENTITY_RETRY_S = 0.5  # after a failed challenge
IDENTITY_GRACE_S = 3.0  # a just-linked session that cannot answer yet is "checking", then "refused"


# --- fan-out to browsers ------------------------------------------------------------


class ClientSlot:
    """One browser's mailbox: the latest message per kind (plus bounded lists for
    incremental kinds such as series and notices)."""

    APPEND_KINDS = ("series", "notice", "event")
    APPEND_MAX = 64

    def __init__(self, client: str):
        self.client = client
        self.want_depth = False
        self.pending: dict[str, Any] = {}
        self.appended: dict[str, collections.deque] = {
            k: collections.deque(maxlen=self.APPEND_MAX) for k in self.APPEND_KINDS
        }
        self.event = asyncio.Event()
        self.sent_frames = 0
        self.dropped_frames = 0
        self.connected_at = time.time()

    def put(self, kind: str, message: Any) -> None:
        if kind in self.appended:
            self.appended[kind].append(message)
        else:
            if kind == "frame" and "frame" in self.pending:
                self.dropped_frames += 1
            self.pending[kind] = message
        self.event.set()

    def take(self) -> list[Any]:
        """Everything waiting, frames last (so that the overlay data is there first)."""
        return [message for _, message in self.take_kinds()]

    def take_kinds(self) -> list[tuple[str, Any]]:
        """:meth:`take` with each message's kind: both frames and plans are bytes, and only frames count as frames."""
        out: list[tuple[str, Any]] = []
        for kind in self.appended:
            out.extend((kind, m) for m in self.appended[kind])
            self.appended[kind].clear()
        frame = self.pending.pop("frame", None)
        out.extend(self.pending.items())
        self.pending.clear()
        if frame is not None:
            out.append(("frame", frame))
        self.event.clear()
        return out


class Hub:
    """Every connected browser's slot; posting is safe from any thread."""

    def __init__(self) -> None:
        self.loop: asyncio.AbstractEventLoop | None = None
        self.slots: set[ClientSlot] = set()

    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop

    def add(self, client: str) -> ClientSlot:
        slot = ClientSlot(client)
        self.slots.add(slot)
        return slot

    def remove(self, slot: ClientSlot) -> None:
        self.slots.discard(slot)

    def clients(self) -> list[str]:
        return sorted({s.client for s in self.slots})

    @property
    def depth_wanted(self) -> bool:
        return any(s.want_depth for s in self.slots)

    def post(self, kind: str, message: Any, *, depth: bool | None = None) -> None:
        """Give ``message`` to every browser (``depth`` True/False: only to those
        that view depth / colour)."""
        loop = self.loop
        if loop is None or loop.is_closed():
            return
        try:
            loop.call_soon_threadsafe(self._post, kind, message, depth)
        except RuntimeError:  # loop closing
            pass

    def _post(self, kind: str, message: Any, depth: bool | None) -> None:
        for slot in list(self.slots):
            if depth is None or slot.want_depth == depth:
                slot.put(kind, message)


# --- state ---------------------------------------------------------------------------


class GoalError(Exception):
    """A goal request the dashboard cannot turn into a point (status code, message)."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status
        self.message = message


class Series:
    """A time series for a plot: bounded history plus the points not yet flushed."""

    def __init__(self, name: str, *, min_dt: float = 0.0):
        self.name = name
        self.min_dt = min_dt
        self.points: collections.deque = collections.deque()
        self.new: list[list[float]] = []
        self._bucket: tuple[float, float] | None = None  # peak-preserving decimation
        self._bucket_t0 = -math.inf

    def add(self, t: float, v: float, *, peak_of: float | None = None) -> None:
        if not (math.isfinite(t) and math.isfinite(v)):
            return
        if self.min_dt > 0:
            # keep, per min_dt bucket, the sample farthest from peak_of (or the last)
            if self._bucket is not None and t - self._bucket_t0 < self.min_dt:
                if peak_of is not None and abs(v - peak_of) > abs(self._bucket[1] - peak_of):
                    self._bucket = (t, v)
                return
            if self._bucket is not None:
                self._emit(*self._bucket)
            self._bucket = (t, v)
            self._bucket_t0 = t
            return
        self._emit(t, v)

    def _emit(self, t: float, v: float) -> None:
        p = [round(t, 3), round(float(v), 5)]
        self.points.append(p)
        self.new.append(p)
        while self.points and self.points[0][0] < t - SERIES_SECONDS:
            self.points.popleft()
        if len(self.new) > 5000:
            del self.new[:-5000]

    def flush(self) -> list[list[float]]:
        out, self.new = self.new, []
        return out


@dataclasses.dataclass
class Collection:
    """The recording's live numbers, as far as the dashboard can see them."""

    recording: bool = False
    episode: str = ""
    started: float | None = None  # status stamp when recording began
    duration: float = 0.0
    frames: int = 0  # colour frames seen while recording
    episodes: int = 0
    disk_bytes: int | None = None  # the episode directory's .mcap files, when on this machine
    episode_bytes: int | None = None
    _dir_checked: float = 0.0
    _others_bytes: int | None = None

    def as_dict(self) -> dict[str, Any]:
        return {
            "recording": self.recording,
            "episode": self.episode,
            "duration": round(self.duration, 1),
            "frames": self.frames,
            "episodes": self.episodes,
            "disk_bytes": self.disk_bytes,
            "episode_bytes": self.episode_bytes,
        }


class LiveState:
    """Subscribes to the robot's topics and keeps what the page needs."""

    def __init__(
        self,
        *,
        connect: str | list[str] = DEFAULT_ENDPOINT,
        robot: str = "raicart",
        hub: Hub | None = None,
        secret: str | None = FROM_ENV,
    ):
        self.endpoints = [connect] if isinstance(connect, str) else list(connect)
        self.robot = robot
        self.hub = hub or Hub()
        self.lock = threading.RLock()
        self.seq = 0
        self.frame_jpeg: bytes | None = None
        self.frame_header: dict[str, Any] | None = None
        self.depth_msg: Any = None
        self.depth_stamp: float | None = None
        self.depth_frame: bytes | None = None
        self.depth_header: dict[str, Any] | None = None
        self._depth_cache: tuple[Any, np.ndarray] | None = None
        self.info: Any = None
        self.tf: Any = None
        self.camera: CameraModel | None = None
        self.plan: Any = None  # PlanView
        self.plan_message: bytes | None = None  # the binary plan message (overlay.plan_payload) the page has
        self.status: Any = None
        self.status_json: dict[str, Any] | None = None
        self.status_time: float | None = None  # monotonic receive time
        self.plan_time: float | None = None  # monotonic receive time of the last plan
        self.events = StatusEvents()
        self.log: collections.deque = collections.deque(maxlen=LOG_MAX)  # events, for the log panel
        self.event_listeners: list[Any] = []  # callables(event, status payload), e.g. the waypoint queue
        # the dashboard's own knowledge of the goal it sent (the wire's goal is a point):
        # (odom point, heading in odom or None); and the waypoints still to visit, in odom
        self.goal_heading: tuple[np.ndarray, float | None] | None = None
        self.waypoints: list[np.ndarray] = []
        self.frame_time: float | None = None
        # (stamp, R, p) of recent odometry: the poses at a plan's and a frame's time
        self._odom_hist: collections.deque = collections.deque(maxlen=ODOM_HISTORY)
        self.plan_pose: tuple[np.ndarray, np.ndarray] | None = None
        self.odom_position: np.ndarray | None = None
        self.odom_quat: np.ndarray | None = None
        self.odom_speed = 0.0
        self.odom_stamp: float | None = None
        self.path: collections.deque = collections.deque(maxlen=PATH_MAX)
        self.series = {
            "zacc": Series("zacc", min_dt=0.05),
            "bumpiness": Series("bumpiness"),
            "speed": Series("speed", min_dt=0.1),
            "cost": Series("cost"),
            "latency": Series("latency"),
        }
        self.collection = Collection()
        self.counts = collections.Counter()
        self.listeners: list[Any] = []  # callables(kind) for the 3D scene
        self.bus = Bus(connect=self.endpoints, robot=robot, secret=secret)
        # who answers on the agent's port must prove it is the agent (srv/identify) before
        # anything it publishes is shown: a process that took the port is refused
        self.identity: dict[str, Any] = {"state": "waiting", "detail": "no agent linked yet", "since": time.time()}
        self._closing = threading.Event()

        def sub(topic: Any, callback: Any) -> Any:
            return self.bus.subscribe(topic, self._from_agent(callback))

        self.subs = {
            "color": sub(TOPICS.COLOR, self._on_color),
            "depth": sub(TOPICS.DEPTH, self._on_depth),
            "info": sub(TOPICS.CAMERA_INFO, self._on_info),
            "tf": sub(TOPICS.TF_STATIC, self._on_tf),
            "plan": sub(TOPICS.PLAN, self._on_plan),
            "status": sub(TOPICS.STATUS, self._on_status),
            "odom": sub(TOPICS.ODOM, self._on_odom),
            "imu": sub(TOPICS.IMU, self._on_imu),
        }
        self.topics = TopicMonitor(self.bus.subscribe_raw)
        self._identity_thread = threading.Thread(target=self._identity_loop, name="agent-identity", daemon=True)
        self._identity_thread.start()

    def close(self) -> None:
        self._closing.set()
        self._identity_thread.join(5)
        self.bus.close()

    # --- the agent's identity -------------------------------------------------------

    def _from_agent(self, callback: Any) -> Any:
        def deliver(message: Any) -> None:
            if self.identity["state"] != "verified":
                self.counts["unverified_dropped"] += 1
                return
            callback(message)

        return deliver

    def not_the_agent(self) -> str:
        """Why what answers is refused (while the identity is "refused")."""
        return f"not the expected agent at {', '.join(self.endpoints)}: {self.identity['detail']}"

    def identity_refusal(self) -> str | None:
        """Why whatever answers is not (yet) the agent this dashboard expects; None when verified."""
        ident = self.identity
        if ident["state"] == "verified":
            return None
        if ident["state"] == "refused":
            return f"{self.not_the_agent()}; nothing was sent"
        return f"the agent is not verified yet ({ident['detail']}): nothing was sent"

    def _set_identity(self, state: str, detail: str) -> None:
        old = self.identity
        if old["state"] == state and old["detail"] == detail:
            return
        self.identity = {"state": state, "detail": detail, "since": time.time()}
        (log.warning if state == "refused" else log.info)("agent identity %s: %s", state, detail)
        if state == "refused":
            with self.lock:
                self.status, self.status_json, self.status_time = None, None, None
            self.hub.post("status", {"type": "status", "connected": False, "refused": detail})

    def _identity_key(self) -> bytes | None:
        if self.bus.identity_key is not None:
            return self.bus.identity_key
        for endpoint in self.endpoints:
            key = read_agent_key(endpoint)
            if key is not None:
                return key
        return None

    def check_identity(self, peers: set[str], *, linked_for: float = math.inf) -> bool:
        """Challenge whoever is linked; True when it proved it is the agent."""
        key = self._identity_key()
        if key is None:
            paths = ", ".join(str(agent_key_path(e)) for e in self.endpoints)
            self._set_identity(
                "refused",
                f"no bus secret, and no agent key of this user's at {paths}: cannot tell the agent from "
                "another process on its port (give both the same bus secret)",
            )
            return False
        nonce = new_nonce()
        reply = self.bus.request(SERVICES.IDENTIFY, identify_request(nonce), timeout=1.0)
        if reply.ok:
            ok, why = verify_identity(key, reply.data, nonce=nonce, robot=self.robot, peers=self.bus.peers())
        else:
            ok, why = False, f"it does not answer srv/identify ({reply.message})"
        if ok:
            self._set_identity("verified", why)
        elif linked_for < IDENTITY_GRACE_S and not reply.ok:
            self._set_identity("checking", why)  # an agent that is still starting
        else:
            self._set_identity("refused", why)
        return ok

    def _identity_loop(self) -> None:
        last: set[str] = set()
        linked = due = 0.0
        while not self._closing.wait(IDENTITY_POLL_S):
            try:
                peers = self.bus.peers()
                now = time.monotonic()
                if peers != last:
                    last, linked, due = peers, now, 0.0
                    if not peers:
                        self._set_identity("waiting", "no agent linked")
                    else:
                        self._set_identity("checking", "a session linked: challenging it")
                if peers and now >= due:
                    ok = self.check_identity(peers, linked_for=now - linked)
                    due = now + (IDENTITY_RECHECK_S if ok else IDENTITY_RETRY_S)
            except Exception:  # noqa: BLE001 - keep checking
                log.exception("identity check failed")

    def _notify(self, kind: str) -> None:
        for f in list(self.listeners):
            try:
                f(kind)
            except Exception:  # noqa: BLE001
                log.exception("live listener failed")

    # --- camera ---------------------------------------------------------------

    def _on_color(self, msg: Any) -> None:
        t = stamp_seconds(msg.header.stamp)
        jpeg = np.asarray(msg.data, dtype=np.uint8).tobytes()
        with self.lock:
            self.seq += 1
            self.counts["color"] += 1
            if self.collection.recording:
                self.collection.frames += 1
            header = self._frame_header(kind="color", stamp=t, image_format=msg.format)
            self.frame_jpeg, self.frame_header = jpeg, header
            self.frame_time = time.monotonic()
        self.hub.post("frame", encode_frame(header, jpeg), depth=False)
        self._notify("color")

    def _on_depth(self, msg: Any) -> None:
        with self.lock:
            self.depth_msg = msg
            self.depth_stamp = stamp_seconds(msg.header.stamp)
            self.counts["depth"] += 1
        if self.hub.depth_wanted:
            frame = self.depth_view_frame()
            if frame is not None:
                self.hub.post("frame", frame, depth=True)
        self._notify("depth")

    def depth_array(self) -> np.ndarray | None:
        """The latest depth image in metres (decoded once per message)."""
        with self.lock:
            msg = self.depth_msg
            cache = self._depth_cache
        if msg is None:
            return None
        if cache is not None and cache[0] is msg:
            return cache[1]
        depth = decode_depth(msg)
        with self.lock:
            self._depth_cache = (msg, depth)
        return depth

    def depth_view_frame(self) -> bytes | None:
        """The latest depth as a colour-mapped JPEG frame message (near = bright)."""
        depth = self.depth_array()
        if depth is None:
            return None
        jpeg = depth_view_jpeg(depth)
        if jpeg is None:
            return None
        with self.lock:
            header = self._frame_header(
                kind="depth", stamp=self.depth_stamp, image_format="jpeg", depth_max=DEPTH_VIEW_MAX
            )
        return encode_frame(header, jpeg)

    def _on_info(self, msg: Any) -> None:
        with self.lock:
            self.info = msg
        self._update_camera()

    def _on_tf(self, msg: Any) -> None:
        if not msg.transforms:
            return
        with self.lock:
            self.tf = msg
        self._update_camera()

    def _update_camera(self) -> None:
        with self.lock:
            if self.info is None or self.tf is None:
                return
            try:
                camera = camera_model_from_info(self.info, self.tf)
            except Exception as exc:  # noqa: BLE001 - a bad CameraInfo must not stop the dashboard
                self.counts["bad_camera"] += 1
                log.warning("cannot build the camera model: %s", exc)
                return
            old = self.camera
            changed = old is None or not (
                old.width == camera.width
                and old.height == camera.height
                and np.allclose(old.K, camera.K)
                and np.allclose(old.T_base_camera, camera.T_base_camera)
            )
            if not changed:
                return
            self.camera = camera
            plan = self.plan
        self.hub.post("camera", self.camera_json())
        if plan is not None:
            self._publish_plan(plan)

    def camera_json(self) -> dict[str, Any] | None:
        return camera_json(self.camera)

    # --- plan, status, odometry, imu --------------------------------------------

    def _on_plan(self, msg: Any) -> None:
        try:
            view = plan_view(msg)
        except ValueError as exc:
            self.counts["bad_plan"] += 1
            log.warning("%s", exc)
            return
        if view.positions.shape[0] == 0:
            return
        with self.lock:
            self.plan = view
            self.plan_pose = self._pose_at(view.stamp)
            self.plan_time = time.monotonic()
            self.counts["plan"] += 1
            if 0 <= view.chosen < len(view.total_cost):
                self.series["cost"].add(view.stamp, float(view.total_cost[view.chosen]))
            self.series["latency"].add(view.stamp, view.latency)
        self._publish_plan(view)
        self._notify("plan")

    def _publish_plan(self, view: Any) -> None:
        message = plan_payload(view, self.camera)
        with self.lock:
            self.plan_message = message
        self.hub.post("plan", message)

    def _on_status(self, msg: Any) -> None:
        t = stamp_seconds(msg.header.stamp)
        with self.lock:
            self.status = msg
            self.status_time = time.monotonic()
            self.counts["status"] += 1
            self.series["bumpiness"].add(t, float(msg.bumpiness))
            self._update_collection(msg, t)
            payload = self.status_dict()
            self.status_json = payload
            events = self.events.feed(payload)
            for ev in events:
                self.log.append(ev.as_dict())
        self.hub.post("status", payload)
        for ev in events:
            self.hub.post("event", ev.as_dict())
            for f in list(self.event_listeners):
                try:
                    f(ev, payload)
                except Exception:  # noqa: BLE001
                    log.exception("event listener failed")
        for f in list(self.event_listeners):
            try:
                f(None, payload)
            except Exception:  # noqa: BLE001
                log.exception("status listener failed")
        self._notify("status")

    def _update_collection(self, msg: Any, t: float) -> None:
        c = self.collection
        c.episodes = int(msg.episodes)
        if msg.recording and not c.recording:
            c.started, c.frames = t, 0
        c.recording = bool(msg.recording)
        if msg.episode:
            c.episode = str(msg.episode)
        if c.recording and c.started is not None:
            c.duration = max(0.0, t - c.started)
        if c.episode:
            # only when the agent writes on this machine (the demo); else n/a
            now = time.monotonic()
            try:
                c.episode_bytes = os.stat(c.episode).st_size
            except OSError:
                c.episode_bytes = None
            if now - c._dir_checked > 5.0 or c._others_bytes is None:
                c._dir_checked = now
                folder = Path(c.episode).parent
                try:
                    c._others_bytes = sum(p.stat().st_size for p in folder.glob("*.mcap") if str(p) != c.episode)
                except OSError:
                    c._others_bytes = None
            if c.episode_bytes is None:
                c.disk_bytes = None
            else:
                c.disk_bytes = (c._others_bytes or 0) + c.episode_bytes

    def post_event(self, event: dict[str, Any]) -> None:
        """An event the dashboard itself knows of (the waypoint queue's), to the log and the pages."""
        with self.lock:
            self.log.append(event)
        self.hub.post("event", event)

    def status_dict(self) -> dict[str, Any]:
        if self.status is None:
            return {"type": "status", "connected": False}
        out = status_payload(self.status, collection=self.collection.as_dict())
        out["goal_yaw"] = self.goal_yaw()
        return out

    def goal_yaw(self) -> float | None:
        """The heading (rad, odom) the operator gave the agent's current goal, if this
        dashboard sent that goal (the wire's goal is a point: the heading stays here)."""
        s, gh = self.status, self.goal_heading
        if s is None or gh is None or gh[1] is None or not s.has_goal:
            return None
        if np.hypot(s.goal.x - gh[0][0], s.goal.y - gh[0][1]) > 0.05:
            return None
        return round(float(gh[1]), 4)

    def _on_odom(self, msg: Any) -> None:
        p = msg.pose.pose.position
        q = msg.pose.pose.orientation
        v = msg.twist.twist.linear
        t = stamp_seconds(msg.header.stamp)
        pos = np.array([p.x, p.y, p.z], dtype=float)
        quat = np.array([q.x, q.y, q.z, q.w], dtype=float)
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(quat)) and np.linalg.norm(quat) > 1e-6):
            self.counts["bad_odom"] += 1
            return
        with self.lock:
            self.odom_position, self.odom_quat, self.odom_stamp = pos, quat, t
            if self._odom_hist and t < self._odom_hist[-1][0]:
                self._odom_hist.clear()  # time went back (a new world, a replayed log): start again
            self._odom_hist.append((t, quat_to_matrix(quat), pos))
            self.odom_speed = float(math.copysign(math.hypot(v.x, v.y), v.x)) if math.isfinite(v.x) else 0.0
            if not self.path or np.linalg.norm(pos - np.asarray(self.path[-1])) >= PATH_STEP:
                self.path.append(pos.tolist())
            self.series["speed"].add(t, self.odom_speed)
            self.counts["odom"] += 1

    def _on_imu(self, msg: Any) -> None:
        t = stamp_seconds(msg.header.stamp)
        with self.lock:
            self.series["zacc"].add(t, float(msg.linear_acceleration.z), peak_of=9.81)
            self.counts["imu"] += 1

    # --- geometry for goals ----------------------------------------------------------

    def _pose_at(self, t: float) -> tuple[np.ndarray, np.ndarray] | None:
        """(R, p) of the odometry sample nearest to t (within 0.2 s); call with the lock held."""
        h = self._odom_hist
        if not h:
            return None
        i = bisect.bisect_left([e[0] for e in h], t)
        best = min((j for j in (i - 1, i) if 0 <= j < len(h)), key=lambda j: abs(h[j][0] - t))
        return (h[best][1], h[best][2]) if abs(h[best][0] - t) <= 0.2 else None

    def _frame_header(
        self, *, kind: str, stamp: float | None, image_format: str, depth_max: float | None = None
    ) -> dict[str, Any]:
        """A frame's header, with the plan re-projected from the car's pose at ``stamp`` (lock held)."""
        motion = None if self.plan is None or stamp is None else motion_between(self.plan_pose, self._pose_at(stamp))
        header = frame_header(
            kind=kind,
            seq=self.seq,
            stamp=stamp,
            image_format=image_format,
            speed=self.odom_speed,
            goal_px=self._goal_pixel(),
            motion=motion,
            overlay=frame_overlay(self.plan, self.camera, motion),
            depth_max=depth_max,
        )
        header.update(self._goal_extras())
        return header

    def _goal_extras(self) -> dict[str, Any]:
        """The goal's heading and the queued waypoints, as pixels from the latest pose
        (like goal_px): ``goal_dir_px`` the tip of a GOAL_ARROW_M arrow along the
        heading, ``waypoints_px`` one [u, v] or null per waypoint still to visit."""
        out: dict[str, Any] = {}
        cam, pose, s = self.camera, None, self.status
        yaw = self.goal_yaw()
        if yaw is not None and cam is not None:
            pose = self.pose()
            tip = np.array([s.goal.x, s.goal.y, s.goal.z]) + GOAL_ARROW_M * np.array(
                [math.cos(yaw), math.sin(yaw), 0.0]
            )
            out["goal_dir_px"] = goal_pixel(cam, tip, pose)
        if self.waypoints and cam is not None:
            pose = pose or self.pose()
            out["waypoints_px"] = [goal_pixel(cam, w[:3], pose) for w in self.waypoints]
        return out

    def pose(self) -> tuple[np.ndarray, np.ndarray] | None:
        """base_link in odom: (R 3x3, t 3), from odometry, else the status."""
        with self.lock:
            if self.odom_position is not None:
                return quat_to_matrix(self.odom_quat), self.odom_position.copy()
            s = self.status
        if s is None:
            return None
        o = s.pose.orientation
        q = np.array([o.x, o.y, o.z, o.w])
        if np.linalg.norm(q) < 1e-6:
            return None
        return quat_to_matrix(q), np.array([s.pose.position.x, s.pose.position.y, s.pose.position.z])

    def base_to_odom(self, p_base: np.ndarray) -> np.ndarray:
        pose = self.pose()
        if pose is None:
            raise GoalError(503, "no odometry from the agent yet: cannot place a base_link goal")
        R, t = pose
        return R @ np.asarray(p_base, float) + t

    def _goal_pixel(self) -> list[float] | None:
        s, cam = self.status, self.camera
        if s is None or cam is None or not s.has_goal:
            return None
        return goal_pixel(cam, np.array([s.goal.x, s.goal.y, s.goal.z]), self.pose())

    def pixel_to_goal(self, u: float, v: float) -> tuple[np.ndarray, np.ndarray, float]:
        """The odom point seen at colour pixel (u, v), from the latest depth:
        (point_odom, point_base, depth_m). Raises GoalError with the reason."""
        cam = self.camera
        if cam is None:
            raise GoalError(503, "no camera model yet (camera_info and tf_static not received)")
        if not (0 <= u <= cam.width - 1 and 0 <= v <= cam.height - 1):
            raise GoalError(422, f"pixel ({u:.1f}, {v:.1f}) is outside the {cam.width}x{cam.height} image")
        depth = self.depth_array()
        if depth is None:
            raise GoalError(503, "no depth image yet: cannot turn a pixel into a point")
        h, w = depth.shape
        # depth may come at another resolution than colour: scale the pixel
        du, dv = (u + 0.5) * w / cam.width - 0.5, (v + 0.5) * h / cam.height - 0.5
        iu, iv = int(round(du)), int(round(dv))
        window = depth[max(iv - 2, 0) : iv + 3, max(iu - 2, 0) : iu + 3]
        valid = window[(window > 0) & np.isfinite(window)]
        if valid.size == 0:
            raise GoalError(422, f"no depth at pixel ({u:.0f}, {v:.0f}) (sky or out of range): click on the ground")
        d = float(np.median(valid))
        p_base = cam.unproject(u, v, d)
        p_odom = self.base_to_odom(p_base)
        return p_odom, p_base, d

    def pixel_heading(self, p_base: np.ndarray, u2: float, v2: float) -> float | None:
        """The heading (rad, in odom) from the goal at ``p_base`` towards where pixel
        (u2, v2) meets the ground plane through the goal (rviz's 2D Goal Pose drag);
        above the horizon, along that pixel's ray. None for a drag under 5 cm."""
        cam = self.camera
        if cam is None:
            raise GoalError(503, "no camera model yet (camera_info and tf_static not received)")
        origin = cam.unproject(u2, v2, 0.0)
        ray = cam.unproject(u2, v2, 1.0) - origin
        p_base = np.asarray(p_base, float)
        if ray[2] < -1e-6:
            end = origin + ray * (p_base[2] - origin[2]) / ray[2]
            vec = end[:2] - p_base[:2]
        else:
            vec = ray[:2]
        if float(np.hypot(*vec)) < 0.05:
            return None
        pose = self.pose()
        if pose is None:
            raise GoalError(503, "no odometry from the agent yet: cannot place a heading")
        d = pose[0] @ np.array([vec[0], vec[1], 0.0])
        return float(math.atan2(d[1], d[0]))

    def base_yaw_to_odom(self, yaw: float) -> float:
        pose = self.pose()
        if pose is None:
            raise GoalError(503, "no odometry from the agent yet: cannot place a base_link heading")
        d = pose[0] @ np.array([math.cos(yaw), math.sin(yaw), 0.0])
        return float(math.atan2(d[1], d[0]))

    # --- snapshots -----------------------------------------------------------------

    def agent_age(self) -> float:
        t = self.status_time
        return math.inf if t is None else time.monotonic() - t

    def frame_age(self) -> float:
        t = self.frame_time
        return math.inf if t is None else time.monotonic() - t

    def plan_age(self) -> float:
        t = self.plan_time
        return math.inf if t is None else time.monotonic() - t

    def health(self) -> dict[str, Any]:
        """The pill's level and reasons (see :func:`health_of`), with what it read."""
        with self.lock:
            s = self.status_json
        out = health_of(
            agent_age=self.agent_age(),
            camera_hz=self.topics.rate(TOPICS.COLOR.name),
            camera_nominal=TOPICS.COLOR.rate_hz,
            mode=None if not s or not s.get("connected") else s.get("mode"),
            plan_age=self.plan_age(),
            faults=[] if not s else list(s.get("faults") or ()),
            imu_hz=None if not s else s.get("imu_hz"),
            imu_nominal=TOPICS.IMU.rate_hz,
            tick_hz=None if not s else s.get("tick_hz"),
            tick_nominal=TOPICS.CMD_APPLIED.rate_hz,  # the applied command goes out every tick
        )
        ident = self.identity
        out["identity"] = ident["state"]
        if ident["state"] == "refused":  # whatever it publishes is not shown: say why
            out["level"], out["text"] = "bad", "agent: REFUSED, not the expected agent"
            out["reasons"] = [f"not the expected agent: {ident['detail']}", *out["reasons"]]
        return out

    def flush_series(self) -> dict[str, list[list[float]]]:
        with self.lock:
            return {name: s.flush() for name, s in self.series.items()}

    def series_history(self) -> dict[str, list[list[float]]]:
        with self.lock:
            return {name: list(s.points) for name, s in self.series.items()}

    def summary(self) -> dict[str, Any]:
        with self.lock:
            return {
                "robot": self.robot,
                "connect": self.endpoints,
                "identity": dict(self.identity),
                "seq": self.seq,
                "counts": dict(self.counts),
                "agent_age": None if math.isinf(self.agent_age()) else round(self.agent_age(), 3),
                "frame_age": None if math.isinf(self.frame_age()) else round(self.frame_age(), 3),
                "camera": self.camera_json(),
                "status": self.status_json,
                "has_plan": self.plan is not None,
                "path_points": len(self.path),
                "clients": self.hub.clients(),
                "log": list(self.log)[-20:],
            }


def depth_view_jpeg(depth: np.ndarray) -> bytes | None:
    """A depth image (m, 0 = no return) as the page's colour-mapped JPEG: near is bright."""
    valid = depth > 0
    scaled = np.clip(depth / DEPTH_VIEW_MAX, 0.0, 1.0)
    gray = np.where(valid, 255 - scaled * 255, 0).astype(np.uint8)
    bgr = cv2.applyColorMap(gray, cv2.COLORMAP_INFERNO)
    bgr[~valid] = (40, 20, 20)
    ok, jpeg = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 85])
    return jpeg.tobytes() if ok else None


AGENT_SILENT_S = 2.5  # no status (2 Hz) for this long: the agent is silent
PLAN_LATE_S = 2.0  # navigating with no plan for this long (plans come at 2 Hz): amber
RATE_LOW = 0.5  # the camera's, the agent loop's and the IMU's: below this share of nominal, amber
RED_FAULTS = ("stale_", "termination:", "planner_error")


def health_of(
    *,
    agent_age: float,
    camera_hz: float | None,
    camera_nominal: float | None,
    mode: str | None,
    plan_age: float,
    faults: list[str],
    imu_hz: float | None = None,
    imu_nominal: float | None = None,
    tick_hz: float | None = None,
    tick_nominal: float | None = None,
) -> dict[str, Any]:
    """One health verdict from the agent's liveness, the camera's rate (from its
    stamps), the IMU and loop rates the agent counts (its status; an agent that
    counts none sends 0 for all), the plan's age while navigating and the
    faults: ``level`` ok, warn or bad (the worst reason), ``text`` the pill's
    words, ``reasons`` for its hover."""
    reasons: list[tuple[str, str]] = []
    if math.isinf(agent_age):
        reasons.append(("bad", "no status from the agent yet"))
    elif agent_age > AGENT_SILENT_S:
        reasons.append(("bad", f"agent silent for {agent_age:.0f} s"))
    if camera_hz is None or camera_hz == 0:
        reasons.append(("bad", "no camera frames" + ("" if camera_hz is None else " for over a second")))
    elif camera_nominal and camera_hz < RATE_LOW * camera_nominal:
        reasons.append(("warn", f"camera at {camera_hz:.1f} Hz (expected {camera_nominal:g} Hz)"))
    if tick_hz:  # 0 or None: the agent does not count its rates (older agents, logs)
        if tick_nominal and tick_hz < RATE_LOW * tick_nominal:
            reasons.append(("warn", f"loop at {tick_hz:.1f} Hz (expected {tick_nominal:g} Hz)"))
        if imu_hz is not None and imu_nominal and imu_hz < RATE_LOW * imu_nominal:
            reasons.append(("warn", f"IMU at {imu_hz:.0f} Hz (expected {imu_nominal:g} Hz)"))
    if mode == "navigate" and plan_age > PLAN_LATE_S:
        reasons.append(
            ("warn", "navigating without a plan yet" if math.isinf(plan_age) else f"last plan {plan_age:.1f} s old")
        )
    if mode == "estop":
        reasons.append(("bad", "e-stop latched"))
    for f in faults:
        reasons.append(("bad" if f.startswith(RED_FAULTS) else "warn", f"fault {f}"))
    level = "ok"
    for lv, _ in reasons:
        if lv == "bad" or (lv == "warn" and level == "ok"):
            level = lv
    if level == "ok":
        text = "agent: live"
    elif math.isinf(agent_age) or agent_age > AGENT_SILENT_S:
        text = "agent: no status yet" if math.isinf(agent_age) else f"agent: silent {agent_age:.0f} s"
    else:
        text = "agent: " + next(r for lv, r in reasons if lv == level)
    hz = None if camera_hz is None else round(camera_hz, 2)
    return {"level": level, "text": text, "reasons": [r for _, r in reasons], "camera_hz": hz}


def status_payload(s: Any, *, collection: dict[str, Any]) -> dict[str, Any]:
    """The page's status message from a cropnav_msgs/AgentStatus (live, or from a log)."""
    return {
        "type": "status",
        "connected": True,
        "stamp": stamp_seconds(s.header.stamp),
        "robot": s.robot,
        "mode": s.mode,
        "speed": _r(s.speed),
        "pose": [_r(s.pose.position.x), _r(s.pose.position.y), _r(s.pose.position.z)],
        "last_command": {"speed": _r(s.last_command.speed), "steering": _r(s.last_command.steering_angle)},
        "faults": list(s.faults),
        "recording": bool(s.recording),
        "episode": s.episode,
        "rejected_commands": int(s.rejected_commands),
        "controller": s.controller,
        "has_goal": bool(s.has_goal),
        "goal": [_r(s.goal.x), _r(s.goal.y), _r(s.goal.z)],
        "bumpiness": _r(s.bumpiness),
        "plan_latency": _r(s.plan_latency),
        # as the agent counts them (0: it does not; a log from before them has none)
        "camera_hz": _r(getattr(s, "camera_hz", 0.0), 2),
        "imu_hz": _r(getattr(s, "imu_hz", 0.0), 2),
        "tick_hz": _r(getattr(s, "tick_hz", 0.0), 2),
        "plan_age": _r(getattr(s, "plan_age", 0.0), 3),
        "world_seed": int(s.world_seed),
        "episodes": int(s.episodes),
        "collection": collection,
    }


def _r(v: float, digits: int = 4) -> float | None:
    v = float(v)
    return round(v, digits) if math.isfinite(v) else None
