"""`cropnav logs recover FILE`: a log cut short (the agent killed while recording) made whole.

A recorder killed with ``kill -9`` (or by a power cut) leaves an MCAP file
without its summary and footer. Our own reader (:class:`wire.LogReader`)
scans such a file up to the cut, but the standard mcap seeking reader
(``mcap.reader.make_reader(f).iter_messages()``), and the tools built on it
(Foxglove, ``ros2 bag``), yield nothing. This command reads every complete
chunk through ``LogReader`` and writes them again with the wire's
:class:`wire.Recorder`: same topics, types, log times, payloads and episode
metadata, plus an end record that says it was recovered (``ended_by``
``recovered``, the source and what was lost). The original is never changed.

Output: ``--out PATH``, default ``FILE`` with ``.recovered.mcap`` in place of
``.mcap``. Exit 0 with a one-line summary; 1 when the file is not a log or
nothing in it could be read.
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Sequence
from pathlib import Path

from .wire import EpisodeMetadata, LogError, LogReader, Recorder, Topic

__all__ = ["RecoverResult", "recover", "main"]


@dataclasses.dataclass(frozen=True, kw_only=True)
class RecoverResult:
    source: Path
    out: Path
    messages: int
    duration_s: float
    truncated: bool  # whether the source had lost its summary
    damage: str  # what the reader said was lost


def default_out(path: Path) -> Path:
    return path.with_name(path.stem + ".recovered.mcap") if path.suffix == ".mcap" else Path(f"{path}.recovered.mcap")


def _topic(name: str, typename: str) -> tuple[Topic, str]:
    """(Topic, robot) for a channel ``/robot/rest/of/name`` as the recorder writes it."""
    robot, _, rest = name.lstrip("/").partition("/")
    if not rest:  # not under a robot: keep the name (the recorder prefixes the robot it is given)
        robot, rest = "", robot
    return Topic(rest, typename, None), robot


def recover(path: str | Path, *, out: str | Path | None = None, overwrite: bool = False) -> RecoverResult:
    """Write the readable part of ``path`` as a complete, indexed log at ``out``."""
    source = Path(path)
    target = Path(out) if out is not None else default_out(source)
    if target.resolve() == source.resolve():
        raise ValueError("the output must not be the file being recovered")
    if target.exists() and not overwrite:
        raise FileExistsError(f"{target} exists (--overwrite replaces it)")
    reader = LogReader(source)
    metadata = reader.metadata or EpisodeMetadata(mode="unknown")
    topics = {name: _topic(name, typename) for name, typename in reader.topics.items()}
    partial = target.with_name(target.name + ".partial")
    recorder = Recorder(partial, metadata=metadata)
    try:
        for m in reader.messages():
            topic, robot = topics.get(m.topic) or _topic(m.topic, m.typename)
            recorder.write_raw(topic, m.data, log_time=m.log_time, robot=robot or None)
        messages, duration = recorder.messages, recorder.duration
        end = dict(reader.end_metadata)
        end.pop("ended_by", None)
        end.pop("duration_s", None)
        end.pop("messages", None)
        recorder.close(
            ended_by="recovered" if reader.truncated else str(reader.end_metadata.get("ended_by", "copied")),
            extra={**end, "recovered_from": source.name, "damage": reader.damage or "none"},
        )
    except BaseException:
        recorder.close(ended_by="recover_failed")
        partial.unlink(missing_ok=True)
        raise
    if messages == 0:
        partial.unlink(missing_ok=True)
        raise LogError(f"{source}: no complete chunk to recover ({reader.damage or 'empty'})")
    partial.replace(target)  # whole or not at all: a reader never sees a half-written file
    return RecoverResult(
        source=source,
        out=target,
        messages=messages,
        duration_s=duration,
        truncated=reader.truncated,
        damage=reader.damage,
    )


def main(argv: Sequence[str] | None = None) -> int:
    from cropnav.planner.cli_args import ArgumentParser, one_line

    top = ArgumentParser(prog="cropnav logs", description="Work on recorded logs.")
    sub = top.add_subparsers(dest="action", metavar="ACTION", required=True)
    p = sub.add_parser("recover", help=__doc__.split("\n\n")[0].split(": ", 1)[1], description=__doc__.split("\n\n")[0])
    p.add_argument("file", metavar="FILE", help="the MCAP log to recover")
    p.add_argument("--out", default=None, help="where to write it (default FILE.recovered.mcap)")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    args = top.parse_args(argv)
    try:
        result = recover(args.file, out=args.out, overwrite=args.overwrite)
    except (LogError, OSError, ValueError) as exc:
        print(f"cropnav logs recover: error: {one_line(exc)}", file=sys.stderr)
        return 1
    state = f"had no index ({result.damage})" if result.truncated else "was complete already"
    print(
        f"cropnav logs recover: {result.source} {state}; wrote {result.out}: "
        f"{result.messages} messages, {result.duration_s:.1f} s",
        flush=True,
    )
    return 0


if __name__ == "__main__":
    from cropnav.planner.cli_args import run_main

    sys.exit(run_main(main, prog="cropnav logs recover"))
