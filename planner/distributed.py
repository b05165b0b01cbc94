"""Data-parallel training under torchrun: which process am I, which samples are mine.

``torchrun --nproc-per-node N --no-python cropnav train ...`` starts N
processes and tells each its rank through the environment (RANK, WORLD_SIZE,
LOCAL_RANK, MASTER_ADDR, MASTER_PORT). Training wraps the model in
DistributedDataParallel (gloo on CPU, nccl on GPU), which averages the
gradients of every step across processes. ``--batch-size`` stays the global
batch: every step draws the same global batch a one-process run draws (the
same seeded permutation) and each process takes its share of it, so N
processes follow one process's trajectory, up to BatchNorm (its batch
statistics are per process on CPU; on CUDA they are synchronised).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterator

import torch
import torch.distributed as dist

__all__ = ["Rank", "from_env", "start", "stop", "ShardedBatches", "all_sum", "any_true"]


@dataclasses.dataclass(frozen=True, kw_only=True)
class Rank:
    """This process's place among the training processes (one process: rank 0 of 1)."""

    rank: int = 0
    world: int = 1
    local: int = 0

    @property
    def main(self) -> bool:
        """Rank 0 writes the run folder (checkpoints, metrics, model.pt) and prints."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world > 1


def _env_int(name: str, default: int) -> int:
    raw = os.environ.get(name)
    if raw is None or raw == "":
        return default
    try:
        return int(raw)
    except ValueError:
        raise ValueError(f"{name}={raw!r} is not an integer (set by torchrun)") from None


def from_env() -> Rank:
    """The rank torchrun gave this process; rank 0 of 1 when not started by torchrun."""
    r = Rank(rank=_env_int("RANK", 0), world=_env_int("WORLD_SIZE", 1), local=_env_int("LOCAL_RANK", 0))
    if not 0 <= r.rank < r.world:
        raise ValueError(f"RANK={r.rank} is outside WORLD_SIZE={r.world}")
    return r


def start(rank: Rank, device: torch.device) -> torch.device:
    """Join the process group (a no-op for one process); returns this process's device."""
    if device.type == "cuda":
        device = torch.device("cuda", rank.local)
        torch.cuda.set_device(device)
    if rank.distributed and not dist.is_initialized():
        # env:// reads MASTER_ADDR/PORT from torchrun; keep gloo on loopback unless told otherwise
        if os.environ.get("MASTER_ADDR", "127.0.0.1") in ("127.0.0.1", "localhost"):
            os.environ.setdefault("GLOO_SOCKET_IFNAME", "lo")
        dist.init_process_group(
            backend="nccl" if device.type == "cuda" else "gloo", rank=rank.rank, world_size=rank.world
        )
    return device


def stop() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


class ShardedBatches:
    """The global batches of a seeded shuffle, each cut into ``world`` equal shares; yields this rank's.

    One seeded permutation per epoch (``torch.randperm(n, generator)``) cut
    into global batches: one process and N processes draw the same global
    batches, N processes each a 1/N share. ``batch_size`` is the global batch
    and must split evenly.
    """

    def __init__(self, n: int, *, batch_size: int, generator: torch.Generator, drop_last: bool, rank: Rank):
        if batch_size % rank.world:
            raise ValueError(f"--batch-size {batch_size} does not split into {rank.world} processes")
        if n < rank.world:
            raise ValueError(f"{n} training samples cannot feed {rank.world} processes")
        self.n, self.batch_size, self.generator, self.drop_last, self.rank = n, batch_size, generator, drop_last, rank

    def __len__(self) -> int:
        full, rest = divmod(self.n, self.batch_size)
        return full + (1 if rest >= self.rank.world and not self.drop_last else 0)

    def __iter__(self) -> Iterator[list[int]]:
        order = torch.randperm(self.n, generator=self.generator).tolist()
        w, r = self.rank.world, self.rank.rank
        for i in range(len(self)):
            batch = order[i * self.batch_size : (i + 1) * self.batch_size]
            share = len(batch) // w  # equal shares: every process takes the same number of steps
            yield batch[r * share : (r + 1) * share]


def all_sum(values: dict[str, float], device: torch.device) -> dict[str, float]:
    """Sum per-process figures (loss sums, sample counts) over all processes."""
    if not dist.is_initialized():
        return dict(values)
    keys = sorted(values)
    t = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64, device=device)
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return dict(zip(keys, t.tolist()))


def any_true(flag: bool, device: torch.device) -> bool:
    """True on every process when it is true on one (a stop decision all must take together)."""
    if not dist.is_initialized():
        return flag
    t = torch.tensor([1.0 if flag else 0.0], device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item() > 0)
