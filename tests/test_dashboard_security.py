"""Issue #14's probes, re-run on loopback: the guarded entrance (token beyond
loopback, whatever the Host says; cookie; WebSockets; the 3D scene), authority
that cannot be forged (the capability), and the limits (WebSocket caps, body
size, clip exports one at a time, 503 without an agent, no 500 anywhere).

Every client connects to 127.0.0.1; the "beyond loopback" servers bind 0.0.0.0.
"""

from __future__ import annotations

import json
import threading
import time

import httpx
import numpy as np
import pytest
from dashboard_under_test import running_replay, take
from fake_agent import FakeAgent, running_dashboard
from wire_helpers import free_endpoint, wait_for

TOKEN = "s3cret-token-for-tests-0123456789"
A = {"X-Client-Id": "browserA1"}
B = {"X-Client-Id": "browserB2"}
BEARER = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def exposed():
    """A dashboard bound to 0.0.0.0 (with its token), with the 3D scene."""
    with (
        FakeAgent() as agent,
        running_dashboard(agent.endpoint, bind="0.0.0.0", token=TOKEN, allowed_hosts=["*"], viser_port=0) as (
            base,
            app,
        ),
    ):
        yield agent, base, app


@pytest.fixture
def xenv(exposed):
    agent, base, app = exposed
    agent.clear()
    app.state.control.set(None)
    with httpx.Client(base_url=base, timeout=10) as http:
        yield agent, http, app
    agent.clear()


PROBES = [
    ("POST", "/api/control/take", {}),
    ("POST", "/api/teleop", {"seq": 1, "speed": 1.48, "steering": 0.0}),
    ("POST", "/api/goal", {"x": 3.0, "y": 0.0}),
    ("POST", "/api/reset", {"world_seed": 3}),
    ("POST", "/api/mode", {"mode": "navigate"}),
    ("POST", "/api/estop", {}),
    ("POST", "/api/release", {}),
    ("GET", "/api/state", None),
    ("GET", "/api/debug/cpu", None),
    ("GET", "/", None),
    ("GET", "/static/app.js", None),
    ("GET", "/scene/", None),
    ("GET", "/api/openapi.json", None),
]


@pytest.mark.parametrize("host", ["192.168.1.50:8090", "rebind.evil.example", None])
def test_beyond_loopback_every_route_needs_the_token_whatever_the_host(xenv, host):
    agent, http, _ = xenv
    headers = {**A, **({"Host": host, "Origin": f"http://{host}"} if host else {})}
    for method, path, body in PROBES:
        r = http.request(method, path, json=body, headers=headers)
        assert r.status_code == 401, (path, r.status_code, r.text)
        assert "token" in r.json()["detail"]
        r = http.request(
            method,
            path,
            json=body,
            headers={
                **headers,
                "Cookie": "cropnav_token_1=wrong; x=y",
                "Authorization": "Bearer wrong-token-xxxxxxxxxxxx",
            },
        )
        assert r.status_code == 401, path
    time.sleep(0.2)
    assert agent.received.requests == [] and agent.teleops() == []


def test_with_the_token_a_remote_gets_in_and_the_page_gets_an_httponly_cookie(xenv):
    agent, http, app = xenv
    r = http.get("/api/state", headers={**BEARER, "Host": "192.168.1.50:8090"})
    assert r.status_code == 200 and r.json()["camera"] is not None
    r = http.get(f"/?token={TOKEN}&scene=0")
    assert r.status_code == 303 and r.headers["location"] == "/?scene=0"  # the token leaves the address bar
    cookie = r.headers["set-cookie"]
    assert "HttpOnly" in cookie and "SameSite=Strict" in cookie and TOKEN in cookie
    assert http.get("/api/state").status_code == 200  # the client kept the cookie
    assert http.get("/").status_code == 200
    assert httpx.get(str(http.base_url) + "?token=wrong-token-xxxxxxxxxxxx", timeout=5).status_code == 401
    H = take(http)
    assert post_ok(http, "/api/goal", {"x": 3.0, "y": 0.0}, H)
    assert agent.goal is not None


def post_ok(http, path, body, headers) -> bool:
    r = http.post(path, json=body, headers=headers)
    return r.status_code == 200


def test_websockets_need_the_token(exposed):
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    _, base, _ = exposed
    url = base.replace("http", "ws") + "/ws?client=wsclient01"
    for headers in (
        {},
        {"Host": "rebind.evil.example", "Origin": "http://rebind.evil.example"},
        {"Authorization": "Bearer nope-nope-nope-nope"},
    ):
        with pytest.raises(InvalidStatus) as err:
            with connect(url, additional_headers=headers, open_timeout=5):
                pass
        assert err.value.response.status_code in (400, 401)  # 400: the client sent a second Host header
    with connect(url, additional_headers=BEARER, open_timeout=5) as ws:
        assert json.loads(ws.recv(timeout=5))["type"] == "hello"


def test_the_3d_scene_is_reachable_only_through_the_entrance(exposed):
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    agent, base, app = exposed
    scene = app.state.scene
    ws_url = base.replace("http", "ws") + "/scene"
    with pytest.raises(InvalidStatus):
        with connect(ws_url, subprotocols=["viser-v1"], open_timeout=5):
            pass
    # viser's own port (127.0.0.1): a client without the bridge's secret is closed, its clicks ignored
    refused = scene.refused
    with connect(f"ws://127.0.0.1:{scene.port}/", subprotocols=[_viser_protocol()], open_timeout=5) as ws:
        assert wait_for(lambda: scene.refused > refused, 5)
        with pytest.raises(Exception):  # noqa: B017  closed: websockets raises its ConnectionClosed family
            for _ in range(200):
                ws.recv(timeout=5)
    # through the entrance, with the token: the page and the bridged WebSocket work
    r = httpx.get(base + "/scene/", headers=BEARER, timeout=10)
    assert r.status_code == 200 and "<html" in r.text.lower()
    with connect(ws_url, additional_headers=BEARER, subprotocols=[_viser_protocol()], open_timeout=5) as ws:
        ws.recv(timeout=10)  # viser talks
        assert wait_for(lambda: len(scene._trusted) >= 1, 5)  # the bridge's connection is admitted


def _viser_protocol() -> str:
    import viser

    return f"viser-v{viser.__version__}"


def test_a_scene_click_only_proposes_a_goal(exposed):
    agent, base, app = exposed
    agent.clear()
    scene = app.state.scene
    scene._clicked(np.array([4.0, 3.0, 10.0]), np.array([0.0, 0.0, -1.0]))
    time.sleep(0.5)
    assert agent.requests("srv/goal") == []  # a holder's page sends it, with its capability


def test_an_observed_client_id_cannot_drive(xenv):
    agent, http, app = xenv
    H = take(http, {**A, **BEARER})
    # everything a watcher can read names the holder; none of it is a credential
    state = http.get("/api/state", headers=BEARER).json()
    holder = state["control"]["holder"]
    assert holder == A["X-Client-Id"]
    assert (
        H["X-Control"] not in json.dumps(state)
        and H["X-Control"] not in http.get("/api/debug/cpu", headers=BEARER).text
    )
    forged = {"X-Client-Id": holder, **BEARER}
    agent.received.teleop.clear()
    for body in ({"seq": 99, "speed": 1.48, "steering": 0.0},):
        r = http.post("/api/teleop", json=body, headers=forged)
        assert r.status_code == 409
        r = http.post("/api/teleop", json=body, headers={**forged, "X-Control": "guessed-capability"})
        assert r.status_code == 409
    time.sleep(0.2)
    assert [t for t in agent.teleops() if t.drive.speed != 0] == []
    assert http.post("/api/teleop", json={"seq": 1, "speed": 1.0, "steering": 0.0}, headers=H).status_code == 200


def test_a_huge_seq_cannot_lock_the_holder_out(xenv):
    agent, http, _ = xenv
    H = take(http, {**A, **BEARER})
    assert (
        http.post("/api/teleop", json={"seq": 4294967295, "speed": 0.0, "steering": 0.0}, headers=H).status_code == 200
    )
    assert http.post("/api/teleop", json={"seq": 5, "speed": 0.5, "steering": 0.0}, headers=H).status_code == 409
    H2 = take(http, H)  # the holder takes afresh: a new capability, seq from 0
    assert H2["X-Control"] != H["X-Control"]
    assert http.post("/api/teleop", json={"seq": 1, "speed": 0.5, "steering": 0.0}, headers=H2).status_code == 200
    assert (
        http.post("/api/teleop", json={"seq": 2, "speed": 0.5, "steering": 0.0}, headers=H).status_code == 409
    )  # the old one is void
    assert wait_for(lambda: any(t.drive.speed == pytest.approx(0.5) for t in agent.teleops()))


def test_watchers_cannot_command_but_can_press_estop(xenv):
    agent, http, _ = xenv
    H = take(http, {**A, **BEARER})
    agent.received.requests.clear()
    watcher = {**B, **BEARER}
    for path, body in [
        ("/api/mode", {"mode": "navigate"}),
        ("/api/mode", {"mode": "collect"}),
        ("/api/goal", {"x": 3.0, "y": 0.0}),
        ("/api/reset", {"world_seed": 5}),
        ("/api/recording", {"start": True}),
        ("/api/collection", {"start": True}),
        ("/api/control/release", {}),
        ("/api/release", {}),
        ("/api/control/take", {}),
    ]:
        r = http.post(path, json=body, headers=watcher)
        assert r.status_code == 409, (path, r.text)
        assert "control" in r.json()["detail"]
    time.sleep(0.2)
    assert agent.received.requests == []
    assert http.post("/api/estop", json={}, headers=watcher).status_code == 200
    assert agent.mode == "estop"
    assert http.post("/api/release", json={}, headers=watcher).status_code == 409
    assert agent.mode == "estop"
    assert http.post("/api/release", json={}, headers=H).status_code == 200
    assert agent.mode == "idle"


def test_one_controller_per_agent_even_with_two_dashboards():
    with (
        FakeAgent() as agent,
        running_dashboard(agent.endpoint) as (base1, app1),
        running_dashboard(agent.endpoint) as (base2, app2),
    ):
        with httpx.Client(base_url=base1, timeout=10) as d1, httpx.Client(base_url=base2, timeout=10) as d2:
            H = take(d1)
            assert d1.post("/api/teleop", json={"seq": 1, "speed": 0.3, "steering": 0.0}, headers=H).status_code == 200
            r = d2.post("/api/control/take", json={}, headers=B)
            assert r.status_code == 409 and "held by" in r.json()["detail"], r.text
            assert agent.controller == app1.state.wire_client
            # the first dashboard's holder lets go: the second may take it
            assert d1.post("/api/control/release", json={}, headers=H).status_code == 200
            take(d2, B)
            assert agent.controller == app2.state.wire_client


def test_websocket_clients_are_capped():
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    with FakeAgent() as agent, running_dashboard(agent.endpoint, max_ws_clients=3, max_ws_per_address=2) as (base, app):
        url = base.replace("http", "ws") + "/ws?client=capclient{}"
        a, b = connect(url.format(1), open_timeout=5), connect(url.format(2), open_timeout=5)
        try:
            with pytest.raises(InvalidStatus):  # a third from the same address
                with connect(url.format(3), open_timeout=5):
                    pass
            assert app.state.limits.refused >= 1
        finally:
            a.close()
            b.close()
        assert wait_for(lambda: sum(app.state.limits.open.values()) == 0, 5)
        with connect(url.format(4), open_timeout=5) as ws:
            assert json.loads(ws.recv(timeout=5))["type"] == "hello"
        # the total: three places, one address may take two
        app.state.limits.per_address = 10
        held = [connect(url.format(10 + i), open_timeout=5) for i in range(3)]
        try:
            with pytest.raises(InvalidStatus):
                with connect(url.format(20), open_timeout=5):
                    pass
            assert httpx.get(base + "/api/state", timeout=5).status_code == 200
        finally:
            for ws in held:
                ws.close()


def test_request_bodies_over_the_limit_are_refused_before_parsing(xenv):
    agent, http, _ = xenv
    H = take(http, {**A, **BEARER})
    agent.received.requests.clear()
    big = b'{"x": 1, "y": 2, "pad": "' + b"x" * (2 << 20) + b'"}'
    r = http.post("/api/goal", content=big, headers={**H, "Content-Type": "application/json"})
    assert r.status_code == 413 and "limit" in r.json()["detail"]

    def chunks():
        for _ in range(40):
            yield b"x" * 65536

    r = http.post("/api/goal", content=chunks(), headers={**H, "Content-Type": "application/json"})
    assert r.status_code == 413
    time.sleep(0.2)
    assert agent.received.requests == []


def test_control_requests_get_503_without_an_agent():
    with running_dashboard(free_endpoint(), wait_camera=False, request_timeout=0.3) as (base, _):
        for path, body in [
            ("/api/teleop", {"seq": 1, "speed": 1.0, "steering": 0.0}),
            ("/api/control/take", {}),
            ("/api/estop", {}),
        ]:
            r = httpx.post(base + path, json=body, headers=A, timeout=5)
            assert r.status_code == 503, (path, r.text)
            assert "agent" in r.json()["detail"]


def test_the_cli_token_and_tls_arguments(tmp_path):
    from cropnav.dashboard.http_guard import entrance_from_args
    from cropnav.dashboard.server import build_parser

    args = build_parser().parse_args(["--host", "0.0.0.0"])
    token, tls = entrance_from_args(args, "cropnav dashboard")
    assert token and len(token) >= 24 and tls == {}
    args = build_parser().parse_args([])
    assert entrance_from_args(args, "cropnav dashboard")[0] is None  # loopback: optional
    args = build_parser().parse_args(["--token", TOKEN])
    assert entrance_from_args(args, "cropnav dashboard")[0] == TOKEN
    with pytest.raises(SystemExit):
        entrance_from_args(build_parser().parse_args(["--token", "short"]), "cropnav dashboard")
    with pytest.raises(SystemExit):
        entrance_from_args(build_parser().parse_args(["--tls-cert", str(tmp_path / "c.pem")]), "cropnav dashboard")
    from cropnav.dashboard.server import create_app

    with pytest.raises(ValueError, match="token"):
        create_app(connect=free_endpoint(), allowed_hosts=["*"])


# --- replay: the same entrance, clip exports one at a time, predict's input -------------------


@pytest.fixture(scope="module")
def replay_folder(tmp_path_factory):
    from cropnav.dashboard.bench_replay import make_log

    root = tmp_path_factory.mktemp("logs")
    make_log(root / "ep.mcap", seconds=3.0, t0=1000.0)
    return root


def test_replay_beyond_loopback_needs_the_token(replay_folder):

    with running_replay(replay_folder, token=TOKEN, allowed_hosts=["*"]) as (base, _):
        for path in ("/", "/api/logs", "/api/replay/frame?t=1000.5", "/api/openapi.json"):
            assert httpx.get(base + path, headers={"Host": "rebind.evil.example"}, timeout=5).status_code == 401
        r = httpx.post(base + "/api/replay/open", json={"name": "ep.mcap"}, headers=A, timeout=5)
        assert r.status_code == 401
        with httpx.Client(base_url=base, timeout=10, follow_redirects=True) as c:
            assert c.get(f"/?token={TOKEN}").status_code == 200  # followed the 303, cookie kept
            assert c.post("/api/replay/open", json={"name": "ep.mcap"}, headers=A).status_code == 200


def test_another_site_cannot_make_the_browser_fetch_the_api(replay_folder):
    # on loopback without a token: an <img src="http://127.0.0.1:PORT/api/replay/clip?..."> on any web page
    with running_replay(replay_folder) as (base, _), httpx.Client(base_url=base, timeout=10) as c:
        cross = {"Sec-Fetch-Site": "cross-site", "Sec-Fetch-Mode": "no-cors", "Sec-Fetch-Dest": "image"}
        for path in ("/api/logs", "/api/replay/clip?format=gif", "/static/replay.js"):
            r = c.get(path, headers=cross)
            assert r.status_code == 403 and "cross-site" in r.json()["detail"], (path, r.text)
        assert (
            c.get("/api/logs", headers={"Sec-Fetch-Site": "same-origin", "Sec-Fetch-Mode": "cors"}).status_code == 200
        )
        assert c.get("/api/logs").status_code == 200  # no such header: not a browser's cross-site fetch
        # following a link to the page from elsewhere still opens it
        nav = {"Sec-Fetch-Site": "cross-site", "Sec-Fetch-Mode": "navigate", "Sec-Fetch-Dest": "document"}
        assert c.get("/", headers=nav).status_code == 200
        assert c.get("/api/logs", headers=nav).status_code == 403


def test_clip_exports_run_one_at_a_time_with_a_short_queue(replay_folder, monkeypatch):
    from fastapi.testclient import TestClient

    import cropnav.dashboard.replay as replay
    from cropnav.dashboard import replay_clips

    gate = threading.Event()
    running = []
    concurrent = {"now": 0, "max": 0}
    lock = threading.Lock()

    def slow_clip(replay_, start, end, fmt, *, fps=10.0, scale=2):
        with lock:
            concurrent["now"] += 1
            concurrent["max"] = max(concurrent["max"], concurrent["now"])
            running.append(1)
        gate.wait(20)
        with lock:
            concurrent["now"] -= 1
        return b"GIF89a", 1

    monkeypatch.setattr(replay_clips, "clip", slow_clip)
    app = replay.create_replay_app(replay_folder)
    with TestClient(app, base_url="http://127.0.0.1") as c:
        c.post("/api/replay/open", json={"name": "ep.mcap"}, headers=A)
        results = []

        def export():
            results.append(
                c.get("/api/replay/clip", params={"start": 1000.0, "end": 1001.0, "client": "browserA1"}).status_code
            )

        threads = [threading.Thread(target=export) for _ in range(replay_clips.CLIP_QUEUE + 1)]
        for t in threads:
            t.start()
        assert wait_for(lambda: app.state.clips.waiting == replay_clips.CLIP_QUEUE + 1, 10)
        extra = c.get("/api/replay/clip", params={"start": 1000.0, "end": 1001.0, "client": "browserA1"})
        assert extra.status_code == 503 and "try again" in extra.json()["detail"]
        gate.set()
        for t in threads:
            t.join(20)
        assert results == [200] * (replay_clips.CLIP_QUEUE + 1)
        assert concurrent["max"] == 1


def test_a_clip_over_the_memory_ceiling_is_refused(replay_folder, monkeypatch):
    from fastapi.testclient import TestClient

    import cropnav.dashboard.replay as replay
    from cropnav.dashboard import replay_clips

    monkeypatch.setattr(replay_clips, "CLIP_MEMORY", 1 << 20)
    with TestClient(replay.create_replay_app(replay_folder), base_url="http://127.0.0.1") as c:
        c.post("/api/replay/open", json={"name": "ep.mcap"}, headers=A)
        r = c.get("/api/replay/clip", params={"start": 1000.0, "end": 1002.5, "client": "browserA1"})
        assert r.status_code == 422 and "MB" in r.json()["detail"]


@pytest.mark.parametrize("commands", [[[]], [[], []], [[1.0, 0.0], [[1.0, 0.0]]], [[[]]], [["a", 0.0]]])
def test_predict_with_malformed_commands_is_422(replay_folder, commands, tmp_path_factory):
    from fastapi.testclient import TestClient

    from cropnav.dashboard.replay import create_replay_app
    from cropnav.dashboard.replay_predict import typed_sequences

    if (
        commands
        and all(isinstance(c, list) for c in commands)
        and not any(isinstance(x, str) for c in commands for x in c)
    ):
        with pytest.raises(ValueError):
            typed_sequences(commands, 10)
    with TestClient(create_replay_app(replay_folder), base_url="http://127.0.0.1") as c:
        c.post("/api/replay/open", json={"name": "ep.mcap"}, headers=A)
        r = c.post("/api/replay/predict", json={"t": 1001.0, "model": "nope", "commands": commands}, headers=A)
        assert r.status_code in (404, 422), r.text  # never a 500


# --- no 500 anywhere: schemathesis over both OpenAPI schemas ----------------------------------


def _fuzz(base: str, headers: dict, *, skip: tuple[str, ...] = (), examples: int = 15) -> list[str]:
    import schemathesis
    from hypothesis import HealthCheck, given, settings

    schema = schemathesis.openapi.from_url(base + "/api/openapi.json", headers=headers)
    failures: list[str] = []
    for result in schema.get_all_operations():
        op = result.ok()
        if op.path in skip:
            continue

        @settings(
            max_examples=examples,
            deadline=None,
            database=None,
            derandomize=True,
            suppress_health_check=list(HealthCheck),
        )
        @given(case=op.as_strategy())
        def run(case):  # called below, in this iteration: op is this iteration's
            r = case.call(base_url=base, headers=headers, timeout=10)
            if r.status_code >= 500 and r.status_code not in (503, 504):
                failures.append(f"{op.method.upper()} {op.path}: {r.status_code} {r.text[:200]}")  # noqa: B023

        run()
    return failures


def test_no_500_on_the_live_server_and_nothing_changes(xenv):
    pytest.importorskip("schemathesis")
    agent, http, app = xenv
    before = (agent.mode, agent.goal, agent.recording, agent.world_seed)
    # e-stop and take are left out: they are meant to change the robot's state
    failures = _fuzz(str(http.base_url).rstrip("/"), {**A, **BEARER}, skip=("/api/estop", "/api/control/take"))
    assert failures == []
    time.sleep(0.2)
    assert agent.received.requests == [] and agent.teleops() == []
    assert (agent.mode, agent.goal, agent.recording, agent.world_seed) == before


def test_no_500_on_the_replay_server(replay_folder):
    pytest.importorskip("schemathesis")

    with running_replay(replay_folder) as (base, _):
        httpx.post(base + "/api/replay/open", json={"name": "ep.mcap"}, headers=A, timeout=10)
        assert _fuzz(base, A, examples=10) == []


# --- every message decoder in robot_agent/wire, fed anything: a clear error or a result ----------

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

FUZZ = settings(
    max_examples=60, deadline=None, database=None, derandomize=True, suppress_health_check=list(HealthCheck)
)


class _Sample:
    def __init__(self, data: bytes):
        self.payload = self
        self._data = data
        self.key_expr = "raicart/test"

    def to_bytes(self) -> bytes:
        return self._data


def _valid_payloads() -> dict[str, bytes]:
    from wire_helpers import camera, frame, imu, vio

    from cropnav.robot_agent.wire import reading_messages, serialize

    out = {}
    for topic, msg in reading_messages([frame(), imu(), vio()], camera()):
        out[topic.typename] = serialize(msg, topic.typename)
    return out


@FUZZ
@given(data=st.data())
def test_a_subscription_counts_any_payload_as_good_or_malformed(data):
    from cropnav.robot_agent.wire import TOPICS, Subscription

    topic = data.draw(st.sampled_from([t for t in vars(TOPICS).values() if hasattr(t, "typename")]))
    valid = _valid_payloads().get(topic.typename, b"")
    payload = data.draw(
        st.one_of(
            st.binary(max_size=512),
            st.just(valid[: len(valid) // 2]),
            st.builds(
                lambda i, b: valid[:i] + b + valid[i + len(b) :],
                st.integers(0, max(len(valid), 1)),
                st.binary(min_size=1, max_size=8),
            ),
        )
    )
    got = []
    sub = Subscription(topic, lambda m: got.append(m) or (_ for _ in ()).throw(RuntimeError("callback failed")))
    sub._on_sample(_Sample(payload))  # never raises
    assert sub.received + sub.malformed == 1
    assert sub.errors == len(got)


def _image(height, width, step, encoding, bigendian, data):
    from cropnav.robot_agent.wire import msg_type

    return msg_type("sensor_msgs/msg/Image")(
        header=_header(),
        height=height,
        width=width,
        encoding=encoding,
        is_bigendian=bigendian,
        step=step,
        data=np.frombuffer(data, dtype=np.uint8),
    )


def _header():
    from cropnav.robot_agent.wire import header

    return header(1.0, "camera")


@FUZZ
@given(
    h=st.integers(0, 40),
    w=st.integers(0, 40),
    step=st.integers(0, 200),
    enc=st.sampled_from(["16UC1", "mono16", "32FC1", "rgb8", ""]),
    big=st.integers(0, 1),
    data=st.binary(max_size=4000),
)
def test_decode_depth_gives_an_image_or_a_value_error(h, w, step, enc, big, data):
    from cropnav.robot_agent.wire import decode_depth

    try:
        depth = decode_depth(_image(h, w, step, enc, big, data))
    except ValueError:
        return
    assert depth.shape == (h, w) and depth.dtype == np.float32


@FUZZ
@given(data=st.binary(max_size=2000), fmt=st.sampled_from(["jpeg", "png", "", "rgb8; jpeg compressed bgr8"]))
def test_decode_color_gives_an_image_or_a_value_error(data, fmt):
    from cropnav.robot_agent.wire import decode_color, msg_type

    message = msg_type("sensor_msgs/msg/CompressedImage")(
        header=_header(), format=fmt, data=np.frombuffer(data, dtype=np.uint8)
    )
    try:
        rgb = decode_color(message)
    except ValueError:
        return
    assert rgb.ndim == 3 and rgb.shape[2] == 3


@FUZZ
@given(k=st.integers(-2, 6), h=st.integers(-2, 6), c=st.integers(0, 3), n=st.integers(0, 80), chosen=st.integers(-3, 8))
def test_plan_view_gives_a_view_or_a_value_error(k, h, c, n, chosen):
    from cropnav.robot_agent.wire import plan_message, plan_view

    good = (
        plan_message(
            positions=np.zeros((2, 3, 3)),
            orientations=np.zeros((2, 3, 3)),
            bumpiness=np.zeros((2, 3)),
            commands=np.zeros((2, 3, 2)),
            costs=np.zeros((2, 1)),
            cost_names=["a"],
            chosen=0,
            goal=np.zeros(3),
            t=1.0,
            dt=0.3,
            model="m",
            latency=0.1,
        )
        if _plan_builder_takes_these()
        else None
    )
    if good is None:
        pytest.skip("plan_message's signature changed")
    good.num_samples, good.horizon, good.chosen = k, h, chosen
    good.cost_names = ["c"] * c
    good.positions = np.zeros(n)
    try:
        view = plan_view(good)
    except ValueError:
        return
    assert view.positions.shape == (k, h, 3)


def _plan_builder_takes_these() -> bool:
    import inspect

    from cropnav.robot_agent.wire import plan_message

    names = set(inspect.signature(plan_message).parameters)
    return {
        "positions",
        "orientations",
        "bumpiness",
        "commands",
        "costs",
        "cost_names",
        "chosen",
        "goal",
        "t",
        "dt",
        "model",
        "latency",
    } <= names


@FUZZ
@given(
    ntf=st.integers(0, 2),
    nk=st.integers(0, 12),
    width=st.integers(0, 2000),
    height=st.integers(0, 2000),
    fx=st.floats(allow_nan=True, allow_infinity=True),
    q=st.lists(st.floats(-2, 2), min_size=4, max_size=4),
)
def test_camera_model_from_info_gives_a_model_or_a_value_error(ntf, nk, width, height, fx, q):
    from wire_helpers import camera

    from cropnav.robot_agent.wire import camera_info_message, camera_model_from_info, tf_static_message

    info = camera_info_message(camera(), 1.0)
    tf = tf_static_message(camera(), 1.0)
    info.width, info.height = width, height
    k = np.asarray(info.k, dtype=np.float64).copy()
    k[0] = fx
    info.k = k[:nk]
    tf.transforms = tf.transforms[:1] * ntf
    if ntf:
        r = tf.transforms[0].transform.rotation
        r.x, r.y, r.z, r.w = q
    try:
        cam = camera_model_from_info(info, tf)
    except ValueError:
        return
    assert cam.width == width and cam.height == height
