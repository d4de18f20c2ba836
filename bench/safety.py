"""What the safety filter keeps and what it costs, printed (not a timed test).

1. Closest approach over every pair of robots, from the recorded poses of `fleet sim`, for
   every scenario in configs/ (each law for configs/safety/), with the filter on (its
   scenario's setting, min_distance 0.5 m) and off: the pair, when, and whether any pair that
   started at least min_distance apart came closer than min_distance - 0.05 m (or a pair that
   started closer came closer than it started).
2. What safety costs: tail and RMS slot error [m] per follower (mean and max over the
   followers) with and without the filter.
3. The filter's cost per follower step [us] with 1, 5 and 20 neighbours (all within reach),
   and `fleet sweep` robot-steps/s with the filter on and off, side by side in one run.

    python bench/safety.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import REPO, machine

from fleet import batch, report, safety, scenario, sim
from fleet.ops import ScalarOps
from fleet.record_memory import MemorySink

TOL = 0.05


def run(sc: scenario.Scenario) -> tuple[report.Approach | None, list[report.Metrics], int]:
    mem = MemorySink()
    sim.Simulator(sc).run(sink=mem)
    rec = mem.recording()
    return report.closest_approach(rec), report.metrics(rec), len(sc.robots)


def off(sc: scenario.Scenario) -> scenario.Scenario:
    robots = [r.model_copy(update={"safety": None}) for r in sc.robots]
    return sc.model_copy(update={"safety": sc.safety.model_copy(update={"enabled": False}), "robots": robots})


def on(sc: scenario.Scenario) -> scenario.Scenario:
    return sc.model_copy(update={"safety": sc.safety.model_copy(update={"enabled": True})})


def row(name: str, law: str, filt: str, sc: scenario.Scenario) -> dict[str, object]:
    t0 = time.perf_counter()
    ap, ms, n = run(sc)
    d = sc.safety.min_distance
    bad = report.too_close(ap, d, TOL)
    tails = [m.tail_err for m in ms]
    rms = [m.rms_err for m in ms]
    return {
        "scenario": name,
        "law": law,
        "filter": filt,
        "robots": n,
        "closest_m": None if ap is None else round(ap.d, 4),
        "pair": None if ap is None else f"{ap.a}-{ap.b}",
        "at_s": None if ap is None else round(ap.t, 2),
        "unsafe_pairs": len(bad),
        "tail_mean_m": round(statistics.fmean(tails), 4),
        "tail_max_m": round(max(tails), 4),
        "rms_mean_m": round(statistics.fmean(rms), 4),
        "blocked_records": sum(m.blocked for m in ms),
        "unreachable_records": sum(m.unreachable for m in ms),
        "wall_s": round(time.perf_counter() - t0, 2),
    }


def filter_cost(reps: int = 20000) -> dict[str, float]:
    """us per safety.apply call with k neighbours, every one within reach (the worst case)."""
    p = safety.SafetyParams(min_distance=0.5, a_brake=2.0, w_max=5.0, v_cap=1.2)
    out = {}
    for k in (1, 5, 20):
        nbs = [
            safety.Neighbour(
                0.8 * math.cos(2 * math.pi * i / k), 0.8 * math.sin(2 * math.pi * i / k), 0.1, 0.0, 0.0, False
            )
            for i in range(k)
        ]
        t0 = time.perf_counter()
        for _ in range(reps):
            safety.apply(ScalarOps, p, 0.0, 0.0, 0.3, 0.5, 0.8, 0.2, 0.02, nbs)
        out[f"{k}_neighbours_us"] = round((time.perf_counter() - t0) / reps * 1e6, 2)
    return out


def sweep_rate(samples: int, reps: int) -> dict[str, object]:
    sc = scenario.load(REPO / "configs/compare/behind_circle.yaml").model_copy(update={"step": 0.01, "duration": 30.0})
    ic = batch.sample_initial(sc, samples)
    res: dict[str, list[float]] = {"on": [], "off": []}
    for _ in range(reps):  # interleaved: on, off, on, off (a shared machine's load hits both alike)
        for key, s in (("on", on(sc)), ("off", off(sc))):
            t0 = time.perf_counter()
            batch.run(s, ic)
            res[key].append(time.perf_counter() - t0)
    steps = round(sc.duration / sc.step) + 1
    robot_steps = samples * len(sc.robots) * steps
    return {
        "scenario": sc.name,
        "samples": samples,
        "robot_steps_per_s_on": round(robot_steps / statistics.median(res["on"])),
        "robot_steps_per_s_off": round(robot_steps / statistics.median(res["off"])),
        "ratio_on_off": round(statistics.median(res["off"]) / statistics.median(res["on"]), 3),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="shorter runs (30 s) and a smaller sweep")
    args = ap.parse_args()
    rows = []
    files = sorted((REPO / "configs").glob("*.yaml")) + sorted((REPO / "configs/compare").glob("*.yaml"))
    files += sorted((REPO / "configs/safety").glob("*.yaml")) + sorted((REPO / "configs/paper").glob("*.yaml"))
    for f in files:
        sc = scenario.load(f)
        if args.quick:
            sc = sc.model_copy(update={"duration": min(sc.duration, 30.0)})
        if sc.step < 0.005:  # the paper's 1 ms: 5 ms keeps the table quick and changes no closest approach here
            sc = sc.model_copy(update={"step": 0.005})
        name = str(f.relative_to(REPO / "configs"))
        laws = scenario.LAW_NAMES if f.parent.name == "safety" else (sc.control.law,)
        for law in laws:
            s = scenario.with_law(sc, law)
            for filt, variant in (("on", on(s)), ("off", off(s))):
                r = row(name, law, filt, variant)
                rows.append(r)
                print(json.dumps(r), flush=True)
    print(json.dumps({"filter_cost": filter_cost()}), flush=True)
    print(json.dumps({"sweep": sweep_rate(1000 if args.quick else 4000, 3)}), flush=True)
    print(
        "\n| scenario | law | filter | closest [m] (pair, t) | unsafe pairs | tail mean / max [m] | RMS mean [m] | blocked | unreachable |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['scenario']} | {r['law']} | {r['filter']} | {r['closest_m']} ({r['pair']}, {r['at_s']} s) | "
            f"{r['unsafe_pairs']} | {r['tail_mean_m']} / {r['tail_max_m']} | {r['rms_mean_m']} | "
            f"{r['blocked_records']} | {r['unreachable_records']} |"
        )
    print(json.dumps({"machine": machine()}))
    worst = min(
        (r for r in rows if r["filter"] == "on"),
        key=lambda r: c if isinstance(c := r["closest_m"], float) else math.inf,
    )
    print(f"closest approach with the filter on, over every scenario: {worst['closest_m']} m ({worst['scenario']})")
    unsafe = [r for r in rows if r["filter"] == "on" and r["unsafe_pairs"]]
    print(f"runs with the filter on that broke the rule: {len(unsafe)}" + "".join(f"\n  {u}" for u in unsafe))


if __name__ == "__main__":
    main()
