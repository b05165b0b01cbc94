"""``cropnav bench plan``: how long one plan takes: encode the image once, roll out K action sequences.

``cropnav bench plan`` (or ``python -m planner.bench_plan``) prints, for
each model and K, the encode time, the rollout time and their sum, then the
ratio of image-domain to feature-map cropping (the paper reports 1.745x on
its hardware) and, with ``--train-batch``, one training step (forward,
backward, AdamW) per model. Weights are random unless ``--weights`` is given:
timing does not depend on them.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Sequence

import numpy as np
import torch

from planner.geometry import CameraModel, mount_transform
from planner.models import MODELS, build_model, load_model

__all__ = ["time_plan", "time_train_step", "main", "default_camera"]


def default_camera() -> CameraModel:
    """A Zed2-like 336x188 camera on the robot, for timing when no model file is given."""
    fx = 336 / 2 / np.tan(np.radians(45))
    return CameraModel(width=336, height=188, fx=fx, fy=fx, cx=167.5, cy=93.5,
                       T_base_camera=mount_transform(xyz=(0.25, 0.0, 0.45), rpy=(0.0, np.radians(12), 0.0)))


def _timed(fn, *, repeats: int, slow: float) -> tuple[float, float]:
    """(median, min) seconds of fn() after one warm-up; a warm-up slower than ``slow`` s is the measurement.

    Both, because the CPUs here are shared: the minimum is what the code can
    do, the median what a run got.
    """
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    if first > slow:
        return first, first
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), min(ts)


@torch.inference_mode()
def time_plan(model, *, ks: Sequence[int], horizon: int = 10, repeats: int = 3, slow: float = 3.0) -> list[dict]:
    model.eval()
    c = model.config
    g = torch.Generator().manual_seed(0)
    image = torch.randn(1, 4, c.image_height, c.image_width, generator=g)
    state = torch.zeros(1, c.state_dim)
    t_enc, t_enc_min = _timed(lambda: model.encode(image, state), repeats=repeats, slow=slow)
    enc = model.encode(image, state)
    rows = []
    for k in ks:
        actions = torch.rand(k, horizon, 2, generator=g) * torch.tensor([2.0, 0.8]) - torch.tensor([0.0, 0.4])
        t_roll, t_roll_min = _timed(lambda a=actions: model.rollout(enc, a), repeats=repeats, slow=slow)
        rows.append({"model": model.name, "K": int(k), "encode_ms": t_enc * 1e3, "rollout_ms": t_roll * 1e3,
                     "plan_ms": (t_enc + t_roll) * 1e3, "plan_min_ms": (t_enc_min + t_roll_min) * 1e3})
    return rows


def time_train_step(model, *, batch: int, horizon: int = 10, repeats: int = 3) -> float:
    """Seconds per optimisation step (forward + backward + AdamW) on a random batch."""
    model.train()
    c = model.config
    g = torch.Generator().manual_seed(0)
    image = torch.randn(batch, 4, c.image_height, c.image_width, generator=g)
    state = torch.randn(batch, c.state_dim, generator=g) * 0.1
    actions = torch.rand(batch, horizon, 2, generator=g)
    target = torch.randn(batch, horizon, 7, generator=g) * 0.1
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)

    def step():
        p = model(image, state, actions)
        out = torch.cat([p.dp, p.dr, p.bump[..., None]], dim=-1)
        loss = ((out - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()

    return _timed(step, repeats=repeats, slow=30.0)[0]


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="cropnav bench plan", description=__doc__.split("\n\n")[0])
    p.add_argument("--models", nargs="+", default=list(MODELS), choices=list(MODELS))
    p.add_argument("--weights", nargs="*", default=[], help="model files to time instead of fresh models")
    p.add_argument("--ks", type=int, nargs="+", default=[256, 1024, 4096])
    p.add_argument("--horizon", type=int, default=10)
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads (0 = leave torch's default)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--device", default="cpu")
    p.add_argument("--set", dest="overrides", nargs="*", default=[], metavar="KEY=VALUE",
                   help="config fields for fresh models, e.g. image_width=168 image_height=94")
    p.add_argument("--raw-channels", action="store_true",
                   help="also time Crop-LSTM without the 1x1 channel reduction (576 channels)")
    p.add_argument("--train-batch", type=int, default=0, help="also time one training step at this batch size")
    p.add_argument("--json", default=None, help="write the results here too")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    overrides = {}
    for it in args.overrides:
        k, _, v = it.partition("=")
        overrides[k] = json.loads(v)
    device = torch.device(args.device)

    models = []
    if args.weights:
        models = [(load_model(w).name + f" ({w})", load_model(w, map_location=device)) for w in args.weights]
    else:
        for name in args.models:
            torch.manual_seed(0)
            models.append((name, build_model(name, camera=default_camera(), **overrides).to(device)))
        if args.raw_channels and "crop_lstm" in args.models:
            torch.manual_seed(0)
            models.append(("crop_lstm[576ch]", build_model("crop_lstm", camera=default_camera(),
                                                           **{**overrides, "crop_channels": 576}).to(device)))

    cfg = models[0][1].config
    print(f"device {device}, {torch.get_num_threads()} threads, input {cfg.image_width}x{cfg.image_height}, H={args.horizon}")
    print(f"{'model':24s} {'K':>6s} {'encode ms':>10s} {'rollout ms':>11s} {'plan ms':>9s} {'(min)':>9s}")
    results = {"plans": [], "train_steps": []}
    plan = {}
    for label, m in models:
        for r in time_plan(m, ks=args.ks, horizon=args.horizon, repeats=args.repeats):
            r["model"] = label
            results["plans"].append(r)
            plan[(label, r["K"])] = r["plan_ms"]
            print(f"{label:24s} {r['K']:6d} {r['encode_ms']:10.1f} {r['rollout_ms']:11.1f} {r['plan_ms']:9.1f}"
                  f" {r['plan_min_ms']:9.1f}", flush=True)
    if ("crop_image", args.ks[0]) in plan and ("crop_lstm", args.ks[0]) in plan:
        print("\nimage-domain / feature-map cropping, median plan time (paper: 1.745x):")
        for k in args.ks:
            ratio = plan[("crop_image", k)] / plan[("crop_lstm", k)]
            results.setdefault("ratio_crop_image_over_crop_lstm", {})[str(k)] = ratio
            print(f"  K={k:5d}: {ratio:6.1f}x")
    if args.train_batch:
        print(f"\ntraining step, batch {args.train_batch} (forward + backward + AdamW):")
        for label, m in models:
            t = time_train_step(m, batch=args.train_batch, horizon=args.horizon, repeats=args.repeats)
            results["train_steps"].append({"model": label, "batch": args.train_batch, "step_ms": t * 1e3})
            print(f"  {label:24s} {t * 1e3:8.0f} ms/step  ({t * 1e3 / args.train_batch:5.1f} ms/sample)", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
