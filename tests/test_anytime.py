"""Anytime planning: under a time budget the planner lowers K instead of its rate, and says which K it used."""

import cropnav.planner.models  # noqa: F401  isort: skip  (torchvision before any MuJoCo renderer)

import dataclasses
import math
import time

import numpy as np
import pytest
import torch
from fake_driver import LIMITS, small_camera
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from cropnav.planner.bicycle import KinematicBicycle
from cropnav.planner.planning import SampleBudget, plan_step
from cropnav.planner.sampler import MPPI, RandomShooting, SamplerConfig
from cropnav.robot_agent.driver import Command, VioPose
from cropnav.robot_agent.modes import Observation
from cropnav.robot_agent.navigation import NavigationConfig, NavigationPlanner
from cropnav.robot_agent.wire import plan_message, plan_view
from cropnav.robot_agent.wire._types import MSG_DIR, deserialize, serialize

torch.set_num_threads(1)


class SlowBicycle(KinematicBicycle):
    """The bicycle, with a rollout that sleeps ``per_sample`` seconds per sequence (a slow model or a busy CPU)."""

    def __init__(self, per_sample: float):
        super().__init__(wheelbase=0.5)
        self.per_sample = per_sample
        self.ks: list[int] = []

    def rollout(self, encoding, actions):
        self.ks.append(int(actions.shape[0]))
        time.sleep(self.per_sample * actions.shape[0])
        return super().rollout(encoding, actions)


def _obs(stamp):
    pose = VioPose(
        stamp=stamp,
        position=np.array([0.5 * stamp, 0.0, 0.0]),
        orientation=np.array([0.0, 0.0, 0.0, 1.0]),
        linear_velocity=np.array([1.0, 0.0, 0.0]),
        angular_velocity=np.zeros(3),
    )
    return Observation(
        stamp=stamp,
        frame=None,
        pose=pose,
        imu=(),
        goal=np.array([10.0, 2.0, 0.0]),
        last_command=Command(speed=1.0, steering=0.0),
        limits=LIMITS,
        camera=small_camera(),
    )


def _planner(model, *, k=1024, share=0.4, **kw):
    cfg = NavigationConfig(samples=SamplerConfig(num_samples=k), budget_share=share, **kw)
    return NavigationPlanner(model, config=cfg, name="bicycle")


def test_the_budget_picks_the_largest_k_that_fits():
    b = SampleBudget(seconds=0.2, max_samples=1024, min_samples=64, quantum=32, margin=0.1)
    assert b.choose(0.0) == 1024  # nothing measured yet
    b.update(1024, 0.5)  # ~0.49 ms per sample
    k = b.choose(0.02)
    assert k % 32 == 0 and k == (int((0.18 - 0.02) / (0.5 / 1024)) // 32) * 32
    assert b.choose(0.5) == 64  # over budget already: the minimum, never zero
    b.update(64, 64 * 1e-6)  # much faster now: K comes back gradually, not at once
    k1 = b.choose(0.0)
    b.update(k1, k1 * 1e-6)
    k2 = b.choose(0.0)
    assert k < k1 < k2 <= 1024
    for _ in range(20):
        b.update(k2, k2 * 1e-6)
        k2 = b.choose(0.0)
    assert k2 == 1024
    b.update(1024, 1.0)  # slower again: at once
    assert b.choose(0.0) == 160
    assert SampleBudget(seconds=0.1, max_samples=32, min_samples=64).choose(5.0) == 32  # K never above its maximum
    with pytest.raises(ValueError):
        SampleBudget(seconds=0.0)


def test_plan_step_draws_the_budgets_k_and_measures_it():
    model = SlowBicycle(per_sample=2e-4)  # K = 1024: 0.2 s
    budget = SampleBudget(seconds=0.1, max_samples=1024)
    for sampler in (MPPI(SamplerConfig(num_samples=1024), seed=0), RandomShooting(SamplerConfig(num_samples=1024))):
        ks = []
        for _ in range(3):
            out = plan_step(
                model, image=None, state=np.array([1.0] + [0] * 7), goal=[5.0, 1.0, 0.0], sampler=sampler, budget=budget
            )
            ks.append(out.num_samples)
            assert out.commands.shape == (ks[-1], 10, 2) and out.positions.shape == (ks[-1], 10, 3)
            assert 0 <= out.chosen < ks[-1]
        assert ks[-1] < 1024 and ks[-1] >= 64 and model.ks[-1] == ks[-1]
    # without a budget: the sampler's K
    out = plan_step(
        model, image=None, state=np.zeros(8), goal=[5.0, 0.0, 0.0], sampler=MPPI(SamplerConfig(num_samples=96), seed=0)
    )
    assert out.num_samples == 96


class Clock:
    """A clock that only the model moves: plan times are exactly what the model says."""

    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


class TimedBicycle(KinematicBicycle):
    """The bicycle, whose rollout takes ``fixed + per_sample * K`` seconds of ``clock``."""

    def __init__(self, clock, per_sample, fixed=0.0):
        super().__init__(wheelbase=0.5)
        self.clock, self.per_sample, self.fixed = clock, per_sample, fixed
        self.ks: list[int] = []

    def rollout(self, encoding, actions):
        self.ks.append(int(actions.shape[0]))
        self.clock.t += self.fixed + self.per_sample * actions.shape[0]
        return super().rollout(encoding, actions)


def test_a_slow_model_gets_fewer_samples_within_the_budget_and_the_message_says_how_many():
    clock = Clock()
    model = TimedBicycle(clock, per_sample=5e-4, fixed=0.01)  # K = 1024: 0.52 s; the budget: 0.4 x 0.5 s = 0.2 s
    cfg = NavigationConfig(samples=SamplerConfig(num_samples=1024), budget_share=0.4, message_samples=16)
    planner = NavigationPlanner(model, config=cfg, name="bicycle", clock=clock)
    assert planner.budget is not None and planner.budget.seconds == pytest.approx(0.2)
    views, lat = [], []
    for i in range(8):
        r = planner.plan(_obs(0.5 * i))
        views.append(plan_view(r.message))
        lat.append(planner.last_latency)
    ks = [v.samples_used for v in views]
    assert ks == model.ks and ks[0] == 1024 and lat[0] == pytest.approx(0.522)  # the first knows no better
    assert all(v.positions.shape == (16, 10, 3) for v in views)  # the message carries 16 of them
    assert all(64 <= k < 1024 and k % 32 == 0 for k in ks[1:]), ks
    assert max(lat[1:]) <= 0.2 and min(lat[2:]) > 0.15, lat  # within the budget, and most of it used
    # a busier machine: the model is twice as slow from plan 8 on; one plan over, then back within
    model.per_sample *= 2
    for i in range(8, 12):
        planner.plan(_obs(0.5 * i))
        lat.append(planner.last_latency)
    assert lat[8] > 0.2 and max(lat[9:]) <= 0.2 and model.ks[-1] < ks[-1] // 2 + 32, (lat, model.ks)


def test_a_sleeping_model_gets_fewer_samples_on_the_real_clock():
    model = SlowBicycle(per_sample=5e-4)  # K = 1024 would take 0.51 s, the budget is 0.2 s
    planner = _planner(model)
    for i in range(4):
        planner.plan(_obs(0.5 * i))
    assert model.ks[0] == 1024 and all(64 <= k < 1024 for k in model.ks[1:]), model.ks
    assert max(model.ks[1:]) >= 128  # not by giving up: about 0.18 s / 0.5 ms = 360 fit


def test_k_comes_back_when_the_load_goes_and_stays_without_a_budget():
    clock = Clock()
    model = TimedBicycle(clock, per_sample=1e-3)
    cfg = NavigationConfig(samples=SamplerConfig(num_samples=1024), budget_share=1.0)  # 0.5 s
    planner = NavigationPlanner(model, config=cfg, name="bicycle", clock=clock)
    for i in range(3):
        planner.plan(_obs(0.5 * i))
    assert model.ks == [1024, 448, 448]  # 0.45 s / 1 ms, in steps of 32
    model.per_sample = 1e-4
    for i in range(3, 12):
        planner.plan(_obs(0.5 * i))
    assert model.ks[3] < model.ks[4] < model.ks[5] and model.ks[-1] == 1024, model.ks  # over a few plans
    # budget_share None: always K, however slow
    slow = SlowBicycle(per_sample=2e-4)
    fixed = _planner(slow, k=512, share=None)
    assert fixed.budget is None
    for i in range(3):
        fixed.plan(_obs(0.5 * i))
    assert slow.ks == [512] * 3


def test_plans_from_logs_without_samples_used_still_read():
    """A Plan recorded with the definition before ``samples_used`` decodes, with 0 for it."""
    text = (MSG_DIR / "cropnav_msgs" / "msg" / "Plan.msg").read_text()
    old_text = text[: text.index("# K: how many sequences")]
    assert "samples_used" not in old_text and "latency" in old_text
    store = get_typestore(Stores.ROS2_HUMBLE)
    store.register(get_types_from_msg(old_text, "cropnav_msgs/msg/Plan"))
    new = plan_message(
        t=2.0,
        model="crop_lstm",
        dt=0.3,
        positions=np.ones((3, 10, 3)),
        orientations=np.zeros((3, 10, 3)),
        bumpiness=np.zeros((3, 10)),
        commands=np.ones((3, 10, 2)),
        cost_names=["goal", "bumpy"],
        costs=np.ones((3, 2)),
        chosen=1,
        goal=[1.0, 2.0, 0.0],
        latency=0.05,
        samples_used=1024,
    )
    fields = {f.name: getattr(new, f.name) for f in dataclasses.fields(store.types["cropnav_msgs/msg/Plan"])}
    # that definition's arrays: float32, flat
    fields.update(
        positions=np.ones(90, np.float32),
        orientations=np.zeros(90, np.float32),
        bumpiness=np.zeros(30, np.float32),
        commands=np.ones(60, np.float32),
        costs=np.ones(6, np.float32),
    )
    old = store.types["cropnav_msgs/msg/Plan"](**fields)
    data = bytes(store.serialize_cdr(old, "cropnav_msgs/msg/Plan"))
    v = plan_view(deserialize(data, "cropnav_msgs/msg/Plan"))
    assert v.samples_used == 0 and v.latency == pytest.approx(0.05) and v.chosen == 1
    assert v.positions.shape == (3, 10, 3) and math.isclose(v.goal[1], 2.0)
    assert (v.positions == 1).all() and (v.commands == 1).all() and v.costs.shape == (3, 2)
    # today's messages carry it; a default message says all of its samples
    assert plan_view(deserialize(serialize(new, "cropnav_msgs/msg/Plan"), "cropnav_msgs/msg/Plan")).samples_used == 1024
    d = plan_message(
        t=2.0,
        model="m",
        dt=0.3,
        positions=np.ones((3, 10, 3)),
        orientations=np.zeros((3, 10, 3)),
        bumpiness=np.zeros((3, 10)),
        commands=np.ones((3, 10, 2)),
        cost_names=["goal"],
        costs=np.ones((3, 1)),
        chosen=0,
        goal=[1.0, 0.0, 0.0],
        latency=0.05,
    )
    assert plan_view(d).samples_used == 3
    with pytest.raises(Exception):  # noqa: B017  other damage is still an error, whichever the decoder raises
        deserialize(data[:-8], "cropnav_msgs/msg/Plan")


def test_the_bench_reports_k_under_busy_loops_and_stops_them(capsys, tmp_path):
    from cropnav.planner import bench_plan

    with bench_plan.busy_loops(2, seconds=30) as busy:
        assert len(busy.procs) == 2 and all(p.poll() is None for p in busy.procs)
        procs = list(busy.procs)
    assert all(p.poll() is not None for p in procs)  # stopped on leaving, long before their 30 s
    tiny = ["image_width=64", "image_height=36", "hidden=32"]
    out = tmp_path / "b.json"
    assert (
        bench_plan.main(
            [
                "--models",
                "crop_lstm",
                "--ks",
                "256",
                "--threads",
                "1",
                "--set",
                *tiny,
                "--budget",
                "0.5",
                "--busy",
                "0",
                "1",
                "--plans",
                "2",
                "--json",
                str(out),
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "anytime K" in text and "load average" in text
    import json

    rows = json.loads(out.read_text())["budget"]
    assert [r["busy"] for r in rows] == [0, 1] and all(64 <= r["K_median"] <= 256 for r in rows)
    assert (
        bench_plan.main(
            [
                "--models",
                "crop_lstm",
                "badgr_modified",
                "--ks",
                "130",
                "--threads",
                "1",
                "--repeats",
                "1",
                "--set",
                *tiny,
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "ref/plan" in text and text.count("crop_lstm") >= 1 and "badgr_modified" in text
