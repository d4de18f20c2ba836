"""Relative kinematics of a leader–follower pair (Li & Xiao, Section 2).

Frames: the world frame is planar ENU (x east, y north, metres); headings are
radians counter-clockwise from +x.  The leader's body frame has x forward and
y to the left.  ``l_x, l_y`` [m] are the follower's position in the leader's
body frame, eq. (1); ``e_theta = theta_F - theta_L`` [rad], eq. (8), wrapped to
(-pi, pi].

Everything here is pure: no I/O, no clock.  Functions take plain numbers rather
than small objects because the simulator calls them in its inner loop.  Eq. (1) and
the unicycle step are written once (``relative_core``, ``unicycle_core``) for floats
and for numpy arrays alike (the ops namespace ``m`` of ``fleet.ops``); the float
functions below call them.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

from fleet.ops import ScalarOps, wrap_angle


class Pose(NamedTuple):
    """A planar pose: ``x``, ``y`` [m; world ENU], ``theta`` [rad; CCW from +x]."""

    x: float
    y: float
    theta: float


class Relative(NamedTuple):
    """Follower relative to leader: ``lx``, ``ly`` [m; leader body frame], ``e_theta`` [rad]."""

    lx: float
    ly: float
    e_theta: float


def relative_core(m: Any, x_l: Any, y_l: Any, s_l: Any, c_l: Any, th_l: Any, x_f: Any, y_f: Any, th_f: Any):
    """Eq. (1) and (8) given sin and cos of th_L (``s_l``, ``c_l``): (l_x, l_y, e_theta).

    l_x = -(X_L - X_F) cos th_L - (Y_L - Y_F) sin th_L
    l_y =  (X_L - X_F) sin th_L - (Y_L - Y_F) cos th_L
    e_theta = th_F - th_L, wrapped to (-pi, pi].
    """
    dx = x_l - x_f
    dy = y_l - y_f
    return -dx * c_l - dy * s_l, dx * s_l - dy * c_l, m.wrap(th_f - th_l)


def relative_coordinates(x_l: float, y_l: float, th_l: float, x_f: float, y_f: float, th_f: float) -> Relative:
    """Eq. (1) and (8) on floats (``relative_core``)."""
    return Relative(*relative_core(ScalarOps, x_l, y_l, math.sin(th_l), math.cos(th_l), th_l, x_f, y_f, th_f))


def follower_from_relative(x_l: float, y_l: float, th_l: float, lx: float, ly: float, e_theta: float) -> Pose:
    """Inverse of eq. (1): the follower's world pose from the leader's pose and (l_x, l_y, e_theta)."""
    c = math.cos(th_l)
    s = math.sin(th_l)
    return Pose(x_l + lx * c - ly * s, y_l + lx * s + ly * c, wrap_angle(th_l + e_theta))


def relative_rates(
    lx: float, ly: float, e_theta: float, v_l: float, w_l: float, v_f: float, w_f: float
) -> tuple[float, float, float]:
    """Eqs. (13)-(15): time derivatives of (l_x [m/s], l_y [m/s], e_theta [rad/s]).

    l_x' = l_y w_L + v_F cos e_theta - v_L          (13)
    l_y' = -l_x w_L + v_F sin e_theta               (14)
    e_theta' = w_F - w_L                            (15)
    """
    return (
        ly * w_l + v_f * math.cos(e_theta) - v_l,
        -lx * w_l + v_f * math.sin(e_theta),
        w_f - w_l,
    )


ARC_MIN_DTH = 1e-9  # [rad] below this turn over a step, the arc's r = v / w is replaced by its limit


def unicycle_core(m: Any, x: Any, y: Any, theta: Any, s0: Any, c0: Any, v: Any, w: Any, dt: float):
    """Exact unicycle motion over ``dt`` [s] with (v [m/s], w [rad/s]) held, given sin and cos of theta.

    Integrating x' = v cos th, y' = v sin th, th' = w in closed form (an arc) makes
    the simulator's kinematics exact for zero-order-hold commands, so a recording
    can be checked against the kinematics at any step size.  Where |w dt| < 1e-9 the
    arc's radius v / w is ill-conditioned and the chord along the mean heading is used:
    x + v dt cos(th + w dt / 2), with cos(th + dth/2) = (cos th + cos th1) / (2 cos(dth/2))
    and cos(dth/2) = 1 in double precision there, so no further sine is needed.
    Returns (x1, y1, theta1 wrapped to (-pi, pi]).
    """
    dth = w * dt
    th1 = theta + dth
    s1 = m.sin(th1)
    c1 = m.cos(th1)
    small = m.fabs(dth) < ARC_MIN_DTH
    r = v / m.where(small, 1.0, w)
    half = 0.5 * v * dt
    x1 = m.where(small, x + half * (c0 + c1), x + r * (s1 - s0))
    y1 = m.where(small, y + half * (s0 + s1), y - r * (c1 - c0))
    return x1, y1, m.wrap(th1)


def unicycle_step(x: float, y: float, theta: float, v: float, w: float, dt: float) -> Pose:
    """``unicycle_core`` on floats."""
    return Pose(*unicycle_core(ScalarOps, x, y, theta, math.sin(theta), math.cos(theta), v, w, dt))
