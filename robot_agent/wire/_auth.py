"""The bus's credentials: who may join it, which process is the agent, who may drive.

Three secrets, each with one job:

- **The bus secret** (``$CROPNAV_BUS_SECRET``, or a file of its own with no
  group or other permissions: ``$CROPNAV_BUS_SECRET_FILE`` or
  ``--bus-secret-file``). Zenoh's own user/password authentication
  (``transport.auth.usrpwd``) admits only sessions that know it; beyond
  loopback it is required. It also keys the agent's identity proof.
- **The agent key**, made afresh by each agent that has no bus secret. It is
  written, readable by its user only, where a dashboard on the same machine
  looks for it (:func:`agent_key_path`), and keys the identity proof on
  loopback.
- **A capability**, made by the agent for each take of control
  (``srv/control``) and sent only in that reply. The controller signs every
  driving message with it (an HMAC in the Zenoh attachment), so the
  capability itself never travels again, and nobody who only sees the
  messages can forge or replay one.
"""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import ipaddress
import json
import os
import re
import secrets
import stat
import tempfile
from collections.abc import Mapping
from pathlib import Path

__all__ = [
    "SECRET_ENV",
    "SECRET_FILE_ENV",
    "BusSecretError",
    "bus_secret",
    "check_secret",
    "read_secret_file",
    "is_loopback_endpoint",
    "usrpwd_password",
    "USRPWD_USER",
    "identity_key_from_secret",
    "identity_proof",
    "verify_identity",
    "new_nonce",
    "agent_key_dir",
    "agent_key_path",
    "write_agent_key",
    "read_agent_key",
    "remove_agent_key",
    "new_capability",
    "sign",
    "Signed",
    "INVALID_CAPABILITY",
]

SECRET_ENV = "CROPNAV_BUS_SECRET"
SECRET_FILE_ENV = "CROPNAV_BUS_SECRET_FILE"
MIN_SECRET = 16  # characters
USRPWD_USER = "cropnav"
# how the agent's refusal of a signature begins (a dashboard that reads it takes control again)
INVALID_CAPABILITY = "the capability is not valid"
_SIG_PREFIX = b"cropnav-cap1 "  # other attachments (rmw_zenoh's, say) are no signature


class BusSecretError(ValueError):
    """A missing or unusable bus secret; the message is one line for people."""


# --- the bus secret ----------------------------------------------------------------


def check_secret(secret: str, *, source: str = "the bus secret") -> str:
    secret = secret.strip()
    if len(secret) < MIN_SECRET or not secret.isprintable():
        raise BusSecretError(f"{source} must be at least {MIN_SECRET} printable characters")
    return secret


def read_secret_file(path: str | os.PathLike) -> str:
    """The secret in ``path``, which must be a regular file of this user that
    nobody else may read or write (mode 0600 or stricter)."""
    p = Path(path)
    try:
        st = p.stat()
    except OSError as exc:
        raise BusSecretError(f"cannot read the bus secret file {p}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise BusSecretError(f"the bus secret file {p} is not a regular file")
    if st.st_uid != os.getuid():
        raise BusSecretError(f"the bus secret file {p} belongs to another user")
    if st.st_mode & 0o077:
        raise BusSecretError(f"the bus secret file {p} is open to others (mode {st.st_mode & 0o777:o}): chmod 600 it")
    return check_secret(p.read_text(), source=f"the bus secret in {p}")


def bus_secret(*, file: str | os.PathLike | None = None, environ: Mapping[str, str] | None = None) -> str | None:
    """The bus secret: from ``file``, else ``$CROPNAV_BUS_SECRET``, else the file
    named by ``$CROPNAV_BUS_SECRET_FILE``; None when none is given."""
    env = os.environ if environ is None else environ
    if file:
        return read_secret_file(file)
    if env.get(SECRET_ENV):
        return check_secret(env[SECRET_ENV], source=f"${SECRET_ENV}")
    if env.get(SECRET_FILE_ENV):
        return read_secret_file(env[SECRET_FILE_ENV])
    return None


def _derive(secret: str, purpose: bytes) -> bytes:
    # one secret, separate keys: the usrpwd password never doubles as the identity key
    return hmac.new(secret.encode(), b"cropnav " + purpose, hashlib.sha256).digest()


def usrpwd_password(secret: str) -> str:
    """The password Zenoh's usrpwd proves (with an HMAC over the listener's nonce)."""
    return _derive(secret, b"zenoh usrpwd").hex()


def identity_key_from_secret(secret: str) -> bytes:
    return _derive(secret, b"agent identity")


# --- endpoints ---------------------------------------------------------------------


def _host_of(endpoint: str) -> tuple[str, str, str]:
    proto, _, address = endpoint.partition("/")
    address = address.split("?", 1)[0].split("#", 1)[0]
    host, _, port = address.rpartition(":")
    return proto, host.strip("[]"), port


def is_loopback_endpoint(endpoint: str) -> bool:
    """Whether ``endpoint`` stays on this machine (a loopback address, localhost,
    or a Unix socket); 0.0.0.0 and every other address are beyond loopback."""
    proto, host, _ = _host_of(endpoint)
    if proto.startswith("unixsock"):
        return True
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a name: it may resolve anywhere


# --- the agent's identity ----------------------------------------------------------


def new_nonce() -> str:
    return secrets.token_hex(16)


def identity_proof(key: bytes, *, nonce: str, robot: str, zid: str) -> str:
    """What the agent answers a challenge with: bound to the nonce, its robot
    name and its Zenoh id, so that an answer cannot be replayed or relayed."""
    text = f"cropnav-identify\n{nonce}\n{robot}\n{zid}".encode()
    return hmac.new(key, text, hashlib.sha256).hexdigest()


def verify_identity(key: bytes, data: str, *, nonce: str, robot: str, peers: set[str]) -> tuple[bool, str]:
    """Check an ``srv/identify`` reply's data: (verified, why)."""
    try:
        d = json.loads(data)
        proof, zid, their_robot = str(d["proof"]), str(d["zid"]), str(d["robot"])
    except (ValueError, KeyError, TypeError):
        return False, "its identity reply is malformed"
    if their_robot != robot:
        return False, f"it says it is robot {their_robot!r}, not {robot!r}"
    if zid not in peers:
        return False, "its identity proof names a Zenoh session this dashboard is not connected to"
    good = identity_proof(key, nonce=nonce, robot=robot, zid=zid)
    if not hmac.compare_digest(good, proof):
        return False, "it cannot prove the agent's key (a squatter on the agent's port, or another bus secret)"
    return True, f"zid {zid[:8]}, keyed by the {d.get('key', '?')}"


# --- the per-run agent key, on loopback ------------------------------------------------


def agent_key_dir() -> Path:
    """Where agents leave their keys: ``$CROPNAV_RUNTIME_DIR``, else
    ``$XDG_RUNTIME_DIR/cropnav``, else a folder of this user's in the temp dir."""
    if os.environ.get("CROPNAV_RUNTIME_DIR"):
        return Path(os.environ["CROPNAV_RUNTIME_DIR"])
    if os.environ.get("XDG_RUNTIME_DIR"):
        return Path(os.environ["XDG_RUNTIME_DIR"]) / "cropnav"
    return Path(tempfile.gettempdir()) / f"cropnav-{os.getuid()}"


def agent_key_path(endpoint: str) -> Path | None:
    """The agent key's file for a loopback endpoint (localhost and 127.0.0.1 the
    same); None for one with no fixed port or beyond loopback."""
    proto, host, port = _host_of(endpoint)
    if not is_loopback_endpoint(endpoint) or proto.startswith("unixsock") or not port.isdigit() or port == "0":
        return None
    host = "127.0.0.1" if host == "localhost" else host
    name = re.sub(r"[^A-Za-z0-9.]+", "_", f"{proto}_{host}_{port}")
    return agent_key_dir() / f"agent-{name}.key"


def _private_dir(path: Path) -> bool:
    """Make ``path`` (0700) if needed; whether it is ours and closed to others."""
    try:
        path.mkdir(mode=0o700, parents=True, exist_ok=True)
        st = path.lstat()
    except OSError:
        return False
    return stat.S_ISDIR(st.st_mode) and st.st_uid == os.getuid() and not st.st_mode & 0o077


def write_agent_key(endpoint: str, key: bytes) -> Path | None:
    """Leave ``key`` for the dashboards of this user (0600, written whole); the
    path, or None when there is no place for it (no fixed port, a folder open to others)."""
    path = agent_key_path(endpoint)
    if path is None or not _private_dir(path.parent):
        return None
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".key-")
    try:
        os.write(fd, key.hex().encode())
    finally:
        os.close(fd)
    os.replace(tmp, path)
    return path


def read_agent_key(endpoint: str) -> bytes | None:
    """The key an agent left for ``endpoint``, if a file of this user's, closed to others, holds one."""
    path = agent_key_path(endpoint)
    if path is None:
        return None
    try:
        st = path.lstat()
        if not stat.S_ISREG(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o077:
            return None
        if not _private_dir(path.parent):
            return None
        return bytes.fromhex(path.read_text().strip())
    except (OSError, ValueError):
        return None


def remove_agent_key(endpoint: str, key: bytes) -> None:
    """Remove the key file if it still holds ``key`` (a newer agent's stays)."""
    path = agent_key_path(endpoint)
    if path is not None and read_agent_key(endpoint) == key:
        try:
            path.unlink()
        except OSError:
            pass


# --- capabilities and signed messages ---------------------------------------------------


def new_capability() -> str:
    return secrets.token_urlsafe(32)


def _mac(capability: str, key: str, counter: int, payload: bytes) -> bytes:
    text = b"%s\n%d\n" % (key.encode(), counter) + bytes(payload)
    return hmac.new(capability.encode(), text, hashlib.sha256).digest()


def sign(capability: str, *, key: str, counter: int, payload: bytes) -> bytes:
    """The attachment that proves a message on ``key`` comes from the capability's holder."""
    return _SIG_PREFIX + b"%d " % counter + _mac(capability, key, counter, payload).hex().encode()


@dataclasses.dataclass(frozen=True)
class Signed:
    """How a message arrived: its key, its payload and what its attachment
    claims (``counter`` None: no signature at all)."""

    key: str
    payload: bytes = dataclasses.field(repr=False)
    counter: int | None = None
    mac: bytes = dataclasses.field(default=b"", repr=False)

    @classmethod
    def of(cls, key: str, payload: bytes, attachment: bytes | None) -> Signed:
        if not attachment or not attachment.startswith(_SIG_PREFIX):
            return cls(key, payload)
        try:
            counter, mac = attachment[len(_SIG_PREFIX) :].split(b" ", 1)
            return cls(key, payload, int(counter), bytes.fromhex(mac.decode()))
        except ValueError:
            return cls(key, payload, -1, b"")  # claims a signature it does not carry: never valid

    @property
    def signed(self) -> bool:
        return self.counter is not None

    def valid_for(self, capability: str | None) -> bool:
        if capability is None or self.counter is None or self.counter < 0:
            return False
        return hmac.compare_digest(_mac(capability, self.key, self.counter, self.payload), self.mac)
