"""The driver interface: commands in, sensor readings out.

The agent talks to a robot only through :class:`Driver`. The MuJoCo
simulator (``robot_agent.sim.SimDriver``) is the first implementation; a
real robot implements the same methods. Readings are plain dataclasses with
numpy arrays; turning them into ROS messages is the wire interface's job.

Time is a float in seconds on the driver's clock (simulated time for the sim,
so that lockstep runs are deterministic).
"""

from __future__ import annotations

import abc
import dataclasses
import enum

import numpy as np

from cropnav.planner.geometry import CameraModel

__all__ = [
    "CameraFrame",
    "CameraModel",
    "Command",
    "CommandLimits",
    "Driver",
    "ImuSample",
    "Reading",
    "Termination",
    "VioPose",
]


@dataclasses.dataclass(frozen=True, kw_only=True)
class Command:
    """A low-level command: throttle velocity (m/s, + forward) and steering
    angle (rad, + left), as the paper's RC car takes them."""

    speed: float
    steering: float


@dataclasses.dataclass(frozen=True, kw_only=True)
class CommandLimits:
    """What the actuators can do. The agent clamps and slew-limits to these."""

    max_speed: float  # m/s forward
    min_speed: float  # m/s, negative = reverse allowed
    max_steering: float  # rad, symmetric
    max_accel: float  # m/s^2, slew limit on the speed command
    max_steering_rate: float  # rad/s, slew limit on the steering command

    def clamp(self, command: Command) -> Command:
        return Command(
            speed=float(np.clip(command.speed, self.min_speed, self.max_speed)),
            steering=float(np.clip(command.steering, -self.max_steering, self.max_steering)),
        )


@dataclasses.dataclass(frozen=True, kw_only=True)
class CameraFrame:
    stamp: float
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 metres along the optical axis, 0 = no return


@dataclasses.dataclass(frozen=True, kw_only=True)
class ImuSample:
    stamp: float
    linear_acceleration: np.ndarray  # (3,) m/s^2 in base_link, gravity included (+9.81 z at rest)
    angular_velocity: np.ndarray  # (3,) rad/s in base_link


@dataclasses.dataclass(frozen=True, kw_only=True)
class VioPose:
    """Visual-inertial odometry: base_link in odom, with drift and noise."""

    stamp: float
    position: np.ndarray  # (3,) m in odom
    orientation: np.ndarray  # (4,) quaternion (x, y, z, w), base_link in odom
    linear_velocity: np.ndarray  # (3,) m/s in base_link
    angular_velocity: np.ndarray  # (3,) rad/s in base_link


Reading = CameraFrame | ImuSample | VioPose


class Termination(str, enum.Enum):
    """Why a run can no longer go on by itself."""

    STUCK = "stuck"
    COLLISION = "collision"
    FLIPPED = "flipped"
    OFF_MAP = "off_map"
    OFF_PATH = "off_path"  # off the straw blanket (the paper's failure; the simulator's TerminationParams.off_path)


class Driver(abc.ABC):
    """A robot: the simulator, or real hardware behind the same methods."""

    name: str
    limits: CommandLimits
    camera: CameraModel

    @abc.abstractmethod
    def reset(self, *, seed: int | None = None) -> None:
        """Put the robot at its start (the sim regenerates the world for ``seed``)."""

    @abc.abstractmethod
    def send(self, command: Command) -> None:
        """Set the command the actuators follow until the next one. Already clamped."""

    @abc.abstractmethod
    def advance(self, seconds: float) -> list[Reading]:
        """Let ``seconds`` pass and return the readings taken meanwhile, in time order.

        A lockstep simulator computes them as fast as it can; a real-time one
        (and real hardware) also waits for the wall clock.
        """

    @abc.abstractmethod
    def termination(self) -> Termination | None:
        """Whether the robot is stuck, has collided, flipped or left the map."""

    @property
    @abc.abstractmethod
    def time(self) -> float:
        """The driver's clock, seconds."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release resources (renderer, serial ports)."""
