"""The binary frame message the page paints, live and in replay: one builder
for its JSON header, and its encoding.

A frame message is a uint32 LE header length, the JSON header, then the JPEG
as it came from the agent (or the colour-mapped depth view).
"""

from __future__ import annotations

import json
import math
import struct
import time
from typing import Any

import numpy as np

from .overlay import motion_json

__all__ = ["frame_header", "encode_frame", "decode_frame_header", "finite_json"]


def frame_header(
    *,
    kind: str,
    seq: int,
    stamp: float | None,
    image_format: str,
    speed: float,
    goal_px: list[float] | None,
    motion: np.ndarray | None,
    overlay: dict[str, Any] | None,
    depth_max: float | None = None,
    replay: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The header of one frame message.

    ``kind`` 'color' or 'depth' (then ``depth_max``, m at the end of its colour
    map); ``motion`` (4x4 or None) base_link's motion from the plan's time to
    the frame's, and ``overlay`` the plan re-projected with it
    (:func:`dashboard.overlay.frame_overlay`); ``replay`` what a replayed frame
    adds (dashboard/replay.py). Non-finite numbers become null (JSON has none).
    """
    header: dict[str, Any] = {
        "type": "frame",
        "kind": kind,
        "seq": int(seq),
        "stamp": stamp,
        "recv": time.time(),
        "format": str(image_format),
        "speed": round(float(speed), 3),
        "goal_px": goal_px,
        "motion": motion_json(motion),
        "overlay": overlay,
    }
    if depth_max is not None:
        header["depth_max"] = depth_max
    if replay is not None:
        header["replay"] = replay
    return finite_json(header)


def finite_json(value: Any) -> Any:
    """``value`` with every non-finite float (anywhere in dicts and lists) as None."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_json(v) for v in value]
    return value


def encode_frame(header: dict[str, Any], jpeg: bytes) -> bytes:
    """A binary WebSocket message: uint32 LE header length, JSON header, JPEG."""
    h = json.dumps(header, separators=(",", ":")).encode()
    return struct.pack("<I", len(h)) + h + jpeg


def decode_frame_header(data: bytes) -> tuple[dict[str, Any], bytes]:
    (n,) = struct.unpack_from("<I", data)
    return json.loads(data[4 : 4 + n]), data[4 + n :]
