"""Wall time of one command on two builds side by side: the previous build (a checkout given with
--before) and this one, alternately, so a shared machine's load falls on both alike.

    git worktree add /tmp/before <commit>
    python bench/ab.py --before /tmp/before --reps 5 -- python -m fleet.cli sim configs/paper/case1.yaml --out {out}

Each run starts in its build's own folder (its own configs) with PYTHONPATH set to it; ``{out}``
becomes a fresh temporary folder per run.  Prints every run, then the medians and after/before.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import REPO, machine


def once(tree: Path, cmd: list[str]) -> float:
    with tempfile.TemporaryDirectory() as d:
        argv = [a.replace("{out}", d) for a in cmd]
        argv = [sys.executable if a == "python" else a for a in argv]
        env = {**os.environ, "PYTHONPATH": str(tree), "MPLBACKEND": "Agg"}
        t0 = time.perf_counter()
        subprocess.run(argv, cwd=tree, env=env, check=True, stdout=subprocess.DEVNULL)
        return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--before", required=True, type=Path, help="a checkout of the previous build")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("cmd", nargs=argparse.REMAINDER)
    a = ap.parse_args()
    cmd = a.cmd[1:] if a.cmd[:1] == ["--"] else a.cmd
    times: dict[str, list[float]] = {"before": [], "after": []}
    for i in range(a.reps):
        for key, tree in (("before", a.before.resolve()), ("after", REPO)):
            times[key].append(once(tree, cmd))
            print(f"rep {i} {key}: {times[key][-1]:.3f} s", flush=True)
    b, c = statistics.median(times["before"]), statistics.median(times["after"])
    print(json.dumps({"cmd": " ".join(cmd), "before_s": round(b, 3), "after_s": round(c, 3),
                      "after_over_before": round(c / b, 3), "machine": machine()}))  # fmt: skip


if __name__ == "__main__":
    main()
