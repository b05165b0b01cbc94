"""Candidate command sequences for the planner (paper Sec. III-D, Algorithm 2 line 3).

A sample is H (speed, steering) commands, one per model step of ``dt``
seconds (0.3 s, H = 10: 3 s), shaped (K, H, 2), in SI units.

:class:`RandomShooting` draws K independent piecewise-constant sequences:
each value is held for a random number of steps (``min_hold_steps`` ..
``max_hold_steps``), like the random commands of the collection data the
model learned from, and a fraction (``constant_fraction``) hold one command
for the whole horizon (constant-curvature arcs, the simplest way to follow a
path).

:class:`MPPI` reuses the last plan: it keeps a mean sequence, shifts it in
time by what was executed since the last plan (:meth:`MPPI.shift`, any
number of seconds, not only whole steps), samples around it with
piecewise-constant Gaussian noise, keeps a fraction of fresh random-shooting
samples so that it can change its mind, always includes the mean itself and
the last chosen sequence (both shifted), and after the costs are known moves
the mean to the exp(-(J - J_min) / temperature)-weighted average of the
samples (:meth:`MPPI.update`).

Both draw from their own seeded ``torch.Generator``: the same seed gives the
same samples.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch

__all__ = ["SamplerConfig", "RandomShooting", "MPPI", "make_sampler", "hold_pattern", "time_shift"]


@dataclasses.dataclass(frozen=True, kw_only=True)
class SamplerConfig:
    num_samples: int = 1024  # K
    horizon: int = 10  # H
    dt: float = 0.3  # s per step (the model's step)
    min_speed: float = 0.5  # m/s: the planner drives forward, as in the paper
    max_speed: float = 2.0
    max_steering: float = 0.4  # rad, symmetric
    min_hold_steps: int = 1  # a random value is held min..max steps
    max_hold_steps: int = 4
    constant_fraction: float = 0.25  # random shooting: this share holds one command for all H steps
    # MPPI
    noise_speed: float = 0.3  # m/s, std of the noise around the mean
    noise_steering: float = 0.1  # rad
    noise_hold_steps: int = 2  # noise is piecewise constant over this many steps (smooth commands)
    temperature: float = 0.5  # cost units
    fresh_fraction: float = 0.25  # share of each MPPI batch drawn fresh by random shooting

    def __post_init__(self) -> None:
        if self.num_samples < 1 or self.horizon < 1:
            raise ValueError("num_samples and horizon must be positive")
        if not self.min_speed <= self.max_speed:
            raise ValueError("min_speed must not exceed max_speed")
        if self.max_steering < 0:
            raise ValueError("max_steering must not be negative")
        if not 1 <= self.min_hold_steps <= self.max_hold_steps:
            raise ValueError("need 1 <= min_hold_steps <= max_hold_steps")
        if self.dt <= 0 or self.temperature <= 0:
            raise ValueError("dt and temperature must be positive")
        if not (0.0 <= self.constant_fraction <= 1.0 and 0.0 <= self.fresh_fraction <= 1.0):
            raise ValueError("fractions must lie in [0, 1]")

    @property
    def low(self) -> torch.Tensor:
        return torch.tensor([self.min_speed, -self.max_steering])

    @property
    def high(self) -> torch.Tensor:
        return torch.tensor([self.max_speed, self.max_steering])

    def within(
        self, *, max_speed: float | None = None, min_speed: float | None = None, max_steering: float | None = None
    ) -> SamplerConfig:
        """This config narrowed to actuator limits (never widened)."""
        kw: dict[str, Any] = {}
        if max_speed is not None:
            kw["max_speed"] = min(self.max_speed, float(max_speed))
        if min_speed is not None:
            kw["min_speed"] = max(self.min_speed, float(min_speed))
        if max_steering is not None:
            kw["max_steering"] = min(self.max_steering, abs(float(max_steering)))
        cfg = dataclasses.replace(self, **kw)
        if cfg.min_speed > cfg.max_speed:
            cfg = dataclasses.replace(cfg, min_speed=cfg.max_speed)
        return cfg


def hold_pattern(k: int, h: int, lo: int, hi: int, generator: torch.Generator) -> torch.Tensor:
    """(k, h) long: for each step, the index of the segment it belongs to, where
    segments are random hold periods of lo..hi steps. Index <= step, and it
    rises by at most one per step."""
    hold = torch.randint(lo, hi + 1, (k, h), generator=generator)
    ends = torch.cumsum(hold, dim=1)  # segment j covers steps [ends[j-1], ends[j])
    steps = torch.arange(h).expand(k, h).contiguous()
    return torch.searchsorted(ends, steps, right=True)


def _scale(u: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    return u * (high - low) + low


def time_shift(sequence: torch.Tensor, seconds: float, dt: float) -> torch.Tensor:
    """A (H, D) piecewise-constant sequence (step i covers [i dt, (i+1) dt))
    advanced by ``seconds``: new step i is the time average of the old one over
    [seconds + i dt, seconds + (i+1) dt); past the end the last value holds."""
    h = sequence.shape[0]
    if seconds <= 0:
        return sequence.clone()
    a = seconds + torch.arange(h, dtype=torch.float64) * dt  # new step starts
    b = a + dt
    lo = torch.arange(h, dtype=torch.float64) * dt  # old step starts
    hi = lo + dt
    hi[-1] = float("inf")  # the last old value holds forever
    overlap = (torch.minimum(b[:, None], hi[None]) - torch.maximum(a[:, None], lo[None])).clamp_min(0.0)
    w = (overlap / dt).to(sequence.dtype)  # (H_new, H_old), rows sum to 1
    return w @ sequence


class RandomShooting:
    """K independent piecewise-constant sequences, (K, H, 2)."""

    def __init__(self, config: SamplerConfig = SamplerConfig(), *, seed: int = 0):
        self.config = config
        self.generator = torch.Generator().manual_seed(int(seed))

    def sample(self, n: int | None = None) -> torch.Tensor:
        c = self.config
        k, h = (c.num_samples if n is None else int(n)), c.horizon
        values = _scale(torch.rand(k, h, 2, generator=self.generator), c.low, c.high)
        seg = hold_pattern(k, h, c.min_hold_steps, c.max_hold_steps, self.generator)
        n_const = int(round(k * c.constant_fraction))
        if n_const:
            seg[k - n_const :] = 0  # the first value for the whole horizon
        return values.gather(1, seg[..., None].expand(k, h, 2)).contiguous()

    def shift(self, seconds: float) -> None:
        """Random shooting keeps no state."""

    def update(self, samples: torch.Tensor, costs: torch.Tensor, chosen: int | None = None) -> None:
        """Random shooting keeps no state."""

    def reset(self) -> None:
        """Random shooting keeps no state."""


class MPPI:
    """Samples around the last plan's (shifted) mean; the first draw is random shooting."""

    def __init__(self, config: SamplerConfig = SamplerConfig(), *, seed: int = 0):
        self.config = config
        self._shooting = RandomShooting(config, seed=seed)
        self.generator = self._shooting.generator
        self.mean: torch.Tensor | None = None  # (H, 2)
        self.best: torch.Tensor | None = None  # (H, 2) the last chosen sequence

    def shift(self, seconds: float) -> None:
        """Drop what was executed in the ``seconds`` since the last plan (the last command repeats)."""
        if seconds <= 0:
            return
        dt = self.config.dt
        if self.mean is not None:
            self.mean = time_shift(self.mean, seconds, dt)
        if self.best is not None:
            self.best = time_shift(self.best, seconds, dt)

    def sample(self, n: int | None = None) -> torch.Tensor:
        """K = ``n`` (default ``num_samples``) sequences, (K, H, 2)."""
        c = self.config
        if self.mean is None:
            return self._shooting.sample(n)
        k, h = (c.num_samples if n is None else int(n)), c.horizon
        noise = torch.randn(k, h, 2, generator=self.generator) * torch.tensor([c.noise_speed, c.noise_steering])
        seg = hold_pattern(k, h, 1, max(1, c.noise_hold_steps), self.generator)
        noise = noise.gather(1, seg[..., None].expand(k, h, 2))
        samples = self.mean + noise
        fresh = min(int(round(k * c.fresh_fraction)), max(k - 2, 0))
        if fresh:
            samples[k - fresh :] = self._shooting.sample(fresh)
        samples[0] = self.mean
        if self.best is not None and k > 1:
            samples[1] = self.best
        return torch.maximum(torch.minimum(samples, c.high), c.low)

    def update(self, samples: torch.Tensor, costs: torch.Tensor, chosen: int | None = None) -> None:
        """Move the mean to the cost-weighted average of ``samples`` (K, H, 2) with total ``costs`` (K,)."""
        costs = costs.to(samples.dtype)
        finite = torch.isfinite(costs)
        if not finite.any():
            return
        costs = torch.where(finite, costs, torch.full_like(costs, float("inf")))
        weights = torch.softmax(-(costs - costs.min()) / self.config.temperature, dim=0)
        self.mean = (weights[:, None, None] * samples).sum(dim=0)
        if chosen is not None:
            self.best = samples[int(chosen)].clone()

    def reset(self) -> None:
        self.mean = None
        self.best = None


def make_sampler(kind: str, config: SamplerConfig = SamplerConfig(), *, seed: int = 0) -> RandomShooting | MPPI:
    """``"mppi"`` or ``"random"`` (random shooting)."""
    kind = kind.lower().replace("-", "_")
    if kind == "mppi":
        return MPPI(config, seed=seed)
    if kind in ("random", "random_shooting", "shooting"):
        return RandomShooting(config, seed=seed)
    raise ValueError(f"unknown sampler {kind!r}: choose mppi or random")
