"""Bad arguments: one line on stderr naming the bad value, exit 2 (usage) or 1 (runtime), no traceback
(README, "Errors and exit codes"); and outputs that say what they measured."""

import argparse
import json
import logging
import re
import subprocess
import sys
from pathlib import Path

import pytest

from cropnav.dashboard import cli
from cropnav.planner import cli_args

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("bad")
    (root / "junk.pt").write_bytes(bytes(range(256)) * 16)  # a random file renamed .pt
    (root / "empty").mkdir()
    (root / "ds").mkdir()  # passes the cheap "is a data set" check; nothing here reads further
    (root / "ds" / "index.json").write_text("{}")
    return root


def _fill(argv, root):
    return [a.replace("{R}", str(root)) for a in argv]


# (command line, exit status, what the one line must name); {R} is the fixture folder
BAD = [
    (["eval", "offline", "--data", "{R}/ds", "--models", "{R}/junk.pt"], 2, "junk.pt"),
    (["eval", "offline", "--data", "{R}/ds", "--models", "{R}/none.pt"], 2, "none.pt"),
    (["eval", "offline", "--data", "{R}/empty", "--models", "{R}/junk.pt"], 2, "empty"),
    (["eval", "offline", "--data", "{R}/ds", "--models", "x.pt", "--repeats", "0"], 2, "'0'"),
    (["eval", "offline", "--data", "{R}/ds", "--models", "x.pt", "--max-samples", "train=-3"], 2, "train=-3"),
    (["eval", "offline", "--data", "{R}/ds", "--models", "x.pt", "--max-samples", "tests=5"], 2, "tests=5"),
    (["eval", "offline", "--data", "{R}/ds", "--models", "x.pt", "--max-samples", "val=2.5"], 2, "val=2.5"),
    (["train", "--data", "{R}/ds", "--out", "{R}/run", "--set", "hidden"], 2, "'hidden'"),
    (["train", "--data", "{R}/ds", "--out", "{R}/run", "--augment", "=0.3"], 2, "'=0.3'"),
    (["eval", "nav", "--planner", "x={R}/junk.pt", "--out", ""], 2, "junk.pt"),
    (["eval", "nav", "--distance", "nan"], 2, "'nan'"),
    (["eval", "nav", "--distance", "0"], 2, "'0'"),
    (["eval", "nav", "--distance", "-5"], 2, "'-5'"),
    (["eval", "nav", "--trials", "-1"], 2, "'-1'"),
    (["eval", "nav", "--distance", "3", "--trials", "1", "2"], 2, "--trials"),
    (["eval", "nav", "--cost-weights", "speed=3"], 2, "speed=3"),
    (["eval", "nav", "--jobs", "0"], 2, "'0'"),
    (["eval", "nav", "--resume", "--planner", "bicycle"], 2, "--resume"),
    (["eval", "what"], 2, "'what'"),
    (["agent", "--model", "{R}/junk.pt", "--log-level", "ERROR", "--threads", "0"], 1, "junk.pt"),
    (["agent", "--listen", "tcp/127.0.0.1:99999"], 2, "99999"),
    (["agent", "--listen", "foo:bar"], 2, "foo:bar"),
    (["agent", "--deadman", "-1"], 2, "'-1'"),
    (["agent", "--cost-weights", "goal"], 2, "goal"),
    (["agent", "--log-level", "loud"], 2, "LOUD"),
    (["train", "--data", "{R}/missing", "--out", "{R}/run"], 2, "missing"),
    (["train", "--data", "{R}/empty", "--out", "{R}/run"], 2, "empty"),
    (["train", "--data", "{R}/ds", "--out", "{R}/run", "--device", "toaster"], 2, "toaster"),
    (["train", "--data", "{R}/ds", "--out", "{R}/run", "--batch-size", "0"], 2, "'0'"),
    (["train", "--data", "{R}/ds", "--out", "{R}/run", "--epochs", "-1"], 2, "'-1'"),
    (["train", "--data", "{R}/ds", "--out", "{R}/run", "--epochs", "x"], 2, "'x'"),
    (["train", "--data", "{R}/ds", "--out", "{R}/run", "--time-budget", "-1"], 2, "'-1'"),
    (["train", "--data", "{R}/ds", "--out", "{R}/run", "--lr", "inf"], 2, "'inf'"),
    (["train", "--data", "{R}/ds", "--out", "{R}/run", "--val-fraction", "1"], 2, "'1'"),
    (["train", "--data", "{R}/ds", "--out", "{R}/run", "--model", "nope"], 2, "'nope'"),
    (["train", "--data", "{R}/ds"], 2, "--out"),
    (["collect", "--jobs", "0"], 2, "'0'"),
    (["collect", "--episodes", "0"], 2, "'0'"),
    (["collect", "--seconds", "inf"], 2, "'inf'"),
    (["collect", "--reverse-probability", "2"], 2, "'2'"),
    (["collect", "--min-hold", "3", "--max-hold", "1", "--out", "{R}/col"], 2, "min_hold"),
    (["dataset", "build", "{R}/empty", "-o", "{R}/ds2", "--width", "0"], 2, "'0'"),
    (["dataset", "build", "{R}/empty", "-o", "{R}/ds2", "--hold-after-termination", "31"], 2, "'31'"),
    (["dataset", "build", "{R}/empty", "-o", "{R}/ds2", "--test-episode", "first"], 2, "'first'"),
    (["dataset", "info", "{R}/missing"], 2, "missing"),
    (["dataset", "frobnicate"], 2, "'frobnicate'"),
    (["replay", "{R}/empty", "--port", "-1"], 2, "'-1'"),
    (["replay", "{R}/missing"], 2, "missing"),
    (["dashboard", "--port", "70000"], 2, "'70000'"),
    (["dashboard", "--connect", "foo"], 2, "'foo'"),
    (["dashboard", "--viser-port", "x"], 2, "'x'"),
    (["demo", "--endpoint", "foo:bar"], 2, "foo:bar"),
    (["demo", "--agent-args", "--model 'unclosed"], 2, "--agent-args"),
    (["bench", "bus", "--seconds", "0"], 2, "'0'"),
    (["bench", "bus", "--endpoint", "tcp/localhost"], 2, "tcp/localhost"),
    (["bench", "sim", "--seconds", "-1"], 2, "'-1'"),
    (["bench", "terrain", "--speed", "nan"], 2, "'nan'"),
    (["bench", "offpath", "--worlds", "0"], 2, "'0'"),
    (["bench", "oracle", "--ks", "0"], 2, "'0'"),
    (["bench", "plan", "--ks", "0"], 2, "'0'"),
    (["bench", "plan", "--threads", "many"], 2, "'many'"),
    (["bench", "plan", "--set", "image_width"], 2, "'image_width'"),
    (["bench", "dashboard", "--clients", "0"], 2, "'0'"),
    (["bench", "replay", "--seeks", "-1"], 2, "'-1'"),
    (["bench", "replay", "--log", "{R}/missing.mcap"], 2, "missing.mcap"),
    (["bench", "nothing"], 2, "'nothing'"),
    (["fly"], 2, "'fly'"),
    (["--bogus"], 2, "--bogus"),
]


def _call(argv, capsys):
    try:
        code = cli.main(argv)
    except SystemExit as exc:  # argparse's exit
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize("argv,code,names", BAD, ids=[" ".join(a) for a, _, _ in BAD])
def test_a_bad_invocation_is_one_line_naming_the_value(argv, code, names, files, capsys, monkeypatch):
    monkeypatch.delenv(cli_args.DEBUG_ENV, raising=False)
    got, out, err = _call(_fill(argv, files), capsys)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert got == code, err
    assert "Traceback" not in err and len(lines) == 1, err
    assert names in lines[0] and "error:" in lines[0], lines[0]


def test_help_shows_the_defaults(capsys):
    for argv, shown in (
        (["train", "--help"], "(default: 32)"),
        (["eval", "nav", "--help"], "s (default: 20.0)"),
        (["collect", "--help"], "(default: 0.05)"),
        (["bench", "oracle", "--help"], "(default: 2)"),
        (["replay", "--help"], "(default: warning)"),
        (["agent", "--help"], "(default: INFO)"),
    ):
        code, out, _ = _call(argv, capsys)
        assert code == 0 and shown in " ".join(out.split()) and "--debug" in out, argv


def test_an_uncaught_failure_is_one_line_and_exit_1_unless_debug(capsys, monkeypatch):
    monkeypatch.delenv(cli_args.DEBUG_ENV, raising=False)

    def boom(argv):
        raise KeyError("model")

    assert cli_args.run_main(boom, [], prog="cropnav x") == 1
    err = capsys.readouterr().err
    assert err.strip() == "cropnav x: error: KeyError: 'model' (--debug shows the traceback)"

    def multi(argv):
        raise RuntimeError("collection failed:\nworker 0:\nTraceback ...")

    assert cli_args.run_main(multi, [], prog="cropnav x") == 1
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    monkeypatch.setenv(cli_args.DEBUG_ENV, "1")
    with pytest.raises(KeyError):
        cli_args.run_main(boom, [], prog="cropnav x")


def test_argument_types():
    kv = cli_args.key_values
    assert kv(["a=1", "b=[18, 36]", "c=mobilenet", "d=true"]) == {"a": 1, "b": [18, 36], "c": "mobilenet", "d": True}
    for bad in (["a"], ["=1"]):
        with pytest.raises(ValueError, match=repr(bad[0])):
            kv(bad)
    with pytest.raises(ValueError, match="'c=1' is not SPLIT=N"):
        kv(["c=1"], keys=("train", "val"), expect="SPLIT=N")
    with pytest.raises(ValueError, match="'wide' is not a number"):
        kv(["w=wide"], strict=True)
    assert cli_args.positive_int("3") == 3 and cli_args.nonnegative_int("0") == 0
    assert cli_args.port("8080") == 8080 and cli_args.any_port("0") == 0
    assert cli_args.endpoint("tcp/127.0.0.1:7447") == "tcp/127.0.0.1:7447"
    assert cli_args.endpoint("tcp/[::1]:7447") and cli_args.endpoint("unixsock-stream//tmp/zenoh.sock")
    for fn, bad in (
        (cli_args.positive_int, "0"),
        (cli_args.positive_int, "1.5"),
        (cli_args.nonnegative_int, "-1"),
        (cli_args.positive_float, "0"),
        (cli_args.finite_float, "nan"),
        (cli_args.finite_float, "-inf"),
        (cli_args.nonnegative_float, "-0.1"),
        (cli_args.probability, "1.01"),
        (cli_args.port, "0"),
        (cli_args.any_port, "65536"),
        (cli_args.endpoint, "127.0.0.1:7447"),
        (cli_args.endpoint, "tcp/127.0.0.1"),
        (cli_args.endpoint, "tcp/:7447"),
    ):
        with pytest.raises(argparse.ArgumentTypeError, match=re.escape(repr(bad))):
            fn(bad)


def _sub(*args, env=None):
    import os

    return subprocess.run(
        [sys.executable, *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
        env={**os.environ, "MUJOCO_GL": "egl", **(env or {})},
    )


def test_end_to_end_one_line_and_debug_shows_the_traceback(tmp_path):
    # through the `cropnav` entry point: a usage error, and a runtime failure (a missing --merge file)
    r = _sub("-m", "cropnav.dashboard.cli", "eval", "nav", "--distance", "nan")
    assert r.returncode == 2 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    merge = ["eval", "nav", "--merge", str(tmp_path / "missing.json"), "--out", ""]
    r = _sub("-m", "cropnav.dashboard.cli", *merge)
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.strip().splitlines() == [r.stderr.strip()] and "missing.json" in r.stderr
    r = _sub("-m", "cropnav.dashboard.cli", "--debug", *merge)
    assert r.returncode == 1 and "Traceback" in r.stderr and "FileNotFoundError" in r.stderr
    # a module run directly (python -m) keeps the rule
    r = _sub("-m", "cropnav.planner.train", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "run"))
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "missing" in r.stderr, r.stderr


# --- honest output ------------------------------------------------------------------------------


def test_train_ends_with_the_model_path_and_its_validation_figures(tmp_path, capsys):
    from planner_synthetic import write_synthetic_dataset

    from cropnav.planner.train import main

    ds = write_synthetic_dataset(tmp_path / "ds", episodes=2, duration=12.0)
    run = tmp_path / "run"
    assert (
        main(
            [
                "--model",
                "badgr_original",
                "--data",
                str(ds),
                "--out",
                str(run),
                "--epochs",
                "1",
                "--batch-size",
                "8",
                "--max-steps",
                "1",
                "--no-progress",
                "--threads",
                "1",
                "--set",
                "hidden=16",
                "image_embed=16",
                "state_embed=8",
                "action_embed=8",
                "head_hidden=16",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out.strip().splitlines()
    assert out[-1].startswith(f"model: {run / 'model.pt'} (badgr_original, epoch 1 of 1, the best on validation")
    val = [ln for ln in out if ln.split()[0] == "val"]
    assert len(val) == 1 and "pos" in val[0] and "bump" in val[0]
    assert json.loads((run / "eval.json").read_text())["val"]["pos"] >= 0


def test_stopping_navigate_after_arrival_is_not_warned_as_a_failure(caplog):
    from fake_driver import FakeDriver

    from cropnav.planner.bicycle import KinematicBicycle
    from cropnav.planner.sampler import SamplerConfig
    from cropnav.robot_agent.agent import Agent, AgentConfig
    from cropnav.robot_agent.navigation import NavigationConfig, NavigationPlanner

    planner = NavigationPlanner(
        KinematicBicycle(wheelbase=0.5), config=NavigationConfig(samples=SamplerConfig(num_samples=16)), name="bicycle"
    )
    agent = Agent(FakeDriver(), config=AgentConfig(), planner=planner)
    agent.step()
    agent.set_goal((10.0, 0.0, 0.0))
    agent.set_mode("navigate")
    agent.step()
    with caplog.at_level(logging.INFO, logger="cropnav.robot_agent.agent"):
        agent.set_mode("idle")  # what eval nav does once the true position has arrived
    assert agent.navigation.outcome == "cancelled"
    ended = [r for r in caplog.records if "navigate ended" in r.getMessage()]
    assert ended and all(r.levelno < logging.WARNING for r in ended)
    agent.close()


def test_bench_verdicts_say_what_they_measured_and_too_short_is_not_a_no():
    from cropnav.dashboard.bench import latency_verdict
    from cropnav.robot_agent.sim.terrain_check import verdict as terrain_verdict
    from cropnav.robot_agent.wire.bench import verdict as bus_verdict

    line, code = terrain_verdict({"straw": [0.1] * 3, "root": [], "ditch": [2.0] * 8}, seconds=2, speed=1.5)
    assert code == 0 and "too short to judge" in line and "NO" not in line and "2 s per lane" in line
    line, code = terrain_verdict({"straw": [0.1] * 9, "root": [0.2] * 5, "ditch": [2.0] * 8}, seconds=10, speed=1.5)
    assert code == 1 and ": NO (" in line and "root 2.0x" in line and "straw 9, root 5, ditch 8 windows" in line
    line, code = terrain_verdict({"straw": [0.1] * 9, "root": [6.0] * 5, "ditch": [2.0] * 8}, seconds=10, speed=1.5)
    assert code == 0 and ": yes (" in line
    line, met = latency_verdict(42.0, paints=180, clients=1, seconds=20.0)
    assert met is True and "with 1 browser over 20 s" in line and "3 browsers" in line  # the target's, not the run's
    line, met = latency_verdict(42.0, paints=180, clients=3, seconds=20.0)
    assert met is True and "with 3 browsers over 20 s" in line and "the target is for" not in line
    line, met = latency_verdict(float("nan"), paints=0, clients=3, seconds=0.5)
    assert met is None and "too short to judge" in line
    line, code = bus_verdict(True, seconds=0.5, frames=5, imu=50)
    assert code == 0 and "too short to judge" in line and "0.5 s" in line
    line, code = bus_verdict(False, seconds=10, frames=100, imu=1000)
    assert code == 1 and "MISSED" in line and "10 s streamed, 100 frames" in line
