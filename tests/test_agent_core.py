"""The agent's pure parts: command pipeline, safety rules, modes, goals, random commands."""

import math

import numpy as np
import pytest
from fake_driver import LIMITS, FakeDriver

from cropnav.robot_agent.control import CommandError, CommandShaper, validate_command
from cropnav.robot_agent.driver import Command, CommandLimits
from cropnav.robot_agent.modes import Mode, ModeMachine, PlanResult, validate_goal
from cropnav.robot_agent.random_commands import RandomCommandConfig, RandomCommands
from cropnav.robot_agent.safety import SensorWatchdog, TeleopGate
from cropnav.robot_agent.wire import deserialize, serialize, teleop_message

# --- control ---------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf"), "1.0", None, True, [1.0]])
def test_validate_rejects_non_numbers_and_non_finite(bad):
    with pytest.raises(CommandError) as err:
        validate_command(bad, 0.0)
    assert err.value.reason in ("malformed", "non_finite")
    with pytest.raises(CommandError):
        validate_command(0.5, bad)


def test_validate_accepts_numpy_and_ints():
    assert validate_command(np.float32(1.5), 0) == Command(speed=1.5, steering=0.0)


def test_shaper_clamps_and_slew_limits_speed_up_and_steering():
    shaper = CommandShaper(LIMITS, dt=0.1)  # max_accel 2 m/s^2 -> 0.2 m/s per tick; steering 2 rad/s -> 0.2 rad
    out = [shaper.apply(Command(speed=10.0, steering=-5.0)) for _ in range(20)]
    speeds = [c.speed for c in out]
    assert speeds[:3] == pytest.approx([0.2, 0.4, 0.6])
    assert max(speeds) == pytest.approx(LIMITS.max_speed)  # clamped to 3 m/s
    assert np.all(np.diff(speeds) <= 0.2 + 1e-9)
    steer = [c.steering for c in out]
    assert steer[:3] == pytest.approx([-0.2, -0.4, -0.5])  # rate-limited, then clamped to -0.5
    assert min(steer) == pytest.approx(-LIMITS.max_steering)


def test_stopping_is_never_slew_limited():
    shaper = CommandShaper(LIMITS, dt=0.1)
    for _ in range(30):
        shaper.apply(Command(speed=3.0, steering=0.3))
    assert shaper.last.speed == pytest.approx(3.0)
    assert shaper.apply(Command(speed=0.0, steering=0.3)).speed == 0.0  # at once, not 1.5 s later
    for _ in range(30):
        shaper.apply(Command(speed=3.0, steering=0.3))
    assert shaper.apply(Command(speed=1.0, steering=0.3)).speed == pytest.approx(1.0)  # slowing: at once
    # forward -> reverse: through zero at once, then ramps in reverse
    assert shaper.apply(Command(speed=-1.0, steering=0.3)).speed == pytest.approx(-0.2)
    assert shaper.stop() == Command(speed=0.0, steering=0.3)  # steering held


# --- teleop gate ------------------------------------------------------------------------


def _msg(seq, client="op", speed=1.0, steering=0.1):
    return teleop_message(seq=seq, client=client, speed=speed, steering=steering, t=0.0)


def test_gate_obeys_only_the_controller_with_increasing_seq():
    gate = TeleopGate(deadman=0.5, tick=0.1)
    assert gate.offer(_msg(1), now=0.0) == "not_teleop"
    gate.grant("op")
    assert gate.offer(_msg(1), now=0.0) is None
    assert gate.offer(_msg(1), now=0.05) == "old_seq"  # repeated
    assert gate.offer(_msg(0), now=0.06) == "old_seq"  # older
    assert gate.offer(_msg(5, client="intruder"), now=0.07) == "not_controller"
    assert gate.offer(_msg(2, speed=2.0), now=0.1) is None
    assert gate.command(0.1) == Command(speed=2.0, steering=pytest.approx(0.1))
    assert gate.rejected.by_reason == {"not_teleop": 1, "old_seq": 2, "not_controller": 1}


def test_gate_rejects_non_finite_and_they_do_not_refresh_the_deadman():
    gate = TeleopGate(deadman=0.5, tick=0.1)
    gate.grant("op")
    assert gate.offer(_msg(1), now=0.0) is None
    for i, bad in enumerate([float("nan"), float("inf"), -float("inf")]):
        # through CDR, as they would arrive: float32 keeps NaN and inf
        m = deserialize(
            serialize(_msg(2 + i, speed=bad), "cropnav_msgs/msg/TeleopCommand"), "cropnav_msgs/msg/TeleopCommand"
        )
        assert gate.offer(m, now=0.3) == "non_finite"
    assert gate.offer(_msg(9, steering=float("nan")), now=0.3) == "non_finite"
    assert gate.command(0.3) == Command(speed=1.0, steering=pytest.approx(0.1))  # still the last good one
    assert gate.command(0.45) is None  # expired 0.5 s after the good one: NaNs did not extend it
    assert gate.rejected.by_reason["non_finite"] == 4


def test_gate_rejects_malformed_objects():
    gate = TeleopGate()
    gate.grant("op")
    assert gate.offer(object(), now=0.0) == "malformed"

    class Fake:
        client = "op"
        seq = "7"
        drive = None

    assert gate.offer(Fake(), now=0.0) == "malformed"
    assert gate.rejected.total == 2


def test_deadman_never_lets_a_command_run_past_its_timeout():
    gate = TeleopGate(deadman=0.5, tick=0.1)
    gate.grant("op")
    for arrival in (0.0, 0.013, 0.05, 0.099):  # any phase relative to the ticks
        gate.grant("op")
        gate.offer(_msg(1), now=arrival)
        ticks = np.arange(0.0, 1.5, 0.1)
        used = [t for t in ticks if t >= arrival and gate.command(t) is not None]
        assert used, arrival
        assert max(used) + 0.1 <= arrival + 0.5 + 1e-9  # the last tick using it ends within the deadman


def test_sensor_watchdog():
    w = SensorWatchdog(timeout=0.5)
    w.reset(10.0)
    assert w.stale(10.4) == []
    assert w.stale(10.6) == ["camera", "odom"]
    w.saw("camera", 10.55)
    w.saw("odom", 10.55)
    assert w.stale(11.0) == []
    assert w.stale(11.1) == ["camera", "odom"]


# --- modes ----------------------------------------------------------------------------


class _Planner:
    name = "const"
    period = 0.5

    def plan(self, observation):
        return PlanResult(commands=[Command(speed=1.0, steering=0.0)] * 10)


def test_mode_machine_transitions_and_reasons():
    m = ModeMachine()
    assert m.mode is Mode.IDLE
    r = m.request("fly")
    assert not r.ok and "unknown mode 'fly'" in r.message
    assert not m.request("teleop").ok  # needs a client
    assert m.request("teleop", client="a").ok and m.controller == "a"
    r = m.request("teleop", client="b", controller_active=True)
    assert not r.ok and "held by 'a'" in r.message
    assert m.request("teleop", client="b", controller_active=False).ok and m.controller == "b"  # a went quiet
    r = m.request("navigate", planner=None, has_goal=True)
    assert not r.ok and "no planner loaded" in r.message and m.mode is Mode.TELEOP
    r = m.request("navigate", planner=_Planner(), has_goal=False)
    assert not r.ok and "no goal" in r.message
    assert m.request("navigate", planner=_Planner(), has_goal=True).ok and m.controller == ""
    r = m.request("collect", can_collect=False, collect_problem="no record directory")
    assert not r.ok and "no record directory" in r.message and m.mode is Mode.NAVIGATE
    assert m.request("collect").ok and m.mode is Mode.COLLECT
    assert m.request("idle").ok and m.mode is Mode.IDLE
    assert m.request("idle").ok and "already" in m.request("idle").message


def test_estop_latches_until_release_which_goes_to_idle():
    m = ModeMachine()
    m.request("teleop", client="a")
    assert m.estop().ok and m.mode is Mode.ESTOP and m.controller == ""
    for mode in ("idle", "teleop", "collect", "navigate"):
        r = m.request(mode, client="a", planner=_Planner(), has_goal=True)
        assert not r.ok and "latched" in r.message
        assert m.mode is Mode.ESTOP
    m.force(Mode.IDLE)  # agent-driven changes cannot leave it either
    assert m.mode is Mode.ESTOP
    assert m.estop().ok  # again: still latched
    assert m.release().ok and m.mode is Mode.IDLE
    assert not m.release().ok  # nothing to release
    assert m.request("estop").ok and m.mode is Mode.ESTOP  # as a mode name it engages too


def test_goal_validation():
    goal, r = validate_goal((3.0, 4.0, 0.0))
    assert r.ok and goal.tolist() == [3.0, 4.0, 0.0]
    for bad in [(float("nan"), 0, 0), (0, float("inf"), 0)]:
        goal, r = validate_goal(bad)
        assert goal is None and not r.ok and "finite" in r.message
    goal, r = validate_goal((100.0, 0.0, 0.0), max_distance=50.0)
    assert goal is None and "more than the limit" in r.message
    goal, r = validate_goal((1.0, 0.0, 0.0), frame_id="map")
    assert goal is None and "not supported" in r.message
    # base_link: rotated and offset by the pose
    from cropnav.robot_agent.driver import VioPose

    pose = VioPose(
        stamp=0.0,
        position=np.array([1.0, 1.0, 0.0]),
        orientation=np.array([0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4)]),  # yaw 90 deg
        linear_velocity=np.zeros(3),
        angular_velocity=np.zeros(3),
    )
    goal, r = validate_goal((2.0, 0.0, 0.0), frame_id="base_link", pose=pose)
    assert r.ok and goal == pytest.approx([1.0, 3.0, 0.0])


# --- random commands ---------------------------------------------------------------


def test_random_commands_ranges_holds_and_seed():
    limits = CommandLimits(max_speed=3.0, min_speed=-1.0, max_steering=0.5, max_accel=2.0, max_steering_rate=2.0)
    gen = RandomCommands(limits, RandomCommandConfig(), seed=3)
    seq = [gen.next() for _ in range(5000)]
    speeds = np.array([c.speed for c in seq])
    steer = np.array([c.steering for c in seq])
    moving = speeds[speeds != 0]
    assert moving.min() >= 0.3 and moving.max() <= 3.0 and steer.min() >= -0.5 and steer.max() <= 0.5
    assert np.mean(speeds == 0) < 0.15  # stop_probability 0.05 (held longer or shorter)
    assert steer.min() < -0.45 and steer.max() > 0.45  # the full lock is used
    # hold durations: runs of equal commands, 3..20 ticks
    changes = np.flatnonzero(np.diff(speeds) != 0) + 1
    runs = np.diff(changes)
    assert runs.min() >= 3 and runs.max() <= 20
    again = RandomCommands(limits, RandomCommandConfig(), seed=3)
    assert [again.next() for _ in range(200)] == seq[:200]
    other = RandomCommands(limits, RandomCommandConfig(), seed=4)
    assert [other.next() for _ in range(200)] != seq[:200]


def test_random_commands_reverse_when_asked():
    gen = RandomCommands(
        FakeDriver().limits, RandomCommandConfig(reverse_probability=0.5, stop_probability=0.0), seed=0
    )
    speeds = np.array([gen.next().speed for _ in range(3000)])
    assert (speeds < 0).mean() > 0.3 and speeds.min() >= -1.0 and np.all(np.abs(speeds) >= 0.3)
