"""Where a follower's slot is placed in a chain or tree (docs/chains.md), without I/O or a clock.

A follower's law (eq. 1 onwards) acts on a *source*: a unicycle state (x, y, theta, v, w) [m, m,
rad, m/s, rad/s; world ENU] on which its desired offset (3)-(5) places its slot.  The paper's
source is the leader's measured pose; ``formation.reference`` chooses, per follower:

- ``pose``: the leader's measured pose and (v, w) (the paper; every lag of the leader moves the slot);
- ``reference``: the leader's own *reference*, the pose and velocity the leader would have if it
  held its own slot exactly (``slot_of`` of the leader's source and offset; a root's reference is
  its pose).  A chain then composes references, not errors: no follower's error enters another's slot;
- ``root``: the root's pose with the offsets of the tree composed (``compose``): the formation as a
  rigid body in the root's frame (a virtual structure);
- ``blend``: the point between the leader's reference and its pose, ``blend`` of the way to the pose
  (``blend_source``): the leader's error enters the slot scaled by ``blend``.

``slot_of`` is the slot of (19), (20) as a virtual unicycle (``control.slot_reference``): what a
follower publishes as its own reference.  Every function runs on floats or arrays (``fleet.ops``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from fleet.control import slot_reference
from fleet.offset import DesiredOffset, OffsetProfile

MODES = ("pose", "reference", "root", "blend")
V_STOP = 1e-3  # [m/s] below this the slot stands still and keeps its leader's heading (no bearing to take)


def slot_of(m: Any, x: Any, y: Any, th: Any, v: Any, w: Any, off: DesiredOffset) -> tuple[Any, Any, Any, Any, Any]:
    """The slot that ``off`` places on the source (x, y, th, v, w), as a unicycle state.

    Position s = p + R(th) (l_x^d, l_y^d) (the inverse of eq. 1 at the desired offset); heading
    th + psi_r, speed v_r and turn rate w + psi_r' of the slot's motion (19), (20) (``slot_reference``:
    the source's acceleration taken as 0).  This is exactly the state a follower holding its slot
    has, so a follower of this one can place its own slot on it.
    """
    s, c = m.sin(th), m.cos(th)
    xs = x + off.lx_d * c - off.ly_d * s
    ys = y + off.lx_d * s + off.ly_d * c
    _f1, _f2, v_r, cr, sr, psi_dot = slot_reference(m, v, w, off, V_STOP)
    return xs, ys, m.wrap(th + m.atan2(sr, cr)), v_r, w + psi_dot


def blend_source(m: Any, lam: float, ref: tuple[Any, ...], pose: tuple[Any, ...]) -> tuple[Any, Any, Any, Any, Any]:
    """``lam`` of the way from the reference (x, y, th, v, w) to the pose: positions, speeds and turn
    rates linearly, the heading along the shorter arc.  lam = 0 is ``reference``, 1 is ``pose``."""
    xr, yr, thr, vr, wr = ref
    xp, yp, thp, vp, wp = pose
    return (
        xr + lam * (xp - xr),
        yr + lam * (yp - yr),
        m.wrap(thr + lam * m.wrap(thp - thr)),
        vr + lam * (vp - vr),
        wr + lam * (wp - wr),
    )


@dataclass(frozen=True, slots=True)
class ComposedOffset:
    """The offsets of a path in the tree, root side first, summed in one frame: the offset of the last
    robot from the first when every robot in between holds the first's heading (a rigid formation).

    Exact on straights and at rest; in a turn, a robot in between that holds its slot turns its heading
    along its slot's motion (``slot_of``), which this ignores: ``root`` mode is a virtual structure.
    l^d' and phi^d' come from the summed Cartesian rates (4), (5); the second derivatives that
    ``slot_reference`` takes from a constant-rate profile are exact only when every part is constant.
    """

    parts: tuple[OffsetProfile, ...]

    def polar(self, t: float) -> tuple[float, float, float, float]:
        d = self.at(t)
        return d.l, d.l_dot, d.phi, d.phi_dot

    def at(self, t: float) -> DesiredOffset:
        lx = ly = lxd = lyd = 0.0
        for p in self.parts:
            o = p.at(t)
            lx += o.lx_d
            ly += o.ly_d
            lxd += o.lx_d_dot
            lyd += o.ly_d_dot
        r2 = lx * lx + ly * ly
        r = math.sqrt(r2)
        l_dot = (lx * lxd + ly * lyd) / r if r > 0.0 else 0.0
        phi_dot = (lx * lyd - ly * lxd) / r2 if r2 > 0.0 else 0.0
        return DesiredOffset(r, l_dot, math.atan2(ly, lx), phi_dot, lx, ly, lxd, lyd)


def compose(parts: Sequence[OffsetProfile]) -> OffsetProfile:
    """One offset for a path of offsets (root side first); a single one is returned as it is."""
    return parts[0] if len(parts) == 1 else ComposedOffset(tuple(parts))


# --------------------------------------------------------------------------- path frame

TRAIL_DS = 0.01  # [m] a new point of the trail every this much of travel (bounds its length by the offset)


class Trail:
    """The path a source drove, for ``formation.frame: path``: points (arc length s [m], x, y [m], theta
    [rad], curvature kappa [1/m]), oldest first, kept back to ``keep`` [m] of travel behind the newest.

    s is the travel |v| dt, so it only grows (a source backing up lays its path again).  Before the
    source has driven ``keep``, the trail goes on straight back from its first point along its
    heading: a formation that starts in line starts on its trail.
    """

    __slots__ = ("keep", "pts", "tip")

    def __init__(self, keep: float) -> None:
        self.keep = keep
        self.pts: list[tuple[float, float, float, float, float]] = []
        # the source now (s, x, y, theta, kappa): less than TRAIL_DS past the newest point, not yet one of them
        self.tip: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def reset(self) -> None:
        self.pts.clear()

    def add(self, x: float, y: float, th: float, v: float, w: float) -> None:
        pts = self.pts
        kappa = w / v if abs(v) > V_STOP else 0.0
        if not pts:
            self.tip = (0.0, x, y, th, kappa)
            pts.append(self.tip)
            return
        s0, x0, y0, _th0, _k0 = pts[-1]
        d = math.hypot(x - x0, y - y0)
        s = s0 + d
        self.tip = (s, x, y, th, kappa)
        if d < TRAIL_DS:
            return
        pts.append(self.tip)
        # drop what lies more than `keep` behind, keeping one point at or beyond it to interpolate from
        while len(pts) > 2 and s - pts[1][0] >= self.keep:
            pts.pop(0)

    def at(self, back: float) -> tuple[float, float, float, float]:
        """(x, y, theta, kappa) of the trail ``back`` [m] of travel behind the source's last position."""
        pts = self.pts
        tip = self.tip
        target = tip[0] - back
        if back <= 0.0:
            return tip[1:]
        if target >= pts[-1][0]:  # between the newest point and the source
            pts = [pts[-1], tip]
        s0, x0, y0, th0, _ = pts[0]
        if target <= s0:  # before the first point: straight back along its heading
            d = s0 - target
            return x0 - d * math.cos(th0), y0 - d * math.sin(th0), th0, 0.0
        lo, hi = 0, len(pts) - 1  # the segment [lo, lo + 1] that holds the target (s only grows)
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if pts[mid][0] <= target:
                lo = mid
            else:
                hi = mid
        sa, xa, ya, tha, ka = pts[lo]
        sb, xb, yb, thb, kb = pts[hi]
        u = (target - sa) / (sb - sa) if sb > sa else 0.0
        dth = math.remainder(thb - tha, 2.0 * math.pi)
        return xa + u * (xb - xa), ya + u * (yb - ya), tha + u * dth, ka + u * (kb - ka)


def path_offset(off: DesiredOffset) -> tuple[float, float, DesiredOffset]:
    """A body-frame offset read in the path frame: ``back`` [m] of travel along the source's trail (the part
    of l_x^d behind it), its rate [m/s], and the rest (ahead, and sideways) as an offset on the trail point.

    So a slot l behind (phi = pi) is on the source's own path, l of travel back; a slot behind and to the
    side is that point moved sideways, square to the path there.
    """
    behind = off.lx_d < 0.0
    back, back_dot = (-off.lx_d, -off.lx_d_dot) if behind else (0.0, 0.0)
    lx, lxd = (0.0, 0.0) if behind else (off.lx_d, off.lx_d_dot)
    ly, lyd = off.ly_d, off.ly_d_dot
    r2 = lx * lx + ly * ly
    r = math.sqrt(r2)
    rest = DesiredOffset(
        r,
        (lx * lxd + ly * lyd) / r if r > 0.0 else 0.0,
        math.atan2(ly, lx) if r > 0.0 else 0.0,
        (lx * lyd - ly * lxd) / r2 if r2 > 0.0 else 0.0,
        lx,
        ly,
        lxd,
        lyd,
    )
    return back, back_dot, rest
