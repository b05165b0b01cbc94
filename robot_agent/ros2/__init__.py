"""ROS 2 on rmw_zenoh (docs/ROS2.md): the agent as a node (:class:`Ros2Bridge`,
``cropnav agent --ros2``) and a robot whose own stack speaks ROS 2 behind the
Driver interface (:class:`Ros2Driver`, ``--driver ros2 --robot-config FILE``).

Names load on first use, so importing the package costs nothing until one is wanted.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "Ros2Bridge": "bridge",
    "twist_to_command": "bridge",
    "RobotConfig": "config",
    "RobotConfigError": "config",
    "load_robot_config": "config",
    "parse_robot_config": "config",
    "Ros2Driver": "driver",
    "RobotCannotReset": "driver",
    "command_to_twist": "driver",
    "Ros2Node": "node",
    "ROUTER": "node",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
