"""The safety filter: a follower keeps ``min_distance`` from every robot it knows of.

It runs after the law and before the actuator limits' last word, in one place for every
engine (``follower.control_step``: `fleet sim`, `fleet compare`, `fleet sweep` over arrays,
and the follower process).  docs/safety.md derives it; in short:

For each neighbour j within ``sensing_radius``, with n the unit vector from the robot to j,
d the distance and g = d - D the gap to the safety distance D (grown, for a neighbour not
heard from for longer than ``stale_after``, by how far it could have moved since), the
robot's own closing speed toward j must stay below what the gap allows:

    v * c  <=  S,   S = min(gamma g, s_brake(g)) - u_j                                  (S1)

- ``gamma g`` [m/s] is the control-barrier condition h' >= -gamma h on h = g: the gap can
  at most decay exponentially, so it never reaches 0 (and where robots start inside D,
  g < 0 forces them apart: S < 0);
- ``s_brake(g) = -a T + sqrt((a T)^2 + 2 a g)`` is the braking curve of a robot that
  decelerates at ``a = a_max`` [m/s^2] after one control period T of latency: the closing
  speed from which it can still stop within the gap (only with an acceleration limit);
- ``u_j = max(0, -v_j . n)`` [m/s] is j's own speed toward the robot, counted in full, while
  its speed away is not counted (it may stop at once: a braking leader is met by braking);
  a stale neighbour's growth counts as approach at ``growth_speed``;
- ``c`` is the cosine of the bearing of j from the robot's heading at mid-step, widened by
  the turn the robot can make while it brakes (``w_max |v| / a``): a robot that can turn
  toward j faster than it can stop is held to the speed from which it can still stop.
  Reversing is bounded the same way with the bearing from the robot's back.

(S1) bounds the speed v only, so each neighbour gives an interval and the filter's v is
the law's v clipped to the intersection, the least change (in v) that meets every bound;
the turn rate w is the law's.  Where the intervals do not meet (robots ahead of it and
behind it too close) the robot stops: ``blocked``.  It is ``blocked`` too where it is held
(|v| under 1 cm/s) while the law wants to move.  Each follower protects itself from what it
hears: a root robot (which runs no law) and robots it cannot hear are not slowed.

Pure math on floats or numpy arrays (``fleet.ops``); no I/O, no clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

BLOCKED = "blocked"
ACTING = "safety"
SLOT_UNREACHABLE = "slot_unreachable"

_BIG = 1e9  # [m/s] "no bound" in the arithmetic (arrays cannot hold a Python branch per sample)
_C_MIN = 1e-6  # cosines below this put no bound on that direction
HELD_V = 0.01  # [m/s] a robot held below this while its law asks for more is blocked


@dataclass(frozen=True, slots=True)
class SafetyParams:
    """The filter's parameters for one follower.

    ``min_distance`` D [m] centre to centre; ``sensing_radius`` [m]: neighbours farther than
    this are ignored; ``gain`` gamma [1/s] of (S1); ``a_brake`` [m/s^2] the deceleration it
    can count on (the limits' a_max; None: it can stop within one step); ``w_max`` [rad/s]
    its turn-rate limit (None: unlimited); ``latency`` T [s]: one control period;
    ``stale_after`` [s]: a neighbour's pose older than this is grown by
    ``growth_speed`` [m/s] times its age, up to ``stale_horizon`` [s] of it (how long a robot
    cut off may keep moving before its own failsafe stops it: ArduPilot Rover's GUIDED timeout
    is 3 s, sim_robot's ``fleet.cmd_timeout`` 0.5 s), and while it grows the growth counts as
    approach; ``v_cap`` [m/s]
    the speed limit either way: a bound beyond it is no bound (the limits hold it anyway), so
    the filter is not said to act where only the limits do.
    """

    min_distance: float = 0.5
    sensing_radius: float = 5.0
    gain: float = 2.0
    a_brake: float | None = None
    w_max: float | None = None
    latency: float = 0.02
    stale_after: float = 0.5
    growth_speed: float = 2.0
    stale_horizon: float = 3.0
    v_cap: float | None = None  # [m/s] the fastest the limits let it drive (either way); None: unlimited

    def __post_init__(self) -> None:
        for k in ("min_distance", "sensing_radius", "gain", "latency", "stale_after", "growth_speed", "stale_horizon"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{k} must be a finite number > 0, got {v!r}")


class Neighbour(NamedTuple):
    """What the filter needs of one other robot at the filter's instant (floats or arrays):
    position ``x``, ``y`` [m; world ENU], velocity ``vx``, ``vy`` [m/s; world ENU], and ``grow`` [m]
    the safety distance's growth for a pose not heard from lately (0 when fresh); ``stale``
    (bool or bool array) whether it is, so its growth counts as approach."""

    x: Any
    y: Any
    vx: Any
    vy: Any
    grow: Any
    stale: Any


class Filtered(NamedTuple):
    """The filter's output: speed ``v`` [m/s] and turn rate ``w`` [rad/s]; ``acting`` (bool/array): it
    changed v; ``blocked``: no speed meets every bound, or it holds the robot while the law wants to
    move; ``d_min`` [m]: distance to the nearest robot it knows of (``_BIG`` when none)."""

    v: Any
    w: Any
    acting: Any
    blocked: Any
    d_min: Any


def bounds(
    m: Any, p: SafetyParams, x: Any, y: Any, ch: Any, sh: Any, turn: tuple[Any, Any] | None, nb: Neighbour
) -> tuple[Any, Any, Any]:
    """(v_lo, v_hi, d) [m/s, m/s, m]: the speed interval (S1) leaves with one neighbour, and its distance.

    ``x, y`` [m] the robot's position, ``ch, sh`` cos and sin of its mid-step heading, ``turn`` the cos and
    sin of the angle it can turn while braking (None: none).
    """
    dx = nb.x - x
    dy = nb.y - y
    d = m.sqrt(dx * dx + dy * dy)
    d_safe = m.maximum(d, 1e-12)
    ux = dx / d_safe
    uy = dy / d_safe
    gap = d - (p.min_distance + nb.grow)
    s = p.gain * gap
    if p.a_brake is not None:
        at = p.a_brake * p.latency
        brake = -at + m.sqrt(at * at + 2.0 * p.a_brake * m.maximum(gap, 0.0))
        s = m.where(gap > 0.0, m.minimum(s, brake), s)
    approach = m.maximum(-(nb.vx * ux + nb.vy * uy), 0.0) + m.where(nb.stale, p.growth_speed, 0.0)
    big_s = s - approach
    c = ch * ux + sh * uy  # cos of the neighbour's bearing phi from the heading
    if turn is None:
        cf, cb = c, -c  # forward closing speed v c, reverse -v (-c)
    else:
        # cos(max(phi - turn, 0)) without the angle itself: phi > turn <=> c < cos(turn), and then
        # cos(phi - turn) = c cos(turn) + |sin phi| sin(turn); the same from the back (pi - phi).
        ct, st = turn
        sp = m.fabs(ch * uy - sh * ux)
        cf = m.where(c < ct, c * ct + sp * st, 1.0)
        cb = m.where(-c < ct, -c * ct + sp * st, 1.0)
    v_hi = m.where(cf > _C_MIN, big_s / m.maximum(cf, _C_MIN), _BIG)
    v_lo = m.where(cb > _C_MIN, -big_s / m.maximum(cb, _C_MIN), -_BIG)
    far = d - nb.grow > p.sensing_radius
    if p.v_cap is not None:
        far = far | (big_s >= p.v_cap)  # both bounds beyond the speed limit: no constraint
    return m.where(far, -_BIG, v_lo), m.where(far, _BIG, v_hi), d


def apply(
    m: Any,
    p: SafetyParams,
    x: Any,
    y: Any,
    th: Any,
    v_now: Any,
    v_law: Any,
    w_law: Any,
    dt: float,
    neighbours: list[Neighbour],
) -> Filtered:
    """The filter over every neighbour: the law's (v_law, w_law) with v clipped to the common interval."""
    w = w_law
    if p.w_max is not None:
        w = m.minimum(m.maximum(w_law, -p.w_max), p.w_max)
    hm = th + 0.5 * w * dt  # the heading at mid-step, along which the step moves the robot
    ch = m.cos(hm)
    sh = m.sin(hm)
    turn = None
    if p.a_brake is not None:
        # The angle it can turn while it brakes from |v_now| (all the way round without a turn limit).
        ang = math.pi + 0.0 * v_now if p.w_max is None else m.minimum(p.w_max * m.fabs(v_now) / p.a_brake, math.pi)
        turn = (m.cos(ang), m.sin(ang))
    lo = -_BIG + 0.0 * v_law
    hi = _BIG + 0.0 * v_law
    d_min = _BIG + 0.0 * v_law
    for nb in neighbours:
        a, b, d = bounds(m, p, x, y, ch, sh, turn, nb)
        lo = m.maximum(lo, a)
        hi = m.minimum(hi, b)
        d_min = m.minimum(d_min, d)
    infeasible = lo > hi
    v = m.where(infeasible, 0.0, m.minimum(m.maximum(v_law, lo), hi))
    acting = v != v_law
    blocked = infeasible | (acting & (m.fabs(v) < HELD_V) & (m.fabs(v_law) >= HELD_V))
    return Filtered(v, w_law, acting, blocked, d_min)


def reach(p: SafetyParams, speed: float) -> float:
    """The distance [m] beyond which a neighbour approaching at up to ``speed`` [m/s] constrains nothing
    (``bounds`` gives no bound, whatever the robot's heading): the sensing radius, or nearer, the gap
    from which (S1) allows more than ``v_cap``.  The scalar path skips neighbours beyond it."""
    if p.v_cap is None:
        return p.sensing_radius
    x = p.v_cap + speed  # S >= v_cap needs min(gamma g, s_brake(g)) >= v_cap + approach
    gap = x / p.gain
    if p.a_brake is not None:
        at = p.a_brake * p.latency
        gap = max(gap, ((x + at) ** 2 - at * at) / (2.0 * p.a_brake))
    return min(p.sensing_radius, p.min_distance + gap)


def neighbour_from_pose(
    p: SafetyParams, now: float, x: float, y: float, theta: float, v: float, w: float, stamp: float
) -> Neighbour:
    """A neighbour from its pose message at ``now`` [s]: moved along its arc to ``now`` when fresh,
    grown by ``growth_speed`` times its age (up to ``stale_horizon``) when older than ``stale_after``."""
    age = now - stamp
    if age > p.stale_after:
        # Not ignored: somewhere within how far it could have gone; growing (approaching) until the horizon.
        return Neighbour(x, y, 0.0, 0.0, p.growth_speed * min(age, p.stale_horizon), age < p.stale_horizon)
    if age > 0.0 and (v != 0.0 or w != 0.0):
        from fleet.model import unicycle_step

        x, y, theta = unicycle_step(x, y, theta, v, w, age)
    return Neighbour(x, y, v * math.cos(theta), v * math.sin(theta), 0.0, False)
