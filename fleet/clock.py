"""One clock abstraction for the distributed fleet: wall time in `fleet up`, virtual time in tests.

``now()`` is seconds since the Unix epoch (a float), the time base every process
of a run shares: poses carry it as their timestamp, and ``t`` in a recording is
``now() - start``.  Across machines that needs synchronised clocks (NTP/PTP).
``sleep_until`` is the only blocking call an agent loop makes on a clock, so a test
can drive the same loop with ``FakeClock`` and no real waiting.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol


class Clock(Protocol):
    def now(self) -> float:
        """Seconds since the Unix epoch."""
        ...

    def sleep_until(self, t: float, wake: threading.Event | None = None) -> bool:
        """Block until ``now() >= t`` or ``wake`` is set; True when woken by ``wake``."""
        ...


POLL_S = 0.05  # [s] the longest a wait goes without looking at the signal flag

_interrupted = False


def interrupt() -> None:
    """Called by a signal handler: every ``WallClock`` wait ends within ``POLL_S``.

    A plain assignment, on purpose: a handler runs in the main thread between two bytecodes, possibly
    while that thread holds a ``threading`` lock (inside ``Event.wait``), so ``Event.set()`` there can
    deadlock the process (it did: an agent that never stopped on SIGTERM)."""
    global _interrupted
    _interrupted = True


class SignalFlag:
    """A flag a signal handler may set (see ``interrupt``): ``set`` takes no lock; ``wait`` polls it."""

    def __init__(self) -> None:
        self.flag = False

    def set(self) -> None:
        self.flag = True

    def is_set(self) -> bool:
        return self.flag

    def wait(self, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while not self.flag:
            left = end - time.monotonic()
            if left <= 0:
                break
            time.sleep(min(left, POLL_S))
        return self.flag


class WallClock:
    """Real time: ``time.time()``; waits on an Event so a new sample can cut them short, and in slices of
    ``POLL_S`` so a signal (``interrupt``) can too."""

    def now(self) -> float:
        return time.time()

    def sleep_until(self, t: float, wake: threading.Event | None = None) -> bool:
        while True:
            dt = t - time.time()
            if dt <= 0:
                return wake.is_set() if wake is not None else False
            if wake is None:
                time.sleep(min(dt, POLL_S))
            elif wake.wait(min(dt, POLL_S)):
                return True
            if _interrupted:
                return True


class FakeClock:
    """Virtual time for tests: ``sleep_until`` jumps the clock forward instead of waiting."""

    def __init__(self, start: float = 1_700_000_000.0) -> None:
        self.t = start

    def now(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt

    def sleep_until(self, t: float, wake: threading.Event | None = None) -> bool:
        if wake is not None and wake.is_set():
            return True
        self.t = max(self.t, t)
        return False


def ns(t: float) -> int:
    """Seconds since the epoch -> integer nanoseconds (MCAP log_time, message stamps)."""
    return round(t * 1e9)
