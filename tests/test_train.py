"""Data set files, splits, Eq. 1 training, checkpoints/resume and the CLI, on tiny synthetic data."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch
from planner_synthetic import make_camera, write_synthetic_dataset

from cropnav.planner.data import (
    Normalization,
    ShardDataset,
    ShardWriter,
    estimate_normalization,
    resize_rgbd,
    rgbd_to_tensor,
    split_indices,
)
from cropnav.planner.models import MODELS, build_model, load_model
from cropnav.planner.train import TrainConfig, eq1_loss, evaluate, load_checkpoint, main, train

TINY = {"image_width": 64, "image_height": 36, "hidden": 32, "image_embed": 32, "state_embed": 16, "action_embed": 8}
EXTRA = {"crop_image": {"patch_size": 16, "crop_embed": 16}, "crop_lstm": {"crop_channels": 8, "crop_embed": 16}}


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("data") / "ds", episodes=2, duration=10.0)


def tiny_model(name, data, seed=0):
    torch.manual_seed(seed)
    return build_model(name, camera=data.camera, normalization=data.normalization, **TINY, **EXTRA.get(name, {}))


def quiet(**kw):
    return TrainConfig(progress=False, batch_size=8, **kw)


def test_writer_and_dataset_round_trip(tmp_path):
    cam = make_camera()
    rng = np.random.default_rng(0)
    recs = []
    with ShardWriter(tmp_path / "d", image_width=8, image_height=6, camera=cam, shard_size=3) as w:
        for i in range(7):
            r = {
                "rgb": rng.integers(0, 255, (6, 8, 3), dtype=np.uint8),
                "depth_mm": rng.integers(1, 9000, (6, 8)).astype(np.uint16),
                "state": rng.normal(size=8),
                "actions": rng.normal(size=(10, 2)),
                "dp": rng.normal(size=(10, 3)),
                "dr": rng.normal(size=(10, 3)),
                "bump": rng.random(10),
                "episode": i // 4,
                "stamp": 0.1 * i,
            }
            w.add(r)
            recs.append(r)
        assert w.count == 7
    info = json.loads((tmp_path / "d" / "index.json").read_text())
    assert info["count"] == 7 and [s["count"] for s in info["shards"]] == [3, 3, 1]
    assert info["episodes"] == {"0": 4, "1": 3} and info["camera"]["width"] == 336
    np.testing.assert_allclose(info["stats"]["state"]["mean"], np.mean([r["state"] for r in recs], 0), atol=1e-6)
    ds = ShardDataset(tmp_path / "d")
    assert len(ds) == 7 and ds.image_size == (8, 6)
    s = ds[4]
    for k in ("state", "actions", "dp", "dr", "bump"):
        np.testing.assert_allclose(s[k].numpy(), recs[4][k], atol=1e-6)
    np.testing.assert_allclose(
        s["image"].numpy(), rgbd_to_tensor(recs[4]["rgb"], recs[4]["depth_mm"], norm=ds.normalization).numpy()
    )
    assert int(s["episode"]) == 1 and int(s["index"]) == 4
    assert isinstance(ds._shard(1)["rgb"], np.memmap)  # streamed, not loaded
    import pickle

    assert len(pickle.dumps(ds)) < 20_000  # DataLoader workers get paths, not mapped shards
    np.testing.assert_allclose(pickle.loads(pickle.dumps(ds))[4]["dp"].numpy(), recs[4]["dp"], atol=1e-6)
    sub = ds.subset([6, 0])
    assert int(sub[0]["index"]) == 6 and sub.episodes().tolist() == [1, 0]
    with pytest.raises(FileExistsError):
        ShardWriter(tmp_path / "d", image_width=8, image_height=6, camera=cam)
    with pytest.raises(ValueError, match="resize"):
        ShardWriter(tmp_path / "e", image_width=8, image_height=6, camera=cam).add(
            {**recs[0], "rgb": np.zeros((5, 8, 3), np.uint8)}
        )


def test_resize_and_normalise_rgbd():
    rgb = np.zeros((188, 336, 3), np.uint8)
    rgb[:, :168] = 255
    depth = np.full((188, 336), 2.0, np.float32)
    depth[:94] = 0.0  # sky: no return
    small, dmm = resize_rgbd(rgb, depth, width=112, height=64, depth_max=10.0)
    assert small.shape == (64, 112, 3) and dmm.dtype == np.uint16
    assert small[0, 0, 0] == 255 and small[0, -1, 0] == 0
    assert dmm[-1, 0] == 2000 and dmm[0, 0] == 10000
    x = rgbd_to_tensor(small, dmm, norm=Normalization())
    assert x.shape == (4, 64, 112) and x[3].min() >= -1 and x[3].max() <= 1


def test_split_holds_out_episodes_and_splits_by_blocks():
    episodes = np.repeat([0, 1, 2], [100, 80, 60])
    sp = split_indices(episodes, test_episodes=[2], val_fraction=0.2, block=10, seed=3)
    assert set(episodes[sp["test"]]) == {2} and len(sp["test"]) == 60
    assert not set(sp["train"]) & set(sp["val"])
    assert len(sp["train"]) + len(sp["val"]) + len(sp["test"]) == 240
    assert len(sp["val"]) == 40  # 20 % of the 18 blocks, rounded: 4 blocks of 10
    starts = sp["val"][np.r_[0, np.flatnonzero(np.diff(sp["val"]) > 1) + 1]]
    assert all(s % 10 == 0 for s in starts)  # whole blocks


def test_estimate_normalization_matches_writer_stats(dataset_dir):
    ds = ShardDataset(dataset_dir)
    est = estimate_normalization(ds, max_samples=10_000)
    np.testing.assert_allclose(est.dp_mean, ds.normalization.dp_mean, atol=1e-5)
    np.testing.assert_allclose(est.bump_std, ds.normalization.bump_std, rtol=1e-4)


@pytest.mark.parametrize("name", sorted(MODELS))
def test_loss_goes_down_on_a_tiny_batch(name, dataset_dir):
    data = ShardDataset(dataset_dir)
    model = tiny_model(name, data)
    batch = torch.utils.data.default_collate([data[i] for i in range(0, 80, 10)])
    # The first 5 of the 10 steps keep it quick (crop_image runs MobileNet once per step).
    batch = {k: (v[:, :5] if k in ("actions", "dp", "dr", "bump", "positions") else v) for k, v in batch.items()}
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    losses = []
    for _ in range(15):
        pred = model(batch["image"], batch["state"], batch["actions"])
        loss, _ = eq1_loss(pred, batch, model=model, alpha=(1, 1, 1))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.6 * losses[0], losses


def test_eq1_alpha_weights_events(dataset_dir):
    data = ShardDataset(dataset_dir)
    model = tiny_model("badgr_original", data).eval()
    batch = torch.utils.data.default_collate([data[i] for i in range(4)])
    with torch.no_grad():
        pred = model(batch["image"], batch["state"], batch["actions"])
        l_pos, mse = eq1_loss(pred, batch, model=model, alpha=(1, 0, 0), normalise=False)
        l_all, _ = eq1_loss(pred, batch, model=model, alpha=(1, 2, 3), normalise=False)
    torch.testing.assert_close(l_pos, mse["pos"])
    torch.testing.assert_close(l_all, mse["pos"] + 2 * mse["ori"] + 3 * mse["bump"])


def test_train_writes_run_folder_and_resume_continues_identically(dataset_dir, tmp_path):
    data = ShardDataset(dataset_dir)
    sp = split_indices(data.episodes(), test_episodes=[1], seed=0)
    tr, va = data.subset(sp["train"]), data.subset(sp["val"])
    cfg = dict(max_steps_per_epoch=3, seed=7, lr=2e-3)

    straight = tiny_model("crop_lstm", data)
    hist = train(model=straight, train_set=tr, val_set=va, out_dir=tmp_path / "a", config=quiet(epochs=2, **cfg))
    assert [h["epoch"] for h in hist] == [1, 2]
    rows = list(csv.DictReader(open(tmp_path / "a" / "metrics.csv")))
    assert len(rows) == 2 and {"train_loss", "val_loss", "val_pos", "val_ori", "val_bump"} <= set(rows[0])
    assert (tmp_path / "a" / "loss.png").stat().st_size > 1000
    assert sorted(p.name for p in (tmp_path / "a" / "checkpoints").iterdir()) == ["epoch_001.pt", "epoch_002.pt"]
    assert load_model(tmp_path / "a" / "model.pt").name == "crop_lstm"

    # Interrupted after epoch 1, then resumed: same weights as the straight run.
    first = tiny_model("crop_lstm", data)
    train(model=first, train_set=tr, val_set=va, out_dir=tmp_path / "b", config=quiet(epochs=1, **cfg))
    ck = load_checkpoint(tmp_path / "b" / "last.pt")
    assert ck["epoch"] == 1
    for k, v in first.state_dict().items():
        torch.testing.assert_close(ck["model"]["state_dict"][k], v, rtol=0, atol=0)
    resumed = tiny_model("crop_lstm", data, seed=123)  # different init: everything must come from the file
    hist_b = train(
        model=resumed,
        train_set=tr,
        val_set=va,
        out_dir=tmp_path / "b",
        config=quiet(epochs=2, **cfg),
        resume=tmp_path / "b" / "last.pt",
    )
    assert [h["epoch"] for h in hist_b] == [1, 2]
    for (k, v), (_, w) in zip(straight.state_dict().items(), resumed.state_dict().items()):
        torch.testing.assert_close(v, w, rtol=0, atol=0, msg=k)
    assert hist_b[1]["train_loss"] == hist[1]["train_loss"]


def test_evaluate_reports_table1_row(dataset_dir):
    data = ShardDataset(dataset_dir)
    model = tiny_model("badgr_modified", data)
    r = evaluate(model, data.subset(range(16)), batch_size=8)
    assert set(r) == {"loss", "pos", "ori", "bump", "traj"} and all(np.isfinite(list(r.values())))
    assert model.training  # restored


def test_cli_trains_evaluates_and_resumes(dataset_dir, tmp_path):
    args = [
        "--model",
        "badgr_original",
        "--data",
        str(dataset_dir),
        "--out",
        str(tmp_path / "run"),
        "--epochs",
        "1",
        "--batch-size",
        "8",
        "--max-steps",
        "2",
        "--no-progress",
        "--device",
        "cpu",
        "--set",
        "hidden=16",
        "image_embed=16",
    ]
    assert main(args) == 0
    table = json.loads((tmp_path / "run" / "eval.json").read_text())
    assert {"train", "val", "test"} <= set(table) and table["model"] == "badgr_original"
    assert json.loads((tmp_path / "run" / "split.json").read_text())["test_episodes"] == [1]
    args[args.index("--epochs") + 1] = "2"
    assert main(args + ["--resume"]) == 0
    rows = list(csv.DictReader(open(tmp_path / "run" / "metrics.csv")))
    assert [r["epoch"] for r in rows] == ["1", "2"]
    assert (
        main(["--data", str(dataset_dir), "--out", str(tmp_path / "x"), "--set", "image_width=99", "--no-progress"])
        == 2
    )


def test_cli_uses_the_data_sets_declared_test_split(dataset_dir, tmp_path):
    import shutil

    ds = tmp_path / "ds"
    shutil.copytree(dataset_dir, ds)
    info = json.loads((ds / "index.json").read_text())
    info["metadata"]["split"] = {"test_episodes": [0]}
    (ds / "index.json").write_text(json.dumps(info))
    assert (
        main(
            [
                "--model",
                "badgr_original",
                "--data",
                str(ds),
                "--out",
                str(tmp_path / "r"),
                "--epochs",
                "0",
                "--no-progress",
                "--set",
                "hidden=16",
                "image_embed=16",
            ]
        )
        == 0
    )
    assert json.loads((tmp_path / "r" / "split.json").read_text())["test_episodes"] == [0]
    assert (tmp_path / "r" / "model.pt").exists()
