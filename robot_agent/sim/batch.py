"""Many futures of one simulator state at once: MuJoCo's native multi-threaded rollout.

:class:`BatchRollout` takes a :class:`~robot_agent.sim.SimDriver`'s current
state and K sequences of 10 Hz commands and simulates all K cars through the
same physics model (no rendering, no sensor noise), with
``mujoco.rollout`` stepping every car in C on ``nthread`` threads. What
``SimDriver.advance`` does in Python between physics steps is done here for
all K cars at once in numpy:

- the steering servo's rate limit and the Ackermann split, every physics step;
- the terrain's resistance at each wheel (``SimDriver._apply_drag``), every
  IMU period (3 steps), held in between -- passed to MuJoCo as
  ``xfrc_applied``;
- the terminations of :class:`~robot_agent.sim.TerminationParams`, every IMU
  period: flipped, off the map, stuck (10 Hz history, the snapshot's own
  history first), off the straw (when enabled) and collision. MuJoCo's
  rollout returns states, not contacts, so a collision is the car's footprint
  rectangle (bumper to bumper, tyre to tyre) touching a trunk's circle or an
  obstacle's footprint; ``tests/test_sim_batch.py`` checks it against the
  driver's contact-based one.

A car that terminates stops being simulated (the others go on without it).
``physics_steps`` > 1 would coarsen nothing: the physics is the driver's,
step for step (1/300 s), so a rollout from a snapshot matches
``SimDriver.advance`` to solver precision (the test bounds it).
"""

from __future__ import annotations

import copy
import dataclasses
import math

import mujoco
import mujoco.rollout as mjr
import numpy as np

from cropnav.planner.geometry import quats_to_matrices

from ..driver import Termination
from . import car as carmod
from .driver import _RR, _VISC, CAMERA_EVERY, IMU_EVERY, STEPS_PER_SECOND, SimDriver

__all__ = ["BatchResult", "BatchRollout", "TERMINATION_CODES", "shape_commands"]

# Termination codes in results (-1: none); the index into this tuple.
TERMINATION_CODES = (
    Termination.STUCK,
    Termination.COLLISION,
    Termination.FLIPPED,
    Termination.OFF_MAP,
    Termination.OFF_PATH,
)
_STUCK, _COLLISION, _FLIPPED, _OFF_MAP, _OFF_PATH = range(5)

# The car's footprint in base_link (m): rear bumper to front bumper, outer tyre walls.
_FOOT_X = (-0.135, 0.635)
_FOOT_Y = 0.25


@dataclasses.dataclass(frozen=True, kw_only=True)
class BatchResult:
    """K rollouts, T ticks of 0.1 s each (ticks after a termination hold the pose there)."""

    positions: np.ndarray  # (K, T, 3) base_link in odom at the end of each tick
    rotations: np.ndarray  # (K, T, 3, 3)
    acc_z: np.ndarray  # (K, T * 10) true z acceleration of every IMU period (nan after a termination)
    imu_stamps: np.ndarray  # (T * 10,) their stamps
    termination: np.ndarray  # (K,) index into TERMINATION_CODES, -1 none
    termination_tick: np.ndarray  # (K,) tick in which it happened (T if none)
    physics_steps: int  # car-steps simulated in all


def shape_commands(limits, last: tuple[float, float], targets: np.ndarray, dt: float = 0.1) -> np.ndarray:
    """:class:`robot_agent.control.CommandShaper` for K sequences at once:
    ``targets`` (K, T, 2) -> the (K, T, 2) commands the agent would send, tick by tick."""
    t = np.asarray(targets, dtype=np.float64)
    K, T = t.shape[:2]
    out = np.empty_like(t)
    sp = np.full(K, float(last[0]))
    st = np.full(K, float(last[1]))
    step, ds = limits.max_accel * dt, limits.max_steering_rate * dt
    for i in range(T):
        g = np.clip(t[:, i, 0], limits.min_speed, limits.max_speed)
        gs = np.clip(t[:, i, 1], -limits.max_steering, limits.max_steering)
        through = sp * g <= 0.0
        slower = np.abs(g) <= np.abs(sp)
        up = sp + np.sign(g) * np.minimum(np.abs(g) - np.abs(sp), step)
        sp = np.where(through, np.clip(g, -step, step), np.where(slower, g, up))
        sp = np.clip(sp, limits.min_speed, limits.max_speed)
        st = np.clip(st + np.clip(gs - st, -ds, ds), -limits.max_steering, limits.max_steering)
        out[:, i, 0], out[:, i, 1] = sp, st
    return out


def _ackermann(p: carmod.CarParams, steering: np.ndarray, speed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """carmod.ackermann for arrays: (K, 2) wheel angles, (K, 4) wheel surface speeds."""
    L, t = p.wheelbase, 0.5 * p.track
    straight = np.abs(steering) < 1e-6
    tan = np.where(straight, 1.0, np.tan(np.where(straight, 0.1, steering)))
    R = L / tan
    angles = np.stack([np.arctan(L / (R - t)), np.arctan(L / (R + t))], axis=1)
    speeds = np.stack(
        [
            speed * np.hypot(L, R - t) / np.abs(R),
            speed * np.hypot(L, R + t) / np.abs(R),
            speed * (R - t) / R,
            speed * (R + t) / R,
        ],
        axis=1,
    )
    angles[straight] = 0.0
    speeds[straight] = speed[straight, None]
    return angles, speeds


def _quat_to_R(q: np.ndarray) -> np.ndarray:
    """(K, 4) MuJoCo quaternions (w, x, y, z) -> (K, 3, 3)."""
    return quats_to_matrices(q[:, [1, 2, 3, 0]])


class BatchRollout:
    """Roll K command sequences out from a SimDriver's current state (which it never changes)."""

    def __init__(self, driver: SimDriver, *, nthread: int = 2, coarsen: int = 1):
        if coarsen not in (1, 3):
            raise ValueError(f"coarsen must be 1 (the driver's 1/300 s steps) or 3 (1/100 s), got {coarsen}")
        self.driver = driver
        self.nthread = max(1, int(nthread))
        self.coarsen = int(coarsen)
        self.substeps = IMU_EVERY // self.coarsen  # physics steps per IMU period
        self._model: mujoco.MjModel | None = None
        self._source: mujoco.MjModel | None = None
        self._datas: list[mujoco.MjData] = []
        self._solids: tuple | None = None

    # -- the world's solids, for the footprint collision test ------------------------------------
    def _prepare(self) -> None:
        drv = self.driver
        if self._source is drv.model:
            return
        self._source = drv.model
        self._model = drv.model
        if self.coarsen != 1:
            self._model = copy.copy(drv.model)
            self._model.opt.timestep = drv.model.opt.timestep * self.coarsen
        self._datas = [mujoco.MjData(self._model) for _ in range(self.nthread)]
        c = drv.course
        circles = [(t.x, t.y, t.radius) for t in c.trees]
        rects = []
        for o in c.obstacles:
            if o.kind == "boulder":
                circles.append((o.x, o.y, o.size[0]))
            else:
                hx, hy = (o.size[1], o.size[0]) if o.kind == "log" else (o.size[0], o.size[1])
                rects.append((o.x, o.y, o.yaw, hx, hy))
        self._solids = (np.array(circles, np.float64).reshape(-1, 3), np.array(rects, np.float64).reshape(-1, 5))
        m = drv.model
        self._nq, self._nv = m.nq, m.nv
        self._nbody = m.nbody
        self._spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self._cspec = mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_XFRC_APPLIED

    def _collides(self, pos: np.ndarray, R: np.ndarray) -> np.ndarray:
        """(K,) whether the footprint rectangle touches a trunk or an obstacle."""
        circles, rects = self._solids
        K = len(pos)
        hit = np.zeros(K, bool)
        fx = R[:, :2, 0] / np.maximum(np.linalg.norm(R[:, :2, 0], axis=1, keepdims=True), 1e-9)  # (K, 2) heading
        fy = np.stack([-fx[:, 1], fx[:, 0]], axis=1)
        cx = 0.5 * (_FOOT_X[0] + _FOOT_X[1])
        hx, hy = 0.5 * (_FOOT_X[1] - _FOOT_X[0]), _FOOT_Y
        centre = pos[:, :2] + cx * fx
        if len(circles):
            near = (
                np.abs(circles[None, :, 0] - centre[:, None, 0]) + np.abs(circles[None, :, 1] - centre[:, None, 1])
                < 2.0
            )
            if near.any():
                rel = circles[None, :, :2] - centre[:, None, :]  # (K, N, 2)
                u = np.einsum("knj,kj->kn", rel, fx)
                v = np.einsum("knj,kj->kn", rel, fy)
                du = np.maximum(np.abs(u) - hx, 0.0)
                dv = np.maximum(np.abs(v) - hy, 0.0)
                hit |= np.any(near & (du * du + dv * dv <= circles[None, :, 2] ** 2), axis=1)
        for ox, oy, yaw, ohx, ohy in rects:  # separating axes of two rectangles
            d = np.array([ox, oy])[None, :] - centre
            if not np.any(np.abs(d).sum(1) < 3.0):
                continue
            ax = np.array([math.cos(yaw), math.sin(yaw)])
            ay = np.array([-ax[1], ax[0]])
            sep = np.zeros(K, bool)
            for axis_k, r_car in ((fx, hx), (fy, hy)):  # the car's axes
                r_obs = ohx * np.abs(axis_k @ ax) + ohy * np.abs(axis_k @ ay)
                sep |= np.abs(np.einsum("kj,kj->k", d, axis_k)) > r_car + r_obs
            for a_o, r_o in ((ax, ohx), (ay, ohy)):  # the obstacle's axes
                r_car = hx * np.abs(fx @ a_o) + hy * np.abs(fy @ a_o)
                sep |= np.abs(d @ a_o) > r_car + r_o
            hit |= ~sep
        return hit

    # -- the rollout ---------------------------------------------------------------------------
    def run(self, commands: np.ndarray) -> BatchResult:
        """``commands`` (K, T, 2): (speed, steering) per 0.1 s tick, as the agent sends them
        (already shaped; see :func:`shape_commands`)."""
        drv = self.driver
        self._prepare()
        m = self._model
        nsub = self.substeps
        cmds = np.asarray(commands, dtype=np.float64)
        K, T = cmds.shape[:2]
        if drv._n % IMU_EVERY:
            raise ValueError("BatchRollout starts on an IMU period boundary (the driver's time is mid-period)")
        p, tp, course, w = drv.car_params, drv.term_params, drv.course, drv.world
        per_tick = STEPS_PER_SECOND // 10 // IMU_EVERY  # IMU periods per tick (10)
        state0 = np.empty(mujoco.mj_stateSize(m, self._spec))
        mujoco.mj_getState(m, drv.data, state0, self._spec)
        state = np.tile(state0, (K, 1))
        nq, nv = self._nq, self._nv
        qa, da = int(drv._qadr), int(drv._dadr)
        susp = np.asarray(drv._susp_adr, np.int64)
        wheel_off = drv._wheel_off
        steer = np.full(K, float(drv._steer))
        rate = p.limits.max_steering_rate / STEPS_PER_SECOND * self.coarsen
        n0 = drv._n0
        nu = m.nu
        control = np.zeros((K, nsub, nu + 6 * self._nbody))
        acc_adr = w.accel_adr + 2
        # outputs
        P = np.zeros((K, T, 3))
        Rs = np.zeros((K, T, 3, 3))
        acc = np.full((K, T * per_tick), np.nan)
        term = np.full(K, -1, np.int64)
        term_tick = np.full(K, T, np.int64)
        # the snapshot's termination bookkeeping
        hist0 = list(drv._stuck_hist)
        win = int(round(tp.stuck_window * 10))
        hist = np.zeros((K, len(hist0) + T, 3))
        if hist0:
            hist[:, : len(hist0)] = np.array(hist0)[None]
        nh = len(hist0)
        off_since = np.full(K, np.nan if drv._off_since is None else float(drv._off_since))
        active = np.arange(K)
        n = drv._n
        steps = 0
        types, heights = course.types, course.heights
        ny, nx = types.shape
        zmin = drv._zmin
        drive_act, steer_act, wheels = w.drive_act, w.steer_act, w.wheels
        cos_flip = math.cos(tp.flip_tilt)
        xmin, xmax, ymin, ymax = course.bounds
        last_pos = np.zeros((K, 3))
        last_R = np.zeros((K, 3, 3))
        for tick in range(T):
            if len(active) == 0:  # every car has stopped: the rest holds their poses
                P[:, tick:], Rs[:, tick:] = last_pos[:, None], last_R[:, None]
                break
            speed_cmd = cmds[active, tick, 0]
            steer_cmd = cmds[active, tick, 1]
            for period in range(per_tick):
                if len(active) == 0:
                    break
                st = state[active]
                qpos = st[:, 1 : 1 + nq]
                qvel = st[:, 1 + nq : 1 + nq + nv]
                pos = qpos[:, qa : qa + 3]
                R = _quat_to_R(qpos[:, qa + 3 : qa + 7])
                # terrain resistance at the wheels, from the state at the period's start
                off = np.broadcast_to(wheel_off, (len(active), 4, 3)).copy()
                off[:, :, 2] += qpos[:, susp]
                xp = pos[:, None, :] + np.einsum("kij,kwj->kwi", R, off)
                j = np.clip(((xp[..., 0] - course.x0) / course.res + 0.5).astype(np.int64), 0, nx - 1)
                i = np.clip(((xp[..., 1] - course.y0) / course.res + 0.5).astype(np.int64), 0, ny - 1)
                codes, ground = types[i, j], heights[i, j]
                om = np.einsum("kij,kj->ki", R, qvel[:, da + 3 : da + 6])
                r = xp - pos[:, None, :]
                v = qvel[:, da : da + 3]
                vx = v[:, None, 0] + om[:, None, 1] * r[..., 2] - om[:, None, 2] * r[..., 1]
                vy = v[:, None, 1] + om[:, None, 2] * r[..., 0] - om[:, None, 0] * r[..., 2]
                on = (xp[..., 2] - ground) < (p.wheel_radius + 0.04)
                k = -(_RR[codes] * n0 / np.sqrt(vx * vx + vy * vy + 0.0025) + _VISC[codes]) * on
                ctl = control[: len(active)]
                ctl[:] = 0.0
                xf = ctl[:, :, nu:].reshape(len(active), nsub, self._nbody, 6)
                xf[:, :, wheels, 0] = (k * vx)[:, None, :]
                xf[:, :, wheels, 1] = (k * vy)[:, None, :]
                # the steering servo, every physics step
                s_act = steer[active]
                for sub in range(nsub):
                    s_act = s_act + np.clip(steer_cmd - s_act, -rate, rate)
                    ang, spd = _ackermann(p, s_act, speed_cmd)
                    ctl[:, sub, drive_act] = spd / p.wheel_radius
                    ctl[:, sub, steer_act] = ang
                steer[active] = s_act
                out_state = np.empty((len(active), nsub, state.shape[1]))
                sens = np.empty((len(active), nsub, m.nsensordata))
                mjr.rollout(
                    [m] * len(active),
                    self._datas,
                    np.ascontiguousarray(st),
                    np.ascontiguousarray(ctl),
                    control_spec=self._cspec,
                    nstep=nsub,
                    state=out_state,
                    sensordata=sens,
                    persistent_pool=True,
                    skip_checks=True,
                )
                steps += len(active) * nsub
                n += IMU_EVERY
                state[active] = out_state[:, -1]
                col = tick * per_tick + period
                acc[active, col] = sens[:, :, acc_adr].mean(axis=1)
                # terminations, as SimDriver._check_termination at this IMU tick
                qpos = out_state[:, -1, 1 : 1 + nq]
                pos = qpos[:, qa : qa + 3]
                R = _quat_to_R(qpos[:, qa + 3 : qa + 7])
                last_pos[active], last_R[active] = pos, R
                code = np.full(len(active), -1, np.int64)
                code[self._collides(pos, R)] = _COLLISION
                code[(code < 0) & (R[:, 2, 2] < cos_flip)] = _FLIPPED
                inside = (
                    (pos[:, 0] >= xmin + tp.map_margin)
                    & (pos[:, 0] <= xmax - tp.map_margin)
                    & (pos[:, 1] >= ymin + tp.map_margin)
                    & (pos[:, 1] <= ymax - tp.map_margin)
                )
                code[(code < 0) & (~inside | (pos[:, 2] < zmin - 1.0))] = _OFF_MAP
                stamp = n / STEPS_PER_SECOND
                if tp.off_path:
                    mid = pos + R[:, :, 0] * (0.5 * p.wheelbase)
                    out = course.beyond_straw(mid[:, 0], mid[:, 1]) > tp.off_path_margin
                    os_ = off_since[active]
                    os_ = np.where(out, np.where(np.isnan(os_), stamp, os_), np.nan)
                    off_since[active] = os_
                    code[(code < 0) & out & (stamp - os_ >= tp.off_path_grace - 1e-9)] = _OFF_PATH
                if n % CAMERA_EVERY == 0:  # 10 Hz stuck bookkeeping
                    hist[active, nh] = np.stack([pos[:, 0], pos[:, 1], np.abs(speed_cmd)], axis=1)
                    if nh + 1 >= win + 1:
                        h0 = hist[active, nh - win]
                        moved = np.hypot(pos[:, 0] - h0[:, 0], pos[:, 1] - h0[:, 1])
                        cmin = hist[active, nh - win : nh + 1, 2].min(axis=1)
                        code[(code < 0) & (moved < tp.stuck_max_motion) & (cmin >= tp.stuck_min_command)] = _STUCK
                done = code >= 0
                if done.any():
                    term[active[done]] = code[done]
                    term_tick[active[done]] = tick
                    active = active[~done]
                    speed_cmd, steer_cmd = speed_cmd[~done], steer_cmd[~done]
            nh += 1
            P[:, tick], Rs[:, tick] = last_pos, last_R
        stamps = (drv._n + IMU_EVERY * (1 + np.arange(T * per_tick))) / STEPS_PER_SECOND
        return BatchResult(
            positions=P,
            rotations=Rs,
            acc_z=acc,
            imu_stamps=stamps,
            termination=term,
            termination_tick=term_tick,
            physics_steps=steps,
        )
