"""Several machines, tested for real on one (issue 13, item 3): hosts as network namespaces, links as a proxy.

Hosts a, b, c are Linux network namespaces joined through a fourth, the wan, that forwards
nothing (tests/netns.py): the only path from b or c to a is a userspace TCP proxy in the wan
(tests/tcpproxy.py) that delays, jitters and cuts.  a runs `fleet up` (the leader, the recorder,
the fleet's Zenoh router); b and c each run a recorder that is their own Zenoh router, connected
to a's through their proxy, and one follower each (f1 on b, f2 on c: its sim_robot and its
controller).  Everything is a real process over real Zenoh; nothing of ours is mocked.

What is asserted is the fleet's behaviour, read from the recordings (a's, and b's and c's own,
which go on recording while their link is cut), never how fast the machine is:

- with 20 ms (+-2 ms) each way on every link, the formation holds as close to `fleet sim` of the
  same scenario with ``measurement: {delay: 0.02}`` as a loopback fleet does (test_zenoh_fleet's
  margins: tail errors within 0.1 m, the 95th percentile within sim's worst + 0.1 m, the worst
  within + 0.3 m), and every command answers a leader pose that crossed the proxy (its latency
  is at least the added delay);
- a cut link stops the cut-off follower: no record of f1 later than the cut + ``stale_after``
  commands anything but zero or says ``ok`` until the link heals (a leader pose crossing the
  link is stamped before the cut, and staleness is judged by stamp), its robot is at rest, and
  it is ``ok`` again after the heal; f2, whose link stayed up, stays in formation; `fleet up`
  says f1's pose stream has a hole and exits 3;
- nothing is left running: every agent leaves by itself after the run, no process is left in
  any namespace, and the namespaces are gone.
"""

from __future__ import annotations

import collections
import json
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from fleetcheck import FLEET, NOT_OK_MAX, REPO, assert_holds_like_sim, wait_recorded
from netns import PLACES, ROUTER_PORT, Fleet, Hosts, made_hosts, write_scenario

from fleet import record, scenario

pytestmark = pytest.mark.slow  # each test runs a fleet over three namespaces

SLACK_S = 90.0  # start-up and shutdown of 11 processes on a busy 2-core machine, on top of the run
DELAY_MS, JITTER_MS = 20.0, 2.0


@pytest.fixture
def hosts():
    with made_hosts() as h:
        yield h


def _sim(scn: Path, out: Path) -> record.Recording:
    p = subprocess.run([*FLEET, "sim", str(scn), "--out", str(out), "--no-figures"], cwd=REPO, capture_output=True)
    assert p.returncode == 0, p.stderr
    return record.read(out / "run.mcap")


def _start_s(rec: record.Recording) -> float:
    return int(rec.metadata["start_ns"]) * 1e-9


def _states(f: dict, t0: float, t1: float) -> np.ndarray:
    keep = (f["t"] > t0) & (f["t"] <= t1)
    return np.asarray(f["state"])[keep]


def _ok_after(rec: record.Recording, robot: str, t_s: float) -> bool:
    f = rec.formations.get(robot)
    return f is not None and any(s == "ok" and t > t_s for s, t in zip(f["state"], f["t"], strict=True))


def _nothing_left(h: Hosts, fl: Fleet, proxies: list) -> None:
    """Every agent of b and c left by itself with status 0, nothing runs in any namespace, the namespaces go."""
    assert all(rc == 0 for rc in fl.agent_exits().values()), fl.agent_exits()
    for p in proxies:
        p.quit()
    for host in (*PLACES.values(), "wan"):
        assert h.pids(host) == [], (host, h.pids(host))
    h.close()
    assert h.listed() == []


def test_formation_holds_across_hosts_with_delay_close_to_fleet_sim(hosts, tmp_path):
    h: Hosts = hosts
    duration = 16.0
    scn = write_scenario(tmp_path / "multihost.yaml", duration, delay_s=DELAY_MS * 1e-3)
    sc = scenario.load(scn)
    # No path between hosts but the proxies: b cannot reach a's router, only its proxy.
    assert not h.reachable("b", h.addr("a"), ROUTER_PORT)
    proxies = [h.proxy(host, DELAY_MS, JITTER_MS) for host in ("b", "c")]
    fl = Fleet(h, scn, tmp_path / "run", duration)
    fl.start()
    rc = fl.finish(duration + SLACK_S)
    log = fl.up_log.read_text(errors="replace")
    assert rc == 0, log
    carried = [p.stats() for p in proxies]
    assert all(s["up"] > 0 and s["down"] > 0 for s in carried), carried
    up = record.read(fl.out("a") / "run.mcap")
    assert not up.truncated
    ref = _sim(scn, tmp_path / "sim")
    for r in sc.robots:
        if r.leader is None:
            continue
        assert_holds_like_sim(up, ref, sc, r.name, duration)  # the margins of loopback (test_zenoh_fleet)
        # Every command answers a leader pose from host a: it crossed the proxy, so it is at least that late.
        lat = fl.robot_stats()[f"{r.name}.sim_robot"]["latency_ms"]
        assert len(lat) > 100 and min(lat) >= DELAY_MS - JITTER_MS, (r.name, min(lat))
    _nothing_left(h, fl, proxies)


def test_a_cut_link_stops_the_cut_off_follower_and_it_resumes_when_the_link_heals(hosts, tmp_path):
    h: Hosts = hosts
    duration = 24.0
    scn = write_scenario(tmp_path / "multihost.yaml", duration)
    sc = scenario.load(scn)
    stale = sc.fleet.stale_after
    proxies = {host: h.proxy(host) for host in ("b", "c")}
    fl = Fleet(h, scn, tmp_path / "run", duration)
    fl.start()
    b_mcap, c_mcap = fl.out("b") / "run.mcap", fl.out("c") / "run.mcap"
    # Cut once both followers are in formation, as b and c record it.
    wait_recorded(b_mcap, lambda rec: _ok_after(rec, "f1", 2.0), SLACK_S, fl.up)
    wait_recorded(c_mcap, lambda rec: _ok_after(rec, "f2", 2.0), SLACK_S, fl.up)
    before = proxies["b"].stats()
    t_cut_wall = proxies["b"].cut()
    # Hold the cut until b has recorded f1 stopped, and for a few seconds in all.
    rec_b = wait_recorded(b_mcap, lambda rec: "leader_lost" in _states(rec.formations["f1"], 0, 1e9), SLACK_S)
    start = _start_s(rec_b)
    t_cut = t_cut_wall - start
    time.sleep(max(0.0, t_cut + 3.0 - (time.time() - start)))
    during_cut = proxies["b"].stats()
    t_heal = proxies["b"].heal() - start
    # The cut was one: bytes kept coming and were dropped, and b's router tried to reconnect and was reset.
    assert during_cut["dropped"] > before["dropped"] and during_cut["refused"] > before["refused"], during_cut
    assert t_heal < duration - 3.0, "the run ended before the link could heal: a machine far too busy"
    wait_recorded(b_mcap, lambda rec: _ok_after(rec, "f1", t_heal), SLACK_S, fl.up)
    rc = fl.finish(duration + SLACK_S)
    log = fl.up_log.read_text(errors="replace")

    rec_b, rec_c = record.read(b_mcap), record.read(c_mcap)
    f1 = rec_b.formations["f1"]
    t = f1["t"]
    cut_off = (t > t_cut + stale) & (t <= t_heal)
    states = np.asarray(f1["state"])[cut_off]
    assert states.size > 0, "no record of f1 while its link was cut"
    assert set(states) <= {"leader_lost", "upstream_lost", "stale_pose"}, collections.Counter(states)
    assert np.all(np.asarray(f1["v_cmd"])[cut_off] == 0.0) and np.all(np.asarray(f1["w_cmd"])[cut_off] == 0.0)
    # Its robot halts on the zero command, and would by itself once commands are cmd_timeout old.
    pz = rec_b.poses["f1"]
    rest = (pz["t"] > t_cut + stale + sc.fleet.cmd_timeout) & (pz["t"] <= t_heal)
    assert rest.sum() > 10 and np.all(pz["v"][rest] == 0.0) and np.all(pz["w"][rest] == 0.0)
    assert _ok_after(rec_b, "f1", t_heal)
    # f2's link stayed up: it stayed in formation through f1's cut.
    f2 = rec_c.formations["f2"]
    during = _states(f2, t_cut, t_heal + 1.0)
    assert during.size > 0 and np.mean(during != "ok") <= NOT_OK_MAX, collections.Counter(during)
    # Host a lost f1 for the cut (and said so, exit 3), never f2.
    assert rc == 3, log
    lost = [line for line in log.splitlines() if line.startswith("error: lost data")]
    assert lost and " f1 " in lost[0] and " f2 " not in lost[0], log
    print(json.dumps({"t_cut": t_cut, "t_heal": t_heal}))
    _nothing_left(h, fl, list(proxies.values()))
