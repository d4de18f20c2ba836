"""Zenoh sessions, key expressions and the shared transport flags.

Keys: ``Keys`` builds every key expression (``ns`` = the scenario's ``fleet.namespace``,
``fleet`` by default); the key table in docs/zenoh.md says which payload each carries
(``fleet.messages``), who publishes it and who listens.

Every process defines its transport the same way (``add_args``: ``--zenoh-config``,
``--secure``, ``--mode``, ``--connect``, ``--listen``, ``--multicast``, ``--log-level``) and
opens one session with ``open_session``, used as ``with open_session(...) as s:``.  Its config
(``config_from_args``) starts from a Zenoh config file (``--zenoh-config``, else
``$ZENOH_CONFIG``, else the scenario's ``fleet.zenoh_config``; with ``--secure``, the agent's
own from the keystore, ``fleet.keys``) and ``make_config`` applies the flags on top: a flag
given wins, a project default only fills what the file leaves to Zenoh (docs/zenoh.md has
the table).  Multicast scouting is off unless asked for (it fails on loopback-only hosts);
endpoints are explicit.  A ``--connect`` endpoint that cannot be reached is an error after
``connect_timeout`` seconds, in every mode, rather than a silent retry loop.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import re
import secrets
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import zenoh

from fleet.cliutil import CliError

RUN = "_run"


# Zenoh's runtime threads for an agent (zenoh-runtime reads $ZENOH_RUNTIME once, at the process's first session).
# A client or peer: its five runtimes (app, acc, tx, rx, net) handed over to one worker thread.  Its links carry a
# few hundred small messages a second, which one thread reads and writes without falling behind; every hand-off
# between Zenoh's threads is a wake-up, and on two cores with 40 agents the wake-ups are the cost
# (docs/performance.md: 40 % fewer context switches per agent, 5 % less CPU; a chain of 16 held where with one
# receiving thread per agent it was at the edge).  An agent that is a router (``--mode router``: a host's recorder in a multi-host fleet)
# carries every agent of its host, and on one worker its reading starved its sending: the host's poses were lost
# for seconds on a loaded machine (tests/test_multihost.py).  It keeps one receiving thread and its own sending
# thread, as does `fleet up`'s router (Zenoh's defaults).  A $ZENOH_RUNTIME the user sets wins.
ZENOH_RUNTIME = (
    "(app: (worker_threads: 1), acc: (handover: app), tx: (handover: app), rx: (handover: app), net: (handover: app))"
)
ZENOH_RUNTIME_ROUTER = "(rx: (worker_threads: 1))"


def mode_of(conf: zenoh.Config) -> str | None:
    """The mode ``conf`` sets (None: it sets none, or it cannot be read: Zenoh's default, a peer)."""
    try:
        mode = json.loads(conf.get_json("mode"))
    except Exception:
        return None
    return mode if isinstance(mode, str) else None


def runtime_for(conf: zenoh.Config) -> str:
    """The $ZENOH_RUNTIME for an agent whose session ``conf`` opens (see ``ZENOH_RUNTIME``)."""
    return ZENOH_RUNTIME_ROUTER if mode_of(conf) == "router" else ZENOH_RUNTIME


class TransportError(Exception):
    """A session that cannot be opened (bad endpoint, nobody listening): one line for the user."""


@dataclass(frozen=True, slots=True)
class Keys:
    ns: str = "fleet"

    def pose(self, robot: str) -> str:
        return f"{self.ns}/{robot}/pose"

    def cmd_vel(self, robot: str) -> str:
        return f"{self.ns}/{robot}/cmd_vel"

    def formation(self, robot: str) -> str:
        return f"{self.ns}/{robot}/formation"

    def status(self, robot: str) -> str:
        return f"{self.ns}/{robot}/status"

    def beacon(self, robot: str) -> str:
        """A robot's pose at ``fleet.neighbour_rate_hz`` (the same payload as ``pose``): the other robots' safety
        filters read this, not the full-rate pose, so the fleet's pose traffic grows as N^2 times the beacon rate."""
        return f"{self.ns}/{robot}/beacon"

    def reference(self, robot: str) -> str:
        """A follower's reference: its slot as a unicycle state (``fleet.chain.slot_of``), a pose payload."""
        return f"{self.ns}/{robot}/reference"

    def robot_status(self, robot: str) -> str:
        """A robot agent's own state (a bridge's link, arming, takeover), beside the controller's ``status``."""
        return f"{self.ns}/{robot}/status/robot"

    @property
    def all_robot_status(self) -> str:
        return f"{self.ns}/*/status/robot"

    def alive(self, robot: str, kind: str) -> str:
        return f"{self.ns}/{robot}/alive/{kind}"

    def alive_of(self, robot: str) -> str:
        return f"{self.ns}/{robot}/alive/*"

    @property
    def all_alive(self) -> str:
        return f"{self.ns}/*/alive/*"

    @property
    def all_pose(self) -> str:
        return f"{self.ns}/*/pose"

    @property
    def all_formation(self) -> str:
        return f"{self.ns}/*/formation"

    @property
    def all_status(self) -> str:
        return f"{self.ns}/*/status"

    @property
    def start(self) -> str:
        return f"{self.ns}/{RUN}/start"

    @property
    def stop(self) -> str:
        return f"{self.ns}/{RUN}/stop"

    def split(self, key: str) -> tuple[str, str]:
        """``<ns>/<robot>/<kind>[/...]`` -> (robot, kind)."""
        rest = key[len(self.ns) + 1 :].split("/")
        return rest[0], rest[1] if len(rest) > 1 else ""


# --------------------------------------------------------------------------- configuration

ZENOH_CONFIG_ENV = "ZENOH_CONFIG"  # zenoh's own variable (zenoh.Config.from_env)
DEFAULT_CONNECT_TIMEOUT_S = 5.0
LEASE_MS = 1000  # a frozen peer is noticed after the lease; 1 s instead of zenoh's 10 s (liveliness DELETE)
_ZENOH_LEASE_MS = 10_000  # zenoh's default lease: a file that leaves it gets ours
# A router's queue per link and priority [batches]: 16 (zenoh's largest) instead of zenoh's 2, for the data
# priorities.  Every pose is express, one batch each, so 2 batches was 2 messages: on a busy machine the router's
# sending thread fell behind for the recorder's link (2,000 messages a second at 20 followers) and dropped 11-43 %
# of what the recorder should have had; with 16, 1.3-18 % in the same runs (docs/performance.md, "Third round").
ROUTER_QUEUE = 16
ROUTER_QUEUED = ("data_high", "data", "data_low")
_ZENOH_QUEUE = 2


class ConfigError(CliError):
    """A Zenoh config file, keystore or transport flag that cannot be used: one line naming it (exit 2)."""


def add_args(p: argparse.ArgumentParser) -> None:
    """The transport flags every process shares (how they combine with a config file: docs/zenoh.md)."""
    g = p.add_argument_group("Zenoh transport")
    g.add_argument(
        "--zenoh-config",
        default=None,
        metavar="FILE",
        help=f"a Zenoh config file (JSON5, Zenoh's format); default ${ZENOH_CONFIG_ENV}, then the scenario's "
        "fleet.zenoh_config. The flags below are applied on top",
    )
    g.add_argument(
        "--secure",
        default=None,
        metavar="KEYSTORE",
        help="mutual TLS and access control with this agent's certificate from KEYSTORE (`fleet keys init`)",
    )
    g.add_argument(
        "--mode",
        choices=("peer", "client", "router"),
        default=None,
        help="Zenoh mode (default: the config file's, else peer for agents and router for fleet up)",
    )
    g.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to connect to, e.g. tcp/10.0.0.5:7447 (replaces the config file's)",
    )
    g.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (replaces the config file's)",
    )
    g.add_argument("--multicast", action="store_true", help="enable multicast scouting (off by default)")
    g.add_argument(
        "--id",
        default=None,
        metavar="HEX",
        help="this session's Zenoh ID, 1-32 hex digits (default: the config file's, else a random one); fleet up "
        "gives its recorder and live view one, which its router sends to batched",
    )
    g.add_argument(
        "--connect-timeout",
        type=float,
        default=None,
        metavar="S",
        help=f"give up on --connect after S seconds (default: the file's, else {DEFAULT_CONNECT_TIMEOUT_S:g})",
    )
    g.add_argument(
        "--log-level",
        default=None,
        metavar="LEVEL",
        help="Zenoh's own log (error, warn, info, debug, trace, or a RUST_LOG filter); RUST_LOG wins when set",
    )


def init_log(level: str | None) -> None:
    """Turn Zenoh's logging on (zenoh writes it on stdout) when ``level`` is given or ``RUST_LOG`` is set; else leave it off."""
    if level is not None or os.environ.get("RUST_LOG"):
        zenoh.init_log_from_env_or(level or "error")


def _get(conf: zenoh.Config, key: str) -> Any:
    return json.loads(conf.get_json(key))


def load_file(path: str | Path, what: str = "--zenoh-config", check_files: bool = True) -> zenoh.Config:
    """A Zenoh config file (JSON5 or YAML, Zenoh's format); a ConfigError naming it when it cannot be used."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{what} {p}: {'is a directory' if p.is_dir() else 'no such file'}; want a Zenoh JSON5 file")
    try:
        conf = zenoh.Config.from_file(str(p))
    except zenoh.ZError as e:
        raise ConfigError(f"{what} {p}: not a Zenoh config: {_first_line(e)}") from None
    if check_files:
        check_tls_files(conf, f"{what} {p}")
    return conf


TLS_FILES = (
    "root_ca_certificate",
    "connect_certificate",
    "connect_private_key",
    "listen_certificate",
    "listen_private_key",
)


def check_tls_files(conf: zenoh.Config, where: str) -> None:
    """Every TLS file the config names can be read: else one line naming it (zenoh would say less, later)."""
    for k in TLS_FILES:
        v = _get(conf, f"transport/link/tls/{k}")
        if isinstance(v, str):
            try:
                with open(v, "rb"):
                    pass
            except OSError as e:
                raise ConfigError(f"{v}: cannot read ({e.strerror}): transport/link/tls/{k} of {where}") from None


def user_config(flag: str | None, scenario_file: Path | None = None) -> tuple[zenoh.Config | None, str]:
    """The config file a process starts from, and where it came from: ``--zenoh-config``, else ``$ZENOH_CONFIG``,
    else the scenario's ``fleet.zenoh_config`` (already resolved against the scenario's folder), else none."""
    if flag is not None:
        return load_file(flag), f"--zenoh-config {flag}"
    env = os.environ.get(ZENOH_CONFIG_ENV)
    if env:
        return load_file(env, ZENOH_CONFIG_ENV), f"{ZENOH_CONFIG_ENV}={env}"
    if scenario_file is not None:
        return load_file(scenario_file, "fleet.zenoh_config"), f"fleet.zenoh_config {scenario_file}"
    return None, ""


def make_config(
    mode: str | None = "peer",
    connect: Iterable[str] = (),
    listen: Iterable[str] = (),
    multicast: bool = False,
    connect_timeout: float | None = None,
    base: zenoh.Config | None = None,
    default_mode: str = "peer",
    zid: str | None = None,
) -> zenoh.Config:
    """The project's settings on top of ``base`` (a config file's, or zenoh's defaults).

    A flag that is given always wins (``mode``, ``connect``, ``listen`` and ``zid`` replace the file's); a project
    default (mode ``default_mode``, multicast scouting off, a 1 s lease, the connect timeout and exit on
    failure) is applied only where the file leaves zenoh's default."""
    connect, listen = list(connect), list(listen)
    conf = base if base is not None else zenoh.Config()
    try:
        if mode is not None or _get(conf, "mode") is None:
            conf.insert_json5("mode", json.dumps(mode or default_mode))
        if multicast or _get(conf, "scouting/multicast/enabled") is None:
            conf.insert_json5("scouting/multicast/enabled", "true" if multicast else "false")
        if connect:
            conf.insert_json5("connect/endpoints", json.dumps(connect))
        if _get(conf, "connect/endpoints"):
            if connect_timeout is not None or _get(conf, "connect/timeout_ms") is None:
                ms = max(1, round((connect_timeout or DEFAULT_CONNECT_TIMEOUT_S) * 1000))
                conf.insert_json5("connect/timeout_ms", json.dumps({"router": ms, "peer": ms, "client": ms}))
            if _get(conf, "connect/exit_on_failure") is None:
                conf.insert_json5("connect/exit_on_failure", json.dumps({"router": True, "peer": True, "client": True}))
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(listen))
        if zid is not None:
            conf.insert_json5("id", json.dumps(check_zid(zid)))
        if _get(conf, "transport/link/tx/lease") == _ZENOH_LEASE_MS:
            conf.insert_json5("transport/link/tx/lease", str(LEASE_MS))
        if mode_of(conf) == "router":
            for prio in ROUTER_QUEUED:  # where the file leaves zenoh's 2 batches
                key = f"transport/link/tx/queue/size/{prio}"
                if _get(conf, key) == _ZENOH_QUEUE:
                    conf.insert_json5(key, str(ROUTER_QUEUE))
    except zenoh.ZError as e:
        raise TransportError(f"bad Zenoh configuration: {_first_line(e)}") from None
    return conf


ZID = re.compile(r"[0-9a-f]{1,32}")  # a Zenoh ID: a nonzero 128-bit number, in lowercase hex


def check_zid(text: str) -> str:
    """``text`` as a Zenoh ID (``--id``); ConfigError otherwise."""
    if not ZID.fullmatch(text) or int(text, 16) == 0:
        raise ConfigError(f"--id {text!r}: want 1-32 lowercase hex digits, not all zeros")
    return text


def new_zid() -> str:
    """A random Zenoh ID (128 bits, its first digit nonzero so that it prints as given)."""
    return f"{secrets.randbelow(15) + 1:x}{secrets.token_hex(16)[1:]}"


BATCHED_EGRESS_RULE = "fleet-batched-egress"


def batch_egress_to(conf: zenoh.Config, zids: Iterable[str]) -> None:
    """Make the router of ``conf`` send its put messages to the sessions ``zids`` batched, express or not.

    For the recorder and the live view, which need every message and no message early.  An express message
    (every pose and command) goes out in a batch of its own: at 20 followers the recorder's link carries
    2,000 batches a second, each a write for the router and a wake-up for the recorder, and a router queue
    that holds 16 batches holds 16 messages (``ROUTER_QUEUE``).  Batched, the router fills a batch with what
    came in while its last write was going out.  Zenoh's ``qos/network`` rules do it on the router's egress;
    a rule of the config file's own is kept, this one added after it."""
    zids = list(zids)
    if not zids:
        return
    rules = _get(conf, "qos/network") or []
    rules = [r for r in rules if r.get("id") != BATCHED_EGRESS_RULE]
    rules.append(
        {
            "id": BATCHED_EGRESS_RULE,
            "zids": zids,
            "messages": ["put"],
            "flows": ["egress"],
            "overwrite": {"express": False},
        }
    )
    try:
        conf.insert_json5("qos/network", json.dumps(rules))
    except zenoh.ZError as e:
        raise TransportError(f"bad Zenoh configuration: {_first_line(e)}") from None


def listen_endpoints(conf: zenoh.Config) -> list[str]:
    """The endpoints ``conf`` listens on, when a file or a flag set them (zenoh's per-mode default: [])."""
    v = _get(conf, "listen/endpoints")
    return [str(x) for x in v] if isinstance(v, list) else []


def secure_config(keystore: str | Path, cn: str) -> zenoh.Config:
    """Agent ``cn``'s config from ``keystore`` (``fleet.keys``), checked, its file paths resolved there."""
    from fleet import keys

    ks = Path(keystore)
    keys.check(ks, cn)
    conf = load_file(keys.agent_config_path(ks, cn), "--secure", check_files=False)  # paths relative to the keystore
    keys.resolve_tls_paths(conf, ks)
    check_tls_files(conf, f"--secure {ks}")
    return conf


def check_secure_endpoints(connect: Iterable[str], listen: Iterable[str]) -> None:
    """Under ``--secure`` every link is TLS: a plain endpoint would carry no certificate (the router's policy
    denies everything of such a link) and no encryption."""
    for flag, eps in (("--connect", connect), ("--listen", listen)):
        for ep in eps:
            if not ep.startswith("tls/"):
                raise ConfigError(f"{flag} {ep}: --secure links are TLS only; give tls/HOST:PORT")


def scenario_file(sc: Any, scenario_path: str | Path) -> Path | None:
    """The scenario's ``fleet.zenoh_config``, resolved against the scenario file's folder (None when unset)."""
    f = sc.fleet.zenoh_config
    return None if f is None else Path(scenario_path).parent / f


def config_from_args(
    a: argparse.Namespace, cn: str = "", scenario_file: Path | None = None, default_mode: str = "peer"
) -> zenoh.Config:
    """A process's Zenoh config from its flags: ``--secure`` (agent ``cn``'s keystore config) or the user's config
    file (``user_config``), with the flags on top (``make_config``)."""
    secure = getattr(a, "secure", None)
    flag = getattr(a, "zenoh_config", None)
    if secure is not None:
        if flag is not None:
            raise ConfigError("--secure and --zenoh-config: give one (a keystore holds each agent's Zenoh config)")
        sconf = secure_config(secure, cn)
        want = _get(sconf, "mode")
        if a.mode is not None and a.mode != want:
            # A peer would also talk to other peers directly, past the router that enforces the access policy.
            raise ConfigError(f"--secure runs this process in {want} mode (the keystore's); --mode {a.mode} cannot")
        base: zenoh.Config | None = sconf
    else:
        base, _ = user_config(flag, scenario_file)
    if secure is not None:
        check_secure_endpoints(a.connect, a.listen)
    conf = make_config(
        a.mode, a.connect, a.listen, a.multicast, a.connect_timeout, base, default_mode, getattr(a, "id", None)
    )
    if secure is not None and _get(conf, "mode") == "client" and not _get(conf, "connect/endpoints"):
        raise ConfigError(
            f"--secure {secure}: give --connect tls/HOST:PORT (the router; or `fleet keys init --connect`)"
        )
    return conf


def _first_line(e: BaseException) -> str:
    msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    cut = msg.find(" at /")  # drop zenoh's Rust source location
    return msg[:cut] if cut > 0 else msg


def open_session(conf: zenoh.Config, what: str = "") -> zenoh.Session:
    """``zenoh.open`` with a one-line TransportError for endpoints that are malformed or unreachable."""
    try:
        return zenoh.open(conf)
    except zenoh.ZError as e:
        raise TransportError(f"cannot open the Zenoh session{' ' + what if what else ''}: {_first_line(e)}") from None


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


# --------------------------------------------------------------------------- receiving


class Rejects:
    """Received messages that were dropped (malformed, out of range, stamped in the future): counted, and
    reported by a log line at most every ``every_s`` seconds (on stderr, the agent's log), never fatal.

    ``count`` is the total (an agent's status and stats carry it)."""

    def __init__(self, who: str, every_s: float = 5.0) -> None:
        self.who = who
        self.every_s = every_s
        self.count = 0
        self._since = 0  # since the last line
        self._last_line: float | None = None
        self._lock = threading.Lock()

    def __call__(self, what: str, why: str) -> None:
        with self._lock:
            self.count += 1
            self._since += 1
            now = time.monotonic()
            if self._last_line is not None and now - self._last_line < self.every_s:
                return
            n, self._since, self._last_line = self._since, 0, now
        line = f"{self.who}: dropped {n} bad message(s) (total {self.count}); last on {what}: {why}"
        with contextlib.suppress(OSError, ValueError):  # a closed stderr must not make a bad message fatal
            print(line[:500], file=sys.stderr, flush=True)


def _why(e: BaseException) -> str:
    return str(e).splitlines()[0][:200] if str(e) else type(e).__name__


class Wake(Protocol):
    """What a ``Latest`` sets on every arrival: a ``threading.Event``, or an object that acts on the arrival
    itself (the follower's ``HotWake``: its tick in the callback)."""

    def set(self) -> None: ...
    def is_set(self) -> bool: ...
    def wait(self, timeout: float | None = None) -> bool: ...
    def clear(self) -> None: ...


class Latest:
    """The newest payload of one key, stored by a tiny callback; ``event`` is set on every arrival.

    ``decode`` runs in the callback (orjson: microseconds), so readers get a parsed value;
    ``received`` [s since the epoch] is the callback's wall-clock arrival time.  A payload that does
    not decode, or whose ``stamp`` is more than ``messages.FUTURE_TOLERANCE_S`` after the receiver's
    clock (clock skew is allowed that much; more is not a time this message can have been sent at),
    is counted in ``bad`` (and ``rejects``, when given), never stored.
    """

    def __init__(
        self,
        decode: Callable[[bytes], Any],
        clock_now: Callable[[], float],
        event: Wake | None = None,
        rejects: Rejects | None = None,
        what: str = "",
    ):
        self._decode = decode
        self._now = clock_now
        self.event: Wake = event if event is not None else threading.Event()
        self.value: Any = None
        self.received: float | None = None
        self.count = 0
        self.bad = 0
        self.rejects = rejects
        self.what = what

    def __call__(self, sample: zenoh.Sample) -> None:
        from fleet.messages import stamp_in_future

        try:
            v = self._decode(sample.payload.to_bytes())
        except Exception as e:  # a malformed message is counted, never fatal
            self._reject(_why(e))
            return
        now = self._now()
        if stamp_in_future(getattr(v, "stamp", None), now):
            self._reject(f"stamped {v.stamp - now:.3g} s in the future")
            return
        self.value = v
        self.received = now
        self.count += 1
        self.event.set()

    def _reject(self, why: str) -> None:
        self.bad += 1
        if self.rejects is not None:
            self.rejects(self.what, why)


class Newest:
    """The newest payload of one key, kept by zenoh (a ``RingChannel(1)``: no Python callback per message) and
    decoded when the agent's loop asks for it (``poll``, once a tick): for what the loop reads but that need not
    wake it, such as a controller's own robot's pose.  A callback per message would take the GIL from the
    loop 50 times a second per key for a value read at the tick anyway.  ``value`` is the newest that decoded
    (None before); what does not decode, or is stamped in the future (as ``Latest``), is counted in ``bad``
    (and ``rejects``, when given), never stored."""

    def __init__(
        self, decode: Callable[[bytes], Any], clock_now: Callable[[], float], rejects: Rejects | None, what: str
    ) -> None:
        self._decode = decode
        self._now = clock_now
        self.rejects = rejects
        self.what = what
        self.value: Any = None
        self.count = 0
        self.bad = 0
        self._sub: Any = None

    def declare(self, session: zenoh.Session) -> Any:
        """Subscribe to ``what`` (returns the subscriber, for undeclaring)."""
        self._sub = session.declare_subscriber(self.what, zenoh.handlers.RingChannel(1))
        return self._sub

    def poll(self) -> Any:
        """Take what came since the last poll (the newest only) and return ``value``."""
        from fleet.messages import stamp_in_future

        sample = self._sub.try_recv() if self._sub is not None else None
        if sample is None:
            return self.value
        try:
            v = self._decode(sample.payload.to_bytes())
        except Exception as e:  # a malformed message is counted, never fatal
            self._reject(_why(e))
            return self.value
        now = self._now()
        if stamp_in_future(getattr(v, "stamp", None), now):
            self._reject(f"stamped {v.stamp - now:.3g} s in the future")
            return self.value
        self.value = v
        self.count += 1
        return v

    def _reject(self, why: str) -> None:
        self.bad += 1
        if self.rejects is not None:
            self.rejects(self.what, why)


def direct(callback: Callable[[Any], Any]) -> Any:
    """A subscriber handler that runs ``callback`` in Zenoh's own receiving thread, not zenoh-python's default
    thread per subscriber behind a queue: for the one callback per agent on the pose -> cmd_vel path (a
    follower's leader pose, a sim_robot's command).  Each hand-off between threads is a wake-up, the cost on two
    shared cores; this saves one per message.  ``callback`` must never wait on anything but a short lock: while
    it runs, the agent's Zenoh thread reads and sends nothing (``ZENOH_RUNTIME``: one worker)."""
    return zenoh.handlers.Callback(callback, indirect=False)


class PoseOut:
    """A robot agent's pose publisher: every pose on ``Keys.pose`` (its controller, its followers, the recorder) and,
    with a ``beacon_period`` [s] (``FleetCfg.beacon_period``), a pose payload on ``Keys.beacon`` for the other
    robots' safety filters (``PoseBook``) on the grid ``start + k * beacon_period`` (``schedule.Every``; the
    run's start from ``start_at``, the same grid for every robot).

    Two ways to meet the grid: ``put`` sends the pose it is given as the beacon too when the grid's instant has
    come (a bridge, whose poses come with the rover's telemetry); or the agent's own timer wakes at ``next_beacon``
    and sends the pose of that instant with ``put_beacon`` (``timed=True``: a sim_robot).  Every robot's timer
    beacon then goes out within a millisecond of the others, so a controller reads the fleet's beacons in a few
    wake-ups instead of one each: its poses, by contrast, go out down the chain through the whole period.
    ``last=True`` (a final pose at rest) goes on both, due or not."""

    def __init__(
        self, session: zenoh.Session, keys: Keys, robot: str, beacon_period: float | None, timed: bool = False
    ) -> None:
        from fleet.schedule import Every

        self.pub = session.declare_publisher(keys.pose(robot), express=True)
        # The beacons are not express: Zenoh's batching (1 ms) lets the router write the fleet's beacons on the grid's
        # instant to each controller in a few batches, not one wake-up each (docs/performance.md, "Third round").
        self.beacon = None if beacon_period is None else session.declare_publisher(keys.beacon(robot), express=False)
        self.gate = Every(beacon_period or 0.0)
        self.timed = timed
        self.beacons = 0

    def start_at(self, t0: float) -> None:
        """The beacons' grid from the run's start [s since the epoch]: every robot's beacons in the same period."""
        self.gate.t0 = t0
        self.gate.next = t0

    @property
    def next_beacon(self) -> float:
        """[s since the epoch] when the next beacon is due (inf without beacons)."""
        return self.gate.next if self.beacon is not None else math.inf

    def put(self, payload: bytes, now: float, last: bool = False) -> None:
        self.pub.put(payload)  # first: the robot's own controller and its followers wait on this one
        if self.beacon is not None and (last or (not self.timed and self.gate.due(now))):
            self.beacon.put(payload)
            self.beacons += 1

    def put_beacon(self, payload: bytes, now: float) -> bool:
        """With ``timed``: ``payload`` (the pose at ``now``) as the beacon when the grid's instant has come."""
        if self.beacon is None or not self.gate.due(now):
            return False
        self.beacon.put(payload)
        self.beacons += 1
        return True


class PoseBook:
    """Every other robot's newest pose (the safety filter's neighbours), without a Python callback per message.

    One subscriber per robot of the scenario, on its beacon (``Keys.beacon``: its pose at
    ``fleet.neighbour_rate_hz``, 10 Hz by default; ``beacons=False``: its full-rate pose), each with a
    ``RingChannel(1)``: zenoh keeps the newest sample in Rust, and ``refresh`` (called by the agent's
    own loop, after its command is out) takes and decodes what is new.  Every controller hears every
    robot, so this traffic grows as N^2: at 21 robots and 50 Hz full-rate poses were 22,000 deliveries
    a second (each a wake-up of a Zenoh thread in some process), the 10 Hz beacons 4,400.  The filter
    moves each pose along its arc to the control instant by its stamp (``safety.neighbour_from_pose``),
    so a beacon's age costs the extrapolation's error, not the distance driven since.  A payload that does not decode, or stamped in the future
    (as ``Latest``; needs ``clock_now``), is counted in ``bad`` (and ``rejects``, when given).
    """

    def __init__(
        self,
        keys: Keys,
        robots: Iterable[str],
        clock_now: Callable[[], float] | None = None,
        rejects: Rejects | None = None,
        beacons: bool = True,
    ) -> None:
        self.keys = keys
        self.robots = tuple(robots)
        # the robots' beacons (``Keys.beacon``: ``fleet.neighbour_rate_hz``), or with beacons=False their full-rate poses
        self.key_of = keys.beacon if beacons else keys.pose
        self.subs: list[Any] = []
        self.latest: dict[str, Any] = {}
        self.bad = 0
        self._now = clock_now
        self.rejects = rejects

    def declare(self, session: zenoh.Session) -> list[Any]:
        """Declare the subscribers (returns them, for undeclaring)."""
        self.subs = [
            (r, session.declare_subscriber(self.key_of(r), zenoh.handlers.RingChannel(1))) for r in self.robots
        ]
        return [s for _, s in self.subs]

    def refresh(self) -> None:
        from fleet.messages import decode_pose, stamp_in_future

        for robot, sub in self.subs:
            sample = sub.try_recv()
            if sample is None:
                continue
            try:
                p = decode_pose(sample.payload.to_bytes())
            except ValueError as e:  # a malformed message is counted, never fatal
                self._reject(robot, _why(e))
                continue
            if self._now is not None and stamp_in_future(p.stamp, self._now()):
                self._reject(robot, "stamped in the future")
                continue
            self.latest[robot] = p

    def _reject(self, robot: str, why: str) -> None:
        self.bad += 1
        if self.rejects is not None:
            self.rejects(self.key_of(robot), why)

    def others(self) -> list[Any]:
        """The newest pose of every robot heard from (as of the last ``refresh``)."""
        return list(self.latest.values())


class AliveWatch:
    """The set of agent kinds whose liveliness tokens are present under ``<ns>/<robot>/alive/*``.

    Callback-fed (history=True, so tokens declared before we subscribed are seen);
    a SIGKILLed agent's token disappears within tens of milliseconds on loopback.
    """

    def __init__(self, keys: Keys, event: threading.Event | None = None) -> None:
        self.keys = keys
        self.present: dict[str, set[str]] = {}
        self.event = event
        self._lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        robot, _ = self.keys.split(str(sample.key_expr))
        kind = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            s = self.present.setdefault(robot, set())
            if sample.kind == zenoh.SampleKind.DELETE:
                s.discard(kind)
            else:
                s.add(kind)
        if self.event is not None:
            self.event.set()

    def has(self, robot: str, kinds: Iterable[str]) -> bool:
        with self._lock:
            s = self.present.get(robot, set())
            return all(k in s for k in kinds)

    def snapshot(self) -> dict[str, set[str]]:
        with self._lock:
            return {r: set(k) for r, k in self.present.items()}
