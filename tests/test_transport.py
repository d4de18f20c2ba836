"""Key expressions and session configuration (no network needed except the one refused connect)."""

from __future__ import annotations

import pytest

from fleet import transport


@pytest.mark.unit
def test_keys_follow_the_design_and_split_back():
    k = transport.Keys("lab/fleet")
    assert k.pose("f1") == "lab/fleet/f1/pose"
    assert k.cmd_vel("f1") == "lab/fleet/f1/cmd_vel"
    assert k.formation("f1") == "lab/fleet/f1/formation"
    assert k.alive("f1", "follower") == "lab/fleet/f1/alive/follower"
    assert k.start == "lab/fleet/_run/start"
    assert k.split("lab/fleet/f1/pose") == ("f1", "pose")
    assert k.split(k.alive("f1", "sim_robot")) == ("f1", "alive")


@pytest.mark.slow
def test_malformed_endpoint_is_a_one_line_transport_error():
    conf = transport.make_config("peer", ["nonsense/1.2.3.4:1"])
    with pytest.raises(transport.TransportError, match=r"nonsense") as e:
        transport.open_session(conf, "for a test").close()
    assert "\n" not in str(e.value) and " at /" not in str(e.value)


def test_unreachable_endpoint_fails_after_the_connect_timeout_instead_of_retrying():
    port = transport.free_port()
    conf = transport.make_config("peer", [f"tcp/127.0.0.1:{port}"], connect_timeout=0.5)
    with pytest.raises(transport.TransportError, match=str(port)):  # raising at all: a peer would retry forever
        transport.open_session(conf).close()
