"""Random driving commands for data collection, as in the paper and BADGR.

The paper's operator "intentionally provided random control commands of
throttling velocity and steering angle ... at 10 Hz"; BADGR draws random
commands and holds each for a while. Here, per tick of ``dt`` = 0.1 s:

- when the current command's hold runs out, a new one is drawn:
  - speed uniform in ``[min_speed, max_speed]`` m/s forward (defaults: 0.3 m/s
    and the driver's ``limits.max_speed``); with probability
    ``reverse_probability`` (default 0: the camera looks forward, and the
    planner samples forward commands) uniform in ``[limits.min_speed, -min_speed]``
    instead; with probability ``stop_probability`` (default 0.05) zero, so
    that standing still and starting again are in the data;
  - steering uniform in ``[-max_steering, max_steering]`` rad (default the
    driver's ``limits.max_steering``, the full lock);
  - a hold duration uniform in ``[min_hold, max_hold]`` = [0.3, 2.0] s,
    rounded to whole ticks (3..20 ticks);
- otherwise the current command is repeated.

Heading guard: the paper's operator gave random commands while keeping the
car on the course; without any guard, uniform steering takes the sim car off
the 1.5 m path into a ditch within ~7 s (measured: 59 % of the time stuck in
a ditch, episodes ending 2-7 m from the start). So, given the heading error
(VIO yaw minus the yaw at the episode's start, along the course), each tick's
steering is ``clip(drawn - heading_gain * error, +-max_steering)``. With the
default gain 1.5 episodes last ~19 s and reach 15-35 m, the time on straw /
dirt / ditch is ~41 / 23 / 31 %, and the car still leaves the path often
(the path curves; the guard knows nothing of it). ``heading_gain = 0`` gives
pure uniform commands (BADGR-style).

Speed and steering change together. The commands go through the agent's
clamp and slew limiter like any other, and the log records what was
applied. Seeded: the same seed gives the same sequence.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .driver import Command, CommandLimits

__all__ = ["RandomCommandConfig", "RandomCommands"]


@dataclasses.dataclass(frozen=True, kw_only=True)
class RandomCommandConfig:
    min_speed: float = 0.3  # m/s, slowest moving command (forward or reverse)
    max_speed: float | None = None  # m/s; None = limits.max_speed
    max_steering: float | None = None  # rad; None = limits.max_steering
    reverse_probability: float = 0.0
    stop_probability: float = 0.05
    min_hold: float = 0.3  # s
    max_hold: float = 2.0  # s
    heading_gain: float = 1.5  # rad of steering per rad of heading error; 0 = no guard

    def __post_init__(self) -> None:
        if not 0 < self.min_hold <= self.max_hold:
            raise ValueError(f"need 0 < min_hold <= max_hold, got {self.min_hold}, {self.max_hold}")
        if not 0 <= self.reverse_probability + self.stop_probability <= 1:
            raise ValueError("reverse_probability + stop_probability must be within [0, 1]")
        if self.min_speed < 0:
            raise ValueError(f"min_speed must be >= 0, got {self.min_speed}")

    def resolved(self, limits: CommandLimits) -> dict[str, float]:
        """The ranges actually used with ``limits`` (for logs and the index)."""
        vmax = limits.max_speed if self.max_speed is None else min(self.max_speed, limits.max_speed)
        smax = limits.max_steering if self.max_steering is None else min(self.max_steering, limits.max_steering)
        return {
            "speed_min": min(self.min_speed, vmax),
            "speed_max": vmax,
            "reverse_min": limits.min_speed,
            "reverse_probability": self.reverse_probability if limits.min_speed < -self.min_speed else 0.0,
            "stop_probability": self.stop_probability,
            "steering_max": smax,
            "hold_min_s": self.min_hold,
            "hold_max_s": self.max_hold,
            "heading_gain": self.heading_gain,
        }


class RandomCommands:
    """Seeded random commands, one per tick, each held for a random duration."""

    def __init__(
        self,
        limits: CommandLimits,
        config: RandomCommandConfig = RandomCommandConfig(),
        *,
        seed: int | np.random.SeedSequence | None = 0,
        dt: float = 0.1,
    ):
        self.config = config
        self.ranges = config.resolved(limits)
        self.dt = dt
        self._rng = np.random.default_rng(seed)
        self._min_ticks = max(1, int(round(config.min_hold / dt)))
        self._max_ticks = max(self._min_ticks, int(round(config.max_hold / dt)))
        self.current = Command(speed=0.0, steering=0.0)
        self.remaining = 0  # ticks left for the current command
        self.drawn = 0

    def _draw(self) -> None:
        r = self.ranges
        u = self._rng.random()
        if u < r["stop_probability"]:
            speed = 0.0
        elif u < r["stop_probability"] + r["reverse_probability"]:
            speed = float(self._rng.uniform(r["reverse_min"], -r["speed_min"]))
        else:
            speed = float(self._rng.uniform(r["speed_min"], r["speed_max"]))
        steering = float(self._rng.uniform(-r["steering_max"], r["steering_max"]))
        self.current = Command(speed=speed, steering=steering)
        # integers in [min, max] inclusive: hold uniform in [min_hold, max_hold] at tick resolution
        self.remaining = int(self._rng.integers(self._min_ticks, self._max_ticks + 1))
        self.drawn += 1

    def next(self, heading_error: float | None = None) -> Command:
        """The command for the coming tick; ``heading_error`` (rad, current yaw
        minus the start yaw) engages the heading guard."""
        if self.remaining <= 0:
            self._draw()
        self.remaining -= 1
        gain = self.config.heading_gain
        if heading_error is None or gain == 0.0 or not math.isfinite(heading_error):
            return self.current
        err = math.remainder(heading_error, math.tau)  # wrapped to [-pi, pi]
        smax = self.ranges["steering_max"]
        steering = min(max(self.current.steering - gain * err, -smax), smax)
        return Command(speed=self.current.speed, steering=steering)
