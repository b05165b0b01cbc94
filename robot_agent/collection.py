"""Collect mode in the agent's loop: which episode comes next, in which world, and its commands.

Episode ``i`` runs in world ``world_seed + i // episodes_per_world``; the
next episode in the same world starts from the start pose (the driver
resets without a seed), a new world is built for its seed. Each episode's
random commands (:mod:`robot_agent.random_commands`) are seeded by
``(command seed, i)`` and guarded by the heading at the episode's start. An
episode ends at the driver's termination or after ``episode_seconds``.

:class:`Collector` only decides; the agent resets the driver, opens and
closes the episode files (:mod:`robot_agent.recorder`) and goes idle when
the collector is done. ``cropnav collect`` (:mod:`robot_agent.collect`)
runs agents in collect mode without a bus.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cropnav.planner.geometry import yaw_of_quat

from .driver import Command, CommandLimits, Termination, VioPose
from .random_commands import RandomCommandConfig, RandomCommands

__all__ = ["Collector", "CollectEpisode"]

EPS = 1e-6


@dataclasses.dataclass(frozen=True, kw_only=True)
class CollectEpisode:
    """The episode to start: its index, its world, and whether that world is already built."""

    index: int
    world_seed: int
    same_world: bool  # the previous episode ran in this world: back to the start pose

    @property
    def label(self) -> str:
        return f"episode {self.index}"


class Collector:
    """The state of collect mode between and during its episodes."""

    def __init__(
        self,
        *,
        world_seed: int,
        episodes_per_world: int,
        episode_seconds: float,
        commands: RandomCommandConfig,
        command_seed: int | None,
        first_episode: int = 0,
        episodes: int | None = None,
        dt: float = 0.1,
    ):
        self.world_seed = int(world_seed)
        self.episodes_per_world = max(1, int(episodes_per_world))
        self.episode_seconds = float(episode_seconds)
        self.commands = commands
        self.command_seed = self.world_seed if command_seed is None else int(command_seed)
        self.dt = dt
        self.next = int(first_episode)  # index of the next episode
        self.left: int | None = episodes  # episodes still to run (None: forever)
        self._random: RandomCommands | None = None
        self._yaw0: float | None = None  # heading at the episode's start (heading guard)
        self._last: int | None = None  # index of the last episode begun

    @property
    def done(self) -> bool:
        return self.left is not None and self.left <= 0

    @property
    def running(self) -> bool:
        return self._random is not None

    def schedule(self, index: int, *, count: int | None) -> None:
        """Run ``count`` episodes from ``index`` on (None: forever)."""
        self.next, self.left = int(index), count

    def world_seed_for(self, index: int) -> int:
        """The world of episode ``index``."""
        return self.world_seed + index // self.episodes_per_world

    def peek(self, *, current_world: int) -> CollectEpisode:
        """The episode :meth:`begin` would take now, without taking it (the agent
        first has its world built when it is a new one)."""
        i = self.next
        seed = self.world_seed_for(i)
        same_world = self._last == i - 1 and i % self.episodes_per_world != 0 and current_world == seed
        return CollectEpisode(index=i, world_seed=seed, same_world=same_world)

    def next_world(self) -> int | None:
        """The world that the schedule builds next after the running episode's, if
        it runs one (None: the schedule ends first): what to prepare meanwhile."""
        if self._last is None:
            return None
        k = self.episodes_per_world
        j = max(self.next, (self._last // k + 1) * k)  # the first episode to come in another world
        if self.left is not None and j - self.next >= self.left:
            return None
        return self.world_seed_for(j)

    def begin(self, *, current_world: int, limits: CommandLimits) -> CollectEpisode:
        """Take the next episode; ``current_world``: the world the driver is in now."""
        episode = self.peek(current_world=current_world)
        i = episode.index
        self.next += 1
        if self.left is not None:
            self.left -= 1
        self._last = i
        self._yaw0 = None
        self._random = RandomCommands(
            limits, self.commands, seed=np.random.SeedSequence([self.command_seed, i]), dt=self.dt
        )
        return episode

    def stop(self) -> None:
        """Collect mode left: no commands until the next :meth:`begin`."""
        self._random = None

    def saw_pose(self, pose: VioPose) -> None:
        if self._yaw0 is None and self._random is not None:
            self._yaw0 = yaw_of_quat(pose.orientation)

    def command(self, pose: VioPose | None) -> Command | None:
        """This tick's random command (None: stop), steered back towards the start heading."""
        if self._random is None:
            return None
        error = None
        if pose is not None and self._yaw0 is not None:
            error = yaw_of_quat(pose.orientation) - self._yaw0
        return self._random.next(error)

    def ended_by(self, *, termination: Termination | None, elapsed: float) -> str | None:
        """Why the running episode ends now (None: it goes on)."""
        if termination is not None:
            return termination.value
        if elapsed >= self.episode_seconds - EPS:
            return "time_limit"
        return None
