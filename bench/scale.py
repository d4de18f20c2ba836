"""Scale: the largest chain and the largest wedge that hold 50 Hz with under 1 % missed deadlines, recording on and off.

For each shape (``--shapes``: ``chain``, chain5's law with N followers in an echelon; ``wedge``, two
echelons behind the leader, a tree) and each N of ``--sizes`` (followers), runs `fleet up` for
``--duration`` seconds, with the recorder (``rec``) and, with ``--recorder both``, without it
(``norec``: `fleet up --no-recorder`), and reads:

- every follower's stats: a follower missed a deadline when it ran a tick more than half a period
  after its trigger (the new leader pose, or its timer); ``missed_frac`` = missed / ticks over all
  followers; ``min_rate_hz``, the slowest follower's rate while ``ok``;
- with the recorder, the recording: ``rec_late_frac``, the fraction of each follower's recorded
  formation records (one a tick) more than 1.5 periods after the one before, by their ``t`` (the
  tick's instant), over the run's middle (the first and last 2 s dropped): the gaps, as recorded;
  and ``rec_lost_frac``, what the recorder counted lost (seq gaps) over what it wrote and lost;
- CPU (CPU time over the agent's lifetime, start-up included, / wall time) [% of a core] and max
  RSS [MB] of each agent kind, the mean CPU and the largest RSS over the agents of that kind.

A size holds when `fleet up` exits 0, every agent reports, missed_frac < 1 %, every follower
ticks at 98 % of the rate or more and, recording on, the recorder lost under 1 %.  ``holds_without_gaps``
is the stricter reading of a deadline read off the recording alone: it also wants under 1 % of the intervals
between ticks over 1.5 periods (``rec_late_frac``, or ``gap_frac`` with the recorder off), where a late
upstream robot counts at every follower below it.  Each (shape,
recorder) goes up the sizes until the first that fails.  With ``--before DIR`` (an older build's tree) each size also runs on that build, alternating
which goes first, until both builds have failed.  ``--agent-modes`` (``auto``, ``peer``, ``client``) runs each
size with the agents' Zenoh mode forced (``auto``: fleet up's choice, peers up to ``fleet.up.MESH_MAX_AGENTS``
agents, clients of its router beyond).  Prints each run with the load average before it, then one JSON line last.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
import tempfile
from pathlib import Path

from _common import REPO, chain_yaml, machine, run_up, wedge_yaml


def rec_late(out: Path, rate: float) -> float | None:
    """From the recording: the fraction of formation-record intervals over 1.5 periods (the run's middle)."""
    sys.path.insert(0, str(REPO))
    from fleet import record

    mcap = out / "run.mcap"
    if not mcap.exists():
        return None
    rec = record.read(mcap)
    late = total = 0
    for f in rec.formations.values():
        xs = [float(x) for x in f["t"]]
        if not xs:
            continue
        xs = [x for x in xs if xs[0] + 2.0 <= x <= xs[-1] - 2.0]
        for a, b in itertools.pairwise(xs):
            total += 1
            late += b - a > 1.5 / rate
    return round(late / total, 5) if total else None


def rec_lost(stats: list[dict]) -> float | None:
    """The recorder's own count: messages lost (seq gaps) / (written + lost), from its stats."""
    for s in stats:
        if s["kind"] == "recorder" and "written" in s:
            lost = s.get("lost_total", 0)
            return round(lost / max(s["written"] + lost, 1), 5)
    return None


def one(
    shape: str, n: int, duration: float, rate: float, recorder: bool, tree: Path = REPO, mode: str = "auto"
) -> dict:
    work = Path(tempfile.mkdtemp(prefix=f"fleet-scale-{shape}{n}-"))
    scn = work / f"{shape}{n + 1}.yaml"
    scn.write_text((chain_yaml if shape == "chain" else wedge_yaml)(n, rate, duration))
    extra = [] if recorder else ["--no-recorder"]
    if mode != "auto":  # the agents' Zenoh mode forced (auto: fleet up's choice, up.MESH_MAX_AGENTS)
        (work / "agents.json5").write_text(f'{{ mode: "{mode}" }}')
        extra += ["--agent-zenoh-config", str(work / "agents.json5")]
    load = os.getloadavg()[0]
    rc, out, stats = run_up(scn, duration, work, extra, tree)
    fol = [s for s in stats if s["kind"] == "follower"]
    ticks = sum(s["ticks"] for s in fol)
    missed = sum(s["missed"] for s in fol)
    gaps = sum(s.get("gaps", 0) for s in fol)
    per_kind: dict[str, dict[str, float]] = {}
    for kind in ("follower", "sim_robot", "leader", "recorder"):
        ss = [s for s in stats if s["kind"] == kind]
        if ss:
            per_kind[kind] = {
                "cpu_pct": round(100 * sum(s["cpu_frac"] for s in ss) / len(ss), 2),
                "maxrss_mb": round(max(s["maxrss_mb"] for s in ss), 1),
            }
    expected = 2 * n + 2 + (1 if recorder else 0)  # n + 1 robots, their n + 1 controllers, the recorder
    r = {
        "build": "this" if tree == REPO else str(tree),
        "shape": shape,
        "recorder": recorder,
        "agent_mode": mode,
        "followers": n,
        "processes": expected,  # the agents (fleet up itself is one more)
        "load1_before": round(load, 2),
        "fleet_up_exit": rc,
        "missed_frac": round(missed / max(ticks, 1), 5),
        "gap_frac": round(gaps / max(ticks, 1), 5),
        "rec_late_frac": rec_late(out, rate) if recorder else None,
        "rec_lost_frac": rec_lost(stats) if recorder else None,
        "rate_hz": round(sum(s["ok_rate_hz"] for s in fol) / len(fol), 2) if fol else 0.0,  # mean over followers
        "min_rate_hz": round(min(s["ok_rate_hz"] for s in fol), 2) if fol else 0.0,
        "agents_reporting": len(stats),
        "per_kind": per_kind,
    }
    r["holds"] = (
        rc == 0
        and r["missed_frac"] < 0.01
        and r["min_rate_hz"] >= 0.98 * rate  # every follower keeps (at least) the rate
        and len(stats) == expected
        and (not recorder or (r["rec_lost_frac"] is not None and r["rec_lost_frac"] < 0.01))
    )
    # The stricter reading: a deadline read off the recording alone (no trigger there) is a record more than 1.5
    # periods after the one before, so a late upstream robot counts at every follower below it.
    late = r["rec_late_frac"] if recorder else r["gap_frac"]
    r["holds_without_gaps"] = r["holds"] and late is not None and late < 0.01
    return r


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sizes", default="10,13,16,20")
    ap.add_argument("--shapes", default="chain,wedge")
    ap.add_argument("--recorder", choices=("on", "off", "both"), default="both")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=50.0)
    ap.add_argument("--before", default=None, help="an older build's tree: each size runs on both, alternating")
    ap.add_argument(
        "--agent-modes",
        default="auto",
        help="the agents' Zenoh mode, each in turn: auto (fleet up's choice), peer (the mesh), client (via the router)",
    )
    a = ap.parse_args()
    trees = [REPO] + ([Path(a.before).resolve()] if a.before else [])
    recs = {"on": [True], "off": [False], "both": [True, False]}[a.recorder]
    sizes = [int(x) for x in a.sizes.split(",")]
    best: dict[str, object] = {}
    runs = 0
    for shape, mode in itertools.product(a.shapes.split(","), a.agent_modes.split(",")):
        for recorder in recs:
            live = list(trees)  # the builds still holding
            for i, n in enumerate(sizes):
                if not live:
                    break
                for tree in live[i % len(live) :] + live[: i % len(live)]:  # alternating which goes first
                    key = f"{shape}_{'rec' if recorder else 'norec'}" + ("" if mode == "auto" else f"_{mode}")
                    key += "" if tree == REPO else "_before"
                    best.setdefault(key, None)
                    r = one(shape, n, a.duration, a.rate, recorder, tree, mode)
                    runs += 1
                    print(json.dumps(r), flush=True)
                    if not r["holds"]:
                        live.remove(tree)
                        continue
                    best[key] = {
                        k: r[k] for k in ("followers", "processes", "missed_frac", "rec_late_frac", "per_kind")
                    }
    print(json.dumps({"largest_holding": best, "sizes": sizes, "rate_hz": a.rate, "duration_s": a.duration,
                      "runs": runs, "load1_end": round(os.getloadavg()[0], 2), "machine": machine()}))  # fmt: skip


if __name__ == "__main__":
    main()
