"""Training (paper Algorithm 1 + Eq. 1) and the offline loss table (Table 1).

``cropnav train --model crop_lstm --data DIR --out RUN`` writes into RUN::

    metrics.csv      one row per epoch: train/val loss and per-event MSEs (SI)
    loss.png         loss curves
    checkpoints/     epoch_NNN.pt (the newest ``keep`` are kept) - resumable
    last.pt          the newest checkpoint (``--resume`` picks it up)
    model.pt         best-on-validation weights, a planner.models model file
    eval.json        Table 1 row: train/val/test MSE of position, orientation, bumpiness
    train_config.json

The loss is Eq. 1, sum_k alpha_k * MSE_k over the per-step events k =
position change, orientation change, bumpiness. With ``normalise_loss`` (the
default) each MSE_k is divided by the label variance of event k (from the
data set statistics stored in the model), so alpha = (1, 1, 1) weighs the
three events equally whatever their units; the logged MSEs are always raw SI.

To fit a compute budget: ``--time-budget MINUTES`` stops once training and
validation have taken that long (the epoch under way is cut short, validated,
checkpointed and counted in metrics.csv's ``steps``/``samples``);
``--max-train-samples`` / ``--max-val-samples`` train / validate on a seeded
random subset of the split; ``--eval-max-samples`` caps each split of
eval.json. The train/val split and the validation subsets are drawn by
``--split-seed`` (0 whatever ``--seed`` is, so every seed of a study is
validated on the same samples); split.json records both seeds, the
fraction and what was used.

``--augment [KEY=VALUE ...]`` jitters the colour of every training sample
(planner.data.PhotometricAugment: brightness, contrast, colour, soft shadow
bands, blur; depth untouched; seeded by --seed, the epoch and the sample),
never the validation or test samples; off by default (docs/LEARNING.md).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import random
import shutil
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import cast

import numpy as np
import torch
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader
from tqdm import tqdm

from . import distributed
from .data import PhotometricAugment
from .distributed import Rank
from .models import MODELS, DynamicsModel, build_model, model_from_dict, model_to_dict, save_model

__all__ = ["TrainConfig", "resolve_device", "eq1_loss", "evaluate", "train", "main"]

EVENTS = ("pos", "ori", "bump")
CHECKPOINT_FORMAT = "cropnav-checkpoint"


@dataclasses.dataclass(kw_only=True)
class TrainConfig:
    epochs: int = 20
    batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 1e-4
    alpha: tuple[float, float, float] = (1.0, 1.0, 1.0)  # Eq. 1 weights: position, orientation, bumpiness
    normalise_loss: bool = True
    grad_clip: float = 1.0  # max grad norm; 0 = off
    seed: int = 0
    device: str = "auto"  # "auto" = CUDA when available, else CPU
    num_workers: int = 0
    max_steps_per_epoch: int | None = None  # cap, for smoke runs
    time_budget_s: float | None = None  # stop (after validating) once training steps took this long; None = no limit
    keep_checkpoints: int = 3
    progress: bool = True
    # planner.data.PhotometricAugment fields for the training samples (its seed
    # is this config's); None: off. The training set must be a ShardDataset.
    augment: dict | None = None

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["alpha"] = list(self.alpha)
        return d

    def augmentation(self) -> PhotometricAugment | None:
        if self.augment is None:
            return None
        return PhotometricAugment.from_dict({**self.augment, "seed": self.seed})


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def eq1_loss(
    pred, batch: Mapping[str, torch.Tensor], *, model: DynamicsModel, alpha: Sequence[float], normalise: bool = True
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Eq. 1 for one batch. Returns the loss and the raw (SI) per-event MSEs (detached)."""
    mse = {
        "pos": ((pred.dp - batch["dp"]) ** 2).mean(),
        "ori": ((pred.dr - batch["dr"]) ** 2).mean(),
        "bump": ((pred.bump - batch["bump"]) ** 2).mean(),
    }
    scale: dict[str, torch.Tensor | float]
    if normalise:
        scale = {
            "pos": (model.dp_std**2).mean(),
            "ori": (model.dr_std**2).mean(),
            "bump": model.bump_std[0] ** 2,
        }
    else:
        scale = {k: 1.0 for k in EVENTS}
    loss = sum(a * mse[k] / scale[k] for a, k in zip(alpha, EVENTS))
    return loss, {k: v.detach() for k, v in mse.items()}


def _to(batch: Mapping[str, torch.Tensor], device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


@torch.no_grad()
def evaluate(
    model: DynamicsModel,
    dataset,
    *,
    batch_size: int = 64,
    device: str | torch.device = "cpu",
    alpha: Sequence[float] = (1.0, 1.0, 1.0),
    normalise: bool = True,
    num_workers: int = 0,
) -> dict[str, float]:
    """Mean loss and per-event MSEs (SI) over a dataset: one row of the paper's Table 1.

    ``traj`` is the MSE of the integrated positions P_h (m^2), which the
    per-step ``pos`` MSE does not show directly.
    """
    device = torch.device(device)
    was_training = model.training
    model.eval()
    sums = {k: 0.0 for k in ("loss", *EVENTS, "traj")}
    n = 0
    for batch in DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=num_workers):
        b = _to(batch, device)
        pred = model(b["image"], b["state"], b["actions"])
        loss, mse = eq1_loss(pred, b, model=model, alpha=alpha, normalise=normalise)
        k = b["state"].shape[0]
        sums["loss"] += float(loss) * k
        for e in EVENTS:
            sums[e] += float(mse[e]) * k
        if "positions" in b:
            sums["traj"] += float(((pred.positions - b["positions"]) ** 2).mean()) * k
        n += k
    model.train(was_training)
    return {k: (v / n if n else math.nan) for k, v in sums.items()}


def _rng_state() -> dict:
    st = {
        "torch": torch.get_rng_state(),
        "python": random.getstate(),
    }
    _, keys, pos, has_gauss, cached = cast(tuple[str, np.ndarray, int, int, float], np.random.get_state())
    st["numpy"] = {
        "keys": torch.from_numpy(keys.astype(np.int64)),
        "pos": int(pos),
        "has_gauss": int(has_gauss),
        "cached": float(cached),
    }
    if torch.cuda.is_available():
        st["cuda"] = torch.cuda.get_rng_state_all()
    return st


def _set_rng_state(st: Mapping) -> None:
    torch.set_rng_state(st["torch"])
    random.setstate(_tuplify(st["python"]))
    n = st["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    if "cuda" in st and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(st["cuda"])


def _tuplify(x):
    return tuple(_tuplify(v) for v in x) if isinstance(x, (list, tuple)) else x


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def save_checkpoint(
    path: Path, *, model, optimizer, epoch: int, history: list, config: TrainConfig, best_val: float
) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(
        {
            "format": CHECKPOINT_FORMAT,
            "model": model_to_dict(model),
            "optimizer": optimizer.state_dict(),
            "epoch": int(epoch),  # epochs completed
            "rng": _rng_state(),
            "history": history,
            "train_config": config.to_dict(),
            "best_val": float(best_val),
        },
        tmp,
    )
    tmp.replace(path)


def load_checkpoint(path: str | Path) -> dict:
    ck = torch.load(path, map_location="cpu", weights_only=True)
    if ck.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a cropnav training checkpoint")
    return ck


def _write_csv(path: Path, history: list[dict]) -> None:
    if not history:
        return
    keys = list(history[0])
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(history)


def _plot(path: Path, history: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h["epoch"] for h in history]
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.5))
    for ax, key, title in zip(
        axes,
        ("loss", "pos", "ori", "bump"),
        ("Eq. 1 loss", "position MSE (m²)", "orientation MSE (rad²)", "bumpiness MSE"),
    ):
        for split, style in (("train", "-o"), ("val", "-s")):
            ax.plot(ep, [h[f"{split}_{key}"] for h in history], style, label=split, markersize=3)
        ax.set_title(title)
        ax.set_xlabel("epoch")
        if all(h[f"train_{key}"] > 0 and h[f"val_{key}"] > 0 for h in history):
            ax.set_yscale("log")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def train(
    *,
    model: DynamicsModel,
    train_set,
    val_set,
    out_dir: str | Path,
    config: TrainConfig,
    resume: str | Path | None = None,
    rank: Rank | None = None,
) -> list[dict]:
    """Train ``model`` and write the run folder (see the module docstring). Returns the history.

    With ``resume`` (a checkpoint path) the model weights, optimiser, RNG and
    history are restored and training continues after the saved epoch; the
    per-epoch shuffling is seeded by (seed, epoch), so a resumed run follows
    the same batches as an uninterrupted one.

    Under torchrun (``rank``, default from the environment: see
    planner.distributed) every process steps its share of each global batch
    through DistributedDataParallel and rank 0 alone writes the run folder.
    """
    rank = rank or distributed.from_env()
    out = Path(out_dir)
    augment = config.augmentation()
    if augment is not None:
        if not hasattr(train_set, "with_augment"):
            raise TypeError(f"TrainConfig.augment needs a planner.data.ShardDataset, got {type(train_set).__name__}")
        train_set = train_set.with_augment(augment)
    if rank.main:
        (out / "checkpoints").mkdir(parents=True, exist_ok=True)
    device = distributed.start(rank, resolve_device(config.device))
    model.to(device)
    net: torch.nn.Module = model
    if rank.distributed:
        if device.type == "cuda":  # one set of batch statistics across GPUs (gloo on CPU has no SyncBatchNorm)
            model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
        net = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    start_epoch, history, best_val = 0, [], math.inf
    if resume is not None:
        ck = load_checkpoint(resume)
        model.load_state_dict(ck["model"]["state_dict"])
        optimizer.load_state_dict(ck["optimizer"])
        start_epoch, history, best_val = int(ck["epoch"]), list(ck["history"]), float(ck["best_val"])
        _set_rng_state(ck["rng"])
    if rank.main:
        (out / "train_config.json").write_text(json.dumps({"model": model.name, **config.to_dict()}, indent=1))

    # Wall-clock budget: seconds of training (steps + validation) in this call and,
    # when resuming, the ones the history already spent.
    spent = sum(float(h.get("epoch_seconds", 0.0)) for h in history)
    t_start = time.perf_counter()

    def out_of_time() -> bool:  # every process takes the decision together, or one would wait forever
        if config.time_budget_s is None:
            return False
        return distributed.any_true(spent + time.perf_counter() - t_start >= config.time_budget_s, device)

    for epoch in range(start_epoch, config.epochs):
        if out_of_time():
            if rank.main:
                print(
                    f"time budget of {config.time_budget_s:.0f} s spent: stopping before epoch {epoch + 1}",
                    file=sys.stderr,
                )
            break
        model.train()
        if augment is not None:
            train_set.set_epoch(epoch)  # new draws every epoch; a resumed run draws the same
        gen = torch.Generator().manual_seed(config.seed * 100_003 + epoch)
        drop_last = len(train_set) > config.batch_size  # BatchNorm needs > 1 sample
        # the seeded global batches, each process its share (one process: all of it)
        shares = distributed.ShardedBatches(
            len(train_set), batch_size=config.batch_size, generator=gen, drop_last=drop_last, rank=rank
        )
        loader = DataLoader(
            train_set, batch_sampler=shares, num_workers=config.num_workers, pin_memory=device.type == "cuda"
        )
        sums = {k: 0.0 for k in ("loss", *EVENTS)}
        n, t0 = 0, time.perf_counter()
        steps = len(loader) if config.max_steps_per_epoch is None else min(len(loader), config.max_steps_per_epoch)
        bar = tqdm(
            loader,
            total=steps,
            desc=f"epoch {epoch + 1}/{config.epochs}",
            disable=not (config.progress and rank.main),
            leave=False,
        )
        partial, done = False, 0
        for step, batch in enumerate(bar):
            if step >= steps:
                break
            if out_of_time():
                partial = True
                break
            b = _to(batch, device)  # sample (s_t, a_{t:t+H}, e_{t:t+H}) from D
            pred = net(b["image"], b["state"], b["actions"])  # Algorithm 1: crop, infer, integrate for h = 1..H
            loss, mse = eq1_loss(pred, b, model=model, alpha=config.alpha, normalise=config.normalise_loss)  # Eq. 1
            optimizer.zero_grad(set_to_none=True)
            loss.backward()  # update theta
            if config.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
            optimizer.step()
            k = b["state"].shape[0]
            sums["loss"] += float(loss.detach()) * k
            for e in EVENTS:
                sums[e] += float(mse[e]) * k
            n += k
            done += 1
            bar.set_postfix(loss=f"{sums['loss'] / n:.4g}")
        bar.close()
        train_time = time.perf_counter() - t0
        if rank.distributed:  # the epoch's figures over every process's share
            tot = distributed.all_sum({**sums, "n": n}, device)
            n, sums = int(tot.pop("n")), tot
        if not rank.main:
            if partial:
                break
            continue
        val = (
            evaluate(
                model,
                val_set,
                batch_size=config.batch_size,
                device=device,
                alpha=config.alpha,
                normalise=config.normalise_loss,
                num_workers=config.num_workers,
            )
            if len(val_set)
            else {}
        )
        row: dict[str, float] = {"epoch": epoch + 1}
        row.update({f"train_{k}": v / max(n, 1) for k, v in sums.items()})
        row.update({f"val_{k}": val.get(k, math.nan) for k in ("loss", *EVENTS, "traj")})
        row.update(
            {
                "lr": optimizer.param_groups[0]["lr"],
                "epoch_seconds": time.perf_counter() - t0,
                "step_seconds": train_time / max(done, 1),
                "steps": done,
                "samples": n,
            }
        )
        history.append(row)
        val_loss = row["val_loss"] if not math.isnan(row["val_loss"]) else row["train_loss"]
        if val_loss < best_val:
            best_val = val_loss
            save_model(out / "model.pt", model, metadata={"epoch": epoch + 1, "val_loss": val_loss})
        ck_path = out / "checkpoints" / f"epoch_{epoch + 1:03d}.pt"
        save_checkpoint(
            ck_path,
            model=model,
            optimizer=optimizer,
            epoch=epoch + 1,
            history=history,
            config=config,
            best_val=best_val,
        )
        last = out / "last.pt"
        last.unlink(missing_ok=True)
        try:  # a hard link costs no space and survives pruning of the epoch file
            last.hardlink_to(ck_path)
        except OSError:
            shutil.copyfile(ck_path, last)
        if config.keep_checkpoints > 0:
            for p in sorted((out / "checkpoints").glob("epoch_*.pt"))[: -config.keep_checkpoints]:
                p.unlink()
        _write_csv(out / "metrics.csv", history)
        _plot(out / "loss.png", history)
        print(
            f"epoch {epoch + 1}: train {row['train_loss']:.4g} val {row['val_loss']:.4g} "
            f"({row['epoch_seconds']:.1f} s, {row['step_seconds'] * 1000:.0f} ms/step)",
            file=sys.stderr,
        )
        if partial:
            print(
                f"time budget of {config.time_budget_s:.0f} s spent during epoch {epoch + 1} "
                f"({done} of {steps} steps): stopping",
                file=sys.stderr,
            )
            break
    if rank.distributed:
        torch.distributed.barrier()  # the run folder is complete before any process returns
    return history


def subsample(indices: np.ndarray, cap: int | None, *, seed: int = 0) -> np.ndarray:
    """At most ``cap`` of ``indices``, drawn at random (seeded) and kept in order; all of them if cap is None."""
    indices = np.asarray(indices)
    if cap is None or cap >= len(indices):
        return indices
    rng = np.random.default_rng(10_007 + seed)
    return np.sort(rng.choice(indices, size=max(int(cap), 0), replace=False))


def build_parser() -> argparse.ArgumentParser:
    from .cli_args import ArgumentParser, float_range, nonnegative_float, nonnegative_int, positive_float, positive_int

    p = ArgumentParser(prog="cropnav train", description="Train a dynamics model (paper Algorithm 1, Eq. 1).")
    p.add_argument("--model", choices=sorted(MODELS), default="crop_lstm")
    p.add_argument("--data", required=True, help="data set folder (planner.data format)")
    p.add_argument("--out", required=True, help="run folder for checkpoints, metrics and model.pt")
    p.add_argument(
        "--epochs", type=nonnegative_int, default=20, help="epochs (0: save and evaluate the untrained model)"
    )
    p.add_argument("--batch-size", type=positive_int, default=32)
    p.add_argument("--lr", type=positive_float, default=1e-3)
    p.add_argument("--weight-decay", type=nonnegative_float, default=1e-4)
    p.add_argument(
        "--alpha",
        type=nonnegative_float,
        nargs=3,
        default=[1.0, 1.0, 1.0],
        metavar=("POS", "ORI", "BUMP"),
        help="Eq. 1 weights",
    )
    p.add_argument("--raw-loss", action="store_true", help="Eq. 1 on SI units instead of variance-normalised")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--split-seed",
        type=int,
        default=0,
        help="seed of the train/val split and of the validation subsets (default 0 whatever --seed is, "
        "so every seed of a study is validated on the same samples)",
    )
    p.add_argument("--device", default="auto", help="auto (CUDA if available), cpu, cuda, cuda:1, ...")
    p.add_argument(
        "--resume", nargs="?", const="auto", default=None, help="continue from a checkpoint (default: OUT/last.pt)"
    )
    p.add_argument(
        "--test-episodes",
        type=nonnegative_int,
        nargs="*",
        default=None,
        help="episode ids held out as test (default: the data set's metadata.split.test_episodes, "
        "else the last episode when there are several)",
    )
    p.add_argument("--val-fraction", type=float_range(0.0, 1.0, high_open=True), default=0.2)
    p.add_argument("--workers", type=nonnegative_int, default=0, help="data loader processes")
    p.add_argument("--threads", type=nonnegative_int, default=None, help="torch CPU threads (default: torch's)")
    p.add_argument("--max-steps", type=positive_int, default=None, help="cap on steps per epoch (smoke runs)")
    p.add_argument(
        "--max-train-samples",
        type=positive_int,
        default=None,
        help="train on a random (seeded) subset of this many training samples",
    )
    p.add_argument(
        "--max-val-samples",
        type=positive_int,
        default=None,
        help="validate each epoch on a random (seeded) subset of this many validation samples",
    )
    p.add_argument(
        "--eval-max-samples",
        type=positive_int,
        default=None,
        help="eval.json: at most this many samples per split (random, seeded); default all",
    )
    p.add_argument(
        "--time-budget",
        type=positive_float,
        default=None,
        metavar="MINUTES",
        help="stop after this much training time (the epoch under way is cut short, validated and saved)",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="model config fields, e.g. --set crop_channels=32 hidden=128",
    )
    p.add_argument(
        "--augment",
        nargs="*",
        default=None,
        metavar="KEY=VALUE",
        help="jitter the training samples' colour (planner.data.PhotometricAugment; depth untouched, seeded by "
        "--seed), e.g. --augment or --augment brightness=0.3 blur_p=0",
    )
    p.add_argument("--no-progress", action="store_true")
    return p


def _check_args(args: argparse.Namespace) -> str | None:
    """What is wrong with the arguments that argparse cannot see (None: nothing)."""
    data = Path(args.data)
    if not data.is_dir():
        return f"--data {args.data}: no such folder"
    if not (data / "index.json").exists():
        return f"--data {args.data}: not a data set (no index.json; `cropnav dataset build` writes one)"
    try:
        resolve_device(args.device)
    except (RuntimeError, ValueError) as exc:
        return f"--device {args.device!r}: {exc}"
    return None


def main(argv: Sequence[str] | None = None) -> int:
    from .cli_args import key_values, usage_error
    from .data import ShardDataset, split_indices

    args = build_parser().parse_args(argv)
    problem = _check_args(args)
    if problem:
        return usage_error("cropnav train", problem)
    words: dict[str, dict] = {}
    for option, items in (("--set", args.overrides), ("--augment", args.augment)):
        try:
            words[option] = key_values(items or [])
        except ValueError as exc:
            return usage_error("cropnav train", f"{option}: {exc}")
    if args.threads:
        torch.set_num_threads(args.threads)
    out = Path(args.out)
    data = ShardDataset(args.data)
    if len(data) == 0:
        return usage_error("cropnav train", f"--data {args.data}: the data set holds no samples")
    episodes = data.episodes()
    uniq = sorted(set(episodes.tolist()))
    # Held-out test episodes: as asked, else as the data set's builder chose, else the last episode.
    declared = (data.info.get("metadata") or {}).get("split", {}).get("test_episodes")
    if args.test_episodes is not None:
        test_eps = args.test_episodes
    elif declared is not None:
        test_eps = [int(e) for e in declared]
    else:
        test_eps = uniq[-1:] if len(uniq) > 1 else []
    split = split_indices(episodes, test_episodes=test_eps, val_fraction=args.val_fraction, seed=args.split_seed)
    sets = {k: data.subset(v) for k, v in split.items()}
    if not len(sets["train"]):
        return usage_error(
            "cropnav train",
            f"no training samples: the test episode(s) {list(test_eps)} and "
            f"--val-fraction {args.val_fraction:g} take all of {args.data}",
        )
    fit_sets = dict(sets)  # what training reads: maybe subsets of the split
    for key, cap, seed in (
        ("train", args.max_train_samples, args.seed),
        ("val", args.max_val_samples, args.split_seed),
    ):
        fit_sets[key] = data.subset(subsample(split[key], cap, seed=seed))
    rank = distributed.from_env()
    if rank.distributed and args.batch_size % rank.world:
        return usage_error(
            "cropnav train", f"--batch-size {args.batch_size} does not split into {rank.world} processes"
        )
    if rank.main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "split.json").write_text(
            json.dumps(
                {
                    "test_episodes": list(test_eps),
                    **{k: len(v) for k, v in split.items()},
                    "seed": args.seed,
                    "split_seed": args.split_seed,
                    "val_fraction": args.val_fraction,
                    "max_train_samples": args.max_train_samples,
                    "max_val_samples": args.max_val_samples,
                    "used_train": len(fit_sets["train"]),
                    "used_val": len(fit_sets["val"]),
                    "processes": rank.world,
                }
            )
        )

    config = TrainConfig(
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        weight_decay=args.weight_decay,
        alpha=tuple(args.alpha),
        normalise_loss=not args.raw_loss,
        seed=args.seed,
        device=args.device,
        num_workers=args.workers,
        max_steps_per_epoch=args.max_steps,
        progress=not args.no_progress,
        time_budget_s=None if args.time_budget is None else args.time_budget * 60.0,
        augment=None if args.augment is None else words["--augment"],
    )
    try:
        config.augmentation()
    except (TypeError, ValueError) as exc:
        return usage_error("cropnav train", f"--augment: {exc}")
    resume = None
    if args.resume is not None:
        resume = out / "last.pt" if args.resume == "auto" else Path(args.resume)
        if not resume.exists():
            return usage_error("cropnav train", f"--resume: nothing to resume, {resume} does not exist")
        ck = load_checkpoint(resume)
        model = model_from_dict(ck["model"])
        if model.name != args.model:
            print(f"resuming a {model.name} run (ignoring --model {args.model})", file=sys.stderr)
    else:
        seed_everything(args.seed)
        w, h = data.image_size
        overrides = words["--set"]
        for key, val in (("image_width", w), ("image_height", h)):
            if overrides.setdefault(key, val) != val:
                return usage_error("cropnav train", f"--set {key}={overrides[key]} does not match the data set ({val})")
        model = build_model(args.model, camera=data.camera, normalization=data.normalization, **overrides)
    if rank.main:
        print(
            f"{model.name}: {sum(p.numel() for p in model.parameters()) / 1e6:.2f} M parameters; "
            f"train {len(sets['train'])}, val {len(sets['val'])}, test {len(sets['test'])} samples; "
            f"device {resolve_device(config.device)}"
            + (f"; {rank.world} processes (DistributedDataParallel)" if rank.distributed else ""),
            file=sys.stderr,
        )
    try:
        train(
            model=model,
            train_set=fit_sets["train"],
            val_set=fit_sets["val"],
            out_dir=out,
            config=config,
            resume=resume,
            rank=rank,
        )
    finally:
        distributed.stop()
    if not rank.main:  # rank 0 evaluates and reports
        return 0
    if not (out / "model.pt").exists():  # --epochs 0: evaluate the untrained model
        save_model(out / "model.pt", model, metadata={"epoch": 0})

    from .models import load_model

    best = load_model(out / "model.pt", map_location=resolve_device(config.device))
    table = {
        split_name: evaluate(
            best,
            data.subset(subsample(split[split_name], args.eval_max_samples, seed=args.split_seed)),
            batch_size=config.batch_size,
            device=resolve_device(config.device),
            alpha=config.alpha,
            normalise=config.normalise_loss,
        )
        for split_name, ds in sets.items()
        if len(ds)
    }
    (out / "eval.json").write_text(json.dumps({"model": best.name, **table}, indent=1))
    # the outcome, on stdout: each split's MSE (SI), then where the model went and which epoch it is
    print("MSE (SI units) of the saved model:")
    for split_name, r in table.items():
        print(f"  {split_name:5s} pos {r['pos']:.3e}  ori {r['ori']:.3e}  bump {r['bump']:.3e}  (loss {r['loss']:.4g})")
    meta = torch.load(out / "model.pt", map_location="cpu", weights_only=True).get("metadata") or {}
    epoch = int(meta.get("epoch", 0))
    if epoch == 0:
        which = "untrained (no epoch ran)"
    else:
        vl = meta.get("val_loss")
        on = "validation" if len(fit_sets["val"]) else "training (no validation samples)"
        which = f"epoch {epoch} of {config.epochs}, the best on {on}" + (
            f" (loss {vl:.4g})" if isinstance(vl, (int, float)) else ""
        )
    print(f"model: {out / 'model.pt'} ({best.name}, {which}); figures in {out / 'eval.json'}", flush=True)
    return 0


if __name__ == "__main__":
    from .cli_args import run_main

    raise SystemExit(run_main(main, prog="cropnav train"))
