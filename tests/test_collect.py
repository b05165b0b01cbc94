"""`cropnav collect`: lockstep collection into a folder of episodes and an index."""

import csv
import json
import subprocess
import sys

import pytest
from fake_driver import StuckAfterOneSecond

from cropnav.robot_agent.collect import collect, main
from cropnav.robot_agent.wire import LogReader


def _applied(path):
    log = LogReader(path)
    epoch = float(log.end_metadata["stamp_epoch_s"])  # stamps count from the run's start (each run its own)
    return [
        (round(m.log_time - epoch, 6), m.decode().drive.speed, m.decode().drive.steering_angle)
        for m in log.messages(topics=["raicart/cmd/applied"])
    ]


def test_collect_goes_on_after_terminations_and_indexes_every_episode(tmp_path):
    out = tmp_path / "run"
    result = collect(
        out, episodes=3, seconds=3.0, world_seed=20, episodes_per_world=1, driver=StuckAfterOneSecond, progress=False
    )
    index = json.loads((out / "index.json").read_text())
    assert index == result.index and index["complete"] and index["count"] == 3
    assert index["ended_by"] == {"stuck": 3}
    assert [e["file"] for e in index["episodes"]] == [f"episodes/ep_{i:05d}.mcap" for i in range(3)]
    assert [e["world_seed"] for e in index["episodes"]] == [20, 21, 22]
    for e in index["episodes"]:
        log = LogReader(out / e["file"])
        assert log.duration == pytest.approx(1.0) == pytest.approx(e["duration_s"])
        assert e["frames"] == 10 and log.end_metadata["ended_by"] == "stuck"
        assert {
            "/raicart/camera/color/compressed",
            "/raicart/imu",
            "/raicart/odom",
            "/raicart/cmd/applied",
            "/raicart/status",
            "/raicart/tf_static",
        } <= set(log.topics)
        for m in log.messages():
            m.decode()
    rows = list(csv.DictReader(open(out / "index.csv")))
    assert [r["ended_by"] for r in rows] == ["stuck"] * 3 and rows[0]["file"] == "episodes/ep_00000.mcap"
    assert index["limits"]["max_speed"] == 3.0 and index["commands"]["min_hold"] == 0.3
    assert result.sim_seconds == pytest.approx(3.0)


def test_cli_parallel_jobs_give_the_same_episodes_as_one(tmp_path, capsys):
    one, two = tmp_path / "one", tmp_path / "two"
    common = [
        "--episodes",
        "4",
        "--episodes-per-world",
        "2",
        "--seconds",
        "1.5",
        "--world-seed",
        "5",
        "--driver",
        "fake_driver:FakeDriver",
        "--no-progress",
    ]
    assert main([*common, "--out", str(one), "--jobs", "1"]) == 0
    assert main([*common, "--out", str(two), "--jobs", "2"]) == 0
    printed = capsys.readouterr().out
    assert "collected 4 episodes" in printed and "x real time" in printed
    a = json.loads((one / "index.json").read_text())
    b = json.loads((two / "index.json").read_text())
    assert b["jobs"] == 2 and a["ended_by"] == b["ended_by"] == {"time_limit": 4}
    assert [e["world_seed"] for e in b["episodes"]] == [5, 5, 6, 6]
    for ea, eb in zip(a["episodes"], b["episodes"], strict=True):
        assert ea["file"] == eb["file"] and ea["world_seed"] == eb["world_seed"]
        assert ea["duration_s"] == pytest.approx(1.5) and eb["duration_s"] == pytest.approx(1.5)
        assert _applied(one / ea["file"]) == _applied(two / eb["file"])  # seeded per episode, not per worker
    # the same folder again is refused unless --overwrite
    assert main([*common, "--out", str(one)]) == 2
    assert main([*common, "--out", str(one), "--overwrite", "--jobs", "1"]) == 0


def test_learning_v2_flags_reach_the_simulator(tmp_path):
    # --continue-after and --randomise-appearance bind the driver's options (docs/LEARNING.md)
    from cropnav.robot_agent import collect as collect_mod
    from cropnav.robot_agent.sim import SimDriver

    args = collect_mod.build_parser().parse_args(["--continue-after", "2.5", "--randomise-appearance"])
    factory = collect_mod._driver_factory(args)
    assert factory.func is SimDriver
    assert factory.keywords["termination_params"].continue_after == 2.5
    assert factory.keywords["appearance_ranges"] is not None
    plain = collect_mod.build_parser().parse_args([])
    assert collect_mod._driver_factory(plain) == collect_mod.DEFAULT_DRIVER
    bad = subprocess.run(
        [sys.executable, "-m", "cropnav.robot_agent.collect", "--continue-after", "-1"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and "--continue-after" in bad.stderr and "Traceback" not in bad.stderr
