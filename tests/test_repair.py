"""A recorder SIGKILLed mid-run leaves a file `fleet repair` makes readable by the `mcap` package (issue 12, item 4)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

from fleetcheck import kill_tree, spawn, wait_file, wait_recorded
from mcap.reader import NonSeekingReader, make_reader

from fleet import record, repair

REPO = Path(__file__).resolve().parent.parent
CHAIN5 = str(REPO / "configs" / "chain5.yaml")
SLACK_S = 60.0


def _count(path: Path) -> tuple[int, int, set[str]]:
    with open(path, "rb") as f:
        seek = list(make_reader(f).iter_messages())
    with open(path, "rb") as f:
        stream = list(NonSeekingReader(f).iter_messages())
    return len(seek), len(stream), {ch.topic for _, ch, _ in seek}


def test_a_killed_recorders_file_repaired_reads_with_the_mcap_package(tmp_path):
    out = tmp_path / "up"
    p = spawn(["up", CHAIN5, "--duration", "6", "--out", str(out), "--plain"], log=tmp_path / "up.log")
    robots = {"leader", "f1", "f2", "f3", "f4"}
    try:
        wait_file(out / "agents.json", SLACK_S, p)
        wait_recorded(
            out / "run.mcap",
            lambda rec: set(rec.poses) == robots and all(rec.poses[r]["t"][-1] > 2.0 for r in robots),
            SLACK_S,
            p,
        )
        pid = next(a["pid"] for a in json.loads((out / "agents.json").read_text()) if a["kind"] == "recorder")
        os.kill(pid, signal.SIGKILL)
        p.wait(6.0 + SLACK_S)
        log = (tmp_path / "up.log").read_text(errors="replace")
    finally:
        kill_tree(p, out)
    assert p.returncode == 1 and "recorder" in log
    assert "fleet repair" in log  # fleet up says the file needs it
    cut = out / "run.mcap"
    assert repair.needs_repair(cut)
    rec = record.read(cut)
    assert rec.truncated
    n_ours = sum(p["t"].size for p in rec.poses.values()) + sum(f["t"].size for f in rec.formations.values())
    r = subprocess.run([sys.executable, "-m", "fleet.cli", "report", str(cut)], capture_output=True, text=True)
    assert r.returncode == 0 and "needs repair" in r.stdout and "fleet repair" in r.stdout, r.stdout + r.stderr
    fixed = tmp_path / "fixed.mcap"
    r = subprocess.run(
        [sys.executable, "-m", "fleet.cli", "repair", str(cut), "--out", str(fixed)], capture_output=True, text=True
    )
    assert r.returncode == 0 and "wrote" in r.stdout, r.stdout + r.stderr
    n_seek, n_stream, topics = _count(fixed)
    assert n_seek == n_stream >= n_ours > 0
    assert {f"/fleet/{r}/pose" for r in robots} <= topics
    again = record.read(fixed)
    assert not again.truncated and not repair.needs_repair(fixed)
    for robot in robots:  # every complete message is kept
        assert again.poses[robot]["t"].size >= rec.poses[robot]["t"].size
    assert again.metadata.get("scenario") == rec.metadata.get("scenario")
    r = subprocess.run([sys.executable, "-m", "fleet.cli", "repair", str(fixed)], capture_output=True, text=True)
    assert r.returncode == 0 and "nothing to repair" in r.stdout
