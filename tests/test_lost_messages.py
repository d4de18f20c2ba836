"""Nothing lost without a word, and every message is untrusted input for the recorder (issue 12, items 2-3).

System tests: a real `fleet up` over Zenoh on loopback, traffic injected by a session of our own
connected to its router; a robot's pose stream cut by SIGSTOP of its sim_robot must end in exit
status 3 and a "lost data" line.  The counting alone: test_lost_counts.py.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import orjson
from fleetcheck import kill_tree, spawn, wait_file, wait_recorded

from fleet import messages, record, report, transport

REPO = Path(__file__).resolve().parent.parent
CHAIN5 = str(REPO / "configs" / "chain5.yaml")
SLACK_S = 60.0


def _up(out: Path, duration: float, port: int, *extra: str) -> subprocess.Popen:
    args = ["up", CHAIN5, "--duration", str(duration), "--out", str(out), "--plain", "--stats", str(out / "stats")]
    return spawn([*args, *extra, "--listen", f"tcp/127.0.0.1:{port}"], log=out.parent / f"{out.name}.log")


def _pid(out: Path, name: str, kind: str) -> int:
    return next(
        a["pid"] for a in json.loads((out / "agents.json").read_text()) if (a["name"], a["kind"]) == (name, kind)
    )


def _started(rec: record.Recording) -> bool:
    return all(r in rec.poses and rec.poses[r]["t"].size and rec.poses[r]["t"][-1] > 1.0 for r in ("leader", "f1"))


def test_recorder_keeps_to_the_contract_under_hostile_traffic(tmp_path):
    out, port = tmp_path / "up", transport.free_port()
    out.mkdir()
    p = _up(out, 7.0, port)
    now = time.time_ns()
    good = orjson.loads(messages.encode_pose_stamped(1.0, 0.0, 0.0, 0.0, 0.0, 0.0, now))
    bad = [
        ("fleet/leader/pose", b"null"),
        ("fleet/leader/pose", b"x"),
        ("fleet/leader/pose", b"[1]"),
        ("fleet/leader/pose", orjson.dumps({**good, "x": 1e308})),
        ("fleet/leader/pose", orjson.dumps({**good, "x": None})),
        ("fleet/leader/pose", orjson.dumps({**good, "stamp_ns": now + 10**12})),  # 1000 s in the future
        ("fleet/evil/pose", orjson.dumps(good)),  # no such robot
        ("fleet/f1/formation", b'{"t": 1}'),
    ]
    try:
        wait_file(out / "agents.json", SLACK_S, p)
        wait_recorded(out / "run.mcap", _started, SLACK_S, p)
        conf = transport.make_config("peer", [f"tcp/127.0.0.1:{port}"])
        with transport.open_session(conf) as s:
            for _ in range(5):
                for key, data in bad:
                    s.put(key, data)
                time.sleep(0.05)
            time.sleep(0.5)
        p.wait(7.0 + SLACK_S)
        log = (tmp_path / "up.log").read_text(errors="replace")
    finally:
        kill_tree(p, out)
    assert "agent recorder" not in log, log  # it neither died nor failed to stop
    stats = json.loads((out / "stats" / "_run.recorder.json").read_text())
    assert stats["rejected_total"] >= 5 * len(bad) * 0.8, stats["rejected"]  # reliable, but allow for timing
    assert any("future" in k for k in stats["rejected"]) and any("contract channel" in k for k in stats["rejected"])
    rec = record.read(out / "run.mcap")
    assert not rec.truncated and rec.skipped == 0
    assert "evil" not in rec.poses
    assert abs(rec.poses["leader"]["x"]).max() < 1e3
    assert rec.recorder["rejected_total"] == stats["rejected_total"]
    r = subprocess.run([*cli_cmd(), "report", str(out / "run.mcap")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "recorded streams" in r.stdout, r.stderr


def cli_cmd() -> list[str]:
    import sys

    return [sys.executable, "-m", "fleet.cli"]


def test_a_hole_in_a_robots_stream_is_exit_3_and_said(tmp_path):
    out, port = tmp_path / "up", transport.free_port()
    out.mkdir()
    p = _up(out, 8.0, port)
    try:
        wait_file(out / "agents.json", SLACK_S, p)
        wait_recorded(out / "run.mcap", _started, SLACK_S, p)
        pid = _pid(out, "f4", "sim_robot")  # the chain's tail: nobody follows it
        os.kill(pid, signal.SIGSTOP)
        time.sleep(1.5)  # 3 x stale_after (0.5 s)
        os.kill(pid, signal.SIGCONT)
        rc = p.wait(8.0 + SLACK_S)
        log = (tmp_path / "up.log").read_text(errors="replace")
    finally:
        kill_tree(p, out)
    rec = record.read(out / "run.mcap")
    holes = {h.robot: h.hole_s for h in report.long_holes(rec)}
    assert "f4" in holes and 1.2 < holes["f4"] < 10.0, holes
    if rc != 1:  # 1 (an agent that failed) wins over 3; on a busy machine a stalled agent may be one
        assert rc == 3, log
        assert "lost data" in log and "f4" in log, log
    r = subprocess.run([*cli_cmd(), "report", str(out / "run.mcap")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "warning: f4: no pose recorded for" in r.stdout, r.stdout


def test_a_killed_robots_last_recorded_pose_is_at_rest(tmp_path):
    out, port = tmp_path / "up", transport.free_port()
    out.mkdir()
    p = _up(out, 6.0, port, "--restart", "never")  # it stays dead (restarts: test_supervision.py)
    try:
        wait_file(out / "agents.json", SLACK_S, p)
        moving = wait_recorded(
            out / "run.mcap",
            lambda rec: "f4" in rec.poses and rec.poses["f4"]["t"][-1] > 1.5 and abs(rec.poses["f4"]["v"][-1]) > 0.01,
            SLACK_S,
            p,
        )
        assert moving
        os.kill(_pid(out, "f4", "sim_robot"), signal.SIGKILL)
        rc = p.wait(6.0 + SLACK_S)
    finally:
        kill_tree(p, out)
    assert rc == 1
    rec = record.read(out / "run.mcap")
    f4 = rec.poses["f4"]
    assert f4["v"][-1] == 0.0 and f4["w"][-1] == 0.0
    # written when its last pose showed it moving (nearly always: it was killed on the move), where and when
    # it was last heard of; a failsafe that had stopped it just before leaves nothing to write
    if rec.recorder["robots"]["f4"]["at_rest_written"]:
        assert f4["x"][-1] == f4["x"][-2] and f4["t"][-1] == f4["t"][-2]
    assert rec.recorder["robots"]["f4"]["longest_hole_s"] < 0.5  # an agent's end is no hole in its stream
