"""Every law on the project's scenarios: the tables of docs/laws.md, regenerated.

Usage: python bench/compare_table.py [--out runs/compare] [--duration S] [scenario.yaml ...]

Runs `fleet compare` (all three laws) on the paper's four cases, chain5, behind_circle,
its noisy and delayed variants and reverse_stop (or the scenarios given), prints one markdown table per
scenario, then checks the issue's figure: on behind_circle, virtual_tracking's tail
error under 0.01 m, with the paper law's tail error as measured.  Last line: JSON.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from fleet.compare import run_compare
from fleet.scenario import LAW_NAMES

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = [
    "configs/paper/case1.yaml",
    "configs/paper/case2.yaml",
    "configs/paper/case3.yaml",
    "configs/paper/case4.yaml",
    "configs/chain5.yaml",
    "configs/compare/behind_circle.yaml",
    "configs/compare/behind_circle_noisy.yaml",
    "configs/compare/behind_circle_delayed.yaml",
    "configs/compare/reverse_stop.yaml",
]


def fmt(x: float | None, spec: str) -> str:
    return "never" if x is None else format(x, spec)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenarios", nargs="*", default=DEFAULT)
    ap.add_argument("--out", default=str(ROOT / "runs/compare"))
    ap.add_argument("--duration", type=float, default=None)
    args = ap.parse_args()
    summary: dict[str, dict[str, float]] = {}
    for path in args.scenarios:
        name = Path(path).stem
        t0 = time.perf_counter()
        res = run_compare(
            str(ROOT / path) if not Path(path).is_absolute() else path,
            list(LAW_NAMES),
            Path(args.out) / name,
            args.duration,
        )
        print(
            f"\n### {name} ({res['scenario']}, {res['duration_s']:g} s at {res['step_s']:g} s; {time.perf_counter() - t0:.0f} s to run)\n"
        )
        print(
            "| law | follower | tail err [m] | RMS err [m] | conv. time [s] | peak abs v [m/s] | peak abs w [rad/s] | chatter [1/s] | min dist [m] | flags |"
        )
        print("|---|---|---|---|---|---|---|---|---|---|")
        summary[name] = {}
        for law, lr in res["laws"].items():
            for f, m in lr["followers"].items():
                flags = ", ".join(f"{k} {v}" for k, v in m["flags"].items()) or "-"
                print(
                    f"| {law} | {f} | {m['tail_err']:.3g} | {m['rms_err']:.3g} | {fmt(m['conv_time'], '.1f')} | "
                    f"{m['peak_v']:.2f} | {m['peak_w']:.2f} | {m['chatter']:.1f} | {m['min_dist']:.2f} | {flags} |"
                )
                summary[name][f"{law}/{f}"] = m["tail_err"]
    bc = summary.get("behind_circle")
    if bc is not None:
        vt, lx = bc["virtual_tracking/follower"], bc["li_xiao/follower"]
        print(
            f"\nbehind_circle: virtual_tracking tail error {vt:.3g} m (< 0.01 m: {vt < 0.01}); li_xiao (the paper's) {lx:.3g} m"
        )
    print(json.dumps({"tail_err_m": summary}))


if __name__ == "__main__":
    main()
