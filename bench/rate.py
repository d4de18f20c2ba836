"""Rate: the highest follower control rate that one follower process sustains.

Runs `fleet up` on a leader and one follower (paper case 1's law and start) with
``fleet.control_rate_hz`` = ``fleet.robot_rate_hz`` = R for each R in ``--rates``,
and reads the follower's stats: sustained means under 1 % missed deadlines (ticks
run more than half a period after their trigger: the new leader pose, or the timer)
and an achieved rate within 1 % of R.  The leader and both robots run at R too, so
this is the whole pair's pipeline at R on this machine.
Prints one JSON line last.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from _common import REPO, machine, run_up

PAIR = """name: pair-{rate}
step: 0.001
duration: {duration}
control:
  beta: {{kind: constant, value: 0.15}}
  limits: {{v_max: 1.2, w_max: 5.0}}
fleet: {{control_rate_hz: {rate}, robot_rate_hz: {rate}}}
robots:
  - name: leader
    motion: {{kind: constant, v: 0.15, w: 0}}
  - name: follower
    leader: leader
    offset: {{l: 2.0, phi: 7*pi/4}}
    initial_relative: {{lx: -0.5, ly: 1.0, e_theta: pi/3}}
"""


def one(rate: float, duration: float, tree: Path = REPO) -> dict:
    work = Path(tempfile.mkdtemp(prefix=f"fleet-rate{int(rate)}-"))
    scn = work / "pair.yaml"
    scn.write_text(PAIR.format(rate=rate, duration=duration))
    rc, _out, stats = run_up(scn, duration, work, tree=tree)
    f = next((s for s in stats if s["kind"] == "follower"), None)
    if f is None:
        return {"rate_hz": rate, "sustained": False, "fleet_up_exit": rc, "build": _build(tree)}
    missed = f["missed"] / max(f["ticks"], 1)
    achieved = f["ok_rate_hz"]  # over the follower's ``ok`` ticks: not its start-up, not the stop
    return {
        "build": _build(tree),
        "rate_hz": rate,
        "achieved_hz": round(achieved, 1),
        "missed_frac": round(missed, 5),
        "follower_cpu_pct": round(100 * f["cpu_frac"], 1),
        "fleet_up_exit": rc,
        "sustained": rc == 0 and missed < 0.01 and achieved >= 0.99 * rate,
    }


def _build(tree: Path) -> str:
    return "this" if tree == REPO else str(tree)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--rates", default="50,100,200,400,600,800,1200")
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--before", default=None, help="an older build's tree: each rate runs on both, alternating")
    a = ap.parse_args()
    trees = [REPO] + ([Path(a.before).resolve()] if a.before else [])
    best: dict[str, dict | None] = {_build(t): None for t in trees}
    failing: dict[str, dict | None] = {_build(t): None for t in trees}
    live = list(trees)
    for i, r in enumerate(float(x) for x in a.rates.split(",")):
        for tree in live[i % len(live) :] + live[: i % len(live)] if live else []:  # alternating which goes first
            res = one(r, a.duration, tree)
            print(json.dumps(res), flush=True)
            if res["sustained"]:
                best[_build(tree)] = res
            else:
                failing[_build(tree)] = res
                live.remove(tree)
    out = {}
    for b, top in best.items():
        out[b] = {"max_sustained_rate_hz": top["rate_hz"] if top else 0, "at_max": top, "first_failing": failing[b]}
    print(json.dumps({"builds": out, "machine": machine()}))


if __name__ == "__main__":
    main()
