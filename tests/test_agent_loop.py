"""The agent stepped in lockstep on the fake car, without threads or a bus."""

import numpy as np
import pytest
from fake_driver import FakeDriver

from cropnav.robot_agent.agent import Agent, AgentConfig, status_message
from cropnav.robot_agent.driver import Command
from cropnav.robot_agent.modes import Mode, PlanResult
from cropnav.robot_agent.wire import TOPICS, LogReader, deserialize, serialize, teleop_message


def _agent(tmp_path=None, **kw):
    driver = FakeDriver(terminate_after=kw.pop("terminate_after", None))
    cfg = AgentConfig(record_dir=None if tmp_path is None else tmp_path, **kw)
    return Agent(driver, config=cfg), driver


def _teleop(agent, driver, seq, speed=2.0, steering=0.2, client="op"):
    agent.offer_teleop(teleop_message(seq=seq, client=client, speed=speed, steering=steering, t=driver.time))


def test_deadman_stops_the_car_within_half_a_second_of_the_last_command():
    agent, driver = _agent(deadman=0.5)
    assert agent.set_mode("teleop", client="op").ok
    last_command_time = None
    for seq in range(1, 16):  # 1.5 s of commands at 10 Hz
        last_command_time = driver.time
        _teleop(agent, driver, seq, speed=3.0)
        agent.step()
    assert driver.v == pytest.approx(3.0)  # at full speed when the operator goes silent
    assert agent.faults == []
    for _ in range(15):
        agent.step()
    stops = [t for t, c in driver.sent if t > last_command_time and c.speed == 0.0]
    assert stops, "the car was never told to stop"
    first_stop = stops[0]
    assert first_stop - last_command_time <= 0.5 + 1e-9
    # from 3 m/s straight to 0 (stopping is not slew-limited), and it stays stopped
    after = [c.speed for t, c in driver.sent if t >= first_stop]
    assert after and all(s == 0.0 for s in after)
    assert driver.v == 0.0 and "deadman" in agent.faults
    # a new command (next seq) resumes driving, from zero with the slew limit
    _teleop(agent, driver, 16, speed=3.0)
    assert agent.step().speed == pytest.approx(0.2)


def test_deadman_timeout_is_configurable():
    agent, driver = _agent(deadman=0.3)
    agent.set_mode("teleop", client="op")
    _teleop(agent, driver, 1, speed=1.0)
    t0 = driver.time
    applied = [(driver.time, agent.step().speed) for _ in range(6)]
    moving = [t for t, s in applied if s > 0]
    assert moving and max(moving) + 0.1 <= t0 + 0.3 + 1e-9


def test_estop_latches_and_release_goes_to_idle():
    agent, driver = _agent()
    agent.set_mode("teleop", client="op")
    for seq in range(1, 11):
        _teleop(agent, driver, seq)
        agent.step()
    assert driver.command.speed > 0
    assert agent.estop().ok
    # stopped at once, before the next tick
    assert driver.command.speed == 0.0 and agent.mode is Mode.ESTOP
    for mode in ("idle", "teleop", "collect", "navigate"):
        r = agent.set_mode(mode, client="op")
        assert not r.ok and "latched" in r.message
    for seq in range(11, 21):  # the operator keeps sending: ignored
        _teleop(agent, driver, seq)
        assert agent.step().speed == 0.0
    assert agent.mode is Mode.ESTOP
    assert agent.gate.rejected.by_reason["not_teleop"] == 10
    assert status_message(agent, driver.time).mode == "estop"
    assert agent.release().ok and agent.mode is Mode.IDLE
    assert agent.step().speed == 0.0  # release goes to idle, not back to driving
    assert not agent.release().ok
    assert agent.set_mode("teleop", client="op").ok  # and modes work again
    _teleop(agent, driver, 21)
    assert agent.step().speed > 0


def test_bad_teleop_commands_are_rejected_counted_and_never_applied():
    agent, driver = _agent()
    agent.set_mode("teleop", client="op")
    typename = TOPICS.CMD_TELEOP.typename

    def through_cdr(msg):
        return deserialize(serialize(msg, typename), typename)

    good = [Command(speed=1.0, steering=0.1)]
    bad = [
        through_cdr(teleop_message(seq=2, client="op", speed=float("nan"), steering=0.0, t=0.0)),
        through_cdr(teleop_message(seq=3, client="op", speed=float("inf"), steering=0.0, t=0.0)),
        through_cdr(teleop_message(seq=4, client="op", speed=1.0, steering=-float("inf"), t=0.0)),
        teleop_message(seq=5, client="op", speed=1.0, steering=float("nan"), t=0.0),
        teleop_message(seq=6, client="someone-else", speed=3.0, steering=0.5, t=0.0),
        teleop_message(seq=1, client="op", speed=3.0, steering=0.5, t=0.0),  # repeats the accepted seq 1
        object(),  # not a message at all
    ]
    agent.offer_teleop(teleop_message(seq=1, client="op", speed=1.0, steering=0.1, t=0.0))
    agent.step()
    for msg in bad:
        agent.offer_teleop(msg)
        agent.step()
    assert agent.rejected_commands == len(bad) == 7
    assert dict(agent.gate.rejected.by_reason) == {"non_finite": 4, "not_controller": 1, "old_seq": 1, "malformed": 1}
    assert status_message(agent, driver.time).rejected_commands == 7
    # the driver saw only finite commands heading for the good one (or the deadman stop)
    for _, c in driver.sent:
        assert np.isfinite(c.speed) and np.isfinite(c.steering)
        assert 0.0 <= c.speed <= good[0].speed + 1e-9 and abs(c.steering) <= 0.1 + 1e-9


def test_recorded_episode_decodes_and_its_duration_matches(tmp_path):
    agent, driver = _agent(tmp_path, world_seed=7)
    agent.set_mode("teleop", client="op")
    assert agent.start_recording("drive test").ok
    t0 = driver.time
    for seq in range(1, 31):  # 3 s
        _teleop(agent, driver, seq, speed=1.0)
        agent.step()
    simulated = driver.time - t0
    r = agent.stop_recording()
    assert r.ok, r.message
    (ep,) = agent.episodes
    log = LogReader(ep.file)
    assert not log.truncated
    assert log.duration == pytest.approx(simulated, abs=1e-6) == pytest.approx(3.0)
    assert ep.duration_s == pytest.approx(3.0) and ep.frames == 30 and ep.ended_by == "operator"
    meta = log.metadata
    assert meta.mode == "teleop" and meta.world_seed == 7 and meta.driver == "fake" and meta.label == "drive test"
    assert log.end_metadata["ended_by"] == "operator"
    counts = {}
    for m in log.messages():
        m.decode()  # every message decodes
        counts[m.topic.removeprefix("/raicart/")] = counts.get(m.topic.removeprefix("/raicart/"), 0) + 1
    assert counts == {
        "camera/color/compressed": 30,
        "camera/depth/image": 30,
        "camera/camera_info": 30,
        "tf_static": 30,
        "imu": 300,
        "odom": 90,
        "tf": 90,  # odom -> base_link, one per VIO pose (the log's /tf)
        "cmd/applied": 30,
        "cmd/teleop": 30,
        "status": 6,
    }
    applied = [m.decode().drive.speed for m in log.messages(topics=["raicart/cmd/applied"])]
    assert applied[:5] == pytest.approx([0.2, 0.4, 0.6, 0.8, 1.0])


def test_collection_goes_on_after_a_termination_and_reset(tmp_path):
    agent, driver = _agent(
        tmp_path, terminate_after=1.0, world_seed=10, episode_seconds=5.0, collect_episodes=3, episodes_per_world=1
    )
    assert agent.set_mode("collect").ok
    steps = 0
    while agent.mode is Mode.COLLECT:
        agent.step()
        steps += 1
        assert steps < 200
    assert agent.mode is Mode.IDLE
    assert [e.ended_by for e in agent.episodes] == ["stuck", "stuck", "stuck"]
    assert [e.world_seed for e in agent.episodes] == [10, 11, 12]
    assert driver.resets == [10, 11, 12]  # the world was reset before every episode
    for e in agent.episodes:
        log = LogReader(e.file)
        assert log.metadata.mode == "collect" and log.metadata.world_seed == e.world_seed
        assert log.duration == pytest.approx(1.0) and e.sim_seconds == pytest.approx(1.0)
        assert log.end_metadata["ended_by"] == "stuck"
        speeds = [m.decode().drive.speed for m in log.messages(topics=["raicart/cmd/applied"])]
        assert len(speeds) == 10 and max(speeds) > 0  # it drove
    # different episodes: different random commands
    first = [
        m.decode().drive.steering_angle
        for m in LogReader(agent.episodes[0].file).messages(topics=["raicart/cmd/applied"])
    ]
    second = [
        m.decode().drive.steering_angle
        for m in LogReader(agent.episodes[1].file).messages(topics=["raicart/cmd/applied"])
    ]
    assert first != second


def test_collect_time_limit_and_leaving_collect(tmp_path):
    agent, driver = _agent(tmp_path, episode_seconds=2.0)
    agent.set_mode("collect")
    for _ in range(50):  # 5 s: two full episodes and a half
        agent.step()
    assert agent.set_mode("idle").ok
    assert [e.ended_by for e in agent.episodes] == ["time_limit", "time_limit", "mode_change"]
    assert [round(e.duration_s, 3) for e in agent.episodes] == [2.0, 2.0, 1.0]
    assert driver.command.speed == 0.0 and not agent.recording
    assert agent.start_recording().ok  # idle can record again
    assert agent.stop_recording().ok


def test_collect_needs_a_record_dir():
    agent, _ = _agent(None)
    r = agent.set_mode("collect")
    assert not r.ok and "record directory" in r.message


class ConstPlanner:
    name = "const"
    period = 0.5

    def __init__(self, speed=1.0):
        self.speed = speed
        self.calls = []

    def plan(self, observation):
        self.calls.append(observation)
        return PlanResult(commands=[Command(speed=self.speed, steering=0.0)] * 10)


def test_navigate_refuses_without_planner_then_drives_and_stops_on_stale_camera():
    agent, driver = _agent()
    assert agent.set_goal((20.0, 0.0, 0.0)).ok
    r = agent.set_mode("navigate")
    assert not r.ok and "no planner loaded" in r.message and agent.mode is Mode.IDLE
    planner = ConstPlanner(speed=1.0)
    agent.attach_planner(planner)
    for _ in range(3):
        agent.step()  # a camera frame and a pose arrive
    assert agent.set_mode("navigate").ok
    for _ in range(20):
        agent.step()
    assert driver.command.speed == pytest.approx(1.0)
    assert 4 <= len(planner.calls) <= 5  # 2 Hz over 2 s
    obs = planner.calls[-1]
    assert obs.frame is not None and obs.pose is not None and obs.goal.tolist() == [20.0, 0.0, 0.0]
    assert len(obs.imu) == 100  # the last second at 100 Hz
    driver.camera_on = False
    lost = driver.time
    stopped_at = None
    for _ in range(10):
        t = driver.time
        if agent.step().speed == 0.0 and stopped_at is None:
            stopped_at = t
    assert (
        stopped_at is not None and stopped_at - lost <= 0.5 + 1e-9
    )  # the last driving tick ends within 0.5 s of the last frame
    assert "stale_camera" in agent.faults and agent.mode is Mode.NAVIGATE
    driver.camera_on = True
    for _ in range(3):
        agent.step()
    assert driver.command.speed > 0  # fresh frames again: it drives on
    # arrival ends navigate
    agent.set_goal((driver.x + 0.5, driver.y, 0.0))
    agent.step()
    assert agent.mode is Mode.IDLE and agent.goal is None


def test_navigate_stops_on_termination_and_bad_plans():
    agent, driver = _agent(terminate_after=1.0)
    agent.attach_planner(ConstPlanner(speed=float("nan")))
    agent.set_goal((10.0, 0.0, 0.0))
    agent.step()
    assert agent.set_mode("navigate").ok
    for _ in range(3):
        assert agent.step().speed == 0.0  # a NaN plan is refused
    assert agent.planner_errors >= 1
    agent.attach_planner(ConstPlanner(speed=1.0))
    agent.navigator.plan_due = driver.time  # plan at once with the new planner
    while agent.mode is Mode.NAVIGATE:
        agent.step()
        assert driver.time < 5
    assert agent.mode is Mode.IDLE and "termination:stuck" in agent.faults


def test_world_reset_splits_a_recording(tmp_path):
    agent, driver = _agent(tmp_path)
    agent.start_recording("a")
    for _ in range(10):
        agent.step()
    assert agent.reset_world(5).ok and driver.resets == [5] and agent.world_seed == 5
    for _ in range(10):
        agent.step()
    agent.stop_recording()
    assert [e.ended_by for e in agent.episodes] == ["world_reset", "operator"]
    assert [LogReader(e.file).metadata.world_seed for e in agent.episodes] == [0, 5]


def test_status_reports_the_agent():
    agent, driver = _agent()
    agent.set_goal((3.0, 4.0, 0.0))
    agent.set_mode("teleop", client="op")
    _teleop(agent, driver, 1, speed=1.0)
    for _ in range(5):
        agent.step()
    s = status_message(agent, driver.time)
    assert s.mode == "teleop" and s.controller == "op" and s.has_goal and s.goal.x == 3.0
    assert s.speed == pytest.approx(agent.last_pose.linear_velocity[0]) and s.pose.position.x > 0
    assert s.last_command.speed == pytest.approx(agent.applied.speed)
    assert not s.recording and s.episode == "" and s.world_seed == 0
    assert s.bumpiness == pytest.approx(0.0025, rel=0.5)  # the fake's z noise: sigma 0.05


def test_episodes_per_world_reset_to_the_start_without_a_new_world(tmp_path):
    agent, driver = _agent(tmp_path, terminate_after=0.5, world_seed=3, episodes_per_world=2, collect_episodes=5)
    agent.set_mode("collect")
    while agent.mode is Mode.COLLECT:
        agent.step()
    assert [e.world_seed for e in agent.episodes] == [3, 3, 4, 4, 5]
    assert driver.resets == [3, None, 4, None, 5]  # None: same world, back to the start pose


def test_heading_guard_steers_back_towards_the_start_heading(tmp_path):
    from cropnav.robot_agent.random_commands import RandomCommandConfig

    results = {}
    for gain in (0.0, 1.5):
        agent, driver = _agent(
            tmp_path / str(gain), episode_seconds=30.0, commands=RandomCommandConfig(heading_gain=gain)
        )
        agent.set_mode("collect")
        yaws = []
        for _ in range(300):
            agent.step()
            yaws.append(abs(np.arctan2(np.sin(driver.yaw), np.cos(driver.yaw))))
        results[gain] = float(np.mean(yaws))
    assert results[1.5] < 0.3 < results[0.0]  # pure random commands wander off in heading
