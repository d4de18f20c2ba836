"""An intruder on another host is refused (issue 13, item 4, across namespaces): `fleet up --secure` on host a,
f1 on host b (clients of a's router over mutual TLS, through b's proxy), an intruder on host c.

The hosts are network namespaces joined only through the proxies in the wan (tests/netns.py), so the
intruder reaches a's router the way a machine on the network would: through c's link.  It is a process
of the test's own in c's namespace (``INTRUDER``) that

1. tries to connect with no certificate (TLS, trusting the fleet's CA: a stranger who knows the CA), and
   with plain TCP to the TLS port: neither session opens;
2. connects with f1's follower certificate and key (a stolen robot's), subscribes to the leader's pose (it
   may: a follower reads every pose), and puts a leader command no controller of this fleet sends, and a
   pose of f2 far from anywhere the fleet goes.

The router denies those puts (the policy of `fleet keys init`), so the recording on a shows the leader
driving only as its motion says and f2 only where it is, while the intruder heard the leader: it was
connected, the denial is the policy's, not a session that saw nothing.  The fleet, with f1 on another
host under TLS, holds formation, and nothing is left running afterwards.

Skips, saying why, where network namespaces cannot be made, or when this checkout has no `--secure`.
"""

from __future__ import annotations

import collections
import json
import subprocess
import sys
import time

import numpy as np
import pytest
from fleetcheck import wait_recorded
from netns import ROUTER_PORT, Hosts, made_hosts, write_scenario

from fleet import record, scenario

pytestmark = pytest.mark.slow  # a fleet over three namespaces

keys = pytest.importorskip("fleet.keys", reason="this checkout has no `fleet keys` (issue 13, item 2)")

SLACK_S = 90.0
NOT_OK_MAX = 0.05  # as test_zenoh_fleet: the share of a follower's records that may be a failsafe
# What the intruder puts: the leader drives at 0.3 m/s turning at most 0.15 rad/s; f2 is never 100 m east.
EVIL_V, EVIL_W, EVIL_X = 1.0, 4.0, 100.0

INTRUDER = r"""
import json, sys, time
from fleet import keys, messages, transport

ks, ep, out = sys.argv[1], sys.argv[2], sys.argv[3]
evil_v, evil_w, evil_x = 1.0, 4.0, 100.0
res = {}

def refused(conf):
    try:
        s = transport.open_session(conf, "intruder")
    except transport.TransportError as e:
        return str(e)
    s.close()
    return ""

# A stranger who knows the fleet's CA but holds no certificate of it; then plain TCP to the TLS port.
bare = transport.make_config("client", [ep], connect_timeout=3.0)
bare.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(f"{ks}/{keys.CA_CERT}"))
res["bare_tls"] = refused(bare)
res["plain_tcp"] = refused(transport.make_config("client", [ep.replace("tls/", "tcp/")], connect_timeout=3.0))

# f1's follower certificate and key: connected, allowed to read, not to drive the leader or fake a pose.
conf = transport.make_config(None, [ep], connect_timeout=10.0, base=transport.secure_config(ks, "f1.follower"))
saw = []
with transport.open_session(conf, "intruder with f1's certificate") as s:
    sub = s.declare_subscriber("fleet/leader/pose", lambda x: saw.append(1))
    time.sleep(1.0)
    res["t0"] = time.time()
    for i in range(150):
        now_ns = time.time_ns()
        s.put("fleet/leader/cmd_vel", messages.encode_cmd(evil_v, evil_w, now_ns, seq=i))
        s.put("fleet/f2/pose", messages.encode_pose_stamped(1.0, evil_x, 0.0, 0.0, 0.0, 0.0, now_ns, seq=i))
        time.sleep(0.01)
    res["t1"] = time.time()
    time.sleep(0.3)
    res["saw_leader_poses"] = len(saw)
    sub.undeclare()
open(out, "w").write(json.dumps(res))
"""


@pytest.fixture
def hosts():
    with made_hosts() as h:
        yield h


def test_an_intruder_on_another_host_cannot_connect_without_a_certificate_nor_drive_with_f1s(hosts, tmp_path):
    h: Hosts = hosts
    duration = 14.0
    scn = write_scenario(tmp_path / "multihost.yaml", duration)
    sc = scenario.load(scn)
    ks = tmp_path / "keys"
    # The router's certificate names every address it is reached at: a's own, and the wan's on b's and c's links.
    keys.init(sc, ks, hosts=[h.addr("a"), h.wan_addr("b"), h.wan_addr("c")])
    proxies = [h.proxy(host) for host in ("b", "c")]
    logs = tmp_path / "logs"
    logs.mkdir()
    out = tmp_path / "a"
    up_log = logs / "a.fleet_up.log"
    up = h.fleet(
        "a",
        [
            *("up", str(scn), "--secure", str(ks), "--only", "leader,f2", "--listen", f"tls/0.0.0.0:{ROUTER_PORT}"),
            *("--duration", str(duration), "--out", str(out), "--plain"),
        ],
        up_log,
    )
    t_end = time.time() + SLACK_S
    while not h.reachable("wan", h.addr("a"), ROUTER_PORT):  # fleet up's router listens (TLS; a TCP probe)
        assert up.poll() is None and time.time() < t_end, up_log.read_text()
        time.sleep(0.2)
    b_ep = f"tls/{h.wan_addr('b')}:{ROUTER_PORT}"
    agents = {
        kind: h.fleet(
            "b",
            [
                *("agent", kind, "--scenario", str(scn), "--name", "f1", "--secure", str(ks)),
                *("--connect", b_ep, "--connect-timeout", "30"),
            ],
            logs / f"b.f1.{kind}.log",
        )
        for kind in ("sim_robot", "follower")
    }
    rec = wait_recorded(
        out / "run.mcap",
        lambda r: all(
            f in r.formations and any(s == "ok" and t > 2.0 for s, t in zip(r.formations[f]["state"], r.formations[f]["t"], strict=True))
            for f in ("f1", "f2")
        ),
        SLACK_S,
        up,
    )  # fmt: skip
    start = int(rec.metadata["start_ns"]) * 1e-9
    res_file = tmp_path / "intruder.json"
    c_ep = f"tls/{h.wan_addr('c')}:{ROUTER_PORT}"
    intruder = subprocess.run(
        h.cmd("c", [sys.executable, "-c", INTRUDER, str(ks), c_ep, str(res_file)]),
        capture_output=True,
        text=True,
        timeout=SLACK_S,
    )
    assert intruder.returncode == 0, intruder.stderr
    res = json.loads(res_file.read_text())
    try:
        rc = up.wait(duration + SLACK_S)
        for p in agents.values():
            p.wait(SLACK_S)  # started by hand: they leave by themselves after the run's stop
    except subprocess.TimeoutExpired:
        pytest.fail("the fleet did not end by itself")
    log = up_log.read_text(errors="replace")
    assert rc == 0, log
    assert all(p.returncode == 0 for p in agents.values()), {k: p.returncode for k, p in agents.items()}

    # 1. No certificate of the fleet's CA, or no TLS at all: no session.
    assert "cannot open" in res["bare_tls"] and "cannot open" in res["plain_tcp"], res
    # 2. With f1's certificate: connected and reading the leader's pose ...
    assert res["saw_leader_poses"] > 10, res
    # ... but the leader never drove as it said, and f2 was never where it said.
    up_rec = record.read(out / "run.mcap")
    lead = up_rec.poses["leader"]
    t0, t1 = res["t0"] - start, res["t1"] - start
    during = (lead["t"] >= t0) & (lead["t"] <= t1 + 0.5)
    assert during.sum() > 10
    assert np.all(np.abs(lead["w"][during]) < 1.0) and np.all(lead["v"][during] < 0.5)
    assert np.all(np.abs(up_rec.poses["f2"]["x"]) < EVIL_X / 2)
    # The fleet, f1 on another host under mutual TLS, stayed in formation.
    for name in ("f1", "f2"):
        f = up_rec.formations[name]
        states = np.asarray(f["state"])[(f["t"] > 1.0) & (f["t"] < duration)]
        assert states.size > 0 and np.mean(states != "ok") <= NOT_OK_MAX, (name, collections.Counter(states))
    # Nothing left running, no namespace left.
    for p in proxies:
        p.quit()
    for host in ("a", "b", "c", "wan"):
        assert h.pids(host) == [], (host, h.pids(host))
    h.close()
    assert h.listed() == []
