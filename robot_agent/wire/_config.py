"""The one place that builds Zenoh configurations.

Zenoh's defaults scout by UDP multicast and listen on every interface. Every
session this project opens is built here instead: multicast scouting and
gossip off, and only the tcp endpoints given, loopback by default.

Beyond loopback the bus needs a secret (see :mod:`._auth`): a session that
would listen or connect anywhere else without one is refused here, and one
with a secret turns on Zenoh's user/password authentication
(``transport.auth.usrpwd``), so that only sessions knowing the secret join.
Both sides must agree: a session with a secret and one without never link.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator, Sequence

import zenoh

from ._auth import USRPWD_USER, BusSecretError, is_loopback_endpoint, usrpwd_password

__all__ = ["DEFAULT_ENDPOINT", "zenoh_config", "config_dict", "open_session", "check_endpoints"]

# Where the agent listens and everything else connects, unless told otherwise.
# Not 7447: that is rmw_zenohd's default port, so a ROS 2 graph and the agent can share a machine.
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7448"


def check_endpoints(endpoints: Sequence[str], secret: str | None) -> None:
    """Refuse (BusSecretError, one line) an endpoint beyond loopback without a bus secret."""
    for endpoint in endpoints:
        if not isinstance(endpoint, str) or "/" not in endpoint:
            raise ValueError(f"not a Zenoh endpoint: {endpoint!r} (expected e.g. {DEFAULT_ENDPOINT})")
        if secret is None and not is_loopback_endpoint(endpoint):
            raise BusSecretError(
                f"{endpoint} is beyond loopback: the bus needs a secret there "
                "($CROPNAV_BUS_SECRET, or a 0600 file in $CROPNAV_BUS_SECRET_FILE or --bus-secret-file)"
            )


def config_dict(
    *,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    secret: str | None = None,
    dictionary_file: str | None = None,
) -> dict:
    """The configuration as a plain dict (what tests inspect).

    ``listen`` and ``connect`` are Zenoh endpoints such as
    ``tcp/127.0.0.1:7448``. Nothing is listened on or connected to that is not
    named; a session with neither is isolated (useful within one process).
    ``secret``: the bus secret (usrpwd on); a session that listens with one
    also needs ``dictionary_file``, the file of the credentials it admits.
    """
    check_endpoints([*listen, *connect], secret)
    config: dict = {
        "mode": "peer",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": list(connect)},
        "scouting": {
            "multicast": {"enabled": False},
            "gossip": {"enabled": False},
        },
    }
    if secret is not None:
        usrpwd = {"user": USRPWD_USER, "password": usrpwd_password(secret)}
        if listen:
            if dictionary_file is None:
                raise ValueError("a session that listens with a bus secret needs its dictionary_file")
            usrpwd["dictionary_file"] = dictionary_file
        config["transport"] = {"auth": {"usrpwd": usrpwd}}
    return config


def zenoh_config(
    *,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    secret: str | None = None,
    dictionary_file: str | None = None,
) -> zenoh.Config:
    d = config_dict(listen=listen, connect=connect, secret=secret, dictionary_file=dictionary_file)
    return zenoh.Config.from_json5(json.dumps(d))


@contextlib.contextmanager
def _dictionary(secret: str) -> Iterator[str]:
    """A private file of the one credential a listener admits, for as long as
    Zenoh needs to read it (it reads it when the session opens)."""
    with tempfile.TemporaryDirectory(prefix="cropnav-usrpwd-") as folder:  # 0700
        path = os.path.join(folder, "credentials.txt")
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(f"{USRPWD_USER}:{usrpwd_password(secret)}\n")
        yield path


def open_session(
    *, listen: Sequence[str] = (), connect: Sequence[str] = (), secret: str | None = None
) -> zenoh.Session:
    check_endpoints([*listen, *connect], secret)
    if secret is None or not listen:
        return zenoh.open(zenoh_config(listen=listen, connect=connect, secret=secret))
    with _dictionary(secret) as path:
        return zenoh.open(zenoh_config(listen=listen, connect=connect, secret=secret, dictionary_file=path))
