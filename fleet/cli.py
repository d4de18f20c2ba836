"""`fleet ...`: the command line.

Each subcommand lives in a module exposing ``add_parser(subparsers)`` (which sets
``func`` on its parser); ``SUBCOMMANDS`` lists them.  A bad scenario file ends the
program with status 2 and one line naming the file, the field and the reason; so does a
bad option (``CliError``).  Long runs show a progress bar on a terminal.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from pathlib import Path

from fleet.cliutil import CliError, out_dir, progress_bar

# Modules that add subcommands; each has add_parser(subparsers).
SUBCOMMANDS = ["fleet.cli", "fleet.up", "fleet.compare", "fleet.repair", "fleet.keys"]


def _load(path: str):
    from fleet import scenario

    return scenario.load(path)


def cmd_check(args: argparse.Namespace) -> int:
    from fleet import formation

    sc = _load(args.scenario)
    labels = {}
    for r in sc.robots:
        if r.leader is None:
            m = r.motion
            labels[r.name] = f"(root; motion: {m.kind if m else 'stands still'})"
        else:
            o = r.offset
            assert o is not None
            ctl = sc.control_of(r.name)
            rate = f", phi' {o.phi_rate:g} rad/s" if o.phi_rate else ""
            law = f"{ctl.law}, beta {ctl.beta.kind}" if ctl.law == "li_xiao" else ctl.law
            labels[r.name] = f"(l^d {o.l:g} m, phi^d {o.phi:.4g} rad{rate}; {law})"
        if sc.backend_of(r.name) == "mavlink":
            labels[r.name] += f" [rover {sc.mavlink_of(r.name).url}]"
        d = sc.dynamics_of(r.name)
        if d is not None:
            labels[r.name] += (
                f" [response: dead time {d.dead_time:g} s, tau_v {d.tau_v:g} s, tau_w {d.tau_w:g} s, "
                f"a_max {d.a_max if d.a_max is not None else '-'}, alpha_max {d.alpha_max if d.alpha_max is not None else '-'}]"
            )
    print(
        f"{args.scenario}: valid scenario {sc.name!r}: {len(sc.robots)} robots, step {sc.step:g} s, duration {sc.duration:g} s"
    )
    print(formation.tree_text(sc.leaders, labels))
    return 0


def run_sim(scenario_path: str, out: Path, duration: float | None = None, figures: bool = True, quiet: bool = False):
    """Run ``fleet sim``: returns (SimResult, list of report.Metrics).

    Metrics and figures come from the records kept in memory beside the file (the same values:
    a test reads the file back), since reading the MCAP back costs more than simulating."""
    from fleet import record, report, sim
    from fleet.record_memory import MemorySink, Tee
    from fleet.scenario import check_duration, check_sim_work, check_steps

    sc = _load(scenario_path)
    dur = check_duration(sc, scenario_path, duration)
    check_sim_work(sc, scenario_path, dur)
    out = out_dir(out)
    mcap_path = out / "run.mcap"
    meta = record.sim_metadata("fleet sim", sc, scenario_path, duration)
    mem = MemorySink(str(mcap_path), meta)
    n = check_steps(sc.step, dur)
    with (
        record.McapWriter(mcap_path, metadata=meta) as w,
        progress_bar("fleet sim", n, n * len(sc.robots)) as prog,
    ):
        res = sim.Simulator(sc).run(duration=duration, sink=Tee(record.SimSink(w), mem), progress=prog)
    rec = mem.recording()
    ms = report.metrics(rec)
    if figures:
        report.plot(rec, out)
    if not quiet:
        for m in ms:
            print(report.summary_line(m))
        print(report.approach_line(report.closest_approach(rec)))
    return res, ms


def cmd_sim(args: argparse.Namespace) -> int:
    sc = _load(args.scenario)
    if sc.mavlink_robots:
        print(
            f"fleet sim: simulating unicycles; backend mavlink of {', '.join(sc.mavlink_robots)} ignored "
            "(`fleet up` drives the rovers)"
        )
    run_sim(args.scenario, Path(args.out), args.duration, figures=not args.no_figures)
    print(f"wrote {Path(args.out) / 'run.mcap'}" + ("" if args.no_figures else " and figures"))
    return 0


def _read(path: str):
    from fleet import record

    p = Path(path)
    if not p.is_file():
        print(f"{path}: no such recording", file=sys.stderr)
        raise SystemExit(2)
    rec = record.read(p)
    if not rec.formations and not rec.poses:
        print(f"{path}: no fleet pose or formation messages in this file", file=sys.stderr)
        raise SystemExit(2)
    return rec


def cmd_report(args: argparse.Namespace) -> int:
    from fleet import report
    from fleet.table import print_table

    rec = _read(args.recording)
    if rec.truncated:
        print(f"{args.recording}: recording was cut short (not finished); reporting what was written")
    ms = report.metrics(rec)
    if not ms:
        print(f"{args.recording}: no formation records")
        return 0
    headers, rows = report.table_rows(ms)
    print_table(headers, rows, title=f"{rec.metadata.get('scenario', Path(args.recording).name)}")
    print(report.approach_line(report.closest_approach(rec)))
    for line in report.gap_lines(rec):  # an agent's death, a hole: no data, not a robot at rest
        print(line)
    for m in ms:
        if m.unreachable:
            print(f"{m.follower}: slot unreachable in {m.unreachable} records; it needs up to {m.v_slot_max:.2f} m/s")
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from fleet import report

    rec = _read(args.recording)
    if rec.truncated:
        print(f"{args.recording}: recording was cut short (not finished); plotting what was written")
    if args.out is None and args.animate is None:
        print("fleet plot: give --out DIR, --animate OUT.gif, or both", file=sys.stderr)
        return 2
    if args.animate is not None and Path(args.animate).is_dir():
        raise CliError(f"--animate {args.animate}: is a directory; want a .gif or .mp4 file name")
    if args.out is not None:
        for f in report.plot(rec, out_dir(args.out)):
            print(f"wrote {f}")
    if args.animate is not None:
        from fleet.animate import animate

        frames = 200
        try:
            with progress_bar("fleet plot --animate", frames, frames * 10_000) as prog:
                path = animate(rec, args.animate, max_frames=frames, progress=prog)
            print(f"wrote {path}")
        except ValueError as e:
            print(f"fleet plot: {e}", file=sys.stderr)
            return 2
    return 0


def cmd_identify(args: argparse.Namespace) -> int:
    """Fit the rover response model (fleet.identify) to one robot of a recording."""
    import json

    import numpy as np

    from fleet import identify

    rec = _read(args.recording)
    name = args.robot
    if name not in rec.poses:
        raise CliError(f"--robot {name}: no poses of {name!r} in {args.recording} (robots: {', '.join(rec.poses)})")
    p = rec.poses[name]
    if name in rec.formations:
        f = rec.formations[name]
        t_cmd, v_cmd, w_cmd = f["t"], f["v_cmd"], f["w_cmd"]
        ok = np.array([s == "ok" for s in f["state"]])
        source = "its formation records (v_cmd, w_cmd)"
    else:
        # A root's commands are not recorded: its motion profile from the scenario in the metadata.
        from fleet.build import build_motion
        from fleet.scenario import ScenarioError, parse

        text = rec.metadata.get("scenario_yaml")
        if not text:
            raise CliError(
                f"--robot {name}: no formation records and no scenario in the metadata to take commands from"
            )
        try:
            sc = parse(text, f"{args.recording}:scenario_yaml")
            motion = build_motion(sc.robot(name).motion)
        except (ScenarioError, KeyError) as e:
            raise CliError(f"--robot {name}: the recording's scenario gives no motion for it ({e})") from None
        t_cmd = p["t"]
        vw = np.array([motion.at(float(t)) for t in t_cmd])
        v_cmd, w_cmd = vw[:, 0], vw[:, 1]
        ok = np.ones(len(t_cmd), bool)
        source = "its motion profile in the recorded scenario (a root's commands are not recorded)"
    use = identify.scored(t_cmd, ok, p["t"])
    if args.until is not None:
        use &= p["t"] <= args.until
    try:
        fit = identify.fit(t_cmd, v_cmd, w_cmd, p["t"], p["v"], p["w"], use)
    except ValueError as e:
        raise CliError(f"{args.recording}: {name}: {e}") from None
    if args.json:
        print(json.dumps({"robot": name, "recording": args.recording, "commands": source, **fit.as_dict()}))
        return 0
    print(f"{name} in {args.recording}: {fit.v.samples} poses scored (in control), commands from {source}")
    for line in identify.table(fit):
        print(line)
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "identify", help="fit a rover response model (dynamics:) to commanded vs measured (v, w) of a recording"
    )
    p.add_argument("recording")
    p.add_argument("--robot", required=True, help="the robot whose response to fit")
    p.add_argument("--json", action="store_true", help="print the fit as one JSON object")
    p.add_argument("--until", type=float, default=None, help="score poses up to this run time [s] only")
    p.set_defaults(func=cmd_identify)

    p = sub.add_parser("check", help="validate a scenario and print its formation tree")
    p.add_argument("scenario")
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("sim", help="run a scenario in the deterministic simulator; write run.mcap and figures")
    p.add_argument("scenario")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--duration", type=float, default=None, help="override the scenario's duration [s]")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser("report", help="metrics table of a recording")
    p.add_argument("recording")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("plot", help="figures (and an animation) of a recording")
    p.add_argument("recording")
    p.add_argument("--out", default=None, help="output folder for the PNG figures")
    p.add_argument(
        "--animate", default=None, metavar="OUT.gif", help="also write an animation (.gif, or .mp4 with ffmpeg)"
    )
    p.set_defaults(func=cmd_plot)


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("fleet-formation")
    except PackageNotFoundError:
        return "unknown (not installed)"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fleet", description="Leader-follower formation control for ground robots.")
    parser.add_argument("--version", action="version", version=f"fleet {_version()}")
    sub = parser.add_subparsers(dest="command", required=True)
    for mod in SUBCOMMANDS:
        importlib.import_module(mod).add_parser(sub)
    return parser


# The agent kinds (``fleet.agents.common.KINDS``), here so that `fleet agent KIND` needs no import to know one.
AGENT_KINDS = ("sim_robot", "mavlink_bridge", "leader", "follower", "recorder", "foxglove_live")


def _agent(argv: list[str]) -> int:
    """`fleet agent KIND ...` (KIND one of ``AGENT_KINDS``) on its own parser: the full parser imports every
    subcommand's module (numpy, the report, the emulator: ~0.5 s and ~25 MB), which an agent process, one of
    the fleet's 2N+1, never uses (docs/performance.md).  Same flags, same exit statuses."""
    try:
        from fleet.agents.common import add_args, run

        p = argparse.ArgumentParser(prog="fleet agent", description="Run one agent.")
        p.add_argument("kind", choices=AGENT_KINDS)
        add_args(p)
        args = p.parse_args(argv)
        return run(args.kind, args)
    except KeyboardInterrupt:
        return 130


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["agent"] and len(argv) > 1 and argv[1] in ("mavlink-rover-emulator", "mavlink_rover_emulator"):
        from fleet.rover_emulator import run_emulator

        return run_emulator(argv[2:])  # its own flags (no scenario), parsed by the emulator
    if argv[:1] == ["agent"] and len(argv) > 1 and argv[1] in AGENT_KINDS:
        return _agent(argv[1:])
    try:
        # Imported here, inside the try: a Ctrl-C while the modules load (pydantic, numpy: a second or
        # so) ends quietly with 130, like one later; only the few light imports above are outside it.
        from fleet.scenario import ScenarioError

        args = build_parser().parse_args(argv)
        if args.command == "sim" and args.duration is not None and not args.duration > 0:
            print(f"--duration must be > 0, got {args.duration}", file=sys.stderr)
            return 2
        try:
            rc = int(args.func(args) or 0)
        except (ScenarioError, CliError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        except (RecursionError, OverflowError, MemoryError) as e:
            # A last net: an input beyond what fleet can compute with still ends in one line, not a traceback.
            print(
                f"error: {args.command}: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}",
                file=sys.stderr,
            )
            return 2
        sys.stdout.flush()  # inside the try: a closed pipe (`fleet check ... | head -1`) ends quietly
        return rc
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # The reader went away: point stdout at /dev/null so the interpreter's final flush cannot fail again.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141  # 128 + SIGPIPE, as a shell reports a process a closed pipe ended


if __name__ == "__main__":
    sys.exit(main())
