"""The wheel is the product: built from this tree, installed non-editable into
a fresh virtual environment, it serves the page and finds its weights and
message definitions as package data (importlib.resources), with no path into
this checkout."""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
import time
import venv
from pathlib import Path

import httpx
import pytest
from fake_agent import free_port

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]


def _run(*cmd, **kw) -> subprocess.CompletedProcess:
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, **kw)
    assert done.returncode == 0, f"{cmd[:3]}... exit {done.returncode}:\n{done.stderr[-3000:]}"
    return done


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("wheel")
    _run(sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp), str(ROOT))
    (wheel,) = tmp.glob("cropnav-*.whl")
    env_dir = tmp / "venv"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    py = env_dir / "bin" / "python"
    site = Path(_run(str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])").stdout.strip())
    # The dependencies (torch, mujoco, ...) come from this environment's
    # site-packages as a plain path: its .pth files, among them the editable
    # install of this checkout, are not processed, so only the wheel provides cropnav.
    deps = [p for p in sys.path if p.endswith("site-packages")] or [sysconfig.get_paths()["purelib"]]
    (site / "deps.pth").write_text("\n".join(deps) + "\n")
    _run(sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "--no-index", "-q", str(wheel))
    return env_dir, wheel


def test_the_wheel_holds_the_page_the_weights_and_the_messages(installed):
    import zipfile

    _, wheel = installed
    names = set(zipfile.ZipFile(wheel).namelist())
    # every data file the tree ships: the page, the weights, the sample frame, the ROS 2 interfaces
    data = [
        p
        for d in ("static", "planner/weights", "planner/samples", "robot_agent/wire/msg")
        for p in (ROOT / d).rglob("*")
        if p.is_file() and p.suffix not in (".py", ".pyc")
    ]
    assert len(data) > 20
    for path in data:
        rel = path.relative_to(ROOT).as_posix()
        assert f"cropnav/{rel}" in names, rel
    # every Python package of the tree is in the wheel
    for init in [
        *ROOT.glob("planner/**/__init__.py"),
        *ROOT.glob("robot_agent/**/__init__.py"),
        *ROOT.glob("dashboard/**/__init__.py"),
    ]:
        assert f"cropnav/{init.relative_to(ROOT)}" in names, init
    assert not any(n.startswith(("planner/", "robot_agent/", "dashboard/", "tests/")) for n in names)


def test_the_installed_wheel_imports_everything_from_itself(installed, tmp_path):
    env_dir, _ = installed
    code = (
        "import importlib, pkgutil, sys\n"
        "import cropnav.planner, cropnav.robot_agent, cropnav.dashboard\n"
        "for pkg in (cropnav.planner, cropnav.robot_agent, cropnav.dashboard):\n"
        "    for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + '.'):\n"
        "        mod = importlib.import_module(m.name)\n"
        "        assert '/site-packages/cropnav/' in (mod.__file__ or ''), (m.name, mod.__file__)\n"
        "from cropnav.planner import load_model\n"
        "print(type(load_model('crop_lstm')).__name__)\n"
    )
    out = _run(
        str(env_dir / "bin" / "python"),
        "-c",
        code,
        cwd=tmp_path,
        env=dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONPATH=""),
    )
    assert out.stdout.strip().splitlines()[-1] == "CropLSTM"


def test_the_installed_command_serves_the_page(installed, tmp_path):
    env_dir, _ = installed
    port = free_port()
    proc = subprocess.Popen(
        [str(env_dir / "bin" / "cropnav"), "dashboard", "--port", str(port), "--no-scene"],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=dict(os.environ, PYTHONPATH=""),
    )
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                page = httpx.get(f"http://127.0.0.1:{port}/", timeout=2)
                break
            except httpx.HTTPError:
                assert proc.poll() is None, proc.stdout.read()
                assert time.monotonic() < deadline, "the installed dashboard did not answer"
                time.sleep(0.3)
        assert page.status_code == 200
        assert page.text == (ROOT / "static" / "index.html").read_text()
        js = httpx.get(f"http://127.0.0.1:{port}/static/app.js", timeout=5)
        assert js.status_code == 200 and js.text == (ROOT / "static" / "app.js").read_text()
    finally:
        proc.terminate()
        proc.wait(timeout=20)
