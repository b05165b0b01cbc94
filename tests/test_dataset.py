"""`cropnav dataset build`: real simulator episodes -> labelled shards, and damaged logs."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer as Ros2Writer
from planner_synthetic import poses_streams, simulate_episode
from wire_helpers import copy_log

from cropnav.planner.data import ShardDataset, split_indices
from cropnav.planner.labels import LabelConfig, make_samples
from cropnav.planner.models.common import (
    ModelConfig,  # before the simulator renders: torchvision's import crashes after EGL is up
)
from cropnav.robot_agent.dataset import (
    DEFAULT_HEIGHT,
    DEFAULT_WIDTH,
    BuildConfig,
    build,
    filter_samples,
    main,
)
from cropnav.robot_agent.driver import Command
from cropnav.robot_agent.wire import TOPICS, EpisodeMetadata, Recorder, drive_message, reading_messages

SPEED = 1.0  # m/s, constant straight drive on the straw path
SECONDS = 8.0
H, DT = 10, 0.3
FIELDS = ("rgb", "depth_mm", "state", "actions", "dp", "dr", "bump", "positions", "episode", "stamp")
LABELS = ("state", "actions", "dp", "dr", "bump", "positions")


# --------------------------------------------------------------------------------------------
# fixtures and helpers
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sim_episode(tmp_path_factory):
    """8 s of the simulator driving straight at 1 m/s from the start of world 0, recorded."""
    from cropnav.robot_agent.sim import SimDriver

    root = tmp_path_factory.mktemp("sim")
    path = root / "straight.mcap"
    drv = SimDriver(world_seed=0)
    try:
        cmd = Command(speed=SPEED, steering=0.0)
        with Recorder(path, metadata=EpisodeMetadata(mode="collect", world_seed=0, label="test")) as rec:
            for _ in range(int(round(SECONDS * 10))):
                drv.send(cmd)
                rec.write(TOPICS.CMD_APPLIED, drive_message(cmd, drv.time), log_time=drv.time)
                for reading in drv.advance(0.1):
                    for topic, msg in reading_messages([reading], drv.camera):
                        rec.write(topic, msg, log_time=reading.stamp)
        gt = drv.ground_truth_trace()
        camera = drv.camera
    finally:
        drv.close()
    return SimpleNamespace(path=path, gt=gt, camera=camera, frames=int(round(SECONDS * 10)))


def load(root: Path) -> dict[str, np.ndarray]:
    info = json.loads((root / "index.json").read_text())
    out = {}
    for f in FIELDS:
        parts = [np.load(root / s["dir"] / f"{f}.npy") for s in info["shards"]]
        out[f] = np.concatenate(parts) if parts else np.zeros(0)
    return out


def by_stamp(d: dict[str, np.ndarray]) -> dict[int, int]:
    return {int(round(t * 1000)): i for i, t in enumerate(d["stamp"])}


@pytest.fixture(scope="module")
def full(sim_episode, tmp_path_factory):
    out = tmp_path_factory.mktemp("full") / "data"
    index = build([sim_episode.path], out, progress=False, echo=lambda *_: None)
    return SimpleNamespace(out=out, index=index, data=load(out))


def rewrite_with_mcap_ros2(src: Path, dst: Path, *, edit=None, jitter_ns: int = 2_000_000) -> Path:
    """Re-encode every message with mcap-ros2-support's own writer (its CDR encoder, its MCAP
    settings), from the schemas stored in the source; log time = header stamp + a receive delay;
    no cropnav metadata."""
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        w = Ros2Writer(g, chunk_size=256 * 1024)
        schemas = {}
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            if schema.name not in schemas:
                schemas[schema.name] = w.register_msgdef(schema.name, schema.data.decode())
            if edit is not None:
                edit(channel.topic, decoded)
            t = message.log_time + jitter_ns
            w.write_message(channel.topic, schemas[schema.name], decoded, log_time=t, publish_time=t)
        w.finish()
    return dst


def assert_same_samples(part: dict, full_data: dict, *, images: bool = True) -> None:
    """Every sample of ``part`` is the sample of the full log with the same stamp."""
    idx = by_stamp(full_data)
    assert len(part["stamp"]) > 0
    for i, t in enumerate(part["stamp"]):
        j = idx.get(int(round(t * 1000)))
        assert j is not None, f"sample at t={t:.3f} is not in the full build"
        for f in LABELS:
            np.testing.assert_allclose(part[f][i], full_data[f][j], rtol=1e-5, atol=1e-6, err_msg=f"{f} at t={t:.3f}")
        if images:
            assert np.array_equal(part["rgb"][i], full_data["rgb"][j]) and np.array_equal(
                part["depth_mm"][i], full_data["depth_mm"][j]
            )


def _gt_pose(gt, t):
    """True (x, y, yaw) at times t, interpolated from the 100 Hz ground-truth trace."""
    yaw = np.unwrap(gt["yaw"])
    return np.interp(t, gt["t"], gt["x"]), np.interp(t, gt["t"], gt["y"]), np.interp(t, gt["t"], yaw)


# --------------------------------------------------------------------------------------------
# a real episode
# --------------------------------------------------------------------------------------------


def test_samples_shapes_and_counts(sim_episode, full):
    d, index = full.data, full.index
    n = len(d["stamp"])
    # One sample per frame with 3 s of future and the 1 s of IMU history its first bump
    # window needs (t + dt - 1 s >= the first IMU stamp): frames at 0.1 ... 8.0 s, starts
    # t in [0.7, 5.0] s.
    expected = sim_episode.frames - round(H * DT * 10) - round((1.0 - DT) * 10 - 1)
    assert abs(n - expected) <= 1, (n, expected)
    assert index["count"] == n and index["image_width"] == DEFAULT_WIDTH and index["image_height"] == DEFAULT_HEIGHT
    assert d["rgb"].shape == (n, 64, 112, 3) and d["rgb"].dtype == np.uint8
    assert d["depth_mm"].shape == (n, 64, 112) and d["depth_mm"].dtype == np.uint16
    assert d["actions"].shape == (n, H, 2) and d["dp"].shape == (n, H, 3) and d["bump"].shape == (n, H)
    assert d["rgb"].std() > 5  # a real picture, not a blank
    assert (d["episode"] == 0).all() and np.all(np.diff(d["stamp"]) > 0)  # time order within the episode
    # the camera comes from camera_info + tf_static
    cam = index["camera"]
    assert (cam["width"], cam["height"], cam["fx"]) == (336, 188, pytest.approx(sim_episode.camera.fx))
    np.testing.assert_allclose(cam["T_base_camera"], sim_episode.camera.T_base_camera, atol=1e-9)
    md = index["metadata"]
    src = md["sources"][0]
    assert src["file"] == str(sim_episode.path) and src["world_seed"] == 0 and src["status"] == "ok"
    assert src["samples"] == n and src["episode"]["mode"] == "collect"
    assert md["labels"]["horizon"] == H and md["labels"]["dt"] == DT
    assert md["split"]["test_episodes"] == []  # one episode: nothing to hold out
    ds = ShardDataset(full.out)
    item = ds[0]
    assert tuple(item["image"].shape) == (4, 64, 112)


def test_labels_match_the_simulator_ground_truth(sim_episode, full):
    d, gt = full.data, sim_episode.gt
    settled = d["stamp"] >= 1.5  # after the car has reached its speed
    assert settled.sum() > 20
    # commands: the constant one
    np.testing.assert_allclose(d["actions"][..., 0], SPEED, atol=1e-6)
    np.testing.assert_allclose(d["actions"][..., 1], 0.0, atol=1e-6)
    # a straight constant-speed drive: dp_x ~ speed * dt, nothing sideways, no turning
    dpx = d["dp"][settled][..., 0]
    assert abs(float(np.median(dpx)) - SPEED * DT) < 0.03, np.median(dpx)
    assert np.abs(d["dp"][settled][..., 1]).max() < 0.03 and np.abs(d["dr"][settled][..., 2]).max() < 0.05
    # against the true trajectory: the step length and its direction in the previous body frame
    t = d["stamp"][:, None] + DT * np.arange(H + 1)[None, :]
    x, y, yaw = _gt_pose(gt, t)
    dx, dy = np.diff(x, axis=1), np.diff(y, axis=1)
    c, s = np.cos(yaw[:, :-1]), np.sin(yaw[:, :-1])
    true_dp = np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)
    err = np.abs(d["dp"][..., :2] - true_dp)
    assert err.max() < 0.03, err.max()  # VIO: few-mm noise, 1% scale error
    np.testing.assert_allclose(d["dr"][..., 2], np.diff(yaw, axis=1), atol=0.02)
    # state: forward velocity from the odometry twist (the car slows on a root, so: the true speed)
    np.testing.assert_allclose(d["state"][:, 0], np.interp(d["stamp"], gt["t"], gt["speed"]), atol=0.1)
    # bumpiness: small where every wheel stayed on the straw during the window, and close
    # to the variance of the true z acceleration (plus the IMU's white noise)
    ends = d["stamp"][:, None] + DT * np.arange(1, H + 1)[None, :]
    straw_checked = 0
    for i in range(len(ends)):
        for h in range(H):
            w = (gt["t"] > ends[i, h] - 1.0) & (gt["t"] <= ends[i, h])
            true_var = float(np.var(gt["acc_z"][w]))
            assert abs(d["bump"][i, h] - true_var) < 0.05 + 0.3 * true_var, (i, h, d["bump"][i, h], true_var)
            # straw only, also in the 0.5 s before the window (the suspension rings on after a root)
            calm = (gt["t"] > ends[i, h] - 1.5) & (gt["t"] <= ends[i, h])
            if (gt["terrain"][calm] == 0).all():
                assert d["bump"][i, h] < 0.2, (ends[i, h], d["bump"][i, h])  # straw ~0.01-0.1 (docs/SIM.md)
                straw_checked += 1
    assert straw_checked > 100
    assert d["bump"].max() > 1.0  # the root crossed at about 3.5 s is seen


# --------------------------------------------------------------------------------------------
# damaged and odd logs
# --------------------------------------------------------------------------------------------


def test_truncated_log_gives_fewer_samples_none_mislabelled(sim_episode, full, tmp_path, capsys):
    data = sim_episode.path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    out = tmp_path / "data"
    index = build([cut], out, progress=False)
    printed = capsys.readouterr().out
    assert "cut.mcap" in printed and "TRUNCATED" in printed
    part = load(out)
    assert 0 < len(part["stamp"]) < len(full.data["stamp"])
    assert_same_samples(part, full.data)
    src = index["metadata"]["sources"][0]
    assert src["status"] == "truncated" and src["reason"] and src["world_seed"] == 0


def test_garbage_files_are_skipped_with_their_names(sim_episode, full, tmp_path, capsys):
    folder = tmp_path / "logs"
    folder.mkdir()
    (folder / "a_good.mcap").write_bytes(sim_episode.path.read_bytes())
    (folder / "b_garbage.mcap").write_bytes(np.random.default_rng(0).bytes(50_000))
    (folder / "c_only_magic.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 64)
    (folder / "notes.txt").write_text("not a log")
    out = tmp_path / "data"
    assert main(["build", str(folder), "-o", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "b_garbage.mcap: skipped: not an MCAP file" in printed
    assert "c_only_magic.mcap: skipped" in printed
    assert "wrote" in printed and "1 of 3 episode(s) (2 skipped" in printed
    index = json.loads((out / "index.json").read_text())
    assert index["count"] == len(full.data["stamp"])
    assert [s["status"] for s in index["metadata"]["sources"]] == ["ok", "skipped", "skipped"]
    assert set(index["episodes"]) == {"0"}  # ids are positions in the input list


def test_odometry_gap_yields_no_sample_spanning_it(sim_episode, full, tmp_path):
    odom = "/raicart/" + TOPICS.ODOM.name
    gap_log = copy_log(
        sim_episode.path, tmp_path / "gap.mcap", keep=lambda topic, t: not (topic == odom and 3.0 <= t < 4.0)
    )
    out = tmp_path / "data"
    index = build([gap_log], out, progress=False, echo=lambda *_: None)
    part = load(out)
    t0, t1 = 2.99, 4.0  # the last odometry stamp before the gap, the first after it (30 Hz)
    t = part["stamp"]
    spanning = (t < t1) & (t + H * DT > t0)
    assert not spanning.any(), t[spanning]
    assert 0 < len(t) < len(full.data["stamp"])
    assert_same_samples(part, full.data)
    assert index["metadata"]["sources"][0]["dropped"]["labeller"] > 0


def test_missing_commands_yield_no_sample_spanning_them(sim_episode, full, tmp_path):
    cmd = "/raicart/" + TOPICS.CMD_APPLIED.name
    log = copy_log(
        sim_episode.path, tmp_path / "nocmd.mcap", keep=lambda topic, t: not (topic == cmd and 3.0 <= t < 4.0)
    )
    out = tmp_path / "data"
    build([log], out, progress=False, echo=lambda *_: None)
    part = load(out)
    t = part["stamp"]
    # the command of 2.9 s holds until 3.15 s (max_cmd_age); the next one comes at 4.0 s
    spanning = (t < 4.0) & (t + H * DT > 2.9 + LabelConfig().max_cmd_age)
    assert not spanning.any(), t[spanning]
    assert 0 < len(t) < len(full.data["stamp"])
    assert_same_samples(part, full.data)


def test_imu_gap_is_filtered_even_where_make_samples_accepts_it():
    # An IMU dropout of 0.5 s leaves enough samples in each 1 s window for make_samples.
    streams = poses_streams(
        duration=10.0, position_fn=lambda t: np.stack([t, 0 * t, 0 * t], axis=1), yaw_fn=lambda t: 0 * t
    )
    keep = ~((streams.imu_stamps >= 5.0) & (streams.imu_stamps < 5.5))

    gappy = dataclasses.replace(streams, imu_stamps=streams.imu_stamps[keep], imu_accel_z=streams.imu_accel_z[keep])
    label = LabelConfig()
    raw = make_samples(gappy, config=label)
    kept, dropped = filter_samples(raw, gappy, label, BuildConfig(), damaged=False)
    its = gappy.imu_stamps
    a, b = its[its < 5.0].max(), its[its >= 5.5].min()  # the samples either side of the dropout
    windows_touch = (raw.stamp + DT - 1.0 < b) & (raw.stamp + H * DT > a)
    assert windows_touch.any()  # make_samples kept samples whose bump windows span the gap ...
    assert len(kept) == len(raw) - windows_touch.sum() and dropped == {"imu_gap": int(windows_touch.sum())}
    k_touch = (kept.stamp + DT - 1.0 < b) & (kept.stamp + H * DT > a)
    assert not k_touch.any()  # ... filter_samples does not


def test_damaged_end_does_not_hold_the_last_command():
    # A cut-off log whose command stream ends before the sensors (random commands every 0.1 s):
    # make_samples holds the last command for max_cmd_age, right for a log that ended there,
    # wrong for one that was cut off.
    streams, _ = simulate_episode(seed=3, duration=12.0)
    label = LabelConfig()
    full = make_samples(streams, config=label)
    keep = streams.cmd_stamps <= 8.0 + 1e-9
    cut = dataclasses.replace(
        streams,
        cmd_stamps=streams.cmd_stamps[keep],
        cmd_speed=streams.cmd_speed[keep],
        cmd_steering=streams.cmd_steering[keep],
    )
    raw = make_samples(cut, config=label)
    at = {round(t * 1000): i for i, t in enumerate(full.stamp)}

    def wrong(s):
        return [t for i, t in enumerate(s.stamp) if not np.allclose(s.actions[i], full.actions[at[round(t * 1000)]])]

    assert wrong(raw)  # samples ending in (8.0, 8.25] hold the 8.0 s command
    kept, dropped = filter_samples(raw, cut, label, BuildConfig(), damaged=True)
    assert not wrong(kept) and dropped["damaged_end"] == len(wrong(raw)) and len(kept) > 0
    assert np.all(kept.stamp + H * DT <= 8.1 + 1e-6)
    intact, _ = filter_samples(raw, cut, label, BuildConfig(), damaged=False)
    assert len(intact) == len(raw)


@pytest.mark.parametrize("damage", ["zeroes", "bit_flip"])
def test_corrupt_chunk_inside_an_indexed_log(sim_episode, full, tmp_path, capsys, damage):
    # Summary and footer intact, a chunk damaged: zstd notices zeroes; a single flipped bit
    # may decompress fine, and only the chunk CRC (validated) catches it.
    data = bytearray(sim_episode.path.read_bytes())
    if damage == "zeroes":
        mid = len(data) // 2
        data[mid : mid + 2000] = bytes(2000)
    else:
        data[int(len(data) * 0.7)] ^= 0x10
    bad = tmp_path / "corrupt.mcap"
    bad.write_bytes(bytes(data))
    out = tmp_path / "data"
    index = build([bad], out, progress=False)
    assert "corrupt.mcap" in capsys.readouterr().out
    src = index["metadata"]["sources"][0]
    assert src["status"] == "truncated" and "read error" in src["reason"], src
    part = load(out)
    assert 0 < len(part["stamp"]) < len(full.data["stamp"])
    assert_same_samples(part, full.data)


def test_log_from_another_writer_builds_the_same_samples(sim_episode, full, tmp_path):
    other = rewrite_with_mcap_ros2(sim_episode.path, tmp_path / "other.mcap")
    with open(other, "rb") as f:
        assert "mcap-ros2-support" in make_reader(f).get_header().library
    out = tmp_path / "data"
    index = build([other], out, progress=False, echo=lambda *_: None)
    part = load(out)
    assert len(part["stamp"]) == len(full.data["stamp"])  # header stamps, not log times, are used
    assert_same_samples(part, full.data)
    src = index["metadata"]["sources"][0]
    assert src["status"] == "ok" and src["world_seed"] is None and src["episode"] == {}


def test_cameras_must_agree(sim_episode, tmp_path, capsys):
    info = "/raicart/" + TOPICS.CAMERA_INFO.name

    def wider(topic, msg):
        if topic == info:
            k = list(msg.k)
            k[0] *= 1.1
            msg.k = k

    other = rewrite_with_mcap_ros2(sim_episode.path, tmp_path / "zoomed.mcap", edit=wider)
    out = tmp_path / "data"
    assert main(["build", str(sim_episode.path), str(other), "-o", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "zoomed.mcap" in err and "camera differs" in err and "fx" in err
    assert not (out / "index.json").exists()  # checked before anything is written


def test_two_episodes_split_and_info(sim_episode, full, tmp_path, capsys):
    second = tmp_path / "second.mcap"
    second.write_bytes(sim_episode.path.read_bytes())
    out = tmp_path / "data"
    args = [
        "build",
        str(sim_episode.path),
        str(second),
        "-o",
        str(out),
        "--no-progress",
        "--width",
        "56",
        "--height",
        "32",
    ]
    assert main(args) == 0
    assert main(args) == 2  # exists
    assert "--overwrite" in capsys.readouterr().err
    assert main([*args, "--overwrite"]) == 0
    index = json.loads((out / "index.json").read_text())
    n = len(full.data["stamp"])
    assert index["count"] == 2 * n and index["episodes"] == {"0": n, "1": n}
    assert (index["image_width"], index["image_height"]) == (56, 32)
    split = index["metadata"]["split"]
    # rule 'last' is what `cropnav train` does by default: the highest episode id is the test set
    ds = ShardDataset(out)
    uniq = sorted(set(ds.episodes().tolist()))
    assert split["test_episodes"] == uniq[-1:] == [1] and split["rule"] == "last"
    ref = split_indices(ds.episodes(), test_episodes=split["test_episodes"], val_fraction=0.2)
    assert split["counts"] == {k: len(v) for k, v in ref.items()} and split["counts"]["test"] == n
    capsys.readouterr()
    assert main(["info", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"{2 * n} samples" in printed and "56x32" in printed and "second.mcap" in printed
    assert "test episode(s) [1]" in printed
    assert (
        main(
            [
                "build",
                str(sim_episode.path),
                str(second),
                "-o",
                str(out),
                "--overwrite",
                "--no-progress",
                "--test-episode",
                "0",
            ]
        )
        == 0
    )
    assert json.loads((out / "index.json").read_text())["metadata"]["split"]["test_episodes"] == [0]
    assert main(["info", str(tmp_path / "nothing")]) == 2


def test_default_resolution_is_the_models():
    cfg = ModelConfig()
    assert (DEFAULT_WIDTH, DEFAULT_HEIGHT) == (cfg.image_width, cfg.image_height)


def test_the_builder_reads_logs_through_the_one_reader():
    # the robot layer builds data sets; it reads logs only through robot_agent.wire's LogReader
    import ast

    src = Path(__file__).resolve().parents[1] / "robot_agent" / "dataset.py"
    names = set()
    for node in ast.walk(ast.parse(src.read_text())):
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            names |= (
                {a.name for a in node.names}
                if isinstance(node, ast.Import)
                else {"." * node.level + (node.module or "")}
            )
    assert ".wire" in names  # robot_agent/wire, from robot_agent/dataset.py
    assert not any(n.split(".")[0] in ("mcap", "mcap_ros2", "dashboard") for n in names), names


def test_the_index_keeps_metadata_set_after_the_last_shard(tmp_path):
    from planner_synthetic import make_camera

    from cropnav.planner.data import ShardWriter

    w = ShardWriter(tmp_path / "ds", image_width=8, image_height=4, camera=make_camera(), shard_size=2, horizon=2)
    for _ in range(2):  # exactly one full shard: the buffer is empty at close
        w.add(
            {
                "rgb": np.zeros((4, 8, 3), np.uint8),
                "depth_mm": np.zeros((4, 8), np.uint16),
                "state": np.zeros(8),
                "actions": np.zeros((2, 2)),
                "dp": np.zeros((2, 3)),
                "dr": np.zeros((2, 3)),
                "bump": np.zeros(2),
                "episode": 0,
            }
        )
    w.index["metadata"] = {"sources": {"0": "the last episode's report"}}
    w.close()
    info = json.loads((tmp_path / "ds" / "index.json").read_text())
    assert info["count"] == 2 and info["metadata"] == {"sources": {"0": "the last episode's report"}}
    assert len(ShardDataset(tmp_path / "ds")) == 2


@pytest.mark.parametrize(
    "ended_by, damaged, extra",
    [("stuck", "", True), ("collision", "", True), ("time_limit", "", False), ("stuck", "cut at byte 9", False)],
)
def test_hold_after_termination_applies_to_intact_terminated_episodes_only(ended_by, damaged, extra):
    from cropnav.robot_agent.dataset import BuildConfig, Streams, episode_samples, hold_seconds

    es = poses_streams(duration=8.0, position_fn=lambda t: np.stack([t, 0 * t, 0 * t], axis=1), yaw_fn=lambda t: 0 * t)
    st = Streams(
        origin_ns=0, streams=es, color_ns=np.zeros(0, np.int64), depth_ns=np.zeros(0, np.int64), damaged=damaged
    )
    label = LabelConfig()
    base, _ = episode_samples(st, label, BuildConfig(hold_after_termination=0.0), ended_by=ended_by)
    assert hold_seconds(BuildConfig(), label) == 3.0  # on by default (the horizon): the shipped weights' data
    held, _ = episode_samples(st, label, BuildConfig(hold_after_termination=3.0), ended_by=ended_by)
    assert (len(held) > len(base) + 20) is extra  # 3 s more of 10 Hz frames start windows


def test_a_continued_log_is_held_for_what_it_lacks_of_the_horizon():
    from cropnav.robot_agent.dataset import BuildConfig, Streams, appended_hold, episode_samples, hold_seconds

    es = poses_streams(duration=8.0, position_fn=lambda t: np.stack([t, 0 * t, 0 * t], axis=1), yaw_fn=lambda t: 0 * t)
    st = Streams(origin_ns=0, streams=es, color_ns=np.zeros(0, np.int64), depth_ns=np.zeros(0, np.int64), damaged="")
    short, long_ = LabelConfig(), LabelConfig(horizon=20)
    assert hold_seconds(BuildConfig(), short) == pytest.approx(3.0)
    assert hold_seconds(BuildConfig(), long_) == pytest.approx(6.0)  # the default follows the horizon
    assert hold_seconds(BuildConfig(hold_after_termination=1.5), long_) == 1.5
    end = {"ended_by": "collision", "continue_after_s": "3"}
    assert appended_hold(end, 3.0) == 0.0 and appended_hold(end, 6.0) == pytest.approx(3.0)
    assert appended_hold({"ended_by": "time_limit", "continue_after_s": "3"}, 6.0) == 0.0
    assert appended_hold(end, 6.0, damaged="cut at byte 9") == 0.0
    assert appended_hold({"ended_by": "stuck", "continue_after_s": "nan"}, 6.0) == 6.0  # unreadable: a legacy log
    # 3 s horizon: a 3 s continuation covers it, nothing is appended
    plain, _ = episode_samples(st, short, BuildConfig(hold_after_termination=0.0), ended_by="collision")
    cont, _ = episode_samples(st, short, BuildConfig(), ended_by="collision", continued=3.0)
    assert len(cont) == len(plain)
    # 6 s horizon: the 3 s the log lacks are held, so windows start up to 3 s later (30 more 10 Hz frames)
    plain20, _ = episode_samples(st, long_, BuildConfig(hold_after_termination=0.0), ended_by="collision")
    cont20, _ = episode_samples(st, long_, BuildConfig(), ended_by="collision", continued=3.0)
    assert len(cont20) >= len(plain20) + 25
