"""planner's public API (planner/_api.py): loading, one planning step, prediction, bad input; the examples."""

from __future__ import annotations

import dataclasses
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from cropnav import planner
from cropnav.planner.labels import make_state
from cropnav.planner.planning import plan_step
from cropnav.planner.sampler import SamplerConfig, make_sampler

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
K, H = 48, 5  # small plans: the tests run on two busy cores

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def model():
    return planner.load_model("crop_lstm")


@pytest.fixture(scope="module")
def frame():
    return planner.load_frame()


def _plan(model, frame, **kw):
    kw = {"samples": K, "horizon": H, "seed": 0, **kw}
    return planner.plan(model, rgb=frame.rgb, depth=frame.depth, state=frame.state, goal=frame.goal, **kw)


# --- loading ------------------------------------------------------------------------------------


def test_model_names_and_loading_by_name_or_path(model):
    names = planner.model_names()
    assert {"crop_lstm", "badgr_modified", "bicycle"} <= set(names)
    assert model.name == "crop_lstm" and not model.training
    by_path = planner.load_model(ROOT / "planner" / "weights" / "crop_lstm.pt")
    for (k, a), (_, b) in zip(model.state_dict().items(), by_path.state_dict().items()):
        assert torch.equal(a, b), k
    assert planner.load_model("bicycle").needs_image is False


def test_loading_errors_name_the_bad_value(tmp_path):
    with pytest.raises(ValueError, match=r"unknown model 'crop_lstmm'.*crop_lstm"):
        planner.load_model("crop_lstmm")
    with pytest.raises(ValueError, match=r"no shipped weights for 'crop_image'.*cropnav train"):
        planner.load_model("crop_image")  # a model the registry builds, but none is shipped
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        planner.load_model(tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a model")
    with pytest.raises(ValueError, match=r"junk.pt is not a cropnav model file"):
        planner.load_model(junk)
    with pytest.raises(ValueError, match=r"unknown device 'gpu0'"):
        planner.load_model("crop_lstm", device="gpu0")


def test_the_shipped_frame(frame, model):
    path = ROOT / "planner" / "samples" / "frame.npz"
    assert path.stat().st_size < 300e3
    assert frame.rgb.shape == (188, 336, 3) and frame.rgb.dtype == np.uint8
    assert frame.depth.shape == (188, 336) and frame.depth.dtype == np.float32
    assert 0.5 < np.median(frame.depth[frame.depth > 0]) < 20.0  # metres, not millimetres
    # the camera is the one the model was trained with, and the frame is frozen
    assert (frame.camera.width, frame.camera.height) == (model.camera.width, model.camera.height)
    np.testing.assert_allclose(frame.camera.K, model.camera.K)
    np.testing.assert_allclose(frame.camera.T_base_camera, model.camera.T_base_camera, atol=1e-9)
    for a in (frame.rgb, frame.depth, frame.goal, frame.state.linear_velocity):
        assert not a.flags.writeable
    with pytest.raises(dataclasses.FrozenInstanceError):
        frame.goal = np.zeros(3)  # type: ignore[misc]
    # a goal ahead on the path, a car already moving forward
    assert 5.0 < frame.goal[0] < 20.0 and abs(frame.goal[1]) < 3.0 and frame.goal[2] == 0.0
    assert 1.0 < frame.state.linear_velocity[0] < 2.0
    s = frame.state.vector()
    np.testing.assert_array_equal(
        s,
        make_state(
            linear_velocity=frame.state.linear_velocity,
            angular_velocity=frame.state.angular_velocity,
            quat=frame.state.orientation,
        ),
    )
    assert s.shape == (8,) and s.dtype == np.float32


# --- planning -----------------------------------------------------------------------------------


def test_plan_shapes_costs_and_choice(model, frame):
    p = _plan(model, frame)
    tr = p.trajectories
    assert (tr.num_samples, tr.horizon, p.samples_used) == (K, H, K)
    assert tr.commands.shape == (K, H, 2) and tr.positions.shape == (K, H, 3)
    assert tr.rpy.shape == (K, H, 3) and tr.bumpiness.shape == (K, H) and tr.dt == pytest.approx(0.3)
    assert p.costs.shape == (K, len(p.cost_names)) and p.cost_names == planner.COST_NAMES
    assert np.isfinite(p.total).all()
    np.testing.assert_allclose(p.total, p.costs.sum(axis=1), rtol=1e-5)
    assert p.chosen == int(np.argmin(p.total)) and p.cheapest(1)[0] == p.chosen
    assert np.all(np.diff(p.total[p.cheapest()]) >= 0)
    assert p.cheapest(3).shape == (3,)
    np.testing.assert_array_equal(p.commands, tr.commands[p.chosen])
    np.testing.assert_array_equal(p.trajectory, tr.positions[p.chosen])
    # the samples keep within the sampler's limits; every predicted path starts near the robot, ahead
    cfg = SamplerConfig()
    assert tr.commands[..., 0].min() >= cfg.min_speed - 1e-6 and tr.commands[..., 0].max() <= cfg.max_speed + 1e-6
    assert np.abs(tr.commands[..., 1]).max() <= cfg.max_steering + 1e-6
    assert np.linalg.norm(tr.positions[:, 0, :2], axis=-1).max() < 1.5
    assert (tr.positions[:, -1, 0] > 0).mean() > 0.9
    np.testing.assert_allclose(p.goal, frame.goal, atol=1e-6)
    assert p.latency > 0 and set(p.timings) == {"sample", "encode", "rollout", "cost"}
    for a in (tr.commands, tr.positions, p.costs, p.total):
        assert not a.flags.writeable
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.chosen = 0  # type: ignore[misc]


def test_plan_is_the_robots_plan_step(model, frame):
    """The façade adds nothing: the same inputs through plan_step give the same plan."""
    p = _plan(model, frame, sampler="random", seed=3)
    image = model.prepare_image(np.array(frame.rgb), np.array(frame.depth))
    state = make_state(
        linear_velocity=frame.state.linear_velocity,
        angular_velocity=frame.state.angular_velocity,
        quat=frame.state.orientation,
    )
    out = plan_step(
        model,
        image=image,
        state=state,
        goal=frame.goal,
        sampler=make_sampler("random", SamplerConfig(num_samples=K, horizon=H), seed=3),
    )
    np.testing.assert_array_equal(p.trajectories.commands, out.commands.numpy())
    np.testing.assert_array_equal(p.trajectories.positions, out.positions.numpy())
    np.testing.assert_array_equal(p.costs, out.costs.numpy())
    assert p.chosen == out.chosen


def test_plan_is_deterministic_by_seed(model, frame):
    a, b, c = _plan(model, frame, seed=1), _plan(model, frame, seed=1), _plan(model, frame, seed=2)
    np.testing.assert_array_equal(a.trajectories.commands, b.trajectories.commands)
    np.testing.assert_array_equal(a.total, b.total)
    assert a.chosen == b.chosen
    assert not np.array_equal(a.trajectories.commands, c.trajectories.commands)


def test_state_vector_goal_in_2d_and_sampler_object(model, frame):
    a = _plan(model, frame)
    b = planner.plan(
        model,
        rgb=frame.rgb,
        depth=frame.depth,
        state=frame.state.vector(),
        goal=frame.goal[:2],
        samples=K,
        horizon=H,
        seed=0,
    )
    np.testing.assert_array_equal(a.total, b.total)
    # a sampler object carries its own K, H and seed, and MPPI keeps its mean between calls
    smp = make_sampler("mppi", SamplerConfig(num_samples=32, horizon=4), seed=0)
    first = planner.plan(model, rgb=frame.rgb, depth=frame.depth, state=frame.state, goal=frame.goal, sampler=smp)
    assert first.trajectories.commands.shape == (32, 4, 2) and smp.mean is not None
    second = planner.plan(model, rgb=frame.rgb, depth=frame.depth, state=frame.state, goal=frame.goal, sampler=smp)
    np.testing.assert_allclose(second.trajectories.commands[1], first.commands)  # MPPI keeps the last choice


def test_bicycle_plans_without_an_image(frame):
    bike = planner.load_model("bicycle")
    p = planner.plan(bike, state=frame.state, goal=frame.goal, samples=K, horizon=H)
    assert p.trajectories.positions.shape == (K, H, 3)
    assert np.all(p.trajectories.bumpiness == 0)  # the floor baseline sees no terrain


# --- predicting ---------------------------------------------------------------------------------


def test_predict_matches_the_plans_predictions(model, frame):
    p = _plan(model, frame)
    tr = planner.predict(model, rgb=frame.rgb, depth=frame.depth, state=frame.state, commands=p.trajectories.commands)
    np.testing.assert_allclose(tr.positions, p.trajectories.positions, atol=1e-5)
    np.testing.assert_allclose(tr.bumpiness, p.trajectories.bumpiness, atol=1e-4)
    one = planner.predict(model, rgb=frame.rgb, depth=frame.depth, state=frame.state, commands=p.commands)
    assert one.positions.shape == (1, H, 3)
    np.testing.assert_allclose(one.positions[0], p.trajectory, atol=1e-5)
    # faster commands go farther
    slow = np.tile([0.6, 0.0], (H, 1))
    fast = np.tile([1.8, 0.0], (H, 1))
    tr2 = planner.predict(model, rgb=frame.rgb, depth=frame.depth, state=frame.state, commands=[slow, fast])
    assert tr2.positions[1, -1, 0] > tr2.positions[0, -1, 0] + 0.5


# --- bad input ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            {"rgb": np.zeros((100, 100, 3), np.uint8), "depth": np.ones((100, 100), np.float32)},
            r"100x100 \(HxW\); model 'crop_lstm' takes 188x336 or 64x112",
        ),
        ({"rgb": np.zeros((188, 336), np.uint8)}, r"rgb must be \(H, W, 3\) uint8, got shape \(188, 336\)"),
        ({"rgb": np.zeros((188, 336, 3), np.float32)}, r"rgb must be .* uint8, got shape \(188, 336, 3\) float32"),
        ({"depth": np.ones((188, 300), np.float32)}, r"depth must be \(H, W\) = \(188, 336\).*\(188, 300\)"),
        ({"depth": np.ones((188, 336), np.uint16)}, r"depth must be float metres, got uint16"),
        ({"rgb": None}, r"model 'crop_lstm' needs rgb and depth"),
        ({"goal": [10.0, float("nan"), 0.0]}, r"goal .* finite numbers, got \[10.0, nan, 0.0\]"),
        ({"goal": [1.0, 2.0, 3.0, 4.0]}, r"goal .*got \[1.0, 2.0, 3.0, 4.0\]"),
        ({"state": np.zeros(5)}, r"state .*must be 8 finite numbers"),
        ({"state": [float("inf")] + [0.0] * 7}, r"state .*must be 8 finite numbers, got \[inf"),
        ({"samples": 0}, r"samples must be a whole number >= 1, got 0"),
        ({"horizon": 2.5}, r"horizon must be a whole number >= 1, got 2.5"),
        ({"sampler": "cem"}, r"unknown sampler 'cem'"),
    ],
)
def test_plan_rejects_bad_input(model, frame, change, message):
    kw = {
        "rgb": frame.rgb,
        "depth": frame.depth,
        "state": frame.state,
        "goal": frame.goal,
        "samples": K,
        "horizon": H,
        **change,
    }
    with pytest.raises(ValueError, match=message):
        planner.plan(model, **kw)


def test_more_bad_input(model, frame):
    smp = make_sampler("random", SamplerConfig(num_samples=8, horizon=3))
    with pytest.raises(ValueError, match=r"samples, seed come from the sampler object"):
        planner.plan(
            model, rgb=frame.rgb, depth=frame.depth, state=frame.state, goal=frame.goal, sampler=smp, samples=16, seed=1
        )
    with pytest.raises(ValueError, match=r"orientation must be a non-zero quaternion"):
        planner.RobotState(linear_velocity=[1, 0, 0], angular_velocity=[0, 0, 0], orientation=[0, 0, 0, 0])
    with pytest.raises(ValueError, match=r"linear_velocity must be 3 finite numbers, got \[1, 0\]"):
        planner.RobotState(linear_velocity=[1, 0], angular_velocity=[0, 0, 0])
    with pytest.raises(ValueError, match=r"commands must be \(H, 2\) or \(K, H, 2\).*\(1, 4, 3\)"):
        planner.predict(model, rgb=frame.rgb, depth=frame.depth, state=frame.state, commands=np.zeros((4, 3)))
    with pytest.raises(ValueError, match=r"commands must be"):
        planner.predict(model, rgb=frame.rgb, depth=frame.depth, state=frame.state, commands=[[1.0, float("nan")]])
    meta = planner.load_model("crop_lstm", device="meta")  # anything but the CPU, without a GPU
    with pytest.raises(ValueError, match=r"run on the CPU; the model is on meta"):
        planner.plan(meta, rgb=frame.rgb, depth=frame.depth, state=frame.state, goal=frame.goal)
    with pytest.raises(ValueError, match=r"is no sample frame: it lacks"):
        bad = Path(os.environ.get("TMPDIR", "/tmp")) / f"not_a_frame_{os.getpid()}.npz"
        np.savez(bad, rgb=frame.rgb)
        try:
            planner.load_frame(bad)
        finally:
            bad.unlink()


# --- the examples -------------------------------------------------------------------------------


def _run(script: str, *args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, str(EXAMPLES / script), *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _rows(text: str, ncols: int) -> list[list[float]]:
    """The lines of ``text`` that are ``ncols`` numbers."""
    out = []
    for line in text.splitlines():
        parts = line.split()
        try:
            vals = [float(x) for x in parts]
        except ValueError:
            continue
        if len(vals) == ncols:
            out.append(vals)
    return out


@pytest.mark.slow
def test_example_plan_one_step(tmp_path):
    png = tmp_path / "plan.png"
    r = _run("plan_one_step.py", "--samples", "64", "--horizon", "6", "--top", "3", "--plot", str(png))
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert "planned K = 64 sequences of H = 6 steps of 0.3 s" in out
    chosen = int(re.search(r"chosen: sample (\d+)", out).group(1))
    steps = _rows(out.split("cheapest")[0], 7)  # step, t, speed, steering, x, y, bump
    assert [int(s[0]) for s in steps] == list(range(1, 7))
    assert all(0.5 - 1e-6 <= s[2] <= 2.0 + 1e-6 and abs(s[3]) <= 0.4 + 1e-6 for s in steps)
    assert steps[-1][4] > 0.5  # the chosen path goes forward, towards the goal
    costs = _rows(out.split("cheapest")[1], 7)  # rank, sample, total, 4 sub-costs
    assert [int(c[0]) for c in costs] == [1, 2, 3] and int(costs[0][1]) == chosen
    assert all(np.isfinite(c).all() for c in costs) and costs[0][2] <= costs[1][2] <= costs[2][2]
    for c in costs:
        assert c[2] == pytest.approx(sum(c[3:]), abs=0.01)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_example_rollout_vs_model():
    r = _run("rollout_vs_model.py", "--horizon", "4", "--random", "1", "--command", "1.5,0.0", "--command", "1.2,0.3")
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert "3 sequences of H = 4 steps of 0.3 s" in out
    per_step = _rows(out.split("over the horizon")[1], 4)  # step, t, mean, max
    assert [int(s[0]) for s in per_step] == [1, 2, 3, 4]
    mean, worst = np.array([s[2] for s in per_step]), np.array([s[3] for s in per_step])
    assert np.isfinite(worst).all() and (mean <= worst + 1e-9).all()
    # the shipped model predicts 1.2 s of driving to within decimetres (offline: 0.23 m after 3 s)
    assert mean[0] < 0.1 and mean[-1] < 0.5 and worst.max() < 1.0
    final = float(re.search(r"final mean error ([\d.]+) m", out).group(1))
    driven = float(re.search(r"mean distance driven ([\d.]+) m", out).group(1))
    assert final == pytest.approx(mean[-1], abs=1e-3) and 1.0 < driven < 3.0


@pytest.mark.slow
def test_make_sample_frame_reproduces_the_shipped_one(tmp_path, frame):
    out = tmp_path / "frame.npz"
    r = _run("make_sample_frame.py", "--out", str(out))
    assert r.returncode == 0, r.stderr
    new = planner.load_frame(out)
    # lockstep physics: the same state and goal (bit for bit on one machine; another CPU's floating
    # point may drift a little over 2 s of contacts); the render may differ by a renderer's rounding
    np.testing.assert_allclose(new.state.linear_velocity, frame.state.linear_velocity, atol=1e-3)
    np.testing.assert_allclose(new.goal, frame.goal, atol=1e-3)
    assert np.abs(new.rgb.astype(int) - frame.rgb.astype(int)).mean() < 2.0
    assert np.median(np.abs(new.depth - frame.depth)) < 0.05


@pytest.mark.parametrize("script", ["plan_one_step.py", "rollout_vs_model.py", "make_sample_frame.py"])
def test_examples_help_and_one_line_errors(script):
    r = _run(script, "--help", timeout=120)
    assert r.returncode == 0 and "--debug" in r.stdout
    bad = {
        "plan_one_step.py": ["--samples", "0"],
        "rollout_vs_model.py": ["--command", "fast"],
        "make_sample_frame.py": ["--seconds", "-1"],
    }[script]
    r = _run(script, *bad, timeout=120)
    assert r.returncode == 2 and r.stdout == ""
    assert len(r.stderr.strip().splitlines()) == 1 and r.stderr.startswith(f"{script}: error: argument {bad[0]}")
