"""A Zenoh config from the user (``--zenoh-config``, ``ZENOH_CONFIG``, the scenario's ``fleet.zenoh_config``) and
the project's flags on top (docs/zenoh.md, "Zenoh configuration"): how they combine, and the one-line errors.

The combining is in-process (a ``zenoh.Config`` is built, no session opened); the CLI's errors run the CLI."""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
from pathlib import Path

import pytest
from fleetcheck import kill_tree, spawn, wait_recorded

from conftest import CONFIGS, ROOT
from fleet import keys, record, scenario, transport

CLIENT_FILE = """{
  // a user's own file, Zenoh's format
  mode: "client",
  connect: { endpoints: ["tcp/10.1.2.3:7447"], timeout_ms: { client: 2500 } },
  scouting: { multicast: { enabled: true } },
  transport: { link: { tx: { lease: 3000 } } },
}
"""


def _get(conf, key):
    return json.loads(conf.get_json(key))


def _args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    transport.add_args(p)
    return p.parse_args(list(argv))


@pytest.fixture
def client_file(tmp_path) -> Path:
    f = tmp_path / "client.json5"
    f.write_text(CLIENT_FILE)
    return f


def test_without_a_file_the_project_defaults_hold():
    conf = transport.config_from_args(_args())
    assert _get(conf, "mode") == "peer"
    assert _get(conf, "scouting/multicast/enabled") is False
    assert _get(conf, "transport/link/tx/lease") == transport.LEASE_MS
    conf = transport.config_from_args(_args("--connect", "tcp/127.0.0.1:1"))
    assert _get(conf, "connect/timeout_ms")["peer"] == 5000
    assert _get(conf, "connect/exit_on_failure") == {"router": True, "peer": True, "client": True}


def test_the_file_keeps_what_it_sets_when_no_flag_is_given(client_file, monkeypatch):
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    conf = transport.config_from_args(_args("--zenoh-config", str(client_file)))
    assert _get(conf, "mode") == "client"
    assert _get(conf, "connect/endpoints") == ["tcp/10.1.2.3:7447"]
    assert _get(conf, "connect/timeout_ms")["client"] == 2500
    assert _get(conf, "scouting/multicast/enabled") is True
    assert _get(conf, "transport/link/tx/lease") == 3000
    # what the file leaves to zenoh's defaults gets the project's
    assert _get(conf, "connect/exit_on_failure")["client"] is True


def test_flags_given_win_over_the_file(client_file):
    conf = transport.config_from_args(
        _args(
            "--zenoh-config",
            str(client_file),
            "--mode",
            "peer",
            "--connect",
            "tcp/127.0.0.1:9",
            "--listen",
            "tcp/127.0.0.1:0",
            "--connect-timeout",
            "1.5",
        )
    )
    assert _get(conf, "mode") == "peer"
    assert _get(conf, "connect/endpoints") == ["tcp/127.0.0.1:9"]  # replaced, not appended
    assert _get(conf, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    assert _get(conf, "connect/timeout_ms")["client"] == 1500


def test_fleet_up_is_a_router_unless_the_file_or_the_flag_says_otherwise(client_file):
    assert _get(transport.config_from_args(_args(), default_mode="router"), "mode") == "router"
    conf = transport.config_from_args(_args("--zenoh-config", str(client_file)), default_mode="router")
    assert _get(conf, "mode") == "client"


def test_a_router_queues_16_batches_per_data_priority_unless_the_file_says(tmp_path):
    router = transport.make_config("router", [], ["tcp/127.0.0.1:0"])
    for prio in transport.ROUTER_QUEUED:
        assert _get(router, f"transport/link/tx/queue/size/{prio}") == transport.ROUTER_QUEUE == 16
    assert _get(router, "transport/link/tx/queue/size/control") == 2  # the other priorities: zenoh's
    client = transport.make_config("client", ["tcp/127.0.0.1:7447"], [])
    assert _get(client, "transport/link/tx/queue/size/data") == 2  # an agent's one link: zenoh's
    f = tmp_path / "r.json5"
    f.write_text("{ transport: { link: { tx: { queue: { size: { data: 4 } } } } } }")
    mine = transport.make_config("router", [], [], base=transport.load_file(f))
    assert _get(mine, "transport/link/tx/queue/size/data") == 4  # the file's own value wins
    assert _get(mine, "transport/link/tx/queue/size/data_low") == 16


@pytest.mark.system
def test_the_id_flag_sets_the_sessions_zenoh_id_and_a_bad_one_is_one_error(client_file):
    conf = transport.config_from_args(_args("--id", "f1ee7"))
    assert _get(conf, "id") == "f1ee7"
    with transport.open_session(conf, "test") as s:
        assert str(s.info.zid()) == "f1ee7"
    mine = transport.make_config(None, base=transport.load_file(client_file), zid="abc")
    assert _get(mine, "id") == "abc"  # the flag wins over a file's
    for bad in ("0", "000", "F1EE7", "g1", "a" * 33, ""):
        with pytest.raises(transport.ConfigError, match="--id"):
            transport.config_from_args(_args("--id", bad))
    ids = {transport.new_zid() for _ in range(50)}
    assert len(ids) == 50 and all(transport.ZID.fullmatch(z) and len(z) == 32 and z[0] != "0" for z in ids)


@pytest.mark.system
def test_fleet_ups_router_sends_to_its_recorder_and_live_view_batched_and_keeps_a_files_rules(tmp_path):
    from fleet import up

    plan = [(transport.RUN, "recorder"), ("leader", "sim_robot"), ("f1", "follower"), (transport.RUN, "foxglove_live")]
    f = tmp_path / "r.json5"
    mine = {
        "id": "mine",
        "messages": ["put"],
        "key_exprs": ["a/**"],
        "flows": ["ingress"],
        "overwrite": {"priority": "data_low"},
    }
    f.write_text(json.dumps({"qos": {"network": [mine]}}))
    router = transport.make_config("router", [], ["tcp/127.0.0.1:0"], base=transport.load_file(f))
    ids = up._viewer_ids(router, plan)
    assert set(ids) == {"recorder", "foxglove_live"} and len(set(ids.values())) == 2
    rules = _get(router, "qos/network")
    assert [r["id"] for r in rules] == ["mine", transport.BATCHED_EGRESS_RULE]  # the file's kept, first
    assert rules[0]["key_exprs"] == ["a/**"] and rules[0]["overwrite"]["priority"] == "data_low"
    ours = rules[1]
    assert sorted(ours["zids"]) == sorted(ids.values())
    assert ours["flows"] == ["egress"] and ours["messages"] == ["put"] and ours["overwrite"]["express"] is False
    up._viewer_ids(router, plan)  # again (a config reused): one rule of ours, not two
    assert [r["id"] for r in _get(router, "qos/network")] == ["mine", transport.BATCHED_EGRESS_RULE]
    with transport.open_session(router, "test"):  # zenoh takes it
        pass
    client = transport.make_config("client", ["tcp/127.0.0.1:7447"], [])
    assert up._viewer_ids(client, plan) == {}  # not the router: its egress is not where their messages come from
    assert not _get(client, "qos/network")
    assert up._viewer_ids(transport.make_config("router"), plan[1:3]) == {}  # no viewer: no rule


@pytest.mark.system
def test_a_viewer_sent_to_batched_still_gets_every_express_message_in_order():
    """A router with the batched-egress rule for one subscriber's Zenoh ID, over loopback TCP: that subscriber and
    one without the rule each receive every one of an express publisher's messages, in order."""
    import threading
    import time

    import zenoh

    port = transport.free_port()
    viewer_id = transport.new_zid()
    router = transport.make_config("router", [], [f"tcp/127.0.0.1:{port}"])
    transport.batch_egress_to(router, [viewer_id])
    n = 300
    got: dict[str, list[int]] = {"viewer": [], "other": []}
    done = threading.Event()

    def sub(name: str):
        def on(sample) -> None:
            got[name].append(int(sample.payload.to_bytes()))
            if all(len(v) >= n for v in got.values()):
                done.set()

        return on

    def client(zid: str | None = None):
        return transport.make_config("client", [f"tcp/127.0.0.1:{port}"], [], zid=zid)

    with (
        transport.open_session(router, "router") as r,
        transport.open_session(client(viewer_id), "viewer") as v,
        transport.open_session(client(), "other") as o,
        transport.open_session(client(), "publisher") as p,
    ):
        assert str(r.info.zid()) != viewer_id and str(v.info.zid()) == viewer_id
        subs = [v.declare_subscriber("t/x", sub("viewer")), o.declare_subscriber("t/x", sub("other"))]
        pub = p.declare_publisher("t/x", express=True, congestion_control=zenoh.CongestionControl.BLOCK)
        for _ in range(200):  # the subscriptions reach the publisher through the router
            if pub.matching_status.matching:
                break
            time.sleep(0.05)
        time.sleep(0.5)  # and the router's routes to both of them
        for i in range(n):
            pub.put(str(i))
            if i % 10 == 0:
                time.sleep(0.001)  # bursts of ten, as a fleet's poses come
        assert done.wait(30), {k: len(x) for k, x in got.items()}
        del subs
    assert got["viewer"] == list(range(n)) and got["other"] == list(range(n))


def test_fleet_ups_agents_are_peers_up_to_the_mesh_limit_then_clients_unless_something_else_chose(
    tmp_path, monkeypatch
):
    from fleet import up

    monkeypatch.delenv(transport.ZENOH_CONFIG_ENV, raising=False)

    def mode(n: int, *argv: str, keystore: Path | None = None, agent_file: str | None = None) -> str | None:
        a = _args(*argv)
        a.agent_zenoh_config = agent_file
        return up._agent_mode(a, keystore, n)

    big = up.MESH_MAX_AGENTS + 1
    assert mode(up.MESH_MAX_AGENTS) is None  # their default: peers, linked to each other
    assert mode(big) == "client"
    assert mode(big, "--mode", "router") == "client"
    assert mode(big, "--mode", "peer") is None  # fleet up not a router: nothing to be the client of
    assert mode(big, keystore=tmp_path) is None  # --secure: the keystore's agents are clients already
    peer_file, empty_file = tmp_path / "peer.json5", tmp_path / "empty.json5"
    peer_file.write_text('{ mode: "peer" }')
    empty_file.write_text("{ }")
    assert mode(big, agent_file=str(peer_file)) is None  # the user's file sets the mode: it wins
    assert mode(big, agent_file=str(empty_file)) == "client"
    monkeypatch.setenv(transport.ZENOH_CONFIG_ENV, str(peer_file))  # the agents' file by the variable: the same
    assert mode(big) is None
    assert mode(big, agent_file=str(empty_file)) == "client"  # the flag's file before the variable's


def test_zenoh_config_variable_then_the_scenarios_file(client_file, tmp_path, monkeypatch):
    peer = tmp_path / "sub" / "peer.json5"
    peer.parent.mkdir()
    peer.write_text('{mode: "peer", transport: {link: {tx: {lease: 4000}}}}')
    scn = tmp_path / "sub" / "s.yaml"
    scn.write_text((CONFIGS / "chain5.yaml").read_text() + "\nfleet: {zenoh_config: peer.json5}\n")
    sc = scenario.load(scn)
    assert transport.scenario_file(sc, scn) == peer  # relative to the scenario's folder
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    conf = transport.config_from_args(_args(), scenario_file=transport.scenario_file(sc, scn))
    assert _get(conf, "transport/link/tx/lease") == 4000
    monkeypatch.setenv("ZENOH_CONFIG", str(client_file))  # the variable comes before the scenario's file
    conf = transport.config_from_args(_args(), scenario_file=transport.scenario_file(sc, scn))
    assert _get(conf, "mode") == "client"
    other = tmp_path / "flag.json5"
    other.write_text('{mode: "router"}')  # the flag comes before both
    conf = transport.config_from_args(_args("--zenoh-config", str(other)), scenario_file=peer)
    assert _get(conf, "mode") == "router"


def test_a_bad_file_is_one_error_naming_it(tmp_path, monkeypatch):
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    with pytest.raises(transport.ConfigError, match=r"--zenoh-config .*nope\.json5: no such file"):
        transport.config_from_args(_args("--zenoh-config", str(tmp_path / "nope.json5")))
    bad = tmp_path / "bad.json5"
    bad.write_text("{mode: ")
    with pytest.raises(transport.ConfigError, match=r"bad\.json5: not a Zenoh config"):
        transport.config_from_args(_args("--zenoh-config", str(bad)))
    unknown = tmp_path / "unknown.json5"
    unknown.write_text('{mood: "client"}')
    with pytest.raises(transport.ConfigError, match=r"unknown\.json5: not a Zenoh config"):
        transport.config_from_args(_args("--zenoh-config", str(unknown)))
    tls = tmp_path / "tls.json5"
    tls.write_text('{transport: {link: {tls: {root_ca_certificate: "/no/such/ca.pem"}}}}')
    with pytest.raises(transport.ConfigError, match=r"/no/such/ca\.pem: cannot read .*root_ca_certificate"):
        transport.config_from_args(_args("--zenoh-config", str(tls)))
    monkeypatch.setenv("ZENOH_CONFIG", str(tmp_path / "gone.json5"))
    with pytest.raises(transport.ConfigError, match=r"ZENOH_CONFIG .*gone\.json5: no such file"):
        transport.config_from_args(_args())


def test_secure_excludes_another_file_and_a_peer_mode(tmp_path, client_file):
    ks = tmp_path / "keys"
    keys.init(scenario.load(CONFIGS / "chain5.yaml"), ks)
    conf = transport.config_from_args(_args("--secure", str(ks), "--connect", "tls/127.0.0.1:7447"), "f1.follower")
    assert _get(conf, "mode") == "client" and _get(conf, "transport/link/tls/enable_mtls") is True
    for flags in (
        ["--connect", "tcp/127.0.0.1:7447"],
        ["--connect", "tls/127.0.0.1:7447", "--listen", "tcp/0.0.0.0:0"],
    ):
        with pytest.raises(transport.ConfigError, match="TLS only"):  # no certificate, no encryption on that link
            transport.config_from_args(_args("--secure", str(ks), *flags), "f1.follower")
    with pytest.raises(transport.ConfigError, match="give --connect"):  # a client with no router to go to
        transport.config_from_args(_args("--secure", str(ks)), "f1.follower")
    with pytest.raises(transport.ConfigError, match="give one"):
        transport.config_from_args(_args("--secure", str(ks), "--zenoh-config", str(client_file)), "f1.follower")
    with pytest.raises(transport.ConfigError, match="--mode peer cannot"):
        transport.config_from_args(_args("--secure", str(ks), "--mode", "peer"), "f1.follower")


# --------------------------------------------------------------------------- the CLI (processes)


def _run(fleet_cmd, *argv: str, env=None) -> subprocess.CompletedProcess:
    return subprocess.run([*fleet_cmd, *argv], cwd=ROOT, capture_output=True, text=True, timeout=60, env=env)


@pytest.mark.slow  # six CLI processes: ~7 s
def test_cli_bad_certificate_or_config_is_one_line_naming_the_file_exit_2(fleet_cmd, tmp_path):
    chain5 = str(CONFIGS / "chain5.yaml")
    ks = tmp_path / "keys"
    p = _run(fleet_cmd, "keys", "init", chain5, "--out", str(ks))
    assert p.returncode == 0, p.stderr
    (ks / "f1.follower.pem").write_text("garbage\n")
    (ks / "f2.sim_robot.key").unlink()
    cases = [
        (["agent", "follower", "--scenario", chain5, "--name", "f1", "--secure", str(ks)], "f1.follower.pem: not a PEM"),
        (["agent", "sim_robot", "--scenario", chain5, "--name", "f2", "--secure", str(ks)], "f2.sim_robot.key: missing"),
        (["up", chain5, "--out", str(tmp_path / "up"), "--secure", str(ks)], "f2.sim_robot.key: missing"),  # robots first
        (["agent", "recorder", "--scenario", chain5, "--out", str(tmp_path / "r"), "--zenoh-config", str(tmp_path / "x")], "x: no such file"),
        (["up", chain5, "--out", str(tmp_path / "up"), "--zenoh-config", str(tmp_path / "y.json5")], "y.json5: no such file"),
        (["keys", "init", chain5, "--out", str(ks)], "never overwritten"),
    ]  # fmt: skip
    for argv, what in cases:
        p = _run(fleet_cmd, *argv)
        lines = p.stderr.strip().splitlines()
        assert p.returncode == 2 and len(lines) == 1 and what in lines[0], (argv, p.returncode, p.stderr)
        assert "Traceback" not in p.stderr


def test_cli_log_level_turns_zenohs_log_on(fleet_cmd, tmp_path):
    chain5 = str(CONFIGS / "chain5.yaml")
    # An agent that cannot reach its router: zenoh's own log says what it tried, with --log-level.
    argv = ["agent", "sim_robot", "--scenario", chain5, "--name", "f1", "--connect", "tcp/127.0.0.1:1"]
    quiet = _run(fleet_cmd, *argv, "--connect-timeout", "0.5")
    loud = _run(fleet_cmd, *argv, "--connect-timeout", "0.5", "--log-level", "debug")
    assert quiet.returncode == loud.returncode == 1
    # zenoh writes its log on stdout (an agent's log file under fleet up)
    assert "zenoh::" not in quiet.stdout + quiet.stderr
    assert "DEBUG" in loud.stdout and "zenoh::" in loud.stdout


# --------------------------------------------------------------------------- a fleet whose agents read config files


@pytest.mark.system
@pytest.mark.slow
def test_agents_take_their_zenoh_config_from_the_variable_the_flag_and_the_scenario(tmp_path):
    """`fleet up --only leader`, and the other robots' agents started by hand with *no* `--connect`: each finds
    the router through a config file, ZENOH_CONFIG (f1's robot, as a client), --zenoh-config (f1's controller,
    which also listens where its file says) or the scenario's fleet.zenoh_config (f2's agents).  The run
    completing with every follower in control shows each file was applied."""
    router = f"tcp/127.0.0.1:{transport.free_port()}"
    listen_port = transport.free_port()
    base = (CONFIGS / "chain5.yaml").read_text()
    scn = tmp_path / "chain5.yaml"
    scn.write_text(base)
    (tmp_path / "b").mkdir()
    scn_b = tmp_path / "b" / "chain5.yaml"  # the same fleet, naming a Zenoh config next to it
    scn_b.write_text(base + "\nfleet: {zenoh_config: zenoh.json5}\n")
    (tmp_path / "b" / "zenoh.json5").write_text(json.dumps({"connect": {"endpoints": [router]}}))
    env_file, flag_file = tmp_path / "env.json5", tmp_path / "flag.json5"
    env_file.write_text(json.dumps({"mode": "client", "connect": {"endpoints": [router]}}))
    flag_file.write_text(
        json.dumps({"connect": {"endpoints": [router]}, "listen": {"endpoints": [f"tcp/127.0.0.1:{listen_port}"]}})
    )
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_CONFIG"}
    out = tmp_path / "up"
    hand = [
        (["agent", "sim_robot", "--scenario", str(scn), "--name", "f1"], {**env, "ZENOH_CONFIG": str(env_file)}),
        (["agent", "follower", "--scenario", str(scn), "--name", "f1", "--zenoh-config", str(flag_file)], env),
    ]
    for r in ("f2", "f3", "f4"):
        for kind in ("sim_robot", "follower"):
            sc_path = scn_b if r == "f2" else scn
            argv = ["agent", kind, "--scenario", str(sc_path), "--name", r]
            if r != "f2":
                argv += ["--connect", router]
            hand.append((argv, env))
    procs = [
        spawn(["up", str(scn), "--only", "leader", "--listen", router, "--duration", "6", "--out", str(out), "--plain"],
              log=tmp_path / "up.log", env=env)
    ]  # fmt: skip
    try:
        for i, (argv, e) in enumerate(hand):
            procs.append(spawn(argv, log=tmp_path / f"agent{i}.log", env=e))
        wait_recorded(out / "run.mcap", lambda rec: "f1" in rec.formations, 90, procs[0])
        # f1's controller listens where its file says (the file, not only its connect endpoint, was applied)
        with socket.create_connection(("127.0.0.1", listen_port), timeout=5):
            pass
        rc = procs[0].wait(90)
        assert rc == 0, (tmp_path / "up.log").read_text(errors="replace")
        for p in procs[1:]:
            assert p.wait(30) == 0, p.args
    finally:
        for p in procs:
            kill_tree(p)
    rec = record.read(out / "run.mcap")
    for name in ("f1", "f2", "f3", "f4"):
        assert "ok" in rec.formations[name]["state"], name
