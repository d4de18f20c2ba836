"""Several machines on one: Linux network namespaces joined by veth pairs, for the multi-host tests.

``Hosts`` makes the hosts ``a``, ``b``, ``c`` and a ``wan`` namespace between them::

    a (10.201.1.1) ---veth--- wan (10.201.1.254)
    b (10.201.2.1) ---veth--- wan (10.201.2.254)
    c (10.201.3.1) ---veth--- wan (10.201.3.254)

``wan`` does not forward IP (``net.ipv4.ip_forward = 0``, and the hosts have no route beyond
their own /24), so the only way from one host to another is a process in ``wan`` that carries
the bytes: the delaying, cutting proxy (tests/tcpproxy.py), one per link.  Zenoh peers gossip
their addresses and connect to each other directly where they can; here they cannot, so no
traffic between hosts bypasses the proxy, by construction (``Hosts.reachable`` shows it).

Names are unique per test run (the pid and a counter: namespaces are global to the machine,
shared with other runs), and ``close`` kills every process left in each namespace and deletes
the namespaces (which deletes their veth ends); the fixture calls it even when the test fails.  A run
killed outright (SIGKILL, a CI timeout) cannot; the next ``Hosts`` deletes what such a run left
(``sweep_stale``: our names, of a pid that is gone, with nothing running in them).
Needs root (``ip netns add``); ``namespaces_or_skip`` tries, and skips with the reason otherwise.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import re
import select
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
PROXY = Path(__file__).resolve().parent / "tcpproxy.py"
HOSTS = ("a", "b", "c")
SUBNET = "10.201"  # host i (1-based) is SUBNET.i.1, its wan side SUBNET.i.254; private inside the namespaces
ROUTER_PORT = 7447
_counter = itertools.count()


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=30)


def namespaces_or_skip() -> None:
    """Skip the calling test, with the reason, where network namespaces and veth pairs cannot be made."""
    if sys.platform != "linux":
        pytest.skip("network namespaces are Linux only")
    probe = f"flprobe{os.getpid()}"
    try:
        r = _ip("netns", "add", probe, check=False)
    except (OSError, subprocess.SubprocessError) as e:
        pytest.skip(f"cannot run `ip` to make network namespaces: {e}")
    if r.returncode != 0:
        pytest.skip(f"cannot make a network namespace (needs root and iproute2): {r.stderr.strip()}")
    try:
        v = _ip("-n", probe, "link", "add", "vp0", "type", "veth", "peer", "name", "vp1", check=False)
        if v.returncode != 0:
            pytest.skip(f"cannot make a veth pair: {v.stderr.strip()}")
    finally:
        _ip("netns", "del", probe, check=False)


_OURS = re.compile(r"fl(\d+)x\d+(?:a|b|c|wan)")  # Hosts' names: the pid of the run that made them


def sweep_stale() -> list[str]:
    """Delete the namespaces a killed test run left (``close`` never ran: SIGKILL, a CI timeout): ours by
    name, made by a process that is gone, with nothing running in them.  Returns the names deleted."""
    gone = []
    for name in _ip("netns", "list", check=False).stdout.split():
        m = _OURS.fullmatch(name)
        if m is None or _pid_alive(int(m.group(1))) or _ip("netns", "pids", name, check=False).stdout.split():
            continue
        if _ip("netns", "del", name, check=False).returncode == 0:
            gone.append(name)
    return gone


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class Hosts:
    """Hosts a, b, c and the wan between them (module docstring); ``close`` removes all of it."""

    def __init__(self) -> None:
        sweep_stale()
        tag = f"{os.getpid()}x{next(_counter)}"
        self.ns = {h: f"fl{tag}{h}" for h in (*HOSTS, "wan")}
        self.procs: list[subprocess.Popen[bytes]] = []
        self._made: list[str] = []
        try:
            self._build(tag)
        except BaseException:
            self.close()
            raise

    def _build(self, tag: str) -> None:
        for name in self.ns.values():
            _ip("netns", "add", name)
            self._made.append(name)
            _ip("-n", name, "link", "set", "lo", "up")
        wan = self.ns["wan"]
        self.exec_ok("wan", "sysctl", "-qw", "net.ipv4.ip_forward=0")
        for h in HOSTS:
            end_h, end_w = f"v{tag}{h}", f"w{tag}{h}"  # <= 15 characters: IFNAMSIZ
            _ip("-n", self.ns[h], "link", "add", end_h, "type", "veth", "peer", "name", end_w, "netns", wan)
            _ip("-n", self.ns[h], "addr", "add", f"{self.addr(h)}/24", "dev", end_h)
            _ip("-n", wan, "addr", "add", f"{self.wan_addr(h)}/24", "dev", end_w)
            _ip("-n", self.ns[h], "link", "set", end_h, "up")
            _ip("-n", wan, "link", "set", end_w, "up")

    @staticmethod
    def addr(host: str) -> str:
        """The host's own address (on its link to the wan)."""
        return f"{SUBNET}.{HOSTS.index(host) + 1}.1"

    @staticmethod
    def wan_addr(host: str) -> str:
        """The wan's address on ``host``'s link: where a proxy for that host listens."""
        return f"{SUBNET}.{HOSTS.index(host) + 1}.254"

    def cmd(self, host: str, argv: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.ns[host], *argv]

    def exec_ok(self, host: str, *argv: str) -> str:
        return subprocess.run(self.cmd(host, list(argv)), capture_output=True, text=True, check=True, timeout=30).stdout

    def spawn(self, host: str, argv: list[str], log: Path, **kw: object) -> subprocess.Popen[bytes]:
        """``argv`` in ``host``'s namespace, in its own process group, output to ``log``; killed by ``close``."""
        with open(log, "wb") as out:
            p = subprocess.Popen(
                self.cmd(host, argv), cwd=REPO, stdout=out, stderr=subprocess.STDOUT, start_new_session=True, **kw
            )
        self.procs.append(p)
        return p

    def fleet(self, host: str, args: list[str], log: Path) -> subprocess.Popen[bytes]:
        """A `fleet` command on ``host``."""
        return self.spawn(host, [sys.executable, "-m", "fleet.cli", *args], log)

    def proxy(self, host: str, delay_ms: float = 0.0, jitter_ms: float = 0.0, to: str = "a") -> Proxy:
        """The link from ``host`` to host ``to``'s router: a proxy in the wan on ``host``'s side."""
        argv = [sys.executable, str(PROXY), "--listen", f"{self.wan_addr(host)}:{ROUTER_PORT}"]
        argv += [
            "--target",
            f"{self.addr(to)}:{ROUTER_PORT}",
            "--delay-ms",
            str(delay_ms),
            "--jitter-ms",
            str(jitter_ms),
        ]
        p = subprocess.Popen(
            self.cmd("wan", argv), cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE, start_new_session=True
        )
        self.procs.append(p)
        proxy = Proxy(p)
        proxy.expect("ready")
        return proxy

    @staticmethod
    def local_endpoint() -> str:
        """The Zenoh endpoint of a host's own router, where that host's agents connect."""
        return f"tcp/127.0.0.1:{ROUTER_PORT}"

    def wan_endpoint(self, host: str) -> str:
        """Where ``host``'s router connects to reach host a's router: ``host``'s proxy in the wan."""
        return f"tcp/{self.wan_addr(host)}:{ROUTER_PORT}"

    def reachable(self, host: str, addr: str, port: int) -> bool:
        """Whether a TCP connection from ``host`` to ``addr:port`` succeeds (a probe in the namespace)."""
        probe = (
            "import socket,sys\ns=socket.socket();s.settimeout(3)\n"
            f"sys.exit(0 if s.connect_ex(({addr!r},{port}))==0 else 1)"
        )
        return subprocess.run(self.cmd(host, [sys.executable, "-c", probe]), timeout=30).returncode == 0

    def pids(self, host: str) -> list[int]:
        """Every process in ``host``'s namespace."""
        r = _ip("netns", "pids", self.ns[host], check=False)
        return [int(x) for x in r.stdout.split()]

    def close(self) -> None:
        """Kill what is left in every namespace, then delete the namespaces (and with them the veth pairs)."""
        for p in self.procs:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(p.pid, signal.SIGKILL)
        for name in self._made:
            for pid in _ip("netns", "pids", name, check=False).stdout.split():
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.kill(int(pid), signal.SIGKILL)
        for p in self.procs:
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(5)
        for name in self._made:
            _ip("netns", "del", name, check=False)
        self._made.clear()

    def listed(self) -> list[str]:
        """Our namespaces that still exist."""
        out = _ip("netns", "list", check=False).stdout.split()
        return [n for n in self.ns.values() if n in out]


class Proxy:
    """A running tests/tcpproxy.py: commands on its stdin, events from its stdout."""

    def __init__(self, p: subprocess.Popen[bytes]) -> None:
        self.p = p

    def expect(self, event: str, timeout: float = 30.0) -> dict[str, object]:
        assert self.p.stdout is not None
        t_end = time.time() + timeout
        while time.time() < t_end:
            ready, _, _ = select.select([self.p.stdout], [], [], max(0.0, t_end - time.time()))
            if not ready:
                break
            line = self.p.stdout.readline()
            if not line:
                raise AssertionError(f"the proxy ended ({self.p.poll()}) before saying {event!r}")
            d: dict[str, object] = json.loads(line)
            if d["event"] == event:
                return d
        raise AssertionError(f"the proxy did not say {event!r} within {timeout} s")

    def send(self, command: str, answer: str) -> dict[str, object]:
        """Send ``command``; returns the proxy's answer (``t``: when it took effect [s since the epoch])."""
        assert self.p.stdin is not None
        self.p.stdin.write(command.encode() + b"\n")
        self.p.stdin.flush()
        return self.expect(answer)

    def cut(self) -> float:
        return float(self.send("cut", "cut")["t"])

    def heal(self) -> float:
        return float(self.send("heal", "heal")["t"])

    def stats(self) -> dict[str, object]:
        return self.send("stats", "stats")

    def quit(self) -> None:
        with contextlib.suppress(OSError, ValueError):
            assert self.p.stdin is not None
            self.p.stdin.close()
        try:
            self.p.wait(10)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait()


@contextlib.contextmanager
def made_hosts() -> Iterator[Hosts]:
    """Hosts a, b, c and their wan (``Hosts``), removed on leaving whatever happened; skips the test where
    namespaces cannot be made."""
    namespaces_or_skip()
    h = Hosts()
    try:
        yield h
    finally:
        h.close()


# --------------------------------------------------------------------------- the fleet the multi-host tests run

# A leader on host a, a follower on b and one on c, each following the leader (a wedge): cutting
# b's link leaves f1 without its leader's pose and nothing else; c's f2 goes on.  virtual_tracking
# reaches its slot, so a difference from `fleet sim` is the transport's, not the law's drift.
SCENARIO = """\
name: multihost
step: 0.01
duration: {duration}
control:
  law: virtual_tracking
  limits: {{v_max: 1.2, w_max: 5.0}}
fleet: {{stale_after: 0.5}}
measurement: {{delay: {delay_s}}}
robots:
  - name: leader
    initial: {{x: 0.0, y: 0.0, theta: 0.0}}
    motion:
      kind: segments
      repeat: true
      segments:
        - {{duration: 6.0, v: 0.3, w: 0.0}}
        - {{duration: 8.0, v: 0.3, w: 0.15}}
        - {{duration: 6.0, v: 0.3, w: 0.0}}
        - {{duration: 8.0, v: 0.3, w: -0.15}}
  - name: f1
    leader: leader
    offset: {{l: 1.5, phi: 3*pi/4}}
    initial_relative: {{lx: -1.2, ly: 1.2, e_theta: 0.1}}
  - name: f2
    leader: leader
    offset: {{l: 1.5, phi: 5*pi/4}}
    initial_relative: {{lx: -1.0, ly: -1.2, e_theta: -0.1}}
"""
PLACES = {"leader": "a", "f1": "b", "f2": "c"}  # which host runs each robot's two agents


def write_scenario(path: Path, duration: float, delay_s: float = 0.0) -> Path:
    """The multi-host scenario; ``delay_s`` [s] is what `fleet sim` adds to every pose message (``measurement:``)."""
    path.write_text(SCENARIO.format(duration=duration, delay_s=delay_s))
    return path


class Fleet:
    """The multi-host fleet on ``Hosts``: `fleet up` on a (leader, recorder, the Zenoh router of the fleet),
    and on b and c a recorder that is also the host's own Zenoh router (connected to a's through the
    host's proxy) and each robot's two agents, connected to their host's router.

    A router per host is how Zenoh spans machines: a peer connected to a router on another host,
    whose peers it cannot reach, gets none of their samples (Zenoh 1.10; tried here), and a client
    would send even its own host's traffic (its pose, its commands) across the link and back.  Each
    host's recorder also records what that host sees while its link is cut (``out(host)``)."""

    def __init__(self, hosts: Hosts, scenario: Path, work: Path, duration: float) -> None:
        self.h, self.scn, self.work, self.duration = hosts, scenario, work, duration
        self.logs = work / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.stats = work / "stats"
        self.up: subprocess.Popen[bytes] | None = None
        self.agents: dict[str, subprocess.Popen[bytes]] = {}  # "host robot kind" -> process

    def out(self, host: str) -> Path:
        """Where ``host``'s recorder writes (``run.mcap``)."""
        return self.work / host

    @property
    def up_log(self) -> Path:
        return self.logs / "a.fleet_up.log"

    def start(self, timeout: float = 60.0) -> None:
        """Start everything: a's `fleet up` first (the routers of b and c connect to it), then b and c."""
        args = ["up", str(self.scn), "--only", ",".join(r for r, h in PLACES.items() if h == "a")]
        args += ["--listen", f"tcp/0.0.0.0:{ROUTER_PORT}", "--duration", str(self.duration)]
        args += ["--out", str(self.out("a")), "--plain", "--stats", str(self.stats)]
        self.up = self.h.fleet("a", args, self.up_log)
        # fleet up prints its endpoint before its router listens: wait until the router accepts, from b's side
        # of the wan (where the proxies connect from).
        t_end = time.time() + timeout
        while not self.h.reachable("wan", self.h.addr("a"), ROUTER_PORT):
            if self.up.poll() is not None or time.time() > t_end:
                raise AssertionError(f"fleet up on host a did not open its router: {self.up_log.read_text()}")
            time.sleep(0.2)
        for host in sorted({h for h in PLACES.values() if h != "a"}):
            rec = ["agent", "recorder", "--scenario", str(self.scn), "--out", str(self.out(host)), "--mode", "router"]
            rec += [
                "--listen",
                self.h.local_endpoint(),
                "--connect",
                self.h.wan_endpoint(host),
                "--connect-timeout",
                "30",
            ]
            self.agents[f"{host} _run recorder"] = self.h.fleet(host, rec, self.logs / f"{host}.recorder.log")
        for robot, host in PLACES.items():
            if host == "a":
                continue
            for kind in ("sim_robot", "follower"):
                # --connect-timeout: the host's router may take a moment to listen on a loaded machine.
                args = ["agent", kind, "--scenario", str(self.scn), "--name", robot, "--connect"]
                args += [self.h.local_endpoint(), "--connect-timeout", "30"]
                args += ["--stats", str(self.stats / f"{robot}.{kind}.json")]
                self.agents[f"{host} {robot} {kind}"] = self.h.fleet(
                    host, args, self.logs / f"{host}.{robot}.{kind}.log"
                )

    def finish(self, timeout: float) -> int:
        """Wait for `fleet up` to end, then for every agent on b and c to leave by itself; `fleet up`'s status."""
        assert self.up is not None
        try:
            rc = self.up.wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"fleet up did not end by itself within {timeout} s") from None
        for what, p in self.agents.items():  # hand-started agents leave a second or two after the run's stop
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                raise AssertionError(f"agent {what} did not leave by itself within {timeout} s") from None
        return rc

    def agent_exits(self) -> dict[str, int | None]:
        """Each agent of b and c ("host robot kind") -> its exit status."""
        return {what: p.returncode for what, p in self.agents.items()}

    def robot_stats(self) -> dict[str, dict[str, object]]:
        """The --stats of every robot agent (``<robot>.<kind>``), of all hosts."""
        return {f.stem: json.loads(f.read_text()) for f in sorted(self.stats.glob("*.json"))}
