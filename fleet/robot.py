"""The simulated robot's tick, without I/O or a clock: one unicycle driven by timed commands.

``SimRobotCore`` holds a pose [m, m, rad; world ENU] and the (v [m/s], w [rad/s]) it
applies.  Commands take effect at the instant they were received, and the pose is
integrated exactly between events (``model.unicycle_step``), so the robot's path does
not depend on how often its loop runs.  A command older than ``cmd_timeout`` [s] stops
the robot at exactly ``last command + cmd_timeout``: a robot whose controller dies or
is cut off stops by itself.  ``halt`` stops it for good (the end of a run).

A command is untrusted input: ``command`` ignores a non-finite one and clamps the rest to the
robot's limits (``v_max``, ``v_min`` [m/s; default -v_max], ``w_max`` [rad/s]; None: no limit).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from fleet.model import unicycle_step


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

    def _move(self, t1: float) -> None:
        if t1 > self.t:
            if self.v != 0.0 or self.w != 0.0:
                self.x, self.y, self.theta = unicycle_step(self.x, self.y, self.theta, self.v, self.w, t1 - self.t)
            self.t = t1

    def advance(self, now: float) -> None:
        """Integrate to ``now``, stopping at the command timeout if it falls inside the interval."""
        if self.last_cmd is not None and (self.v != 0.0 or self.w != 0.0):
            deadline = self.last_cmd + self.cmd_timeout
            if deadline <= now:
                self._move(deadline)
                self.v = self.w = 0.0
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
        self.v, self.w = cv, cw
        self.last_cmd = at
        return True

    def halt(self, now: float) -> None:
        self.advance(now)
        self.v = self.w = 0.0
        self.halted = True
