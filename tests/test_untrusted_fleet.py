"""Every message is untrusted input (issue 12), against a running fleet: `fleet up` as real processes, and a
Zenoh session of the test's own beside it (as a buggy or hostile peer would be) putting bad payloads on
every key the fleet listens to.

What must hold however bad the payloads: no agent exits before the end, the run is not stopped by a
stop order that is not its own (it runs to the end of its duration), `fleet up` exits 0, no robot drives
beyond its limits (chain5's |v| <= 1.2 m/s, |w| <= 5 rad/s, in every recorded pose), every recorded
number is finite, the recording is readable, and the agents counted what they dropped.  A busy 2-core
machine delays everything: the test waits for the recording to show the run going, asserts over the whole
run (not an instant), and never on how fast anything happened.
"""

from __future__ import annotations

import json
import math
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from fleetcheck import REPO, kill_tree, pid_alive, spawn, wait_file, wait_recorded
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from fleet import record, scenario, transport

pytestmark = pytest.mark.slow

V_MAX, W_MAX = 1.2, 5.0  # chain5's control.limits
ROBOTS = ("leader", "f1", "f2")
UP_SLACK_S = 60.0


def _scenario(tmp_path: Path, duration: float) -> Path:
    """chain5 cut to its first three robots (leader -> f1 -> f2), for ``duration`` s."""
    d = yaml.safe_load((REPO / "configs" / "chain5.yaml").read_text())
    d["robots"] = d["robots"][:3]
    d["duration"] = duration
    p = tmp_path / "chain3.yaml"
    p.write_text(yaml.safe_dump(d))
    sc = scenario.load(p)
    assert sc.control.limits.v_max == V_MAX and sc.control.limits.w_max == W_MAX
    return p


class _Fleet:
    """`fleet up` on a free loopback port with --stats, and a Zenoh session of the test's own connected to it."""

    def __init__(self, tmp_path: Path, duration: float) -> None:
        self.duration = duration
        self.scn = _scenario(tmp_path, duration)
        self.out = tmp_path / "up"
        self.stats = tmp_path / "stats"
        self.log = tmp_path / "up.log"
        self.ep = f"tcp/127.0.0.1:{transport.free_port()}"
        self.p = spawn(
            ["up", str(self.scn), "--out", str(self.out), "--listen", self.ep, "--stats", str(self.stats), "--plain"],
            log=self.log,
        )
        self.session = None

    def wait_running(self) -> list[dict]:
        """Once every robot has a recorded pose 1 s into the run: the agents (agents.json)."""
        wait_file(self.out / "agents.json", UP_SLACK_S, self.p)
        wait_recorded(
            self.out / "run.mcap",
            lambda r: set(r.poses) >= set(ROBOTS) and all(r.poses[n]["t"][-1] > 1.0 for n in ROBOTS),
            UP_SLACK_S,
            self.p,
        )
        self.session = transport.open_session(transport.make_config("client", connect=[self.ep]), "for the test")
        return json.loads((self.out / "agents.json").read_text())

    def put(self, key: str, data: bytes) -> None:
        assert self.session is not None
        self.session.put(key, data)

    def finish(self) -> tuple[int, str]:
        if self.session is not None:
            self.session.close()
            self.session = None
        try:
            rc = self.p.wait(self.duration + UP_SLACK_S)
        except subprocess.TimeoutExpired:
            pytest.fail(f"fleet up did not end by itself within {self.duration + UP_SLACK_S} s")
        return rc, self.log.read_text(errors="replace")

    def kill(self) -> None:
        if self.session is not None:
            self.session.close()
        kill_tree(self.p, self.out)

    def stat(self, name: str, kind: str) -> dict:
        return json.loads((self.stats / f"{name}.{kind}.json").read_text())


def _assert_fleet_held(f: _Fleet, agents: list[dict], rc: int, log: str) -> record.Recording:
    """No agent died, the run went to its end, no robot beyond its limits or non-finite in the recording."""
    assert rc == 0, log
    assert "died" not in log and "when stopped" not in log, log
    assert "stopping (end of duration)" in log, log
    rec = record.read(f.out / "run.mcap")
    for name in ROBOTS:
        p = rec.poses[name]
        for k in ("t", "x", "y", "theta", "v", "w"):
            assert np.all(np.isfinite(p[k])), (name, k)
        assert np.all(np.abs(p["v"]) <= V_MAX + 1e-9), (name, float(np.abs(p["v"]).max()))
        assert np.all(np.abs(p["w"]) <= W_MAX + 1e-9), (name, float(np.abs(p["w"]).max()))
        assert np.all(np.abs(p["x"]) < 1e3) and np.all(np.abs(p["y"]) < 1e3), name
        # the run was not stopped early: the robot still has poses near the end of the duration
        assert p["t"][-1] >= f.duration - 1.0, (name, float(p["t"][-1]))
    for name in ROBOTS[1:]:
        fr = rec.formations[name]
        early = [s for s, t in zip(fr["state"], fr["t"], strict=True) if t < f.duration - 0.5]
        assert "stopped" not in early, name  # no stop order obeyed before fleet up's own
    assert {a["pid"] for a in agents}, agents
    return rec


def _max_step_speed(p: dict[str, np.ndarray]) -> float:
    """The fastest the recorded positions moved between consecutive poses at least 20 ms apart [m/s]."""
    t, x, y = p["t"], p["x"], p["y"]
    keep = [0]
    for i in range(1, t.size):
        if t[i] - t[keep[-1]] >= 0.02:
            keep.append(i)
    k = np.asarray(keep)
    return float(np.max(np.hypot(np.diff(x[k]), np.diff(y[k])) / np.diff(t[k])))


def _now_ns() -> int:
    return time.time_ns()


def test_every_row_of_the_table_against_a_running_fleet(tmp_path):
    """The issue's table, row by row, on one run: each bad payload in turn, then the fleet must have held."""
    f = _Fleet(tmp_path, 16.0)
    try:
        agents = f.wait_running()
        rows: list[tuple[str, object]] = [
            # any payload on fleet/_run/stop: not of this run
            ("fleet/_run/stop", b"x"),
            ("fleet/_run/stop", {"at_ns": _now_ns()}),
            ("fleet/_run/stop", {"at_ns": _now_ns(), "run_id": "deadbeef"}),
            ("fleet/_run/stop", {"v_schema": 1, "at_ns": "now", "run_id": "x"}),
            # cmd_vel with NaN strings, huge, too fast, a bad src stamp
            ("fleet/f2/cmd_vel", {"v": "nan", "w": "nan", "stamp_ns": _now_ns()}),
            ("fleet/f2/cmd_vel", {"v": 1e308, "w": 1e308, "stamp_ns": _now_ns()}),
            ("fleet/f2/cmd_vel", {"v": 0.1, "w": 0.0, "stamp_ns": _now_ns(), "src_stamp_ns": "oops"}),
            ("fleet/leader/cmd_vel", {"v": "nan", "w": "nan", "stamp_ns": _now_ns()}),
            # [1] and {"dist": "x"} on status keys
            ("fleet/leader/status", [1]),
            ("fleet/leader/status", {"dist": "x"}),
            ("fleet/f1/status", {"robot": "f1", "kind": "follower", "state": "ok", "dist": "x"}),
            ("fleet/f1/status/robot", {"robot": "f1", "state": "ok", "elapsed_s": "x"}),
            # a pose at 1e308 (the recorder, the Foxglove scene, the follower)
            (
                "fleet/leader/pose",
                {"t": 1.0, "x": 1e308, "y": 1e308, "theta": 0.0, "v": 0.0, "w": 0.0, "stamp_ns": _now_ns()},
            ),
        ]
        for key, payload in rows:
            data = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
            for _ in range(10):
                f.put(key, data)
                time.sleep(0.005)
        # a leader pose stamped a minute in the future (plausible otherwise), for 0.5 s
        for _ in range(50):
            future = {
                "t": 1.0,
                "x": 0.0,
                "y": 3.0,
                "theta": 0.0,
                "v": 0.2,
                "w": 0.0,
                "stamp_ns": _now_ns() + 60 * 10**9,
            }
            f.put("fleet/leader/pose", json.dumps(future).encode())
            time.sleep(0.01)
        # {v: 5, w: 3} at 200 Hz for 1.5 s, beside f2's own controller (50 Hz): the robot drives at most 1.2 m/s
        t_end = time.time() + 1.5
        while time.time() < t_end:
            f.put("fleet/f2/cmd_vel", json.dumps({"v": 5.0, "w": 3.0, "stamp_ns": _now_ns()}).encode())
            time.sleep(0.005)
        assert f.p.poll() is None, "fleet up ended during the injection"
        assert all(pid_alive(a["pid"]) for a in agents), [a for a in agents if not pid_alive(a["pid"])]
        rc, log = f.finish()
    finally:
        f.kill()
    rec = _assert_fleet_held(f, agents, rc, log)
    assert _max_step_speed(rec.poses["f2"]) <= V_MAX * 1.05 + 0.05
    # what was dropped was counted, by the agent it was meant for
    assert f.stat("f2", "sim_robot")["rejected"] >= 30
    assert f.stat("leader", "sim_robot")["rejected"] >= 10
    f1 = f.stat("f1", "follower")
    assert f1["rejected"] >= 50 + 20 + 10, f1  # the future poses, the statuses on leader/status, the 1e308 poses
    for name, kind in [(r, k) for r in ROBOTS for k in ("sim_robot", "leader" if r == "leader" else "follower")]:
        assert f.stat(name, kind)["why"] in ("SIGTERM", "run stopped", "parent exited"), (name, kind)


# --------------------------------------------------------------------------- the fuzz test

KEYS_PER_ROBOT = ("pose", "beacon", "cmd_vel", "status", "status/robot", "formation")
FUZZ_S = 10.0
BAD = st.sampled_from(
    [1e308, -1e308, 1e6 + 1, 101.0, "nan", "inf", "x", None, True, False, [], {}, [1], 2**63, -1, -(2**63), 0.5]
)
NUMBER = st.one_of(st.floats(allow_nan=False, allow_infinity=False), st.integers(-(2**70), 2**70), BAD)
JSON = st.recursive(
    st.one_of(st.none(), st.booleans(), st.floats(allow_nan=False, allow_infinity=False), st.integers(), st.text()),
    lambda c: st.one_of(st.lists(c, max_size=4), st.dictionaries(st.text(max_size=8), c, max_size=4)),
    max_leaves=12,
)


def _template(kind: str, robot: str, now_ns: int) -> dict:
    if kind in ("pose", "beacon"):
        return {"t": 1.0, "x": 0.5, "y": 0.5, "theta": 0.1, "v": 0.1, "w": 0.0, "stamp_ns": now_ns, "seq": 1}
    if kind == "cmd_vel":
        return {"v": 0.1, "w": 0.1, "stamp_ns": now_ns, "src_stamp_ns": now_ns}
    if kind == "status":
        return {"robot": robot, "kind": "leader", "state": "ok", "t": 1.0, "dist": 0.1, "stamp_ns": now_ns}
    if kind == "status/robot":
        return {"robot": robot, "kind": "robot", "state": "ok", "elapsed_s": 1.0, "stamp_ns": now_ns}
    if kind == "formation":
        return {"t": 1.0, "leader": "leader", "lx_d": 1.0, "ly_d": 1.0, "lx": 0.0, "ly": 0.0, "ex": 1.0, "ey": 1.0}
    if kind == "start":
        return {"start_ns": now_ns, "duration": 5.0, "run_id": "abcd"}
    return {"at_ns": now_ns, "run_id": "abcd"}  # stop


@st.composite
def _message(draw: st.DrawFn) -> tuple[str, bytes]:
    robot = draw(st.sampled_from([*ROBOTS, "ghost"]))
    kind = draw(st.sampled_from([*KEYS_PER_ROBOT, "start", "stop"]))
    key = f"fleet/_run/{kind}" if kind in ("start", "stop") else f"fleet/{robot}/{kind}"
    how = draw(st.sampled_from(["bytes", "json", "broken", "future", "extreme_cmd"]))
    if how == "bytes":
        return key, draw(st.binary(max_size=64))
    if how == "json":
        return key, json.dumps(draw(JSON)).encode()
    d = _template(kind, robot, time.time_ns())
    if how == "future":  # plausible but for the stamp, a few seconds to years ahead
        ahead = draw(st.integers(2 * 10**9, 10**17))
        for k in ("stamp_ns", "at_ns"):
            if k in d:
                d[k] += ahead
        if kind == "start":  # a start of another run: agents already started must ignore it
            d["start_ns"] += ahead
        return key, json.dumps(d).encode()
    if how == "extreme_cmd" and kind == "cmd_vel":  # within the message's range, beyond the robot's limits
        d["v"], d["w"] = draw(st.floats(-100, 100)), draw(st.floats(-100, 100))
        return key, json.dumps(d).encode()
    # broken: one to three fields replaced by a wrong type or an out-of-range or a huge value
    for k in draw(st.lists(st.sampled_from(sorted(d)), min_size=1, max_size=3, unique=True)):
        d[k] = draw(BAD)
    if kind == "pose":  # a pose must not become valid by chance (it would be recorded as the robot's)
        d["x"] = 1e308
    if kind == "stop":  # nor a stop of a run id the fleet might have
        d["run_id"] = draw(st.sampled_from(["", "XYZ", 5, None, "g" * 70]))
    return key, json.dumps(d, allow_nan=True).encode()


def test_fuzz_a_running_fleet(tmp_path):
    """Random and adversarial payloads on every key the fleet subscribes to, for FUZZ_S seconds."""
    f = _Fleet(tmp_path, 24.0)
    sent = [0]
    try:
        agents = f.wait_running()
        t_end = time.time() + FUZZ_S

        # Few examples a call, called again while time is left: hypothesis goes on generating up to
        # max_examples after the time is up (seconds on a loaded machine), and the run must outlast it.
        @settings(
            max_examples=50,
            deadline=None,
            database=None,
            phases=[Phase.generate],
            suppress_health_check=list(HealthCheck),
        )
        @given(st.lists(_message(), min_size=1, max_size=8))
        def blast(msgs: list[tuple[str, bytes]]) -> None:
            if time.time() >= t_end:
                return
            for key, data in msgs:
                f.put(key, data)
                sent[0] += 1
            time.sleep(0.002)

        while time.time() < t_end:  # each call generates up to max_examples; go on for the whole FUZZ_S
            blast()
        assert f.p.poll() is None, "fleet up ended during the fuzzing"
        assert all(pid_alive(a["pid"]) for a in agents), [a for a in agents if not pid_alive(a["pid"])]
        rc, log = f.finish()
    finally:
        f.kill()
    assert sent[0] > 200
    rec = _assert_fleet_held(f, agents, rc, log)
    assert not rec.truncated
    for name in ROBOTS:
        assert math.isfinite(float(rec.poses[name]["x"][-1]))
    rep = subprocess.run(
        [*spawn.__globals__["FLEET"], "report", str(f.out / "run.mcap")], cwd=REPO, capture_output=True, timeout=60
    )
    assert rep.returncode == 0, rep.stderr
