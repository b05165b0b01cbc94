"""Auto-labelling on trajectories whose labels are known in closed form."""

from __future__ import annotations

import numpy as np
import pytest
from planner_synthetic import G, poses_streams

from cropnav.planner.geometry import integrate_deltas, matrices_to_quats, rpy_to_matrix
from cropnav.planner.labels import STATE_NAMES, EpisodeStreams, LabelConfig, make_samples, make_state

DT = 0.3
H = 10


def straight(v=1.5, yaw0=0.7, p0=(3.0, -2.0, 0.5), duration=8.0):
    c, s = np.cos(yaw0), np.sin(yaw0)
    return poses_streams(
        duration=duration,
        position_fn=lambda t: np.asarray(p0) + np.stack([v * t * c, v * t * s, 0 * t], axis=1),
        yaw_fn=lambda t: np.full_like(t, yaw0),
    )


def circle(r=2.0, omega=0.5, duration=8.0):
    return poses_streams(
        duration=duration,
        position_fn=lambda t: np.stack([r * np.sin(omega * t), r * (1 - np.cos(omega * t)), 0 * t], axis=1),
        yaw_fn=lambda t: omega * t,
    )


def test_straight_line_labels():
    v = 1.5
    s = make_samples(straight(v=v))
    assert len(s) > 0
    np.testing.assert_allclose(s.dp, np.broadcast_to([v * DT, 0, 0], s.dp.shape), atol=1e-5)
    np.testing.assert_allclose(s.dr, 0.0, atol=1e-6)
    np.testing.assert_allclose(
        s.positions[:, :, 0], np.broadcast_to(v * DT * np.arange(1, H + 1), (len(s), H)), atol=1e-4
    )
    # State: body-frame forward velocity, no rotation, flat.
    np.testing.assert_allclose(s.state[:, STATE_NAMES.index("vx")], v, atol=1e-4)
    np.testing.assert_allclose(s.state[:, [1, 2, 3, 4, 5, 6, 7]], 0.0, atol=1e-4)


def test_circle_labels_are_constant_steps():
    r, w = 2.0, 0.5
    s = make_samples(circle(r=r, omega=w))
    a = w * DT
    np.testing.assert_allclose(s.dp, np.broadcast_to([r * np.sin(a), r * (1 - np.cos(a)), 0], s.dp.shape), atol=1e-5)
    np.testing.assert_allclose(s.dr, np.broadcast_to([0, 0, a], s.dr.shape), atol=1e-6)
    # Yaw rate exactly omega; the backward difference gives the chord speed.
    np.testing.assert_allclose(s.state[:, STATE_NAMES.index("wz")], w, atol=1e-5)
    np.testing.assert_allclose(s.state[:, 0], r * np.sin(w * 0.1) / 0.1, atol=1e-4)


def test_labels_integrate_back_to_the_trajectory():
    s = make_samples(circle())
    P, _ = integrate_deltas(s.dp, s.dr)
    np.testing.assert_allclose(P, s.positions, atol=1e-5)
    r, w = 2.0, 0.5
    th = w * DT * np.arange(1, H + 1)
    np.testing.assert_allclose(P[0], np.stack([r * np.sin(th), r * (1 - np.cos(th)), 0 * th], axis=1), atol=1e-5)


def test_vibration_variance_is_half_amplitude_squared():
    A, f = 0.8, 5.0  # 1 s windows hold whole periods, so the sample variance is exactly A^2/2
    st = poses_streams(
        duration=8.0,
        position_fn=lambda t: np.stack([t, 0 * t, 0 * t], axis=1),
        yaw_fn=np.zeros_like,
        accel_z_fn=lambda t: G + A * np.sin(2 * np.pi * f * t),
    )
    s = make_samples(st)
    np.testing.assert_allclose(s.bump, A**2 / 2, rtol=1e-6)
    flat = make_samples(straight())
    np.testing.assert_allclose(flat.bump, 0.0, atol=1e-9)


def test_bumpiness_window_is_the_second_before_each_step():
    # A knock in one IMU sample (t = 5.005 s) shows up only in the steps whose 1 s window holds it.
    tk = 5.005
    st = poses_streams(
        duration=10.0,
        position_fn=lambda t: np.stack([t, 0 * t, 0 * t], 1),
        yaw_fn=np.zeros_like,
        accel_z_fn=lambda t: G + 5.0 * (np.abs(t - tk) < 0.004),
    )
    s = make_samples(st)
    ends = s.stamp[:, None] + DT * np.arange(1, H + 1)
    hit = (ends >= tk) & (ends - 1.0 < tk)
    assert hit.any() and (~hit).any()
    assert np.all(s.bump[hit] > 0.1) and np.all(s.bump[~hit] < 1e-9)


def test_actions_are_step_commands_mean_or_start():
    # Speed = 0.1 * tick index at 10 Hz: a 0.3 s step averages three ticks.
    st = poses_streams(
        duration=8.0,
        position_fn=lambda t: np.stack([t, 0 * t, 0 * t], 1),
        yaw_fn=np.zeros_like,
        cmd_fn=lambda t: (np.round(t * 10) * 0.1, np.full_like(t, -0.2)),
    )
    k0 = np.round(make_samples(st).stamp * 10)[:, None] + 3 * np.arange(H)[None]
    mean = make_samples(st, config=LabelConfig(action_mode="mean"))
    start = make_samples(st, config=LabelConfig(action_mode="start"))
    np.testing.assert_allclose(mean.actions[..., 0], 0.1 * (k0 + 1), atol=1e-5)
    np.testing.assert_allclose(start.actions[..., 0], 0.1 * k0, atol=1e-5)
    np.testing.assert_allclose(mean.actions[..., 1], -0.2, atol=1e-6)
    with pytest.raises(ValueError):
        make_samples(st, config=LabelConfig(action_mode="bogus"))


def test_only_frames_with_history_and_future_become_samples():
    s = make_samples(straight(duration=8.0))
    # IMU history for h = 1 needs t + 0.3 - 1 >= start; the future needs t + 3 <= end.
    assert s.stamp.min() >= 0.7 - 1e-9
    assert s.stamp.max() <= 8.0 - H * DT + 1e-9
    assert len(s) == len(np.arange(7, 51))
    np.testing.assert_allclose(s.stamp, s.frame_index / 10.0)
    assert make_samples(straight(duration=2.0)).frame_index.size == 0
    st = straight()
    short = EpisodeStreams(
        **{
            **st.__dict__,
            "odom_stamps": st.odom_stamps[:1],
            "odom_positions": st.odom_positions[:1],
            "odom_quats": st.odom_quats[:1],
        }
    )
    empty = make_samples(short)
    assert len(empty) == 0 and empty.dp.shape == (0, H, 3)


def test_odometry_gap_invalidates_samples_across_it():
    st = straight()
    keep = (st.odom_stamps < 4.0) | (st.odom_stamps > 4.6)
    gapped = EpisodeStreams(
        **{
            **st.__dict__,
            "odom_stamps": st.odom_stamps[keep],
            "odom_positions": st.odom_positions[keep],
            "odom_quats": st.odom_quats[keep],
        }
    )
    s = make_samples(gapped)
    spans = (s.stamp[:, None] <= 4.6) & (s.stamp[:, None] + H * DT >= 4.0)
    assert not spans.any()
    assert len(s) > 0


def test_twist_when_present_is_the_state():
    st = straight()
    n = len(st.odom_stamps)
    lin = np.tile([1.2, 0.1, 0.0], (n, 1))
    ang = np.tile([0.0, 0.0, 0.3], (n, 1))
    s = make_samples(EpisodeStreams(**{**st.__dict__, "odom_linear_velocity": lin, "odom_angular_velocity": ang}))
    np.testing.assert_allclose(s.state[:, :6], np.broadcast_to([1.2, 0.1, 0, 0, 0, 0.3], (len(s), 6)), atol=1e-6)


def test_make_state_roll_pitch():
    q = matrices_to_quats(rpy_to_matrix(np.array([0.1, -0.2, 1.0])))
    st = make_state(linear_velocity=np.array([1.0, 0, 0]), angular_velocity=np.zeros(3), quat=q)
    assert st.shape == (len(STATE_NAMES),)
    np.testing.assert_allclose(st[6:], [0.1, -0.2], atol=1e-6)


def test_tilted_pose_labels_are_body_frame():
    # Driving straight up a 10 degree slope: dP is still pure body-x, the state shows the pitch.
    pitch = np.radians(10)
    st = poses_streams(
        duration=8.0,
        position_fn=lambda t: np.stack([t * np.cos(pitch), 0 * t, t * np.sin(pitch)], 1),
        yaw_fn=np.zeros_like,
    )
    q = matrices_to_quats(rpy_to_matrix(np.array([0.0, -pitch, 0.0])))  # nose up = negative pitch (REP 103)
    st = EpisodeStreams(**{**st.__dict__, "odom_quats": np.tile(q, (len(st.odom_stamps), 1))})
    s = make_samples(st)
    np.testing.assert_allclose(s.dp, np.broadcast_to([DT, 0, 0], s.dp.shape), atol=1e-5)
    np.testing.assert_allclose(s.state[:, 7], -pitch, atol=1e-6)


def test_an_episode_held_after_its_termination_yields_windows_that_run_into_it():
    from cropnav.planner.labels import hold_after_termination

    # 1 m/s straight on for 8 s, then the episode ends (stuck against something, say)
    s = poses_streams(
        duration=8.0,
        position_fn=lambda t: np.stack([t, 0 * t, 0 * t], axis=1),
        yaw_fn=lambda t: 0 * t,
        accel_z_fn=lambda t: G + 0.3 * np.sin(40 * t),
    )
    cfg = LabelConfig()
    plain = make_samples(s, config=cfg)
    assert plain.stamp.max() <= 8.0 - cfg.horizon * cfg.dt + 1e-6  # no window reaches the end
    held = make_samples(hold_after_termination(s, 3.0), config=cfg)
    assert held.stamp.max() >= 8.0 - 0.1  # frames up to the end now start windows
    common = np.isin(held.stamp, plain.stamp)
    for k in ("dp", "dr", "bump", "actions"):  # windows that did not reach the end are unchanged
        np.testing.assert_allclose(getattr(held, k)[common], getattr(plain, k), atol=1e-6)
    # a window from 6.5 s: 1.5 s of driving (5 steps of 0.3 m), then the car stays put
    i = int(np.argmin(np.abs(held.stamp - 6.5)))
    np.testing.assert_allclose(held.dp[i, :5, 0], 0.3, atol=1e-3)
    np.testing.assert_allclose(held.dp[i, 5:], 0.0, atol=1e-6)
    np.testing.assert_allclose(held.positions[i, -1], [1.5, 0, 0], atol=1e-3)
    assert (held.actions[i, :, 0] == 1.0).all()  # the last command goes on (the car is commanded, and does not move)
    assert held.bump[i, -1] < 1e-6 < held.bump[i, 0]  # the shaking stops with the car
    assert hold_after_termination(s, 0.0) is s


# --- bumpiness: one function, one edge-case policy ------------------------------------------


def test_bumpiness_windows_are_half_open_even_with_float_noise_on_the_edges():
    from cropnav.planner.labels import window_variance

    stamps = np.arange(0, 301) / 100.0  # 100 Hz, 0..3 s
    z = np.where(np.arange(301) % 2 == 0, 1.0, -1.0)
    for noise in (0.0, 4e-10, -4e-10):  # a sample on an edge stays on it whatever the rounding
        var, n = window_variance(stamps + noise, z, np.array([1.0, 2.0, 3.0]), 1.0)
        assert n.tolist() == [100, 100, 100]  # (e - 1, e]: the sample at e - 1 out, the one at e in
    var, n = window_variance(stamps, z, np.array([1.0]), 1.0)
    assert var[0] == pytest.approx(1.0)


def test_bumpiness_skips_nan_and_is_zero_below_two_samples():
    from cropnav.planner.labels import window_variance

    stamps = np.arange(10) * 0.1
    z = np.array([0.0, 2.0, np.nan, 0.0, 2.0, np.nan, np.nan, np.nan, np.nan, 5.0])
    var, n = window_variance(stamps, z, np.array([0.45, 0.85]), 0.5)
    assert n.tolist() == [4, 1]  # NaN not counted
    assert var.tolist() == pytest.approx([1.0, 0.0])  # one sample: no spread, 0
    var, n = window_variance(stamps, z, np.array([0.95]), 0.6)  # 2.0 and 5.0 around the NaN
    assert n.tolist() == [2] and var.tolist() == pytest.approx([2.25])
    var, n = window_variance(stamps, z, np.array([0.85]), 0.3)  # only NaN in (0.55, 0.85]
    assert n.tolist() == [0] and var.tolist() == [0.0]
    # a gap only lowers the count: the window is by time
    gap = np.concatenate([np.arange(0, 50), np.arange(80, 100)]) / 100.0
    var, n = window_variance(gap, np.sin(gap * 40), np.array([0.99]), 0.5)
    assert n[0] == 20 + np.sum(gap[:50] > 0.49 + 1e-6)
    # rows are traces on the same stamps (the oracle's K rollouts), each its own
    rows = np.stack([np.sin(stamps * 9), np.cos(stamps * 3), np.full(10, np.nan)])
    var, n = window_variance(stamps, rows, np.array([0.9]), 1.0)
    assert var[:2, 0] == pytest.approx([np.var(rows[0]), np.var(rows[1])]) and var[2, 0] == 0.0
    assert n[:, 0].tolist() == [10, 10, 0]
    var, n = window_variance(np.zeros(0), np.zeros(0), np.array([1.0, 2.0]), 1.0)
    assert var.tolist() == [0.0, 0.0] and n.tolist() == [0, 0]
