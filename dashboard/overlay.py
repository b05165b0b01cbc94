"""The plan, seen through the camera: the one place trajectories become pixels.

Every trajectory drawn over the camera image, by the page (live and replay) or
into an exported clip, is projected here, by :func:`project_trajectories`
(:meth:`CameraModel.project_base`, then the same rounding and the same split
into runs); the page only draws the pixels it is sent, and a clip draws the
same :class:`Pixels` with cv2.

The plan message carries its trajectories' pixels at the plan's time. The car
moves on between a plan and the frames drawn under it (2 Hz plans, 10 Hz
frames, up to ~0.9 m at 1.5 m/s), so each frame taken after the car moved
carries the plan re-projected from where the car is then
(:func:`frame_overlay`, with :func:`motion_between` from odometry): the
trajectories stay on the ground they were planned over. Pixels travel packed
(:meth:`Pixels.raw`: varint steps of 0.1 px counts; raw bytes in the binary
plan message, base64 in a frame header's overlay, :meth:`Pixels.packed`) so
that a frame header with K = 1024 trajectories stays near 40 kB and the plan
message at 45-50 kB. The colour map (viridis, low cost dark, high cost yellow)
is shared with the page (static/overlay.js has the same stops) and the 3D scene.
"""

from __future__ import annotations

import base64
import dataclasses
import math
from typing import Any

import cv2
import numpy as np

from cropnav.planner.geometry import CameraModel
from cropnav.robot_agent.wire import PlanView

from .frames import decode_frame_header, encode_frame, finite_json

__all__ = [
    "VIRIDIS",
    "CHOSEN_RGB",
    "GOAL_RGB",
    "PIXEL_COUNTS",
    "PIXEL_LIMIT",
    "Pixels",
    "cost_colors",
    "cost_range",
    "project_trajectories",
    "project_polyline",
    "point_pixel",
    "goal_pixel",
    "plan_payload",
    "decode_plan",
    "plan_arrays",
    "plan_pixels",
    "frame_overlay",
    "draw_plan",
    "draw_runs",
    "motion_between",
    "camera_json",
]

# matplotlib's viridis at 17 evenly spaced stops; static/overlay.js holds the same.
VIRIDIS = np.array(
    [
        [0x44, 0x01, 0x54],
        [0x48, 0x18, 0x6A],
        [0x47, 0x2D, 0x7B],
        [0x42, 0x40, 0x86],
        [0x3B, 0x52, 0x8B],
        [0x33, 0x63, 0x8D],
        [0x2C, 0x72, 0x8E],
        [0x26, 0x82, 0x8E],
        [0x21, 0x91, 0x8C],
        [0x1F, 0xA0, 0x88],
        [0x28, 0xAE, 0x80],
        [0x3F, 0xBC, 0x73],
        [0x5E, 0xC9, 0x62],
        [0x84, 0xD4, 0x4B],
        [0xAD, 0xDC, 0x30],
        [0xD8, 0xE2, 0x19],
        [0xFD, 0xE7, 0x25],
    ],
    dtype=np.float64,
)
CHOSEN_RGB = (255, 0, 170)  # the executed sequence: magenta, outside viridis
GOAL_RGB = (255, 64, 32)
FUTURE_BGR = (255, 255, 0)  # the path actually driven (replay): cyan

PIXEL_COUNTS = 10  # pixels are kept in whole tenths (int16 counts when packed); u = count / 10 here and in the page
_NOT_DRAWN = -32768  # the packed count of a point behind the camera (or not finite)
PIXEL_LIMIT = 32767 / PIXEL_COUNTS  # px: farther points are clamped (~10 image widths out; the canvas clips the rest)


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


# --- the projection ---------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Pixels:
    """K trajectories of N points each, seen by the camera.

    ``counts`` (K, N, 2) int16 are u, v in tenths of a pixel (pixel-index
    convention, u right, v down), ``-32768`` where a point is not drawn
    (behind the camera, or not finite). A trajectory is drawn as its runs: the
    stretches of consecutive drawn points.
    """

    counts: np.ndarray

    @property
    def drawn(self) -> np.ndarray:
        return self.counts[..., 0] != _NOT_DRAWN

    @property
    def uv(self) -> np.ndarray:
        """(K, N, 2) float pixels, NaN where not drawn."""
        return np.where(self.drawn[..., None], self.counts / PIXEL_COUNTS, np.nan)

    def runs(self) -> list[list[list[list[float]]]]:
        """runs[k]: trajectory k's runs, each a list of [u, v] (what the page and a clip draw)."""
        uv, drawn = (self.counts / PIXEL_COUNTS).tolist(), self.drawn.tolist()
        whole = self.drawn.all(axis=1).tolist()
        out = []
        for pts, ok, all_drawn in zip(uv, drawn, whole):
            if all_drawn:  # the common case: one run, no walk
                out.append([pts])
                continue
            runs, run = [], []
            for p, d in zip(pts, ok):
                if d:
                    run.append(p)
                elif run:
                    runs.append(run)
                    run = []
            if run:
                runs.append(run)
            out.append(runs)
        return out

    def packed(self) -> dict[str, Any]:
        """The JSON form (a frame header's overlay): {k, n, px}, px the base64 of :meth:`raw`."""
        K, N = self.counts.shape[:2]
        return {"k": K, "n": N, "px": base64.b64encode(self.raw()).decode("ascii")}

    @classmethod
    def from_packed(cls, packed: dict[str, Any]) -> Pixels:
        return cls.from_raw(base64.b64decode(packed["px"]), int(packed["k"]), int(packed["n"]))

    def raw(self) -> bytes:
        """The wire form: the points in (k, n) order,
        each a point not drawn (one byte, 0) or u then v as steps in counts
        from a reference point: after two drawn points, their straight
        continuation (2 p[n-1] - p[n-2]); else the last drawn point before it
        in its trajectory, else the previous trajectory's first drawn point,
        else (0, 0). Each step is a varint: zigzag (0, -1, 1, -2, ... -> 0, 1, 2,
        3, ...) plus one, 7 bits a byte, low bits first, the top bit set on
        every byte but the last. Lossless; K = 1024 plans of 10 points take
        ~27 kB instead of 40 kB. static/app.js ``unpackRuns`` reads it."""
        return _pack_counts(self.counts)

    @classmethod
    def from_raw(cls, raw: bytes, k: int, n: int) -> Pixels:
        return cls(_unpack_counts(bytes(raw), int(k), int(n)))


def _pack_counts(counts: np.ndarray) -> bytes:
    K, N = counts.shape[:2]
    c = counts.reshape(K, N, 2).astype(np.int64)
    drawn = c[..., 0] != _NOT_DRAWN
    j = np.arange(N)
    # the last drawn point before each point in its trajectory (-1: none)
    last = np.maximum.accumulate(np.where(drawn, j, -1), axis=1)
    before = np.concatenate([np.full((K, 1), -1), last[:, :-1]], axis=1)
    first = np.where(drawn.any(axis=1), drawn.argmax(axis=1), -1)
    firsts = np.where((first >= 0)[:, None], c[np.arange(K), np.maximum(first, 0)], 0)
    anchor = np.zeros((K, 2), np.int64)
    if K > 1:  # the previous trajectory's first drawn point, else the one before it ... else (0, 0)
        has = first >= 0
        src = np.maximum.accumulate(np.where(has, np.arange(K), -1))
        anchor[1:] = np.where((src[:-1] >= 0)[:, None], firsts[np.maximum(src[:-1], 0)], 0)
    ref = np.where(
        (before >= 0)[..., None], np.take_along_axis(c, np.maximum(before, 0)[..., None], axis=1), anchor[:, None]
    )
    # after two drawn points in a row, the reference is their straight continuation (paths are smooth)
    two = np.zeros((K, N), bool)
    two[:, 2:] = drawn[:, 1:-1] & drawn[:, :-2]
    if N > 2:
        ref[:, 2:] = np.where(two[:, 2:, None], 2 * c[:, 1:-1] - c[:, :-2], ref[:, 2:])
    step = c - ref
    code = np.where(step >= 0, 2 * step, -2 * step - 1) + 1  # zigzag + 1: 0 is "not drawn"
    code = np.where(drawn[..., None], code, 0).reshape(-1, 2)
    keep = np.stack([np.ones(K * N, bool), drawn.reshape(-1)], axis=1).reshape(-1)  # v only for drawn points
    values = code.reshape(-1)[keep]
    nbytes = 1 + (values >= 1 << 7) + (values >= 1 << 14) + (values >= 1 << 21)
    start = np.cumsum(nbytes) - nbytes
    out = np.zeros(int(nbytes.sum()), np.uint8)
    for b in range(4):
        sel = nbytes > b
        more = (nbytes[sel] > b + 1).astype(np.uint8) << 7
        out[start[sel] + b] = ((values[sel] >> (7 * b)) & 0x7F).astype(np.uint8) | more
    return out.tobytes()


def _unpack_counts(raw: bytes, K: int, N: int) -> np.ndarray:
    """The inverse of _pack_counts, walked as the page walks it."""
    out = np.empty((K, N, 2), np.int16)
    i = 0

    def varint() -> int:
        nonlocal i
        v = shift = 0
        while True:
            b = raw[i]
            i += 1
            v |= (b & 0x7F) << shift
            shift += 7
            if not b & 0x80:
                return v

    def step(code: int) -> int:
        z = code - 1
        return (z >> 1) if not z & 1 else -((z + 1) >> 1)

    anchor = (0, 0)
    for k in range(K):
        # ref: the last drawn point; prev: the one before it, when both are the last two points
        ref, first, prev, last_drawn = None, None, None, False
        for n in range(N):
            cu = varint()
            if cu == 0:
                out[k, n] = _NOT_DRAWN, _NOT_DRAWN
                prev, last_drawn = None, False
                continue
            if n >= 2 and prev is not None and last_drawn:
                base = (2 * ref[0] - prev[0], 2 * ref[1] - prev[1])
            else:
                base = ref if ref is not None else anchor
            u, v = base[0] + step(cu), base[1] + step(varint())
            out[k, n] = u, v
            prev = ref if (n >= 1 and last_drawn) else None
            ref = (u, v)
            last_drawn = True
            first = first or ref
        anchor = first or anchor
    if i != len(raw):
        raise ValueError(f"packed pixels: {len(raw) - i} bytes left over")
    return out


def project_trajectories(camera: CameraModel, positions: np.ndarray, *, motion: np.ndarray | None = None) -> Pixels:
    """Project (K, N, 3) base_link points (or (N, 3): K = 1); ``motion`` (4x4,
    :func:`motion_between`) first moves them into a later base_link."""
    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim == 2:
        pos = pos[None]
    K, N = pos.shape[:2]
    flat = pos.reshape(-1, 3)
    if motion is not None:
        flat = flat @ motion[:3, :3].T + motion[:3, 3]
    uv, in_front = camera.project_base(flat)
    ok = in_front & np.all(np.isfinite(uv), axis=1)
    counts = np.round(np.clip(np.where(ok[:, None], uv, 0.0), -PIXEL_LIMIT, PIXEL_LIMIT) * PIXEL_COUNTS)
    counts = np.where(ok[:, None], counts, _NOT_DRAWN).astype(np.int16)
    return Pixels(counts.reshape(K, N, 2))


def project_polyline(camera: CameraModel, points_base: np.ndarray) -> list[list[list[float]]]:
    """One polyline of (N, 3) base_link points: its runs of [u, v] in front of the camera."""
    if len(points_base) == 0:
        return []
    return project_trajectories(camera, np.asarray(points_base).reshape(-1, 3)).runs()[0]


def point_pixel(camera: CameraModel, point_base: np.ndarray) -> list[float] | None:
    """[u, v] of one base_link point, or None behind the camera."""
    p = project_trajectories(camera, np.asarray(point_base, dtype=np.float64).reshape(1, 3))
    return p.uv[0, 0].tolist() if p.drawn[0, 0] else None


def goal_pixel(
    camera: CameraModel | None, goal_odom: np.ndarray, pose: tuple[np.ndarray, np.ndarray] | None
) -> list[float] | None:
    """[u, v] of an odom point seen from base_link at ``pose`` (R, p in odom)."""
    if camera is None or pose is None:
        return None
    R, p = pose
    return point_pixel(camera, R.T @ (np.asarray(goal_odom, dtype=np.float64) - p))


# --- the car's motion since the plan ---------------------------------------------------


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


def frame_overlay(
    view: PlanView | None, camera: CameraModel | None, motion: np.ndarray | None
) -> dict[str, Any] | None:
    """A frame header's ``overlay``: the plan's trajectories re-projected from
    where the car is at the frame ({plan: the plan's stamp, k, n, px}); None
    when there is nothing to re-project (no plan or camera, or the car has not
    moved: the plan message's own pixels hold)."""
    if view is None or camera is None or motion is None or view.positions.shape[0] == 0:
        return None
    return {"plan": view.stamp, **project_trajectories(camera, view.positions, motion=motion).packed()}


# --- messages ----------------------------------------------------------------------------


def camera_json(cam: CameraModel | None) -> dict[str, Any] | None:
    """The page's camera message: image size, intrinsics and extrinsics."""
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


def _finite(values: np.ndarray, digits: int = 4) -> list:
    arr = np.asarray(values, dtype=np.float64)
    out = np.round(np.where(np.isfinite(arr), arr, np.nan), digits)
    return (
        [None if not math.isfinite(v) else v for v in out.reshape(-1).tolist()]
        if arr.ndim <= 1
        else [_finite(row, digits) for row in arr]
    )


def plan_payload(view: PlanView, camera: CameraModel | None, *, index: int | None = None) -> bytes:
    """The binary plan message the page draws (:func:`dashboard.frames.encode_frame`):
    uint32 LE header length, the JSON header, then the per-sample arrays, raw
    little-endian, one after another.

    The header holds the plan's scalars ({type: 'plan', stamp, model, K, H, dt,
    cost_names, lo, hi, chosen, latency, goal_px, goal_base}, ``index`` the
    log's plan number when the replay gives it), ``pixels`` {k, n} (null while
    the camera model is not known: no pixels then) and ``buffers``: per array
    {name, dtype, shape, offset, length}, offset and length in bytes from the
    end of the header. The arrays: ``total`` float32 (K,), the colours;
    ``costs`` float16 (K, C), ``bump_max`` float16 (K,) and ``command0`` float16
    (K, 2), the hover table; ``pixels`` uint8, :meth:`Pixels.raw` of the
    trajectories at the plan's pose. static/app.js ``unpackPlan`` and
    :func:`decode_plan` read it (NaN, and float16 overflow, read as not finite).
    K = 1024, H = 10: 45-50 kB (59-66 kB when the arrays travelled as base64 in
    JSON, ~115 kB as JSON lists; measured by ``cropnav bench plan-size`` and
    tests/test_plan_compact.py).
    """
    K = int(view.positions.shape[0])
    lo, hi = cost_range(view.total_cost)
    pixels = None if camera is None else project_trajectories(camera, view.positions)
    goal_px = None if camera is None else point_pixel(camera, view.goal)
    bump = np.asarray(view.bumpiness, dtype=np.float64)
    bump_max = np.nanmax(bump, axis=1) if bump.ndim == 2 and bump.shape[1] and np.isfinite(bump).any() else np.zeros(K)
    command0 = view.commands[:, 0, :] if view.commands.size else np.full((K, 2), np.nan)
    arrays = [
        ("total", _wire(view.total_cost, "<f4", (K,))),
        ("costs", _wire(view.costs, "<f2", (K, len(view.cost_names)))),
        ("bump_max", _wire(bump_max, "<f2", (K,))),
        ("command0", _wire(command0, "<f2", (K, 2))),
    ]
    if pixels is not None:
        # at plan time; frames after the car moved carry their own (frame_overlay)
        arrays.append(("pixels", np.frombuffer(pixels.raw(), np.uint8)))
    buffers, offset = [], 0
    for name, a in arrays:
        buffers.append(
            {"name": name, "dtype": a.dtype.str, "shape": list(a.shape), "offset": offset, "length": a.nbytes}
        )
        offset += a.nbytes
    header: dict[str, Any] = {
        "type": "plan",
        "stamp": view.stamp,
        "model": view.model,
        "K": K,
        "H": int(view.positions.shape[1]),
        "dt": view.dt,
        "cost_names": list(view.cost_names),
        "lo": lo,
        "hi": hi,
        "chosen": int(view.chosen),
        "latency": view.latency,
        "goal_px": goal_px,
        "goal_base": _finite(view.goal),
        "pixels": None if pixels is None else {"k": K, "n": int(pixels.counts.shape[1])},
        "buffers": buffers,
    }
    if index is not None:
        header["index"] = int(index)
    return encode_frame(finite_json(header), b"".join(a.tobytes() for _, a in arrays))


def _wire(values: np.ndarray, dtype: str, shape: tuple[int, ...]) -> np.ndarray:
    with np.errstate(over="ignore", invalid="ignore"):  # beyond float16: inf, which reads as not finite
        return np.asarray(values, dtype=np.float64).astype(dtype).reshape(shape)


def decode_plan(data: bytes) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """A binary plan message's header and its arrays as sent (their dtypes and shapes)."""
    header, payload = decode_frame_header(data)
    if header.get("type") != "plan":
        raise ValueError(f"not a plan message: type {header.get('type')!r}")
    arrays = {}
    for b in header["buffers"]:
        off, n = int(b["offset"]), int(b["length"])
        if off < 0 or off + n > len(payload):
            raise ValueError(f"plan message: buffer {b['name']!r} past the payload's {len(payload)} bytes")
        arrays[b["name"]] = np.frombuffer(
            payload, dtype=b["dtype"], count=n // np.dtype(b["dtype"]).itemsize, offset=off
        ).reshape(b["shape"])
    return header, arrays


def plan_arrays(data: bytes) -> dict[str, np.ndarray]:
    """A plan message's per-sample arrays as the page reads them: total (K,),
    costs (K, C), bump_max (K,), command0 (K, 2), float64, NaN where not finite."""
    _, arrays = decode_plan(data)
    out = {}
    for name in ("total", "costs", "bump_max", "command0"):
        a = arrays[name].astype(np.float64)
        out[name] = np.where(np.isfinite(a), a, np.nan)
    return out


def plan_pixels(data: bytes) -> Pixels | None:
    """A plan message's trajectories at the plan's pose, as the page unpacks them (None: no camera then)."""
    header, arrays = decode_plan(data)
    p = header["pixels"]
    return None if p is None else Pixels.from_raw(arrays["pixels"].tobytes(), p["k"], p["n"])


# --- drawing into an image (clips) ---------------------------------------------------------


def draw_runs(
    img: np.ndarray, runs: list, bgr: tuple[int, int, int], width: int, *, scale: int, outline: int = 0
) -> None:
    """Stroke runs of [u, v] image pixels on ``img`` (``scale`` times the image), under a black outline when asked."""
    for run in runs:
        if len(run) >= 2:
            pts = (np.asarray(run) * scale).astype(np.int32)
            if outline:
                cv2.polylines(img, [pts], False, (0, 0, 0), outline, cv2.LINE_AA)
            cv2.polylines(img, [pts], False, tuple(int(c) for c in bgr), width, cv2.LINE_AA)


def draw_plan(img: np.ndarray, pixels: Pixels, colors: np.ndarray, chosen: int, *, scale: int) -> None:
    """A plan as the page draws it, into a BGR image: every trajectory in its
    cost colour (``colors``, (K, 3) RGB), the chosen one magenta over a black outline."""
    runs = pixels.runs()
    for k, r in enumerate(runs):
        if k != chosen:
            draw_runs(img, r, colors[k][::-1], 1, scale=scale)
    if 0 <= chosen < len(runs):
        draw_runs(img, runs[chosen], CHOSEN_RGB[::-1], 3, scale=scale, outline=6)
