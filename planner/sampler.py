"""Candidate command sequences for the planner.

Random shooting draws K sequences of H (speed, steering) commands, each held
for a random number of steps, like the collection data the model learned
from. The MPPI-style update reuses the last plan: it samples around the
previous mean (shifted by the steps executed since), weighs samples by
exp(-(J - J_min) / temperature) and moves the mean to the weighted average.
"""

from __future__ import annotations

import dataclasses

import torch

__all__ = ["SamplerConfig", "RandomShooting", "MPPI"]


@dataclasses.dataclass(frozen=True, kw_only=True)
class SamplerConfig:
    num_samples: int = 1024
    horizon: int = 10
    min_speed: float = 0.3  # m/s: the planner drives forward, as in the paper
    max_speed: float = 2.0
    max_steering: float = 0.4  # rad
    max_hold_steps: int = 4  # a random command is held 1..max_hold_steps steps
    # MPPI
    noise_speed: float = 0.3
    noise_steering: float = 0.12
    temperature: float = 0.5

    def __post_init__(self) -> None:
        if self.num_samples < 1 or self.horizon < 1:
            raise ValueError("num_samples and horizon must be positive")
        if not self.min_speed <= self.max_speed:
            raise ValueError("min_speed must not exceed max_speed")

    @property
    def low(self) -> torch.Tensor:
        return torch.tensor([self.min_speed, -self.max_steering])

    @property
    def high(self) -> torch.Tensor:
        return torch.tensor([self.max_speed, self.max_steering])


class RandomShooting:
    """K independent piecewise-constant sequences, (K, H, 2)."""

    def __init__(self, config: SamplerConfig = SamplerConfig(), *, seed: int = 0):
        self.config = config
        self.generator = torch.Generator().manual_seed(seed)

    def sample(self) -> torch.Tensor:
        c = self.config
        k, h = c.num_samples, c.horizon
        values = torch.rand(k, h, 2, generator=self.generator) * (c.high - c.low) + c.low
        # Hold: a step draws a new value only where a new hold period starts.
        hold = torch.randint(1, c.max_hold_steps + 1, (k, h), generator=self.generator)
        starts = torch.zeros(k, h, dtype=torch.bool)
        starts[:, 0] = True
        position = torch.zeros(k, dtype=torch.long)
        while True:
            position = position + hold.gather(1, position.clamp_max(h - 1)[:, None])[:, 0]
            inside = position < h
            if not inside.any():
                break
            starts[inside, position[inside]] = True
        # index of the most recent start for each step
        idx = torch.where(starts, torch.arange(h).expand(k, h), torch.zeros(k, h, dtype=torch.long))
        idx = torch.cummax(idx, dim=1).values
        return values.gather(1, idx[..., None].expand(k, h, 2))

    def update(self, samples: torch.Tensor, costs: torch.Tensor) -> None:
        """Random shooting keeps no state."""


class MPPI:
    """Samples around the last plan's mean; the first draw is random shooting."""

    def __init__(self, config: SamplerConfig = SamplerConfig(), *, seed: int = 0):
        self.config = config
        self._shooting = RandomShooting(config, seed=seed)
        self.generator = self._shooting.generator
        self.mean: torch.Tensor | None = None  # (H, 2)

    def shift(self, steps: int) -> None:
        """Drop the ``steps`` already executed, repeating the last command."""
        if self.mean is None or steps <= 0:
            return
        steps = min(steps, self.config.horizon)
        self.mean = torch.cat([self.mean[steps:], self.mean[-1:].expand(steps, 2)])

    def sample(self) -> torch.Tensor:
        c = self.config
        if self.mean is None:
            return self._shooting.sample()
        noise = torch.randn(c.num_samples, c.horizon, 2, generator=self.generator)
        noise = noise * torch.tensor([c.noise_speed, c.noise_steering])
        samples = self.mean + noise
        # Keep some exploration: a quarter are fresh random sequences, and the
        # mean itself is always a candidate.
        fresh = c.num_samples // 4
        if fresh:
            samples[-fresh:] = self._shooting.sample()[:fresh]
        samples[0] = self.mean
        return torch.maximum(torch.minimum(samples, c.high), c.low)

    def update(self, samples: torch.Tensor, costs: torch.Tensor) -> None:
        weights = torch.softmax(-(costs - costs.min()) / self.config.temperature, dim=0)
        self.mean = (weights[:, None, None] * samples).sum(dim=0)

    def reset(self) -> None:
        self.mean = None
