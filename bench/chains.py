"""Slot error down a chain, per position, for each reference mode and law (printed; not a timed test).

The chain is configs/chain20.yaml's (an S-curve leader, each follower 1.5 m behind its predecessor)
cut or grown to N followers.  For each N, mode (``formation.reference``) and law, one `fleet sim`
run; per follower position k it prints

- ``peak``: the largest slot error over the run [m], and ``tail``: the mean over the last 20 %
  (``metric_defs.TAIL_FRAC``), both against the slot the follower steers to (its source: the
  leader's pose, its reference, the root);
- ``coh``: the cohesion error, the same two figures against the slot on the predecessor's
  *actual* pose (what the formation looks like; equal to the first in pose mode);

and the goal of the issue: the last follower's peak within 2x the first's, tail < 0.05 m for all.

    python bench/chains.py [--n 5,10,20,40] [--modes pose,reference,root,blend] [--laws ...] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import REPO, machine

from fleet import chain, scenario, sim
from fleet.messages import FormationRecord
from fleet.metric_defs import TAIL_FRAC
from fleet.model import relative_coordinates
from fleet.offset import desired
from fleet.scenario import Scenario


def chain_of(base: Scenario, n: int) -> Scenario:
    """``base``'s leader and first follower's settings, with ``n`` followers in a line behind it."""
    lead = base.robots[0]
    proto = base.robots[1]
    assert proto.offset is not None
    sp = proto.offset.l
    robots = [lead]
    prev = lead.name
    for i in range(1, n + 1):
        robots.append(
            proto.model_copy(
                update={"name": f"f{i}", "leader": prev, "initial": scenario.PoseCfg(x=-sp * i, y=0.0, theta=0.0)}
            )
        )
        prev = f"f{i}"
    return base.model_copy(update={"robots": robots, "name": f"chain{n}"})


class ErrSink:
    """Per follower: peak and tail slot error against its source (the record) and against the slot on its
    predecessor's actual pose (from the poses)."""

    def __init__(self, sc: Scenario, t_tail: float) -> None:
        self.t_tail = t_tail
        self.lead = {r.name: r.leader for r in sc.robots}
        self.off = {r.name: r.offset for r in sc.robots if r.offset is not None}
        # path frame: the slot on the trail the predecessor really drove (its recorded poses), as the follower reads it
        self.trails = {
            r.name: chain.Trail(3.0 * r.offset.l + 1.0)
            for r in sc.robots
            if r.offset is not None and sc.formation_of(r.name).frame == "path"
        }
        self.poses: dict[str, tuple[float, float, float]] = {}
        self.stats: dict[str, list[float]] = {}  # peak, tail sum, tail n, coh peak, coh tail sum
        self._pending: list[tuple[str, float, float]] = []
        self.vw: dict[str, tuple[float, float]] = {}  # this instant's records, scored once its poses are in

    def pose(self, robot: str, t: float, x: float, y: float, theta: float, v: float, w: float) -> None:
        self.poses[robot] = (x, y, theta)
        self.vw[robot] = (v, w)

    def formation(self, robot: str, rec: FormationRecord) -> None:
        self.stats.setdefault(robot, [0.0, 0.0, 0.0, 0.0, 0.0])
        self._pending.append((robot, rec.t, rec.dist))

    def end_step(self, t: float) -> None:
        for robot, t_rec, dist in self._pending:
            s = self.stats[robot]
            lead = self.lead[robot]
            o = self.off[robot]
            assert lead is not None and o is not None
            xl, yl, thl = self.poses[lead]
            lx_d, ly_d = o.l * math.cos(o.phi), o.l * math.sin(o.phi)
            trail = self.trails.get(robot)
            if trail is not None:  # on the predecessor's trail: the part behind is travel along it
                trail.add(xl, yl, thl, *self.vw[lead])
                back, _, rest = chain.path_offset(desired(o.l, 0.0, o.phi, 0.0))
                xl, yl, thl, _k = trail.at(back)
                lx_d, ly_d = rest.lx_d, rest.ly_d
            rel = relative_coordinates(xl, yl, thl, *self.poses[robot])
            coh = math.hypot(lx_d - rel.lx, ly_d - rel.ly)
            s[0] = max(s[0], dist)
            s[3] = max(s[3], coh)
            if t_rec >= self.t_tail:
                s[1] += dist
                s[2] += 1
                s[4] += coh
        self._pending = []


def run(sc: Scenario) -> list[dict[str, float]]:
    sink = ErrSink(sc, sc.duration * (1.0 - TAIL_FRAC))
    sim.Simulator(sc).run(sink=sink)
    out = []
    for r in sc.robots[1:]:
        pk, ts, tn, cpk, cts = sink.stats[r.name]
        out.append({"peak": pk, "tail": ts / max(tn, 1), "coh_peak": cpk, "coh_tail": cts / max(tn, 1)})
    return out


def stall(base: Scenario) -> None:
    """Cohesion when a predecessor falls behind: a chain of 3 on the straight whose f1 may drive only
    0.3 m/s (its leader drives 0.5): f2's distance from its slot on f1's actual pose, per mode."""
    sc = chain_of(base, 3)
    lead = sc.robots[0].model_copy(update={"motion": scenario.ConstantMotionCfg(kind="constant", v=0.5, w=0.0)})
    lim = sc.control.limits.model_copy(update={"v_max": 0.3})
    f1 = sc.robots[1].model_copy(update={"control": scenario.ControlCfg.model_validate({"limits": lim.model_dump()})})
    sc = sc.model_copy(update={"robots": [lead, f1, *sc.robots[2:]], "duration": 20.0})
    print("# a stalled predecessor: f1 limited to 0.3 m/s behind a 0.5 m/s leader, 20 s")
    cases: tuple[tuple[str, float | None, str], ...] = (
        ("pose", None, "body"),
        ("reference", None, "body"),
        ("blend", 0.3, "body"),
        ("blend", 0.6, "body"),
        ("root", None, "body"),
        ("pose", None, "path"),
        ("reference", None, "path"),
    )
    for mode, lam, frame in cases:
        upd: dict[str, object] = {"reference": mode, "frame": frame, **({"blend": lam} if lam is not None else {})}
        fm = sc.formation.model_copy(update=upd)
        res = run(sc.model_copy(update={"formation": fm}))
        label = (mode if lam is None else f"blend {lam:g}") + ("+path" if frame == "path" else "")
        print(
            f"  {label:15s} f2 from its slot on f1's pose: tail {res[1]['coh_tail']:.2f} m, peak {res[1]['coh_peak']:.2f} m;"
            f"  f3 on f2: tail {res[2]['coh_tail']:.2f} m",
            flush=True,
        )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(REPO / "configs" / "chain20.yaml"))
    ap.add_argument("--n", default="5,10,20,40")
    ap.add_argument(
        "--modes",
        default="pose,reference,root,blend,pose+path,reference+path",
        help="formation.reference values; +path: with formation.frame path",
    )
    ap.add_argument("--laws", default="virtual_tracking,desai_lpsi,li_xiao")
    ap.add_argument("--safety", choices=("on", "off", "scenario"), default="scenario")
    ap.add_argument("--json", help="write every figure here too")
    ap.add_argument("--stall-only", action="store_true", help="only the stalled-predecessor case")
    a = ap.parse_args()
    base = scenario.load(a.scenario)
    if a.safety != "scenario":
        base = base.model_copy(update={"safety": base.safety.model_copy(update={"enabled": a.safety == "on"})})
    print(f"# machine: {machine()}")
    print(f"# scenario {a.scenario}: {base.duration:g} s at {base.step:g} s; tail = last {TAIL_FRAC:.0%}")
    stall(base)
    if a.stall_only:
        return 0
    allres = []
    for law in a.laws.split(","):
        for n in (int(x) for x in a.n.split(",")):
            for mode in a.modes.split(","):
                src, _, frame = mode.partition("+")
                sc = scenario.with_law(chain_of(base, n), law)
                fm = sc.formation.model_copy(update={"reference": src, "frame": frame or "body"})
                sc = sc.model_copy(update={"formation": fm})
                t0 = time.perf_counter()
                res = run(sc)
                wall = time.perf_counter() - t0
                first, last = res[0], res[-1]
                ok = last["coh_peak"] <= 2.0 * first["coh_peak"] and max(r["coh_tail"] for r in res) < 0.05
                print(
                    f"{law:16s} N={n:<3d} {mode:14s} first peak {first['peak']:6.3f} last peak {last['peak']:6.3f} "
                    f"max tail {max(r['tail'] for r in res):6.3f} | cohesion: first peak {first['coh_peak']:6.3f} "
                    f"last peak {last['coh_peak']:6.3f} max tail {max(r['coh_tail'] for r in res):6.3f}  "
                    f"goal {'met' if ok else 'NOT met'}  ({wall:.1f} s)",
                    flush=True,
                )
                print("    peak per position:", " ".join(f"{r['coh_peak']:.2f}" for r in res), flush=True)
                allres.append({"law": law, "n": n, "mode": mode, "followers": res})
    if a.json:
        Path(a.json).write_text(json.dumps({"machine": machine(), "runs": allres}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
