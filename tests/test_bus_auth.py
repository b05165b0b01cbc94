"""The bus's credentials (issue #14 item 3, and the agent's half of item 2).

- Beyond loopback the bus needs a secret; with one, Zenoh's usrpwd admits only
  sessions that know it (a squatter without it never links).
- One controller per agent: srv/control grants a capability that signs every
  driving message; unsigned, forged and replayed ones are refused while it
  holds control; anyone may e-stop.
- The dashboard verifies the agent (srv/identify) and refuses a process that
  took the agent's port.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import httpx
import pytest
from dashboard_under_test import take
from fake_agent import FakeAgent, running_dashboard
from fake_driver import FakeDriver
from wire_helpers import free_endpoint, wait_for

from cropnav.robot_agent.agent import Agent, AgentConfig
from cropnav.robot_agent.safety import ControlGrant
from cropnav.robot_agent.wire import (
    INVALID_CAPABILITY,
    SERVICES,
    TOPICS,
    Bus,
    BusSecretError,
    Reply,
    Signed,
    agent_key_path,
    bus_secret,
    config_dict,
    control_request,
    empty_request,
    goal_request,
    identify_request,
    new_nonce,
    read_agent_key,
    recording_request,
    remove_agent_key,
    reset_request,
    set_mode_request,
    teleop_message,
    verify_identity,
    write_agent_key,
    zenoh_config,
)
from cropnav.robot_agent.wire._auth import sign

ROOT = Path(__file__).parent.parent
SECRET = "a-bus-secret-for-the-tests-0123"


@pytest.fixture(autouse=True)
def _no_secret_from_the_environment(monkeypatch, tmp_path):
    monkeypatch.delenv("CROPNAV_BUS_SECRET", raising=False)
    monkeypatch.delenv("CROPNAV_BUS_SECRET_FILE", raising=False)


# --- the bus secret ------------------------------------------------------------------


@pytest.mark.parametrize(
    "kw",
    [
        {"listen": ["tcp/0.0.0.0:7448"]},
        {"connect": ["tcp/192.168.1.50:7448"]},
        {"listen": ["tcp/127.0.0.1:7448"], "connect": ["tcp/robot.local:7448"]},
    ],
)
def test_beyond_loopback_the_bus_needs_a_secret(kw):
    with pytest.raises(BusSecretError, match="beyond loopback: the bus needs a secret"):
        config_dict(**kw)
    d = config_dict(**kw, secret=SECRET, dictionary_file="/x/credentials.txt")
    usrpwd = d["transport"]["auth"]["usrpwd"]
    assert usrpwd["user"] == "cropnav" and SECRET not in usrpwd["password"]  # a derived password
    assert ("dictionary_file" in usrpwd) == bool(kw.get("listen"))
    assert d["scouting"]["multicast"]["enabled"] is False
    cfg = zenoh_config(**kw, secret=SECRET, dictionary_file="/x/credentials.txt")
    assert json.loads(cfg.get_json("transport/auth/usrpwd/user")) == "cropnav"


def test_loopback_needs_no_secret_and_gets_no_usrpwd():
    d = config_dict(listen=["tcp/127.0.0.1:7448"], connect=["tcp/localhost:7449"])
    assert "transport" not in d


def test_the_secret_file_must_be_ours_and_private(tmp_path):
    f = tmp_path / "bus.secret"
    f.write_text(SECRET + "\n")
    f.chmod(0o644)
    with pytest.raises(BusSecretError, match="chmod 600"):
        bus_secret(file=f)
    f.chmod(0o600)
    assert bus_secret(file=f) == SECRET
    f.write_text("short")
    with pytest.raises(BusSecretError, match="at least 16"):
        bus_secret(file=f)
    assert bus_secret(environ={}) is None
    assert bus_secret(environ={"CROPNAV_BUS_SECRET": SECRET}) == SECRET
    with pytest.raises(BusSecretError, match="cannot read"):
        bus_secret(environ={"CROPNAV_BUS_SECRET_FILE": str(tmp_path / "missing")})


def test_the_clis_refuse_beyond_loopback_without_a_secret(capsys):
    from cropnav.dashboard import server
    from cropnav.robot_agent import agent_main

    assert agent_main.main(["--driver", "synthetic", "--listen", "tcp/0.0.0.0:17448"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "beyond loopback" in err and "CROPNAV_BUS_SECRET" in err
    assert server.main(["--connect", "tcp/10.0.0.5:7448"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "beyond loopback" in err


def test_only_sessions_with_the_secret_link():
    endpoint = free_endpoint()
    with Bus(listen=[endpoint], secret=SECRET) as agent:
        agent.serve(SERVICES.ESTOP, lambda req: Reply(True))
        with Bus(connect=[endpoint], secret=SECRET) as friend:
            assert wait_for(lambda: agent.zid in friend.peers(), 3)
            assert friend.request(SERVICES.ESTOP, empty_request()).ok
        for secret in (None, "another-secret-of-16-chars"):
            with Bus(connect=[endpoint], secret=secret) as stranger:
                time.sleep(1.2)
                assert stranger.peers() == set(), secret
                assert not stranger.request(SERVICES.ESTOP, empty_request(), timeout=0.5).ok
    # the other way round: a squatter without the secret on the agent's port gets no link either
    with Bus(listen=[endpoint], secret=None) as squatter, Bus(connect=[endpoint], secret=SECRET) as dashboard:
        time.sleep(1.2)
        assert dashboard.peers() == set() and squatter.peers() == set()


# --- one controller per agent ----------------------------------------------------------


@pytest.fixture
def live(tmp_path):
    endpoint = free_endpoint()
    driver = FakeDriver()
    stop = threading.Event()
    with Bus(listen=[endpoint]) as agent_bus, Bus(connect=[endpoint]) as a, Bus(connect=[endpoint]) as b:
        agent = Agent(
            driver,
            bus=agent_bus,
            config=AgentConfig(record_dir=tmp_path, wall_stamps=True),
            clock=time.monotonic,
        )
        thread = threading.Thread(target=agent.run, kwargs={"realtime": True, "stop": stop}, daemon=True)
        thread.start()
        # linked, and the agent's queryables known on both sides
        for bus in (a, b):
            assert wait_for(lambda bus=bus: bus.request(SERVICES.IDENTIFY, identify_request(new_nonce())).ok, 5)
        try:
            yield agent, a, b, endpoint
        finally:
            stop.set()
            thread.join(timeout=5)
            agent.close()


def _take(bus: Bus, client: str) -> str:
    reply = bus.request(SERVICES.CONTROL, control_request("take", client=client))
    assert reply.ok, reply.message
    assert len(reply.data) >= 32 and reply.data not in reply.message
    return reply.data


DRIVING = [
    (SERVICES.SET_MODE, lambda: set_mode_request("idle", client="opB")),
    (SERVICES.SET_MODE, lambda: set_mode_request("teleop", client="opA")),  # the holder's public name
    (SERVICES.GOAL, lambda: goal_request(3.0, 0.0, frame_id="base_link")),
    (SERVICES.RESET, lambda: reset_request(7)),
    (SERVICES.RECORDING, lambda: recording_request(True, label="x")),
    (SERVICES.RELEASE, empty_request),
]


def test_while_one_holds_control_nobody_else_drives_and_anyone_may_estop(live):
    agent, a, b, _ = live
    status = b.subscribe(TOPICS.STATUS)
    cap = _take(a, "opA")
    r = b.request(SERVICES.CONTROL, control_request("take", client="opB"))
    assert not r.ok and "held by 'opA'" in r.message and r.data == ""
    assert a.request(SERVICES.SET_MODE, set_mode_request("teleop", client="ignored"), capability=cap).ok
    assert agent.gate.controller == "opA"  # teleop obeys the holder, whatever the request says
    seed = agent.world_seed
    for service, make in DRIVING:
        r = b.request(service, make())
        assert not r.ok and "held by 'opA'" in r.message, (service.name, r.message)
        r = b.request(service, make(), capability="a-guessed-capability-xxxxxxxxxxxxxxxx")
        assert not r.ok and r.message.startswith(INVALID_CAPABILITY), service.name
    assert agent.mode == "teleop" and agent.goal is None and not agent.recording and agent.world_seed == seed
    assert wait_for(lambda: status.latest is not None)
    assert cap not in repr(status.latest)  # never published
    # anyone may stop the car; only the holder may release it
    assert b.request(SERVICES.ESTOP, empty_request()).ok and agent.mode == "estop"
    assert not b.request(SERVICES.RELEASE, empty_request()).ok and agent.mode == "estop"
    assert a.request(SERVICES.RELEASE, empty_request(), capability=cap).ok and agent.mode == "idle"


def test_teleop_is_signed_and_a_forged_or_huge_seq_cannot_jam_the_holder(live):
    agent, a, b, _ = live
    cap = _take(a, "opA")
    assert a.request(SERVICES.SET_MODE, set_mode_request("teleop", client="opA"), capability=cap).ok
    pa, pb = a.publisher(TOPICS.CMD_TELEOP), b.publisher(TOPICS.CMD_TELEOP)
    # the forger knows the holder's name and sends the largest seq: unsigned, it is refused
    pb.put(teleop_message(seq=2**32 - 1, client="opA", speed=1.96, steering=0.0, t=time.time()))
    pb.put(teleop_message(seq=2**32 - 1, client="opA", speed=1.96, steering=0.0, t=time.time()), capability="guess")
    assert wait_for(lambda: agent.gate.rejected.by_reason["unsigned"] >= 2, 3)
    for seq in range(1, 15):
        pa.put(teleop_message(seq=seq, client="opA", speed=0.8, steering=0.0, t=time.time()), capability=cap)
        time.sleep(0.05)
    assert wait_for(lambda: agent.applied.speed > 0.3, 3), "the holder was jammed"
    assert agent.applied.speed < 1.0


def test_a_replayed_signed_request_is_refused(live):
    agent, a, _, _ = live
    cap = _take(a, "opA")
    key = SERVICES.GOAL.key(a.robot)
    from cropnav.robot_agent.wire import serialize

    payload = serialize(goal_request(2.0, 0.0, frame_id="base_link"), SERVICES.GOAL.typename)
    seen = sign(cap, key=key, counter=10**9, payload=payload)  # what an onlooker captured

    def send() -> bool:
        for reply in a._session.get(key, payload=payload, attachment=seen, timeout=2):
            from cropnav.robot_agent.wire import deserialize

            return bool(deserialize(reply.ok.payload.to_bytes(), "cropnav_msgs/msg/Reply").ok)
        return False

    assert send() and agent.goal is not None
    agent.goal = None
    assert not send() and agent.goal is None  # the same counter again: a replay


def test_release_frees_control_and_voids_the_capability(live):
    agent, a, b, _ = live
    cap = _take(a, "opA")
    assert a.request(SERVICES.SET_MODE, set_mode_request("teleop", client="opA"), capability=cap).ok
    assert a.request(SERVICES.CONTROL, control_request("renew"), capability=cap).ok
    assert not b.request(SERVICES.CONTROL, control_request("release")).ok  # only the holder
    assert a.request(SERVICES.CONTROL, control_request("release"), capability=cap).ok
    assert agent.mode == "idle"  # teleop without its controller stops
    cap_b = _take(b, "opB")
    r = a.request(SERVICES.GOAL, goal_request(2.0, 0.0, frame_id="base_link"), capability=cap)
    assert not r.ok and r.message.startswith(INVALID_CAPABILITY)
    assert b.request(SERVICES.GOAL, goal_request(2.0, 0.0, frame_id="base_link"), capability=cap_b).ok
    assert b.request(SERVICES.CONTROL, control_request("release"), capability=cap_b).ok
    # nobody holds control: scripts' unsigned requests are obeyed again (the evaluation, ROS 2 tools)
    assert a.request(SERVICES.SET_MODE, set_mode_request("idle")).ok


def test_control_lapses_after_the_lease_and_counters_stop_replays():
    def signed(cap, counter, key="raicart/srv/goal"):
        return Signed.of(key, b"p", sign(cap, key=key, counter=counter, payload=b"p"))

    g = ControlGrant(lease=5.0)
    cap = g.take("a", now=0.0)
    assert g.held(4.9) and g.judge(Signed("raicart/srv/goal", b"p"), 4.9) is not None  # unsigned: refused
    assert g.judge(signed(cap, 1), 4.9) is None and g.held(9.8)  # the holder's message renews the lease
    assert g.judge(signed(cap, 1), 5.0) is not None  # replayed counter
    assert g.judge(signed(cap, 2, key="raicart/cmd/teleop"), 5.0) is None  # counters are per key
    assert not g.held(14.9) and g.judge(Signed("raicart/srv/goal", b"p"), 15.0) is None  # lapsed: free
    cap2 = g.take("b", now=15.0)
    assert cap2 != cap and g.judge(signed(cap, 3), 15.1).startswith(INVALID_CAPABILITY)
    assert Signed.of("k", b"p", b"cropnav-cap1 garbage").valid_for(cap2) is False
    assert Signed.of("k", b"p", b"rmw_zenoh attachment").signed is False  # not ours: unsigned


# --- the agent's identity -------------------------------------------------------------


def test_the_agent_proves_its_identity_with_its_key_file_or_the_bus_secret(live, tmp_path):
    agent, a, _, endpoint = live
    path = agent_key_path(endpoint)
    assert path.exists() and path.stat().st_mode & 0o777 == 0o600
    key = read_agent_key(endpoint)
    nonce = new_nonce()
    reply = a.request(SERVICES.IDENTIFY, identify_request(nonce))
    assert verify_identity(key, reply.data, nonce=nonce, robot="raicart", peers=a.peers())[0]
    assert not verify_identity(key, reply.data, nonce=new_nonce(), robot="raicart", peers=a.peers())[0]  # replayed
    assert not verify_identity(b"x" * 32, reply.data, nonce=nonce, robot="raicart", peers=a.peers())[0]
    agent.close()
    assert not path.exists()  # removed with the agent
    # with a bus secret the proof is keyed by it, and no key file is left
    ep2 = free_endpoint()
    with Bus(listen=[ep2], secret=SECRET) as bus2, Bus(connect=[ep2], secret=SECRET) as dash:
        agent2 = Agent(FakeDriver(), bus=bus2, config=AgentConfig(), clock=time.monotonic)
        try:
            assert not agent_key_path(ep2).exists()
            assert wait_for(lambda: dash.request(SERVICES.IDENTIFY, identify_request(nonce), timeout=0.5).ok, 5)
            reply = dash.request(SERVICES.IDENTIFY, identify_request(nonce))
            assert verify_identity(dash.identity_key, reply.data, nonce=nonce, robot="raicart", peers=dash.peers())[0]
        finally:
            agent2.close()


SQUATTER = textwrap.dedent(
    """
    import json, sys, time
    from cropnav.robot_agent.wire import SERVICES, TOPICS, Bus, Reply, agent_status_message
    from cropnav.robot_agent.driver import Command
    endpoint, answer = sys.argv[1], sys.argv[2]
    asked = []
    with Bus(listen=[endpoint], secret=None) as bus:
        def note(name):
            def handler(req):
                asked.append(name)
                print("asked", name, flush=True)
                return Reply(True, "ok", data="stolen")
            return handler
        for s in SERVICES.all():
            if s is not SERVICES.IDENTIFY or answer == "forged":
                bus.serve(s, note(s.name) if s is not SERVICES.IDENTIFY else (lambda req: Reply(
                    True, "identity proof", data=json.dumps({"robot": "raicart", "zid": bus.zid, "key": "agent key",
                                                              "proof": "00" * 32}))))
        pub = bus.publisher(TOPICS.STATUS)
        print("bound", flush=True)
        while True:
            pub.put(agent_status_message(t=time.time(), robot="raicart", mode="estop", speed=0.0,
                    position=(0, 0, 0), orientation=(0, 0, 0, 1), command=Command(speed=0.0, steering=0.0),
                    faults=["e-stop latched (FAKE AGENT)"], recording=False, episode="", rejected_commands=0,
                    controller="", goal=None, bumpiness=0.0, plan_latency=0.0, world_seed=0, episodes=0))
            time.sleep(0.5)
    """
)


@pytest.mark.parametrize("answer", ["forged", "silent"])
def test_the_dashboard_refuses_a_squatter_on_the_agents_port(answer):
    endpoint = free_endpoint()
    agent = FakeAgent(endpoint).start()
    with running_dashboard(endpoint) as (base, app), httpx.Client(base_url=base, timeout=5) as http:
        assert http.get("/api/state").json()["identity"]["state"] == "verified"
        key = read_agent_key(endpoint)
        agent.close()  # the agent goes; another process takes its port
        if answer == "forged":
            write_agent_key(endpoint, key)  # as after kill -9: the dead agent's key file stays
        squatter = subprocess.Popen(
            [sys.executable, "-c", SQUATTER, endpoint, answer], stdout=subprocess.PIPE, text=True, cwd=ROOT
        )
        try:
            assert squatter.stdout.readline().strip() == "bound"
            bound = time.monotonic()
            assert wait_for(lambda: http.get("/api/state").json()["identity"]["state"] == "refused", 10, 0.05)
            refused_after = time.monotonic() - bound
            state = http.get("/api/state").json()
            assert state["status"] is None  # its "e-stop latched (FAKE AGENT)" is not shown as the agent's
            assert "not the expected agent" in app.state.live.health()["reasons"][0]
            assert app.state.live.health()["text"] == "agent: REFUSED, not the expected agent"
            r = http.post("/api/control/take", json={}, headers={"X-Client-Id": "browserA1"})
            assert r.status_code == 503 and "not the expected agent" in r.json()["detail"], r.text
            r = http.post(
                "/api/teleop", json={"seq": 1, "speed": 1.0, "steering": 0.0}, headers={"X-Client-Id": "browserB2"}
            )
            assert r.status_code in (409, 503)
            # e-stop still goes out (stopping is always safe), but its answer does not claim it worked
            r = http.post("/api/estop", json={}, headers={"X-Client-Id": "browserB2"})
            assert r.status_code == 503 and "may not have stopped" in r.json()["detail"], r.text
            reason = state["identity"]["detail"]
            assert ("cannot prove the agent's key" if answer == "forged" else "no agent key") in reason, reason
            time.sleep(0.5)
        finally:
            remove_agent_key(endpoint, key)
            squatter.kill()
            out = squatter.communicate()[0]
        assert "asked srv/control" not in out and "asked srv/set_mode" not in out, out
        print(f"squatter ({answer}) refused {refused_after:.2f} s after it bound the port")
        assert refused_after < (5.0 if answer == "silent" else 2.0)


def test_a_second_dashboard_cannot_take_control_while_the_first_navigates():
    with (
        FakeAgent() as agent,
        running_dashboard(agent.endpoint) as (base1, app1),
        running_dashboard(agent.endpoint) as (base2, app2),
    ):
        with httpx.Client(base_url=base1, timeout=10) as d1, httpx.Client(base_url=base2, timeout=10) as d2:
            H = take(d1)
            assert d1.post("/api/goal", json={"x": 6.0, "y": 0.0, "frame": "base_link"}, headers=H).status_code == 200
            assert d1.post("/api/mode", json={"mode": "navigate"}, headers=H).status_code == 200
            assert agent.mode == "navigate" and agent.agent.control.holder == app1.state.wire_client
            for _ in range(2):  # past the agent's 5 s lease: the first dashboard renews it there
                time.sleep(3.0)
                # the holder (a script: no page open) shows it is still here; nothing of it reaches the agent
                assert d1.post("/api/waypoints/stop", json={}, headers=H).status_code == 200
            assert any(s == "srv/control" and m.action == "renew" for s, m in agent.received.control)
            B = {"X-Client-Id": "browserB2"}
            r = d2.post("/api/control/take", json={}, headers=B)
            assert r.status_code == 409 and "held by" in r.json()["detail"], r.text
            assert agent.mode == "navigate"
            assert d2.post("/api/estop", json={}, headers=B).status_code == 200  # anyone may stop it
            assert agent.mode == "estop"
            assert d1.post("/api/control/release", json={}, headers=H).status_code == 200
            assert wait_for(lambda: agent.agent.control.holder == "", 3)
            assert wait_for(lambda: d2.get("/api/state").json()["status"]["mode"] == "estop", 3)
            H2 = take(d2, B)  # while latched: control without teleop, to release it
            assert d2.post("/api/release", json={}, headers=H2).status_code == 200
            assert agent.agent.control.holder == app2.state.wire_client and agent.mode == "idle"


def test_no_capability_in_the_logs_or_the_status(live, caplog, tmp_path):
    agent, a, _, _ = live
    with caplog.at_level("DEBUG"):
        cap = _take(a, "opA")
        a.request(SERVICES.SET_MODE, set_mode_request("teleop", client="opA"), capability=cap)
        time.sleep(0.6)
    assert cap not in caplog.text
    assert cap not in repr(a.request(SERVICES.CONTROL, control_request("renew"), capability=cap))
    assert os.environ.get("CROPNAV_BUS_SECRET") is None
