"""The agent's modes as a pure state machine, the goal rules and the planner protocol.

Modes::

    idle      no motion: the car is held stopped
    teleop    an operator drives; only the client that asked is obeyed
    collect   random commands, recorded to episodes (see robot_agent.collect)
    navigate  the planner drives towards the goal
    estop     latched stop: only an explicit release leaves it, to idle

Transitions (every request gets a Reply; ok=False says why not)::

    idle/teleop/collect/navigate --set_mode--> idle | teleop | collect | navigate
    any                          --estop-----> estop        (always accepted)
    estop                        --release---> idle         (the only way out)
    estop                        --set_mode--> refused: "e-stop is latched"
    navigate                     --arrived / termination--> idle   (agent-driven)
    collect                      --last episode done-----> idle   (agent-driven)

Requirements checked here: teleop needs a client name, and a client may not
take control from another that is still sending fresh commands; navigate
needs a planner ("no planner loaded" until the navigation issue provides
one) and a goal. Side effects (stopping the car, ending an episode) are the
agent's: this module only decides.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np

from cropnav.planner.geometry import quat_to_matrix

from .driver import CameraFrame, CameraModel, Command, CommandLimits, ImuSample, VioPose
from .reply import Reply

__all__ = ["Mode", "ModeMachine", "NavigationResult", "Observation", "PlanResult", "Planner", "validate_goal"]


class Mode(str, enum.Enum):
    IDLE = "idle"
    TELEOP = "teleop"
    COLLECT = "collect"
    NAVIGATE = "navigate"
    ESTOP = "estop"


REQUESTABLE = (Mode.IDLE, Mode.TELEOP, Mode.COLLECT, Mode.NAVIGATE)


# --- the planner protocol (implemented by the navigation issue) -------------------


@dataclasses.dataclass(frozen=True, kw_only=True)
class Observation:
    """What the planner sees at a planning cycle."""

    stamp: float  # driver time of the cycle, s
    frame: CameraFrame | None  # latest camera frame
    pose: VioPose | None  # latest VIO pose (base_link in odom)
    imu: tuple[ImuSample, ...]  # the last second of IMU samples, oldest first
    goal: np.ndarray  # (3,) goal in odom, m
    last_command: Command  # the command applied last
    limits: CommandLimits
    camera: CameraModel


@dataclasses.dataclass(frozen=True, kw_only=True)
class PlanResult:
    """A plan: the commands to execute, one per ``command_dt`` seconds, from now.

    The agent executes them at its 10 Hz tick (each held ``command_dt``
    seconds) until the next plan replaces them; if they run out first, it
    stops. ``message`` (a cropnav_msgs/msg/Plan, see wire.plan_message), if
    given, is published on the plan topic and recorded.
    """

    commands: Sequence[Command]
    command_dt: float = 0.1
    message: Any = None


@dataclasses.dataclass(frozen=True, kw_only=True)
class NavigationResult:
    """How a navigate run ended (``Agent.navigation``)."""

    outcome: str  # arrived, timeout, stuck, collision, flipped, off_map, cancelled, estop
    success: bool
    reason: str  # for people: why it ended
    seconds: float  # driver time spent in navigate
    distance_to_goal: float  # m, horizontal, by odometry, at the end (nan if unknown)


@runtime_checkable
class Planner(Protocol):
    """What navigate needs. ``plan`` is called every ``period`` seconds (2 Hz)
    from the agent's loop with the latest observation; it must return within
    a fraction of that period (its latency delays the commands)."""

    name: str
    period: float

    def plan(self, observation: Observation) -> PlanResult | Sequence[Command]: ...


# --- goals ----------------------------------------------------------------------


def validate_goal(
    point: Sequence[float],
    *,
    frame_id: str = "odom",
    pose: VioPose | None = None,
    max_distance: float = 50.0,
) -> tuple[np.ndarray | None, Reply]:
    """Check a goal request; returns (goal in odom or None, reply).

    The point must be finite, in ``odom`` (or ``base_link``, converted with
    the current pose; an empty frame means odom) and at most ``max_distance``
    metres (horizontally) from the robot (from the origin when no pose is
    known yet).
    """
    try:
        p = np.array([float(v) for v in point], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        return None, Reply.error(f"goal is not three numbers: {exc}")
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        return None, Reply.error(f"goal must be three finite numbers, got {list(point)}")
    frame = (frame_id or "odom").strip("/")
    here = np.zeros(3) if pose is None else np.asarray(pose.position, dtype=np.float64)
    if frame == "base_link":
        if pose is None:
            return None, Reply.error("a goal in base_link needs a pose, and none has arrived yet")
        p = here + quat_to_matrix(np.asarray(pose.orientation, dtype=np.float64)) @ p
    elif frame != "odom":
        return None, Reply.error(f"goal frame {frame_id!r} not supported: use odom or base_link")
    distance = float(np.hypot(*(p[:2] - here[:2])))
    if distance > max_distance:
        return None, Reply.error(f"goal is {distance:.1f} m away, more than the limit of {max_distance:g} m")
    return p, Reply(True, f"goal set to ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) in odom, {distance:.1f} m away")


# --- the machine ------------------------------------------------------------------


class ModeMachine:
    """The current mode and who holds teleop control; decides transitions."""

    def __init__(self) -> None:
        self.mode = Mode.IDLE
        self.controller = ""  # teleop client, "" unless in teleop
        self.estop_reason = ""

    def request(
        self,
        mode: str | Mode,
        *,
        client: str = "",
        planner: Planner | None = None,
        has_goal: bool = False,
        controller_active: bool = False,
        can_collect: bool = True,
        collect_problem: str = "",
    ) -> Reply:
        """Ask for ``mode``. ``controller_active``: the current teleop holder
        still sends fresh commands (another client may not take over then)."""
        name = mode.value if isinstance(mode, Mode) else str(mode).strip().lower()
        if name == Mode.ESTOP.value:
            return self.estop("requested as a mode")
        try:
            target = Mode(name)
        except ValueError:
            names = ", ".join(m.value for m in REQUESTABLE)
            return Reply.error(f"unknown mode {name!r}: expected one of {names} (e-stop has its own request)")
        if self.mode is Mode.ESTOP:
            return Reply.error(f"e-stop is latched ({self.estop_reason}): send release first")
        if target is Mode.TELEOP:
            client = client.strip()
            if not client:
                return Reply.error("teleop needs a client name (the one whose commands will be obeyed)")
            if self.mode is Mode.TELEOP and client != self.controller and controller_active:
                return Reply.error(f"teleop control is held by {self.controller!r}, which is still sending commands")
        if target is Mode.NAVIGATE:
            if planner is None:
                return Reply.error("no planner loaded: navigate needs a planner (none is attached to this agent)")
            if not has_goal:
                return Reply.error("no goal: send a goal before navigate")
        if target is Mode.COLLECT and not can_collect:
            return Reply.error(f"cannot collect: {collect_problem}")
        old = self.mode
        if target is old and not (target is Mode.TELEOP and client != self.controller):
            return Reply(True, f"already in {target.value}")
        self.mode = target
        self.controller = client if target is Mode.TELEOP else ""
        extra = f" (control: {client})" if target is Mode.TELEOP else ""
        return Reply(True, f"{old.value} -> {target.value}{extra}")

    def estop(self, reason: str = "operator") -> Reply:
        if self.mode is Mode.ESTOP:
            return Reply(True, f"e-stop already latched ({self.estop_reason})")
        old = self.mode
        self.mode = Mode.ESTOP
        self.controller = ""
        self.estop_reason = reason
        return Reply(True, f"e-stop latched (was {old.value}): release to go back to idle")

    def release(self) -> Reply:
        if self.mode is not Mode.ESTOP:
            return Reply.error(f"not in e-stop (mode is {self.mode.value}): nothing to release")
        self.mode = Mode.IDLE
        self.estop_reason = ""
        return Reply(True, "e-stop released: idle")

    def force(self, mode: Mode) -> None:
        """An agent-driven change (arrival, last episode, termination); never out of estop."""
        if self.mode is Mode.ESTOP and mode is not Mode.ESTOP:
            return
        self.mode = mode
        if mode is not Mode.TELEOP:
            self.controller = ""
