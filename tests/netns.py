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
the namespaces (which deletes their veth ends); the fixture calls it even when the test fails.
Needs root (``ip netns add``); ``namespaces_or_skip`` tries, and skips with the reason otherwise.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import select
import signal
import subprocess
import sys
import time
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


class Hosts:
    """Hosts a, b, c and the wan between them (module docstring); ``close`` removes all of it."""

    def __init__(self) -> None:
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
        for i, h in enumerate(HOSTS, start=1):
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
            )  # type: ignore[call-overload]
        self.procs.append(p)
        return p

    def fleet(self, host: str, args: list[str], log: Path) -> subprocess.Popen[bytes]:
        """A `fleet` command on ``host``."""
        return self.spawn(host, [sys.executable, "-m", "fleet.cli", *args], log)

    def proxy(self, host: str, delay_ms: float = 0.0, jitter_ms: float = 0.0, to: str = "a") -> Proxy:
        """The link from ``host`` to host ``to``'s router: a proxy in the wan on ``host``'s side."""
        argv = [sys.executable, str(PROXY), "--listen", f"{self.wan_addr(host)}:{ROUTER_PORT}"]
        argv += ["--target", f"{self.addr(to)}:{ROUTER_PORT}", "--delay-ms", str(delay_ms), "--jitter-ms", str(jitter_ms)]
        p = subprocess.Popen(
            self.cmd("wan", argv), cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE, start_new_session=True
        )
        self.procs.append(p)
        proxy = Proxy(p)
        proxy.expect("ready")
        return proxy

    def endpoint(self, host: str) -> str:
        """The Zenoh endpoint agents on ``host`` connect to: the router on a, through ``host``'s proxy."""
        return f"tcp/{self.wan_addr(host)}:{ROUTER_PORT}" if host != "a" else f"tcp/127.0.0.1:{ROUTER_PORT}"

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
        return float(self.send("cut", "cut")["t"])  # type: ignore[arg-type]

    def heal(self) -> float:
        return float(self.send("heal", "heal")["t"])  # type: ignore[arg-type]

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


@pytest.fixture
def hosts():
    """Hosts a, b, c and their wan (``Hosts``), removed after the test whatever happened."""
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
