"""Leader pose -> the follower's cmd_vel at its robot, on loopback: plain, client mode, and --secure, in one run.

Three ways to run chain5 under `fleet up` (control at 50 Hz), alternated round by round so a change in the
machine's load falls on all three alike:

- ``plain``: today's default, every agent a peer: after connecting to `fleet up`'s router, agents talk to
  each other directly (Zenoh gossip);
- ``client``: every agent a client of `fleet up`'s router over plain TCP (``--agent-zenoh-config`` with
  ``mode: "client"``): every message takes two hops, through the router;
- ``secure``: ``--secure`` (`fleet keys init`): clients over mutual TLS, the router checking every message
  against the access policy.

So ``client`` - ``plain`` is what routing through the router costs, ``secure`` - ``client`` what TLS and
access control add.  A sample is the time from the leader pose's stamp to the arrival, at the follower's
sim_robot, of the first cmd_vel answering it (as bench/latency.py; the first second of each run dropped).
Prints per round and the medians over rounds of each mode's p50 and p99, then one JSON line.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from _common import REPO, machine, pct

MODES = ("plain", "client", "secure")


def run(mode: str, scenario: Path, duration: float, work: Path, keystore: Path) -> tuple[int, list[float]]:
    out, stats = work / "up", work / "stats"
    work.mkdir(parents=True, exist_ok=True)
    extra: list[str] = []
    if mode == "client":
        conf = work / "client.json5"
        conf.write_text('{mode: "client"}\n')
        extra = ["--agent-zenoh-config", str(conf)]
    elif mode == "secure":
        extra = ["--secure", str(keystore)]
    p = subprocess.run(
        [sys.executable, "-m", "fleet.cli", "up", str(scenario), "--duration", str(duration), "--out", str(out),
         "--stats", str(stats), "--plain", *extra],
        cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, timeout=duration + 120,
    )  # fmt: skip
    lat: list[float] = []
    for f in sorted(stats.glob("*.json")):
        s = json.loads(f.read_text())
        if s["kind"] == "sim_robot" and s.get("latency_ms"):
            lat += s["latency_ms"][50:]  # ~1 s at 50 Hz
    return p.returncode, lat


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=20.0, help="each run [s]")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of plain, client, secure")
    ap.add_argument("--scenario", default=str(REPO / "configs" / "chain5.yaml"))
    a = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="fleet-bench-secure-"))
    keystore = work / "keys"
    subprocess.run([sys.executable, "-m", "fleet.cli", "keys", "init", a.scenario, "--out", str(keystore)], check=True,
                   cwd=REPO, stdout=subprocess.DEVNULL)  # fmt: skip
    per: dict[str, list[dict[str, float]]] = {m: [] for m in MODES}
    for i in range(a.rounds):
        # Rotate the order each round: no mode always runs first (after a quiet pause) or last.
        order = MODES[i % 3 :] + MODES[: i % 3]
        for mode in order:
            rc, lat = run(mode, Path(a.scenario), a.duration, work / f"r{i}-{mode}", keystore)
            d = {"p50_ms": pct(lat, 50), "p99_ms": pct(lat, 99), "samples": len(lat), "exit": rc}
            per[mode].append(d)
            print(f"round {i + 1} {mode:>6}: p50 {d['p50_ms']:.3f} ms, p99 {d['p99_ms']:.3f} ms, {len(lat)} samples, "
                  f"fleet up exit {rc}", flush=True)  # fmt: skip
    m = machine()
    try:
        nproc = subprocess.run(["nproc"], capture_output=True, text=True).stdout.strip()
    except OSError:
        nproc = str(m["cpus"])
    print(f"machine: nproc {nproc}, {m['cpu']}, Python {m['python']}")
    med = {
        mode: {
            "p50_ms": round(statistics.median(r["p50_ms"] for r in rs), 3),
            "p99_ms": round(statistics.median(r["p99_ms"] for r in rs), 3),
        }
        for mode, rs in per.items()
    }
    print(f"{'':>8} {'p50 [ms]':>9} {'p99 [ms]':>9}   (median over {a.rounds} rounds)")
    for mode in MODES:
        print(f"{mode:>8} {med[mode]['p50_ms']:>9.3f} {med[mode]['p99_ms']:>9.3f}")
    print(json.dumps({"median": med, "rounds": per, "duration_s": a.duration, "nproc": nproc, "machine": m,
                      "scenario": Path(a.scenario).name}))  # fmt: skip


if __name__ == "__main__":
    main()
