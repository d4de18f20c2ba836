"""What a follower sees: pose messages delayed, dropped and noisy (robustness studies).

In ``fleet up`` a follower knows its leader's pose and (v, w), and its own pose, only
from pose messages.  ``Measurement`` models that path inside the deterministic
simulator: every robot publishes one pose message per step (its pose at t_k and the
(v, w) it applies from t_k, stamped t_k); a follower at t_k receives the message published
``delay`` earlier (rounded to whole steps; before the first one could have arrived it
uses the one from t = 0, the known start), loses it with probability ``drop`` (and
keeps the last message it received), and adds Gaussian noise to what it received.
The first message is always received.  One seeded ``random.Random`` draws, in a fixed
order, so runs are deterministic.

Only what the follower sees changes (it judges staleness by the stamp, as in `fleet up`):
the simulator records true poses and true errors.
Pure: no clock, no I/O.
"""

from __future__ import annotations

import random
from collections import deque

Message = tuple[float, float, float, float, float, float, float]


class Measurement:
    """Pose-message channel model for one run (see the module docstring)."""

    def __init__(
        self,
        robots: list[str],
        dt: float,
        pos_std: float = 0.0,
        theta_std: float = 0.0,
        v_std: float = 0.0,
        w_std: float = 0.0,
        delay: float = 0.0,
        drop: float = 0.0,
        seed: int = 0,
    ) -> None:
        self.steps_delay = max(0, round(delay / dt))
        self.pos_std, self.theta_std, self.v_std, self.w_std = pos_std, theta_std, v_std, w_std
        self.drop = drop
        self.rng = random.Random(seed)
        self._hist: dict[str, deque[list[float]]] = {r: deque(maxlen=self.steps_delay + 1) for r in robots}
        self._held: dict[tuple[str, str], Message] = {}

    def publish(self, robot: str, t: float, x: float, y: float, theta: float, v: float, w: float) -> None:
        """Start of step k (t = t_k [s]): the robot's pose message (its (v, w) is filled in by ``set_velocity``)."""
        self._hist[robot].append([t, x, y, theta, v, w])

    def set_velocity(self, robot: str, v: float, w: float) -> None:
        """The robot's applied (v, w) at t_k, once known (leaders before their followers)."""
        msg = self._hist[robot][-1]
        msg[4] = v
        msg[5] = w

    def receive(self, follower: str, source: str) -> Message:
        """What ``follower`` knows of ``source``'s pose now: (t, x, y, theta, v, w, stamp), the fields of a
        ``messages.PoseMsg`` (stamp = t: the instant the message was published); a dropped message leaves
        the last one received."""
        key = (follower, source)
        held = self._held.get(key)
        rng = self.rng
        if held is not None and self.drop > 0.0 and rng.random() < self.drop:
            return held
        t, x, y, th, v, w = self._hist[source][0]  # the oldest kept message: published `delay` ago
        if self.pos_std > 0.0:
            x += rng.gauss(0.0, self.pos_std)
            y += rng.gauss(0.0, self.pos_std)
        if self.theta_std > 0.0:
            th += rng.gauss(0.0, self.theta_std)
        if source != follower:
            if self.v_std > 0.0:
                v += rng.gauss(0.0, self.v_std)
            if self.w_std > 0.0:
                w += rng.gauss(0.0, self.w_std)
        msg = (t, x, y, th, v, w, t)
        self._held[key] = msg
        return msg
