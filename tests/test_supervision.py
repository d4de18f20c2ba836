"""System tests: `fleet up` supervises its robot agents (docs/design.md, "Supervision").

One `fleet up` run of a chain leader -> f1 -> f2, the leader a MAVLink rover (a `fleet agent
mavlink-rover-emulator` over real TCP), f1 and f2 simulated.  With ``fleet.restart: {max_restarts: 1}``
the test SIGKILLs, each once the fleet is back in control: the leader's bridge and f2's follower agent
(both restarted), then f1's sim_robot (restarted at its last pose), then f1's sim_robot again (the limit:
fleet up gives up, f1 stays stopped and f2 stops by its failsafe).  Everything is read back from the
recording: the died/restarted/gave_up records, the poses after each restart, the followers' states, and
`fleet report`'s lines on the gaps.  The run's normal end restarts nothing.

And a rover that does not answer: a port where nothing listens, and a socket that accepts and says
nothing; `fleet up` names the robot and its URL and gives up by itself (exit 1).
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from fleetcheck import FLEET, REPO, kill_tree, spawn, start_emulator, wait_file, wait_recorded

from fleet import geo, record, report, transport
from fleet.mavproto import GUIDED, HOLD, mavlink

pytestmark = pytest.mark.slow  # one ~20 s fleet up run, two short ones
DURATION_S = 300.0  # an upper bound: the test stops the run (SIGINT, a normal stop) once it has seen it all
SLACK_S = 60.0  # startup and shutdown on a busy 2-core machine (a hang guard, not a figure)
ORIGIN = geo.Geodetic(-35.363262, 149.165237, 584.0)

SCENARIO = """
name: supervised
step: 0.01
duration: {duration}
backend: sim
fleet:
  control_rate_hz: 25.0
  robot_rate_hz: 25.0
  restart: {{policy: on-failure, max_restarts: 1, backoff_s: 0.2, backoff_max_s: 1.0}}
mavlink:
  origin: {{lat: {lat}, lon: {lon}, alt: {alt}}}
  connect_timeout: {connect_timeout}
  arm_timeout: 20.0
control:
  law: virtual_tracking
  virtual_tracking: {{kx: 2.0, ky: 10.0, kth: 6.0}}
  limits: {{v_max: 1.0, w_max: 1.0}}
robots:
  - name: leader
    backend: mavlink
    initial: {{x: 0.0, y: 0.0, theta: 0.0}}
    mavlink: {{url: "{url}"}}
    motion: {{kind: segments, segments: [{{duration: {duration}, v: 0.3, w: 0.04}}]}}
  - name: f1
    leader: leader
    offset: {{l: 1.5, phi: 5*pi/4}}
    initial_relative: {{lx: -1.06, ly: -1.06, e_theta: 0.0}}
  - name: f2
    leader: f1
    offset: {{l: 1.5, phi: 5*pi/4}}
    initial_relative: {{lx: -1.06, ly: -1.06, e_theta: 0.0}}
"""


def _scenario(tmp: Path, url: str, duration: float = DURATION_S, connect_timeout: float = 20.0) -> Path:
    p = tmp / "supervised.yaml"
    p.write_text(
        SCENARIO.format(
            duration=duration,
            lat=ORIGIN.lat_deg,
            lon=ORIGIN.lon_deg,
            alt=ORIGIN.alt_m,
            url=url,
            connect_timeout=connect_timeout,
        )
    )
    return p


def _emulator(port: int, log: Path) -> subprocess.Popen:
    return start_emulator(
        port,
        *("--ekf-delay", "0.5", "--sysid", "1"),
        *("--record", str(log.with_suffix(".jsonl"))),  # what each bridge sent, in order
        *(f"--home={ORIGIN.lat_deg:.8f},{ORIGIN.lon_deg:.8f},{ORIGIN.alt_m:g}", "--heading", "90"),
        log=log,
    )


def _emu_records(path: Path) -> list[dict]:
    """The emulator's ``--record`` lines: every message it received, with what it did."""
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _pid(out: Path, name: str, kind: str) -> int:
    return next(
        a["pid"] for a in json.loads((out / "agents.json").read_text()) if (a["name"], a["kind"]) == (name, kind)
    )


def _events(rec: record.Recording, robot: str, event: str) -> list:
    return [e for e in rec.agent_events if e.robot == robot and e.event == event]


def _ok_after(name: str, t: float):
    """The recording holds ``name``'s formation records in state ok after ``t`` [s]."""

    def check(rec: record.Recording) -> bool:
        f = rec.formations.get(name)
        if f is None:
            return False
        st = np.asarray(f["state"])[f["t"] > t]
        return int((st == "ok").sum()) >= 10

    return check


def _restarted_and_ok(robot: str, follower: str):
    """``robot``'s agent has a restarted record, and ``follower`` is in control after it."""

    def check(rec: record.Recording) -> bool:
        r = _events(rec, robot, "restarted")
        return bool(r) and _ok_after(follower, r[-1].t + 0.5)(rec)

    return check


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("supervision")
    port = transport.free_port()
    emu = _emulator(port, tmp / "emu.log")
    scn = _scenario(tmp, f"tcp:127.0.0.1:{port}")
    out = tmp / "up"
    p = None
    res: dict = {"out": out, "scenario": scn}
    try:
        p = spawn(["up", str(scn), "--out", str(out), "--plain"], log=tmp / "up.log")
        wait_file(out / "agents.json", SLACK_S, p)
        mcap = out / "run.mcap"
        wait_recorded(mcap, lambda rec: _ok_after("f1", 1.0)(rec) and _ok_after("f2", 1.0)(rec), SLACK_S, p)
        # 1. the leader's bridge and f2's controller: both restarted, the chain back in control
        res["kill1"] = {
            "bridge": _pid(out, "leader", "mavlink_bridge"),
            "follower_f2": _pid(out, "f2", "follower"),
        }
        os.kill(res["kill1"]["bridge"], signal.SIGKILL)
        os.kill(res["kill1"]["follower_f2"], signal.SIGKILL)
        wait_recorded(
            mcap, lambda rec: _restarted_and_ok("leader", "f1")(rec) and _restarted_and_ok("f2", "f2")(rec), SLACK_S, p
        )
        # 2. f1's robot: restarted where it was
        os.kill(_pid(out, "f1", "sim_robot"), signal.SIGKILL)
        wait_recorded(mcap, _restarted_and_ok("f1", "f2"), SLACK_S, p)
        # 3. f1's robot again: max_restarts reached, fleet up gives up on it
        os.kill(_pid(out, "f1", "sim_robot"), signal.SIGKILL)

        def f2_stopped_a_while(rec: record.Recording) -> bool:
            gave = _events(rec, "f1", "gave_up")
            return bool(gave) and rec.formations["f2"]["t"][-1] > gave[0].t + 2.0

        wait_recorded(mcap, f2_stopped_a_while, SLACK_S, p)
        p.send_signal(signal.SIGINT)  # the run's normal stop (as Ctrl-C): nothing may be restarted from here on
        res["rc"] = p.wait(SLACK_S)
        res["log"] = (tmp / "up.log").read_text(errors="replace")
        res["rec"] = record.read(mcap)
        res["emu"] = _emu_records(tmp / "emu.jsonl")
        yield res
    finally:
        if p is not None:
            kill_tree(p, out)
        emu.send_signal(signal.SIGTERM)
        try:
            emu.wait(10)
        except subprocess.TimeoutExpired:
            emu.kill()


def test_killed_robot_agents_are_restarted_and_recorded(run):
    rec = run["rec"]
    died = {(e.robot, e.agent, e.pid): e for e in rec.agent_events if e.event == "died"}
    k = run["kill1"]
    assert died[("leader", "mavlink_bridge", k["bridge"])].signal == "SIGKILL"
    assert died[("f2", "follower", k["follower_f2"])].signal == "SIGKILL"
    restarted = [(e.robot, e.agent, e.attempt) for e in rec.agent_events if e.event == "restarted"]
    assert sorted(restarted) == [("f1", "sim_robot", 1), ("f2", "follower", 1), ("leader", "mavlink_bridge", 1)]
    _, after_stop = run["log"].split("fleet up: stopping (SIGINT) at t = ", 1)
    t_stop = float(after_stop.split(" ", 1)[0])
    for e in rec.agent_events:
        assert e.run_id and e.t < t_stop  # of this run, and none from the run's stop on
    notes = [ln for ln in after_stop.splitlines() if ln.startswith(("fleet up: agent", "agent "))]
    assert notes == []  # the normal end restarts nothing (no death noted, no restart)
    # the deaths it mended are said at the end (f2's controller, the leader's bridge: up at the end)
    assert "warning: agent follower f2: killed by SIGKILL" in after_stop
    assert "warning: agent mavlink_bridge leader: killed by SIGKILL" in after_stop
    # figures (printed, not asserted): from the death fleet up saw to the restart, and to the robot's next pose
    gaps = report.pose_gaps(rec)
    for d in (e for e in rec.agent_events if e.event == "died"):
        back = next(
            (e.t for e in rec.agent_events if e.event == "restarted" and e.robot == d.robot and e.t > d.t), None
        )
        gap = next((g for g in gaps if g.robot == d.robot and g.t0 <= d.t <= g.t1), None)
        print(
            f"{d.agent} {d.robot} killed at t = {d.t:.2f} s: restarted "
            + (f"{back - d.t:.2f} s later" if back is not None else "never")
            + (f", no pose for {gap.length:.2f} s" if gap is not None else ", no gap in its poses > stale_after")
        )


def test_a_restarted_bridge_drives_its_rover_again_and_its_follower_resumes(run):
    rec = run["rec"]
    back = _events(rec, "leader", "restarted")[0].t
    lp = rec.poses["leader"]
    after = lp["t"] > back
    assert after.sum() > 10  # the rover's poses flow again through the new bridge
    assert np.abs(lp["v"][after]).max() > 0.1  # and it is driven again
    assert _ok_after("f1", back)(rec)


def test_a_restarted_bridges_first_act_is_hold(run):
    """The rover was left armed in GUIDED by the killed bridge: the new one's first command is HOLD, then it
    drives again (GUIDED) as the run goes on."""
    links = list(dict.fromkeys(r["channel"] for r in run["emu"]))  # each bridge's own TCP link, in order
    assert len(links) >= 2, "the restarted bridge never connected"
    commands = [
        r
        for r in run["emu"]
        if r["channel"] == links[1] and r["type"] in ("COMMAND_LONG", "SET_MODE", "SET_POSITION_TARGET_LOCAL_NED")
    ]
    first = commands[0]
    assert first["type"] == "COMMAND_LONG" and first["fields"]["command"] == mavlink.MAV_CMD_DO_SET_MODE
    assert first["fields"]["param2"] == HOLD and first["outcome"].startswith("ack 0")
    modes = [r["fields"]["param2"] for r in commands if r["fields"].get("command") == mavlink.MAV_CMD_DO_SET_MODE]
    assert modes[:2] == [HOLD, GUIDED]


def test_a_restarted_sim_robot_goes_on_from_its_last_pose(run):
    rec = run["rec"]
    died, back = _events(rec, "f1", "died")[0], _events(rec, "f1", "restarted")[0]
    p = rec.poses["f1"]
    before, after = np.nonzero(p["t"] <= died.t)[0][-1], np.nonzero(p["t"] > back.t)[0][0]
    jump = math.hypot(p["x"][after] - p["x"][before], p["y"][after] - p["y"][before])
    assert jump < 0.05, f"the restarted robot started {jump:.3f} m from where it was"  # not at its home


def test_max_restarts_reached_gives_up_and_the_followers_stop(run):
    rec, log = run["rec"], run["log"]
    gave = _events(rec, "f1", "gave_up")
    assert len(gave) == 1 and gave[0].agent == "sim_robot" and gave[0].attempt == 1
    assert "gave up on agent sim_robot f1" in log
    assert run["rc"] == 1  # a robot left dead is an error of the run
    # f1 has no pose after it died for good; f2 (which follows it) is not ok from then to the end
    assert rec.poses["f1"]["t"][-1] <= gave[0].t + 0.1
    f2 = rec.formations["f2"]
    late = f2["t"] > gave[0].t + 1.0
    assert late.any() and not (np.asarray(f2["state"])[late] == "ok").any()


def test_report_shows_the_gaps_as_no_data_not_a_robot_at_rest(run):
    rec, out = run["rec"], run["out"]
    gaps = report.pose_gaps(rec)
    f1 = [g for g in gaps if g.robot == "f1"]
    assert any(g.to_end and "gave up" in g.cause for g in f1)  # the robot given up on: no pose to the end
    assert any(not g.to_end and "SIGKILL" in g.cause and "restarted" in g.cause for g in f1)
    # the metrics leave out f1's records while its pose was missing: none of them counted as not ok or stopped
    ms = {m.follower: m for m in report.metrics(rec)}
    kept = report._without_gaps(rec).formations["f1"]
    for g in f1:
        assert not ((kept["t"] > g.t0 + report.stale_after(rec)) & (kept["t"] < g.t1)).any()
    assert ms["f1"].lost_frac < 0.2
    p = subprocess.run([*FLEET, "report", str(out / "run.mcap")], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert "f1: no pose" in p.stdout and "no data, not a robot at rest" in p.stdout
    assert "sim_robot f1: gave_up" in p.stdout


def test_a_rover_that_stops_answering_while_being_armed_is_a_link_error_not_a_wait_for_arm_timeout():
    """SITL exited after the bridge connected (issue 14: fleet up then waited 165 s): the engage loop says the
    rover stopped answering (a LinkError, which the bridge reports as link_error and fleet up names at once)
    instead of retrying the arming for arm_timeout."""
    from mav_helpers import HOME, emulator

    from fleet.mavlink_link import CommandRefused, LinkError, RoverLink

    with emulator(ekf_delay_s=600.0) as srv:  # refuses to arm for the whole test: PreArm, like SITL's EKF
        link = RoverLink(f"tcp:127.0.0.1:{srv.port}", HOME, source_system=245, heartbeat_timeout_s=1.0, tcp_retries=0)
        link.connect(5.0)
        said: list[str] = []

        def progress(text: str) -> None:
            said.append(text)
            if len(said) == 1:
                srv.stop()  # the autopilot goes away after its first refusal

        try:
            with pytest.raises(LinkError, match="stopped answering while being armed") as ei:
                link.engage(timeout_s=600.0, retry_every_s=0.3, progress=progress)
            assert not isinstance(ei.value, CommandRefused)
            assert len(said) == 1 and "refused" in said[0]  # one refusal, then the link's loss
        finally:
            link.close()


class _Silent:
    """A TCP socket that accepts and never says a word (a rover's port with no autopilot behind it)."""

    def __init__(self) -> None:
        self.s = socket.create_server(("127.0.0.1", 0))
        self.port = self.s.getsockname()[1]
        self.s.settimeout(0.2)
        self.conns: list[socket.socket] = []

    def accept_all(self) -> None:
        try:
            c, _ = self.s.accept()
            self.conns.append(c)
        except OSError:
            pass

    def close(self) -> None:
        for c in [*self.conns, self.s]:
            c.close()


def test_a_rover_that_does_not_answer_is_named_and_fleet_up_gives_up(tmp_path):
    """Nothing listens at the leader's URL (one run), or something accepts and says nothing (another): each
    `fleet up` names the robot and its URL in one line and exits 1 by itself, soon after connect_timeout."""
    silent = _Silent()
    dead_port = transport.free_port()
    runs = {}
    try:
        for what, url in (("nothing", f"tcp:127.0.0.1:{dead_port}"), ("silent", f"tcp:127.0.0.1:{silent.port}")):
            d = tmp_path / what
            d.mkdir()
            scn = _scenario(d, url, duration=5.0, connect_timeout=1.5)
            runs[what] = (
                url,
                time.monotonic(),
                spawn(["up", str(scn), "--out", str(d / "up"), "--plain"], log=d / "log"),
            )
        t_end = time.monotonic() + SLACK_S
        while any(p.poll() is None for _, _, p in runs.values()) and time.monotonic() < t_end:
            silent.accept_all()
        took = {}
        for what, (url, t0, p) in runs.items():
            rc = p.wait(1.0)
            took[what] = time.monotonic() - t0
            log = (tmp_path / what / "log").read_text(errors="replace")
            errs = [ln for ln in log.splitlines() if ln.startswith("error:")]
            assert rc == 1, log
            assert len(errs) == 1 and f"robot leader ({url})" in errs[0] and "giving up" in errs[0], log
            assert ("Connection refused" if what == "nothing" else "no autopilot HEARTBEAT") in errs[0], errs
        if what == "silent":
            assert silent.conns, "the bridge never connected to the silent socket"
        print(f"fleet up gave up (connect_timeout 1.5 s), whole run incl. startup: {took}")
    finally:
        for _, _, p in runs.values():
            kill_tree(p)
        silent.close()
