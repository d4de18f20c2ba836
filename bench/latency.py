"""Leader pose -> the follower's cmd_vel, the fleet beside a bare zenoh-python relay of the same shape, in one run.

Each round runs, one after the other in an alternating order (so a change of the machine's
load falls on both):

- ``fleet``: `fleet up configs/chain5.yaml` (control at 50 Hz, 4 followers), its router on a
  known port, with an outside probe (its own process and Zenoh session, a peer of that router)
  subscribed to ``<ns>/*/cmd_vel``;
- ``bare``: a bare relay of the same shape: a Zenoh router, a publisher of poses at 50 Hz (the
  "robot", which also receives the commands), a process that answers each pose in its
  subscriber callback with a command carrying the pose's stamp (the "follower"), and the same
  outside probe.  The payloads are the fleet's (``fleet.messages``), so the bytes are alike;
- ``bare_chain`` (``--bare-chain``): bare processes in the scenario's shape: a router, per robot a
  process that answers each command with its pose and a controller (the root's on a 50 Hz timer,
  a follower's answering its leader's poses), a subscriber in the recorder's place, the same
  probe; what the shape itself costs (eleven processes, a chain of hops), without the fleet's work;
- ``bare_traffic`` (``--bare-traffic``): as ``bare_chain`` with the rest of the fleet's messages
  (beacons at 10 Hz read by every controller, each controller's own pose read at its tick, a
  formation record after each command, statuses at 5 Hz): what the traffic costs, still without
  the fleet's work (no law, no safety filter, no checks of what is received).

A sample is a command's ``src_stamp_ns`` (the stamp of the pose it answers) against its
receipt, for the first command that answers each pose: at the outside probe, and at the robot
(the fleet's ``sim_robot`` stats; the bare publisher's own callback).  All processes are on one
host and share its clock.  The first second after the first command is dropped.  Prints, per
round, each and the ratios fleet / bare (and fleet / bare_chain, bare_chain / bare, ...) at p50
and p99 with the load average, then the medians over the rounds; one JSON line last.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from _common import REPO, machine, pct

HERE = Path(__file__).resolve()


# --------------------------------------------------------------------------- the processes of the bare relay
# Run as `python bench/latency.py --role ROLE ...`; each opens its own Zenoh session.


def _session(mode: str, connect: str | None, listen: str | None):
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps([connect]))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps([listen]))
    return zenoh.open(conf)


def _role_router(a: argparse.Namespace) -> None:
    with _session("router", None, a.endpoint):
        time.sleep(a.duration)


def _role_relay(a: argparse.Namespace) -> None:
    """The follower of the bare relay: answers each pose in its subscriber callback."""
    import orjson

    from fleet import messages

    with _session("peer", a.endpoint, None) as s:
        pub = s.declare_publisher("bare/f1/cmd_vel", express=True)
        seq = [0]

        def on_pose(sample) -> None:
            src = orjson.loads(sample.payload.to_bytes())["stamp_ns"]
            pub.put(messages.encode_cmd(0.1, 0.0, time.time_ns(), src, seq[0]))
            seq[0] += 1

        sub = s.declare_subscriber("bare/leader/pose", on_pose)
        time.sleep(a.duration)
        sub.undeclare()


def _role_pub(a: argparse.Namespace) -> None:
    """The robot of the bare relay: a pose at ``--rate`` Hz; receives the commands (latency at the robot)."""
    import orjson

    from fleet import messages

    lat: list[float] = []
    with _session("peer", a.endpoint, None) as s:

        def on_cmd(sample) -> None:
            now = time.time_ns()
            src = orjson.loads(sample.payload.to_bytes())["src_stamp_ns"]
            lat.append((now - src) * 1e-6)

        sub = s.declare_subscriber("bare/f1/cmd_vel", on_cmd)
        pub = s.declare_publisher("bare/leader/pose", express=True)
        period = 1.0 / a.rate
        t0 = time.time() + 0.5
        k = 0
        end = t0 + a.duration - 1.0
        while True:
            due = t0 + k * period
            if due > end:
                break
            dt = due - time.time()
            if dt > 0:
                time.sleep(dt)
            now = time.time_ns()
            pub.put(messages.encode_pose_stamped(k * period, 0.0, 0.0, 0.0, 0.1, 0.0, now, k))
            k += 1
        time.sleep(0.2)
        sub.undeclare()
    Path(a.out).write_text(json.dumps({"latency_ms": lat}))


def _role_chain(a: argparse.Namespace) -> None:
    """A process of the bare chain (``--kind``, ``--name``, ``--leader``): a robot answers each command with its
    pose, the root's controller commands at ``--rate`` Hz, a follower answers each pose of its leader with a
    command carrying the pose's stamp, the sink (the recorder's place) takes the poses and formation records;
    the answers in the subscriber callbacks, nothing else.  ``--traffic`` adds the rest of the fleet's messages,
    without its work: each robot's beacon at 10 Hz (``fleet.neighbour_rate_hz``'s default) read by every
    controller, a controller's own robot's pose read at its tick, its formation record (a payload of a real
    one's size) after the command, and a status at 5 Hz read by its followers."""
    import orjson
    import zenoh

    from fleet import messages

    ns, me, traffic = a.ns, a.name, a.traffic
    pose0 = messages.encode_pose_stamped(0.0, 1.234567, -2.345678, 0.123456, 0.2, 0.01, time.time_ns(), 1)
    record = b'{"v_schema":1,' + b'"x":0.123456789,' * 38 + b'"seq":1}'  # about a formation record's 640 bytes
    status = b'{"v_schema":1,' + b'"x":0.123456789,' * 12 + b'"seq":1}'
    rings: list[Any] = []
    with _session("peer", a.endpoint, None) as s:
        seq = [0]
        subs: list[Any] = []
        if traffic and a.kind in ("follower", "root"):
            ring: Any = zenoh.handlers.RingChannel(1)
            rings.append(s.declare_subscriber(f"{ns}/{me}/pose", ring))  # its own robot's pose, read at the tick
            for other in a.others.split(","):
                if other and other != me:
                    rings.append(s.declare_subscriber(f"{ns}/{other}/beacon", zenoh.handlers.RingChannel(1)))
            st_pub = s.declare_publisher(f"{ns}/{me}/status")
            form_pub = s.declare_publisher(f"{ns}/{me}/formation")

        def after_tick(k: int) -> None:
            for r in rings:  # what the tick reads: its own pose and the neighbours' beacons, decoded
                got = r.handler.try_recv()
                if got is not None:
                    orjson.loads(got.payload.to_bytes())
            if a.kind == "follower":
                form_pub.put(record)
            if k % 10 == 0:
                st_pub.put(status)

        if a.kind == "robot":
            pub = s.declare_publisher(f"{ns}/{me}/pose", express=True)

            def on_cmd(sample) -> None:
                orjson.loads(sample.payload.to_bytes())
                pub.put(messages.encode_pose_stamped(0.0, 0.0, 0.0, 0.0, 0.1, 0.0, time.time_ns(), seq[0]))
                seq[0] += 1

            subs.append(s.declare_subscriber(f"{ns}/{me}/cmd_vel", on_cmd))
            if traffic:  # its beacon on the fleet's grid
                bpub = s.declare_publisher(f"{ns}/{me}/beacon", express=True)
                due = (time.time() // 0.1 + 1) * 0.1  # every robot's on the same 10 Hz grid, as the fleet's
                end = time.time() + a.duration
                while due < end:
                    time.sleep(max(due - time.time(), 0.0))
                    bpub.put(pose0)
                    due += 0.1
            else:
                time.sleep(a.duration)
        elif a.kind == "follower":
            pub = s.declare_publisher(f"{ns}/{me}/cmd_vel", express=True)

            def on_pose(sample) -> None:
                src = orjson.loads(sample.payload.to_bytes())["stamp_ns"]
                pub.put(messages.encode_cmd(0.1, 0.0, time.time_ns(), src, seq[0]))
                seq[0] += 1
                if traffic:
                    after_tick(seq[0])

            subs.append(s.declare_subscriber(f"{ns}/{a.leader}/pose", on_pose))
            if traffic:  # its leader's status, in a callback
                subs.append(
                    s.declare_subscriber(f"{ns}/{a.leader}/status", lambda x: orjson.loads(x.payload.to_bytes()))
                )
            time.sleep(a.duration)
        elif a.kind == "sink":  # the recorder's place: the poses and formation records, drained at 50 Hz
            fifos = [
                s.declare_subscriber(f"{ns}/*/{k}", zenoh.handlers.FifoChannel(4096)) for k in ("pose", "formation")
            ]
            subs += fifos
            kept: list[object] = []
            end = time.time() + a.duration
            while time.time() < end:
                time.sleep(0.02)
                for f in fifos:
                    while (got := f.handler.try_recv()) is not None:
                        kept.append(orjson.loads(got.payload.to_bytes()))
        else:  # the root's controller
            pub = s.declare_publisher(f"{ns}/{me}/cmd_vel", express=True)
            period, t0, k = 1.0 / a.rate, time.time() + 0.5, 0
            while (due := t0 + k * period) < t0 + a.duration - 1.0:
                if (dt := due - time.time()) > 0:
                    time.sleep(dt)
                pub.put(messages.encode_cmd(0.2, 0.0, time.time_ns(), None, k))
                if traffic:
                    after_tick(k)
                k += 1
        for x in subs + rings:
            x.undeclare()


def _role_probe(a: argparse.Namespace) -> None:
    """The outside subscriber: every command's ``src_stamp_ns`` against its receipt, the first answer to each pose."""
    import orjson

    lat: list[float] = []
    last: dict[str, int] = {}
    with _session(a.probe_mode, a.endpoint, None) as s:

        def on_cmd(sample) -> None:
            now = time.time_ns()
            try:
                src = orjson.loads(sample.payload.to_bytes()).get("src_stamp_ns")
            except orjson.JSONDecodeError:
                return
            key = str(sample.key_expr)
            if src is None or last.get(key) == src:
                return
            last[key] = src
            lat.append((now - src) * 1e-6)

        sub = s.declare_subscriber(f"{a.ns}/*/cmd_vel", on_cmd)
        time.sleep(a.duration)
        sub.undeclare()
    Path(a.out).write_text(json.dumps({"latency_ms": lat}))


# --------------------------------------------------------------------------- one round of each


def _free_port() -> int:
    sys.path.insert(0, str(REPO))
    from fleet.transport import free_port

    return free_port()


def _me(role: str, endpoint: str, duration: float, out: Path | None = None, /, **kw: object) -> list[str]:
    cmd = [sys.executable, str(HERE), "--role", role, "--endpoint", endpoint, "--duration", str(duration)]
    if out is not None:
        cmd += ["--out", str(out)]
    for k, v in kw.items():
        cmd += [f"--{k.replace('_', '-')}"] if v is True else [f"--{k.replace('_', '-')}", str(v)]
    return cmd


def _settled(xs: list[float], rate: float) -> list[float]:
    return xs[int(rate) :]  # ~1 s of samples at the rate: the start-up


def run_fleet(
    scenario: str, duration: float, probe_mode: str, work: Path, tree: Path = REPO, extra: tuple[str, ...] = ()
) -> dict:
    port = _free_port()
    ep = f"tcp/127.0.0.1:{port}"
    up = subprocess.Popen(
        [sys.executable, "-m", "fleet.cli", "up", scenario, "--duration", str(duration), "--out", str(work / "up"),
         "--stats", str(work / "stats"), "--plain", "--listen", ep, *extra],
        cwd=tree, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env={**os.environ, "PYTHONPATH": str(tree)},
    )  # fmt: skip
    time.sleep(0.3)  # the router is up before the agents are
    probe = subprocess.Popen(_me("probe", ep, duration + 8, work / "probe.json", probe_mode=probe_mode, ns="fleet"))
    _, err = up.communicate(timeout=duration + 120)
    probe.wait(timeout=duration + 60)
    stats = [json.loads(f.read_text()) for f in sorted((work / "stats").glob("*.json"))]
    robot: list[float] = []
    hop_in: list[float] = []
    react: list[float] = []
    for s in stats:
        if s["kind"] == "sim_robot":
            robot += _settled(s["latency_ms"], 50)
        elif s["kind"] == "follower":
            hop_in += _settled(s.get("hop_in_ms", []), 50)
            react += _settled(s.get("react_ms", []), 50)
    outside = json.loads((work / "probe.json").read_text())["latency_ms"] if (work / "probe.json").exists() else []
    return {"outside": outside[50 * 4 :], "robot": robot, "fleet_up_exit": up.returncode, "hop_in": hop_in, "react": react,
            "err": err.decode(errors="replace")[-300:] if up.returncode else ""}  # fmt: skip


def _router_and_probe(duration: float, probe_mode: str, out: Path, ns: str) -> tuple[str, list[subprocess.Popen]]:
    """A bare router on a free port and the outside probe on ``<ns>/*/cmd_vel``, writing to ``out``: (endpoint,
    the two processes)."""
    ep = f"tcp/127.0.0.1:{_free_port()}"
    procs = [subprocess.Popen(_me("router", ep, duration + 6))]
    time.sleep(0.3)
    procs.append(subprocess.Popen(_me("probe", ep, duration + 4, out, probe_mode=probe_mode, ns=ns)))
    return ep, procs


def run_bare(duration: float, rate: float, probe_mode: str, work: Path) -> dict:
    ep, procs = _router_and_probe(duration, probe_mode, work / "bprobe.json", "bare")
    procs.append(subprocess.Popen(_me("relay", ep, duration + 3)))
    time.sleep(1.0)  # everyone connected before the first pose
    procs.append(subprocess.Popen(_me("pub", ep, duration, work / "bpub.json", rate=rate)))
    for p in reversed(procs):
        p.wait(timeout=duration + 60)
    outside = json.loads((work / "bprobe.json").read_text())["latency_ms"]
    robot = json.loads((work / "bpub.json").read_text())["latency_ms"]
    return {"outside": _settled(outside, rate), "robot": _settled(robot, rate)}


def run_bare_chain(
    scenario: str, duration: float, rate: float, probe_mode: str, work: Path, sink: bool, traffic: bool = False
) -> dict:
    """The bare chain of the scenario's shape: a router, per robot a process that answers its commands with poses
    and a controller (the root's on a timer, a follower's answering its leader's poses), a subscriber to the
    poses and formation records in the recorder's place (``sink``), and the outside probe; no law, no checks.
    ``traffic``: the fleet's other messages too (``_role_chain``)."""
    sys.path.insert(0, str(REPO))
    from fleet import scenario as fleet_scenario

    sc = fleet_scenario.load(scenario)
    ep, procs = _router_and_probe(duration, probe_mode, work / "cprobe.json", "bchain")
    kw: dict[str, object] = {"traffic": True} if traffic else {}
    kw["others"] = ",".join(r.name for r in sc.robots)
    if sink:
        procs.append(subprocess.Popen(_me("chain", ep, duration + 3, ns="bchain", name="sink", kind="sink", **kw)))
    for r in sc.robots:
        procs.append(subprocess.Popen(_me("chain", ep, duration + 3, ns="bchain", name=r.name, kind="robot", **kw)))
        if r.leader is not None:
            procs.append(
                subprocess.Popen(
                    _me("chain", ep, duration + 3, ns="bchain", name=r.name, kind="follower", leader=r.leader, **kw)
                )
            )
    time.sleep(1.5)  # everyone connected before the first command
    roots = [r.name for r in sc.robots if r.leader is None]
    procs += [
        subprocess.Popen(_me("chain", ep, duration, ns="bchain", name=n, kind="root", rate=rate, **kw)) for n in roots
    ]
    for p in reversed(procs):
        p.wait(timeout=duration + 60)
    outside = json.loads((work / "cprobe.json").read_text())["latency_ms"]
    followers = sum(r.leader is not None for r in sc.robots)
    return {"outside": outside[int(rate) * followers :], "robot": []}  # ~1 s of every follower's: the start-up


def _fig(xs: list[float]) -> dict[str, float]:
    return {"p50_ms": round(pct(xs, 50), 3), "p99_ms": round(pct(xs, 99), 3), "n": len(xs)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument(
        "--role", choices=("router", "relay", "pub", "probe", "chain"), default=None, help=argparse.SUPPRESS
    )
    ap.add_argument("--name", default="", help=argparse.SUPPRESS)
    ap.add_argument("--leader", default="", help=argparse.SUPPRESS)
    ap.add_argument("--kind", default="", help=argparse.SUPPRESS)
    ap.add_argument("--others", default="", help=argparse.SUPPRESS)
    ap.add_argument("--traffic", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--ns", default="fleet", help=argparse.SUPPRESS)
    ap.add_argument("--rate", type=float, default=50.0, help="the bare relay's pose rate [Hz] (chain5's: 50)")
    ap.add_argument("--duration", type=float, default=20.0, help="each run [s]")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of (fleet, bare), alternating which goes first")
    ap.add_argument("--probe-mode", choices=("peer", "client"), default="peer", help="the outside probe's Zenoh mode")
    ap.add_argument("--scenario", default=str(REPO / "configs" / "chain5.yaml"))
    ap.add_argument("--no-bare", action="store_true", help="the fleet only (no baseline)")
    ap.add_argument("--no-recorder", action="store_true", help="`fleet up --no-recorder` (what recording costs)")
    ap.add_argument(
        "--bare-chain",
        action="store_true",
        help="also the bare chain of the scenario's shape (every robot and controller a bare process): what the "
        "shape costs, beside what the project's processes cost",
    )
    ap.add_argument(
        "--bare-traffic",
        action="store_true",
        help="also the bare chain with the fleet's other messages (beacons, own poses, formation records, "
        "statuses) and none of its work: what that traffic costs",
    )
    ap.add_argument(
        "--before", default=None, help="an older build's tree: its fleet runs too (`before`), in the same rotation"
    )
    a = ap.parse_args()
    if a.role is not None:
        {"router": _role_router, "relay": _role_relay, "pub": _role_pub, "probe": _role_probe, "chain": _role_chain}[
            a.role
        ](a)
        return
    rounds = []
    for i in range(a.rounds):
        work = Path(tempfile.mkdtemp(prefix=f"fleet-lat{i}-"))
        kinds = (
            ["fleet"]
            + (["before"] if a.before else [])
            + ([] if a.no_bare else ["bare"])
            + (["bare_chain"] if a.bare_chain else [])
            + (["bare_traffic"] if a.bare_traffic else [])
        )
        order = kinds[i % len(kinds) :] + kinds[: i % len(kinds)]  # rotated each round
        r: dict[str, object] = {"round": i}
        for what in order:
            load = os.getloadavg()[0]
            wdir = work / what
            wdir.mkdir()
            if what == "bare":
                got = run_bare(a.duration, a.rate, a.probe_mode, wdir)
            elif what in ("bare_chain", "bare_traffic"):
                got = run_bare_chain(
                    a.scenario, a.duration, a.rate, a.probe_mode, wdir, not a.no_recorder, what == "bare_traffic"
                )
            else:
                tree = Path(a.before).resolve() if what == "before" else REPO
                scn = str(tree / Path(a.scenario).resolve().relative_to(REPO)) if what == "before" else a.scenario
                got = run_fleet(scn, a.duration, a.probe_mode, wdir, tree, ("--no-recorder",) if a.no_recorder else ())
            r[what] = {"outside": _fig(got["outside"]), "robot": _fig(got["robot"]), "load1": round(load, 2)}
            if what not in ("bare", "bare_chain", "bare_traffic"):
                r[what]["fleet_up_exit"] = got["fleet_up_exit"]  # type: ignore[index]
                r[what]["pose_to_callback"] = _fig(got["hop_in"])  # type: ignore[index]
                r[what]["callback_to_put"] = _fig(got["react"])  # type: ignore[index]
        if "bare" in r:
            f, b = r["fleet"], r["bare"]
            r["ratio"] = {
                at: {q: round(f[at][q] / b[at][q], 2) for q in ("p50_ms", "p99_ms")}  # type: ignore[index]
                for at in ("outside", "robot")
            }
            if "before" in r:
                o = r["before"]
                r["ratio_before"] = {
                    at: {q: round(o[at][q] / b[at][q], 2) for q in ("p50_ms", "p99_ms")}  # type: ignore[index]
                    for at in ("outside", "robot")
                }
        for x in ("bare_chain", "bare_traffic"):  # the fleet against the bare processes of its shape (outside)
            if x in r:
                f, c = r["fleet"], r[x]
                r[f"fleet/{x}"] = {q: round(f["outside"][q] / c["outside"][q], 2) for q in ("p50_ms", "p99_ms")}  # type: ignore[index]
                if "bare" in r:
                    r[f"{x}/bare"] = {
                        q: round(c["outside"][q] / r["bare"]["outside"][q], 2)  # type: ignore[index]
                        for q in ("p50_ms", "p99_ms")
                    }
        rounds.append(r)
        print(json.dumps(r), flush=True)

    def med(what: str, at: str, q: str) -> float | None:
        xs = [r[what][at][q] for r in rounds if what in r]  # type: ignore[index]
        return round(statistics.median(xs), 3) if xs else None

    summary: dict[str, object] = {
        w: {at: {q: med(w, at, q) for q in ("p50_ms", "p99_ms")} for at in ("outside", "robot")}
        for w in ("fleet", "before", "bare", "bare_chain", "bare_traffic")
        if not (w == "bare" and a.no_bare)
        and not (w == "before" and not a.before)
        and not (w == "bare_chain" and not a.bare_chain)
        and not (w == "bare_traffic" and not a.bare_traffic)
    }
    if not a.no_bare and rounds:
        for w in ("fleet", "before") if a.before else ("fleet",):
            summary[f"{w}/bare"] = {  # the median over the rounds of each round's ratio (the same load)
                at: {
                    q: round(statistics.median(r[w][at][q] / r["bare"][at][q] for r in rounds), 2)  # type: ignore[index]
                    for q in ("p50_ms", "p99_ms")
                }
                for at in ("outside", "robot")
            }
    for x in ("bare_chain", "bare_traffic"):
        for w, base in (("fleet", x), (x, "bare")):
            if not rounds or x not in rounds[0] or base not in rounds[0]:
                continue
            summary[f"{w}/{base}"] = {
                "outside": {
                    q: round(statistics.median(r[w]["outside"][q] / r[base]["outside"][q] for r in rounds), 2)  # type: ignore[index]
                    for q in ("p50_ms", "p99_ms")
                }
            }
    for w, d in summary.items():
        assert isinstance(d, dict)
        print(f"{w}: " + "; ".join(f"{at} p50 {v['p50_ms']} p99 {v['p99_ms']}" for at, v in d.items()))
    print(json.dumps({**summary, "rounds": len(rounds), "duration_s": a.duration,
                      "scenario": a.scenario.rsplit("/", 1)[-1], "load1_end": round(os.getloadavg()[0], 2),
                      "machine": machine()}))  # fmt: skip


if __name__ == "__main__":
    threading.current_thread().name = "latency"
    main()
