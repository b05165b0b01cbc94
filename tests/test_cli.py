"""The `cropnav` command lists what exists and dispatches to it."""

import re
import subprocess
import sys

from cropnav.dashboard import cli


def run(*args):
    return subprocess.run(
        [sys.executable, "-m", "cropnav.dashboard.cli", *args], capture_output=True, text=True, timeout=60
    )


def test_help_lists_existing_commands_only():
    out = run("--help")
    assert out.returncode == 0
    assert "bench" in out.stdout
    for name in cli.COMMANDS:
        listed = re.search(rf"^\s+{name}\b", out.stdout, re.M) is not None
        assert listed == (name in cli._available(cli.COMMANDS)), name


def test_bench_lists_benchmarks_and_dispatches():
    out = run("bench")
    assert out.returncode == 0 and "bus" in out.stdout
    out = run("bench", "bus", "--help")
    assert out.returncode == 0 and "--seconds" in out.stdout


def test_unknown_command_is_an_error():
    assert run("fly").returncode == 2
    assert run("bench", "nothing").returncode == 2
