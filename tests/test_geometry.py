"""Rotations, integration (Algorithm 1's convention) and projection to pixels/cells."""

from __future__ import annotations

import numpy as np
import torch
from planner_synthetic import make_camera

from cropnav.planner.geometry import (
    camera_from_dict,
    camera_to_dict,
    integrate_deltas,
    integrate_deltas_torch,
    integrate_step_torch,
    matrices_to_quats,
    matrix_to_rotvec,
    matrix_to_rpy,
    matrix_to_rpy_torch,
    pixels_to_feature_cells,
    project_base_torch,
    quat_slerp,
    quat_to_matrix,
    quats_to_matrices,
    rotvec_to_matrix,
    rpy_to_matrix,
    scale_camera,
    so3_exp_torch,
)

RNG = np.random.default_rng(0)


def random_quats(n):
    q = RNG.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_batched_quaternions_match_the_single_ones_and_round_trip():
    q = random_quats(50)
    R = quats_to_matrices(q)
    for i in range(5):
        np.testing.assert_allclose(R[i], quat_to_matrix(q[i]), atol=1e-12)
    back = matrices_to_quats(R)
    np.testing.assert_allclose(np.abs(np.sum(back * q, axis=1)), 1.0, atol=1e-9)  # q and -q are one rotation
    # 180 degree turns about each axis (the ill-conditioned branch of a naive conversion).
    for axis in np.eye(3):
        Rpi = rotvec_to_matrix(np.pi * axis)
        np.testing.assert_allclose(quats_to_matrices(matrices_to_quats(Rpi)), Rpi, atol=1e-12)


def test_rotvec_round_trip_including_tiny_and_near_pi():
    axes = RNG.normal(size=(40, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate(
        [RNG.uniform(0, np.pi - 1e-3, 30), [0.0, 1e-9, 1e-5, np.pi - 1e-6, 2e-7, 0.3, 1, 2, 3, 3.1]]
    )
    rv = axes * angles[:, None]
    R = rotvec_to_matrix(rv)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(rotvec_to_matrix(matrix_to_rotvec(R)), R, atol=1e-9)
    np.testing.assert_allclose(matrix_to_rotvec(R)[:-3], rv[:-3], atol=1e-7)


def test_rpy_round_trip_and_torch_twin():
    rpy = np.stack([RNG.uniform(-1, 1, 20), RNG.uniform(-1.4, 1.4, 20), RNG.uniform(-3, 3, 20)], axis=1)
    R = rpy_to_matrix(rpy)
    np.testing.assert_allclose(matrix_to_rpy(R), rpy, atol=1e-12)
    np.testing.assert_allclose(matrix_to_rpy_torch(torch.tensor(R)).numpy(), rpy, atol=1e-10)
    # Yaw alone is a rotation about z, positive to the left.
    np.testing.assert_allclose(rpy_to_matrix(np.array([0, 0, np.pi / 2])) @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_slerp_halfway():
    q0 = matrices_to_quats(rotvec_to_matrix(np.array([0, 0, 0.2])))
    q1 = matrices_to_quats(rotvec_to_matrix(np.array([0, 0, 1.0])))
    np.testing.assert_allclose(matrix_to_rotvec(quats_to_matrices(quat_slerp(q0, q1, 0.5))), [0, 0, 0.6], atol=1e-12)


def test_so3_exp_torch_matches_numpy_and_has_finite_gradient_at_zero():
    rv = np.concatenate([RNG.normal(size=(20, 3)), np.zeros((1, 3)), 1e-7 * np.ones((1, 3))])
    np.testing.assert_allclose(so3_exp_torch(torch.tensor(rv)).numpy(), rotvec_to_matrix(rv), atol=1e-12)
    x = torch.zeros(4, 3, requires_grad=True)
    so3_exp_torch(x).sum().backward()
    assert torch.isfinite(x.grad).all()


def test_integration_of_straight_and_circle_steps():
    H, dt = 10, 0.3
    P, R = integrate_deltas(np.tile([1.5 * dt, 0, 0], (H, 1)), np.zeros((H, 3)))
    np.testing.assert_allclose(P, np.stack([1.5 * dt * np.arange(1, H + 1), np.zeros(H), np.zeros(H)], 1), atol=1e-12)
    np.testing.assert_allclose(R, np.broadcast_to(np.eye(3), (H, 3, 3)))
    r, w = 2.0, 0.5
    a = w * dt
    P, R = integrate_deltas(np.tile([r * np.sin(a), r * (1 - np.cos(a)), 0], (H, 1)), np.tile([0, 0, a], (H, 1)))
    th = a * np.arange(1, H + 1)
    np.testing.assert_allclose(P, np.stack([r * np.sin(th), r * (1 - np.cos(th)), 0 * th], 1), atol=1e-12)
    np.testing.assert_allclose(matrix_to_rpy(R)[:, 2], (th + np.pi) % (2 * np.pi) - np.pi, atol=1e-12)


def test_torch_integration_matches_numpy_batched():
    dp = RNG.normal(scale=0.3, size=(6, 10, 3))
    dr = RNG.normal(scale=0.2, size=(6, 10, 3))
    P, R = integrate_deltas(dp, dr)
    Pt, Rt = integrate_deltas_torch(torch.tensor(dp), torch.tensor(dr))
    np.testing.assert_allclose(Pt.numpy(), P, atol=1e-12)
    np.testing.assert_allclose(Rt.numpy(), R, atol=1e-12)
    # One step from a rotated pose moves along that pose's x axis (R @ dP, not R^T @ dP).
    R0 = torch.tensor(rotvec_to_matrix(np.array([0, 0, np.pi / 2])))[None]
    P1, _ = integrate_step_torch(
        torch.zeros(1, 3, dtype=torch.float64),
        R0,
        torch.tensor([[1.0, 0, 0]], dtype=torch.float64),
        torch.zeros(1, 3, dtype=torch.float64),
    )
    np.testing.assert_allclose(P1.numpy(), [[0, 1, 0]], atol=1e-12)


def test_torch_projection_matches_camera_model():
    cam = make_camera()
    pts = np.stack([RNG.uniform(0.5, 10, 200), RNG.uniform(-4, 4, 200), RNG.uniform(-0.5, 1.0, 200)], 1)
    uv, front = cam.project_base(pts)
    uvt, frontt = project_base_torch(torch.tensor(pts), torch.tensor(cam.K), torch.tensor(cam.T_camera_base))
    np.testing.assert_array_equal(frontt.numpy(), front)
    np.testing.assert_allclose(uvt.numpy()[front], uv[front], atol=1e-9)


def test_robot_origin_projects_below_the_image_centre_line():
    cam = make_camera()
    uv, front = project_base_torch(
        torch.zeros(1, 3, dtype=torch.float64), torch.tensor(cam.K), torch.tensor(cam.T_camera_base), z_min=0.1
    )
    assert not front[0]
    assert uv[0, 1] > cam.height  # far below the bottom edge: clamping puts it at the bottom centre
    assert abs(uv[0, 0] - cam.cx) < 1e-6


def test_mount_transform_and_ground_points():
    cam = make_camera()
    # The optical axis (ahead and down by the mount pitch) lands on the principal point.
    axis = cam.T_base_camera[:3, :3] @ [0, 0, 1]
    uv, _ = cam.project_base((cam.T_base_camera[:3, 3] + 5 * axis)[None])
    np.testing.assert_allclose(uv[0], [cam.cx, cam.cy], atol=1e-9)
    # Ground points further ahead appear higher in the image (smaller v), left ones to the left.
    uv, _ = cam.project_base(np.array([[1.0, 0, 0], [2.0, 0, 0], [4.0, 0, 0], [2.0, 0.5, 0]]))
    assert uv[0, 1] > uv[1, 1] > uv[2, 1]
    assert uv[3, 0] < uv[1, 0]


def test_scaled_camera_projects_like_scaled_pixels():
    cam = make_camera()
    small = scale_camera(cam, width=112, height=64)
    pts = np.stack([RNG.uniform(1, 8, 50), RNG.uniform(-2, 2, 50), np.zeros(50)], 1)
    uv, _ = cam.project_base(pts)
    uv_s, _ = small.project_base(pts)
    np.testing.assert_allclose(uv_s[:, 0], (uv[:, 0] + 0.5) * 112 / 336 - 0.5, atol=1e-9)
    np.testing.assert_allclose(uv_s[:, 1], (uv[:, 1] + 0.5) * 64 / 188 - 0.5, atol=1e-9)


def test_pixels_to_feature_cells():
    f = lambda uv: pixels_to_feature_cells(np.asarray(uv, float), image_size=(112, 64), feature_size=(7, 4))  # noqa: E731
    np.testing.assert_allclose(f([[7.5, 7.5]]), [[0, 0]])  # centre of the first 16x16 block = cell 0
    np.testing.assert_allclose(f([[55.5, 31.5]]), [[3, 1.5]])  # image centre = map centre
    np.testing.assert_allclose(f([[-0.5, 63.5]]), [[-0.5, 3.5]])  # outer pixel edges = outer cell edges
    t = pixels_to_feature_cells(torch.tensor([[7.5, 7.5]]), image_size=(112, 64), feature_size=(7, 4))
    assert isinstance(t, torch.Tensor) and torch.allclose(t, torch.zeros(1, 2))


def test_camera_dict_round_trip():
    cam = make_camera()
    back = camera_from_dict(camera_to_dict(cam))
    assert (back.width, back.height, back.fx, back.cy) == (cam.width, cam.height, cam.fx, cam.cy)
    np.testing.assert_array_equal(back.T_base_camera, cam.T_base_camera)
