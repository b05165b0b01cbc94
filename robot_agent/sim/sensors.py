"""Sensor models: the Zed2-like RGB-D camera, the IMU and the VIO.

Noise comes from seeded ``numpy.random.Generator`` objects owned by the
driver (one per sensor, so that switching the camera off in a rollout does not
change the IMU's noise), never from the wall clock.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import threading
import time
import weakref

import mujoco
import numpy as np

from . import world as worldmod

__all__ = ["CameraRenderer", "ImuModel", "SensorParams", "VioModel"]


@dataclasses.dataclass(frozen=True)
class SensorParams:
    camera_hz: float = 10.0
    imu_hz: float = 100.0
    vio_hz: float = 30.0
    depth_max: float = 20.0  # m; beyond (and sky): 0 = no return
    depth_noise: float = 0.004  # sigma = depth_noise * z^2 (stereo-like)
    # IMU (3DM-CV5 class, worse than its datasheet for mounting vibration)
    accel_noise: float = 0.05  # m/s^2 white, per 100 Hz sample
    accel_bias: float = 0.05  # m/s^2, per-episode constant bias sigma
    gyro_noise: float = 0.004  # rad/s
    gyro_bias: float = 0.003  # rad/s
    # VIO (T265 class): drift grows with distance travelled
    vio_pos_noise: float = 0.004  # m white
    vio_rot_noise: float = 0.002  # rad white
    vio_pos_walk: float = 0.01  # m per sqrt(m travelled)
    vio_yaw_walk: float = 0.003  # rad per sqrt(m travelled)
    vio_scale: float = 0.01  # per-episode scale error sigma
    vio_vel_noise: float = 0.02  # m/s
    vio_gyro_noise: float = 0.01  # rad/s


class ImuModel:
    """Accelerometer (with gravity) and gyro, both in base_link axes.

    Each sample is the mean of the physics steps in its 10 ms window (the
    IMU's anti-aliasing filter) plus a per-episode bias and white noise.
    """

    def __init__(self, rng: np.random.Generator, p: SensorParams):
        self.rng = rng
        self.p = p
        self.accel_bias = rng.normal(0.0, p.accel_bias, 3)
        self.gyro_bias = rng.normal(0.0, p.gyro_bias, 3)

    def measure(self, acc: np.ndarray, gyro: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = self.rng.standard_normal(6)
        return (acc + self.accel_bias + self.p.accel_noise * n[:3], gyro + self.gyro_bias + self.p.gyro_noise * n[3:])

    def get_state(self) -> dict:
        return {"rng": self.rng.bit_generator.state, "ab": self.accel_bias.copy(), "gb": self.gyro_bias.copy()}

    def set_state(self, st: dict) -> None:
        self.rng.bit_generator.state = st["rng"]
        self.accel_bias = st["ab"].copy()
        self.gyro_bias = st["gb"].copy()


def _rotz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _small_rot(v: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(v))
    if th < 1e-12:
        return np.eye(3)
    k = v / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * K @ K


class VioModel:
    """Visual-inertial odometry of base_link in odom, with drift.

    The estimate integrates the true displacement between samples, rotated
    by a yaw error and scaled by a per-episode scale error, plus a position
    random walk, all growing with the distance travelled; white noise is
    added on output.
    """

    def __init__(self, rng: np.random.Generator, p: SensorParams, pos: np.ndarray, R: np.ndarray):
        self.rng = rng
        self.p = p
        self.scale = 1.0 + rng.normal(0.0, p.vio_scale)
        self.yaw_err = 0.0
        self.est = pos.copy()
        self.last_true = pos.copy()

    def measure(self, pos: np.ndarray, R: np.ndarray, v_base: np.ndarray, w_base: np.ndarray):
        p = self.p
        dp = pos - self.last_true
        self.last_true = pos.copy()
        dist = float(np.linalg.norm(dp))
        n = self.rng.standard_normal(14)
        self.yaw_err += p.vio_yaw_walk * math.sqrt(dist) * n[0]
        Rz = _rotz(self.yaw_err)
        self.est = self.est + self.scale * (Rz @ dp) + p.vio_pos_walk * math.sqrt(dist) * n[1:4]
        out_p = self.est + p.vio_pos_noise * n[4:7]
        out_R = Rz @ R @ _small_rot(p.vio_rot_noise * n[7:10])
        v = v_base + p.vio_vel_noise * n[10:13]
        w = w_base + p.vio_gyro_noise * self.rng.standard_normal(3)
        return out_p, out_R, v, w

    def get_state(self) -> dict:
        return {
            "rng": self.rng.bit_generator.state,
            "scale": self.scale,
            "yaw": self.yaw_err,
            "est": self.est.copy(),
            "last": self.last_true.copy(),
        }

    def set_state(self, st: dict) -> None:
        self.rng.bit_generator.state = st["rng"]
        self.scale, self.yaw_err = st["scale"], st["yaw"]
        self.est, self.last_true = st["est"].copy(), st["last"].copy()


def _gl_context_class():
    """The GL backend MUJOCO_GL names now (mujoco picks one at import time,
    which may have been before robot_agent.sim set its egl default)."""
    gl = os.environ.get("MUJOCO_GL", "egl").lower()
    if gl == "egl":
        from mujoco.egl import GLContext
    elif gl == "osmesa":
        from mujoco.osmesa import GLContext
    else:
        GLContext = mujoco.GLContext
    return GLContext


# EGL contexts that closed renderers leave for the next ones (a new world's),
# each with its MjrContext: llvmpipe compiles its shaders for a context once
# (a renderer made in a used context takes half the CPU time, docs/SIM.md), and
# a world whose model bakes the same into a context (:func:`_context_key`) is
# drawn in the old MjrContext after its meshes and textures are uploaded again,
# one call per mesh: mujoco.MjrContext(model) holds the GIL for its whole
# upload (0.17 s), which stalls a loop ticking beside a world built in the
# background; between the per-mesh calls that loop runs.
# Two: a world prepared in the background renders while the last one still does.
_GL_POOL_SIZE = 2


@dataclasses.dataclass(eq=False)
class _PooledGL:
    gl: object
    con: mujoco.MjrContext | None  # None: a bare GL context
    key: tuple | None  # _context_key of the model ``con`` was made for


_gl_pool: list[_PooledGL] = []
_gl_pool_lock = threading.Lock()


def _context_key(m: mujoco.MjModel) -> tuple:
    """What ``mjr_makeContext`` takes from a model besides its meshes, textures
    and height fields (MuJoCo's render_context.c): the offscreen and shadow
    buffers, fog, the built-in shapes' resolution and haze, the materials'
    texture table, the textures' count and types, and the planes' grids. A
    context made for one model draws another with the same key, once those
    three are uploaded again (and its lists hold as many meshes and height
    fields; skins are not reused)."""
    v = m.vis
    planes = m.geom_type == mujoco.mjtGeom.mjGEOM_PLANE
    return (
        float(m.stat.extent),
        (v.global_.offwidth, v.global_.offheight, float(v.global_.linewidth)),
        (v.quality.offsamples, v.quality.shadowsize, v.quality.numslices, v.quality.numstacks, v.quality.numquads),
        tuple(float(x) for x in (v.map.fogstart, v.map.fogend, v.map.haze, v.map.shadowclip, v.map.shadowscale)),
        tuple(np.asarray(v.rgba.fog, float).tolist()) + tuple(np.asarray(v.rgba.haze, float).tolist()),
        (m.ntex, m.tex_type.tobytes(), m.nmat, m.mat_texid.tobytes(), m.mat_texuniform.tobytes()),
        m.mat_texrepeat.tobytes(),
        (m.geom_size[planes].tobytes(), m.geom_matid[planes].tobytes(), m.nskin),
    )


def _fits(entry: _PooledGL, key: tuple) -> bool:
    """Whether a pooled entry's MjrContext was made for a model with this key."""
    return entry.con is not None and entry.key == key


def _reusable(entry: _PooledGL, key: tuple, m: mujoco.MjModel) -> bool:
    """Whether the entry's MjrContext can draw ``m`` (key ``key``) once its meshes are uploaded."""
    assert entry.con is not None
    return (
        _fits(entry, key)
        and m.nskin == 0
        and m.nmesh <= entry.con.rangeMesh // 2
        and m.nhfield <= entry.con.rangeHField
    )


def _upload_world(m: mujoco.MjModel, con: mujoco.MjrContext) -> None:
    """Upload ``m``'s meshes, textures and height fields into a reused context
    (current on this thread), one call each: other threads run in between."""
    for i in range(m.nmesh):
        mujoco.mjr_uploadMesh(m, con, i)
    for i in range(m.ntex):
        mujoco.mjr_uploadTexture(m, con, i)
    for i in range(m.nhfield):
        mujoco.mjr_uploadHField(m, con, i)


def _egl_context_class():
    if os.environ.get("MUJOCO_GL", "egl").lower() != "egl":
        return None
    from mujoco.egl import GLContext

    return GLContext


def _take_gl(width: int, height: int, m: mujoco.MjModel, key: tuple):
    """(GL context current on this thread, MjrContext drawing ``m`` or None):
    a pooled pair made for ``m``'s ``key`` (its meshes and textures uploaded),
    else a pooled GL context (its old MjrContext freed), else a new one."""
    cls = _egl_context_class()
    entry = None
    if cls is not None:
        with _gl_pool_lock:
            fits = [e for e in _gl_pool if _fits(e, key)]
            entry = (fits or _gl_pool or [None])[-1]
            if entry is not None:
                _gl_pool.remove(entry)
    if entry is None:
        gl = _gl_context_class()(width, height)
        gl.make_current()
        return gl, None
    entry.gl.make_current()
    con = entry.con
    if con is not None and not _reusable(entry, key, m):
        con.free()
        con = None
    if con is not None:
        _upload_world(m, con)
    return entry.gl, con


def has_spare_context(m: mujoco.MjModel) -> bool:
    """Whether the pool holds a context that a renderer of ``m`` would reuse;
    True where contexts are not pooled (not EGL): there is nothing to warm,
    every renderer makes its own."""
    if _egl_context_class() is None:
        return True
    key = _context_key(m)
    with _gl_pool_lock:
        return any(_fits(e, key) for e in _gl_pool)


def _keep_gl(gl, con: mujoco.MjrContext | None, key: tuple | None) -> bool:
    """Put a context whose renderer closed (current on this thread) in the
    pool with its MjrContext, released from this thread; False where it is
    not kept."""
    cls = _egl_context_class()
    if cls is None or not isinstance(gl, cls) or sys.is_finalizing():
        return False
    with _gl_pool_lock:
        if len(_gl_pool) >= _GL_POOL_SIZE:
            return False
        if not _release_egl():
            return False
        _gl_pool.append(_PooledGL(gl, con, key))
    return True


class CameraRenderer:
    """Offscreen RGB-D rendering of the render model from the car's camera.

    One ``mjr_render`` per frame; colour and depth are read from the same
    pass. Headless: MUJOCO_GL=egl (osmesa works too, slower).
    """

    def __init__(self, world: worldmod.RenderWorld, width: int, height: int, hfov: float):
        self.world = world
        self.width, self.height = width, height
        self.hfov = hfov
        m = world.model
        self.data = mujoco.MjData(m)
        key = _context_key(m)  # once: the pool's lookup and this renderer's return to it
        self.gl, con = _take_gl(m.vis.global_.offwidth, m.vis.global_.offheight, m, key)
        self.reused_context = con is not None
        self.con = con if con is not None else mujoco.MjrContext(m, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.con)
        self.con.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self.scene = mujoco.MjvScene(m, maxgeom=4000)
        self.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        self.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self.scene.flags[mujoco.mjtRndFlag.mjRND_FOG] = 1
        self.scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 1
        self.opt = mujoco.MjvOption()
        for g in range(6):
            self.opt.geomgroup[g] = 1 if g < 3 else 0
        self.cam = mujoco.MjvCamera()
        self.cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self.cam.fixedcamid = world.camera
        extent = m.stat.extent
        near = np.float32(m.vis.map.znear * extent)
        far = np.float32(m.vis.map.zfar * extent)
        c = -(far + near) / (far - near)
        d = -(np.float32(2) * far * near) / (far - near)
        self._c = float(np.float32(-0.5) * c - np.float32(0.5))
        self._d = float(np.float32(-0.5) * d)
        self.far = float(far)
        self._rgb = np.empty((height, width, 3), np.uint8)
        self._depth = np.empty((height, width), np.float32)
        self.time_rgb = 0.0
        self.time_depth = 0.0
        self.frames = 0
        # free the GL objects at close(), garbage collection or interpreter exit
        # (before PyOpenGL is torn down), whichever comes first
        self._finalizer = weakref.finalize(self, _free_gl, self.con, self.gl, key)

    def detach(self) -> bool:
        """Release the GL context from the calling thread, so that the thread
        that renders can take it (``render`` makes it current each frame): a
        renderer made on a background thread (``SimDriver.prepare``) is then
        ready to draw at once. False where the backend cannot (not EGL): the
        caller then makes its renderer on the rendering thread."""
        return _release_egl()

    def render(
        self,
        qpos: np.ndarray,
        *,
        camera: mujoco.MjvCamera | None = None,
        lod: int | None = None,
        size: tuple[int, int] | None = None,
        depth: bool = True,
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """(rgb uint8 HxWx3, depth float32 HxW metres along the optical axis, 0 at
        the far plane) for the car at ``qpos``. ``camera`` replaces the car's
        camera (gallery views); ``lod`` forces one level for every tile."""
        t0 = time.perf_counter()
        m, dt = self.world.model, self.data
        dt.qpos[:] = qpos
        mujoco.mj_kinematics(m, dt)
        mujoco.mj_camlight(m, dt)
        cam = camera or self.cam
        if lod is not None:
            worldmod.set_all_tiles(self.world, lod)
        elif camera is None:
            cid = self.world.camera
            worldmod.lod_groups(self.world, dt.cam_xpos[cid], -dt.cam_xmat[cid].reshape(3, 3)[:, 2], self.hfov)
        w, h = size or (self.width, self.height)
        rect = mujoco.MjrRect(0, 0, w, h)
        self.gl.make_current()
        mujoco.mjv_updateScene(m, dt, self.opt, None, cam, mujoco.mjtCatBit.mjCAT_ALL, self.scene)
        mujoco.mjr_render(rect, self.scene, self.con)
        rgb = self._rgb if (w, h) == (self.width, self.height) else np.empty((h, w, 3), np.uint8)
        mujoco.mjr_readPixels(rgb, None, rect, self.con)
        rgb = np.flipud(rgb).copy()
        t1 = time.perf_counter()
        out_d = None
        if depth:
            buf = self._depth if (w, h) == (self.width, self.height) else np.empty((h, w), np.float32)
            mujoco.mjr_readPixels(None, buf, rect, self.con)
            z = self._d / (np.flipud(buf).astype(np.float64) + self._c)
            out_d = z.astype(np.float32)
        t2 = time.perf_counter()
        if camera is None and lod is None:
            self.time_rgb += t1 - t0
            self.time_depth += t2 - t1
            self.frames += 1
        return rgb, out_d

    def close(self) -> None:
        self._finalizer()
        self.con = None


def _release_egl() -> bool:
    """Let go of this thread's current EGL context (so that another thread can
    make it current); False where the backend is not EGL."""
    if os.environ.get("MUJOCO_GL", "egl").lower() != "egl":
        return False
    from mujoco import egl

    egl.EGL.eglMakeCurrent(egl.EGL_DISPLAY, egl.EGL.EGL_NO_SURFACE, egl.EGL.EGL_NO_SURFACE, egl.EGL.EGL_NO_CONTEXT)
    return True


def _free_gl(con, gl, key) -> None:
    # At interpreter exit the EGL display can be gone before this finalizer runs;
    # then there is nothing left to free (the process's GL state dies with it).
    try:
        gl.make_current()
    except Exception:
        pass
    else:
        if _keep_gl(gl, con, key):  # for the next renderer, its MjrContext too
            return
        try:
            con.free()
        except Exception:
            pass
    try:
        gl.free()
    except Exception:
        pass
