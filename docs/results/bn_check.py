"""Does crop_image's validation loss come from BatchNorm running statistics? (run from the repo root)

    python docs/results/bn_check.py --data data/ds112 --model runs/crop_image_s0/model.pt

The image-domain model runs one MobileNetV3 on the whole 112x64 image (global encoding) and on every
32x32 crop; in training mode BatchNorm normalises each call with its own batch statistics, in eval mode
with one running average over both kinds of input. Evaluates a validation subset both ways.
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from cropnav.planner.data import ShardDataset  # noqa: E402
from cropnav.planner.evaluate import run_split  # noqa: E402
from cropnav.planner.models import load_model  # noqa: E402
from cropnav.planner.train import evaluate  # noqa: E402

p = argparse.ArgumentParser()
p.add_argument("--data", required=True)
p.add_argument("--model", required=True)
p.add_argument("--samples", type=int, default=512)
p.add_argument("--threads", type=int, default=2)
a = p.parse_args()
torch.set_num_threads(a.threads)
data = ShardDataset(a.data)
m = load_model(a.model)
split, _ = run_split(data, Path(a.model).parent)
idx = np.sort(np.random.default_rng(0).choice(split["val"], size=min(a.samples, len(split["val"])), replace=False))
ds = data.subset(idx)
out = {"eval_mode": evaluate(m, ds, batch_size=64)}
m.train()  # batch statistics; momentum 0 so the stored running statistics stay as they were
for mod in m.modules():
    if isinstance(mod, torch.nn.BatchNorm2d):
        mod.momentum = 0.0
with torch.no_grad():
    sums, n = {k: 0.0 for k in ("loss", "pos", "ori", "bump")}, 0
    from cropnav.planner.train import eq1_loss

    for b in torch.utils.data.DataLoader(ds, batch_size=64):
        pr = m(b["image"], b["state"], b["actions"])
        loss, mse = eq1_loss(pr, b, model=m, alpha=(1, 1, 1))
        k = len(b["state"])
        sums["loss"] += float(loss) * k
        for e in ("pos", "ori", "bump"):
            sums[e] += float(mse[e]) * k
        n += k
out["batch_stats"] = {k: v / n for k, v in sums.items()}
out["samples"] = int(len(idx))
print(json.dumps(out, indent=1))
