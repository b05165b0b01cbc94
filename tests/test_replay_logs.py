"""Log replay without a browser: the library, the index, state at a time, the
path actually driven, truncated / corrupt / foreign logs, and the REST API."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from fastapi.testclient import TestClient

from cropnav.dashboard.bench_replay import SPEED, log_camera, make_log
from cropnav.dashboard.frames import attached_plan
from cropnav.dashboard.live import decode_frame_header
from cropnav.dashboard.logs import LogError, LogLibrary, LogSession
from cropnav.dashboard.overlay import decode_plan
from cropnav.dashboard.replay import create_replay_app
from cropnav.robot_agent.wire import LogReader, msgdef

T0 = 1000.0


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("logs")
    make_log(root / "agent_ep.mcap", seconds=6.0, t0=T0)
    # a `cropnav collect` folder: episodes/ + index.json
    (root / "col" / "episodes").mkdir(parents=True)
    make_log(root / "col" / "episodes" / "ep_00000.mcap", seconds=2.0, t0=T0, plans=False)
    (root / "col" / "index.json").write_text(
        json.dumps({"format": "cropnav-episodes", "episodes": [{"file": "episodes/ep_00000.mcap", "index": 0}]})
    )
    # a truncated log: the recorder never closed (chunks flushed every second)
    rec = make_log(root / "truncated.mcap", seconds=4.0, t0=T0, close=False)
    rec._file.flush()
    data = (root / "truncated.mcap").read_bytes()
    (root / "truncated.mcap").write_bytes(data[: len(data) - 100])  # and the last chunk cut
    # garbage with the MCAP magic, and a file that is not MCAP at all
    (root / "corrupt.mcap").write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)) * 8)
    (root / "notmcap.mcap").write_bytes(b"hello world" * 10)
    return root


def brute_latest(path, t):
    """What the log holds at t, by reading every message in time order."""
    out = {}
    for m in LogReader(path).messages():
        if m.log_time <= t + 1e-9:
            out[m.topic] = m
    return out


def test_library_lists_every_log_with_its_metadata(folder):
    lib = LogLibrary(folder)
    logs = {i.name: i for i in lib.list()}
    assert set(logs) == {
        "agent_ep.mcap",
        "col/episodes/ep_00000.mcap",
        "truncated.mcap",
        "corrupt.mcap",
        "notmcap.mcap",
    }
    a = logs["agent_ep.mcap"]
    assert a.world_seed == 7 and a.mode == "navigate" and a.ended_by == "arrived" and a.indexed
    assert abs(a.duration - 5.99) < 0.02 and a.size == (folder / "agent_ep.mcap").stat().st_size and a.date
    assert a.source == "agent" and logs["col/episodes/ep_00000.mcap"].source == "collect"
    t = logs["truncated.mcap"]
    assert not t.indexed and "truncated" in t.error and t.mode == "navigate" and t.ended_by == "(not closed)"
    assert logs["notmcap.mcap"].error
    # only listed files resolve; nothing outside the folder
    assert lib.resolve("agent_ep.mcap") == folder / "agent_ep.mcap"
    for bad in ("../x.mcap", "/etc/passwd", str(folder / "agent_ep.mcap") + "x", ""):
        with pytest.raises(LogError):
            lib.resolve(bad)


@pytest.mark.parametrize("t", [T0, T0 + 0.05, T0 + 1.234, T0 + 2.5, T0 + 5.99, T0 + 3.0])
def test_state_at_is_the_latest_message_of_every_topic(folder, t):
    s = LogSession(folder / "agent_ep.mcap", background=False)
    # indexed: read from the summary and message indexes, nothing decompressed or scanned
    assert s.reader.indexed and s.reader.chunk_count > 0 and s.reader.chunk_reads == 0
    got = s.topic_state_at(t)
    want = brute_latest(folder / "agent_ep.mcap", t)
    assert set(got) == set(want)
    for topic, m in want.items():
        log_time, msg = got[topic]
        assert abs(log_time - m.log_time) < 1e-9
        assert type(msg).__name__ == type(m.decode()).__name__
        assert msg.header.stamp == m.decode().header.stamp if hasattr(msg, "header") else True
    roles = s.state_at(t)
    assert roles["color"][0] == int(round((t - T0) * 1000)) // 100  # the frame index at 10 Hz
    assert bytes(roles["color"][2].data) == bytes(want["/raicart/camera/color/compressed"].decode().data)


def test_future_path_is_what_odometry_says_in_the_next_3_s(folder):
    s = LogSession(folder / "agent_ep.mcap", background=False)
    fut = s.future_path(T0 + 1.0)
    assert 0 < fut["times"][0] < 0.05 and abs(fut["times"][-1] - 3.0) < 0.04
    # straight along x at SPEED, relative to the pose at t (base_link at t)
    assert np.allclose(fut["points"][:, 0], SPEED * fut["times"], atol=1e-3)
    assert np.allclose(fut["points"][:, 1:], 0, atol=1e-6)
    steps, valid = s.future_at_steps(T0 + 1.0, 0.3, 10)
    assert valid.all() and np.allclose(steps[:, 0], SPEED * 0.3 * np.arange(1, 11), atol=0.02)
    # near the end of the log the path is short, and steps past the end are invalid
    steps, valid = s.future_at_steps(T0 + 5.0, 0.3, 10)
    assert valid[:3].all() and not valid[-1]


def test_actual_bumpiness_is_the_imu_variance_over_the_last_second(folder):
    s = LogSession(folder / "agent_ep.mcap", background=False)
    times, bump = s.actual_bumpiness(T0 + 1.0, 0.3, 10)
    # the log bumps (z acc +-3) between 2 and 3 s: the window ending at 2.5 s sees it
    i = int(np.argmin(np.abs(times - 1.5)))
    assert bump[i] > 1.0 and bump[0] < 0.05
    s.wait_series()
    assert s.series is not None and not s.series_error
    assert {"zacc", "speed", "bumpiness", "cost", "latency", "bumpiness_imu"} <= set(s.series)
    assert np.allclose(s.series["speed"][:, 1], SPEED)
    csv = s.series_csv().splitlines()
    assert csv[0] == "series,t,value" and any(line.startswith("speed,") for line in csv)


def test_a_truncated_log_opens_up_to_its_last_good_chunk(folder):
    s = LogSession(folder / "truncated.mcap", background=False)
    assert s.truncated and s.damage
    # indexed by walking the record headers (no payload kept in memory), and it
    # holds every message a full streaming read finds
    assert s.reader.chunk_count > 0 and s.reader.in_memory == 0
    # no full streaming read either: only the last chunk (its indexes may be cut) and the first (channels)
    assert s.reader.chunk_reads <= 2
    assert sum(len(ti.times) for ti in s.topics.values()) == LogReader(folder / "truncated.mcap").message_count
    assert s.metadata.world_seed == 7 and s.metadata.mode == "navigate" and s.end_metadata == {}
    n = s.count("color")
    assert 10 <= n < 40  # about 4 s were written; the cut chunk is lost
    st = s.state_at(s.end_time)
    assert st["color"][0] == n - 1


@pytest.mark.parametrize("name", ["corrupt.mcap", "notmcap.mcap"])
def test_a_corrupt_log_gives_a_clear_error(folder, name):
    with pytest.raises(LogError) as err:
        LogSession(folder / name, background=False)
    assert name in str(err.value) or "MCAP" in str(err.value)


def test_a_log_written_by_another_tool_opens(tmp_path):
    """mcap_ros2's own writer, another robot name, only some topics."""
    import cv2
    from mcap_ros2.writer import Writer

    from cropnav.dashboard.bench_replay import frame_rgb

    path = tmp_path / "foreign.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        s_img = w.register_msgdef("sensor_msgs/msg/CompressedImage", msgdef("sensor_msgs/msg/CompressedImage"))
        s_odom = w.register_msgdef("nav_msgs/msg/Odometry", msgdef("nav_msgs/msg/Odometry"))
        for i in range(30):
            t = 50.0 + i * 0.1
            hdr = {"stamp": {"sec": int(t), "nanosec": int(round((t % 1) * 1e9))}, "frame_id": "cam"}
            ok, jpeg = cv2.imencode(".jpg", frame_rgb(i)[:, :, ::-1])
            w.write_message(
                "/rover/camera/color/compressed",
                s_img,
                {"header": hdr, "format": "jpeg", "data": jpeg.tobytes()},
                log_time=int(t * 1e9),
                publish_time=int(t * 1e9),
            )
            odom = {
                "header": {**hdr, "frame_id": "odom"},
                "child_frame_id": "base_link",
                "pose": {
                    "pose": {
                        "position": {"x": t - 50.0, "y": 0.0, "z": 0.0},
                        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                    },
                    "covariance": [0.0] * 36,
                },
                "twist": {
                    "twist": {"linear": {"x": 1.0, "y": 0.0, "z": 0.0}, "angular": {"x": 0.0, "y": 0.0, "z": 0.0}},
                    "covariance": [0.0] * 36,
                },
            }
            w.write_message("/rover/odom", s_odom, odom, log_time=int(t * 1e9) + 1000, publish_time=int(t * 1e9))
        w.finish()
    s = LogSession(path, background=False)
    assert (
        s.roles["color"].topic == "/rover/camera/color/compressed" and s.count("color") == 30 and s.count("odom") == 30
    )
    st = s.state_at(51.05)
    assert st["color"][0] == 10 and abs(st["odom"][2].pose.pose.position.x - 1.0) < 1e-9
    fut = s.future_path(51.0)
    assert len(fut["points"]) == 20 and np.allclose(fut["points"][:, 0], fut["times"], atol=1e-6)
    # and the replay serves its frames (no camera model, plan or status in it: no overlay, no HUD)
    with TestClient(create_replay_app(path), base_url="http://127.0.0.1") as c:
        assert c.post("/api/replay/open", json={"name": "foreign.mcap"}).status_code == 200
        data = c.get("/api/replay/frame", params={"t": 51.05}).content
        header, jpeg = decode_frame_header(data)
        x = header["replay"]
        assert x["index"] == 10 and x["camera"] is None and x["plan_index"] == -1 and x["status"] is None
        assert attached_plan(data) is None
        assert abs(header["speed"] - 1.0) < 1e-9 and len(x["future"]["points"]) >= 19 and x["future"]["runs"] == []
        assert c.get("/api/replay/series", params={"wait": 10}).json()["ready"]
        gif = c.get("/api/replay/clip", params={"start": 50.0, "end": 50.5})
        assert gif.status_code == 200


# --- the REST API ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    import torch

    from cropnav.planner.models import build_model, save_model

    torch.manual_seed(0)
    m = build_model(
        "crop_lstm",
        camera=log_camera(),
        image_width=64,
        image_height=36,
        hidden=32,
        image_embed=32,
        state_embed=16,
        action_embed=8,
        crop_channels=8,
        crop_embed=16,
    )
    path = tmp_path_factory.mktemp("models") / "tiny_crop.pt"
    save_model(path, m)
    return path


@pytest.fixture(scope="module")
def client(folder, model_file, tmp_path_factory):
    empty_weights = tmp_path_factory.mktemp("weights")  # no shipped weights: listed, not available
    app = create_replay_app(folder, models=[model_file], weights_dir=empty_weights)
    with TestClient(app, base_url="http://127.0.0.1") as c:
        yield c


def test_api_lists_opens_and_serves_frames(client):
    logs = client.get("/api/logs").json()["logs"]
    assert "agent_ep.mcap" in [l["name"] for l in logs]
    r = client.post("/api/replay/open", json={"name": "agent_ep.mcap"})
    assert r.status_code == 200, r.text
    s = r.json()
    assert s["frames"] == 60 and len(s["frame_times"]) == 60 and s["open_seconds"] < 1.0
    for t, want_index in ((T0 + 0.0, 0), (T0 + 2.25, 22), (T0 + 5.5, 55)):
        r = client.get("/api/replay/frame", params={"t": t, "seq": 7})
        assert r.status_code == 200
        header, jpeg = decode_frame_header(r.content)
        x = header["replay"]
        assert header["seq"] == 7 and x["index"] == want_index and jpeg[:2] == b"\xff\xd8" and jpeg[-2:] == b"\xff\xd9"
        assert x["camera"]["width"] == 336 and x["status"]["mode"] == "navigate"
        if t > T0 + 0.3:
            plan = decode_plan(attached_plan(r.content))[0]  # the live binary plan message, after the JPEG
            assert plan["K"] == 8 and plan["index"] == x["plan_index"] == int((t - T0 - 0.25) // 0.5)
            assert x["truth"]["chosen_error"]["steps"] >= 1
        if t < T0 + 5:
            assert x["future"]["runs"] and x["future"]["complete"]
    # a plan the page already has is not sent again
    r = client.get("/api/replay/frame", params={"t": T0 + 2.25, "have_plan": 4})
    assert attached_plan(r.content) is None and decode_frame_header(r.content)[0]["replay"]["plan_index"] == 4
    st = client.get("/api/replay/state", params={"t": T0 + 2.25}).json()["topics"]
    assert st["color"]["index"] == 22 and st["plan"]["index"] == 4


def test_api_refuses_bad_requests_with_a_message(client):
    client.post("/api/replay/open", json={"name": "agent_ep.mcap"})
    cases = [
        (client.post("/api/replay/open", json={"name": "../../etc/passwd"}), 404, "not a log in the library"),
        (client.post("/api/replay/open", json={"name": "corrupt.mcap"}), 422, "cannot open"),
        (client.post("/api/replay/open", json={"path": "/etc/passwd"}), 422, "name"),
        (client.get("/api/replay/frame", params={"t": T0 + 100}), 422, "outside the log"),
        (client.get("/api/replay/frame", params={"t": "nan"}), 422, "finite"),
        (client.get("/api/replay/frame", params={"t": "abc"}), 422, "t"),
        (client.post("/api/replay/predict", json={"t": T0 + 1, "model": "nope"}), 404, "unknown model"),
        (client.post("/api/replay/predict", json={"t": T0 + 1, "model": "crop_lstm"}), 404, "no weights"),
        (client.post("/api/replay/predict", json={"t": T0 + 1, "model": "/etc/passwd"}), 404, "unknown model"),
        (client.get("/api/replay/clip", params={"start": T0 + 2, "end": T0 + 1}), 422, "after start"),
        (client.get("/api/replay/clip", params={"start": T0, "end": T0 + 1, "format": "avi"}), 422, "format"),
    ]
    for r, code, text in cases:
        assert r.status_code == code, (r.status_code, r.text)
        assert text in r.json()["detail"], r.json()
    # the open log is still the good one
    assert client.get("/api/replay/frame", params={"t": T0 + 1}).status_code == 200


def test_api_predict_here_runs_a_model_and_scores_it(client, model_file):
    client.post("/api/replay/open", json={"name": "agent_ep.mcap"})
    models = client.get("/api/replay/models").json()["models"]
    ids = {m["id"]: m for m in models}
    assert ids["crop_lstm"]["available"] is False and ids[str(model_file)]["available"]
    body = {"t": T0 + 1.0, "model": str(model_file), "samples": 5, "commands": [[1.0, 0.0], [1.0, 0.2]], "seed": 3}
    r = client.post("/api/replay/predict", json=body)
    assert r.status_code == 200, r.text
    p = r.json()
    assert p["K"] == 7 and p["sources"] == ["logged", "typed"] + ["sampled"] * 5 and p["H"] == 10
    assert np.allclose(p["commands"][0], [[SPEED, 0.0]] * 10) and np.allclose(p["commands"][1][1:], [[1.0, 0.2]] * 9)
    assert len(p["polylines"]) == 7 and p["actual"]["steps"] == 10
    # the error is the mean distance between predicted and driven positions
    P = np.array(p["positions"])
    A = np.array(p["actual"]["positions"])
    assert np.allclose(p["ade"], np.linalg.norm(P[:, :, :2] - A[None, :, :2], axis=2).mean(axis=1), atol=2e-3)
    assert p["best"] == int(np.argmin(p["ade"]))
    bad = client.post("/api/replay/predict", json={**body, "commands": [[9.0, 0.0]]})
    assert bad.status_code == 422 and "speed" in bad.json()["detail"]
    none = client.post("/api/replay/predict", json={"t": T0 + 1.0, "model": str(model_file), "logged": False})
    assert none.status_code == 422 and "no command sequences" in none.json()["detail"]


def test_api_exports_series_and_clips(client):
    client.post("/api/replay/open", json={"name": "agent_ep.mcap"})
    r = client.get("/api/replay/series", params={"format": "csv"})
    assert (
        r.status_code == 200
        and r.text.startswith("series,t,value")
        and "attachment" in r.headers["content-disposition"]
    )
    j = client.get("/api/replay/series", params={"wait": 10}).json()
    assert j["ready"] and len(j["data"]["speed"]) == 180
    gif = client.get("/api/replay/clip", params={"start": T0 + 1, "end": T0 + 1.5, "format": "gif"})
    assert gif.status_code == 200 and gif.content[:6] in (b"GIF89a", b"GIF87a") and gif.headers["x-frames"] == "6"
    mp4 = client.get("/api/replay/clip", params={"start": T0 + 1, "end": T0 + 1.5, "format": "mp4"})
    assert mp4.status_code == 200 and mp4.content[4:8] == b"ftyp"


def test_the_page_is_served_in_replay_mode(client):
    html = client.get("/").text
    assert '<body class="replay">' in html and "/static/replay.js" in html
    assert client.get("/static/replay.js").status_code == 200


def test_truncated_log_opens_through_the_api_with_a_notice(client):
    r = client.post("/api/replay/open", json={"name": "truncated.mcap"})
    assert r.status_code == 200 and r.json()["truncated"] and "truncated" in r.json()["notice"]


def test_the_3d_scene_follows_the_replayed_time(folder):
    app = create_replay_app(folder, viser_port=0)
    with TestClient(app, base_url="http://127.0.0.1") as c:
        c.post("/api/replay/open", json={"name": "agent_ep.mcap"})
        scene = app.state.holder["scene"]
        assert scene is not None and c.get("/api/config").json()["viser_port"] == scene.port
        c.get("/api/replay/series", params={"wait": 10})
        c.get("/api/replay/frame", params={"t": T0 + 3.0})
        scene.update()
        view = app.state.holder["replay"].view
        R, p = view.pose()
        assert abs(p[0] - SPEED * 2.99) < 0.05 and len(view.path) > 10 and view.depth_array() is not None
        assert scene.updates >= 1 and np.allclose(scene.robot.position, p)
        assert scene._seen.get("future") is view.future_odom and len(view.future_odom) > 50


def test_a_damaged_chunk_gives_a_clear_error_and_the_rest_still_reads(folder, tmp_path):
    from mcap.reader import make_reader

    path = tmp_path / "damaged.mcap"
    shutil.copy(folder / "agent_ep.mcap", path)
    with open(path, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    bad = chunks[len(chunks) // 2]
    data = bytearray(path.read_bytes())
    data[bad.chunk_start_offset + 80 : bad.chunk_start_offset + 400] = b"\x00" * 320
    path.write_bytes(bytes(data))
    app = create_replay_app(tmp_path)
    with TestClient(app, base_url="http://127.0.0.1") as c:
        assert c.post("/api/replay/open", json={"name": "damaged.mcap"}).status_code == 200
        t_bad = (bad.message_start_time + bad.message_end_time) / 2e9
        r = c.get("/api/replay/frame", params={"t": t_bad})
        assert r.status_code == 422 and "cannot read the log" in r.json()["detail"]
        # a frame in an intact chunk reads; its future path may be lost with the damaged one
        r = c.get("/api/replay/frame", params={"t": chunks[0].message_start_time / 1e9})
        assert r.status_code == 200
        future = decode_frame_header(r.content)[0]["replay"]["future"]
        assert future["runs"] or "error" in future
        # the whole-log series skip the damaged chunk's messages
        j = c.get("/api/replay/series", params={"wait": 10}).json()
        assert j["ready"] and 0 < len(j["data"]["speed"]) < 180 and not j["error"]


def test_the_command_line_defaults_to_loopback_and_refuses_a_missing_log(tmp_path, capsys):
    from cropnav.dashboard.replay import build_parser, main

    args = build_parser().parse_args(["x.mcap"])
    assert args.host == "127.0.0.1" and args.port == 8080 and args.viser_port == 8081
    assert main([str(tmp_path / "missing.mcap")]) == 2
    assert "no such file" in capsys.readouterr().out


def test_each_page_has_its_own_open_log(client):
    a, b = {"X-Client-Id": "pageA123"}, {"X-Client-Id": "pageB456"}
    assert client.post("/api/replay/open", json={"name": "agent_ep.mcap"}, headers=a).status_code == 200
    assert client.post("/api/replay/open", json={"name": "col/episodes/ep_00000.mcap"}, headers=b).status_code == 200
    ha = decode_frame_header(client.get("/api/replay/frame", params={"t": T0 + 1.5, "client": "pageA123"}).content)[0]
    hb = decode_frame_header(client.get("/api/replay/frame", params={"t": T0 + 1.5, "client": "pageB456"}).content)[0]
    assert ha["replay"]["frames"] == 60 and hb["replay"]["frames"] == 20
    r = client.get("/api/replay/frame", params={"t": T0 + 1.5, "client": "nobody12"})
    assert r.status_code == 409 and "no log is open" in r.json()["detail"]
