"""A light synthetic robot behind the :class:`~robot_agent.driver.Driver` interface.

No simulator: a flat course (a straw path along odom x between dirt and
grass, metre grid lines, sky) rendered procedurally through a pinhole camera,
and a kinematic bicycle that follows each command at once. Readings on an
integer-millisecond clock: IMU at 100 Hz (its noise grows off the straw, so
that bumpiness means something), VIO at 30 Hz, RGB-D at 10 Hz.

It is what the real agent drives in the dashboard's tests, ``cropnav bench
dashboard`` and ``cropnav demo --agent synthetic`` (``cropnav agent --driver
synthetic``), where MuJoCo is not wanted. ``realtime=True`` paces
:meth:`advance` to the wall clock from the clock's first reading, so a
reading is returned (and published) only once its stamp has passed, as a
camera's would be, and a tick that ran late is caught up; with the agent's
``wall_stamps`` (its epoch taken when it first reads the clock) the stamps are
then the wall clock, which the bench's stamp latency needs. ``move=False`` pins the car to its start pose (commands are
taken, and seen in :attr:`sent`, but the car stays put), so tests can predict
where things are in the image.
"""

from __future__ import annotations

import math
import threading
import time

import cv2
import numpy as np

from cropnav.planner.geometry import CameraModel, mount_transform

from .driver import CameraFrame, Command, CommandLimits, Driver, ImuSample, Reading, Termination, VioPose

__all__ = ["LIMITS", "PATH_HALF_WIDTH", "SyntheticDriver", "ground_depth", "synthetic_camera"]

LIMITS = CommandLimits(max_speed=2.0, min_speed=-1.0, max_steering=0.45, max_accel=2.0, max_steering_rate=2.0)
WHEELBASE = 0.5  # m, about the 1/5-scale car's
PATH_HALF_WIDTH = 0.75  # m: the straw path is |y| < 0.75 in odom
CATCH_UP_S = 5.0  # s: realtime, behind the wall clock by more than this (stopped, not slow), the pace starts afresh


def synthetic_camera(width: int = 336, height: int = 188) -> CameraModel:
    """A Zed2-like camera at 336 x 188, 0.45 m up, tilted 0.2 rad down."""
    f = 0.55 * width
    return CameraModel(
        width=width,
        height=height,
        fx=f,
        fy=f,
        cx=(width - 1) / 2,
        cy=(height - 1) / 2,
        T_base_camera=mount_transform(xyz=(0.2, 0.0, 0.45), rpy=(0.0, 0.2, 0.0)),
    )


def ground_depth(camera: CameraModel, ground_z: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Optical-axis depth (H, W) of the plane z = ground_z in base_link (0 where
    the ray misses it, i.e. sky or beyond 30 m), and the (H, W, 3) base_link
    point each pixel sees."""
    v, u = np.mgrid[0 : camera.height, 0 : camera.width].astype(np.float64)
    rays_cam = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], axis=-1)
    R = camera.T_base_camera[:3, :3]
    o = camera.T_base_camera[:3, 3]
    rays = rays_cam @ R.T  # base_link direction per unit optical depth
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (ground_z - o[2]) / rays[..., 2]  # optical depth where the ray meets the plane
    hit = np.isfinite(s) & (s > 0.05) & (s < 30.0)
    depth = np.where(hit, s, 0.0).astype(np.float32)
    points = o + rays * np.where(hit, s, 0.0)[..., None]
    return depth, points


class SyntheticDriver(Driver):
    """The flat course and a kinematic bicycle; see the module's docstring.

    ``start_pose``: (x, y, yaw) in odom, where :meth:`reset` puts the car.
    """

    name = "synthetic"

    def __init__(
        self,
        *,
        world_seed: int = 0,
        realtime: bool = False,
        render: bool = True,
        start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
        move: bool = True,
        camera: CameraModel | None = None,
        seed: int = 0,
    ):
        self.limits = LIMITS
        self.camera = camera or synthetic_camera()
        self.realtime = bool(realtime)
        self.render_enabled = bool(render)
        self.start_pose = tuple(float(v) for v in start_pose)
        self.move = bool(move)
        self.world_seed = int(world_seed)
        self.sent: list[tuple[float, Command]] = []  # (time, command), as the agent sent them
        self.command = Command(speed=0.0, steering=0.0)
        self._rng = np.random.default_rng(seed)
        self._depth, self._ground_base = ground_depth(self.camera)
        self._lock = threading.Lock()  # the pose: the loop integrates it, tests may place the car
        self._ms = 0
        self._wall_anchor: tuple[float, float] | None = None  # (perf_counter, driver time) when pacing began
        self._place(*self.start_pose)

    # --- the Driver interface ---------------------------------------------------------

    @property
    def time(self) -> float:
        if self.realtime and self._wall_anchor is None:
            # in real time the clock starts when first read (the agent takes its stamps' epoch then)
            self._wall_anchor = (time.perf_counter(), self._ms / 1000.0)
        return self._ms / 1000.0

    def reset(self, *, seed: int | None = None) -> None:
        # the course is the same for every seed; the seed is kept for the status and the logs
        if seed is not None:
            self.world_seed = int(seed)
        self.command = Command(speed=0.0, steering=0.0)
        self._place(*self.start_pose)

    def send(self, command: Command) -> None:
        self.command = command
        self.sent.append((self.time, command))
        del self.sent[:-1000]  # tests look at the recent ones; a long demo must not grow it

    def advance(self, seconds: float) -> list[Reading]:
        end = self._ms + int(round(seconds * 1000))
        t0 = self.time
        out: list[Reading] = []
        frames: list[tuple[float, tuple[float, float, float]]] = []
        with self._lock:
            while self._ms < end:
                self._ms += 10  # 100 Hz: the IMU's rate
                dt = 0.01
                v = self.command.speed
                yaw_rate = v / WHEELBASE * math.tan(self.command.steering)
                if self.move:
                    self.v = v
                    self.yaw += yaw_rate * dt
                    self.x += v * math.cos(self.yaw) * dt
                    self.y += v * math.sin(self.yaw) * dt
                else:
                    self.v, yaw_rate = 0.0, 0.0
                t = self.time
                off_path = min(abs(self.y) / (2 * PATH_HALF_WIDTH), 2.0)
                noise = 0.2 + 1.5 * off_path * min(abs(self.v), 1.0)
                out.append(
                    ImuSample(
                        stamp=t,
                        linear_acceleration=np.array(
                            [0.0, self.v * yaw_rate, 9.81 + noise * float(self._rng.standard_normal())]
                        ),
                        angular_velocity=np.array([0.0, 0.0, yaw_rate]),
                    )
                )
                if (self._ms // 10) % 10 in (0, 3, 6):  # 30 Hz (every 30, 30, 40 ms)
                    out.append(
                        VioPose(
                            stamp=t,
                            position=np.array([self.x, self.y, 0.0]),
                            orientation=_yaw_quat(self.yaw),
                            linear_velocity=np.array([self.v, 0.0, 0.0]),
                            angular_velocity=np.array([0.0, 0.0, yaw_rate]),
                        )
                    )
                if self._ms % 100 == 0 and self.render_enabled:
                    frames.append((t, (self.x, self.y, self.yaw)))
        if self.realtime:
            self._wait_until(t0, self.time)
        # a frame is rendered once its time has come (a camera exposes, then encodes)
        out += [CameraFrame(stamp=t, rgb=self.render(t, pose), depth=self._depth) for t, pose in frames]
        out.sort(key=lambda r: r.stamp)
        return out

    def termination(self) -> Termination | None:
        return None  # a flat, open course: nothing to hit, nowhere to get stuck

    # --- the pose -----------------------------------------------------------------------

    @property
    def pose(self) -> tuple[float, float, float]:
        """(x, y, yaw) in odom."""
        with self._lock:
            return self.x, self.y, self.yaw

    def place(self, *, x: float, y: float, yaw: float) -> None:
        """Put the car at (x, y, yaw) in odom (tests: a car that moved, with no
        command). Thread-safe against the loop's :meth:`advance`."""
        with self._lock:
            self._place(x, y, yaw)

    def _place(self, x: float, y: float, yaw: float) -> None:
        self.x, self.y, self.yaw = float(x), float(y), float(yaw)
        self.v = 0.0

    def _wait_until(self, start: float, end: float) -> None:
        now = time.perf_counter()
        # a little behind (a slow tick): catch up, readings are cheap, so the clock stays the wall's;
        # far behind (the process was stopped): start again from now rather than burst
        if self._wall_anchor is None or now - (self._wall_anchor[0] + start - self._wall_anchor[1]) > CATCH_UP_S:
            self._wall_anchor = (now, start)
        target = self._wall_anchor[0] + end - self._wall_anchor[1]
        if target > now:
            time.sleep(target - now)

    # --- the picture --------------------------------------------------------------------

    def render(self, t: float, pose: tuple[float, float, float]) -> np.ndarray:
        """The course seen from ``pose`` at time ``t``: a straw path along odom x
        between dirt and grass, metre grid lines, sky; a moving sun and the time,
        so that two frames always differ."""
        cam = self.camera
        x, y, yaw = pose
        c, s = math.cos(yaw), math.sin(yaw)
        pts = self._ground_base.reshape(-1, 3)
        gx = pts[:, 0] * c - pts[:, 1] * s + x
        gy = pts[:, 0] * s + pts[:, 1] * c + y
        hit = (self._depth > 0).reshape(-1)
        ay = np.abs(gy)
        img = np.empty((pts.shape[0], 3), np.float32)
        img[:] = (96, 150, 70)  # grass
        img[ay < 3.0] = (140, 110, 80)  # dirt
        img[ay < PATH_HALF_WIDTH] = (200, 175, 110)  # straw
        # a hash-like texture, so that jpeg sizes are realistic
        img += ((np.sin(gx * 7.1) * np.cos(gy * 5.3) + np.sin(gx * 23.0 + gy * 17.0)) * 10)[:, None]
        grid = (np.abs(gx - np.round(gx)) < 0.03) | (np.abs(gy - np.round(gy)) < 0.03)
        img[grid] *= 0.75
        sky_v = np.repeat(np.arange(cam.height), cam.width)
        sky = ~hit
        img[sky] = np.stack([110 + sky_v[sky] * 0.4, 160 + sky_v[sky] * 0.3, np.full(sky.sum(), 230.0)], axis=1)
        rgb = np.ascontiguousarray(np.clip(img, 0, 255).astype(np.uint8).reshape(cam.height, cam.width, 3))
        cv2.circle(rgb, (int((t * 40) % cam.width), 12), 6, (255, 240, 160), -1)
        cv2.putText(rgb, f"{t:.1f}", (4, cam.height - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (20, 20, 20), 1, cv2.LINE_AA)
        return rgb


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)])
