"""Recorded logs for the replay view: a library of episode files, and an open log.

:class:`LogLibrary` lists the ``*.mcap`` files under a folder (the agent's
episodes and ``cropnav collect``'s ``episodes/``) with their metadata, read
from each file's summary and metadata records only: no message is scanned.

:class:`LogSession` opens one log. On open it builds, per topic, the sorted
array of log times and where each message lies (chunk, offset in the
decompressed chunk), from the MCAP summary's chunk indexes and the message
index records after each chunk: nothing is decompressed and no message is
decoded. Payloads are read lazily on a seek: the chunk holding the message is
decompressed (a small LRU cache keeps the last few) and the message decoded.
A log without a usable index (truncated, or written without chunks) is read
once by streaming, up to its last good record, and kept in memory.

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
import struct
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from planner.geometry import quat_to_matrix
from planner.labels import window_variance
from robot_agent.wire import LogError, LogReader, TOPICS, deserialize, stamp_seconds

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
CHUNK_CACHE = 24
_OP_CHUNK, _OP_MESSAGE_INDEX, _OP_MESSAGE = 0x06, 0x07, 0x05


def _normalise_type(name: str) -> str:
    # a ROS 1 style 'pkg/Type' from another tool -> 'pkg/msg/Type'
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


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
    from mcap.reader import make_reader
    from mcap.records import Metadata
    from mcap.stream_reader import StreamReader

    st = path.stat()
    info = LogInfo(name=path.relative_to(root).as_posix(), path=str(path), size=st.st_size, mtime=st.st_mtime)
    meta: dict[str, dict[str, str]] = {}
    try:
        with open(path, "rb") as f:
            if f.read(8) != b"\x89MCAP0\r\n":
                raise LogError("not an MCAP file")
            f.seek(0)
            try:
                reader = make_reader(f)
                summary = reader.get_summary()
                if summary is None:
                    raise ValueError("no summary")
                stats = summary.statistics
                if stats is not None:
                    info.messages = int(stats.message_count)
                    info.duration = max(0.0, (stats.message_end_time - stats.message_start_time) * 1e-9)
                meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            except Exception:  # noqa: BLE001 - no index: the metadata is at the head of the file
                info.indexed = False
                f.seek(0)
                try:
                    for i, record in enumerate(StreamReader(f, skip_magic=False, emit_chunks=True).records):
                        if isinstance(record, Metadata):
                            meta[record.name] = dict(record.metadata)
                        if i > 64 or "cropnav.episode" in meta:
                            break
                except Exception as exc:  # noqa: BLE001
                    info.error = f"unreadable: {exc}"
                if not info.error:
                    info.error = "truncated (no index): opens up to its last complete chunk"
    except (OSError, LogError) as exc:
        info.error = str(exc)
        return info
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


@dataclasses.dataclass
class TopicIndex:
    topic: str
    typename: str
    times: np.ndarray  # (N,) float64 log time, seconds, sorted
    chunk: np.ndarray  # (N,) int32 chunk number (-1: in memory)
    offset: np.ndarray  # (N,) int64 offset in the decompressed chunk (or index into memory)


class _Chunks:
    """Reads and decompresses chunks by number; keeps the last few."""

    def __init__(self, path: Path, chunk_indexes: list[Any]):
        self.path = path
        self.indexes = chunk_indexes
        self.cache: collections.OrderedDict[int, bytes] = collections.OrderedDict()
        self.lock = threading.Lock()
        self.reads = 0
        self.bad: dict[int, str] = {}

    def get(self, i: int) -> bytes:
        with self.lock:
            data = self.cache.get(i)
            if data is not None:
                self.cache.move_to_end(i)
                return data
        if i in self.bad:
            raise LogError(f"chunk {i} of {self.path.name} is damaged: {self.bad[i]}")
        ci = self.indexes[i]
        with open(self.path, "rb") as f:
            f.seek(ci.chunk_start_offset)
            raw = f.read(ci.chunk_length)
        try:
            data = _decompress_chunk_record(raw)
        except Exception as exc:  # noqa: BLE001 - remember it: the next read fails fast
            self.bad[i] = f"{type(exc).__name__}: {exc}"
            raise LogError(f"chunk {i} of {self.path.name} is damaged: {self.bad[i]}") from None
        with self.lock:
            self.reads += 1
            self.cache[i] = data
            while len(self.cache) > CHUNK_CACHE:
                self.cache.popitem(last=False)
        return data


def _decompress_chunk_record(raw: bytes) -> bytes:
    # Chunk record: opcode u8, length u64, start u64, end u64, uncompressed size u64,
    # crc u32, compression (u32 length + str), records (u64 length + bytes)
    if raw[0] != _OP_CHUNK:
        raise LogError(f"expected a chunk record, found opcode {raw[0]:#x}")
    pos = 9 + 8 + 8
    (usize,) = struct.unpack_from("<Q", raw, pos)
    pos += 8 + 4
    (clen,) = struct.unpack_from("<I", raw, pos)
    pos += 4
    compression = raw[pos : pos + clen].decode()
    pos += clen
    (rlen,) = struct.unpack_from("<Q", raw, pos)
    pos += 8
    body = raw[pos : pos + rlen]
    if compression == "":
        return bytes(body)
    if compression == "zstd":
        from mcap.stream_reader import zstandard

        if zstandard is None:
            raise LogError("the log is zstd-compressed and no zstd module is installed")
        return zstandard.decompress(body, usize)
    if compression == "lz4":
        from mcap.stream_reader import lz4

        if lz4 is None:
            raise LogError("the log is lz4-compressed and no lz4 module is installed")
        return lz4.decompress(body)
    raise LogError(f"unsupported chunk compression {compression!r}")


def _message_at(data: bytes, offset: int) -> tuple[int, float, bytes]:
    """(channel id, log time s, payload) of the Message record at ``offset``."""
    if data[offset] != _OP_MESSAGE:
        raise LogError(f"no message record at offset {offset}")
    (length,) = struct.unpack_from("<Q", data, offset + 1)
    channel, _seq, log_time, _pub = struct.unpack_from("<HIQQ", data, offset + 9)
    start = offset + 9 + 22
    return channel, log_time * 1e-9, data[start : offset + 9 + length]


class LogSession:
    """One open log: a time index per topic, decoded lazily."""

    def __init__(self, path: str | os.PathLike, *, background: bool = True):
        t0 = time.perf_counter()
        self.path = Path(path)
        self._memory: list[bytes] = []
        self._chunks: _Chunks | None = None
        self.roles: dict[str, TopicIndex] = {}
        self.topics: dict[str, TopicIndex] = {}
        if not self.path.is_file():
            raise LogError(f"{self.path}: no such log file")
        with open(self.path, "rb") as f:
            if f.read(8) != b"\x89MCAP0\r\n":
                raise LogError(f"{self.path}: not an MCAP file")
            f.seek(0)
            try:
                from mcap.reader import make_reader

                has_summary = make_reader(f).get_summary() is not None
            except Exception:  # noqa: BLE001 - no usable summary
                has_summary = False
        self.reader: LogReader | None = None
        if has_summary or not self._index_by_walking():
            # LogReader: the summary, or (no message indexes to walk) one streaming read
            self.reader = LogReader(self.path)  # LogError for an unreadable file
            self.truncated = self.reader.truncated
            self.damage = self.reader.damage
            self.metadata = self.reader.metadata
            self.end_metadata = self.reader.end_metadata
            summary = self.reader._summary
            self.topics = {}
            if summary is not None and summary.chunk_indexes and any(ci.message_index_length for ci in summary.chunk_indexes):
                self._index_from_summary(summary)
            else:
                self._index_in_memory()
        if not self.topics:
            raise LogError(f"{self.path.name}: no messages in the log")
        for role, (suffix, types) in ROLES.items():
            for topic, ti in self.topics.items():
                if topic.strip("/").endswith(suffix) and ti.typename in types and len(ti.times):
                    if role not in self.roles or len(ti.times) > len(self.roles[role].times):
                        self.roles[role] = ti
        if "color" not in self.roles:
            raise LogError(f"{self.path.name}: no camera topic (*/{TOPICS.COLOR.name}, {TOPICS.COLOR.typename}) in the log")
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

    # --- the index ---------------------------------------------------------

    def _index_from_summary(self, summary: Any) -> None:
        channels = summary.channels
        schemas = summary.schemas
        chunk_indexes = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        self._chunks = _Chunks(self.path, chunk_indexes)
        per: dict[int, list[np.ndarray]] = collections.defaultdict(list)
        with open(self.path, "rb") as f:
            for ci_num, ci in enumerate(chunk_indexes):
                if not ci.message_index_offsets:
                    continue
                first = min(ci.message_index_offsets.values())
                end = ci.chunk_start_offset + ci.chunk_length + ci.message_index_length
                f.seek(first)
                buf = f.read(end - first)
                pos = 0
                while pos + 9 <= len(buf):
                    op = buf[pos]
                    (length,) = struct.unpack_from("<Q", buf, pos + 1)
                    if op == _OP_MESSAGE_INDEX:
                        (cid,) = struct.unpack_from("<H", buf, pos + 9)
                        (n,) = struct.unpack_from("<I", buf, pos + 11)
                        if n:
                            pairs = np.frombuffer(buf, dtype="<u8", count=n // 8, offset=pos + 15).reshape(-1, 2)
                            arr = np.empty((len(pairs), 3), dtype=np.int64)
                            arr[:, 0] = pairs[:, 0].astype(np.int64)
                            arr[:, 1] = ci_num
                            arr[:, 2] = pairs[:, 1].astype(np.int64)
                            per[cid].append(arr)
                    pos += 9 + length
        self._fill_topics(per, channels, schemas)

    def _index_by_walking(self) -> bool:
        """A file without a summary (a killed recorder): walk its records' headers,
        seeking past chunk bodies, and read the message index records that follow
        each complete chunk. Stops at the first incomplete or unknown record.
        Returns False when the file has no message indexes to use."""
        import types

        from mcap.data_stream import ReadDataStream
        from mcap.records import Channel, Metadata, Schema

        size = self.path.stat().st_size
        chunks: list[Any] = []
        per: dict[int, list[np.ndarray]] = collections.defaultdict(list)
        channels: dict[int, Any] = {}
        schemas: dict[int, Any] = {}
        meta: dict[str, dict[str, str]] = {}
        readers = {0x03: (Schema, schemas), 0x04: (Channel, channels)}
        with open(self.path, "rb") as f:
            pos = 8
            f.seek(pos)
            while pos + 9 <= size:
                head = f.read(9)
                op = head[0]
                (length,) = struct.unpack_from("<Q", head, 1)
                end = pos + 9 + length
                if not 0x01 <= op <= 0x10 or end > size or op in (0x02, 0x0F):  # unknown, cut, footer, data end
                    break
                if op == _OP_CHUNK:
                    chunks.append(types.SimpleNamespace(chunk_start_offset=pos, chunk_length=9 + length))
                    f.seek(end)
                elif op == _OP_MESSAGE_INDEX and chunks:
                    body = f.read(length)
                    (cid,) = struct.unpack_from("<H", body, 0)
                    (n,) = struct.unpack_from("<I", body, 2)
                    if n and 6 + n <= len(body):
                        pairs = np.frombuffer(body, dtype="<u8", count=n // 8, offset=6).reshape(-1, 2)
                        arr = np.empty((len(pairs), 3), dtype=np.int64)
                        arr[:, 0] = pairs[:, 0].astype(np.int64)
                        arr[:, 1] = len(chunks) - 1
                        arr[:, 2] = pairs[:, 1].astype(np.int64)
                        per[cid].append(arr)
                elif op in readers or op == 0x0C:
                    stream = ReadDataStream(io.BytesIO(f.read(length)))
                    if op == 0x0C:
                        m = Metadata.read(stream)
                        meta[m.name] = dict(m.metadata)
                    else:
                        cls, into = readers[op]
                        r = cls.read(stream)
                        into[r.id] = r
                else:
                    f.seek(end)
                pos = end
        if not chunks:
            return False
        self._chunks = _Chunks(self.path, chunks)
        # the last complete chunk may have lost its message indexes to the cut:
        # index it from its own records instead
        last = len(chunks) - 1
        for cid in list(per):
            per[cid] = [a[a[:, 1] != last] for a in per[cid]]
        try:
            data = self._chunks.get(last)
            q, rows = 0, collections.defaultdict(list)
            while q + 9 <= len(data):
                op = data[q]
                (length,) = struct.unpack_from("<Q", data, q + 1)
                if op == _OP_MESSAGE and q + 9 + 14 <= len(data):
                    cid, _seq, log_time = struct.unpack_from("<HIQ", data, q + 9)
                    rows[cid].append((log_time, last, q))
                q += 9 + length
            for cid, r in rows.items():
                per[cid].append(np.array(r, dtype=np.int64).reshape(-1, 3))
        except LogError:
            pass  # a damaged last chunk: up to the one before
        if not any(len(a) for parts in per.values() for a in parts):
            return False
        # schemas and channels are written inside the chunks: read chunks from the
        # start until every channel that has messages is known
        for i in range(len(chunks)):
            if all(cid in channels and channels[cid].schema_id in schemas for cid in per):
                break
            try:
                data = self._chunks.get(i)
            except LogError:
                continue
            p = 0
            while p + 9 <= len(data):
                op = data[p]
                (length,) = struct.unpack_from("<Q", data, p + 1)
                if op in readers:
                    cls, into = readers[op]
                    r = cls.read(ReadDataStream(io.BytesIO(data[p + 9 : p + 9 + length])))
                    into[r.id] = r
                p += 9 + length
        self._fill_topics(per, channels, schemas)
        if not self.topics:
            self._chunks = None
            return False
        from robot_agent.wire import EpisodeMetadata

        self.truncated = True
        self.damage = f"no summary: read {len(chunks)} complete chunks, stopped at byte {pos} of {size}"
        record = meta.get("cropnav.episode")
        self.metadata = EpisodeMetadata.from_record(record) if record else None
        self.end_metadata = dict(meta.get("cropnav.episode_end", {}))
        log.warning("%s has no index: %s", self.path, self.damage)
        return True

    def _fill_topics(self, per: dict[int, list[np.ndarray]], channels: dict, schemas: dict) -> None:
        for cid, parts in per.items():
            ch = channels.get(cid)
            if ch is None:
                continue
            schema = schemas.get(ch.schema_id)
            allrows = np.concatenate(parts)
            if not len(allrows):
                continue
            allrows = allrows[np.argsort(allrows[:, 0], kind="stable")]
            self.topics[ch.topic] = TopicIndex(
                topic=ch.topic,
                typename=_normalise_type(schema.name if schema else ""),
                times=allrows[:, 0] * 1e-9,
                chunk=allrows[:, 1].astype(np.int32),
                offset=allrows[:, 2],
            )

    def _index_in_memory(self) -> None:
        rows: dict[str, list[tuple[float, int]]] = collections.defaultdict(list)
        types: dict[str, str] = {}
        assert self.reader is not None
        for m in self.reader.messages():
            rows[m.topic].append((m.log_time, len(self._memory)))
            self._memory.append(m.data)
            types[m.topic] = _normalise_type(m.typename)
        for topic, r in rows.items():
            arr = np.array(r, dtype=np.float64)
            order = np.argsort(arr[:, 0], kind="stable")
            arr = arr[order]
            self.topics[topic] = TopicIndex(
                topic=topic, typename=types[topic], times=arr[:, 0], chunk=np.full(len(arr), -1, np.int32), offset=arr[:, 1].astype(np.int64)
            )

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
        ti = self.roles[role]
        c = int(ti.chunk[i])
        if c < 0:
            return self._memory[int(ti.offset[i])]
        assert self._chunks is not None
        _, _, payload = _message_at(self._chunks.get(c), int(ti.offset[i]))
        return payload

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
        if ti is None:
            return -1
        return int(np.searchsorted(ti.times, t + 1e-9, side="right")) - 1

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
            i = int(np.searchsorted(ti.times, t + 1e-9, side="right")) - 1
            if i < 0:
                continue
            c = int(ti.chunk[i])
            data = self._memory[int(ti.offset[i])] if c < 0 else _message_at(self._chunks.get(c), int(ti.offset[i]))[2]
            out[topic] = (float(ti.times[i]), deserialize(data, ti.typename))
        return out

    def frame_time(self, i: int) -> float:
        return float(self.roles["color"].times[i])

    # --- odometry and IMU around t ----------------------------------------------

    def odom_window(self, t0: float, t1: float) -> dict[str, np.ndarray]:
        """Odometry logged in [t0, t1]: stamps (header), positions, quats, linear and angular velocities."""
        ti = self.roles.get("odom")
        if ti is None:
            return _empty_odom()
        lo = int(np.searchsorted(ti.times, t0 - 1e-9, side="left"))
        hi = int(np.searchsorted(ti.times, t1 + 1e-9, side="right"))
        return _odom_arrays([self.decode_cheap("odom", i) for i in range(lo, hi)])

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
        lo = int(np.searchsorted(ti.times, t0 - 1e-9, side="left"))
        hi = int(np.searchsorted(ti.times, t1 + 1e-9, side="right"))
        st, z = [], []
        for i in range(lo, hi):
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
            rows.append(np.stack([np.full(n, ri), np.arange(n), ti.chunk.astype(np.int64), ti.offset], axis=1))
        if not rows:
            return
        items = np.concatenate(rows)
        items = items[np.lexsort((items[:, 3], items[:, 2]))]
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
            from robot_agent.wire import plan_view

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
                    plan[i] = (v.stamp, v.latency, float(v.total_cost[k]) if ok else np.nan,
                               float(v.bumpiness[k, 0]) if ok and v.bumpiness.size else np.nan)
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
        self._memory = []
        if self._chunks is not None:
            self._chunks.cache.clear()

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
            "indexed": self._chunks is not None,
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
    q = np.array([[m.pose.pose.orientation.x, m.pose.pose.orientation.y, m.pose.pose.orientation.z, m.pose.pose.orientation.w] for m in msgs])
    lin = np.array([[m.twist.twist.linear.x, m.twist.twist.linear.y, m.twist.twist.linear.z] for m in msgs])
    ang = np.array([[m.twist.twist.angular.x, m.twist.twist.angular.y, m.twist.twist.angular.z] for m in msgs])
    order = np.argsort(st, kind="stable")
    return {"stamps": st[order], "positions": pos[order], "quats": q[order], "linear": lin[order], "angular": ang[order]}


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
