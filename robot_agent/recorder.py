"""The episode recorder: one MCAP file per episode, its summary, and the index of them.

An episode is a collect episode (``ep_NNNNN.mcap``, one per collect run, in
the world its index gives) or an operator's recording
(``rec_NNN_<mode>_<label>.mcap``). The agent writes every message it
publishes or receives to the open one (:meth:`EpisodeRecorder.write`); on
close the file's end metadata says how it ended, and the episode joins
:attr:`EpisodeRecorder.episodes` (and, for the live agent, ``index.json``).
"""

from __future__ import annotations

import collections
import csv
import dataclasses
import datetime
import json
import logging
import os
import re
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from .wire import TF, TOPICS, EpisodeMetadata, Recorder, odom_tf_message, software_version, write_folder_metadata

__all__ = ["EpisodeRecorder", "EpisodeSummary", "write_index", "INDEX_FORMAT"]

log = logging.getLogger(__name__)

INDEX_FORMAT = "cropnav-episodes"
CSV_FIELDS = (
    "file",
    "index",
    "kind",
    "world_seed",
    "duration_s",
    "sim_seconds",
    "frames",
    "messages",
    "bytes",
    "ended_by",
    "continue_after_s",
)


@dataclasses.dataclass(frozen=True, kw_only=True)
class EpisodeSummary:
    """One finished episode file, as the index lists it."""

    index: int
    kind: str  # "collect" or "recording"
    file: str
    mode: str
    world_seed: int
    duration_s: float  # last minus first log time in the file
    sim_seconds: float  # driver time the episode covered
    frames: int  # camera frames recorded
    messages: int
    bytes: int
    ended_by: str  # stuck, collision, flipped, off_map, time_limit, mode_change, estop, operator, world_reset, shutdown
    label: str = ""
    # s the driver simulated past a collision or stall before reporting it (0: off, or a driver without it)
    continue_after_s: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclasses.dataclass
class Episode:
    """The open episode."""

    index: int
    kind: str
    path: Path
    mode: str
    world_seed: int
    start: float  # driver time
    label: str
    frames: int = 0


def _safe_label(label: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", label).strip("_")[:40]


def write_index(root: Path, episodes: Iterable[EpisodeSummary | dict], *, info: dict[str, Any] | None = None) -> dict:
    """Write ``root/index.json`` and ``root/index.csv`` for ``episodes``
    (file paths made relative to ``root``); returns the index."""
    root = Path(root)
    rows = []
    for ep in episodes:
        d = ep.to_dict() if isinstance(ep, EpisodeSummary) else dict(ep)
        d["file"] = Path(os.path.relpath(os.path.abspath(d["file"]), os.path.abspath(root))).as_posix()
        rows.append(d)
    rows.sort(key=lambda d: (d.get("kind", ""), d["index"]))
    ended = collections.Counter(d["ended_by"] for d in rows)
    index = {
        "format": INDEX_FORMAT,
        "version": 1,
        "software_version": software_version(),
        "written_at": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        **(info or {}),
        "count": len(rows),
        "total_seconds": round(sum(d["duration_s"] for d in rows), 3),
        "frames": sum(d["frames"] for d in rows),
        "ended_by": dict(sorted(ended.items())),
        "episodes": rows,
    }
    root.mkdir(parents=True, exist_ok=True)
    tmp = root / ".index.json.tmp"
    tmp.write_text(json.dumps(index, indent=1))
    os.replace(tmp, root / "index.json")
    with open(root / ".index.csv.tmp", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    os.replace(root / ".index.csv.tmp", root / "index.csv")
    # each folder of episode files is also a rosbag2 bag (ros2 bag info/play, rosbags)
    folders: dict[Path, list[str]] = collections.defaultdict(list)
    for d in rows:
        f = root / d["file"]
        folders[f.parent].append(f.name)
    for folder, names in folders.items():
        write_folder_metadata(folder, names)
    return index


class EpisodeRecorder:
    """Opens, writes and closes the agent's episode files under ``record_dir``."""

    def __init__(
        self,
        *,
        record_dir: Path | None,
        robot: str,
        dt: float,
        keep_index: bool = False,
        index_info: dict[str, Any] | None = None,
    ):
        self.record_dir = None if record_dir is None else Path(record_dir)
        self.robot = robot
        self.dt = dt
        self.keep_index = keep_index  # keep record_dir/index.json up to date (the live agent)
        self.index_info = index_info or {}
        self.recorder: Recorder | None = None
        self.episode: Episode | None = None
        self.episodes: list[EpisodeSummary] = []
        self.on_end: Callable[[EpisodeSummary], None] | None = None
        self._recordings = 0

    def open(
        self, *, kind: str, mode: str, label: str, world_seed: int, driver: str, start: float, index: int | None = None
    ) -> Path:
        """Start an episode file (a collect episode needs its ``index``)."""
        assert self.record_dir is not None
        if kind == "collect":
            assert index is not None
            name = f"ep_{index:05d}.mcap"
        else:
            index = self._recordings
            self._recordings += 1
            tag = _safe_label(label)
            name = f"rec_{index:03d}_{mode}{'_' + tag if tag else ''}.mcap"
        path = self.record_dir / name
        meta = EpisodeMetadata(mode=mode, robot=self.robot, world_seed=world_seed, driver=driver, label=label)
        self.recorder = Recorder(path, metadata=meta)
        self.episode = Episode(index, kind, path, mode, world_seed, start, label)
        log.info("recording %s episode %d to %s (world %d)", kind, index, path, world_seed)
        return path

    def write(self, topic: Any, message: Any, stamp: float) -> None:
        if self.recorder is not None:
            self.recorder.write(topic, message, log_time=stamp, robot=self.robot)
            if topic is TOPICS.ODOM:  # the log's /tf: odom -> base_link from the VIO
                self.recorder.write(TF, odom_tf_message(message), log_time=stamp, robot=self.robot)

    def saw_frame(self) -> None:
        if self.episode is not None:
            self.episode.frames += 1

    def close(
        self,
        ended_by: str,
        *,
        now: float,
        stamp_offset: float,
        continue_after: float = 0.0,
        termination_seen: tuple[str, float] | None = None,
    ) -> EpisodeSummary | None:
        """Close the open episode (if any) at driver time ``now``; ``stamp_offset``:
        log time minus driver time, kept in the file for readers.
        ``continue_after``: the seconds the driver simulates past a collision or
        stall before it reports it (``TerminationParams.continue_after``);
        ``termination_seen``: the termination condition the driver met, if any,
        and its driver time (``SimDriver.termination_seen()``)."""
        ep, rec = self.episode, self.recorder
        self.episode = self.recorder = None
        if ep is None or rec is None:
            return None
        sim_seconds = now - ep.start
        continue_after = max(0.0, float(continue_after))
        extra: dict[str, Any] = {
            "kind": ep.kind,
            "episode_index": ep.index,
            "frames": ep.frames,
            "sim_seconds": f"{sim_seconds:.3f}",
            "stamp_epoch_s": f"{stamp_offset:.6f}",
            "dt": self.dt,
            "continue_after_s": f"{continue_after:g}",
        }
        if termination_seen is not None:
            kind, stamp = termination_seen
            extra["termination_seen"] = kind
            extra["termination_seen_stamp"] = f"{stamp + stamp_offset:.6f}"
            extra["termination_seen_at_s"] = f"{stamp - ep.start:.3f}"
        rec.close(ended_by=ended_by, extra=extra)
        summary = EpisodeSummary(
            index=ep.index,
            kind=ep.kind,
            file=str(ep.path),
            mode=ep.mode,
            world_seed=ep.world_seed,
            duration_s=round(rec.duration, 4),
            sim_seconds=round(sim_seconds, 4),
            frames=ep.frames,
            messages=rec.messages,
            bytes=ep.path.stat().st_size,
            ended_by=ended_by,
            label=ep.label,
            continue_after_s=continue_after,
        )
        self.episodes.append(summary)
        log.info("episode %s %d ended by %s after %.1f s", ep.kind, ep.index, ended_by, sim_seconds)
        if self.keep_index and self.record_dir is not None:
            write_index(self.record_dir, self.episodes, info=self.index_info)
        if self.on_end is not None:
            self.on_end(summary)
        return summary
