"""System tests of ``--secure``: mutual TLS and the access policy ``fleet keys init`` derives, enforced by the router.

Real processes and real Zenoh sessions on loopback.  The router is either `fleet up --secure`'s embedded
router (the slow tests: a chain of three under it, with an intruder holding f1's follower certificate) or
one opened here from the keystore's supervisor config (the quick ones).  An intruder's put that the router
denies reaches no subscriber: each test checks that with a subscriber of its own (and, under `fleet up`,
with the recording: the robots did not move as the intruder said), next to a message that was allowed, so
"nothing arrived" is never the result of a session that saw nothing at all.
"""

from __future__ import annotations

import collections
import contextlib
import json
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import yaml
from fleetcheck import FLEET, NOT_OK_MAX, REPO, assert_holds_like_sim, kill_tree, spawn, wait_recorded
from mav_helpers import emulator

from fleet import build, geo, keys, messages, record, scenario, transport

CHAIN3 = """\
name: chain3
step: 0.01
duration: 12.0
control:
  beta: {kind: constant, value: 0.2}
  limits: {v_max: 1.2, w_max: 5.0}
robots:
  - name: leader
    motion: {kind: segments, segments: [{duration: 6, v: 0.2}, {duration: 30, v: 0.2, w: 0.1}]}
  - name: f1
    leader: leader
    offset: {l: 1.5, phi: 5*pi/4}
    initial_relative: {lx: -1.1, ly: -1.0, e_theta: 0.1}
  - name: f2
    leader: f1
    offset: {l: 1.5, phi: 5*pi/4}
    initial_relative: {lx: -1.1, ly: -1.0, e_theta: 0.1}
"""
DURATION_S = 12.0
UP_SLACK_S = 60.0  # startup and shutdown on a busy 2-core machine, on top of the duration
# The intruder's messages: a leader command no controller of this scenario sends (the leader drives at 0.2 m/s,
# turning at most 0.1 rad/s), and a pose of f2 far from anywhere the fleet goes.
EVIL_V, EVIL_W = 1.0, 4.0
EVIL_X = 100.0


def _keystore(tmp: Path) -> tuple[Path, Path]:
    scn = tmp / "chain3.yaml"
    scn.write_text(CHAIN3)
    ks = tmp / "keys"
    keys.init(scenario.load(scn), ks)
    return scn, ks


def _client(ks: Path, cn: str, ep: str, timeout_s: float = 5.0):
    conf = transport.make_config(None, [ep], connect_timeout=timeout_s, base=transport.secure_config(ks, cn))
    return transport.open_session(conf, f"with {cn}'s certificate")


def _router(ks: Path, ep: str):
    conf = transport.make_config(
        None, (), [ep], base=transport.secure_config(ks, keys.SUPERVISOR), default_mode="router"
    )
    return transport.open_session(conf, "router")


@dataclass
class Seen:
    """What a subscriber of the test received, by key."""

    by_key: dict[str, list[bytes]] = field(default_factory=lambda: collections.defaultdict(list))
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __call__(self, sample) -> None:
        with self.lock:
            self.by_key[str(sample.key_expr)].append(sample.payload.to_bytes())

    def get(self, key: str) -> list[bytes]:
        with self.lock:
            return list(self.by_key.get(key, []))


def _evil_cmds(payloads: list[bytes]) -> int:
    return sum(1 for b in payloads if (c := messages.decode_cmd(b)).v == EVIL_V and c.w == EVIL_W)


def _evil_poses(payloads: list[bytes]) -> int:
    return sum(1 for b in payloads if messages.decode_pose(b).x == EVIL_X)


def _intrude(s, n: int = 100, period_s: float = 0.01) -> None:
    """Drive the leader and fake f2's pose, with whatever certificate ``s`` holds."""
    for i in range(n):
        now_ns = time.time_ns()
        s.put("fleet/leader/cmd_vel", messages.encode_cmd(EVIL_V, EVIL_W, now_ns, seq=i))
        s.put("fleet/f2/pose", messages.encode_pose_stamped(1.0, EVIL_X, 0.0, 0.0, 0.0, 0.0, now_ns, seq=i))
        s.put("fleet/_run/stop", messages.encode_run_stop(now_ns, "0"))
        time.sleep(period_s)


# --------------------------------------------------------------------------- a router opened here (quick)


def _wait(cond, timeout_s: float = 10.0) -> bool:
    t_end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > t_end:
            return False
        time.sleep(0.02)
    return True


def test_follower_certificate_puts_only_its_own_keys(tmp_path):
    _, ks = _keystore(tmp_path)
    ep = f"tls/127.0.0.1:{transport.free_port()}"
    with (
        _router(ks, ep),
        _client(ks, "leader.sim_robot", ep) as robot,
        _client(ks, "_run.recorder", ep) as watcher,
        _client(ks, "f1.follower", ep) as f1,
    ):
        to_robot, seen = Seen(), Seen()
        robot.declare_subscriber("fleet/leader/cmd_vel", to_robot)
        watcher.declare_subscriber("fleet/**", seen)
        time.sleep(0.5)  # the subscriptions reach the router and the publishers (no sample is awaited before)
        _intrude(f1, n=20)
        f1.put("fleet/f1/cmd_vel", messages.encode_cmd(0.1, 0.0, time.time_ns()))  # its own: allowed
        robot.put("fleet/leader/pose", messages.encode_pose_stamped(1.0, 0.0, 0.0, 0.0, 0.0, 0.0, time.time_ns()))
        # the allowed messages arrive (the sessions are connected and subscribed) ...
        assert _wait(lambda: seen.get("fleet/f1/cmd_vel") and seen.get("fleet/leader/pose")), dict(seen.by_key)
        time.sleep(0.3)  # the intruder's last puts, sent before the allowed ones, had as long to arrive
        # ... the intruder's do not, anywhere
        assert to_robot.get("fleet/leader/cmd_vel") == []
        assert seen.get("fleet/leader/cmd_vel") == [] and seen.get("fleet/f2/pose") == []
        assert seen.get("fleet/_run/stop") == []
        # a robot's agent may not pose as another robot either
        robot.put("fleet/f2/pose", messages.encode_pose_stamped(1.0, EVIL_X, 0.0, 0.0, 0.0, 0.0, time.time_ns()))
        robot.put("fleet/leader/pose", messages.encode_pose_stamped(2.0, 0.0, 0.0, 0.0, 0.0, 0.0, time.time_ns()))
        assert _wait(lambda: len(seen.get("fleet/leader/pose")) >= 2)
        time.sleep(0.3)
        assert seen.get("fleet/f2/pose") == []


def test_recorder_certificate_only_subscribes_and_tokens_are_its_own(tmp_path):
    _, ks = _keystore(tmp_path)
    ep = f"tls/127.0.0.1:{transport.free_port()}"
    with (
        _router(ks, ep) as router,
        _client(ks, "_run.recorder", ep) as rec,
        _client(ks, "f1.follower", ep) as f1,
    ):
        seen = Seen()
        alive: list[str] = []
        router.declare_subscriber("fleet/**", seen)
        router.liveliness().declare_subscriber("fleet/**", lambda s: alive.append(str(s.key_expr)), history=True)
        time.sleep(0.5)
        rec.put("fleet/leader/cmd_vel", messages.encode_cmd(EVIL_V, EVIL_W, time.time_ns()))
        rec.put("fleet/_run/start", b"{}")
        bad = rec.liveliness().declare_token("fleet/leader/alive/leader")  # not its own token
        good = f1.liveliness().declare_token("fleet/f1/alive/follower")
        f1.put("fleet/f1/status", b"{}")
        assert _wait(lambda: "fleet/f1/alive/follower" in alive and seen.get("fleet/f1/status"))
        time.sleep(0.3)
        assert seen.get("fleet/leader/cmd_vel") == [] and seen.get("fleet/_run/start") == []
        assert "fleet/leader/alive/leader" not in alive
        bad.undeclare()
        good.undeclare()
        # no queries: a queryable an agent declares is not reached, nor is the router's admin space
        q = f1.declare_queryable("fleet/f1/anything", lambda query: query.reply("fleet/f1/anything", b"x"))
        time.sleep(0.3)
        assert [r for r in rec.get("fleet/f1/anything", timeout=1.0) if r.ok is not None] == []
        router_zid = str(router.info.zid())
        admin = [str(r.ok.key_expr) for r in rec.get("@/**", timeout=1.0) if r.ok is not None]
        assert not any(k.startswith(f"@/{router_zid}") for k in admin), admin
        q.undeclare()


def test_only_the_operator_certificate_may_ask_for_a_formation_change(tmp_path):
    """`fleet set --secure` asks on <ns>/_run/set with the keystore's operator certificate; a follower's
    certificate (an agent of the fleet, but not run control) gets no answer: its query is denied."""
    _, ks = _keystore(tmp_path)
    ep = f"tls/127.0.0.1:{transport.free_port()}"
    asked: list[str] = []

    def answer(q) -> None:  # the supervisor's queryable (fleet up declares it on its own session)
        asked.append(str(q.key_expr))
        q.reply(q.key_expr, b"{}")

    with (
        _router(ks, ep) as router,
        _client(ks, keys.OPERATOR, ep) as op,
        _client(ks, "f1.follower", ep) as f1,
    ):
        qa = router.declare_queryable("fleet/_run/set", answer)
        time.sleep(0.5)
        got_f1 = [r for r in f1.get("fleet/_run/set", timeout=2.0) if r.ok is not None]
        got_op = [r for r in op.get("fleet/_run/set", timeout=5.0) if r.ok is not None]
        assert len(got_op) == 1 and got_f1 == [] and len(asked) == 1
        qa.undeclare()


def _no_session(conf) -> str:
    """The error opening a session with ``conf`` (fails the test when it opens)."""
    try:
        s = transport.open_session(conf, "intruder")
    except transport.TransportError as e:
        return str(e)
    s.close()
    pytest.fail("a session without a certificate of the fleet's CA connected to the --secure router")


def test_session_without_a_certificate_of_the_ca_cannot_connect(tmp_path):
    _, ks = _keystore(tmp_path)
    other = tmp_path / "other"
    other.mkdir()
    _, ks2 = _keystore(other)  # the same names, another CA
    port = transport.free_port()
    ep = f"tls/127.0.0.1:{port}"
    with _router(ks, ep):
        with _client(ks, "f1.follower", ep):  # the fleet's own certificate connects (the router is up)
            pass
        # no certificate at all, trusting the fleet's CA (TLS without the client's half)
        bare = transport.make_config("client", [ep], connect_timeout=1.0)
        bare.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(ks / keys.CA_CERT)))
        assert "cannot open" in _no_session(bare)
        # f1's certificate from another CA (a keystore made for the same scenario elsewhere)
        foreign = transport.make_config(
            None, [ep], connect_timeout=1.0, base=transport.secure_config(ks2, "f1.follower")
        )
        assert "cannot open" in _no_session(foreign)
        # plain TCP to the TLS port
        assert "cannot open" in _no_session(
            transport.make_config("client", [f"tcp/127.0.0.1:{port}"], connect_timeout=1.0)
        )


# --------------------------------------------------------------------------- fleet up --secure (slow)


@dataclass
class SecureRun:
    sc: scenario.Scenario
    scn: Path
    out: Path
    rc: int
    log: str
    observed: Seen  # a subscriber holding the recorder's certificate
    intruder_saw: list[bytes]  # leader poses the intruder received: it was connected and subscribed
    window: tuple[float, float]  # [s into the run] while the intruder put


@pytest.fixture(scope="module")
def secure_run(tmp_path_factory) -> SecureRun:
    tmp = tmp_path_factory.mktemp("secure")
    scn, ks = _keystore(tmp)
    sc = scenario.load(scn)
    out = tmp / "up"
    ep = f"tls/127.0.0.1:{transport.free_port()}"
    p = spawn(
        [
            "up",
            str(scn),
            "--secure",
            str(ks),
            "--listen",
            ep,
            "--duration",
            str(DURATION_S),
            "--out",
            str(out),
            "--plain",
        ],
        log=tmp / "up.log",
    )
    try:
        # Once every follower is in formation, the intruder, holding f1's follower certificate, drives.
        rec = wait_recorded(
            out / "run.mcap", lambda r: {"f1", "f2"} <= set(r.formations) and r.formations["f2"]["t"][-1] > 3.0, 90, p
        )
        start_s = int(rec.metadata["start_ns"]) * 1e-9
        observed = Seen()
        intruder_saw: list[bytes] = []
        with _client(ks, "_run.recorder", ep) as obs, _client(ks, "f1.follower", ep) as evil:
            obs.declare_subscriber("fleet/leader/cmd_vel", observed)
            obs.declare_subscriber("fleet/f2/pose", observed)
            evil.declare_subscriber("fleet/leader/pose", lambda s: intruder_saw.append(s.payload.to_bytes()))
            time.sleep(0.5)
            t0 = time.time() - start_s
            _intrude(evil, n=150)
            t1 = time.time() - start_s
            time.sleep(0.3)
        rc = p.wait(DURATION_S + UP_SLACK_S)
    finally:
        kill_tree(p, out)
    return SecureRun(sc, scn, out, rc, (tmp / "up.log").read_text(errors="replace"), observed, intruder_saw, (t0, t1))


@pytest.mark.slow
def test_fleet_up_secure_runs_a_chain_of_three_that_holds_formation(secure_run, tmp_path):
    r = secure_run
    assert r.rc == 0, r.log
    assert "tls/127.0.0.1" in r.log
    up = record.read(r.out / "run.mcap")
    assert not up.truncated
    sim = subprocess.run(
        [*FLEET, "sim", str(r.scn), "--duration", str(DURATION_S), "--out", str(tmp_path / "sim"), "--no-figures"],
        cwd=REPO,
        capture_output=True,
        timeout=120,
    )
    assert sim.returncode == 0, sim.stderr
    ref = record.read(tmp_path / "sim" / "run.mcap")
    for name in ("f1", "f2"):
        assert_holds_like_sim(up, ref, r.sc, name, DURATION_S)


@pytest.mark.slow
def test_fleet_up_secure_a_follower_certificate_cannot_drive_the_leader_nor_fake_a_pose(secure_run):
    r = secure_run
    assert r.rc == 0, r.log
    # The intruder was connected and allowed to read (its certificate is a valid one) ...
    assert r.intruder_saw
    # ... the observer heard the real leader commands and f2 poses, and none of the intruder's
    assert r.observed.get("fleet/leader/cmd_vel") and r.observed.get("fleet/f2/pose")
    assert _evil_cmds(r.observed.get("fleet/leader/cmd_vel")) == 0
    assert _evil_poses(r.observed.get("fleet/f2/pose")) == 0
    # The recording: the leader never drove as the intruder said, f2 was never where it said; the run ended
    # on the supervisor's stop, not the intruder's.
    up = record.read(r.out / "run.mcap")
    lead, f2 = up.poses["leader"], up.poses["f2"]
    t0, t1 = r.window
    during = (lead["t"] >= t0) & (lead["t"] <= t1 + 0.5)
    assert during.sum() > 10
    assert np.all(np.abs(lead["w"][during]) < 1.0) and np.all(lead["v"][during] < 0.5)
    assert np.all(np.abs(f2["x"]) < 50.0)
    assert up.poses["leader"]["t"][-1] >= DURATION_S


@pytest.mark.slow
def test_agents_by_hand_and_fleet_up_through_a_separate_router_of_the_keystore(tmp_path):
    """docker-compose.secure.yml's layout on loopback: a router from the keystore's router.json5 (as zenohd run in
    the keystore folder), every agent started by hand with `fleet agent --secure` as on another machine, and
    `fleet up --only ""` connected to the router, recording and running the clock."""
    scn, ks = _keystore(tmp_path)
    port = transport.free_port()
    ep = f"tls/127.0.0.1:{port}"
    conf = transport.load_file(ks / "router.json5", check_files=False)
    keys.resolve_tls_paths(conf, ks)
    conf.insert_json5("listen/endpoints", json.dumps([ep]))
    out = tmp_path / "up"
    procs: list[subprocess.Popen] = []
    with transport.open_session(conf, "router"):
        try:
            for robot, ctl in (("leader", "leader"), ("f1", "follower"), ("f2", "follower")):
                for kind in ("sim_robot", ctl):
                    argv = [
                        "agent",
                        kind,
                        "--scenario",
                        str(scn),
                        "--name",
                        robot,
                        "--secure",
                        str(ks),
                        "--connect",
                        ep,
                    ]
                    procs.append(spawn(argv, log=tmp_path / f"{robot}.{kind}.log"))
            up = spawn(
                ["up", str(scn), "--secure", str(ks), "--only", "", "--connect", ep, "--duration", "6",
                 "--out", str(out), "--plain"],
                log=tmp_path / "up.log",
            )  # fmt: skip
            procs.append(up)
            rc = up.wait(6 + UP_SLACK_S)
            log = (tmp_path / "up.log").read_text(errors="replace")
            assert rc == 0, log
            for p in procs[:-1]:  # hand-started agents leave by themselves after the run's stop
                assert p.wait(30) == 0, p.args
        finally:
            for p in procs:
                kill_tree(p)
    rec = record.read(out / "run.mcap")
    for name in ("f1", "f2"):  # in control over the run, as under fleet up's own router
        f = rec.formations[name]
        states = np.asarray(f["state"])[(f["t"] > 1.0) & (f["t"] < 6.0)]
        assert states.size > 0 and np.mean(states != "ok") <= NOT_OK_MAX, (name, collections.Counter(states))


@pytest.mark.slow
def test_fleet_up_secure_drives_emulated_rovers_through_their_bridges_certificates(tmp_path):
    """configs/sitl_rovers3.yaml on three emulated ArduPilot rovers under `fleet up --secure`: the bridges'
    certificates (``<robot>.mavlink_bridge``) put the poses and robot status the policy gives them."""
    sitl3 = REPO / "configs" / "sitl_rovers3.yaml"
    sc0 = scenario.load(sitl3)
    o = sc0.mavlink.origin
    origin = geo.Geodetic(o.lat, o.lon, o.alt)
    d = yaml.safe_load(sitl3.read_text())
    d["duration"] = 8.0
    with contextlib.ExitStack() as stack:
        for i, (r, (x, y, th)) in enumerate(zip(d["robots"], build.initial_poses(sc0).values(), strict=True)):
            home = geo.enu_to_geodetic(geo.ENU(x, y, 0.0), origin)
            srv = stack.enter_context(
                emulator(home, ekf_delay_s=0.3, yaw_ned_rad=geo.theta_enu_to_yaw_ned(th), sysid=i + 1)
            )
            r["mavlink"]["url"] = f"tcp:127.0.0.1:{srv.port}"
        scn = tmp_path / "sitl3.yaml"
        scn.write_text(yaml.safe_dump(d, sort_keys=False))
        ks = tmp_path / "keys"
        keys.init(scenario.load(scn), ks)
        out = tmp_path / "up"
        p = spawn(["up", str(scn), "--secure", str(ks), "--out", str(out), "--plain"], log=tmp_path / "up.log")
        try:
            rc = p.wait(8.0 + 2 * UP_SLACK_S)
        finally:
            kill_tree(p, out)
    log = (tmp_path / "up.log").read_text(errors="replace")
    assert rc == 0, log
    rec = record.read(out / "run.mcap")
    for r in sc0.robots:  # every rover's pose, put by its bridge, recorded through the run; followers in control
        assert rec.poses[r.name]["t"][-1] >= 6.0, r.name
        if r.leader is not None:
            assert "ok" in rec.formations[r.name]["state"], r.name
