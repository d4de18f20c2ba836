"""MAVLink 2 signing through the bridge: the key from the scenario's environment variable, against a signing
emulator process; a bridge without the key is refused and says why; a third party's unsigned commands are
ignored by the signing rover while the bridge's signed ones are obeyed (issue 13, item 6; docs/mavlink.md).

The third party is a pymavlink connection of the test's own, without the key: it asks for GUIDED, arms,
and sends velocity targets, before the fleet runs and all through the run (then: HOLD, disarm, full
reverse).  What the rover does is read from its pose: before the run by a second, signed connection of
the test that only listens (an unsigned one would get no answer to its stream requests), during the run
from the fleet's recording."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from fleetcheck import FLEET, REPO, kill_tree, spawn, start_emulator
from pymavlink import mavutil

from fleet import mavproto, record, transport

pytestmark = pytest.mark.slow  # each test runs a rover and fleet up
KEY_VAR = "FLEET_TEST_SIGNING_KEY"
PASSPHRASE = "correct horse battery staple"
SCENARIO = """
name: signed
step: 0.01
duration: 3.0
backend: mavlink
fleet: {{control_rate_hz: 25.0}}
mavlink:
  origin: {{lat: 47.397742, lon: 8.545594, alt: 488.0}}
  connect_timeout: 5.0
  arm_timeout: 10.0
  {signing}
robots:
  - name: leader
    mavlink: {{url: "tcp:127.0.0.1:{port}"}}
    motion: {{kind: constant, v: 0.5}}
"""


@contextlib.contextmanager
def _signing_emulator(tmp: Path, env: dict[str, str]) -> Iterator[int]:
    """A signing emulator process (key from KEY_VAR in ``env``) on a free port; yields the port."""
    port = transport.free_port()
    p = start_emulator(
        port,
        *("--home=47.397742,8.545594,488", "--heading", "90", "--ekf-delay", "0.5", "--signing-key-env", KEY_VAR),
        log=tmp / f"emu{port}.log",
        env=env,
        expect="signing=on",
    )
    try:
        yield port
    finally:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()


@pytest.fixture(scope="module")
def signed_rover(tmp_path_factory):
    """A signing emulator (key from KEY_VAR) on a free port."""
    tmp = tmp_path_factory.mktemp("signed")
    env = {**os.environ, KEY_VAR: PASSPHRASE}
    with _signing_emulator(tmp, env) as port:
        yield tmp, port, env


def test_signed_rover_drives_with_the_key_from_the_environment(signed_rover):
    tmp, port, env = signed_rover
    scn = tmp / "signed.yaml"
    scn.write_text(SCENARIO.format(port=port, signing=f"signing_key_env: {KEY_VAR}"))
    out = tmp / "up"
    p = spawn(["up", str(scn), "--out", str(out), "--plain"], log=tmp / "up.log", env=env)
    try:
        rc = p.wait(90)
    finally:
        kill_tree(p, out)
    assert rc == 0, (tmp / "up.log").read_text()
    pz = record.read(out / "run.mcap").poses["leader"]
    assert pz["x"].max() - pz["x"][0] > 0.5  # it drove east (heading 90 deg = theta 0) on signed commands


def test_bridge_without_the_key_is_refused_and_says_why(signed_rover):
    tmp, port, _env = signed_rover
    scn = tmp / "unsigned.yaml"
    scn.write_text(SCENARIO.format(port=port, signing=""))
    p = subprocess.run(
        [
            *(*FLEET, "agent", "mavlink_bridge", "--scenario", str(scn), "--name", "leader"),
            *("--listen", f"tcp/127.0.0.1:{transport.free_port()}", "--start-at", str(time.time())),
        ],
        cwd=REPO,
        capture_output=True,
        timeout=90,
    )
    err = p.stderr.decode().strip().splitlines()
    assert p.returncode == 1 and err[-1].startswith("error:"), err
    assert "no COMMAND_ACK" in err[-1] and "signing_key_env" in err[-1], err[-1]


# --------------------------------------------------------------------------- a third party without the key

ROVER = 1  # the emulator's system id
GUIDED_CUSTOM_MODE = mavproto.GUIDED


def _mav(port: int, sysid: int, key: bytes | None = None) -> mavutil.mavfile:
    c = mavutil.mavlink_connection(
        f"tcp:127.0.0.1:{port}", source_system=sysid, source_component=191, dialect="ardupilotmega"
    )
    if key is not None:
        c.setup_signing(key, sign_outgoing=True)
    return c


class Intruder:
    """A third party on the rover's link without the key: every MAVLink command that would move or stop
    it, unsigned, over and over (``drive``: GUIDED, arm, 1 m/s ahead; ``spoil``: HOLD, disarm, full
    reverse), from a thread until ``stop``; ``acks`` counts the COMMAND_ACKs it got (none expected)."""

    def __init__(self, port: int, sysid: int = 200) -> None:
        self.c = _mav(port, sysid)
        self.mode = "drive"
        self.acks = 0
        self.sent = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> Intruder:
        self._t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._t.join(10)
        self.c.close()

    def _run(self) -> None:
        mav, m = self.c.mav, mavutil.mavlink
        while not self._stop.is_set():
            if self.mode == "drive":
                mode, arm, vx = GUIDED_CUSTOM_MODE, 1, 1.0
            else:
                mode, arm, vx = mavproto.HOLD, 0, -2.0
            base = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            mav.command_long_send(ROVER, 1, m.MAV_CMD_DO_SET_MODE, 0, base, mode, 0, 0, 0, 0, 0)
            mav.set_mode_send(ROVER, base, mode)
            # 21196: ArduPilot's "force" magic, arm or disarm whatever the checks say
            mav.command_long_send(ROVER, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, arm, 21196, 0, 0, 0, 0, 0)
            for _ in range(5):  # velocity targets at 20 Hz, as the bridge sends them
                mav.set_position_target_local_ned_send(
                    0, ROVER, 1, m.MAV_FRAME_BODY_NED, 0x05C7, 0, 0, 0, vx, 0, 0, 0, 0, 0, 0, 0
                )
                self.sent += 1
                while (msg := self.c.recv_match(type="COMMAND_ACK", blocking=False)) is not None:
                    if msg.target_system == self.c.source_system:
                        self.acks += 1
                self._stop.wait(0.05)


def _watch(port: int, key: bytes, seconds: float) -> list[tuple[int, int, int, int, int]]:
    """A signed connection that only listens: (lat, lon [deg 1e7], vx [cm/s], custom mode, armed) of the
    rover's GLOBAL_POSITION_INT / HEARTBEAT over ``seconds``."""
    c = _mav(port, 201, key)
    m = mavutil.mavlink
    try:
        interval = m.MAV_CMD_SET_MESSAGE_INTERVAL
        c.mav.command_long_send(ROVER, 1, interval, 0, m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 100_000, 0, 0, 0, 0, 0)
        mode, armed, seen = -1, -1, []
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            msg = c.recv_match(type=["GLOBAL_POSITION_INT", "HEARTBEAT"], blocking=True, timeout=0.5)
            if msg is None or msg.get_srcSystem() != ROVER:
                continue
            if msg.get_type() == "HEARTBEAT":
                mode, armed = msg.custom_mode, int(bool(msg.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED))
            elif mode >= 0:
                seen.append((msg.lat, msg.lon, msg.vx, mode, armed))
        return seen
    finally:
        c.close()


def test_a_third_partys_unsigned_commands_are_ignored_and_the_bridges_signed_ones_obeyed(tmp_path):
    env = {**os.environ, KEY_VAR: PASSPHRASE}
    key = mavproto.signing_key_from_text(PASSPHRASE)
    with _signing_emulator(tmp_path, env) as port, Intruder(port) as intruder:
        # Before the fleet: the intruder asks for GUIDED, arms, drives at 1 m/s; the rover stays put.
        time.sleep(1.0)  # past --ekf-delay: a rover that listened could arm now
        seen = _watch(port, key, 3.0)
        assert len(seen) > 10, seen
        assert {s[3] for s in seen} == {mavproto.MANUAL} and {s[4] for s in seen} == {0}, seen[-1]
        assert len({(lat, lon) for lat, lon, *_ in seen}) == 1 and {s[2] for s in seen} == {0}, seen[-1]
        # The fleet: the bridge, with the key, drives it east while the intruder orders HOLD, disarm, reverse.
        intruder.mode = "spoil"
        scn = tmp_path / "signed.yaml"
        scn.write_text(SCENARIO.format(port=port, signing=f"signing_key_env: {KEY_VAR}"))
        out = tmp_path / "up"
        p = spawn(["up", str(scn), "--out", str(out), "--plain"], log=tmp_path / "up.log", env=env)
        try:
            rc = p.wait(90)
        finally:
            kill_tree(p, out)
        sent, acks = intruder.sent, intruder.acks
    log = (tmp_path / "up.log").read_text()
    assert rc == 0, log
    assert "takeover" not in log, log  # nobody else changed its mode or disarmed it
    pz = record.read(out / "run.mcap").poses["leader"]
    assert pz["x"].max() - pz["x"][0] > 0.5  # it drove east on the bridge's signed commands ...
    assert pz["v"].min() >= 0.0  # ... and never reversed on the intruder's
    assert sent > 50 and acks == 0, (sent, acks)
