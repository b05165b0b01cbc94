"""Copy a trained run's best weights into planner/weights/ and write its model card (run from the repo root).

    python docs/results/ship_weights.py --run runs/crop_lstm_s0 --name crop_lstm \
        --table docs/results/table1.json --train-cmd "cropnav train ..." --wall "25.3 min"
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from cropnav.planner.evaluate import DISPLAY, METRIC_TITLES  # noqa: E402
from cropnav.planner.models import load_model  # noqa: E402

COLLECT = "cropnav collect --episodes 240 --seconds 60 --episodes-per-world 4 --world-seed 0 --jobs 2 --out data/train"
BUILD = "cropnav dataset build data/train -o data/ds112"


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--run", required=True)
    p.add_argument("--name", required=True)
    p.add_argument("--table", required=True, help="cropnav eval offline --out X.md writes X.json")
    p.add_argument("--train-cmd", required=True)
    p.add_argument("--wall", required=True, help="measured wall time of the training command")
    p.add_argument("--notes", default="")
    p.add_argument("--build", default=BUILD, help="the dataset build command the run's data came from")
    p.add_argument("--dest", default="planner/weights")
    args = p.parse_args(argv)
    run = Path(args.run)
    dest = Path(args.dest)
    dest.mkdir(parents=True, exist_ok=True)
    pt = dest / f"{args.name}.pt"
    shutil.copyfile(run / "model.pt", pt)
    model = load_model(pt)
    assert model.name == args.name, (model.name, args.name)
    hist = list(csv.DictReader(open(run / "metrics.csv")))
    split = json.loads((run / "split.json").read_text())
    cfg = json.loads((run / "train_config.json").read_text())
    table = json.loads(Path(args.table).read_text())
    rec = next(r for r in table["records"] if Path(r["file"]).resolve() == (run / "model.pt").resolve())
    meta = __import__("torch").load(pt, weights_only=True)["metadata"]
    n_params = sum(x.numel() for x in model.parameters())
    rows = [
        "| split | samples | " + " | ".join(METRIC_TITLES[k] for k in ("pos", "ori", "bump", "traj", "fde")) + " |",
        "|---|---:|" + "---:|" * 5,
    ]
    for s in ("train", "val", "test"):
        m = rec["metrics"][s]
        n = f"{m['n']}" + (f" of {m['of']}" if m["n"] != m["of"] else "")
        rows.append(f"| {s} | {n} | " + " | ".join(f"{m[k]:.4g}" for k in ("pos", "ori", "bump", "traj", "fde")) + " |")
    curve = [
        "| epoch | samples | train loss | val loss | val pos | val ori | val bump | seconds |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for h in hist:
        curve.append(
            f"| {h['epoch']} | {h.get('samples', '')} | {float(h['train_loss']):.4f} | {float(h['val_loss']):.4f} | "
            f"{float(h['val_pos']):.3e} | {float(h['val_ori']):.3e} | {float(h['val_bump']):.3f} | "
            f"{float(h['epoch_seconds']):.0f} |"
        )
    c = model.config.to_dict()
    text = f"""# {DISPLAY[args.name]} (`{pt.name}`)

A {DISPLAY[args.name]} dynamics model (paper Table 1) trained on the simulated course, for
`planner.models.load_model("{pt}")`. {n_params / 1e6:.2f} M parameters, float32,
{pt.stat().st_size / 1e6:.1f} MB. Input: RGB-D at {c["image_width"]}x{c["image_height"]} (the 336x188 camera /3),
state s_t (base_link twist, roll, pitch), H = {c["horizon"]} steps of {c["dt"]} s of (speed, steering). Output:
per-step dP, dR, bumpiness and the integrated poses (SI). Written {datetime.date.today().isoformat()}.

## Data

- Episodes: `{COLLECT}` (simulator, random commands; 240 episodes, 4687 s; 60 worlds, 4 episodes each).
- Data set: `{args.build}` (112x64, H = 10, dt = 0.3 s; {split["train"] + split["val"] + split["test"]} samples).
- Split (`planner.data.split_indices`, seed {split.get("seed", 0)}): test = episode(s) {split["test_episodes"]}
  ({split["test"]} samples; world 59, which episodes 236-238 of the training data also drive), the rest in blocks
  of 30 samples 8:2 train/val: {split["train"]} train, {split["val"]} val. Trained on
  {split.get("used_train", split["train"])} train samples, validated each epoch on {split.get("used_val", split["val"])}.

## Training

```
{args.train_cmd}
```

Wall time {args.wall} (CPU; {cfg.get("batch_size")} samples per step, AdamW lr {cfg.get("lr")}, weight decay
{cfg.get("weight_decay")}, Eq. 1 with alpha = {cfg.get("alpha")} on variance-normalised errors, grad clip
{cfg.get("grad_clip")}). These weights are the best epoch on validation: epoch {meta.get("epoch")}
(val loss {float(meta.get("val_loss", float("nan"))):.4f}).

{chr(10).join(curve)}

## Figures (`cropnav eval offline`, MSE in SI units)

{chr(10).join(rows)}

Position = one-step dP (m²), orientation = one-step rotation vector dR (rad²), bumpiness = variance of z
acceleration over the last 1 s ((m/s²)², squared error); integrated P = the chained 3 s trajectory (m²);
final position error = mean |P_10 - P_10 true| (m). See docs/RESULTS.md for the comparison with the other models.
{args.notes}
"""
    (dest / f"{args.name}.md").write_text(text)
    print(f"{pt}: {pt.stat().st_size / 1e6:.2f} MB; card {dest / (args.name + '.md')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
