"""A model of a rover's response: what it drives (applied v, w) when it is commanded (v, w).

An ideal unicycle applies its command at once.  A real rover (ArduPilot Rover's speed and
steering controllers, docs/sitl.md) does not: its response is modelled per channel
(v [m/s], w [rad/s]) as a chain of three elements,

    u(t) = c(t - dead_time)                     (D1) a delay line (the command path's latency)
    r' = clip(u - r, +-rate_max) -> r            (D2) a rate limit (a_max [m/s^2], alpha_max [rad/s^2])
    tau y' = r - y                               (D3) a first-order lag (tau_v, tau_w [s]); y is applied

with c the command held from its instant on (zero-order hold).  ``Response.advance`` integrates
(D1)-(D3) in closed form between the instants where the delayed input changes, so a step of
any length is exact and stable (no explicit Euler: a dt larger than tau is fine), and it
returns the integrals of v and w over the interval, for the pose: the heading is then exact,
and the position (an arc with the mean v and w) exact to first order in the variation of v
and w over the step.

Pure: no I/O, no clock; time is whatever the caller says.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from fleet.model import unicycle_step


@dataclass(frozen=True, slots=True)
class DynamicsParams:
    """(D1)-(D3)'s parameters; zero / None turn an element off (all off: the ideal unicycle)."""

    tau_v: float = 0.0  # [s] time constant of the speed's lag (D3)
    tau_w: float = 0.0  # [s] time constant of the turn rate's lag (D3)
    dead_time: float = 0.0  # [s] delay between a command and the start of its effect (D1)
    a_max: float | None = None  # [m/s^2] rate limit of the speed target (D2); None: none
    alpha_max: float | None = None  # [rad/s^2] rate limit of the turn-rate target (D2); None: none

    @property
    def ideal(self) -> bool:
        return (
            self.tau_v == 0.0
            and self.tau_w == 0.0
            and self.dead_time == 0.0
            and self.a_max is None
            and self.alpha_max is None
        )


def spec(p: DynamicsParams) -> str:
    """``p`` as the emulator's ``--dynamics`` value: ``tau_v=0.16,tau_w=0,dead_time=0.04,a_max=1,alpha_max=2``
    (a rate limit that is off is left out)."""
    parts = [f"tau_v={p.tau_v:g}", f"tau_w={p.tau_w:g}", f"dead_time={p.dead_time:g}"]
    parts += [f"{k}={x:g}" for k, x in (("a_max", p.a_max), ("alpha_max", p.alpha_max)) if x is not None]
    return ",".join(parts)


def parse_spec(text: str) -> dict[str, float]:
    """``spec``'s text back to its fields (unchecked numbers; the caller validates them): KEY=VALUE,..."""
    out: dict[str, float] = {}
    for part in text.split(","):
        key, sep, val = part.partition("=")
        key = key.strip()
        if not sep or key not in DynamicsParams.__dataclass_fields__:
            fields = ", ".join(DynamicsParams.__dataclass_fields__)
            raise ValueError(f"want KEY=VALUE,... with KEY one of {fields}; got {part!r}")
        if key in out:
            raise ValueError(f"{key} given twice")
        try:
            out[key] = float(val)
        except ValueError:
            raise ValueError(f"{key}: {val!r} is not a number") from None
    return out


def lag_ramp(y0: float, r0: float, s: float, tau: float, h: float) -> tuple[float, float]:
    """(D3) over ``h`` [s] for a ramp input r(t) = r0 + s t: (y(h), the integral of y over [0, h]).

    y(t) = r(t) - s tau + (y0 - r0 + s tau) exp(-t / tau); tau = 0: y = r."""
    if h <= 0.0:
        return y0, 0.0
    if tau <= 0.0:
        return r0 + s * h, r0 * h + 0.5 * s * h * h
    e = math.exp(-h / tau)
    c = y0 - r0 + s * tau
    return r0 + s * h - s * tau + c * e, r0 * h + 0.5 * s * h * h - s * tau * h + c * tau * (1.0 - e)


def channel_step(y: float, r: float, u: float, tau: float, rate: float | None, h: float) -> tuple[float, float, float]:
    """One channel over ``h`` [s] with the delayed input ``u`` held: (D2) then (D3) in closed form.

    Returns (y, r, the integral of y over the interval)."""
    if rate is None:
        y1, area = lag_ramp(y, u, 0.0, tau, h)
        return y1, u, area
    du = u - r
    s = math.copysign(rate, du) if du != 0.0 else 0.0
    h1 = min(h, abs(du) / rate) if s != 0.0 else 0.0  # the ramp's part of the interval
    y1, a1 = lag_ramp(y, r, s, tau, h1)
    r1 = u if h1 < h or abs(du) <= rate * h else r + s * h1
    y2, a2 = lag_ramp(y1, r1, 0.0, tau, h - h1)
    return y2, r1, a1 + a2


class Response:
    """(D1)-(D3) for both channels, stepped by the caller's time [s] (any origin, non-decreasing).

    ``command(t, v, w)``: a command given at ``t`` (its effect starts at t + dead_time);
    ``advance(t1)``: integrate to ``t1``, returning (the integral of v [m], of w [rad]) over it;
    ``v``, ``w``: the applied velocity now (just after any command that took effect now)."""

    __slots__ = ("p", "queue", "r_v", "r_w", "t", "u_v", "u_w", "v", "w")

    def __init__(self, p: DynamicsParams, t: float = 0.0, v: float = 0.0, w: float = 0.0) -> None:
        self.p = p
        self.t = t
        self.u_v = self.r_v = self.v = v
        self.u_w = self.r_w = self.w = w
        self.queue: deque[tuple[float, float, float]] = deque()  # (release instant [s], v, w), in order

    def command(self, t: float, v: float, w: float) -> None:
        """Command (v, w) from ``t`` on; it reaches the rate limiter at t + dead_time (D1)."""
        at = t + self.p.dead_time
        if self.queue and at < self.queue[-1][0]:
            at = self.queue[-1][0]  # a command never overtakes an earlier one
        self.queue.append((max(at, self.t), v, w))
        self._release()

    def _release(self) -> None:
        """Take the commands due by now as the delayed input; jump what has no dynamics (right limit)."""
        q, p = self.queue, self.p
        while q and q[0][0] <= self.t:
            _, self.u_v, self.u_w = q.popleft()
            if p.a_max is None:
                self.r_v = self.u_v
                if p.tau_v <= 0.0:
                    self.v = self.u_v
            if p.alpha_max is None:
                self.r_w = self.u_w
                if p.tau_w <= 0.0:
                    self.w = self.u_w

    def advance(self, t1: float) -> tuple[float, float]:
        """Integrate (D1)-(D3) from the current instant to ``t1`` [s]: (integral of v [m], of w [rad])."""
        p, q = self.p, self.queue
        dist = turn = 0.0
        while self.t < t1:
            t_next = min(t1, q[0][0]) if q else t1
            h = t_next - self.t
            self.v, self.r_v, a = channel_step(self.v, self.r_v, self.u_v, p.tau_v, p.a_max, h)
            self.w, self.r_w, b = channel_step(self.w, self.r_w, self.u_w, p.tau_w, p.alpha_max, h)
            dist += a
            turn += b
            self.t = t_next
            self._release()
        return dist, turn

    def reset(self, t: float, v: float = 0.0, w: float = 0.0) -> None:
        """At rest (or at (v, w)) at ``t``, nothing queued: a robot halted for good."""
        self.__init__(self.p, t, v, w)  # type: ignore[misc]

    def pending(self) -> list[tuple[float, float, float]]:
        """The commands given but not yet in effect: (release instant [s], v, w)."""
        return list(self.queue)


PREDICT_SUBSTEP_S = 0.02  # [s] the prediction's integration step: the arc error is O(substep^2 * v * w')


class Predictor:
    """A follower's model of its own robot, to feed its law the robot's state when its command takes effect.

    ``sent(t, v, w)``: every command the follower gives (the model's input); ``predict(now, x, y, theta, v,
    w)``: the robot's pose and (v, w) ``horizon`` [s] after ``now``, from its measured pose and velocity at
    ``now`` and the commands already sent (those still in the delay line, then the last one held).  The
    model's internal state (the delay line, the rate limiters' targets) is its own replay of the commands
    (they depend on the commands only); the lag's output is reset to the measured (v, w) at each call, so a
    model error does not accumulate.  The horizon is the dead time plus the larger lag's time constant:
    the command given now shows in the motion after the dead time, and a first-order lag delays what follows
    by about its time constant (docs/sitl.md)."""

    __slots__ = ("horizon", "model", "p")

    def __init__(self, p: DynamicsParams) -> None:
        self.p = p
        self.model = Response(p)
        self.horizon = p.dead_time + max(p.tau_v, p.tau_w)

    def sent(self, t: float, v: float, w: float) -> None:
        m = self.model
        if t > m.t:
            m.advance(t)
        m.command(t, v, w)

    def predict(
        self, now: float, x: float, y: float, theta: float, v: float, w: float
    ) -> tuple[float, float, float, float, float]:
        """(x, y, theta [m, m, rad; world ENU], v [m/s], w [rad/s]) at ``now + horizon``."""
        m = self.model
        if now > m.t:
            m.advance(now)
        r = Response(self.p, now, v, w)
        r.u_v, r.u_w, r.r_v, r.r_w = m.u_v, m.u_w, m.r_v, m.r_w
        if self.p.a_max is None:
            r.r_v = r.u_v
        if self.p.alpha_max is None:
            r.r_w = r.u_w
        r.queue.extend(m.queue)
        t, t_end = now, now + self.horizon
        while t < t_end - 1e-12:
            t1 = min(t_end, t + PREDICT_SUBSTEP_S)
            dist, turn = r.advance(t1)
            h = t1 - t
            x, y, theta = unicycle_step(x, y, theta, dist / h, turn / h, h)
            t = t1
        return x, y, theta, r.v, r.w
