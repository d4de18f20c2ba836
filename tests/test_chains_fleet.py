"""Chains under `fleet up`: each reference mode holds a chain of five as `fleet sim` does, and with
``on_leader_lost: reattach`` the orphans of a robot whose processes are SIGKILLed keep moving on the
robot above it (docs/chains.md).  Real processes over real Zenoh on loopback."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from fleetcheck import REPO, kill_tree, wait_file, wait_recorded
from test_zenoh_fleet import UP_SLACK_S, _finish, _holds_formation_close_to_sim, _in_control, _start_s, _up

from fleet import record

pytestmark = pytest.mark.slow
CHAIN5 = REPO / "configs" / "chain5.yaml"


def _with(tmp_path: Path, name: str, section: str, law: str | None = None) -> str:
    text = CHAIN5.read_text().replace("robots:\n", f"{section}\nrobots:\n", 1)
    if law is not None:
        text = text.replace("  law: li_xiao", f"  law: {law}")
    p = tmp_path / f"{name}.yaml"
    p.write_text(text)
    return str(p)


MODES = {"f2": "reference", "f3": "root", "f4": "reference+path", "f5": "blend"}  # f1 follows the root: pose


def test_chain_holds_formation_close_to_fleet_sim_in_each_reference_mode(tmp_path):
    """One run, a chain of six with a mode per follower (one fleet up for all four modes: the suite's time)."""
    text = CHAIN5.read_text().replace("  law: li_xiao", "  law: virtual_tracking")
    text += "  - name: f5\n    leader: f4\n    offset: {l: 1.5, phi: 5*pi/4}\n"
    text += "    initial_relative: {lx: -1.0, ly: -1.0, e_theta: 0.0}\n"
    for name, mode in MODES.items():
        src, _, frame = mode.partition("+")
        text = text.replace(
            f"  - name: {name}\n", f"  - name: {name}\n    formation: {{reference: {src}, frame: {frame or 'body'}}}\n"
        )
    scn = tmp_path / "modes.yaml"
    scn.write_text(text)
    _holds_formation_close_to_sim(str(scn), tmp_path, 10.0)
    rec = record.read(tmp_path / "up" / "run.mcap")
    for name, mode in MODES.items():
        f = rec.formations[name]
        ok = np.asarray(f["state"]) == "ok"
        # the mode was used, not its fallback: the source in most ok records
        assert np.mean(np.asarray(f["source"])[ok] == mode) > 0.9, (name, set(f["source"]))


def test_reattach_after_sigkill_of_a_middle_robot_keeps_the_orphans_moving_on_the_robot_above(tmp_path):
    # The killed sim_robot does not move again: its last pose grows by 0.2 m/s for 1 s at most (its true
    # motion: none), so the safety filter lets f3 pass it by on the way to the new slot.
    scn = _with(
        tmp_path,
        "reattach",
        "formation: {on_leader_lost: reattach}\nsafety: {growth_speed: 0.2, stale_horizon: 1.0}",
        law="virtual_tracking",
    )
    out = tmp_path / "up"
    duration = 14.0
    p = _up(scn, out, duration, "--restart", "never")  # f2 stays dead: its orphans reattach
    try:
        wait_file(out / "agents.json", UP_SLACK_S, p)
        wait_recorded(out / "run.mcap", lambda rec: _in_control(rec, ["f1", "f2", "f3", "f4"], 4.0), UP_SLACK_S, p)
        victims = [a for a in json.loads((out / "agents.json").read_text()) if a["name"] == "f2"]
        assert {a["kind"] for a in victims} == {"sim_robot", "follower"}
        for a in victims:
            os.kill(a["pid"], signal.SIGKILL)
        t_kill_wall = time.time()
        rc, log = _finish(p, out, duration + UP_SLACK_S)
    finally:
        kill_tree(p, out)
    assert rc != 0 and "sim_robot f2" in log, log  # fleet up says who died
    rec = record.read(out / "run.mcap")
    assert not rec.truncated, rec.problem
    t_kill = t_kill_wall - _start_s(rec)
    assert t_kill < duration - 5.0, "the kill came too late in the run to show anything"
    f3 = rec.formations["f3"]
    t = np.asarray(f3["t"])
    late = (t >= t_kill + 1.0) & (t < duration)
    states, leaders = np.asarray(f3["state"])[late], np.asarray(f3["leaders"])[late]
    notes = np.asarray(f3["note"])[late]
    # within 1 s of the kill f3 follows f1 (the robot above f2), reattached and ok, to the end
    assert late.sum() > 50 and (states == "ok").all() and (leaders == "f1").all(), (set(states), set(leaders))
    assert all("reattached" in n for n in notes)
    # ... and reaches its new slot (the two offsets composed): the record's error on f1 gets small
    dist = np.asarray(f3["dist"])[late]
    assert dist[-20:].max() < 0.3, dist[-20:]
    # the orphans keep moving: f3 and f4 drive on after the kill (f4 still follows f3, ok)
    for name in ("f3", "f4"):
        pz = rec.poses[name]
        after = (pz["t"] >= t_kill + 1.0) & (pz["t"] < duration)
        assert np.median(np.abs(pz["v"][after])) > 0.1, name
    f4 = rec.formations["f4"]
    t4 = np.asarray(f4["t"])
    assert (np.asarray(f4["state"])[(t4 >= t_kill + 1.0) & (t4 < duration)] == "ok").all()
