"""The onboard agent: a driver, the modes, the 10 Hz loop, safety and recording.

One :meth:`Agent.step` is one control tick of ``dt`` = 0.1 s:

1. run the requests that arrived over the bus (mode, e-stop, release, goal,
   reset, recording) and take in the teleop commands received meanwhile;
2. in collect mode, start an episode if none is running (world reset, new
   random-command stream, new episode file);
3. choose the target command from the mode (idle/estop: stop; teleop: the
   controller's fresh command, else stop; collect: the random stream;
   navigate: the plan, replanned every ``planner.period``, else stop while
   the camera or odometry is stale), clamp and slew-limit it
   (:mod:`robot_agent.control`), send it to the driver and publish it on
   ``cmd/applied``;
4. let the driver run ``dt`` seconds and publish every reading it returns
   (camera: colour, depth, camera_info, tf_static; IMU; odometry);
5. act on the driver's termination (collect: end the episode, reset the
   world, go on; navigate: stop, idle) and on arrival at the goal;
6. every ``status_period`` (0.5 s) publish the status.

Everything the agent publishes, and every teleop command it receives, goes
to the open episode file as well, written in-process.

Threads: ``step`` and the public request methods (``set_mode``, ``estop``,
...) must run on one thread, the loop's. Requests that arrive over the bus
are queued by the bus thread and answered by the loop at its next tick (a
reply takes at most one tick); teleop commands are queued with their arrival
time on the agent's ``clock``. Tests call ``step`` and the request methods
directly, without any thread.
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import logging
import queue
import re
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from planner.geometry import yaw_of_quat

from .control import STOP, CommandError, CommandShaper, validate_command
from .driver import CameraFrame, Command, Driver, ImuSample, Reading, Termination, VioPose
from .modes import Mode, ModeMachine, NavigationResult, Observation, Planner, PlanResult, validate_goal
from .random_commands import RandomCommandConfig, RandomCommands
from .safety import SensorWatchdog, TeleopGate
from .wire import (
    DEFAULT_ROBOT,
    SERVICES,
    TOPICS,
    Bus,
    EpisodeMetadata,
    Recorder,
    Reply,
    agent_status_message,
    drive_message,
    header,
    reading_messages,
)

__all__ = ["Agent", "AgentConfig", "EpisodeSummary", "status_message"]

log = logging.getLogger(__name__)

EPS = 1e-6


@dataclasses.dataclass(kw_only=True)
class AgentConfig:
    dt: float = 0.1  # control tick, s
    deadman: float = 0.5  # teleop: stop when no valid command for this long, s
    sensor_timeout: float = 0.5  # navigate: stop when no camera frame / pose for this long, s
    status_period: float = 0.5  # s
    max_goal_distance: float = 50.0  # m from the robot
    arrival_radius: float = 1.0  # m: navigate ends (idle) within this of the goal
    navigate_time_limit: float | None = None  # s: navigate ends as a failure (timeout) after this long
    world_seed: int = 0  # the world at start; collect episode i runs in world_seed + i // episodes_per_world
    episodes_per_world: int = 4  # collect: episodes in one world (each from the start pose) before a new one
    record_dir: Path | None = None  # where episode files go; None = no recording
    episode_seconds: float = 60.0  # collect: an episode ends after this long at most
    collect_episodes: int | None = None  # collect: go idle after this many episodes (None = forever)
    first_episode: int = 0  # index of the first collect episode
    commands: RandomCommandConfig = dataclasses.field(default_factory=RandomCommandConfig)
    command_seed: int | None = None  # seed of the random commands; None = world_seed
    wall_stamps: bool = False  # stamps = driver time + wall-clock epoch (live), else driver time
    write_index: bool = False  # keep record_dir/index.json up to date (the live agent)
    request_timeout: float = 10.0  # s a bus request waits for the loop
    robot: str = DEFAULT_ROBOT


@dataclasses.dataclass(frozen=True, kw_only=True)
class EpisodeSummary:
    """One finished episode file, as the index lists it."""

    index: int
    kind: str  # "collect" or "recording"
    file: str
    mode: str
    world_seed: int
    duration_s: float  # last minus first log time in the file
    sim_seconds: float  # driver time the episode covered
    frames: int  # camera frames recorded
    messages: int
    bytes: int
    ended_by: str  # stuck, collision, flipped, off_map, time_limit, mode_change, estop, operator, world_reset, shutdown
    label: str = ""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclasses.dataclass
class _Episode:
    index: int
    kind: str
    path: Path
    mode: str
    world_seed: int
    start: float  # driver time
    label: str
    frames: int = 0


def _safe_label(label: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", label).strip("_")[:40]


class Agent:
    """Ties a :class:`Driver`, an optional :class:`Bus`, the modes and a recorder."""

    def __init__(
        self,
        driver: Driver,
        *,
        bus: Bus | None = None,
        config: AgentConfig | None = None,
        planner: Planner | None = None,
        clock: Callable[[], float] | None = None,
    ):
        self.driver = driver
        self.bus = bus
        self.config = cfg = config or AgentConfig()
        self.planner = planner
        # The clock of teleop arrivals and the deadman: the driver's by default
        # (lockstep tests); the live agent passes time.monotonic.
        self.clock: Callable[[], float] = clock or (lambda: self.driver.time)
        self.modes = ModeMachine()
        self.shaper = CommandShaper(driver.limits, dt=cfg.dt)
        self.gate = TeleopGate(deadman=cfg.deadman, tick=cfg.dt)
        self.watchdog = SensorWatchdog(timeout=cfg.sensor_timeout)
        self.world_seed = int(cfg.world_seed)
        self.goal: np.ndarray | None = None
        self.applied: Command = STOP
        self.faults: list[str] = []
        self.termination: Termination | None = None
        self.last_frame: CameraFrame | None = None
        self.last_pose: VioPose | None = None
        self._imu: collections.deque[ImuSample] = collections.deque()
        self.recorder: Recorder | None = None
        self._episode: _Episode | None = None
        self.episodes: list[EpisodeSummary] = []
        self.on_episode_end: Callable[[EpisodeSummary], None] | None = None
        self.collect_next = int(cfg.first_episode)
        self.collect_left: int | None = cfg.collect_episodes
        self._random: RandomCommands | None = None
        self._collect_yaw0: float | None = None  # heading at the episode's start (heading guard)
        self._last_collect: int | None = None  # index of the last collect episode begun
        self._recordings = 0
        self._plan: PlanResult | None = None
        self._plan_t = 0.0
        self._plan_due = 0.0
        self.plan_latency = 0.0
        self.planner_errors = 0
        self.navigation: NavigationResult | None = None  # how the last navigate run ended
        self._nav_start = 0.0
        self._nav_fault: str | None = None  # shown in the faults until the next mode or goal request
        self.steps = 0
        self._offset = 0.0
        self._sync_stamps()
        self._status_due = driver.time
        self.watchdog.reset(driver.time)
        self._inbox: collections.deque[tuple[float, Any]] = collections.deque()
        self._requests: queue.SimpleQueue = queue.SimpleQueue()
        self._loop_thread: int | None = None
        self._closed = False
        self._stopped = False
        self._pubs: dict[str, Any] = {}
        self._teleop_sub = None
        self._servers: list[Any] = []
        if bus is not None:
            self._open_bus(bus)

    # --- properties -------------------------------------------------------------------

    @property
    def mode(self) -> Mode:
        return self.modes.mode

    @property
    def recording(self) -> bool:
        return self.recorder is not None

    @property
    def rejected_commands(self) -> int:
        malformed = self._teleop_sub.malformed if self._teleop_sub is not None else 0
        return self.gate.rejected.total + malformed

    @property
    def bumpiness(self) -> float:
        """Variance of the IMU's z acceleration over the last second."""
        if len(self._imu) < 2:
            return 0.0
        return float(np.var([s.linear_acceleration[2] for s in self._imu]))

    # --- the bus ------------------------------------------------------------------------

    def _open_bus(self, bus: Bus) -> None:
        for topic in TOPICS.all():
            if topic is not TOPICS.CMD_TELEOP:
                self._pubs[topic.name] = bus.publisher(topic)
        self._teleop_sub = bus.subscribe(TOPICS.CMD_TELEOP, self._on_teleop)
        handlers: dict[Any, Callable[[Any], Reply]] = {
            SERVICES.SET_MODE: lambda req: self.set_mode(req.mode, client=req.client),
            SERVICES.ESTOP: lambda req: self.estop(),
            SERVICES.RELEASE: lambda req: self.release(),
            SERVICES.GOAL: lambda req: self.set_goal((req.point.x, req.point.y, req.point.z), frame_id=req.header.frame_id),
            SERVICES.RESET: lambda req: self.reset_world(int(req.world_seed) if req.use_seed else None),
            SERVICES.RECORDING: lambda req: self.start_recording(req.label) if req.start else self.stop_recording(),
        }
        for service, handler in handlers.items():
            self._servers.append(bus.serve(service, self._queued(handler)))

    def _on_teleop(self, message: Any) -> None:  # bus thread
        self._inbox.append((self.clock(), message))

    def offer_teleop(self, message: Any, *, now: float | None = None) -> None:
        """Hand in a received teleop command (what the bus subscription does);
        it is judged at the next step."""
        self._inbox.append((self.clock() if now is None else now, message))

    def _queued(self, handler: Callable[[Any], Reply]) -> Callable[[Any], Reply]:
        """Queue ``handler`` for the thread that steps (the next :meth:`step` runs
        it) and wait for its reply."""

        def run(request: Any) -> Reply:
            if self._closed or self._stopped:
                return Reply.error("the agent is shutting down")
            if self._loop_thread == threading.get_ident():
                return handler(request)
            future: concurrent.futures.Future = concurrent.futures.Future()
            self._requests.put((handler, request, future))
            try:
                return future.result(timeout=self.config.request_timeout)
            except concurrent.futures.TimeoutError:
                return Reply.error(f"the agent did not answer within {self.config.request_timeout:g} s")

        return run

    def _drain_requests(self) -> None:
        while True:
            try:
                handler, request, future = self._requests.get_nowait()
            except queue.Empty:
                return
            try:
                future.set_result(handler(request))
            except Exception as exc:  # noqa: BLE001 - report it to the asker, keep driving
                log.exception("request failed")
                future.set_result(Reply.error(f"internal error: {exc}"))

    def _emit(self, topic: Any, message: Any, stamp: float) -> None:
        pub = self._pubs.get(topic.name)
        if pub is not None:
            pub.put(message)
        if self.recorder is not None:
            self.recorder.write(topic, message, log_time=stamp, robot=self.config.robot)

    def _stamp(self, t: float) -> float:
        return max(0.0, t + self._offset)

    def _sync_stamps(self) -> None:
        self._offset = time.time() - self.driver.time if self.config.wall_stamps else 0.0

    # --- requests (loop thread) ---------------------------------------------------------

    def set_mode(self, mode: str | Mode, *, client: str = "") -> Reply:
        old = self.modes.mode
        reply = self.modes.request(
            mode,
            client=client,
            planner=self.planner,
            has_goal=self.goal is not None,
            controller_active=self.gate.held(self.clock()),
            can_collect=self.config.record_dir is not None,
            collect_problem="no record directory is configured (--record-dir)",
        )
        if reply.ok:
            self._nav_fault = None
            self._mode_changed(old, client)
        log.info("set_mode %s (client %r): %s", getattr(mode, "value", mode), client, reply.message)
        return reply

    def estop(self, reason: str = "operator") -> Reply:
        old = self.modes.mode
        reply = self.modes.estop(reason)
        self._mode_changed(old, "")
        log.warning("e-stop: %s", reply.message)
        return reply

    def release(self) -> Reply:
        old = self.modes.mode
        reply = self.modes.release()
        if reply.ok:
            self._mode_changed(old, "")
        log.info("release: %s", reply.message)
        return reply

    def _mode_changed(self, old: Mode, client: str) -> None:
        new = self.modes.mode
        if new is Mode.TELEOP and (old is not Mode.TELEOP or self.gate.controller != client):
            self.gate.grant(client, now=self.clock())
        elif new is not Mode.TELEOP and old is Mode.TELEOP:
            self.gate.revoke()
        if old is Mode.COLLECT and new is not Mode.COLLECT:
            self._end_episode("estop" if new is Mode.ESTOP else "mode_change")
            self._random = None
        if new is Mode.COLLECT and old is not Mode.COLLECT and self.recorder is not None:
            self._end_episode("collect_started")
        if new is Mode.NAVIGATE and old is not Mode.NAVIGATE:
            self._plan, self._plan_due = None, self.driver.time
            self._nav_start, self.navigation = self.driver.time, None
            reset = getattr(self.planner, "reset", None)
            if callable(reset):
                reset()
        if old is Mode.NAVIGATE and new is not Mode.NAVIGATE and self.navigation is None:
            outcome = "estop" if new is Mode.ESTOP else "cancelled"
            self._finish_navigation(outcome, False, f"{outcome}: mode changed to {new.value}")
        if new in (Mode.IDLE, Mode.ESTOP):
            # stop now, not at the next tick (we are between ticks, on the loop's thread)
            self.applied = self.shaper.stop()
            self.driver.send(self.applied)

    def set_goal(self, point: Sequence[float], *, frame_id: str = "odom") -> Reply:
        goal, reply = validate_goal(point, frame_id=frame_id, pose=self.last_pose, max_distance=self.config.max_goal_distance)
        if goal is not None:
            self.goal = goal
            self._nav_fault = None
            self._plan_due = self.driver.time  # replan at once towards the new goal
        log.info("goal: %s", reply.message)
        return reply

    def reset_world(self, seed: int | None = None) -> Reply:
        """Reset the world (a new one for ``seed``). In collect mode this ends the
        running episode and starts the next, with its own seed."""
        if self.modes.mode is Mode.COLLECT:
            if self._episode is not None:
                self._end_episode("world_reset")
                self._next_collect_episode()
            return Reply(True, f"collect: episode ended, next one in world {self.world_seed}")
        recording = self._episode
        if recording is not None:
            self._end_episode("world_reset")
        try:
            self._reset_driver(seed)
        except Exception as exc:  # noqa: BLE001 - a driver that cannot reset says why
            log.exception("world reset failed")
            return Reply.error(f"reset failed: {exc}")
        if recording is not None:  # one world per file: go on recording in a new one
            self._open_recording(kind="recording", mode=self.modes.mode.value, label=recording.label)
        return Reply(True, f"world reset (seed {self.world_seed})")

    def start_recording(self, label: str = "") -> Reply:
        if self.modes.mode is Mode.COLLECT:
            return Reply.error("collect mode records its own episodes")
        if self.config.record_dir is None:
            return Reply.error("no record directory is configured (--record-dir)")
        if self.recorder is not None:
            return Reply.error(f"already recording to {self.recorder.path}")
        try:
            path = self._open_recording(kind="recording", mode=self.modes.mode.value, label=label)
        except OSError as exc:
            return Reply.error(f"cannot record: {exc}")
        return Reply(True, f"recording to {path}")

    def stop_recording(self, *, ended_by: str = "operator") -> Reply:
        """Close the operator's recording; ``ended_by`` goes into its metadata
        (the closed-loop evaluation writes each trial's outcome there)."""
        if self.modes.mode is Mode.COLLECT:
            return Reply.error("collect mode records its own episodes: leave collect mode to stop")
        if self.recorder is None:
            return Reply.error("not recording")
        summary = self._end_episode(ended_by)
        return Reply(True, f"recorded {summary.file} ({summary.duration_s:.1f} s)" if summary else "stopped")

    def attach_planner(self, planner: Planner | None) -> None:
        if planner is None and self.modes.mode is Mode.NAVIGATE:
            self.modes.force(Mode.IDLE)
            self._mode_changed(Mode.NAVIGATE, "")
        self.planner = planner

    # --- episodes -------------------------------------------------------------------------

    def _reset_driver(self, seed: int | None) -> None:
        self.driver.reset(seed=seed)
        if seed is not None:
            self.world_seed = int(seed)
        self.shaper.reset()
        self.applied = STOP
        self.termination = None
        self.last_frame = self.last_pose = None
        self._imu.clear()
        self._plan, self._plan_due = None, self.driver.time
        self.watchdog.reset(self.driver.time)
        self._sync_stamps()
        self._status_due = self.driver.time

    def _open_recording(self, *, kind: str, mode: str, label: str, index: int | None = None) -> Path:
        assert self.config.record_dir is not None
        if kind == "collect":
            assert index is not None
            name = f"ep_{index:05d}.mcap"
        else:
            index = self._recordings
            self._recordings += 1
            tag = _safe_label(label)
            name = f"rec_{index:03d}_{mode}{'_' + tag if tag else ''}.mcap"
        path = Path(self.config.record_dir) / name
        meta = EpisodeMetadata(
            mode=mode, robot=self.config.robot, world_seed=self.world_seed, driver=self.driver.name, label=label
        )
        self.recorder = Recorder(path, metadata=meta)
        self._episode = _Episode(index, kind, path, mode, self.world_seed, self.driver.time, label)
        log.info("recording %s episode %d to %s (world %d)", kind, index, path, self.world_seed)
        return path

    def _end_episode(self, ended_by: str) -> EpisodeSummary | None:
        ep, rec = self._episode, self.recorder
        self._episode = self.recorder = None
        if ep is None or rec is None:
            return None
        sim_seconds = self.driver.time - ep.start
        rec.close(
            ended_by=ended_by,
            extra={
                "kind": ep.kind,
                "episode_index": ep.index,
                "frames": ep.frames,
                "sim_seconds": f"{sim_seconds:.3f}",
                "stamp_epoch_s": f"{self._offset:.6f}",  # log time minus driver time
                "dt": self.config.dt,
            },
        )
        summary = EpisodeSummary(
            index=ep.index,
            kind=ep.kind,
            file=str(ep.path),
            mode=ep.mode,
            world_seed=ep.world_seed,
            duration_s=round(rec.duration, 4),
            sim_seconds=round(sim_seconds, 4),
            frames=ep.frames,
            messages=rec.messages,
            bytes=ep.path.stat().st_size,
            ended_by=ended_by,
            label=ep.label,
        )
        self.episodes.append(summary)
        log.info("episode %s %d ended by %s after %.1f s", ep.kind, ep.index, ended_by, sim_seconds)
        if self.config.write_index and self.config.record_dir is not None:
            from .collect import write_index

            write_index(Path(self.config.record_dir), self.episodes, info={"world_seed": self.config.world_seed})
        if self.on_episode_end is not None:
            self.on_episode_end(summary)
        return summary

    def world_seed_for(self, index: int) -> int:
        """The world of collect episode ``index``."""
        return self.config.world_seed + index // max(1, self.config.episodes_per_world)

    def _begin_collect_episode(self) -> None:
        i = self.collect_next
        self.collect_next += 1
        if self.collect_left is not None:
            self.collect_left -= 1
        seed = self.world_seed_for(i)
        same_world = self._last_collect == i - 1 and i % max(1, self.config.episodes_per_world) != 0
        # the next episode in the same world: back to the start pose (fast, and
        # the sim draws fresh sensor noise); a new world: build it for its seed
        self._reset_driver(None if same_world and self.world_seed == seed else seed)
        self._last_collect = i
        self._collect_yaw0 = None
        cmd_seed = self.config.world_seed if self.config.command_seed is None else self.config.command_seed
        self._random = RandomCommands(
            self.driver.limits, self.config.commands, seed=np.random.SeedSequence([cmd_seed, i]), dt=self.config.dt
        )
        self._open_recording(kind="collect", mode=Mode.COLLECT.value, label=f"episode {i}", index=i)

    def _next_collect_episode(self) -> None:
        if self.collect_left is not None and self.collect_left <= 0:
            log.info("collect: all episodes done, idle")
            self.modes.force(Mode.IDLE)
            self._random = None
            self.applied = self.shaper.stop()
            self.driver.send(self.applied)
            return
        self._begin_collect_episode()

    # --- the tick ---------------------------------------------------------------------

    def step(self) -> Command:
        """One control tick; returns the command applied during it."""
        cfg = self.config
        self._drain_requests()
        now = self.clock()
        while self._inbox:
            arrived, message = self._inbox.popleft()
            self.gate.offer(message, now=arrived)
            if self.recorder is not None and getattr(message, "__msgtype__", None) == TOPICS.CMD_TELEOP.typename:
                self.recorder.write(TOPICS.CMD_TELEOP, message, log_time=self._stamp(self.driver.time), robot=cfg.robot)
        if self.modes.mode is Mode.COLLECT and self._episode is None:
            self._begin_collect_episode()
        t = self.driver.time
        faults: list[str] = []
        target = self._target(now, t, faults)
        self.applied = self.shaper.stop() if target is None else self.shaper.apply(target)
        self.driver.send(self.applied)
        self._emit(TOPICS.CMD_APPLIED, drive_message(self.applied, self._stamp(t)), self._stamp(t))
        readings = self.driver.advance(cfg.dt)
        self._ingest(readings)
        t = self.driver.time
        self.termination = self.driver.termination()
        if self.termination is not None:
            faults.append(f"termination:{self.termination.value}")
        faults.extend(f"stale_{name}" for name in self.watchdog.stale(t, ahead=cfg.dt))
        self.faults = faults
        self._after_advance(t)
        if self._nav_fault is not None and self._nav_fault not in faults:
            faults.append(self._nav_fault)
        t = self.driver.time  # a new collect episode may have reset the world
        if t >= self._status_due - EPS:
            self._status_due = t + cfg.status_period
            s = self._stamp(t)
            self._emit(TOPICS.STATUS, status_message(self, s), s)
        self.steps += 1
        return self.applied

    def _target(self, now: float, t: float, faults: list[str]) -> Command | None:
        mode = self.modes.mode
        if mode is Mode.TELEOP:
            command = self.gate.command(now)
            if command is None:
                faults.append("deadman")
            return command
        if mode is Mode.COLLECT:
            if self._random is None:
                return None
            error = None
            if self.last_pose is not None and self._collect_yaw0 is not None:
                error = yaw_of_quat(self.last_pose.orientation) - self._collect_yaw0
            return self._random.next(error)
        if mode is Mode.NAVIGATE:
            return self._navigate(t, faults)
        return None  # idle, estop

    def _navigate(self, t: float, faults: list[str]) -> Command | None:
        if self.watchdog.stale(t, ahead=self.config.dt):
            self._plan = None  # a plan made before the gap is not trusted after it
            self._plan_due = t
            return None
        if self.planner is None or self.goal is None:
            return None
        if t >= self._plan_due - EPS:
            self._plan_due = t + float(getattr(self.planner, "period", 0.5))
            self._replan(t, faults)
        if self._plan is None:
            return None
        k = int(np.floor((t - self._plan_t) / self._plan.command_dt + EPS))
        if k >= len(self._plan.commands):
            faults.append("plan_exhausted")
            return None
        return self._plan.commands[k]

    def _replan(self, t: float, faults: list[str]) -> None:
        assert self.planner is not None and self.goal is not None
        obs = Observation(
            stamp=t,
            frame=self.last_frame,
            pose=self.last_pose,
            imu=tuple(self._imu),
            goal=self.goal.copy(),
            last_command=self.applied,
            limits=self.driver.limits,
            camera=self.driver.camera,
        )
        t0 = time.perf_counter()
        try:
            result = self.planner.plan(obs)
            if not isinstance(result, PlanResult):
                result = PlanResult(commands=list(result))
            commands = [validate_command(c.speed, c.steering) for c in result.commands]
        except (CommandError, AttributeError, TypeError) as exc:
            self.planner_errors += 1
            log.error("planner returned bad commands: %s", exc)
            faults.append("planner_error")
            self._plan = None
            return
        except Exception:  # noqa: BLE001 - a failing planner stops the car, not the agent
            self.planner_errors += 1
            log.exception("planner failed")
            faults.append("planner_error")
            self._plan = None
            return
        self.plan_latency = time.perf_counter() - t0
        self._plan = dataclasses.replace(result, commands=commands)
        self._plan_t = t
        if result.message is not None:
            message = result.message
            h = getattr(message, "header", None)
            if h is not None and self._offset:  # the planner stamps driver time; the wire carries ours
                message = dataclasses.replace(message, header=header(self._stamp(t), h.frame_id))
            self._emit(TOPICS.PLAN, message, self._stamp(t))

    def _ingest(self, readings: list[Reading]) -> None:
        if self._pubs or self.recorder is not None:  # nobody listens otherwise (lockstep evaluation)
            shifted = [dataclasses.replace(r, stamp=self._stamp(r.stamp)) for r in readings] if self._offset else readings
            for topic, message in reading_messages(shifted, self.driver.camera):
                self._emit(topic, message, _msg_stamp(message))
        for r in readings:  # our own state stays on the driver's clock
            if isinstance(r, CameraFrame):
                self.last_frame = r
                self.watchdog.saw("camera", r.stamp)
                if self._episode is not None:
                    self._episode.frames += 1
            elif isinstance(r, ImuSample):
                self._imu.append(r)
            elif isinstance(r, VioPose):
                self.last_pose = r
                self.watchdog.saw("odom", r.stamp)
                if self._collect_yaw0 is None and self._random is not None:
                    self._collect_yaw0 = yaw_of_quat(r.orientation)
        if self._imu:
            newest = self._imu[-1].stamp
            while self._imu and self._imu[0].stamp <= newest - 1.0 + EPS:  # the window (t - 1 s, t]
                self._imu.popleft()

    def _after_advance(self, t: float) -> None:
        mode = self.modes.mode
        if mode is Mode.COLLECT and self._episode is not None:
            ended = None
            if self.termination is not None:
                ended = self.termination.value
            elif t - self._episode.start >= self.config.episode_seconds - EPS:
                ended = "time_limit"
            if ended is not None:
                self._end_episode(ended)
                self._next_collect_episode()
        elif mode is Mode.NAVIGATE:
            limit = self.config.navigate_time_limit
            if self.termination is not None:
                self._end_navigation(self.termination.value, False, f"termination: {self.termination.value}")
            elif self.goal is not None and self.last_pose is not None and (
                    self._goal_distance() <= self.config.arrival_radius):
                d = self._goal_distance()
                self._end_navigation("arrived", True, f"arrived: {d:.2f} m from the goal")
                self.goal = None
            elif limit is not None and t - self._nav_start >= limit - EPS:
                self._end_navigation("timeout", False, f"timeout: goal not reached within {limit:g} s "
                                                       f"({self._goal_distance():.1f} m left)")

    def _goal_distance(self) -> float:
        if self.goal is None or self.last_pose is None:
            return float("nan")
        return float(np.hypot(*(np.asarray(self.last_pose.position[:2]) - self.goal[:2])))

    def _finish_navigation(self, outcome: str, success: bool, reason: str) -> None:
        self.navigation = NavigationResult(outcome=outcome, success=success, reason=reason,
                                           seconds=self.driver.time - self._nav_start,
                                           distance_to_goal=self._goal_distance())
        # an operator's (or the evaluation's) mode change is no failure: it is not warned about
        (log.info if success or outcome == "cancelled" else log.warning)("navigate ended: %s", reason)

    def _end_navigation(self, outcome: str, success: bool, reason: str) -> None:
        """Agent-driven end of navigate: record how, stop, idle."""
        self._finish_navigation(outcome, success, reason)
        self.modes.force(Mode.IDLE)
        self._mode_changed(Mode.NAVIGATE, "")
        if not success:
            self._nav_fault = f"navigate_failed:{outcome}"
            if self._nav_fault not in self.faults:
                self.faults.append(self._nav_fault)

    # --- running ------------------------------------------------------------------------

    def run(
        self,
        *,
        seconds: float | None = None,
        realtime: bool = True,
        stop: threading.Event | None = None,
    ) -> None:
        """Step until ``stop`` is set (or ``seconds`` of driver time have passed).
        ``realtime`` paces ticks to the wall clock (a no-op if the driver waits
        itself); otherwise ticks run as fast as possible."""
        stop = stop or threading.Event()
        dt = self.config.dt
        self._loop_thread = threading.get_ident()
        self._stopped = False
        start_steps = self.steps
        deadline = time.monotonic()
        try:
            while not stop.is_set():
                if seconds is not None and (self.steps - start_steps) * dt >= seconds - EPS:
                    break
                self.step()
                if realtime:
                    deadline += dt
                    lag = deadline - time.monotonic()
                    if lag > 0:
                        stop.wait(lag)
                    elif lag < -1.0:  # far behind (a slow reset): do not try to catch up
                        deadline = time.monotonic()
        finally:
            self._stopped = True  # later requests get an error, not a race with close()
            self._loop_thread = None
            self._drain_requests()

    def close(self) -> None:
        """Stop the car, close the episode file, withdraw from the bus."""
        if self._closed:
            return
        self._closed = True
        try:
            self.applied = self.shaper.stop()
            self.driver.send(self.applied)
        except Exception:  # noqa: BLE001 - a dead driver must not keep the file open
            log.exception("could not stop the driver")
        self._end_episode("shutdown")
        while True:
            try:
                _, _, future = self._requests.get_nowait()
            except queue.Empty:
                break
            future.set_result(Reply.error("the agent is shutting down"))
        for item in [*self._servers, self._teleop_sub]:
            if item is not None:
                item.close()
        for pub in self._pubs.values():
            try:
                pub._publisher.undeclare()
            except Exception:  # noqa: BLE001 - the bus may be closed already
                pass
        self._servers, self._teleop_sub, self._pubs = [], None, {}


def _msg_stamp(message: Any) -> float:
    h = getattr(message, "header", None)
    if h is None:  # TFMessage: the first transform's header
        h = message.transforms[0].header
    return h.stamp.sec + h.stamp.nanosec * 1e-9


def status_message(agent: Agent, t: float) -> Any:
    """The cropnav_msgs/msg/AgentStatus of ``agent`` at stamp ``t``."""
    pose = agent.last_pose
    ep = agent._episode
    return agent_status_message(
        t=t,
        robot=agent.config.robot,
        mode=agent.mode.value,
        speed=float(0.0 if pose is None else pose.linear_velocity[0]),
        position=(0.0, 0.0, 0.0) if pose is None else pose.position,
        orientation=(0.0, 0.0, 0.0, 1.0) if pose is None else pose.orientation,
        command=agent.applied,
        faults=list(agent.faults),
        recording=agent.recorder is not None,
        episode="" if ep is None else str(ep.path),
        rejected_commands=int(agent.rejected_commands),
        controller=agent.gate.controller,
        goal=None if agent.goal is None else agent.goal,
        bumpiness=agent.bumpiness,
        plan_latency=float(agent.plan_latency if agent.mode is Mode.NAVIGATE else 0.0),
        world_seed=int(agent.world_seed),
        episodes=len(agent.episodes),
    )
