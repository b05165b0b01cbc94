"""The four Table 1 models: shapes, encode-once broadcasting, crop geometry, files."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from planner_synthetic import make_camera

from cropnav.planner.data import Normalization
from cropnav.planner.models import MODELS, CropLSTMConfig, build_model, load_model, save_model

TINY = {"image_width": 64, "image_height": 36, "hidden": 32, "image_embed": 32, "state_embed": 16, "action_embed": 8}
TINY_EXTRA = {"crop_image": {"patch_size": 16, "crop_embed": 16}, "crop_lstm": {"crop_channels": 8, "crop_embed": 16}}


def tiny(name, **kw):
    torch.manual_seed(0)
    return build_model(name, camera=make_camera(), **{**TINY, **TINY_EXTRA.get(name, {}), **kw})


def inputs(b=3, k=None, h=10, w=64, hh=36):
    g = torch.Generator().manual_seed(1)
    return (
        torch.randn(b, 4, hh, w, generator=g),
        torch.randn(b, 8, generator=g) * 0.3,
        torch.randn(k or b, h, 2, generator=g) * 0.5 + torch.tensor([1.0, 0.0]),
    )


@pytest.mark.parametrize("name", sorted(MODELS))
def test_shapes_and_sanity(name):
    m = tiny(name).eval()
    image, state, actions = inputs(b=3)
    with torch.no_grad():
        p = m(image, state, actions)
    assert p.dp.shape == (3, 10, 3) and p.dr.shape == (3, 10, 3) and p.bump.shape == (3, 10)
    assert p.positions.shape == (3, 10, 3) and p.rotations.shape == (3, 10, 3, 3)
    assert all(torch.isfinite(x).all() for x in (p.dp, p.dr, p.bump, p.positions))
    # Any horizon works (the planner may shorten it).
    with torch.no_grad():
        assert m(image, state, actions[:, :4]).dp.shape == (3, 4, 3)
    assert (p.crop_uv is not None) == name.startswith("crop")


@pytest.mark.parametrize("name", sorted(MODELS))
def test_encode_once_broadcast_equals_repeating_the_image(name):
    m = tiny(name).eval()
    # Non-trivial outputs: random last layers instead of the zero init.
    for head in (m.head_dp, m.head_dr, m.head_bump):
        torch.nn.init.normal_(head[-1].weight, std=0.5)
    image, state, actions = inputs(b=1, k=5)
    with torch.no_grad():
        once = m.rollout(m.encode(image, state), actions)
        rep = m(image.expand(5, -1, -1, -1), state.expand(5, -1), actions)
    for f in ("dp", "dr", "bump", "positions"):
        torch.testing.assert_close(getattr(once, f), getattr(rep, f), atol=1e-5, rtol=1e-5)
    assert not torch.allclose(once.positions[0], once.positions[1])  # the K sequences really differ


def straight_ahead(name, *, yaw_rate=0.0):
    """A model at its zero-initialised heads predicts the label means: 0.3 m ahead per step."""
    norm = Normalization(dp_mean=[0.3, 0.0, 0.0], dr_mean=[0.0, 0.0, yaw_rate])
    torch.manual_seed(0)
    extra = {"patch_size": 24} if name == "crop_image" else {}
    m = build_model(name, camera=make_camera(), normalization=norm, **extra).eval()  # 112 x 64 input
    image, state, actions = inputs(b=1, k=2, w=112, hh=64)
    with torch.no_grad():
        return m, m.rollout(m.encode(image, state), actions)


@pytest.mark.parametrize("name", ["crop_lstm", "crop_image"])
def test_crop_moves_up_the_image_as_the_robot_goes_forward(name):
    m, p = straight_ahead(name)
    torch.testing.assert_close(p.positions[0, :, 0], 0.3 * torch.arange(1, 11, dtype=torch.float32))
    v = p.crop_uv[0, :, 1]
    u = p.crop_uv[0, :, 0]
    w, h = m.config.image_width, m.config.image_height
    # Step 1 crops around the robot's own origin: the bottom centre.
    assert abs(u[0] - (w - 1) / 2) < 1e-4 and v[0] > h * 0.6
    assert torch.all(v[1:] <= v[:-1] + 1e-6) and v[-1] < v[0] - h * 0.15  # towards the horizon
    assert torch.all((u - (w - 1) / 2).abs() < 1e-3)  # straight ahead stays centred


def test_crop_follows_a_left_turn():
    _, p = straight_ahead("crop_lstm", yaw_rate=0.25)
    u = p.crop_uv[0, :, 0]
    assert u[-1] < u[0] - 5  # left in the world is left in the image
    assert p.positions[0, -1, 1] > 0.5


def test_crop_lstm_crops_reduced_channels_from_a_stride_16_map():
    m = tiny("crop_lstm", crop_channels=5)
    image, state, _ = inputs(b=2)
    enc = m.encode(image, state)
    assert enc["fmap"].shape == (2, 5, 3, 4)  # 36 x 64 input, output stride 16


def test_feature_crop_reads_the_cells_under_the_projected_point(monkeypatch):
    """One 1x1 bin of one cell: the crop is the reduced map (bilinearly) at the crop centre."""
    m = tiny("crop_lstm", crop_channels=3, crop_samples=1, crop_cells=1.0, sampling_ratio=1, crop_inside=False)
    m.crop_fc = torch.nn.Identity()
    fmap = torch.randn(2, 3, 3, 4)
    P, R = torch.zeros(3, 3), torch.eye(3).expand(3, 3, 3)
    # Cell (row 1, col 1) centre is pixel (23.5, 17.5) of the 64 x 36 input; (31.5, 17.5) is between cols 1 and 2.
    pix = torch.tensor([[23.5, 17.5], [31.5, 17.5], [7.5, 29.5]])
    monkeypatch.setattr(m, "crop_point_pixels", lambda P, R: pix)
    feats, uv = m.crop({"fmap": fmap[1:]}, P, R)  # one image broadcast to 3 rollouts
    torch.testing.assert_close(uv, pix)
    torch.testing.assert_close(feats[0], fmap[1, :, 1, 1])
    torch.testing.assert_close(feats[1], (fmap[1, :, 1, 1] + fmap[1, :, 1, 2]) / 2)
    torch.testing.assert_close(feats[2], fmap[1, :, 2, 0])
    # Batch = rollouts (training): rollout i reads image i.
    feats2, _ = m.crop({"fmap": fmap[[0, 1, 0]]}, P, R)
    torch.testing.assert_close(feats2[1], feats[1])
    torch.testing.assert_close(feats2[0], fmap[0, :, 1, 1])


def test_image_crop_is_the_patch_around_the_projected_point(monkeypatch):
    m = tiny("crop_image", patch_size=16, crop_inside=True)
    seen = []

    class Probe(torch.nn.Module):
        def forward(self, x):
            seen.append(x)
            return torch.zeros(x.shape[0], 576, 1, 1)

    m.encoder.backbone = Probe()
    image = torch.randn(1, 4, 36, 64)
    pix = torch.tensor([[19.5, 17.5], [0.0, 35.0]])  # the second is clamped so the patch stays inside
    monkeypatch.setattr(m, "crop_point_pixels", lambda P, R: pix)
    _, uv = m.crop({"image": image}, torch.zeros(2, 3), torch.eye(3).expand(2, 3, 3))
    patch = seen[0]
    assert patch.shape == (2, 4, 16, 16)
    torch.testing.assert_close(patch[0], image[0, :, 10:26, 12:28])
    torch.testing.assert_close(uv[1], torch.tensor([7.5, 27.5]))
    torch.testing.assert_close(patch[1], image[0, :, 20:36, 0:16])


def test_build_model_registry_and_config():
    m = build_model("crop_lstm", camera=make_camera(), crop_channels=16, hidden=64)
    assert isinstance(m.config, CropLSTMConfig) and m.config.crop_channels == 16 and m.name == "crop_lstm"
    assert m.reduce[0].out_channels == 16
    with pytest.raises(ValueError, match="unknown model"):
        build_model("nope", camera=make_camera())
    with pytest.raises(TypeError):
        build_model("badgr_original", camera=make_camera(), crop_channels=3)
    assert m.encoder.backbone[0][0].in_channels == 4  # RGB-D


@pytest.mark.parametrize("name", sorted(MODELS))
def test_save_load_round_trip_is_weights_only(name, tmp_path):
    norm = Normalization(dp_mean=[0.2, 0.0, 0.0], bump_std=3.0)
    m = build_model(name, camera=make_camera(), normalization=norm, **TINY, **TINY_EXTRA.get(name, {})).eval()
    path = tmp_path / "m.pt"
    save_model(path, m, metadata={"note": "test"})
    raw = torch.load(path, weights_only=True)
    assert raw["name"] == name and raw["metadata"] == {"note": "test"} and raw["config"]["image_width"] == 64
    back = load_model(path)
    assert not back.training
    assert dataclasses.asdict(back.config) == dataclasses.asdict(m.config)
    assert back.normalization == norm
    assert back.camera.fx == m.camera.fx
    image, state, actions = inputs(b=2)
    with torch.no_grad():
        torch.testing.assert_close(back(image, state, actions).positions, m(image, state, actions).positions)


def test_prepare_image_from_a_native_frame():
    import numpy as np

    m = tiny("crop_lstm")
    rgb = np.full((188, 336, 3), 255, np.uint8)
    depth = np.zeros((188, 336), np.float32)  # no return anywhere = far
    x = m.prepare_image(rgb, depth)
    assert x.shape == (1, 4, 36, 64)
    torch.testing.assert_close(x[0, :3], torch.full((3, 36, 64), 2.0))  # (1 - 0.5) / 0.25
    torch.testing.assert_close(x[0, 3], torch.ones(36, 64))
