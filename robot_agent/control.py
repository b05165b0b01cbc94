"""The low-level command pipeline: validate -> clamp -> slew-limit, once per tick.

Every command the agent sends to a driver, whatever its source (teleop,
random collection, planner), goes through :func:`validate_command` and a
:class:`CommandShaper`:

1. **validate**: both fields must be real numbers (not bools, not strings)
   and finite. Anything else raises :class:`CommandError` and is never applied.
2. **clamp** to the driver's :class:`~robot_agent.driver.CommandLimits`
   (speed to [min_speed, max_speed], steering to +-max_steering).
3. **slew limit**, per tick of ``dt`` seconds:

   - steering moves at most ``max_steering_rate * dt`` per tick, always;
   - speed moving *away* from zero (speeding up, or starting in reverse)
     changes by at most ``max_accel * dt`` per tick;
   - speed moving *towards* zero (slowing down, stopping) is applied at
     once. Stopping is never slew-limited: a deadman, an e-stop or a stale
     sensor must stop the car now, not after a ramp of ``v / max_accel``
     seconds (at 3 m/s and 2 m/s^2 that ramp would be 1.5 s, three times the
     deadman budget). The speed command is a velocity set-point, so the
     motor controller brakes as hard as the car allows; limiting that here
     would only delay the stop.
   - A sign change (forward to reverse) goes through zero at once, then
     ramps up in the new direction like any start.

Pure and thread-free; the agent owns one shaper and calls it at 10 Hz.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

from .driver import Command, CommandLimits

__all__ = ["CommandError", "CommandShaper", "validate_command", "STOP"]

STOP = Command(speed=0.0, steering=0.0)


class CommandError(ValueError):
    """A command that cannot be applied: not numbers, or not finite."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason  # "malformed" or "non_finite"


def _number(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise CommandError("malformed", f"{name} is not a number: {value!r}")
    out = float(value)
    if not math.isfinite(out):
        raise CommandError("non_finite", f"{name} is not finite: {out}")
    return out


def validate_command(speed: Any, steering: Any) -> Command:
    """A :class:`Command` from untrusted values, or :class:`CommandError`."""
    return Command(speed=_number("speed", speed), steering=_number("steering", steering))


class CommandShaper:
    """Clamp and slew-limit commands for a driver, one call per tick."""

    def __init__(self, limits: CommandLimits, *, dt: float = 0.1):
        if dt <= 0:
            raise ValueError(f"dt must be positive, got {dt}")
        self.limits = limits
        self.dt = dt
        self.last = STOP

    def reset(self) -> None:
        """Forget the previous command (after a world reset the car stands)."""
        self.last = STOP

    def apply(self, target: Command) -> Command:
        """The command to send this tick on the way to ``target``; remembered as
        the starting point of the next tick. ``target`` must be validated."""
        lim = self.limits
        goal = lim.clamp(target)
        speed = self._speed(self.last.speed, goal.speed, lim.max_accel * self.dt)
        ds = lim.max_steering_rate * self.dt
        steering = self.last.steering + min(max(goal.steering - self.last.steering, -ds), ds)
        self.last = lim.clamp(Command(speed=speed, steering=steering))
        return self.last

    def stop(self) -> Command:
        """Zero speed at once, steering held where it is."""
        self.last = Command(speed=0.0, steering=self.last.steering)
        return self.last

    @staticmethod
    def _speed(last: float, goal: float, step: float) -> float:
        if last * goal <= 0.0:  # from or through zero: stop at once, then ramp up
            return min(max(goal, -step), step)
        if abs(goal) <= abs(last):  # slowing down: never limited
            return goal
        return last + math.copysign(min(abs(goal) - abs(last), step), goal)
