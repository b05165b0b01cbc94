"""The answer to a request (mode, e-stop, goal, reset, recording): ok, and a sentence for people.

It sits below both the mode rules (:mod:`robot_agent.modes`, which decide
the answers) and the wire interface (which carries them as
``cropnav_msgs/Reply``); ``robot_agent.wire`` re-exports it.
"""

from __future__ import annotations

import dataclasses

__all__ = ["Reply"]


@dataclasses.dataclass(frozen=True)
class Reply:
    """The answer to a request."""

    ok: bool
    message: str = ""
    # what a program reads (srv/control: the capability; srv/identify: the proof); not printed
    data: str = dataclasses.field(default="", repr=False)

    @classmethod
    def error(cls, message: str) -> Reply:
        return cls(False, message)
