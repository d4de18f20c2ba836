"""The simulated robot's tick, without I/O or a clock: one unicycle driven by timed commands.

``SimRobotCore`` holds a pose [m, m, rad; world ENU] and the (v [m/s], w [rad/s]) it
applies.  Commands take effect at the instant they were received, and the pose is
integrated exactly between events (``model.unicycle_step``), so the robot's path does
not depend on how often its loop runs.  A command older than ``cmd_timeout`` [s] stops
the robot at exactly ``last command + cmd_timeout``: a robot whose controller dies or
is cut off stops by itself.  ``halt`` stops it for good (the end of a run).

With a response model (``response``, the robot's ``dynamics:``) it applies the model's response to its
commands (fleet.dynamics), as `fleet sim` does, integrated in arcs of at most ``SUBSTEP_S``.

A command is untrusted input: ``command`` ignores a non-finite one and clamps the rest to the
robot's limits (``v_max``, ``v_min`` [m/s; default -v_max], ``w_max`` [rad/s]; None: no limit).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from fleet.dynamics import Response
from fleet.model import unicycle_step

SUBSTEP_S = 0.02  # [s] with a response model, the longest arc integrated with one (v, w)


@dataclass(slots=True)
class SimRobotCore:
    x: float
    y: float
    theta: float
    t: float  # the instant the pose holds for [s since the epoch]
    cmd_timeout: float = 0.5
    v: float = 0.0
    w: float = 0.0
    last_cmd: float | None = None
    halted: bool = False
    timed_out: int = 0  # how many times stale commands stopped the robot
    v_max: float | None = None
    v_min: float | None = None
    w_max: float | None = None
    clamped: int = 0  # commands beyond the limits, applied clamped
    ignored: int = 0  # non-finite commands, not applied
    # its response to commands (``dynamics:``, fleet.dynamics; time on the same clock as ``t``); None: at once.
    # With it, ``v``, ``w`` are what it applies (its pose messages carry them), ``cmd`` what it was told.
    response: Response | None = None
    cmd: tuple[float, float] = (0.0, 0.0)

    def _move(self, t1: float) -> None:
        if t1 <= self.t:
            return
        resp = self.response
        if resp is None:
            if self.v != 0.0 or self.w != 0.0:
                self.x, self.y, self.theta = unicycle_step(self.x, self.y, self.theta, self.v, self.w, t1 - self.t)
            self.t = t1
            return
        while self.t < t1:  # the model's (v, w) change along the way: arcs of at most SUBSTEP_S
            t = min(t1, self.t + SUBSTEP_S)
            dist, turn = resp.advance(t)
            h = t - self.t
            self.x, self.y, self.theta = unicycle_step(self.x, self.y, self.theta, dist / h, turn / h, h)
            self.t = t
        self.v, self.w = resp.v, resp.w

    def advance(self, now: float) -> None:
        """Integrate to ``now``, stopping at the command timeout if it falls inside the interval."""
        moving = (self.v != 0.0 or self.w != 0.0) if self.response is None else self.cmd != (0.0, 0.0)
        if self.last_cmd is not None and moving:
            deadline = self.last_cmd + self.cmd_timeout
            if deadline <= now:
                self._move(deadline)
                if self.response is None:
                    self.v = self.w = 0.0
                else:  # told to stop: it stops as its model does
                    self.response.command(deadline, 0.0, 0.0)
                    self.cmd = (0.0, 0.0)
                    self.v, self.w = self.response.v, self.response.w
                self.timed_out += 1
        self._move(now)

    def clamp(self, v: float, w: float) -> tuple[float, float]:
        """(v, w) within the robot's limits."""
        if self.v_max is not None:
            v_min = -self.v_max if self.v_min is None else self.v_min
            v = max(v_min, min(self.v_max, v))
        elif self.v_min is not None:
            v = max(self.v_min, v)
        if self.w_max is not None:
            w = max(-self.w_max, min(self.w_max, w))
        return v, w

    def command(self, at: float, v: float, w: float) -> bool:
        """Apply (v, w), clamped to the limits, from instant ``at`` (when it was received) on; ignored after
        ``halt``, and when not finite (then False)."""
        if not (math.isfinite(v) and math.isfinite(w) and math.isfinite(at)):
            self.ignored += 1
            return False
        if at < self.t:
            at = self.t  # a command seen after a later tick applies from that tick
        self.advance(at)
        if self.halted:
            return True
        cv, cw = self.clamp(v, w)
        if (cv, cw) != (v, w):
            self.clamped += 1
        if self.response is None:
            self.v, self.w = cv, cw
        else:
            self.response.command(at, cv, cw)
            self.cmd = (cv, cw)
            self.v, self.w = self.response.v, self.response.w
        self.last_cmd = at
        return True

    def halt(self, now: float) -> None:
        """Stop for good at ``now`` (the end of a run: at rest at once, whatever its model)."""
        self.advance(now)
        self.v = self.w = 0.0
        if self.response is not None:
            self.response.reset(now)
            self.cmd = (0.0, 0.0)
        self.halted = True
