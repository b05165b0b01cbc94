"""The rendered RGB-D camera: rate, shapes, frame conventions, appearance."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cropnav.planner.geometry import quat_to_matrix
from cropnav.robot_agent.driver import CameraFrame, Command, ImuSample
from cropnav.robot_agent.sim import Appearance, CourseParams, SimDriver

RED, BLUE, GREEN = (1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, 1.0, 0.0)
# markers in the course (= odom) frame, in view of the start pose
MARKERS = (
    (3.0, 0.5, 0.35, 0.04, RED),
    (6.0, -1.2, 0.15, 0.05, BLUE),
    (2.0, -0.3, 0.9, 0.03, GREEN),
)
PARAMS = CourseParams(length=20.0, markers=MARKERS)


@pytest.fixture(scope="module")
def drv():
    d = SimDriver(world_seed=3, course_params=PARAMS)
    yield d
    d.close()


def frames(readings):
    return [r for r in readings if isinstance(r, CameraFrame)]


def drive(d, seconds):
    out = []
    for k in range(int(round(seconds * 10))):
        d.send(Command(speed=min(0.4 * k, 1.5), steering=0.2 * math.sin(0.5 * k)))
        out.extend(d.advance(0.1))
    return out


def test_camera_rate_and_shapes(drv):
    drv.reset()
    r = drive(drv, 2.0)
    f = frames(r)
    assert len(f) == 20
    assert np.allclose([x.stamp for x in f], np.arange(1, 21) * 0.1)
    for x in f:
        assert x.rgb.shape == (188, 336, 3) and x.rgb.dtype == np.uint8
        assert x.depth.shape == (188, 336) and x.depth.dtype == np.float32
    d = f[-1].depth
    assert (d >= 0).all() and d.max() <= 20.0
    # the sky gives no return; the ground in the lower half does
    assert (d[:10] == 0).mean() > 0.3
    assert (d[-40:] > 0).all()
    assert 0.3 < float(np.median(d[-10:])) < 1.5  # ground just ahead of the bumper
    assert f[-1].rgb.std() > 10  # not a blank image
    assert sum(isinstance(x, ImuSample) for x in r) == 200


def test_marker_projects_where_camera_model_says(drv):
    """Known world points land at the pixel that CameraModel.project_base gives."""
    drv.reset()
    f = frames(drv.advance(0.1))[0]
    gt = drv.ground_truth()
    R = quat_to_matrix(gt.orientation)
    img = f.rgb.astype(int)
    for x, y, z, radius, col in MARKERS:
        p_base = R.T @ (np.array([x, y, z]) - gt.position)
        uv, ok = drv.camera.project_base(p_base[None])
        assert ok[0]
        mask = np.abs(img - np.array(col) * 255).sum(-1) < 60
        vs, us = np.nonzero(mask)
        assert len(us) >= 3, col
        assert abs(us.mean() - uv[0, 0]) < 1.5 and abs(vs.mean() - uv[0, 1]) < 1.5, (col, uv, us.mean(), vs.mean())
        # depth along the optical axis: the sphere's near surface
        z_cam = (drv.camera.T_camera_base @ np.r_[p_base, 1.0])[2]
        dep = f.depth[int(round(vs.mean())), int(round(us.mean()))]
        assert abs(dep - (z_cam - radius)) < 0.05 + 0.01 * z_cam**2
        # and unproject brings it back
        back = drv.camera.unproject(uv[0, 0], uv[0, 1], z_cam)
        assert np.allclose(back, p_base, atol=1e-9)


def test_rendering_does_not_change_physics_and_is_repeatable(drv):
    drv.reset(seed=3)
    ra = drive(drv, 1.5)
    blind = SimDriver(world_seed=3, render=False, course_params=PARAMS)
    rb = drive(blind, 1.5)
    acc = lambda r: np.array([x.linear_acceleration for x in r if isinstance(x, ImuSample)])  # noqa: E731
    assert np.array_equal(acc(ra), acc(rb))
    assert frames(rb) == []
    blind.close()
    drv.reset(seed=3)
    rc = drive(drv, 1.5)
    for a, c in zip(frames(ra), frames(rc)):
        assert np.array_equal(a.rgb, c.rgb)
        assert np.array_equal(a.depth, c.depth)
    # camera=False skips frames, nothing else
    drv.reset(seed=3)
    out = []
    for k in range(15):
        drv.send(Command(speed=min(0.4 * k, 1.5), steering=0.2 * math.sin(0.5 * k)))
        out.extend(drv.advance(0.1, camera=False))
    assert frames(out) == [] and np.array_equal(acc(out), acc(ra))


def test_appearance_variant_looks_different():
    base = SimDriver(world_seed=3, course_params=PARAMS)
    later = SimDriver(world_seed=3, course_params=PARAMS, appearance=Appearance.two_months_later())
    a = frames(base.advance(0.1))[0].rgb.astype(float)
    b = frames(later.advance(0.1))[0].rgb.astype(float)
    assert np.abs(a - b).mean() > 8
    assert b.mean() < a.mean()  # darker
    assert np.array_equal(base.ground_truth().position, later.ground_truth().position)
    base.close()
    later.close()
