"""`fleet up` (a whole fleet, one OS process per agent) and `fleet agent` (one agent by hand).

`fleet up SCENARIO --out DIR`:

1. starts every agent with ``subprocess`` (never a fork of a process holding a Zenoh
   session), each in its own session/process group so a terminal's Ctrl-C reaches
   only `fleet up`, which then stops things in order;
2. opens an embedded Zenoh router listening on ``tcp/127.0.0.1:<free port>``
   (multicast off); every agent connects there as a peer.  With ``--secure KEYSTORE``
   (``fleet.keys``) the router listens on TLS, takes only certificates of the keystore's
   CA and enforces its access policy, and every agent is its client with its own
   certificate.  ``--zenoh-config`` (or ``$ZENOH_CONFIG``, or the scenario's) is this
   router's config file, ``--agent-zenoh-config`` the agents'; the flags go on top
   (``transport.make_config``);
3. waits for every agent's liveliness token, writes ``DIR/agents.json``, then
   publishes the run's start epoch (repeated, so late joiners get it);
4. shows live status (per follower: error, rate, state; a progress bar) and supervises
   the agents (``_Supervisor``, docs/design.md "Supervision"): a robot's agent that dies
   while the run is on is recorded (``messages.AgentEvent`` on ``<ns>/_run/agents``) and
   restarted as ``fleet.restart`` says (``fleet.supervise``), or given up on in one line;
5. at the end of the duration, on Ctrl-C or SIGTERM: the stop order (robots halt,
   controllers command zero), then SIGTERM to the robot and controller agents,
   then to the recorder, which finishes ``DIR/run.mcap``; prints `fleet report`'s table.

Exit 0 when every agent lived to the end and exited cleanly, 1 otherwise (naming
which), 2 for a bad scenario or bad flags, 3 (``EXIT_LOST_DATA``) when every agent was
fine but the recording lost data: a robot's recorded pose stream has a hole longer than
``fleet.stale_after`` (1 wins over 3; the lost-data line is printed either way), 4
(``EXIT_RESTARTED``) when an agent died mid-run and was restarted and every agent ended
well (1 wins over 4, 4 over 3).  A rover that does not answer its bridge at startup is
named with its URL as soon as the bridge gives up (its ``connect_timeout``), and fleet up
stops (exit 1).
With ``--only ROBOTS`` it starts the
agents of only those robots and waits for the others' tokens from other machines.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fleet import formation, messages, reconfig, supervise, transport
from fleet.cliutil import out_dir
from fleet.clock import SignalFlag, ns
from fleet.keys import SUPERVISOR

STARTUP_TIMEOUT_S = 60.0
START_DELAY_S = 0.3
SETTLE_S = 0.3  # after the stop order, so the recording shows the robots at rest
EXIT_LOST_DATA = 3  # every agent fine, but a robot's recorded pose stream has a hole longer than stale_after
EXIT_RESTARTED = 4  # an agent died mid-run and was restarted, and every agent ended well (1 wins, then 4, then 3)
# Agents are Zenoh peers that link to each other (gossip), so a pose reaches its follower in one hop: the lowest
# latency.  But the peers' links grow as N^2, each with its keep-alives (4 a lease each way, whatever it carries):
# 43 agents hold 903 links and 7,200 keep-alives a second, on the 2-core machine more than the poses and
# commands cost.  Beyond this many agents, fleet up makes them clients of its router: N links, one more hop
# (docs/performance.md, "Third round": the crossover measured, and what the hop costs).
MESH_MAX_AGENTS = 18
CONNECT_MARGIN_S = 3.0  # [s] past a bridge's connect_timeout (from its first "connecting") before fleet up gives up
SPAWN_MARGIN_S = 20.0  # [s] past connect_timeout from the bridge's start when it never said "connecting"


@dataclass
class Agent:
    name: str  # robot name, or "_run" for run-level agents (the recorder)
    kind: str
    proc: subprocess.Popen
    log: Path
    died: str = ""  # why, when it ended before the stop (and has not been restarted since)
    died_t: float | None = None
    cmd: list[str] = field(default_factory=list)  # how it was started (a restart starts it so again)
    restarts: int = 0  # how many times the supervisor started it again
    restart_at: float | None = None  # [s since the epoch] when the next restart is due
    deaths: list[str] = field(default_factory=list)  # every death mid-run, for the end-of-run lines
    gave_up: bool = False
    started: float = field(default_factory=time.monotonic)  # [s, monotonic] when this process was started

    @property
    def label(self) -> str:
        return self.kind if self.name == transport.RUN else f"{self.kind} {self.name}"


def _exit_parts(rc: int) -> tuple[int | None, str | None]:
    """(exit status, signal name) of ``Popen.returncode`` (negative: killed by that signal)."""
    if rc >= 0:
        return rc, None
    try:
        return None, signal.Signals(-rc).name
    except ValueError:
        return None, f"signal {-rc}"


def _exit_text(rc: int) -> str:
    code, sig = _exit_parts(rc)
    return f"exited with status {code}" if sig is None else f"killed by {sig}"


def _spawn(cmd: list[str], log: Path, append: bool = False) -> subprocess.Popen:
    """One agent process, in its own session (a terminal's Ctrl-C reaches only fleet up), output to ``log``.
    ``subprocess`` forks and execs in C with no Python code in between, so a restart while fleet up holds its
    Zenoh session does not copy that session into a running process."""
    with open(log, "ab" if append else "wb") as lf:
        if append:
            lf.write(f"\n---- fleet up: restarted at {time.strftime('%H:%M:%S')} ----\n".encode())
            lf.flush()
        return subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=lf, stderr=lf, start_new_session=True)


def _log_tail(p: Path, n: int = 3) -> str:
    try:
        lines = [x for x in p.read_text(errors="replace").splitlines() if x.strip()]
    except OSError:
        return ""
    return " | ".join(lines[-n:])


def _agent_endpoint(listen: list[str]) -> str:
    ep = listen[0]
    return ep.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]")


class RobotStatus:
    """State changes of robot agents (``<ns>/*/status/robot``: a bridge connecting, arming, taken over),
    queued by the callback for the main loop to print; a wait that goes on (connecting, arming) is
    repeated every ``REPEAT_S`` with its elapsed time."""

    REPEAT_S = 10.0

    def __init__(self, keys: transport.Keys) -> None:
        self.keys = keys
        self.last: dict[str, tuple[str, str, float]] = {}
        self.lines: collections.deque[str] = collections.deque()
        self.bad = 0
        self.first: dict[str, dict[str, float]] = {}  # per robot, when [s, monotonic] each state was first heard

    def __call__(self, sample: Any) -> None:
        try:
            d = messages.decode_robot_status(sample.payload.to_bytes())
        except messages.MessageError:
            self.bad += 1  # counted (fleet up reports it), never acted on
            return
        robot, _ = self.keys.split(str(sample.key_expr))
        state, text = d.state, d.text
        now = time.monotonic()
        self.first.setdefault(robot, {}).setdefault(state, now)
        prev = self.last.get(robot)
        # the same line again only for a wait that goes on, every REPEAT_S
        if (
            prev is not None
            and prev[:2] == (state, text)
            and (state not in ("connecting", "arming") or now - prev[2] < self.REPEAT_S)
        ):
            return
        self.last[robot] = (state, text, now)
        took = f" ({d.elapsed_s:.0f} s)" if d.elapsed_s is not None else ""
        self.lines.append(f"{d.kind} {robot}: {state}{took}" + (f": {text}" if text else ""))


class Status:
    """Latest status per robot from ``<ns>/*/status`` (callback stores, display reads)."""

    def __init__(self, keys: transport.Keys) -> None:
        self.keys = keys
        self.by_robot: dict[str, messages.ControllerStatus] = {}
        self.bad = 0
        self._unreachable_said: set[str] = set()

    def unreachable_news(self) -> list[str]:
        """A line for each follower whose slot has become unreachable (once each), with the speed it needs."""
        out = []
        for robot, d in list(self.by_robot.items()):
            if "slot_unreachable" in d.note and robot not in self._unreachable_said:
                self._unreachable_said.add(robot)
                need = f": it needs {d.v_slot:.2f} m/s" if d.v_slot is not None else ""
                out.append(f"{robot}: slot unreachable (it moves faster than the robot may drive){need}")
        return out

    def __call__(self, sample: Any) -> None:
        try:
            d = messages.decode_status(sample.payload.to_bytes())
        except messages.MessageError:
            self.bad += 1  # counted, never shown as a robot's state
            return
        robot, _ = self.keys.split(str(sample.key_expr))
        if d.robot != robot:
            self.bad += 1  # a status that names another robot than its key
            return
        self.by_robot[robot] = d


_NO_STATUS = messages.ControllerStatus("", "", "-")  # a follower not heard from yet


def _fmt(x: Any, f: str) -> str:
    return "-" if x is None else format(x, f)


class Display:
    """Live status of `fleet up`: a table updated in place on a terminal, plain lines otherwise (CI logs).

    The table keeps to the terminal's height: with more followers than fit, it shows the
    ones in trouble first (not ``ok``, then the largest error) and counts the rest in one
    row, so a fleet of any size stays readable.  Plain mode prints, every 5 s, a time line
    and one line per follower.
    """

    PLAIN_EVERY_S = 5.0

    def __init__(
        self, followers: list[tuple[str, str]], duration: float, tty: bool, console: Any = None, stream: Any = None
    ) -> None:
        self.followers = followers
        self.duration = duration
        self.tty = tty
        self.console = console
        self.stream = stream
        self.live: Any = None
        self.next_line = 0.0

    def __enter__(self) -> Display:
        if self.tty:
            from rich.live import Live

            self.live = Live(refresh_per_second=4, transient=False, console=self.console)
            self.live.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.live is not None:
            self.live.__exit__(None, None, None)

    def note(self, text: str) -> None:
        if self.live is not None:
            self.live.console.print(text)
        else:
            print(text, flush=True, file=self.stream)

    def _rows(self, status: Status, room: int) -> tuple[list[tuple[str, str, messages.ControllerStatus]], int]:
        rows = [(n, lead, status.by_robot.get(n, _NO_STATUS)) for n, lead in self.followers]
        if len(rows) <= room:
            return rows, 0

        def trouble(r: tuple[str, str, messages.ControllerStatus]) -> tuple[int, float]:
            st, dist = r[2].state, r[2].dist
            return (0 if st not in ("ok", "-") else 1, -(dist if dist is not None else 0.0))

        keep = max(room - 1, 1)
        shown = sorted(rows, key=trouble)[:keep]
        order = {n: i for i, (n, _) in enumerate(self.followers)}
        return sorted(shown, key=lambda r: order[r[0]]), len(rows) - keep

    def update(self, elapsed: float, status: Status, dead: list[Agent]) -> None:
        if self.live is not None:
            from rich import box
            from rich.console import Group
            from rich.progress_bar import ProgressBar
            from rich.table import Table
            from rich.text import Text

            tab = Table(title="fleet up", box=box.SIMPLE_HEAD, padding=(0, 1))
            for h in ("follower", "leader", "state", "error [m]", "e_theta [rad]", "rate [Hz]", "missed"):
                # Text, not str: rich would read "[m]" as markup and drop it.
                tab.add_column(Text(h), justify="left" if h in ("follower", "leader", "state") else "right")
            # title, top edge, header, rule, bottom edge, time line, bar, died line: 8 lines besides the rows
            room = max(self.live.console.size.height - 8, 3)
            rows, hidden = self._rows(status, room)
            for name, lead, d in rows:
                st = d.state if not d.note else f"{d.state} ({d.note})"
                style = (
                    "green"
                    if st == "ok"
                    else "red"
                    if d.state in ("leader_lost", "upstream_lost", "stale_pose")
                    else ""
                )
                tab.add_row(
                    name,
                    lead,
                    Text(st, style=style),
                    _fmt(d.dist, ".3f"),
                    _fmt(d.e_theta, ".3f"),
                    _fmt(d.rate_hz, ".1f"),
                    _fmt(d.missed, "d"),
                )
            if hidden:
                tab.add_row(f"... {hidden} more", "", "", "", "", "", "", style="dim")
            bar = ProgressBar(total=self.duration, completed=min(elapsed, self.duration), width=60)
            shown = min(elapsed, self.duration)
            parts: list[Any] = [tab, Text(f"t = {shown:5.1f} / {self.duration:g} s"), bar]
            if dead:
                parts.append(Text("died: " + ", ".join(a.label for a in dead), style="red"))
            self.live.update(Group(*parts))
            return
        if elapsed >= self.next_line:
            self.next_line = elapsed + self.PLAIN_EVERY_S
            lines = [f"t = {elapsed:5.1f} / {self.duration:g} s"]
            for name, lead in self.followers:
                d = status.by_robot.get(name, _NO_STATUS)
                lines.append(
                    f"  {name:<12} <- {lead:<12} {d.state + (f' ({d.note})' if d.note else ''):<13} err {_fmt(d.dist, '.3f'):>6} m"
                    f"  e_theta {_fmt(d.e_theta, '+.3f'):>6} rad  {_fmt(d.rate_hz, '.0f'):>4} Hz"
                )
            print("\n".join(lines), flush=True, file=self.stream)


class Formations:
    """`fleet up`'s side of formation changes (docs/chains.md): the tree the fleet runs, the scenario's
    ``changes:`` announced at their times, and `fleet set`'s requests (the queryable ``<ns>/_run/set``),
    each checked against the current tree and answered accepted (with the instant) or rejected (with the
    reason, the formation unchanged).  An accepted change is published on ``<ns>/_run/formation`` (the whole
    tree, its version, ``at_ns``: ``ANNOUNCE_LEAD_S`` ahead, so every follower has it in time) every
    ``REPEAT_S`` until it applies, then every ``LATE_S`` for late joiners.  One change at a time: a request
    while one is announced and not yet applied is rejected (a follower then never has two pending)."""

    ANNOUNCE_LEAD_S = 0.5  # [s] from the announcement to the instant every follower applies it
    REPEAT_S = 0.1  # [s] the announcement again until it applies
    LATE_S = 0.5  # [s] then again, for agents that join late

    def __init__(self, sc: Any, duration: float, start: float, run_id: str, pub: Any) -> None:
        self.sc, self.duration, self.start, self.run_id, self.pub = sc, duration, start, run_id, pub
        self.lock = threading.Lock()  # the queryable's callback thread and the main loop
        self.tree: reconfig.Tree = sc.tree  # the newest tree (applied, or announced and pending)
        self.version = 0
        self.msg: bytes | None = None  # its announcement
        self.at: float | None = None  # [s since the epoch] when it applies
        self.next_put = 0.0
        self.scheduled = list(sc.changes)  # the scenario's changes not yet announced
        self.notes: collections.deque[str] = collections.deque()  # for the display
        self.followers_changed = False

    def _announce(self, edits: dict[str, reconfig.Edit], at: float, source: str) -> messages.FormationChange:
        """Check ``edits`` against the newest tree at ``at`` [s since the epoch] and publish the new tree; raises
        FormationError (the tree unchanged)."""
        t = at - self.start
        new = reconfig.apply(self.tree, edits, t, self.duration)
        c = reconfig.message(self.version + 1, t, new, self.run_id, round(at * 1e9), source)
        self.tree, self.version, self.at = new, c.version, at
        self.msg = messages.encode_formation_change(c)
        self.pub.put(self.msg)
        self.next_put = time.time() + self.REPEAT_S
        who = "; ".join(f"{n} follows {new[n].leader} at l {new[n].l:g} m, phi {new[n].phi:.3f} rad" for n in edits)
        self.notes.append(f"formation v{c.version} ({source}) from t = {t:.2f} s: {who}")
        self.followers_changed = True
        return c

    def request(self, req: messages.SetRequest, now: float) -> messages.SetReply:
        """Answer one `fleet set` request at ``now`` [s since the epoch]."""
        with self.lock:
            if req.run_id and req.run_id != self.run_id:
                return messages.SetReply(False, f"this is run {self.run_id}, not {req.run_id}", run_id=self.run_id)
            if self.at is not None and now < self.at:
                return messages.SetReply(
                    False,
                    f"formation v{self.version} applies at t = {self.at - self.start:.2f} s; send the next change "
                    "after it",
                    run_id=self.run_id,
                )
            at = max(now, self.start) + self.ANNOUNCE_LEAD_S
            if at - self.start >= self.duration:
                return messages.SetReply(False, f"the run ends at t = {self.duration:g} s", run_id=self.run_id)
            edits = {n: reconfig.Edit(lead, l, phi, lr, pr) for n, lead, l, phi, lr, pr in req.robots}
            try:
                c = self._announce(edits, at, "fleet set")
            except formation.FormationError as e:
                return messages.SetReply(False, e.reason, run_id=self.run_id)
            return messages.SetReply(True, "", c.version, c.at_ns, c.t, self.run_id)

    def on_query(self, query: Any) -> None:
        """The queryable's callback: decode, answer, reply (a bad request is answered, never fatal)."""
        try:
            payload = query.payload
            data = payload.to_bytes() if payload is not None else b""
            try:
                reply = self.request(messages.decode_set_request(data), time.time())
            except messages.MessageError as e:
                reply = messages.SetReply(False, f"not a set request: {e}", run_id=self.run_id)
            query.reply(query.key_expr, messages.encode_set_reply(reply))
        except Exception as e:  # a reply that cannot go (the asker left): said, never fatal
            self.notes.append(f"fleet set: could not answer a request: {type(e).__name__}: {e}")

    def tick(self, now: float) -> None:
        """The main loop's part at ``now`` [s since the epoch]: the scenario's changes due, and the repeats."""
        with self.lock:
            while self.scheduled and (self.at is None or now >= self.at):
                c = self.scheduled[0]
                at = self.start + c.at
                if now < at - self.ANNOUNCE_LEAD_S:
                    break
                self.scheduled.pop(0)
                try:
                    self._announce(c.edits(), max(at, now + 0.1), "scenario")
                except formation.FormationError as e:  # the tree fleet set made does not take it
                    self.notes.append(f"scenario change at t = {c.at:g} s not applied: {e.reason}")
            if self.msg is not None and now >= self.next_put:
                self.pub.put(self.msg)
                pending = self.at is not None and now < self.at
                self.next_put = now + (self.REPEAT_S if pending else self.LATE_S)

    def followers(self) -> list[tuple[str, str]]:
        """(follower, leader) in the newest tree, for the display."""
        with self.lock:
            return [(n, s.leader) for n, s in self.tree.items() if s.leader is not None]


def cmd_up(args: argparse.Namespace) -> int:
    from fleet import scenario

    sc = scenario.load(args.scenario)
    if args.duration is not None and not args.duration > 0:
        print(f"--duration must be > 0, got {args.duration}", file=sys.stderr)
        return 2
    duration = sc.duration if args.duration is None else args.duration
    names = [r.name for r in sc.robots]
    local = names if args.only is None else [n.strip() for n in args.only.split(",") if n.strip()]
    unknown = [n for n in local if n not in names]
    if unknown:
        print(f"--only: no robot {unknown[0]!r} in {args.scenario} (robots: {', '.join(names)})", file=sys.stderr)
        return 2
    out = out_dir(args.out)  # an existing file there: one line, exit 2 (fleet.cli)
    (out / "logs").mkdir(exist_ok=True)
    stats_dir = out_dir(args.stats, "--stats") if args.stats else None
    for stale in ("agents.json", "run.mcap", CONTROL_FILE):
        (out / stale).unlink(missing_ok=True)
    from fleet.agents.common import agent_cn

    transport.init_log(args.log_level)
    keystore = _keystore(args)
    base: Any
    if keystore is not None:
        if args.agent_zenoh_config is not None:
            raise transport.ConfigError(
                "--secure and --agent-zenoh-config: give one (the keystore holds every agent's)"
            )
        base = transport.secure_config(keystore, SUPERVISOR)
        _check_keystore_agents(keystore, [agent_cn(k, n) for n, k in _plan(sc, args, local)[0]])
    else:
        base, _ = transport.user_config(args.zenoh_config, transport.scenario_file(sc, args.scenario))
    if args.agent_zenoh_config is not None:
        transport.load_file(args.agent_zenoh_config, "--agent-zenoh-config")  # a bad file: said here, once
    # The router's endpoints: --listen, else the config file's, else a free port on loopback (TLS with --secure).
    file_listen = transport.listen_endpoints(base) if base is not None else []
    scheme = "tls" if keystore is not None else "tcp"
    listen = args.listen or file_listen or [f"{scheme}/127.0.0.1:{transport.free_port()}"]
    endpoint = _agent_endpoint(listen)
    if keystore is not None and args.connect:
        # A separate router enforces its policy only on its own links: the agents started here are its clients
        # too (through fleet up's router, their messages would reach it as fleet up's, which may not put them).
        endpoint = args.connect[0]
    keys = transport.Keys(sc.fleet.namespace)
    if keystore is not None:
        transport.check_secure_endpoints(args.connect, listen)
    if keystore is not None and args.mode not in (None, "router"):
        raise transport.ConfigError(
            f"--secure runs fleet up as the router that enforces the policy; --mode {args.mode} cannot"
        )
    conf = transport.make_config(
        args.mode, args.connect, listen, args.multicast, args.connect_timeout, base, "router", args.id
    )

    plan, expected = _plan(sc, args, local)
    agent_mode = _agent_mode(args, keystore, len(plan), sc)
    viewer_ids = _viewer_ids(conf, plan)

    stop = SignalFlag()  # set by the signal handler: no lock (fleet.clock.interrupt says why)
    why = {"signal": ""}

    def on_signal(signum: int, frame: object) -> None:
        if stop.is_set() and signum == signal.SIGINT:
            raise KeyboardInterrupt  # a second Ctrl-C: hurry
        why["signal"] = signal.Signals(signum).name
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    agents: list[Agent] = []
    tty = sys.stdout.isatty() and not args.plain
    try:
        # Start the agents before opening our own session: nothing forks a process that holds one.
        for name, kind in plan:
            cmd = [sys.executable, "-m", "fleet.cli", "agent", kind, "--scenario", args.scenario]
            if kind == "recorder":
                cmd += ["--out", str(out)]
            elif kind == "foxglove_live":
                cmd += ["--port", str(args.foxglove)]
                print(f"fleet up: Foxglove live view on ws://127.0.0.1:{args.foxglove}", flush=True)
            else:
                cmd += ["--name", name]
            cmd += ["--connect", endpoint, "--connect-timeout", "10", "--exit-with-parent"]
            if agent_mode is not None:
                cmd += ["--mode", agent_mode]
            if kind in viewer_ids:
                cmd += ["--id", viewer_ids[kind]]
            if keystore is not None:
                cmd += ["--secure", str(keystore)]
            elif args.agent_zenoh_config is not None:
                cmd += ["--zenoh-config", args.agent_zenoh_config]
            if args.log_level is not None:
                cmd += ["--log-level", args.log_level]
            if stats_dir is not None:
                cmd += ["--stats", str(stats_dir / f"{name}.{kind}.json")]
            log = out / "logs" / f"{name}.{kind}.log"
            agents.append(Agent(name, kind, _spawn(cmd, log), log, cmd=cmd))
        timeout = args.startup_timeout if args.startup_timeout is not None else startup_timeout(sc)
        print(f"fleet up: Zenoh router on {' '.join(listen)}; agents connect to {endpoint}", flush=True)
        restart = (
            sc.fleet.restart if args.restart is None else sc.fleet.restart.model_copy(update={"policy": args.restart})
        )
        run = _Fleet(sc, duration, out, keys, conf, agents, expected, stop, why, tty, listen, timeout, restart)
        return _run(run, recorder=not args.no_recorder)
    except transport.TransportError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    finally:
        left = [a for a in agents if a.proc.poll() is None]  # an error path: never leave an agent behind
        if left:
            _terminate(left, 3.0, [])
        for s, h in old.items():
            signal.signal(s, h)


def _plan(sc: Any, args: argparse.Namespace, local: list[str]) -> tuple[list[tuple[str, str]], list[tuple[str, str]]]:
    """(the agents to start here, every token to wait for), each as (robot or ``_run``, kind)."""
    from fleet.agents.common import controller_kind, robot_kinds

    plan: list[tuple[str, str]] = []
    if not args.no_recorder:
        plan.append((transport.RUN, "recorder"))
    order = formation.order(sc.leaders)
    plan += [(n, robot_kinds(sc, n)[0]) for n in order if n in local]
    plan += [(n, controller_kind(sc, n)) for n in order if n in local]
    expected = [(n, k) for n in order for k in robot_kinds(sc, n)]
    if not args.no_recorder:
        expected.append((transport.RUN, "recorder"))
    if args.foxglove is not None:
        plan.append((transport.RUN, "foxglove_live"))
        expected.append((transport.RUN, "foxglove_live"))
    return plan, expected


VIEWERS = ("recorder", "foxglove_live")  # the agents that need every message, none of them early


def _viewer_ids(conf: Any, plan: list[tuple[str, str]]) -> dict[str, str]:
    """A Zenoh ID for each viewer fleet up starts (``VIEWERS``), and a rule in its router's ``conf`` that sends
    to them batched (``transport.batch_egress_to``): the poses and commands are express for the controllers, and
    one batch each, they were a write and a wake-up each on the recorder's link.  None when fleet up is not the
    router (its egress is not where their messages come from)."""
    if transport.mode_of(conf) != "router":
        return {}
    ids = {kind: transport.new_zid() for _, kind in plan if kind in VIEWERS}
    transport.batch_egress_to(conf, ids.values())
    return ids


def _agent_mode(args: argparse.Namespace, keystore: Path | None, n_agents: int, sc: Any = None) -> str | None:
    """The ``--mode`` of the agents fleet up starts: ``client`` when they are more than ``MESH_MAX_AGENTS`` and
    nothing else chose (no keystore: its agents are clients already; fleet up a router; no mode in the config
    file the agents start from: ``--agent-zenoh-config``, else ``$ZENOH_CONFIG``, else the scenario's
    ``fleet.zenoh_config``); else None, their default (peers)."""
    if keystore is not None or args.mode not in (None, "router") or n_agents <= MESH_MAX_AGENTS:
        return None
    with contextlib.suppress(Exception):  # a file that cannot be read is the agents' one-line error, not ours
        scn_file = transport.scenario_file(sc, args.scenario) if sc is not None else None
        base, _ = transport.user_config(args.agent_zenoh_config, scn_file)
        if base is not None and transport.mode_of(base) is not None:
            return None  # the file sets the mode: it wins
    return "client"


def _keystore(args: argparse.Namespace) -> Path | None:
    if args.secure is None:
        return None
    if args.zenoh_config is not None:
        raise transport.ConfigError(
            "--secure and --zenoh-config: give one (the keystore holds fleet up's Zenoh config)"
        )
    return Path(args.secure)


def _check_keystore_agents(keystore: Path, cns: list[str]) -> None:
    """Every agent fleet up starts has its certificate: a missing one is said now, naming its file, not as an
    agent that died at startup."""
    from fleet import keys

    for cn in cns:
        keys.check(keystore, cn)


@dataclass
class _Fleet:
    """A fleet `cmd_up` has started: what `_run` waits for, drives and stops."""

    sc: Any  # the validated Scenario
    duration: float  # [s]
    out: Path
    keys: transport.Keys
    conf: Any  # our own Zenoh config (the embedded router)
    agents: list[Agent]  # started here
    expected: list[tuple[str, str]]  # (robot or _run, kind): every token to wait for, here or elsewhere
    stop: SignalFlag  # set by SIGINT/SIGTERM
    why: dict[str, str]  # {"signal": name of the signal that set ``stop``}
    tty: bool  # a live table, or plain lines
    listen: list[str] | None  # the router's endpoints as given (for the start line)
    startup_timeout: float  # [s]
    restart: Any = None  # scenario.RestartCfg: the scenario's fleet.restart, with --restart on top


def _run(f: _Fleet, recorder: bool) -> int:
    from fleet import record, report
    from fleet.table import print_table

    sc, duration, out, keys, conf, agents = f.sc, f.duration, f.out, f.keys, f.conf, f.agents
    expected, stop, why, tty = f.expected, f.stop, f.why, f.tty

    followers = [(r.name, r.leader) for r in sc.robots if r.leader is not None]
    with transport.open_session(conf, "for fleet up") as s:
        alive = transport.AliveWatch(keys)
        status = Status(keys)
        robot_status = RobotStatus(keys)
        subs: list[Any] = [
            s.liveliness().declare_subscriber(keys.all_alive, alive, history=True),
            s.declare_subscriber(keys.all_status, status),
            s.declare_subscriber(keys.all_robot_status, robot_status),
        ]
        # Run control is rare and must arrive: block rather than drop (fleet up runs no control loop; docs/zenoh.md).
        block = transport.zenoh.CongestionControl.BLOCK
        start_pub = s.declare_publisher(keys.start, congestion_control=block)
        stop_pub = s.declare_publisher(keys.stop, congestion_control=block)
        change_pub = s.declare_publisher(reconfig.change_key(keys.ns), congestion_control=block)
        agents_pub = s.declare_publisher(f"{keys.ns}/{messages.AGENTS_TOPIC}", congestion_control=block)
        # A restarted sim_robot goes on from its robot's last pose (bytes kept as they come, decoded only then).
        last_pose: dict[str, bytes] = {}
        if f.restart is not None and f.restart.policy == "on-failure" and any(a.kind == "sim_robot" for a in agents):
            subs.append(
                s.declare_subscriber(
                    keys.all_pose, lambda sample: last_pose.__setitem__(str(sample.key_expr), sample.payload.to_bytes())
                )
            )
        try:
            # ---- wait until everyone is up (rovers: connected, GUIDED and armed)
            t_open = time.time()
            timeout = f.startup_timeout
            while True:
                while robot_status.lines:
                    print(f"fleet up: {robot_status.lines.popleft()}", flush=True)
                missing = [(n, k) for n, k in expected if not alive.has(n, (k,))]
                if not missing:
                    break
                early = [a for a in agents if a.proc.poll() is not None]
                if early:
                    a = early[0]
                    if a.kind == "mavlink_bridge":  # which rover, where, and the bridge's own reason
                        print(f"error: {_no_rover(sc, a.name, _bridge_reason(a.log))}; giving up", file=sys.stderr)
                        return 1
                    print(
                        f"error: agent {a.label} (pid {a.proc.pid}) {_exit_text(a.proc.returncode)} during startup: "
                        f"{_log_tail(a.log)}",
                        file=sys.stderr,
                    )
                    return 1
                silent = _unanswered(sc, agents, robot_status, time.monotonic())
                if silent:
                    print(f"error: {silent}; giving up", file=sys.stderr)
                    return 1
                if stop.is_set():
                    print(f"fleet up: {why['signal']} during startup; stopping", file=sys.stderr)
                    return 1
                if time.time() - t_open > timeout:
                    miss = ", ".join(k if n == transport.RUN else f"{k} {n}" for n, k in missing)
                    print(f"error: agents not up after {timeout:g} s: {miss}", file=sys.stderr)
                    return 1
                time.sleep(0.05)
            _write_agents(out, agents)
            start = time.time() + START_DELAY_S
            run_id = messages.new_run_id()
            start_msg = messages.encode_run_start(ns(start), duration, run_id)
            start_pub.put(start_msg)
            forms = Formations(sc, duration, start, run_id, change_pub)
            subs.append(s.declare_queryable(reconfig.set_key(keys.ns), forms.on_query))
            _write_control(out, f.listen, keys.ns, run_id)
            print(
                f"fleet up: {len(agents)} agents up (router {' '.join(f.listen or [])}); "
                f"running {sc.name!r} for {duration:g} s; Ctrl-C stops",
                flush=True,
            )
            dead: list[Agent] = []  # died mid-run and not (yet) restarted
            sup = _Supervisor(f, agents_pub, run_id, start, last_pose, duration)
            next_start = time.time() + 0.5
            with Display(followers, duration, tty) as disp:
                while not stop.is_set():
                    now = time.time()
                    elapsed = max(0.0, now - start)
                    if elapsed >= duration:
                        break
                    if now >= next_start:
                        start_pub.put(start_msg)  # for agents that join late
                        next_start = now + 0.5
                    sup.tick(now, dead, disp.note)
                    while robot_status.lines:
                        disp.note(robot_status.lines.popleft())
                    for line in status.unreachable_news():
                        disp.note(line)
                    forms.tick(now)
                    while forms.notes:
                        disp.note(f"fleet up: {forms.notes.popleft()}")
                    if forms.followers_changed:
                        forms.followers_changed = False
                        disp.followers = forms.followers()
                    disp.update(elapsed, status, dead)
                    stop.wait(0.1)
                disp.update(max(0.0, time.time() - start), status, dead)
            # ---- stop: robots first, then their agents, then the recorder
            reason = f"{why['signal']}" if why["signal"] else "end of duration"
            print(f"fleet up: stopping ({reason}) at t = {time.time() - start:.2f} s", flush=True)
            for _ in range(3):
                stop_pub.put(messages.encode_run_stop(time.time_ns(), messages.decode_run_start(start_msg).run_id))
                time.sleep(SETTLE_S / 3)
            ended_badly: list[str] = []
            movers = [a for a in agents if a.kind != "recorder"]
            _terminate(movers, 5.0, ended_badly)
            _terminate([a for a in agents if a.kind == "recorder"], 15.0, ended_badly)
        finally:
            for x in subs:
                x.undeclare()
            (out / CONTROL_FILE).unlink(missing_ok=True)  # the run is over: `fleet set` says so, without a wait
    problems = [f"agent {a.label} (pid {a.proc.pid}) {a.died} at t = {a.died_t:.2f} s" for a in dead]
    problems += ended_badly
    # Deaths the supervisor mended: said, and exit EXIT_RESTARTED (unless something worse happened).
    mended = [a for a in agents if a.deaths and not a.died]
    for a in mended:
        print(f"warning: agent {a.label}: {'; '.join(a.deaths)}; restarted {a.restarts} time(s), up at the end")
    mcap = out / "run.mcap"
    holes: list[Any] = []
    if mcap.is_file():
        rec = record.read(mcap)
        ms = report.metrics(rec)  # per segment between formation changes, when there were any
        if ms:
            headers, rows = report.table_rows(ms)
            print_table(headers, rows, title=f"{sc.name} (fleet up)")
            print(report.approach_line(report.closest_approach(rec)))
        cut = " (cut short; `fleet repair` rewrites it for other MCAP readers)" if rec.truncated else ""
        print(f"wrote {mcap}{cut}: poses of {len(rec.poses)} robots, formation records of {len(rec.formations)}")
        for line in report.loss_lines(rec, sc.name):
            print(line)
        for line in report.gap_lines(rec):
            print(line)
        holes = report.long_holes(rec, sc.fleet.stale_after)
    elif recorder:
        problems.append(f"no recording at {mcap}")
    for p in problems:
        print(f"error: {p}", file=sys.stderr)
    if holes:
        worst = ", ".join(f"{h.robot} {h.hole_s:.2f} s" for h in holes)
        print(
            f"error: lost data: the recorded pose stream of {len(holes)} robot(s) has a hole longer than "
            f"fleet.stale_after ({sc.fleet.stale_after:g} s): {worst}"
            + ("" if problems else f"; exit status {EXIT_RESTARTED if mended else EXIT_LOST_DATA}"),
            file=sys.stderr,
        )
    if problems:
        return 1
    if mended:
        return EXIT_RESTARTED
    return EXIT_LOST_DATA if holes else 0


def _write_agents(out: Path, agents: list[Agent]) -> None:
    """``DIR/agents.json``: every agent started here and its current pid (rewritten on each restart)."""
    doc = [{"name": a.name, "kind": a.kind, "pid": a.proc.pid, "restarts": a.restarts} for a in agents]
    # Written aside and renamed: whoever waits for the file (a script, a checker) never reads it half-written.
    tmp = out / "agents.json.tmp"
    tmp.write_text(json.dumps(doc, indent=1) + "\n")
    tmp.replace(out / "agents.json")


class _Supervisor:
    """`fleet up`'s supervision while the run is on (docs/design.md, "Supervision"): notices an agent's death,
    records it (``messages.AgentEvent`` on ``<ns>/_run/agents``, which the recorder writes), and restarts it as
    ``fleet.supervise.decide`` says, or gives up on it in one line.  Nothing is restarted once the run stops:
    the main loop no longer calls ``tick`` then."""

    # [s] no restart this close to the run's end: the new process would get its SIGTERM before its signal
    # handlers are in (a death, exit 1) or be killed while still starting; the run is ending anyway.
    NO_RESTART_BEFORE_END_S = 1.0

    def __init__(
        self,
        f: _Fleet,
        pub: Any,
        run_id: str,
        start: float,
        last_pose: dict[str, bytes],
        duration: float = float("inf"),
    ) -> None:
        self.f, self.pub, self.run_id, self.start, self.last_pose = f, pub, run_id, start, last_pose
        self.end = start + duration

    def event(self, a: Agent, event: str, now: float, rc: int | None = None, text: str = "") -> None:
        code, sig = _exit_parts(rc) if rc is not None else (None, None)
        e = messages.AgentEvent(
            a.kind, a.name, event, now - self.start, round(now * 1e9), a.restarts, code, sig, a.proc.pid, text,
            self.run_id,
        )  # fmt: skip
        self.pub.put(messages.encode_agent_event(e))

    def tick(self, now: float, dead: list[Agent], note: Any) -> None:
        """Deaths since the last tick, and the restarts due at ``now`` [s since the epoch]."""
        t = now - self.start
        for a in self.f.agents:
            if a.restart_at is None and not a.died and a.proc.poll() is not None:
                rc = a.proc.returncode
                a.died, a.died_t = _exit_text(rc), max(t, 0.0)
                a.deaths.append(f"{a.died} at t = {t:.2f} s")
                dead.append(a)
                d = supervise.decide(self.f.restart, a.kind, a.restarts, rc)
                line = f"agent {a.label} (pid {a.proc.pid}) {a.died} at t = {t:.2f} s"
                if d.restart:
                    a.restart_at = now + d.wait_s
                    line += f"; restarting it in {d.wait_s:g} s (restart {d.attempt} of {self.f.restart.max_restarts})"
                self.event(a, "died", now, rc, line)
                note(line)
                if d.gave_up:
                    a.gave_up = True
                    self.event(a, "gave_up", now, rc, d.why)
                    note(f"fleet up: gave up on agent {a.label}: {d.why}; robot {a.name} stays stopped")
            if a.restart_at is not None and now >= a.restart_at and now < self.end - self.NO_RESTART_BEFORE_END_S:
                self.restart(a, now, dead, note)

    def restart(self, a: Agent, now: float, dead: list[Agent], note: Any) -> None:
        cmd = list(a.cmd)
        if a.kind == "mavlink_bridge" and "--restarted" not in cmd:
            cmd.append("--restarted")  # it takes back only a rover left as a bridge leaves it
        if a.kind == "sim_robot":
            pose = self.last_pose.get(self.f.keys.pose(a.name))
            try:
                p = messages.decode_pose(pose) if pose is not None else None
            except messages.MessageError:
                p = None
            if p is not None:  # "=": a negative number would read as a flag
                cmd.append(f"--resume-pose={p.x!r},{p.y!r},{p.theta!r}")
        a.proc = _spawn(cmd, a.log, append=True)
        a.started = time.monotonic()
        a.restarts += 1
        a.restart_at, a.died, a.died_t = None, "", None
        if a in dead:
            dead.remove(a)
        _write_agents(self.f.out, self.f.agents)
        where = next((c.split("=", 1)[1] for c in cmd if c.startswith("--resume-pose=")), None)
        text = f"agent {a.label} restarted (pid {a.proc.pid}, restart {a.restarts})" + (
            f" at its last pose {where}" if where else ""
        )
        self.event(a, "restarted", now, text=text)
        note(f"fleet up: {text}")


def _bridge_reason(log: Path) -> str:
    """The bridge's own last ``error:`` line (it names the robot and the URL), else its log's tail."""
    try:
        lines = [x.strip() for x in log.read_text(errors="replace").splitlines() if x.strip()]
    except OSError:
        return ""
    errs = [x.removeprefix("error: ") for x in lines if x.startswith("error: ")]
    return errs[-1] if errs else " | ".join(lines[-3:])


def _no_rover(sc: Any, name: str, reason: str) -> str:
    m = sc.mavlink_of(name)
    return f"robot {name} ({m.url}): its mavlink_bridge gave up during startup: {reason}"


def _unanswered(sc: Any, agents: list[Agent], rs: RobotStatus, now: float) -> str:
    """One line for the first rover that has not answered its bridge within its ``connect_timeout`` (+ a margin):
    counted from the bridge's first ``connecting`` status, else (it never said one) from its start; "" if none.
    A bridge that has said ``link_error`` or ``refused`` is named at once (its process is still on its way out).
    The bridge gives up by itself at its connect_timeout; the margin is fleet up's own limit, should it not."""
    for a in agents:
        if a.kind != "mavlink_bridge" or a.proc.poll() is not None:
            continue
        heard = rs.first.get(a.name, {})
        m = sc.mavlink_of(a.name)
        last = rs.last.get(a.name)
        if last is not None and last[0] in ("link_error", "refused"):  # said before its process has ended
            return f"robot {a.name} ({m.url}): its mavlink_bridge gave up during startup: {last[0]}: {last[1]}"
        if any(st != "connecting" for st in heard):  # connected (or past it): the rover answered
            continue
        since = heard.get("connecting")
        limit = m.connect_timeout + (CONNECT_MARGIN_S if since is not None else SPAWN_MARGIN_S)
        if now - (since if since is not None else a.started) <= limit:
            continue
        said = f"; its bridge says: {last[1]}" if last and last[1] else "; its bridge never said a word"
        return f"robot {a.name} ({m.url}): no rover answered within connect_timeout {m.connect_timeout:g} s{said}"
    return ""


def startup_timeout(sc: Any) -> float:
    """How long `fleet up` waits for every agent's token [s]: a rover's bridge is up only once it is connected,
    GUIDED and armed (SITL: ~40-45 s after it starts), so mavlink robots add their connect and arm timeouts."""
    extra = [sc.mavlink_of(n).connect_timeout + sc.mavlink_of(n).arm_timeout for n in sc.mavlink_robots]
    return max([STARTUP_TIMEOUT_S, *(e + 15.0 for e in extra)])


CONTROL_FILE = "control.json"  # in the run's folder: where `fleet set RUNDIR` reaches this run


def _write_control(out: Path, listen: list[str] | None, namespace: str, run_id: str) -> None:
    """``DIR/control.json``: the endpoint, namespace and run id `fleet set DIR` needs (written aside, renamed)."""
    doc = {"connect": _agent_endpoint(listen or []), "namespace": namespace, "run_id": run_id}
    tmp = out / (CONTROL_FILE + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1) + "\n")
    tmp.replace(out / CONTROL_FILE)


def _terminate(agents: list[Agent], timeout: float, ended_badly: list[str]) -> None:
    for a in agents:
        if a.proc.poll() is None:
            a.proc.send_signal(signal.SIGTERM)
    t_end = time.time() + timeout
    for a in agents:
        if a.died:
            continue
        try:
            rc = a.proc.wait(max(0.1, t_end - time.time()))
        except subprocess.TimeoutExpired:
            a.proc.send_signal(signal.SIGUSR1)  # its threads' tracebacks, into its log (agents.common)
            time.sleep(0.3)
            a.proc.kill()
            a.proc.wait()
            ended_badly.append(
                f"agent {a.label} (pid {a.proc.pid}) did not stop within {timeout:g} s; killed (where it hung: {a.log})"
            )
            continue
        if rc != 0:
            ended_badly.append(f"agent {a.label} (pid {a.proc.pid}) {_exit_text(rc)} when stopped")


SET_TIMEOUT_S = 5.0  # [s] how long `fleet set` waits for `fleet up`'s answer


def set_target(target: str, connect: list[str]) -> tuple[list[str], str, str]:
    """(endpoints, namespace, run_id) of `fleet set`'s TARGET: a run folder with ``control.json`` (written
    by `fleet up`), or a namespace with ``--connect``.  CliError (one line, exit 2) when it is neither."""
    from fleet.cliutil import CliError

    p = Path(target)
    is_ns = bool(re.fullmatch(r"[A-Za-z][A-Za-z0-9_-]*(/[A-Za-z][A-Za-z0-9_-]*)*", target)) and len(target) <= 200
    if (p / CONTROL_FILE).is_file() or (p.is_dir() and not is_ns):
        try:
            doc = json.loads((p / CONTROL_FILE).read_text())
            ep, ns_, rid = doc["connect"], doc["namespace"], doc["run_id"]
            if not (isinstance(ep, str) and isinstance(ns_, str) and isinstance(rid, str)):
                raise TypeError("control.json: not strings")
        except (OSError, ValueError, KeyError, TypeError):
            raise CliError(
                f"{target}: no {CONTROL_FILE} of a running `fleet up` (it writes one once the run starts)"
            ) from None
        return (connect or [ep]), ns_, rid
    if not is_ns:
        raise CliError(f"{target}: neither a run folder nor a namespace (fleet.namespace, e.g. fleet or lab/fleet)")
    if not connect:
        raise CliError(f"{target}: a namespace needs --connect ENDPOINT (the `fleet up` router, e.g. tcp/HOST:7447)")
    return connect, target, ""


def set_request(args: argparse.Namespace) -> messages.SetRequest:
    """The request `fleet set`'s flags (or ``--file``) say; CliError or ScenarioError (exit 2) when they say none."""
    from fleet import scenario
    from fleet.cliutil import CliError

    flags = [args.leader, args.l, args.phi, args.l_rate, args.phi_rate]
    if args.file is not None:
        if args.robot is not None or any(v is not None for v in flags):
            raise CliError("give --file or --robot with its changes, not both")
        edits = scenario.load_change(args.file)
    else:
        if args.robot is None:
            raise CliError("give --robot NAME with --leader and/or --l/--phi, or --file CHANGE.yaml")
        if all(v is None for v in flags):
            raise CliError(f"--robot {args.robot}: nothing to change (give --leader, --l, --phi)")
        for flag, v in (("--l", args.l), ("--phi", args.phi), ("--l-rate", args.l_rate), ("--phi-rate", args.phi_rate)):
            if v is not None and not (abs(v) <= 1e6):  # NaN and inf fail too
                raise CliError(f"{flag} {v}: want a finite number")
        if args.l is not None and not args.l > 0:
            raise CliError(f"--l {args.l}: want a distance > 0 m")
        edits = {args.robot: reconfig.Edit(args.leader, args.l, args.phi, args.l_rate, args.phi_rate)}
    robots = tuple((n, e.leader, e.l, e.phi, e.l_rate, e.phi_rate) for n, e in edits.items())
    try:  # the flags through the contract's own decoder: what fleet up would refuse is said here
        return messages.decode_set_request(messages.encode_set_request(messages.SetRequest(robots)))
    except messages.MessageError as e:
        raise CliError(str(e)) from None


def cmd_set(args: argparse.Namespace) -> int:
    """`fleet set TARGET ...`: ask the running `fleet up` to change the formation; 0 accepted (the instant is
    printed), 2 rejected (the reason; the formation unchanged) or a bad flag, 1 when no `fleet up` answers."""
    from fleet.cliutil import CliError

    if not 0 < args.timeout <= 600:
        raise CliError(f"--timeout {args.timeout}: want seconds in (0, 600]")
    req = set_request(args)
    connect, namespace, run_id = set_target(args.target, args.connect)
    req = req._replace(run_id=run_id)
    if args.secure is not None or args.zenoh_config is not None:
        from fleet import keys

        # the keystore's operator certificate (or the user's config file), as a client of the run's router
        args.connect = list(connect)
        conf = transport.config_from_args(args, keys.OPERATOR, default_mode="client")
    else:
        conf = transport.make_config(
            "client", connect, [], args.multicast, args.connect_timeout, zid=getattr(args, "id", None)
        )
    key = reconfig.set_key(namespace)
    try:
        with transport.open_session(conf, "for fleet set") as s:
            replies = s.get(key, payload=messages.encode_set_request(req), timeout=args.timeout)
            for r in replies:
                if r.ok is None:
                    continue
                try:
                    ans = messages.decode_set_reply(r.ok.payload.to_bytes())
                except messages.MessageError as e:
                    print(f"error: fleet set: an answer on {key} that is not the contract: {e}", file=sys.stderr)
                    return 1
                if not ans.accepted:
                    print(f"error: fleet set: rejected: {ans.reason} (the formation is unchanged)", file=sys.stderr)
                    return 2
                print(f"fleet set: accepted: formation v{ans.version} applies at t = {ans.t:.2f} s (run {ans.run_id})")
                return 0
    except transport.TransportError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"error: fleet set: no `fleet up` answered on {key} within {args.timeout:g} s", file=sys.stderr)
    return 1


def cmd_agent(args: argparse.Namespace) -> int:
    from fleet.agents.common import run

    return run(args.kind, args)


def add_parser(sub: argparse._SubParsersAction) -> None:
    from fleet.agents.common import KINDS
    from fleet.agents.common import add_args as add_agent_args
    from fleet.rover_emulator import EMULATOR

    p = sub.add_parser(
        "up",
        help="run a scenario as a fleet of processes over Zenoh; record DIR/run.mcap",
        description="Run a scenario as a fleet of processes over Zenoh and record DIR/run.mcap.  Exit status: 0 "
        "every agent lived to the end and exited cleanly; 1 an agent died, hung or failed (named); 2 a bad "
        f"scenario or bad flags; {EXIT_LOST_DATA} lost data: every agent was fine but a robot's recorded pose "
        "stream has a hole longer than fleet.stale_after (said on stderr; 1 wins over it); "
        f"{EXIT_RESTARTED}: an agent died mid-run and was restarted (fleet.restart), every agent ended well "
        f"(1 wins over it, it over {EXIT_LOST_DATA}).",
    )
    p.add_argument("scenario")
    p.add_argument("--out", required=True, help="output folder (run.mcap, agents.json, logs/)")
    p.add_argument("--duration", type=float, default=None, help="override the scenario's duration [s]")
    p.add_argument("--only", default=None, metavar="ROBOTS", help="start only these robots' agents (comma list)")
    p.add_argument("--no-recorder", action="store_true", help="do not start a recorder here")
    p.add_argument("--plain", action="store_true", help="plain status lines even on a terminal")
    p.add_argument(
        "--foxglove",
        type=int,
        nargs="?",
        const=8765,
        default=None,
        metavar="PORT",
        help="serve the fleet live to Foxglove over WebSocket on 127.0.0.1:PORT (default 8765)",
    )
    p.add_argument("--stats", default=None, metavar="DIR", help="agents write their figures (JSON) here at exit")
    p.add_argument(
        "--restart",
        choices=("on-failure", "never"),
        default=None,
        help="restart a robot's agent that dies mid-run (overrides the scenario's fleet.restart.policy; "
        "default on-failure)",
    )
    p.add_argument(
        "--startup-timeout",
        type=float,
        default=None,
        metavar="S",
        help=f"give up when agents are not up after S seconds (default {STARTUP_TIMEOUT_S:g}; with mavlink robots, "
        "their connect_timeout + arm_timeout + 15)",
    )
    p.add_argument(
        "--agent-zenoh-config",
        default=None,
        metavar="FILE",
        help="the Zenoh config file of the agents fleet up starts (their --zenoh-config; --connect to the router "
        f"is applied on top; beyond {MESH_MAX_AGENTS} agents they are started with --mode client, unless it sets a mode)",
    )
    transport.add_args(p)
    p.set_defaults(func=cmd_up)

    p = sub.add_parser(
        "set",
        help="change the running formation: a follower's leader or offset, or several (--file)",
        description="Ask a running `fleet up` to change its formation.  It checks the change against the tree it "
        "runs (known robots, no cycle, roots stay roots) and answers: accepted (every follower applies it at the "
        "instant printed, approaching its new slot) or rejected with the reason (the formation unchanged).  Exit "
        "status: 0 accepted, 2 rejected or bad flags, 1 no answer.",
    )
    p.add_argument("target", metavar="RUNDIR_OR_NS", help="the run's --out folder (its control.json), or a namespace")
    p.add_argument("--robot", default=None, help="the follower that changes")
    p.add_argument("--leader", default=None, help="its new leader")
    p.add_argument("--l", type=float, default=None, help="its new desired distance l^d [m]")
    p.add_argument(
        "--phi", type=float, default=None, help="its new desired angle phi^d [rad; CCW from the leader's heading]"
    )
    p.add_argument("--l-rate", type=float, default=None, help="dl^d/dt from the change on [m/s] (default 0)")
    p.add_argument("--phi-rate", type=float, default=None, help="dphi^d/dt from the change on [rad/s] (default 0)")
    p.add_argument("--file", default=None, metavar="CHANGE.yaml", help="robots: {NAME: {leader, offset: {l, phi}}}")
    p.add_argument("--timeout", type=float, default=SET_TIMEOUT_S, metavar="S", help="wait this long for the answer")
    transport.add_args(p)
    p.set_defaults(func=cmd_set)

    p = sub.add_parser(
        "agent",
        help="run one agent process (for a fleet spread over machines)",
        description="Run one agent.  `fleet agent mavlink-rover-emulator --help` shows the emulator's own flags "
        "(it takes no scenario).",
    )
    p.add_argument("kind", choices=(*KINDS, EMULATOR))
    add_agent_args(p)
    p.set_defaults(func=cmd_agent)
