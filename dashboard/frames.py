"""The binary messages the page reads, live and in replay: the framing they
share, and the one builder of a camera frame's JSON header.

Every binary message is a uint32 LE header length, the JSON header, then its
payload; the header's ``type`` says what it is. A camera frame (``type``
'frame', ``kind`` 'color' or 'depth') carries the JPEG as it came from the
agent (or the colour-mapped depth view); a plan (``type`` 'plan',
:func:`dashboard.overlay.plan_payload`) carries its per-sample arrays, raw
little-endian, each named in the header with its dtype, shape, offset and
length. A replayed frame may carry the plan message after its JPEG (its
length in the frame header's ``plan_bytes``), so that the frame and the plan
it is drawn with come in one answer.
"""

from __future__ import annotations

import json
import math
import struct
import time
from typing import Any

import numpy as np

__all__ = ["frame_header", "encode_frame", "decode_frame_header", "attached_plan", "finite_json", "motion_json"]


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
    adds (dashboard/replay_view.py). Non-finite numbers become null (JSON has none).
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


def motion_json(M: np.ndarray | None) -> list[float] | None:
    """The rows of M's upper 3x4 (the frame header's ``motion``)."""
    return None if M is None else [round(float(x), 6) for x in M[:3, :].reshape(-1)]


def encode_frame(header: dict[str, Any], payload: bytes, *, plan: bytes | None = None) -> bytes:
    """A binary WebSocket message: uint32 LE header length, JSON header, payload
    (a frame's JPEG, a plan's arrays). ``plan``: a plan message carried after a
    frame's JPEG (the replay); the header then says its length (``plan_bytes``)."""
    if plan:
        header = {**header, "plan_bytes": len(plan)}
    h = json.dumps(header, separators=(",", ":")).encode()
    return b"".join((struct.pack("<I", len(h)), h, payload, plan or b""))


def decode_frame_header(data: bytes) -> tuple[dict[str, Any], bytes]:
    """A binary message's header and its payload (without an attached plan: a frame's JPEG alone)."""
    (n,) = struct.unpack_from("<I", data)
    header = json.loads(bytes(data[4 : 4 + n]))
    end = len(data) - int(header.get("plan_bytes") or 0)
    if not 4 + n <= end <= len(data):
        raise ValueError(f"binary message: plan_bytes {header.get('plan_bytes')} past its {len(data)} bytes")
    return header, bytes(data[4 + n : end])


def attached_plan(data: bytes) -> bytes | None:
    """The plan message a (replayed) frame carries after its JPEG, or None."""
    header, _ = decode_frame_header(data)
    size = int(header.get("plan_bytes") or 0)
    return bytes(data[len(data) - size :]) if size else None
