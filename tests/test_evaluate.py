"""Offline evaluation (`cropnav eval offline`, planner/evaluate.py) and the training budget options, on a tiny synthetic data set."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from planner_synthetic import write_synthetic_dataset

from cropnav.planner.data import ShardDataset, split_indices
from cropnav.planner.evaluate import aggregate, main, markdown_table1, predict, run_split, split_metrics
from cropnav.planner.models import build_model
from cropnav.planner.train import main as train_main
from cropnav.planner.train import subsample

TINY = ["hidden=16", "image_embed=16", "state_embed=8", "action_embed=8", "head_hidden=16"]


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("data") / "ds", episodes=2, duration=12.0)


@pytest.fixture(scope="module")
def runs(dataset_dir, tmp_path_factory):
    """Two seeds of badgr_original and one crop_lstm, one short epoch each, through `cropnav train`."""
    root = tmp_path_factory.mktemp("runs")
    out = {}
    for name, seed, extra in (
        ("badgr_original", 0, []),
        ("badgr_original", 1, []),
        ("crop_lstm", 0, ["crop_channels=4", "crop_embed=8"]),
    ):
        run = root / f"{name}_{seed}"
        args = [
            "--model",
            name,
            "--data",
            str(dataset_dir),
            "--out",
            str(run),
            "--epochs",
            "1",
            "--batch-size",
            "8",
            "--max-steps",
            "2",
            "--seed",
            str(seed),
            "--no-progress",
            "--device",
            "cpu",
            "--max-val-samples",
            "8",
            "--eval-max-samples",
            "4",
            "--set",
            *TINY,
            *extra,
        ]
        assert train_main(args) == 0
        out[(name, seed)] = run / "model.pt"
    return out


def test_run_split_is_the_one_train_used(dataset_dir, runs):
    data = ShardDataset(dataset_dir)
    ref = split_indices(data.episodes(), test_episodes=[1], seed=0)
    for (_, seed), path in runs.items():
        # every --seed of a study is validated on the same samples: the split has its own seed, 0 by default
        split, info = run_split(data, path.parent)
        assert info == {"test_episodes": [1], "seed": 0, "val_fraction": 0.2}
        for k in ("train", "val", "test"):
            np.testing.assert_array_equal(split[k], ref[k])
        recorded = json.loads((path.parent / "split.json").read_text())
        assert recorded["used_val"] == 8 and recorded["val"] == len(ref["val"])
        assert recorded["seed"] == seed and recorded["split_seed"] == 0
    # No run folder: cropnav train's defaults (last episode held out, seed 0).
    split, info = run_split(data, None)
    assert info["test_episodes"] == [1] and info["seed"] == 0


def test_split_seed_draws_another_split_and_old_runs_keep_theirs(dataset_dir, tmp_path):
    data = ShardDataset(dataset_dir)
    run = tmp_path / "run"
    args = ["--model", "badgr_original", "--data", str(dataset_dir), "--out", str(run), "--epochs", "0"]
    assert train_main([*args, "--split-seed", "1", "--no-progress", "--device", "cpu", "--set", *TINY]) == 0
    split, info = run_split(data, run)
    ref1 = split_indices(data.episodes(), test_episodes=[1], seed=1)
    np.testing.assert_array_equal(split["val"], ref1["val"])
    assert not np.array_equal(ref1["val"], split_indices(data.episodes(), test_episodes=[1], seed=0)["val"])
    # a run from before --split-seed recorded only its seed, which then drew its split
    recorded = json.loads((run / "split.json").read_text())
    del recorded["split_seed"]
    (run / "split.json").write_text(json.dumps({**recorded, "seed": 1}))
    np.testing.assert_array_equal(run_split(data, run)[0]["val"], ref1["val"])


def test_metrics_are_the_si_mses_of_the_loss(dataset_dir):
    data = ShardDataset(dataset_dir)
    torch.manual_seed(0)
    model = build_model(
        "badgr_modified",
        camera=data.camera,
        normalization=data.normalization,
        image_width=64,
        image_height=36,
        hidden=16,
        image_embed=16,
    )
    sub = data.subset(range(10))
    pr = predict(model, sub, batch_size=4)
    assert (
        pr["dp"].shape == (10, 10, 3) and pr["true_bump"].shape == (10, 10) and pr["index"].tolist() == list(range(10))
    )
    m = split_metrics(pr)
    from cropnav.planner.train import evaluate

    ref = evaluate(model, sub, batch_size=10)
    for k in ("pos", "ori", "bump", "traj"):
        assert m[k] == pytest.approx(ref[k], rel=1e-5)
    # Perfect predictions: zero error.
    perfect = {k: pr[f"true_{k}"] for k in ("dp", "dr", "bump", "positions")}
    perfect.update({f"true_{k}": v for k, v in perfect.items()})
    assert all(v == 0 for k, v in split_metrics(perfect).items() if k != "n")


def test_aggregate_and_markdown(runs):
    recs = [
        {
            "model": "crop_lstm",
            "file": "a",
            "metrics": {"val": {"pos": 1.0, "ori": 2.0, "bump": 3.0, "traj": 4.0, "fde": 0.5, "n": 5, "of": 5}},
        },
        {
            "model": "badgr_original",
            "file": "b",
            "metrics": {"val": {"pos": 2.0, "ori": 1.0, "bump": 3.0, "traj": 4.0, "fde": 0.5, "n": 5, "of": 5}},
        },
        {
            "model": "badgr_original",
            "file": "c",
            "metrics": {"val": {"pos": 4.0, "ori": 1.0, "bump": 5.0, "traj": 4.0, "fde": 0.5, "n": 5, "of": 5}},
        },
    ]
    agg = aggregate(recs)
    assert agg["badgr_original"]["runs"] == 2
    assert agg["badgr_original"]["splits"]["val"]["pos"] == {"mean": 3.0, "std": pytest.approx(np.sqrt(2))}
    md = markdown_table1(agg)
    lines = md.splitlines()
    assert lines[2].startswith("| BADGR-Original | 2 |") and lines[3].startswith("| Crop-LSTM | 1 |")  # paper order
    assert "3 ± 1.4" in lines[2] and "**1**" in lines[3]  # mean ± std; the best position MSE in bold


def test_cli_offline_writes_table_and_plan_times(dataset_dir, runs, tmp_path, capsys):
    out = tmp_path / "t1.md"
    models = [str(p) for p in runs.values()]
    assert (
        main(
            [
                "--data",
                str(dataset_dir),
                "--models",
                *models,
                "--out",
                str(out),
                "--max-samples",
                "train=12",
                "--ks",
                "8",
                "--repeats",
                "1",
                "--threads",
                "1",
            ]
        )
        == 0
    )
    text = out.read_text()
    assert "| BADGR-Original | 2 |" in text and "| Crop-LSTM | 1 |" in text and "K = 8" in text
    assert "train 12 of" in text
    js = json.loads(out.with_suffix(".json").read_text())
    assert len(js["records"]) == 3 and {r["K"] for r in js["plan_times"]["rows"]} == {8}
    for r in js["records"]:
        for s in ("train", "val", "test"):
            assert np.isfinite([r["metrics"][s][k] for k in ("pos", "ori", "bump", "traj", "fde")]).all()
    assert main(["nav"]) == 2 and "robot_agent" in capsys.readouterr().err
    assert main(["offline", "--data", str(dataset_dir), "--models", str(tmp_path / "none.pt")]) == 2
    # A data set the run was not trained on (other split counts) is refused.
    other = write_synthetic_dataset(tmp_path / "other", episodes=2, duration=6.0)
    with pytest.raises(ValueError, match="split.json"):
        main(["offline", "--data", str(other), "--models", models[0], "--ks"])


def test_train_time_budget_and_sample_caps(dataset_dir, tmp_path):
    run = tmp_path / "budget"
    args = [
        "--model",
        "badgr_original",
        "--data",
        str(dataset_dir),
        "--out",
        str(run),
        "--epochs",
        "50",
        "--batch-size",
        "4",
        "--no-progress",
        "--device",
        "cpu",
        "--max-train-samples",
        "16",
        "--time-budget",
        "0.001",
        "--set",
        *TINY,
    ]  # 0.06 s: stops within the first epoch
    assert train_main(args) == 0
    import csv

    rows = list(csv.DictReader(open(run / "metrics.csv")))
    assert len(rows) == 1 and int(rows[0]["steps"]) < 4
    assert json.loads((run / "split.json").read_text())["used_train"] == 16
    idx = np.arange(100)
    assert subsample(idx, None) is idx or (subsample(idx, None) == idx).all()
    s = subsample(idx, 10, seed=3)
    assert len(s) == 10 and (np.diff(s) > 0).all() and (s == subsample(idx, 10, seed=3)).all()
