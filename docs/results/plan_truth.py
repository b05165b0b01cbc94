"""Each logged plan against what happened after it, per planner.

    python docs/results/plan_truth.py LOGDIR [--out docs/results/plan_truth.md]

LOGDIR holds `cropnav eval nav --record-dir` output (one folder per trial,
named PLANNER_DISTm_seedN). For every Plan in every log: the chosen
sequence's predicted bumpiness against the bumpiness the IMU then measured
(the 3 s after the plan), where the chosen sample ranks among all K by
predicted bumpiness, and the chosen trajectory's position error against the
odometry over its first two steps (0.6 s, what the car executes before the
next plan) and over all ten. A planner that picks samples whose bumpiness
its model underestimates (argmin over K noisy predictions) shows a negative
bias and a low rank.
"""

from __future__ import annotations

import argparse
import collections
import re
from pathlib import Path

import numpy as np

from dashboard.logs import LogSession
from robot_agent.wire import plan_view


def plan_rows(path: Path):
    s = LogSession(path, background=False)
    for i in range(s.count("plan")):
        view = plan_view(s.decode("plan", i))
        k, H = int(view.chosen), int(view.positions.shape[1])
        dt = float(view.dt) or 0.3
        actual, valid = s.future_at_steps(view.stamp, dt, H)
        _, bump = s.actual_bumpiness(view.stamp, dt, H)
        pb = view.bumpiness.mean(axis=1)
        if valid.sum() < H or not np.isfinite(bump).all():
            continue  # the log ends within the horizon
        d = np.linalg.norm(view.positions[k, :, :2] - actual[:, :2], axis=1)
        yield {
            "pred_bump": float(np.clip(view.bumpiness[k], 0, None).mean()),
            "actual_bump": float(bump.mean()),
            "rank": float((pb < pb[k]).mean()),  # 0: the chosen has the lowest predicted bumpiness of all K
            "median_bump_all": float(np.median(np.clip(pb, 0, None))),
            "err_2": float(d[:2].mean()),
            "err_10": float(d.mean()),
        }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("logdir")
    p.add_argument("--out", default="")
    args = p.parse_args(argv)
    by = collections.defaultdict(list)
    for path in sorted(Path(args.logdir).glob("*/*.mcap")):
        m = re.match(r"(.+)_[\d.]+m_seed\d+$", path.parent.name)
        if m:
            by[m.group(1)].extend(plan_rows(path))
    lines = [
        f"Plans of `{args.logdir}` against what followed (`python docs/results/plan_truth.py`).",
        "",
        "| planner | plans | chosen: predicted bumpiness | actual (IMU, next 3 s) | bias | median over all K | chosen's rank by bumpiness | corr(pred, actual) | position error 0.6 s (m) | 3 s (m) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, rows in by.items():
        a = {k: np.array([r[k] for r in rows]) for k in rows[0]}
        corr = float(np.corrcoef(a["pred_bump"], a["actual_bump"])[0, 1]) if len(rows) > 2 else float("nan")
        lines.append(
            f"| {name} | {len(rows)} | {a['pred_bump'].mean():.3f} | {a['actual_bump'].mean():.3f} | "
            f"{(a['pred_bump'] - a['actual_bump']).mean():+.3f} | {a['median_bump_all'].mean():.3f} | "
            f"{a['rank'].mean():.2f} | {corr:.2f} | {a['err_2'].mean():.3f} | {a['err_10'].mean():.3f} |"
        )
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
