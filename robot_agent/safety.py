"""Safety rules: the teleop deadman, who may drive, and stale sensors.

Pure and thread-free: every method takes ``now`` (seconds on whatever clock
the caller uses consistently) so that tests step time by hand.

Teleop rules (:class:`TeleopGate`):

- Only the client that holds control (the one whose request put the agent in
  teleop) is obeyed; a command from anyone else is rejected and counted.
- Each command carries a sequence number; one that is not greater than the
  last accepted one from the same client (a repeat, or an old one arriving
  late) is rejected and counted. Granting control resets the client's count,
  so a restarted tool may start again from 0.
- Malformed (fields missing or not numbers) and non-finite (NaN, inf)
  commands are rejected and counted. A rejected command never refreshes the
  deadman.
- Deadman: the last accepted command is used only while it is fresh. At a
  tick at time ``now`` that lasts ``tick`` seconds, it is used only if
  ``now + tick - received <= deadman``: it never stays applied past
  ``deadman`` seconds after it arrived, whatever the phase between commands
  and ticks. With no fresh command the car is stopped.
- One controller per agent (:meth:`TeleopGate.held`): after a grant, control
  stays with its client while it is active, i.e. until ``lease`` seconds
  (5 s) pass with no accepted command from it (or since the grant); until
  then no other client may take over, however many dashboards ask. A
  dashboard keeps an idle holder's control with a zero command every few
  seconds, and gives it up by asking for another mode.

Control over the bus (:class:`ControlGrant`, ``srv/control``):

- A client takes control and gets a capability (unguessable, sent only in
  that reply). While it holds control, every driving message (mode, goal,
  reset, recording, release of the e-stop, teleop) must carry its signature
  (``wire.Signed``): anything unsigned, signed with another capability, or
  replayed (a counter not above the last one on that key) is refused.
  E-stop needs no capability.
- It holds control while active: until ``lease`` seconds pass with no
  signed message from it. Until then nobody else may take control, however
  many dashboards ask; a new take voids the old capability.
- While nobody holds control, unsigned requests are obeyed (scripts, the
  evaluation, ROS 2 tools), but teleop over the bus still needs a
  capability: the mode's own rules (above) then apply to in-process callers.

Stale sensors (:class:`SensorWatchdog`): a stream with no reading for more
than ``timeout`` seconds is stale. The agent stops the car in navigate at the
first tick that would end more than ``timeout`` after the last camera frame
(or odometry pose), and holds it stopped until fresh readings come.
"""

from __future__ import annotations

import collections
import logging
from typing import Any

from .control import CommandError, validate_command
from .driver import Command
from .wire import INVALID_CAPABILITY, new_capability

__all__ = ["RejectCounter", "TeleopGate", "ControlGrant", "SensorWatchdog", "RateMeter", "REASONS", "CONTROL_LEASE"]

log = logging.getLogger(__name__)

EPS = 1e-6
CONTROL_LEASE = 5.0  # s: a controller this quiet may be taken over

#: Why a teleop command was rejected.
REASONS = {
    "malformed": "fields missing or not numbers",
    "non_finite": "NaN or infinite speed or steering",
    "old_seq": "sequence number not greater than the last accepted one",
    "not_controller": "sent by a client that does not hold control",
    "not_teleop": "the agent is not in teleop mode",
    "undecodable": "payload that did not decode as a TeleopCommand",
    "unsigned": "no signature, or a wrong one, while a controller holds control (srv/control)",
}


class RejectCounter:
    """Counts rejected commands by reason; logs the first few of each."""

    def __init__(self) -> None:
        self.by_reason: collections.Counter[str] = collections.Counter()

    def add(self, reason: str, detail: str = "") -> None:
        self.by_reason[reason] += 1
        n = self.by_reason[reason]
        if n <= 5 or n % 1000 == 0:
            log.warning("rejected a command (%s, %d so far)%s", reason, n, f": {detail}" if detail else "")

    @property
    def total(self) -> int:
        return sum(self.by_reason.values())


class TeleopGate:
    """Decides which teleop commands are obeyed, and for how long."""

    def __init__(self, *, deadman: float = 0.5, tick: float = 0.1, lease: float = CONTROL_LEASE):
        if deadman <= 0:
            raise ValueError(f"the deadman timeout must be positive, got {deadman}")
        self.deadman = deadman
        self.tick = tick
        self.lease = lease
        self._granted: float | None = None
        self.controller = ""
        self.rejected = RejectCounter()
        self._last_seq: dict[str, int] = {}
        self._command: Command | None = None
        self._received: float | None = None

    def grant(self, client: str, *, now: float | None = None) -> None:
        """``client`` holds control from now on; no command is in force yet."""
        self.controller = client
        self._granted = now
        self._last_seq.pop(client, None)
        self._command = None
        self._received = None

    def revoke(self) -> None:
        self.controller = ""
        self._granted = None
        self._command = None
        self._received = None

    def offer(self, message: Any, *, now: float) -> str | None:
        """Consider a cropnav_msgs/msg/TeleopCommand received at ``now``.
        Returns None if accepted, else the reason it was rejected (counted)."""
        try:
            client = message.client
            seq = message.seq
            speed, steering = message.drive.speed, message.drive.steering_angle
            if not isinstance(client, str) or isinstance(seq, bool) or not isinstance(seq, int):
                raise TypeError(f"client {client!r} / seq {seq!r}")
        except (AttributeError, TypeError) as exc:
            return self._reject("malformed", str(exc))
        if not self.controller:
            return self._reject("not_teleop", f"from {client!r}")
        if client != self.controller:
            return self._reject("not_controller", f"from {client!r}, control is with {self.controller!r}")
        try:
            command = validate_command(speed, steering)
        except CommandError as exc:
            return self._reject(exc.reason, f"from {client!r}: {exc}")
        last = self._last_seq.get(client)
        if last is not None and seq <= last:
            return self._reject("old_seq", f"seq {seq} from {client!r} after {last}")
        self._last_seq[client] = seq
        self._command = command
        self._received = now
        return None

    def _reject(self, reason: str, detail: str) -> str:
        self.rejected.add(reason, detail)
        return reason

    def active(self, now: float) -> bool:
        """Whether the last accepted command may still be applied for a tick."""
        return self._received is not None and now + self.tick - self._received <= self.deadman + EPS

    def held(self, now: float) -> bool:
        """Whether the controller is still active: a command accepted from it, or
        its grant, less than ``lease`` seconds ago (another client may not take over)."""
        if not self.controller:
            return False
        last = max(t for t in (self._received, self._granted, -float("inf")) if t is not None)
        return now - last < self.lease or self.active(now)

    def command(self, now: float) -> Command | None:
        """The command to apply during the tick starting at ``now``; None = stop."""
        return self._command if self.active(now) else None

    @property
    def last_received(self) -> float | None:
        return self._received


class ControlGrant:
    """Who holds control of the agent over the bus, proven by a capability."""

    def __init__(self, *, lease: float = CONTROL_LEASE):
        self.lease = lease
        self.holder = ""  # the holder's client id (public); "" when nobody took control
        self._capability: str | None = None
        self._active = -float("inf")
        self._counters: dict[str, int] = {}

    def held(self, now: float) -> bool:
        """Whether a holder was active less than ``lease`` seconds ago (nobody else may take over)."""
        return bool(self.holder) and now - self._active < self.lease

    def by_holder(self, signed: Any, now: float) -> bool:
        """Whether ``signed`` (a ``wire.Signed``) is the holder's: its capability's
        signature, with a counter above the last on its key. Refreshes the lease."""
        if self._capability is None or signed is None or not signed.valid_for(self._capability):
            return False
        last = self._counters.get(signed.key)
        if last is not None and signed.counter <= last:
            return False  # a replay, or an old message arriving late
        self._counters[signed.key] = signed.counter
        self._active = now
        return True

    def judge(self, signed: Any, now: float) -> str | None:
        """None if a driving message may be obeyed, else why not. Signed by the
        holder: yes. Unsigned while nobody holds control: yes. Else: no."""
        if self.by_holder(signed, now):
            return None
        if signed is not None and signed.signed:
            return f"{INVALID_CAPABILITY}: control was released, taken by another, or the agent restarted"
        if self.held(now):
            return f"control is held by {self.holder!r}: take control first (srv/control)"
        return None

    def take(self, client: str, *, now: float) -> str:
        """``client`` holds control from now on; returns its new capability (the old one is void)."""
        self.holder = client
        self._capability = new_capability()
        self._counters.clear()
        self._active = now
        return self._capability

    def release(self) -> None:
        self.holder = ""
        self._capability = None
        self._counters.clear()
        self._active = -float("inf")


class SensorWatchdog:
    """When each sensor stream last delivered, and whether it is stale."""

    def __init__(self, *, timeout: float = 0.5, streams: tuple[str, ...] = ("camera", "odom")):
        self.timeout = timeout
        self._last: dict[str, float | None] = {name: None for name in streams}
        self._since = 0.0

    def reset(self, now: float) -> None:
        """Start counting from ``now`` (a stream is stale only ``timeout`` later)."""
        self._since = now
        for name in self._last:
            self._last[name] = None

    def saw(self, stream: str, stamp: float) -> None:
        prev = self._last.get(stream)
        self._last[stream] = stamp if prev is None else max(prev, stamp)

    def age(self, stream: str, now: float) -> float:
        last = self._last.get(stream)
        return now - (self._since if last is None else last)

    def stale(self, now: float, *, ahead: float = 0.0) -> list[str]:
        """Names of the streams that are stale at ``now``, or will be within
        ``ahead`` seconds (the tick about to start: nothing may drive on a
        reading older than ``timeout``)."""
        return [name for name in self._last if self.age(name, now) + ahead > self.timeout + EPS]


class RateMeter:
    """Events per second over the last ``window`` seconds (a sensor's or the loop's rate).

    Before a whole window has passed, the rate is over the time since the first event."""

    def __init__(self, *, window: float = 2.0):
        self.window = window
        self._times: collections.deque[float] = collections.deque()
        self._first: float | None = None

    def add(self, now: float) -> None:
        if self._first is None:
            self._first = now
        self._times.append(now)
        self._trim(now)

    def _trim(self, now: float) -> None:
        while self._times and self._times[0] <= now - self.window:
            self._times.popleft()

    def rate(self, now: float) -> float:
        self._trim(now)
        if self._first is None:
            return 0.0
        span = min(self.window, now - self._first)
        return len(self._times) / span if span > EPS else 0.0
