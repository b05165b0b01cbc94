"""The planner's inference path (planner.models.fast) predicts what the readable rollout does.

``rollout`` (Algorithm 1, used for training) is the oracle; ``plan_rollout``
is what the planner calls. They must agree within 1e-4 on random models and
inputs (including crop settings the shipped models do not use) and on the
shipped weights.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from planner_synthetic import make_camera
from torchvision.ops import roi_align

from cropnav.planner import geometry
from cropnav.planner.data import rgbd_to_tensor
from cropnav.planner.models import build_model, fast, load_model
from cropnav.planner.planning import plan_step, torch_threads
from cropnav.planner.sampler import MPPI, SamplerConfig

WEIGHTS = Path(__file__).resolve().parent.parent / "planner" / "weights"
FIELDS = ("dp", "dr", "bump", "positions", "rotations")

torch.set_num_threads(1)  # as the other model tests (split_rollout's test asks for its threads)
TINY = {
    "image_width": 64,
    "image_height": 36,
    "hidden": 32,
    "image_embed": 32,
    "state_embed": 16,
    "action_embed": 8,
    "head_hidden": 16,
}


def _randomise(model, seed=0):
    """Weights that make every part matter: no zero-initialised heads, larger LSTM weights."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if "encoder.backbone" in name:
                continue
            p.copy_(torch.randn(p.shape, generator=g) * (0.6 / max(1, p.shape[-1]) ** 0.5 if p.dim() > 1 else 0.2))
    return model


def _actions(k, h, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(k, h, 2, generator=g) * torch.tensor([2.0, 0.8]) - torch.tensor([0.0, 0.4])


def _assert_same(ref, new, *, atol=1e-4, uv_atol=2e-3):
    for f in FIELDS:
        a, b = getattr(ref, f), getattr(new, f)
        assert a.shape == b.shape, f
        torch.testing.assert_close(b, a, atol=atol, rtol=1e-5, msg=lambda m, f=f: f"{f}: {m}")
    if ref.crop_uv is not None:
        # pixels: the projection magnifies the positions' rounding (depth near z_min)
        torch.testing.assert_close(new.crop_uv, ref.crop_uv, atol=uv_atol, rtol=1e-5)


def _compare(model, *, k=97, h=10, seed=0, image_scale=1.0):
    model.eval()
    c = model.config
    g = torch.Generator().manual_seed(seed)
    image = torch.randn(1, 4, c.image_height, c.image_width, generator=g) * image_scale
    state = torch.randn(1, c.state_dim, generator=g) * 0.5
    actions = _actions(k, h, seed + 1)
    with torch.no_grad():
        enc = model.encode(image, state)
        ref = model.rollout(enc, actions)
    with torch.inference_mode():
        new = model.plan_rollout(enc, actions)
    _assert_same(ref, new)
    return ref, new


@pytest.mark.parametrize(
    "config",
    [
        {},
        {"crop_inside": False},
        {"crop_offset": (0.3, -0.1, -0.2)},
        {"crop_samples": 1, "crop_cells": 1.0, "sampling_ratio": 1},
        {"crop_samples": 3, "crop_cells": 3.0, "sampling_ratio": 0},
        {"crop_samples": 2, "crop_cells": 1.5, "sampling_ratio": 3, "crop_inside": False},
        {"z_min": 0.5, "crop_channels": 5, "crop_embed": 12},
    ],
)
def test_crop_lstm_fast_rollout_equals_the_reference_on_random_models(config):
    torch.manual_seed(0)
    m = _randomise(
        build_model("crop_lstm", camera=make_camera(), **{**TINY, "crop_channels": 8, "crop_embed": 16, **config})
    )
    ref, new = _compare(m)
    assert not torch.allclose(ref.positions[0], ref.positions[1])  # the samples really differ
    assert ref.crop_uv[:, 1:].std() > 0.5  # and so do their crops
    # Crop(P) itself, against crop_fc(roi_align(...)), at poses all over the image and beyond it
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        enc = m.encode(torch.randn(1, 4, 36, 64, generator=g) * 3, torch.zeros(1, 8))
        enc["fmap"] = enc["fmap"] + torch.rand(enc["fmap"].shape, generator=g)  # every cell differs
        n = 400
        P = torch.rand(n, 3, generator=g) * torch.tensor([12.0, 12.0, 1.0]) - torch.tensor([1.0, 6.0, 0.5])
        R = geometry.so3_exp_torch(torch.randn(n, 3, generator=g) * 0.3)
        want, want_uv = m.crop(enc, P, R)
        crop = fast.FeatureCrop(m, enc["fmap"][0])
        got = torch.empty(want.shape[1], n)
        got_uv = crop(P, R, out=got)
    torch.testing.assert_close(got.t(), want, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(got_uv, want_uv, atol=1e-4, rtol=1e-6)
    assert (want.std(0) > 0.02).sum() >= 4  # the crops differ between the poses


@pytest.mark.parametrize("name", ["badgr_modified", "badgr_original"])
@pytest.mark.parametrize("h", [1, 4, 10])
def test_badgr_fast_rollout_equals_the_reference_on_random_models(name, h):
    torch.manual_seed(0)
    m = _randomise(build_model(name, camera=make_camera(), **TINY))
    ref, _ = _compare(m, h=h, k=33)
    assert ref.bump.std() > 0


def test_fast_rollout_at_full_size_and_any_horizon():
    torch.manual_seed(0)
    m = _randomise(build_model("crop_lstm", camera=make_camera()))  # the shipped sizes, 112 x 64
    for h in (1, 3, 10, 14):
        _compare(m, k=64, h=h, seed=h)


@pytest.mark.parametrize("name", ["crop_lstm", "badgr_modified"])
def test_fast_rollout_equals_the_reference_on_the_shipped_weights(name):
    m = load_model(WEIGHTS / f"{name}.pt")
    frames = dict(np.load(WEIGHTS / "sample_frames.npz"))
    images = rgbd_to_tensor(frames["rgb"], frames["depth_mm"], norm=m.normalization)
    for i in range(images.shape[0]):  # four recorded frames with their states, K random sequences each
        actions = torch.cat([torch.from_numpy(frames["actions"]), _actions(124, 10, seed=5 + i)])
        with torch.inference_mode():
            enc = m.encode(images[i : i + 1], torch.from_numpy(frames["state"][i : i + 1]))
            ref = m.rollout(enc, actions)
            new = m.plan_rollout(enc, actions)
        _assert_same(ref, new)
    # and through the planner: the same costs and the same choice
    outs = [
        plan_step(
            _Using(m, roll),
            image=images[2:3],
            state=frames["state"][2],
            goal=[12.0, 1.5, 0.0],
            sampler=MPPI(SamplerConfig(num_samples=256), seed=0),
        )
        for roll in (m.rollout, m.plan_rollout)
    ]
    torch.testing.assert_close(outs[1].total, outs[0].total, atol=1e-3, rtol=1e-5)
    assert outs[1].chosen == outs[0].chosen


class _Using:
    """The model, with plan_rollout replaced by ``roll`` (plan_step on either path)."""

    def __init__(self, model, roll):
        self.model, self.plan_rollout = model, roll

    def encode(self, image, state):
        return self.model.encode(image, state)


def test_the_planner_uses_the_fast_path_and_other_cases_fall_back(monkeypatch):
    torch.manual_seed(0)
    m = build_model("crop_lstm", camera=make_camera(), **TINY, crop_channels=8, crop_embed=16).eval()
    calls = []
    real = fast.crop_lstm_rollout
    monkeypatch.setattr(fast, "crop_lstm_rollout", lambda *a: calls.append(1) or real(*a))
    image = torch.randn(1, 4, 36, 64)
    out = plan_step(
        m, image=image, state=np.zeros(8), goal=[5.0, 0.0, 0.0], sampler=MPPI(SamplerConfig(num_samples=16), seed=0)
    )
    assert calls == [1] and out.positions.shape == (16, 10, 3)
    # one encoding per sequence (training's batch), or gradients: the reference rollout
    enc = m.encode(image.expand(3, -1, -1, -1), torch.zeros(3, 8))
    m.plan_rollout(enc, _actions(3, 10))
    enc1 = m.encode(image, torch.zeros(1, 8))
    p = m.plan_rollout(enc1, _actions(2, 10))
    assert calls == [1] and p.positions.requires_grad


def test_the_crop_weights_are_roi_align():
    """One axis of the bilinear crop against torchvision's roi_align on a map that varies along x only."""
    for cells, samples, ratio in ((2.0, 2, 2), (1.0, 1, 1), (3.0, 2, 0), (1.5, 3, 2)):
        cfg = type("C", (), {"crop_cells": cells, "crop_samples": samples, "sampling_ratio": ratio})
        offsets = fast.crop_axis_offsets(cfg)
        wf = 7
        centres = torch.linspace(-1.6, wf + 0.6, 41)
        w = fast.crop_axis_weights(centres.expand(wf, -1), offsets, torch.arange(wf), torch.full((wf,), wf))
        w = w / offsets.shape[1]  # (S, wf, N): the bins' means
        fmap = torch.eye(wf)[None, :, None, :].expand(1, wf, 3, wf).contiguous()  # channel j = 1 at column j
        half = cells / 2
        boxes = torch.stack(
            [
                torch.zeros_like(centres),
                centres + 0.5 - half,
                torch.full_like(centres, 1.0 - half),
                centres + 0.5 + half,
                torch.full_like(centres, 1.0 + half),
            ],
            dim=1,
        )
        ref = roi_align(fmap, boxes, output_size=samples, spatial_scale=1.0, sampling_ratio=ratio, aligned=True)
        # ref (N, wf, S, S): weight of column j in bin x, any bin row (the map is constant along y inside)
        torch.testing.assert_close(w.permute(2, 1, 0), ref[:, :, samples // 2, :], atol=1e-6, rtol=0)


def test_threads_split_the_samples_and_give_the_same_prediction():
    torch.manual_seed(0)
    m = _randomise(build_model("crop_lstm", camera=make_camera(), **TINY, crop_channels=8, crop_embed=16)).eval()
    image, state = torch.randn(1, 4, 36, 64), torch.randn(1, 8) * 0.3
    actions = _actions(3 * fast.MIN_PART + 5, 6)
    threads = torch.get_num_threads()
    with torch.inference_mode():
        enc = m.encode(image, state)
        ref = m.rollout(enc, actions)
        one = fast.split_rollout(fast.crop_lstm_rollout, m, enc, actions, threads=1)
        three = fast.split_rollout(fast.crop_lstm_rollout, m, enc, actions, threads=3)
    assert torch.get_num_threads() == threads  # the caller's setting is back
    _assert_same(ref, three)
    for f in FIELDS + ("crop_uv",):
        torch.testing.assert_close(getattr(three, f), getattr(one, f), atol=1e-5, rtol=1e-5)
    with torch_threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == threads
