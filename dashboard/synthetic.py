"""A synthetic agent that speaks the whole wire interface, without a simulator.

It publishes what the real agent publishes (camera colour, depth, camera info,
tf_static, odometry, IMU, applied command, plan, status) from a cheap
procedural "render" of a flat course seen through a pinhole camera, serves
every request (set_mode, estop, release, goal, reset, recording) with the
agent's rules, and follows teleop commands with a kinematic bicycle. Every
request and teleop command it gets is recorded, so that tests can assert what
the dashboard sent.

It exists for three reasons: the dashboard's tests (``tests/fake_agent.py``),
``cropnav bench dashboard`` (frames stamped with the wall clock at
publication, so paint latency is a subtraction), and ``cropnav demo --agent
synthetic`` where MuJoCo is not wanted.

Every stamp is the wall clock (``time.time()``).
"""

from __future__ import annotations

import dataclasses
import math
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from planner.geometry import CameraModel, mount_transform
from robot_agent.driver import CameraFrame, Command, ImuSample, VioPose
from robot_agent.wire import (
    DEFAULT_ENDPOINT,
    SERVICES,
    TOPICS,
    Bus,
    EpisodeMetadata,
    Recorder,
    Reply,
    agent_status_message,
    drive_message,
    plan_message,
    reading_messages,
)

__all__ = ["SyntheticAgent", "synthetic_camera", "MODES", "ground_depth"]

MODES = ("idle", "teleop", "collect", "navigate")
WHEELBASE = 0.5  # m, about the 1/5-scale car's
MAX_SPEED = 2.0
MAX_STEERING = 0.45
GOAL_LIMIT = 50.0  # m: a goal farther than this is refused


def synthetic_camera(width: int = 336, height: int = 188) -> CameraModel:
    """A Zed2-like camera at 336 x 188, 0.45 m up, tilted 0.2 rad down."""
    f = 0.55 * width
    return CameraModel(
        width=width,
        height=height,
        fx=f,
        fy=f,
        cx=(width - 1) / 2,
        cy=(height - 1) / 2,
        T_base_camera=mount_transform(xyz=(0.2, 0.0, 0.45), rpy=(0.0, 0.2, 0.0)),
    )


def ground_depth(camera: CameraModel, ground_z: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Optical-axis depth (H, W) of the plane z = ground_z in base_link (0 where
    the ray misses it, i.e. sky or beyond 30 m), and the (H, W, 3) base_link
    point each pixel sees."""
    v, u = np.mgrid[0 : camera.height, 0 : camera.width].astype(np.float64)
    rays_cam = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], axis=-1)
    R = camera.T_base_camera[:3, :3]
    o = camera.T_base_camera[:3, 3]
    rays = rays_cam @ R.T  # base_link direction per unit optical depth
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (ground_z - o[2]) / rays[..., 2]  # optical depth where the ray meets the plane
    hit = np.isfinite(s) & (s > 0.05) & (s < 30.0)
    depth = np.where(hit, s, 0.0).astype(np.float32)
    points = o + rays * np.where(hit, s, 0.0)[..., None]
    return depth, points


@dataclasses.dataclass
class Received:
    """What the agent got, in order, for tests to assert."""

    requests: list[tuple[str, Any]] = dataclasses.field(default_factory=list)
    teleop: list[Any] = dataclasses.field(default_factory=list)

    def of(self, service_name: str) -> list[Any]:
        return [m for s, m in self.requests if s == service_name]


CONTROL_LEASE_S = 5.0  # as robot_agent.safety.CONTROL_LEASE


class SyntheticAgent:
    """Listens on ``endpoint`` and behaves like the agent over the wire.

    ``move``: integrate commands (teleop, collect, navigate) into the pose.
    ``num_samples``, ``horizon``: the plan's K and H. ``plan_hz``: 0 = no plans.
    """

    def __init__(
        self,
        endpoint: str = DEFAULT_ENDPOINT,
        *,
        robot: str = "raicart",
        rate_hz: float = 10.0,
        plan_hz: float = 2.0,
        status_hz: float = 2.0,
        num_samples: int = 32,
        horizon: int = 10,
        move: bool = True,
        start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0),  # x, y, yaw in odom
        camera: CameraModel | None = None,
        episode_dir: str | Path | None = None,
        deadman_s: float = 0.5,
        seed: int = 0,
        listen: bool = True,
    ):
        self.endpoint = endpoint
        self.robot = robot
        self.rate_hz = rate_hz
        self.plan_hz = plan_hz
        self.status_hz = status_hz
        self.K = num_samples
        self.H = horizon
        self.move = move
        self.start_pose = tuple(float(v) for v in start_pose)
        self.camera = camera or synthetic_camera()
        self.episode_dir = Path(episode_dir) if episode_dir else None
        self.deadman_s = deadman_s
        self.rng = np.random.default_rng(seed)
        self.received = Received()
        self.lock = threading.RLock()
        # state
        self.mode = "idle"
        self.controller = ""
        self.goal: np.ndarray | None = None
        self.world_seed = seed
        self.episodes = 0
        self.recording = False
        self._recorder: Recorder | None = None
        self.command = Command(speed=0.0, steering=0.0)
        self._teleop_seq: dict[str, int] = {}
        self._teleop_time = 0.0
        self._collect_until = 0.0
        self.frames_published = 0
        self.rejected = 0
        self.refuse: dict[str, str] = {}  # service name -> message: refuse it (tests)
        self.pause_replies = False  # tests: stop answering (the dashboard must say 503)
        self.x, self.y, self.yaw = self.start_pose
        self._speed = 0.0
        self._depth, self._ground_base = ground_depth(self.camera)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.bus = Bus(listen=[endpoint], robot=robot) if listen else Bus(connect=[endpoint], robot=robot)
        self._pubs = {t: self.bus.publisher(t) for t in TOPICS.all() if t is not TOPICS.CMD_TELEOP}
        handlers = {
            SERVICES.SET_MODE: self._on_set_mode,
            SERVICES.ESTOP: self._on_estop,
            SERVICES.RELEASE: self._on_release,
            SERVICES.GOAL: self._on_goal,
            SERVICES.RESET: self._on_reset,
            SERVICES.RECORDING: self._on_recording,
        }
        for service, handler in handlers.items():
            self.bus.serve(service, self._wrap(service, handler))
        self.bus.subscribe(TOPICS.CMD_TELEOP, self._on_teleop)

    # --- life -----------------------------------------------------------------

    def start(self) -> SyntheticAgent:
        self._thread = threading.Thread(target=self._run, name="synthetic-agent", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        with self.lock:
            if self._recorder is not None:
                self._recorder.close(ended_by="shutdown")
                self._recorder = None
        self.bus.close()

    def __enter__(self) -> SyntheticAgent:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- requests -------------------------------------------------------------

    def _wrap(self, service, handler):
        def answer(request: Any) -> Reply:
            if self.pause_replies:
                time.sleep(10.0)  # longer than any asker waits
            with self.lock:
                self.received.requests.append((service.name, request))
                if service.name in self.refuse:
                    return Reply.error(self.refuse[service.name])
                return handler(request)

        return answer

    def _on_set_mode(self, request: Any) -> Reply:
        mode = str(request.mode)
        if mode not in MODES:
            return Reply.error(f"unknown mode {mode!r}: expected one of {', '.join(MODES)}")
        if self.mode == "estop":
            return Reply.error("e-stop is latched: send release first")
        if mode == "teleop":
            if not request.client:
                return Reply.error("teleop needs the client that takes control")
            # one controller at a time, as robot_agent.safety.TeleopGate.held: another
            # client may take over only once the holder has been quiet for CONTROL_LEASE_S
            quiet = time.monotonic() - max(getattr(self, "_teleop_time", -math.inf), getattr(self, "_granted_time", -math.inf))
            if self.mode == "teleop" and self.controller and str(request.client) != self.controller and quiet < CONTROL_LEASE_S:
                return Reply.error(f"teleop control is held by {self.controller!r}, which is still active")
            if str(request.client) != self.controller:
                self._granted_time = time.monotonic()
            self.controller = str(request.client)
        elif mode == "navigate" and self.goal is None:
            return Reply.error("no goal: set a goal before navigating")
        else:
            self.controller = ""
        if mode == "collect" and self.mode != "collect":
            self._begin_episode("collect", "")
        elif mode != "collect" and self.mode == "collect":
            self._end_episode("operator")
        self.mode = mode
        self.command = Command(speed=0.0, steering=0.0)
        return Reply(True, f"mode {mode}" + (f" (control: {self.controller})" if self.controller else ""))

    def _on_estop(self, request: Any) -> Reply:
        if self.mode == "collect":
            self._end_episode("estop")
        self.mode = "estop"
        self.controller = ""
        self.command = Command(speed=0.0, steering=0.0)
        self._speed = 0.0
        return Reply(True, "e-stop engaged")

    def _on_release(self, request: Any) -> Reply:
        if self.mode != "estop":
            return Reply.error("not in e-stop: nothing to release")
        self.mode = "idle"
        return Reply(True, "e-stop released; mode idle")

    def _on_goal(self, request: Any) -> Reply:
        p = np.array([request.point.x, request.point.y, request.point.z], dtype=float)
        if not np.all(np.isfinite(p)):
            return Reply.error("goal is not finite")
        frame = request.header.frame_id
        if frame == "base_link":
            p = self._to_odom(p)
        elif frame != "odom":
            return Reply.error(f"goal frame {frame!r} unknown: use odom or base_link")
        dist = float(math.hypot(p[0] - self.x, p[1] - self.y))
        if dist > GOAL_LIMIT:
            return Reply.error(f"goal is {dist:.1f} m away; the limit is {GOAL_LIMIT:g} m")
        self.goal = p
        return Reply(True, f"goal set at ({p[0]:.2f}, {p[1]:.2f}) in odom, {dist:.1f} m away")

    def _on_reset(self, request: Any) -> Reply:
        if request.use_seed:
            self.world_seed = int(request.world_seed)
        self.x, self.y, self.yaw = self.start_pose
        self._speed = 0.0
        self.goal = None
        if self.mode != "estop":
            self.mode = "idle"
        self.controller = ""
        return Reply(True, f"world reset (seed {self.world_seed})")

    def _begin_episode(self, mode: str, label: str) -> None:
        self.recording = True
        if self.episode_dir is not None:
            name = time.strftime("%Y%m%d-%H%M%S") + f"-rec_{self.episodes:03d}_{mode}.mcap"
            meta = EpisodeMetadata(mode=mode, robot=self.robot, world_seed=self.world_seed, driver="synthetic", label=label)
            self._recorder = Recorder(self.episode_dir / name, metadata=meta)

    def _end_episode(self, ended_by: str) -> None:
        if not self.recording:
            return
        self.recording = False
        self.episodes += 1
        if self._recorder is not None:
            self._recorder.close(ended_by=ended_by)
            self._recorder = None

    def _on_recording(self, request: Any) -> Reply:
        # the agent's rules: collect mode records its own episodes
        if self.mode == "collect":
            return Reply.error("collect mode records its own episodes")
        if request.start:
            if self.recording:
                return Reply.error("already recording")
            self._begin_episode(self.mode, str(request.label))
            return Reply(True, "recording" + (f" to {self._recorder.path}" if self._recorder else ""))
        if not self.recording:
            return Reply.error("not recording")
        self._end_episode("operator")
        return Reply(True, f"episode {self.episodes} saved")

    def _on_teleop(self, message: Any) -> None:
        with self.lock:
            self.received.teleop.append(message)
            client = str(message.client)
            if self.mode != "teleop" or client != self.controller:
                self.rejected += 1
                return
            if message.seq <= self._teleop_seq.get(client, -1):
                self.rejected += 1
                return
            speed, steering = float(message.drive.speed), float(message.drive.steering_angle)
            if not (math.isfinite(speed) and math.isfinite(steering)):
                self.rejected += 1
                return
            self._teleop_seq[client] = int(message.seq)
            self.command = Command(speed=float(np.clip(speed, -MAX_SPEED, MAX_SPEED)), steering=float(np.clip(steering, -MAX_STEERING, MAX_STEERING)))
            self._teleop_time = time.monotonic()

    # --- geometry -------------------------------------------------------------

    def _R(self) -> np.ndarray:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def _to_odom(self, p_base: np.ndarray) -> np.ndarray:
        return self._R() @ p_base + np.array([self.x, self.y, 0.0])

    def _to_base(self, p_odom: np.ndarray) -> np.ndarray:
        return self._R().T @ (np.asarray(p_odom, float) - np.array([self.x, self.y, 0.0]))

    def pose_quat(self) -> np.ndarray:
        return np.array([0.0, 0.0, math.sin(self.yaw / 2), math.cos(self.yaw / 2)])

    # --- the loop -------------------------------------------------------------

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        last_plan = last_status = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now < next_t:
                self._stop.wait(next_t - now)
                continue
            next_t += period
            if next_t < now - period:  # fell behind: do not burst
                next_t = now + period
            try:
                self._tick(period)
                if self.plan_hz > 0 and now - last_plan >= 1.0 / self.plan_hz:
                    last_plan = now
                    self.publish_plan()
                if now - last_status >= 1.0 / self.status_hz:
                    last_status = now
                    self.publish_status()
            except Exception:  # noqa: BLE001 - keep publishing
                import logging

                logging.getLogger(__name__).exception("synthetic agent tick failed")

    def _controller_command(self) -> Command:
        if self.mode == "teleop":
            if time.monotonic() - self._teleop_time > self.deadman_s:
                return Command(speed=0.0, steering=0.0)
            return self.command
        if self.mode == "collect":
            now = time.monotonic()
            if now > self._collect_until:
                self._collect_until = now + float(self.rng.uniform(1.0, 3.0))
                self.command = Command(speed=float(self.rng.uniform(0.3, 1.5)), steering=float(self.rng.uniform(-MAX_STEERING, MAX_STEERING)))
            return self.command
        if self.mode == "navigate" and self.goal is not None:
            g = self._to_base(self.goal)
            if math.hypot(g[0], g[1]) < 1.0:
                self.mode = "idle"
                return Command(speed=0.0, steering=0.0)
            steer = float(np.clip(math.atan2(g[1], g[0]), -MAX_STEERING, MAX_STEERING))
            return Command(speed=1.0, steering=steer)
        return Command(speed=0.0, steering=0.0)

    def _tick(self, dt: float) -> None:
        t = time.time()
        with self.lock:
            cmd = self._controller_command()
            if self.move:
                self._speed = cmd.speed
                self.x += self._speed * math.cos(self.yaw) * dt
                self.y += self._speed * math.sin(self.yaw) * dt
                self.yaw += self._speed / WHEELBASE * math.tan(cmd.steering) * dt
            rgb = self.render(t)
            frame = CameraFrame(stamp=t, rgb=rgb, depth=self._depth)
            n = 10  # IMU at 100 Hz, sent in a batch per frame
            off_path = min(abs(self._lateral()) / 1.5, 2.0)
            imu = [
                ImuSample(
                    stamp=t - dt + (i + 1) * dt / n,
                    linear_acceleration=np.array([0.0, 0.0, 9.81 + float(self.rng.normal(0, 0.2 + 1.5 * off_path * min(abs(self._speed), 1.0)))]),
                    angular_velocity=np.array([0.0, 0.0, self._speed / WHEELBASE * math.tan(cmd.steering)]),
                )
                for i in range(n)
            ]
            vio = VioPose(
                stamp=t,
                position=np.array([self.x, self.y, 0.0]),
                orientation=self.pose_quat(),
                linear_velocity=np.array([self._speed, 0.0, 0.0]),
                angular_velocity=np.array([0.0, 0.0, self._speed / WHEELBASE * math.tan(cmd.steering)]),
            )
            self.applied = cmd
            self._imu_z = [s.linear_acceleration[2] for s in imu]
        messages = reading_messages([*imu, frame, vio], self.camera)
        messages.append((TOPICS.CMD_APPLIED, drive_message(cmd, t)))
        for topic, msg in messages:
            self._pubs[topic].put(msg)
            if self._recorder is not None:
                try:
                    self._recorder.write(topic, msg, log_time=t)
                except RuntimeError:
                    pass
        self.frames_published += 1

    def _lateral(self) -> float:
        # the straw path runs along the odom x axis, 1.5 m wide
        return self.y

    def render(self, t: float) -> np.ndarray:
        """A flat course seen from the current pose: a straw path along odom x
        between dirt and grass, metre grid lines, sky; a clock so frames differ."""
        cam = self.camera
        pts = self._ground_base.reshape(-1, 3)
        R = self._R()
        gx = pts[:, 0] * R[0, 0] + pts[:, 1] * R[0, 1] + self.x
        gy = pts[:, 0] * R[1, 0] + pts[:, 1] * R[1, 1] + self.y
        hit = (self._depth > 0).reshape(-1)
        ay = np.abs(gy)
        img = np.empty((pts.shape[0], 3), np.float32)
        img[:] = (96, 150, 70)  # grass
        dirt = ay < 3.0
        img[dirt] = (140, 110, 80)
        straw = ay < 0.75
        img[straw] = (200, 175, 110)
        # a hash-like texture so that jpeg sizes are realistic
        tex = (np.sin(gx * 7.1) * np.cos(gy * 5.3) + np.sin(gx * 23.0 + gy * 17.0)) * 10
        img += tex[:, None]
        grid = (np.abs(gx - np.round(gx)) < 0.03) | (np.abs(gy - np.round(gy)) < 0.03)
        img[grid] *= 0.75
        sky_v = np.repeat(np.arange(cam.height), cam.width)
        sky = ~hit
        img[sky] = np.stack([110 + sky_v[sky] * 0.4, 160 + sky_v[sky] * 0.3, np.full(sky.sum(), 230.0)], axis=1)
        rgb = np.clip(img, 0, 255).astype(np.uint8).reshape(cam.height, cam.width, 3)
        rgb = np.ascontiguousarray(rgb)
        # a sun that moves, and the time, so that two frames always differ
        sx = int((t * 40) % cam.width)
        cv2.circle(rgb, (sx, 12), 6, (255, 240, 160), -1)
        cv2.putText(rgb, f"{t:.1f}", (4, cam.height - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (20, 20, 20), 1, cv2.LINE_AA)
        return rgb

    # --- plan and status ----------------------------------------------------------

    def plan_arrays(self) -> dict[str, Any]:
        """K arcs of a kinematic bicycle from the current pose, with sub-costs."""
        K, H, dt = self.K, self.H, 0.3
        steer = np.linspace(-MAX_STEERING, MAX_STEERING, K)
        speed = np.full(K, 1.2)
        pos = np.zeros((K, H, 3), np.float32)
        ori = np.zeros((K, H, 3), np.float32)
        x = np.zeros(K)
        y = np.zeros(K)
        yaw = np.zeros(K)
        for h in range(H):
            x = x + speed * np.cos(yaw) * dt
            y = y + speed * np.sin(yaw) * dt
            yaw = yaw + speed / WHEELBASE * np.tan(steer) * dt
            pos[:, h, 0], pos[:, h, 1] = x, y
            ori[:, h, 2] = yaw
        goal_base = self._to_base(self.goal) if self.goal is not None else np.array([8.0, 0.0, 0.0])
        # bumpiness: higher off the straw path (odom |y| > 0.75)
        odom_y = self.y + np.sin(self.yaw) * pos[..., 0] + np.cos(self.yaw) * pos[..., 1]
        bump = (0.05 + 0.8 * np.clip(np.abs(odom_y) - 0.75, 0, None)).astype(np.float32)
        j_goal = np.hypot(pos[:, -1, 0] - goal_base[0], pos[:, -1, 1] - goal_base[1])
        j_bumpy = 2.0 * bump.mean(axis=1)
        j_ori = 0.1 * np.abs(ori[:, -1, 0])
        j_z = 0.05 * np.abs(pos[:, -1, 2])
        costs = np.stack([j_goal, j_bumpy, j_ori, j_z], axis=1)
        commands = np.stack([np.repeat(speed[:, None], H, 1), np.repeat(steer[:, None], H, 1)], axis=-1)
        chosen = int(np.argmin(costs.sum(axis=1)))
        return dict(positions=pos, orientations=ori, bumpiness=bump, commands=commands, costs=costs, chosen=chosen, goal=goal_base, dt=dt)

    def publish_plan(self) -> Any:
        with self.lock:
            a = self.plan_arrays()
        msg = plan_message(
            t=time.time(),
            model="synthetic",
            dt=a["dt"],
            positions=a["positions"],
            orientations=a["orientations"],
            bumpiness=a["bumpiness"],
            commands=a["commands"],
            cost_names=("goal", "bumpy", "ori", "z"),
            costs=a["costs"],
            chosen=a["chosen"],
            goal=a["goal"],
            latency=0.04 + float(self.rng.uniform(0, 0.02)),
        )
        self._pubs[TOPICS.PLAN].put(msg)
        self.last_plan = msg
        return msg

    def status_message(self) -> Any:
        with self.lock:
            t = time.time()
            z = np.asarray(getattr(self, "_imu_z", [9.81]))
            cmd = getattr(self, "applied", Command(speed=0.0, steering=0.0))
            faults = []
            if self.mode == "teleop" and time.monotonic() - self._teleop_time > self.deadman_s:
                faults.append("deadman")
            return agent_status_message(
                t=t, robot=self.robot, mode=self.mode, speed=float(self._speed),
                position=(self.x, self.y, 0.0), orientation=self.pose_quat(), command=cmd, faults=faults,
                recording=self.recording, episode=str(self._recorder.path) if self._recorder is not None else "",
                rejected_commands=self.rejected, controller=self.controller, goal=self.goal,
                bumpiness=float(np.var(z)), plan_latency=0.05 if self.mode == "navigate" else 0.0,
                world_seed=int(self.world_seed), episodes=self.episodes,
            )

    def publish_status(self) -> None:
        self._pubs[TOPICS.STATUS].put(self.status_message())


def main(argv: list[str] | None = None) -> int:
    """``python -m dashboard.synthetic``: run the synthetic agent until Ctrl-C."""
    from planner.cli_args import ArgumentParser, endpoint, positive_int

    p = ArgumentParser(prog="python -m dashboard.synthetic", description=__doc__.split("\n\n")[0])
    p.add_argument("--listen", type=endpoint, default=DEFAULT_ENDPOINT, help=f"Zenoh endpoint to listen on (default {DEFAULT_ENDPOINT})")
    p.add_argument("--samples", type=positive_int, default=64, help="plan samples K (default 64)")
    p.add_argument("--episode-dir", default=None, help="where recordings go (default: a temporary directory)")
    args = p.parse_args(argv)
    episode_dir = args.episode_dir or tempfile.mkdtemp(prefix="cropnav-synthetic-")
    agent = SyntheticAgent(args.listen, num_samples=args.samples, episode_dir=episode_dir).start()
    print(f"synthetic agent on {args.listen}; episodes in {episode_dir}", flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        agent.close()
    return 0


if __name__ == "__main__":
    from planner.cli_args import run_main

    raise SystemExit(run_main(main, prog="python -m dashboard.synthetic"))
