"""Automatic labelling of driving episodes (paper Sec. III-B), pure numpy.

An episode is a set of time-stamped streams (:class:`EpisodeStreams`): camera
frames (10 Hz), VIO odometry of base_link in odom, IMU z acceleration and the
applied commands. :func:`make_samples` turns it into training samples, one per
camera frame that has enough history and future:

sample start ``t``
    the stamp of a camera frame; the image is that frame.

state ``s_t`` (S = 8, :data:`STATE_NAMES`)
    base_link linear velocity (vx, vy, vz) and angular velocity (wx, wy, wz),
    both in base_link, then roll and pitch of base_link in odom (odom is
    gravity aligned, so these are the tilt). Velocities come from the odometry
    twist when the episode has one (what the agent also has at run time, via
    :func:`make_state`), otherwise from a backward difference over
    ``velocity_window`` seconds (causal, like a twist estimate).

actions ``a`` (H, 2): (speed, steering)
    Index ``i = 0..H-1`` is the paper's step ``h = i + 1``: the command that
    drives the robot from t + i*dt to t + (i+1)*dt, i.e. Algorithm 1's
    ``a_{t+h}`` that produces ``dP_{t+h}``. With ``action_mode="mean"``
    (default) it is the time average of the zero-order-held applied command
    over that interval (commands may change every 0.1 s while a step is
    0.3 s); ``"start"`` takes the command in effect at the interval's start.
    Both equal the command when it is held for the whole step, which is what
    the planner does.

labels (index i = step h = i + 1)
    ``dp`` (H, 3): P_h - P_{h-1} expressed in body frame h-1,
    ``dp_h = R_{h-1}^T (P_h - P_{h-1})``; ``dr`` (H, 3): rotation vector of
    ``R_{h-1}^T R_h``; ``bump`` (H,): population variance of the IMU z linear
    acceleration over (t + h*dt - window, t + h*dt]. Poses at t + h*dt are
    interpolated (linear position, slerp orientation) from the odometry.
    :func:`planner.geometry.integrate_deltas` inverts dp/dr exactly.

Nothing here reads files: the dataset builder decodes a log into
EpisodeStreams, calls make_samples and writes samples with
:class:`planner.data.ShardWriter`.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .geometry import (
    matrix_to_rotvec,
    matrix_to_rpy,
    quat_slerp,
    quats_to_matrices,
)

__all__ = [
    "STATE_NAMES",
    "ACTION_NAMES",
    "EpisodeStreams",
    "LabelConfig",
    "Samples",
    "make_samples",
    "make_state",
    "interpolate_poses",
    "window_variance",
    "BUMP_WINDOW",
    "STAMP_TOLERANCE",
    "hold_after_termination",
]

STATE_NAMES = ("vx", "vy", "vz", "wx", "wy", "wz", "roll", "pitch")
ACTION_NAMES = ("speed", "steering")
BUMP_WINDOW = 1.0  # s of IMU history per bumpiness value
STAMP_TOLERANCE = 1e-6  # s: a sample this close to a window's edge counts as on it


@dataclasses.dataclass(frozen=True, kw_only=True)
class EpisodeStreams:
    """Time-aligned arrays of one episode, all stamps in seconds on one clock."""

    camera_stamps: np.ndarray  # (M,)
    odom_stamps: np.ndarray  # (N,) increasing
    odom_positions: np.ndarray  # (N, 3) base_link in odom
    odom_quats: np.ndarray  # (N, 4) xyzw, base_link in odom
    imu_stamps: np.ndarray  # (L,) increasing
    imu_accel_z: np.ndarray  # (L,) m/s^2, gravity included
    cmd_stamps: np.ndarray  # (C,) increasing
    cmd_speed: np.ndarray  # (C,) m/s
    cmd_steering: np.ndarray  # (C,) rad
    # Optional odometry twist in base_link (nav_msgs/Odometry's twist is in child_frame_id).
    odom_linear_velocity: np.ndarray | None = None  # (N, 3)
    odom_angular_velocity: np.ndarray | None = None  # (N, 3)


@dataclasses.dataclass(frozen=True, kw_only=True)
class LabelConfig:
    horizon: int = 10  # H steps
    dt: float = 0.3  # seconds per step
    bump_window: float = BUMP_WINDOW  # seconds of IMU history per bumpiness label
    min_imu_samples: int = 10  # fewer in a window -> the sample is dropped
    action_mode: str = "mean"  # "mean" or "start", see module docstring
    max_odom_gap: float = 0.25  # s; an interpolation across a longer gap is invalid
    max_cmd_age: float = 0.25  # s; a command older than this at the end of the log is not held
    velocity_window: float = 0.1  # s, backward difference when there is no twist
    stride: int = 1  # use every stride-th camera frame as a sample start


@dataclasses.dataclass(frozen=True, kw_only=True)
class Samples:
    """n samples of one episode. ``frame_index`` points into camera_stamps."""

    frame_index: np.ndarray  # (n,) int64
    stamp: np.ndarray  # (n,) float64, t
    state: np.ndarray  # (n, 8) float32
    actions: np.ndarray  # (n, H, 2) float32
    dp: np.ndarray  # (n, H, 3) float32
    dr: np.ndarray  # (n, H, 3) float32
    bump: np.ndarray  # (n, H) float32
    positions: np.ndarray  # (n, H, 3) float32, P_h in the start frame (for plots/eval)

    def __len__(self) -> int:
        return int(self.frame_index.shape[0])


def make_state(*, linear_velocity: np.ndarray, angular_velocity: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """The model's state vector s_t (:data:`STATE_NAMES`) from base_link twist and attitude.

    The agent calls this at run time with the VIO reading, so training and
    deployment build s_t the same way. Works on (3,)/(4,) or batched (..., 3)/(..., 4).
    """
    rpy = matrix_to_rpy(quats_to_matrices(np.asarray(quat, dtype=np.float64)))
    return np.concatenate(
        [
            np.asarray(linear_velocity, dtype=np.float64),
            np.asarray(angular_velocity, dtype=np.float64),
            rpy[..., :2],
        ],
        axis=-1,
    ).astype(np.float32)


def _bracket(stamps: np.ndarray, times: np.ndarray, max_gap: float):
    """Indices i0, i1 = i0 + 1 and fraction s with stamps[i0] <= t <= stamps[i1], plus validity."""
    n = len(stamps)
    i1 = np.searchsorted(stamps, times, side="left")
    i1 = np.clip(i1, 1, max(n - 1, 1))
    i0 = i1 - 1
    t0, t1 = stamps[i0], stamps[i1]
    span = t1 - t0
    s = np.where(span > 0, (times - t0) / np.where(span > 0, span, 1.0), 0.0)
    valid = (times >= stamps[0]) & (times <= stamps[-1]) & (span <= max_gap) & (n >= 2)
    return i0, i1, np.clip(s, 0.0, 1.0), valid


def interpolate_poses(
    stamps: np.ndarray, positions: np.ndarray, quats: np.ndarray, times: np.ndarray, *, max_gap: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Poses at ``times`` (any shape): positions (..., 3), rotation matrices (..., 3, 3), valid (...)."""
    times = np.asarray(times, dtype=np.float64)
    flat = times.reshape(-1)
    i0, i1, s, valid = _bracket(stamps, flat, max_gap)
    p = positions[i0] + (positions[i1] - positions[i0]) * s[:, None]
    q = quat_slerp(quats[i0], quats[i1], s)
    R = quats_to_matrices(q)
    return p.reshape(times.shape + (3,)), R.reshape(times.shape + (3, 3)), valid.reshape(times.shape)


def _interp_vectors(stamps, values, times, max_gap):
    i0, i1, s, valid = _bracket(stamps, times, max_gap)
    return values[i0] + (values[i1] - values[i0]) * s[:, None], valid


def _zoh_integral(stamps: np.ndarray, values: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Integral from stamps[0] to ``times`` of the zero-order-held signal (times >= stamps[0])."""
    seg = np.diff(stamps) * values[:-1]
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    k = np.clip(np.searchsorted(stamps, times, side="right") - 1, 0, len(stamps) - 1)
    return cum[k] + values[k] * (times - stamps[k])


def _zoh_value(stamps: np.ndarray, values: np.ndarray, times: np.ndarray) -> np.ndarray:
    # A command stamped at (float-rounding) the same instant as the step start counts as in effect.
    k = np.clip(np.searchsorted(stamps, times + 1e-6, side="right") - 1, 0, len(stamps) - 1)
    return values[k]


def window_variance(
    stamps: np.ndarray, x: np.ndarray, ends: np.ndarray, window: float = BUMP_WINDOW
) -> tuple[np.ndarray, np.ndarray]:
    """Bumpiness: the population variance of ``x`` (z acceleration) over
    (end - window, end] for each end, and how many samples each used.

    The one home of bumpiness: the training labels (:func:`make_samples`),
    the agent's measured bumpiness (its status), the oracle's predicted one
    and the replay's all call this. The edge cases, one policy for all:

    - window edges: a sample stamped within ``STAMP_TOLERANCE`` of an edge
      counts as on it: out at the start, in at the end (10 Hz frames and a
      100 Hz IMU put samples exactly on the edges, and float sums or
      nanosecond stamps must not decide which side they fall on);
    - NaN samples (a rollout after its termination) are skipped, not counted;
    - fewer than 2 samples in a window (a short history, a gap): variance 0,
      with the count saying so; whether such a window is usable is the
      caller's choice (the label builder drops windows with fewer than
      ``LabelConfig.min_imu_samples`` or not covered by the log);
    - gaps: windows are by time, so a gap only lowers the count.

    ``stamps`` (L,) increasing; ``x`` (L,) or (..., L), each row a trace on
    those stamps (the oracle's K rollouts); ``ends`` (E,). Returns variance
    and count of shape (..., E).
    """
    stamps = np.asarray(stamps, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64)
    ends = np.asarray(ends, dtype=np.float64)
    finite = np.isfinite(x)
    if x.shape[-1] == 0:
        shape = x.shape[:-1] + ends.shape
        return np.zeros(shape), np.zeros(shape, int)
    n_all = finite.sum(axis=-1, keepdims=True)
    centre = np.where(finite, x, 0.0).sum(axis=-1, keepdims=True) / np.maximum(n_all, 1)
    xc = np.where(finite, x - centre, 0.0)  # centring keeps sum-of-squares cancellation harmless
    pad = np.zeros(x.shape[:-1] + (1,))
    c0 = np.concatenate([pad, np.cumsum(finite, axis=-1)], axis=-1)
    c1 = np.concatenate([pad, np.cumsum(xc, axis=-1)], axis=-1)
    c2 = np.concatenate([pad, np.cumsum(xc * xc, axis=-1)], axis=-1)
    hi = np.searchsorted(stamps, ends + STAMP_TOLERANCE, side="right")
    lo = np.searchsorted(stamps, ends - window + STAMP_TOLERANCE, side="right")
    n = (c0[..., hi] - c0[..., lo]).astype(int)
    nn = np.maximum(n, 1)
    mean = (c1[..., hi] - c1[..., lo]) / nn
    var = (c2[..., hi] - c2[..., lo]) / nn - mean * mean
    return np.where(n >= 2, np.maximum(var, 0.0), 0.0), n


def _empty(H: int) -> Samples:
    f = np.float32
    return Samples(
        frame_index=np.zeros(0, np.int64),
        stamp=np.zeros(0),
        state=np.zeros((0, len(STATE_NAMES)), f),
        actions=np.zeros((0, H, 2), f),
        dp=np.zeros((0, H, 3), f),
        dr=np.zeros((0, H, 3), f),
        bump=np.zeros((0, H), f),
        positions=np.zeros((0, H, 3), f),
    )


def hold_after_termination(
    streams: EpisodeStreams,
    seconds: float,
    *,
    odom_period: float = 1 / 30,
    imu_period: float = 0.01,
    cmd_period: float = 0.1,
) -> EpisodeStreams:
    """The streams of an episode that ended in a termination (stuck, collision),
    continued for ``seconds`` with the car held where it stopped.

    A collection episode ends at its termination and a sample needs the H*dt
    seconds after its frame, so without this no training window would contain
    a collision, and none would start in a stalled car: a model would never
    see "commanded, but not moving". What follows a termination is known
    without simulating it: the pose stays (zero twist), the last command goes
    on being sent, and the IMU reads the last second's mean (gravity, no
    shaking). No camera frame is added: samples still start at real frames.
    """
    if seconds <= 0:
        return streams
    ots, its, cts = (
        np.asarray(x, dtype=np.float64) for x in (streams.odom_stamps, streams.imu_stamps, streams.cmd_stamps)
    )
    if len(ots) == 0 or len(its) == 0 or len(cts) == 0:
        return streams
    end = max(ots[-1], its[-1], cts[-1])

    def after(last: float, period: float) -> np.ndarray:
        return np.arange(last + period, end + seconds + 1e-9, period)

    to, ti, tc = after(ots[-1], odom_period), after(its[-1], imu_period), after(cts[-1], cmd_period)
    z = np.asarray(streams.imu_accel_z, dtype=np.float64)
    rest = float(z[its > its[-1] - 1.0].mean())

    def held(values, n):
        v = np.asarray(values, dtype=np.float64)
        return np.concatenate([v, np.repeat(v[-1:], n, axis=0)])

    def zeros(values, n):
        v = np.asarray(values, dtype=np.float64)
        return np.concatenate([v, np.zeros((n,) + v.shape[1:])])

    return dataclasses.replace(
        streams,
        odom_stamps=np.concatenate([ots, to]),
        odom_positions=held(streams.odom_positions, len(to)),
        odom_quats=held(streams.odom_quats, len(to)),
        odom_linear_velocity=None
        if streams.odom_linear_velocity is None
        else zeros(streams.odom_linear_velocity, len(to)),
        odom_angular_velocity=None
        if streams.odom_angular_velocity is None
        else zeros(streams.odom_angular_velocity, len(to)),
        imu_stamps=np.concatenate([its, ti]),
        imu_accel_z=np.concatenate([z, np.full(len(ti), rest)]),
        cmd_stamps=np.concatenate([cts, tc]),
        cmd_speed=held(streams.cmd_speed, len(tc)),
        cmd_steering=held(streams.cmd_steering, len(tc)),
    )


def make_samples(streams: EpisodeStreams, *, config: LabelConfig | None = None) -> Samples:
    """Label every usable camera frame of an episode (see the module docstring)."""
    cfg = config or LabelConfig()
    H, dt = cfg.horizon, cfg.dt
    cam = np.asarray(streams.camera_stamps, dtype=np.float64)
    frame_index = np.arange(0, len(cam), max(int(cfg.stride), 1))
    t = cam[frame_index]
    ots = np.asarray(streams.odom_stamps, dtype=np.float64)
    if len(ots) < 2 or len(t) == 0:  # nothing to interpolate: an empty (but well-shaped) result
        return _empty(H)
    opos = np.asarray(streams.odom_positions, dtype=np.float64)
    oq = np.asarray(streams.odom_quats, dtype=np.float64)

    # Poses at t + h*dt, h = 0..H.
    times = t[:, None] + dt * np.arange(H + 1)[None, :]
    P, R, ok = interpolate_poses(ots, opos, oq, times, max_gap=cfg.max_odom_gap)
    valid = ok.all(axis=1)

    # One-step changes in the previous body frame (frame independent, so odom is fine).
    Rprev_T = np.swapaxes(R[:, :-1], -1, -2)
    dp = np.einsum("nhij,nhj->nhi", Rprev_T, P[:, 1:] - P[:, :-1])
    dr = matrix_to_rotvec(Rprev_T @ R[:, 1:])
    # Positions relative to the start pose, in the start frame.
    rel = np.einsum("nij,nhj->nhi", np.swapaxes(R[:, 0], -1, -2), P[:, 1:] - P[:, :1])

    # State at t.
    if streams.odom_linear_velocity is not None and streams.odom_angular_velocity is not None:
        lin, ok_l = _interp_vectors(ots, np.asarray(streams.odom_linear_velocity, float), t, cfg.max_odom_gap)
        ang, ok_a = _interp_vectors(ots, np.asarray(streams.odom_angular_velocity, float), t, cfg.max_odom_gap)
        valid &= ok_l & ok_a
    else:
        w = cfg.velocity_window
        Pb, Rb, ok_b = interpolate_poses(ots, opos, oq, t - w, max_gap=cfg.max_odom_gap)
        valid &= ok_b
        R0T = np.swapaxes(R[:, 0], -1, -2)
        lin = np.einsum("nij,nj->ni", R0T, P[:, 0] - Pb) / w
        ang = matrix_to_rotvec(np.swapaxes(Rb, -1, -2) @ R[:, 0]) / w
    rp = matrix_to_rpy(R[:, 0])[:, :2]
    state = np.concatenate([lin, ang, rp], axis=1)

    # Commands over each step interval [t + i*dt, t + (i+1)*dt).
    cts = np.asarray(streams.cmd_stamps, dtype=np.float64)
    starts = t[:, None] + dt * np.arange(H)[None, :]
    ends = starts + dt
    if len(cts) == 0:
        valid &= False
        actions = np.zeros(starts.shape + (2,))
    else:
        valid &= (starts[:, 0] >= cts[0]) & (ends[:, -1] <= cts[-1] + cfg.max_cmd_age)
        # A gap in the command stream (agent stopped publishing) also invalidates.
        gaps = np.diff(cts)
        if len(gaps):
            big = np.flatnonzero(gaps > cfg.max_cmd_age)
            for g in big:
                valid &= ~((ends[:, -1] > cts[g] + cfg.max_cmd_age) & (starts[:, 0] < cts[g + 1]))
        acts = []
        for vals in (streams.cmd_speed, streams.cmd_steering):
            vals = np.asarray(vals, dtype=np.float64)
            if cfg.action_mode == "mean":
                a = (_zoh_integral(cts, vals, ends) - _zoh_integral(cts, vals, starts)) / dt
            elif cfg.action_mode == "start":
                a = _zoh_value(cts, vals, starts)
            else:
                raise ValueError(f"action_mode must be 'mean' or 'start', not {cfg.action_mode!r}")
            acts.append(a)
        actions = np.stack(acts, axis=-1)

    # Bumpiness over the window before t + h*dt, h = 1..H.
    its = np.asarray(streams.imu_stamps, dtype=np.float64)
    if len(its) == 0:
        valid &= False
        bump = np.zeros((len(t), H))
    else:
        bend = t[:, None] + dt * np.arange(1, H + 1)[None, :]
        bump, count = window_variance(
            its, np.asarray(streams.imu_accel_z, np.float64), bend.reshape(-1), cfg.bump_window
        )
        bump = bump.reshape(bend.shape)
        count = count.reshape(bend.shape)
        # A window counts as covered to within one IMU period at either end of the log.
        period = float(np.median(np.diff(its))) if len(its) > 1 else 0.0
        covered = (bend - cfg.bump_window >= its[0] - period - 1e-9) & (bend <= its[-1] + period + 1e-9)
        valid &= (covered & (count >= cfg.min_imu_samples)).all(axis=1)

    keep = np.flatnonzero(valid)
    f32 = np.float32
    return Samples(
        frame_index=frame_index[keep].astype(np.int64),
        stamp=t[keep],
        state=state[keep].astype(f32),
        actions=actions[keep].astype(f32),
        dp=dp[keep].astype(f32),
        dr=dr[keep].astype(f32),
        bump=bump[keep].astype(f32),
        positions=rel[keep].astype(f32),
    )
