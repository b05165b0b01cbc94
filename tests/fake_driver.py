"""A kinematic point car behind the Driver interface, for the agent's tests.

Camera frames at 10 Hz (a small image), IMU at 100 Hz, VIO poses at 30 Hz,
on an integer-millisecond clock so that rates are exact. The car follows the
commanded speed at once and turns like a bicycle. Options make it report a
termination after some seconds, or drop its camera.
"""

from __future__ import annotations

import math

import numpy as np

from cropnav.robot_agent.driver import (
    CameraFrame,
    CameraModel,
    Command,
    CommandLimits,
    Driver,
    ImuSample,
    Reading,
    Termination,
    VioPose,
)

LIMITS = CommandLimits(max_speed=3.0, min_speed=-1.0, max_steering=0.5, max_accel=2.0, max_steering_rate=2.0)


def small_camera(width: int = 64, height: int = 36) -> CameraModel:
    T = np.eye(4)
    T[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=float)
    T[:3, 3] = [0.2, 0.0, 0.45]
    return CameraModel(width=width, height=height, fx=40.0, fy=40.0, cx=width / 2, cy=height / 2, T_base_camera=T)


class FakeDriver(Driver):
    name = "fake"

    def __init__(
        self,
        *,
        world_seed: int = 0,
        appearance=None,
        realtime: bool = False,
        render: bool = True,
        course_params=None,
        terminate_after: float | None = None,
        termination: Termination = Termination.STUCK,
        wheelbase: float = 0.5,
    ):
        self.limits = LIMITS
        self.camera = small_camera()
        self.render = render
        self.terminate_after = terminate_after
        self.termination_kind = termination
        self.wheelbase = wheelbase
        self.camera_on = True
        self.sent: list[tuple[float, Command]] = []  # (time, command) as the agent sent them
        self.resets: list[int | None] = []
        self.closed = False
        self._seed = world_seed
        self._reset_state(world_seed)

    def _reset_state(self, seed: int) -> None:
        self._ms = 0
        self.x = self.y = self.yaw = 0.0
        self.v = 0.0
        self.command = Command(speed=0.0, steering=0.0)
        rng = np.random.default_rng(seed)
        self._rgb = rng.integers(0, 255, (self.camera.height, self.camera.width, 3), dtype=np.uint8)
        self._depth = rng.uniform(0.5, 10.0, (self.camera.height, self.camera.width)).astype(np.float32)
        self._rng = rng

    @property
    def time(self) -> float:
        return self._ms / 1000.0

    def reset(self, *, seed: int | None = None) -> None:
        self.resets.append(seed)
        if seed is not None:
            self._seed = seed
        self._reset_state(self._seed)

    def send(self, command: Command) -> None:
        if not (math.isfinite(command.speed) and math.isfinite(command.steering)):
            raise AssertionError(f"a non-finite command reached the driver: {command}")
        self.command = command
        self.sent.append((self.time, command))

    def advance(self, seconds: float) -> list[Reading]:
        out: list[Reading] = []
        end = self._ms + int(round(seconds * 1000))
        while self._ms < end:
            self._ms += 10  # 100 Hz physics and IMU
            dt = 0.01
            self.v = self.command.speed
            yaw_rate = self.v / self.wheelbase * math.tan(self.command.steering)
            self.yaw += yaw_rate * dt
            self.x += self.v * math.cos(self.yaw) * dt
            self.y += self.v * math.sin(self.yaw) * dt
            t = self.time
            out.append(
                ImuSample(
                    stamp=t,
                    linear_acceleration=np.array([0.0, self.v * yaw_rate, 9.81 + 0.05 * self._rng.standard_normal()]),
                    angular_velocity=np.array([0.0, 0.0, yaw_rate]),
                )
            )
            if self._ms % 100 == 0 and self.camera_on and self.render:
                out.append(CameraFrame(stamp=t, rgb=self._rgb, depth=self._depth))
            # 30 Hz (every 30, 30, 40 ms: the 10 ms ticks 0, 3, 6 of each 100 ms)
            if (self._ms // 10) % 10 in (0, 3, 6):
                out.append(
                    VioPose(
                        stamp=t,
                        position=np.array([self.x, self.y, 0.0]),
                        orientation=np.array([0.0, 0.0, math.sin(self.yaw / 2), math.cos(self.yaw / 2)]),
                        linear_velocity=np.array([self.v, 0.0, 0.0]),
                        angular_velocity=np.array([0.0, 0.0, yaw_rate]),
                    )
                )
        out.sort(key=lambda r: r.stamp)
        return out

    def termination(self) -> Termination | None:
        if self.terminate_after is not None and self.time >= self.terminate_after - 1e-9:
            return self.termination_kind
        return None

    def close(self) -> None:
        self.closed = True


class StuckAfterOneSecond(FakeDriver):
    """Reports 'stuck' one second after every reset (for collection across resets)."""

    def __init__(self, **kw):
        super().__init__(terminate_after=1.0, **kw)
