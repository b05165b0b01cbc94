"""Imports point down only: planner <- robot_agent <- dashboard; no import cycles between modules;
one log reader."""

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# package -> packages it must never import
FORBIDDEN = {"planner": ("robot_agent", "dashboard"), "robot_agent": ("dashboard",)}
# the dashboard reaches the robot only through the wire interface (and the
# reading dataclasses the wire builders take); it never drives an Agent itself
DASHBOARD_ALLOWED = ("robot_agent.wire", "robot_agent.driver")
NAMESPACE = "cropnav."  # installed, the folders are cropnav.planner, cropnav.robot_agent, ...


def _package(path: Path) -> list[str]:
    # the package a relative import starts from: a module's own package; for __init__.py, itself
    return list(path.relative_to(ROOT).parts[:-1])


def absolute(path: Path, node: ast.ImportFrom) -> str:
    """The module a `from ... import` names, relative levels resolved, without the cropnav namespace."""
    if node.level:
        base = _package(path)
        # levels above the top folder climb into the cropnav namespace: `from ..planner import x`
        base = base[: max(len(base) - (node.level - 1), 0)]
        mod = ".".join(base + ([node.module] if node.module else []))
    else:
        mod = node.module or ""
    return mod.removeprefix(NAMESPACE)


def imports(path: Path):
    """(line, module) of every import in the file, absolute and without the namespace."""
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name.removeprefix(NAMESPACE)
        elif isinstance(node, ast.ImportFrom):
            yield node.lineno, absolute(path, node)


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


# --- import cycles ----------------------------------------------------------------------

PACKAGES = ("planner", "robot_agent", "dashboard")
# Cycles tolerated for now, each one strongly connected component exactly, with a comment
# saying who removes it; any other cycle fails the test, and so does an entry that is gone.
# Empty: those at 687f4b6 (robot_agent.agent <-> collect, navigation <-> oracle, planner.models
# <-> planning <-> bench_plan) are being removed in #12 item 4 and are gone from the tree.
KNOWN_CYCLES: set[frozenset[str]] = set()


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _type_checking_only(tree: ast.AST) -> set[int]:
    # ids of import nodes under `if TYPE_CHECKING:`: never run, so no cycle at import time
    skip = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skip |= {id(n) for stmt in node.body for n in ast.walk(stmt)}
    return skip


def module_imports(path: Path, modules: set[str]) -> set[str]:
    """Modules of ``modules`` that the file imports, anywhere in it (function-local
    imports too: they run whenever the function does, and a cycle through one is
    still a cycle in the design), relative imports resolved."""
    name = module_name(path)
    tree = ast.parse(path.read_text(), filename=str(path))
    skip = _type_checking_only(tree)
    out = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            targets = [a.name.removeprefix(NAMESPACE) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            mod = absolute(path, node)
            # `from pkg import sub` imports the submodule pkg.sub
            targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in modules else mod for a in node.names]
        else:
            continue
        for t in targets:
            # `import a.b.c` names a.b.c; the nearest module we know
            while t and t not in modules:
                t = t.rpartition(".")[0]
            if t and t != name:
                out.add(t)
    return out


def import_graph() -> dict[str, set[str]]:
    files = {module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}
    modules = set(files)
    return {name: module_imports(path, modules) for name, path in files.items()}


def strongly_connected(graph: dict[str, set[str]]) -> list[frozenset[str]]:
    """Tarjan's algorithm: the components of more than one module (the cycles)."""
    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[frozenset[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(frozenset(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_cycle_finder_finds_cycles_and_resolves_relative_imports(tmp_path, monkeypatch):
    pkg = tmp_path / "pkgx"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from .sub import b\n")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "b.py").write_text("def f():\n    from ..c import x\n")
    (pkg / "c.py").write_text(
        "import pkgx.a\nfrom typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from . import d\n"
    )
    (pkg / "d.py").write_text("from pkgx import c\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    monkeypatch.setattr(sys.modules[__name__], "PACKAGES", ("pkgx",))
    graph = import_graph()
    assert graph["pkgx.a"] == {"pkgx.sub.b"} and graph["pkgx.sub.b"] == {"pkgx.c"} and graph["pkgx.d"] == {"pkgx.c"}
    assert graph["pkgx.c"] == {"pkgx.a"}  # the TYPE_CHECKING import does not count
    assert strongly_connected(graph) == [frozenset({"pkgx.a", "pkgx.sub.b", "pkgx.c"})]


def test_no_import_cycles_between_modules():
    cycles = strongly_connected(import_graph())
    new = [sorted(c) for c in cycles if c not in KNOWN_CYCLES]
    assert not new, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in new)
    gone = [sorted(c) for c in KNOWN_CYCLES if c not in cycles]
    assert not gone, f"KNOWN_CYCLES lists cycles that are gone (or changed): {gone}; remove them from the list"


# --- one log reader -------------------------------------------------------------------


def test_only_the_wire_reads_and_writes_mcap():
    # robot_agent.wire._log is the one reader (and the recorder); everything else goes through it
    bad = [
        f"{path.relative_to(ROOT)}:{line} imports {name}"
        for pkg in (*PACKAGES, "docs")
        for path in (ROOT / pkg).rglob("*.py")
        if path != ROOT / "robot_agent" / "wire" / "_log.py"
        for line, name in imports(path)
        if name.split(".")[0] in ("mcap", "mcap_ros2")
    ]
    assert not bad, "\n".join(bad)
