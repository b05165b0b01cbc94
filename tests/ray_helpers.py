"""Task functions and drivers the Ray workers of tests/test_ray.py import (tests/ is on their PYTHONPATH)."""

from __future__ import annotations

import os
from pathlib import Path

from fake_driver import FakeDriver


def doubled(x: int, *, emit) -> int:
    emit(("saw", x))
    return 2 * x


def lost_once(marker: str, x: int, *, emit) -> int:
    """The first attempt's worker process dies (as if killed or its machine lost); the retry returns."""
    emit(("attempt", x))
    if not Path(marker).exists():
        Path(marker).write_text("died once")
        os._exit(3)
    return 2 * x


def always_raises(*, emit) -> None:
    raise ValueError("no such world")


class NoWorldSeven(FakeDriver):
    """A driver that cannot build world 7 (a task that fails on every attempt)."""

    def __init__(self, *, world_seed: int = 0, **kw):
        if world_seed == 7:
            raise RuntimeError("world 7 cannot be built")
        super().__init__(world_seed=world_seed, **kw)

    def reset(self, *, seed: int | None = None) -> None:
        if seed == 7:
            raise RuntimeError("world 7 cannot be built")
        super().reset(seed=seed)
