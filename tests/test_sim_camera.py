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


def _spec_built_tiles(course, lod_steps):
    """The ground tiles as MuJoCo's compiler makes them from each tile's own
    vertices, triangles and texture coordinates (how the render model was built
    before its tiles shared one placeholder mesh per level): per level, (tiles,
    vertices, 3) positions and normals in the world frame, texture coordinates
    and (tiles, 3, triangles, 3) face indices."""
    import mujoco

    from cropnav.robot_agent.sim.world import _tile_faces

    p, h = course.params, course.heights
    xmin, xmax, ymin, ymax = course.bounds
    T = p.tile
    cells = int(round(T / course.res))
    na, nb = int(round((xmax - xmin) / T)), int(round((ymax - ymin) / T))
    spec = mujoco.MjSpec()
    for a in range(na):
        for b in range(nb):
            cx, cy = xmin + (a + 0.5) * T, ymin + (b + 0.5) * T
            for lod, step in enumerate(lod_steps):
                sub = h[b * cells : b * cells + cells + 1 : step, a * cells : a * cells + cells + 1 : step]
                n = sub.shape[0]
                X, Y = np.meshgrid(
                    xmin + (a * cells + np.arange(n) * step) * course.res,
                    ymin + (b * cells + np.arange(n) * step) * course.res,
                )
                me = spec.add_mesh(name=f"t{a}_{b}_{lod}")
                me.uservert = np.stack([X - cx, Y - cy, sub.astype(np.float64)], -1).ravel().tolist()
                me.userface = _tile_faces(n).ravel().tolist()
                me.usertexcoord = (
                    np.stack([(X - xmin) / (xmax - xmin), (Y - ymin) / (ymax - ymin)], -1).ravel().tolist()
                )
                me.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
                g = spec.worldbody.add_geom(
                    type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"t{a}_{b}_{lod}", pos=[cx, cy, 0]
                )
                g.name = f"t{a}_{b}_{lod}"
                g.contype = g.conaffinity = 0
    m = spec.compile()
    geoms = [
        [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"t{a}_{b}_{lod}") for a in range(na) for b in range(nb)]
        for lod in range(len(lod_steps))
    ]
    return [_tiles_in_world(m, g) for g in geoms]


def _tiles_in_world(m, geoms):
    import mujoco

    V, N, UV, F = [], [], [], []
    for g in geoms:
        k = m.geom_dataid[g]
        R = np.empty(9)
        mujoco.mju_quat2Mat(R, m.geom_quat[g])
        R = R.reshape(3, 3)
        v = slice(m.mesh_vertadr[k], m.mesh_vertadr[k] + m.mesh_vertnum[k])
        nn = slice(m.mesh_normaladr[k], m.mesh_normaladr[k] + m.mesh_normalnum[k])
        t = slice(m.mesh_texcoordadr[k], m.mesh_texcoordadr[k] + m.mesh_texcoordnum[k])
        f = slice(m.mesh_faceadr[k], m.mesh_faceadr[k] + m.mesh_facenum[k])
        V.append(m.mesh_vert[v].astype(np.float64) @ R.T + m.geom_pos[g])
        N.append(m.mesh_normal[nn].astype(np.float64) @ R.T)
        UV.append(m.mesh_texcoord[t].copy())
        F.append(np.stack([m.mesh_face[f], m.mesh_facenormal[f], m.mesh_facetexcoord[f]]))
    return np.stack(V), np.stack(N), np.stack(UV), np.stack(F)


def test_ground_tiles_are_the_meshes_the_compiler_would_make(drv):
    """The render model's tiles (one placeholder mesh per level, each tile's
    vertices, normals and texture coordinates written in after compiling) are,
    in the world frame, the meshes MuJoCo's compiler makes from each tile's
    own data: the same triangles and texture coordinates, vertices and normals
    within float32 rounding (the compiler moves a mesh to its centroid and
    principal axes, so the stored floats differ)."""
    from cropnav.robot_agent.sim.world import LOD_STEPS

    rw = drv._render_world
    ref = _spec_built_tiles(drv.course, LOD_STEPS)
    for lod in range(len(LOD_STEPS)):
        v, n, uv, f = _tiles_in_world(rw.model, rw.tile_geoms[:, lod])
        rv, rn, ruv, rf = ref[lod]
        assert np.array_equal(f, rf) and np.array_equal(uv, ruv)
        assert np.abs(v - rv).max() < 1e-6  # m
        assert np.abs(n - rn).max() < 1e-5
        assert np.allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-6)


def test_a_pooled_context_draws_another_world_exactly_as_a_fresh_one(monkeypatch):
    """A closed renderer's EGL context goes to a pool with its MjrContext; the
    next renderer, another world's, is made in it: only the meshes and
    textures are uploaded again (per call, so a loop beside it keeps ticking),
    and the frames are the same bit for bit as from a fresh context. A world
    whose model bakes something else into a context (another look's fog) gets
    a fresh MjrContext in the pooled GL context; the pool stays bounded."""
    import os

    from cropnav.robot_agent.sim import sensors

    if os.environ.get("MUJOCO_GL", "egl").lower() != "egl":
        pytest.skip("the pool is for EGL contexts")
    monkeypatch.setattr(sensors, "_gl_pool", [])

    def views(d):
        d.place(2.0, 0.3, 0.2)
        return [d.render_view(), d.render_view(lod=1), d.render_view(size=(160, 90))]

    def same(xs, ys):
        return all(np.array_equal(r0, r1) and np.array_equal(d0, d1) for (r0, d0), (r1, d1) in zip(xs, ys))

    drivers = []

    def driver(seed, **kw):
        drivers.append(SimDriver(world_seed=seed, course_params=PARAMS, **kw))
        return drivers[-1]

    try:
        b = driver(4)
        fresh4 = views(b)  # world 4 in a fresh context
        assert not b._renderer.reused_context
        b.close()
        monkeypatch.setattr(sensors, "_gl_pool", [])
        a = driver(3)
        fresh3 = views(a)
        gl, con = a._renderer.gl, a._renderer.con
        a._close_renderer()
        assert [(e.gl, e.con) for e in sensors._gl_pool] == [(gl, con)]
        c = driver(4)
        reused4 = views(c)  # world 4 drawn in world 3's MjrContext
        assert c._renderer.reused_context and c._renderer.con is con and sensors._gl_pool == []
        assert same(reused4, fresh4)
        assert np.abs(reused4[0][0].astype(float) - fresh3[0][0]).mean() > 1  # another world, really drawn
        c._close_renderer()
        assert same(views(a), fresh3)  # and world 3 again, after world 4
        a._close_renderer()
        later = driver(3, appearance=Appearance.two_months_later())
        later.advance(0.1)
        assert not later._renderer.reused_context and later._renderer.gl is gl
        for d in drivers:
            d.close()
        assert len(sensors._gl_pool) <= sensors._GL_POOL_SIZE
    finally:
        for d in drivers:
            d.close()


def test_warm_up_leaves_a_spare_context_that_the_first_background_build_draws_in(monkeypatch):
    """``warm_up`` (the live agent calls it before ticking) makes the renderer
    and one spare context, so that even the first world built in the
    background is drawn in a reused context (no whole MjrContext, which holds
    the GIL, beside the loop); it makes no second spare."""
    import os

    from cropnav.robot_agent.sim import sensors

    if os.environ.get("MUJOCO_GL", "egl").lower() != "egl":
        pytest.skip("the pool is for EGL contexts")
    monkeypatch.setattr(sensors, "_gl_pool", [])
    d = SimDriver(world_seed=3, course_params=PARAMS)
    try:
        d.warm_up()
        first = d._renderer
        assert first is not None and len(sensors._gl_pool) == 1
        d.warm_up()
        assert d._renderer is first and len(sensors._gl_pool) == 1
        d.prepare(4)
        d._pending[1].result(timeout=60)  # built on the prepare thread
        d.reset(seed=4)
        assert d._renderer.reused_context and d.world_seed == 4
        assert len(sensors._gl_pool) == 1  # world 3's renderer left its context for the next world
        d.advance(0.1)
    finally:
        d.close()
