"""Scripted driving on a course: a pure-pursuit line follower and 1-s
bumpiness windows labelled by the terrain under the wheels. Used by the
bench, the terrain check and the gallery (not by the agent)."""

from __future__ import annotations

import math

import numpy as np

from ..driver import Command, ImuSample
from .course import TERRAIN_TYPES


def place_on_course(driver, s: float, d: float = 0.0, heading_offset: float = 0.0, **kw) -> None:
    """Place the car at arc length ``s``, lateral offset ``d`` (+ left), facing
    along the path turned by ``heading_offset`` (rad, + left)."""
    c = driver.course
    p = c.point_along(s)
    th = c.heading_along(s)
    x, y = p[0] - d * math.sin(th), p[1] + d * math.cos(th)
    # base_link is the rear axle: put the wheelbase centre on the line
    L = 0.5 * driver.car_params.wheelbase
    yaw = th + heading_offset
    driver.place(x - L * math.cos(yaw), y - L * math.sin(yaw), yaw, **kw)


def follow_command(driver, d_offset: float, speed: float, lookahead: float = 1.5) -> Command:
    """Pure pursuit towards the line ``d_offset`` left of the centreline."""
    gt = driver.ground_truth()
    c = driver.course
    th = c.heading_along(gt.s + lookahead)
    p = c.point_along(gt.s + lookahead)
    tx, ty = p[0] - d_offset * math.sin(th), p[1] + d_offset * math.cos(th)
    yaw = gt.yaw
    dx, dy = tx - gt.position[0], ty - gt.position[1]
    alpha = math.atan2(dy, dx) - yaw
    alpha = math.atan2(math.sin(alpha), math.cos(alpha))
    ld = max(math.hypot(dx, dy), 0.3)
    steer = math.atan2(2.0 * driver.car_params.wheelbase * math.sin(alpha), ld)
    return driver.limits.clamp(Command(speed=speed, steering=steer))


def drive(driver, seconds: float, command_fn, *, dt: float = 0.1, stop_on_termination: bool = True):
    """Run a 10 Hz command loop; returns the readings."""
    out = []
    for _ in range(int(round(seconds / dt))):
        driver.send(command_fn())
        out.extend(driver.advance(dt))
        if stop_on_termination and driver.termination() is not None:
            break
    return out


def labelled_windows(
    readings, trace, *, window: float = 1.0, skip: float = 1.0, min_speed: float = 0.2
) -> list[tuple[str, float, float]]:
    """Non-overlapping 1-s windows of the IMU's z acceleration: (terrain,
    variance, mean speed). A window's terrain is the highest-priority type any
    wheel touched during it (straw < dirt < grass < rock < root < ditch < tree)."""
    imu = [r for r in readings if isinstance(r, ImuSample)]
    if not imu:
        return []
    t = np.array([r.stamp for r in imu])
    az = np.array([r.linear_acceleration[2] for r in imu])
    tt = trace["t"]
    out = []
    start = t[0] + skip
    while start + window <= t[-1] + 1e-9:
        sel = (t > start - 1e-9) & (t < start + window - 1e-9)
        tsel = (tt > start - 1e-9) & (tt < start + window - 1e-9)
        if sel.sum() >= 0.9 * window * 100 and tsel.any():
            code = int(trace["terrain"][tsel].max())
            spd = float(np.abs(trace["speed"][tsel]).mean())
            if spd >= min_speed:
                out.append((TERRAIN_TYPES[code], float(az[sel].var()), spd))
        start += window
    return out
