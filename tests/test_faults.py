"""Faults as tests (issue #14 item 6): what the agent does when a part fails.

- the teleop client dies, freezes, or its bus link is cut: the deadman stops
  the car within 0.5 s; so does a `cropnav dashboard` process (over HTTPS
  with a token) killed or frozen while an operator drives through it;
- the agent restarts: the dashboard's API shows it again within 2 s;
- the camera stalls in navigate: the car stops (stale_camera);
- the model returns NaN: the car stops, the faults say why;
- the disk fills while recording: the recording stops with an error, earlier
  episodes stay intact, the agent drives on;
- kill -9 while recording: `cropnav logs recover FILE` writes a file that the
  standard mcap seeking reader reads to the last chunk.
"""

from __future__ import annotations

import dataclasses
import errno
import os
import signal
import ssl
import subprocess
import sys
import textwrap
import time

import httpx
import numpy as np
import pytest
import torch
from dashboard_under_test import BROWSER_A, take
from fake_agent import FakeAgent, free_port, running_dashboard
from fake_driver import FakeDriver
from wire_helpers import free_endpoint, wait_for

from cropnav.planner.bicycle import KinematicBicycle
from cropnav.robot_agent import logs_recover
from cropnav.robot_agent.agent import Agent, AgentConfig, status_message
from cropnav.robot_agent.modes import Mode
from cropnav.robot_agent.navigation import NavigationConfig, NavigationPlanner
from cropnav.robot_agent.wire import SERVICES, TOPICS, Bus, LogReader, Recorder, recording_request, set_mode_request

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# --- the teleop client dies, freezes, or loses its link -------------------------------

TELEOP_CLIENT = textwrap.dedent(
    """
    import sys, time
    from cropnav.robot_agent.wire import SERVICES, TOPICS, Bus, set_mode_request, teleop_message
    endpoint, how = sys.argv[1], sys.argv[2]
    bus = Bus(connect=[endpoint])
    assert bus.request(SERVICES.SET_MODE, set_mode_request("teleop", client="op"), timeout=5).ok
    pub = bus.publisher(TOPICS.CMD_TELEOP)
    seq = 0
    start = time.monotonic()
    while True:
        seq += 1
        pub.put(teleop_message(seq=seq, client="op", speed=1.0, steering=0.0, t=time.time()))
        if seq == 20:
            print("driving", flush=True)
        if how == "cut" and time.monotonic() - start > 3.0:
            bus.close()  # the link goes; the process lives on
            print("cut", time.monotonic(), flush=True)
            time.sleep(60)
        time.sleep(0.05)
    """
)


@pytest.mark.parametrize("how", ["kill", "freeze", "cut"])
def test_the_deadman_stops_the_car_when_the_teleop_client_dies_freezes_or_loses_its_link(how):
    endpoint = free_endpoint()
    agent = FakeAgent(endpoint, deadman=0.5).start()
    child = subprocess.Popen(
        [sys.executable, "-c", TELEOP_CLIENT, endpoint, how], stdout=subprocess.PIPE, text=True, cwd=ROOT
    )
    try:
        assert child.stdout.readline().strip() == "driving"
        assert wait_for(lambda: agent.agent.applied.speed > 0, 5)
        if how == "cut":
            line = child.stdout.readline().split()
            assert line[0] == "cut"
            gone = float(line[1])
        else:
            gone = time.monotonic()
            child.send_signal(signal.SIGKILL if how == "kill" else signal.SIGSTOP)
        _assert_deadman_stops(agent, gone, "the client went")
        assert agent.agent.mode is Mode.TELEOP
    finally:
        _end(child, agent)


def _assert_deadman_stops(agent: FakeAgent, gone: float, what: str) -> None:
    assert wait_for(lambda: agent.agent.applied.speed == 0.0, 3, 0.01)
    stopped = time.monotonic() - gone
    assert stopped <= 0.5 + 0.1, f"stopped {stopped:.2f} s after {what}"  # + one tick's phase
    assert wait_for(lambda: "deadman" in agent.agent.faults, 1)


def _end(process: subprocess.Popen, agent: FakeAgent) -> None:
    if process.poll() is None:
        process.send_signal(signal.SIGCONT)  # a frozen one too
        process.kill()
    process.wait()
    agent.close()


def _self_signed(folder) -> tuple[str, str]:
    """A certificate for 127.0.0.1 and its key (openssl, which .ci/setup installs)."""
    cert, key = str(folder / "cert.pem"), str(folder / "key.pem")
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", key, "-out", cert, "-days", "1"]
        + ["-subj", "/CN=127.0.0.1", "-addext", "subjectAltName=IP:127.0.0.1"],
        check=True,
        capture_output=True,
    )
    return cert, key


def _answers(http) -> bool:
    try:
        http.get("/api/state")
        return True
    except httpx.HTTPError:
        return False


@pytest.mark.parametrize("how", ["kill", "freeze"])
def test_the_deadman_stops_the_car_when_the_dashboard_process_dies_or_freezes_during_teleop(how, tmp_path):
    # the real `cropnav dashboard` process, served over HTTPS with a token (its TLS entrance checked on the way)
    endpoint = free_endpoint()
    agent = FakeAgent(endpoint, deadman=0.5).start()
    cert, key = _self_signed(tmp_path)
    port, token = free_port(), "fault-test-token-0123456789abcdef"
    command = [sys.executable, "-m", "cropnav.dashboard.cli", "dashboard", "--connect", endpoint]
    command += ["--port", str(port), "--no-scene", "--token", token, "--tls-cert", cert, "--tls-key", key]
    dashboard = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        with httpx.Client(
            base_url=f"https://127.0.0.1:{port}", verify=ssl.create_default_context(cafile=cert), timeout=5
        ) as http:
            assert wait_for(lambda: _answers(http), 30), "the dashboard did not serve HTTPS"
            assert http.get("/api/state").status_code == 401  # the token, over TLS too
            auth = {**BROWSER_A, "Authorization": f"Bearer {token}"}

            def verified() -> bool:
                s = http.get("/api/state", headers=auth).json()
                return s["identity"]["state"] == "verified" and s["status"] is not None

            assert wait_for(verified, 15), "the dashboard never verified the agent"
            h = take(http, auth)
            assert http.post("/api/mode", json={"mode": "teleop"}, headers=h).status_code == 200
            seq, until = 0, time.monotonic() + 10
            while agent.agent.applied.speed <= 0 and time.monotonic() < until:
                seq += 1
                r = http.post("/api/teleop", json={"seq": seq, "speed": 1.0, "steering": 0.0}, headers=h)
                assert r.status_code == 200, r.text
                time.sleep(0.05)
            assert agent.agent.applied.speed > 0, "teleop through the dashboard never drove"
            seq += 1
            assert http.post("/api/teleop", json={"seq": seq, "speed": 1.0, "steering": 0.0}, headers=h).is_success
        gone = time.monotonic()
        dashboard.send_signal(signal.SIGKILL if how == "kill" else signal.SIGSTOP)
        _assert_deadman_stops(agent, gone, f"the dashboard's {how}")
    finally:
        _end(dashboard, agent)


def test_the_dashboard_shows_a_restarted_agent_within_2s():
    endpoint = free_endpoint()
    first = FakeAgent(endpoint).start()
    with running_dashboard(endpoint) as (base, _app), httpx.Client(base_url=base, timeout=5) as http:
        assert http.get("/api/state").json()["agent_age"] < 1.0
        first.close()
        assert wait_for(lambda: (http.get("/api/state").json()["agent_age"] or 0) > 2.0, 10)
        restarted = time.monotonic()
        second = FakeAgent(endpoint).start()
        try:
            assert wait_for(lambda: (http.get("/api/state").json()["agent_age"] or 9) < 0.6, 5, 0.05)
            shown = time.monotonic() - restarted
            assert shown <= 2.0, f"the page saw the restarted agent after {shown:.2f} s"
        finally:
            second.close()


# --- navigate: the camera stalls, the model returns NaN ---------------------------------


class NaNBicycle(KinematicBicycle):
    """A model gone bad: every prediction NaN."""

    def rollout(self, encoding, actions):
        pred = super().rollout(encoding, actions)
        nan = float("nan")
        pred.positions = torch.full_like(pred.positions, nan)
        pred.dp = torch.full_like(pred.dp, nan)
        pred.bump = torch.full_like(pred.bump, nan)
        return pred


def _navigating(model, **cfg):
    driver = FakeDriver()
    samples = dataclasses.replace(NavigationConfig().samples, num_samples=64)
    planner = NavigationPlanner(model, config=NavigationConfig(budget_share=None, samples=samples), name="test")
    agent = Agent(driver, config=AgentConfig(**cfg), planner=planner)
    agent.step()
    assert agent.set_goal((20.0, 0.0, 0.0)).ok and agent.set_mode("navigate").ok
    return agent, driver


@pytest.mark.parametrize("background", [False, True])
def test_a_model_that_returns_nan_stops_the_car_and_says_why(background):
    agent, driver = _navigating(NaNBicycle(), plan_in_background=background)
    deadline = time.monotonic() + 20
    while agent.planner_errors == 0:
        assert agent.step().speed == 0.0
        time.sleep(0.005 if background else 0)
        assert time.monotonic() < deadline
    for _ in range(10):
        assert agent.step().speed == 0.0
    s = status_message(agent, driver.time)
    assert "planner_error" in s.faults and "model_non_finite" in s.faults
    assert agent.mode is Mode.NAVIGATE and driver.v == 0.0
    agent.close()


def test_the_camera_stalling_in_navigate_stops_the_car_with_background_planning():
    agent, driver = _navigating(KinematicBicycle(), plan_in_background=True)
    deadline = time.monotonic() + 20
    while agent.step().speed == 0.0:  # the first plan, on the worker thread
        time.sleep(0.005)
        assert time.monotonic() < deadline
    for _ in range(5):
        agent.step()
    assert driver.command.speed > 0
    driver.camera_on = False
    lost = driver.time
    speeds = [(driver.time, agent.step().speed) for _ in range(10)]
    moving = [t for t, s in speeds if s > 0]
    assert not moving or max(moving) + 0.1 <= lost + 0.5 + 1e-6  # no tick drives past 0.5 s after the frame
    assert speeds[-1][1] == 0.0 and "stale_camera" in agent.faults and agent.mode is Mode.NAVIGATE
    agent.close()


# --- recording: the disk fills, the agent is killed -------------------------------------


def test_a_full_disk_stops_the_recording_with_an_error_and_earlier_episodes_stay_intact(tmp_path, monkeypatch):
    driver = FakeDriver()
    agent = Agent(driver, config=AgentConfig(record_dir=tmp_path))
    assert agent.start_recording("first").ok
    for _ in range(15):
        agent.step()
    assert agent.stop_recording().ok
    first = agent.episodes[0]
    assert agent.start_recording("second").ok
    for _ in range(5):
        agent.step()
    real = Recorder.write_raw

    def full(self, *a, **kw):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(Recorder, "write_raw", full)
    agent.step()  # the first write that does not fit
    monkeypatch.setattr(Recorder, "write_raw", real)
    assert not agent.recording
    fault = f"recording_failed:{os.strerror(errno.ENOSPC)}"
    for _ in range(3):
        agent.step()  # it drives on, and says why the recording stopped
    assert fault in agent.faults and fault in status_message(agent, driver.time).faults
    ended = [e.ended_by for e in agent.episodes]
    assert ended[0] == "operator"
    # the earlier episode is intact: indexed and complete
    r = LogReader(first.file)
    assert not r.truncated and r.message_count == first.messages and r.end_metadata["ended_by"] == "operator"
    # the next recording starts afresh and clears the fault
    assert agent.start_recording("third").ok
    agent.step()
    assert fault not in agent.faults
    agent.close()


def test_a_full_disk_in_collect_mode_goes_idle(tmp_path, monkeypatch):
    driver = FakeDriver()
    agent = Agent(driver, config=AgentConfig(record_dir=tmp_path))
    assert agent.set_mode("collect").ok
    agent.step()
    monkeypatch.setattr(Recorder, "write_raw", lambda *a, **kw: (_ for _ in ()).throw(OSError(errno.ENOSPC, "full")))
    agent.step()
    assert agent.mode is Mode.IDLE and not agent.recording and driver.command.speed == 0.0
    assert "recording_failed:full" in agent.faults
    agent.close()


def test_kill_9_while_recording_then_logs_recover_gives_a_file_the_mcap_seeking_reader_reads(tmp_path):
    from mcap.reader import make_reader

    endpoint = free_endpoint()
    cmd = [sys.executable, "-m", "cropnav.robot_agent.agent_main", "--driver", "synthetic"]
    cmd += ["--listen", endpoint, "--record-dir", str(tmp_path), "--log-level", "WARNING"]
    agent = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL)
    try:
        with Bus(connect=[endpoint]) as bus:
            status = bus.subscribe(TOPICS.STATUS)
            assert wait_for(lambda: status.latest is not None, 60), "the agent did not start"
            assert bus.request(SERVICES.SET_MODE, set_mode_request("teleop", client="op"), timeout=5).ok
            assert bus.request(SERVICES.RECORDING, recording_request(True, label="killed"), timeout=5).ok
            time.sleep(3.5)  # a few 1 s chunks on disk
    finally:
        agent.kill()  # kill -9: no summary, no footer
        agent.wait()
    (path,) = tmp_path.glob("*/rec_*.mcap")
    with open(path, "rb") as f:
        with pytest.raises(Exception):  # noqa: B017, PT011 - the seeking reader cannot open a file without a footer
            list(make_reader(f).iter_messages())
    cut = LogReader(path)
    assert cut.truncated and cut.message_count > 0
    out = tmp_path / "recovered.mcap"
    assert logs_recover.main(["recover", str(path), "--out", str(out)]) == 0
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        messages = list(reader.iter_messages())
    assert summary is not None and len(messages) == cut.message_count  # every complete chunk
    times = [m.log_time for _, _, m in messages]
    assert times == sorted(times) and (times[-1] - times[0]) * 1e-9 >= 2.0
    assert {ch.topic for _, ch, _ in messages} >= {
        "/raicart/camera/color/compressed",
        "/raicart/imu",
        "/raicart/status",
    }
    fixed = LogReader(out)
    assert not fixed.truncated and fixed.end_metadata["ended_by"] == "recovered"
    assert fixed.metadata is not None and fixed.metadata.label == "killed"
    # the payloads are the original bytes
    first = next(cut.messages(topics=["/raicart/imu"]))
    assert next(fixed.messages(topics=["/raicart/imu"])).data == first.data
    assert np.isfinite(fixed.duration)
