"""`cropnav dataset`: recorded episodes (MCAP) -> a labelled, sharded data set.

::

    cropnav dataset build LOGS... -o DATA [--width 112 --height 64] [--test-episode last]
    cropnav dataset info DATA

``build`` takes MCAP files and folders of them (searched recursively, e.g. a
``cropnav collect`` output folder), and for every episode

1. reads the log with :class:`robot_agent.wire.LogReader`, the one reader of
   logs (so logs written by other tools with the same topics and types work
   too). A file without a summary (a recorder that was killed) is read up to
   its last good chunk; a file that is not an MCAP log at all is skipped with
   a message naming it;
2. decodes the low-rate streams (odometry, IMU, applied commands, image
   stamps) and labels them with :func:`planner.labels.make_samples`
   (H = 10 steps of 0.3 s by default), then drops every sample whose window
   spans a gap in the odometry or IMU stream, or runs past the end of the good
   part of a damaged log (see :func:`filter_samples`);
3. reads the log again, decodes only the images it needs (jpeg with
   the wire's ``decode_color``, 16UC1 depth with ``decode_depth``), resizes them to model
   resolution with :func:`planner.data.resize_rgbd` and appends the samples
   to a :class:`planner.data.ShardWriter` in time order.

Only one episode's low-rate streams and a handful of images are in memory at
a time. The camera model comes from the logs' camera_info + tf_static and must
be the same in every episode. docs/DATASET.md describes the data set, the
split and the figures measured.

Building a data set from robot logs is the robot layer's job: this module
reads the logs through the wire interface and produces the planner's shards
(:mod:`planner.data`) and labels (:mod:`planner.labels`).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import os
import sys
import time
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cropnav.planner.geometry import CameraModel, camera_from_dict, quat_to_matrix
from cropnav.planner.labels import EpisodeStreams, LabelConfig, Samples, hold_after_termination, make_samples

from .wire import TOPICS, LogError, LogMessage, LogReader, decode_color, decode_depth

__all__ = [
    "DEFAULT_HEIGHT",
    "DEFAULT_WIDTH",
    "BuildConfig",
    "EpisodeError",
    "EpisodeReport",
    "Streams",
    "TOPIC_NAMES",
    "after_termination",
    "build",
    "camera_from_log",
    "collect_inputs",
    "continued_past_termination",
    "episode_samples",
    "filter_samples",
    "main",
    "iter_frames",
    "open_log",
    "read_streams",
    "scan_camera",
    "topic_candidates",
]

# The streams a sample needs: the wire's topics (relative to the robot; /ROBOT/NAME in a log).
_STREAMS = {
    "color": TOPICS.COLOR,  # sensor_msgs/msg/CompressedImage (jpeg or png)
    "depth": TOPICS.DEPTH,  # sensor_msgs/msg/Image, 16UC1 mm (or 32FC1 m)
    "camera_info": TOPICS.CAMERA_INFO,  # sensor_msgs/msg/CameraInfo
    "tf_static": TOPICS.TF_STATIC,  # tf2_msgs/msg/TFMessage, base_link -> camera optical frame
    "imu": TOPICS.IMU,  # sensor_msgs/msg/Imu
    "odom": TOPICS.ODOM,  # nav_msgs/msg/Odometry, pose in odom, twist in base_link
    "cmd": TOPICS.CMD_APPLIED,  # ackermann_msgs/msg/AckermannDriveStamped
}
TOPIC_NAMES = {k: t.name for k, t in _STREAMS.items()}
EXPECTED_TYPES = {k: t.typename for k, t in _STREAMS.items()}
REQUIRED = ("color", "depth", "camera_info", "tf_static", "imu", "odom", "cmd")
EPISODE_METADATA = "cropnav.episode"
EPISODE_END_METADATA = "cropnav.episode_end"
BASE_FRAME = "base_link"


# The models' input resolution: planner.models.common.ModelConfig's image_width/height
# (the camera's 336 x 188 divided by 3; tests/test_dataset.py checks they agree). Not
# imported from there, because importing the models (torchvision) costs seconds.
DEFAULT_WIDTH, DEFAULT_HEIGHT = 112, 64


@dataclasses.dataclass(frozen=True, kw_only=True)
class BuildConfig:
    """How ``dataset build`` turns logs into samples (besides the labeller's LabelConfig)."""

    width: int = DEFAULT_WIDTH  # model input resolution (planner.models.common.ModelConfig's default)
    height: int = DEFAULT_HEIGHT
    depth_max: float = 10.0  # m; no return and farther are stored as this
    robot: str | None = None  # topic prefix; None: the episode metadata's robot, else 'raicart'
    max_imu_gap: float = 0.1  # s; a longer gap between IMU samples invalidates the samples whose bump windows span it
    pair_tolerance: float = 0.005  # s; colour and depth frames closer than this are one RGB-D frame
    shard_size: int = 512
    test_episode: str = "last"  # 'last', 'longest', 'none' or an episode id (see docs/DATASET.md)
    val_fraction: float = 0.2  # recorded with the split (planner.data.split_indices)
    # s after a collision or stall that windows can run into: an episode that ended so goes
    # on with the car held where it stopped (planner.labels.hold_after_termination) for this
    # long, less what its log already simulated past the termination (continued_seconds);
    # None = the horizon, H x dt (every window that starts before the termination), 0 = off
    hold_after_termination: float | None = None


class EpisodeError(Exception):
    """An episode that cannot be used; the message says why (the file is named by the caller)."""


# --------------------------------------------------------------------------------------------
# Reading MCAP logs
# --------------------------------------------------------------------------------------------


def open_log(path: str | os.PathLike) -> LogReader:
    """The episode's log through the one reader; EpisodeError (without the file's
    name: the caller names it) for a file that is not a readable MCAP log."""
    try:
        return LogReader(path)
    except (OSError, LogError) as exc:
        raise EpisodeError(str(exc).removeprefix(f"{path}: ")) from None


def _decoded(log: LogReader, topics: Iterable[str]) -> Iterator[tuple[str, int, Any]]:
    """(topic, log time ns, message) in log-time order; a message that does not
    decode ends the reading there, like a damaged chunk (``log.damage`` says where)."""
    m: LogMessage
    for m in log.messages(topics=topics):
        try:
            decoded = m.decode()
        except Exception as exc:  # noqa: BLE001 - everything before it is good
            log.damage = (log.damage + "; " if log.damage else "") + (
                f"{m.topic} at {m.log_time:.3f} s does not decode ({type(exc).__name__}: {exc})"
            )
            return
        yield m.topic, m.log_time_ns, decoded


def _stamp_ns(msg: Any) -> int:
    st = msg.header.stamp
    return int(st.sec) * 1_000_000_000 + int(st.nanosec)


def topic_candidates(robot: str) -> dict[str, str]:
    """Topic name as it may appear in a log -> logical stream (a key of TOPIC_NAMES)."""
    out = {}
    for key, name in TOPIC_NAMES.items():
        out[f"/{robot}/{name}"] = key
        out[f"{robot}/{name}"] = key
    out["/tf_static"] = "tf_static"
    return out


def _robot(log: LogReader, cfg: BuildConfig) -> str:
    if cfg.robot:
        return cfg.robot
    return log.all_metadata.get(EPISODE_METADATA, {}).get("robot") or "raicart"


# --------------------------------------------------------------------------------------------
# Camera model
# --------------------------------------------------------------------------------------------


def _transform_matrix(tr: Any) -> np.ndarray:
    T = np.eye(4)
    r = tr.rotation
    T[:3, :3] = quat_to_matrix(np.array([r.x, r.y, r.z, r.w], dtype=np.float64))
    T[:3, 3] = [tr.translation.x, tr.translation.y, tr.translation.z]
    return T


def camera_from_log(info: Any, tf_messages: Sequence[Any]) -> CameraModel:
    """The CameraModel of a CameraInfo placed by tf_static (base_link -> ... -> its frame).

    Chains of static transforms (base_link -> camera_link -> optical frame) are composed.
    """
    frame = info.header.frame_id
    parent_of: dict[str, tuple[str, np.ndarray]] = {}
    for tf in tf_messages:
        for ts in tf.transforms:
            parent_of[ts.child_frame_id.lstrip("/")] = (ts.header.frame_id.lstrip("/"), _transform_matrix(ts.transform))
    T = np.eye(4)
    f = frame.lstrip("/")
    for _ in range(16):
        if f == BASE_FRAME:
            break
        if f not in parent_of:
            raise EpisodeError(f"tf_static has no transform from {BASE_FRAME} to the camera frame {frame!r}")
        parent, Tpc = parent_of[f]
        T = Tpc @ T
        f = parent
    else:
        raise EpisodeError(f"tf_static: no chain from {BASE_FRAME} to {frame!r}")
    k = np.asarray(info.k, dtype=np.float64).reshape(-1)
    if k.size != 9 or k[0] <= 0 or k[4] <= 0 or int(info.width) <= 0 or int(info.height) <= 0:
        raise EpisodeError(f"camera_info has no usable intrinsics (k={k.tolist()}, {info.width}x{info.height})")
    return CameraModel(
        width=int(info.width),
        height=int(info.height),
        fx=float(k[0]),
        fy=float(k[4]),
        cx=float(k[2]),
        cy=float(k[5]),
        T_base_camera=T,
        frame_id=frame,
    )


def camera_difference(a: CameraModel, b: CameraModel, *, tol: float = 1e-6) -> str:
    """'' when a and b are the same camera (intrinsics and mount), else what differs."""
    diffs = []
    for name in ("width", "height"):
        if getattr(a, name) != getattr(b, name):
            diffs.append(f"{name} {getattr(a, name)} vs {getattr(b, name)}")
    for name in ("fx", "fy", "cx", "cy"):
        x, y = getattr(a, name), getattr(b, name)
        if abs(x - y) > tol * max(1.0, abs(x)):
            diffs.append(f"{name} {x:.6g} vs {y:.6g}")
    dT = np.abs(np.asarray(a.T_base_camera) - np.asarray(b.T_base_camera)).max()
    if dT > tol:
        diffs.append(f"T_base_camera differs by up to {dT:.3g}")
    return ", ".join(diffs)


def scan_camera(log: LogReader, cfg: BuildConfig) -> tuple[CameraModel, str]:
    """The episode's camera (its first camera_info, placed by the tf_static messages up to it)
    and the robot name its topics are under. Reads only the start of the file."""
    info, tfs = None, []
    robot = _robot(log, cfg)
    wanted = topic_candidates(robot)
    for topic, _, msg in _decoded(log, list(wanted)):
        key = wanted.get(topic)
        if key == "camera_info":
            info = info or msg
        elif key == "tf_static":
            tfs.append(msg)
        else:
            continue
        if info is not None and tfs:
            try:
                return camera_from_log(info, tfs), robot
            except EpisodeError:
                if len(tfs) > 50:  # a chain that never completes
                    raise
    if info is None:
        raise EpisodeError(f"no {TOPIC_NAMES['camera_info']} message" + (f" ({log.damage})" if log.damage else ""))
    if not tfs:
        raise EpisodeError(f"no {TOPIC_NAMES['tf_static']} message" + (f" ({log.damage})" if log.damage else ""))
    return camera_from_log(info, tfs), robot


# --------------------------------------------------------------------------------------------
# Streams of one episode (pass 1) and labelling
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(kw_only=True)
class Streams:
    """What pass 1 reads: the label streams, image stamps, and how the log ended."""

    origin_ns: int  # every relative time below is (stamp_ns - origin_ns) * 1e-9
    streams: EpisodeStreams
    color_ns: np.ndarray  # (M,) int64 stamps of the RGB-D frames (colour stamps), sorted
    depth_ns: np.ndarray  # (M,) matching depth stamps
    damaged: str  # '' or where the log broke off
    first_color: Any = None
    first_depth: Any = None
    camera_changes: int = 0  # camera_info messages that differ from the first
    color_from_log: bool = False  # image stamps are log times (the headers were unset)
    depth_from_log: bool = False

    @property
    def duration(self) -> float:
        s = self.streams
        stamps = [x for x in (s.odom_stamps, s.imu_stamps, s.camera_stamps) if len(x)]
        if not stamps:
            return 0.0
        return float(max(x[-1] for x in stamps) - min(x[0] for x in stamps))


def _sorted_unique(ns: list[int], *cols: list) -> tuple[np.ndarray, ...]:
    a = np.asarray(ns, dtype=np.int64)
    order = np.argsort(a, kind="stable")
    a = a[order]
    keep = np.ones(len(a), bool)
    keep[1:] = a[1:] != a[:-1]  # a repeated stamp: keep the first
    out = [a[keep]]
    for c in cols:
        arr = np.asarray(c, dtype=np.float64)
        out.append(arr[order][keep] if len(arr) else arr.reshape((0,) + arr.shape[1:]))
    return tuple(out)


def _check_types(log: LogReader, robot: str) -> None:
    types = log.topics
    for topic, key in topic_candidates(robot).items():
        got = types.get(topic, "")
        if got and got != EXPECTED_TYPES[key]:
            raise EpisodeError(f"{topic} is {got}, expected {EXPECTED_TYPES[key]}")


def read_streams(log: LogReader, robot: str, cfg: BuildConfig) -> Streams:
    """Pass 1: the low-rate streams and the image stamps (images are not decoded here)."""
    inv = topic_candidates(robot)
    _check_types(log, robot)
    odom_ns, odom_p, odom_q, odom_v, odom_w, odom_log = [], [], [], [], [], []
    imu_ns, imu_z, imu_log = [], [], []
    cmd_ns, cmd_v, cmd_s, cmd_log = [], [], [], []
    color_ns, depth_ns, color_log, depth_log = [], [], [], []
    first_color = first_depth = info0 = None
    camera_changes = 0
    wanted = [t for t, k in inv.items() if k != "tf_static"]
    types = log.topics
    for topic, log_ns, m in _decoded(log, wanted):
        key = inv[topic]
        got = types.get(topic, "")
        if got and got != EXPECTED_TYPES[key]:
            raise EpisodeError(f"{topic} is {got}, expected {EXPECTED_TYPES[key]}")
        if key == "odom":
            pp, tw = m.pose.pose, m.twist.twist
            odom_ns.append(_stamp_ns(m))
            odom_log.append(log_ns)
            odom_p.append((pp.position.x, pp.position.y, pp.position.z))
            odom_q.append((pp.orientation.x, pp.orientation.y, pp.orientation.z, pp.orientation.w))
            odom_v.append((tw.linear.x, tw.linear.y, tw.linear.z))
            odom_w.append((tw.angular.x, tw.angular.y, tw.angular.z))
        elif key == "imu":
            imu_ns.append(_stamp_ns(m))
            imu_log.append(log_ns)
            imu_z.append(m.linear_acceleration.z)
        elif key == "cmd":
            cmd_ns.append(_stamp_ns(m))
            cmd_log.append(log_ns)
            cmd_v.append(m.drive.speed)
            cmd_s.append(m.drive.steering_angle)
        elif key == "color":
            color_ns.append(_stamp_ns(m))
            color_log.append(log_ns)
            if first_color is None:
                first_color = m
        elif key == "depth":
            depth_ns.append(_stamp_ns(m))
            depth_log.append(log_ns)
            if first_depth is None:
                first_depth = m
        elif key == "camera_info":
            sig = (int(m.width), int(m.height), tuple(float(x) for x in m.k))
            if info0 is None:
                info0 = sig
            elif sig != info0:
                camera_changes += 1

    # Header stamps are the sensor times; a stream whose headers are all unset falls back to log times.
    def stamps(ns, log_ns):
        if len(ns) > 1 and not any(ns):
            return log_ns
        return ns

    odom_ns, imu_ns, cmd_ns = stamps(odom_ns, odom_log), stamps(imu_ns, imu_log), stamps(cmd_ns, cmd_log)
    color_from_log, depth_from_log = (
        color_ns is not stamps(color_ns, color_log),
        depth_ns is not stamps(depth_ns, depth_log),
    )
    color_ns, depth_ns = stamps(color_ns, color_log), stamps(depth_ns, depth_log)
    missing = [
        f"/{robot}/{TOPIC_NAMES[k]}"
        for k, ns in (("color", color_ns), ("depth", depth_ns), ("imu", imu_ns), ("odom", odom_ns), ("cmd", cmd_ns))
        if not ns
    ]
    if missing:
        raise EpisodeError(f"no messages on {', '.join(missing)}" + (f" ({log.damage})" if log.damage else ""))
    origin = min(min(odom_ns), min(imu_ns), min(cmd_ns), min(color_ns))

    o_ns, o_p, o_q, o_v, o_w = _sorted_unique(odom_ns, odom_p, odom_q, odom_v, odom_w)
    i_ns, i_z = _sorted_unique(imu_ns, imu_z)
    c_ns, c_v, c_s = _sorted_unique(cmd_ns, cmd_v, cmd_s)
    (col,) = _sorted_unique(color_ns)
    (dep,) = _sorted_unique(depth_ns)
    # Pair colour with the nearest depth frame.
    tol = int(round(cfg.pair_tolerance * 1e9))
    if len(dep):
        j = np.clip(np.searchsorted(dep, col), 1, max(len(dep) - 1, 1))
        cand = np.stack([dep[np.maximum(j - 1, 0)], dep[np.minimum(j, len(dep) - 1)]], axis=1)
        best = cand[np.arange(len(col)), np.argmin(np.abs(cand - col[:, None]), axis=1)]
        ok = np.abs(best - col) <= tol
        col, best = col[ok], best[ok]
    else:
        best = dep
    rel = lambda ns: (np.asarray(ns, dtype=np.int64) - origin) * 1e-9  # noqa: E731
    streams = EpisodeStreams(
        camera_stamps=rel(col),
        odom_stamps=rel(o_ns),
        odom_positions=o_p.reshape(-1, 3),
        odom_quats=o_q.reshape(-1, 4),
        odom_linear_velocity=o_v.reshape(-1, 3),
        odom_angular_velocity=o_w.reshape(-1, 3),
        imu_stamps=rel(i_ns),
        imu_accel_z=i_z,
        cmd_stamps=rel(c_ns),
        cmd_speed=c_v,
        cmd_steering=c_s,
    )
    return Streams(
        origin_ns=int(origin),
        streams=streams,
        color_ns=col,
        depth_ns=best,
        damaged=log.damage,
        first_color=first_color,
        first_depth=first_depth,
        camera_changes=camera_changes,
        color_from_log=color_from_log,
        depth_from_log=depth_from_log,
    )


def _spans_gap(stamps: np.ndarray, max_gap: float, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """For each window [lo, hi]: does a gap of more than max_gap between consecutive stamps overlap it?"""
    bad = np.zeros(len(lo), bool)
    if len(stamps) < 2:
        return bad
    d = np.diff(stamps)
    for g in np.flatnonzero(d > max_gap):
        a, b = stamps[g], stamps[g + 1]
        bad |= (lo < b) & (hi > a)
    return bad


def filter_samples(
    samples: Samples, streams: EpisodeStreams, label: LabelConfig, cfg: BuildConfig, *, damaged: bool
) -> tuple[Samples, dict[str, int]]:
    """Drop samples that make_samples accepts but a gap or a damaged end makes doubtful.

    make_samples already refuses interpolation across an odometry gap longer
    than max_odom_gap at the poses it needs, and command gaps longer than
    max_cmd_age. On top of that, a sample is dropped when

    - ``odom_gap``: any odometry gap > max_odom_gap lies inside [t, t + H dt]
      (even between two of its pose times);
    - ``imu_gap``: any IMU gap > max_imu_gap lies inside its bump windows
      [t + dt - bump_window, t + H dt];
    - ``damaged_end``: the log is damaged (truncated) and the sample's last
      step ends after the last IMU or odometry stamp, or after the last
      command plus one command period: make_samples' tolerances at the end of
      a log (hold the last command for max_cmd_age, a bump window within one
      IMU period of the end) are for logs that really ended there, not for
      ones that were cut off.

    Returns the kept samples and the number dropped per reason.
    """
    H, dt = label.horizon, label.dt
    t = samples.stamp
    end = t + H * dt
    reasons: dict[str, np.ndarray] = {
        "odom_gap": _spans_gap(np.asarray(streams.odom_stamps), label.max_odom_gap, t, end),
        "imu_gap": _spans_gap(np.asarray(streams.imu_stamps), cfg.max_imu_gap, t + dt - label.bump_window, end),
    }
    if damaged:
        cts = np.asarray(streams.cmd_stamps)
        period = float(np.median(np.diff(cts))) if len(cts) > 1 else 0.0
        limit = min(float(streams.imu_stamps[-1]), float(streams.odom_stamps[-1]), float(cts[-1]) + period)
        reasons["damaged_end"] = end > limit + 1e-6
    drop = np.zeros(len(t), bool)
    counts = {}
    for k, m in reasons.items():
        counts[k] = int((m & ~drop).sum())
        drop |= m
    keep = np.flatnonzero(~drop)
    kept = Samples(**{f.name: getattr(samples, f.name)[keep] for f in dataclasses.fields(Samples)})
    return kept, {k: v for k, v in counts.items() if v}


TERMINATIONS_HELD = (
    "stuck",
    "collision",
)  # the car stays where it stopped (not off_map, flipped: no ground truth of that)


def continued_seconds(episode_end: dict[str, str]) -> float:
    """Seconds the episode's driver simulated on past a collision or stall
    (``continue_after_s`` in its end metadata, written by
    ``robot_agent.recorder``): its log already holds them. A log without the
    field (written before it existed, or by another tool) is a legacy one: 0."""
    value = (episode_end or {}).get("continue_after_s", "")
    try:
        seconds = float(value) if value not in ("", None) else 0.0
    except (TypeError, ValueError):
        return 0.0
    return seconds if math.isfinite(seconds) and seconds > 0 else 0.0


def continued_past_termination(episode_end: dict[str, str]) -> bool:
    """Whether the log holds simulated seconds after its collision or stall (:func:`continued_seconds` > 0)."""
    return continued_seconds(episode_end) > 0


def hold_seconds(cfg: BuildConfig, label: LabelConfig) -> float:
    """The seconds after a termination that windows may run into: ``cfg.hold_after_termination``,
    or the horizon (H x dt) when it is None, so that a longer horizon does not lose its collisions."""
    if cfg.hold_after_termination is None:
        return float(label.horizon) * float(label.dt)
    return float(cfg.hold_after_termination)


def appended_hold(episode_end: dict[str, str], hold: float, *, damaged: str = "") -> float:
    """Seconds of held pose appended to the episode: ``hold`` less what its log simulated past the
    termination, for an intact episode that ended stuck or in a collision; else 0."""
    if (episode_end or {}).get("ended_by", "") not in TERMINATIONS_HELD or damaged:
        return 0.0
    return max(0.0, float(hold) - continued_seconds(episode_end))


def after_termination(episode_end: dict[str, str], hold: float, *, damaged: str = "") -> str:
    """What follows the episode's end in its samples: ``"continued"`` (it ended
    stuck or in a collision and its log holds the seconds after, simulated;
    a held pose is appended only for what the log lacks of ``hold``: see
    :func:`appended_hold`), ``"held"`` (it ended so, legacy log, intact, and
    ``hold`` > 0: the car held where it stopped), or ``""`` (neither: another
    ending, a truncated log, or the hold off)."""
    if (episode_end or {}).get("ended_by", "") not in TERMINATIONS_HELD:
        return ""
    if continued_past_termination(episode_end):
        return "continued"
    if hold > 0 and not damaged:
        return "held"
    return ""


def episode_samples(
    streams: Streams, label: LabelConfig, cfg: BuildConfig, *, ended_by: str = "", continued: float = 0.0
) -> tuple[Samples, dict[str, int]]:
    """Label one episode's streams: make_samples, then :func:`filter_samples`.

    An intact episode that ended by a termination in :data:`TERMINATIONS_HELD`
    is continued with the car held (planner.labels.hold_after_termination)
    before labelling, for :func:`hold_seconds` less the ``continued`` seconds
    its driver already simulated past the termination (the log holds those):
    a 3 s continuation covers a 3 s horizon, and a 6 s one gets 3 s held."""
    es = streams.streams
    end = {"ended_by": ended_by, "continue_after_s": str(continued)}
    held = appended_hold(end, hold_seconds(cfg, label), damaged=streams.damaged)
    if held > 0:
        es = hold_after_termination(es, held)
    raw = make_samples(es, config=label)
    frames = len(range(0, len(es.camera_stamps), max(int(label.stride), 1)))
    kept, dropped = filter_samples(raw, es, label, cfg, damaged=bool(streams.damaged))
    dropped = {"labeller": frames - len(raw), **dropped}
    return kept, {k: v for k, v in dropped.items() if v}


# --------------------------------------------------------------------------------------------
# Images (pass 2)
# --------------------------------------------------------------------------------------------


def _check_images(streams: Streams, camera: CameraModel) -> None:
    try:
        rgb = decode_color(streams.first_color)
        depth = decode_depth(streams.first_depth)
    except ValueError as exc:
        raise EpisodeError(f"first frame: {exc}") from None
    want = (camera.height, camera.width)
    if rgb.shape[:2] != want or depth.shape != want:
        raise EpisodeError(
            f"image size (colour {rgb.shape[1]}x{rgb.shape[0]}, depth {depth.shape[1]}x{depth.shape[0]}) "
            f"differs from camera_info's {camera.width}x{camera.height}"
        )


def iter_frames(
    log: LogReader,
    robot: str,
    streams: Streams,
    frames: np.ndarray,
    cfg: BuildConfig,
    bad: set[int],
    *,
    shape: tuple[int, int],
) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """Pass 2: (frame index, rgb, depth_mm) at model resolution for each of ``frames``, in frame order.

    Frames arrive in log order; a small reorder buffer hands them out sorted.
    A frame whose image cannot be decoded (or has another size) is added to
    ``bad`` and skipped.
    """
    from cropnav.planner.data import resize_rgbd

    need = set(int(i) for i in frames)
    by_color = {int(ns): int(i) for i, ns in enumerate(streams.color_ns) if int(i) in need}
    by_depth = {int(ns): int(i) for i, ns in enumerate(streams.depth_ns) if int(i) in need}
    fallback_color, fallback_depth = streams.color_from_log, streams.depth_from_log
    order = sorted(need)
    pos = 0
    partial: dict[int, list] = {}
    ready: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    done: set[int] = set()
    inv = {t: k for t, k in topic_candidates(robot).items() if k in ("color", "depth")}
    for topic, log_ns, m in _decoded(log, list(inv)):
        is_color = inv[topic] == "color"
        ns = log_ns if (fallback_color if is_color else fallback_depth) else _stamp_ns(m)
        i = (by_color if is_color else by_depth).get(ns)
        if i is None or i in done:
            continue
        slot = partial.setdefault(i, [None, None])
        k = 0 if is_color else 1
        if slot[k] is not None:
            continue
        try:
            slot[k] = decode_color(m) if is_color else decode_depth(m)
        except ValueError:
            slot[k] = False
        if slot[0] is None or slot[1] is None:
            continue
        del partial[i]
        done.add(i)
        rgb, depth = slot
        if rgb is False or depth is False or rgb.shape[:2] != depth.shape or depth.shape != tuple(shape):
            bad.add(i)
        else:
            ready[i] = resize_rgbd(rgb, depth, width=cfg.width, height=cfg.height, depth_max=cfg.depth_max)
        while pos < len(order) and (order[pos] in ready or order[pos] in bad):
            j = order[pos]
            pos += 1
            if j in ready:
                yield (j, *ready.pop(j))
    # Whatever never arrived complete (a read error in pass 2) is bad too.
    while pos < len(order):
        j = order[pos]
        pos += 1
        if j in ready:
            yield (j, *ready.pop(j))
        else:
            bad.add(j)


# --------------------------------------------------------------------------------------------
# Building a data set
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(kw_only=True)
class EpisodeReport:
    """One input file's fate, as recorded in the index metadata ('sources')."""

    id: int
    file: str
    bytes: int = 0
    status: str = "ok"  # ok | truncated | skipped
    reason: str = ""
    world_seed: int | None = None
    episode: dict[str, str] = dataclasses.field(default_factory=dict)  # the 'cropnav.episode' metadata
    episode_end: dict[str, str] = dataclasses.field(default_factory=dict)
    duration_s: float = 0.0
    frames: int = 0
    samples: int = 0
    dropped: dict[str, int] = dataclasses.field(default_factory=dict)
    first_stamp: float | None = None  # s, log clock
    seconds: float = 0.0  # wall time spent
    # after its collision or stall: "continued" (simulated, in the log), "held" (appended), "" (neither)
    after_termination: str = ""
    held_s: float = 0.0  # s of held pose appended (for a continued log: what it lacked of the horizon)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def line(self) -> str:
        head = f"[{self.id}] {self.file}: "
        if self.status == "skipped":
            return head + f"skipped: {self.reason}"
        drops = ", ".join(f"{k} {v}" for k, v in self.dropped.items())
        s = (
            f"{self.samples} samples from {self.frames} frames, {self.duration_s:.1f} s"
            + (f", world {self.world_seed}" if self.world_seed is not None else "")
            + (f" (dropped: {drops})" if drops else "")
        )
        ended = self.episode_end.get("ended_by", "")
        if self.after_termination == "continued":
            s += f"; continued past its {ended} in the log ({self.episode_end.get('continue_after_s')} s simulated)"
            if self.held_s > 0:
                s += f", then held {self.held_s:g} s"
        elif self.after_termination == "held":
            s += f"; held after its {ended}"
        if self.status == "truncated":
            s += f"; TRUNCATED, used up to the damage: {self.reason}"
        elif self.reason:
            s += f"; {self.reason}"
        return head + s


def collect_inputs(paths: Sequence[str | os.PathLike]) -> list[Path]:
    """Files as given and every *.mcap under given folders (sorted), without duplicates."""
    out: list[Path] = []
    seen = set()
    for p in paths:
        p = Path(p)
        if p.is_dir():
            found = sorted(q for q in p.rglob("*.mcap") if q.is_file())
            if not found:
                print(f"cropnav dataset: warning: no .mcap files under {p}", file=sys.stderr)
        elif p.exists():
            found = [p]
        else:
            raise FileNotFoundError(f"{p}: no such file or folder")
        for q in found:
            key = q.resolve()
            if key not in seen:
                seen.add(key)
                out.append(q)
    return out


def _world_seed(meta: dict[str, str]) -> int | None:
    try:
        v = meta.get("world_seed", "")
        return int(v) if v not in ("", None) else None
    except (TypeError, ValueError):
        return None


def _choose_test(reports: list[EpisodeReport], rule: str) -> list[int]:
    used = [r for r in reports if r.samples > 0]
    if len(used) < 2 or rule == "none":
        return []
    if rule == "last":
        return [max(r.id for r in used)]
    if rule == "longest":
        return [max(used, key=lambda r: (r.samples, r.id)).id]
    eid = int(rule)
    if eid not in {r.id for r in used}:
        raise ValueError(f"--test-episode {eid}: no such episode with samples (have {[r.id for r in used]})")
    return [eid]


def _write_index(root: Path, index: dict) -> None:
    tmp = root / ".index.json.tmp"
    tmp.write_text(json.dumps(index, indent=1))
    os.replace(tmp, root / "index.json")


def build(
    inputs: Sequence[str | os.PathLike],
    out: str | os.PathLike,
    *,
    label: LabelConfig | None = None,
    config: BuildConfig | None = None,
    overwrite: bool = False,
    progress: bool = True,
    echo=print,
    threads: int | None = 1,
) -> dict:
    """Build a data set in ``out`` from MCAP logs; returns the written index (index.json).

    Raises FileNotFoundError for a missing input, ValueError when the logs'
    cameras differ or nothing usable was found, FileExistsError when ``out``
    holds a data set and ``overwrite`` is False. ``threads``: torch threads while
    building (images are resized one at a time: one thread is fastest, and
    much faster than several on a busy machine); None leaves torch's setting.
    """
    import torch

    saved = torch.get_num_threads()
    if threads:
        torch.set_num_threads(int(threads))
    try:
        return _build(inputs, out, label=label, config=config, overwrite=overwrite, progress=progress, echo=echo)
    finally:
        torch.set_num_threads(saved)


def _build(inputs, out, *, label, config, overwrite, progress, echo) -> dict:
    from tqdm import tqdm

    from cropnav.planner.data import ShardDataset, ShardWriter, split_indices

    label = label or LabelConfig()
    cfg = config or BuildConfig()
    files = collect_inputs(inputs)
    if not files:
        raise ValueError("no .mcap files given")
    t_start = time.perf_counter()

    # Scan: open every file, find its topics and camera; check the cameras agree before writing anything.
    reports: list[EpisodeReport] = []
    logs: dict[int, tuple[LogReader, str, CameraModel]] = {}
    camera: CameraModel | None = None
    camera_src = None
    for i, path in enumerate(files):
        rep = EpisodeReport(id=i, file=str(path))
        reports.append(rep)
        try:
            rep.bytes = path.stat().st_size
            log = open_log(path)
            cam, robot = scan_camera(log, cfg)
        except EpisodeError as exc:
            rep.status, rep.reason = "skipped", str(exc)
            continue
        rep.episode = dict(log.all_metadata.get(EPISODE_METADATA, {}))
        rep.episode_end = dict(log.all_metadata.get(EPISODE_END_METADATA, {}))
        rep.world_seed = _world_seed(rep.episode)
        if camera is None:
            camera, camera_src = cam, path
        else:
            diff = camera_difference(camera, cam)
            if diff:
                raise ValueError(
                    f"{path}: its camera differs from {camera_src}'s ({diff}); "
                    "a data set holds one camera: build them separately"
                )
        logs[i] = (log, robot, cam)
    for rep in reports:
        if rep.status == "skipped":
            echo(rep.line())
    if camera is None:
        raise ValueError("no usable episode: " + "; ".join(f"{r.file}: {r.reason}" for r in reports))

    metadata = {
        "builder": "cropnav.robot_agent.dataset",
        "built_at": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "inputs": [str(p) for p in inputs],
        "labels": dataclasses.asdict(label),
        "build": {**dataclasses.asdict(cfg), "hold_after_termination": hold_seconds(cfg, label)},
        "sources": [r.to_dict() for r in reports],
    }
    try:
        from importlib.metadata import version

        metadata["software_version"] = version("cropnav")
    except Exception:  # noqa: BLE001
        metadata["software_version"] = "0+unknown"
    writer = ShardWriter(
        out,
        image_width=cfg.width,
        image_height=cfg.height,
        camera=camera,
        horizon=label.horizon,
        dt=label.dt,
        shard_size=cfg.shard_size,
        depth_max=cfg.depth_max,
        metadata=metadata,
        overwrite=overwrite,
    )
    root = Path(out)
    bar = tqdm(total=len(files), unit="ep", desc="dataset", disable=not progress, dynamic_ncols=True, file=sys.stderr)
    bar.update(len(files) - len(logs))
    try:
        for i, (log, robot, cam) in logs.items():
            rep = reports[i]
            t0 = time.perf_counter()
            try:
                streams = read_streams(log, robot, cfg)
                if streams.camera_changes:
                    raise EpisodeError(
                        f"camera_info changes within the episode ({streams.camera_changes} messages differ)"
                    )
                _check_images(streams, cam)
                hold = hold_seconds(cfg, label)
                rep.after_termination = after_termination(rep.episode_end, hold, damaged=streams.damaged)
                rep.held_s = appended_hold(rep.episode_end, hold, damaged=streams.damaged)
                samples, dropped = episode_samples(
                    streams,
                    label,
                    cfg,
                    ended_by=rep.episode_end.get("ended_by", ""),
                    continued=continued_seconds(rep.episode_end),
                )
            except EpisodeError as exc:
                rep.status, rep.reason = "skipped", str(exc)
            else:
                rep.frames = len(streams.streams.camera_stamps)
                rep.duration_s = round(streams.duration, 3)
                rep.first_stamp = streams.origin_ns * 1e-9
                rep.dropped = dropped
                if streams.damaged:
                    rep.status, rep.reason = "truncated", streams.damaged
                bad: set[int] = set()
                k = 0
                pos = {int(f): n for n, f in enumerate(samples.frame_index)}
                origin = streams.origin_ns * 1e-9
                for frame, rgb, depth in iter_frames(
                    log, robot, streams, samples.frame_index, cfg, bad, shape=(cam.height, cam.width)
                ):
                    n = pos[frame]
                    writer.add(
                        {
                            "rgb": rgb,
                            "depth_mm": depth,
                            "state": samples.state[n],
                            "actions": samples.actions[n],
                            "dp": samples.dp[n],
                            "dr": samples.dr[n],
                            "bump": samples.bump[n],
                            "positions": samples.positions[n],
                            "episode": i,
                            "stamp": origin + float(samples.stamp[n]),
                        }
                    )
                    k += 1
                if bad:
                    rep.dropped["bad_image"] = len(bad)
                rep.samples = k
                if not k and rep.status == "ok":
                    rep.reason = "no samples (shorter than the horizon, or no valid window)"
            rep.seconds = round(time.perf_counter() - t0, 3)
            metadata["sources"][i] = rep.to_dict()
            writer.index["metadata"] = metadata
            bar.update(1)
            if progress:
                bar.write(rep.line(), file=sys.stdout)
            else:
                echo(rep.line())
        writer.close()
    finally:
        bar.close()

    index = writer.index
    test = _choose_test(reports, cfg.test_episode)
    episodes = ShardDataset(root).all_episodes() if index["count"] else np.zeros(0, np.int32)
    split = split_indices(episodes, test_episodes=test, val_fraction=cfg.val_fraction)
    wall = time.perf_counter() - t_start
    written = sum(f.stat().st_size for f in root.rglob("*") if f.is_file())
    metadata["split"] = {
        "test_episodes": test,
        "rule": cfg.test_episode,
        "val_fraction": cfg.val_fraction,
        "block": 30,
        "seed": 0,
        "counts": {k: int(len(v)) for k, v in split.items()},
        "how": "planner.data.split_indices(episodes, test_episodes=test_episodes, val_fraction=val_fraction); "
        "`cropnav train` holds out the last episode by default, which is rule 'last'",
    }
    metadata["summary"] = {
        "episodes": len(reports),
        "used": sum(r.samples > 0 for r in reports),
        "skipped": sum(r.status == "skipped" for r in reports),
        "truncated": sum(r.status == "truncated" for r in reports),
        # after a collision or stall: simulated on in the log / a held pose appended (--hold-after-termination)
        "continued": sum(r.status != "skipped" and r.after_termination == "continued" for r in reports),
        "held": sum(r.status != "skipped" and r.after_termination == "held" for r in reports),
        # continued ones held on for what their log lacked of the horizon (appended_hold)
        "topped_up": sum(
            r.status != "skipped" and r.after_termination == "continued" and r.held_s > 0 for r in reports
        ),
        "samples": int(index["count"]),
        "wall_seconds": round(wall, 2),
        "samples_per_second": round(index["count"] / wall, 1) if wall > 0 else None,
        "bytes_written": int(written),
    }
    index["metadata"] = metadata
    # ShardWriter wrote index.json at its last flush; the split and summary come after it.
    _write_index(root, index)
    return index


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------


def _after_termination_counts(sm: dict) -> str:
    return (
        f"{sm.get('continued', 0)} episode(s) continued in the log (simulated)"
        + (f" ({sm['topped_up']} of them then held to the horizon)" if sm.get("topped_up") else "")
        + f", {sm.get('held', 0)} held (--hold-after-termination)"
    )


def _print_info(root: Path) -> int:
    path = root / "index.json"
    from cropnav.planner.cli_args import usage_error

    if not path.exists():
        return usage_error("cropnav dataset info", f"{root} holds no data set (no index.json)")
    try:
        idx = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        return usage_error("cropnav dataset info", f"{path} is not a cropnav data set ({exc})")
    if not isinstance(idx, dict) or idx.get("format") != "cropnav-shards":
        return usage_error("cropnav dataset info", f"{path} is not a cropnav data set")
    md = idx.get("metadata", {})
    cam = camera_from_dict(idx["camera"])
    print(
        f"{root}: {idx['count']} samples in {len(idx['shards'])} shard(s), "
        f"images {idx['image_width']}x{idx['image_height']} (camera {cam.width}x{cam.height}, "
        f"fx {cam.fx:.1f} fy {cam.fy:.1f}), H = {idx['horizon']} x {idx['dt']} s"
    )
    lab = md.get("labels")
    if lab:
        print("labeller: " + ", ".join(f"{k}={v}" for k, v in lab.items()))
    sources = md.get("sources", [])
    if sources:
        print(f"{'id':>4} {'samples':>7} {'frames':>6} {'seconds':>7} {'world':>5}  status     file")
        for s in sources:
            w = "" if s.get("world_seed") is None else str(s["world_seed"])
            status = s["status"] + ("" if not s.get("reason") else "*")
            print(
                f"{s['id']:>4} {s['samples']:>7} {s['frames']:>6} {s['duration_s']:>7.1f} {w:>5}  {status:10s} {s['file']}"
            )
        notes = [s for s in sources if s.get("reason")]
        for s in notes:
            print(f"  * [{s['id']}] {s['reason']}")
    split = md.get("split")
    if split:
        c = split.get("counts", {})
        print(
            f"split: test episode(s) {split['test_episodes']} (rule {split['rule']}); "
            f"train {c.get('train')}, val {c.get('val')}, test {c.get('test')} samples"
        )
    st = idx.get("stats", {})
    if st.get("dp", {}).get("count"):
        dp, bump = st["dp"], st["bump"]
        print(
            "dp mean " + ", ".join(f"{x:.3f}" for x in dp["mean"]) + " m; bump mean "
            f"{bump['mean'][0]:.3g} std {bump['std'][0]:.3g}"
        )
    sm = md.get("summary")
    if sm:
        if "continued" in sm:  # data sets built before the field: not said
            print(f"after a collision or stall: {_after_termination_counts(sm)}")
        print(
            f"built in {sm['wall_seconds']} s ({sm['samples_per_second']} samples/s), "
            f"{sm['bytes_written'] / 1e6:.1f} MB"
        )
    return 0


def build_parser() -> argparse.ArgumentParser:
    from cropnav.planner.cli_args import ArgumentParser, float_range, positive_float, positive_int

    w, h = DEFAULT_WIDTH, DEFAULT_HEIGHT
    lc = LabelConfig()
    p = ArgumentParser(prog="cropnav dataset", description="Labelled data sets from recorded episodes.")
    sub = p.add_subparsers(dest="cmd", metavar="COMMAND", required=True)
    b = sub.add_parser(
        "build",
        help="label MCAP episodes and write a sharded data set",
        description="Label MCAP episodes (files, or folders searched for *.mcap) and write a "
        "sharded data set (planner.data format). See docs/DATASET.md.",
    )
    b.add_argument("logs", nargs="+", metavar="LOGS", help="MCAP files or folders of them")
    b.add_argument("-o", "--out", required=True, metavar="DATA", help="data set folder to write")
    b.add_argument("--width", type=positive_int, default=w, help=f"image width at model resolution (default {w})")
    b.add_argument("--height", type=positive_int, default=h, help=f"image height at model resolution (default {h})")
    b.add_argument("--horizon", type=positive_int, default=lc.horizon, help=f"steps per sample (default {lc.horizon})")
    b.add_argument("--dt", type=positive_float, default=lc.dt, help=f"seconds per step (default {lc.dt})")
    b.add_argument(
        "--stride", type=positive_int, default=lc.stride, help="use every N-th camera frame as a sample start"
    )
    b.add_argument(
        "--action-mode",
        choices=("mean", "start"),
        default=lc.action_mode,
        help="command per step: time average over the step, or the one at its start",
    )
    b.add_argument(
        "--max-odom-gap",
        type=positive_float,
        default=lc.max_odom_gap,
        help=f"s; no sample spans a longer odometry gap (default {lc.max_odom_gap})",
    )
    b.add_argument(
        "--max-cmd-age",
        type=positive_float,
        default=lc.max_cmd_age,
        help=f"s; no sample spans a longer gap in the applied commands (default {lc.max_cmd_age})",
    )
    b.add_argument(
        "--max-imu-gap",
        type=positive_float,
        default=BuildConfig.max_imu_gap,
        help=f"s; no bump window spans a longer IMU gap (default {BuildConfig.max_imu_gap})",
    )
    b.add_argument("--depth-max", type=positive_float, default=BuildConfig.depth_max, help="m (default 10)")
    b.add_argument("--robot", default=None, help="topic prefix (default: from the episode metadata, else raicart)")
    b.add_argument(
        "--test-episode",
        default="last",
        help="held-out test episode: last (default, what `cropnav train` assumes), longest, none, or an id",
    )
    b.add_argument(
        "--hold-after-termination",
        type=float_range(0.0, 30.0, unit="s"),
        default=BuildConfig.hold_after_termination,
        metavar="S",
        help="let windows run S seconds past a collision or stall: episodes that ended so go on with the car held "
        "where it stopped, for S less what their log simulated past the termination (collect --continue-after) "
        "(default: the horizon, H x dt; 0: off); see docs/DATASET.md",
    )
    b.add_argument(
        "--shard-size", type=positive_int, default=BuildConfig.shard_size, help="samples per shard (default 512)"
    )
    b.add_argument("--overwrite", action="store_true", help="replace a data set already in DATA")
    b.add_argument("--no-progress", action="store_true", help="no progress bar")
    i = sub.add_parser("info", help="print what a data set holds")
    i.add_argument("data", metavar="DATA")
    return p


def main(argv: list[str] | None = None) -> int:
    from cropnav.planner.cli_args import usage_error

    args = build_parser().parse_args(argv)
    if args.cmd == "info":
        return _print_info(Path(args.data))
    if args.test_episode not in ("last", "longest", "none"):
        try:
            int(args.test_episode)
        except ValueError:
            return usage_error(
                "cropnav dataset build",
                f"--test-episode must be last, longest, none or an id, not {args.test_episode!r}",
            )
    label = LabelConfig(
        horizon=args.horizon,
        dt=args.dt,
        stride=args.stride,
        action_mode=args.action_mode,
        max_odom_gap=args.max_odom_gap,
        max_cmd_age=args.max_cmd_age,
    )
    cfg = BuildConfig(
        width=args.width,
        height=args.height,
        depth_max=args.depth_max,
        robot=args.robot,
        max_imu_gap=args.max_imu_gap,
        shard_size=args.shard_size,
        test_episode=args.test_episode,
        hold_after_termination=args.hold_after_termination,
    )
    try:
        index = build(
            args.logs, args.out, label=label, config=cfg, overwrite=args.overwrite, progress=not args.no_progress
        )
    except FileExistsError as exc:
        return usage_error("cropnav dataset build", f"{exc}; pass --overwrite or another -o")
    except (FileNotFoundError, ValueError) as exc:
        return usage_error("cropnav dataset build", str(exc))
    sm = index["metadata"]["summary"]
    split = index["metadata"]["split"]
    print(
        f"wrote {sm['samples']} samples from {sm['used']} of {sm['episodes']} episode(s) "
        f"({sm['skipped']} skipped, {sm['truncated']} truncated) to {args.out}: "
        f"{sm['bytes_written'] / 1e6:.1f} MB in {sm['wall_seconds']:.1f} s ({sm['samples_per_second']} samples/s); "
        f"test episode(s) {split['test_episodes']}, train/val/test {split['counts']['train']}/"
        f"{split['counts']['val']}/{split['counts']['test']}; after a collision or stall: "
        + _after_termination_counts(sm)
    )
    return 0 if sm["samples"] else 1


if __name__ == "__main__":
    from cropnav.planner.cli_args import run_main

    raise SystemExit(run_main(main, prog="cropnav dataset"))
