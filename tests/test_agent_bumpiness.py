"""One bumpiness: the training labels, the agent's measured bumpiness and the oracle's
predicted one agree on the same IMU trace (all three call planner.labels.window_variance)."""

import numpy as np
from fake_driver import FakeDriver

from cropnav.planner.labels import EpisodeStreams, LabelConfig, make_samples
from cropnav.robot_agent.agent import Agent, AgentConfig
from cropnav.robot_agent.driver import CameraFrame, ImuSample, VioPose

T0 = 2.0  # the frame whose labels are compared
H, DT = 10, 0.3


def trace(t):
    """z acceleration: a little vibration, and a root crossed between 2.6 and 3.2 s."""
    t = np.asarray(t, float)
    return (
        9.81 + 0.03 * np.sin(2 * np.pi * 7 * t) + np.where((t > 2.6) & (t < 3.2), 1.5 * np.sin(2 * np.pi * 11 * t), 0)
    )


class TraceDriver(FakeDriver):
    """The fake car, its IMU reading ``trace``; keeps everything it returned."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.readings = []

    def advance(self, seconds):
        out = []
        for r in super().advance(seconds):
            if isinstance(r, ImuSample):
                acc = r.linear_acceleration.copy()
                acc[2] = float(trace(r.stamp))
                r = ImuSample(stamp=r.stamp, linear_acceleration=acc, angular_velocity=r.angular_velocity)
            out.append(r)
        self.readings += out
        return out


def test_labels_agent_and_oracle_agree_on_one_trace():
    driver = TraceDriver()
    agent = Agent(driver, config=AgentConfig())
    measured, history = {}, None
    agent.set_mode("teleop", client="op")
    while driver.time < T0 + H * DT + 0.5:
        agent.offer_teleop(_teleop(agent.steps + 1))  # drive: the labels need motion and commands
        agent.step()
        ms = int(round(driver.time * 1000))
        measured[ms] = agent.bumpiness
        if ms == int(T0 * 1000):
            history = tuple(agent._imu)  # what the planner's Observation carries at T0
    agent.close()

    # 1. the training labels of the frame at T0, from everything the car reported
    rs = driver.readings
    imu = [r for r in rs if isinstance(r, ImuSample)]
    odom = [r for r in rs if isinstance(r, VioPose)]
    sent = driver.sent
    streams = EpisodeStreams(
        camera_stamps=np.array([r.stamp for r in rs if isinstance(r, CameraFrame)]),
        odom_stamps=np.array([r.stamp for r in odom]),
        odom_positions=np.array([r.position for r in odom]),
        odom_quats=np.array([r.orientation for r in odom]),
        imu_stamps=np.array([r.stamp for r in imu]),
        imu_accel_z=np.array([r.linear_acceleration[2] for r in imu]),
        cmd_stamps=np.array([t for t, _ in sent]),
        cmd_speed=np.array([c.speed for _, c in sent]),
        cmd_steering=np.array([c.steering for _, c in sent]),
    )
    samples = make_samples(streams, config=LabelConfig(horizon=H, dt=DT))
    (i,) = np.flatnonzero(np.isclose(samples.stamp, T0))
    labels = samples.bump[i].astype(np.float64)
    assert labels.max() > 0.3 > 0.01 > labels.min()  # the root is in some windows, not in others

    # 2. the agent's measured bumpiness at the end of each step
    agent_b = np.array([measured[int(round((T0 + DT * h) * 1000))] for h in range(1, H + 1)])

    # 3. the oracle's prediction from the history at T0, had its rollout felt exactly the trace
    from cropnav.robot_agent.oracle import SimRollout
    from cropnav.robot_agent.sim import SimDriver

    sim = SimDriver(world_seed=0, render=False)
    try:
        oracle = SimRollout(sim, dt=DT)
        oracle.set_history(history)
        future = np.array([r.stamp for r in imu if T0 + 1e-9 < r.stamp <= T0 + H * DT + 1e-9])
        oracle_b = oracle.bumpiness(T0, future, trace(future)[None], H)[0]
    finally:
        sim.close()

    np.testing.assert_allclose(agent_b, labels, rtol=1e-5, atol=1e-7)  # labels are float32
    np.testing.assert_allclose(oracle_b, labels, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(oracle_b, agent_b, rtol=1e-9, atol=1e-12)


def _teleop(seq):
    from cropnav.robot_agent.wire import teleop_message

    return teleop_message(seq=seq, client="op", speed=1.0, steering=0.1, t=0.0)
