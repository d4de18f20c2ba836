"""Per-process cost: CPU and memory (RSS, PSS) of each agent kind at rest and at 50 Hz, two builds side by side.

- ``rest``: one agent of each kind (chain5's ``leader`` sim_robot and leader, ``f1`` follower, the
  recorder) started by hand against a bare Zenoh router with ``--start-at`` far ahead: imported,
  session open, subscribed, waiting; measured over ``--window`` seconds after ``--settle``.
- ``50 Hz``: `fleet up configs/chain5.yaml` (control and robots at 50 Hz, 4 followers, recording
  on); every agent measured over ``--window`` seconds from 4 s after the run's start.

CPU = (utime + stime) over the window / the window [% of one core], from /proc/PID/stat; RSS and
PSS (the process's share of the pages it shares with others, /proc/PID/smaps_rollup) at the end of
the window [MB].  With ``--before DIR`` (an older build's tree, e.g. ``git archive COMMIT | tar -x -C
DIR``) both builds run, alternating which goes first, so the machine's load falls on both; each run
prints its load average.  Medians per kind over the agents of a kind and the rounds.  One JSON line last.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import REPO, machine

TCK = os.sysconf("SC_CLK_TCK")
KINDS = ("sim_robot", "leader", "follower", "recorder")


def _cpu_ticks(pid: int) -> int:
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return int(f[11]) + int(f[12])


def _mem_mb(pid: int) -> tuple[float, float]:
    rss = pss = 0.0
    for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
        if line.startswith("Rss:"):
            rss = int(line.split()[1]) / 1024
        elif line.startswith("Pss:"):
            pss = int(line.split()[1]) / 1024
    return rss, pss


def _kind(pid: int) -> str | None:
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return None
    if b"agent" in argv:
        i = argv.index(b"agent")
        return argv[i + 1].decode() if i + 1 < len(argv) else None
    return None


def _children(ppid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == ppid:
                    out.append(int(d.name))
            except (OSError, IndexError, ValueError):
                pass
    return out


def measure(pids: list[int], window: float) -> dict[str, list[dict[str, float]]]:
    t0 = {p: _cpu_ticks(p) for p in pids}
    w0 = time.monotonic()
    time.sleep(window)
    dt = time.monotonic() - w0
    got: dict[str, list[dict[str, float]]] = {}
    for p in pids:
        k = _kind(p)
        try:
            cpu = (_cpu_ticks(p) - t0[p]) / TCK / dt
            rss, pss = _mem_mb(p)
        except OSError:
            continue
        if k is not None:
            got.setdefault(k, []).append({"cpu_pct": 100 * cpu, "rss_mb": rss, "pss_mb": pss})
    return got


def _env(tree: Path) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(tree)}


def rest(tree: Path, settle: float, window: float) -> dict[str, list[dict[str, float]]]:
    from fleet.transport import free_port

    ep = f"tcp/127.0.0.1:{free_port()}"
    scn = str(tree / "configs" / "chain5.yaml")
    lat = str(REPO / "bench" / "latency.py")
    router = subprocess.Popen([sys.executable, lat, "--role", "router", "--endpoint", ep, "--duration", "600"])
    time.sleep(0.5)
    out = Path(tempfile.mkdtemp(prefix="fleet-cost-"))
    at = str(time.time() + 3600)
    base = [sys.executable, "-m", "fleet.cli", "agent"]
    tail = ["--scenario", scn, "--start-at", at, "--connect", ep]
    cmds = [
        [*base, "sim_robot", "--name", "leader", *tail],
        [*base, "leader", "--name", "leader", *tail],
        [*base, "follower", "--name", "f1", *tail],
        [*base, "recorder", "--out", str(out), *tail],
    ]
    procs = [
        subprocess.Popen(c, cwd=tree, env=_env(tree), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        for c in cmds
    ]
    try:
        time.sleep(settle)
        return measure([p.pid for p in procs], window)
    finally:
        for p in [*procs, router]:
            p.send_signal(signal.SIGTERM)
        for p in [*procs, router]:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()


def busy(tree: Path, window: float) -> dict[str, list[dict[str, float]]]:
    work = Path(tempfile.mkdtemp(prefix="fleet-cost-up-"))
    dur = window + 8
    up = subprocess.Popen(
        [sys.executable, "-m", "fleet.cli", "up", str(tree / "configs" / "chain5.yaml"), "--duration", str(dur),
         "--out", str(work / "up"), "--plain"],
        cwd=tree, env=_env(tree), stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )  # fmt: skip
    assert up.stdout is not None
    for line in up.stdout:  # "fleet up: N agents up ...; start at ..." comes once every agent is ready
        if "agents up" in line:
            break
    time.sleep(4.0)  # start (fleet up starts the run a moment after the line) and settle
    got = measure(_children(up.pid), window)
    up.stdout.read()
    up.wait(timeout=120)
    return got


def _med(rows: list[dict[str, float]], key: str) -> float | None:
    return round(statistics.median(r[key] for r in rows), 2) if rows else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--before", default=None, help="an older build's tree, run alternately with this one")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--settle", type=float, default=4.0, help="rest: seconds after the agents start")
    ap.add_argument("--window", type=float, default=6.0, help="seconds each measurement spans")
    a = ap.parse_args()
    builds = {"after": REPO} | ({"before": Path(a.before).resolve()} if a.before else {})
    acc: dict[str, dict[str, dict[str, list[dict[str, float]]]]] = {b: {"rest": {}, "50hz": {}} for b in builds}
    for i in range(a.rounds):
        order = list(builds) if i % 2 == 0 else list(builds)[::-1]
        for b in order:
            for what in ("rest", "50hz"):
                load = os.getloadavg()[0]
                got = rest(builds[b], a.settle, a.window) if what == "rest" else busy(builds[b], a.window)
                for k, rows in got.items():
                    acc[b][what].setdefault(k, []).extend(rows)
                summ = {k: {m: _med(v, m) for m in ("cpu_pct", "pss_mb")} for k, v in sorted(got.items())}
                print(json.dumps({"round": i, "build": b, "at": what, "load1": round(load, 2), **summ}), flush=True)
    table: dict[str, object] = {}
    print(
        f"{'kind':<10} {'at':<5} "
        + " ".join(f"{b + ' ' + m:>18}" for b in builds for m in ("cpu%", "rss MB", "pss MB"))
    )
    for what in ("rest", "50hz"):
        for k in KINDS:
            row = {b: {m: _med(acc[b][what].get(k, []), m) for m in ("cpu_pct", "rss_mb", "pss_mb")} for b in builds}
            table[f"{k}@{what}"] = row
            cells = " ".join(f"{row[b][m]!s:>18}" for b in builds for m in ("cpu_pct", "rss_mb", "pss_mb"))
            print(f"{k:<10} {what:<5} {cells}")
    print(json.dumps({"medians": table, "rounds": a.rounds, "window_s": a.window, "load1_end": round(os.getloadavg()[0], 2),
                      "machine": machine()}))  # fmt: skip


if __name__ == "__main__":
    main()
