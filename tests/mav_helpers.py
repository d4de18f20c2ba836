"""Test helpers for the MAVLink tests: free ports, waiting, and a TCP relay that can cut or inject.

The relay is test equipment standing in for a radio link (it can go silent, or carry
noise and other vehicles' packets); it does not replace any of the project's code.
"""

from __future__ import annotations

import contextlib
import selectors
import socket
import threading
import time
from collections.abc import Callable, Iterator

from fleet import geo
from fleet.mavemu import RoverModel, RoverParams
from fleet.rover_emulator import EmulatorServer

HOME = geo.Geodetic(47.397742, 8.545594, 488.0)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(pred: Callable[[], object], timeout: float, step: float = 0.02) -> bool:
    """Poll ``pred`` until true or ``timeout`` [s] passes; the timeouts in tests are generous bounds."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return bool(pred())


@contextlib.contextmanager
def emulator(
    home: geo.Geodetic = HOME,
    *,
    ekf_delay_s: float = 0.3,
    yaw_ned_rad: float = 0.0,
    sysid: int = 1,
    signing_key: bytes | None = None,
    params: RoverParams | None = None,
    message_interval: bool = True,
) -> Iterator[EmulatorServer]:
    """The emulator's real socket loop on a thread, on a free loopback port."""
    model = RoverModel(
        home,
        sysid=sysid,
        ekf_delay_s=ekf_delay_s,
        initial_yaw_ned_rad=yaw_ned_rad,
        params=params,
        message_interval=message_interval,
    )
    srv = EmulatorServer(model, "127.0.0.1", 0, signing_key=signing_key).start()
    try:
        yield srv
    finally:
        srv.stop()


class TcpRelay:
    """Forwards one TCP client to ``target_port``; ``cut`` drops all bytes both ways (a silent link)."""

    def __init__(self, target_port: int) -> None:
        self.target_port = target_port
        self.listen = socket.socket()
        self.listen.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.listen.bind(("127.0.0.1", 0))
        self.listen.listen(1)
        self.port = self.listen.getsockname()[1]
        self.cut = False
        self._client: socket.socket | None = None
        self._server: socket.socket | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def inject_to_client(self, data: bytes) -> None:
        with self._lock:
            if self._client is not None:
                self._client.sendall(data)

    def inject_to_server(self, data: bytes) -> None:
        with self._lock:
            if self._server is not None:
                self._server.sendall(data)

    def _run(self) -> None:
        client, _ = self.listen.accept()
        server = socket.create_connection(("127.0.0.1", self.target_port))
        with self._lock:
            self._client, self._server = client, server
        sel = selectors.DefaultSelector()
        sel.register(client, selectors.EVENT_READ, server)
        sel.register(server, selectors.EVENT_READ, client)
        try:
            while not self._stop.is_set():
                for key, _ in sel.select(0.05):
                    src: socket.socket = key.fileobj  # type: ignore[assignment]
                    try:
                        data = src.recv(65536)
                    except OSError:
                        return
                    if not data:
                        return
                    if not self.cut:
                        with self._lock:
                            try:
                                key.data.sendall(data)
                            except OSError:
                                return
        finally:
            sel.close()
            client.close()
            server.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.listen.close()
