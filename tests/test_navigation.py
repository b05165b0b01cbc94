"""Navigate mode: goal handling, the navigation planner in the agent, the oracle, the closed-loop evaluation."""

import cropnav.planner.models  # noqa: F401  isort: skip  (torchvision before any MuJoCo renderer)

import math

import numpy as np
import pytest
import torch
from fake_driver import LIMITS, FakeDriver, small_camera
from wire_helpers import free_endpoint, wait_for

from cropnav.planner.bicycle import KinematicBicycle
from cropnav.planner.sampler import SamplerConfig
from cropnav.robot_agent.agent import Agent, AgentConfig, status_message
from cropnav.robot_agent.agent_main import build_planner
from cropnav.robot_agent.driver import Command, VioPose
from cropnav.robot_agent.eval_nav import DelayedDriver
from cropnav.robot_agent.modes import Mode, Observation, PlanResult
from cropnav.robot_agent.navigation import NavigationConfig, NavigationPlanner, goal_in_base, weights_path
from cropnav.robot_agent.wire import TOPICS, Bus, LogReader, plan_view

torch.set_num_threads(1)


def _planner(k: int = 128, **kw) -> NavigationPlanner:
    # a fixed K: under load the anytime budget would plan with fewer samples than the tests count
    kw.setdefault("budget_share", None)
    cfg = NavigationConfig(samples=SamplerConfig(num_samples=k), **kw)
    return NavigationPlanner(KinematicBicycle(wheelbase=0.5), config=cfg, name="bicycle")


def _nav_agent(tmp_path=None, *, k: int = 128, bus=None, **cfg):
    driver = FakeDriver()
    planner = _planner(k)
    agent = Agent(driver, config=AgentConfig(record_dir=tmp_path, **cfg), planner=planner, bus=bus)
    agent.step()  # a frame and a pose arrive
    return agent, driver, planner


def _pose(x, y, yaw, z=0.0, roll=0.0):
    from cropnav.planner.geometry import matrix_to_quat, rpy_to_matrix

    q = matrix_to_quat(rpy_to_matrix(np.array([roll, 0.0, yaw])))
    return VioPose(
        stamp=0.0,
        position=np.array([x, y, z]),
        orientation=q,
        linear_velocity=np.array([1.0, 0.0, 0.0]),
        angular_velocity=np.zeros(3),
    )


def _obs(pose, goal, stamp=0.0):
    return Observation(
        stamp=stamp,
        frame=None,
        pose=pose,
        imu=(),
        goal=np.asarray(goal, float),
        last_command=Command(speed=0.0, steering=0.0),
        limits=LIMITS,
        camera=small_camera(),
    )


def test_goal_in_base_rotates_and_translates():
    # robot at (2, 1) facing +y: a goal at (2, 5) is 4 m straight ahead; (0, 1) is 2 m to its left
    p = _pose(2.0, 1.0, math.pi / 2)
    assert goal_in_base([2.0, 5.0, 0.0], p.position, p.orientation) == pytest.approx([4.0, 0.0, 0.0], abs=1e-9)
    assert goal_in_base([0.0, 1.0, 0.0], p.position, p.orientation) == pytest.approx([0.0, 2.0, 0.0], abs=1e-9)
    # the height is dropped (goals are points on the ground), unless asked
    tilted = _pose(0.0, 0.0, 0.0, z=0.3, roll=0.2)
    assert goal_in_base([5.0, 0.0, 0.0], tilted.position, tilted.orientation)[2] == 0.0
    assert goal_in_base([5.0, 0.0, 0.0], tilted.position, tilted.orientation, on_ground=False)[2] != 0.0


def test_the_planner_re_expresses_the_odom_goal_every_cycle():
    planner = _planner(64)
    goal = [2.0, 5.0, 0.0]
    r = planner.plan(_obs(_pose(2.0, 1.0, math.pi / 2), goal, stamp=0.0))
    assert planner.last.goal.numpy() == pytest.approx([4.0, 0.0, 0.0], abs=1e-5)
    assert isinstance(r, PlanResult) and len(r.commands) == 30 and r.command_dt == 0.1  # 10 steps x 3 ticks
    assert all(r.commands[3 * i] == r.commands[3 * i + 2] for i in range(10))  # each 0.3 s step held 3 ticks
    # the robot drove 2 m and turned right by 90 degrees: the goal is now 2 m to its left
    planner.plan(_obs(_pose(2.0, 3.0, 0.0), goal, stamp=0.5))
    assert planner.last.goal.numpy() == pytest.approx([0.0, 2.0, 0.0], abs=1e-5)
    m = plan_view(r.message)
    assert (
        m.positions.shape == (64, 10, 3) and m.costs.shape == (64, 4) and m.cost_names == ("goal", "bumpy", "ori", "z")
    )
    assert m.total_cost[m.chosen] == pytest.approx(m.total_cost.min())
    assert m.goal == pytest.approx([4.0, 0.0, 0.0], abs=1e-5)  # the first plan's goal, in its base_link
    # without a pose there is nothing to plan from: no commands (the agent stops)
    assert planner.plan(_obs(None, goal)).commands == []


def test_message_cap_keeps_the_cheapest_and_the_chosen_first():
    planner = _planner(64, message_samples=16)
    r = planner.plan(_obs(_pose(0, 0, 0), [5.0, 1.0, 0.0]))
    m = plan_view(r.message)
    assert m.positions.shape == (16, 10, 3) and m.chosen == 0
    assert m.total_cost[0] == pytest.approx(float(planner.last.total.min()))


def test_non_finite_or_too_far_goals_are_refused_with_a_reason():
    agent, _, _ = _nav_agent(max_goal_distance=30.0)
    r = agent.set_goal((float("nan"), 0.0, 0.0))
    assert not r.ok and "finite" in r.message
    r = agent.set_goal((0.0, float("inf"), 0.0), frame_id="base_link")
    assert not r.ok and "finite" in r.message
    r = agent.set_goal((40.0, 0.0, 0.0))
    assert not r.ok and "more than the limit of 30 m" in r.message
    assert agent.goal is None
    r = agent.set_mode("navigate")
    assert not r.ok and "no goal" in r.message


def test_the_bicycle_planner_drives_the_car_to_a_goal_5m_ahead_and_plans_are_published_and_recorded(tmp_path):
    endpoint = free_endpoint()
    with Bus(listen=[endpoint]) as agent_bus, Bus(connect=[endpoint]) as client:
        plans = []
        client.subscribe(TOPICS.PLAN, plans.append)
        agent, driver, planner = _nav_agent(tmp_path, k=128, bus=agent_bus)
        assert agent.start_recording("nav").ok
        # the goal in the robot frame at the start, to the front-left
        assert agent.set_goal((5.0, 1.0, 0.0), frame_id="base_link").ok
        assert agent.set_mode("navigate").ok
        while agent.mode is Mode.NAVIGATE:
            agent.step()
            assert driver.time < 12.0, "did not arrive"
        assert agent.navigation is not None and agent.navigation.success and agent.navigation.outcome == "arrived"
        assert "arrived" in agent.navigation.reason and agent.navigation.distance_to_goal <= 1.0
        assert math.hypot(driver.x - 5.0, driver.y - 1.0) <= 1.0 + 0.2
        assert agent.goal is None and driver.command.speed == 0.0
        n_plans = planner.plans
        assert n_plans >= 4 and abs(n_plans - agent.navigation.seconds / 0.5) <= 1.5  # 2 Hz
        assert wait_for(lambda: len(plans) >= n_plans, timeout=5.0)
        agent.stop_recording()
        agent.close()
    views = [plan_view(m) for m in plans]
    assert all(v.positions.shape == (128, 10, 3) and v.commands.shape == (128, 10, 2) for v in views)
    assert all(v.total_cost[v.chosen] == pytest.approx(v.total_cost.min()) for v in views)
    assert all(v.model == "bicycle" and 0 < v.latency < 1.0 for v in views)
    rec = [m.decode() for m in LogReader(agent.episodes[-1].file).messages(topics=["raicart/plan"])]
    assert len(rec) == n_plans
    for m in rec:
        v = plan_view(m)
        assert (v.positions.shape[0], v.positions.shape[1]) == (128, 10) and 0 <= v.chosen < 128


def test_a_time_limit_ends_navigate_as_a_failure_with_the_reason():
    agent, driver, _ = _nav_agent(navigate_time_limit=1.0)
    assert agent.set_goal((30.0, 0.0, 0.0)).ok
    assert agent.set_mode("navigate").ok
    for _ in range(10):
        agent.step()
    assert agent.mode is Mode.IDLE
    nav = agent.navigation
    assert nav.outcome == "timeout" and not nav.success and "within 1 s" in nav.reason
    assert nav.seconds == pytest.approx(1.0) and nav.distance_to_goal > 25
    assert "navigate_failed:timeout" in agent.faults
    agent.step()
    assert "navigate_failed:timeout" in status_message(agent, driver.time).faults  # still shown while idle
    assert agent.goal is not None  # kept: the operator may try again
    assert agent.set_mode("navigate").ok
    agent.step()
    assert "navigate_failed:timeout" not in agent.faults


def test_termination_and_cancel_are_recorded_as_the_outcome():
    driver = FakeDriver(terminate_after=0.6)
    agent = Agent(driver, config=AgentConfig(), planner=_planner(32))
    agent.step()
    agent.set_goal((10.0, 0.0, 0.0))
    agent.set_mode("navigate")
    while agent.mode is Mode.NAVIGATE:
        agent.step()
    assert agent.navigation.outcome == "stuck" and "termination" in agent.navigation.reason
    assert "navigate_failed:stuck" in agent.faults
    agent2, _, _ = _nav_agent()
    agent2.set_goal((10.0, 0.0, 0.0))
    agent2.set_mode("navigate")
    agent2.step()
    agent2.set_mode("idle")
    assert agent2.navigation.outcome == "cancelled" and not agent2.navigation.success


def test_delayed_driver_applies_a_command_after_the_latency():
    inner = FakeDriver()
    drv = DelayedDriver(inner)
    drv.send(Command(speed=1.0, steering=0.0))
    drv.advance(0.1)
    drv.hold_until = drv.time + 0.15  # a plan that took 150 ms
    drv.send(Command(speed=2.0, steering=0.0))  # tick 1: still computing
    drv.advance(0.1)
    assert inner.command.speed == 1.0
    drv.send(Command(speed=3.0, steering=0.0))  # tick 2: the later command replaces the pending one
    drv.advance(0.1)
    assert [(round(t, 3), c.speed) for t, c in inner.sent] == [(0.0, 1.0), (0.25, 3.0)]
    assert drv.time == pytest.approx(0.3)
    drv.send(Command(speed=0.5, steering=0.0))
    assert inner.command.speed == 0.5  # no hold: at once


def test_weights_paths_and_builder():
    assert weights_path("crop_lstm").name == "crop_lstm.pt" and weights_path("crop_lstm").parent.name == "weights"
    assert str(weights_path("runs/x.pt")) == "runs/x.pt"
    assert build_planner("bicycle", wheelbase=0.4).model.config.wheelbase == 0.4
    with pytest.raises(FileNotFoundError):
        build_planner("no_such_model", weights_dir="/nonexistent")
    with pytest.raises(ValueError):
        build_planner("oracle")


def test_the_oracle_stops_on_arrival_by_the_true_pose_it_steers_by_not_a_drifted_vio():
    from cropnav.robot_agent.eval_nav import DelayedDriver, DelayedPlanner
    from cropnav.robot_agent.navigator import Navigator
    from cropnav.robot_agent.oracle import OraclePlanner
    from cropnav.robot_agent.sim import SimDriver

    sim = SimDriver(world_seed=0, render=False)
    try:
        cfg = NavigationConfig(samples=SamplerConfig(num_samples=4, constant_fraction=1.0), sampler="random")
        oracle = OraclePlanner(sim, config=cfg)
        true = np.asarray(sim.ground_truth().position)
        # the VIO drifted 1.2 m: it says the car is at a goal that is truly 1.2 m ahead, and the reverse
        drifted = VioPose(
            stamp=0.0,
            position=true + np.array([1.2, 0.0, 0.0]),
            orientation=np.array([0.0, 0.0, 0.0, 1.0]),
            linear_velocity=np.zeros(3),
            angular_velocity=np.zeros(3),
        )
        ahead, here = true + np.array([1.2, 0.0, 0.0]), true.copy()
        # and through eval nav's latency wrapper, which once hid the oracle's arrival_pose (session 10):
        # the oracle still stops by the truth, a model by its VIO
        late_oracle = DelayedPlanner(oracle, DelayedDriver(sim))
        late_model = DelayedPlanner(build_planner("bicycle"), DelayedDriver(sim))
        cases = [(None, ahead, "arrived"), (oracle, ahead, None), (oracle, here, "arrived")]
        cases += [(late_oracle, ahead, None), (late_oracle, here, "arrived"), (late_model, ahead, "arrived")]
        for planner, goal, expect in cases:
            nav = Navigator(planner, arrival_radius=0.5, time_limit=None)
            end = nav.ended(0.0, termination=None, goal=goal, pose=drifted)
            assert (end[0] if end else None) == expect, (planner, goal)
    finally:
        sim.close()


def test_oracle_rolls_samples_through_the_sim_and_restores_it():
    from cropnav.robot_agent.oracle import OraclePlanner
    from cropnav.robot_agent.sim import SimDriver

    sim = SimDriver(world_seed=0, render=False)
    try:
        readings = []
        sim.send(Command(speed=1.0, steering=0.0))
        readings += sim.advance(0.5, camera=False)
        pose = [r for r in readings if isinstance(r, VioPose)][-1]
        imu = tuple(r for r in readings if hasattr(r, "linear_acceleration"))
        t, gt = sim.time, sim.ground_truth()
        cfg = NavigationConfig(samples=SamplerConfig(num_samples=4, constant_fraction=1.0), sampler="random")
        oracle = OraclePlanner(sim, config=cfg)
        obs = Observation(
            stamp=t,
            frame=None,
            pose=pose,
            imu=imu,
            goal=np.array([8.0, 0.0, 0.0]),
            last_command=Command(speed=1.0, steering=0.0),
            limits=sim.limits,
            camera=sim.camera,
        )
        r = oracle.plan(obs)
        assert sim.time == t and np.allclose(sim.ground_truth().position, gt.position)  # restored
        out = oracle.last
        assert out.positions.shape == (4, 10, 3) and oracle.model.rollouts == 4
        # constant commands: each sample ends about speed x 3 s ahead, on its arc
        for i in range(4):
            speed, steer = out.commands[i, 0].tolist()
            pts = torch.cat([torch.zeros(1, 3), out.positions[i]])
            length = float(torch.linalg.norm(pts[1:, :2] - pts[:-1, :2], dim=1).sum())
            assert 0.5 * speed * 3.0 < length < 1.15 * speed * 3.0 + 0.3, (speed, length)  # drag on leaves slows it
            end = out.positions[i, -1]
            assert np.sign(float(end[1])) == np.sign(steer) or abs(steer) < 0.05
        assert torch.all(out.bump >= 0) and torch.isfinite(out.bump).all()
        assert len(r.commands) == 30 and plan_view(r.message).positions.shape == (4, 10, 3)
    finally:
        sim.close()


def test_eval_nav_runs_a_short_trial_and_writes_the_tables(tmp_path, capsys):
    import json

    from cropnav.planner.models import build_model, save_model
    from cropnav.robot_agent.eval_nav import main
    from cropnav.robot_agent.sim.car import CarParams, camera_model

    # an untrained Crop-LSTM: the plumbing (sim frames -> model input -> plan -> commands) must not need weights
    torch.manual_seed(0)
    untrained = tmp_path / "random_crop_lstm.pt"
    save_model(untrained, build_model("crop_lstm", camera=camera_model(CarParams())))
    out = tmp_path / "nav.md"
    assert (
        main(
            [
                "--planner",
                "bicycle",
                f"crop_lstm={untrained}",
                "--distance",
                "3",
                "--trials",
                "1",
                "--samples",
                "64",
                "--threads",
                "1",
                "--world-seed",
                "3",
                "--timeout-margin",
                "4",
                "--record-dir",
                str(tmp_path / "rec"),
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    text = out.read_text()
    assert "Success rate (Table 2 analogue)" in text and "Table 3 analogue" in text and "| bicycle |" in text
    rows = json.loads(out.with_suffix(".json").read_text())["rows"]
    assert [r["planner"] for r in rows] == ["bicycle", "crop_lstm"]
    for r in rows:
        assert r["world_seed"] == 3 and r["plans"] >= 2 and r["latency_applied_ms"] > 0
        assert r["outcome"] in ("arrived", "stuck", "collision", "flipped", "off_map", "off_path", "timeout")
        assert r["bumpiness"] >= 0
    assert rows[0]["outcome"] == "arrived" and rows[0]["distance_driven"] > 1.5  # the bicycle manages 3 m straight
    # each trial is one navigate log, its outcome in the end metadata, its plans inside
    from cropnav.robot_agent.wire import LogReader

    for r in rows:
        (path,) = (tmp_path / "rec" / f"{r['planner']}_3m_seed3").glob("*.mcap")
        log = LogReader(path)
        assert log.metadata.mode == "navigate" and log.end_metadata["ended_by"] == r["outcome"]
        plans = sum(1 for m in log.messages(topics=[t for t in log.topics if t.endswith("/plan")]))
        assert plans >= r["plans"] - 1
    merged = tmp_path / "merged.md"
    assert main(["--merge", str(out.with_suffix(".json")), "--out", str(merged)]) == 0
    assert (
        "| crop_lstm | 1/1 (100 %, 21-100) |" in merged.read_text()
        or "| crop_lstm | 0/1 (0 %, 0-79) |" in merged.read_text()
    )
    assert main(["--planner", "crop_lstm=/nonexistent.pt", "--out", ""]) == 2  # a missing model file is an error


def test_cropnav_agent_attaches_the_planner_named_by_model(tmp_path, capsys):
    from cropnav.robot_agent.agent_main import main

    base = [
        "--driver",
        "fake_driver:FakeDriver",
        "--lockstep",
        "--seconds",
        "0.3",
        "--listen",
        free_endpoint(),
        "--record-dir",
        str(tmp_path),
        "--log-level",
        "WARNING",
    ]
    assert main(base + ["--model", "bicycle", "--samples", "64"]) == 0
    assert "planner bicycle" in capsys.readouterr().out
    assert main(base + ["--model", str(tmp_path / "missing.pt")]) == 1
    assert "cannot load the model" in capsys.readouterr().err
    assert main(base + ["--model", "oracle"]) == 1  # the fake car cannot be the oracle's simulator
    assert "oracle needs the simulator" in capsys.readouterr().err
