"""What a Foxglove or rviz user looks for: every topic's rate and size, the latest
message as a tree, and any numeric field of it as a time series.

:class:`TopicMonitor` listens to every topic of the wire (``TOPICS.all()``) as
raw CDR bytes: it counts messages and bytes, reads each message's header stamp
and keeps only the latest payload, which it decodes on demand (the inspector
asks for one topic at a time, so nothing is decoded that nobody looks at).
Rates are counted over a window of the messages' own stamps, (n - 1) /
(last - first): messages that arrive late and together (a busy machine, a
stalled network) cannot read faster than the sensor ran.

The same functions serve the replay (:func:`message_tree`, :func:`field_value`,
:func:`stamp_rate`), there over the log's messages.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import re
import struct
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np

from cropnav.robot_agent.wire import TOPICS, Topic, deserialize, stamp_seconds

__all__ = [
    "MAX_WATCHES",
    "RATE_WINDOW_S",
    "TopicMonitor",
    "cdr_stamp",
    "field_value",
    "message_tree",
    "numeric_paths",
    "stamp_rate",
]

RATE_WINDOW_S = 2.0  # s of the messages' own stamps a rate is counted over
MAX_WATCHES = 8  # numeric fields plotted at once (each decodes its topic's every message)
ARRAY_HEAD = 8  # values of a long array shown in the tree
PATH_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\[\d{1,6}\])?(\.[A-Za-z_][A-Za-z0-9_]*(\[\d{1,6}\])?){0,15}$")
# tf2_msgs/TFMessage starts with a sequence; every other cropnav topic with a std_msgs/Header
_NO_HEADER = {"tf2_msgs/msg/TFMessage"}


def cdr_stamp(data: bytes | memoryview, typename: str) -> float | None:
    """The header stamp of a CDR message, read without decoding it (None: no header).

    CDR is a 4-byte encapsulation header (byte 1: 0 big-, 1 little-endian) and
    then the message; a message that starts with a std_msgs/Header starts with
    its stamp (int32 sec, uint32 nanosec). TFMessage's first transform carries
    one after the sequence length."""
    offset = 8 if typename in _NO_HEADER else 4
    if len(data) < offset + 8:
        return None
    if typename in _NO_HEADER and struct.unpack_from("<I" if data[1] else ">I", data, 4)[0] == 0:
        return None
    sec, nsec = struct.unpack_from("<iI" if data[1] else ">iI", data, offset)
    if sec < 0 or nsec >= 1_000_000_000:
        return None
    return sec + nsec * 1e-9


def stamp_rate(stamps: Sequence[float], *, window: float = RATE_WINDOW_S) -> float | None:
    """Messages per second over the last ``window`` s of their stamps (None: fewer than two)."""
    s = [t for t in stamps if t is not None and math.isfinite(t)]
    if len(s) < 2:
        return None
    last = s[-1]
    s = [t for t in s if t >= last - window]
    span = s[-1] - s[0]
    if len(s) < 2 or span <= 0:
        return None
    return (len(s) - 1) / span


# --- a message as a tree ------------------------------------------------------------


def message_tree(message: Any, *, head: int = ARRAY_HEAD, depth: int = 0) -> Any:
    """A decoded message as JSON: fields in order; arrays longer than ``head``
    as ``{"array": dtype, "len": n, "head": [...]}`` (byte data: length only), so
    that an image or a plan stays a few hundred bytes."""
    if depth > 16:
        return "…"
    if dataclasses.is_dataclass(message) and not isinstance(message, type):
        return {
            f.name: message_tree(getattr(message, f.name), head=head, depth=depth + 1)
            for f in dataclasses.fields(message)
            if f.name != "__msgtype__"
        }
    if isinstance(message, np.ndarray):
        flat = message.reshape(-1)
        if message.dtype == np.uint8 and flat.size > head:
            return {"array": "uint8", "len": int(flat.size), "bytes": int(flat.size)}
        if flat.size > head:
            return {"array": str(message.dtype), "len": int(flat.size), "head": [_scalar(v) for v in flat[:head]]}
        return [_scalar(v) for v in flat]
    if isinstance(message, (list, tuple)):
        if len(message) > head:
            return {
                "array": "list",
                "len": len(message),
                "head": [message_tree(v, head=head, depth=depth + 1) for v in message[:head]],
            }
        return [message_tree(v, head=head, depth=depth + 1) for v in message]
    return _scalar(message)


def _scalar(v: Any) -> Any:
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return round(f, 6) if math.isfinite(f) else None
    if isinstance(v, bytes):
        return {"bytes": len(v)}
    return str(v)


def _parse_path(path: str) -> list[str | int]:
    if not PATH_RE.match(path):
        raise ValueError(f"{path!r} is not a field path such as linear_acceleration.z or total_cost[3]")
    out: list[str | int] = []
    for part in path.split("."):
        name, _, index = part.partition("[")
        out.append(name)
        if index:
            out.append(int(index[:-1]))
    return out


def field_value(message: Any, path: str) -> float:
    """The number at ``path`` (dots for fields, [i] for an element) of a decoded
    message; ValueError when there is none or it is not a number."""
    v: Any = message
    for part in _parse_path(path):
        try:
            if isinstance(part, int):
                v = v[part]
            elif part.startswith("_") or not dataclasses.is_dataclass(v):
                raise AttributeError(part)
            else:
                v = getattr(v, part)
        except (AttributeError, IndexError, KeyError, TypeError):
            raise ValueError(f"no field {path!r} in this message") from None
    if isinstance(v, np.ndarray) and v.size == 1:
        v = v.reshape(-1)[0]
    if isinstance(v, (bool, np.bool_)):
        return float(v)
    if isinstance(v, (int, float, np.integer, np.floating)):
        return float(v)
    raise ValueError(f"{path!r} is not a number (it is {type(v).__name__})")


def numeric_paths(message: Any, *, head: int = ARRAY_HEAD, prefix: str = "") -> list[str]:
    """Every numeric field's path (the first ``head`` elements of an array)."""
    out: list[str] = []
    if dataclasses.is_dataclass(message) and not isinstance(message, type):
        for f in dataclasses.fields(message):
            if f.name != "__msgtype__":
                out += numeric_paths(getattr(message, f.name), head=head, prefix=f"{prefix}{f.name}.")
        return out
    base = prefix[:-1]
    if isinstance(message, np.ndarray) and message.ndim == 1 and message.dtype != np.uint8:
        return [f"{base}[{i}]" for i in range(min(head, message.size))]
    if isinstance(message, (list, tuple)):
        for i, v in enumerate(message[:head]):
            out += numeric_paths(v, head=head, prefix=f"{base}[{i}].")
        return out
    if isinstance(message, (bool, int, float, np.integer, np.floating, np.bool_)):
        return [base]
    return out


def message_stamp(message: Any) -> float | None:
    h = getattr(message, "header", None)
    if h is not None:
        return stamp_seconds(h.stamp)
    transforms = getattr(message, "transforms", None)
    if transforms:
        return stamp_seconds(transforms[0].header.stamp)
    return None


# --- live: every topic of the bus ---------------------------------------------------------


@dataclasses.dataclass
class _TopicStats:
    topic: Topic
    count: int = 0
    bytes: int = 0
    latest: bytes | None = None
    latest_stamp: float | None = None
    latest_recv: float | None = None  # wall clock
    recent: collections.deque = dataclasses.field(
        default_factory=lambda: collections.deque(maxlen=4096)
    )  # (recv, stamp, size)


@dataclasses.dataclass
class _Watch:
    topic: Topic
    path: str
    points: collections.deque = dataclasses.field(default_factory=lambda: collections.deque(maxlen=6000))
    new: list[list[float]] = dataclasses.field(default_factory=list)
    error: str = ""
    last_used: float = 0.0


class TopicMonitor:
    """Every topic's count, rate, size and latest message, from raw subscriptions;
    numeric fields watched for the plots. Thread-safe (Zenoh calls in on its threads)."""

    def __init__(
        self,
        subscribe_raw: Callable[[Topic, Callable[[bytes, float], None]], Any],
        *,
        topics: Iterable[Topic] | None = None,
    ):
        self.lock = threading.Lock()
        self.stats = {t.name: _TopicStats(t) for t in (topics or TOPICS.all())}
        self.watches: dict[tuple[str, str], _Watch] = {}
        self._subs = [subscribe_raw(s.topic, self._callback(s)) for s in self.stats.values()]

    def _callback(self, st: _TopicStats) -> Callable[[bytes, float], None]:
        typename = st.topic.typename

        def on_message(data: bytes, recv: float) -> None:
            try:
                stamp = cdr_stamp(data, typename)
            except struct.error:
                stamp = None
            with self.lock:
                st.count += 1
                st.bytes += len(data)
                st.latest, st.latest_stamp, st.latest_recv = data, stamp, recv
                st.recent.append((recv, stamp, len(data)))
                while st.recent and st.recent[0][0] < recv - 10.0:
                    st.recent.popleft()
                watches = [w for w in self.watches.values() if w.topic is st.topic]
            for w in watches:
                self._sample(w, data, stamp, recv)

        return on_message

    def _sample(self, w: _Watch, data: bytes, stamp: float | None, recv: float) -> None:
        try:
            v = field_value(deserialize(data, w.topic.typename), w.path)
        except Exception as exc:  # noqa: BLE001 - a bad path or payload ends up in the watch's error
            with self.lock:
                w.error = str(exc)
            return
        if not math.isfinite(v):
            return
        p = [round(stamp if stamp is not None else recv, 3), round(v, 6)]
        with self.lock:
            w.points.append(p)
            w.new.append(p)
            if len(w.new) > 5000:
                del w.new[:-5000]
            w.error = ""

    # --- what the page asks for -----------------------------------------------------

    def topic(self, name: str) -> _TopicStats:
        st = self.stats.get(name.strip("/"))
        if st is None:
            raise KeyError(f"no topic {name!r}: one of {', '.join(sorted(self.stats))}")
        return st

    def rate(self, name: str, *, now: float | None = None) -> float | None:
        """Messages per second over the last 2 s of stamps (receive times for a topic
        without a header); 0 once none came for 2.5 intervals (at least 1 s)."""
        st = self.topic(name)
        now = time.time() if now is None else now
        with self.lock:
            recent = list(st.recent)
        recent = [r for r in recent if r[0] >= now - RATE_WINDOW_S - 1.0]
        if not recent:
            return 0.0 if st.count else None
        stamps = [r[1] for r in recent] if all(r[1] is not None for r in recent) else [r[0] for r in recent]
        rate = stamp_rate(stamps)
        if rate is None:
            return 0.0 if now - recent[-1][0] > 1.0 else None
        if now - recent[-1][0] > max(1.0, 2.5 / rate):
            return 0.0
        return rate

    def table(self, *, now: float | None = None) -> list[dict[str, Any]]:
        """One row a topic: name, type, nominal rate, count, rate, bytes/s, last stamp, age."""
        now = time.time() if now is None else now
        rows = []
        for name, st in self.stats.items():
            rate = self.rate(name, now=now)
            with self.lock:
                recent = [r for r in st.recent if r[0] >= now - RATE_WINDOW_S]
                count, stamp, recv = st.count, st.latest_stamp, st.latest_recv
            span = RATE_WINDOW_S if recent else 0.0
            rows.append(
                {
                    "name": name,
                    "type": st.topic.typename,
                    "nominal_hz": st.topic.rate_hz,
                    "count": count,
                    "hz": None if rate is None else round(rate, 2),
                    "bytes_per_s": round(sum(r[2] for r in recent) / span) if span else 0,
                    "last_stamp": None if stamp is None else round(stamp, 3),
                    "age": None if recv is None else round(max(0.0, now - recv), 2),
                }
            )
        return rows

    def latest(self, name: str) -> tuple[Any, float | None, int]:
        """(decoded latest message or None, its stamp, its size in bytes)."""
        st = self.topic(name)
        with self.lock:
            data, stamp = st.latest, st.latest_stamp
        if data is None:
            return None, None, 0
        return deserialize(data, st.topic.typename), stamp, len(data)

    def watch(self, name: str, path: str) -> str:
        """Plot field ``path`` of topic ``name`` from now on; returns the series name."""
        st = self.topic(name)
        _parse_path(path)
        message, _, _ = self.latest(name)
        if message is not None:
            field_value(message, path)  # a ValueError now rather than an empty plot
        key = (st.topic.name, path)
        with self.lock:
            w = self.watches.get(key)
            if w is None:
                if len(self.watches) >= MAX_WATCHES:
                    oldest = min(self.watches, key=lambda k: self.watches[k].last_used)
                    del self.watches[oldest]
                w = self.watches[key] = _Watch(st.topic, path)
            w.last_used = time.monotonic()
        return series_name(st.topic.name, path)

    def unwatch(self, name: str, path: str) -> None:
        with self.lock:
            self.watches.pop((name.strip("/"), path), None)

    def flush(self) -> dict[str, list[list[float]]]:
        with self.lock:
            out = {series_name(k[0], k[1]): w.new for k, w in self.watches.items() if w.new}
            for w in self.watches.values():
                w.new = []
        return out

    def history(self) -> dict[str, list[list[float]]]:
        with self.lock:
            return {series_name(k[0], k[1]): list(w.points) for k, w in self.watches.items()}


def series_name(topic: str, path: str) -> str:
    return f"{topic}:{path}"
