"""The shipped weights (planner/weights/*.pt): they load, predict sane shapes, and have learned to drive forward."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from cropnav.planner.data import rgbd_to_tensor
from cropnav.planner.models import load_model

WEIGHTS = Path(__file__).resolve().parents[1] / "planner" / "weights"
SHIPPED = {"crop_lstm": WEIGHTS / "crop_lstm.pt", "badgr_modified": WEIGHTS / "badgr_modified.pt"}
H = 10


@pytest.fixture(scope="module")
def frames():
    """Four dataset samples at model resolution (two from the held-out test episode, a calm and a bumpy val one)."""
    return dict(np.load(WEIGHTS / "sample_frames.npz"))


@pytest.fixture(scope="module", params=sorted(SHIPPED))
def model(request):
    path = SHIPPED[request.param]
    assert path.exists(), f"{path} is missing"
    assert path.stat().st_size < 10e6, f"{path} is {path.stat().st_size / 1e6:.1f} MB"
    torch.set_num_threads(1)
    m = load_model(path)  # torch.load(weights_only=True) inside
    assert m.name == request.param and not m.training
    return m


def _images(model, frames):
    return rgbd_to_tensor(frames["rgb"], frames["depth_mm"], norm=model.normalization)


def test_card_and_camera(model):
    card = (WEIGHTS / f"{model.name}.md").read_text()
    assert "cropnav train" in card and "cropnav dataset build" in card
    assert (model.config.image_width, model.config.image_height) == (112, 64)
    from cropnav.robot_agent.sim.car import CarParams, camera_model

    sim = camera_model(CarParams())  # trained on the simulator's camera
    assert (model.camera.width, model.camera.height) == (sim.width, sim.height)
    np.testing.assert_allclose(model.camera.K, sim.K)
    np.testing.assert_allclose(model.camera.T_base_camera, sim.T_base_camera, atol=1e-9)


@torch.no_grad()
def test_predicts_finite_outputs_of_the_right_shapes(model, frames):
    img = _images(model, frames)
    n = img.shape[0]
    assert img.shape == (n, 4, 64, 112)
    p = model(img, torch.from_numpy(frames["state"]), torch.from_numpy(frames["actions"]))
    assert p.dp.shape == (n, H, 3) and p.dr.shape == (n, H, 3) and p.bump.shape == (n, H)
    assert p.positions.shape == (n, H, 3) and p.rotations.shape == (n, H, 3, 3)
    for t in (p.dp, p.dr, p.bump, p.positions, p.rotations):
        assert torch.isfinite(t).all()
    # Planning: one image, K sequences.
    enc = model.encode(img[:1], torch.from_numpy(frames["state"][:1]))
    q = model.rollout(enc, torch.rand(64, H, 2) * torch.tensor([2.0, 0.8]) - torch.tensor([0.0, 0.4]))
    assert q.positions.shape == (64, H, 3) and torch.isfinite(q.positions).all()
    # Better than knowing nothing: the trajectory error on these samples beats "the mean step, straight ahead".
    err = ((p.positions - torch.from_numpy(frames["positions"])) ** 2).mean()
    mean_dp = model.dp_mean.expand(n, H, 3)
    from cropnav.planner.geometry import integrate_deltas_torch

    naive, _ = integrate_deltas_torch(mean_dp, torch.zeros(n, H, 3))
    assert err < ((naive - torch.from_numpy(frames["positions"])) ** 2).mean()


@torch.no_grad()
@pytest.mark.parametrize("speed", [0.8, 1.5])
def test_straight_constant_speed_goes_forward_at_that_speed(model, frames, speed):
    img = _images(model, frames)[2:3]  # the calm validation frame: the road ahead
    state = torch.zeros(1, model.config.state_dim)
    state[0, 0] = speed  # already rolling at the commanded speed
    actions = torch.tensor([[speed, 0.0]]).repeat(H, 1)[None]
    p = model(img, state, actions)
    x = p.positions[0, :, 0]
    assert (torch.diff(x) > 0).all(), x
    step = p.dp[0, :, 0]
    expected = speed * 0.3
    assert (step > 0.6 * expected).all() and (step < 1.35 * expected).all(), (step, expected)
    assert abs(float(p.positions[0, -1, 1])) < 0.15 * float(x[-1]), p.positions[0, -1]


@torch.no_grad()
def test_steering_turns_the_right_way(model, frames):
    img = _images(model, frames)[2:3].repeat(2, 1, 1, 1)
    state = torch.zeros(2, model.config.state_dim)
    state[:, 0] = 1.0
    actions = torch.zeros(2, H, 2)
    actions[..., 0] = 1.0
    actions[0, :, 1], actions[1, :, 1] = 0.3, -0.3  # ROS: positive steering turns left (+y)
    p = model(img, state, actions)
    assert p.positions[0, -1, 1] > 0.2 and p.positions[1, -1, 1] < -0.2, p.positions[:, -1]
    assert p.dr[0, :, 2].mean() > 0 > p.dr[1, :, 2].mean()
