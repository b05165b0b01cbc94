"""The means of Learning v2 (docs/LEARNING.md): real terminations, appearance
randomisation, photometric augmentation, patch normalisation, finer feature maps.
Each is off by default; these tests check what each does when on."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from planner_synthetic import make_camera, write_synthetic_dataset
from wire_helpers import copy_log

from cropnav.planner.data import PhotometricAugment, ShardDataset
from cropnav.planner.models import build_model, load_model, save_model
from cropnav.planner.models.common import make_backbone
from cropnav.robot_agent.driver import Command, Termination
from cropnav.robot_agent.random_commands import RandomCommandConfig
from cropnav.robot_agent.sim import Appearance, AppearanceRanges, CourseParams, SimDriver, TerminationParams
from cropnav.robot_agent.sim.scenarios import place_on_course

torch.set_num_threads(1)  # as the other model tests: two threads on two loaded cores spin for seconds

SMALL = CourseParams(length=25.0)


# --- 1. real terminations ------------------------------------------------------------


def _at_a_tree(drv):
    """Place the car 3 m before a tree near the path, facing it (tests/test_sim_driver.py's scenario)."""
    c = drv.course
    tree = min(
        (t for t in c.trees if 5.0 < float(c.frenet(t.x, t.y)[0]) < 22.0),
        key=lambda t: abs(float(c.frenet(t.x, t.y)[1])),
    )
    s, _ = c.frenet(tree.x, tree.y)
    p0 = c.point_along(float(s) - 3.0)
    yaw = math.atan2(tree.y - p0[1], tree.x - p0[0])
    drv.place(p0[0] - 0.25 * math.cos(yaw), p0[1] - 0.25 * math.sin(yaw), yaw)
    return tree


def _drive(drv, command, seconds):
    """Send ``command`` every 0.1 s until the driver reports a termination; the readings and time."""
    readings, t = [], 0.0
    while t < seconds and drv.termination() is None:
        drv.send(command)
        readings.extend(drv.advance(0.1))
        t += 0.1
    return readings, t


@pytest.fixture(scope="module")
def drivers():
    now = SimDriver(world_seed=1, render=False, course_params=SMALL)
    later = SimDriver(
        world_seed=1, render=False, course_params=SMALL, termination_params=TerminationParams(continue_after=2.0)
    )
    yield now, later
    now.close()
    later.close()


def test_a_collision_is_simulated_past_and_reported_later(drivers):
    now, later = drivers
    out = {}
    for drv in drivers:
        drv.reset()
        _at_a_tree(drv)
        readings, _ = _drive(drv, Command(speed=2.0, steering=0.0), 8.0)
        out[drv] = (readings, drv.termination(), drv.termination_seen(), drv.ground_truth_trace(), drv.time)
    r0, term0, seen0, tr0, t0 = out[now]
    r1, term1, seen1, tr1, t1 = out[later]
    # the default: reported on the tick it happened
    assert term0 == Termination.COLLISION and seen0 is not None and seen0[0] == term0
    assert seen0[1] <= t0 + 1e-9 and t0 - seen0[1] < 0.1 + 1e-9
    # the same collision at the same stamp: nothing before it depends on the option
    assert seen1 == seen0
    n = len(tr0["t"])
    for key in ("x", "y", "z", "acc_z"):
        np.testing.assert_array_equal(tr1[key][:n], tr0[key][:n])
    # continue_after = 2: reported 2 s later, the car simulated meanwhile
    assert term1 == Termination.COLLISION
    assert t1 - seen1[1] >= 2.0 - 1e-9 and t1 - seen1[1] < 2.1 + 1e-9
    after = tr1["t"] > seen1[1]
    assert after.sum() >= 199  # 100 Hz ground truth through the extra seconds
    # throttle on, car not (much) moving: pushing against the trunk, not a held pose
    xy = np.stack([tr1["x"][after], tr1["y"][after]], axis=1)
    assert np.linalg.norm(xy[-1] - xy[0]) < 1.0
    assert np.ptp(tr1["acc_z"][after]) > 1e-3  # real physics shakes; a held pose reads one constant
    assert sum(r.stamp > seen1[1] for r in r1) >= 200  # the sensors keep reading after the collision


def test_a_stall_is_simulated_past_and_reported_later(drivers):
    _, drv = drivers
    drv.reset()
    place_on_course(drv, 10.0, 0.6, heading_offset=math.radians(60))
    _drive(drv, Command(speed=1.5, steering=0.0), 14.0)
    seen = drv.termination_seen()
    assert drv.termination() == Termination.STUCK and seen[0] == Termination.STUCK
    assert drv.time - seen[1] >= 2.0 - 1e-9
    tr = drv.ground_truth_trace()
    after = tr["t"] > seen[1]
    assert np.all(np.abs(tr["speed"][after]) < 0.3)  # commanded 1.5 m/s, hardly moving
    # the latch and the pending event clear on reset
    drv.reset()
    assert drv.termination() is None and drv.termination_seen() is None


def test_a_snapshot_keeps_a_pending_termination(drivers):
    _, drv = drivers
    drv.reset()
    _at_a_tree(drv)
    while drv.termination_seen() is None:
        drv.send(Command(speed=2.0, steering=0.0))
        drv.advance(0.1)
    assert drv.termination() is None  # seen, not reported yet
    st = drv.get_state()
    _drive(drv, Command(speed=2.0, steering=0.0), 5.0)
    end = (drv.termination(), drv.time)
    drv.set_state(st)
    assert drv.termination() is None and drv.termination_seen() is not None
    _drive(drv, Command(speed=2.0, steering=0.0), 5.0)
    assert (drv.termination(), drv.time) == end


# --- 1b. the data set builder knows which episodes ran past their termination ----------

# straight at 2 m/s into the tree ahead, whatever the seed: the collision of the tests above
STRAIGHT = RandomCommandConfig(min_speed=2.0, max_speed=2.0, max_steering=0.0, stop_probability=0.0, heading_gain=0.0)
LOG_FIELDS = ("actions", "dp", "dr", "bump", "positions", "stamp", "episode")
CONTINUED_FIELDS = ("continue_after_s", "termination_seen", "termination_seen_stamp", "termination_seen_at_s")


class TreeStartDriver(SimDriver):
    """The real simulator on the small course, every episode starting 3 m before a tree, facing it
    (``_at_a_tree``): what `cropnav collect --driver` builds, with the collision of the tests above."""

    def __init__(self, **kw):
        kw.setdefault("course_params", SMALL)
        super().__init__(**kw)

    def reset(self, *, seed=None):
        super().reset(seed=seed)
        _at_a_tree(self)


def _legacy_copy(src, dst):
    """A copy of an episode log whose end metadata lacks the termination fields:
    a log recorded before they existed."""
    return copy_log(src, dst, metadata=lambda md: {k: v for k, v in md.items() if k not in CONTINUED_FIELDS})


def _load(root):
    info = json.loads((root / "index.json").read_text())
    return {f: np.concatenate([np.load(root / s["dir"] / f"{f}.npy") for s in info["shards"]]) for f in LOG_FIELDS}


@pytest.fixture(scope="module")
def collision_logs(tmp_path_factory):
    """One collection episode into the tree without continue_after, one with 3 s of it (the
    driver bound by `cropnav collect --continue-after 3`'s own flag handling), and a copy of the
    first as an older recorder wrote it (no termination fields)."""
    from cropnav.robot_agent import collect as collect_mod

    root = tmp_path_factory.mktemp("collisions")
    kw = dict(episodes=1, seconds=12.0, world_seed=1, episodes_per_world=1, commands=STRAIGHT, progress=False)
    off = collect_mod.collect(root / "off", driver=TreeStartDriver, **kw)
    args = collect_mod.build_parser().parse_args(["--continue-after", "3", "--driver", f"{__name__}:TreeStartDriver"])
    on = collect_mod.collect(root / "on", driver=collect_mod._driver_factory(args), **kw)
    legacy = _legacy_copy(root / "off" / "episodes" / "ep_00000.mcap", root / "legacy.mcap")
    return SimpleNamespace(
        root=root,
        off=root / "off" / "episodes" / "ep_00000.mcap",
        on=root / "on" / "episodes" / "ep_00000.mcap",
        legacy=legacy,
        index_off=off.index,
        index_on=on.index,
    )


def test_the_episode_log_says_it_was_simulated_past_its_collision(collision_logs):
    from cropnav.robot_agent.wire import LogReader

    on, off = LogReader(collision_logs.on), LogReader(collision_logs.off)
    end_on, end_off = on.end_metadata, off.end_metadata
    assert end_on["ended_by"] == end_off["ended_by"] == "collision"
    assert end_on["continue_after_s"] == "3" and end_off["continue_after_s"] == "0"
    assert end_on["termination_seen"] == end_off["termination_seen"] == "collision"
    # the same collision, at the same time (nothing before it depends on the option), on the log's clock
    seen_on, seen_off = float(end_on["termination_seen_stamp"]), float(end_off["termination_seen_stamp"])
    epoch_on, epoch_off = float(end_on["stamp_epoch_s"]), float(end_off["stamp_epoch_s"])
    assert seen_on - epoch_on == pytest.approx(seen_off - epoch_off, abs=1e-6)
    assert float(end_on["termination_seen_at_s"]) == pytest.approx(float(end_off["termination_seen_at_s"]), abs=1e-6)
    # reported on its tick without the option, 3 s of simulation later with it
    assert 0.0 <= off.end_time - seen_off < 0.15
    assert 3.0 - 0.05 <= on.end_time - seen_on < 3.2
    assert float(end_on["sim_seconds"]) - float(end_off["sim_seconds"]) == pytest.approx(3.0, abs=0.11)
    # the collect index says it per episode too
    assert collision_logs.index_on["episodes"][0]["continue_after_s"] == 3.0
    assert collision_logs.index_off["episodes"][0]["continue_after_s"] == 0.0
    assert "continue_after_s" not in LogReader(collision_logs.legacy).end_metadata


def test_the_builder_holds_only_the_episodes_that_stopped_at_their_collision(collision_logs, capsys):
    from cropnav.robot_agent.dataset import BuildConfig, build, continued_past_termination, main

    logs = [collision_logs.legacy, collision_logs.off, collision_logs.on]  # ids 0, 1, 2
    small = ["--width", "56", "--height", "32", "--no-progress", "--test-episode", "none"]
    mixed = collision_logs.root / "mixed"
    assert main(["build", *map(str, logs), "-o", str(mixed), *small]) == 0  # --hold-after-termination 3, default
    printed = capsys.readouterr().out
    assert "1 episode(s) continued in the log (simulated), 2 held" in printed
    assert "continued past its collision in the log (3 s simulated)" in printed
    assert printed.count("held after its collision") == 2
    index = json.loads((mixed / "index.json").read_text())
    md = index["metadata"]
    assert [s["after_termination"] for s in md["sources"]] == ["held", "held", "continued"]
    assert md["summary"]["continued"] == 1 and md["summary"]["held"] == 2
    assert md["build"]["hold_after_termination"] == 3.0
    assert not continued_past_termination({"ended_by": "collision"})  # an older log: held as before
    assert continued_past_termination(md["sources"][2]["episode_end"])
    capsys.readouterr()
    assert main(["info", str(mixed)]) == 0
    assert (
        "after a collision or stall: 1 episode(s) continued in the log (simulated), 2 held" in capsys.readouterr().out
    )

    # the same logs with no hold at all: the continued episode's samples are the same, the others lose theirs
    plain = collision_logs.root / "plain"
    cfg = BuildConfig(width=56, height=32, test_episode="none", hold_after_termination=0.0)
    index0 = build(logs, plain, config=cfg, progress=False, echo=lambda *_: None)
    assert index0["metadata"]["summary"]["continued"] == 1 and index0["metadata"]["summary"]["held"] == 0
    a, b = _load(mixed), _load(plain)
    n_mixed = [index["episodes"].get(str(i), 0) for i in range(3)]
    n_plain = [index0["episodes"].get(str(i), 0) for i in range(3)]
    # the held pose gives the ~2 s into the tree a future: without it, no window at all
    assert n_mixed[0] == n_mixed[1] >= 10 and n_plain[0] == n_plain[1] == 0
    assert n_mixed[2] == n_plain[2] >= 10
    for f in LOG_FIELDS:
        np.testing.assert_array_equal(a[f][a["episode"] == 2], b[f][b["episode"] == 2])

    # the continued episode's last sample: throttle on, the car against the trunk, real physics
    last = np.flatnonzero(a["episode"] == 2)[-1]
    assert a["actions"][last][:, 0].min() > 1.0  # commanded 2 m/s all the window
    assert np.ptp(a["positions"][last][:, 0]) < 0.3  # hardly moving
    assert a["bump"][last][-3:].min() > 0  # the IMU shakes on after the collision
    # the legacy episodes' last samples end in the held pose: no motion, a constant IMU
    for ep in (0, 1):
        held = np.flatnonzero(a["episode"] == ep)[-1]
        assert a["actions"][held][:, 0].min() > 1.0  # the last command held
        np.testing.assert_array_equal(a["positions"][held][-1], a["positions"][held][-2])
        assert a["bump"][held][-1] == pytest.approx(0.0, abs=1e-12)
    assert a["bump"][last][-1] > 1e-6

    # a 6 s horizon: the continued log's 3 s are topped up with 3 s held, so its windows still
    # start up to its termination (without, it would lose the 3 s of windows that see the tree coming)
    capsys.readouterr()
    longer = collision_logs.root / "h20"
    assert main(["build", str(collision_logs.on), "-o", str(longer), "--horizon", "20", *small]) == 0
    printed = capsys.readouterr().out
    assert "continued past its collision in the log (3 s simulated), then held 3 s" in printed
    assert "1 episode(s) continued in the log (simulated) (1 of them then held to the horizon)" in printed
    md20 = json.loads((longer / "index.json").read_text())["metadata"]
    assert md20["build"]["hold_after_termination"] == pytest.approx(6.0) and md20["sources"][0]["held_s"] == 3.0
    # as many windows as at 3 s (one may fall at the held end's rounding); without the top-up the
    # windows of the last 3 s before the tree would be lost
    assert n_mixed[2] - 1 <= md20["summary"]["samples"] <= n_mixed[2]


# --- 2. appearance randomisation -----------------------------------------------------


def test_randomised_appearances_never_come_near_two_months_later():
    ranges = AppearanceRanges()
    held = Appearance.two_months_later()
    assert ranges.held_out == held and not ranges.excludes(held)
    looks = [Appearance.for_world(seed) for seed in range(3000)]
    looks += [Appearance.randomised(np.random.default_rng(seed)) for seed in range(1000)]
    for ap in looks:
        assert ranges.excludes(ap)
        assert abs(ap.grass_amount - held.grass_amount) >= 0.15
        az = abs(ap.sun_azimuth_deg - held.sun_azimuth_deg) % 360.0
        assert min(az, 360.0 - az) >= 40.0
        assert abs(ap.sun_elevation_deg - held.sun_elevation_deg) >= 6.0
        assert abs(ap.brightness - held.brightness) >= 0.08
        assert ap.texture_seed not in (0, held.texture_seed)
        assert 0.0 <= ap.grass_amount <= 1.0 and 0.0 <= ap.sun_azimuth_deg < 360.0
        assert 15.0 <= ap.sun_elevation_deg <= 70.0 and 0.6 <= ap.brightness <= 1.25
    # the ranges reach past the held-out look on both sides (interpolation, not extrapolation)
    for name in ("grass_amount", "sun_elevation_deg", "brightness"):
        v = np.array([getattr(ap, name) for ap in looks])
        c = getattr(held, name)
        assert (v < c).mean() > 0.05 and (v > c).mean() > 0.05, name
    assert len({ap.texture_seed for ap in looks}) > 3900


def test_randomised_appearance_is_deterministic_per_seed():
    assert Appearance.for_world(7) == Appearance.for_world(7)
    assert Appearance.for_world(7) != Appearance.for_world(8)
    assert Appearance.randomised(3) == Appearance.randomised(np.random.default_rng(3))
    narrow = AppearanceRanges(brightness=(0.9, 1.1), brightness_gap=0.0)
    assert 0.9 <= Appearance.for_world(7, ranges=narrow).brightness <= 1.1
    with pytest.raises(ValueError):
        AppearanceRanges(brightness=(0.75, 0.8))  # all inside the gap around 0.78
    with pytest.raises(ValueError):
        AppearanceRanges(sun_azimuth_deg_gap=180.0)


def test_the_driver_gives_each_world_its_randomised_look():
    ranges = AppearanceRanges()
    drv = SimDriver(world_seed=5, render=False, course_params=SMALL, appearance_ranges=ranges)
    try:
        assert drv.appearance == Appearance.for_world(5, ranges=ranges)
        drv.reset(seed=6)
        assert drv.appearance == Appearance.for_world(6, ranges=ranges)
    finally:
        drv.close()
    with pytest.raises(ValueError):
        SimDriver(world_seed=5, render=False, appearance=Appearance(), appearance_ranges=ranges)


# --- 3. photometric augmentation ------------------------------------------------------


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("data") / "ds", episodes=2, duration=8.0)


def test_augmentation_changes_the_colour_not_the_depth_and_is_seeded(dataset_dir):
    plain = ShardDataset(dataset_dir)
    aug = plain.with_augment(PhotometricAugment(seed=3))
    rng_before = torch.get_rng_state()
    a = [aug[i]["image"] for i in range(12)]
    assert torch.equal(torch.get_rng_state(), rng_before)  # the caller's generator is not consumed
    p = [plain[i]["image"] for i in range(12)]
    for x, y in zip(a, p):
        torch.testing.assert_close(x[3], y[3], rtol=0, atol=0)  # depth untouched
        assert (x[:3] - y[:3]).abs().mean() > 1e-3  # the colour jittered, every sample
    # the same seed, epoch and sample: the same image, in any order, any copy (DataLoader workers)
    again = ShardDataset(dataset_dir).with_augment(PhotometricAugment(seed=3))
    import pickle

    copy = pickle.loads(pickle.dumps(aug))
    for i in (11, 0, 5):
        torch.testing.assert_close(again[i]["image"], a[i], rtol=0, atol=0)
        torch.testing.assert_close(copy[i]["image"], a[i], rtol=0, atol=0)
    torch.testing.assert_close(aug.subset([5])[0]["image"], a[5], rtol=0, atol=0)
    # another epoch or seed draws anew
    other_seed = plain.with_augment(PhotometricAugment(seed=4))
    assert not torch.equal(other_seed[0]["image"], a[0])
    aug.set_epoch(1)
    assert not torch.equal(aug[0]["image"], a[0])
    # the labels are the sample's own
    torch.testing.assert_close(aug[0]["dp"], plain[0]["dp"], rtol=0, atol=0)


def test_each_augmentation_step_does_what_it_says():
    rgb = np.full((36, 64, 3), 128, np.uint8)
    rgb[:, 32:] = (40, 160, 90)
    off = dict(brightness=0.0, contrast=0.0, saturation=0.0, hue=0.0, shadow_p=0.0, blur_p=0.0)
    np.testing.assert_array_equal(PhotometricAugment(**off)(rgb, epoch=0, index=0), rgb)
    bright = [PhotometricAugment(**{**off, "brightness": 0.4})(rgb, epoch=0, index=i) for i in range(20)]
    ratios = [float(b.astype(float).mean() / rgb.mean()) for b in bright]
    assert min(ratios) < 0.9 and max(ratios) > 1.1 and all(0.55 < r < 1.45 for r in ratios)
    shade = PhotometricAugment(**{**off, "shadow_p": 1.0})(rgb, epoch=0, index=0)
    darker = (shade.astype(int) < rgb.astype(int) - 20).all(axis=2)
    assert 0.02 < darker.mean() < 0.9 and (shade <= rgb).all()  # bands darken, never brighten
    blur = PhotometricAugment(**{**off, "blur_p": 1.0, "blur_sigma": (1.0, 1.0)})(rgb, epoch=0, index=0)
    assert (blur[:, 31] != rgb[:, 31]).any() and (blur[:, :25] == rgb[:, :25]).all()  # the edge only


def test_training_with_augmentation_records_it_and_only_jitters_the_training_set(dataset_dir, tmp_path, monkeypatch):
    import json

    from cropnav.planner.train import TrainConfig, main, train

    data = ShardDataset(dataset_dir)
    model = _tiny("badgr_modified")
    cfg = TrainConfig(epochs=1, batch_size=8, max_steps_per_epoch=2, progress=False, augment={"blur_p": 0.0})
    seen = []
    original = ShardDataset.__getitem__

    def spy(self, i):
        seen.append(self.augment)
        return original(self, i)

    monkeypatch.setattr(ShardDataset, "__getitem__", spy)
    train(
        model=model,
        train_set=data.subset(range(40)),
        val_set=data.subset(range(40, 50)),
        out_dir=tmp_path / "r",
        config=cfg,
    )
    monkeypatch.undo()
    assert PhotometricAugment(blur_p=0.0, seed=0) in seen and None in seen  # training jittered, validation not
    assert json.loads((tmp_path / "r" / "train_config.json").read_text())["augment"] == {"blur_p": 0.0}
    with pytest.raises(TypeError):
        train(model=model, train_set=list(data.subset(range(8))), val_set=[], out_dir=tmp_path / "s", config=cfg)
    base = [
        "--model",
        "badgr_original",
        "--data",
        str(dataset_dir),
        "--epochs",
        "1",
        "--batch-size",
        "8",
        "--max-steps",
        "1",
        "--no-progress",
        "--device",
        "cpu",
        "--set",
        "hidden=16",
        "image_embed=16",
    ]
    assert main([*base, "--out", str(tmp_path / "cli"), "--augment", "brightness=0.2", "--eval-max-samples", "8"]) == 0
    recorded = json.loads((tmp_path / "cli" / "train_config.json").read_text())
    assert recorded["augment"] == {"brightness": 0.2}
    assert main([*base, "--out", str(tmp_path / "bad"), "--augment", "sparkle=1"]) == 2


# --- 4. image-domain cropping's own normalisation -------------------------------------

TINY = {"image_width": 64, "image_height": 36, "hidden": 32, "image_embed": 32, "state_embed": 16, "action_embed": 8}


def _tiny(name, **kw):
    extra = {"crop_image": {"patch_size": 16, "crop_embed": 16}, "crop_lstm": {"crop_channels": 8, "crop_embed": 16}}
    torch.manual_seed(0)
    return build_model(name, camera=make_camera(), **{**TINY, **extra.get(name, {}), **kw})


def _inputs(b=4, h=10, w=64, hh=36):
    g = torch.Generator().manual_seed(1)
    return (
        torch.randn(b, 4, hh, w, generator=g),
        torch.randn(b, 8, generator=g) * 0.3,
        torch.randn(b, h, 2, generator=g) * 0.5 + torch.tensor([1.0, 0.0]),
    )


def _bn_stats(backbone):
    return [
        torch.cat([m.running_mean, m.running_var]).clone()
        for m in backbone.modules()
        if isinstance(m, torch.nn.BatchNorm2d)
    ]


def test_patch_norm_keeps_the_patches_out_of_the_image_statistics():
    image, state, actions = _inputs()
    stats = {}
    for flag in (False, True):
        m = _tiny("crop_image", patch_norm=flag).train()
        m(image, state, actions)
        stats[flag] = _bn_stats(m.encoder.backbone)
    # what the images alone make of the encoder's statistics (the BADGR models' encoder)
    ref = _tiny("crop_image").train()
    ref.encoder(image, ref.norm_state(state))
    alone = _bn_stats(ref.encoder.backbone)
    for a, b in zip(stats[True], alone):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    # the artefact it removes: without it the H patch passes move the image's statistics
    assert max(float((a - b).abs().max()) for a, b in zip(stats[False], alone)) > 1e-2


def test_patch_norm_shares_the_filters_and_survives_save_load_and_training(tmp_path):
    plain, m = _tiny("crop_image"), _tiny("crop_image", patch_norm=True)
    assert plain.patch_backbone is None
    assert not any(k.startswith("patch_backbone.") for k in plain.state_dict())
    bn = sum(
        p.numel()
        for mod in m.patch_backbone.modules()
        if isinstance(mod, torch.nn.BatchNorm2d)
        for p in mod.parameters()
    )
    assert sum(p.numel() for p in m.parameters()) == sum(p.numel() for p in plain.parameters()) + bn
    conv_a, conv_b = m.encoder.backbone[0][0], m.patch_backbone[0][0]
    assert conv_a.weight is conv_b.weight and m.encoder.backbone[0][1] is not m.patch_backbone[0][1]
    opt = torch.optim.SGD(m.parameters(), lr=0.1)
    image, state, actions = _inputs()
    p = m(image, state, actions)
    (p.dp.square().mean() + p.bump.square().mean()).backward()
    opt.step()
    assert conv_a.weight is conv_b.weight  # still one tensor after a step
    save_model(tmp_path / "m.pt", m)
    back = load_model(tmp_path / "m.pt")
    assert back.config.patch_norm and back.encoder.backbone[0][0].weight is back.patch_backbone[0][0].weight
    m.eval()
    with torch.no_grad():
        a, b = m(image, state, actions), back(image, state, actions)
    torch.testing.assert_close(a.positions, b.positions, rtol=0, atol=0)
    torch.testing.assert_close(a.bump, b.bump, rtol=0, atol=0)


# --- 5. a finer feature map ------------------------------------------------------------


def test_output_stride_8_doubles_the_feature_map_and_keeps_the_weights():
    # the generic builder at 16 / 32 is torchvision's dilated / plain backbone, module for module
    assert repr(make_backbone(output_stride=16)) == repr(make_backbone(dilated=True))
    assert repr(make_backbone(output_stride=32)) == repr(make_backbone(dilated=False))
    x = torch.zeros(1, 4, 64, 112)
    shapes = {s: tuple(make_backbone(output_stride=s)(x).shape[2:]) for s in (8, 16, 32)}
    assert shapes == {8: (8, 14), 16: (4, 7), 32: (2, 4)}
    fine, coarse = make_backbone(output_stride=8), make_backbone(dilated=True)
    assert [p.shape for p in fine.parameters()] == [p.shape for p in coarse.parameters()]
    with pytest.raises(ValueError):
        make_backbone(output_stride=4)


@pytest.mark.parametrize("overrides", [{"output_stride": 8}, {"image_width": 96, "image_height": 54}])
def test_finer_crop_lstm_plans_like_its_reference(overrides, tmp_path):
    m = _tiny("crop_lstm", **overrides).eval()
    for head in (m.head_dp, m.head_dr, m.head_bump):
        torch.nn.init.normal_(head[-1].weight, std=0.5)
    w, h = m.config.image_width, m.config.image_height
    image, state, _ = _inputs(b=1, w=w, hh=h)
    actions = _inputs(b=64)[2]
    with torch.no_grad():
        enc = m.encode(image, state)
        stride = 8 if overrides.get("output_stride") == 8 else 16
        assert enc["fmap"].shape[2:] == (math.ceil(h / stride), math.ceil(w / stride))
        ref, fast = m.rollout(enc, actions), m.plan_rollout(enc, actions)
    torch.testing.assert_close(fast.positions, ref.positions, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(fast.bump, ref.bump, atol=1e-4, rtol=1e-4)
    save_model(tmp_path / "m.pt", m)
    back = load_model(tmp_path / "m.pt")
    assert back.config.output_stride == m.config.output_stride
    with torch.no_grad():
        torch.testing.assert_close(back.rollout(back.encode(image, state), actions).positions, ref.positions)
