"""Recorded logs for the replay view: a library of episode files, and an open log.

:class:`LogLibrary` lists the ``*.mcap`` files under a folder (the agent's
episodes and ``cropnav collect``'s ``episodes/``) with their metadata, read
from each file's summary and metadata records only (``robot_agent.wire.read_head``):
no message is scanned.

:class:`LogSession` opens one log through ``robot_agent.wire.LogReader``, the
one reader of logs: its per-topic time index (from the MCAP summary's chunk
indexes and the message indexes after each chunk: nothing decompressed) says
which message is current at ``t``; payloads are read on a seek (the reader
decompresses the chunk holding the message and keeps the last few). A log
without a summary (truncated) is scanned by the reader once up to its last
complete chunk and reads the same way.

The whole-log series (odometry track, IMU z acceleration, status, plan cost)
need every chunk decompressed, which for a 10-minute log takes seconds, so a
background thread builds them after open (``series_progress``); everything a
seek needs (the future path, the actual bumpiness) is read around ``t`` from
the index, so it is there at once.

Topics are found by their suffix and type (``.../odom`` with
``nav_msgs/msg/Odometry``), so a log written by another tool with the same
topics and types, under another robot name, opens too.
"""

from __future__ import annotations

import collections
import dataclasses
import io
import json
import logging
import math
import os
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from cropnav.planner.geometry import quat_to_matrix
from cropnav.planner.labels import window_variance
from cropnav.robot_agent.wire import TOPICS, LogError, LogReader, TopicIndex, deserialize, read_head, stamp_seconds

__all__ = ["LogInfo", "LogLibrary", "LogSession", "LogError", "ROLES"]

log = logging.getLogger(__name__)

# role -> (topic suffix, accepted type names)
ROLES: dict[str, tuple[str, tuple[str, ...]]] = {
    "color": (TOPICS.COLOR.name, (TOPICS.COLOR.typename,)),
    "depth": (TOPICS.DEPTH.name, (TOPICS.DEPTH.typename,)),
    "info": (TOPICS.CAMERA_INFO.name, (TOPICS.CAMERA_INFO.typename,)),
    "tf": (TOPICS.TF_STATIC.name, (TOPICS.TF_STATIC.typename,)),
    "imu": (TOPICS.IMU.name, (TOPICS.IMU.typename,)),
    "odom": (TOPICS.ODOM.name, (TOPICS.ODOM.typename,)),
    "cmd": (TOPICS.CMD_APPLIED.name, (TOPICS.CMD_APPLIED.typename,)),
    "plan": (TOPICS.PLAN.name, (TOPICS.PLAN.typename,)),
    "status": (TOPICS.STATUS.name, (TOPICS.STATUS.typename,)),
}
BUMP_WINDOW = 1.0  # s of IMU per bumpiness value (the paper's, planner.labels')


# --- the library ----------------------------------------------------------------------


@dataclasses.dataclass
class LogInfo:
    """One row of the library's table."""

    name: str  # path relative to the library folder (what the browser sends back)
    path: str
    size: int
    mtime: float
    date: str = ""
    world_seed: int | None = None
    mode: str = ""
    label: str = ""
    driver: str = ""
    robot: str = ""
    duration: float | None = None
    ended_by: str = ""
    messages: int | None = None
    indexed: bool = True
    error: str = ""
    source: str = ""  # 'collect' (listed in an index.json) or 'agent'

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _quick_info(path: Path, root: Path) -> LogInfo:
    """Metadata from the summary and metadata records only (no message scan)."""
    st = path.stat()
    info = LogInfo(name=path.relative_to(root).as_posix(), path=str(path), size=st.st_size, mtime=st.st_mtime)
    try:
        head = read_head(path)
    except (OSError, LogError) as exc:
        info.error = str(exc)
        return info
    meta = head.metadata
    info.indexed, info.error = head.indexed, head.error
    info.messages, info.duration = head.message_count, head.duration
    ep = meta.get("cropnav.episode", {})
    end = meta.get("cropnav.episode_end", {})
    info.date = ep.get("started_at", "") or time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(st.st_mtime))
    seed = ep.get("world_seed", "")
    info.world_seed = int(seed) if seed.strip().lstrip("-").isdigit() else None
    info.mode = ep.get("mode", "")
    info.label = ep.get("label", "")
    info.driver = ep.get("driver", "")
    info.robot = ep.get("robot", "")
    info.ended_by = end.get("ended_by", "") if end else ("(not closed)" if ep else "")
    if info.duration is None and end.get("duration_s"):
        try:
            info.duration = float(end["duration_s"])
        except ValueError:
            pass
    return info


class LogLibrary:
    """The ``*.mcap`` files under ``root`` (recursively), newest first.

    The browser names a log by its path relative to ``root``; :meth:`resolve`
    refuses anything that is not one of the listed files, so no other path
    on the machine can be opened from the page.
    """

    def __init__(self, root: str | os.PathLike, *, max_depth: int = 4):
        root = Path(root).resolve()
        self.single: Path | None = None
        if root.is_file():
            self.single = root
            root = root.parent
        if not root.is_dir():
            raise LogError(f"{root}: no such folder")
        self.root = root
        self.max_depth = max_depth
        self._cache: dict[str, tuple[tuple[float, int], LogInfo]] = {}
        self._lock = threading.Lock()

    def files(self) -> list[Path]:
        if self.single is not None:
            return [self.single]
        out = []
        for dirpath, dirnames, filenames in os.walk(self.root):
            depth = len(Path(dirpath).relative_to(self.root).parts)
            dirnames[:] = sorted(d for d in dirnames if not d.startswith(".")) if depth < self.max_depth else []
            out.extend(Path(dirpath) / n for n in filenames if n.endswith(".mcap"))
        return out

    def _collect_sources(self) -> set[str]:
        names: set[str] = set()
        for index in self.root.rglob("index.json") if self.single is None else []:
            try:
                d = json.loads(index.read_text())
            except (OSError, ValueError):
                continue
            if d.get("format") != "cropnav-episodes":
                continue
            for ep in d.get("episodes", []):
                if isinstance(ep, dict) and "file" in ep:
                    names.add((index.parent / ep["file"]).resolve().as_posix())
        return names

    def list(self) -> list[LogInfo]:
        collected = self._collect_sources()
        out = []
        with self._lock:
            for path in self.files():
                try:
                    st = path.stat()
                except OSError:
                    continue
                key = str(path)
                cached = self._cache.get(key)
                if cached is None or cached[0] != (st.st_mtime, st.st_size):
                    cached = ((st.st_mtime, st.st_size), _quick_info(path, self.root))
                    self._cache[key] = cached
                info = cached[1]
                info.source = "collect" if path.resolve().as_posix() in collected else "agent"
                out.append(info)
        out.sort(key=lambda i: (i.date, i.name), reverse=True)
        return out

    def resolve(self, name: str) -> Path:
        """The file for a name from :meth:`list`; LogError for anything else."""
        if not isinstance(name, str) or not name or len(name) > 1000:
            raise LogError("give the name of a log from the list")
        for path in self.files():
            if path.relative_to(self.root).as_posix() == name or (self.single is not None and str(path) == name):
                return path
        raise LogError(f"{name!r} is not a log in the library ({self.root})")


# --- an open log ----------------------------------------------------------------------


class LogSession:
    """One open log: a time index per topic, decoded lazily."""

    def __init__(self, path: str | os.PathLike, *, background: bool = True):
        t0 = time.perf_counter()
        self.path = Path(path)
        self.reader = LogReader(self.path)  # LogError for an unreadable file
        self.truncated = self.reader.truncated
        self.damage = self.reader.damage
        self.metadata = self.reader.metadata
        self.end_metadata = self.reader.end_metadata
        self.roles: dict[str, TopicIndex] = {}
        self.topics: dict[str, TopicIndex] = self.reader.index
        if not self.topics:
            raise LogError(f"{self.path.name}: no messages in the log")
        for role, (suffix, types) in ROLES.items():
            for topic, ti in self.topics.items():
                if topic.strip("/").endswith(suffix) and ti.typename in types and len(ti.times):
                    if role not in self.roles or len(ti.times) > len(self.roles[role].times):
                        self.roles[role] = ti
        if "color" not in self.roles:
            raise LogError(
                f"{self.path.name}: no camera topic (*/{TOPICS.COLOR.name}, {TOPICS.COLOR.typename}) in the log"
            )
        all_times = [ti.times for ti in self.topics.values() if len(ti.times)]
        self.start_time = float(min(t[0] for t in all_times))
        self.end_time = float(max(t[-1] for t in all_times))
        self._decoded: collections.OrderedDict[tuple[str, int], Any] = collections.OrderedDict()
        self._decoded_lock = threading.Lock()
        self.open_seconds = time.perf_counter() - t0
        self.series: dict[str, np.ndarray] | None = None
        self.track: dict[str, np.ndarray] | None = None
        self.series_progress = 0.0
        self.series_seconds: float | None = None
        self.series_error = ""
        self.series_skipped = 0  # messages lost to damaged chunks
        self._series_done = threading.Event()
        self._thread = None
        if background:
            self._thread = threading.Thread(target=self._build_series, name="replay-series", daemon=True)
            self._thread.start()

    # --- reading -------------------------------------------------------------

    @property
    def duration(self) -> float:
        return max(0.0, self.end_time - self.start_time)

    def count(self, role: str) -> int:
        ti = self.roles.get(role)
        return 0 if ti is None else len(ti.times)

    def times(self, role: str) -> np.ndarray:
        ti = self.roles.get(role)
        return np.zeros(0) if ti is None else ti.times

    def raw(self, role: str, i: int) -> bytes:
        """The CDR bytes of message ``i`` of ``role``; LogError when its chunk is damaged."""
        return self.reader.read(self.roles[role].topic, i).data

    def decode(self, role: str, i: int) -> Any:
        key = (role, int(i))
        with self._decoded_lock:
            msg = self._decoded.get(key)
            if msg is not None:
                self._decoded.move_to_end(key)
                return msg
        msg = deserialize(self.raw(role, i), self.roles[role].typename)
        with self._decoded_lock:
            self._decoded[key] = msg
            while len(self._decoded) > 256:
                self._decoded.popitem(last=False)
        return msg

    def index_at(self, role: str, t: float) -> int:
        """The last message of ``role`` logged at or before ``t`` (-1: none yet)."""
        ti = self.roles.get(role)
        return -1 if ti is None else ti.at(t)

    def state_at(self, t: float, roles: tuple[str, ...] | None = None) -> dict[str, tuple[int, float, Any]]:
        """{role: (index, log time, decoded message)}: the latest message of every
        topic at time ``t`` (roles with nothing logged by then are absent)."""
        out = {}
        for role in roles or tuple(self.roles):
            i = self.index_at(role, t)
            if i >= 0:
                out[role] = (i, float(self.roles[role].times[i]), self.decode(role, i))
        return out

    def topic_state_at(self, t: float) -> dict[str, tuple[float, Any]]:
        """Every topic of the file (also those without a role): {topic: (log time, message)}."""
        out = {}
        for topic, ti in self.topics.items():
            i = ti.at(t)
            if i >= 0:
                out[topic] = (float(ti.times[i]), self.reader.read(topic, i).decode())
        return out

    def frame_time(self, i: int) -> float:
        return float(self.roles["color"].times[i])

    # --- odometry and IMU around t ----------------------------------------------

    def odom_window(self, t0: float, t1: float) -> dict[str, np.ndarray]:
        """Odometry logged in [t0, t1]: stamps (header), positions, quats, linear and angular velocities."""
        ti = self.roles.get("odom")
        if ti is None:
            return _empty_odom()
        return _odom_arrays([self.decode_cheap("odom", i) for i in ti.between(t0, t1)])

    def decode_cheap(self, role: str, i: int) -> Any:
        """Decode without filling the seek cache (for windows of small messages)."""
        return deserialize(self.raw(role, i), self.roles[role].typename)

    def pose_at(self, t: float) -> tuple[np.ndarray, np.ndarray, Any] | None:
        """(R 3x3, p 3, odom message) of the latest odometry at t."""
        i = self.index_at("odom", t)
        if i < 0:
            return None
        msg = self.decode("odom", i)
        q = msg.pose.pose.orientation
        p = msg.pose.pose.position
        return quat_to_matrix(np.array([q.x, q.y, q.z, q.w])), np.array([p.x, p.y, p.z]), msg

    def future_path(self, t: float, horizon: float = 3.0) -> dict[str, np.ndarray]:
        """The path actually driven in (t, t + horizon], from odometry, in base_link at t.

        Returns ``times`` (s after t), ``points`` (N, 3) in base_link at t (the
        pose of the latest odometry at t is the origin), ``odom`` (N, 3)."""
        pose = self.pose_at(t)
        if pose is None:
            return {"times": np.zeros(0), "points": np.zeros((0, 3)), "odom": np.zeros((0, 3))}
        R, p0, msg0 = pose
        t_ref = stamp_seconds(msg0.header.stamp)
        w = self.odom_window(t, t + horizon + 0.2)
        keep = (w["stamps"] > t_ref) & (w["stamps"] <= t_ref + horizon + 1e-6)
        pts = w["positions"][keep]
        base = (pts - p0) @ R  # R^T (p - p0) for each row
        return {"times": w["stamps"][keep] - t_ref, "points": base, "odom": pts, "t_ref": t_ref}

    def future_at_steps(self, t: float, dt: float, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """The actual base_link position (at t's pose) at t + dt*h, h = 1..steps, and validity,
        interpolated between odometry samples."""
        fut = self.future_path(t, horizon=dt * steps)
        out = np.full((steps, 3), np.nan)
        valid = np.zeros(steps, bool)
        times = np.concatenate([[0.0], fut["times"]])
        pts = np.concatenate([np.zeros((1, 3)), fut["points"]])
        if len(times) >= 2:
            for h in range(steps):
                th = dt * (h + 1)
                if th <= times[-1] + 1e-6:
                    out[h] = [np.interp(th, times, pts[:, j]) for j in range(3)]
                    valid[h] = True
        return out, valid

    def imu_window(self, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray]:
        """(stamps, z acceleration) of the IMU messages logged in [t0, t1]."""
        ti = self.roles.get("imu")
        if ti is None:
            return np.zeros(0), np.zeros(0)
        st, z = [], []
        for i in ti.between(t0, t1):
            m = self.decode_cheap("imu", i)
            st.append(stamp_seconds(m.header.stamp))
            z.append(m.linear_acceleration.z)
        st_a, z_a = np.array(st, float), np.array(z, float)
        order = np.argsort(st_a, kind="stable")
        return st_a[order], z_a[order]

    def actual_bumpiness(self, t: float, dt: float, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """The bumpiness that happened at t + dt*h (h = 1..steps): variance of the
        IMU's z acceleration over the second before; NaN where the log has too little."""
        st, z = self.imu_window(t - BUMP_WINDOW - 0.1, t + dt * steps + 0.1)
        ends = t + dt * np.arange(1, steps + 1)
        if len(st) == 0:
            return ends - t, np.full(steps, np.nan)
        var, n = window_variance(st, z, ends, BUMP_WINDOW)
        # a window the log does not cover (end of the log) has no value
        var = np.where((n >= 3) & (ends <= st[-1] + 0.02), var, np.nan)
        return ends - t, var

    # --- whole-log series (background) ------------------------------------------------

    def _each(self, roles: list[str]):
        """(role, i, decoded message) for every message of ``roles``, in file order
        (each chunk is decompressed once)."""
        rows = []
        for ri, role in enumerate(roles):
            ti = self.roles[role]
            n = len(ti.times)
            rows.append(np.stack([np.full(n, ri), np.arange(n), ti.chunk.astype(np.int64), ti.rank], axis=1))
        if not rows:
            return
        items = np.concatenate(rows)
        items = items[np.lexsort((items[:, 3], items[:, 0], items[:, 2]))]
        for ri, i, _, _ in items.tolist():
            role = roles[ri]
            try:
                msg = deserialize(self.raw(role, i), self.roles[role].typename)
            except Exception:  # noqa: BLE001 - a damaged chunk leaves a gap in the series
                self.series_skipped += 1
                continue
            yield role, i, msg

    def _build_series(self) -> None:
        t0 = time.perf_counter()
        try:
            from cropnav.robot_agent.wire import plan_view

            roles = [r for r in ("odom", "imu", "status", "plan") if r in self.roles]
            total = sum(self.count(r) for r in roles) or 1
            odom = np.full((self.count("odom"), 10), np.nan)
            imu = np.full((self.count("imu"), 2), np.nan)
            status = np.full((self.count("status"), 2), np.nan)
            plan = np.full((self.count("plan"), 4), np.nan)
            for done, (role, i, m) in enumerate(self._each(roles)):
                if role == "odom":
                    p, q, v = m.pose.pose.position, m.pose.pose.orientation, m.twist.twist.linear
                    odom[i] = (stamp_seconds(m.header.stamp), p.x, p.y, p.z, q.x, q.y, q.z, q.w, v.x, v.y)
                elif role == "imu":
                    imu[i] = (stamp_seconds(m.header.stamp), m.linear_acceleration.z)
                elif role == "status":
                    status[i] = (stamp_seconds(m.header.stamp), m.bumpiness)
                else:
                    try:
                        v = plan_view(m)
                    except ValueError:
                        continue
                    k = v.chosen
                    ok = 0 <= k < len(v.total_cost)
                    plan[i] = (
                        v.stamp,
                        v.latency,
                        float(v.total_cost[k]) if ok else np.nan,
                        float(v.bumpiness[k, 0]) if ok and v.bumpiness.size else np.nan,
                    )
                if done % 1000 == 0:
                    self.series_progress = done / total
            out: dict[str, np.ndarray] = {}
            a = odom[np.isfinite(odom[:, 0])]
            imu = imu[np.isfinite(imu[:, 0])]
            status = status[np.isfinite(status[:, 0])]
            self.track = {"stamps": a[:, 0], "positions": a[:, 1:4], "quats": a[:, 4:8]}
            speed = np.copysign(np.hypot(a[:, 8], a[:, 9]), a[:, 8])
            out["speed"] = np.stack([a[:, 0], speed], axis=1)
            imu = imu[np.argsort(imu[:, 0], kind="stable")]
            st_a, z_a = imu[:, 0], imu[:, 1]
            out["zacc_raw"] = imu
            out["zacc"] = _peak_decimate(st_a, z_a, 0.05, 9.81)
            # actual bumpiness from the IMU at 10 Hz (what the models learn)
            if len(st_a):
                ends = np.arange(st_a[0] + BUMP_WINDOW, st_a[-1] + 1e-9, 0.1)
                var, _ = window_variance(st_a, z_a, ends, BUMP_WINDOW)
                out["bumpiness_imu"] = np.stack([ends, var], axis=1)
            else:
                out["bumpiness_imu"] = np.zeros((0, 2))
            out["bumpiness"] = status
            plan = plan[np.isfinite(plan[:, 0])]
            out["latency"] = plan[:, [0, 1]]
            out["cost"] = plan[np.isfinite(plan[:, 2])][:, [0, 2]]
            out["bumpiness_predicted"] = plan[np.isfinite(plan[:, 3])][:, [0, 3]]
            self.series = out
        except Exception as exc:  # noqa: BLE001 - the replay works without the series
            log.exception("building the series of %s failed", self.path)
            self.series_error = f"{type(exc).__name__}: {exc}"
        finally:
            self.series_progress = 1.0
            self.series_seconds = time.perf_counter() - t0
            self._series_done.set()

    def wait_series(self, timeout: float | None = None) -> bool:
        if self._thread is None and not self._series_done.is_set():
            self._build_series()
        return self._series_done.wait(timeout)

    def series_csv(self) -> str:
        """Every plotted series, one row per sample: series,t,value (t in log seconds)."""
        self.wait_series()
        buf = io.StringIO()
        buf.write("series,t,value\n")
        for name, arr in (self.series or {}).items():
            for t, v in arr.tolist():
                buf.write(f"{name},{t:.4f},{v:.6g}\n")
        return buf.getvalue()

    def close(self) -> None:
        self.reader.clear_cache()

    def summary(self) -> dict[str, Any]:
        md = self.metadata
        return {
            "name": self.path.name,
            "path": str(self.path),
            "start": self.start_time,
            "end": self.end_time,
            "duration": self.duration,
            "frames": self.count("color"),
            "frame_times": None,
            "topics": {t: {"type": ti.typename, "count": len(ti.times)} for t, ti in self.topics.items()},
            "roles": {r: ti.topic for r, ti in self.roles.items()},
            "truncated": self.truncated,
            "damage": self.damage,
            "indexed": self.reader.chunk_count > 0,
            "metadata": dataclasses.asdict(md) if md else {},
            "end_metadata": self.end_metadata,
            "open_seconds": round(self.open_seconds, 4),
        }


def _empty_odom() -> dict[str, np.ndarray]:
    z = np.zeros((0, 3))
    return {"stamps": np.zeros(0), "positions": z, "quats": np.zeros((0, 4)), "linear": z, "angular": z}


def _odom_arrays(msgs: list[Any]) -> dict[str, np.ndarray]:
    if not msgs:
        return _empty_odom()
    st = np.array([stamp_seconds(m.header.stamp) for m in msgs])
    pos = np.array([[m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z] for m in msgs])
    q = np.array(
        [
            [m.pose.pose.orientation.x, m.pose.pose.orientation.y, m.pose.pose.orientation.z, m.pose.pose.orientation.w]
            for m in msgs
        ]
    )
    lin = np.array([[m.twist.twist.linear.x, m.twist.twist.linear.y, m.twist.twist.linear.z] for m in msgs])
    ang = np.array([[m.twist.twist.angular.x, m.twist.twist.angular.y, m.twist.twist.angular.z] for m in msgs])
    order = np.argsort(st, kind="stable")
    return {
        "stamps": st[order],
        "positions": pos[order],
        "quats": q[order],
        "linear": lin[order],
        "angular": ang[order],
    }


def _peak_decimate(t: np.ndarray, v: np.ndarray, dt: float, centre: float) -> np.ndarray:
    """One sample per ``dt`` bucket: the one farthest from ``centre`` (bumps survive)."""
    if len(t) == 0:
        return np.zeros((0, 2))
    bucket = np.floor((t - t[0]) / dt).astype(np.int64)
    dev = np.abs(v - centre)
    order = np.lexsort((-dev, bucket))
    first = np.ones(len(order), bool)
    first[1:] = bucket[order][1:] != bucket[order][:-1]
    pick = np.sort(order[first])
    return np.stack([t[pick], v[pick]], axis=1)


def finite_or_none(x: float) -> float | None:
    return float(x) if x is not None and math.isfinite(x) else None
