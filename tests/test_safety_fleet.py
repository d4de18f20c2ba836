"""The safety filter over Zenoh: `fleet up` keeps every pair of robots apart, and a robot that
falls silent is still avoided (its last pose, grown by how far it could have gone)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from fleetcheck import kill_tree, spawn, wait_file, wait_recorded

from fleet import record, report

REPO = Path(__file__).resolve().parent.parent
SLACK_S = 60.0  # start-up and shut-down on a busy 2-core machine, on top of the duration
D = 0.5
# One control period of closing at the limits (2 x 1.2 m/s x 20 ms), plus the recorder's view: robots' poses
# are recorded at their own instants and interpolated onto one grid.
TOL = 0.07

STALE = """
name: stale-neighbour
step: 0.01
duration: 14.0
control: {law: virtual_tracking, limits: {v_max: 1.2, w_max: 5.0}}
safety: {min_distance: 0.5}
robots:
  - {name: leader, initial: {x: 0.0, y: 0.0, theta: 0.0}, motion: {kind: constant, v: 0.3, w: 0.0}}
  - {name: ahead, leader: leader, offset: {l: 1.2, phi: 0.0}, initial: {x: 1.2, y: 0.0, theta: 0.0}}
  - {name: behind, leader: leader, offset: {l: 1.5, phi: pi}, initial: {x: -1.5, y: 0.0, theta: 0.0}}
"""


def _run(scn: Path, out: Path, duration: float, *extra: str) -> subprocess.Popen:
    args = ["up", str(scn), "--duration", str(duration), "--out", str(out), "--plain", *extra]
    return spawn(args, log=out.parent / "up.log")


def _wait(p: subprocess.Popen, timeout: float) -> int:
    try:
        return p.wait(timeout)
    except subprocess.TimeoutExpired:
        pytest.fail(f"fleet up did not end by itself within {timeout} s")


@pytest.mark.slow
def test_overlapping_wedge_keeps_every_pair_apart_under_fleet_up(tmp_path):
    scn = REPO / "configs/safety/wedge7_overlap.yaml"
    out = tmp_path / "up"
    p = _run(scn, out, 20.0)
    try:
        rc = _wait(p, 20.0 + SLACK_S)
    finally:
        kill_tree(p, out)
    assert rc == 0, (tmp_path / "up.log").read_text()
    rec = record.read(out / "run.mcap")
    ap = report.closest_approach(rec)
    assert ap is not None and len(ap.pairs) == 21
    assert report.too_close(ap, D, TOL) == []
    assert any(d0 < D for _, d0 in ap.pairs.values())  # it did start some pairs inside min_distance


@pytest.mark.slow
def test_a_robot_that_falls_silent_is_still_avoided(tmp_path):
    scn = tmp_path / "stale.yaml"
    scn.write_text(STALE)
    out = tmp_path / "up"
    p = _run(scn, out, 14.0, "--restart", "never")  # it stays silent: no supervisor brings it back
    try:
        wait_file(out / "agents.json", SLACK_S, p)

        def settled(rec: record.Recording) -> bool:
            f = rec.formations.get("ahead")
            return f is not None and f["t"].size > 0 and f["t"][-1] > 3.0

        wait_recorded(out / "run.mcap", settled, SLACK_S, p)
        # "ahead" vanishes where it is (its robot and its controller die): nothing says where it is any more.
        for a in json.loads((out / "agents.json").read_text()):
            if a["name"] == "ahead":
                os.kill(a["pid"], signal.SIGKILL)
        t_kill_wall = time.time()
        _wait(p, 14.0 + SLACK_S)
    finally:
        kill_tree(p, out)
    rec = record.read(out / "run.mcap")
    t_kill = t_kill_wall - int(rec.metadata["start_ns"]) * 1e-9
    last = rec.poses["ahead"]
    x0, y0 = float(last["x"][-1]), float(last["y"][-1])  # its last pose: where a stopped robot stands
    lead = rec.poses["leader"]
    after = lead["t"] > t_kill
    assert after.sum() > 50  # the leader's poses kept coming
    gap = np.hypot(lead["x"][after] - x0, lead["y"][after] - y0)
    # The leader, driving straight at that spot at 0.3 m/s, stops and stays out of it.
    assert gap.min() >= D - TOL, gap.min()
    assert lead["x"][after][-1] < x0  # it never drove through


@pytest.mark.slow
def test_siblings_that_hear_each_other_only_by_beacon_keep_apart(tmp_path):
    """crossing: a and b follow the leader on either side and cross; each hears the other only through its beacon
    (fleet.neighbour_rate_hz, 10 Hz by default), never its 50 Hz pose.  An outside subscriber counts both: at
    most one beacon per 0.1 s of the run's grid (and the final one) for every robot, several poses per beacon;
    and no pair comes closer than min_distance."""
    import zenoh

    from fleet import messages, transport

    scn = REPO / "configs/safety/crossing.yaml"
    duration = 12.0
    port = transport.free_port()
    out = tmp_path / "up"
    p = _run(scn, out, duration, "--listen", f"tcp/127.0.0.1:{port}")
    stamps: dict[tuple[str, str], list[float]] = {}
    try:
        wait_file(out / "agents.json", SLACK_S, p)
        conf = transport.make_config("client", [f"tcp/127.0.0.1:{port}"])
        with transport.open_session(conf, "for the test's probe") as s:
            subs = {
                k: s.declare_subscriber(f"fleet/*/{k}", zenoh.handlers.FifoChannel(1 << 14)) for k in ("pose", "beacon")
            }
            rc = _wait(p, duration + SLACK_S)
            time.sleep(0.3)
            for kind, sub in subs.items():
                while (x := sub.try_recv()) is not None:
                    robot = str(x.key_expr).split("/")[1]
                    stamps.setdefault((robot, kind), []).append(messages.decode_pose(x.payload.to_bytes()).stamp)
    finally:
        kill_tree(p, out)
    assert rc == 0, (tmp_path / "up.log").read_text()
    for robot in ("leader", "a", "b"):
        beacons, poses = stamps.get((robot, "beacon"), []), stamps.get((robot, "pose"), [])
        assert beacons, f"{robot}: no beacon heard"
        span = max(beacons) - min(beacons)
        assert span > duration / 2, (robot, span)
        # At most one beacon per grid instant, each in [instant, instant + 0.1 s): from the first to the last grid
        # beacon lie fewer than span / 0.1 + 2 instants (the first may come up to 0.1 s after its own), and then the
        # final one.  (+ 2 with <= failed once: 126 beacons over a span of 12.39992 s.)
        assert len(beacons) < span / 0.1 + 3, (robot, len(beacons), span)
        assert len(poses) >= 3 * len(beacons), (robot, len(poses), len(beacons))
    rec = record.read(out / "run.mcap")
    ap = report.closest_approach(rec)
    assert ap is not None and ("a", "b") in ap.pairs
    assert report.too_close(ap, D, TOL) == []
