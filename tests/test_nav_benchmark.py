"""The v2 navigation benchmark: the paper's off-path failure, the test course family,
obstacles, the batched oracle, and the statistics the report prints."""

from __future__ import annotations

import dataclasses
import json
import math

import cv2
import numpy as np
import pytest

from cropnav.robot_agent.driver import Command, Termination
from cropnav.robot_agent.sim import CourseParams, SimDriver, TerminationParams
from cropnav.robot_agent.sim.course import FAMILIES, _generate, generate_course
from cropnav.robot_agent.sim.scenarios import follow_command, place_on_course

SHORT = CourseParams(length=20.0, trees=False)


def _drive(drv: SimDriver, seconds: float, fn) -> None:
    for _ in range(int(round(seconds / 0.1))):
        drv.send(fn())
        drv.advance(0.1, camera=False)
        if drv.termination() is not None:
            return


def test_off_path_fires_on_a_drive_off_the_straw_and_not_on_a_centred_one():
    drv = SimDriver(world_seed=7, render=False, course_params=SHORT, termination_params=TerminationParams.paper())
    try:
        _drive(drv, 8.0, lambda: follow_command(drv, 0.0, 1.5))  # a careful driver on the centreline
        assert drv.termination() is None and drv.ground_truth().s > 8.0
        drv.reset()
        place_on_course(drv, 3.0, heading_offset=0.6)  # 34 deg off the path, straight on
        _drive(drv, 6.0, lambda: Command(speed=1.0, steering=0.0))
        assert drv.termination() is Termination.OFF_PATH
        gt = drv.ground_truth()
        mid = gt.position[:2] + 0.25 * np.array([math.cos(gt.yaw), math.sin(gt.yaw)])
        assert float(drv.course.beyond_straw(*mid)) > drv.term_params.off_path_margin
    finally:
        drv.close()
    # off by default (collection leaves the straw on purpose): the same drive is not ended off the path
    drv = SimDriver(world_seed=7, render=False, course_params=SHORT)
    try:
        place_on_course(drv, 3.0, heading_offset=0.6)
        _drive(drv, 3.0, lambda: Command(speed=1.0, steering=0.0))
        assert drv.termination() in (None, Termination.STUCK)
        gt = drv.ground_truth()
        mid = gt.position[:2] + 0.25 * np.array([math.cos(gt.yaw), math.sin(gt.yaw)])
        assert float(drv.course.beyond_straw(*mid)) > drv.term_params.off_path_margin + 0.1
    finally:
        drv.close()


def test_the_grace_time_forgives_a_short_excursion():
    tp = TerminationParams.paper(off_path_grace=3.0)
    drv = SimDriver(world_seed=7, render=False, course_params=SHORT, termination_params=tp)
    try:
        place_on_course(drv, 3.0, d=1.05)  # centre 0.3 m beyond the edge, facing along the path
        _drive(drv, 1.0, lambda: Command(speed=0.8, steering=0.0))
        assert drv.termination() is None  # beyond the margin, but not for 3 s yet
        _drive(drv, 3.0, lambda: Command(speed=0.8, steering=0.0))
        assert drv.termination() is Termination.OFF_PATH
    finally:
        drv.close()


def test_the_test_family_is_deterministic_per_seed_and_leaves_the_training_worlds_alone():
    test = FAMILIES["test"]
    a = generate_course(4003, test)
    _generate.cache_clear()
    b = generate_course(4003, test)
    assert a is not b and np.array_equal(a.heights, b.heights) and a.obstacles == b.obstacles
    assert len(a.obstacles) >= 3 and {o.kind for o in a.obstacles} <= {"box", "boulder", "log"}
    assert generate_course(4004, test).obstacles != a.obstacles
    # the obstacles come from their own random stream: the rest of the course is the same without them
    bare = generate_course(4003, dataclasses.replace(test, obstacle_spacing=0.0))
    assert np.array_equal(bare.heights, a.heights) and bare.obstacles == ()
    # and the training family is what it was (no obstacles; same wiggle range)
    train = generate_course(4003, FAMILIES["train"])
    assert train.obstacles == () and FAMILIES["train"] == CourseParams()

    # sharper bends: the straight line to the 25 m goal strays farther from the centreline
    def chord_dev(c, d=25.0):
        g = c.point_along(d)
        k = (c.s >= 0) & (c.s <= d)
        u = g / np.linalg.norm(g)
        return float(np.abs(c.centerline[k, 0] * u[1] - c.centerline[k, 1] * u[0]).max())

    seeds = range(4000, 4008)
    assert np.median([chord_dev(generate_course(s, test)) for s in seeds]) > 1.5 * np.median(
        [chord_dev(generate_course(s, CourseParams())) for s in seeds]
    )
    # every obstacle touches the straw band or lies within 0.3 m of it
    for o in a.obstacles:
        assert float(np.min(a.beyond_straw(*o.footprint().T))) < 0.35


def test_dirt_roughness_roughens_the_dirt_margin_and_nothing_else():
    test = FAMILIES["test"]
    smooth = generate_course(4003, dataclasses.replace(test, dirt_roughness=None))
    rough = generate_course(4003, dataclasses.replace(test, dirt_roughness=(0.006, 0.012, 0.015)))
    changed = np.abs(rough.heights - smooth.heights) > 1e-5
    # only the dirt between the straw and the road edge (typed rock or root where those lie on it) and
    # the few cells its roughness is blurred into (6 cells: the blur's kernel radius is 5) move
    from cropnav.robot_agent.sim.course import DIRT, ROCK, ROOT

    dirt = np.isin(smooth.types, [DIRT, ROCK, ROOT]).astype(np.uint8)
    near_dirt = cv2.dilate(dirt, np.ones((13, 13), np.uint8)).astype(bool)
    assert changed.any() and not (changed & ~near_dirt).any()
    assert rough.trees == smooth.trees and [(o.kind, o.x, o.y) for o in rough.obstacles] == [
        (o.kind, o.x, o.y) for o in smooth.obstacles
    ]

    # rougher: the height's small-scale spread over the dirt grows
    def spread(c):
        hp = c.heights - cv2.GaussianBlur(c.heights, (0, 0), 4.0)
        return float(hp[smooth.types == DIRT].std())

    assert spread(rough) > 1.3 * spread(smooth)  # 1.44 on this world; the edge slope is in both


def test_obstacles_collide_in_the_physics_and_in_the_batched_check():
    from cropnav.robot_agent.sim.batch import TERMINATION_CODES, BatchRollout, shape_commands

    drv = SimDriver(
        world_seed=4000,
        render=False,
        course_params=FAMILIES["test"],
        termination_params=TerminationParams.paper(off_path_grace=10.0),
    )
    try:
        for o in drv.course.obstacles[:3]:  # drive straight at each obstacle from 3 m before it
            s, d = drv.course.frenet(o.x, o.y)
            th = drv.course.heading_along(float(s))
            drv.place(o.x - 3.0 * math.cos(th), o.y - 3.0 * math.sin(th), th)
            start = drv.get_state()
            ticks = shape_commands(drv.limits, (0.0, 0.0), np.tile([[1.5, 0.0]], (1, 40, 1)))
            res = BatchRollout(drv, nthread=1).run(ticks)
            _drive(drv, 4.0, lambda: Command(speed=1.5, steering=0.0))
            assert drv.termination() is Termination.COLLISION, o
            assert TERMINATION_CODES[res.termination[0]] is Termination.COLLISION, o
            # both stop at the obstacle, where the footprint meets it
            assert np.linalg.norm(drv.ground_truth().position[:2] - res.positions[0, -1, :2]) < 0.25
            assert np.hypot(o.x - drv.ground_truth().position[0], o.y - drv.ground_truth().position[1]) < 2.0
            drv.set_state(start)
    finally:
        drv.close()


def test_batch_rollout_matches_the_driver_step_for_step():
    from cropnav.robot_agent.control import CommandShaper
    from cropnav.robot_agent.sim.batch import TERMINATION_CODES, BatchRollout, shape_commands

    drv = SimDriver(
        world_seed=4001, render=False, course_params=FAMILIES["test"], termination_params=TerminationParams.paper()
    )
    try:
        drv.send(Command(speed=1.2, steering=0.0))
        drv.advance(2.0, camera=False)
        rng = np.random.default_rng(0)
        K, T = 6, 30
        targets = np.repeat(np.stack([rng.uniform(0.5, 2.0, (K, 10)), rng.uniform(-0.4, 0.4, (K, 10))], -1), 3, axis=1)
        last = (drv.command.speed, drv.command.steering)
        ticks = shape_commands(drv.limits, last, targets)
        snap = drv.get_state()
        res = BatchRollout(drv, nthread=2).run(ticks)
        assert drv.time == snap.python["n"] / 300  # the driver itself was not stepped
        for k in range(K):
            drv.set_state(snap)
            shaper = CommandShaper(drv.limits)
            shaper.last = Command(speed=last[0], steering=last[1])
            for i in range(T):
                c = shaper.apply(Command(speed=float(targets[k, i, 0]), steering=float(targets[k, i, 1])))
                assert c.speed == pytest.approx(ticks[k, i, 0]) and c.steering == pytest.approx(ticks[k, i, 1])
                drv.send(c)
                drv.advance(0.1, camera=False)
                if drv.termination() is not None:
                    break
            term = drv.termination()
            got = TERMINATION_CODES[res.termination[k]] if res.termination[k] >= 0 else None
            assert got == term, (k, got, term)
            if term is None:  # the same physics: centimetres after 3 s (the solver's warm start differs)
                assert np.linalg.norm(drv.ground_truth().position - res.positions[k, -1]) < 0.05
    finally:
        drv.close()


def test_the_oracle_with_more_samples_finds_cheaper_plans():
    """The upper bound must get better with K: on a bend with a box on the straw,
    the best of 256 samples costs less than the best of 32 (three draws each)."""
    from cropnav.planner.sampler import SamplerConfig
    from cropnav.robot_agent.navigation import NavigationConfig
    from cropnav.robot_agent.oracle import OraclePlanner, rolling_start

    drv = SimDriver(
        world_seed=4002, render=False, course_params=FAMILIES["test"], termination_params=TerminationParams.paper()
    )
    try:
        observe = rolling_start(drv, goal_along=12.0)
        best = {}
        for K, seeds in ((32, (0, 1, 2)), (256, (0,))):
            costs = []
            for seed in seeds:
                cfg = NavigationConfig(samples=SamplerConfig(num_samples=K), sampler="random", seed=seed)
                oracle = OraclePlanner(drv, config=cfg)
                oracle.plan(observe())
                out = oracle.last
                costs.append(float(out.total[out.chosen]))
            best[K] = costs
        assert best[256][0] < min(best[32]), best
    finally:
        drv.close()


def test_wilson_intervals_and_the_sign_test_against_known_values():
    from cropnav.robot_agent.eval_nav import paired_outcomes, sign_test_p, wilson_interval

    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert wilson_interval(10, 10) == pytest.approx((0.7225, 1.0), abs=1e-4)
    assert wilson_interval(27, 30) == pytest.approx((0.7438, 0.9654), abs=1e-4)
    assert all(math.isnan(v) for v in wilson_interval(0, 0))
    assert sign_test_p(0, 0) == 1.0 and sign_test_p(5, 5) == 1.0
    assert sign_test_p(8, 0) == pytest.approx(2 / 256) and sign_test_p(1, 6) == pytest.approx(16 / 128)
    rows = [
        dict(planner=p, distance=25.0, world_seed=w, success=s)
        for p, w, s in [
            ("a", 1, True),
            ("b", 1, False),
            ("a", 2, False),
            ("b", 2, True),
            ("a", 3, True),
            ("b", 3, False),
            ("a", 4, True),
        ]
    ]
    assert paired_outcomes(rows, "a", "b") == (3, 2, 1)


def test_eval_nav_writes_to_a_fresh_run_folder_and_resumes(tmp_path, monkeypatch, capsys):
    from cropnav.robot_agent.eval_nav import main

    monkeypatch.chdir(tmp_path)
    args = [
        "--planner",
        "bicycle",
        "--distance",
        "3",
        "--trials",
        "2",
        "--world-seed",
        "3",
        "--timeout-margin",
        "4",
        "--no-progress",
    ]
    assert main(args) == 0
    (report,) = (tmp_path / "runs" / "eval_nav").glob("*/nav.md")
    assert f"wrote {report.relative_to(tmp_path)}" in capsys.readouterr().err
    journal = report.with_suffix(".rows.jsonl")
    rows = [json.loads(line) for line in journal.read_text().splitlines()]
    assert [r["world_seed"] for r in rows] == [3, 4] and all("straw_share" in r for r in rows)
    assert "Wilson 95 % interval" in report.read_text() and "time on the straw" in report.read_text()
    # a stopped run: drop the last trial, resume, and only that one runs again
    journal.write_text(json.dumps(rows[0]) + "\n" + '{"cut sh')
    assert main(args + ["--out", str(report), "--resume"]) == 0
    assert "1 trials done, 1 to run" in capsys.readouterr().err
    again = json.loads(report.with_suffix(".json").read_text())["rows"]
    assert sorted(r["world_seed"] for r in again) == [3, 4] and again[0] == rows[0]
    assert main(args + ["--resume"]) == 2  # resuming needs the run's --out
    # resuming with other settings would mix two benchmarks' rows in one table: refused, nothing runs
    capsys.readouterr()
    before = journal.read_text()
    changed = [*args[:-2], "5", "--no-progress", "--out", str(report), "--resume"]
    assert main(changed) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "timeout_margin=4.0, this command gives 5.0" in err
    assert journal.read_text() == before


def test_course_set_changes_the_family_for_tuning_and_refuses_what_it_cannot_change(tmp_path, monkeypatch, capsys):
    from cropnav.robot_agent.eval_nav import _course_overrides, main

    assert _course_overrides("test", ["path_width=2.0", "wavelength=[18, 36]"]) == {
        "path_width": 2.0,
        "wavelength": (18, 36),
    }
    wide = dataclasses.replace(FAMILIES["test"], **_course_overrides("test", ["path_width=2.0"]))
    # a point 0.9 m beside the start's centreline: beyond the 1.5 m blanket's edge, within a 2 m one
    assert (
        float(generate_course(3, wide).beyond_straw(2.0, 0.9))
        < 0
        < float(generate_course(3, FAMILIES["test"]).beyond_straw(2.0, 0.9))
    )
    monkeypatch.chdir(tmp_path)
    for bad, says in (
        ("curvy=1", "'curvy=1'"),
        ("path_width=wide", "'wide'"),
        ("trees=0", "numeric"),
        ("wavelength=3", "shape"),
    ):
        assert main(["--planner", "bicycle", "--course-set", bad, "--no-progress"]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "--course-set" in err and says in err and "Traceback" not in err
    assert not (tmp_path / "runs").exists()  # nothing ran


def test_the_oracle_plans_over_its_own_horizon_in_eval_nav():
    from cropnav.robot_agent import eval_nav
    from cropnav.robot_agent.oracle import rolling_start

    opts = dict(
        sampler="random",
        cost_weights="",
        sampler_seed=0,
        samples=16,
        horizon=15,
        oracle_samples=8,
        oracle_horizon=20,
        weights={},
        weights_dir=None,
    )
    drv = SimDriver(world_seed=4002, render=False, course_params=FAMILIES["test"])
    try:
        oracle = eval_nav._planner_for("oracle", opts, drv)
        assert oracle.config.samples.horizon == 20 and oracle.config.samples.num_samples == 8
        oracle.plan(rolling_start(drv, goal_along=12.0)())
        out = oracle.last
        assert out.positions.shape == (8, 20, 3) and out.commands.shape == (8, 20, 2)
        # 6 s of constant commands from a rolling start: most samples end farther out than 3 s could take them
        reach = out.positions[:, -1, :2].norm(dim=1)
        assert float(reach.max()) > float(out.positions[:, 9, :2].norm(dim=1).max()) + 0.5
        # and a model planner plans over --horizon, its own (here the bicycle, which unrolls any H too)
        model = eval_nav._planner_for("bicycle", opts, drv)
        assert model.config.samples.horizon == 15 and model.config.samples.num_samples == 16
        model.plan(rolling_start(drv, goal_along=12.0)())
        assert model.last.positions.shape == (16, 15, 3)
    finally:
        eval_nav._close_cache()
        drv.close()
