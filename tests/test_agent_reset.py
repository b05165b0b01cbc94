"""A reset to a new world never stops the control loop: the agent has the driver
build it (``prepare``/``ready``) while it keeps ticking with the car held still."""

import time
from pathlib import Path

import pytest
from fake_driver import FakeDriver

from cropnav.robot_agent.agent import Agent, AgentConfig, status_message
from cropnav.robot_agent.modes import Mode
from cropnav.robot_agent.wire import LogReader, teleop_message


class BuildingDriver(FakeDriver):
    """The fake car with a world build the test finishes by hand."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.prepared: list[int] = []
        self.built: set[int] = set()

    def prepare(self, seed: int) -> None:
        self.prepared.append(seed)

    def ready(self, seed: int) -> bool:
        return seed == self._seed or seed in self.built


def _agent(tmp_path=None, *, background=True, terminate_after=None, **kw):
    driver = BuildingDriver(terminate_after=terminate_after, world_seed=kw.get("world_seed", 0))
    cfg = AgentConfig(record_dir=tmp_path, build_in_background=background, **kw)
    return Agent(driver, config=cfg), driver


def test_a_reset_to_a_new_world_ticks_on_with_the_car_held_still(tmp_path):
    agent, driver = _agent(tmp_path)
    assert agent.set_mode("teleop", client="op").ok
    assert agent.start_recording("run").ok
    seq = 0
    for _ in range(5):
        seq += 1
        agent.offer_teleop(teleop_message(seq=seq, client="op", speed=2.0, steering=0.0, t=driver.time))
        agent.step()
    assert driver.command.speed > 0
    reply = agent.reset_world(5)
    assert reply.ok and "building world 5" in reply.message
    assert driver.prepared == [5] and driver.resets == [] and agent.building_world == 5
    t0 = driver.time
    for _ in range(5):  # the operator keeps driving: the car stays still until the world is in
        seq += 1
        agent.offer_teleop(teleop_message(seq=seq, client="op", speed=2.0, steering=0.0, t=driver.time))
        assert agent.step().speed == 0.0
        assert "building_world" in agent.faults
    assert driver.time == pytest.approx(t0 + 0.5)  # it ticked: sensors and status went on
    assert driver.v == 0.0 and agent.world_seed == 0 and driver.resets == []
    assert "building_world" in status_message(agent, driver.time).faults
    driver.built.add(5)
    agent.step()  # swapped in at the start of this tick
    assert driver.resets == [5] and agent.world_seed == 5 and agent.building_world is None
    assert "building_world" not in agent.faults and agent.mode is Mode.TELEOP
    agent.stop_recording()
    # the recording went on in the old world while it was built, then split at the swap
    assert [e.ended_by for e in agent.episodes] == ["world_reset", "operator"]
    assert [LogReader(e.file).metadata.world_seed for e in agent.episodes] == [0, 5]
    assert agent.episodes[0].duration_s == pytest.approx(1.0)  # 5 ticks driving, 5 held still


def test_a_reset_of_the_world_in_force_or_a_built_one_is_at_once():
    agent, driver = _agent()
    assert agent.reset_world(None).ok and driver.resets == [None]
    assert agent.reset_world(0).ok and driver.resets == [None, 0]  # the current world: ready
    driver.built.add(7)
    assert agent.reset_world(7).ok and driver.resets == [None, 0, 7] and driver.prepared == []
    # one still building is replaced by a later request
    assert "building world 8" in agent.reset_world(8).message
    assert "building world 9" in agent.reset_world(9).message
    assert agent.building_world == 9 and driver.prepared == [8, 9]
    assert agent.reset_world(None).ok and agent.building_world is None and driver.resets[-1] is None
    driver.built.update({8, 9})
    agent.step()
    assert driver.resets[-1] is None and agent.world_seed == 7  # the dropped build never lands


def test_lockstep_blocks_in_reset_as_before():
    agent, driver = _agent(background=False)
    assert agent.reset_world(5).ok and driver.resets == [5] and driver.prepared == [] and agent.world_seed == 5


def test_collect_builds_each_new_world_while_ticking_and_prepares_the_next(tmp_path):
    agent, driver = _agent(tmp_path, terminate_after=0.5, world_seed=3, episodes_per_world=1, collect_episodes=3)
    assert agent.set_mode("collect").ok
    agent.step()
    # episode 0 is in the world in force; the next episode's world builds meanwhile
    assert driver.resets == [3] and driver.prepared == [4] and agent.recording
    waited = 0
    while agent.mode is Mode.COLLECT:
        before = agent.building_world  # an episode ends within a tick: the next one then waits from the next tick
        agent.step()
        if agent.building_world is not None:
            waited += 1
            assert not agent.recording and "building_world" in agent.faults
            if before is not None:
                assert agent.applied.speed == 0.0
            if waited % 3 == 0:  # three ticks per build
                driver.built.add(agent.building_world)
        assert driver.time < 10
    assert waited == 6  # worlds 4 and 5
    assert [e.world_seed for e in agent.episodes] == [3, 4, 5]
    assert [e.ended_by for e in agent.episodes] == ["stuck"] * 3
    assert driver.resets == [3, 4, 5] and driver.prepared == [4, 4, 5, 5]  # asked again while waiting
    assert all(e.duration_s == pytest.approx(0.5) for e in agent.episodes)  # the waits are in no file


def test_leaving_collect_drops_its_build(tmp_path):
    agent, driver = _agent(tmp_path, terminate_after=0.3, episodes_per_world=1)
    agent.set_mode("collect")
    while agent.building_world is None:
        agent.step()
        assert driver.time < 5
    assert agent.set_mode("idle").ok and agent.building_world is None
    driver.built.add(1)
    for _ in range(3):
        agent.step()
    assert driver.resets == [0] and agent.world_seed == 0


def test_the_collector_prepares_only_a_world_its_schedule_runs(tmp_path):
    agent, driver = _agent(tmp_path, terminate_after=0.3, episodes_per_world=2, collect_episodes=2)
    agent.set_mode("collect")
    while agent.mode is Mode.COLLECT:
        agent.step()
        assert driver.time < 5
    assert [e.world_seed for e in agent.episodes] == [0, 0] and driver.prepared == []  # world 1 never runs
    c = agent.collector
    c.schedule(4, count=None)
    c.begin(current_world=0, limits=driver.limits)  # episode 4, world 2
    assert c.next_world() == 3
    c.schedule(5, count=1)
    assert c.next_world() is None  # episode 5 is in world 2 and nothing follows
    c.schedule(5, count=2)
    assert c.next_world() == 3


# --- on the simulator -----------------------------------------------------------------

SIM_COURSE = dict(length=20.0, behind=3.0, margin=5.0)


@pytest.mark.slow
def test_a_reset_on_the_sim_never_blocks_the_loop_for_two_ticks():
    """Paced at 10 Hz like the live agent; no rendering (MuJoCo's binding holds the
    GIL ~0.3 s while it makes a renderer's GL context: see docs/AGENT.md)."""
    from cropnav.robot_agent.sim import CourseParams, SimDriver

    driver = SimDriver(world_seed=2, course_params=CourseParams(**SIM_COURSE), render=False)
    agent = Agent(driver, config=AgentConfig(build_in_background=True))
    try:
        longest, held, deadline = 0.0, 0, time.monotonic()
        for tick in range(200):
            t = time.perf_counter()
            if tick == 3:
                assert "building world 3" in agent.reset_world(3).message
            building = agent.building_world is not None
            command = agent.step()
            longest = max(longest, time.perf_counter() - t)  # how long the loop was kept from its next tick
            if building:
                held += 1
                assert command.speed == 0.0
            if tick > 3 and agent.building_world is None:
                break
            deadline += 0.1
            time.sleep(max(0.0, deadline - time.monotonic()))
        assert agent.world_seed == driver.world_seed == 3 and held >= 1
        assert longest <= 0.2, f"a tick took {longest * 1e3:.0f} ms during the reset"
    finally:
        agent.close()
        driver.close()


@pytest.mark.slow
def test_lockstep_collection_on_the_sim_is_the_same_whether_worlds_build_ahead_or_block(tmp_path, monkeypatch):
    """Background builds (the loop ticks in the old world meanwhile, for as many
    ticks as the build takes) write the same episodes, bit for bit."""
    from cropnav.robot_agent.sim import CourseParams, SimDriver

    def run(folder, background):
        folder.mkdir()
        monkeypatch.chdir(folder)  # the status names the episode file: the same relative path in both runs
        driver = SimDriver(world_seed=7, course_params=CourseParams(**SIM_COURSE))
        if background:  # world 8 builds (ahead, from episode 0's start) for longer than episode 0 runs
            make = driver._make_world
            monkeypatch.setattr(driver, "_make_world", lambda seed: (time.sleep(2.0), make(seed))[1])
        cfg = AgentConfig(
            world_seed=7,
            record_dir=Path("episodes"),
            episodes_per_world=1,
            episode_seconds=0.6,
            collect_episodes=2,
            build_in_background=background,
        )
        agent = Agent(driver, config=cfg)
        waited = 0
        try:
            agent.set_mode("collect")
            while agent.mode is Mode.COLLECT:
                agent.step()
                waited += agent.building_world is not None
        finally:
            agent.close()
            driver.close()
        messages = []
        for e in agent.episodes:
            log = LogReader(e.file)
            messages.append([(m.topic, m.log_time, bytes(m.data)) for m in log.messages()])
        return [e.world_seed for e in agent.episodes], messages, waited

    seeds_a, a, waited_a = run(tmp_path / "blocking", False)
    seeds_b, b, waited_b = run(tmp_path / "background", True)
    assert seeds_a == seeds_b == [7, 8] and waited_a == 0
    for ea, eb in zip(a, b, strict=True):
        assert len(ea) == len(eb) > 50
        assert ea == eb
    assert waited_b >= 1  # what the test is about: the background run ticked while world 8 was built
