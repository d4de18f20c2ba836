"""`fleet compare` and `fleet sweep`: every law on the same scenario, and many starts at once.

``fleet compare SCENARIO --laws li_xiao,virtual_tracking,desai_lpsi --out DIR`` runs the
scenario once per law (every follower switched to that law; its gains, limits and the
rest of the scenario kept), records each run to ``DIR/<law>/run.mcap`` by the recording
contract, and writes ``DIR/compare.json`` and ``DIR/compare.png``.  The metrics are
recomputed from the recorded *poses* (eq. (1) on the pose channels, the desired offset
from the scenario), with ``fleet.report``'s definitions, so anyone can check them
against the recording; each entry also carries the largest difference between the
pose-based slot error and the formation channel's, which should be ~1e-12.

``fleet sweep SCENARIO --samples N --out DIR`` runs N random starts through the batch
engine (``fleet.batch``) and reports the fraction that converge, the worst sample (also
written as ``DIR/worst.yaml``, a scenario ``fleet sim`` runs as is) and a histogram.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from fleet import report
from fleet.build import build_offset
from fleet.metric_defs import CONV_TOL_M, TAIL_FRAC
from fleet.model import relative_core
from fleet.npops import NumpyOps
from fleet.record_memory import MemorySink, Tee
from fleet.scenario import LAW_NAMES, Scenario, ScenarioError, SweepCfg, load, with_law

# The batch engine's budget for one sweep [robot-steps] (numpy: ~1e7-1e8 robot-steps/s).
MAX_SWEEP_WORK = 10_000_000_000
MAX_SAMPLES = 1_000_000

# Increments of w below this [rad/s] are rounding noise on a settled command, not chattering.
CHATTER_DW_EPS = 1e-9

DEFINITIONS = {
    "dist": "slot error |(e_x, e_y)| [m], e = (l_x^d - l_x, l_y^d - l_y), l from eq. (1) on the recorded poses",
    "tail_err": f"mean dist over the last {TAIL_FRAC:.0%} of the run [m]; tail_max its maximum",
    "rms_err": "RMS of dist over the whole run [m]; final_err: dist at the last record",
    "conv_time": f"first time after which dist stays under {CONV_TOL_M} m [s]; null = never",
    "peak_v, peak_w": "max |v|, |w| applied (after limits), from the follower's pose channel [m/s, rad/s]",
    "chatter": f"sign reversals of w's increments (those larger than {CHATTER_DW_EPS:g} rad/s) per second in the tail window [1/s]; w_tv: total variation of w per second there",
    "min_gap": "closest approach to its leader [m]; min_dist: closest approach to any other robot [m]",
    "flags": "formation-record notes counted (singular: a guarded singularity; eps: eq. (42)'s eps rule; ref_stopped: the slot stood still)",
    "lost_frac": "fraction of records whose state is not ok (stale_pose when a pose message was dropped)",
    "formation_vs_pose": "max |dist from the formation channel - dist from the poses| [m]",
}


def _parse_laws(text: str) -> list[str]:
    laws = [s.strip() for s in text.split(",") if s.strip()]
    bad = [s for s in laws if s not in LAW_NAMES]
    if not laws or bad:
        raise ValueError(f"--laws: unknown law {', '.join(bad) or '(none given)'}; choose from {', '.join(LAW_NAMES)}")
    if len(set(laws)) != len(laws):
        raise ValueError("--laws: a law is named twice")
    return laws


# --------------------------------------------------------------------------- metrics from poses


def pose_formation(rec: Any, sc: Scenario, follower: str) -> dict[str, Any]:
    """A formation-channel-like dict for ``follower`` recomputed from the pose channels alone."""
    lead = sc.robot(follower).leader
    assert lead is not None
    pf, pl = rec.poses[follower], rec.poses[lead]
    t = pf["t"]
    if pl["t"].shape != t.shape or not np.array_equal(pl["t"], t):
        raise ValueError(f"poses of {follower!r} and {lead!r} are not recorded at the same instants")
    th = pl["theta"]
    lx, ly, eth = relative_core(NumpyOps, pl["x"], pl["y"], np.sin(th), np.cos(th), th, pf["x"], pf["y"], pf["theta"])
    prof = build_offset(sc.robot(follower).offset)  # type: ignore[arg-type]
    des = np.array([prof.at(float(ti))[4:6] for ti in t]).reshape(-1, 2)
    form = rec.formations.get(follower, {})
    return {
        "t": t,
        "lx": lx,
        "ly": ly,
        "ex": des[:, 0] - lx,
        "ey": des[:, 1] - ly,
        "e_theta": eth,
        "v_cmd": pf["v"],
        "w_cmd": pf["w"],
        "leader": lead,
        "law": form.get("law", ""),
        "state": form.get("state", []),
    }


def run_metrics(rec: Any, sc: Scenario) -> tuple[dict[str, dict[str, Any]], float | None]:
    """Per follower: ``report`` metrics from poses, closest approach to any robot, flags; and the run's min distance."""
    from fleet.record import Recording

    names = [r.name for r in sc.robots if r.name in rec.poses]
    out: dict[str, dict[str, Any]] = {}
    overall: float | None = None
    for r in sc.robots:
        if r.leader is None or r.name not in rec.poses:
            continue
        pf = pose_formation(rec, sc, r.name)
        m = report.follower_metrics(
            Recording(rec.path, formations={r.name: pf}), r.name, dw_eps=CHATTER_DW_EPS
        ).as_dict()
        others = [o for o in names if o != r.name]
        pr = rec.poses[r.name]
        md = min(
            (float(np.hypot(rec.poses[o]["x"] - pr["x"], rec.poses[o]["y"] - pr["y"]).min()) for o in others),
            default=math.inf,
        )
        m["min_dist"] = md
        overall = md if overall is None else min(overall, md)
        form = rec.formations.get(r.name)
        flags: dict[str, int] = {}
        diff = None
        if form is not None:
            for note in form["note"]:
                if note:
                    flags[note] = flags.get(note, 0) + 1
            if form["t"].shape == pf["t"].shape:
                diff = float(np.abs(np.hypot(form["ex"], form["ey"]) - np.hypot(pf["ex"], pf["ey"])).max())
        m["flags"] = flags
        m["formation_vs_pose"] = diff
        out[r.name] = m
    return out, overall


# --------------------------------------------------------------------------- compare


def run_compare(
    scenario_path: str, laws: list[str], out: Path, duration: float | None = None, figures: bool = True
) -> dict[str, Any]:
    """Run ``laws`` on the scenario; write DIR/<law>/run.mcap, compare.json, compare.png; return the JSON dict."""
    from fleet import record, sim
    from fleet.cliutil import out_dir, progress_bar
    from fleet.scenario import check_duration, check_sim_work, check_steps

    sc0 = load(scenario_path)
    dur = check_duration(sc0, scenario_path, duration)
    check_sim_work(sc0, scenario_path, dur)
    out = out_dir(out)
    n = check_steps(sc0.step, dur)
    meas = sc0.measurement.model_dump() if sc0.measurement is not None else None
    result: dict[str, Any] = {
        "scenario": sc0.name,
        "scenario_path": str(scenario_path),
        "step_s": sc0.step,
        "duration_s": sc0.duration if duration is None else duration,
        "measurement": meas,
        "definitions": DEFINITIONS,
        "laws": {},
    }
    recs = {}
    total = n * len(laws)
    with progress_bar("fleet compare", total, total * len(sc0.robots)) as prog:
        for i, law in enumerate(laws):
            sc = with_law(sc0, law)
            d = out_dir(out / law)
            path = d / "run.mcap"
            meta = record.sim_metadata("fleet compare", sc, scenario_path, duration, law=law)
            mem = MemorySink(str(path), meta)  # the file's values, without reading it back

            def step(k: int, _n: int, base: int = i * n) -> None:
                if prog is not None:
                    prog(base + k, total)

            with record.McapWriter(path, metadata=meta) as w:
                sim.Simulator(sc).run(
                    duration=duration, sink=Tee(record.SimSink(w), mem), progress=step if prog else None
                )
            rec = mem.recording()
            fm, overall = run_metrics(rec, sc)
            result["laws"][law] = {"recording": f"{law}/run.mcap", "min_inter_robot_dist": overall, "followers": fm}
            recs[law] = rec
    text = json.dumps(finite_or_none(result), indent=2, allow_nan=False, default=_json_default)
    (out / "compare.json").write_text(text + "\n")
    if figures:
        plot_compare(recs, sc0, out / "compare.png")
    return result


def finite_or_none(o: Any) -> Any:
    """JSON has no inf or NaN: a metric that is not finite (a run that blew up) is written as null."""
    if isinstance(o, dict):
        return {k: finite_or_none(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [finite_or_none(v) for v in o]
    if isinstance(o, float | np.floating) and not math.isfinite(o):
        return None
    return o


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(type(o).__name__)


def compare_rows(result: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    headers = [
        "law",
        "follower",
        "tail err [m]",
        "RMS err [m]",
        "conv [s]",
        "peak |v|",
        "peak |w|",
        "chatter [1/s]",
        "min dist [m]",
        "flags",
    ]
    rows = []
    for law, lr in result["laws"].items():
        for name, m in lr["followers"].items():
            conv = "never" if m["conv_time"] is None else f"{m['conv_time']:.1f}"
            flags = ", ".join(f"{k} {v}" for k, v in m["flags"].items()) or "-"
            rows.append(
                [
                    law,
                    name,
                    f"{m['tail_err']:.4g}",
                    f"{m['rms_err']:.3g}",
                    conv,
                    f"{m['peak_v']:.2f}",
                    f"{m['peak_w']:.2f}",
                    f"{m['chatter']:.1f}",
                    f"{m['min_dist']:.2f}",
                    flags,
                ]
            )
    return headers, rows


def plot_compare(recs: dict[str, Any], sc: Scenario, path: Path) -> None:
    """One figure: slot error against time (log scale) and the trajectories, every law overlaid."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a0, a1) = plt.subplots(2, 1, figsize=(8, 10), gridspec_kw={"height_ratios": [1, 1.3]})
    styles = ["-", "--", ":", "-."]
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    roots = [r.name for r in sc.robots if r.leader is None]
    for i, (law, rec) in enumerate(recs.items()):
        col = colours[i % len(colours)]
        for j, r in enumerate(x for x in sc.robots if x.leader is not None):
            if r.name not in rec.poses:
                continue
            pf = pose_formation(rec, sc, r.name)
            dist = np.maximum(np.hypot(pf["ex"], pf["ey"]), 1e-12)
            s = report._decimate(dist.size)
            a0.semilogy(pf["t"][s], dist[s], styles[j % 4], color=col, lw=1, label=f"{law}: {r.name}")
            p = rec.poses[r.name]
            a1.plot(p["x"], p["y"], styles[j % 4], color=col, lw=1, label=f"{law}: {r.name}" if j == 0 else None)
        if i == 0:
            for name in roots:
                p = rec.poses[name]
                a1.plot(p["x"], p["y"], "-", color="k", lw=1.5, label=f"{name} (root)")
    a0.axhline(CONV_TOL_M, color="grey", lw=0.8, ls="--")
    a0.set_xlabel("t [s]")
    a0.set_ylabel("slot error |e| [m] (from poses)")
    a0.grid(alpha=0.3, which="both")
    a0.legend(fontsize=7, ncol=2)
    a0.set_title(f"{sc.name}: every law on the same scenario")
    a1.set_aspect("equal", adjustable="datalim")
    a1.set_xlabel("x [m, east]")
    a1.set_ylabel("y [m, north]")
    a1.grid(alpha=0.3)
    a1.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def cmd_compare(args: argparse.Namespace) -> int:
    try:
        laws = _parse_laws(args.laws)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.duration is not None and not args.duration > 0:
        print(f"error: --duration must be > 0, got {args.duration}", file=sys.stderr)
        return 2
    out = Path(args.out)
    result = run_compare(args.scenario, laws, out, args.duration, figures=not args.no_figures)
    from fleet.table import print_table

    headers, rows = compare_rows(result)
    print_table(headers, rows, title=f"{result['scenario']}: {', '.join(laws)}")
    print(f"wrote {out / 'compare.json'}" + ("" if args.no_figures else f", {out / 'compare.png'}"))
    return 0


# --------------------------------------------------------------------------- sweep


def _range(text: str, flag: str) -> tuple[float, float]:
    from fleet.scenario import _number

    parts = text.split(",")
    if len(parts) != 2:
        raise ValueError(f"{flag}: want LOW,HIGH, got {text!r}")
    return (float(_number(parts[0])), float(_number(parts[1])))


def sweep_cfg(sc: Scenario, args: argparse.Namespace) -> SweepCfg:
    """The scenario's sweep section (or defaults), with command-line flags on top."""
    base = (sc.sweep or SweepCfg()).model_dump()
    for flag, key in (("lx", "lx"), ("ly", "ly"), ("e_theta", "e_theta")):
        val = getattr(args, flag)
        if val is not None:
            base[key] = _range(val, "--" + flag.replace("_", "-"))
    if args.seed is not None:
        base["seed"] = args.seed
    if args.tol is not None:
        base["tol"] = args.tol
    return SweepCfg.model_validate(base)


def run_sweep(
    scenario_path: str,
    samples: int,
    out: Path,
    law: str | None = None,
    cfg: SweepCfg | None = None,
    duration: float | None = None,
    step: float | None = None,
    figures: bool = True,
) -> dict[str, Any]:
    """Run the batch engine; write sweep.json, sweep.npz, worst.yaml and sweep_hist.png; return the JSON dict."""
    import yaml

    from fleet import batch
    from fleet.cliutil import CliError, out_dir, progress_bar
    from fleet.scenario import MAX_DURATION, MIN_STEP, check_duration, check_steps

    sc = load(scenario_path)
    if sc.measurement is not None and sc.measurement.active:
        raise ScenarioError(
            scenario_path,
            "fleet sweep does not model measurement noise, delay or drops; use fleet compare, or remove it",
            "measurement",
        )
    if all(r.leader is None for r in sc.robots):
        raise ScenarioError(scenario_path, "nothing to sweep: the scenario has no followers", "robots")
    if law is not None:
        sc = with_law(sc, law)
    if step is not None:
        if not (math.isfinite(step) and MIN_STEP <= step <= MAX_DURATION):
            raise CliError(f"--step: want a finite step in [{MIN_STEP:g}, {MAX_DURATION:g}] s, got {step}")
        sc = sc.model_copy(update={"step": step})
    dur = check_duration(sc, scenario_path, duration)
    try:
        steps = check_steps(sc.step, dur)
    except ValueError as e:
        raise ScenarioError(scenario_path, str(e), "--step" if step is not None else "duration") from None
    path_frame = [r.name for r in sc.robots if r.leader is not None and sc.formation_of(r.name).frame == "path"]
    if sc.changes:
        raise ScenarioError(
            scenario_path,
            "fleet sweep does not run formation changes (its batch engine keeps the first tree): use fleet sim",
            "changes",
        )
    if path_frame:
        raise ScenarioError(
            scenario_path,
            f"fleet sweep does not run formation.frame: path (its batch engine keeps no trail per sample; "
            f"{path_frame[0]} has it): use fleet sim or fleet compare",
            "formation.frame",
        )
    with_dyn = [r.name for r in sc.robots if sc.dynamics_of(r.name) is not None]
    if with_dyn:
        raise ScenarioError(
            scenario_path,
            f"fleet sweep does not run a rover response model (its batch engine drives ideal unicycles; "
            f"{with_dyn[0]} has one): use fleet sim or fleet compare",
            "dynamics",
        )
    if samples * len(sc.robots) * steps > MAX_SWEEP_WORK:
        raise CliError(
            f"--samples {samples}: {samples} samples x {len(sc.robots)} robots x {steps} steps is more than the "
            f"{MAX_SWEEP_WORK:.0e} robot-steps a sweep takes on (fewer samples or a shorter duration)"
        )
    out = out_dir(out)
    cfg = cfg or sc.sweep or SweepCfg()
    ic = batch.sample_initial(sc, samples, cfg)
    t0 = time.perf_counter()
    with progress_bar(
        f"fleet sweep: {samples} samples", samples * (steps + 1), samples * len(sc.robots) * steps
    ) as prog:
        res = batch.run(sc, ic, duration=duration, progress=prog)
    elapsed = time.perf_counter() - t0
    fol = res.followers
    tails = np.stack([f.tail_err for f in fol.values()])  # (followers, N)
    worst_per_sample = tails.max(axis=0)
    ok = worst_per_sample < cfg.tol
    worst = int(np.argmax(worst_per_sample))
    laws_used = sorted({sc.control_of(n).law for n in fol})
    summary: dict[str, Any] = {
        "scenario": sc.name,
        "scenario_path": str(scenario_path),
        "laws": laws_used,
        "samples": samples,
        "step_s": sc.step,
        "duration_s": res.steps * sc.step,
        "ranges": {"lx": list(cfg.lx), "ly": list(cfg.ly), "e_theta": list(cfg.e_theta)},
        "seed": cfg.seed,
        "tol_m": cfg.tol,
        "converged_frac": float(ok.mean()),
        "converged_definition": f"every follower's tail error (mean slot error over the last {TAIL_FRAC:.0%}) < tol",
        "worst": {
            "sample": worst,
            "tail_err": float(worst_per_sample[worst]),
            "initial": {
                n: {k: float(a[worst]) for k, a in zip(("lx", "ly", "e_theta"), ic.rel[n], strict=True)} for n in ic.rel
            },
            "scenario": "worst.yaml",
        },
        "followers": {},
        "elapsed_s": elapsed,
        "robot_steps_per_s": samples * len(sc.robots) * res.steps / elapsed,
        "follower_steps_per_s": samples * len(fol) * res.steps / elapsed,
    }
    for name, f in fol.items():
        conv = f.conv_time[~np.isnan(f.conv_time)]
        summary["followers"][name] = {
            "converged_frac": float((f.tail_err < cfg.tol).mean()),
            "tail_err": {
                q: float(np.quantile(f.tail_err, p)) for q, p in (("median", 0.5), ("p95", 0.95), ("max", 1.0))
            },
            "rms_err_median": float(np.median(f.rms_err)),
            "conv_time_median": float(np.median(conv)) if conv.size else None,
            "never_within_tol_frac": float(np.isnan(f.conv_time).mean()),
            "peak_v_max": float(f.peak_v.max()),
            "peak_w_max": float(f.peak_w.max()),
            "min_gap_min": float(f.min_gap.min()),
            "flag_frac_mean": float(f.flag_frac.mean()),
        }
    (out / "sweep.json").write_text(json.dumps(finite_or_none(summary), indent=2, allow_nan=False) + "\n")
    arrays: dict[str, np.ndarray] = {}
    for name, f in fol.items():
        lx, ly, eth = ic.rel[name]
        arrays.update({f"{name}.lx0": lx, f"{name}.ly0": ly, f"{name}.e_theta0": eth})
        for key in ("final_err", "tail_err", "rms_err", "conv_time", "peak_v", "peak_w", "min_gap", "flag_frac"):
            arrays[f"{name}.{key}"] = getattr(f, key)
    np.savez_compressed(out / "sweep.npz", **arrays)  # type: ignore[arg-type]  # numpy's stub types **kwds as bool
    wsc = batch.scenario_for_sample(sc, ic, worst)
    if duration is not None:
        wsc = wsc.model_copy(update={"duration": duration})
    wsc = wsc.model_copy(update={"sweep": None, "name": f"{sc.name}-worst-{worst}"})
    head = f"# fleet sweep: worst of {samples} samples (sample {worst}) of {scenario_path}\n"
    (out / "worst.yaml").write_text(
        head + yaml.safe_dump(wsc.model_dump(mode="json", exclude_none=True), sort_keys=False)
    )
    if figures:
        plot_sweep(summary, res, cfg.tol, out / "sweep_hist.png")
    return summary


def plot_sweep(summary: dict[str, Any], res: Any, tol: float, path: Path) -> None:
    """Histogram of tail errors (log bins) per follower, and the first follower's starts coloured by outcome."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a0, a1) = plt.subplots(1, 2, figsize=(12, 4.8))
    all_t = np.concatenate([f.tail_err for f in res.followers.values()])
    lo = max(float(all_t.min()), 1e-15)
    hi = max(float(all_t.max()), lo * 10)
    bins = np.logspace(math.log10(lo), math.log10(hi) + 1e-9, 50)
    for name, f in res.followers.items():
        a0.hist(np.maximum(f.tail_err, lo), bins=bins, histtype="step", label=name)
    a0.axvline(tol, color="k", ls="--", lw=1, label=f"tol {tol} m")
    a0.set_xscale("log")
    a0.set_xlabel("tail error [m]")
    a0.set_ylabel("samples")
    a0.legend(fontsize=8)
    a0.set_title(f"{summary['scenario']} ({', '.join(summary['laws'])}): {summary['converged_frac']:.1%} converge")
    first = next(iter(res.followers))
    lx, ly, _ = res.ic.rel[first]
    good = res.followers[first].tail_err < tol
    # The rarer outcome is drawn last, on top, so it stays visible.
    layers = [(~good, "tab:red", "not converged"), (good, "tab:green", "converged")]
    if good.mean() > 0.5:
        layers.reverse()
    for sel, col, lab in layers:
        a1.scatter(lx[sel], ly[sel], s=4, c=col, label=f"{lab} ({int(sel.sum())})")
    a1.set_xlabel(f"{first}: l_x at t = 0 [m]")
    a1.set_ylabel("l_y at t = 0 [m]")
    a1.set_aspect("equal", adjustable="datalim")
    a1.legend(fontsize=8)
    a1.set_title(f"{summary['samples']} random starts")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def cmd_sweep(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    if not 1 <= args.samples <= MAX_SAMPLES:
        print(f"error: --samples must be in 1..{MAX_SAMPLES}, got {args.samples}", file=sys.stderr)
        return 2
    for flag in ("duration", "step"):
        val = getattr(args, flag)
        if val is not None and not val > 0:
            print(f"error: --{flag} must be > 0, got {val}", file=sys.stderr)
            return 2
    if args.law is not None and args.law not in LAW_NAMES:
        print(f"error: --law: unknown law {args.law!r}; choose from {', '.join(LAW_NAMES)}", file=sys.stderr)
        return 2
    sc = load(args.scenario)
    try:
        cfg = sweep_cfg(sc, args)
    except (ValueError, ValidationError) as e:
        msg = e.errors()[0]["msg"] if isinstance(e, ValidationError) else str(e)
        print(f"error: {msg}", file=sys.stderr)
        return 2
    out = Path(args.out)
    s = run_sweep(args.scenario, args.samples, out, args.law, cfg, args.duration, args.step, not args.no_figures)
    w = s["worst"]
    print(
        f"{s['scenario']} ({', '.join(s['laws'])}), {s['samples']} samples, {s['duration_s']:g} s at {s['step_s']:g} s: "
        f"{s['converged_frac']:.2%} converge (tail error < {s['tol_m']} m)"
    )
    for name, f in s["followers"].items():
        te = f["tail_err"]
        print(
            f"  {name}: {f['converged_frac']:.2%} converge; tail error median {te['median']:.3g} m, p95 {te['p95']:.3g} m, max {te['max']:.3g} m"
        )
    print(f"  worst: sample {w['sample']}, tail error {w['tail_err']:.3g} m, starts {w['initial']}")
    print(f"  {s['robot_steps_per_s']:.3g} robot-steps/s ({s['elapsed_s']:.2f} s)")
    print(
        f"wrote {out / 'sweep.json'}, {out / 'sweep.npz'}, {out / 'worst.yaml'}"
        + ("" if args.no_figures else f", {out / 'sweep_hist.png'}")
    )
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "compare", help="run a scenario once per law; write DIR/<law>/run.mcap, compare.json, compare.png"
    )
    p.add_argument("scenario")
    p.add_argument("--laws", default=",".join(LAW_NAMES), help=f"comma-separated laws (default: {','.join(LAW_NAMES)})")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--duration", type=float, default=None, help="override the scenario's duration [s]")
    p.add_argument("--no-figures", action="store_true", help="skip compare.png")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser(
        "sweep", help="N random starts at once (vectorized); fraction that converge, worst case, histogram"
    )
    p.add_argument("scenario")
    p.add_argument("--samples", type=int, required=True, help="number of random starts")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--law", default=None, help="run every follower with this law (default: the scenario's)")
    p.add_argument(
        "--lx", default=None, help="range of l_x at t = 0, LOW,HIGH [m] (default: scenario sweep.lx or -3,3)"
    )
    p.add_argument(
        "--ly", default=None, help="range of l_y at t = 0, LOW,HIGH [m] (default: scenario sweep.ly or -3,3)"
    )
    p.add_argument(
        "--e-theta",
        dest="e_theta",
        default=None,
        help="range of e_theta at t = 0, LOW,HIGH [rad] (default -pi,pi; write --e-theta=-1,1 for a negative LOW)",
    )
    p.add_argument("--seed", type=int, default=None, help="seed of the starts (default: scenario sweep.seed or 0)")
    p.add_argument("--tol", type=float, default=None, help="convergence tolerance on the tail error [m] (default 0.05)")
    p.add_argument("--duration", type=float, default=None, help="override the scenario's duration [s]")
    p.add_argument("--step", type=float, default=None, help="override the scenario's step [s]")
    p.add_argument("--no-figures", action="store_true", help="skip sweep_hist.png")
    p.set_defaults(func=cmd_sweep)
