"""System tests: configs/sitl_rovers3.yaml under `fleet up` on three emulated ArduPilot rovers.

Three `fleet agent mavlink-rover-emulator` processes (real MAVLink over TCP on free
loopback ports, a 1 s simulated EKF start) stand in for the three SITL instances, with
their homes where the scenario's ``initial`` poses say.  One `fleet up` run serves the
tests of this module: the chain holds formation (errors recomputed from the recorded
poses and compared with `fleet sim` of the same scenario), then f1's controller is
SIGKILLed and its bridge must stop the rover (zero speed, HOLD) by itself, and the run's
end leaves every rover in HOLD.  The emulators' own heartbeats, read over a second TCP
link, say which mode each rover is in.
"""

from __future__ import annotations

import collections
import json
import math
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from fleetcheck import FLEET, REPO, dist_from_poses, kill_tree, spawn, start_emulator, tail_from_poses, wait_file

from fleet import build, dynamics, geo, record, scenario, transport
from fleet.mavproto import GUIDED, HOLD, MANUAL, mavlink

pytestmark = pytest.mark.slow  # the module's fleet up run takes ~25 s
SITL3 = REPO / "configs" / "sitl_rovers3.yaml"
DURATION_S = 16.0
KILL_AT_S = 9.0  # f1's controller dies here (s after the run's start)
UP_SLACK_S = 60.0


def _emulator(
    port: int, home: geo.Geodetic, heading_deg: float, sysid: int, log: Path, dyn: str | None = None
) -> subprocess.Popen:
    return start_emulator(
        port,
        *("--ekf-delay", "1", "--sysid", str(sysid)),
        *(f"--home={home.lat_deg:.8f},{home.lon_deg:.8f},{home.alt_m:g}", "--heading", f"{heading_deg:.4f}"),
        *(("--dynamics", dyn) if dyn else ()),  # the rover's response, as the scenario's dynamics: says
        log=log,
    )


def gcs_sets_mode(port: int, sysid: int, custom_mode: int) -> int:
    """A ground station (sys 255, a link of its own) changes the rover's mode; returns the COMMAND_ACK result."""
    from pymavlink import mavutil  # after fleet.mavproto, which sets MAVLINK20 for it

    c = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255, dialect="ardupilotmega")
    try:
        c.mav.command_long_send(
            sysid,
            1,
            mavlink.MAV_CMD_DO_SET_MODE,
            0,
            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            custom_mode,
            0,
            0,
            0,
            0,
            0,
        )
        m = c.recv_match(type="COMMAND_ACK", blocking=True, timeout=10.0)
        assert m is not None, "no COMMAND_ACK"
        return m.result
    finally:
        c.close()


def heartbeat_of(port: int, sysid: int) -> tuple[int, bool]:
    """(custom mode, armed) from the rover's next HEARTBEAT, over a link of our own."""
    from pymavlink import mavutil  # after fleet.mavproto, which sets MAVLINK20 for it

    c = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=250, dialect="ardupilotmega")
    try:
        end = time.monotonic() + 10.0
        while time.monotonic() < end:
            m = c.recv_match(type="HEARTBEAT", blocking=True, timeout=1.0)
            if m is not None and m.get_srcSystem() == sysid:
                return m.custom_mode, bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        raise AssertionError(f"no heartbeat from sys {sysid} on {port}")
    finally:
        c.close()


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """One `fleet up` of sitl_rovers3 on three emulators; f1's follower agent SIGKILLed at KILL_AT_S."""
    tmp = tmp_path_factory.mktemp("mavfleet")
    sc0 = scenario.load(SITL3)
    o = sc0.mavlink.origin
    origin = geo.Geodetic(o.lat, o.lon, o.alt)
    d = yaml.safe_load(SITL3.read_text())
    d["duration"] = DURATION_S
    # The ground station's MANUAL on f2 is read after the bridges left; with the bridges as the rovers' GCS,
    # Rover's GCS failsafe would (rightly) put f2 in HOLD 3.5 s later.  That is test_mavlink_failsafe.py's.
    d["mavlink"]["configure_failsafe"] = False
    ports: dict[str, int] = {}
    emus: list[subprocess.Popen] = []
    p = None
    out = tmp / "up"
    res: dict = {"tmp": tmp, "out": out}
    try:
        for i, (r, (x, y, th)) in enumerate(zip(d["robots"], build.initial_poses(sc0).values(), strict=True)):
            assert r["name"] == sc0.robots[i].name
            ports[r["name"]] = transport.free_port()
            r["mavlink"]["url"] = f"tcp:127.0.0.1:{ports[r['name']]}"
            home = geo.enu_to_geodetic(geo.ENU(x, y, 0.0), origin)  # the rover's home is the scenario's start
            heading = math.degrees(geo.theta_enu_to_yaw_ned(th))
            dyn = build.build_dynamics(sc0, r["name"])
            spec = None if dyn is None else dynamics.spec(dyn)
            emus.append(_emulator(ports[r["name"]], home, heading, i + 1, tmp / f"emu_{r['name']}.log", spec))
        scn = tmp / "sitl_rovers3_emulated.yaml"
        scn.write_text(yaml.safe_dump(d, sort_keys=False))
        res["scenario"] = scn
        # --restart never: the killed controller stays dead, so its bridge must stop the rover (restarts: test_supervision)
        args = ["up", str(scn), "--out", str(out), "--stats", str(tmp / "stats"), "--plain", "--restart", "never"]
        p = spawn(args, log=tmp / "up.log")
        wait_file(out / "agents.json", UP_SLACK_S, p)
        t_agents = time.time()
        time.sleep(KILL_AT_S)
        ctl = next(
            a for a in json.loads((out / "agents.json").read_text()) if a["name"] == "f1" and a["kind"] == "follower"
        )
        os.kill(ctl["pid"], signal.SIGKILL)
        res["t_kill_wall"] = time.time()
        # well past cmd_timeout (0.5 s), while the run goes on: what mode is each rover in?
        time.sleep(2.0)
        res["modes_after_kill"] = {n: heartbeat_of(ports[n], i + 1) for i, n in enumerate(ports)}
        # then a ground station takes f2 (still driven by its bridge, with zero commands: its leader is lost)
        res["gcs_ack"] = gcs_sets_mode(ports["f2"], 3, MANUAL)
        res["rc"] = p.wait(t_agents + DURATION_S + UP_SLACK_S - time.time())
        res["modes_at_end"] = {n: heartbeat_of(ports[n], i + 1) for i, n in enumerate(ports)}
        res["log"] = (tmp / "up.log").read_text(errors="replace")
        yield res
    finally:
        if p is not None:
            kill_tree(p, out)
        for e in emus:
            e.send_signal(signal.SIGTERM)
        for e in emus:
            try:
                e.wait(10)
            except subprocess.TimeoutExpired:
                e.kill()


NOT_OK_MAX = 0.05  # the share of failsafe records tolerated while the fleet runs (as in test_zenoh_fleet)


def _fleet_sim(scn: Path, out: Path) -> record.Recording:
    p = subprocess.run(
        [*FLEET, "sim", str(scn), "--out", str(out), "--no-figures"], cwd=REPO, capture_output=True, timeout=120
    )
    assert p.returncode == 0, p.stderr
    assert b"backend mavlink of leader, f1, f2 ignored" in p.stdout  # fleet sim says it simulates unicycles
    return record.read(out / "run.mcap")


def test_three_emulated_rovers_hold_formation_under_fleet_up(run):
    sc = scenario.load(run["scenario"])
    up = record.read(run["out"] / "run.mcap")
    assert not up.truncated
    t_kill = run["t_kill_wall"] - int(up.metadata["start_ns"]) * 1e-9
    ref = _fleet_sim(run["scenario"], run["tmp"] / "sim")
    for name in ("f1", "f2"):
        f = up.formations[name]
        running = (f["t"] > 1.0) & (f["t"] < t_kill)
        states = np.asarray(f["state"])[running]
        # in control while the fleet runs: a busy machine may make a tick late now and then (a failsafe
        # record), a broken link or controller makes many
        assert running.sum() > 100 and np.mean(states != "ok") <= NOT_OK_MAX, (name, collections.Counter(states))
        t, dist = dist_from_poses(up, sc, name)
        _, d_ref = dist_from_poses(ref, sc, name)
        # no blow-up: never farther from its slot than fleet sim's worst + 0.15 m (before f1's controller dies) ...
        assert dist[(t > 1.0) & (t < t_kill)].max() <= d_ref.max() + 0.15, name
        # ... and close to the same scenario on simulated unicycles: tail errors within 0.1 m
        tail_up, tail_ref = tail_from_poses(up, sc, name, t_kill), tail_from_poses(ref, sc, name, t_kill)
        assert abs(tail_up - tail_ref) <= 0.1, (name, tail_up, tail_ref)
    for name in ("leader", "f1", "f2"):
        assert up.poses[name]["t"].size > 10 * t_kill  # >= 10 Hz of poses; the bridges ask for 25 Hz


def test_bridge_stops_its_rover_when_its_follower_dies(run):
    assert run["rc"] != 0 and "follower f1" in run["log"], run["log"]  # the killed controller is reported
    mode, armed = run["modes_after_kill"]["f1"]
    assert mode == HOLD and armed  # zero, then HOLD; still armed (a GCS may take it from there)
    assert run["modes_after_kill"]["leader"][0] == GUIDED  # the others are still driven
    up = record.read(run["out"] / "run.mcap")
    t_kill = run["t_kill_wall"] - int(up.metadata["start_ns"]) * 1e-9
    sc = scenario.load(run["scenario"])
    pz = up.poses["f1"]
    # a rover with a response model (dynamics:) stops as it can: from v_max at its a_max, w_max at its alpha_max
    dyn, lim = build.build_dynamics(sc, "f1"), sc.control_of("f1").limits
    stop_s = 0.0
    if dyn is not None:
        ramps = [(x / r if r else 0.0) for x, r in ((lim.v_max or 0.0, dyn.a_max), (lim.w_max or 0.0, dyn.alpha_max))]
        stop_s = dyn.dead_time + max(ramps) + 5.0 * max(dyn.tau_v, dyn.tau_w)
    after = pz["t"] > t_kill + sc.fleet.cmd_timeout + 0.5 + stop_s
    assert after.sum() > 20  # poses kept coming from the stopped rover
    assert np.abs(pz["v"][after]).max() < 0.01 and np.abs(pz["w"][after]).max() < 0.01
    assert np.ptp(pz["x"][after]) < 0.02 and np.ptp(pz["y"][after]) < 0.02  # it did not move
    assert "mavlink_bridge f1: stale" in run["log"]  # the bridge said why
    stats = json.loads((run["tmp"] / "stats" / "f1.mavlink_bridge.json").read_text())
    assert stats["timed_out"] >= 1


def test_bridge_reports_a_ground_station_takeover_and_never_fights_it(run):
    assert run["gcs_ack"] == mavlink.MAV_RESULT_ACCEPTED
    assert "mavlink_bridge f2: takeover" in run["log"], run["log"]
    assert run["modes_at_end"]["f2"][0] == MANUAL  # no HOLD at the run's end, no GUIDED again: the GCS has it
    stats = json.loads((run["tmp"] / "stats" / "f2.mavlink_bridge.json").read_text())
    assert stats["takeovers"] == 1


def test_run_end_leaves_every_rover_the_bridges_drive_in_hold_and_bridges_exit_cleanly(run):
    for name in ("leader", "f1"):
        assert run["modes_at_end"][name][0] == HOLD, name
    bad = [ln for ln in run["log"].splitlines() if "mavlink_bridge" in ln and ("when stopped" in ln or "killed" in ln)]
    assert not bad, bad  # every bridge exited 0 on SIGTERM
    for name in ("leader", "f1", "f2"):
        stats = json.loads((run["tmp"] / "stats" / f"{name}.mavlink_bridge.json").read_text())
        assert stats["why"] == "SIGTERM" and stats["published"] > 0 and stats["targets_sent"] > 0, name
