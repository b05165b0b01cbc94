"""`cropnav bench replay`: how long opening a long log and seeking in it take.

    cropnav bench replay [--log FILE] [--minutes 10] [--seeks 50] [--keep PATH]

Without ``--log`` it first writes a synthetic log of ``--minutes`` (the
agent's topics at their rates: colour JPEG and 16-bit depth at 10 Hz, IMU at
100 Hz, odometry at 30 Hz, commands at 10 Hz, plans with K = 64 and status at
2 Hz, through :class:`robot_agent.wire.Recorder`, so chunks and indexes are
the real ones). It then times :class:`dashboard.logs.LogSession` opening the
file (index from the summary) and ``Replay.frame`` at random times (the whole
work of ``GET /api/replay/frame``: decompress, decode, project the plan and
the future path, build the message), and the background series build.

:func:`make_log` is also what the replay tests record their small logs with.
"""

from __future__ import annotations

import math
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from cropnav.planner.geometry import CameraModel
from cropnav.robot_agent.driver import CameraFrame, Command, ImuSample, VioPose
from cropnav.robot_agent.wire import (
    TOPICS,
    EpisodeMetadata,
    Recorder,
    agent_status_message,
    camera_info_message,
    drive_message,
    imu_message,
    odom_message,
    plan_message,
    serialize,
    tf_static_message,
)

from .headless import CHROMIUM, CHROMIUM_ARGS

__all__ = ["make_log", "frame_rgb", "log_camera", "plan_bias", "main", "SPEED"]

SPEED = 1.0  # m/s straight along odom x in the synthetic logs


def log_camera() -> CameraModel:
    T = np.eye(4)
    T[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=float)
    T[:3, 3] = [0.2, 0.0, 0.45]
    return CameraModel(width=336, height=188, fx=180.0, fy=180.0, cx=168.0, cy=94.0, T_base_camera=T)


def frame_rgb(i: int) -> np.ndarray:
    """Frame i of the synthetic logs: ground and sky, and a white block whose
    column tells the frame (x = 8 + 4 * (i % 80)) so a test can see which one is shown."""
    rgb = np.zeros((188, 336, 3), np.uint8)
    rgb[:94] = (90, 140, 210)  # sky
    rgb[94:] = (110, 90, 60)  # ground
    x = 8 + 4 * (i % 80)
    rgb[20:60, x : x + 4] = 255
    return rgb


def _depth(camera: CameraModel) -> np.ndarray:
    """A flat ground's depth (0 above the horizon)."""
    v, u = np.mgrid[0 : camera.height, 0 : camera.width].astype(np.float64)
    h = camera.T_base_camera[2, 3]
    ray_y = (v - camera.cy) / camera.fy
    with np.errstate(divide="ignore"):
        d = np.where(ray_y > 1e-3, h / ray_y, 0.0)
    return np.clip(d, 0, 20).astype(np.float32)


def _status(t: float, x: float, bump: float, *, robot: str = "raicart", goal=(30.0, 0.0, 0.0)):
    return agent_status_message(
        t=t,
        robot=robot,
        mode="navigate",
        speed=SPEED,
        position=(x, 0.0, 0.0),
        command=Command(speed=SPEED, steering=0.0),
        recording=True,
        goal=goal,
        bumpiness=float(bump),
        plan_latency=0.05,
        world_seed=7,
        episodes=1,
    )


def _plan(t: float, K: int = 8, H: int = 10, dt: float = 0.3, bias: float = 0.0):
    """K arcs ahead (base_link at t), curvatures from -0.4 to 0.4 1/m; the one
    nearest the curvature ``bias`` costs least and is chosen."""
    curv = np.linspace(-0.4, 0.4, K)
    s = SPEED * dt * np.arange(1, H + 1)
    pos = np.zeros((K, H, 3))
    for k, c in enumerate(curv):
        if abs(c) < 1e-9:
            pos[k, :, 0] = s
        else:
            pos[k, :, 0] = np.sin(c * s) / c
            pos[k, :, 1] = (1 - np.cos(c * s)) / c
    costs = np.stack([np.abs(curv - bias) * 10 + 1, np.abs(curv)], axis=1)
    chosen = int(np.argmin(costs.sum(axis=1)))
    cmds = np.zeros((K, H, 2))
    cmds[:, :, 0] = SPEED
    cmds[:, :, 1] = curv[:, None]
    return plan_message(
        t=t,
        model="synthetic",
        dt=dt,
        positions=pos,
        orientations=np.zeros((K, H, 3)),
        bumpiness=np.full((K, H), 0.5),
        commands=cmds,
        cost_names=["goal", "bumpy"],
        costs=costs,
        chosen=chosen,
        goal=(10.0, 0.0, 0.0),
        latency=0.05,
    )


def plan_bias(t_rel: float) -> float:
    """The curvature shift of the synthetic plan logged at ``t_rel`` s."""
    return 0.3 * math.sin(1.3 * t_rel)


def make_log(
    path: str | os.PathLike,
    *,
    seconds: float = 6.0,
    t0: float = 1000.0,
    plans: bool = True,
    robot: str = "raicart",
    plan_k: int = 8,
    fast: bool = False,
    close: bool = True,
    chunk_size: int = 1 << 20,
) -> Recorder:
    """Record a synthetic episode: the robot drives straight along odom x at
    SPEED, bumps (z acceleration +-3 m/s^2) between 2 and 3 s after the start.

    ``fast``: encode a few JPEGs and depth images once and reuse them (bench);
    frames then repeat every 80. ``close=False`` leaves the recorder open
    (a test kills it to make a truncated file)."""
    camera = log_camera()
    depth = _depth(camera)
    rec = Recorder(
        path,
        metadata=EpisodeMetadata(mode="navigate", robot=robot, world_seed=7, label="synthetic"),
        chunk_size=chunk_size,
    )
    jpeg_cache: dict[int, tuple[bytes, bytes]] = {}
    from cropnav.robot_agent.wire import color_message, depth_message

    rng = np.random.default_rng(0)
    for step in range(int(round(seconds * 100))):
        t = t0 + step * 0.01
        x = SPEED * (t - t0)
        # IMU at 100 Hz
        zacc = 9.81 + (3.0 * math.sin(step * 1.7) if 2.0 <= t - t0 < 3.0 else 0.05 * rng.standard_normal())
        rec.write(
            TOPICS.IMU,
            imu_message(
                ImuSample(stamp=t, linear_acceleration=np.array([0.0, 0.0, zacc]), angular_velocity=np.zeros(3))
            ),
            log_time=t,
        )
        if step % 10 == 0:
            i = step // 10
            if fast:
                # 80 distinct frames, encoded once, with sensor-like noise so that they
                # compress like real ones (about 0.8 MB/s of log, as the simulator's)
                key = i % 80
                if key not in jpeg_cache:
                    noisy = np.clip(
                        frame_rgb(i).astype(np.int16) + rng.integers(-12, 13, (188, 336, 3)), 0, 255
                    ).astype(np.uint8)
                    d = np.where(depth > 0, depth + rng.normal(0, 0.03, depth.shape), 0).astype(np.float32)
                    f = CameraFrame(stamp=t, rgb=noisy, depth=d)
                    jpeg_cache[key] = (
                        serialize(color_message(f, frame_id=camera.frame_id), TOPICS.COLOR.typename),
                        serialize(depth_message(f, frame_id=camera.frame_id), TOPICS.DEPTH.typename),
                    )
                # stamps are the cached message's; the log time is what the replay seeks by
                rec.write_raw(TOPICS.COLOR, jpeg_cache[key][0], log_time=t)
                rec.write_raw(TOPICS.DEPTH, jpeg_cache[key][1], log_time=t)
            else:
                rec.write(
                    TOPICS.COLOR,
                    color_message(CameraFrame(stamp=t, rgb=frame_rgb(i), depth=depth), frame_id=camera.frame_id),
                    log_time=t,
                )
                rec.write(
                    TOPICS.DEPTH,
                    depth_message(CameraFrame(stamp=t, rgb=frame_rgb(i), depth=depth), frame_id=camera.frame_id),
                    log_time=t,
                )
            rec.write(TOPICS.CAMERA_INFO, camera_info_message(camera, t), log_time=t)
            rec.write(TOPICS.TF_STATIC, tf_static_message(camera, t), log_time=t)
            rec.write(TOPICS.CMD_APPLIED, drive_message(Command(speed=SPEED, steering=0.0), t), log_time=t)
        if step % 10 in (0, 3, 6):  # odometry at 30 Hz
            rec.write(
                TOPICS.ODOM,
                odom_message(
                    VioPose(
                        stamp=t,
                        position=np.array([x, 0.0, 0.0]),
                        orientation=np.array([0.0, 0.0, 0.0, 1.0]),
                        linear_velocity=np.array([SPEED, 0.0, 0.0]),
                        angular_velocity=np.zeros(3),
                    )
                ),
                log_time=t,
            )
        if plans and step % 50 == 25:
            # plans that change: the chosen arc swings left and right over time
            rec.write(TOPICS.PLAN, _plan(t, K=plan_k, bias=plan_bias(t - t0)), log_time=t)
        if step % 50 == 0:
            rec.write(TOPICS.STATUS, _status(t, x, 0.2 + 0.1 * (step // 50), robot=robot), log_time=t)
    if close:
        rec.close(ended_by="arrived")
    return rec


def main(argv: list[str] | None = None) -> int:
    from cropnav.planner.cli_args import ArgumentParser, positive_float, positive_int, usage_error

    p = ArgumentParser(prog="cropnav bench replay", description=__doc__.split("\n\n")[0])
    p.add_argument("--log", help="an existing log to time (default: write a synthetic one)")
    p.add_argument("--minutes", type=positive_float, default=10.0, help="length of the synthetic log (default 10)")
    p.add_argument("--seeks", type=positive_int, default=50, help="random seeks to time (default 50)")
    p.add_argument("--keep", help="write the synthetic log here and keep it")
    p.add_argument(
        "--browser", action="store_true", help="also time open and seeks in headless Chromium (the page's view)"
    )
    args = p.parse_args(argv)
    if args.log and not Path(args.log).is_file():
        return usage_error("cropnav bench replay", f"--log {args.log}: no such file")
    from .logs import LogSession
    from .replay_view import Replay

    tmp = None
    if args.log:
        path = Path(args.log)
    else:
        if args.keep:
            path = Path(args.keep)
        else:
            tmp = tempfile.TemporaryDirectory()
            path = Path(tmp.name) / "bench.mcap"
        t0 = time.perf_counter()
        make_log(path, seconds=args.minutes * 60, fast=True, plan_k=64)
        print(
            f"wrote {path}: {args.minutes:g} min, {path.stat().st_size / 1e6:.0f} MB in {time.perf_counter() - t0:.1f} s"
        )
    try:
        size = path.stat().st_size
        t0 = time.perf_counter()
        session = LogSession(path, background=False)
        t_open = time.perf_counter() - t0
        counts = {r: session.count(r) for r in session.roles}
        print(
            f"open: {t_open * 1000:.0f} ms  ({size / 1e6:.0f} MB, {session.duration:.0f} s, {sum(len(ti.times) for ti in session.topics.values())} messages; {counts})"
        )
        replay = Replay(session, path.name)
        rng = np.random.default_rng(1)
        times = []
        for t in rng.uniform(session.start_time, session.end_time, args.seeks):
            t1 = time.perf_counter()
            data = replay.frame(float(t), seq=1, have_plan=-2)
            times.append(time.perf_counter() - t1)
        ms = np.array(times) * 1000
        print(
            f"seek (frame message at a random t, cold chunks): p50 {np.percentile(ms, 50):.0f} ms, p90 {np.percentile(ms, 90):.0f} ms, "
            f"max {ms.max():.0f} ms over {len(ms)} seeks; last message {len(data) / 1e3:.0f} kB"
        )
        from .live import decode_frame_header

        t1 = time.perf_counter()
        have = -2
        t_play = session.start_time + min(100.0, session.duration / 2)
        for k in range(20):
            data = replay.frame(float(t_play + k * 0.1), seq=1, have_plan=have)
            have = decode_frame_header(data)[0]["replay"]["plan_index"]
        print(f"play (20 consecutive frames): {(time.perf_counter() - t1) / 20 * 1000:.0f} ms per frame")
        t1 = time.perf_counter()
        session.wait_series()
        print(f"whole-log series (background after open): {time.perf_counter() - t1:.1f} s")
        # the same log as a killed recorder leaves it: no summary, the last chunk cut
        spans = session.reader.chunk_spans if session.reader.indexed else []
        if spans:
            cut = path.with_name(path.stem + "_truncated.mcap")
            with open(path, "rb") as src, open(cut, "wb") as dst:
                left = sum(spans[-1]) - 5000
                while left > 0:
                    block = src.read(min(left, 1 << 24))
                    dst.write(block)
                    left -= len(block)
            t1 = time.perf_counter()
            tr = LogSession(cut, background=False)
            t_tr = time.perf_counter() - t1
            print(
                f"open truncated copy (no summary, last chunk cut): {t_tr * 1000:.0f} ms, {tr.count('color')} of {session.count('color')} frames ({tr.damage})"
            )
            cut.unlink()
        if args.browser:
            _browser_bench(path, args.seeks)
    finally:
        if tmp is not None:
            tmp.cleanup()
    return 0


def _browser_bench(path: Path, seeks: int) -> None:
    """Open and seek from the page: POST open -> first frame painted; seek -> frame painted."""
    import socket
    import threading

    import uvicorn
    from playwright.sync_api import sync_playwright

    from .replay import create_replay_app

    app = create_replay_app(path)
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    while not server.started:
        time.sleep(0.05)
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            page.goto(f"http://127.0.0.1:{port}/")
            page.wait_for_function("window.__replay && window.__replay.ready", timeout=30000)
            ms = page.evaluate(
                f"async () => {{ const t = performance.now(); await __replay.open({path.name!r}); return performance.now() - t; }}"
            )
            print(f"browser open (POST open + first frame painted): {ms:.0f} ms")
            out = page.evaluate(
                """async (n) => { const s = __replay.log, out = [];
                   for (let i = 0; i < n; i++) { const t = s.start + Math.random() * (s.end - s.start);
                     const t0 = performance.now(); await __replay.seek(t); out.push(performance.now() - t0); }
                   return out; }""",
                seeks,
            )
            a = np.array(out)
            print(
                f"browser seek (request -> painted): p50 {np.percentile(a, 50):.0f} ms, p90 {np.percentile(a, 90):.0f} ms, max {a.max():.0f} ms"
            )
            fps = page.evaluate(
                """async () => { __replay.setSpeed('max'); const f0 = __replay.frames, t0 = performance.now();
                   __replay.play(); await new Promise(r => setTimeout(r, 5000)); __replay.pause();
                   return (__replay.frames - f0) / ((performance.now() - t0) / 1000); }"""
            )
            print(f"browser 'as fast as possible' playback: {fps:.1f} frames/s")
            browser.close()
    finally:
        server.should_exit = True
        thread.join(10)


if __name__ == "__main__":
    from cropnav.planner.cli_args import run_main

    raise SystemExit(run_main(main, prog="cropnav bench replay"))
