"""Issue 6 over real processes: `fleet up --foxglove` serves the scene live over Foxglove's WebSocket
protocol; `fleet up` recordings carry the Foxglove scene; a recording cut short by a SIGKILLed
recorder still reads with `fleet report` and `fleet plot`."""

import asyncio
import itertools
import json
import os
import signal
import subprocess
import sys
import time

import pytest
from fleetcheck import kill_tree, spawn, wait_file, wait_recorded
from mcap.reader import make_reader

from conftest import CONFIGS
from fleet import record, transport

websockets = pytest.importorskip("websockets")
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate  # noqa: E402
from mcap_protobuf.decoder import DecoderFactory  # noqa: E402

pytestmark = pytest.mark.slow  # each test runs fleet up for 6 s or more
CHAIN5 = str(CONFIGS / "chain5.yaml")
ROBOTS = {"leader", "f1", "f2", "f3", "f4"}


async def _listen(port: int, seconds: float) -> dict[str, list[bytes]]:
    """A Foxglove WebSocket client: subscribe to every advertised channel, collect messages by topic."""
    t_end = time.monotonic() + 60.0
    while True:  # the server comes up once `fleet up` has started its agents
        try:
            ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"])
            break
        except OSError:
            if time.monotonic() > t_end:
                raise
            await asyncio.sleep(0.2)
    topics: dict[int, str] = {}
    got: dict[str, list[bytes]] = {}
    async with ws:
        assert ws.subprotocol == "foxglove.sdk.v1"
        stop = time.monotonic() + seconds
        while time.monotonic() < stop:
            try:
                m = await asyncio.wait_for(ws.recv(), 2.0)
            except TimeoutError:
                continue
            if isinstance(m, str):
                d = json.loads(m)
                if d["op"] == "advertise":
                    new = [c for c in d["channels"] if c["id"] not in topics]
                    for c in new:
                        topics[c["id"]] = c["topic"]
                    subs = [{"id": c["id"], "channelId": c["id"]} for c in new]
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            else:
                assert m[0] == 0x01  # message data: opcode, subscription id (u32), log time (u64), payload
                sub = int.from_bytes(m[1:5], "little")
                got.setdefault(topics[sub], []).append(bytes(m[13:]))
    return got


def test_fleet_up_foxglove_serves_the_scene_live(tmp_path):
    port = transport.free_port()
    out = tmp_path / "up"
    p = spawn(
        ["up", CHAIN5, "--duration", "8", "--out", str(out), "--plain", "--foxglove", str(port)], log=tmp_path / "log"
    )
    try:
        got = asyncio.run(_listen(port, 6.0))
        rc = p.wait(60)
    finally:
        kill_tree(p, out)
    assert rc == 0, (tmp_path / "log").read_text()
    scenes = [SceneUpdate.FromString(b) for b in got.get("/fleet/scene", [])]
    assert len(scenes) >= 10
    last = scenes[-1]
    ids = {e.id for e in last.entities}
    assert {f"robot/{r}" for r in ROBOTS} <= ids and {f"slot/f{i}" for i in range(1, 5)} <= ids
    assert len(got.get("/fleet/tf", [])) >= 10
    pose = json.loads(got["/fleet/f2/pose"][-1])
    assert {"t", "x", "y", "theta", "v", "w"} <= set(pose)

    # The recording of the same run carries the scene, decodable with Foxglove's published schemas.
    # A scene draws the robots heard from so far: the first ones may lack a robot whose first pose the recorder
    # had not read yet; a robot once drawn stays, and from the first scene with every robot on, each has them all.
    robots = {f"robot/{r}" for r in ROBOTS}
    drawn: list[set[str]] = []
    with open(out / "run.mcap", "rb") as f:
        for schema, _ch, _m, decoded in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
            topics=["/fleet/scene"]
        ):
            assert schema.name == "foxglove.SceneUpdate"
            drawn.append({e.id for e in decoded.entities} & robots)
    assert len(drawn) >= 40  # 10 Hz over an 8 s run
    assert robots in drawn, drawn
    assert all(a <= b for a, b in itertools.pairwise(drawn)), drawn  # none drops out once drawn


def test_report_and_plot_read_a_recording_whose_recorder_was_killed(tmp_path):
    out = tmp_path / "up"
    p = spawn(["up", CHAIN5, "--duration", "6", "--out", str(out), "--plain"], log=tmp_path / "log")
    try:
        wait_file(out / "agents.json", 60, p)
        # kill it once every follower's formation records are in the file (not after a fixed sleep)
        wait_recorded(out / "run.mcap", lambda rec: set(rec.formations) >= ROBOTS - {"leader"}, 60, p)
        agents = json.loads((out / "agents.json").read_text())
        os.kill(next(a["pid"] for a in agents if a["kind"] == "recorder"), signal.SIGKILL)
        p.wait(60)
    finally:
        kill_tree(p, out)
    assert record.read(out / "run.mcap").truncated
    fleet = [sys.executable, "-m", "fleet.cli"]
    r = subprocess.run([*fleet, "report", str(out / "run.mcap")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "cut short" in r.stdout and all(f in r.stdout for f in ("f1", "f2", "f3", "f4"))
    r = subprocess.run(
        [*fleet, "plot", str(out / "run.mcap"), "--out", str(tmp_path / "fig")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert "cut short" in r.stdout and (tmp_path / "fig" / "f4_states.png").stat().st_size > 10_000
