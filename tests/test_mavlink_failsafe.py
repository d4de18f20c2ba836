"""System tests: a rover whose bridge dies stops by itself (ArduPilot Rover's GCS failsafe), on the emulator.

Two emulated rovers (`fleet agent mavlink-rover-emulator` processes, real MAVLink over TCP, no EKF
wait, ``--record``) under one `fleet up`, each driven straight by its own leader agent: ``fs``'s
bridge sets the GCS failsafe (``mavlink.configure_failsafe: true``), ``nofs``'s only checks it.
While both drive, both bridges are SIGKILLed.  The rovers are then watched as a person would watch
SITL on its second port: a MAVLink link of the test's own (system 250, not the GCS id) reads their
heartbeats and positions.  ``fs`` goes to HOLD and stands; ``nofs`` stops on Rover's GUIDED timeout
and stays GUIDED and armed, as Rover does without the failsafe.  Then a new bridge is started against
``nofs`` (armed, GUIDED): the emulator's record shows HOLD as the first thing it sends.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest
from fleetcheck import kill_tree, spawn, start_emulator, wait_file
from mav_helpers import wait_for

from fleet import mavproto, transport
from fleet.mavproto import GUIDED, HOLD, mavlink

pytestmark = pytest.mark.slow  # one fleet up of two rovers, ~20 s
BRIDGE = 245  # mavlink.source_system
OBSERVER = 250
GCS_TIMEOUT_S = 2.0  # mavlink.gcs_failsafe_timeout (FS_GCS_TIMEOUT); FS_TIMEOUT is Rover's 1.5 s
FS_TIMEOUT_S = 1.5
SCENARIO = """
name: failsafe
step: 0.01
duration: 60.0
backend: mavlink
fleet: {{control_rate_hz: 25.0}}
mavlink:
  origin: {{lat: 47.397742, lon: 8.545594, alt: 488.0}}
  source_system: {bridge}
  connect_timeout: 30.0
  arm_timeout: 30.0
  gcs_failsafe_timeout: {gcs_timeout}
robots:
  - name: fs
    mavlink: {{url: "tcp:127.0.0.1:{port_fs}", configure_failsafe: true}}
    motion: {{kind: constant, v: 0.5}}
  - name: nofs
    initial: {{x: 0.0, y: 20.0, theta: 0.0}}
    mavlink: {{url: "tcp:127.0.0.1:{port_nofs}"}}
    motion: {{kind: constant, v: 0.5}}
"""
HOMES = {"fs": "47.397742,8.545594,488", "nofs": "47.39792186,8.545594,488"}  # nofs 20 m north
SYSIDS = {"fs": 1, "nofs": 2}


def _emulator(port: int, home: str, sysid: int, rec: Path, log: Path) -> subprocess.Popen:
    return start_emulator(
        port,
        f"--home={home}",
        "--heading",
        "90",
        "--sysid",
        str(sysid),
        "--ekf-delay",
        "0",
        "--record",
        str(rec),
        log=log,
    )


class Watch:
    """A second link to one rover (system 250: not its GCS, so it never feeds the failsafe): its heartbeats
    (wall time, custom mode, armed) and ground speeds [m/s] from GLOBAL_POSITION_INT, on a thread."""

    def __init__(self, port: int, sysid: int) -> None:
        from pymavlink import mavutil  # after fleet.mavproto, which sets MAVLINK20 for it

        self.sysid = sysid
        self.c = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=OBSERVER, dialect="ardupilotmega")
        self.heartbeats: list[tuple[float, int, bool]] = []
        self.speeds: list[tuple[float, float]] = []
        self.params: dict[str, float] = {}
        self.texts: list[tuple[float, str]] = []
        self._stop = threading.Event()
        # the emulator streams per link, as ArduPilot does: ask for positions on this one
        self.c.mav.command_long_send(
            sysid,
            1,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
            0,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
            1e5,
            0,
            0,
            0,
            0,
            0,
        )
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            m = self.c.recv_match(blocking=True, timeout=0.2)
            if m is None or m.get_srcSystem() != self.sysid:
                continue
            now = time.time()
            if m.get_type() == "HEARTBEAT":
                self.heartbeats.append((now, m.custom_mode, bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)))
            elif m.get_type() == "GLOBAL_POSITION_INT":
                self.speeds.append((now, math.hypot(m.vx, m.vy) / 100.0))
            elif m.get_type() == "STATUSTEXT":
                self.texts.append((now, mavproto.statustext_str(m)))
            elif m.get_type() == "PARAM_VALUE":
                pid = m.param_id.decode() if isinstance(m.param_id, bytes) else m.param_id
                self.params[pid.rstrip("\x00")] = m.param_value

    def read_param(self, name: str) -> float | None:
        self.c.mav.param_request_read_send(self.sysid, 1, name.encode(), -1)
        wait_for(lambda: name in self.params, 20.0)
        return self.params.get(name)

    def mode(self) -> tuple[int, bool] | None:
        return self.heartbeats[-1][1:] if self.heartbeats else None

    def speed(self) -> float | None:
        return self.speeds[-1][1] if self.speeds else None

    def close(self) -> None:
        self._stop.set()
        self._t.join(2)
        self.c.close()


def _records(path: Path) -> list[dict]:
    return [json.loads(ln) for ln in path.read_text().splitlines() if ln.strip()]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("failsafe")
    ports = {n: transport.free_port() for n in ("fs", "nofs")}
    scn = tmp / "failsafe.yaml"
    scn.write_text(
        SCENARIO.format(bridge=BRIDGE, gcs_timeout=GCS_TIMEOUT_S, port_fs=ports["fs"], port_nofs=ports["nofs"])
    )
    emus: list[subprocess.Popen] = []
    watches: dict[str, Watch] = {}
    up = None
    out = tmp / "up"
    res: dict = {"tmp": tmp, "scenario": scn, "ports": ports}
    try:
        for n in ("fs", "nofs"):
            emus.append(_emulator(ports[n], HOMES[n], SYSIDS[n], tmp / f"{n}.jsonl", tmp / f"emu_{n}.log"))
        watches = {n: Watch(ports[n], SYSIDS[n]) for n in ports}
        # --restart never: each rover is left to its own failsafe (a restarted bridge: test_supervision.py)
        up = spawn(["up", str(scn), "--out", str(out), "--plain", "--restart", "never"], log=tmp / "up.log")
        wait_file(out / "agents.json", 120.0, up)
        # both rovers driving (GUIDED, armed, moving), seen on the second link
        for n, w in watches.items():
            assert wait_for(lambda w=w: w.mode() == (GUIDED, True) and (w.speed() or 0.0) > 0.3, 90.0), n
        bridges = {
            a["name"]: a["pid"] for a in json.loads((out / "agents.json").read_text()) if a["kind"] == "mavlink_bridge"
        }
        for n in ("fs", "nofs"):
            os.kill(bridges[n], signal.SIGKILL)
        res["t_kill"] = time.time()
        # fs: HOLD by the rover's own failsafe; wait for it (a generous bound, not a figure)
        res["fs_hold"] = wait_for(lambda: watches["fs"].mode() == (HOLD, True), 60.0)
        # nofs: watched for as long again as the failsafe took on fs, and twice what it would need
        time.sleep(max(time.time() - res["t_kill"], 2 * (GCS_TIMEOUT_S + FS_TIMEOUT_S)))
        t_end = time.time()
        res["modes"] = {n: w.mode() for n, w in watches.items()}
        # figures for the report (printed, not asserted): when each rover stood still, and fs's HOLD
        res["t_stop"] = {
            n: next((t for t, v in w.speeds if t > res["t_kill"] and v == 0.0), None) for n, w in watches.items()
        }
        res["t_hold"] = next((t for t, m, _ in watches["fs"].heartbeats if t > res["t_kill"] and m == HOLD), None)
        res["t_fs_text"] = next((t for t, x in watches["fs"].texts if x == "GCS Failsafe"), None)
        res["nofs_modes_after_kill"] = {m for t, m, _ in watches["nofs"].heartbeats if t > res["t_kill"]}
        res["speeds_end"] = {n: [s for t, s in w.speeds if t > t_end - 1.0] for n, w in watches.items()}
        res["params_fs"] = {
            p: watches["fs"].read_param(p) for p in ("SYSID_MYGCS", "FS_GCS_ENABLE", "FS_ACTION", "FS_GCS_TIMEOUT")
        }
        res["params_nofs"] = {p: watches["nofs"].read_param(p) for p in ("SYSID_MYGCS", "FS_GCS_ENABLE")}
        kill_tree(up, out)
        up = None
        # a new bridge for nofs, armed in GUIDED since its bridge died: HOLD must be its first command
        n_before = len(_records(tmp / "nofs.jsonl"))
        b = spawn(
            [
                *("agent", "mavlink_bridge", "--scenario", str(scn), "--name", "nofs"),
                *("--listen", f"tcp/127.0.0.1:{transport.free_port()}", "--start-at", str(time.time() + 300)),
            ],
            log=tmp / "bridge2.log",
        )
        try:
            assert wait_for(lambda: "ready" in (tmp / "bridge2.log").read_text(errors="replace"), 120.0)
            res["modes_restarted"] = watches["nofs"].mode()
        finally:
            b.send_signal(signal.SIGTERM)
            b.wait(60)
        res["records_nofs_new"] = _records(tmp / "nofs.jsonl")[n_before:]
        res["records_fs"] = _records(tmp / "fs.jsonl")
        res["logs"] = {n: (out / "logs" / f"{n}.mavlink_bridge.log").read_text(errors="replace") for n in ports}
        yield res
    finally:
        if up is not None:
            kill_tree(up, out)
        for w in watches.values():
            w.close()
        for e in emus:
            e.send_signal(signal.SIGTERM)
        for e in emus:
            with contextlib.suppress(subprocess.TimeoutExpired):
                e.wait(10)
            if e.poll() is None:
                e.kill()


def test_bridge_sets_the_failsafe_and_it_reads_back(run):
    p = run["params_fs"]
    assert p == {"SYSID_MYGCS": BRIDGE, "FS_GCS_ENABLE": 1.0, "FS_ACTION": 2.0, "FS_GCS_TIMEOUT": GCS_TIMEOUT_S}
    sets = [r for r in run["records_fs"] if r["type"] == "PARAM_SET"]
    assert [r["fields"]["param_id"] for r in sets] == ["SYSID_MYGCS", "FS_GCS_ENABLE", "FS_ACTION", "FS_GCS_TIMEOUT"]
    assert all(r["src_system"] == BRIDGE for r in sets)
    assert "GCS failsafe set" in run["logs"]["fs"]
    # without configure_failsafe nothing is changed, and the bridge says the rover is unsupervised
    assert run["params_nofs"] == {"SYSID_MYGCS": 255.0, "FS_GCS_ENABLE": 0.0}
    assert not [r for r in run["records_nofs_new"] if r["type"] == "PARAM_SET"]
    assert "GCS failsafe will not stop it if this bridge dies" in run["logs"]["nofs"]
    assert "FS_GCS_ENABLE is 0" in run["logs"]["nofs"] and "not the bridge's system id 245" in run["logs"]["nofs"]


def test_killed_bridge_rover_with_failsafe_goes_to_hold_and_stops(run):
    assert run["fs_hold"], run["modes"]
    assert run["modes"]["fs"] == (HOLD, True)  # HOLD, still armed: a person takes it from there
    assert run["speeds_end"]["fs"] and max(run["speeds_end"]["fs"]) == 0.0
    fired = [r for r in run["records_fs"] if r["type"] == "GCS_FAILSAFE"]
    assert len(fired) == 1 and fired[0]["outcome"] == "GCS Failsafe: GUIDED -> HOLD"
    # on the emulator's own clock: not before FS_GCS_TIMEOUT + FS_TIMEOUT after the bridge's last heartbeat
    waited = fired[0]["t"] - fired[0]["fields"]["last_seen_t"]
    assert waited > GCS_TIMEOUT_S + FS_TIMEOUT_S
    k = run["t_kill"]
    print(
        f"\nGCS failsafe {waited:.2f} s after the bridge's last heartbeat (FS_GCS_TIMEOUT + FS_TIMEOUT = 3.5 s); "
        f"after the SIGKILL: fs stood still at {run['t_stop']['fs'] - k:.2f} s, 'GCS Failsafe' at "
        f"{run['t_fs_text'] - k:.2f} s, a HOLD heartbeat at {run['t_hold'] - k:.2f} s; "
        f"nofs stood still at {run['t_stop']['nofs'] - k:.2f} s (GUIDED timeout)"
    )


def test_killed_bridge_rover_without_failsafe_stops_but_stays_guided(run):
    assert run["nofs_modes_after_kill"] == {GUIDED}
    assert run["modes"]["nofs"] == (GUIDED, True)  # Rover's behaviour: GUIDED timeout stops it, nothing more
    assert run["speeds_end"]["nofs"] and max(run["speeds_end"]["nofs"]) == 0.0


def test_a_bridge_finding_its_rover_armed_in_guided_sends_hold_first(run):
    new = [r for r in run["records_nofs_new"] if r["src_system"] == BRIDGE]
    commands = [r for r in new if r["type"] in ("COMMAND_LONG", "SET_POSITION_TARGET_LOCAL_NED", "SET_MODE")]
    first = commands[0]
    assert first["type"] == "COMMAND_LONG" and first["fields"]["command"] == mavlink.MAV_CMD_DO_SET_MODE
    assert first["fields"]["param2"] == HOLD and first["outcome"].startswith("ack 0")
    # then the normal start-up: streams, GUIDED again (and already armed)
    modes = [r["fields"]["param2"] for r in commands if r["fields"].get("command") == mavlink.MAV_CMD_DO_SET_MODE]
    assert modes[:2] == [HOLD, GUIDED]
    assert run["modes_restarted"] == (GUIDED, True)


def test_bridge_sets_the_gcs_id_by_its_newer_name_on_newer_firmware(tmp_path):
    """ArduPilot 4.7 names the GCS id MAV_GCS_SYSID: no answer to SYSID_MYGCS, so the bridge uses that."""
    port = transport.free_port()
    rec = tmp_path / "rec.jsonl"
    emu = start_emulator(
        port,
        f"--home={HOMES['fs']}",
        "--ekf-delay",
        "0",
        *("--record", str(rec)),
        *("--gcs-sysid-param", "MAV_GCS_SYSID"),
    )
    try:
        scn = tmp_path / "one.yaml"
        scn.write_text(SCENARIO.format(bridge=BRIDGE, gcs_timeout=GCS_TIMEOUT_S, port_fs=port, port_nofs=port + 1))
        b = spawn(
            [
                *(
                    "agent",
                    "mavlink_bridge",
                    "--scenario",
                    str(scn),
                    "--name",
                    "nofs",
                    "--url",
                    f"tcp:127.0.0.1:{port}",
                ),
                *("--configure-failsafe", "--listen", f"tcp/127.0.0.1:{transport.free_port()}"),
                *("--start-at", str(time.time() + 300)),
            ],
            log=tmp_path / "bridge.log",
        )
        try:
            assert wait_for(lambda: "ready" in (tmp_path / "bridge.log").read_text(errors="replace"), 120.0)
        finally:
            b.send_signal(signal.SIGTERM)
            b.wait(60)
    finally:
        emu.send_signal(signal.SIGTERM)
        emu.wait(10)
    recs = _records(rec)
    reads = [r["fields"]["param_id"] for r in recs if r["type"] == "PARAM_REQUEST_READ"]
    assert list(dict.fromkeys(reads))[:2] == ["SYSID_MYGCS", "MAV_GCS_SYSID"]  # the old name first, unanswered
    sets = {r["fields"]["param_id"]: r["fields"]["param_value"] for r in recs if r["type"] == "PARAM_SET"}
    assert sets == {"MAV_GCS_SYSID": BRIDGE, "FS_GCS_ENABLE": 1.0, "FS_ACTION": 2.0, "FS_GCS_TIMEOUT": GCS_TIMEOUT_S}


def test_a_restarted_bridge_leaves_alone_a_rover_someone_else_has(tmp_path):
    """`fleet up` restarts a dead bridge with --restarted: a rover found disarmed (here: a fresh one, as after a
    person disarmed it or a reboot) is someone else's, and the new bridge neither arms it nor changes its mode;
    it says so and exits 0, so it is not restarted again."""
    port = transport.free_port()
    rec = tmp_path / "rec.jsonl"
    emu = start_emulator(port, f"--home={HOMES['fs']}", "--ekf-delay", "0", "--record", str(rec))
    try:
        scn = tmp_path / "one.yaml"
        scn.write_text(SCENARIO.format(bridge=BRIDGE, gcs_timeout=GCS_TIMEOUT_S, port_fs=port, port_nofs=port + 1))
        b = spawn(
            [
                *("agent", "mavlink_bridge", "--scenario", str(scn), "--name", "nofs"),
                *("--url", f"tcp:127.0.0.1:{port}", "--restarted"),
                *("--listen", f"tcp/127.0.0.1:{transport.free_port()}", "--start-at", str(time.time() + 300)),
            ],
            log=tmp_path / "bridge.log",
        )
        try:
            rc = b.wait(120)
        finally:
            if b.poll() is None:
                b.kill()
    finally:
        emu.send_signal(signal.SIGTERM)
        emu.wait(10)
    log_text = (tmp_path / "bridge.log").read_text(errors="replace")
    assert rc == 0, log_text
    assert "restarted: the rover is in" in log_text and "will not take it back" in log_text
    commands = [r for r in _records(rec) if r["type"] in ("COMMAND_LONG", "SET_MODE", "SET_POSITION_TARGET_LOCAL_NED")]
    moved = [
        r
        for r in commands
        if r["type"] != "COMMAND_LONG"
        or r["fields"]["command"] in (mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
    ]
    assert moved == []  # no mode change, no arming, no target: only what it reads
