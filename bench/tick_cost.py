"""What a follower's tick costs in Python, hot and after sleeping a control period: in one process, no Zenoh.

The pose -> cmd_vel path of a follower (docs/performance.md) is: decode the leader pose (``transport.Latest``,
in Zenoh's callback), decode its own robot's pose (``transport.Newest``), ``FollowerCore.step`` with the safety
filter's neighbours, encode the command.  This times that path on chain5's ``f2`` with poses of chain5's
robots, two ways, in alternating blocks (so a change of the machine's load falls on both):

- ``hot``: one tick after another with ``--gap`` (0.5 ms) between them, the caches warm;
- ``asleep``: one tick after a sleep of one control period (20 ms at 50 Hz), as in a fleet, where the
  process sleeps between poses and the other processes on the cores run meanwhile;
- ``busy``: one tick after spinning for one control period instead (the process never leaves its
  core): whether the cost after a period comes from sleeping (the scheduler, other processes) or
  from the time itself (on a shared VM, the host's other tenants of the core and its caches).

Prints the p50 and p99 of each [us], their ratio, and one JSON line last.  ``--before DIR`` times an older
build's tree too (the same blocks, in turn).  The figure after a sleep, not the hot one, is what a fleet sees.
In `bench/latency.py` the leader pose's decoding falls in ``pose_to_callback`` (``Latest`` stamps the arrival
after it) and the rest in ``callback_to_put``, so this path is the follower's share of both.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from _common import REPO, machine, pct

HERE = Path(__file__).resolve()


def _child(a: argparse.Namespace) -> None:
    """Time the path in this build (on sys.path); print one JSON line of samples [us]."""
    from fleet import messages, scenario
    from fleet.build import build_follower, initial_poses
    from fleet.clock import ns

    sc = scenario.load(REPO / "configs" / "chain5.yaml")
    name, leader = "f2", "f1"
    period = 1.0 / sc.fleet.control_rate_hz
    t0 = time.time()
    core = build_follower(sc, name, t0, period)
    home = initial_poses(sc)
    others = [r.name for r in sc.robots if r.name not in (name, leader)]

    def pose(n: str, now: float, k: int) -> bytes:  # each robot driving east at 0.2 m/s from its start
        x, y, th = home[n]
        return messages.encode_pose_stamped(now - t0, x + 0.2 * (now - t0), y, th, 0.2, 0.0, ns(now), k)

    def one(k: int) -> float:
        now = time.time()
        lb, ob = pose(leader, now - 0.0005, k), pose(name, now - 0.005, k)
        nbs = [messages.decode_pose(pose(n, now - 0.05, k)) for n in others]  # the beacons, decoded earlier
        a = time.perf_counter()
        lp = messages.decode_pose(lb)
        own = messages.decode_pose(ob)
        t = core.step(now, lp, own, True, True, neighbours=[lp, *nbs])
        messages.encode_cmd(t.v, t.w, ns(now), ns(lp.stamp), k)
        return (time.perf_counter() - a) * 1e6

    k = 0
    for _ in range(200):  # warm up: imports, the first ticks' allocations
        one(k)
        k += 1
    out: dict[str, list[float]] = {"hot": [], "asleep": [], "busy": []}
    for _ in range(a.blocks):
        for what, pause in (("hot", a.gap), ("asleep", period), ("busy", period)):
            for _ in range(a.per_block):
                if what == "busy":
                    until = time.perf_counter() + pause
                    while time.perf_counter() < until:
                        pass
                else:
                    time.sleep(pause)
                out[what].append(one(k))
                k += 1
    print(json.dumps(out))


def _run(tree: Path, a: argparse.Namespace) -> dict[str, list[float]]:
    cmd = [sys.executable, str(HERE), "--child", "--blocks", str(a.blocks), "--per-block", str(a.per_block),
           "--gap", str(a.gap)]  # fmt: skip
    p = subprocess.run(cmd, capture_output=True, text=True, check=True, env={**os.environ, "PYTHONPATH": str(tree)})
    return json.loads(p.stdout.splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--blocks", type=int, default=10, help="alternating blocks of hot and asleep ticks")
    ap.add_argument("--per-block", type=int, default=100, help="ticks per block")
    ap.add_argument("--gap", type=float, default=0.0005, help="[s] between the hot ticks")
    ap.add_argument("--before", default=None, help="an older build's tree: timed too, in turn")
    a = ap.parse_args()
    if a.child:
        _child(a)
        return
    builds = {"this": REPO} | ({"before": Path(a.before).resolve()} if a.before else {})
    got: dict[str, dict[str, list[float]]] = {b: {"hot": [], "asleep": [], "busy": []} for b in builds}
    for _ in range(3):  # the builds in turn, three times
        for b, tree in builds.items():
            r = _run(tree, a)
            for what in ("hot", "asleep", "busy"):
                got[b][what] += r[what]
    res: dict[str, object] = {"machine": machine()}
    for b, d in got.items():
        fig = {
            w: {"p50_us": round(pct(xs, 50), 1), "p99_us": round(pct(xs, 99), 1), "n": len(xs)} for w, xs in d.items()
        }
        ratio = round(pct(d["asleep"], 50) / pct(d["hot"], 50), 2)
        busy = round(pct(d["busy"], 50) / pct(d["hot"], 50), 2)
        print(f"{b}: hot p50 {fig['hot']['p50_us']} us p99 {fig['hot']['p99_us']} us; after a period asleep p50 "
              f"{fig['asleep']['p50_us']} us p99 {fig['asleep']['p99_us']} us ({ratio}x the hot p50); after a period "
              f"spinning p50 {fig['busy']['p50_us']} us ({busy}x)")  # fmt: skip
        res[b] = {**fig, "asleep_over_hot_p50": ratio, "busy_over_hot_p50": busy}
    print(json.dumps(res))


if __name__ == "__main__":
    main()
