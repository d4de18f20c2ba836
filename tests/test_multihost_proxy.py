"""The link the multi-host tests rely on (tests/tcpproxy.py), as a process on loopback against an echo server:
it carries bytes both ways in order, delays them at least as asked, and a cut really stops traffic
(bytes on open connections are dropped, new connections reset) until it heals."""

from __future__ import annotations

import contextlib
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import pytest
from netns import PROXY, Proxy

from fleet import transport

DELAY_MS = 30.0


@contextlib.contextmanager
def _echo() -> Iterator[int]:
    """A TCP echo server on a free loopback port, one thread per connection."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen()
    stop = threading.Event()

    def serve(c: socket.socket) -> None:
        with c:
            while not stop.is_set():
                try:
                    data = c.recv(65536)
                except OSError:
                    return
                if not data:
                    return
                c.sendall(data)

    def accept() -> None:
        while not stop.is_set():
            try:
                c, _ = srv.accept()
            except OSError:
                return
            threading.Thread(target=serve, args=(c,), daemon=True).start()

    threading.Thread(target=accept, daemon=True).start()
    try:
        yield srv.getsockname()[1]
    finally:
        stop.set()
        srv.close()


@contextlib.contextmanager
def _proxy(target: int, delay_ms: float = 0.0) -> Iterator[tuple[Proxy, int]]:
    port = transport.free_port()
    argv = [sys.executable, str(PROXY), "--listen", f"127.0.0.1:{port}", "--target", f"127.0.0.1:{target}"]
    p = subprocess.Popen(
        [*argv, "--delay-ms", str(delay_ms)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
    )
    proxy = Proxy(p)
    try:
        proxy.expect("ready")
        yield proxy, port
    finally:
        proxy.quit()


def _connect(port: int) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=10)
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return s


def _recv(s: socket.socket, n: int) -> bytes:
    got = b""
    while len(got) < n:
        chunk = s.recv(n - len(got))
        if not chunk:
            break
        got += chunk
    return got


def _reset_or_closed(s: socket.socket) -> bool:
    """The far end closed or reset ``s`` (a read returns nothing, or raises)."""
    try:
        s.sendall(b"x")
        return s.recv(1) == b""
    except OSError:
        return True


def _assert_refused(port: int) -> None:
    """A new connection through a cut link is reset: the kernel accepts it and the
    proxy resets it at once, so the reset can reach us before ``connect`` returns
    (a busy machine) or at the first read after it; both are a refusal."""
    try:
        late = _connect(port)
    except ConnectionResetError:
        return
    with late:
        late.settimeout(10)
        assert _reset_or_closed(late)


@pytest.mark.system
def test_the_proxy_carries_bytes_in_order_and_late_by_at_least_its_delay():
    with _echo() as echo, _proxy(echo, DELAY_MS) as (proxy, port), _connect(port) as s:
        msg = bytes(range(256)) * 64
        t0 = time.monotonic()
        s.sendall(msg)
        assert _recv(s, len(msg)) == msg
        # there and back: two one-way delays, a lower bound whatever the machine does
        assert time.monotonic() - t0 >= 2 * DELAY_MS * 1e-3
        n = proxy.stats()
        assert n["up"] == n["down"] == len(msg)


@pytest.mark.system
def test_a_cut_drops_every_byte_and_refuses_new_connections_until_it_heals():
    with _echo() as echo, _proxy(echo) as (proxy, port):
        s = _connect(port)
        s.sendall(b"before")
        assert _recv(s, 6) == b"before"
        proxy.cut()
        s.sendall(b"during the cut")
        s.settimeout(1.0)  # a generous wait for bytes that must not come
        with pytest.raises(TimeoutError):
            s.recv(100)
        _assert_refused(port)
        n = proxy.stats()
        assert n["dropped"] >= len(b"during the cut") and n["refused"] >= 1
        proxy.heal()
        s.settimeout(10)
        assert _reset_or_closed(s)  # broken mid-stream by the cut: reset on heal
        with _connect(port) as again:
            again.sendall(b"after")
            assert _recv(again, 5) == b"after"
        s.close()
