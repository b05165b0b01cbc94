"""Episode logs: MCAP files with the ros2 profile, ros2msg schemas and CDR.

The recorder writes chunks (zstd) and closes one at least every
``flush_interval`` seconds of log time, flushing it to the OS, so a process
killed mid-write leaves a file that reads up to its last complete chunk.
:class:`LogReader` is the one reader of these logs (the dataset builder, the
replay, the analysis scripts, the tests): time-ordered and random access by
time through the mcap library's summary, chunk and message indexes; a
truncated file is scanned once up to the cut and then reads the same way.
"""

from __future__ import annotations

import collections
import dataclasses
import datetime
import logging
import os
import threading
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, DataEnd, Footer, Message, MessageIndex, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from ._bus import Bus
from ._rosbag import channel_metadata, write_bag_metadata
from ._topics import DEFAULT_ROBOT, Topic
from ._types import deserialize, msgdef, serialize

__all__ = [
    "BusRecorder",
    "EpisodeMetadata",
    "LogError",
    "LogHead",
    "LogMessage",
    "LogReader",
    "Recorder",
    "TopicIndex",
    "file_summary",
    "normalise_type",
    "read_head",
    "software_version",
    "write_folder_metadata",
]

log = logging.getLogger(__name__)

METADATA_NAME = "cropnav.episode"
END_METADATA_NAME = "cropnav.episode_end"
MAGIC = b"\x89MCAP0\r\n"


def software_version() -> str:
    try:
        from importlib.metadata import version

        return version("cropnav")
    except Exception:  # noqa: BLE001 - running from a source tree
        return "0+unknown"


class LogError(Exception):
    """A file that is not a readable cropnav/ROS 2 MCAP log."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class EpisodeMetadata:
    """What an episode was: stored in the file as MCAP metadata."""

    mode: str
    robot: str = DEFAULT_ROBOT
    world_seed: int | None = None
    driver: str = "sim"
    label: str = ""
    software_version: str = dataclasses.field(default_factory=software_version)
    started_at: str = dataclasses.field(
        default_factory=lambda: datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    )

    def to_record(self) -> dict[str, str]:
        d = dataclasses.asdict(self)
        d["world_seed"] = "" if self.world_seed is None else str(self.world_seed)
        return {k: str(v) for k, v in d.items()}

    @classmethod
    def from_record(cls, record: dict[str, str]) -> EpisodeMetadata:
        names = {f.name for f in dataclasses.fields(cls)}
        kw: dict[str, Any] = {k: v for k, v in record.items() if k in names}
        seed = kw.get("world_seed", "")
        kw["world_seed"] = int(seed) if seed not in ("", None) else None
        kw.setdefault("mode", "unknown")
        return cls(**kw)


class Recorder:
    """Writes messages of any wire topics into one episode file. Thread-safe."""

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        metadata: EpisodeMetadata,
        chunk_size: int = 1 << 20,
        flush_interval: float = 1.0,
        compression: CompressionType = CompressionType.ZSTD,
    ):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.metadata = metadata
        self._file: BinaryIO = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=compression)
        self._writer.start(profile="ros2", library=f"cropnav {metadata.software_version}")
        self._writer.add_metadata(METADATA_NAME, metadata.to_record())
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._lock = threading.Lock()
        self._flush_interval = flush_interval
        self._last_flush: float | None = None
        self.messages = 0
        self.bytes = 0
        self.first_time: float | None = None
        self.last_time: float | None = None
        self.closed = False

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _channel(self, topic: Topic, robot: str) -> int:
        key = "/" + topic.key(robot)
        channel = self._channels.get(key)
        if channel is None:
            schema = self._schemas.get(topic.typename)
            if schema is None:
                schema = self._writer.register_schema(
                    name=topic.typename, encoding="ros2msg", data=msgdef(topic.typename).encode()
                )
                self._schemas[topic.typename] = schema
            # QoS and type hash as rosbag2's MCAP storage writes them (tf_static latched on play)
            channel = self._writer.register_channel(
                topic=key, message_encoding="cdr", schema_id=schema, metadata=channel_metadata(topic)
            )
            self._channels[key] = channel
        return channel

    def write(self, topic: Topic, message: Any, *, log_time: float, robot: str | None = None) -> None:
        self.write_raw(topic, serialize(message, topic.typename), log_time=log_time, robot=robot)

    def write_raw(self, topic: Topic, data: bytes, *, log_time: float, robot: str | None = None) -> None:
        """Store CDR bytes as they are (the bus recorder never re-encodes)."""
        t_ns = int(round(log_time * 1e9))
        with self._lock:
            if self.closed:
                raise RuntimeError(f"recorder for {self.path} is closed")
            channel = self._channel(topic, robot or self.metadata.robot)
            self._writer.add_message(
                channel_id=channel, log_time=t_ns, data=data, publish_time=t_ns, sequence=self.messages
            )
            self.messages += 1
            self.bytes += len(data)
            if self.first_time is None:
                self.first_time = log_time
                self._last_flush = log_time
            self.last_time = log_time if self.last_time is None else max(self.last_time, log_time)
            if log_time - self._last_flush >= self._flush_interval:
                self._writer.flush()  # ends the chunk and hands it to the OS
                self._last_flush = log_time

    @property
    def duration(self) -> float:
        if self.first_time is None or self.last_time is None:
            return 0.0
        return self.last_time - self.first_time

    def close(self, *, ended_by: str = "", extra: dict[str, str] | None = None) -> None:
        """Finish the file: the episode's end (how and when) and the index."""
        with self._lock:
            if self.closed:
                return
            end = {"ended_by": ended_by, "duration_s": f"{self.duration:.3f}", "messages": str(self.messages)}
            end.update({k: str(v) for k, v in (extra or {}).items()})
            self._writer.add_metadata(END_METADATA_NAME, end)
            self._writer.finish()
            self._file.close()
            self.closed = True


class BusRecorder:
    """Records topics from a live bus into an episode file, payloads untouched."""

    def __init__(
        self, bus: Bus, path: str | os.PathLike, *, topics: Iterable[Topic], metadata: EpisodeMetadata, **kw: Any
    ):
        self.recorder = Recorder(path, metadata=metadata, **kw)
        self._subs = []
        for topic in topics:
            self._subs.append(
                bus.subscribe_raw(topic, lambda data, t, topic=topic: self._write(topic, data, t, bus.robot))
            )

    def _write(self, topic: Topic, data: bytes, t: float, robot: str) -> None:
        if not self.recorder.closed:
            self.recorder.write_raw(topic, data, log_time=t, robot=robot)

    @property
    def path(self) -> Path:
        return self.recorder.path

    def close(self, **kw: Any) -> None:
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001 - the bus may be closed already
                pass
        self.recorder.close(**kw)


def file_summary(path: str | os.PathLike) -> dict[str, Any] | None:
    """Counts and times of one MCAP file from its summary alone, per topic with the
    channel's QoS and type hash: what a rosbag2 metadata.yaml lists for a storage
    file. None for a file without a summary (a recorder that was killed)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except Exception:  # noqa: BLE001 - truncated or not MCAP: no summary
        return None
    if summary is None or summary.statistics is None:
        return None
    st = summary.statistics
    topics = {}
    for cid, ch in summary.channels.items():
        schema = summary.schemas.get(ch.schema_id)
        topics[ch.topic] = {
            "type": normalise_type(schema.name) if schema else "",
            "count": int(st.channel_message_counts.get(cid, 0)),
            "qos": ch.metadata.get("offered_qos_profiles", ""),
            "hash": ch.metadata.get("topic_type_hash", ""),
        }
    count = int(st.message_count)
    start = int(st.message_start_time) if count else 0
    return {
        "path": path.name,
        "start": start,
        "duration": max(0, int(st.message_end_time) - start) if count else 0,
        "count": count,
        "topics": topics,
    }


def write_folder_metadata(folder: str | os.PathLike, files: Iterable[str | os.PathLike] | None = None) -> Path | None:
    """Make ``folder`` a rosbag2 bag: its ``metadata.yaml`` lists ``files`` (default:
    every ``*.mcap`` in it, by name), each episode one storage file. None when
    no file has a summary."""
    folder = Path(folder)
    names = sorted(p.name for p in folder.glob("*.mcap")) if files is None else [Path(f).name for f in files]
    infos, skipped = [], []
    for name in names:
        info = file_summary(folder / name)
        (infos.append(info) if info is not None else skipped.append(name))
    return write_bag_metadata(folder, infos, skipped=skipped)


# --- reading ---------------------------------------------------------------------------


def normalise_type(name: str) -> str:
    """'pkg/msg/Type' for a ROS 1 style 'pkg/Type' schema name (another tool's log)."""
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


@dataclasses.dataclass(frozen=True)
class LogMessage:
    """One logged message; ``decode()`` turns its CDR bytes into the message."""

    topic: str  # as in the file, e.g. '/raicart/imu'
    typename: str
    log_time_ns: int
    data: bytes

    @property
    def log_time(self) -> float:
        """Seconds."""
        return self.log_time_ns * 1e-9

    def decode(self) -> Any:
        return deserialize(self.data, self.typename)


@dataclasses.dataclass(frozen=True, kw_only=True)
class TopicIndex:
    """Where every message of one topic lies, in log-time order (``LogReader.read``)."""

    topic: str
    typename: str
    channel: int
    log_ns: np.ndarray  # (N,) int64 log time, nanoseconds, sorted
    times: np.ndarray  # (N,) float64 the same in seconds
    chunk: np.ndarray  # (N,) int32: which chunk holds it (-1: held in memory)
    rank: np.ndarray  # (N,) int64: its place in time order among the topic's messages in that chunk

    def __len__(self) -> int:
        return len(self.log_ns)

    def at(self, t: float) -> int:
        """The last message logged at or before ``t`` (-1: none yet)."""
        return int(np.searchsorted(self.times, t + 1e-9, side="right")) - 1

    def between(self, t0: float, t1: float) -> range:
        """The messages logged in [t0, t1]."""
        lo = int(np.searchsorted(self.times, t0 - 1e-9, side="left"))
        return range(lo, int(np.searchsorted(self.times, t1 + 1e-9, side="right")))


@dataclasses.dataclass(frozen=True, kw_only=True)
class LogHead:
    """What a log is, from its summary and metadata records only (no message read)."""

    metadata: dict[str, dict[str, str]]
    indexed: bool  # has a summary
    message_count: int | None = None
    duration: float | None = None  # s, from the summary's statistics
    error: str = ""


def read_head(path: str | os.PathLike) -> LogHead:
    """The episode metadata and statistics of a log, cheaply: from the summary, or
    (a file without one) from the first records, where the recorder puts the
    episode's metadata. LogError for a file that is not MCAP."""
    with open(path, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise LogError(f"{path}: not an MCAP file")
        f.seek(0)
        try:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None:
                raise LogError("no summary")
            meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            st = summary.statistics
            if st is None:
                return LogHead(metadata=meta, indexed=True)
            return LogHead(
                metadata=meta,
                indexed=True,
                message_count=int(st.message_count),
                duration=max(0.0, (st.message_end_time - st.message_start_time) * 1e-9),
            )
        except Exception:  # noqa: BLE001 - no usable summary: the metadata is at the head of the file
            f.seek(0)
            meta, error = {}, ""
            try:
                for i, record in enumerate(StreamReader(f, skip_magic=False, emit_chunks=True).records):
                    if isinstance(record, Metadata):
                        meta[record.name] = dict(record.metadata)
                    if i > 64 or METADATA_NAME in meta:
                        break
            except Exception as exc:  # noqa: BLE001
                error = f"unreadable: {exc}"
            return LogHead(
                metadata=meta, indexed=False, error=error or "truncated (no index): opens up to its last complete chunk"
            )


@dataclasses.dataclass(frozen=True)
class _ChunkAt:
    """Where a chunk record lies in the file (the summary's ChunkIndex, or found by a scan)."""

    chunk_start_offset: int
    chunk_length: int


CHUNK_CACHE = 24  # decompressed chunks kept for random access (a replay seek touches a few)


class LogReader:
    """THE reader of episode logs (the dataset builder, the replay, the tools).

    An indexed file (with a summary) is read through the mcap library's chunk
    indexes: :meth:`messages` in log-time order, only the chunks that overlap
    [start, end) and hold the topics asked for; :attr:`index` gives per topic
    the sorted log times and where each message lies, built from the message
    index records after each chunk (nothing decompressed), and :meth:`read`
    fetches one message by its place (the chunk is decompressed, CRC checked,
    and kept in a small cache).

    A file without a summary (a recorder that was killed) is scanned once,
    record by record without decompressing, up to the cut; the chunks before it
    and their message indexes are kept, so it reads like an indexed file from
    then on. ``truncated`` is then True and ``damage`` says how much was
    recovered. A chunk that turns out damaged while reading (zstd or CRC
    error) ends :meth:`messages` there, never with an exception: ``damage``
    says where (everything before it was good).
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if not self.path.is_file():
            raise LogError(f"{self.path}: no such log file")
        with open(self.path, "rb") as f:
            head = f.read(len(MAGIC))
        if head != MAGIC:
            raise LogError(f"{self.path}: not an MCAP file (bad magic {head[:8]!r})")
        self.size = self.path.stat().st_size
        self.truncated = False
        self.damage = ""
        self.chunk_reads = 0  # chunks decompressed so far
        self._summary = None
        self._lock = threading.RLock()
        self._cache: collections.OrderedDict[int, dict[int, list[tuple[int, bytes]]]] = collections.OrderedDict()
        self._bad: dict[int, str] = {}
        self._memory: dict[int, list[tuple[int, bytes]]] = {}  # channel -> messages outside chunks (time order)
        self._index: dict[str, TopicIndex] | None = None
        try:
            with open(self.path, "rb") as f:
                self._summary = make_reader(f).get_summary()
        except Exception as exc:  # noqa: BLE001 - any failure here means: no usable index
            self.damage = f"no index ({type(exc).__name__}: {exc})"
        if self._summary is None:
            self.truncated = True
            self._scan()
        else:
            self._channels = dict(self._summary.channels)
            self._schemas = dict(self._summary.schemas)
            self._chunks = [
                _ChunkAt(c.chunk_start_offset, c.chunk_length)
                for c in sorted(self._summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
            ]
            with open(self.path, "rb") as f:
                self._metadata = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
            stats = self._summary.statistics
            self.message_count = stats.message_count if stats else 0
            self._start_ns = stats.message_start_time if stats else 0
            self._end_ns = stats.message_end_time if stats else 0

    # -- a file without a summary ----------------------------------------------------

    def _scan(self) -> None:
        """Walk the records up to the cut (chunks are read, not decompressed), keep the
        chunks and their message indexes; index from its own records the last chunk
        (its indexes may be lost to the cut) and any without indexes."""
        self._channels, self._schemas, self._metadata = {}, {}, {}
        self._chunks = []
        entries: dict[int, dict[int, list[tuple[int, int]]]] = {}  # chunk -> channel -> (time, offset)
        memory: dict[int, list[tuple[int, bytes]]] = collections.defaultdict(list)
        good = len(MAGIC)
        stop = ""
        with open(self.path, "rb") as f:
            records = StreamReader(f, skip_magic=False, emit_chunks=True).records
            start = len(MAGIC)
            try:
                for record in records:
                    end = f.tell()
                    if isinstance(record, Chunk):
                        self._chunks.append(_ChunkAt(start, end - start))
                    elif isinstance(record, MessageIndex) and self._chunks:
                        entries.setdefault(len(self._chunks) - 1, {})[record.channel_id] = record.records
                    elif isinstance(record, Schema):
                        self._schemas[record.id] = record
                    elif isinstance(record, Channel):
                        self._channels[record.id] = record
                    elif isinstance(record, Metadata):
                        self._metadata[record.name] = dict(record.metadata)
                    elif isinstance(record, Message):
                        memory[record.channel_id].append((record.log_time, record.data))
                    elif isinstance(record, (DataEnd, Footer)):
                        break
                    start = good = end
            except Exception as exc:  # noqa: BLE001 - the cut (or damage): everything before it is good
                stop = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        self._memory = {c: sorted(m, key=lambda x: x[0]) for c, m in memory.items()}
        if self._chunks:
            entries.pop(len(self._chunks) - 1, None)
        rows = self._rows_from_entries(entries)
        for k in range(len(self._chunks)):
            if k not in entries:
                try:
                    rows.extend(self._rows_of_chunk(k))
                except LogError:
                    pass  # a damaged chunk (e.g. the last one, cut inside): read up to the one before
        # schemas and channels are written inside the chunks: read chunks from the start
        # until every channel that has messages is known
        wanted = {int(c) for c, *_ in rows} | set(self._memory)
        for k in range(len(self._chunks)):
            if all(c in self._channels and self._channels[c].schema_id in self._schemas for c in wanted):
                break
            try:
                self._chunk(k)
            except LogError:
                continue
        self._index = self._make_index(rows)
        if not self._channels or not self._index:
            raise LogError(f"{self.path}: no readable messages ({stop or self.damage or 'empty log'})")
        self.message_count = sum(len(ti) for ti in self._index.values())
        self._start_ns = min(int(ti.log_ns[0]) for ti in self._index.values())
        self._end_ns = max(int(ti.log_ns[-1]) for ti in self._index.values())
        self.damage = (
            f"no index: recovered {self.message_count} messages ({self.duration:.1f} s) in "
            f"{len(self._chunks) - len(self._bad)} complete chunks, read up to byte {good} of {self.size}"
            + (f" ({stop})" if stop else "")
        )
        log.warning("%s: %s", self.path, self.damage)

    # -- the index ---------------------------------------------------------------------

    @staticmethod
    def _rows_from_entries(entries: dict[int, dict[int, list[tuple[int, int]]]]) -> list[tuple[int, int, int, int]]:
        # (channel, time, chunk, rank): the rank orders a chunk's messages of one channel
        # by (time, offset), which is how _chunk() sorts them (stable sort of record order)
        rows = []
        for k, by_channel in entries.items():
            for cid, pairs in by_channel.items():
                rows.extend((cid, t, k, r) for r, (t, _) in enumerate(sorted(pairs)))
        return rows

    def _rows_of_chunk(self, k: int) -> list[tuple[int, int, int, int]]:
        return [(cid, t, k, r) for cid, msgs in self._chunk(k).items() for r, (t, _) in enumerate(msgs)]

    def _make_index(self, rows: list[tuple[int, int, int, int]]) -> dict[str, TopicIndex]:
        for cid, msgs in self._memory.items():
            rows.extend((cid, t, -1, r) for r, (t, _) in enumerate(msgs))
        out: dict[str, TopicIndex] = {}
        if not rows:
            return out
        a = np.array(rows, dtype=np.int64).reshape(-1, 4)
        a = a[np.lexsort((a[:, 3], a[:, 2], a[:, 1], a[:, 0]))]
        for cid in np.unique(a[:, 0]).tolist():
            ch = self._channels.get(cid)
            if ch is None:
                continue  # its Channel record was lost to the damage
            sel = a[a[:, 0] == cid]
            schema = self._schemas.get(ch.schema_id)
            ti = TopicIndex(
                topic=ch.topic,
                typename=normalise_type(schema.name if schema else ""),
                channel=cid,
                log_ns=sel[:, 1],
                times=sel[:, 1] * 1e-9,
                chunk=sel[:, 2].astype(np.int32),
                rank=sel[:, 3],
            )
            if ch.topic not in out or len(ti) > len(out[ch.topic]):
                out[ch.topic] = ti
        return out

    @property
    def index(self) -> dict[str, TopicIndex]:
        """{topic: TopicIndex}. For an indexed file built on first use from the message
        index records the writer puts after each chunk (read through the mcap
        library; no chunk is decompressed unless it has none)."""
        with self._lock:
            if self._index is None:
                entries: dict[int, dict[int, list[tuple[int, int]]]] = {}
                bare = []
                with open(self.path, "rb") as f:
                    for k, ci in enumerate(sorted(self._summary.chunk_indexes, key=lambda c: c.chunk_start_offset)):
                        if not ci.message_index_offsets:
                            bare.append(k)
                            continue
                        f.seek(min(ci.message_index_offsets.values()))
                        records = StreamReader(f, skip_magic=True).records
                        got: dict[int, list[tuple[int, int]]] = {}
                        try:
                            for _ in ci.message_index_offsets:
                                record = next(records)
                                if isinstance(record, MessageIndex):
                                    got[record.channel_id] = record.records
                        except Exception:  # noqa: BLE001 - damaged message indexes: index the chunk itself
                            bare.append(k)
                        else:
                            entries[k] = got
                rows = self._rows_from_entries(entries)
                for k in bare:
                    try:
                        rows.extend(self._rows_of_chunk(k))
                    except LogError:
                        pass  # a damaged chunk: its messages are not in the index
                if not self._chunks:  # messages outside chunks: read once, kept in memory
                    memory = collections.defaultdict(list)
                    with open(self.path, "rb") as f:
                        for _, channel, message in make_reader(f).iter_messages(log_time_order=True):
                            memory[channel.id].append((message.log_time, message.data))
                    self._memory = dict(memory)
                self._index = self._make_index(rows)
            return self._index

    @property
    def in_memory(self) -> int:
        """Messages held in memory (a file whose messages are not in chunks)."""
        return sum(len(m) for m in self._memory.values())

    def _chunk(self, k: int) -> dict[int, list[tuple[int, bytes]]]:
        """Chunk ``k`` decompressed (CRC checked): {channel: [(log time ns, data)] in time order}."""
        with self._lock:
            got = self._cache.get(k)
            if got is not None:
                self._cache.move_to_end(k)
                return got
            if k in self._bad:
                raise LogError(f"chunk {k} of {self.path.name} is damaged: {self._bad[k]}")
        at = self._chunks[k]
        try:
            with open(self.path, "rb") as f:
                f.seek(at.chunk_start_offset + 1 + 8)  # past the opcode and the record length
                records = breakup_chunk(Chunk.read(ReadDataStream(f)), validate_crc=True)
        except Exception as exc:  # noqa: BLE001 - remember it: the next read fails fast
            with self._lock:
                self._bad[k] = f"{type(exc).__name__}: {exc}"
            raise LogError(f"chunk {k} of {self.path.name} is damaged: {self._bad[k]}") from None
        out: dict[int, list[tuple[int, bytes]]] = collections.defaultdict(list)
        for record in records:
            if isinstance(record, Message):
                out[record.channel_id].append((record.log_time, record.data))
            elif isinstance(record, Schema):
                self._schemas.setdefault(record.id, record)
            elif isinstance(record, Channel):
                self._channels.setdefault(record.id, record)
        for msgs in out.values():
            msgs.sort(key=lambda x: x[0])  # stable: equal times keep their record order
        got = dict(out)
        with self._lock:
            self.chunk_reads += 1
            self._cache[k] = got
            while len(self._cache) > CHUNK_CACHE:
                self._cache.popitem(last=False)
        return got

    def read(self, topic: str, i: int) -> LogMessage:
        """Message ``i`` (in time order) of ``topic``; LogError when its chunk is damaged."""
        ti = self.index[topic]
        k, r = int(ti.chunk[i]), int(ti.rank[i])
        t, data = self._memory[ti.channel][r] if k < 0 else self._chunk(k)[ti.channel][r]
        return LogMessage(topic, ti.typename, t, data)

    def clear_cache(self) -> None:
        with self._lock:
            self._cache.clear()

    # -- what the file holds -----------------------------------------------------

    @property
    def indexed(self) -> bool:
        """Whether the file has its summary (chunk indexes) as the recorder left it at close."""
        return not self.truncated

    @property
    def chunk_count(self) -> int:
        return len(self._chunks)

    @property
    def chunk_spans(self) -> list[tuple[int, int]]:
        """(byte offset, length) of each chunk record, in file order."""
        return [(c.chunk_start_offset, c.chunk_length) for c in self._chunks]

    @property
    def metadata(self) -> EpisodeMetadata | None:
        record = self._metadata.get(METADATA_NAME)
        return EpisodeMetadata.from_record(record) if record else None

    @property
    def end_metadata(self) -> dict[str, str]:
        return dict(self._metadata.get(END_METADATA_NAME, {}))

    @property
    def all_metadata(self) -> dict[str, dict[str, str]]:
        return {k: dict(v) for k, v in self._metadata.items()}

    @property
    def topics(self) -> dict[str, str]:
        """{topic: type name} for every channel."""
        return {
            ch.topic: normalise_type(self._schemas[ch.schema_id].name)
            for ch in self._channels.values()
            if ch.schema_id in self._schemas
        }

    @property
    def start_time(self) -> float:
        return self._start_ns * 1e-9

    @property
    def end_time(self) -> float:
        return self._end_ns * 1e-9

    @property
    def duration(self) -> float:
        return max(0.0, self.end_time - self.start_time)

    def _matches(self, topic: str, wanted: set[str] | None) -> bool:
        return wanted is None or topic in wanted or topic.lstrip("/") in wanted

    def _mark(self, what: str) -> None:
        if what not in self.damage:
            self.damage = f"{self.damage}; {what}" if self.damage else what

    def messages(
        self,
        *,
        topics: Iterable[str] | None = None,
        start: float | None = None,
        end: float | None = None,
    ) -> Iterator[LogMessage]:
        """Messages in log-time order, optionally only ``topics`` (names as in
        the file, with or without the leading slash) and within [start, end).
        A damaged chunk ends the iteration (see ``damage``)."""
        wanted = None if topics is None else set(topics)
        start_ns = None if start is None else int(round(start * 1e9))
        end_ns = None if end is None else int(round(end * 1e9))
        selected = [ch.topic for ch in self._channels.values() if self._matches(ch.topic, wanted)]
        if not selected:
            return
        types = self.topics
        if not self.truncated:
            with open(self.path, "rb") as f:
                it = make_reader(f, validate_crcs=True).iter_messages(
                    topics=None if wanted is None else selected,
                    starting_at=start_ns,
                    ending_before=end_ns,
                    log_time_order=True,
                )
                while True:
                    try:
                        _, channel, message = next(it)
                    except StopIteration:
                        return
                    except Exception as exc:  # noqa: BLE001 - a damaged chunk: keep what came before
                        self._mark(f"read error at byte {f.tell()} of {self.size} ({type(exc).__name__}: {exc})")
                        return
                    yield LogMessage(channel.topic, types.get(channel.topic, ""), message.log_time, message.data)
        # No summary: the chunks the scan kept, in the index's time order (through
        # read(): each chunk is decompressed once, in order, while the cache holds it).
        rows = [
            (t, topic, i)
            for topic, ti in self.index.items()
            if topic in selected
            for i, t in enumerate(ti.log_ns.tolist())
            if (start_ns is None or t >= start_ns) and (end_ns is None or t < end_ns)
        ]
        rows.sort(key=lambda r: r[0])
        for _, topic, i in rows:
            try:
                yield self.read(topic, i)
            except LogError as exc:
                self._mark(str(exc))
                return

    def seek(self, t: float, *, topics: Iterable[str] | None = None) -> Iterator[LogMessage]:
        """Messages from time ``t`` on."""
        return self.messages(topics=topics, start=t)
