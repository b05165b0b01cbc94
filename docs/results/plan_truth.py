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

from cropnav.planner.geometry import quat_to_matrix
from cropnav.planner.labels import window_variance
from cropnav.robot_agent.wire import TOPICS, LogReader, plan_view, stamp_seconds

BUMP_WINDOW = 1.0  # s of IMU per bumpiness value (planner.labels')


def _streams(reader: LogReader):
    """Odometry (log time, header stamp, position, quaternion), IMU (stamp, z) and the plans, in one pass."""
    topics = reader.topics
    want = {
        name: next(
            (t for t, typ in topics.items() if t.strip("/").endswith(topic.name) and typ == topic.typename), None
        )
        for name, topic in (("odom", TOPICS.ODOM), ("imu", TOPICS.IMU), ("plan", TOPICS.PLAN))
    }
    odom, imu, plans = [], [], []
    for m in reader.messages(topics=[t for t in want.values() if t]):
        msg = m.decode()
        if m.topic == want["odom"]:
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
            odom.append((m.log_time, stamp_seconds(msg.header.stamp), p.x, p.y, p.z, q.x, q.y, q.z, q.w))
        elif m.topic == want["imu"]:
            imu.append((stamp_seconds(msg.header.stamp), msg.linear_acceleration.z))
        else:
            plans.append(msg)
    odom_a = np.array(odom, float).reshape(-1, 9)
    imu_a = np.array(imu, float).reshape(-1, 2)
    return odom_a, imu_a[np.argsort(imu_a[:, 0], kind="stable")], plans


def future_at_steps(odom: np.ndarray, t: float, dt: float, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """The actual base_link position (at the pose of the latest odometry logged by t) at
    t_ref + dt*h, h = 1..steps, interpolated between odometry samples, and validity."""
    out, valid = np.full((steps, 3), np.nan), np.zeros(steps, bool)
    i = int(np.searchsorted(odom[:, 0], t + 1e-9, side="right")) - 1
    if i < 0:
        return out, valid
    t_ref, p0, R = odom[i, 1], odom[i, 2:5], quat_to_matrix(odom[i, 5:9])
    keep = (odom[:, 1] > t_ref) & (odom[:, 1] <= t_ref + dt * steps + 1e-6)
    times = np.concatenate([[0.0], odom[keep, 1] - t_ref])
    pts = np.concatenate([np.zeros((1, 3)), (odom[keep, 2:5] - p0) @ R])  # R^T (p - p0) for each row
    if len(times) >= 2:
        for h in range(steps):
            th = dt * (h + 1)
            if th <= times[-1] + 1e-6:
                out[h] = [np.interp(th, times, pts[:, j]) for j in range(3)]
                valid[h] = True
    return out, valid


def actual_bumpiness(imu: np.ndarray, t: float, dt: float, steps: int) -> np.ndarray:
    """Variance of the IMU's z acceleration over the second before t + dt*h; NaN where the log has too little."""
    ends = t + dt * np.arange(1, steps + 1)
    if len(imu) == 0:
        return np.full(steps, np.nan)
    var, n = window_variance(imu[:, 0], imu[:, 1], ends, BUMP_WINDOW)
    return np.where((n >= 3) & (ends <= imu[-1, 0] + 0.02), var, np.nan)


def plan_rows(path: Path):
    odom, imu, plans = _streams(LogReader(path))
    for msg in plans:
        view = plan_view(msg)
        k, H = int(view.chosen), int(view.positions.shape[1])
        dt = float(view.dt) or 0.3
        actual, valid = future_at_steps(odom, view.stamp, dt, H)
        bump = actual_bumpiness(imu, view.stamp, dt, H)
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
