"""Collection and evaluation as Ray tasks (robot_agent/ray_tasks.py) on a local cluster of 2 CPUs on
loopback: the same outputs as a --jobs run, a lost or failing task retried once and then reported,
nothing listening beyond 127.0.0.1."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from cropnav.robot_agent import ray_tasks
from cropnav.robot_agent.wire import LogReader

TESTS = Path(__file__).resolve().parent
# not imported here: --ray local must be the first to import ray, to keep it on loopback
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="ray is not installed"),
]


@pytest.fixture(scope="module")
def session():
    """One local cluster (2 CPUs, loopback) for the module; its workers import tests/ helpers."""
    old = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join([str(TESTS), *([old] if old else [])])
    try:
        with ray_tasks.cluster("local", local_cpus=2) as ray:
            yield ray
    finally:
        if old is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = old


def _descendants(pid: int) -> set[int]:
    parent: dict[int, int] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parent[int(stat.parent.name)] = int(fields[1])
    out, grew = {pid}, True
    while grew:
        more = {p for p, pp in parent.items() if pp in out} - out
        out |= more
        grew = bool(more)
    return out


def test_a_local_cluster_listens_on_loopback_only(session):
    import re

    assert session.cluster_resources()["CPU"] == 2
    ours = _descendants(os.getpid())
    listening = subprocess.run(["ss", "-H", "-ltnup"], capture_output=True, text=True, check=True).stdout
    seen = []
    for line in listening.splitlines():
        pids = {int(p) for p in re.findall(r"pid=(\d+)", line)}
        if pids & ours:
            local = line.split()[4]
            seen.append(local)
            assert re.match(r"^(127\.0\.0\.1|\[::ffff:127\.0\.0\.1\]|\[::1\]):\d+$", local), line
    assert len(seen) >= 3  # the GCS, the raylet and this driver's worker at least: the check saw the cluster


def test_tasks_stream_are_retried_once_and_what_fails_again_is_reported(session, tmp_path):
    import ray_helpers

    results, emitted, statuses = {}, [], []
    failures = ray_tasks.run(
        ray_helpers.doubled,
        [("a", (1,)), ("b", (2,))],
        resources=ray_tasks.Resources(cpus=1, memory_mb=64),
        on_result=results.__setitem__,
        on_emit=lambda k, item: emitted.append((k, item)),
        on_status=statuses.append,
        shared_dir=tmp_path,
    )
    assert failures == [] and results == {"a": 2, "b": 4}
    assert sorted(emitted) == [("a", ("saw", 1)), ("b", ("saw", 2))]
    assert statuses[-1] == ray_tasks.Status(done=2, running=0, failed=0, retried=0, total=2)
    assert list(tmp_path.iterdir()) == []  # the shared-folder check leaves nothing behind

    marker = tmp_path / "died"
    results.clear()
    failures = ray_tasks.run(
        ray_helpers.lost_once,
        [("lost", (str(marker), 5))],
        resources=ray_tasks.Resources(cpus=1),
        on_result=results.__setitem__,
        on_status=statuses.append,
    )
    assert failures == [] and results == {"lost": 10} and marker.exists()  # the worker died, the retry ran
    assert statuses[-1].retried == 1 and statuses[-1].done == 1

    failures = ray_tasks.run(
        ray_helpers.always_raises,
        [("bad", ())],
        resources=ray_tasks.Resources(cpus=1),
        on_result=results.__setitem__,
        on_status=statuses.append,
    )
    assert failures == [ray_tasks.Failure(key="bad", attempts=2, error="ValueError: no such world")]
    assert statuses[-1] == ray_tasks.Status(done=0, running=0, failed=1, retried=1, total=1)


COLLECT = [
    "--episodes",
    "4",
    "--episodes-per-world",
    "2",
    "--seconds",
    "1.5",
    "--world-seed",
    "5",
    "--no-progress",
]


def _episodes(folder: Path) -> list[dict]:
    index = json.loads((folder / "index.json").read_text())
    assert index["complete"]
    return index["episodes"]


def _messages(path: Path) -> list:
    # not the agent's status: it counts the episodes its process ran and its tick rate in wall time
    return [(m.topic, m.log_time, m.data) for m in LogReader(path).messages() if m.topic != "/raicart/status"]


def test_collect_on_ray_writes_the_episodes_a_jobs_run_writes(session, tmp_path):
    from cropnav.robot_agent.collect import collect, main

    jobs, on_ray = tmp_path / "jobs", tmp_path / "run"
    common = dict(episodes=4, episodes_per_world=2, seconds=1.5, world_seed=5, progress=False)
    common.update(driver="fake_driver:FakeDriver", stamp_epoch=1.8e9)  # one epoch: the same stamps
    collect(on_ray, jobs=2, **common)
    on_ray.rename(jobs)  # one folder for both: the status messages name the file they record to
    collect(on_ray, ray="local", **common)
    a, b = _episodes(jobs), _episodes(on_ray)
    assert [e["world_seed"] for e in b] == [5, 5, 6, 6]
    # the whole episode table (files, seeds, durations, frames, messages, how each ended), but for the
    # size: the start metadata holds the wall time (started_at)
    assert [{**e, "bytes": 0} for e in a] == [{**e, "bytes": 0} for e in b]
    for e in a:  # and every message of every file, byte for byte
        assert len(_messages(on_ray / e["file"])) > 200
        assert _messages(jobs / e["file"]) == _messages(on_ray / e["file"])
    assert json.loads((on_ray / "index.json").read_text())["ray"] == "local"
    assert "failed" not in json.loads((on_ray / "index.json").read_text())
    assert not list(on_ray.glob(".ray-shared-*"))  # the shared-folder check leaves nothing behind
    # the command line takes the same route
    assert main([*COLLECT, "--driver", "fake_driver:FakeDriver", "--out", str(tmp_path / "cli"), "--ray", "local"]) == 0
    assert [e["world_seed"] for e in _episodes(tmp_path / "cli")] == [5, 5, 6, 6]


def test_a_world_that_fails_twice_is_reported_and_the_others_are_kept(session, tmp_path, capsys):
    from cropnav.robot_agent.collect import main

    out = tmp_path / "run"
    args = [*COLLECT, "--episodes", "6", "--driver", "ray_helpers:NoWorldSeven", "--out", str(out)]
    assert main([*args, "--ray", "local"]) == 1
    assert "world 7: RuntimeError: world 7 cannot be built" in capsys.readouterr().err
    index = json.loads((out / "index.json").read_text())
    assert not index["complete"] and [e["world_seed"] for e in index["episodes"]] == [5, 5, 6, 6]
    assert index["failed"] == [
        {"task": "world 7", "episodes": [4, 5], "attempts": 2, "error": "RuntimeError: world 7 cannot be built"}
    ]


def test_collect_joins_a_running_cluster_by_its_address(session, tmp_path):
    address = session.get_runtime_context().gcs_address
    out = tmp_path / "run"
    env = dict(os.environ, RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0", RAY_USAGE_STATS_ENABLED="0")
    done = subprocess.run(
        [sys.executable, "-m", "cropnav.robot_agent.collect", *COLLECT, "--driver", "fake_driver:FakeDriver"]
        + ["--out", str(out), "--ray", address],
        capture_output=True,
        text=True,
        timeout=240,
        env=env,
        cwd=TESTS,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert "collected 4 episodes" in done.stdout
    assert [e["world_seed"] for e in _episodes(out)] == [5, 5, 6, 6]
    assert session.is_initialized()  # the command disconnected; the cluster it joined is still up


def test_eval_nav_on_ray_gives_the_rows_of_a_jobs_run(session, tmp_path, capsys):
    from cropnav.robot_agent.eval_nav import main

    base = ["--planner", "bicycle", "--distance", "3", "--trials", "2", "--world-seed", "3"]
    # a fixed delay: the measured plan time would make two runs of one trial differ
    base += ["--timeout-margin", "4", "--latency", "0.05", "--threads", "1", "--no-progress"]
    jobs, on_ray = tmp_path / "jobs" / "nav.md", tmp_path / "ray" / "nav.md"
    assert main([*base, "--jobs", "2", "--out", str(jobs)]) == 0
    assert main([*base, "--ray", "local", "--record-dir", str(tmp_path / "rec"), "--out", str(on_ray)]) == 0

    def rows(path: Path, suffix: str) -> list[dict]:
        text = path.with_suffix(suffix).read_text()
        found = json.loads(text)["rows"] if suffix == ".json" else [json.loads(x) for x in text.splitlines()]
        drop = ("wall_seconds", "latency_median_ms")  # wall-clock figures
        return sorted(({k: v for k, v in r.items() if k not in drop} for r in found), key=lambda r: r["world_seed"])

    assert [r["world_seed"] for r in rows(jobs, ".json")] == [3, 4]
    assert rows(jobs, ".json") == rows(on_ray, ".json") == rows(on_ray, ".rows.jsonl")
    assert "Ray tasks (--ray local)" in on_ray.read_text()
    assert len(list((tmp_path / "rec").glob("bicycle_3m_seed*/*.mcap"))) == 2  # the workers recorded each trial


def test_without_ray_the_command_says_so_in_one_line(tmp_path, monkeypatch, capsys):
    from cropnav.robot_agent.collect import main

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    with pytest.raises(RuntimeError, match="pip install 'cropnav\\[ray\\]'"), ray_tasks.cluster("auto"):
        pass
    out = tmp_path / "run"
    assert main([*COLLECT, "--driver", "fake_driver:FakeDriver", "--out", str(out), "--ray", "auto"]) == 1
    assert capsys.readouterr().err.strip() == f"cropnav collect: error: {ray_tasks.MISSING_RAY}"
