"""Figures and evidence for docs/RESULTS.md (not part of the package; run from the repo root).

    python docs/results/analyse.py --data data/ds112 --models runs/crop_lstm_s0/model.pt \
        runs/badgr_modified_s0/model.pt [more] --out docs/results

Writes, under OUT:

- ``fig7_trajectories.png``: true and predicted 3 s trajectories projected on
  test and validation images (like the paper's Fig. 7), Crop-LSTM's crop
  centres marked;
- ``bump_by_step.png``: bumpiness MSE per horizon step h, per model, and the
  constant (label mean) predictor;
- ``analysis.json`` and ``analysis.md``: (a) where the true future positions
  land in the 112x64 image (inside, below the bottom edge, ...) per step;
  (b) how far Crop-LSTM's crop centres are from the projection of the true
  position they stand for; (c) bumpiness MSE per step and per true-bumpiness
  band, per model, against the constant predictor; (d) the same models with
  the image blanked (its mean), which says how much each model uses the image.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from cropnav.planner.data import ShardDataset  # noqa: E402
from cropnav.planner.evaluate import DISPLAY, predict, run_split, split_metrics  # noqa: E402
from cropnav.planner.geometry import scale_camera  # noqa: E402
from cropnav.planner.models import load_model  # noqa: E402

COLORS = {
    "crop_lstm": "tab:red",
    "badgr_modified": "tab:blue",
    "badgr_original": "tab:cyan",
    "crop_image": "tab:orange",
}
BANDS = [(0.0, 0.5, "calm < 0.5"), (0.5, 3.0, "0.5-3"), (3.0, np.inf, "bumpy > 3")]


class Blank(torch.utils.data.Dataset):
    """A view of a data set whose images are all zero (the normalised mean)."""

    def __init__(self, ds):
        self.ds = ds

    def __len__(self):
        return len(self.ds)

    def __getitem__(self, i):
        s = dict(self.ds[i])
        s["image"] = torch.zeros_like(s["image"])
        return s


def where_in_image(cam, P: np.ndarray) -> dict[str, np.ndarray]:
    """(N, H, 3) base_link positions -> per-step fractions inside / below / beside / behind the image."""
    uv, front = cam.project_base(P.reshape(-1, 3))
    uv = uv.reshape(P.shape[0], P.shape[1], 2)
    front = front.reshape(P.shape[:2])
    u, v = uv[..., 0], uv[..., 1]
    inside = front & (u >= -0.5) & (u <= cam.width - 0.5) & (v >= -0.5) & (v <= cam.height - 0.5)
    below = front & ~inside & (v > cam.height - 0.5)
    return {
        "inside": inside.mean(0),
        "below": below.mean(0),
        "other": 1 - inside.mean(0) - below.mean(0),
        "uv": uv,
        "front": front,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--data", required=True)
    p.add_argument("--models", nargs="+", required=True)
    p.add_argument("--out", default="docs/results")
    p.add_argument("--val-samples", type=int, default=3000, help="random val subset for the statistics")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--fig-models", nargs="*", default=["crop_lstm", "badgr_modified"], help="models drawn in fig 7")
    p.add_argument("--boot", type=int, default=2000, help="bootstrap resamples (val blocks) for paired differences")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data = ShardDataset(args.data)
    models = {}
    for f in args.models:
        m = load_model(f)
        models.setdefault(m.name, (m, Path(f)))
    split, _ = run_split(data, models[next(iter(models))][1].parent)
    rng = np.random.default_rng(0)
    val_idx = np.sort(rng.choice(split["val"], size=min(args.val_samples, len(split["val"])), replace=False))
    sets = {"val": val_idx, "test": split["test"]}
    m0 = next(iter(models.values()))[0]
    cam = scale_camera(data.camera, width=m0.config.image_width, height=m0.config.image_height)

    res: dict = {"val_samples": int(len(val_idx)), "test_samples": int(len(split["test"])), "models": {}}
    preds: dict = {}
    for name, (m, f) in models.items():
        preds[name] = {}
        res["models"][name] = {"file": str(f)}
        for s, idx in sets.items():
            pr = predict(m, data.subset(idx))
            preds[name][s] = pr
            met = split_metrics(pr)
            blank = split_metrics(predict(m, Blank(data.subset(idx))))
            res["models"][name][s] = {
                "metrics": met,
                "blank_image_metrics": blank,
                "bump_mse_by_step": np.mean((pr["bump"] - pr["true_bump"]) ** 2, axis=0).tolist(),
                "bump_mse_by_band": {
                    lab: float(
                        np.mean(((pr["bump"] - pr["true_bump"]) ** 2)[(pr["true_bump"] >= lo) & (pr["true_bump"] < hi)])
                    )
                    for lo, hi, lab in BANDS
                    if ((pr["true_bump"] >= lo) & (pr["true_bump"] < hi)).any()
                },
                "pos_mse_by_step": np.mean((pr["dp"] - pr["true_dp"]) ** 2, axis=(0, 2)).tolist(),
            }
            print(
                f"{name} {s}: {met} | blank image: bump {blank['bump']:.3g} pos {blank['pos']:.3g}",
                file=sys.stderr,
                flush=True,
            )

    any_pr = next(iter(preds.values()))
    bump_mean = float(data.normalization.bump_mean)
    for s in sets:
        tb = any_pr[s]["true_bump"]
        res[f"{s}_label"] = {
            "bump_variance": float(tb.var()),
            "constant_predictor_bump_mse": float(np.mean((tb - bump_mean) ** 2)),
            "constant_predictor_bump_mse_by_step": np.mean((tb - bump_mean) ** 2, axis=0).tolist(),
            "bump_fraction_by_band": {lab: float(((tb >= lo) & (tb < hi)).mean()) for lo, hi, lab in BANDS},
            "dp_mse_of_mean_predictor": float(
                np.mean((any_pr[s]["true_dp"] - np.asarray(data.normalization.dp_mean)) ** 2)
            ),
        }
        w = where_in_image(cam, any_pr[s]["true_positions"])
        res[f"{s}_label"]["true_position_in_image_by_step"] = {k: w[k].tolist() for k in ("inside", "below", "other")}
    # (b) crop alignment: Crop-LSTM's crop for step h is centred on its predicted P_{h-1}; compare with
    # where the true P_{h-1} projects (clamped the same way), in model-input pixels.
    if "crop_lstm" in preds:
        m = models["crop_lstm"][0]
        for s in sets:
            pr = preds["crop_lstm"][s]
            true_prev = np.concatenate(
                [np.zeros_like(pr["true_positions"][:, :1]), pr["true_positions"][:, :-1]], axis=1
            )
            with torch.no_grad():
                fmap = m.encode(
                    torch.zeros(1, 4, m.config.image_height, m.config.image_width), torch.zeros(1, m.config.state_dim)
                )["fmap"]
                n, H = true_prev.shape[:2]
                eye = torch.eye(3).expand(n * H, 3, 3)
                _, uv_t = m.crop({"fmap": fmap}, torch.from_numpy(true_prev.reshape(-1, 3)).float(), eye)
            uv_t = uv_t.numpy().reshape(n, H, 2)  # the crop centre the true pose would have given
            fm_h, fm_w = fmap.shape[-2:]
            px_per_cell = m.config.image_width / fm_w
            d_cells = np.linalg.norm(pr["crop_uv"] - uv_t, axis=-1) / px_per_cell
            res["models"]["crop_lstm"][s]["crop_vs_true_cells_by_step"] = d_cells.mean(0).tolist()
            res["models"]["crop_lstm"][s]["crop_same_cell_fraction_by_step"] = (d_cells < 0.5).mean(0).tolist()
            res["models"]["crop_lstm"][s]["crop_uv_mean_by_step"] = pr["crop_uv"].mean(0).tolist()
            res["models"]["crop_lstm"][s]["crop_uv_std_by_step"] = pr["crop_uv"].std(0).tolist()
            base = pr["crop_uv"][:, :1]  # the first crop: bottom centre, the robot's own origin
            res["models"]["crop_lstm"][s]["crop_moved_half_cell_fraction_by_step"] = (
                (np.linalg.norm(pr["crop_uv"] - base, axis=-1) / px_per_cell >= 0.5).mean(0).tolist()
            )
            res["models"]["crop_lstm"][s]["feature_map_cells"] = [int(fm_w), int(fm_h)]
            res["models"]["crop_lstm"][s]["true_crop_uv_mean_by_step"] = uv_t.mean(0).tolist()
        # How many distinct crop positions the feature map allows at all
        side = int(m.config.crop_cells)
        res["crop_positions_possible"] = (
            f"feature map {fm_w:d}x{fm_h:d} cells, window {m.config.crop_cells:.0f} cells: "
            f"centres on a {fm_w - side + 1:d}x{fm_h - side + 1:d} grid of cell positions"
        )

    # Paired block bootstrap over validation blocks (30 consecutive samples, as the split draws them):
    # Crop-LSTM minus each other model, per metric. Sampling noise only; seed-to-seed noise is not in it.
    if "crop_lstm" in preds:
        res["bootstrap"] = {}
        for s in sets:
            pc = preds["crop_lstm"][s]
            idx, epi = pc["index"], pc["episode"]
            brk = np.r_[True, (np.diff(idx) != 1) | (np.diff(epi) != 0)]
            run_id = np.cumsum(brk) - 1
            pos_in_run = np.arange(len(idx)) - np.flatnonzero(brk)[run_id]
            block = np.unique(run_id * 1000 + pos_in_run // 30, return_inverse=True)[1]
            nb = block.max() + 1
            brng = np.random.default_rng(1)
            draws = [np.bincount(brng.integers(0, nb, nb), minlength=nb)[block] for _ in range(args.boot)]

            def per_sample(pr, k):
                if k == "pos":
                    return ((pr["dp"] - pr["true_dp"]) ** 2).mean((1, 2))
                if k == "ori":
                    return ((pr["dr"] - pr["true_dr"]) ** 2).mean((1, 2))
                if k == "bump":
                    return ((pr["bump"] - pr["true_bump"]) ** 2).mean(1)
                return ((pr["positions"] - pr["true_positions"]) ** 2).mean((1, 2))

            for other in preds:
                if other == "crop_lstm":
                    continue
                po = preds[other][s]
                assert (po["index"] == idx).all()
                for k in ("pos", "ori", "bump", "traj"):
                    d = per_sample(pc, k) - per_sample(po, k)
                    ref = per_sample(po, k).mean()
                    boots = np.array([(w * d).sum() / w.sum() for w in draws])
                    lo, hi = np.percentile(boots, [2.5, 97.5])
                    res["bootstrap"].setdefault(s, {}).setdefault(other, {})[k] = {
                        "diff": float(d.mean()),
                        "rel": float(d.mean() / ref),
                        "ci95": [float(lo), float(hi)],
                        "rel_ci95": [float(lo / ref), float(hi / ref)],
                        "blocks": int(nb),
                    }
    (out / "analysis.json").write_text(json.dumps(res, indent=1))
    fig_preds = {k: v for k, v in preds.items() if k in args.fig_models} or preds
    plot_fig7(data, sets, fig_preds, cam, out / "fig7_trajectories.png")
    plot_bump_by_step(res, out / "bump_by_step.png")
    print(json.dumps({k: v for k, v in res.items() if k != "models"}, indent=1))
    return 0


def _pick(pr_test, pr_val, n_test=3, n_val=3):
    """Evenly spaced test samples, plus validation samples that turn or get bumpy."""
    nt = len(pr_test["index"])
    t = np.linspace(0, nt - 1, n_test).round().astype(int) if nt else np.zeros(0, int)
    P = pr_val["true_positions"]
    turn = np.abs(P[:, -1, 1])
    bumpy = pr_val["true_bump"].max(1)
    order_turn = np.argsort(-turn)
    order_bump = np.argsort(-bumpy)
    v = [order_turn[0], order_bump[0], order_turn[len(order_turn) // 4]][:n_val]
    return [("test", int(i)) for i in t] + [("val", int(i)) for i in v]


def plot_fig7(data, sets, preds, cam, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    any_pr = next(iter(preds.values()))
    picks = _pick(any_pr["test"], any_pr["val"])
    fig, axes = plt.subplots(2, 3, figsize=(15, 6.2))
    for ax, (s, i) in zip(axes.flat, picks):
        g = int(any_pr[s]["index"][i])
        k = int(np.searchsorted(data._starts, g, side="right") - 1)
        rgb = np.array(data._shard(k)["rgb"][g - int(data._starts[k])])
        ax.imshow(rgb, extent=(-0.5, cam.width - 0.5, cam.height - 0.5, -0.5))
        ax.set_xlim(-0.5, cam.width - 0.5)
        ax.set_ylim(cam.height + 25, -0.5)  # room below the image: points under its bottom edge
        ax.axhline(cam.height - 0.5, color="k", lw=0.8)

        def draw(P, color, label, marker="o", ls="-", ax=ax):
            uv, front = cam.project_base(P)
            uv = uv[front]
            ax.plot(uv[:, 0], uv[:, 1], ls, color=color, marker=marker, ms=3, lw=1.6, label=label)

        draw(any_pr[s]["true_positions"][i], "lime", "true", ls="-")
        for name, pr in preds.items():
            draw(pr[s]["positions"][i], COLORS.get(name, "k"), DISPLAY.get(name, name), marker=".", ls="--")
        if "crop_lstm" in preds:
            c = preds["crop_lstm"][s]["crop_uv"][i]
            ax.plot(c[:, 0], c[:, 1], "x", color="white", ms=6, mew=1.5, label="Crop-LSTM crop centres")
        tb = any_pr[s]["true_bump"][i]
        txt = f"{s} #{g}: true bump max {tb.max():.2f}"
        for name in ("crop_lstm", "badgr_modified"):
            if name in preds:
                txt += f", {DISPLAY[name].split('-')[-1]} {preds[name][s]['bump'][i].max():.2f}"
        ax.set_title(txt, fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    axes.flat[0].legend(fontsize=7, loc="upper left")
    fig.suptitle(
        "3 s trajectories (base_link, 0.3 s steps) projected into the 112x64 model input; "
        "the strip under the black line is outside the image",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_bump_by_step(res, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
    for ax, s in zip(axes, ("val", "test")):
        h = np.arange(1, 11)
        for name, r in res["models"].items():
            ax.plot(h, r[s]["bump_mse_by_step"], "-o", ms=3, color=COLORS.get(name, "k"), label=DISPLAY.get(name, name))
        ax.plot(h, res[f"{s}_label"]["constant_predictor_bump_mse_by_step"], "k:", label="constant (label mean)")
        ax.set_xlabel("step h (0.3 s)")
        ax.set_title(f"{s}: bumpiness MSE per step")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
