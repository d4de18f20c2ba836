"""The fleet across network namespaces: latency with and without added delay, a link cut and its heal.

Runs the multi-host fleet of tests/test_multihost.py (tests/netns.py: hosts a, b, c as network
namespaces, every byte between them through tests/tcpproxy.py; `fleet up` with the leader on a,
f1 on b, f2 on c, a recorder-router on b and c), ``--repeats`` times for each added delay (0 and
20 ms one way, +-2 ms jitter at 20 ms; the delays alternate, so both see the same machine), and in
every run cuts b's link once f1 is in formation and heals it ``--cut`` seconds later.  Needs root.

Figures, each the median over the runs of that delay:

- pose -> cmd_vel latency: from the instant the leader's robot on a stamps its pose to the arrival,
  at f2's robot on c, of the first command that answers that pose (they share one clock: one
  machine).  f2's link is never cut, so every one of its commands counts; the first second of each
  run (about 50 commands) is dropped.  p50 and p99 of each run;
- cut -> stopped: from the cut (the proxy's clock) to f1's first record that commands zero
  (``leader_lost``), and to its robot's first recorded pose at rest, both from b's own recording;
- heal -> ok: from the heal to f1's first ``ok`` record after it.

Prints one line per run, and one JSON line last.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

from _common import REPO, machine, pct

sys.path.insert(0, str(REPO / "tests"))
import netns
from fleetcheck import wait_recorded

from fleet import record

SLACK_S = 90.0


def _ok_after(rec: record.Recording, robot: str, t_s: float) -> bool:
    f = rec.formations.get(robot)
    return f is not None and any(s == "ok" and t > t_s for s, t in zip(f["state"], f["t"], strict=True))


def _first(ts: list[float]) -> float:
    return min(ts) if ts else float("nan")


def one_run(work: Path, delay_ms: float, duration: float, cut_s: float) -> dict[str, float]:
    scn = netns.write_scenario(work / "multihost.yaml", duration, delay_s=delay_ms * 1e-3)
    with netns.made_hosts() as h:
        jitter = 2.0 if delay_ms else 0.0
        proxies = {host: h.proxy(host, delay_ms, jitter) for host in ("b", "c")}
        fl = netns.Fleet(h, scn, work / "run", duration)
        fl.start()
        b_mcap = fl.out("b") / "run.mcap"
        wait_recorded(b_mcap, lambda rec: _ok_after(rec, "f1", 3.0), SLACK_S, fl.up)
        t_cut_wall = proxies["b"].cut()
        time.sleep(cut_s)
        t_heal_wall = proxies["b"].heal()
        wait_recorded(
            b_mcap, lambda rec: _ok_after(rec, "f1", t_heal_wall - int(rec.metadata["start_ns"]) * 1e-9), SLACK_S
        )
        rc = fl.finish(duration + SLACK_S)
        stats = fl.robot_stats()
        for p in proxies.values():
            p.quit()
    rec = record.read(b_mcap)
    start = int(rec.metadata["start_ns"]) * 1e-9
    t_cut, t_heal = t_cut_wall - start, t_heal_wall - start
    f = rec.formations["f1"]
    stop = _first([t for t, s in zip(f["t"], f["state"], strict=True) if t > t_cut and s != "ok" and t <= t_heal])
    back = _first([t for t, s in zip(f["t"], f["state"], strict=True) if t > t_heal and s == "ok"])
    pz = rec.poses["f1"]
    rest = _first(
        [float(t) for t, v, w in zip(pz["t"], pz["v"], pz["w"], strict=True) if t > t_cut and v == 0 and w == 0]
    )
    lat = stats["f2.sim_robot"]["latency_ms"][50:]
    return {
        "delay_ms": delay_ms, "p50_ms": pct(lat, 50), "p99_ms": pct(lat, 99), "samples": len(lat),
        "cut_to_zero_cmd_s": stop - t_cut, "cut_to_rest_s": rest - t_cut, "heal_to_ok_s": back - t_heal,
        "fleet_up_exit": rc,
    }  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="runs per added delay")
    ap.add_argument("--duration", type=float, default=24.0, help="each run [s]")
    ap.add_argument("--cut", type=float, default=3.0, help="how long b's link stays cut [s]")
    ap.add_argument("--delays", default="0,20", help="added one-way delays [ms], comma separated")
    a = ap.parse_args()
    delays = [float(x) for x in a.delays.split(",")]
    runs: list[dict[str, float]] = []
    for i in range(a.repeats):
        for d in delays:
            with tempfile.TemporaryDirectory(prefix="fleet-multihost-") as work:
                r = one_run(Path(work), d, a.duration, a.cut)
            runs.append(r)
            print(f"run {i + 1} delay {d:g} ms: " + ", ".join(f"{k} {v:.4g}" for k, v in r.items()), flush=True)
    out: dict[str, object] = {}
    for d in delays:
        rs = [r for r in runs if r["delay_ms"] == d]
        out[f"{d:g}ms"] = {
            k: round(statistics.median(r[k] for r in rs), 4)
            for k in ("p50_ms", "p99_ms", "cut_to_zero_cmd_s", "cut_to_rest_s", "heal_to_ok_s")
        } | {"runs": len(rs), "exits": [r["fleet_up_exit"] for r in rs]}
    print(json.dumps({**out, "cut_s": a.cut, "duration_s": a.duration, "machine": machine()}))


if __name__ == "__main__":
    main()
