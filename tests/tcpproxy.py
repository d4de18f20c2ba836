"""A userspace TCP proxy that stands in for a network link between two hosts: delay, jitter, cuts.

The kernel of the test machines has no netem, so the multi-host tests (tests/test_multihost*.py)
put this between the namespaces: every byte a host sends to another passes through it, and it

- delays each chunk by ``--delay-ms`` [ms] one way (each direction on its own), plus a uniform
  jitter of +-``--jitter-ms`` [ms], never reordering (a chunk leaves no earlier than the one before,
  as on one TCP stream);
- cuts the link on ``cut``: every byte that arrives on an open connection, either way, is read and
  dropped (the peers see silence, not a close: they find out by their own timeouts, as over a
  dead radio), and every new connection is reset at once (a cut must really stop traffic: Zenoh
  reconnects, and a reconnection must not get through either);
- heals on ``heal``: new connections go through again.  The connections open during the cut are
  reset first, since bytes dropped mid-stream leave them unusable (a stream resumed mid-frame).

It is test equipment, not part of the project.  Run it as a process (in a namespace with
``ip netns exec``)::

    python tests/tcpproxy.py --listen 10.201.2.254:7447 --target 10.201.1.1:7447 --delay-ms 20 --jitter-ms 2

It prints one JSON line per event on stdout (``{"event": "ready", ...}`` once listening), and reads
commands, one a line, on stdin: ``cut``, ``heal``, ``delay MS [JITTER_MS]``, ``stats`` (answered
with the byte and connection counts), ``quit``.  Each answer carries ``t`` [s since the Unix
epoch], the instant the command took effect, so a test can compare it with recorded stamps.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import json
import random
import socket
import sys
import time
from dataclasses import dataclass, field

CHUNK = 65536


def _addr(s: str) -> tuple[str, int]:
    host, _, port = s.rpartition(":")
    return host, int(port)


@dataclass
class Counters:
    up: int = 0  # bytes client -> target delivered
    down: int = 0  # bytes target -> client delivered
    dropped: int = 0  # bytes read and dropped during a cut
    conns: int = 0  # connections carried
    refused: int = 0  # connections reset because the link was cut (or the target refused)

    def as_dict(self) -> dict[str, int]:
        return {"up": self.up, "down": self.down, "dropped": self.dropped, "conns": self.conns, "refused": self.refused}


@dataclass
class Link:
    """The link's state, shared by every connection."""

    delay_s: float = 0.0  # one way [s]
    jitter_s: float = 0.0  # +- [s], uniform
    cut: bool = False
    n: Counters = field(default_factory=Counters)
    open: set[Conn] = field(default_factory=set)
    rng: random.Random = field(default_factory=lambda: random.Random(0))

    def due(self, now: float, last: float) -> float:
        """When a chunk read at ``now`` [monotonic s] leaves: after the delay and jitter, never before ``last``."""
        j = self.rng.uniform(-self.jitter_s, self.jitter_s) if self.jitter_s else 0.0
        return max(last, now + max(0.0, self.delay_s + j))


class Conn:
    """One client connection and its upstream connection: two pipes, each a reader and a delayed writer."""

    def __init__(self, link: Link, cr: asyncio.StreamReader, cw: asyncio.StreamWriter) -> None:
        self.link = link
        self.cr, self.cw = cr, cw
        self.tw: asyncio.StreamWriter | None = None
        self.tasks: list[asyncio.Task[None]] = []

    async def run(self, target: tuple[str, int]) -> None:
        try:
            tr, tw = await asyncio.open_connection(*target)
        except OSError:
            self.link.n.refused += 1
            self.reset()
            return
        self.tw = tw
        for w in (self.cw, tw):
            _nodelay(w)
        self.link.n.conns += 1
        self.link.open.add(self)
        self.tasks = [
            asyncio.create_task(self._pipe(self.cr, tw, "up")),
            asyncio.create_task(self._pipe(tr, self.cw, "down")),
        ]
        try:
            await asyncio.wait(self.tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            self.reset()

    async def _pipe(self, r: asyncio.StreamReader, w: asyncio.StreamWriter, way: str) -> None:
        q: collections.deque[tuple[float, bytes]] = collections.deque()
        ready = asyncio.Event()
        writer = asyncio.create_task(self._deliver(q, ready, w, way))
        last = 0.0
        try:
            while True:
                data = await r.read(CHUNK)
                if not data:
                    if self.link.cut:  # a peer that gave up during a cut: the other side hears nothing
                        await asyncio.Event().wait()
                    break
                if self.link.cut:
                    self.link.n.dropped += len(data)
                    continue
                last = self.link.due(time.monotonic(), last)
                q.append((last, data))
                ready.set()
            q.append((last, b""))  # end of stream, after what is still in flight
            ready.set()
            await writer
        finally:
            writer.cancel()

    async def _deliver(
        self, q: collections.deque[tuple[float, bytes]], ready: asyncio.Event, w: asyncio.StreamWriter, way: str
    ) -> None:
        while True:
            while not q:
                ready.clear()
                await ready.wait()
            at, data = q.popleft()
            wait = at - time.monotonic()
            if wait > 0:
                await asyncio.sleep(wait)
            if not data:
                with contextlib.suppress(OSError):
                    w.write_eof()
                return
            if self.link.cut:  # in flight when the link went down: lost with it
                self.link.n.dropped += len(data)
                continue
            w.write(data)
            await w.drain()
            if way == "up":
                self.link.n.up += len(data)
            else:
                self.link.n.down += len(data)

    def reset(self) -> None:
        """Close both sides at once with a reset (no orderly close: the link is gone)."""
        self.link.open.discard(self)
        for t in self.tasks:
            t.cancel()
        for w in (self.cw, self.tw):
            if w is not None:
                _abort(w)


def _nodelay(w: asyncio.StreamWriter) -> None:
    s = w.get_extra_info("socket")
    if s is not None:
        with contextlib.suppress(OSError):
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)


def _abort(w: asyncio.StreamWriter) -> None:
    s = w.get_extra_info("socket")
    if s is not None:  # SO_LINGER 0: close sends RST, as a link that is gone
        with contextlib.suppress(OSError):
            s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
    w.transport.abort()


def say(event: str, **kw: object) -> None:
    with contextlib.suppress(OSError):  # whoever reads us is gone: nothing to tell
        print(json.dumps({"event": event, "t": time.time(), **kw}), flush=True)


async def serve(listen: tuple[str, int], target: tuple[str, int], link: Link) -> None:
    async def on_client(cr: asyncio.StreamReader, cw: asyncio.StreamWriter) -> None:
        if link.cut:
            link.n.refused += 1
            _abort(cw)
            return
        await Conn(link, cr, cw).run(target)

    server = await asyncio.start_server(on_client, *listen, reuse_address=True)
    port = server.sockets[0].getsockname()[1]
    say("ready", listen=f"{listen[0]}:{port}", target=f"{target[0]}:{target[1]}", delay_ms=link.delay_s * 1e3)
    loop = asyncio.get_running_loop()
    stdin = asyncio.StreamReader()
    await loop.connect_read_pipe(lambda: asyncio.StreamReaderProtocol(stdin), sys.stdin)
    async with server:
        while True:
            line = (await stdin.readline()).decode().split()
            if not line:  # EOF on stdin: whoever started us is gone
                if stdin.at_eof():
                    break
                continue
            cmd, args = line[0], line[1:]
            if cmd == "cut":
                link.cut = True
                say("cut", open=len(link.open))
            elif cmd == "heal":
                for c in list(link.open):  # broken mid-stream by the cut
                    c.reset()
                link.cut = False
                say("heal")
            elif cmd == "delay":
                link.delay_s = float(args[0]) * 1e-3
                link.jitter_s = float(args[1]) * 1e-3 if len(args) > 1 else 0.0
                say("delay", delay_ms=link.delay_s * 1e3, jitter_ms=link.jitter_s * 1e3)
            elif cmd == "stats":
                say("stats", open=len(link.open), **link.n.as_dict())
            elif cmd == "quit":
                break
            else:
                say("error", text=f"unknown command {cmd!r}")
    say("bye", **link.n.as_dict())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--listen", required=True, help="HOST:PORT to listen on (port 0: any)")
    ap.add_argument("--target", required=True, help="HOST:PORT to forward to")
    ap.add_argument("--delay-ms", type=float, default=0.0, help="one-way delay of each direction [ms]")
    ap.add_argument("--jitter-ms", type=float, default=0.0, help="uniform jitter on the delay, +- [ms]")
    ap.add_argument("--seed", type=int, default=0, help="seed of the jitter")
    a = ap.parse_args(argv)
    link = Link(delay_s=a.delay_ms * 1e-3, jitter_s=a.jitter_ms * 1e-3, rng=random.Random(a.seed))
    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(serve(_addr(a.listen), _addr(a.target), link))
    return 0


if __name__ == "__main__":
    sys.exit(main())
