"""Every Zenoh config the project builds stays off multicast and on loopback."""

import json
import os
import subprocess
import time

import pytest
from wire_helpers import free_endpoint

from cropnav.robot_agent.wire import DEFAULT_ENDPOINT, Bus, config_dict, zenoh_config


def test_default_endpoint_is_loopback():
    assert DEFAULT_ENDPOINT.startswith("tcp/127.0.0.1:")


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"listen": [DEFAULT_ENDPOINT]},
        {"connect": [DEFAULT_ENDPOINT]},
        {"listen": ["tcp/127.0.0.1:0"], "connect": [DEFAULT_ENDPOINT]},
    ],
)
def test_config_disables_scouting_and_names_only_given_endpoints(kw):
    d = config_dict(**kw)
    assert d["scouting"]["multicast"]["enabled"] is False
    assert d["scouting"]["gossip"]["enabled"] is False
    assert d["listen"]["endpoints"] == list(kw.get("listen", []))
    assert d["connect"]["endpoints"] == list(kw.get("connect", []))
    # and Zenoh itself reads them back that way
    cfg = zenoh_config(**kw)
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("scouting/gossip/enabled")) is False
    assert json.loads(cfg.get_json("listen/endpoints")) == list(kw.get("listen", []))


def test_bad_endpoint_is_a_clear_error():
    with pytest.raises(ValueError, match="not a Zenoh endpoint"):
        config_dict(listen=["127.0.0.1"])


def test_open_session_listens_only_where_told():
    endpoint = free_endpoint()
    port = endpoint.rsplit(":", 1)[1]
    with Bus(listen=[endpoint]), Bus(connect=[endpoint]):
        time.sleep(0.3)
        out = subprocess.run(["ss", "-tunlp"], capture_output=True, text=True).stdout
    mine = [line for line in out.splitlines() if f"pid={os.getpid()}," in line]
    assert mine, out
    for line in mine:
        assert "127.0.0.1:" in line, f"a socket not on loopback: {line}"
        assert not line.startswith("udp"), f"a UDP socket (scouting?): {line}"
    assert any(f"127.0.0.1:{port}" in line for line in mine)
