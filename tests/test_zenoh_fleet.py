"""System tests: `fleet up` and `fleet agent` as real processes over real Zenoh on loopback.

Each test starts its processes in their own process group on free ports (multicast
off), and kills whatever is left in a ``finally``.  Formation errors are recomputed
from the recorded poses (tests/fleetcheck.py), not read from the followers' own
records.  No timing thresholds beyond what the issue defines as behaviour (the
followers stop within 1 s of their leader's death).  A busy machine delays processes, so a
test acts on the run once the recording shows it has reached the state it needs
(``fleetcheck.wait_recorded``), not after a fixed sleep, and asserts what the fleet does over
a window (the share of records in failsafe), not of every single record.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from fleetcheck import (
    REPO,
    assert_holds_like_sim,
    kill_tree,
    pid_alive,
    pose_rate,
    spawn,
    wait_file,
    wait_recorded,
)

from fleet import record, scenario, transport

CHAIN5 = str(REPO / "configs" / "chain5.yaml")
TREE7 = str(REPO / "configs" / "tree7.yaml")
UP_SLACK_S = 60.0  # startup and shutdown on a busy 2-core machine, on top of the duration


def _up(scn: str, out: Path, duration: float, *extra: str) -> subprocess.Popen:
    return spawn(
        ["up", scn, "--duration", str(duration), "--out", str(out), *extra], log=out.parent / f"{out.name}.log"
    )


def _finish(p: subprocess.Popen, out: Path, timeout: float) -> tuple[int, str]:
    try:
        rc = p.wait(timeout)
    except subprocess.TimeoutExpired:
        pytest.fail(f"fleet up did not end by itself within {timeout} s")
    return rc, (out.parent / f"{out.name}.log").read_text(errors="replace")


def _sim(scn: str, out: Path, duration: float) -> record.Recording:
    p = subprocess.run(
        [*spawn.__globals__["FLEET"], "sim", scn, "--duration", str(duration), "--out", str(out), "--no-figures"],
        cwd=REPO,
        capture_output=True,
        timeout=120,
    )
    assert p.returncode == 0, p.stderr
    return record.read(out / "run.mcap")


def _start_s(rec: record.Recording) -> float:
    return int(rec.metadata["start_ns"]) * 1e-9


def _poses_past(rec: record.Recording, robots: set[str], t_s: float) -> bool:
    """Every robot in ``robots`` has a recorded pose later than ``t_s`` into the run."""
    return set(rec.poses) >= robots and all(rec.poses[r]["t"][-1] > t_s for r in robots)


def _in_control(rec: record.Recording, followers: list[str], after_s: float) -> bool:
    """Every follower has an ``ok`` formation record later than ``after_s`` into the run."""
    for name in followers:
        f = rec.formations.get(name)
        if f is None or not any(s == "ok" and t > after_s for s, t in zip(f["state"], f["t"], strict=True)):
            return False
    return True


def _holds_formation_close_to_sim(scn: str, tmp_path: Path, duration: float) -> None:
    sc = scenario.load(scn)
    out = tmp_path / "up"
    p = _up(scn, out, duration)
    try:
        rc, log = _finish(p, out, duration + UP_SLACK_S)
    finally:
        kill_tree(p, out)
    assert rc == 0, log
    agents = json.loads((out / "agents.json").read_text())
    assert len({a["pid"] for a in agents}) >= 2 * len(sc.robots)  # a robot and a controller process per robot
    up = record.read(out / "run.mcap")
    assert not up.truncated
    ref = _sim(scn, tmp_path / "sim", duration)
    for r in sc.robots:
        assert pose_rate(up, r.name) >= 20.0, r.name
        if r.leader is None:
            continue
        assert_holds_like_sim(up, ref, sc, r.name, duration)
        assert up.formations[r.name]["state"][-1] == "stopped", r.name
        # its records in the order its ticks made them (a seq never goes back), whichever thread ticked
        key = "/" + transport.Keys(sc.fleet.namespace).formation(r.name)
        assert up.recorder["channels"][key]["restarts"] == 0, r.name


@pytest.mark.slow
def test_chain_holds_formation_close_to_fleet_sim(tmp_path):
    _holds_formation_close_to_sim(CHAIN5, tmp_path, 10.0)


@pytest.mark.slow
def test_tree_holds_formation_close_to_fleet_sim(tmp_path):
    _holds_formation_close_to_sim(TREE7, tmp_path, 8.0)


@pytest.mark.slow
def test_paper_case_runs_unchanged_under_fleet_up_close_to_fleet_sim(tmp_path):
    """Case 4 (leader on a circle, phi^d rotating at 0.2 pi rad/s): the hardest of the paper's four."""
    _holds_formation_close_to_sim(str(REPO / "configs" / "paper" / "case4.yaml"), tmp_path, 8.0)


@pytest.mark.slow
def test_killing_the_leader_stops_its_followers_within_a_second(tmp_path):
    sc = scenario.load(CHAIN5)
    out = tmp_path / "up"
    p = _up(CHAIN5, out, 8.0, "--restart", "never")  # the failsafes, not the supervisor (test_supervision.py)
    followers = [r.name for r in sc.robots if r.leader is not None]
    try:
        wait_file(out / "agents.json", UP_SLACK_S, p)
        wait_recorded(out / "run.mcap", lambda rec: _in_control(rec, followers, 2.0), UP_SLACK_S, p)
        victims = [a for a in json.loads((out / "agents.json").read_text()) if a["name"] == "leader"]
        assert {a["kind"] for a in victims} == {"sim_robot", "leader"}
        for a in victims:
            os.kill(a["pid"], signal.SIGKILL)
        t_kill_wall = time.time()
        rc, log = _finish(p, out, 8.0 + UP_SLACK_S)
    finally:
        kill_tree(p, out)
    assert rc != 0 and "sim_robot leader" in log and "leader leader" in log, log
    rec = record.read(out / "run.mcap")
    assert not rec.truncated, rec.problem
    t_kill = t_kill_wall - _start_s(rec)
    for r in sc.robots:
        if r.leader is None:
            continue
        pz = rec.poses[r.name]
        t = pz["t"]
        after = t >= t_kill + 1.0
        assert after.sum() > 50, r.name  # poses kept coming for the rest of the run
        assert np.abs(pz["v"][after]).max() < 0.01 and np.abs(pz["w"][after]).max() < 0.01, r.name
        dt = np.diff(t)
        speed = np.hypot(np.diff(pz["x"]), np.diff(pz["y"])) / np.maximum(dt, 1e-9)
        assert speed[t[1:] >= t_kill + 1.0].max() < 0.01, r.name
        f = rec.formations[r.name]
        late = [s for s, tt in zip(f["state"], f["t"], strict=True) if t_kill + 1.0 <= tt]
        assert late and all(s != "ok" for s in late), r.name
    f1 = rec.formations["f1"]
    assert "leader_lost" in f1["state"]
    assert "upstream_lost" in rec.formations["f2"]["state"]


@pytest.mark.slow
def test_sigint_gives_clean_exits(tmp_path):
    out = tmp_path / "up"
    p = _up(CHAIN5, out, 60.0)
    try:
        wait_file(out / "agents.json", UP_SLACK_S, p)
        agents = json.loads((out / "agents.json").read_text())
        time.sleep(2.0)
        p.send_signal(signal.SIGINT)
        rc, log = _finish(p, out, UP_SLACK_S)
    finally:
        kill_tree(p, out)
    assert rc == 0, log
    assert "stopping (SIGINT)" in log
    assert not any(pid_alive(a["pid"]) for a in agents)
    rec = record.read(out / "run.mcap")
    assert not rec.truncated
    for name, pz in rec.poses.items():  # stopped before the agents went away
        assert pz["v"][-1] == 0.0 and pz["w"][-1] == 0.0, name


@pytest.mark.slow
def test_hand_started_agent_rejoins_and_its_follower_resumes(tmp_path):
    """`fleet agent` by hand against `fleet up`'s endpoint: the replaced leader controller brings f1 back to ok,
    and the hand-started agent leaves by itself with status 0 after the run's stop order."""
    port = transport.free_port()
    out = tmp_path / "up"
    p = _up(CHAIN5, out, 9.0, "--restart", "never", "--listen", f"tcp/127.0.0.1:{port}")  # replaced by hand
    hand = None
    try:
        wait_file(out / "agents.json", UP_SLACK_S, p)
        wait_recorded(out / "run.mcap", lambda rec: _in_control(rec, ["f1"], 1.0), UP_SLACK_S, p)
        ctl = next(a for a in json.loads((out / "agents.json").read_text()) if a["kind"] == "leader")
        os.kill(ctl["pid"], signal.SIGKILL)
        t_kill = time.time()
        time.sleep(1.0)
        t_restart = time.time()
        hand = spawn(
            ["agent", "leader", "--scenario", CHAIN5, "--name", "leader", "--connect", f"tcp/127.0.0.1:{port}"],
            log=tmp_path / "hand.log",
        )
        rc, log = _finish(p, out, 9.0 + UP_SLACK_S)
        hand_rc = hand.wait(20)
    finally:
        kill_tree(p, out)
        if hand is not None:
            kill_tree(hand)
    assert rc != 0 and "leader leader" in log  # the killed controller is reported
    assert hand_rc == 0, (tmp_path / "hand.log").read_text()
    rec = record.read(out / "run.mcap")
    t_kill -= _start_s(rec)
    t_restart -= _start_s(rec)
    # the leader's robot, its controller gone, stopped by itself once its last command was cmd_timeout old
    lp = rec.poses["leader"]
    quiet = (lp["t"] > t_kill + scenario.load(CHAIN5).fleet.cmd_timeout + 0.1) & (lp["t"] < t_restart)
    assert quiet.any() and np.all(lp["v"][quiet] == 0.0) and np.all(lp["w"][quiet] == 0.0)
    f1 = rec.formations["f1"]
    states = [s for s, t in zip(f1["state"], f1["t"], strict=True) if t > t_kill]
    assert "leader_lost" in states
    lost_end = max(i for i, s in enumerate(states) if s == "leader_lost")
    assert "ok" in states[lost_end + 1 :]  # resumed after the new controller joined (then the run's stop)


@pytest.mark.slow
def test_killing_the_recorder_leaves_a_readable_recording(tmp_path):
    out = tmp_path / "up"
    p = _up(CHAIN5, out, 6.0)
    robots = {r.name for r in scenario.load(CHAIN5).robots}
    try:
        wait_file(out / "agents.json", UP_SLACK_S, p)
        # what was flushed before the kill is what the file must still give back
        wait_recorded(out / "run.mcap", lambda rec: _poses_past(rec, robots, 2.0), UP_SLACK_S, p)
        rec_pid = next(a["pid"] for a in json.loads((out / "agents.json").read_text()) if a["kind"] == "recorder")
        os.kill(rec_pid, signal.SIGKILL)
        rc, log = _finish(p, out, 6.0 + UP_SLACK_S)
    finally:
        kill_tree(p, out)
    assert rc != 0 and "recorder" in log
    rec = record.read(out / "run.mcap")
    assert rec.truncated
    assert set(rec.poses) == robots
    assert _poses_past(rec, robots, 2.0)


def test_bad_connect_endpoint_is_a_clear_error(tmp_path):
    port = transport.free_port()  # nobody listens there
    base = ["agent", "sim_robot", "--scenario", CHAIN5, "--name", "f1", "--connect-timeout", "1"]
    p = spawn([*base, "--connect", f"tcp/127.0.0.1:{port}"])
    try:
        text, _ = p.communicate(timeout=30)
    finally:
        kill_tree(p)
    assert p.returncode == 1
    lines = text.decode().strip().splitlines()
    assert len(lines) == 1 and "cannot open the Zenoh session" in lines[0] and str(port) in lines[0]
    p = spawn([*base, "--connect", "nonsense/1.2.3.4:1"])
    try:
        text, _ = p.communicate(timeout=30)
    finally:
        kill_tree(p)
    assert p.returncode == 1 and "nonsense" in text.decode()


def test_bad_scenario_and_role_exit_2_with_one_line(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("robots: [{name: a}]\nfleet: {rate: 5}\n")
    for args in (
        ["up", str(bad), "--out", str(tmp_path / "o")],
        ["agent", "follower", "--scenario", CHAIN5, "--name", "leader"],
        ["agent", "sim_robot", "--scenario", CHAIN5, "--name", "nobody"],
    ):
        p = spawn(args)
        try:
            text, _ = p.communicate(timeout=30)
        finally:
            kill_tree(p)
        lines = text.decode().strip().splitlines()
        assert p.returncode == 2 and len(lines) == 1, (args, lines)


def test_sigint_ends_a_hand_started_agent_cleanly(tmp_path):
    """A robot agent started by hand (its own run start, listening on its own endpoint): SIGINT -> status 0."""
    port = transport.free_port()
    args = ["agent", "sim_robot", "--scenario", CHAIN5, "--name", "f1", "--listen", f"tcp/127.0.0.1:{port}"]
    p = spawn([*args, "--start-at", str(time.time())])
    try:
        time.sleep(3.0)
        assert p.poll() is None
        p.send_signal(signal.SIGINT)
        text, _ = p.communicate(timeout=20)
    finally:
        kill_tree(p)
    assert p.returncode == 0, text
    assert text.strip() == b""


@pytest.mark.slow
def test_fleet_split_between_fleet_up_and_hand_started_agents(tmp_path):
    """The two-machine setup on one host: `fleet up --only` runs part of the chain and listens; the rest joins
    with `fleet agent --connect`; the run waits for them, records every robot, and they leave by themselves."""
    sc = scenario.load(CHAIN5)
    port = transport.free_port()
    ep = f"tcp/127.0.0.1:{port}"
    out = tmp_path / "up"
    p = _up(CHAIN5, out, 6.0, "--only", "leader,f1,f2", "--listen", ep)
    hands = []
    try:
        for robot in ("f3", "f4"):
            for kind in ("sim_robot", "follower"):
                hands.append(
                    spawn(
                        ["agent", kind, "--scenario", CHAIN5, "--name", robot, "--connect", ep],
                        log=tmp_path / f"{robot}.{kind}.log",
                    )
                )
        rc, log = _finish(p, out, 6.0 + UP_SLACK_S)
        hand_rcs = [h.wait(20) for h in hands]
    finally:
        kill_tree(p, out)
        for h in hands:
            kill_tree(h)
    assert rc == 0, log
    assert hand_rcs == [0, 0, 0, 0]
    assert {a["name"] for a in json.loads((out / "agents.json").read_text())} == {"_run", "leader", "f1", "f2"}
    rec = record.read(out / "run.mcap")
    assert set(rec.poses) == {r.name for r in sc.robots}
    for name in ("f3", "f4"):
        f = rec.formations[name]
        assert "ok" in f["state"] and pose_rate(rec, name) >= 20.0


def _established_tcp(pid: int) -> int:
    """How many established TCP connections process ``pid`` holds (its socket inodes in /proc/net/tcp{,6})."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            link = os.readlink(fd)
        except OSError:
            continue
        if link.startswith("socket:["):
            inodes.add(link[8:-1])
    n = 0
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as f:
            for row in f.readlines()[1:]:
                cols = row.split()
                n += cols[3] == "01" and cols[9] in inodes  # 01: ESTABLISHED
    return n


def test_a_fleet_beyond_the_mesh_limit_runs_its_agents_as_clients_and_its_followers_stay_in_control(tmp_path):
    """Beyond ``up.MESH_MAX_AGENTS`` agents, fleet up starts them as clients of its router: each holds one link
    (to the router), not one to every other agent, and the chain still runs: fleet up ends well, and every
    follower (its stats) ticked in ``ok`` for most of the run.  No recorder: on a machine busy with other tests
    the recorder of a fleet this size loses messages (docs/performance.md), which is not what this test is about."""
    from fleet import up

    n_robots = up.MESH_MAX_AGENTS // 2 + 1  # a robot and a controller each: over the limit
    rows = ["  - name: r0", "    motion: {kind: segments, segments: [{duration: 30, v: 0.2}]}"]
    for i in range(1, n_robots):
        rows += [
            f"  - name: r{i}",
            f"    leader: r{i - 1}",
            "    offset: {l: 1.5, phi: 5*pi/4}",
            "    initial_relative: {lx: -1.1, ly: -1.0, e_theta: 0.1}",
        ]
    scn = tmp_path / "long.yaml"
    scn.write_text(
        "name: long\nstep: 0.01\nduration: 30\ncontrol:\n  beta: {kind: constant, value: 0.2}\n"
        "  limits: {v_max: 1.2, w_max: 5.0}\nrobots:\n" + "\n".join(rows) + "\n"
    )
    out, stats = tmp_path / "up", tmp_path / "stats"
    duration = 8.0
    p = _up(str(scn), out, duration, "--no-recorder", "--stats", str(stats))
    try:
        wait_file(out / "agents.json", UP_SLACK_S, p)
        agents = json.loads((out / "agents.json").read_text())
        assert len(agents) == 2 * n_robots > up.MESH_MAX_AGENTS
        links = {}
        for a in agents:
            argv = Path(f"/proc/{a['pid']}/cmdline").read_bytes().split(b"\0")
            assert b"--mode" in argv and argv[argv.index(b"--mode") + 1] == b"client", (a, argv)
            links[f"{a['name']}.{a['kind']}"] = _established_tcp(a["pid"])
        assert all(n == 1 for n in links.values()), links  # the router only: no mesh
        rc, log = _finish(p, out, duration + UP_SLACK_S)
    finally:
        kill_tree(p, out)
    assert rc == 0, log
    for i in range(1, n_robots):
        st = json.loads((stats / f"r{i}.follower.json").read_text())
        # in control for most of the run: over half of the ticks a 50 Hz follower runs in it
        assert st["ok_ticks"] > 0.5 * 50 * duration, (f"r{i}", st)
