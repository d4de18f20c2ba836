"""The neighbours' beacons against full-rate neighbour poses, under `fleet up`, side by side (not a timed test).

For each scenario (configs/safety/ but the 21-robot chain, which this 2-core machine does not run at 50 Hz),
alternating in each round: the scenario as it is (``fleet.neighbour_rate_hz`` 10 Hz: the safety filters read
each robot's beacon) and the same with ``fleet.neighbour_rate_hz`` = ``fleet.robot_rate_hz`` (they read every
full-rate pose, the build before the beacons).  From each recording: the closest approach over every pair of
robots and the pairs that started at least ``min_distance`` apart and came closer than ``min_distance - 0.05``
(``report.too_close``); from the agents' stats: the followers' missed deadlines and the fleet's CPU [% of one
core, summed over the agents].  Prints a row per run, then the medians per scenario and variant; JSON last.

    python bench/beacons.py [--duration 20] [--rounds 2] [--scenarios crossing,sudden_stop]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
from pathlib import Path

import yaml
from _common import REPO, machine, run_up

sys.path.insert(0, str(REPO))
from fleet import record, report, scenario

TOL = 0.05
SCENARIOS = ("crossing", "fast_circle", "sudden_stop", "wedge7_overlap")


def variant(src: Path, full_rate: bool, duration: float, work: Path) -> Path:
    d = yaml.safe_load(src.read_text())
    d["duration"] = min(float(d.get("duration", duration)), duration)
    fleet = d.setdefault("fleet", {})
    if full_rate:
        fleet["neighbour_rate_hz"] = float(fleet.get("robot_rate_hz", 50.0))
    out = work / f"{src.stem}_{'full' if full_rate else 'beacon'}.yaml"
    out.write_text(yaml.safe_dump(d, sort_keys=False))
    return out


def one(src: Path, full_rate: bool, duration: float) -> dict:
    work = Path(tempfile.mkdtemp(prefix=f"fleet-beacons-{src.stem}-"))
    scn = variant(src, full_rate, duration, work)
    dur = float(yaml.safe_load(scn.read_text())["duration"])
    load = os.getloadavg()[0]
    rc, out, stats = run_up(scn, dur, work)
    rec = record.read(out / "run.mcap")
    ap = report.closest_approach(rec)
    d_min = scenario.load(scn).safety.min_distance
    bad = report.too_close(ap, d_min, TOL) if ap is not None else []
    fol = [s for s in stats if s["kind"] == "follower"]
    ticks, missed = sum(s["ticks"] for s in fol), sum(s["missed"] for s in fol)
    return {
        "scenario": src.stem,
        "neighbours": "full-rate poses" if full_rate else "beacons",
        "exit": rc,
        "closest_m": None if ap is None else round(ap.d, 3),
        "pair": None if ap is None else f"{ap.a}-{ap.b}",
        "min_distance": d_min,
        "unsafe_pairs": len(bad),
        "missed_frac": round(missed / max(ticks, 1), 4),
        "cpu_pct": round(100 * sum(s["cpu_frac"] for s in stats), 1),
        "load1_before": round(load, 2),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--duration", type=float, default=20.0, help="each run's length at most [s]")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--scenarios", default=",".join(SCENARIOS))
    a = ap.parse_args()
    rows = []
    for i in range(a.rounds):
        for name in a.scenarios.split(","):
            src = REPO / "configs" / "safety" / f"{name}.yaml"
            for full in (i % 2 == 1, i % 2 == 0):  # the order alternates round by round
                r = one(src, full, a.duration)
                rows.append(r)
                print(json.dumps(r), flush=True)
    print(f"\n{'scenario':16s} {'neighbours':16s} {'closest [m]':>11s} {'unsafe':>6s} {'missed':>7s} {'cpu %':>6s}")
    summary = []
    for name in a.scenarios.split(","):
        for nb in ("beacons", "full-rate poses"):
            rs = [r for r in rows if r["scenario"] == name and r["neighbours"] == nb]
            cl = [r["closest_m"] for r in rs if r["closest_m"] is not None]
            s = {
                "scenario": name,
                "neighbours": nb,
                "closest_m": round(min(cl), 3) if cl else None,
                "unsafe_pairs": max(r["unsafe_pairs"] for r in rs),
                "missed_frac": statistics.median(r["missed_frac"] for r in rs),
                "cpu_pct": statistics.median(r["cpu_pct"] for r in rs),
            }
            summary.append(s)
            print(
                f"{name:16s} {nb:16s} {s['closest_m']!s:>11s} {s['unsafe_pairs']:6d} "
                f"{s['missed_frac']:7.4f} {s['cpu_pct']:6.1f}"
            )
    print(json.dumps({"summary": summary, "rounds": a.rounds, "duration_s": a.duration, "machine": machine()}))


if __name__ == "__main__":
    main()
