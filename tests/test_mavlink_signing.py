"""MAVLink 2 signing through the bridge: the key from the scenario's environment variable, against a signing
emulator process; a bridge without the key is refused and says why."""

from __future__ import annotations

import os
import select
import signal
import subprocess
import time

import pytest
from fleetcheck import FLEET, REPO, kill_tree, spawn

from fleet import record, transport

pytestmark = pytest.mark.slow  # each test runs a rover and fleet up
KEY_VAR = "FLEET_TEST_SIGNING_KEY"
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


@pytest.fixture(scope="module")
def signed_rover(tmp_path_factory):
    """A signing emulator (key from KEY_VAR) on a free port."""
    tmp = tmp_path_factory.mktemp("signed")
    port = transport.free_port()
    env = {**os.environ, KEY_VAR: "correct horse battery staple"}
    p = subprocess.Popen(
        [
            *(*FLEET, "agent", "mavlink-rover-emulator", "--port", str(port), "--home=47.397742,8.545594,488"),
            *("--heading", "90", "--ekf-delay", "0.5", "--signing-key-env", KEY_VAR),
        ],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=open(tmp / "emu.log", "wb"),  # noqa: SIM115 - handed to the child
        start_new_session=True,
    )
    try:
        ready, _, _ = select.select([p.stdout], [], [], 30.0)
        line = p.stdout.readline().decode() if ready else ""
        assert "signing=on" in line, line
        yield tmp, port, env
    finally:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()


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
