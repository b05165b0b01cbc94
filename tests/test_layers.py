"""Imports point down only: planner <- robot_agent <- dashboard."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# package -> packages it must never import
FORBIDDEN = {"planner": ("robot_agent", "dashboard"), "robot_agent": ("dashboard",)}
# the dashboard reaches the robot only through the wire interface (and the
# reading dataclasses the wire builders take); it never drives an Agent itself
DASHBOARD_ALLOWED = ("robot_agent.wire", "robot_agent.driver")


def imports(path: Path):
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.lineno, node.module


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_lower_layers_never_import_upper_ones(package):
    bad = [
        f"{path.relative_to(ROOT)}:{line} imports {name}"
        for path in (ROOT / package).rglob("*.py")
        for line, name in imports(path)
        if name.split(".")[0] in FORBIDDEN[package]
    ]
    assert not bad, "\n".join(bad)


def test_dashboard_talks_to_the_robot_only_through_the_wire():
    bad = [
        f"{path.relative_to(ROOT)}:{line} imports {name}"
        for path in (ROOT / "dashboard").rglob("*.py")
        if path.name != "cli.py"  # the command line reaches every layer by design
        for line, name in imports(path)
        if name.startswith("robot_agent") and not name.startswith(DASHBOARD_ALLOWED)
    ]
    assert not bad, "\n".join(bad)
