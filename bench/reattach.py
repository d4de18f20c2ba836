"""Reattach under `fleet up`: a middle robot's processes SIGKILLed, how soon its orphans are `ok` on their new
slots and how far off they were meanwhile (printed; not a timed test).

configs/chain5.yaml's echelon with `virtual_tracking` and ``formation: {on_leader_lost: reattach}`` (the lost
robot's last pose grows by 0.2 m/s for 1 s: a killed sim_robot does not move), every follower starting on
its slot, the leader 6 s straight, then turning left at 0.1 rad/s (in a turn the composed offset is not
where the chain holds f3: the rigid composition ignores f2's turned heading).  Once every follower is
within 0.1 m of its slot in the turn (t > 8 s), f2's sim_robot and follower are SIGKILLed.  From the
recording, per repeat:

- to reattached: kill -> f3's first record that is ``ok`` on f1 (``reattached``);
- to on slot: kill -> the first record from which f3 stays within 0.1 m of its new slot for 1 s;
- peak: f3's largest slot error [m] between the kill and being on its slot, and f4's (it follows f3).

    python bench/reattach.py [--repeats 3]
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

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import REPO, machine

from fleet import record

ON_SLOT_M = 0.1
DURATION_S = 22.0
KILL_AFTER_S = 8.0


def scenario(work: Path) -> Path:
    text = f"""name: chain5-reattach
step: 0.01
duration: {DURATION_S}
control: {{law: virtual_tracking, limits: {{v_max: 1.2, w_max: 5.0}}}}
formation: {{on_leader_lost: reattach}}
safety: {{growth_speed: 0.2, stale_horizon: 1.0}}
robots:
  - name: leader
    initial: {{x: 0.0, y: 0.0, theta: 0.0}}
    motion: {{kind: segments, segments: [{{duration: 6.0, v: 0.2, w: 0.0}}, {{duration: 100.0, v: 0.2, w: 0.1}}]}}
"""
    for i in range(1, 5):
        lead = "leader" if i == 1 else f"f{i - 1}"
        text += (
            f"  - {{name: f{i}, leader: {lead}, offset: {{l: 1.5, phi: 5*pi/4}}, "
            f"initial_relative: {{lx: -1.0606601717798212, ly: -1.0606601717798212, e_theta: 0.0}}}}\n"
        )
    p = work / "chain5_reattach.yaml"
    p.write_text(text)
    return p


def in_formation(path: Path) -> bool:
    if not path.is_file():
        return False
    rec = record.read(path)
    for name in ("f1", "f2", "f3", "f4"):
        f = rec.formations.get(name)
        if f is None or f["t"].size == 0 or f["t"][-1] < KILL_AFTER_S:
            return False
        if f["state"][-1] != "ok" or f["dist"][-1] > ON_SLOT_M:
            return False
    return True


def one(work: Path) -> dict[str, float]:
    out = work / "up"
    scn = scenario(work)
    log = open(work / "up.log", "wb")  # noqa: SIM115 - handed to the child
    p = subprocess.Popen(
        [sys.executable, "-m", "fleet.cli", "up", str(scn), "--duration", str(DURATION_S), "--out", str(out),
         "--plain"],
        cwd=REPO, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
    )  # fmt: skip
    try:
        t_end = time.time() + 90
        while not in_formation(out / "run.mcap"):
            if time.time() > t_end or p.poll() is not None:
                raise RuntimeError("the chain never came into formation")
            time.sleep(0.2)
        victims = [a for a in json.loads((out / "agents.json").read_text()) if a["name"] == "f2"]
        for a in victims:
            os.kill(a["pid"], signal.SIGKILL)
        t_kill_wall = time.time()
        p.wait(DURATION_S + 90)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    rec = record.read(out / "run.mcap")
    t_kill = t_kill_wall - int(rec.metadata["start_ns"]) * 1e-9
    f3 = rec.formations["f3"]
    t = np.asarray(f3["t"])
    after = (t >= t_kill) & (t < DURATION_S)
    ok_on_f1 = after & (np.asarray(f3["state"]) == "ok") & (np.asarray(f3["leaders"]) == "f1")
    first = int(np.argmax(ok_on_f1))
    dist = np.asarray(f3["dist"])
    good = ok_on_f1 & (dist <= ON_SLOT_M)
    settle = t.size
    for i in np.nonzero(good)[0]:  # the first record from which f3 stays on its slot for 1 s
        hold = (t >= t[i]) & (t <= t[i] + 1.0)
        if good[hold].all() and t[i] + 1.0 <= t[-1]:
            settle = int(i)
            break
    res = {
        "to_reattached_s": float(t[first] - t_kill) if ok_on_f1.any() else float("nan"),
        "to_on_slot_s": float(t[settle] - t_kill) if settle < t.size and t[settle] < DURATION_S else float("nan"),
        "f3_peak_m": float(dist[first : max(settle, first + 1)].max()) if ok_on_f1.any() else float("nan"),
    }
    f4 = rec.formations["f4"]
    t4 = np.asarray(f4["t"])
    win = (t4 >= t_kill) & (t4 <= (t[settle] if settle < t.size else DURATION_S))
    res["f4_peak_m"] = float(np.asarray(f4["dist"])[win].max()) if win.any() else float("nan")
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    print(f"# machine: {machine()}")
    runs = []
    for i in range(a.repeats):
        with tempfile.TemporaryDirectory(prefix="fleet-reattach-") as d:
            r = one(Path(d))
        runs.append(r)
        print(f"run {i + 1}: " + ", ".join(f"{k} {v:.3f}" for k, v in r.items()), flush=True)
    for k in runs[0]:
        vals = [r[k] for r in runs]
        print(f"median {k}: {statistics.median(vals):.3f} (range {min(vals):.3f}-{max(vals):.3f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
