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

The parts, each in its own module: this one is the loop, the modes' side
effects and the requests; collect mode's episodes and commands are
:class:`~robot_agent.collection.Collector`'s, navigate mode's plans and
endings :class:`~robot_agent.navigator.Navigator`'s, the episode files
:class:`~robot_agent.recorder.EpisodeRecorder`'s, and the topics, services
and request queue :class:`~robot_agent.bus_adapter.BusAdapter`'s.

Threads: ``step`` and the public request methods (``set_mode``, ``estop``,
...) must run on one thread, the loop's. Requests that arrive over the bus
are queued by the bus thread and answered by the loop at its next tick (a
reply takes at most one tick); teleop commands are queued with their arrival
time on the agent's ``clock``. Tests call ``step`` and the request methods
directly, without any thread.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import json
import logging
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cropnav.planner.labels import BUMP_WINDOW, STAMP_TOLERANCE, window_variance

from .bus_adapter import BusAdapter
from .collection import Collector
from .control import STOP, CommandShaper
from .driver import CameraFrame, Command, Driver, ImuSample, Reading, Termination, VioPose
from .modes import Mode, ModeMachine, NavigationResult, Observation, Planner, validate_goal
from .navigator import Navigator, goal_distance
from .random_commands import RandomCommandConfig
from .recorder import EpisodeRecorder, EpisodeSummary
from .safety import ControlGrant, RateMeter, SensorWatchdog, TeleopGate
from .wire import (
    DEFAULT_ROBOT,
    SERVICES,
    TOPICS,
    Bus,
    Recorder,
    Reply,
    agent_status_message,
    drive_message,
    header,
    identity_proof,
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
    stamp_epoch: float = 0.0  # without wall_stamps: stamps = driver time + this (a run's start, not 1970)
    write_index: bool = False  # keep record_dir/index.json up to date (the live agent)
    request_timeout: float = 10.0  # s a bus request waits for the loop
    robot: str = DEFAULT_ROBOT
    plan_in_background: bool = False  # navigate: plan on a worker thread, the loop never waits (the live agent)
    max_plan_age: float = 1.0  # s: with background planning, an older plan stops the car (fault plan_stale)
    rate_window: float = 2.0  # s over which the status's camera_hz, imu_hz and tick_hz are counted
    # a new world (reset, collect) builds while the loop ticks with the car held still (driver.prepare/ready);
    # else reset blocks until it is built, which then has the CPU (lockstep). run(realtime=True) always does.
    build_in_background: bool = False


@dataclasses.dataclass
class _WorldBuild:
    """A world the driver builds while the loop ticks with the car held still."""

    seed: int
    then: Callable[[], None]  # on the loop's thread, once it is built: the reset (and collect's episode)
    collect: bool  # collect's next episode: dropped when collect mode is left
    faults: list[str] = dataclasses.field(default_factory=list)  # the faults of the tick it was asked in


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
        # The clock of teleop arrivals and the deadman: the driver's by default
        # (lockstep tests); the live agent passes time.monotonic.
        self.clock: Callable[[], float] = clock or (lambda: self.driver.time)
        self.modes = ModeMachine()
        self.shaper = CommandShaper(driver.limits, dt=cfg.dt)
        self.gate = TeleopGate(deadman=cfg.deadman, tick=cfg.dt)
        self.control = ControlGrant(lease=self.gate.lease)  # who holds control over the bus (srv/control)
        self.watchdog = SensorWatchdog(timeout=cfg.sensor_timeout)
        self.files = EpisodeRecorder(
            record_dir=cfg.record_dir,
            robot=cfg.robot,
            dt=cfg.dt,
            keep_index=cfg.write_index,
            index_info={"world_seed": cfg.world_seed},
        )
        self.collector = Collector(
            world_seed=cfg.world_seed,
            episodes_per_world=cfg.episodes_per_world,
            episode_seconds=cfg.episode_seconds,
            commands=cfg.commands,
            command_seed=cfg.command_seed,
            first_episode=cfg.first_episode,
            episodes=cfg.collect_episodes,
            dt=cfg.dt,
        )
        self.navigator = Navigator(
            planner,
            arrival_radius=cfg.arrival_radius,
            time_limit=cfg.navigate_time_limit,
            background=cfg.plan_in_background,
            max_plan_age=cfg.max_plan_age,
        )
        # what the agent delivers, on its clock (wall time live): the status's health figures
        self.rates = {name: RateMeter(window=cfg.rate_window) for name in ("camera", "imu", "tick")}
        self._clock_is_driver = clock is None  # it starts again at each reset
        self.world_seed = int(cfg.world_seed)
        self.goal: np.ndarray | None = None
        self.applied: Command = STOP
        self.faults: list[str] = []
        self.termination: Termination | None = None
        self.last_frame: CameraFrame | None = None
        self.last_pose: VioPose | None = None
        self._imu: collections.deque[ImuSample] = collections.deque()  # the last BUMP_WINDOW s
        self.steps = 0
        self._offset = 0.0
        self._sync_stamps()
        self._status_due = driver.time
        self.watchdog.reset(driver.time)
        # (arrival, teleop message, its wire.Signed: None when handed in within the process)
        self._inbox: collections.deque[tuple[float, Any, Any]] = collections.deque()
        self.record_fault: str | None = None  # why the last recording stopped on its own, until the next one
        self._closed = False
        self._building: _WorldBuild | None = None
        self._background_builds = cfg.build_in_background
        self._bus: BusAdapter | None = None
        if bus is not None:
            self._bus = BusAdapter(
                bus,
                handlers=self._handlers(),
                immediate={SERVICES.IDENTIFY: self._identify},
                on_teleop=self._on_teleop,
                request_timeout=cfg.request_timeout,
            )

    # --- properties -------------------------------------------------------------------

    @property
    def mode(self) -> Mode:
        return self.modes.mode

    @property
    def planner(self) -> Planner | None:
        return self.navigator.planner

    @property
    def navigation(self) -> NavigationResult | None:
        """How the last navigate run ended."""
        return self.navigator.result

    @property
    def plan_latency(self) -> float:
        return self.navigator.plan_latency

    @property
    def planner_errors(self) -> int:
        return self.navigator.planner_errors

    @property
    def plan_age(self) -> float:
        """Seconds since the observation of the plan in force (0 outside navigate)."""
        return self.navigator.plan_age(self.driver.time) if self.mode is Mode.NAVIGATE else 0.0

    @property
    def recorder(self) -> Recorder | None:
        """The open episode file's writer (None: not recording)."""
        return self.files.recorder

    @property
    def recording(self) -> bool:
        return self.files.recorder is not None

    @property
    def episodes(self) -> list[EpisodeSummary]:
        return self.files.episodes

    @property
    def on_episode_end(self) -> Callable[[EpisodeSummary], None] | None:
        return self.files.on_end

    @on_episode_end.setter
    def on_episode_end(self, callback: Callable[[EpisodeSummary], None] | None) -> None:
        self.files.on_end = callback

    @property
    def building_world(self) -> int | None:
        """The seed of the world being built while the car is held still (None: none)."""
        return None if self._building is None else self._building.seed

    @property
    def rejected_commands(self) -> int:
        malformed = self._bus.malformed_teleop if self._bus is not None else 0
        return self.gate.rejected.total + malformed

    @property
    def bumpiness(self) -> float:
        """The bumpiness now, as the labels define it, up to the newest IMU sample."""
        if not self._imu:
            return 0.0
        stamps = np.array([s.stamp for s in self._imu])
        z = np.array([s.linear_acceleration[2] for s in self._imu])
        var, _ = window_variance(stamps, z, stamps[-1:], BUMP_WINDOW)
        return float(var[0])

    # --- the bus ------------------------------------------------------------------------

    def _handlers(self) -> dict[Any, Callable[[Any, Any], Reply]]:
        """The bus's requests, each ``(request, wire.Signed) -> Reply`` on the loop's thread.
        A driving one is obeyed only from the holder of control, or from anyone
        while nobody holds it (:meth:`ControlGrant.judge`)."""

        def driving(name: str, handler: Callable[[Any, Any], Reply]) -> Callable[[Any, Any], Reply]:
            def run(req: Any, signed: Any) -> Reply:
                why = self.control.judge(signed, self.clock())
                if why is not None:
                    log.warning("refused %s: %s", name, why)
                    return Reply.error(why)
                return handler(req, signed)

            return run

        return {
            SERVICES.SET_MODE: driving("set_mode", self._bus_set_mode),
            SERVICES.ESTOP: lambda req, signed: self.estop(),  # anyone may stop the car
            SERVICES.RELEASE: driving("release", lambda req, signed: self.release()),
            SERVICES.GOAL: driving(
                "goal",
                lambda req, signed: self.set_goal(
                    (req.point.x, req.point.y, req.point.z), frame_id=req.header.frame_id
                ),
            ),
            SERVICES.RESET: driving(
                "reset", lambda req, signed: self.reset_world(int(req.world_seed) if req.use_seed else None)
            ),
            SERVICES.RECORDING: driving(
                "recording",
                lambda req, signed: self.start_recording(req.label) if req.start else self.stop_recording(),
            ),
            SERVICES.CONTROL: self._bus_control,
        }

    def _bus_set_mode(self, req: Any, signed: Any) -> Reply:
        # signed (judged the holder's): teleop obeys the holder, whatever client the request names
        return self.set_mode(req.mode, client=self.control.holder if signed.signed else req.client)

    def _bus_control(self, req: Any, signed: Any) -> Reply:
        """srv/control: take (the capability in the reply's data), renew, release."""
        now = self.clock()
        action = str(req.action).strip().lower()
        mine = self.control.by_holder(signed, now)
        if action == "take":
            client = str(req.client).strip()
            if not 1 <= len(client) <= 64 or not client.isprintable():
                return Reply.error("take needs a client name (1-64 printable characters)")
            if self.control.held(now) and not mine:
                return Reply.error(
                    f"control is held by {self.control.holder!r}, which is still active: it must release it first"
                )
            teleop = self.gate.controller
            if not mine and teleop and teleop != self.control.holder and self.gate.held(now):
                return Reply.error(f"teleop control is held by {teleop!r}, which is still sending commands")
            capability = self.control.take(client, now=now)
            if self.modes.mode is Mode.TELEOP and self.gate.controller != client:
                self.modes.force(Mode.IDLE)  # nobody else's commands drive from now on
                self._mode_changed(Mode.TELEOP, "")
            log.info("control taken by %r", client)
            return Reply(True, f"control granted to {client!r}", data=capability)
        if action not in ("renew", "release"):
            return Reply.error(f"unknown control action {action!r}: expected take, renew or release")
        if not mine:
            why = self.control.judge(signed, now) or "renew and release need the holder's capability"
            return Reply.error(why)
        if action == "renew":
            return Reply(True, f"control renewed for {self.control.holder!r}")
        holder = self.control.holder
        self.control.release()
        if self.modes.mode is Mode.TELEOP:  # teleop without its controller: stop
            self.modes.force(Mode.IDLE)
            self._mode_changed(Mode.TELEOP, "")
        log.info("control released by %r", holder)
        return Reply(True, f"control released by {holder!r}")

    def _identify(self, req: Any, signed: Any) -> Reply:  # bus thread: reads nothing the loop writes
        """srv/identify: prove this is the agent (an HMAC of the nonce, robot and
        Zenoh id under the bus secret's key, or this run's agent key)."""
        nonce = str(req.nonce)
        adapter = self._bus
        if adapter is None or not 16 <= len(nonce) <= 128:
            return Reply.error("identify needs a nonce of 16-128 characters")
        robot = self.bus.robot if self.bus is not None else self.config.robot
        proof = identity_proof(adapter.identity_key, nonce=nonce, robot=robot, zid=adapter.zid)
        data = json.dumps({"robot": robot, "zid": adapter.zid, "key": adapter.identity_source, "proof": proof})
        return Reply(True, "identity proof", data=data)

    def _on_teleop(self, message: Any, signed: Any) -> None:  # bus thread
        self._inbox.append((self.clock(), message, signed))

    def offer_teleop(self, message: Any, *, now: float | None = None) -> None:
        """Hand in a received teleop command from within the process (trusted: no
        signature is asked for); it is judged at the next step."""
        self._inbox.append((self.clock() if now is None else now, message, None))

    def _emit(self, topic: Any, message: Any, stamp: float) -> None:
        if self._bus is not None:
            self._bus.publish(topic, message)
        self._write(topic, message, stamp)

    def _write(self, topic: Any, message: Any, stamp: float) -> None:
        try:
            self.files.write(topic, message, stamp)
        except OSError as exc:  # a full disk (ENOSPC), a removed drive: stop recording, keep driving
            self._recording_failed(exc)

    def _recording_failed(self, exc: OSError) -> None:
        """The episode file cannot be written: close what can be closed (the chunks
        already written stay readable, `cropnav logs recover` completes them), say
        why in the faults until the next recording, and leave collect mode, which
        exists to record."""
        rec = self.files.recorder
        self.record_fault = f"recording_failed:{exc.strerror or type(exc).__name__}"
        log.error("recording stopped: cannot write %s: %s", getattr(rec, "path", "?"), exc)
        try:
            self._end_episode("write_error")
        except Exception:  # noqa: BLE001 - its end record may not fit either
            log.exception("could not close the episode file")
            with contextlib.suppress(Exception):
                rec._file.close()  # type: ignore[union-attr]  # release the handle whatever the writer's state
        if self.modes.mode is Mode.COLLECT:
            self.collector.stop()
            self.modes.force(Mode.IDLE)
            self.applied = self.shaper.stop()
            self.driver.send(self.applied)

    def _stamp(self, t: float) -> float:
        return max(0.0, t + self._offset)

    def _sync_stamps(self) -> None:
        self._offset = time.time() - self.driver.time if self.config.wall_stamps else self.config.stamp_epoch

    # --- requests (loop thread) ---------------------------------------------------------

    def set_mode(self, mode: str | Mode, *, client: str = "") -> Reply:
        old = self.modes.mode
        reply = self.modes.request(
            mode,
            client=client,
            planner=self.planner,
            has_goal=self.goal is not None,
            controller_active=self.gate.held(self.clock()),
            # a driver that cannot reset (a real robot) says why it cannot start collect episodes
            can_collect=self.config.record_dir is not None and not getattr(self.driver, "cannot_collect", ""),
            collect_problem=getattr(self.driver, "cannot_collect", "")
            or "no record directory is configured (--record-dir)",
        )
        if reply.ok:
            self.navigator.fault = None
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
            self.collector.stop()
            if self._building is not None and self._building.collect:
                self._building = None  # the driver may finish it: a later reset to it is quick
        if new is Mode.COLLECT and old is not Mode.COLLECT:
            self.record_fault = None
            if self.recording:
                self._end_episode("collect_started")
        if new is Mode.NAVIGATE and old is not Mode.NAVIGATE:
            self.navigator.begin(self.driver.time)
        if old is Mode.NAVIGATE and new is not Mode.NAVIGATE and self.navigation is None:
            outcome = "estop" if new is Mode.ESTOP else "cancelled"
            self._finish_navigation(outcome, False, f"{outcome}: mode changed to {new.value}")
        if new in (Mode.IDLE, Mode.ESTOP):
            # stop now, not at the next tick (we are between ticks, on the loop's thread)
            self.applied = self.shaper.stop()
            self.driver.send(self.applied)

    def set_goal(self, point: Sequence[float], *, frame_id: str = "odom") -> Reply:
        goal, reply = validate_goal(
            point, frame_id=frame_id, pose=self.last_pose, max_distance=self.config.max_goal_distance
        )
        if goal is not None:
            self.goal = goal
            self.navigator.fault = None
            self.navigator.plan_due = self.driver.time  # replan at once towards the new goal
        log.info("goal: %s", reply.message)
        return reply

    def reset_world(self, seed: int | None = None) -> Reply:
        """Reset the world (a new one for ``seed``). In collect mode this ends the
        running episode and starts the next, with its own seed."""
        if self.modes.mode is Mode.COLLECT:
            if self.files.episode is not None:
                self._end_episode("world_reset")
                self._next_collect_episode()
            return Reply(True, f"collect: episode ended, next one in world {self.world_seed}")
        if seed is not None and self._build_first(int(seed)):
            seed = int(seed)
            self._building = _WorldBuild(seed=seed, then=lambda: self._log_reset(self._reset_now(seed)), collect=False)
            return Reply(True, f"building world {seed}: the car is held still until it is swapped in")
        self._building = None  # this reset replaces one still building
        return self._reset_now(seed)

    def _build_first(self, seed: int) -> bool:
        """Whether the reset to world ``seed`` waits, ticking, for the driver to
        build it (``prepare``/``ready``), instead of blocking the loop in ``reset``."""
        prepare, ready = getattr(self.driver, "prepare", None), getattr(self.driver, "ready", None)
        if not (self._background_builds and callable(prepare) and callable(ready)) or ready(seed):
            return False
        prepare(seed)
        return True

    def _log_reset(self, reply: Reply) -> None:
        (log.info if reply.ok else log.error)("deferred reset: %s", reply.message)

    def _reset_now(self, seed: int | None) -> Reply:
        recording = self.files.episode
        if recording is not None:
            self._end_episode("world_reset")
        try:
            self._reset_driver(seed)
        except Exception as exc:  # noqa: BLE001 - a driver that cannot reset says why
            log.exception("world reset failed")
            return Reply.error(f"reset failed: {exc}")
        if recording is not None:  # one world per file: go on recording in a new one
            self._open_recording(kind="recording", label=recording.label)
        return Reply(True, f"world reset (seed {self.world_seed})")

    def start_recording(self, label: str = "") -> Reply:
        if self.modes.mode is Mode.COLLECT:
            return Reply.error("collect mode records its own episodes")
        if self.config.record_dir is None:
            return Reply.error("no record directory is configured (--record-dir)")
        if self.recorder is not None:
            return Reply.error(f"already recording to {self.recorder.path}")
        self.record_fault = None
        try:
            path = self._open_recording(kind="recording", label=label)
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
        if self.navigator.background:  # a plan the old planner is computing is not this one's
            self.navigator.forget(self.driver.time)
        self.navigator.planner = planner

    # --- episodes and resets ------------------------------------------------------------

    def _reset_driver(self, seed: int | None) -> None:
        self.driver.reset(seed=seed)
        if seed is not None:
            self.world_seed = int(seed)
        self.shaper.reset()
        self.applied = STOP
        self.termination = None
        self.last_frame = self.last_pose = None
        self._imu.clear()
        self.navigator.forget(self.driver.time)
        self.watchdog.reset(self.driver.time)
        self._sync_stamps()
        self._status_due = self.driver.time
        if self._clock_is_driver:  # rates counted on the clock before it went back would be wrong
            self.rates = {name: RateMeter(window=self.config.rate_window) for name in self.rates}

    def _open_recording(self, *, kind: str, label: str, index: int | None = None) -> Path:
        return self.files.open(
            kind=kind,
            mode=self.modes.mode.value,
            label=label,
            world_seed=self.world_seed,
            driver=self.driver.name,
            start=self.driver.time,
            index=index,
        )

    def _end_episode(self, ended_by: str) -> EpisodeSummary | None:
        # the termination parameters that matter to the data set builder, where the
        # driver has them (the simulator's continue_after, termination_seen)
        params = getattr(self.driver, "term_params", None)
        seen_fn = getattr(self.driver, "termination_seen", None)
        seen = seen_fn() if callable(seen_fn) else None
        return self.files.close(
            ended_by,
            now=self.driver.time,
            stamp_offset=self._offset,
            continue_after=float(getattr(params, "continue_after", 0.0) or 0.0),
            termination_seen=None if seen is None else (getattr(seen[0], "value", str(seen[0])), float(seen[1])),
        )

    def _swap_built_world(self) -> None:
        build, self._building = self._building, None
        assert build is not None
        try:
            build.then()
        except OSError as exc:  # no room for the episode's file
            self._recording_failed(exc)
            return
        if build.collect:
            # what a lockstep reset at the end of the episode's last tick gives, however
            # many ticks the build took: that tick's faults, the status at the new world's time 0
            self.faults = build.faults
            if self.driver.time >= self._status_due - EPS:
                self._status_due = self.driver.time + self.config.status_period
                s = self._stamp(self.driver.time)
                self._emit(TOPICS.STATUS, status_message(self, s), s)

    def _begin_collect_episode(self) -> None:
        upcoming = self.collector.peek(current_world=self.world_seed)
        if not upcoming.same_world and self._build_first(upcoming.world_seed):
            self._building = _WorldBuild(
                seed=upcoming.world_seed, then=self._begin_collect_episode, collect=True, faults=list(self.faults)
            )
            return
        ep = self.collector.begin(current_world=self.world_seed, limits=self.driver.limits)
        # the next episode in the same world: back to the start pose (fast, and
        # the sim draws fresh sensor noise); a new world: build it for its seed
        self._reset_driver(None if ep.same_world else ep.world_seed)
        self._open_recording(kind="collect", label=ep.label, index=ep.index)
        # the world after this one builds while this episode runs (its data do not depend on it)
        after, prepare = self.collector.next_world(), getattr(self.driver, "prepare", None)
        if after is not None and after != self.world_seed and callable(prepare):
            prepare(after)

    def _next_collect_episode(self) -> None:
        if self.collector.done:
            log.info("collect: all episodes done, idle")
            self.modes.force(Mode.IDLE)
            self.collector.stop()
            self.applied = self.shaper.stop()
            self.driver.send(self.applied)
            return
        self._begin_collect_episode()

    # --- the tick ---------------------------------------------------------------------

    def step(self) -> Command:
        """One control tick; returns the command applied during it."""
        cfg = self.config
        if self._bus is not None:
            self._bus.drain()
        if self._building is not None and self.driver.ready(self._building.seed):
            self._swap_built_world()  # before this tick counts: it is the new world's first
        now = self.clock()
        self.rates["tick"].add(now)
        while self._inbox:
            arrived, message, signed = self._inbox.popleft()
            why = None if signed is None else self.control.judge(signed, arrived)
            if why is not None:  # over the bus, while a controller holds control: not its
                self.gate.rejected.add("unsigned", why)
            else:
                self.gate.offer(message, now=arrived)
            if getattr(message, "__msgtype__", None) == TOPICS.CMD_TELEOP.typename:
                self._write(TOPICS.CMD_TELEOP, message, self._stamp(self.driver.time))
        try:
            if self.modes.mode is Mode.COLLECT and self.files.episode is None and self._building is None:
                self._begin_collect_episode()
        except OSError as exc:  # no room for a new file
            self._recording_failed(exc)
        t = self.driver.time
        faults: list[str] = []
        if self._building is not None:  # held still in the old world until the new one is swapped in
            faults.append("building_world")
            target = None
        else:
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
        building = "building_world" if self._building is not None else None  # one that began in this tick too
        for fault in (self.navigator.fault, self.record_fault, building):
            if fault is not None and fault not in faults:
                faults.append(fault)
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
            return self.collector.command(self.last_pose)
        if mode is Mode.NAVIGATE:
            stale = bool(self.watchdog.stale(t, ahead=self.config.dt))
            return self.navigator.command(
                t,
                stale=stale,
                has_goal=self.goal is not None,
                observe=lambda: self._observation(t),
                faults=faults,
                publish=self._publish_plan,
            )
        return None  # idle, estop

    def _observation(self, t: float) -> Observation:
        assert self.goal is not None
        return Observation(
            stamp=t,
            frame=self.last_frame,
            pose=self.last_pose,
            imu=tuple(self._imu),
            goal=self.goal.copy(),
            last_command=self.applied,
            limits=self.driver.limits,
            camera=self.driver.camera,
        )

    def _publish_plan(self, message: Any, t: float) -> None:
        h = getattr(message, "header", None)
        if h is not None and self._offset:  # the planner stamps driver time; the wire carries ours
            message = dataclasses.replace(message, header=header(self._stamp(t), h.frame_id))
        self._emit(TOPICS.PLAN, message, self._stamp(t))

    def _ingest(self, readings: list[Reading]) -> None:
        if self._bus is not None or self.recording:  # nobody listens otherwise (lockstep evaluation)
            shifted = (
                [dataclasses.replace(r, stamp=self._stamp(r.stamp)) for r in readings] if self._offset else readings
            )
            for topic, message in reading_messages(shifted, self.driver.camera):
                self._emit(topic, message, _msg_stamp(message))
        now = self.clock()
        for r in readings:  # our own state stays on the driver's clock
            if isinstance(r, CameraFrame):
                self.last_frame = r
                self.watchdog.saw("camera", r.stamp)
                self.files.saw_frame()
                self.rates["camera"].add(now)
            elif isinstance(r, ImuSample):
                self._imu.append(r)
                self.rates["imu"].add(now)
            elif isinstance(r, VioPose):
                self.last_pose = r
                self.watchdog.saw("odom", r.stamp)
                self.collector.saw_pose(r)
        if self._imu:  # keep the bumpiness window (planner.labels.window_variance's edge rule)
            start = self._imu[-1].stamp - BUMP_WINDOW + STAMP_TOLERANCE
            while self._imu and self._imu[0].stamp <= start:
                self._imu.popleft()

    def _after_advance(self, t: float) -> None:
        mode = self.modes.mode
        if mode is Mode.COLLECT and self.files.episode is not None:
            ended = self.collector.ended_by(termination=self.termination, elapsed=t - self.files.episode.start)
            if ended is not None:
                self._end_episode(ended)
                self._next_collect_episode()
        elif mode is Mode.NAVIGATE:
            end = self.navigator.ended(t, termination=self.termination, goal=self.goal, pose=self.last_pose)
            if end is not None:
                self._end_navigation(*end)
                if end[1]:
                    self.goal = None

    def _finish_navigation(self, outcome: str, success: bool, reason: str) -> None:
        self.navigator.finish(
            outcome, success, reason, t=self.driver.time, distance=goal_distance(self.goal, self.last_pose)
        )
        # an operator's (or the evaluation's) mode change is no failure: it is not warned about
        (log.info if success or outcome == "cancelled" else log.warning)("navigate ended: %s", reason)

    def _end_navigation(self, outcome: str, success: bool, reason: str) -> None:
        """Agent-driven end of navigate: record how, stop, idle."""
        self._finish_navigation(outcome, success, reason)
        self.modes.force(Mode.IDLE)
        self._mode_changed(Mode.NAVIGATE, "")
        if not success:
            self.navigator.fault = f"navigate_failed:{outcome}"
            if self.navigator.fault not in self.faults:
                self.faults.append(self.navigator.fault)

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
        if self._bus is not None:
            self._bus.loop_thread = threading.get_ident()
            self._bus.accepting = not self._closed
        start_steps = self.steps
        deadline = time.monotonic()
        background = self._background_builds
        self._background_builds = background or realtime  # a paced loop must not stop for a world build
        if self._background_builds:
            self.warm_up()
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
            self._background_builds = background
            if self._bus is not None:
                self._bus.accepting = False  # later requests get an error, not a race with close()
                self._bus.loop_thread = None
                self._bus.drain()

    def warm_up(self) -> None:
        """Before ticking with background world builds: let the driver make now
        what a build would otherwise make under the loop's feet (the sim's
        spare renderer context, ``SimDriver.warm_up``)."""
        warm = getattr(self.driver, "warm_up", None)
        if callable(warm):
            warm()

    def close(self) -> None:
        """Stop the car, close the episode file, withdraw from the bus."""
        if self._closed:
            return
        self._closed = True
        if self._bus is not None:
            self._bus.accepting = False
        try:
            self.applied = self.shaper.stop()
            self.driver.send(self.applied)
        except Exception:  # noqa: BLE001 - a dead driver must not keep the file open
            log.exception("could not stop the driver")
        self.navigator.close()
        self._end_episode("shutdown")
        if self._bus is not None:
            self._bus.close()


def _msg_stamp(message: Any) -> float:
    h = getattr(message, "header", None)
    if h is None:  # TFMessage: the first transform's header
        h = message.transforms[0].header
    return h.stamp.sec + h.stamp.nanosec * 1e-9


def status_message(agent: Agent, t: float) -> Any:
    """The cropnav_msgs/msg/AgentStatus of ``agent`` at stamp ``t``."""
    now = agent.clock()
    pose = agent.last_pose
    ep = agent.files.episode
    return agent_status_message(
        t=t,
        robot=agent.config.robot,
        mode=agent.mode.value,
        speed=float(0.0 if pose is None else pose.linear_velocity[0]),
        position=(0.0, 0.0, 0.0) if pose is None else pose.position,
        orientation=(0.0, 0.0, 0.0, 1.0) if pose is None else pose.orientation,
        command=agent.applied,
        faults=list(agent.faults),
        recording=agent.recording,
        episode="" if ep is None else str(ep.path),
        rejected_commands=int(agent.rejected_commands),
        controller=agent.gate.controller,
        goal=None if agent.goal is None else agent.goal,
        bumpiness=agent.bumpiness,
        plan_latency=float(agent.plan_latency if agent.mode is Mode.NAVIGATE else 0.0),
        world_seed=int(agent.world_seed),
        episodes=len(agent.episodes),
        camera_hz=agent.rates["camera"].rate(now),
        imu_hz=agent.rates["imu"].rate(now),
        tick_hz=agent.rates["tick"].rate(now),
        plan_age=agent.plan_age,
    )
