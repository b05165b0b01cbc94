"""Episode logs: MCAP files with the ros2 profile, ros2msg schemas and CDR.

The recorder writes chunks (zstd) and closes one at least every
``flush_interval`` seconds of log time, flushing it to the OS, so a process
killed mid-write leaves a file that reads up to its last complete chunk. The
reader iterates in time order, seeks by time, and opens such a truncated file
by streaming it up to the damage.
"""

from __future__ import annotations

import dataclasses
import datetime
import logging
import os
import threading
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any, BinaryIO

from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from ._bus import Bus
from ._topics import DEFAULT_ROBOT, Topic
from ._types import deserialize, msgdef, serialize

__all__ = ["EpisodeMetadata", "LogError", "LogMessage", "LogReader", "Recorder", "BusRecorder", "software_version"]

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
        default_factory=lambda: datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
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
            channel = self._writer.register_channel(topic=key, message_encoding="cdr", schema_id=schema)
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
            self._writer.add_message(channel_id=channel, log_time=t_ns, data=data, publish_time=t_ns, sequence=self.messages)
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

    def __init__(self, bus: Bus, path: str | os.PathLike, *, topics: Iterable[Topic], metadata: EpisodeMetadata, **kw: Any):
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


@dataclasses.dataclass(frozen=True)
class LogMessage:
    """One logged message; ``decode()`` turns its CDR bytes into the message."""

    topic: str  # as in the file, e.g. '/raicart/imu'
    typename: str
    log_time: float  # seconds
    data: bytes

    def decode(self) -> Any:
        return deserialize(self.data, self.typename)


class LogReader:
    """Reads an episode file in time order, seeks by time.

    A file without its index (a recorder that was killed) is read by
    streaming up to its last complete chunk; ``truncated`` is then True and
    ``damage`` says where reading stopped.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if not self.path.is_file():
            raise LogError(f"{self.path}: no such log file")
        with open(self.path, "rb") as f:
            head = f.read(len(MAGIC))
        if head != MAGIC:
            raise LogError(f"{self.path}: not an MCAP file (bad magic {head[:8]!r})")
        self.truncated = False
        self.damage = ""
        self._summary = None
        try:
            with open(self.path, "rb") as f:
                self._summary = make_reader(f).get_summary()
        except Exception as exc:  # noqa: BLE001 - any failure here means: no usable index
            self.damage = f"no index ({exc})"
        if self._summary is None:
            self.truncated = True
            self._scan_stream()
        else:
            self._channels = {cid: ch for cid, ch in self._summary.channels.items()}
            self._schemas = {sid: s for sid, s in self._summary.schemas.items()}
            with open(self.path, "rb") as f:
                self._metadata = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
            stats = self._summary.statistics
            self.message_count = stats.message_count if stats else 0
            self._start_ns = stats.message_start_time if stats else 0
            self._end_ns = stats.message_end_time if stats else 0

    # -- streaming fallback ------------------------------------------------------

    def _stream(self) -> Iterator[Any]:
        with open(self.path, "rb") as f:
            try:
                yield from StreamReader(f, skip_magic=False, emit_chunks=False).records
            except Exception as exc:  # noqa: BLE001 - any decode error marks the damage: stop there
                self.damage = self.damage or f"stopped at byte {f.tell()}: {type(exc).__name__}: {exc}"

    def _scan_stream(self) -> None:
        self._channels, self._schemas, self._metadata = {}, {}, {}
        count, start, end = 0, None, None
        for record in self._stream():
            if isinstance(record, Schema):
                self._schemas[record.id] = record
            elif isinstance(record, Channel):
                self._channels[record.id] = record
            elif isinstance(record, Metadata):
                self._metadata[record.name] = dict(record.metadata)
            elif isinstance(record, Message):
                count += 1
                start = record.log_time if start is None else min(start, record.log_time)
                end = record.log_time if end is None else max(end, record.log_time)
        if not self._channels:
            raise LogError(f"{self.path}: no readable channels ({self.damage or 'empty log'})")
        log.warning("%s has no index; read %d messages up to the last complete chunk (%s)", self.path, count, self.damage)
        self.message_count = count
        self._start_ns, self._end_ns = start or 0, end or 0

    # -- what the file holds -----------------------------------------------------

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
        return {ch.topic: self._schemas[ch.schema_id].name for ch in self._channels.values() if ch.schema_id in self._schemas}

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

    def messages(
        self,
        *,
        topics: Iterable[str] | None = None,
        start: float | None = None,
        end: float | None = None,
    ) -> Iterator[LogMessage]:
        """Messages in log-time order, optionally only ``topics`` (names as in
        the file, with or without the leading slash) and within [start, end)."""
        wanted = None if topics is None else set(topics)
        start_ns = None if start is None else int(round(start * 1e9))
        end_ns = None if end is None else int(round(end * 1e9))
        if not self.truncated:
            selected = None
            if wanted is not None:
                selected = [ch.topic for ch in self._channels.values() if self._matches(ch.topic, wanted)]
                if not selected:
                    return
            with open(self.path, "rb") as f:
                reader = make_reader(f)
                for schema, channel, message in reader.iter_messages(
                    topics=selected, starting_at=start_ns, ending_before=end_ns, log_time_order=True
                ):
                    yield LogMessage(channel.topic, schema.name, message.log_time * 1e-9, message.data)
            return
        # A damaged file has no chunk index to sort with: our recorder writes in
        # arrival order, so file order is time order for its logs.
        for record in self._stream():
            if not isinstance(record, Message):
                continue
            channel = self._channels.get(record.channel_id)
            if channel is None or not self._matches(channel.topic, wanted):
                continue
            if start_ns is not None and record.log_time < start_ns:
                continue
            if end_ns is not None and record.log_time >= end_ns:
                continue
            schema = self._schemas.get(channel.schema_id)
            yield LogMessage(channel.topic, schema.name if schema else "", record.log_time * 1e-9, record.data)

    def seek(self, t: float, *, topics: Iterable[str] | None = None) -> Iterator[LogMessage]:
        """Messages from time ``t`` on."""
        return self.messages(topics=topics, start=t)
