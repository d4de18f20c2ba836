"""`fleet sim` with the identified rover model against the SITL recording, and the laws at speed with it.

Part 1 (issue 14, Build 2): the scenario recorded in the SITL run (its metadata: the gains and limits that
ran on real ArduPilot Rover SITL, rover-skid) in `fleet sim` at the rovers' 25 Hz control rate, once on
ideal unicycles and once with the identified model (no lag compensation: the SITL run had none), side by
side with the recording: per follower the slot error (RMS, tail mean), the turn command at its limit
(share of control records), the share of records whose command the limits changed, and the turn
command's std (whole run and tail).

Part 2 (Build 3): configs/sitl_circle2ms.yaml (5 m circle at 2 m/s), configs/sitl_circle1ms.yaml (at 1 m/s)
and configs/sitl_rovers3.yaml (the S-curve) in `fleet sim` with the model, with the SITL run's gains (kx 2, ky 10, kth 6, no turn-acceleration
limit) and with each file's own (chosen for the rover's response), each without and with lag compensation.
The goal: mean slot error <= 0.3 m and the turn command at its limit < 20 % of the time.

    python bench/sitl_model.py [--recording tests/data/sitl_rovers3_120s.mcap]

Deterministic (fleet sim); it prints figures, it asserts nothing.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from fleet import record, report, scenario, sim
from fleet.record_memory import MemorySink

ROOT = Path(__file__).resolve().parent.parent
STEP_S = 0.04  # the rovers' control rate (25 Hz, fleet.control_rate_hz of the SITL files)
SETTLE_S = 10.0  # the max error is taken after the start (the homes are off the slots)
SITL_GAINS = {"kx": 2.0, "ky": 10.0, "kth": 6.0}


# What the followers see of the poses on SITL, in fleet sim's terms (measurement:): position noise 3 mm (between the
# 1e-7 deg lat/lon quantisation's 3 mm and the 5-6 mm the recording's poses show with their stamps' jitter), heading
# 0.1 mrad (the leader's straight runs show 0.06).
POSE_NOISE = scenario.MeasurementCfg(pos_std=0.003, theta_std=0.0001, seed=1)


def pose_noise(rec: record.Recording) -> dict[str, float]:
    """The leader's pose noise [m, rad] from second differences (white noise: their std is sqrt(6) sigma; the
    smooth motion's share at 25 Hz is far below), robust (MAD), after the start; and the stamps' jitter [s]."""
    p = rec.poses["leader"]
    a = p["t"][2:] > 5.0

    def sigma(x: np.ndarray) -> float:
        d2 = (x[2:] - 2.0 * x[1:-1] + x[:-2])[a]
        return float(1.4826 * np.median(np.abs(d2 - np.median(d2))) / np.sqrt(6.0))

    return {
        "pos": float(np.hypot(sigma(p["x"]), sigma(p["y"])) / np.sqrt(2.0)),
        "theta": sigma(np.unwrap(p["theta"])),
        "dt": float(np.std(np.diff(p["t"]))),
    }


def figures(rec: record.Recording, name: str, w_max: float) -> dict[str, float]:
    f = rec.formations[name]
    t, d = f["t"], f["dist"]
    ok = np.array([s == "ok" for s in f["state"]])
    tail = t >= t[-1] - report.TAIL_FRAC * (t[-1] - t[0])
    w = f["w_cmd"]
    v_in = f["v_safe"] if np.isfinite(f["v_safe"]).all() else f["v_law"]
    w_in = f["w_safe"] if np.isfinite(f["w_safe"]).all() else f["w_law"]
    changed = (np.abs(f["v_cmd"] - v_in) > 1e-9) | (np.abs(w - w_in) > 1e-9)
    return {
        "mean": float(d.mean()),
        "rms": float(np.sqrt(np.mean(d**2))),
        "max": float(d[t >= SETTLE_S].max()),
        "tail": float(d[tail].mean()),
        "w_sat": float(np.mean(np.abs(w[ok]) >= w_max - 1e-6)),
        "limited": float(np.mean(changed[ok])),
        "w_std": float(np.std(w[ok])),
        "w_std_tail": float(np.std(w[ok & tail])),
    }


def simulate(sc: scenario.Scenario) -> record.Recording:
    mem = MemorySink("bench", {})
    sim.Simulator(sc).run(sink=mem)
    return mem.recording()


def with_control(sc: scenario.Scenario, **upd) -> scenario.Scenario:
    c = sc.control
    if "gains" in upd:
        c = c.model_copy(update={"virtual_tracking": c.virtual_tracking.model_copy(update=upd.pop("gains"))})
    if "limits" in upd:
        c = c.model_copy(update={"limits": c.limits.model_copy(update=upd.pop("limits"))})
    return sc.model_copy(update={"control": c.model_copy(update=upd)})


def row(label: str, figs: dict[str, dict[str, float]], keys: tuple[str, ...]) -> str:
    cells = []
    for name, g in figs.items():
        cells.append(
            f"{name}: "
            + " ".join(f"{k} {g[k] * 100:.0f}%" if k in ("w_sat", "limited") else f"{k} {g[k]:.3f}" for k in keys)
        )
    return f"{label:<46} " + " | ".join(cells)


def part1(path: Path) -> None:
    rec = record.read(path)
    sc = scenario.parse(rec.metadata["scenario_yaml"], f"{path}:scenario_yaml")
    dyn = scenario.load(ROOT / "configs" / "sitl_rovers3.yaml").dynamics
    assert dyn is not None
    base = sc.model_copy(update={"step": STEP_S})
    ideal = simulate(base.model_copy(update={"dynamics": None}))
    with_model = with_control(base.model_copy(update={"dynamics": dyn}), lag_compensation=False)
    model = simulate(with_model)
    noisy = simulate(with_model.model_copy(update={"measurement": POSE_NOISE}))
    keys = ("rms", "tail", "w_sat", "limited", "w_std", "w_std_tail")
    w_max = sc.control.limits.w_max or 1.0
    print(f"Part 1: the SITL run's scenario ({path.name}) in fleet sim at {STEP_S:g} s; model {dyn.model_dump()}")
    n = pose_noise(rec)
    print(
        f"pose noise in the recording (the leader's, second differences, after 5 s): position {n['pos'] * 1e3:.1f} mm "
        f"(with the stamps' {n['dt'] * 1e3:.1f} ms jitter), heading {n['theta'] * 1e3:.2f} mrad; the noisy row: "
        f"pos_std {POSE_NOISE.pos_std * 1e3:g} mm, theta_std {POSE_NOISE.theta_std * 1e3:g} mrad"
    )
    rows = (
        ("SITL (recorded)", rec),
        ("fleet sim, ideal unicycles", ideal),
        ("fleet sim, identified model", model),
        ("fleet sim, identified model + pose noise", noisy),
    )
    for label, r in rows:
        print(row(label, {n: figures(r, n, w_max) for n in ("f1", "f2")}, keys))


def part2() -> None:
    keys = ("mean", "rms", "max", "tail", "w_sat", "w_std")
    for cfg in ("sitl_circle2ms.yaml", "sitl_circle1ms.yaml", "sitl_rovers3.yaml"):
        sc = scenario.load(ROOT / "configs" / cfg).model_copy(update={"step": STEP_S})
        names = [r.name for r in sc.robots if r.leader is not None]
        w_max = sc.control.limits.w_max or 1.0
        g = sc.control.virtual_tracking
        print(f"\nPart 2: {cfg} in fleet sim with the model (max after {SETTLE_S:g} s)")
        sitl = with_control(sc, gains=SITL_GAINS, limits={"alpha_max": None})
        rows = [
            ("ideal unicycles, SITL gains", sitl.model_copy(update={"dynamics": None})),
            ("model, SITL gains, no compensation", with_control(sitl, lag_compensation=False)),
            ("model, SITL gains, compensation", with_control(sitl, lag_compensation=True)),
            (f"model, gains ky {g.ky:g} kth {g.kth:g}, no compensation", with_control(sc, lag_compensation=False)),
            (f"model, gains ky {g.ky:g} kth {g.kth:g}, compensation", with_control(sc, lag_compensation=True)),
            ("the same + pose noise", sc.model_copy(update={"measurement": POSE_NOISE})),
        ]
        for label, s in rows:
            r = simulate(s)
            print(row(label, {n: figures(r, n, w_max) for n in names}, keys))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--recording", type=Path, default=ROOT / "tests" / "data" / "sitl_rovers3_120s.mcap")
    args = ap.parse_args()
    part1(args.recording)
    part2()


if __name__ == "__main__":
    main()
