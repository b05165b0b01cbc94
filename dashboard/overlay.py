"""The plan, seen through the camera: trajectories as pixel polylines and colours.

The page draws the overlay on a <canvas> (so that it knows which trajectory is
under the cursor); this module turns a Plan into what it draws: every sampled
trajectory projected into the image with :meth:`CameraModel.project_base`
(positions are in base_link at plan time, which is the frame the plan gives),
its total and sub-costs, the chosen index and the goal's pixel.

The car moves between a plan and the frames drawn under it (2 Hz plans, 10 Hz
frames, up to ~0.9 m at 1.5 m/s). Each frame therefore carries the motion of
base_link from the plan's time to the frame's (:func:`motion_between`, from
odometry), and the page re-projects the plan's positions with it, so the
trajectories stay on the ground they were planned over; the plan message
carries the positions and the camera message the extrinsics for that. The colour map
(viridis, low cost dark, high cost yellow) is shared with the page (static/app.js
has the same stops) and the 3D scene.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from planner.geometry import CameraModel
from robot_agent.wire import PlanView

__all__ = [
    "VIRIDIS", "CHOSEN_RGB", "GOAL_RGB", "cost_colors", "cost_range", "plan_payload", "project_polyline",
    "plan_polylines", "motion_between", "motion_json", "camera_json",
]

# matplotlib's viridis at 17 evenly spaced stops; static/app.js holds the same.
VIRIDIS = np.array(
    [
        [0x44, 0x01, 0x54], [0x48, 0x18, 0x6A], [0x47, 0x2D, 0x7B], [0x42, 0x40, 0x86],
        [0x3B, 0x52, 0x8B], [0x33, 0x63, 0x8D], [0x2C, 0x72, 0x8E], [0x26, 0x82, 0x8E],
        [0x21, 0x91, 0x8C], [0x1F, 0xA0, 0x88], [0x28, 0xAE, 0x80], [0x3F, 0xBC, 0x73],
        [0x5E, 0xC9, 0x62], [0x84, 0xD4, 0x4B], [0xAD, 0xDC, 0x30], [0xD8, 0xE2, 0x19],
        [0xFD, 0xE7, 0x25],
    ],
    dtype=np.float64,
)
CHOSEN_RGB = (255, 0, 170)  # the executed sequence: magenta, outside viridis
GOAL_RGB = (255, 64, 32)

_MAX_PIXEL = 1e4  # points far outside the image are clamped (canvas clips the rest)


def cost_range(total: np.ndarray) -> tuple[float, float]:
    """The colour bar's ends: the finite min and max of the plan's total costs."""
    finite = np.asarray(total, dtype=np.float64)
    finite = finite[np.isfinite(finite)]
    if finite.size == 0:
        return 0.0, 1.0
    lo, hi = float(finite.min()), float(finite.max())
    if hi - lo < 1e-9:
        hi = lo + 1e-9
    return lo, hi


def cost_colors(total: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """(K, 3) uint8 RGB for total costs on the viridis bar from lo to hi."""
    total = np.asarray(total, dtype=np.float64)
    if lo is None or hi is None:
        lo, hi = cost_range(total)
    t = np.clip((np.nan_to_num(total, nan=hi, posinf=hi, neginf=lo) - lo) / (hi - lo), 0.0, 1.0)
    x = t * (len(VIRIDIS) - 1)
    i = np.minimum(np.floor(x).astype(int), len(VIRIDIS) - 2)
    f = (x - i)[:, None]
    rgb = VIRIDIS[i] * (1 - f) + VIRIDIS[i + 1] * f
    return np.round(rgb).astype(np.uint8)


def project_polyline(camera: CameraModel, points_base: np.ndarray) -> list[list[list[float]]]:
    """Project (N, 3) base_link points; return the runs of consecutive points in
    front of the camera, each a list of [u, v] (rounded to 0.1 px)."""
    uv, in_front = camera.project_base(points_base)
    uv = np.clip(uv, -_MAX_PIXEL, _MAX_PIXEL)
    runs: list[list[list[float]]] = []
    run: list[list[float]] = []
    for (u, v), ok in zip(uv.tolist(), in_front.tolist()):
        if ok and math.isfinite(u) and math.isfinite(v):
            run.append([round(u, 1), round(v, 1)])
        elif run:
            runs.append(run)
            run = []
    if run:
        runs.append(run)
    return runs


def motion_between(plan_pose, frame_pose, *, min_shift: float = 1e-3, min_turn: float = 1e-3) -> np.ndarray | None:
    """The 4x4 transform from base_link at the plan's time to base_link at the
    frame's, from two odometry poses (R 3x3, p 3) in odom; None when either is
    unknown or the car has not moved (< 1 mm, < 1 mrad): nothing to re-project."""
    if plan_pose is None or frame_pose is None:
        return None
    (R_p, p_p), (R_f, p_f) = (plan_pose[0], plan_pose[1]), (frame_pose[0], frame_pose[1])
    M = np.eye(4)
    M[:3, :3] = R_f.T @ R_p
    M[:3, 3] = R_f.T @ (np.asarray(p_p, float) - np.asarray(p_f, float))
    turn = math.acos(max(-1.0, min(1.0, (np.trace(M[:3, :3]) - 1.0) / 2.0)))
    if not np.all(np.isfinite(M)) or (np.linalg.norm(M[:3, 3]) < min_shift and turn < min_turn):
        return None
    return M


def motion_json(M: np.ndarray | None) -> list[float] | None:
    """The rows of M's upper 3x4 (what the page applies to plan positions)."""
    return None if M is None else [round(float(x), 6) for x in M[:3, :].reshape(-1)]


def camera_json(cam: CameraModel | None) -> dict[str, Any] | None:
    """The page's camera message: intrinsics, and the extrinsics it projects plan positions with."""
    if cam is None:
        return None
    return {
        "type": "camera",
        "width": cam.width,
        "height": cam.height,
        "fx": cam.fx,
        "fy": cam.fy,
        "cx": cam.cx,
        "cy": cam.cy,
        "frame_id": cam.frame_id,
        "T_camera_base": [round(float(x), 6) for x in np.asarray(cam.T_camera_base)[:3, :].reshape(-1)],
    }


def plan_polylines(positions: np.ndarray, camera: CameraModel, motion: np.ndarray | None = None) -> list:
    """polylines[k]: runs of [u, v] pixels of trajectory k; ``motion`` (4x4,
    :func:`motion_between`) first moves the plan-time positions into the frame's base_link."""
    pos = np.asarray(positions, dtype=np.float64)
    K = pos.shape[0]
    flat = pos.reshape(-1, 3)
    if motion is not None:
        flat = flat @ motion[:3, :3].T + motion[:3, 3]
    uv, in_front = camera.project_base(flat)
    uv = np.round(np.clip(uv, -_MAX_PIXEL, _MAX_PIXEL), 1).reshape(K, -1, 2)
    in_front = in_front.reshape(K, -1)
    flat = flat.reshape(K, -1, 3)
    return [[uv[k].tolist()] if in_front[k].all() else project_polyline(camera, flat[k]) for k in range(K)]


def _finite(values: np.ndarray, digits: int = 4) -> list:
    arr = np.asarray(values, dtype=np.float64)
    out = np.round(np.where(np.isfinite(arr), arr, np.nan), digits)
    return [None if not math.isfinite(v) else v for v in out.reshape(-1).tolist()] if arr.ndim <= 1 else [
        _finite(row, digits) for row in arr
    ]


def plan_payload(view: PlanView, camera: CameraModel | None) -> dict[str, Any]:
    """The JSON message the page draws: {type: 'plan', ...}.

    ``polylines[k]`` is a list of runs of [u, v] pixels (empty when the camera
    model is not known yet or the trajectory is behind the camera).
    """
    K = int(view.positions.shape[0])
    lo, hi = cost_range(view.total_cost)
    polylines: list[list[list[list[float]]]] = []
    goal_px = None
    if camera is not None:
        polylines = plan_polylines(view.positions, camera)
        g_uv, g_ok = camera.project_base(view.goal.reshape(1, 3))
        if bool(g_ok[0]) and np.all(np.isfinite(g_uv)):
            goal_px = np.round(np.clip(g_uv[0], -_MAX_PIXEL, _MAX_PIXEL), 1).tolist()
    else:
        polylines = [[] for _ in range(K)]
    bump = view.bumpiness if view.bumpiness.size else np.zeros((K, 1))
    return {
        "type": "plan",
        "stamp": view.stamp,
        "model": view.model,
        "K": K,
        "H": int(view.positions.shape[1]),
        "dt": view.dt,
        "cost_names": list(view.cost_names),
        "costs": _finite(view.costs),
        "total": _finite(view.total_cost),
        "lo": lo,
        "hi": hi,
        "chosen": int(view.chosen),
        "latency": view.latency,
        "bump_max": _finite(bump.max(axis=1) if bump.ndim == 2 and bump.shape[1] else np.zeros(K)),
        "command0": _finite(view.commands[:, 0, :], 3) if view.commands.size else [],
        "polylines": polylines,  # at plan time; the page re-projects ``positions`` with each frame's motion
        "positions": _finite(view.positions, 3),  # (K, H, 3) base_link at plan time, null where not finite
        "goal_px": goal_px,
        "goal_base": _finite(view.goal),
    }
