"""SimDriver: the Driver contract, rates, determinism, snapshots, terminations."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from cropnav.planner.geometry import quat_to_matrix, yaw_of_quat
from cropnav.robot_agent.driver import CameraFrame, Command, Driver, ImuSample, Termination, VioPose
from cropnav.robot_agent.sim import LIMITS, CourseParams, SimDriver
from cropnav.robot_agent.sim.scenarios import place_on_course

SMALL = CourseParams(length=25.0)


def split(readings):
    imu = [r for r in readings if isinstance(r, ImuSample)]
    vio = [r for r in readings if isinstance(r, VioPose)]
    cam = [r for r in readings if isinstance(r, CameraFrame)]
    return imu, vio, cam


def script(drv, seconds=2.0):
    """A fixed command sequence at 10 Hz: accelerate, weave."""
    out = []
    for k in range(int(round(seconds * 10))):
        drv.send(Command(speed=min(0.3 * k, 1.8), steering=0.3 * math.sin(0.4 * k)))
        out.extend(drv.advance(0.1))
    return out


@pytest.fixture(scope="module")
def drv():
    d = SimDriver(world_seed=1, render=False, course_params=SMALL)
    yield d
    d.close()


def test_is_a_driver_with_camera_and_limits(drv):
    assert isinstance(drv, Driver)
    assert drv.camera.width == 336 and drv.camera.height == 188
    assert drv.limits == LIMITS
    assert drv.limits.max_speed == 3.0 and drv.limits.min_speed == -1.0
    assert drv.limits.max_steering == pytest.approx(0.4)
    drv.reset()
    drv.send(Command(speed=9.0, steering=-2.0))
    assert drv.command.speed == 3.0 and drv.command.steering == pytest.approx(-0.4)
    assert drv.time == 0.0


def test_rates_and_shapes_without_camera(drv):
    drv.reset()
    r = script(drv, 2.0)
    imu, vio, cam = split(r)
    assert len(imu) == 200 and len(vio) == 60 and cam == []
    stamps = [x.stamp for x in r]
    assert stamps == sorted(stamps)
    assert np.allclose(np.diff([x.stamp for x in imu]), 0.01)
    assert np.allclose(np.diff([x.stamp for x in vio]), 1 / 30)
    assert imu[-1].stamp == pytest.approx(2.0) and drv.time == pytest.approx(2.0)
    for x in imu[:3]:
        assert x.linear_acceleration.shape == (3,) and x.angular_velocity.shape == (3,)
    for x in vio[:3]:
        assert x.position.shape == (3,) and x.orientation.shape == (4,)
        assert abs(np.linalg.norm(x.orientation) - 1) < 1e-9


def test_imu_at_rest_reads_gravity_and_vio_starts_at_identity(drv):
    drv.reset()
    r = drv.advance(1.0)
    imu, vio, _ = split(r)
    acc = np.array([x.linear_acceleration for x in imu])
    gyro = np.array([x.angular_velocity for x in imu])
    assert np.allclose(acc.mean(0), [0, 0, 9.81], atol=0.25)
    assert 0.01 < acc[:, 2].std() < 0.2  # white noise is there, no shaking
    assert np.abs(gyro.mean(0)).max() < 0.02
    assert np.linalg.norm(vio[0].position) < 0.02
    assert abs(yaw_of_quat(vio[0].orientation)) < 0.02
    gt = drv.ground_truth()
    assert np.linalg.norm(gt.position) < 0.01 and gt.terrain == "straw"


def test_vio_drifts_but_tracks(drv):
    drv.reset()
    place_on_course(drv, 0.0, 0.0)
    r = []
    for _ in range(60):
        drv.send(Command(speed=2.0, steering=0.0))
        r.extend(drv.advance(0.1))
    _, vio, _ = split(r)
    gt = drv.ground_truth()
    assert gt.odometer > 8.0
    err = np.linalg.norm(vio[-1].position - gt.position)
    assert 1e-3 < err < 0.6
    assert abs(vio[-1].linear_velocity[0] - gt.linear_velocity[0]) < 0.15


def test_steering_left_turns_left_like_a_bicycle():
    d = SimDriver(world_seed=5, render=False, course_params=CourseParams(length=25.0, trees=False))
    d.place(2.0, 0.0, 0.0)
    d.send(Command(speed=1.0, steering=0.3))
    d.advance(1.5)
    gt = d.ground_truth()
    # kinematic bicycle: yaw rate = v tan(delta) / L
    expect = gt.linear_velocity[0] * math.tan(0.3) / d.car_params.wheelbase
    assert gt.angular_velocity[2] > 0
    assert abs(gt.angular_velocity[2] - expect) < 0.25 * expect
    d.send(Command(speed=1.0, steering=-0.3))
    d.advance(1.5)
    assert d.ground_truth().angular_velocity[2] < 0
    d.close()


def test_lockstep_is_deterministic_bit_for_bit():
    a = SimDriver(world_seed=2, render=False, course_params=SMALL)
    b = SimDriver(world_seed=2, render=False, course_params=SMALL)
    ra, rb = script(a, 3.0), script(b, 3.0)
    assert len(ra) == len(rb)
    for x, y in zip(ra, rb):
        assert type(x) is type(y) and x.stamp == y.stamp
        for f in ("linear_acceleration", "angular_velocity", "position", "orientation"):
            if hasattr(x, f):
                assert np.array_equal(getattr(x, f), getattr(y, f))
    assert np.array_equal(a.ground_truth().position, b.ground_truth().position)
    # another episode of the same world: same physics, fresh sensor noise
    a.reset()
    ra2 = script(a, 3.0)
    assert np.array_equal(a.ground_truth().position, b.ground_truth().position)
    acc = lambda r: np.array([x.linear_acceleration for x in split(r)[0]])  # noqa: E731
    assert not np.array_equal(acc(ra), acc(ra2))
    # reset(seed) is the same as a fresh driver of that seed
    a.reset(seed=2)
    ra3 = script(a, 3.0)
    assert np.array_equal(acc(ra), acc(ra3))
    a.close()
    b.close()


def test_snapshot_restore_replays_exactly(drv):
    drv.reset()
    script(drv, 1.0)
    st = drv.get_state()
    first = script(drv, 1.5)
    gt1 = drv.ground_truth()
    drv.set_state(st)
    assert drv.time == pytest.approx(1.0)
    second = script(drv, 1.5)
    gt2 = drv.ground_truth()
    assert np.array_equal(gt1.position, gt2.position)
    assert np.array_equal(gt1.orientation, gt2.orientation)
    for x, y in zip(first, second):
        assert x.stamp == y.stamp
        if isinstance(x, ImuSample):
            assert np.array_equal(x.linear_acceleration, y.linear_acceleration)
    with pytest.raises(ValueError):
        other = SimDriver(world_seed=3, render=False, course_params=SMALL)
        other.set_state(st)


def run_until(drv, command, seconds):
    drv.send(command)
    t = 0.0
    while t < seconds and drv.termination() is None:
        drv.advance(0.1)
        t += 0.1
    return drv.termination(), t


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_stuck_in_the_ditch(drv, side):
    drv.reset()
    place_on_course(drv, 10.0, side * 0.6, heading_offset=side * math.radians(60))
    term, t = run_until(drv, Command(speed=1.5, steering=0.0), 10.0)
    gt = drv.ground_truth()
    assert term == Termination.STUCK, (term, t)
    assert "ditch" in gt.wheel_terrain
    assert abs(gt.d) > 1.3  # off the road
    assert gt.linear_velocity[0] < 0.2


def test_straw_path_does_not_get_stuck(drv):
    drv.reset()
    term, t = run_until(drv, Command(speed=1.5, steering=0.0), 3.0)
    assert term is None and drv.ground_truth().odometer > 3.0


def test_collision_with_a_tree(drv):
    drv.reset()
    c = drv.course
    tree = min(
        (t for t in c.trees if 5.0 < float(c.frenet(t.x, t.y)[0]) < 22.0),
        key=lambda t: abs(float(c.frenet(t.x, t.y)[1])),
    )
    s, _ = c.frenet(tree.x, tree.y)
    p0 = c.point_along(float(s) - 3.0)
    yaw = math.atan2(tree.y - p0[1], tree.x - p0[0])
    drv.place(p0[0] - 0.25 * math.cos(yaw), p0[1] - 0.25 * math.sin(yaw), yaw)
    term, t = run_until(drv, Command(speed=2.0, steering=0.0), 5.0)
    assert term == Termination.COLLISION
    gt = drv.ground_truth()
    assert math.hypot(gt.position[0] - tree.x, gt.position[1] - tree.y) < 1.2


def test_flipped(drv):
    drv.reset()
    drv.place(5.0, 0.0, 0.0, roll=math.pi)
    term, _ = run_until(drv, Command(speed=0.0, steering=0.0), 1.0)
    assert term == Termination.FLIPPED
    R = quat_to_matrix(drv.ground_truth().orientation)
    assert R[2, 2] < 0.3


def test_off_the_map(drv):
    drv.reset()
    c = drv.course
    xmin, xmax, ymin, ymax = c.bounds
    x = xmax - 2.5
    y = float(np.interp(x, c.centerline[:, 0], c.centerline[:, 1]))
    drv.place(x, y, float(np.interp(x, c.centerline[:, 0], c.heading)))
    term, _ = run_until(drv, Command(speed=2.0, steering=0.0), 6.0)
    assert term == Termination.OFF_MAP
    assert drv.ground_truth().position[0] > xmax - 1.0
    # the latch clears on reset
    drv.reset()
    assert drv.termination() is None


def test_realtime_waits_for_the_wall_clock():
    d = SimDriver(world_seed=1, render=False, course_params=SMALL, realtime=True)
    t0 = time.perf_counter()
    d.advance(0.1)
    d.advance(0.3)
    el = time.perf_counter() - t0
    assert 0.35 < el < 1.5
    d.close()


def test_a_prepared_world_is_built_off_the_caller_and_is_the_same_world():
    """prepare(seed) builds the next world on a background thread while the
    caller keeps stepping the current one; reset(seed=...) then swaps it in
    without building it again, and it drives exactly as a fresh driver's."""
    d = SimDriver(world_seed=1, course_params=SMALL)
    try:
        builds = []
        make = d._make_world
        d._make_world = lambda seed: builds.append((seed, threading.current_thread().name)) or make(seed)
        assert d.ready(1) and not d.ready(2)
        d.prepare(2)
        d.prepare(2)  # the same request again: one build
        ticks = 0
        while not d.ready(2):
            d.send(Command(speed=1.0, steering=0.0))
            d.advance(0.1)  # the current world goes on meanwhile
            ticks += 1
        assert d.world_seed == 1 and ticks >= 1
        d.reset(seed=2)
        assert d.world_seed == 2 and d.episode == 0
        assert [s for s, _ in builds] == [2] and builds[0][1].startswith("cropnav-world")
        fresh = SimDriver(world_seed=2, course_params=SMALL)
        try:
            a, b = script(d, 1.0), script(fresh, 1.0)
            assert len(a) == len(b)
            for x, y in zip(a, b):
                assert type(x) is type(y) and x.stamp == y.stamp
                if isinstance(x, CameraFrame):
                    assert np.array_equal(x.rgb, y.rgb) and np.array_equal(x.depth, y.depth)
                elif isinstance(x, ImuSample):
                    assert np.array_equal(x.linear_acceleration, y.linear_acceleration)
        finally:
            fresh.close()
        d.prepare(1)
        d.prepare(3)  # the newer request replaces the older: resetting to 1 builds it here
        d.reset(seed=1)
        assert d.world_seed == 1 and (1, threading.main_thread().name) in builds
    finally:
        d.close()


def test_a_world_build_reports_its_stages(capsys):
    """build_timing: every stage's (wall s, CPU s) of the current world's build
    (``cropnav bench sim --worlds N`` prints their medians); the renderer is
    made with a world prepared in the background, not with the first."""
    from cropnav.robot_agent.sim import bench

    first, builds = bench.build_worlds(7, 1, SMALL)
    stages = {k for k, _ in bench.STAGES}
    assert set(builds[0]) == stages and set(first) == stages - {"renderer"}
    for t in (first, builds[0]):
        assert all(len(v) == 2 and min(v) >= 0 for v in t.values())
        assert t["total"][0] >= t["course"][0] and t["total"][0] >= t["render_model"][0]
    bench._print_builds(first, builds)
    out = capsys.readouterr().out
    assert "renderer (GL context, MjrContext)" in out and "total wall per world" in out
