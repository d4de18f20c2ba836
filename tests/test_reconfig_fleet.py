"""System tests: changing the formation of a running `fleet up` (real processes over real Zenoh).

One run of a chain of three followers (pose mode, so each formation record names its leader): the
scenario's own change at t = 4 s (f3 to the leader), then `fleet set` asks for a cycle (rejected, with
the reason, exit 2) and for a new leader and offset of f2 (accepted, with its instant, exit 0).  From
the recording: each change is recorded once on /fleet/_run/formation, every follower applies each at
its instant (no record before it names the new leader, none at or after it the old one), and the
rejected one changed nothing.  The run is stopped (SIGINT) once the recording is past the last change,
so a busy machine makes the test longer, not wrong.
"""

from __future__ import annotations

import math
import re
import signal
import subprocess
import sys

import pytest
import yaml
from fleetcheck import REPO, kill_tree, spawn, wait_file, wait_recorded

from fleet import record

pytestmark = pytest.mark.slow

UP_SLACK_S = 90.0  # startup and the changes on a busy 2-core machine
SCENARIO = {
    "name": "reconfig-fleet",
    "step": 0.01,
    "duration": 120.0,
    "control": {"law": "virtual_tracking", "limits": {"v_max": 1.2, "w_max": 5.0}},
    "robots": [
        {"name": "leader", "initial": {"x": 0.0, "y": 0.0, "theta": 0.0}, "motion": {"kind": "constant", "v": 0.2}},
        {
            "name": "f1",
            "leader": "leader",
            "offset": {"l": 1.2, "phi": "pi"},
            "initial_relative": {"lx": -1.2, "ly": 0},
        },
        {"name": "f2", "leader": "f1", "offset": {"l": 1.2, "phi": "pi"}, "initial_relative": {"lx": -1.2, "ly": 0}},
        {"name": "f3", "leader": "f2", "offset": {"l": 1.2, "phi": "pi"}, "initial_relative": {"lx": -1.2, "ly": 0}},
    ],
    "changes": [{"at": 4.0, "robots": {"f3": {"leader": "leader", "offset": {"l": 1.5, "phi": "3*pi/4"}}}}],
}


def _set(out, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "fleet.cli", "set", str(out), *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )


def _records_past(rec: record.Recording, followers: list[str], t: float) -> bool:
    return all(
        n in rec.formations and rec.formations[n]["t"].size and rec.formations[n]["t"][-1] > t for n in followers
    )


def _leaders_split_at(f: dict, t_c: float, old: str, new: str) -> None:
    """Every record before ``t_c`` names ``old``, every one at or after it ``new``: applied at the instant."""
    before = {lead for lead, t in zip(f["leaders"], f["t"], strict=True) if t < t_c}
    after = {lead for lead, t in zip(f["leaders"], f["t"], strict=True) if t >= t_c}
    assert before == {old} and after == {new}, (t_c, before, after)


def test_formation_changes_in_a_running_fleet(tmp_path):
    scn = tmp_path / "reconfig.yaml"
    scn.write_text(yaml.safe_dump(SCENARIO, sort_keys=False))
    change = tmp_path / "change.yaml"
    change.write_text(
        yaml.safe_dump({"robots": {"f2": {"leader": "leader", "offset": {"l": 1.5, "phi": 5 * math.pi / 4}}}})
    )
    out = tmp_path / "up"
    followers = ["f1", "f2", "f3"]
    p = spawn(["up", str(scn), "--out", str(out), "--plain"], log=tmp_path / "up.log")
    try:
        wait_file(out / "control.json", UP_SLACK_S, p)
        wait_recorded(out / "run.mcap", lambda rec: _records_past(rec, followers, 5.0), UP_SLACK_S, p)
        # a cycle: rejected with its reason, exit 2, no traceback
        bad = _set(out, "--robot", "f1", "--leader", "f2")
        assert bad.returncode == 2, bad
        assert "rejected" in bad.stderr and "cycle in the formation" in bad.stderr and "Traceback" not in bad.stderr
        # an unknown robot, and a bad flag: the same
        for args in (("--robot", "f9", "--leader", "f1"), ("--robot", "f2", "--l", "-1")):
            r = _set(out, *args)
            assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, r
        good = _set(out, "--file", str(change))
        assert good.returncode == 0, good
        t_set = float(re.search(r"applies at t = ([0-9.]+) s", good.stdout).group(1))
        _untrusted(out)
        wait_recorded(out / "run.mcap", lambda rec: _records_past(rec, followers, t_set + 1.0), UP_SLACK_S, p)
        p.send_signal(signal.SIGINT)
        rc = p.wait(UP_SLACK_S)
    finally:
        kill_tree(p, out)
    log = (tmp_path / "up.log").read_text(errors="replace")
    assert rc == 0, log
    rec = record.read(out / "run.mcap")
    assert not rec.truncated, rec.problem
    # each accepted change recorded once, the rejected ones not at all
    assert [(c.version, c.source) for c in rec.changes] == [(1, "scenario"), (2, "fleet set")], rec.changes
    v1, v2 = rec.changes
    assert v1.t == 4.0 and v2.t == pytest.approx(t_set, abs=0.01)
    tree2 = {s.name: s for s in v2.robots}
    assert (tree2["f1"].leader, tree2["f2"].leader, tree2["f3"].leader) == ("leader", "leader", "leader")
    assert tree2["f2"].l == 1.5 and tree2["f2"].phi == pytest.approx(5 * math.pi / 4)
    # every follower applies each change at its instant
    f = rec.formations
    _leaders_split_at(f["f3"], v1.t, "f2", "leader")
    _leaders_split_at(f["f2"], v2.t, "f1", "leader")
    # the rejected request left the formation as it was: f1 follows the leader throughout
    assert set(f["f1"]["leaders"]) == {"leader"}
    # the robots that moved approach their new slots (noted) from their first record at the instant
    for name, c in (("f3", v1), ("f2", v2)):
        i = next(k for k, t in enumerate(f[name]["t"]) if t >= c.t)
        assert "transition" in f[name]["note"][i] or f[name]["state"][i] != "ok", (name, f[name]["note"][i])
    # what _untrusted sent was counted and dropped by the recorder (and changed nothing above)
    rejected = rec.recorder.get("rejected", {})
    assert sum(n for why, n in rejected.items() if why.startswith("formation change")) >= 3, rejected
    assert rec.recorder.get("rejected_total") == sum(rejected.values())
    for name in followers:  # each follower said it dropped them (its rate-limited line)
        assert "/_run/formation" in (out / "logs" / f"{name}.follower.log").read_text(errors="replace"), name


def _untrusted(out) -> None:
    """Bad formation changes on <ns>/_run/formation (not JSON, a cycle of this run, a tree of another run)
    and a bad request on <ns>/_run/set: dropped and counted by every receiver, answered `rejected`."""
    import json
    import time

    from fleet import messages, reconfig, transport

    ctl = json.loads((out / "control.json").read_text())
    conf = transport.make_config("client", [ctl["connect"]])
    cycle = [
        messages.TreeSlot("leader", None),
        messages.TreeSlot("f1", "f3", 1.2, math.pi),
        messages.TreeSlot("f2", "f1", 1.2, math.pi),
        messages.TreeSlot("f3", "f2", 1.2, math.pi),
    ]
    with transport.open_session(conf, "for the test") as s:
        pub = s.declare_publisher(reconfig.change_key(ctl["namespace"]))
        time.sleep(0.5)  # the publisher's routes to the subscribers (no sample is lost to a cold start)
        for data in (
            b"not json",
            messages.encode_formation_change(messages.FormationChange(99, 0, 1.0, tuple(cycle), ctl["run_id"])),
            messages.encode_formation_change(messages.FormationChange(98, 0, 1.0, tuple(cycle[:1]), "abc")),
        ):
            pub.put(data)
        replies = list(s.get(reconfig.set_key(ctl["namespace"]), payload=b'{"robots": 7}', timeout=10.0))
        ans = messages.decode_set_reply(replies[0].ok.payload.to_bytes())
        assert not ans.accepted and "not a set request" in ans.reason
        time.sleep(0.5)
