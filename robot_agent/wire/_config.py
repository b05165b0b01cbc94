"""The one place that builds Zenoh configurations.

Zenoh's defaults scout by UDP multicast and listen on every interface. Every
session this project opens is built here instead: multicast scouting and
gossip off, and only the tcp endpoints given, loopback by default.
"""

from __future__ import annotations

import json
from collections.abc import Sequence

import zenoh

__all__ = ["DEFAULT_ENDPOINT", "zenoh_config", "config_dict", "open_session"]

# Where the agent listens and everything else connects, unless told otherwise.
# Not 7447: that is rmw_zenohd's default port, so a ROS 2 graph and the agent can share a machine.
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7448"


def config_dict(
    *,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
) -> dict:
    """The configuration as a plain dict (what tests inspect).

    ``listen`` and ``connect`` are Zenoh endpoints such as
    ``tcp/127.0.0.1:7448``. Nothing is listened on or connected to that is not
    named; a session with neither is isolated (useful within one process).
    """
    for endpoint in (*listen, *connect):
        if not isinstance(endpoint, str) or "/" not in endpoint:
            raise ValueError(f"not a Zenoh endpoint: {endpoint!r} (expected e.g. {DEFAULT_ENDPOINT})")
    return {
        "mode": "peer",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": list(connect)},
        "scouting": {
            "multicast": {"enabled": False},
            "gossip": {"enabled": False},
        },
    }


def zenoh_config(
    *,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
) -> zenoh.Config:
    return zenoh.Config.from_json5(json.dumps(config_dict(listen=listen, connect=connect)))


def open_session(*, listen: Sequence[str] = (), connect: Sequence[str] = ()) -> zenoh.Session:
    return zenoh.open(zenoh_config(listen=listen, connect=connect))
