"""SimDriver: the MuJoCo course behind the :class:`robot_agent.driver.Driver` interface.

Lockstep by default: ``advance(seconds)`` computes physics and sensors as
fast as the CPU allows and the same seed and commands give the same
readings, bit for bit. ``realtime=True`` also waits for the wall clock.

Clock: physics steps of 1/300 s; every stamp is ``step / 300``. The IMU
samples every 3 steps (100 Hz), the VIO every 10 (30 Hz), the camera every 30
(10 Hz). Readings of one stamp come IMU, VIO, camera.
"""

from __future__ import annotations

import concurrent.futures
import copy
import dataclasses
import math
import threading
import time as _time

import mujoco
import numpy as np

from cropnav.planner.geometry import CameraModel, matrix_to_quat

from ..driver import (
    CameraFrame,
    Command,
    CommandLimits,
    Driver,
    ImuSample,
    Reading,
    Termination,
    VioPose,
)
from . import car as carmod
from . import world as worldmod
from .course import (
    TERRAIN_PHYSICS,
    TERRAIN_TYPES,
    Appearance,
    AppearanceRanges,
    Course,
    CourseParams,
    generate_course,
    texture_noise,
)
from .sensors import CameraRenderer, ImuModel, SensorParams, VioModel, has_spare_context

__all__ = ["GroundTruth", "SimDriver", "SimState", "TerminationParams"]

STEPS_PER_SECOND = 300
# What TerminationParams.continue_after simulates past: the car is still on
# the ground and in the world (not flipped, not off the map or the straw).
CONTINUED = (Termination.COLLISION, Termination.STUCK)
IMU_EVERY = 3
VIO_EVERY = 10
CAMERA_EVERY = 30

_RR = np.array([TERRAIN_PHYSICS[k].rolling_resistance for k in range(len(TERRAIN_TYPES))])
_VISC = np.array([TERRAIN_PHYSICS[k].viscous for k in range(len(TERRAIN_TYPES))])


@dataclasses.dataclass(frozen=True)
class TerminationParams:
    """When a run can no longer go on by itself (``SimDriver.termination()``).

    ``off_path`` is the paper's "gets off the straw blanket": the car's centre
    (the ground point halfway between the axles) lies more than
    ``off_path_margin`` beyond the blanket's edge -- with the default 0.25 m
    (the car's half width over the tyres) no wheel is on the straw any more --
    for longer than ``off_path_grace`` seconds without coming back. Off in
    collection (random commands leave the straw by design), on in
    ``cropnav eval nav --protocol paper``. docs/NAVIGATION.md gives the figures
    it was chosen from.
    """

    stuck_window: float = 2.0  # s
    stuck_min_command: float = 0.25  # m/s: |commanded speed| at least this, all the window
    stuck_max_motion: float = 0.20  # m moved over the window at most
    flip_tilt: float = math.radians(70.0)  # base z axis this far from vertical
    map_margin: float = 0.5  # m inside the map's edge
    off_path: bool = False
    off_path_margin: float = 0.25  # m beyond the straw edge (car centre)
    off_path_grace: float = 0.5  # s continuously beyond it
    # Real terminations for collection: a collision or a stall is reported
    # this many seconds after it happened, and the car is simulated meanwhile
    # (pushing against the trunk, wheels spinning in the ditch), so that the
    # log holds "throttle on, car not moving" instead of a pose held by the
    # labeller. A flip, leaving the map or the straw during them ends the run
    # at once. 0 (the default): reported when it happens, as before.
    continue_after: float = 0.0

    @classmethod
    def paper(cls, **overrides) -> TerminationParams:
        """The paper's protocol: off the straw blanket ends a run too."""
        return cls(off_path=True, **overrides)


@dataclasses.dataclass(frozen=True, kw_only=True)
class GroundTruth:
    """The true state, for evaluation only (never a sensor)."""

    stamp: float
    position: np.ndarray  # (3,) base_link in odom (= course frame)
    orientation: np.ndarray  # (4,) x, y, z, w
    linear_velocity: np.ndarray  # (3,) base_link
    angular_velocity: np.ndarray  # (3,) base_link
    linear_acceleration: np.ndarray  # (3,) base_link, gravity included, last IMU window, noise free
    steering: float  # rad, the steering servo's bicycle angle
    wheel_terrain: tuple[str, str, str, str]  # under fl, fr, rl, rr
    terrain: str  # under the centre of the wheelbase
    s: float  # along the course centreline
    d: float  # left of the course centreline
    odometer: float  # m driven since reset

    @property
    def yaw(self) -> float:
        x, y, z, w = self.orientation
        return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


@dataclasses.dataclass(frozen=True, eq=False)
class SimState:
    """A snapshot of everything that decides the future: physics, sensor
    noise generators, filters, command, termination bookkeeping."""

    world_seed: int
    episode: int
    physics: np.ndarray
    python: dict


@dataclasses.dataclass(frozen=True)
class _World:
    seed: int
    course: Course
    physics: worldmod.PhysicsWorld
    render: worldmod.RenderWorld | None
    renderer: CameraRenderer | None = None  # made on the prepare thread, ready to draw
    appearance: Appearance | None = None
    # stage -> (wall s, CPU s of the thread that ran it); "total": wall and the whole process's CPU
    timing: dict[str, tuple[float, float]] = dataclasses.field(default_factory=dict)


class SimDriver(Driver):
    """The simulated Raicart on a generated course.

    ``odom`` is the course frame: origin at the nominal start pose (path
    centreline, heading +x, ground z = 0). The car is placed there and
    settles on its suspension before time 0, so the VIO starts within a few
    millimetres of identity (exactly at the true pose).
    """

    name = "sim"

    def __init__(
        self,
        *,
        world_seed: int = 0,
        appearance: Appearance | None = None,
        realtime: bool = False,
        render: bool = True,
        course_params: CourseParams | None = None,
        car_params: carmod.CarParams | None = None,
        sensor_params: SensorParams | None = None,
        termination_params: TerminationParams | None = None,
        appearance_ranges: AppearanceRanges | None = None,
    ):
        # appearance_ranges: every world its own look, Appearance.for_world(seed)
        # (training worlds; never near the held-out look); `appearance` is then the current world's
        if appearance is not None and appearance_ranges is not None:
            raise ValueError("give an appearance or appearance_ranges, not both")
        self.appearance_ranges = appearance_ranges
        self.appearance = appearance or Appearance()
        self.realtime = bool(realtime)
        self.render_enabled = bool(render)
        self.course_params = course_params or CourseParams()
        self.car_params = car_params or carmod.CarParams()
        self.sensor_params = sensor_params or SensorParams()
        self.term_params = termination_params or TerminationParams()
        self.limits: CommandLimits = self.car_params.limits
        self.camera: CameraModel = carmod.camera_model(self.car_params)
        self._hfov = 2 * math.atan(0.5 * self.camera.width / self.camera.fx)
        self.world_seed: int | None = None
        self.episode = 0
        self._renderer: CameraRenderer | None = None
        self._render_world: worldmod.RenderWorld | None = None
        self._pool: concurrent.futures.ThreadPoolExecutor | None = None
        self._pending: tuple[int, concurrent.futures.Future[_World]] | None = None
        self.course: Course
        self.timing = {"physics": 0.0, "sensors": 0.0, "sim_time": 0.0, "wall": 0.0}
        # the current world's build: stage -> (wall s, CPU s), see _make_world
        self.build_timing: dict[str, tuple[float, float]] = {}
        self.reset(seed=world_seed)

    # ------------------------------------------------------------------ setup
    def reset(self, *, seed: int | None = None) -> None:
        """``seed``: build the world for that seed (episode 0). None: same world,
        the start pose again, next episode (fresh sensor noise)."""
        if seed is not None and seed != self.world_seed:
            self._build(int(seed))
            self.episode = 0
        elif seed is not None:
            self.episode = 0
        else:
            self.episode += 1
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        ss = np.random.SeedSequence([int(self.world_seed), int(self.episode), 0xD21]).spawn(3)
        self._rng_cam = np.random.default_rng(ss[2])
        self._n = 0
        self._cmd = Command(speed=0.0, steering=0.0)
        self._steer = 0.0
        self._termination: Termination | None = None
        self._event: tuple[Termination, float] | None = None
        self._wall_anchor: tuple[float, float] | None = None
        self.place(0.0, 0.0, 0.0, _restart_vio=False)
        pos, R = self._pose()
        self._imu = ImuModel(np.random.default_rng(ss[0]), self.sensor_params)
        self._vio = VioModel(np.random.default_rng(ss[1]), self.sensor_params, pos, R)
        self._trace: dict[str, list] = {k: [] for k in ("t", "x", "y", "z", "yaw", "speed", "acc_z", "terrain")}

    def prepare(self, seed: int) -> None:
        """Start building world ``seed`` (course, texture, both models) on a
        background thread, so that a later ``reset(seed=seed)`` only swaps it
        in instead of blocking its caller for the whole build. ``ready(seed)``
        says when it is done; a reset to it before then waits for the rest.
        Preparing another seed replaces the request (the older build finishes
        unused); preparing the current world does nothing."""
        seed = int(seed)
        if seed == self.world_seed or (self._pending is not None and self._pending[0] == seed):
            return
        if self._pool is None:
            self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="cropnav-world")
        self._pending = (seed, self._pool.submit(self._make_world, seed))

    def ready(self, seed: int) -> bool:
        """True when ``reset(seed=seed)`` will not wait for a build: it is the
        current world, or one that :meth:`prepare` has finished."""
        seed = int(seed)
        if seed == self.world_seed:
            return True
        return self._pending is not None and self._pending[0] == seed and self._pending[1].done()

    def _make_world(self, seed: int) -> _World:
        """Everything a world needs that depends only on its seed and the
        parameters (no driver state: it may run on the prepare thread)."""
        timing: dict[str, tuple[float, float]] = {}
        timed = worldmod.timed
        w0, c0 = _time.perf_counter(), _time.process_time()
        ranges = self.appearance_ranges
        appearance = self.appearance if ranges is None else Appearance.for_world(seed, ranges=ranges)
        with concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="cropnav-noise") as pool:
            # the ground texture's random fields need only the seeds and the map's
            # size: drawn on a second core while the course is generated here
            noise = (
                pool.submit(timed, timing, "noise", texture_noise, seed, appearance, self.course_params)
                if self.render_enabled
                else None
            )
            course = timed(timing, "course", generate_course, seed, self.course_params)
            physics = timed(timing, "physics", worldmod.build_physics, course, self.car_params)
            render = None
            if self.render_enabled:
                render = worldmod.build_render(course, appearance, self.car_params, noise=noise, timing=timing)
        renderer = None
        if render is not None and threading.current_thread() is not threading.main_thread():
            # the GL context and its upload of the meshes and the texture off the
            # loop too, where the backend allows
            renderer = timed(
                timing, "renderer", CameraRenderer, render, self.camera.width, self.camera.height, self._hfov
            )
            if not renderer.detach():
                renderer.close()
                renderer = None
                del timing["renderer"]
        timing["total"] = (_time.perf_counter() - w0, _time.process_time() - c0)
        return _World(seed, course, physics, render, renderer, appearance, timing)

    def _build(self, seed: int) -> None:
        pending, self._pending = self._pending, None
        built = pending[1].result() if pending is not None and pending[0] == seed else self._make_world(seed)
        self._close_renderer()
        self.world_seed = seed
        if built.appearance is not None:
            self.appearance = built.appearance
        self.course = built.course
        self.world = built.physics
        self.model = self.world.model
        self.data = mujoco.MjData(self.model)
        self._state_spec = mujoco.mjtState.mjSTATE_INTEGRATION
        self._state_size = mujoco.mj_stateSize(self.model, self._state_spec)
        self._qadr = self.model.jnt_qposadr[self.model.body_jntadr[self.world.chassis]]
        self._dadr = int(self.model.jnt_dofadr[self.model.body_jntadr[self.world.chassis]])
        m = self.model
        self._susp_adr = np.array(
            [m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"{w}_susp")] for w in carmod.WHEELS]
        )
        wxy = self.car_params.wheel_xy()
        self._wheel_off = np.array([[*wxy[w], self.car_params.wheel_radius] for w in carmod.WHEELS])
        self._zmin = float(self.course.heights.min())
        self._n0 = self.car_params.mass * 9.81 / 4
        self._render_world = built.render
        self._renderer = built.renderer
        self.build_timing = built.timing

    def place(
        self,
        x: float,
        y: float,
        yaw: float,
        *,
        roll: float = 0.0,
        pitch: float = 0.0,
        settle: float = 0.5,
        _restart_vio: bool = True,
    ) -> None:
        """Put the car at rest at (x, y) with ``yaw`` (course frame), wheels on
        the ground, let it settle for ``settle`` s of physics that the clock
        does not count, and clear the termination state. For scenarios and tests."""
        m, d = self.model, self.data
        p = self.car_params
        d.qpos[:] = m.qpos0
        d.qvel[:] = 0
        d.ctrl[:] = 0
        d.xfrc_applied[:] = 0
        c, s = math.cos(yaw), math.sin(yaw)
        pts = [(x + c * wx - s * wy, y + s * wx + c * wy) for wx, wy in p.wheel_xy().values()]
        pts.append((x + c * 0.25, y + s * 0.25))
        z = max(float(self.course.height_at(px, py)) for px, py in pts)
        if abs(roll) > 1.0 or abs(pitch) > 1.0:
            z += 0.6  # upside down or on its side: drop it from above the roof height
        q = carmod.quat_wxyz_of_yaw(yaw, roll, pitch)
        a = self._qadr
        d.qpos[a : a + 3] = (x, y, z + 0.01)
        d.qpos[a + 3 : a + 7] = q
        mujoco.mj_forward(m, d)
        self._steer = 0.0
        self._cmd = Command(speed=0.0, steering=0.0)
        self._ctrl_key = None
        for k in range(int(round(settle * STEPS_PER_SECOND))):
            self._apply_actuators()
            if k % IMU_EVERY == 0:
                self._apply_drag()
            mujoco.mj_step(m, d)
        mujoco.mj_forward(m, d)
        self._acc_sum = np.zeros(3)
        self._gyro_sum = np.zeros(3)
        self._acc_true = d.sensordata[self.world.accel_adr : self.world.accel_adr + 3].copy()
        self._gyro_true = d.sensordata[self.world.gyro_adr : self.world.gyro_adr + 3].copy()
        self._codes_win = np.zeros(4, np.int64)
        self._stuck_hist: list[tuple[float, float, float]] = []
        self._termination = None
        self._event = None
        self._off_since: float | None = None
        self._odometer = 0.0
        self._last_xy = self._pose()[0][:2].copy()
        if _restart_vio and hasattr(self, "_vio"):  # the VIO restarts at the new pose
            self._vio.last_true = self._pose()[0]
            self._vio.est = self._vio.last_true.copy()
            self._vio.yaw_err = 0.0

    # --------------------------------------------------------------- commands
    def send(self, command: Command) -> None:
        self._cmd = self.limits.clamp(command)

    @property
    def time(self) -> float:
        return self._n / STEPS_PER_SECOND

    @property
    def command(self) -> Command:
        return self._cmd

    def _apply_actuators(self) -> None:
        p = self.car_params
        target = self._cmd.steering
        if self._steer != target:
            step = p.limits.max_steering_rate / STEPS_PER_SECOND
            self._steer += min(max(target - self._steer, -step), step)
        key = (self._steer, self._cmd.speed)
        if key == self._ctrl_key:
            return
        self._ctrl_key = key
        angles, speeds = carmod.ackermann(p, self._steer, self._cmd.speed)
        d = self.data
        d.ctrl[self.world.drive_act] = speeds / p.wheel_radius
        d.ctrl[self.world.steer_act] = angles

    def _wheels(self, pos: np.ndarray, R: np.ndarray) -> np.ndarray:
        """Wheel centres (4, 3) from the current qpos (not from the previous
        step's kinematics, so that a restored snapshot replays exactly)."""
        off = self._wheel_off.copy()
        off[:, 2] += self.data.qpos[self._susp_adr]
        return pos + off @ R.T

    def _apply_drag(self) -> np.ndarray:
        """Terrain resistance on each wheel (held for one IMU period); returns
        the terrain codes under the wheels."""
        d, w = self.data, self.world
        c = self.course
        pos, R = self._pose()
        xp = self._wheels(pos, R)
        ny, nx = c.types.shape
        j = ((xp[:, 0] - c.x0) * (1.0 / c.res) + 0.5).astype(np.int64)
        i = ((xp[:, 1] - c.y0) * (1.0 / c.res) + 0.5).astype(np.int64)
        np.minimum(np.maximum(j, 0, out=j), nx - 1, out=j)
        np.minimum(np.maximum(i, 0, out=i), ny - 1, out=i)
        codes = c.types[i, j]
        ground = c.heights[i, j]
        a = self._dadr
        om = R @ d.qvel[a + 3 : a + 6]
        r = xp - pos
        vx = d.qvel[a] + om[1] * r[:, 2] - om[2] * r[:, 1]
        vy = d.qvel[a + 1] + om[2] * r[:, 0] - om[0] * r[:, 2]
        on = (xp[:, 2] - ground) < (self.car_params.wheel_radius + 0.04)
        k = -(_RR[codes] * self._n0 / np.sqrt(vx * vx + vy * vy + 0.0025) + _VISC[codes]) * on
        f = d.xfrc_applied
        f[w.wheels, 0] = k * vx
        f[w.wheels, 1] = k * vy
        return codes

    # ---------------------------------------------------------------- running
    def advance(self, seconds: float, *, camera: bool = True) -> list[Reading]:
        """Let ``seconds`` pass (rounded to physics steps) and return the
        readings taken meanwhile, in time order. ``camera=False`` skips
        rendering (rollouts); nothing else changes."""
        m, d, w = self.model, self.data, self.world
        n_end = int(round((self.time + float(seconds)) * STEPS_PER_SECOND))
        out: list[Reading] = []
        render = camera and self.render_enabled
        accel_sl = slice(w.accel_adr, w.accel_adr + 3)
        gyro_sl = slice(w.gyro_adr, w.gyro_adr + 3)
        t_wall0 = _time.perf_counter()
        sim0 = self._n
        sensors_t = 0.0
        if self.realtime:
            now = _time.perf_counter()
            if self._wall_anchor is None or now - (self._wall_anchor[0] + self.time - self._wall_anchor[1]) > 0.25:
                self._wall_anchor = (now, self.time)
        while self._n < n_end:
            self._apply_actuators()
            if self._n % IMU_EVERY == 0:
                np.maximum(self._codes_win, self._apply_drag(), out=self._codes_win)
            mujoco.mj_step(m, d)
            self._n += 1
            n = self._n
            self._acc_sum += d.sensordata[accel_sl]
            self._gyro_sum += d.sensordata[gyro_sl]
            imu_tick = n % IMU_EVERY == 0
            vio_tick = n % VIO_EVERY == 0
            if not (imu_tick or vio_tick):
                continue
            ts = _time.perf_counter()
            stamp = n / STEPS_PER_SECOND
            if vio_tick and not imu_tick:
                pos, R = self._pose()
                v, wv = self._body_velocity(R)
                p_, R_, v_, w_ = self._vio.measure(pos, R, v, wv)
                out.append(
                    VioPose(
                        stamp=stamp,
                        position=p_,
                        orientation=matrix_to_quat(R_),
                        linear_velocity=v_,
                        angular_velocity=w_,
                    )
                )
                sensors_t += _time.perf_counter() - ts
                continue
            self._acc_true = self._acc_sum / IMU_EVERY
            self._gyro_true = self._gyro_sum / IMU_EVERY
            self._acc_sum = np.zeros(3)
            self._gyro_sum = np.zeros(3)
            acc, gyro = self._imu.measure(self._acc_true, self._gyro_true)
            out.append(ImuSample(stamp=stamp, linear_acceleration=acc, angular_velocity=gyro))
            pos, R = self._pose()
            self._odometer += float(np.hypot(*(pos[:2] - self._last_xy)))
            self._last_xy = pos[:2].copy()
            self._record(stamp, pos, R)
            self._check_termination(stamp, pos, R)
            if n % VIO_EVERY == 0:
                v, wv = self._body_velocity(R)
                p_, R_, v_, w_ = self._vio.measure(pos, R, v, wv)
                out.append(
                    VioPose(
                        stamp=stamp,
                        position=p_,
                        orientation=matrix_to_quat(R_),
                        linear_velocity=v_,
                        angular_velocity=w_,
                    )
                )
            if render and n % CAMERA_EVERY == 0:
                out.append(self._frame(stamp))
            sensors_t += _time.perf_counter() - ts
            if self.realtime:
                target = self._wall_anchor[0] + (n / STEPS_PER_SECOND - self._wall_anchor[1])
                now = _time.perf_counter()
                if target > now:
                    _time.sleep(target - now)
        wall = _time.perf_counter() - t_wall0
        self.timing["wall"] += wall
        self.timing["sensors"] += sensors_t
        self.timing["physics"] += wall - sensors_t
        self.timing["sim_time"] += (self._n - sim0) / STEPS_PER_SECOND
        return out

    def _pose(self) -> tuple[np.ndarray, np.ndarray]:
        """base_link position and rotation from the current qpos."""
        q = self.data.qpos[self._qadr : self._qadr + 7]
        w, x, y, z = q[3:7] / math.sqrt(q[3] * q[3] + q[4] * q[4] + q[5] * q[5] + q[6] * q[6])
        R = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )
        return np.array(q[0:3]), R

    def _body_velocity(self, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """base_link linear and angular velocity in base_link axes."""
        a = self._dadr
        qv = self.data.qvel
        return R.T @ qv[a : a + 3], qv[a + 3 : a + 6].copy()

    def _frame(self, stamp: float) -> CameraFrame:
        r = self._renderer
        if r is None:
            r = self._renderer = CameraRenderer(self._render_world, self.camera.width, self.camera.height, self._hfov)
        rgb, depth = r.render(self.data.qpos)
        t0 = _time.perf_counter()
        sp = self.sensor_params
        depth = depth + (sp.depth_noise * depth * depth * self._rng_cam.standard_normal(depth.shape, dtype=np.float32))
        depth[(depth > sp.depth_max) | (depth <= 0)] = 0.0
        r.time_depth += _time.perf_counter() - t0  # the depth's noise is part of its cost
        return CameraFrame(stamp=stamp, rgb=rgb, depth=depth.astype(np.float32, copy=False))

    def _record(self, stamp: float, pos: np.ndarray, R: np.ndarray) -> None:
        tr = self._trace
        tr["t"].append(stamp)
        tr["x"].append(pos[0])
        tr["y"].append(pos[1])
        tr["z"].append(pos[2])
        tr["yaw"].append(math.atan2(R[1, 0], R[0, 0]))
        tr["speed"].append(float(R[:, 0] @ self.data.qvel[self._dadr : self._dadr + 3]))
        tr["acc_z"].append(self._acc_true[2])
        tr["terrain"].append(self._codes_win.copy())
        self._codes_win[:] = 0

    # ------------------------------------------------------------- termination
    def _check_termination(self, stamp: float, pos: np.ndarray, R: np.ndarray) -> None:
        if self._termination is not None:
            return
        tp = self.term_params
        if self._event is not None:  # a collision or stall being simulated on (continue_after)
            kind, since = self._event
            fatal = self._detect(stamp, pos, R, continuing=True)
            if fatal is not None:
                self._termination = fatal
            elif stamp - since >= tp.continue_after - 1e-9:
                self._termination = kind
            return
        kind = self._detect(stamp, pos, R, continuing=False)
        if kind is None:
            return
        self._event = (kind, stamp)
        if tp.continue_after <= 0 or kind not in CONTINUED:
            self._termination = kind

    def _detect(self, stamp: float, pos: np.ndarray, R: np.ndarray, *, continuing: bool) -> Termination | None:
        """The termination condition met now, if any; ``continuing``: only those
        that end a run at once (a collision or stall was already seen)."""
        tp = self.term_params
        d = self.data
        nc = d.ncon
        t0, t1 = self.world.tree_geoms
        o0, o1 = self.world.obstacle_geoms
        if not continuing and nc and (t1 > t0 or o1 > o0):
            g = d.contact.geom[:nc]
            if np.any(((g >= t0) & (g < t1)) | ((g >= o0) & (g < o1))):
                return Termination.COLLISION
        if R[2, 2] < math.cos(tp.flip_tilt):
            return Termination.FLIPPED
        if not self.course.inside(pos[0], pos[1], tp.map_margin) or pos[2] < self._zmin - 1.0:
            return Termination.OFF_MAP
        if tp.off_path:
            mid = pos + R[:, 0] * (0.5 * self.car_params.wheelbase)
            if float(self.course.beyond_straw(mid[0], mid[1])) > tp.off_path_margin:
                if self._off_since is None:
                    self._off_since = stamp
                if stamp - self._off_since >= tp.off_path_grace - 1e-9:
                    return Termination.OFF_PATH
            else:
                self._off_since = None
        if not continuing and self._n % CAMERA_EVERY == 0:  # 10 Hz stuck bookkeeping
            h = self._stuck_hist
            h.append((pos[0], pos[1], abs(self._cmd.speed)))
            k = int(round(tp.stuck_window * 10))
            if len(h) > k + 1:
                del h[0]
            if len(h) == k + 1:
                moved = math.hypot(h[-1][0] - h[0][0], h[-1][1] - h[0][1])
                if moved < tp.stuck_max_motion and min(c for _, _, c in h) >= tp.stuck_min_command:
                    return Termination.STUCK
        return None

    def termination(self) -> Termination | None:
        """The first termination since reset/place (latched); with
        ``TerminationParams.continue_after``, a collision or stall only once
        that many seconds have been simulated past it."""
        return self._termination

    def termination_seen(self) -> tuple[Termination, float] | None:
        """The first termination condition since reset/place and the stamp it
        was met at, whether or not :meth:`termination` reports it yet."""
        return self._event

    # ------------------------------------------------------------ ground truth
    def ground_truth(self) -> GroundTruth:
        pos, R = self._pose()
        v, w = self._body_velocity(R)
        xp = self._wheels(pos, R)
        codes = self.course.terrain_code_at(xp[:, 0], xp[:, 1])
        mid = pos + R @ np.array([0.5 * self.car_params.wheelbase, 0.0, 0.0])
        s, dd = self.course.frenet(pos[0], pos[1])
        return GroundTruth(
            stamp=self.time,
            position=pos,
            orientation=matrix_to_quat(R),
            linear_velocity=v,
            angular_velocity=w,
            linear_acceleration=np.array(self._acc_true, dtype=np.float64),
            steering=float(self._steer),
            wheel_terrain=tuple(TERRAIN_TYPES[int(k)] for k in codes),
            terrain=self.course.terrain_at(mid[0], mid[1]),
            s=float(s),
            d=float(dd),
            odometer=self._odometer,
        )

    def ground_truth_trace(self) -> dict[str, np.ndarray]:
        """The true state at every IMU tick since reset: t, x, y, z, yaw,
        speed (forward), acc_z (true, gravity included), terrain ((N, 4)
        highest-priority code under each wheel during the tick)."""
        tr = self._trace
        out = {k: np.asarray(v, dtype=np.float64) for k, v in tr.items() if k != "terrain"}
        out["terrain"] = np.asarray(tr["terrain"], dtype=np.int64).reshape(-1, 4)
        return out

    # ------------------------------------------------------------- snapshots
    def get_state(self) -> SimState:
        buf = np.empty(self._state_size, np.float64)
        mujoco.mj_getState(self.model, self.data, buf, self._state_spec)
        py = {
            "n": self._n,
            "cmd": self._cmd,
            "steer": self._steer,
            "ctrl_key": self._ctrl_key,
            "acc_sum": self._acc_sum.copy(),
            "gyro_sum": self._gyro_sum.copy(),
            "acc_true": np.array(self._acc_true),
            "gyro_true": np.array(self._gyro_true),
            "codes_win": self._codes_win.copy(),
            "stuck": list(self._stuck_hist),
            "term": self._termination,
            "event": self._event,
            "off_since": self._off_since,
            "odo": self._odometer,
            "last_xy": self._last_xy.copy(),
            "imu": self._imu.get_state(),
            "vio": self._vio.get_state(),
            "cam_rng": copy.deepcopy(self._rng_cam.bit_generator.state),
            "trace_len": len(self._trace["t"]),
        }
        return SimState(world_seed=int(self.world_seed), episode=self.episode, physics=buf, python=copy.deepcopy(py))

    def set_state(self, state: SimState) -> None:
        """Restore a snapshot taken from this world (same seed)."""
        if state.world_seed != self.world_seed:
            raise ValueError(f"state is from world {state.world_seed}, this driver runs world {self.world_seed}")
        mujoco.mj_setState(self.model, self.data, state.physics, self._state_spec)
        mujoco.mj_forward(self.model, self.data)
        py = copy.deepcopy(state.python)
        self.episode = state.episode
        self._n = py["n"]
        self._cmd = py["cmd"]
        self._steer = py["steer"]
        self._ctrl_key = py["ctrl_key"]
        self._acc_sum, self._gyro_sum = py["acc_sum"], py["gyro_sum"]
        self._acc_true, self._gyro_true = py["acc_true"], py["gyro_true"]
        self._codes_win = py["codes_win"]
        self._stuck_hist = py["stuck"]
        self._termination = py["term"]
        self._event = py.get("event")
        self._off_since = py.get("off_since")
        self._odometer = py["odo"]
        self._last_xy = py["last_xy"]
        self._imu.set_state(py["imu"])
        self._vio.set_state(py["vio"])
        self._rng_cam.bit_generator.state = py["cam_rng"]
        for v in self._trace.values():
            del v[py["trace_len"] :]
        self._wall_anchor = None

    # ------------------------------------------------------------------ misc
    def render_view(
        self, camera: mujoco.MjvCamera | None = None, *, size: tuple[int, int] | None = None, lod: int | None = None
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Render the current state from the car's camera (or another camera),
        without noise and without touching the clock (gallery, debugging)."""
        if self._render_world is None:
            raise RuntimeError("SimDriver(render=False) has no renderer")
        if self._renderer is None:
            self._renderer = CameraRenderer(self._render_world, self.camera.width, self.camera.height, self._hfov)
        return self._renderer.render(self.data.qpos, camera=camera, size=size, lod=lod)

    def warm_up(self) -> None:
        """Make the renderer and one spare renderer context now, while nothing
        ticks: the first world built in the background (``prepare``) is then
        drawn in the spare instead of a new ``MjrContext``, which holds the GIL
        for its whole upload (~0.2 s) and would stall a loop ticking beside
        the build; from then on each closed renderer leaves its own."""
        if self._render_world is None:
            return
        size = (self.camera.width, self.camera.height, self._hfov)
        if self._renderer is None:
            self._renderer = CameraRenderer(self._render_world, *size)
        if not has_spare_context(self._render_world.model):
            CameraRenderer(self._render_world, *size).close()

    def close(self) -> None:
        self._close_renderer()
        if self._pool is not None:  # a prepared world not swapped in is dropped
            self._pending = None
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None

    def _close_renderer(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
