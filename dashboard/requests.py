"""The bodies the page may POST, validated before anything reaches the agent.

Every number must be a finite JSON number (``NaN``, ``Infinity``, strings and
booleans are refused), within a physically sensible range; unknown fields are
refused too. A request that fails gets a 422 whose ``detail`` is one readable
sentence, and nothing is sent to the agent.
"""

from __future__ import annotations

import math
import re
from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, StrictBool, model_validator

__all__ = [
    "MODES",
    "CLIENT_RE",
    "ModeRequest",
    "GoalBody",
    "TeleopBody",
    "RecordingBody",
    "CollectionBody",
    "ResetBody",
    "WaypointIndexBody",
    "EmptyBody",
    "PlotBody",
    "valid_client",
]

MODES = ("idle", "teleop", "collect", "navigate")
CLIENT_RE = re.compile(r"^[A-Za-z0-9_-]{4,64}$")

MAX_GOAL_COORD = 10_000.0  # m; the agent applies its own (smaller) reach limit
MAX_SPEED = 5.0  # m/s; the agent clamps to its own limits
MAX_STEERING = 1.0  # rad


def _number(v: Any) -> Any:
    # JSON numbers only: pydantic's lax mode would take "1.5" and true.
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError("must be a number")
    if not math.isfinite(v):
        raise ValueError("must be finite")
    return v


def _integer(v: Any) -> Any:
    if isinstance(v, bool) or not isinstance(v, int):
        if isinstance(v, float) and v.is_integer():
            return int(v)
        raise ValueError("must be an integer")
    return v


Number = Annotated[float, BeforeValidator(_number), Field(allow_inf_nan=False)]
Integer = Annotated[int, BeforeValidator(_integer)]


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ModeRequest(_Body):
    mode: Literal["idle", "teleop", "collect", "navigate"]


class GoalBody(_Body):
    """Either a point ({x, y[, z], frame}) or a colour-image pixel ({u, v})."""

    x: Number | None = Field(default=None, ge=-MAX_GOAL_COORD, le=MAX_GOAL_COORD)
    y: Number | None = Field(default=None, ge=-MAX_GOAL_COORD, le=MAX_GOAL_COORD)
    z: Number | None = Field(default=None, ge=-100.0, le=100.0)
    frame: Literal["odom", "base_link"] = "odom"
    u: Number | None = Field(default=None, ge=-1e5, le=1e5)
    v: Number | None = Field(default=None, ge=-1e5, le=1e5)
    # the heading: yaw (rad, in ``frame``) with a point; with a pixel, the pixel the
    # drag ended at (u2, v2), read on the ground plane through the goal
    yaw: Number | None = Field(default=None, ge=-2 * math.pi, le=2 * math.pi)
    u2: Number | None = Field(default=None, ge=-1e5, le=1e5)
    v2: Number | None = Field(default=None, ge=-1e5, le=1e5)

    @model_validator(mode="after")
    def _one_form(self) -> GoalBody:
        point = self.x is not None or self.y is not None
        pixel = self.u is not None or self.v is not None
        if (self.u2 is None) != (self.v2 is None):
            raise ValueError("a dragged heading needs both u2 and v2")
        if self.u2 is not None and not pixel:
            raise ValueError("u2, v2 (a dragged heading) go with a pixel goal (u, v)")
        if self.yaw is not None and pixel:
            raise ValueError("yaw goes with a point goal (x, y); a pixel goal takes its heading as u2, v2")
        if point and pixel:
            raise ValueError("give either x and y, or u and v, not both")
        if point and (self.x is None or self.y is None):
            raise ValueError("a point goal needs both x and y")
        if pixel and (self.u is None or self.v is None):
            raise ValueError("a pixel goal needs both u and v")
        if not point and not pixel:
            raise ValueError("give x and y (metres) or u and v (pixels)")
        return self

    @property
    def is_pixel(self) -> bool:
        return self.u is not None


class WaypointIndexBody(_Body):
    index: Integer = Field(ge=0, le=10_000)


class EmptyBody(_Body):
    pass


class PlotBody(_Body):
    """A numeric field of a topic to plot (``remove``: stop plotting it)."""

    topic: str = Field(min_length=1, max_length=200, pattern=r"^[A-Za-z0-9_/]+$")
    path: str = Field(min_length=1, max_length=300)
    remove: StrictBool = False


class TeleopBody(_Body):
    seq: Integer = Field(ge=0, le=2**32 - 1)
    speed: Number = Field(ge=-MAX_SPEED, le=MAX_SPEED)
    steering: Number = Field(ge=-MAX_STEERING, le=MAX_STEERING)


class RecordingBody(_Body):
    start: StrictBool
    label: str = Field(default="", max_length=200)


class CollectionBody(_Body):
    start: StrictBool


class ResetBody(_Body):
    world_seed: Integer | None = Field(default=None, ge=0, le=2**32 - 1)


def valid_client(client: str | None) -> str | None:
    """The client id if it looks like one the page makes, else None."""
    if client is None or not CLIENT_RE.match(client):
        return None
    return client
