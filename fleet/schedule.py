"""When the agents' control loops tick, and what their timing counts: pure, no I/O and no clock reads.

Every instant is passed in [s since the Unix epoch, as ``Clock.now()``]; periods are [s].

``FollowerSchedule``: a follower ticks on its leader's poses, with a timer behind them:

- the first tick is due at the run's start;
- a new leader pose makes a tick due ``EARLY_PERIODS`` (half a period) after the last
  tick, or at once when the last tick had no new pose.  A pose stamped less than
  ``SAME_POSE_PERIODS`` (a quarter period) after the one the last tick answered is no new
  one (``new_pose``): a robot's timer pose and its command's pose a millisecond apart, each
  answered, half a period apart, became two poses half a period apart for the next follower,
  and so on down a chain (at 20 followers the last ones ticked at 61 Hz, a third of their
  ticks 10 ms apart).  It is still used by the next tick, which the next pose or the timer
  brings.  Half a period dropped too many: a late pose and the next one on time are two
  upstream ticks, and the chain's tail fell to 48 Hz;
- without a new pose, the timer makes a tick due ``FALLBACK_PERIODS`` (1.4) after the last
  tick while the follower is ``ok``, one period after it when not (so failsafes keep ticking).
  1.4 periods is under a gap's 1.5: a late leader pose is bridged by the timer's tick (on the
  poses extrapolated to its instant) before the follower's robot goes a gap without a command.
  The late pose, when it comes less than ``EARLY_PERIODS`` after that tick, is no new one
  (``new_pose``): the next tick uses it.  Answered at once, it made two ticks a few ms apart,
  two poses for the next follower, and the doubled ticks ran down the chain (the timer waited
  two periods for that reason until the fourth round of docs/performance.md; there a chain of
  20 had 1.3-2.5 % of its intervals over 1.5 periods, and with this rule 0.03-0.11 %).

  A chain thus runs leaders first within one period, like the simulator, and the leader
  pose -> cmd_vel path waits on no timer.
- a tick's trigger is the later of the instant it was due and its new pose's arrival (the
  due instant alone when it has no new pose); a tick that starts more than
  ``MISSED_PERIODS`` (half a period) after its trigger is a missed deadline.  An upstream
  robot's lateness is thereby counted where it happens, not again down the chain;
- a tick more than ``GAP_PERIODS`` (1.5 periods) after the previous one is a gap (a late
  upstream robot shows up as gaps all the way down the chain);
- ``rate_hz`` is 1 / an exponential average (weight ``RATE_WEIGHT`` for the newest) of
  the intervals between ticks: averaging the period, not 1/dt, because two ticks a few ms
  apart would inflate a mean of 1/dt; ticks at one instant leave it alone;
- ``ok_rate_hz`` is (``ok`` ticks - 1) / the span from the first to the last ``ok`` tick,
  0 until they span any time: the rate while the formation ran, not its start-up or stop.

``FixedRate``: a leader ticks on the grid ``start + k * period``; a tick that comes late
skips the slots it overran, each counted as missed, so the leader never bursts to catch up.

``StatusEvery``: a status goes out on every change of state and at least once a period.

``Every``: the first of a stream's events at or after each instant of a grid ``t0 + k * period``
(a robot's beacon, ``Keys.beacon``, from its poses): the rate of the grid, whatever the stream's,
on the same grid for every robot (``t0`` the run's start).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

EARLY_PERIODS = 0.5  # a new leader pose triggers a tick once this many periods have passed since the last one ...
FALLBACK_PERIODS = 1.4  # ... and without one, the timer ticks this many periods after the last (ok) tick: < GAP
MISSED_PERIODS = 0.5  # a tick this many periods after its trigger is a missed deadline
GAP_PERIODS = 1.5  # ticks this many periods apart are a gap
SAME_POSE_PERIODS = 0.25  # a pose stamped within this many periods after the one the last tick answered is not new
RATE_WEIGHT = 0.1  # the newest interval's weight in the averaged period behind rate_hz


@dataclass
class FollowerSchedule:
    """A follower's tick timing: ``deadline`` says when the next tick is due, ``on_tick`` counts one.

    ``start`` [s since the epoch] is the run's start (the first tick's due instant), ``period``
    [s] the control period.  The counters are the follower's figures: ``ticks``, ``missed``
    deadlines, ``gaps``, ``ok_ticks``, ``rate_hz`` [Hz] and ``ok_rate_hz`` [Hz]."""

    start: float
    period: float
    ticks: int = 0
    missed: int = 0
    gaps: int = 0
    ok_ticks: int = 0
    rate_hz: float = 0.0
    last_tick: float | None = None  # [s since the epoch]
    last_fresh: bool = True  # the last tick had a new leader pose
    last_ok: bool = False  # the last tick's state was ``ok``
    last_src: float | None = None  # the stamp of the pose the last tick with a new one answered [s since the epoch]
    last_bridge: bool = False  # the last tick was the timer's, ok, with no pose come since the tick before
    _dt_avg: float = 0.0  # averaged interval between ticks [s]
    _ok_first: float = field(default=0.0, repr=False)  # first ``ok`` tick [s since the epoch]
    _ok_last: float = field(default=0.0, repr=False)  # last ``ok`` tick [s since the epoch]

    def deadline(self, new_pose: bool) -> float:
        """When the next tick is due [s since the epoch]; ``new_pose``: a leader pose came since the last tick."""
        if self.last_tick is None:
            return self.start
        due = self.last_tick + (FALLBACK_PERIODS if self.last_ok else 1.0) * self.period
        if new_pose:
            due = min(due, self.last_tick + EARLY_PERIODS * self.period if self.last_fresh else -math.inf)
        return due

    def new_pose(self, arrived: bool, stamp: float | None, received: float | None = None) -> bool:
        """Whether a tick has a new pose to answer: one ``arrived`` since the last tick, stamped ``stamp`` and
        received at ``received`` [s since the epoch]; not one stamped less than ``SAME_POSE_PERIODS`` after the one
        the last tick answered (a stamp before it: a robot restarted, or another robot followed; new), nor the
        first one received less than ``EARLY_PERIODS`` after an ``ok`` tick of the timer with no pose (which stood
        in for it)."""
        if not arrived:
            return False
        t = self.last_tick
        if self.last_bridge and t is not None and received is not None and received - t < EARLY_PERIODS * self.period:
            return False  # the late pose the timer's tick bridged: the next tick uses it
        last = self.last_src
        return stamp is None or last is None or not 0.0 <= stamp - last < SAME_POSE_PERIODS * self.period

    @staticmethod
    def trigger(deadline: float, fresh: bool, received: float | None) -> float:
        """What a tick answers [s since the epoch]: its new pose's arrival ``received``, but not before the
        ``deadline`` it was due at; the deadline alone for a tick without a new pose (``fresh`` False)."""
        return max(deadline, received) if fresh and received is not None else deadline

    def on_tick(
        self,
        now: float,
        deadline: float,
        fresh: bool,
        received: float | None,
        ok: bool,
        src: float | None = None,
        arrived: bool | None = None,
    ) -> None:
        """Count a tick that started at ``now``, due at ``deadline`` (from ``deadline()``), with a new leader pose
        (``fresh``, from ``new_pose``) stamped ``src`` that arrived at ``received`` [all s since the epoch]; ``ok``:
        the tick's state is ``ok``; ``arrived``: a pose came since the last tick, new or not (default ``fresh``)."""
        if now - self.trigger(deadline, fresh, received) > MISSED_PERIODS * self.period:
            self.missed += 1
        if self.last_tick is not None:
            dt = now - self.last_tick
            if dt > GAP_PERIODS * self.period:
                self.gaps += 1
            if dt > 0:
                self._dt_avg = dt if self._dt_avg == 0.0 else (1.0 - RATE_WEIGHT) * self._dt_avg + RATE_WEIGHT * dt
                self.rate_hz = 1.0 / self._dt_avg
        self.ticks += 1
        if ok:
            self.ok_ticks += 1
            if self.ok_ticks == 1:
                self._ok_first = now
            self._ok_last = now
        # a timer's tick in place of a late pose (not the first tick, at the start: no pose was due yet)
        self.last_bridge = ok and self.last_tick is not None and not (fresh if arrived is None else arrived)
        self.last_tick, self.last_fresh, self.last_ok = now, fresh, ok
        if fresh:
            self.last_src = src

    @property
    def ok_rate_hz(self) -> float:
        span = self._ok_last - self._ok_first
        return (self.ok_ticks - 1) / span if span > 0 else 0.0

    def stats(self) -> dict[str, float]:
        """The follower's timing figures, as its stats file reports them."""
        return {
            "ticks": self.ticks,
            "missed": self.missed,
            "gaps": self.gaps,
            "period_s": self.period,
            "ok_ticks": self.ok_ticks,
            "ok_rate_hz": self.ok_rate_hz,
        }


@dataclass
class FixedRate:
    """Ticks on the grid ``start + k * period`` [s since the epoch; s]: ``due`` is the next slot's instant."""

    start: float
    period: float
    ticks: int = 0
    missed: int = 0  # slots overrun by a late tick
    k: int = 0  # the next slot

    @property
    def due(self) -> float:
        return self.start + self.k * self.period

    def on_tick(self, now: float) -> bool:
        """Count a tick at ``now`` [s since the epoch] in the latest slot it reached, the slots it skipped as missed;
        False, counting nothing, when ``now`` is before ``due`` (woken early)."""
        if now < self.due:
            return False
        # At least the due slot: at ``now == due`` float rounding can put (now - start) / period just below k.
        slot = max(self.k, math.floor((now - self.start) / self.period))
        self.missed += slot - self.k
        self.k = slot + 1
        self.ticks += 1
        return True

    @property
    def rate_hz(self) -> float:
        """The achieved rate [Hz]: the nominal rate times the share of slots that ticked."""
        return self.ticks / max(self.ticks + self.missed, 1) / self.period


@dataclass
class StatusEvery:
    """A status on every change of state and at least every ``period`` [s]."""

    period: float
    state: str = ""  # the last state sent
    next: float = -math.inf  # when the next repeat is due [s since the epoch]

    def due(self, now: float, state: str) -> bool:
        """True when a status with ``state`` should go out at ``now`` [s since the epoch]; it is then taken as sent."""
        if state == self.state and now < self.next:
            return False
        self.state, self.next = state, now + self.period
        return True


@dataclass
class Every:
    """True for the first call at or after each instant of the grid ``t0 + k * period`` [s since the epoch].

    A grid, not "``period`` since the last true": events that come a little late (a pose after its robot's tick)
    keep the rate at 1 / ``period``, never one event in two.  After a pause the next true is the first call, then
    the grid's next instant: it never bursts to catch up.  ``t0`` (None: the first call) is the run's start for
    every robot's beacon, so the fleet's beacons go out in the same control period and reach a controller
    close together, where Zenoh reads several in one wake-up.
    """

    period: float
    t0: float | None = None
    next: float = -math.inf

    def due(self, now: float) -> bool:
        if self.t0 is None:
            self.t0 = now
        if now < self.next:
            return False
        # the grid's next instant after now (1e-9: a call on an instant of the grid is at it, not before it)
        self.next = self.t0 + (math.floor((now - self.t0) / self.period + 1e-9) + 1) * self.period
        return True
