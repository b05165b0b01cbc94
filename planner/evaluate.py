"""``cropnav eval``: evaluation of trained dynamics models.

``cropnav eval offline --data DATA --models RUN/model.pt ... [--out table1.md]``
is the analogue of the paper's Table 1 on a data set of ours: for each model
file and each split (train / val / test, the split ``cropnav train`` used for
that run: its ``split.json`` and ``train_config.json`` beside ``model.pt``)
the mean squared error of

- **position**: the one-step position changes dP (m^2), the label e^0 of Eq. 1,
- **orientation**: the one-step rotation vectors dR (rad^2),
- **bumpiness**: the variance of z acceleration ((m/s^2)^2 squared),

all in physical units (what ``planner.train.eq1_loss`` reports, not the
variance-normalised loss), plus two extras that the per-step MSE hides: the
MSE of the integrated positions P_h (m^2) and the mean final-position error
|P_H - P_H^true| (m). Runs of one model kind (several seeds) are averaged
(mean +- sample std). Then the time per plan (encode once, roll out K
sequences) for K = 256 and 1024 with ``planner.bench_plan.time_plan``, and
the ratio of image-domain to feature-map cropping (paper: 1.745x).

Closed-loop evaluation (the paper's Tables 2-3) needs the simulator, which
lives in ``robot_agent``: ``cropnav eval nav`` is ``robot_agent.eval_nav``
(dashboard/cli.py maps ``cropnav eval NAME``), since ``planner`` never imports it.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch.utils.data import DataLoader

if TYPE_CHECKING:
    from .models import DynamicsModel

__all__ = [
    "PAPER_ORDER",
    "DISPLAY",
    "run_split",
    "predict",
    "split_metrics",
    "evaluate_models",
    "plan_times",
    "markdown_table1",
    "markdown_plan_times",
    "main",
]

PAPER_ORDER = ("badgr_original", "badgr_modified", "crop_image", "crop_lstm")
DISPLAY = {
    "badgr_original": "BADGR-Original",
    "badgr_modified": "BADGR-Modified",
    "crop_image": "Cropping on image domain",
    "crop_lstm": "Crop-LSTM",
}
METRICS = ("pos", "ori", "bump", "traj", "fde")
METRIC_TITLES = {
    "pos": "Position dP (m²)",
    "ori": "Orientation dR (rad²)",
    "bump": "Bumpiness",
    "traj": "Integrated P (m²)",
    "fde": "Final pos. error (m)",
}
SPLITS = ("train", "val", "test")


# --- the split ----------------------------------------------------------------


def run_split(data, run_dir: str | Path | None) -> tuple[dict[str, np.ndarray], dict]:
    """The train/val/test indices ``cropnav train`` used for the run in ``run_dir``.

    Reads ``split.json`` (test episodes, split seed, val_fraction) and
    ``train_config.json`` (seed) when they exist; otherwise the defaults of
    ``cropnav train``: the data set's declared test episodes, else the last
    episode; seed 0; 20 % validation. Returns the split and what was used.
    """
    from .data import split_indices

    info: dict = {}
    rd = Path(run_dir) if run_dir is not None else None
    if rd is not None and (rd / "split.json").exists():
        info.update(json.loads((rd / "split.json").read_text()))
    if rd is not None and (rd / "train_config.json").exists() and "seed" not in info:
        info["seed"] = json.loads((rd / "train_config.json").read_text()).get("seed", 0)
    episodes = data.episodes()
    test_eps = info.get("test_episodes")
    if test_eps is None:
        declared = (data.info.get("metadata") or {}).get("split", {}).get("test_episodes")
        uniq = sorted(set(episodes.tolist()))
        test_eps = [int(e) for e in declared] if declared is not None else (uniq[-1:] if len(uniq) > 1 else [])
    # split_seed since 2026-12-17; before, the run's own seed drew its split
    seed = int(info.get("split_seed", info.get("seed", 0)))
    val_fraction = float(info.get("val_fraction", 0.2))
    split = split_indices(episodes, test_episodes=test_eps, val_fraction=val_fraction, seed=seed)
    for k in SPLITS:  # the run's own counts, when it recorded them, must match: same data, same rule
        if k in info and int(info[k]) != len(split[k]):
            raise ValueError(
                f"{rd}: split.json says {info[k]} {k} samples, this data set gives {len(split[k])}: "
                "is it the data set the run was trained on?"
            )
    return split, {"test_episodes": [int(e) for e in test_eps], "seed": seed, "val_fraction": val_fraction}


def _cap(indices: np.ndarray, cap: int | None, seed: int) -> np.ndarray:
    from .train import subsample

    return subsample(indices, cap, seed=seed)


# --- predictions and metrics ----------------------------------------------------


@torch.no_grad()
def predict(model, dataset, *, batch_size: int = 64, device: str | torch.device = "cpu") -> dict[str, np.ndarray]:
    """Predictions and labels for every sample of ``dataset``, as float32 numpy arrays.

    Keys: ``dp``, ``dr``, ``bump``, ``positions`` (predicted), ``true_dp``,
    ``true_dr``, ``true_bump``, ``true_positions``, ``crop_uv`` (cropping
    models; model-input pixels), ``index`` and ``episode``.
    """
    device = torch.device(device)
    model.eval()
    out: dict[str, list] = {}
    for batch in DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=0):
        b = {k: v.to(device) for k, v in batch.items()}
        p = model(b["image"], b["state"], b["actions"])
        got = {
            "dp": p.dp,
            "dr": p.dr,
            "bump": p.bump,
            "positions": p.positions,
            "true_dp": b["dp"],
            "true_dr": b["dr"],
            "true_bump": b["bump"],
            "true_positions": b["positions"],
            "index": b["index"],
            "episode": b["episode"],
        }
        if p.crop_uv is not None:
            got["crop_uv"] = p.crop_uv
        for k, v in got.items():
            out.setdefault(k, []).append(v.detach().cpu().numpy())
    return {k: np.concatenate(v) for k, v in out.items()}


def split_metrics(pr: dict[str, np.ndarray]) -> dict[str, float]:
    """MSEs (SI) of one split's predictions, averaged over samples, steps and components (as Eq. 1)."""
    if not len(pr.get("dp", [])):
        return {k: math.nan for k in METRICS} | {"n": 0}
    d = pr["positions"][:, -1] - pr["true_positions"][:, -1]
    return {
        "pos": float(np.mean((pr["dp"] - pr["true_dp"]) ** 2)),
        "ori": float(np.mean((pr["dr"] - pr["true_dr"]) ** 2)),
        "bump": float(np.mean((pr["bump"] - pr["true_bump"]) ** 2)),
        "traj": float(np.mean((pr["positions"] - pr["true_positions"]) ** 2)),
        "fde": float(np.mean(np.linalg.norm(d, axis=-1))),
        "n": int(len(pr["dp"])),
    }


def evaluate_models(
    data_dir: str | Path,
    model_paths: Sequence[str | Path],
    *,
    splits: Sequence[str] = SPLITS,
    max_samples: dict[str, int | None] | None = None,
    batch_size: int = 64,
    device: str = "cpu",
    log=print,
) -> list[dict]:
    """One record per model file: its name, run, split info and per-split metrics."""
    from .data import ShardDataset
    from .models import load_model

    data = ShardDataset(data_dir)
    max_samples = max_samples or {}
    records = []
    for path in model_paths:
        path = Path(path)
        model = load_model(path, map_location=device)
        w, h = data.image_size
        if (model.config.image_width, model.config.image_height) != (w, h):
            raise ValueError(
                f"{path} takes {model.config.image_width}x{model.config.image_height} images, {data_dir} holds {w}x{h}"
            )
        split, split_info = run_split(data, path.parent)
        rec: dict[str, Any] = {
            "model": model.name,
            "file": str(path),
            "split": split_info,
            "metrics": {},
            "seconds": {},
        }
        for s in splits:
            idx = _cap(split[s], max_samples.get(s), split_info["seed"])
            t0 = time.perf_counter()
            pr = predict(model, data.subset(idx), batch_size=batch_size, device=device)
            m = split_metrics(pr)
            m["of"] = int(len(split[s]))
            rec["metrics"][s] = m
            rec["seconds"][s] = time.perf_counter() - t0
            log(
                f"{model.name} ({path}) {s}: n={m['n']}/{m['of']} pos {m['pos']:.3e} ori {m['ori']:.3e} "
                f"bump {m['bump']:.3e} traj {m['traj']:.3e} fde {m['fde']:.3f} m ({rec['seconds'][s]:.0f} s)"
            )
        records.append(rec)
    return records


def aggregate(records: Sequence[dict]) -> dict[str, dict]:
    """Per model kind: per split and metric, mean, std (ddof=1; 0 with one run) and the number of runs."""
    kinds: dict[str, list[dict]] = {}
    for r in records:
        kinds.setdefault(r["model"], []).append(r)
    out = {}
    for name, rs in kinds.items():
        agg: dict[str, Any] = {"runs": len(rs), "files": [r["file"] for r in rs], "splits": {}}
        for s in SPLITS:
            vals = [r["metrics"][s] for r in rs if s in r["metrics"]]
            if not vals:
                continue
            agg["splits"][s] = {
                k: {
                    "mean": float(np.mean([v[k] for v in vals])),
                    "std": float(np.std([v[k] for v in vals], ddof=1)) if len(vals) > 1 else 0.0,
                }
                for k in METRICS
            } | {"n": vals[0]["n"], "of": vals[0]["of"]}
        out[name] = agg
    return out


def _order(names) -> list[str]:
    return [n for n in PAPER_ORDER if n in names] + sorted(n for n in names if n not in PAPER_ORDER)


def _fmt(x: float, sd: float, runs: int, best: bool) -> str:
    if math.isnan(x):
        return "–"
    s = f"{x:.3g}" if x >= 1e-3 else f"{x:.2e}"
    if runs > 1:
        s += f" ± {sd:.2g}" if sd >= 1e-3 else f" ± {sd:.1e}"
    return f"**{s}**" if best else s


def markdown_table1(
    agg: dict[str, dict], *, metrics: Sequence[str] = ("pos", "ori", "bump"), splits: Sequence[str] = SPLITS
) -> str:
    """Rows = models, columns = split x metric; the lowest mean of each column in bold."""
    names = _order(agg)
    cols = [(s, m) for s in splits for m in metrics if any(s in agg[n]["splits"] for n in names)]
    best = {}
    for s, m in cols:
        vals = [agg[n]["splits"][s][m]["mean"] for n in names if s in agg[n]["splits"]]
        vals = [v for v in vals if not math.isnan(v)]
        best[(s, m)] = min(vals) if vals else math.nan
    head = "| Model | runs | " + " | ".join(f"{s} {METRIC_TITLES[m]}" for s, m in cols) + " |"
    rule = "|---|---:|" + "---:|" * len(cols)
    rows = [head, rule]
    for n in names:
        a = agg[n]
        cells = []
        for s, m in cols:
            if s not in a["splits"]:
                cells.append("–")
                continue
            v = a["splits"][s][m]
            cells.append(_fmt(v["mean"], v["std"], a["runs"], len(names) > 1 and v["mean"] == best[(s, m)]))
        rows.append(f"| {DISPLAY.get(n, n)} | {a['runs']} | " + " | ".join(cells) + " |")
    counts = []
    for s in splits:
        ns = {(agg[n]["splits"][s]["n"], agg[n]["splits"][s]["of"]) for n in names if s in agg[n]["splits"]}
        for k, of in sorted(ns):
            counts.append(f"{s} {k}" + (f" of {of}" if k != of else ""))
    rows.append("")
    rows.append("Samples per split: " + ", ".join(counts) + ".")
    return "\n".join(rows)


# --- plan time -------------------------------------------------------------------


def plan_times(
    models: Mapping[str, DynamicsModel], *, ks: Sequence[int] = (256, 1024), repeats: int = 5, threads: int | None = 2
) -> dict:
    """Median (and min) time per plan for each model and K; image-domain / feature-map ratio."""
    from .bench_plan import time_plan

    if threads:
        torch.set_num_threads(threads)
    rows = []
    for name in _order(models):
        rows += time_plan(models[name], ks=ks, repeats=repeats)
    by = {(r["model"], r["K"]): r for r in rows}
    ratio = {}
    for k in ks:
        if ("crop_image", k) in by and ("crop_lstm", k) in by:
            ratio[int(k)] = by[("crop_image", k)]["plan_ms"] / by[("crop_lstm", k)]["plan_ms"]
    return {
        "rows": rows,
        "ratio": ratio,
        "threads": torch.get_num_threads(),
        "device": str(next(iter(models.values())).K.device) if models else "cpu",
    }


def markdown_plan_times(pt: dict) -> str:
    ks = sorted({r["K"] for r in pt["rows"]})
    names = _order({r["model"] for r in pt["rows"]})
    by = {(r["model"], r["K"]): r for r in pt["rows"]}
    rows = ["| Model | " + " | ".join(f"K = {k}: plan ms (min)" for k in ks) + " |", "|---|" + "---:|" * len(ks)]
    for n in names:
        cells = [f"{by[(n, k)]['plan_ms']:.1f} ({by[(n, k)]['plan_min_ms']:.1f})" if (n, k) in by else "–" for k in ks]
        rows.append(f"| {DISPLAY.get(n, n)} | " + " | ".join(cells) + " |")
    if pt["ratio"]:
        rows.append("")
        rows.append(
            "Image-domain / feature-map cropping (median plan time): "
            + ", ".join(f"K = {k}: {v:.1f}x" for k, v in sorted(pt["ratio"].items()))
            + " (paper: 1.745x)."
        )
    rows.append("")
    rows.append(
        f"Device {pt['device']}, {pt['threads']} torch threads; encode once (B = 1) + roll out K sequences "
        "of H = 10 steps; median of the repeats after one warm-up."
    )
    return "\n".join(rows)


# --- CLI -----------------------------------------------------------------------


def _offline_parser(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    from .cli_args import nonnegative_int, positive_int

    p.add_argument("--data", required=True, help="data set folder (planner.data format) the models were trained on")
    p.add_argument(
        "--models",
        nargs="+",
        required=True,
        help="model files (RUN/model.pt); the split is read from RUN/split.json and RUN/train_config.json",
    )
    p.add_argument("--out", default=None, help="write the markdown tables here")
    p.add_argument("--json", default=None, help="write every number here (default: OUT with .json)")
    p.add_argument("--splits", nargs="+", default=list(SPLITS), choices=list(SPLITS))
    p.add_argument(
        "--max-samples",
        nargs="*",
        default=[],
        metavar="SPLIT=N",
        help="evaluate a random (seeded) subset of a split, e.g. train=5000",
    )
    p.add_argument(
        "--ks", type=positive_int, nargs="*", default=[256, 1024], help="plan-time K values (none: skip timing)"
    )
    p.add_argument("--repeats", type=positive_int, default=5, help="plan-time repeats")
    p.add_argument("--batch-size", type=positive_int, default=64)
    p.add_argument("--threads", type=nonnegative_int, default=2, help="torch CPU threads (0 = torch's default)")
    p.add_argument("--device", default="cpu")
    return p


def offline_main(args: argparse.Namespace) -> int:
    from .cli_args import key_values, model_file_problem, usage_error
    from .models import load_model

    prog = "cropnav eval offline"
    expect = f"SPLIT=N with SPLIT in {', '.join(SPLITS)} and N >= 1"
    try:
        caps: dict[str, int | None] = key_values(args.max_samples, keys=SPLITS, expect=expect)
    except ValueError as exc:
        return usage_error(prog, f"--max-samples: {exc}")
    for k, n in caps.items():
        if type(n) is not int or n < 1:
            return usage_error(prog, f"--max-samples: {k}={n} is not {expect}")
    if not (Path(args.data) / "index.json").exists():
        return usage_error(prog, f"--data {args.data}: not a data set (no index.json)")
    for m in args.models:
        problem = model_file_problem(m)
        if problem:
            return usage_error(prog, f"--models: {problem}")
    if args.threads:
        torch.set_num_threads(args.threads)
    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    records = evaluate_models(
        args.data,
        args.models,
        splits=args.splits,
        max_samples=caps,
        batch_size=args.batch_size,
        device=args.device,
        log=log,
    )
    agg = aggregate(records)
    parts = [
        "## Offline evaluation (Table 1 analogue)",
        "",
        f"Data: `{args.data}`. MSE in SI units of the one-step labels (as in Eq. 1); lowest per column in bold; "
        "mean ± std over runs (seeds) where a model has several.",
        "",
        markdown_table1(agg),
        "",
        "Extra: the integrated trajectory (positions P_h chained from the predicted steps).",
        "",
        markdown_table1(agg, metrics=("traj", "fde")),
    ]
    result = {"records": records, "aggregate": agg}
    if args.ks:
        one: dict[str, str] = {}
        for r in records:  # one file per kind: timing does not depend on the weights
            one.setdefault(r["model"], r["file"])
        models = {n: load_model(f, map_location=args.device) for n, f in one.items()}
        pt = plan_times(models, ks=args.ks, repeats=args.repeats, threads=args.threads or None)
        result["plan_times"] = pt
        parts += ["", "## Time per plan", "", markdown_plan_times(pt)]
    text = "\n".join(parts) + "\n"
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    js = args.json or (str(Path(args.out).with_suffix(".json")) if args.out else None)
    if js:
        Path(js).write_text(
            json.dumps(result, indent=1, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))
        )
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``cropnav eval offline ARGS`` calls ``main(ARGS)`` (dashboard/cli.py maps the name); a leading
    ``offline`` is accepted too, for ``python -m planner.evaluate offline ARGS``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "offline":
        argv = argv[1:]
    elif argv and argv[0] == "nav":
        print(
            "closed-loop evaluation drives the simulator, which lives in robot_agent (`cropnav eval nav`, "
            "robot_agent.eval_nav); planner does not import it.",
            file=sys.stderr,
        )
        return 2
    from .cli_args import ArgumentParser

    p = _offline_parser(
        ArgumentParser(
            prog="cropnav eval offline",
            description="Table 1: per-split MSE of position, orientation and bumpiness; time per plan.",
        )
    )
    return offline_main(p.parse_args(argv))


if __name__ == "__main__":
    from .cli_args import run_main

    raise SystemExit(run_main(main, prog="cropnav eval offline"))
