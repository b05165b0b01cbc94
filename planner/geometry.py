"""Frames, poses and the pinhole camera.

Frames follow ROS REP 103/105: ``odom`` (world), ``base_link`` (x forward,
y left, z up) and the camera optical frame (z forward, x right, y down).
Everything is SI; angles are radians; quaternions are (x, y, z, w) as in ROS.
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = [
    "CameraModel",
    "quat_to_matrix",
    "matrix_to_quat",
    "yaw_of_quat",
]


@dataclasses.dataclass(frozen=True, kw_only=True)
class CameraModel:
    """A pinhole camera rigidly mounted on the robot.

    ``T_base_camera`` is the 4x4 pose of the camera *optical* frame in
    ``base_link``: a point ``p_cam`` in the optical frame is
    ``T_base_camera @ [p_cam, 1]`` in base_link.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    T_base_camera: np.ndarray
    frame_id: str = "camera_color_optical_frame"

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def T_camera_base(self) -> np.ndarray:
        return np.linalg.inv(self.T_base_camera)

    def project_base(self, points_base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project (N, 3) base_link points to (N, 2) pixels (u right, v down).

        Returns the pixels and a mask of points in front of the camera.
        """
        pts = np.asarray(points_base, dtype=np.float64).reshape(-1, 3)
        T = self.T_camera_base
        p_cam = pts @ T[:3, :3].T + T[:3, 3]
        z = p_cam[:, 2]
        in_front = z > 1e-6
        zs = np.where(in_front, z, 1.0)
        u = self.fx * p_cam[:, 0] / zs + self.cx
        v = self.fy * p_cam[:, 1] / zs + self.cy
        return np.stack([u, v], axis=1), in_front

    def unproject(self, u: float, v: float, depth: float) -> np.ndarray:
        """The base_link point seen at pixel (u, v) at optical-axis depth ``depth``."""
        p_cam = np.array([(u - self.cx) / self.fx * depth, (v - self.cy) / self.fy * depth, depth, 1.0])
        return (self.T_base_camera @ p_cam)[:3]


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(x, y, z, w) unit quaternion to a 3x3 rotation matrix."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """3x3 rotation matrix to an (x, y, z, w) quaternion with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        w, x, y, z = 0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        w, x, y, z = (R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        w, x, y, z = (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s
    else:
        s = np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        w, x, y, z = (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s
    q = np.array([x, y, z, w])
    return q if w >= 0 else -q


def yaw_of_quat(q: np.ndarray) -> float:
    x, y, z, w = q
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


# ---------------------------------------------------------------------------
# Additions for learning (labels, integration, projection). Everything below is
# vectorised over leading dimensions; numpy versions for labelling, torch
# versions (suffix ``_torch``) for the models. Rotations are 3x3 matrices or
# rotation vectors (axis * angle, the so(3) log), which is the representation
# of the orientation labels dR: it has no Euler-order convention to get wrong
# and for small steps its components are roll, pitch and yaw changes.
# ---------------------------------------------------------------------------

__all__ += [
    "quats_to_matrices",
    "matrices_to_quats",
    "quat_slerp",
    "rotvec_to_matrix",
    "matrix_to_rotvec",
    "matrix_to_rpy",
    "rpy_to_matrix",
    "integrate_deltas",
    "mount_transform",
    "scale_camera",
    "camera_to_dict",
    "camera_from_dict",
    "pixels_to_feature_cells",
    "so3_exp_torch",
    "matrix_to_rpy_torch",
    "integrate_step_torch",
    "integrate_deltas_torch",
    "project_base_torch",
    "clamp_pixels_torch",
]


def quats_to_matrices(q: np.ndarray) -> np.ndarray:
    """(..., 4) xyzw quaternions to (..., 3, 3) rotation matrices (normalised first)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def matrices_to_quats(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices to (..., 4) xyzw quaternions with w >= 0.

    Vectorised Shepperd: take the largest of (w, x, y, z) from the diagonal so
    that the division is always well conditioned (also near 180 degrees).
    """
    R = np.asarray(R, dtype=np.float64)
    m = R.reshape(-1, 3, 3)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    # 4*q_i^2 candidates for w, x, y, z
    cand = np.stack([1 + tr, 1 + 2 * m[:, 0, 0] - tr, 1 + 2 * m[:, 1, 1] - tr, 1 + 2 * m[:, 2, 2] - tr], axis=1)
    best = np.argmax(cand, axis=1)
    s = 2.0 * np.sqrt(np.maximum(cand[np.arange(len(m)), best], 1e-300))  # s = 4 |q_best|
    q = np.empty((len(m), 4))  # x, y, z, w
    d21, d02, d10 = m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]
    s01, s02, s12 = m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1]
    for k, (x, y, z, w) in enumerate(
        [
            (d21 / s, d02 / s, d10 / s, s / 4),
            (s / 4, s01 / s, s02 / s, d21 / s),
            (s01 / s, s / 4, s12 / s, d02 / s),
            (s02 / s, s12 / s, s / 4, d10 / s),
        ]
    ):
        sel = best == k
        q[sel] = np.stack([x, y, z, w], axis=1)[sel]
    q *= np.where(q[:, 3:4] < 0, -1.0, 1.0)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q.reshape(R.shape[:-2] + (4,))


def quat_slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Spherical interpolation between (..., 4) xyzw quaternions, fraction ``s`` (...)."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    s = np.asarray(s, dtype=np.float64)[..., None]
    q0 = q0 / np.linalg.norm(q0, axis=-1, keepdims=True)
    q1 = q1 / np.linalg.norm(q1, axis=-1, keepdims=True)
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)  # shortest arc
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_t = np.sin(theta)
    near = sin_t < 1e-9
    safe = np.where(near, 1.0, sin_t)
    w0 = np.where(near, 1 - s, np.sin((1 - s) * theta) / safe)
    w1 = np.where(near, s, np.sin(s * theta) / safe)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def rotvec_to_matrix(rv: np.ndarray) -> np.ndarray:
    """(..., 3) rotation vectors (axis * angle) to (..., 3, 3) matrices (Rodrigues)."""
    rv = np.asarray(rv, dtype=np.float64)
    theta = np.linalg.norm(rv, axis=-1)[..., None, None]
    Kx = _skew(rv)
    small = theta < 1e-6
    t = np.where(small, 1.0, theta)
    # Taylor expansions keep the small-angle case exact to float precision.
    a = np.where(small, 1 - theta**2 / 6, np.sin(t) / t)
    b = np.where(small, 0.5 - theta**2 / 24, (1 - np.cos(t)) / t**2)
    return np.eye(3) + a * Kx + b * (Kx @ Kx)


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices to (..., 3) rotation vectors, angle in [0, pi]."""
    q = matrices_to_quats(R)  # w >= 0, so the angle 2*atan2(|v|, w) is in [0, pi]
    v = q[..., :3]
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2 * np.arctan2(n, q[..., 3:4])
    small = n < 1e-12
    scale = np.where(small, 2.0 / np.maximum(q[..., 3:4], 1e-12), angle / np.where(small, 1.0, n))
    return v * scale


def matrix_to_rpy(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) to (..., 3) roll, pitch, yaw with R = Rz(yaw) Ry(pitch) Rx(roll) (ROS)."""
    R = np.asarray(R, dtype=np.float64)
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    pitch = np.arcsin(np.clip(-R[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)


def rpy_to_matrix(rpy: np.ndarray) -> np.ndarray:
    """(..., 3) roll, pitch, yaw to (..., 3, 3) = Rz(yaw) Ry(pitch) Rx(roll)."""
    rpy = np.asarray(rpy, dtype=np.float64)
    r, p, y = rpy[..., 0], rpy[..., 1], rpy[..., 2]
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    R = np.empty(rpy.shape[:-1] + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


def _skew(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    z = np.zeros(v.shape[:-1])
    return np.stack(
        [
            np.stack([z, -v[..., 2], v[..., 1]], axis=-1),
            np.stack([v[..., 2], z, -v[..., 0]], axis=-1),
            np.stack([-v[..., 1], v[..., 0], z], axis=-1),
        ],
        axis=-2,
    )


def integrate_deltas(dp: np.ndarray, dr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Chain one-step changes into poses in the start frame (numpy twin of the torch one).

    Convention (used by the labels and by every model): R_h is the rotation of
    body frame h in the start frame (it maps body-h vectors to start-frame
    vectors), dP_h is the step expressed in body frame h-1 and dR_h is the
    rotation vector of R_{h-1}^T R_h. Hence

        P_h = P_{h-1} + R_{h-1} @ dP_h,     R_h = R_{h-1} @ exp(dR_h),

    with P_0 = 0, R_0 = I. The paper writes R^T in the position update because
    its R maps world to body; with our R (body to world) the same step is R @ dP.

    dp, dr: (..., H, 3). Returns P (..., H, 3) and R (..., H, 3, 3) for h = 1..H.
    """
    dp = np.asarray(dp, dtype=np.float64)
    dR = rotvec_to_matrix(dr)
    P = np.zeros(dp.shape[:-2] + (3,))
    R = np.broadcast_to(np.eye(3), dp.shape[:-2] + (3, 3)).copy()
    Ps, Rs = [], []
    for h in range(dp.shape[-2]):
        P = P + np.einsum("...ij,...j->...i", R, dp[..., h, :])
        R = R @ dR[..., h, :, :]
        Ps.append(P)
        Rs.append(R)
    return np.stack(Ps, axis=-2), np.stack(Rs, axis=-3)


def mount_transform(*, xyz: tuple[float, float, float], rpy: tuple[float, float, float]) -> np.ndarray:
    """T_base_camera for an optical frame mounted at ``xyz`` in base_link.

    ``rpy`` is the mount's orientation as a ROS body frame (x forward): all zeros
    looks straight ahead, a positive pitch tilts the camera down. The optical
    frame (z forward, x right, y down) is then that body frame rotated by the
    fixed REP 103 body-to-optical rotation.
    """
    body_to_optical = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    T = np.eye(4)
    T[:3, :3] = rpy_to_matrix(np.asarray(rpy, dtype=np.float64)) @ body_to_optical
    T[:3, 3] = xyz
    return T


def scale_camera(camera: CameraModel, *, width: int, height: int) -> CameraModel:
    """The same camera seen through an image resized to ``width`` x ``height``.

    Pixel centres sit at integer coordinates (ROS), so u' = (u + 0.5) * s - 0.5.
    """
    sx, sy = width / camera.width, height / camera.height
    return CameraModel(
        width=int(width),
        height=int(height),
        fx=camera.fx * sx,
        fy=camera.fy * sy,
        cx=(camera.cx + 0.5) * sx - 0.5,
        cy=(camera.cy + 0.5) * sy - 0.5,
        T_base_camera=np.array(camera.T_base_camera, dtype=np.float64),
        frame_id=camera.frame_id,
    )


def camera_to_dict(camera: CameraModel) -> dict:
    """Plain python types only, so that it fits JSON and weights_only torch files."""
    return {
        "width": int(camera.width),
        "height": int(camera.height),
        "fx": float(camera.fx),
        "fy": float(camera.fy),
        "cx": float(camera.cx),
        "cy": float(camera.cy),
        "T_base_camera": np.asarray(camera.T_base_camera, dtype=np.float64).tolist(),
        "frame_id": str(camera.frame_id),
    }


def camera_from_dict(d: dict) -> CameraModel:
    return CameraModel(
        width=int(d["width"]),
        height=int(d["height"]),
        fx=float(d["fx"]),
        fy=float(d["fy"]),
        cx=float(d["cx"]),
        cy=float(d["cy"]),
        T_base_camera=np.asarray(d["T_base_camera"], dtype=np.float64),
        frame_id=str(d.get("frame_id", "camera_color_optical_frame")),
    )


def pixels_to_feature_cells(uv, *, image_size: tuple[int, int], feature_size: tuple[int, int]):
    """Pixel coordinates (u, v) (centres at integers) to feature-map cell coordinates.

    ``image_size`` and ``feature_size`` are (width, height). Cell (i, j) centres
    are at integers too; the mapping is the align_corners=False one that
    F.interpolate and grid_sample use: c = (u + 0.5) * Wf / W - 0.5. Works on
    numpy arrays and torch tensors (..., 2).
    """
    sx = feature_size[0] / image_size[0]
    sy = feature_size[1] / image_size[1]
    u = (uv[..., 0] + 0.5) * sx - 0.5
    v = (uv[..., 1] + 0.5) * sy - 0.5
    if isinstance(uv, np.ndarray):
        return np.stack([u, v], axis=-1)
    import torch

    return torch.stack([u, v], dim=-1)


# --- torch ------------------------------------------------------------------
# Imported lazily so that numpy-only users (the agent, the labeller) do not pay
# for importing torch.


def so3_exp_torch(rv):
    """(..., 3) rotation vectors to (..., 3, 3) matrices, differentiable at 0."""
    import torch

    theta2 = (rv * rv).sum(-1, keepdim=True).unsqueeze(-1)  # (..., 1, 1)
    theta = torch.sqrt(theta2.clamp_min(1e-12))
    small = theta2 < 1e-8
    # sin(t)/t and (1-cos t)/t^2 with series near 0 (no NaN gradients).
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2.clamp_min(1e-12))
    x, y, z = rv[..., 0], rv[..., 1], rv[..., 2]
    o = torch.zeros_like(x)
    K = torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(rv.shape[:-1] + (3, 3))
    eye = torch.eye(3, dtype=rv.dtype, device=rv.device).expand_as(K)
    return eye + a * K + b * (K @ K)


def matrix_to_rpy_torch(R):
    """(..., 3, 3) to (..., 3) roll, pitch, yaw (R = Rz Ry Rx), for costs such as J_ori."""
    import torch

    roll = torch.atan2(R[..., 2, 1], R[..., 2, 2])
    pitch = torch.asin((-R[..., 2, 0]).clamp(-1.0, 1.0))
    yaw = torch.atan2(R[..., 1, 0], R[..., 0, 0])
    return torch.stack([roll, pitch, yaw], dim=-1)


def integrate_step_torch(P, R, dP, dR):
    """One step of Algorithm 1's integration: P_h = P_{h-1} + R_{h-1} dP_h, R_h = R_{h-1} exp(dR_h).

    P (N, 3), R (N, 3, 3) are pose h-1 in the start frame (R: body h-1 -> start);
    dP (N, 3) is in body h-1; dR (N, 3) a rotation vector. See integrate_deltas.
    """
    P_next = P + (R @ dP.unsqueeze(-1)).squeeze(-1)
    R_next = R @ so3_exp_torch(dR)
    return P_next, R_next


def integrate_deltas_torch(dp, dr):
    """(..., H, 3) one-step changes to poses P (..., H, 3), R (..., H, 3, 3), h = 1..H."""
    import torch

    lead = dp.shape[:-2]
    P = dp.new_zeros(lead + (3,))
    R = torch.eye(3, dtype=dp.dtype, device=dp.device).expand(lead + (3, 3))
    Ps, Rs = [], []
    for h in range(dp.shape[-2]):
        P, R = integrate_step_torch(P, R, dp[..., h, :], dr[..., h, :])
        Ps.append(P)
        Rs.append(R)
    return torch.stack(Ps, dim=-2), torch.stack(Rs, dim=-3)


def project_base_torch(points, K, T_camera_base, *, z_min: float | None = None):
    """Project (..., 3) base_link points to (..., 2) pixels, like CameraModel.project_base.

    K (3, 3) and T_camera_base (4, 4) are tensors. Returns (uv, in_front). With
    ``z_min`` the optical-axis depth is clamped to at least z_min before the
    division, so that points beside or behind the camera (the robot's own
    origin) land far towards the image border instead of flipping; callers then
    clamp to the image, which puts the robot's own origin at the bottom centre.
    """
    p_cam = points @ T_camera_base[:3, :3].transpose(0, 1) + T_camera_base[:3, 3]
    z = p_cam[..., 2]
    in_front = z > 1e-6
    if z_min is not None:
        zs = z.clamp_min(z_min)
    else:
        zs = z.masked_fill(~in_front, 1.0)
    u = K[0, 0] * p_cam[..., 0] / zs + K[0, 2]
    v = K[1, 1] * p_cam[..., 1] / zs + K[1, 2]
    import torch

    return torch.stack([u, v], dim=-1), in_front


def clamp_pixels_torch(uv, *, width: float, height: float, margin_u: float = 0.0, margin_v: float = 0.0):
    """Clamp (..., 2) pixels into [margin, size - 1 - margin] per axis."""
    import torch

    u = uv[..., 0].clamp(margin_u, width - 1 - margin_u)
    v = uv[..., 1].clamp(margin_v, height - 1 - margin_v)
    return torch.stack([u, v], dim=-1)
