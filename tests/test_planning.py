"""The planning step: sampler, Eq. 4 cost, argmin, MPPI update, the kinematic bicycle."""

import math

import numpy as np
import pytest
import torch

from cropnav.planner.bicycle import KinematicBicycle
from cropnav.planner.cost import COST_NAMES, CostWeights, trajectory_costs
from cropnav.planner.models.common import Prediction
from cropnav.planner.planning import choose, plan_step
from cropnav.planner.sampler import MPPI, RandomShooting, SamplerConfig, hold_pattern, make_sampler, time_shift

torch.set_num_threads(1)


def _segments(seq: torch.Tensor) -> list[int]:
    """Lengths of the runs of equal rows in an (H, 2) sequence."""
    runs, n = [], 1
    for i in range(1, seq.shape[0]):
        if torch.equal(seq[i], seq[i - 1]):
            n += 1
        else:
            runs.append(n)
            n = 1
    return runs + [n]


def test_random_shooting_shapes_bounds_and_holds():
    cfg = SamplerConfig(
        num_samples=400,
        horizon=10,
        min_speed=0.5,
        max_speed=2.0,
        max_steering=0.4,
        min_hold_steps=1,
        max_hold_steps=4,
        constant_fraction=0.25,
    )
    s = RandomShooting(cfg, seed=1).sample()
    assert s.shape == (400, 10, 2) and s.dtype == torch.float32
    assert s[..., 0].min() >= 0.5 and s[..., 0].max() <= 2.0
    assert s[..., 1].abs().max() <= 0.4
    free = s[:300]
    # every run but the last (cut by the horizon) is 1..4 steps long; both fields change together
    for seq in free[:100]:
        runs = _segments(seq)
        assert all(1 <= r <= 4 for r in runs[:-1]) and sum(runs) == 10
    assert (free[:, 1:, 0] != free[:, :-1, 0]).any()  # not all constant
    const = s[300:]
    assert torch.equal(const, const[:, :1].expand_as(const))  # a quarter hold one command all along
    # steering fills its range (arcs to either side) and the same seed gives the same samples
    assert s[:, 0, 1].min() < -0.3 and s[:, 0, 1].max() > 0.3
    assert torch.equal(s, RandomShooting(cfg, seed=1).sample())


def test_hold_pattern_indices():
    seg = hold_pattern(50, 10, 2, 3, torch.Generator().manual_seed(0))
    assert seg[:, 0].eq(0).all()
    d = seg[:, 1:] - seg[:, :-1]
    assert ((d == 0) | (d == 1)).all()
    # a segment lasts 2 or 3 steps (except the one the horizon cuts)
    for row in seg[:10].tolist():
        counts = np.bincount(row)
        assert all(c in (2, 3) for c in counts[:-1])


def test_time_shift_whole_and_fractional_steps():
    seq = torch.tensor([[1.0, 0.0], [2.0, 0.1], [3.0, 0.2], [4.0, 0.3]])
    assert torch.allclose(time_shift(seq, 0.3, 0.3), torch.tensor([[2.0, 0.1], [3.0, 0.2], [4.0, 0.3], [4.0, 0.3]]))
    half = time_shift(seq, 0.15, 0.3)
    assert torch.allclose(half[0], torch.tensor([1.5, 0.05]))  # the time average over [0.15, 0.45)
    assert torch.allclose(half[-1], seq[-1])
    assert torch.equal(time_shift(seq, 0.0, 0.3), seq)


def test_mppi_update_moves_the_mean_towards_low_cost_samples_and_reuses_the_plan():
    cfg = SamplerConfig(num_samples=256, horizon=10, temperature=0.1)
    mppi = MPPI(cfg, seed=0)
    first = mppi.sample()  # no mean yet: random shooting
    assert first.shape == (256, 10, 2)
    target = torch.tensor([1.5, 0.25])
    cost = ((first - target) ** 2).sum(dim=(1, 2))
    mppi.update(first, cost, chosen=int(cost.argmin()))
    err_mean = ((mppi.mean - target) ** 2).sum()
    err_avg = ((first.mean(dim=0) - target) ** 2).sum()
    assert err_mean < 0.25 * err_avg  # far closer to the target than the unweighted average
    for _ in range(3):
        s = mppi.sample()
        assert torch.equal(s[0], torch.maximum(torch.minimum(mppi.mean, cfg.high), cfg.low))
        assert torch.equal(s[1], mppi.best)
        assert s[..., 0].min() >= cfg.min_speed and s[..., 1].abs().max() <= cfg.max_steering
        c = ((s - target) ** 2).sum(dim=(1, 2))
        mppi.update(s, c, chosen=int(c.argmin()))
    assert ((mppi.mean - target) ** 2).sum() < 0.1  # it stays near the target
    # shift: the executed 0.6 s drop off the front
    mean = mppi.mean.clone()
    mppi.shift(0.6)
    assert torch.allclose(mppi.mean[:8], mean[2:]) and torch.allclose(mppi.mean[8:], mean[-1].expand(2, 2))
    mppi.reset()
    assert mppi.mean is None and mppi.sample().shape == (256, 10, 2)
    assert isinstance(make_sampler("random", cfg), RandomShooting)
    with pytest.raises(ValueError):
        make_sampler("cem", cfg)


def test_sampler_config_narrows_to_limits():
    cfg = SamplerConfig(max_speed=2.0, max_steering=0.4).within(max_speed=1.5, max_steering=0.6)
    assert cfg.max_speed == 1.5 and cfg.max_steering == 0.4
    with pytest.raises(ValueError):
        SamplerConfig(min_speed=2.0, max_speed=1.0)


def test_cost_terms_equal_eq4_on_hand_made_trajectories():
    goal = torch.tensor([4.0, 3.0, 0.0])  # ||P_goal|| = 5
    positions = torch.tensor(
        [
            [[1.0, 0.0, 0.0], [4.0, 3.0, 0.2]],  # reaches the goal, but 0.2 m up
            [[0.0, 0.0, -0.1], [0.0, 0.0, 0.0]],  # stays
        ]
    )
    rpy = torch.tensor(
        [
            [[0.1, -0.2, 0.3], [0.0, 0.0, -0.5]],
            [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]],
        ]
    )
    bump = torch.tensor([[0.5, 1.5], [-0.3, 0.1]])  # a negative prediction counts as 0
    w = CostWeights(goal=2.0, bumpy=3.0, ori=0.5, z=10.0)
    c = trajectory_costs(positions=positions, orientations=rpy, bumpiness=bump, goal=goal, weights=w)
    assert c.shape == (2, 4) and COST_NAMES == ("goal", "bumpy", "ori", "z")
    g0 = math.hypot(3.0, 3.0) / 5 + math.sqrt(0.04) / 5
    g1 = math.sqrt(16 + 9 + 0.01) / 5 + 1.0
    expected = torch.tensor(
        [
            [2.0 * g0, 3.0 * 2.0, 0.5 * (0.6 + 0.5), 10.0 * 0.2],
            [2.0 * g1, 3.0 * 0.1, 0.0, 10.0 * 0.1],
        ]
    )
    assert torch.allclose(c, expected, atol=1e-5)
    assert choose(c.sum(1)) == int(c.sum(1).argmin())
    assert choose(torch.tensor([float("nan"), 2.0, 1.0])) == 2
    assert CostWeights.parse("bumpy=2, z=0") == CostWeights(bumpy=2.0, z=0.0)
    with pytest.raises(ValueError):
        CostWeights.parse("speed=1")


class _LineModel:
    """Moves straight at the commanded speed; bumpiness = |steering| (to check argmin and the update)."""

    needs_image = False

    def __init__(self):
        self.encoded = 0

    def encode(self, image, state):
        self.encoded += 1
        return {}

    def rollout(self, encoding, actions):
        k, h = actions.shape[:2]
        x = torch.cumsum(actions[..., 0] * 0.3, dim=1)
        pos = torch.stack([x, torch.zeros_like(x), torch.zeros_like(x)], dim=-1)
        R = torch.eye(3).expand(k, h, 3, 3)
        return Prediction(dp=pos, dr=torch.zeros(k, h, 3), bump=actions[..., 1].abs(), positions=pos, rotations=R)


def test_plan_step_rolls_out_all_k_once_and_chooses_the_argmin():
    model = _LineModel()
    sampler = MPPI(SamplerConfig(num_samples=128, horizon=10), seed=3)
    out = plan_step(model, image=None, state=np.zeros(8), goal=[20.0, 0.0, 0.0], sampler=sampler)
    assert model.encoded == 1
    assert out.positions.shape == (128, 10, 3) and out.rpy.shape == (128, 10, 3) and out.bump.shape == (128, 10)
    assert out.costs.shape == (128, 4) and out.commands.shape == (128, 10, 2)
    assert torch.allclose(out.total, out.costs.sum(1))
    assert out.chosen == int(out.total.argmin())
    best = out.chosen_commands
    assert best.shape == (10, 2)
    assert np.abs(best[:, 1]).mean() < 0.2 and best[:, 0].mean() > 1.2  # fast and straight is cheapest
    assert out.latency > 0 and set(out.timings) == {"sample", "encode", "rollout", "cost"}
    assert sampler.mean is not None and torch.equal(sampler.best, out.commands[out.chosen])


def test_bicycle_matches_a_circle_and_ignores_terrain():
    m = KinematicBicycle(wheelbase=0.5)
    m.config.max_accel = None
    a = torch.tensor([[[1.0, 0.3]] * 10])
    p = m.rollout(m.encode(None, torch.tensor([[1.0] + [0.0] * 7])), a)
    r = 0.5 / math.tan(0.3)  # turning radius of the rear axle
    yaw = 3.0 / r
    assert p.positions[0, -1, 0].item() == pytest.approx(r * math.sin(yaw), abs=1e-4)
    assert p.positions[0, -1, 1].item() == pytest.approx(r * (1 - math.cos(yaw)), abs=1e-4)
    assert p.rpy()[0, -1, 2].item() == pytest.approx(yaw, abs=1e-5)
    assert torch.all(p.bump == 0) and torch.all(p.positions[..., 2] == 0)
    # the one-step changes integrate back to the poses
    from cropnav.planner.geometry import integrate_deltas_torch

    P, _ = integrate_deltas_torch(p.dp, p.dr)
    assert torch.allclose(P, p.positions, atol=1e-5)
    # from standstill the speed ramps at 2 m/s^2
    m2 = KinematicBicycle(wheelbase=0.5)
    p2 = m2.rollout(m2.encode(None, torch.zeros(1, 8)), torch.tensor([[[2.0, 0.0]] * 10]))
    assert p2.positions[0, 0, 0].item() == pytest.approx(0.1 * (0.2 + 0.4 + 0.6), abs=1e-5)


def test_a_bicycle_planner_turns_towards_a_goal_on_the_left():
    model = KinematicBicycle(wheelbase=0.5)
    for kind in ("random", "mppi"):
        sampler = make_sampler(kind, SamplerConfig(num_samples=512, horizon=10), seed=0)
        out = plan_step(
            model,
            image=None,
            state=np.array([1.0] + [0.0] * 7),
            goal=[2.0, 4.0, 0.0],
            sampler=sampler,
            weights=CostWeights(ori=0.0),
        )
        best = out.chosen_commands
        assert best[:3, 1].mean() > 0.15  # steering left first
        end = out.positions[out.chosen, -1]
        assert end[1] > 1.5 and torch.linalg.norm(end - torch.tensor([2.0, 4.0, 0.0])) < 2.0
        # and to the right for a goal on the right
        out = plan_step(
            model,
            image=None,
            state=np.array([1.0] + [0.0] * 7),
            goal=[2.0, -4.0, 0.0],
            sampler=make_sampler(kind, SamplerConfig(num_samples=512), seed=0),
            weights=CostWeights(ori=0.0),
        )
        assert out.chosen_commands[:3, 1].mean() < -0.15 and out.positions[out.chosen, -1, 1] < -1.5


def test_plan_step_with_an_untrained_crop_lstm():
    from wire_helpers import camera, frame

    from cropnav.planner.models import build_model

    torch.manual_seed(0)
    model = build_model("crop_lstm", camera=camera()).eval()
    f = frame()
    image = model.prepare_image(f.rgb, f.depth)
    out = plan_step(
        model,
        image=image,
        state=np.zeros(8, np.float32),
        goal=[10.0, 1.0, 0.0],
        sampler=MPPI(SamplerConfig(num_samples=64), seed=0),
    )
    assert out.positions.shape == (64, 10, 3) and torch.isfinite(out.total).all()
    assert 0 <= out.chosen < 64
