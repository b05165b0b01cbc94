"""A camera frame as the logs keep it: what the planner must see, because training sees it.

Training reads colour as JPEG (quality 90) decoded from the logs and depth
as 16UC1 millimetres; the driver renders RGB and float metres. So that the
live planner plans on the pixels a model was trained on, it plans on
:func:`as_logged` of the frame: the frame through the recorder's own
encoders (:func:`color_message`, :func:`depth_message`) and back through the
decoders the dataset builder uses (:func:`decode_color`,
:func:`decode_depth`). Same functions, not copies, so the round trip is
exact. Cost at 336x188: about 1 ms per frame (encode + decode), paid once
per plan (2 Hz); lossless logs (PNG) would cost ~3 ms per recorded frame
(10 Hz) and ~7x the bytes.
"""

from __future__ import annotations

import dataclasses

from ..driver import CameraFrame
from ._messages import color_message, decode_color, decode_depth, depth_message

__all__ = ["as_logged"]


def as_logged(frame: CameraFrame) -> CameraFrame:
    """``frame`` with the colour and depth a log of it gives back (JPEG colour, mm depth)."""
    rgb = decode_color(color_message(frame, frame_id=""))
    depth = decode_depth(depth_message(frame, frame_id=""))
    return dataclasses.replace(frame, rgb=rgb, depth=depth)
