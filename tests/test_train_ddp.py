"""Data-parallel training (torchrun + DistributedDataParallel, gloo on loopback):
each process takes its share of the one-process run's global batches, and two
processes follow one process's first steps."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys

import pytest
import torch
from fake_agent import free_port
from planner_synthetic import write_synthetic_dataset

from cropnav.planner.distributed import Rank, ShardedBatches
from cropnav.planner.models import load_model

TINY = [
    "image_width=64",
    "image_height=36",
    "hidden=32",
    "image_embed=32",
    "state_embed=16",
    "action_embed=8",
    "crop_channels=8",
    "crop_embed=16",
]


@pytest.mark.parametrize("n, batch, drop_last", [(37, 8, True), (37, 8, False), (16, 4, True)])
def test_one_process_draws_every_sample_once_per_epoch_by_seed(n, batch, drop_last):
    def draw(seed):
        return list(
            ShardedBatches(
                n, batch_size=batch, generator=torch.Generator().manual_seed(seed), drop_last=drop_last, rank=Rank()
            )
        )

    mine = draw(5)
    assert mine == draw(5) and mine != draw(6)
    flat = [i for b in mine for i in b]
    assert len(set(flat)) == len(flat)
    assert len(flat) == (n // batch * batch if drop_last else n)
    assert all(len(b) == batch for b in mine[: n // batch])


def test_two_processes_split_every_global_batch_in_equal_shares():
    whole = list(
        ShardedBatches(38, batch_size=8, generator=torch.Generator().manual_seed(1), drop_last=False, rank=Rank())
    )
    shares = [
        list(
            ShardedBatches(
                38,
                batch_size=8,
                generator=torch.Generator().manual_seed(1),
                drop_last=False,
                rank=Rank(rank=r, world=2),
            )
        )
        for r in range(2)
    ]
    assert len(shares[0]) == len(shares[1]) == len(whole)  # the same number of steps, or DDP would hang
    for step, batch in enumerate(whole):
        a, b = shares[0][step], shares[1][step]
        assert len(a) == len(b) and not set(a) & set(b)
        assert a + b == batch[: len(a) + len(b)]  # 38 % 8 = 6: the last global batch, 3 and 3
    with pytest.raises(ValueError, match="--batch-size 7"):
        ShardedBatches(38, batch_size=7, generator=torch.Generator(), drop_last=False, rank=Rank(rank=0, world=2))


def _train(tmp_path, data, name, processes: int, epochs: int = 1) -> dict:
    out = tmp_path / name
    args = [
        "--model",
        "crop_lstm",
        "--data",
        str(data),
        "--out",
        str(out),
        "--epochs",
        str(epochs),
        "--max-steps",
        "3",
        "--batch-size",
        "8",
        "--threads",
        "1",
        "--no-progress",
        "--eval-max-samples",
        "8",
        "--set",
        *TINY,
    ]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    if processes == 1:
        cmd = [sys.executable, "-m", "cropnav.planner.train", *args]
    else:
        cmd = [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--nnodes",
            "1",
            "--nproc-per-node",
            str(processes),
            "--master-addr",
            "127.0.0.1",
            "--master-port",
            str(free_port()),
            "-m",
            "cropnav.planner.train",
            *args,
        ]
        env["GLOO_SOCKET_IFNAME"] = "lo"
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads((out / "eval.json").read_text())
    if epochs == 0:
        return {"state": load_model(out / "model.pt").state_dict(), "eval": report}
    ck = torch.load(out / "checkpoints" / "epoch_001.pt", map_location="cpu", weights_only=False)
    with (out / "metrics.csv").open() as f:
        row = next(csv.DictReader(f))
    return {"state": ck["model"]["state_dict"], "row": row, "stderr": done.stderr, "out": out, "eval": report}


@pytest.mark.slow
def test_two_processes_follow_one_process_first_steps(tmp_path):
    data = write_synthetic_dataset(tmp_path / "ds", episodes=2, duration=10.0)
    init = _train(tmp_path, data, "init", 1, epochs=0)  # the seed's untrained weights
    one = _train(tmp_path, data, "one", 1)
    two = _train(tmp_path, data, "two", 2)
    assert "2 processes (DistributedDataParallel)" in two["stderr"]
    assert int(two["row"]["samples"]) == int(one["row"]["samples"]) == 24  # 3 global batches of 8, over both
    # Eq. 1 on the first three global batches, averaged over both shares: the one-process figure
    # (BatchNorm's statistics are per process on CPU, hence a tolerance and not equality)
    l1, l2 = float(one["row"]["train_loss"]), float(two["row"]["train_loss"])
    assert abs(l2 - l1) < 1e-3 * l1, (l1, l2)
    # and the three steps improved the model alike: the training split's loss moved from the
    # untrained v0 to v1 with one process, to within 5 % of that move with two
    v0, v1, v2 = (r["eval"]["train"]["loss"] for r in (init, one, two))
    assert v1 < v0 and abs(v2 - v1) < 0.05 * (v0 - v1), (v0, v1, v2)
    assert sorted(p.name for p in (two["out"] / "checkpoints").iterdir()) == ["epoch_001.pt"]  # rank 0 alone wrote
