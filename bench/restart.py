"""Supervision under `fleet up`: a robot's agents SIGKILLed again and again, how soon `fleet up` restarts them
and the fleet is back (printed; not a timed test).

A chain leader -> f1 -> f2 of simulated robots with ``fleet.restart: {max_restarts: 20, backoff_s: B,
backoff_max_s: B}`` (a constant back-off, so every kill is alike).  Once f1 and f2 are ``ok``, every
``--every`` seconds the next victim is SIGKILLed, in turn f1's ``sim_robot`` and f2's ``follower``.  From the
recording's agent records (``/<ns>/_run/agents``) and poses, per kill (medians over the kills):

- seen: SIGKILL -> fleet up's ``died`` record (its loop polls every 0.1 s);
- restarted: ``died`` -> ``restarted`` (the back-off);
- sim_robot: no pose: f1's gap (last pose before the kill -> first pose of the new process), and the jump
  between those two poses [m] (0: it goes on from where it was);
- follower: back ok: ``restarted`` -> f2's first ``ok`` record from the new process.

    python bench/restart.py [--kills 6] [--every 3] [--backoff 0.5]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import REPO, machine

from fleet import record

SCENARIO = """name: restart-bench
step: 0.01
duration: {duration}
fleet: {{restart: {{policy: on-failure, max_restarts: 20, backoff_s: {backoff}, backoff_max_s: {backoff}}}}}
control: {{law: virtual_tracking, limits: {{v_max: 1.2, w_max: 5.0}}}}
robots:
  - name: leader
    initial: {{x: 0.0, y: 0.0, theta: 0.0}}
    motion: {{kind: segments, segments: [{{duration: 1000.0, v: 0.2, w: 0.05}}]}}
  - {{name: f1, leader: leader, offset: {{l: 1.5, phi: 5*pi/4}}, initial_relative: {{lx: -1.06, ly: -1.06, e_theta: 0.0}}}}
  - {{name: f2, leader: f1, offset: {{l: 1.5, phi: 5*pi/4}}, initial_relative: {{lx: -1.06, ly: -1.06, e_theta: 0.0}}}}
"""


def _pid(out: Path, name: str, kind: str) -> int:
    doc = json.loads((out / "agents.json").read_text())
    return next(a["pid"] for a in doc if (a["name"], a["kind"]) == (name, kind))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kills", type=int, default=6)
    ap.add_argument("--every", type=float, default=3.0, help="seconds between kills")
    ap.add_argument("--backoff", type=float, default=0.5, help="fleet.restart.backoff_s (constant here)")
    a = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="fleet-restart-"))
    duration = 4.0 + a.kills * a.every + 3.0
    scn = work / "restart.yaml"
    scn.write_text(SCENARIO.format(duration=duration, backoff=a.backoff))
    out = work / "up"
    cmd = [sys.executable, "-m", "fleet.cli", "up", str(scn), "--out", str(out), "--plain"]
    p = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    kills: list[tuple[str, str, float]] = []  # (robot, kind, wall time of the SIGKILL)
    try:
        while not (out / "agents.json").is_file():
            time.sleep(0.1)
        time.sleep(4.0)
        for i in range(a.kills):
            name, kind = ("f1", "sim_robot") if i % 2 == 0 else ("f2", "follower")
            os.kill(_pid(out, name, kind), signal.SIGKILL)
            kills.append((name, kind, time.time()))
            time.sleep(a.every)
        rc = p.wait(duration + 120)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    rec = record.read(out / "run.mcap")
    start = int(rec.metadata["start_ns"]) * 1e-9
    seen, back, gap, jump, ok_again = [], [], [], [], []
    for name, kind, t_wall in kills:
        t_kill = t_wall - start
        died = next(e for e in rec.agent_events if e.robot == name and e.event == "died" and e.t >= t_kill - 0.01)
        res = next(e for e in rec.agent_events if e.robot == name and e.event == "restarted" and e.t >= died.t)
        seen.append(died.t - t_kill)
        back.append(res.t - died.t)
        if kind == "sim_robot":
            pz = rec.poses[name]
            i0 = int(np.nonzero(pz["t"] <= t_kill)[0][-1])
            i1 = int(np.nonzero(pz["t"] > res.t)[0][0])
            gap.append(float(pz["t"][i1] - pz["t"][i0]))
            jump.append(math.hypot(pz["x"][i1] - pz["x"][i0], pz["y"][i1] - pz["y"][i0]))
        else:
            f = rec.formations[name]
            st = np.asarray(f["state"])
            k = np.nonzero((f["t"] > res.t) & (st == "ok"))[0]
            if k.size:
                ok_again.append(float(f["t"][k[0]] - res.t))

    def med(x: list[float]) -> float | None:
        return round(statistics.median(x), 3) if x else None

    figures = {
        "exit_status": rc,
        "kills": len(kills),
        "backoff_s": a.backoff,
        "seen_s": med(seen),
        "restarted_after_death_s": med(back),
        "sim_robot_no_pose_s": med(gap),
        "sim_robot_jump_m": med(jump),
        "follower_ok_after_restart_s": med(ok_again),
        "load_avg_1min": os.getloadavg()[0],
        "machine": machine(),
    }
    print(
        f"{len(kills)} kills, back-off {a.backoff:g} s (medians): seen {figures['seen_s']} s after the kill, restarted "
        f"{figures['restarted_after_death_s']} s after that; sim_robot without a pose {figures['sim_robot_no_pose_s']} s, "
        f"jump {figures['sim_robot_jump_m']} m; a restarted follower ok again {figures['follower_ok_after_restart_s']} s "
        f"after its restart (exit status {rc})"
    )
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
