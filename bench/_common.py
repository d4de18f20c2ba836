"""Shared by the benchmarks: run `fleet up` with per-agent stats and read them back."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent


def machine() -> dict[str, object]:
    try:
        model = next(
            line.split(":", 1)[1].strip()
            for line in Path("/proc/cpuinfo").read_text().splitlines()
            if line.startswith("model name")
        )
    except (OSError, StopIteration):
        model = platform.processor()
    return {"cpus": os.cpu_count(), "cpu": model, "python": platform.python_version()}


def run_up(
    scenario: str | Path,
    duration: float,
    workdir: Path | None = None,
    extra: list[str] | None = None,
    tree: Path = REPO,
) -> tuple[int, Path, list[dict]]:
    """`fleet up` with --stats (and ``extra`` flags) of the build in ``tree`` (this one by default: another runs
    from its folder with PYTHONPATH set to it); returns (exit status, output folder, every agent's stats)."""
    work = Path(workdir or tempfile.mkdtemp(prefix="fleet-bench-"))
    out, stats = work / "up", work / "stats"
    p = subprocess.run(
        [sys.executable, "-m", "fleet.cli", "up", str(scenario), "--duration", str(duration), "--out", str(out),
         "--stats", str(stats), "--plain", *(extra or [])],
        cwd=tree, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, timeout=duration + 120,
        env={**os.environ, "PYTHONPATH": str(tree)} if tree != REPO else None,
    )  # fmt: skip
    got = [json.loads(f.read_text()) for f in sorted(stats.glob("*.json"))]
    return p.returncode, out, got


def pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs, dtype=float), q)) if xs else float("nan")


def chain_yaml(n_followers: int, rate_hz: float = 50.0, duration: float = 30.0) -> str:
    """chain5's robots and law, with n followers in an echelon."""
    lines = [
        f"name: chain{n_followers + 1}",
        "step: 0.01",
        f"duration: {duration}",
        "control:",
        "  beta: {kind: constant, value: 0.2}",
        "  limits: {v_max: 1.2, w_max: 5.0}",
        f"fleet: {{control_rate_hz: {rate_hz}, robot_rate_hz: {rate_hz}}}",
        "robots:",
        "  - name: leader",
        "    motion: {kind: segments, segments: [{duration: 10, v: 0.2}, {duration: 15, v: 0.2, w: 0.1},"
        " {duration: 10, v: 0.2}]}",
    ]
    prev = "leader"
    for i in range(1, n_followers + 1):
        lines += [
            f"  - name: f{i}",
            f"    leader: {prev}",
            "    offset: {l: 1.5, phi: 5*pi/4}",
            "    initial_relative: {lx: -1.1, ly: -1.0, e_theta: 0.1}",
        ]
        prev = f"f{i}"
    return "\n".join(lines) + "\n"


def wedge_yaml(n_followers: int, rate_hz: float = 50.0, duration: float = 30.0) -> str:
    """chain5's law with n followers in a wedge: two echelons behind the leader, ``a1, a2, ...`` to its right
    and ``b1, b2, ...`` to its left (a tree of two chains; ``a`` gets the odd one)."""
    head = chain_yaml(0, rate_hz, duration).replace("name: chain1", f"name: wedge{n_followers + 1}")
    lines = [head.rstrip("\n")]
    arms = {"a": ("5*pi/4", -1.0), "b": ("3*pi/4", 1.0)}
    prev = {"a": "leader", "b": "leader"}
    for i in range(n_followers):
        arm = "a" if i % 2 == 0 else "b"
        k = i // 2 + 1
        phi, side = arms[arm]
        lines += [
            f"  - name: {arm}{k}",
            f"    leader: {prev[arm]}",
            f"    offset: {{l: 1.5, phi: {phi}}}",
            f"    initial_relative: {{lx: -1.1, ly: {side}, e_theta: 0.1}}",
        ]
        prev[arm] = f"{arm}{k}"
    return "\n".join(lines) + "\n"
