"""What every agent process shares: its validated configuration, signals, the run's start and stop, its exit.

An agent is ``main(cfg: AgentConfig) -> int``: it opens one Zenoh session
(``with rt.session(...) as s:``, subscribed to the run's start and stop), declares its
publishers and subscribers, then its liveliness token (``rt.declare_token``, so a token
means "ready"), waits for the run's start epoch, and loops until SIGINT/SIGTERM or the
death of the `fleet up` that started it (``--exit-with-parent``); an agent started by
hand also leaves by itself a second after the run's stop order.

Run control is untrusted input too (``Runtime._on_stop``): an agent obeys a stop order only
when it is well formed and of its own run.  Under `fleet up` the run is the one of the start
message the agent started on (``RunStart.run_id``, random per run); a stop of another run,
or of none, is counted and ignored.  An agent started by hand with ``--start-at`` has no start
message: with ``--run-id ID`` it obeys only the stops of run ID; without, it obeys a well-formed
stop of any run sent after its ``--start-at`` (and not stamped in the future).  Every other
message it drops (malformed, out of range, stamped in the future) is counted in
``Runtime.rejects`` (its status and stats) and reported by a log line at most every 5 s.

A SIGINT or SIGTERM that arrives before ``Runtime`` installs its handlers (while the agent
starts: the scenario, the imports) is kept by the early handler ``run`` installs first, and the
agent then leaves as if it came just after (exit status 0, robot never driven).

An agent registers what its exit does as it declares things (``rt.on_exit``,
``rt.undeclare_at_exit``, ``rt.stats_at_exit``); leaving the session however it
happens (return, exception, signal) runs it, while the session is still open, in one
order for every agent (``ExitStep``): stop the robot (zero commands), final status,
undeclare the token and subscribers, close files and servers, write the stats.
"""

from __future__ import annotations

import argparse
import contextlib
import enum
import faulthandler
import gc
import json
import os
import resource
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, TypeVar

from fleet import messages, transport
from fleet.cliutil import CliError
from fleet.clock import Clock, WallClock, interrupt, ns
from fleet.scenario import Scenario

KINDS = ("sim_robot", "mavlink_bridge", "leader", "follower", "recorder", "foxglove_live")
ROBOT_KIND = {"sim": "sim_robot", "mavlink": "mavlink_bridge"}  # backend -> the agent kind that moves the robot
GIL_SWITCH_S = 0.0005
STOP_LINGER_S = 1.0  # a hand-started agent exits this long after the run's stop order (the recorder twice as long)


RUN_KINDS = ("recorder", "foxglove_live")  # agents of the run, not of one robot: their token is under ``_run``
ZERO_COMMANDS = 3  # zero-velocity commands sent at exit: one lost sample must not leave a robot driving


@dataclass
class AgentConfig:
    """A validated agent configuration; ``conf`` is the Zenoh config, ``start_at`` [s since the epoch] or None
    to wait for `fleet up`'s start message."""

    kind: str
    scenario: Scenario
    scenario_path: str
    name: str
    conf: Any
    start_at: float | None = None
    stats: Path | None = None
    exit_with_parent: bool = False
    out: Path | None = None
    url: str | None = None  # mavlink_bridge: the rover's URL, overriding the scenario's (compose, other hosts)
    configure_failsafe: bool = False  # mavlink_bridge: --configure-failsafe (or the scenario's field)
    # mavlink_bridge started again by `fleet up` after its predecessor died (--restarted): it takes back only a
    # rover left as a bridge leaves it (armed, GUIDED or HOLD); any other is someone else's
    restarted: bool = False
    clock: Clock = field(default_factory=WallClock)
    host: str = "127.0.0.1"
    port: int = 8765
    run_id: str | None = None  # with --start-at: the run whose stop orders count (--run-id)
    # sim_robot restarted by `fleet up` mid-run: start where the robot was (x [m], y [m], theta [rad]; world ENU)
    resume: tuple[float, float, float] | None = None


def controller_kind(sc: Scenario, robot: str) -> str:
    return "leader" if sc.robot(robot).leader is None else "follower"


def agent_cn(kind: str, name: str) -> str:
    """The agent's certificate common name in a keystore (``fleet.keys``): ``<robot>.<kind>``, ``_run.<kind>``."""
    from fleet.keys import cn_of

    return cn_of(transport.RUN if kind in RUN_KINDS else name, kind)


def robot_kinds(sc: Scenario, robot: str) -> tuple[str, str]:
    """The agents that make up one robot: what moves it and what controls it."""
    return ROBOT_KIND[sc.backend_of(robot)], controller_kind(sc, robot)


class ExitStep(enum.IntEnum):
    """The order of an agent's exit; within a step, the last registered runs first (as an ExitStack)."""

    STOP_ROBOT = 0  # zero commands, halt: first, so nothing after it can leave the robot driving
    FINAL_STATUS = 1  # the last status or pose, saying the robot stopped
    UNDECLARE = 2  # the liveliness token (declared last, so undeclared first), then the subscribers
    CLOSE = 3  # finish what the subscribers fed (files), stop servers and links
    STATS = 4  # the agent's figures, once nothing more can change them


class _Undeclarable(Protocol):
    def undeclare(self) -> object: ...


U = TypeVar("U", bound=_Undeclarable)


class ExitSteps:
    """What an agent does on its way out, run in ``ExitStep`` order whatever the order it was registered in.

    ``run`` runs every step even when one raises (a failed status put must not skip the undeclares, nor a
    failed stop the rest), then raises the first error; it runs each step once, so a second ``run`` is a no-op."""

    def __init__(self) -> None:
        self._steps: list[tuple[ExitStep, int, Callable[[], object]]] = []

    def add(self, step: ExitStep, fn: Callable[[], object]) -> None:
        self._steps.append((step, len(self._steps), fn))

    def run(self) -> None:
        steps = sorted(self._steps, key=lambda s: (s[0], -s[1]))
        self._steps.clear()
        first: BaseException | None = None
        for _, _, fn in steps:
            try:
                fn()
            except Exception as e:
                first = first or e
        if first is not None:
            raise first


class Seq:
    """A publisher's sequence numbers (``messages``' ``seq``): 0, 1, 2, ... one per message put."""

    def __init__(self) -> None:
        self.n = 0

    def __call__(self) -> int:
        n = self.n
        self.n += 1
        return n


def zero_commands(pub: Any, clock: Clock, seq: Seq | None = None) -> None:
    """Command zero velocity on ``pub`` (a ``cmd_vel`` publisher), ``ZERO_COMMANDS`` times."""
    now_ns = ns(clock.now())
    for _ in range(ZERO_COMMANDS):
        pub.put(messages.encode_cmd(0.0, 0.0, now_ns, seq=seq() if seq is not None else None))


# Signals that came before ``Runtime`` installed its handlers (``run`` installs ``_early_signal`` first).
_EARLY: list[int] = []


def _early_signal(signum: int, frame: object) -> None:
    _EARLY.append(signum)


def install_early_signals() -> None:
    """Keep a SIGINT/SIGTERM that comes while the agent starts, for ``Runtime`` to act on (no traceback)."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _early_signal)


class Runtime:
    """Signals, parent watch, start/stop messages, the exit steps; ``wake`` is set by anything that should end a
    wait."""

    def __init__(self, cfg: AgentConfig, wake: threading.Event | None = None) -> None:
        self.cfg = cfg
        self.keys = transport.Keys(cfg.scenario.fleet.namespace)
        self.wake = wake if wake is not None else threading.Event()
        self.stopping = False  # SIGINT/SIGTERM or parent gone: leave
        self.run_stopped = False  # `fleet up` ordered the robots to stop
        self.stopped_at = 0.0
        self.stopped_wall: float | None = None  # when that order came [s since the epoch; the agent's clock]
        self.linger = STOP_LINGER_S if cfg.kind != "recorder" else 2 * STOP_LINGER_S
        self.why = ""
        self._ppid = os.getppid() if cfg.exit_with_parent else None
        # Every message this agent drops, counted here and reported by a rate-limited line (its stats, its status).
        self.rejects = transport.Rejects(f"{cfg.kind} {cfg.name}")
        self._start = transport.Latest(
            messages.decode_run_start, cfg.clock.now, self.wake, self.rejects, self.keys.start
        )
        self.run_id: str | None = cfg.run_id  # the run whose stop orders count (set by the start message)
        self.bad_run = 0  # run-control messages dropped (malformed, or of another run)
        self.exit = ExitSteps()
        self.t0_cpu = time.process_time()
        self.t0_wall = time.time()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._on_signal)
        if _EARLY:  # a signal came before the handlers were installed: leave as if it came now
            self._on_signal(_EARLY[0], None)
            _EARLY.clear()
        # `fleet up` sends SIGUSR1 to an agent that has not stopped in time, before SIGKILL: every
        # thread's traceback then lands in the agent's log, so a hang says where it was.
        faulthandler.register(signal.SIGUSR1, all_threads=True)
        # A Zenoh callback thread waiting for the GIL gets it after at most this long (default 5 ms).
        sys.setswitchinterval(GIL_SWITCH_S)

    def _on_signal(self, signum: int, frame: object) -> None:
        # Flags only: no lock may be taken in a signal handler (clock.interrupt says why); waits poll them.
        self.stopping = True
        self.why = signal.Signals(signum).name
        interrupt()

    def _on_stop(self, sample: Any) -> None:
        try:
            stop = messages.decode_run_stop(sample.payload.to_bytes())
        except messages.MessageError as e:
            self._bad_run(f"not a stop order: {e}")  # counted, never acted on
            return
        why = self.stop_refused(stop, self.cfg.clock.now())
        if why:
            self._bad_run(why)
            return
        if not self.run_stopped:
            self.run_stopped = True
            self.stopped_at = time.monotonic()
            self.stopped_wall = self.cfg.clock.now()
        self.wake.set()

    def _bad_run(self, why: str) -> None:
        self.bad_run += 1
        self.rejects(self.keys.stop, why)

    def stop_refused(self, stop: messages.RunStop, now: float) -> str:
        """Why the well-formed ``stop`` is not to be obeyed at ``now`` [s since the epoch] ("" when it is)."""
        if messages.stamp_in_future(stop.at_ns * 1e-9, now):
            return "a stop order stamped in the future"
        run_id = self.run_id
        if run_id is None and self.cfg.start_at is None:
            started = self._start.value  # waiting for the start: the run that is announcing itself
            run_id = started.run_id if started is not None else None
        if run_id is not None:
            return "" if stop.run_id == run_id else f"a stop order of another run ({stop.run_id})"
        if self.cfg.start_at is not None:  # started by hand, no --run-id: any run's stop sent after our start
            ok = stop.at_ns * 1e-9 >= self.cfg.start_at - messages.FUTURE_TOLERANCE_S
            return "" if ok else "a stop order sent before this agent's --start-at"
        return "a stop order before any start"

    def subscribe_run(self, session: Any) -> list[Any]:
        return [
            session.declare_subscriber(self.keys.start, self._start),
            session.declare_subscriber(self.keys.stop, self._on_stop),
        ]

    @contextlib.contextmanager
    def session(self, what: str) -> Iterator[Any]:
        """The agent's one Zenoh session, subscribed to the run's start and stop (``what``: for the error message).

        Leaving it, however that happens, runs the exit steps before the session closes, so the zero commands
        and the final status still go out; they also run when the session cannot open (a server registered
        before it is still stopped, the stats still written)."""
        try:
            with transport.open_session(self.cfg.conf, what) as s:
                try:
                    for sub in self.subscribe_run(s):
                        self.undeclare_at_exit(sub)
                    yield s
                finally:
                    self.exit.run()
        finally:
            self.exit.run()  # a no-op unless the session never opened

    def on_exit(self, step: ExitStep, fn: Callable[[], object]) -> None:
        """Run ``fn`` at exit, in ``step``'s place of the exit order."""
        self.exit.add(step, fn)

    def undeclare_at_exit(self, x: U) -> U:
        """Undeclare ``x`` (a subscriber, a token) at exit; returns ``x``."""
        self.exit.add(ExitStep.UNDECLARE, x.undeclare)
        return x

    def declare_token(self, session: Any) -> Any:
        """This agent's liveliness token (``<ns>/<robot or _run>/alive/<kind>``), undeclared at exit.  Declare it
        once everything else is declared: a token means "ready"."""
        robot = transport.RUN if self.cfg.kind in RUN_KINDS else self.cfg.name
        return self.undeclare_at_exit(session.liveliness().declare_token(self.keys.alive(robot, self.cfg.kind)))

    def stats_at_exit(self, figures: Callable[[], dict[str, Any]]) -> None:
        """Write ``figures()`` and why the agent left as its stats (``--stats``), last of the exit."""
        self.exit.add(ExitStep.STATS, lambda: self.write_stats({**figures(), "why": self.why}))

    def check(self) -> bool:
        """False once the agent should leave (signal, or the parent `fleet up` died)."""
        if self._ppid is not None and os.getppid() != self._ppid:
            self.stopping = True
            self.why = "parent exited"
        elif self._ppid is None and self.run_stopped and time.monotonic() - self.stopped_at > self.linger:
            # Started by hand (no `fleet up` to send SIGTERM): leave once the run is over.
            self.stopping = True
            self.why = "run stopped"
        return not self.stopping

    def wait_start(self) -> float | None:
        """The run's start [s since the epoch], or None when told to leave first."""
        if self.cfg.start_at is not None:
            return _frozen(self.cfg.start_at)
        while self.check():
            v = self._start.value
            if v is not None:
                self.run_id = v.run_id
                return _frozen(float(v.start))
            self._start.event.wait(0.1)
            self._start.event.clear()
        return None

    def usage(self) -> dict[str, float]:
        ru = resource.getrusage(resource.RUSAGE_SELF)
        wall = max(time.time() - self.t0_wall, 1e-9)
        cpu = time.process_time() - self.t0_cpu
        return {"cpu_s": cpu, "wall_s": wall, "cpu_frac": cpu / wall, "maxrss_mb": ru.ru_maxrss / 1024.0}

    def write_stats(self, extra: dict[str, Any]) -> None:
        if self.cfg.stats is None:
            return
        d = {"name": self.cfg.name, "kind": self.cfg.kind, "pid": os.getpid(), **self.usage(), **extra}
        tmp = self.cfg.stats.with_suffix(".tmp")
        tmp.write_text(json.dumps(d))
        tmp.replace(self.cfg.stats)


def _frozen(start: float) -> float:
    """``start``, once every object the agent made so far (its modules, the scenario's models, its session's
    wrappers: ~10^5 objects) is moved out of the cyclic garbage collector's reach (``gc.freeze``).  A full
    collection would otherwise walk them all, a pause of several ms in the control loop now and then (a
    missed deadline; an agent's faulthandler dump once showed it "Garbage-collecting"); what the loop
    allocates afterwards is collected as before."""
    gc.collect()
    gc.freeze()
    return start


# --------------------------------------------------------------------------- command line


def add_args(p: argparse.ArgumentParser) -> None:
    """`fleet agent KIND ...` and `python -m fleet.agents.<kind> ...` take the same flags."""
    p.add_argument("--scenario", required=True, help="scenario YAML")
    p.add_argument("--name", default=None, help="robot name (not for the recorder)")
    p.add_argument("--out", default=None, help="recorder: output folder (writes run.mcap)")
    p.add_argument("--ws-host", default="127.0.0.1", help="foxglove_live: WebSocket address (loopback by default)")
    p.add_argument("--port", type=int, default=8765, help="foxglove_live: WebSocket port (0: any free port)")
    p.add_argument(
        "--start-at", type=float, default=None, help="run start [s since the Unix epoch]; default: wait for `fleet up`"
    )
    p.add_argument("--stats", default=None, help="write this agent's figures (rate, CPU, memory) as JSON here at exit")
    p.add_argument(
        "--exit-with-parent", action="store_true", help="stop the robot and exit when the parent process dies"
    )
    p.add_argument(
        "--run-id",
        default=None,
        help="with --start-at: obey only the stop orders of this run (default: any run's stop sent after --start-at)",
    )
    p.add_argument(
        "--url",
        default=None,
        help="mavlink_bridge: the rover's MAVLink URL (tcp:HOST:PORT, udpin:HOST:PORT, /dev/ttyUSB0), "
        "overriding the scenario's",
    )
    p.add_argument(
        "--configure-failsafe",
        action="store_true",
        help="mavlink_bridge: set the rover's GCS failsafe (SYSID_MYGCS, FS_GCS_ENABLE, FS_ACTION Hold, "
        "FS_GCS_TIMEOUT) at start, as mavlink.configure_failsafe: true does; it changes the autopilot's parameters",
    )
    p.add_argument(
        "--restarted",
        action="store_true",
        help="mavlink_bridge: started by fleet up after the bridge before it died: a rover found disarmed or in "
        "another mode than GUIDED or HOLD has been taken over, and the bridge leaves it alone (exit 0)",
    )
    p.add_argument(
        "--resume-pose",
        default=None,
        metavar="X,Y,THETA",
        help="sim_robot: start at this pose [m, m, rad; world ENU] instead of the scenario's (fleet up's restart)",
    )
    transport.add_args(p)


def _resume_pose(text: str | None, kind: str) -> tuple[float, float, float] | None:
    """``--resume-pose X,Y,THETA`` as three finite numbers (sim_robot only); ValueError otherwise."""
    if text is None:
        return None
    if kind != "sim_robot":
        raise ValueError("--resume-pose applies only to sim_robot")
    try:
        x, y, th = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--resume-pose {text!r}: want X,Y,THETA (three numbers)") from None
    if not all(abs(v) <= messages.POS_MAX for v in (x, y, th)):  # NaN and inf fail too
        raise ValueError(f"--resume-pose {text!r}: want finite numbers")
    return x, y, th


def config_from_args(kind: str, a: argparse.Namespace) -> AgentConfig:
    """Validate an agent's flags against its scenario; raises ScenarioError, ValueError or TransportError."""
    from fleet import scenario

    sc = scenario.load(a.scenario)
    if kind == "recorder":
        if a.out is None:
            raise ValueError("the recorder needs --out DIR")
        name = "_recorder"
    elif kind == "foxglove_live":
        if not 0 <= a.port <= 65535:
            raise ValueError(f"--port must be 0-65535, got {a.port}")
        name = "_foxglove"
    else:
        if a.name is None:
            raise ValueError(f"agent {kind} needs --name ROBOT (one of {', '.join(r.name for r in sc.robots)})")
        try:
            sc.robot(a.name)
        except KeyError:
            raise ValueError(
                f"{a.scenario}: no robot {a.name!r} (robots: {', '.join(r.name for r in sc.robots)})"
            ) from None
        name = a.name
        if kind in ("leader", "follower") and controller_kind(sc, name) != kind:
            want = controller_kind(sc, name)
            raise ValueError(f"robot {name!r} is a {'root' if want == 'leader' else 'follower'}; run it as `{want}`")
        if kind in ROBOT_KIND.values() and ROBOT_KIND[sc.backend_of(name)] != kind:
            want = ROBOT_KIND[sc.backend_of(name)]
            raise ValueError(f"robot {name!r} has backend {sc.backend_of(name)}; run it as `{want}`")
    run_id = getattr(a, "run_id", None)
    if run_id is not None and (a.start_at is None or not messages.RUN_ID.fullmatch(run_id)):
        raise ValueError("--run-id takes 1-64 lowercase hex digits, with --start-at")
    url = getattr(a, "url", None)
    if url is not None:
        if kind != "mavlink_bridge":
            raise ValueError("--url applies only to mavlink_bridge")
        url = scenario.check_mavlink_url(url)
    configure_failsafe = bool(getattr(a, "configure_failsafe", False))
    if configure_failsafe and kind != "mavlink_bridge":
        raise ValueError("--configure-failsafe applies only to mavlink_bridge")
    restarted = bool(getattr(a, "restarted", False))
    if restarted and kind != "mavlink_bridge":
        raise ValueError("--restarted applies only to mavlink_bridge")
    return AgentConfig(
        kind=kind,
        scenario=sc,
        scenario_path=a.scenario,
        name=name,
        conf=transport.config_from_args(a, agent_cn(kind, name), transport.scenario_file(sc, a.scenario)),
        start_at=a.start_at,
        stats=Path(a.stats) if a.stats else None,
        exit_with_parent=a.exit_with_parent,
        out=Path(a.out) if a.out else None,
        host=a.ws_host,
        port=a.port,
        url=url,
        configure_failsafe=configure_failsafe,
        restarted=restarted,
        run_id=run_id,
        resume=_resume_pose(getattr(a, "resume_pose", None), kind),
    )


def run(kind: str, a: argparse.Namespace) -> int:
    install_early_signals()  # first: a signal from here on is kept until Runtime acts on it
    import importlib

    from fleet.scenario import ScenarioError

    try:
        transport.init_log(getattr(a, "log_level", None))
        cfg = config_from_args(kind, a)
        # Zenoh's threads, by the session's mode: set before the agent's first session opens (transport.ZENOH_RUNTIME)
        os.environ.setdefault("ZENOH_RUNTIME", transport.runtime_for(cfg.conf))
        mod = importlib.import_module(f"fleet.agents.{kind}")
        return int(mod.main(cfg) or 0)
    except (ScenarioError, ValueError, CliError) as e:  # CliError: a config file, keystore or certificate
        print(f"error: {e}", file=sys.stderr)
        return 2
    except transport.TransportError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # a SIGINT before even the early handler: no robot driven yet
        return 130


def cli(kind: str, argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog=f"python -m fleet.agents.{kind}", description=f"one {kind} agent process")
    add_args(p)
    return run(kind, p.parse_args(argv))
