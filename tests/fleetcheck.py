"""Test helpers: run `fleet` commands as processes, and recompute formation errors from recorded poses.

``tail_from_poses`` does not read the formation channel: it interpolates the leader's
recorded pose to each of the follower's pose instants, applies eq. (1) and the
desired offset (3) from the scenario, and averages the slot distance over the tail,
the way an outside checker would.
"""

from __future__ import annotations

import collections
import contextlib
import json
import os
import select
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from fleet import build, record, scenario
from fleet.model import relative_coordinates

REPO = Path(__file__).resolve().parent.parent
FLEET = [sys.executable, "-m", "fleet.cli"]


def spawn(args: list[str], log: Path | None = None, **kw) -> subprocess.Popen:
    out = open(log, "wb") if log is not None else subprocess.PIPE  # noqa: SIM115 - handed to the child
    return subprocess.Popen(
        [*FLEET, *args], cwd=REPO, stdout=out, stderr=subprocess.STDOUT, start_new_session=True, **kw
    )


def start_emulator(
    port: int, *flags: str, log: Path | None = None, env: dict[str, str] | None = None, expect: str = "listening"
) -> subprocess.Popen:
    """`fleet agent mavlink-rover-emulator --port PORT FLAGS...` as a process (its stderr to ``log``), returned
    once its first line (``listening ...``, which says its port and signing) holds ``expect``."""
    p = subprocess.Popen(
        [*FLEET, "agent", "mavlink-rover-emulator", "--port", str(port), *flags],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=open(log, "wb") if log is not None else subprocess.DEVNULL,  # noqa: SIM115 - handed to the child
        start_new_session=True,
    )
    ready, _, _ = select.select([p.stdout], [], [], 30.0)
    line = p.stdout.readline().decode() if ready else ""
    if expect not in line:
        p.kill()
        raise AssertionError(f"emulator on {port} did not start ({expect!r} not in its first line): {line!r}")
    return p


def kill_tree(p: subprocess.Popen, out: Path | None = None) -> None:
    """Kill a process group and, when ``out`` has an agents.json, every agent it lists."""
    pids = []
    if out is not None and (out / "agents.json").is_file():
        pids = [a["pid"] for a in json.loads((out / "agents.json").read_text())]
    for pid in [p.pid, *pids]:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(pid, signal.SIGKILL)
    with contextlib.suppress(subprocess.TimeoutExpired):
        p.wait(5)


def wait_file(path: Path, timeout: float, proc: subprocess.Popen | None = None) -> None:
    t_end = time.time() + timeout
    while not path.is_file():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"process ended ({proc.returncode}) before {path} appeared")
        if time.time() > t_end:
            raise AssertionError(f"{path} did not appear within {timeout} s")
        time.sleep(0.05)


def wait_recorded(
    path: Path, until: Callable[[record.Recording], bool], timeout: float, proc: subprocess.Popen | None = None
) -> record.Recording:
    """Read the recording ``fleet up`` is writing (as a file cut short) until ``until`` holds of it.

    For a test that acts on the run (kills an agent) once the run has reached a state, instead of
    after a fixed sleep that a busy machine outlasts."""
    t_end = time.time() + timeout
    while True:
        if path.is_file():
            rec = record.read(path)
            if until(rec):
                return rec
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"process ended ({proc.returncode}) before {path} held what the test waits for")
        if time.time() > t_end:
            raise AssertionError(f"{path} did not hold what the test waits for within {timeout} s")
        time.sleep(0.2)


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is dead for our purposes
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def _interp_pose(p: dict[str, np.ndarray], t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    th = np.unwrap(p["theta"])
    return np.interp(t, p["t"], p["x"]), np.interp(t, p["t"], p["y"]), np.interp(t, p["t"], th)


def dist_from_poses(rec: record.Recording, sc: scenario.Scenario, follower: str) -> tuple[np.ndarray, np.ndarray]:
    """(t, slot distance [m]) at the follower's pose instants inside the leader's recorded span."""
    r = sc.robot(follower)
    off = build.build_offset(r.offset)
    f, lp = rec.poses[follower], rec.poses[r.leader]
    t = f["t"]
    keep = (t >= lp["t"][0]) & (t <= lp["t"][-1])
    t = t[keep]
    xl, yl, thl = _interp_pose(lp, t)
    d = np.empty(t.size)
    for i in range(t.size):
        rel = relative_coordinates(xl[i], yl[i], thl[i], f["x"][keep][i], f["y"][keep][i], f["theta"][keep][i])
        o = off.at(float(t[i]))
        d[i] = np.hypot(o.lx_d - rel.lx, o.ly_d - rel.ly)
    return t, d


def tail_from_poses(
    rec: record.Recording, sc: scenario.Scenario, follower: str, t_end: float | None = None, frac: float = 0.2
) -> float:
    """Mean slot distance over the last ``frac`` of [first pose, ``t_end``] (default: the last pose).

    `fleet up` keeps recording ~0.3 s of robots at rest after the run's end; with a rotating
    phi^d those instants would count slots the robots were never asked to follow."""
    t, d = dist_from_poses(rec, sc, follower)
    if t_end is not None:
        keep = t <= t_end
        t, d = t[keep], d[keep]
    tail = t >= t[-1] - frac * (t[-1] - t[0])
    return float(d[tail].mean())


def pose_rate(rec: record.Recording, robot: str) -> float:
    t = rec.poses[robot]["t"]
    return (t.size - 1) / float(t[-1] - t[0])


# At most this share of a follower's records after the start-up transient may be a failsafe (a pose late on
# a busy machine: stale_pose); a fleet out of control fails far above it.
NOT_OK_MAX = 0.05


def assert_holds_like_sim(
    up: record.Recording, ref: record.Recording, sc: scenario.Scenario, follower: str, duration: float
) -> None:
    """``follower`` in the fleet's recording ``up`` holds formation as in `fleet sim`'s ``ref``: after the 1 s
    start-up transient at most NOT_OK_MAX of its records are a failsafe; its slot error (from the poses) is no
    more than fleet sim's worst + 0.1 m at the 95th percentile and + 0.3 m at worst (the moments a tolerated
    failsafe stop lets it fall behind); and the tail errors agree within 0.1 m."""
    f = up.formations[follower]
    running = (f["t"] > 1.0) & (f["t"] < duration)  # before the stop order
    states = np.asarray(f["state"])[running]
    assert states.size > 0 and np.mean(states != "ok") <= NOT_OK_MAX, (follower, collections.Counter(states))
    t, d = dist_from_poses(up, sc, follower)
    _t_ref, d_ref = dist_from_poses(ref, sc, follower)
    d_run = d[(t > 1.0) & (t <= duration)]
    assert np.quantile(d_run, 1.0 - NOT_OK_MAX) <= d_ref.max() + 0.1, follower
    assert d_run.max() <= d_ref.max() + 0.3, follower
    tail_up, tail_ref = tail_from_poses(up, sc, follower, duration), tail_from_poses(ref, sc, follower, duration)
    assert abs(tail_up - tail_ref) <= 0.1, (follower, tail_up, tail_ref)
