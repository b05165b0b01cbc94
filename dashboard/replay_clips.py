"""Clip export in the replay: the annotated camera view (plan coloured by cost,
the path actually driven, the time) between two log times, as a GIF or an MP4.

Exports run one at a time (:class:`ClipQueue`), with a short queue behind
the one running; the page follows one by its job id (progress, cancel).
"""

from __future__ import annotations

import collections
import tempfile
import threading
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .overlay import FUTURE_BGR, cost_colors, draw_plan, draw_runs, project_trajectories
from .replay_view import Replay

__all__ = [
    "Cancelled",
    "Busy",
    "ClipJobs",
    "ClipQueue",
    "render",
    "clip",
    "MAX_CLIP_FRAMES",
    "CLIP_QUEUE",
    "CLIP_MEMORY",
]

MAX_CLIP_FRAMES = 1200
CLIP_QUEUE = 2  # clip exports waiting behind the one running; more get 503
CLIP_MEMORY = 256 << 20  # bytes a clip's frames may take while it is encoded


class Cancelled(Exception):
    """A long action (a clip export) cancelled from the page."""


class ClipJobs:
    """Progress and cancellation of clip exports, by the page's job id."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.jobs: collections.OrderedDict[str, dict[str, Any]] = collections.OrderedDict()

    def start(self, job: str) -> dict[str, Any]:
        with self.lock:
            entry = self.jobs[job] = {"done": 0, "total": 0, "state": "waiting", "cancel": False}
            while len(self.jobs) > 32:
                self.jobs.popitem(last=False)
            return entry

    def get(self, job: str) -> dict[str, Any] | None:
        with self.lock:
            e = self.jobs.get(job)
            return None if e is None else {k: v for k, v in e.items() if k != "cancel"}

    def cancel(self, job: str) -> bool:
        with self.lock:
            e = self.jobs.get(job)
            if e is None or e["state"] in ("done", "cancelled", "failed"):
                return False
            e["cancel"] = True
            return True


def render(replay: Replay, t: float, *, scale: int = 2, future: bool = True) -> np.ndarray:
    """The annotated camera view at t as a BGR image (plan, actual path, text)."""
    s = replay.session
    fi = max(s.index_at("color", t), 0)
    bgr = cv2.imdecode(np.asarray(s.decode("color", fi).data, dtype=np.uint8), cv2.IMREAD_COLOR)
    img = cv2.resize(bgr, (bgr.shape[1] * scale, bgr.shape[0] * scale), interpolation=cv2.INTER_LINEAR)
    cam = replay.camera_at(t)
    _, view, _ = replay.plan_at(t, cam)
    if view is not None and cam is not None:
        # the pixels the page is sent for this frame: the plan's own, or re-projected (frame_overlay),
        # in the page's colours (its colour bar spans the plan's cost_range, as cost_colors' does)
        colors = cost_colors(np.asarray(view.total_cost, float))
        pixels = project_trajectories(cam, view.positions, motion=replay.plan_motion(view, replay.session.pose_at(t)))
        draw_plan(img, pixels, colors, int(view.chosen), scale=scale)
    if future and cam is not None:
        draw_runs(img, replay.future_json(t, cam)["runs"], FUTURE_BGR, 3, scale=scale, outline=6)
    text = f"t {t - s.start_time:7.2f} s  frame {fi}"
    cv2.putText(img, text, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def clip(
    replay: Replay, start: float, end: float, fmt: str, *, fps: float = 10.0, scale: int = 2, progress: Any = None
) -> tuple[bytes, int]:
    """The annotated frames between two log times as a GIF or MP4. ``progress(done,
    total)`` is called after each frame; it may raise :class:`Cancelled`."""
    s = replay.session
    tick = progress or (lambda done, total: None)
    times = s.times("color")
    sel = times[(times >= start - 1e-9) & (times <= end + 1e-9)]
    if len(sel) == 0:
        raise ValueError(f"no frames between {start:.3f} and {end:.3f}")
    if len(sel) > MAX_CLIP_FRAMES:
        raise ValueError(f"{len(sel)} frames: a clip holds at most {MAX_CLIP_FRAMES}; choose a shorter span")
    tick(0, len(sel))
    first = render(replay, float(sel[0]), scale=scale)
    tick(1, len(sel))
    h, w = first.shape[:2]
    need = len(sel) * h * w * (1 if fmt == "gif" else 0) + 8 * h * w * 3
    if need > CLIP_MEMORY:
        raise ValueError(
            f"a clip of {len(sel)} frames needs about {need >> 20} MB; the limit is {CLIP_MEMORY >> 20} MB: choose a shorter span"
        )
    # one frame rendered at a time; a GIF keeps each as a palette image (1 byte a pixel)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"clip.{fmt}"
        if fmt == "mp4":
            writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
            if not writer.isOpened():
                raise RuntimeError("OpenCV cannot write MP4 here")
            try:
                for i, t in enumerate(sel):
                    writer.write(first if i == 0 else render(replay, float(t), scale=scale))
                    if i:
                        tick(i + 1, len(sel))
            finally:
                writer.release()
        else:
            from PIL import Image

            def palette(bgr: np.ndarray) -> Any:
                return Image.fromarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)).quantize(
                    colors=256, method=Image.Quantize.MEDIANCUT
                )

            images = [palette(first)]
            for i, t in enumerate(sel[1:], start=2):
                images.append(palette(render(replay, float(t), scale=scale)))
                tick(i, len(sel))
            images[0].save(
                path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0, optimize=False
            )
            del images
        return path.read_bytes(), len(sel)


class Busy(Exception):
    """More clip exports running or waiting than the queue holds: come back later."""


class ClipQueue:
    """Clip exports one at a time, at most ``CLIP_QUEUE`` waiting behind the
    running one; those the page follows by a job id report progress and can
    be cancelled (:class:`ClipJobs`)."""

    def __init__(self) -> None:
        self.jobs = ClipJobs()
        self._gate = threading.BoundedSemaphore(1)
        self._lock = threading.Lock()
        self.waiting = 0  # running or waiting

    def export(
        self, replay: Replay, start: float, end: float, fmt: str, *, fps: float, job: str | None = None
    ) -> tuple[bytes, int]:
        """:func:`clip`, in turn. Raises :class:`Busy` when the queue is full,
        :class:`Cancelled`, or clip's ValueError / RuntimeError."""
        with self._lock:
            if self.waiting >= CLIP_QUEUE + 1:
                raise Busy(f"{self.waiting} clip exports are running or waiting: try again when one is done")
            self.waiting += 1
        entry = self.jobs.start(job) if job else {"cancel": False}

        def progress(done: int, total: int) -> None:
            entry.update(done=done, total=total, state="rendering")
            if entry["cancel"]:
                raise Cancelled(f"cancelled after {done} of {total} frames")

        try:
            if entry["cancel"]:
                raise Cancelled("cancelled before it started")
            with self._gate:
                # progress and cancel only for an export the page follows (a job id)
                out = clip(replay, start, end, fmt, fps=fps, **({"progress": progress} if job else {}))
            entry["state"] = "done"
            return out
        except Cancelled:
            entry["state"] = "cancelled"
            raise
        except (ValueError, RuntimeError):
            entry["state"] = "failed"
            raise
        finally:
            with self._lock:
                self.waiting -= 1
