"""MuJoCo models of a course: one for physics, one for rendering.

The physics model holds the collision height field (``course.res`` spacing),
tree trunks as cylinders, and the car with its actuators and IMU. The render
model holds what the camera sees: the ground as square mesh tiles, each in a coarse
and a fine version, textured from one ground image (so the
renderer can draw near tiles fine, far ones coarse, and skip those behind the
camera: llvmpipe's cost is mostly triangles), trees with crowns, markers, the
car's visual geoms and the camera. Both share the car's joint layout, so the
physics ``qpos`` drives the render model directly.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import hashlib
import math
import time

import mujoco
import numpy as np

from . import car as carmod
from .course import Appearance, Course, TextureNoise, ground_texture, texture_size

__all__ = ["PhysicsWorld", "RenderWorld", "build_physics", "build_render"]

TIMESTEP = 1.0 / 300.0
HIDDEN_GROUP = 5
LOD_STEPS = (2, 8)  # fine and coarse render tiles: every 2nd / 8th physics vertex


@dataclasses.dataclass(eq=False)
class PhysicsWorld:
    model: mujoco.MjModel
    chassis: int  # body id
    wheels: np.ndarray  # (4,) body ids of the wheels (fl, fr, rl, rr)
    tree_geoms: tuple[int, int]  # [first, last) geom ids of the trunks
    obstacle_geoms: tuple[int, int]  # [first, last) geom ids of the obstacles (right after the trunks)
    car_geoms: tuple[int, int]  # [first, last) geom ids of the car
    terrain_geom: int
    accel_adr: int
    gyro_adr: int
    drive_act: np.ndarray  # (4,) actuator ids
    steer_act: np.ndarray  # (2,) actuator ids


@dataclasses.dataclass(eq=False)
class RenderWorld:
    model: mujoco.MjModel
    camera: int  # the zed camera id
    tile_centres: np.ndarray  # (T, 2)
    tile_geoms: np.ndarray  # (T, 2): fine, coarse geom ids
    tree_xy: np.ndarray  # (N, 2)
    tree_geoms: list[list[int]]


def _ground_height(course: Course, x: float, y: float) -> float:
    return float(course.height_at(x, y))


def build_physics(course: Course, car: carmod.CarParams) -> PhysicsWorld:
    h = course.heights
    ny, nx = h.shape
    zmin, zmax = float(h.min()), float(h.max())
    zr = max(zmax - zmin, 1e-3)
    xmin, xmax, ymin, ymax = course.bounds
    hx, hy = 0.5 * (xmax - xmin), 0.5 * (ymax - ymin)
    trees = []
    for i, t in enumerate(course.trees):
        z = _ground_height(course, t.x, t.y)
        trees.append(
            f'<geom name="tree{i}" type="cylinder" size="{t.radius:.4f} {0.5 * t.height + 0.2:.4f}"'
            f' pos="{t.x:.4f} {t.y:.4f} {z - 0.2 + 0.5 * t.height + 0.2:.4f}" contype="1" conaffinity="0" friction="0.6"/>'
        )
    tree_xml = "\n".join(trees + [_obstacle_geom(o, i, physics=True) for i, o in enumerate(course.obstacles)])
    xml = f"""<mujoco model="cropnav_physics">
<compiler angle="radian" autolimits="true"/>
<option timestep="{TIMESTEP:.10f}" integrator="implicitfast"/>
<asset><hfield name="terrain" nrow="{ny}" ncol="{nx}" size="{hx:.6f} {hy:.6f} {zr:.6f} 0.5"/></asset>
<worldbody>
<geom name="terrain" type="hfield" hfield="terrain" pos="{xmin + hx:.6f} {ymin + hy:.6f} {zmin:.6f}"
 contype="1" conaffinity="0" friction="0.9 0.02 0.002"/>
{tree_xml}
{carmod.car_xml(car, physics=True)}
</worldbody>
{carmod.actuators_xml(car)}
{carmod.sensors_xml()}
</mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    m.hfield_data[:] = ((h - zmin) / zr).reshape(-1)
    name = lambda t, n: mujoco.mj_name2id(m, t, n)  # noqa: E731
    B, G, A, S = (
        mujoco.mjtObj.mjOBJ_BODY,
        mujoco.mjtObj.mjOBJ_GEOM,
        mujoco.mjtObj.mjOBJ_ACTUATOR,
        mujoco.mjtObj.mjOBJ_SENSOR,
    )
    chassis = name(B, "chassis")
    car_geom_ids = [g for g in range(m.ngeom) if m.geom_bodyid[g] != 0]
    tg = (name(G, "tree0"), name(G, "tree0") + len(course.trees)) if course.trees else (0, 0)
    og = (name(G, "obstacle0"), name(G, "obstacle0") + len(course.obstacles)) if course.obstacles else (0, 0)
    return PhysicsWorld(
        model=m,
        chassis=chassis,
        wheels=np.array([name(B, f"{w}_wheel") for w in carmod.WHEELS]),
        tree_geoms=tg,
        obstacle_geoms=og,
        car_geoms=(min(car_geom_ids), max(car_geom_ids) + 1),
        terrain_geom=name(G, "terrain"),
        accel_adr=int(m.sensor_adr[name(S, "accel")]),
        gyro_adr=int(m.sensor_adr[name(S, "gyro")]),
        drive_act=np.array([name(A, f"{w}_drive") for w in carmod.WHEELS]),
        steer_act=np.array([name(A, f"{w}_steer") for w in ("fl", "fr")]),
    )


def _obstacle_geom(o, i: int, *, physics: bool) -> str:
    """One obstacle as an MJCF geom: solid in the physics model (touching it
    is a collision), coloured and matte in the render model."""
    c, s = math.cos(0.5 * o.yaw), math.sin(0.5 * o.yaw)
    if o.kind == "box":
        shape = f'type="box" size="{o.size[0]:.4f} {o.size[1]:.4f} {o.size[2]:.4f}" pos="{o.x:.4f} {o.y:.4f} {o.z + o.size[2] - 0.02:.4f}"'
        quat = f'quat="{c:.6f} 0 0 {s:.6f}"'
    elif o.kind == "boulder":
        shape = f'type="sphere" size="{o.size[0]:.4f}" pos="{o.x:.4f} {o.y:.4f} {o.z:.4f}"'
        quat = ""
    else:  # a log: the cylinder's axis along the yawed x axis, resting on the ground
        shape = (
            f'type="cylinder" size="{o.size[0]:.4f} {o.size[1]:.4f}" '
            f'pos="{o.x:.4f} {o.y:.4f} {o.z + o.size[0] - 0.02:.4f}"'
        )
        # yaw about z, then lay the cylinder's z axis along x: R = Rz(yaw) Ry(pi/2)
        q = _quat_mul((c, 0.0, 0.0, s), (math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0))
        quat = f'quat="{q[0]:.6f} {q[1]:.6f} {q[2]:.6f} {q[3]:.6f}"'
    if physics:
        return f'<geom name="obstacle{i}" {shape} {quat} contype="1" conaffinity="0" friction="0.6"/>'
    return f'<geom name="obstacle{i}" {shape} {quat} rgba="{_rgb(o.rgb)} 1" contype="0" conaffinity="0"/>'


def _quat_mul(a, b) -> tuple[float, float, float, float]:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def _rgb(v) -> str:
    return " ".join(f"{min(max(float(x), 0.0), 1.0):.4f}" for x in v)


def build_render(
    course: Course,
    appearance: Appearance,
    car: carmod.CarParams,
    *,
    max_width: int = 1280,
    max_height: int = 720,
    noise: TextureNoise | concurrent.futures.Future | None = None,
    timing: dict[str, tuple[float, float]] | None = None,
) -> RenderWorld:
    """The render model; ``noise``: the ground texture's random fields drawn
    beforehand (course.texture_noise, or a future of them). ``timing`` gets
    (wall s, CPU s of its thread) of "texture" (painting, on a worker thread,
    its wait for ``noise`` included), "render_model" (the model, here) and
    "texture_wait" (here, for the painting)."""
    ap = appearance
    timing = {} if timing is None else timing
    # the texture is painted on a worker thread while the model compiles here
    # (numpy, OpenCV and MuJoCo's compiler release the GIL)
    with concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="cropnav-texture") as pool:
        painting = pool.submit(timed, timing, "texture", ground_texture, course, ap, noise=noise)
        try:
            return _build_render(course, ap, car, painting, timing, max_width=max_width, max_height=max_height)
        finally:
            painting.cancel()


def timed(timing: dict[str, tuple[float, float]], name: str, fn, *args, **kwargs):
    """``fn(*args, **kwargs)``, its wall time and its thread's CPU time put in ``timing[name]``."""
    w, c = time.perf_counter(), time.thread_time()
    try:
        return fn(*args, **kwargs)
    finally:
        timing[name] = (time.perf_counter() - w, time.thread_time() - c)


def _build_render(
    course: Course,
    ap: Appearance,
    car: carmod.CarParams,
    painting: concurrent.futures.Future,
    timing: dict[str, tuple[float, float]],
    *,
    max_width: int,
    max_height: int,
) -> RenderWorld:
    w0, c0 = time.perf_counter(), time.thread_time()
    p = course.params
    xmin, xmax, ymin, ymax = course.bounds
    T = p.tile
    na, nb = int(round((xmax - xmin) / T)), int(round((ymax - ymin) / T))
    cells = int(round(T / course.res))
    b = ap.brightness
    sun = ap.sun_direction

    assets = [
        f'<texture name="sky" type="skybox" builtin="gradient" rgb1="{_rgb(np.array([0.55, 0.70, 0.90]) * b)}"'
        f' rgb2="{_rgb(np.array([0.90, 0.92, 0.95]) * b)}" width="32" height="192"/>',
        '<material name="bark" rgba="0.33 0.27 0.21 1" specular="0" shininess="0"/>',
        '<material name="bark2" rgba="0.42 0.37 0.31 1" specular="0" shininess="0"/>',
    ]
    crown_cols = [np.array([0.16, 0.30, 0.11]), np.array([0.22, 0.36, 0.13]), np.array([0.28, 0.38, 0.14])]
    for k, c in enumerate(crown_cols):
        c = c * (1.0 + 0.25 * (ap.grass_amount - 0.3))
        assets.append(f'<material name="crown{k}" rgba="{_rgb(c)} 1" specular="0" shininess="0"/>')
    geoms = []
    nx_t, ny_t = texture_size(course)
    assets.append(
        f'<texture name="ground" type="2d" builtin="flat" width="{nx_t}" height="{ny_t}" rgb1="0.5 0.5 0.5"/>'
    )
    assets.append('<material name="ground" texture="ground" specular="0" shininess="0" reflectance="0"/>')
    rng = np.random.default_rng(np.random.SeedSequence([course.seed, 0x7BEE]))
    tree_geom_names = []
    for i, t in enumerate(course.trees):
        z = _ground_height(course, t.x, t.y)
        names = [f"trunk{i}", f"crown{i}a", f"crown{i}b"]
        bark = "bark" if rng.random() < 0.6 else "bark2"
        cm = f"crown{int(rng.integers(0, 3))}"
        geoms.append(
            f'<geom name="{names[0]}" type="cylinder" size="{t.radius:.4f} {0.5 * t.height + 0.2:.4f}"'
            f' pos="{t.x:.4f} {t.y:.4f} {z + 0.5 * t.height - 0.2 + 0.2:.4f}" material="{bark}" contype="0" conaffinity="0"/>'
        )
        for nm, (dx, dy, dz, sc) in zip(names[1:], [(0, 0, 0, 1.0), tuple(rng.uniform(-0.5, 0.5, 3)) + (0.7,)]):
            r = t.crown_radius * sc
            geoms.append(
                f'<geom name="{nm}" type="ellipsoid" size="{r:.3f} {r:.3f} {0.8 * r:.3f}"'
                f' pos="{t.x + dx:.3f} {t.y + dy:.3f} {z + t.crown_z + dz:.3f}" material="{cm}" contype="0" conaffinity="0"/>'
            )
        tree_geom_names.append(names)
    geoms += [_obstacle_geom(o, i, physics=False) for i, o in enumerate(course.obstacles)]
    for i, (x, y, z, r, col) in enumerate(p.markers):
        assets.append(f'<material name="marker{i}" rgba="{_rgb(col)} 1" emission="1" specular="0"/>')
        geoms.append(
            f'<geom name="marker{i}" type="sphere" size="{r}" pos="{x} {y} {z}" material="marker{i}" contype="0" conaffinity="0"/>'
        )
    sd = -sun
    xml = f"""<mujoco model="cropnav_render">
<compiler angle="radian" autolimits="true"/>
<statistic extent="5" center="0 0 0"/>
<visual>
<global offwidth="{max_width}" offheight="{max_height}"/>
<quality shadowsize="0" offsamples="0" numslices="12" numstacks="6"/>
<headlight ambient="0.08 0.08 0.08" diffuse="0 0 0" specular="0 0 0"/>
<map znear="0.005" zfar="12" fogstart="3" fogend="8"/>
<rgba fog="{_rgb(np.array([0.78, 0.82, 0.86]) * b)} 1" haze="{_rgb(np.array([0.85, 0.88, 0.92]) * b)} 1"/>
</visual>
<asset>
{chr(10).join(assets)}
</asset>
<worldbody>
<light name="sun" directional="true" castshadow="false" dir="{sd[0]:.4f} {sd[1]:.4f} {sd[2]:.4f}"
 diffuse="{_rgb([0.72 * b] * 3)}" ambient="{_rgb([0.32 * b] * 3)}" specular="0 0 0"/>
{chr(10).join(geoms)}
{carmod.car_xml(car, physics=False)}
</worldbody>
</mujoco>"""
    spec = mujoco.MjSpec.from_string(xml)
    # ground: mesh tiles (fine and coarse) with texture coordinates into the one
    # ground texture. Every tile of a level of detail has the same triangles, so
    # each refers to one placeholder mesh file: MuJoCo processes it once per
    # process (its mesh cache) instead of every tile of every world, and the
    # tile's own vertices, normals and texture coordinates are written into the
    # compiled model afterwards (_fill_tiles).
    layout = _tile_layout(cells, course.res, T)
    spec.assets = layout.assets
    centres = [(xmin + (a + 0.5) * T, ymin + (bb + 0.5) * T) for a in range(na) for bb in range(nb)]
    names = list(range(len(centres)))
    for lod in range(len(LOD_STEPS)):  # all fine meshes, then all coarse: one block each in mesh_vert
        for k in names:
            me = spec.add_mesh(name=f"tile{k}_{lod}")
            me.file = layout.files[lod]
            me.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
    for k, (cx, cy) in enumerate(centres):
        for lod in range(len(LOD_STEPS)):
            g = spec.worldbody.add_geom()
            g.name = f"tile{k}_{lod}"
            g.type = mujoco.mjtGeom.mjGEOM_MESH
            g.meshname = f"tile{k}_{lod}"
            g.material = "ground"
            g.pos = [cx, cy, 0.0]
            g.contype = 0
            g.conaffinity = 0
            g.group = HIDDEN_GROUP
    m = spec.compile()
    G = mujoco.mjtObj.mjOBJ_GEOM
    tile_geoms = np.array([[mujoco.mj_name2id(m, G, f"tile{k}_{lod}") for lod in range(2)] for k in names], np.int64)
    _fill_tiles(m, course, layout, na, nb, tile_geoms)
    timing["render_model"] = (time.perf_counter() - w0, time.thread_time() - c0)
    tex = timed(timing, "texture_wait", painting.result)
    tid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TEXTURE, "ground")
    adr = m.tex_adr[tid]
    m.tex_data[adr : adr + tex.size] = tex.reshape(-1)
    tree_geoms = [[mujoco.mj_name2id(m, G, n) for n in names] for names in tree_geom_names]
    return RenderWorld(
        model=m,
        camera=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "zed"),
        tile_centres=np.array(centres, np.float64),
        tile_geoms=tile_geoms,
        tree_xy=np.array([(t.x, t.y) for t in course.trees], np.float64).reshape(-1, 2),
        tree_geoms=tree_geoms,
    )


def _tile_faces(n: int) -> np.ndarray:
    """The triangles (F, 3) of an n x n vertex tile (the same for every tile and course)."""
    a_ = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).ravel()
    return np.stack([a_, a_ + 1, a_ + n + 1, a_, a_ + n + 1, a_ + n], axis=1).reshape(-1, 3).astype(np.int32)


@dataclasses.dataclass(frozen=True, eq=False)
class _TileLayout:
    """The tiles' triangles per level of detail, and a placeholder mesh file of
    each (a flat tile with those triangles) that every tile's mesh refers to."""

    cells: int  # physics cells along a tile's side
    sizes: tuple[int, ...]  # vertices along a tile's side, per level
    faces: tuple[np.ndarray, ...]  # (F, 3) int32 per level
    files: tuple[str, ...]
    assets: dict[str, bytes]


@functools.lru_cache(maxsize=4)
def _tile_layout(cells: int, res: float, tile: float) -> _TileLayout:
    sizes, faces, files, assets = [], [], [], {}
    for step in LOD_STEPS:
        n = cells // step + 1
        f = _tile_faces(n)
        g = np.arange(n) * (step * res) - 0.5 * tile
        X, Y = np.meshgrid(g, g)
        vert = np.stack([X, Y, np.zeros_like(X)], axis=-1).reshape(-1, 3).astype(np.float32)
        normal = np.tile(np.array([0.0, 0.0, 1.0], np.float32), (n * n, 1))
        uv = np.stack([(X / tile + 0.5), (Y / tile + 0.5)], axis=-1).reshape(-1, 2).astype(np.float32)
        # MuJoCo's binary .msh: counts of vertices, normals, texture coordinates, faces; then the arrays
        data = b"".join(
            [np.array([n * n, n * n, n * n, len(f)], np.int32).tobytes(), vert.tobytes(), normal.tobytes()]
            + [uv.tobytes(), f.tobytes()]
        )
        # named by its content: MuJoCo's mesh cache is keyed by the file name
        name = f"cropnav_tile_{n}_{hashlib.sha1(data).hexdigest()[:12]}.msh"
        sizes.append(n)
        faces.append(f)
        files.append(name)
        assets[name] = data
    return _TileLayout(cells, tuple(sizes), tuple(faces), tuple(files), assets)


def _fill_tiles(
    m: mujoco.MjModel, course: Course, layout: _TileLayout, na: int, nb: int, tile_geoms: np.ndarray
) -> None:
    """Write each tile's vertices (its heights), normals and texture coordinates
    into the compiled render model, in place of the placeholder's: the tile's
    vertices in its own frame (the geom at the tile centre, not rotated), the
    normals as MuJoCo's compiler makes them (:func:`_vertex_normals`), and the
    geoms' bounds from them. Only drawing reads these meshes: the tiles collide
    with nothing and nothing casts rays at the render model (the meshes' BVH and
    convex hull stay the placeholder's). The compiler would also have moved each
    mesh to its centroid and principal axes; drawn, the two differ by float32
    rounding of the vertices (1e-7 m: a few edge pixels, docs/SIM.md)."""
    h = course.heights
    xmin, xmax, ymin, ymax = course.bounds
    W_m, H_m = xmax - xmin, ymax - ymin
    T = course.params.tile
    cells, res = layout.cells, course.res
    cx = xmin + (np.arange(na) + 0.5) * T
    cy = ymin + (np.arange(nb) + 0.5) * T
    for lod, step in enumerate(LOD_STEPS):
        n = layout.sizes[lod]
        geoms = tile_geoms[:, lod]
        meshes = m.geom_dataid[geoms]
        nv, nf = n * n, len(layout.faces[lod])
        # the meshes are one block, in tile order, with the placeholder's triangles
        v0, n0, t0, f0 = (
            int(a[meshes[0]]) for a in (m.mesh_vertadr, m.mesh_normaladr, m.mesh_texcoordadr, m.mesh_faceadr)
        )
        k = np.arange(len(meshes))
        if not (
            np.array_equal(m.mesh_vertadr[meshes], v0 + nv * k)
            and np.array_equal(m.mesh_normaladr[meshes], n0 + nv * k)
            and np.array_equal(m.mesh_texcoordadr[meshes], t0 + nv * k)
            and np.array_equal(m.mesh_faceadr[meshes], f0 + nf * k)
            and (m.mesh_vertnum[meshes] == nv).all()
            and (m.mesh_normalnum[meshes] == nv).all()
            and (m.mesh_texcoordnum[meshes] == nv).all()
            and (m.mesh_facenum[meshes] == nf).all()
        ):
            raise RuntimeError("MuJoCo laid out the ground tiles' meshes unexpectedly")
        block = slice(f0, f0 + nf * len(meshes))
        want = np.tile(layout.faces[lod], (len(meshes), 1))
        for arr in (m.mesh_face, m.mesh_facenormal, m.mesh_facetexcoord):
            if not np.array_equal(arr[block], want):
                raise RuntimeError("MuJoCo reordered the ground tiles' triangles")
        # vertex (i, j) of tile (a, b): physics vertex (b * cells + i * step, a * cells + j * step),
        # computed as the tiles always were (float64, then float32 in the model)
        js = np.arange(na)[:, None] * cells + np.arange(n)[None, :] * step  # (na, n) columns
        is_ = np.arange(nb)[:, None] * cells + np.arange(n)[None, :] * step  # (nb, n) rows
        gx = xmin + js * res
        gy = ymin + is_ * res
        vert = np.empty((na, nb, n, n, 3))
        vert[..., 0] = (gx - cx[:, None])[:, None, None, :]
        vert[..., 1] = (gy - cy[:, None])[None, :, :, None]
        vert[..., 2] = h[is_[None, :, :, None], js[:, None, None, :]]
        uv = np.empty((na, nb, n, n, 2))
        uv[..., 0] = ((gx - xmin) / W_m)[:, None, None, :]
        uv[..., 1] = ((gy - ymin) / H_m)[None, :, :, None]
        normal = _vertex_normals(vert)
        m.mesh_vert[v0 : v0 + nv * len(meshes)] = vert.reshape(-1, 3)
        m.mesh_normal[n0 : n0 + nv * len(meshes)] = normal.reshape(-1, 3)
        m.mesh_texcoord[t0 : t0 + nv * len(meshes)] = uv.reshape(-1, 2)
        m.mesh_pos[meshes] = 0.0
        m.mesh_quat[meshes] = (1.0, 0.0, 0.0, 0.0)
        m.geom_pos[geoms] = np.stack([np.repeat(cx, nb), np.tile(cy, na), np.zeros(na * nb)], axis=1)
        m.geom_quat[geoms] = (1.0, 0.0, 0.0, 0.0)
        v = vert.reshape(na * nb, nv, 3)
        lo, hi = v.min(axis=1), v.max(axis=1)
        m.geom_aabb[geoms] = np.concatenate([0.5 * (lo + hi), 0.5 * (hi - lo)], axis=1)
        m.geom_size[geoms] = 0.5 * (hi - lo)
        m.geom_rbound[geoms] = np.sqrt((v * v).sum(axis=2).max(axis=1))


def _vertex_normals(vert: np.ndarray) -> np.ndarray:
    """Vertex normals (..., n, n, 3) of grid tiles (..., n, n, 3) triangulated as
    :func:`_tile_faces`, the way MuJoCo's compiler makes a mesh's normals when
    none are given: the sum of the faces' normals weighted by their areas,
    less the faces more than acos(0.8) off that sum, normalised."""
    v = np.moveaxis(vert, -1, 0)  # components first: (3, ..., n, n)
    v00, v01, v10, v11 = v[..., :-1, :-1], v[..., :-1, 1:], v[..., 1:, :-1], v[..., 1:, 1:]

    def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])

    def unit(c: np.ndarray) -> np.ndarray:
        return c / np.maximum(np.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2]), 1e-300)

    diag = v11 - v00
    ca = cross(v01 - v00, diag)  # triangle (a, a + 1, a + n + 1): its normal times twice its area
    cb = cross(diag, v10 - v00)  # triangle (a, a + n + 1, a + n)

    def spread(fa, fb) -> np.ndarray:  # each triangle's share to its three corners
        out = np.zeros(v.shape)
        out[..., :-1, :-1] += fa[0] + fb[0]  # a, in both triangles
        out[..., :-1, 1:] += fa[1]
        out[..., 1:, 1:] += fa[2] + fb[1]  # a + n + 1, in both
        out[..., 1:, :-1] += fb[2]
        return out

    total = spread((ca, ca, ca), (cb, cb, cb))
    un, ua, ub = unit(total), unit(ca), unit(cb)

    def off(u: np.ndarray, c: np.ndarray, corner: np.ndarray) -> np.ndarray:
        return c * ((u[0] * corner[0] + u[1] * corner[1] + u[2] * corner[2]) < 0.8)

    u00, u01, u10, u11 = un[..., :-1, :-1], un[..., :-1, 1:], un[..., 1:, :-1], un[..., 1:, 1:]
    total -= spread(
        (off(ua, ca, u00), off(ua, ca, u01), off(ua, ca, u11)), (off(ub, cb, u00), off(ub, cb, u11), off(ub, cb, u10))
    )
    length = np.sqrt(total[0] * total[0] + total[1] * total[1] + total[2] * total[2])
    flat = length <= 1e-15
    total /= np.where(flat, 1.0, length)
    total[:, flat] = np.array([0.0, 0.0, 1.0])[:, None]
    return np.moveaxis(total, 0, -1)


def lod_groups(
    world: RenderWorld,
    cam_pos: np.ndarray,
    cam_forward: np.ndarray,
    hfov: float,
    *,
    fine_dist: float = 5.0,
    max_dist: float = 42.0,
) -> None:
    """Show near tiles fine and far ones coarse, hide what is behind or beyond
    ``max_dist`` (writes ``model.geom_group``, which only affects drawing)."""
    m = world.model
    fwd = np.asarray(cam_forward[:2], np.float64)
    nf = np.linalg.norm(fwd)
    rel = world.tile_centres - cam_pos[:2]
    dist = np.hypot(rel[:, 0], rel[:, 1])
    half_diag = (
        0.5
        * math.sqrt(2.0)
        * (world.tile_centres[1, 1] - world.tile_centres[0, 1] if len(world.tile_centres) > 1 else 4.0)
    )
    if nf < 1e-3:  # looking straight down: everything within range
        vis = dist < max_dist
    else:
        fwd = fwd / nf
        ang = np.abs(np.arctan2(fwd[0] * rel[:, 1] - fwd[1] * rel[:, 0], rel @ fwd))
        slack = np.arcsin(np.clip(half_diag / np.maximum(dist, 1e-6), 0, 1))
        vis = (dist < half_diag + 1.0) | ((ang < 0.5 * hfov + slack) & (dist < max_dist))
    fine = vis & (dist < fine_dist + half_diag)
    m.geom_group[world.tile_geoms[:, 0]] = np.where(fine, 0, HIDDEN_GROUP)
    m.geom_group[world.tile_geoms[:, 1]] = np.where(vis & ~fine, 0, HIDDEN_GROUP)
    if len(world.tree_xy):
        rel = world.tree_xy - cam_pos[:2]
        d = np.hypot(rel[:, 0], rel[:, 1])
        if nf < 1e-3:
            tv = d < max_dist
        else:
            ang = np.abs(np.arctan2(fwd[0] * rel[:, 1] - fwd[1] * rel[:, 0], rel @ fwd))
            tv = (d < 3.0) | ((ang < 0.5 * hfov + np.arcsin(np.clip(2.5 / np.maximum(d, 1e-6), 0, 1))) & (d < max_dist))
        for g, v in zip(world.tree_geoms, tv):
            m.geom_group[g] = 0 if v else HIDDEN_GROUP


def set_all_tiles(world: RenderWorld, lod: int) -> None:
    m = world.model
    m.geom_group[world.tile_geoms[:, lod]] = 0
    m.geom_group[world.tile_geoms[:, 1 - lod]] = HIDDEN_GROUP
    for g in world.tree_geoms:
        m.geom_group[g] = 0
