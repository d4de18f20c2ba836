"""How fast ``record.read`` reads a recording back.

Default input: a 60 s paper case at a 1 ms step (60k records per channel), made once with

    fleet sim configs/paper/case1.yaml --out /tmp/c1 --no-figures

Prints one line per repetition and a JSON summary on the last line: the median wall
time [s] of ``record.read`` and, for scale, of the MCAP iteration alone (``_iter``:
decompression and framing, no JSON), and messages read per second.

    python bench/read_rate.py [/tmp/c1/run.mcap] [--reps 5]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

from fleet import record


def _iterate_only(path: Path) -> int:
    n = 0
    with open(path, "rb") as f:
        for _ in record._iter(f, record.Recording(str(path))):
            n += 1
    return n


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("path", nargs="?", default="/tmp/c1/run.mcap")
    ap.add_argument("--reps", type=int, default=5)
    args = ap.parse_args()
    path = Path(args.path)
    if not path.is_file():
        raise SystemExit(f"{path}: no such recording (fleet sim configs/paper/case1.yaml --out /tmp/c1 --no-figures)")
    reads, iters = [], []
    n_msgs = 0
    for i in range(args.reps):
        t0 = time.perf_counter()
        rec = record.read(path)
        reads.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        n_msgs = _iterate_only(path)
        iters.append(time.perf_counter() - t0)
        print(f"rep {i}: read {reads[-1]:.3f} s, iterate only {iters[-1]:.3f} s", flush=True)
    rows = {name: int(p["t"].size) for name, p in rec.poses.items()}
    med = statistics.median(reads)
    print(
        json.dumps(
            {
                "path": str(path),
                "messages": n_msgs,
                "pose_rows": rows,
                "read_median_s": round(med, 4),
                "iterate_only_median_s": round(statistics.median(iters), 4),
                "messages_per_s": round(n_msgs / med),
                "reps": args.reps,
                "python": platform.python_version(),
            }
        )
    )


if __name__ == "__main__":
    main()
