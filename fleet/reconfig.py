"""Changing the formation while it runs (docs/chains.md), without I/O or a clock.

A formation is a ``Tree``: per robot its ``Slot`` (leader, desired offset).  A change names only the
robots that change (``Edit``); ``apply`` makes the new tree or raises ``formation.FormationError``
with the robot and the reason (unknown robot, a cycle, a root given a leader or a follower made a
root, a chain too deep), leaving the old tree as it was (trees are immutable values).

A follower whose leader or offset changes does not jump to its new slot: from the change instant
``t_c`` its desired offset is a ``Transition`` from where it is relative to its (new) leader at
``t_c`` to the new offset, along a smoothstep of the Cartesian offset (l_x, l_y in the leader's
body frame; a polar path where the straight one passes near the leader), over ``transition_time``:
long enough that the extra speed the moving slot asks for stays within ``SPEED_SHARE`` of the
follower's v_max (the rest of v_max is the leader's own motion and the lag a chain adds).

``anchors`` is the one place that derives a follower's place in a tree (its leader, whether that is
a root, the root and the offsets composed from it, the robots above its leader): ``build`` makes a
follower's tick with it at the start and ``FollowerCore.switch`` at a change.

Pure: times are arguments [s since the run's start], nothing reads a clock.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import NamedTuple

from fleet import chain, formation, messages
from fleet.offset import ConstantRateOffset, DesiredOffset, OffsetProfile

SPEED_SHARE = 0.2  # the extra slot speed of a transition, as a share of v_max (docs/chains.md: why 0.2)
V_UNLIMITED = 1.0  # [m/s] the v_max a transition assumes for a follower without one
MIN_TRANSITION_S = 1.0  # [s] even a tiny change is approached, not stepped
MAX_TRANSITION_S = 600.0  # [s] a change across the field still ends within the run's time scale
SMOOTHSTEP_PEAK = 1.5  # max of d/dtau (3 tau^2 - 2 tau^3): the peak speed is 1.5 x the mean
NEAR_LEADER = 0.5  # a straight path closer to the leader than this share of the nearer end's l goes polar
MAX_CHAIN_DEPTH = 100  # as scenario.MAX_CHAIN_DEPTH (the scenario's bound, kept at a change)


class Slot(NamedTuple):
    """One robot's place: ``leader`` (None for a root) and its desired offset l^d = l + l_rate (t - t0) [m],
    phi^d = phi + phi_rate (t - t0) [rad; CCW from the leader's heading], ``t0`` [s since the run's start]
    the instant the offset was set (0 for the scenario's; the change instant for a change's)."""

    leader: str | None
    l: float = 0.0
    phi: float = 0.0
    l_rate: float = 0.0
    phi_rate: float = 0.0
    t0: float = 0.0

    def offset(self) -> ConstantRateOffset:
        """The offset as a profile of t [s since the run's start]."""
        return ConstantRateOffset(
            self.l - self.l_rate * self.t0, self.phi - self.phi_rate * self.t0, self.l_rate, self.phi_rate
        )


Tree = Mapping[str, Slot]


class Edit(NamedTuple):
    """What a change says of one robot: a new leader and/or a new offset (None: unchanged).  Rates default
    to 0 when an offset is given."""

    leader: str | None = None
    l: float | None = None
    phi: float | None = None
    l_rate: float | None = None
    phi_rate: float | None = None


def leaders_of(tree: Tree) -> dict[str, str | None]:
    return {n: s.leader for n, s in tree.items()}


def apply(tree: Tree, edits: Mapping[str, Edit], at: float, end: float | None = None) -> dict[str, Slot]:
    """The tree after ``edits`` at ``at`` [s since the run's start]; FormationError (robot, reason) when it
    is not a formation.  ``end`` [s]: the run's end, before which every l^d must stay positive.
    ``tree`` is not modified."""
    new = dict(tree)
    for name, e in edits.items():
        old = tree.get(name)
        if old is None:
            raise formation.FormationError(name, f"unknown robot {name!r}")
        if old.leader is None:
            raise formation.FormationError(
                name, f"robot {name!r} is a root (it drives its motion): it cannot be given a leader or an offset"
            )
        leader = old.leader if e.leader is None else e.leader
        if e.l is None and e.phi is None and (e.l_rate is not None or e.phi_rate is not None):
            raise formation.FormationError(name, "a rate needs its offset (l and phi) with it")
        if e.l is not None or e.phi is not None:
            # the offset as it stands at `at`, with the parts the edit does not give kept
            cur = old.offset().polar(at)
            l = cur[0] if e.l is None else e.l
            phi = cur[2] if e.phi is None else e.phi
            slot = Slot(leader, l, phi, e.l_rate or 0.0, e.phi_rate or 0.0, at)
        else:
            slot = old._replace(leader=leader)
        if not slot.l > 0.0 or not math.isfinite(slot.l) or not math.isfinite(slot.phi):
            raise formation.FormationError(name, f"l must be a finite distance > 0 m, got {slot.l:g}")
        if end is not None and slot.l + min(slot.l_rate, 0.0) * (end - at) <= 0.0:
            raise formation.FormationError(
                name, f"l^d reaches 0 before the run ends (t = {at + slot.l / -slot.l_rate:g} s)"
            )
        new[name] = slot
    for name, s in new.items():
        if s.leader is not None and s.leader not in new:
            raise formation.FormationError(name, f"unknown robot {s.leader!r}")
    depth = formation.depths(leaders_of(new))  # a self-loop or a cycle: FormationError naming it
    deepest = max(depth, key=depth.__getitem__)
    if depth[deepest] > MAX_CHAIN_DEPTH:
        raise formation.FormationError(
            deepest,
            f"robot {deepest!r} would be {depth[deepest]} followers down from its root (at most {MAX_CHAIN_DEPTH})",
        )
    return new


def changed(old: Tree, new: Tree) -> list[str]:
    """The followers whose leader or offset differs between the trees (each one gets a transition)."""
    return [n for n, s in new.items() if s.leader is not None and old.get(n) != s]


# --------------------------------------------------------------------------- a follower's place in a tree


@dataclass(frozen=True, slots=True)
class Anchors:
    """A follower's place in a tree (``FollowerCore``'s fields of the same names): its ``leader`` and
    ``offset``, ``leader_is_root``, the ``root`` and ``root_offset`` (the offsets from the root down to it,
    composed: ``chain.compose``), and ``ancestors``: the robots above its leader, nearest first, each with
    the offsets from it down to this follower composed (reattach mode)."""

    leader: str
    offset: OffsetProfile
    leader_is_root: bool
    root: str
    root_offset: OffsetProfile
    ancestors: tuple[tuple[str, OffsetProfile], ...] = field(default=())


def anchors(leaders: Mapping[str, str | None], offsets: Mapping[str, OffsetProfile], name: str) -> Anchors:
    """Follower ``name``'s place in the tree of ``leaders`` with every follower's ``offsets``."""
    path = [name]  # the path from the root down to this follower: [root, ..., leader, name]
    while (up := leaders[path[-1]]) is not None:
        path.append(up)
        if len(path) > len(leaders):
            raise formation.FormationError(name, "cycle in the formation")
    path.reverse()
    if len(path) < 2:
        raise ValueError(f"robot {name!r} is a root, not a follower")

    def composed(frm: int) -> OffsetProfile:
        return chain.compose([offsets[n] for n in path[frm + 1 :]])

    return Anchors(
        leader=path[-2],
        offset=offsets[name],
        leader_is_root=len(path) == 2,
        root=path[0],
        root_offset=composed(0),
        ancestors=tuple((path[i], composed(i)) for i in range(len(path) - 3, -1, -1)),
    )


def tree_anchors(tree: Tree, name: str) -> Anchors:
    """``anchors`` of a ``Tree``."""
    return anchors(leaders_of(tree), {n: s.offset() for n, s in tree.items() if s.leader is not None}, name)


# --------------------------------------------------------------------------- the transition


def smoothstep(tau: float) -> tuple[float, float, float]:
    """(s, ds/dtau, d2s/dtau2) of s = 3 tau^2 - 2 tau^3 on [0, 1] (0 and 1 outside): zero speed at both ends."""
    if tau <= 0.0:
        return 0.0, 0.0, 0.0
    if tau >= 1.0:
        return 1.0, 0.0, 0.0
    return tau * tau * (3.0 - 2.0 * tau), 6.0 * tau * (1.0 - tau), 6.0 - 12.0 * tau


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def _chord_near_leader(x0: float, y0: float, x1: float, y1: float) -> bool:
    """The straight path from (x0, y0) to (x1, y1) [m; leader frame] passes closer to the leader (the origin)
    than ``NEAR_LEADER`` of the nearer end's distance: it would sweep the slot over the leader."""
    dx, dy = x1 - x0, y1 - y0
    d2 = dx * dx + dy * dy
    u = 0.0 if d2 == 0.0 else min(max(-(x0 * dx + y0 * dy) / d2, 0.0), 1.0)
    closest = math.hypot(x0 + u * dx, y0 + u * dy)
    return closest < NEAR_LEADER * min(math.hypot(x0, y0), math.hypot(x1, y1))


def path_length(x0: float, y0: float, x1: float, y1: float) -> float:
    """Length [m] of the transition's path from (x0, y0) to (x1, y1) [m; leader frame]: the chord, or the
    polar path (l and phi linear) where the chord passes near the leader (``_chord_near_leader``)."""
    if not _chord_near_leader(x0, y0, x1, y1):
        return math.hypot(x1 - x0, y1 - y0)
    l0, l1 = math.hypot(x0, y0), math.hypot(x1, y1)
    dphi = _wrap(math.atan2(y1, x1) - math.atan2(y0, x0))
    return math.hypot(l1 - l0, max(l0, l1) * dphi)  # a bound of the polar path's length


def transition_time(distance: float, v_max: float | None, share: float = SPEED_SHARE) -> float:
    """How long [s] a transition over a path of ``distance`` [m] takes: the smoothstep's peak speed
    1.5 x distance / T is at most ``share`` x v_max [m/s] (``V_UNLIMITED`` when None), and T is within
    [MIN_TRANSITION_S, MAX_TRANSITION_S]."""
    v = (V_UNLIMITED if v_max is None else v_max) * share
    return min(max(SMOOTHSTEP_PEAK * distance / v, MIN_TRANSITION_S), MAX_TRANSITION_S)


@dataclass(frozen=True, slots=True)
class Transition:
    """The desired offset of a follower in transition: from (``lx0``, ``ly0``) [m; the new leader's body
    frame], where it was at ``t_c`` [s since the run's start], to ``target`` (its new offset), over
    ``duration`` [s] along a smoothstep; ``target`` itself from ``t_c + duration`` on.

    On the straight path, l_x^d = lx0 + s (l_x^T(t) - lx0) and the same for y; on the polar path
    (``polar``), l^d and phi^d instead, phi along the shorter arc.  The rates are the exact derivatives
    (a moving target's included), so the slot's motion (19), (20) is the motion the follower is asked for.
    """

    t_c: float
    duration: float
    lx0: float
    ly0: float
    target: OffsetProfile
    polar_path: bool = False

    def at(self, t: float) -> DesiredOffset:
        tau = (t - self.t_c) / self.duration
        if tau >= 1.0:
            return self.target.at(t)
        s, ds, _ = smoothstep(tau)
        sd = ds / self.duration  # ds/dt
        g = self.target.at(t)
        if self.polar_path:
            l0, p0 = math.hypot(self.lx0, self.ly0), math.atan2(self.ly0, self.lx0)
            dphi = _wrap(g.phi - p0)
            l = l0 + s * (g.l - l0)
            phi = p0 + s * dphi
            l_dot = sd * (g.l - l0) + s * g.l_dot
            phi_dot = sd * dphi + s * g.phi_dot
            c, sn = math.cos(phi), math.sin(phi)
            return DesiredOffset(
                l, l_dot, phi, phi_dot, l * c, l * sn, l_dot * c - l * phi_dot * sn, l_dot * sn + l * phi_dot * c
            )
        lx = self.lx0 + s * (g.lx_d - self.lx0)
        ly = self.ly0 + s * (g.ly_d - self.ly0)
        lxd = sd * (g.lx_d - self.lx0) + s * g.lx_d_dot
        lyd = sd * (g.ly_d - self.ly0) + s * g.ly_d_dot
        r2 = lx * lx + ly * ly
        r = math.sqrt(r2)
        l_dot = (lx * lxd + ly * lyd) / r if r > 0.0 else 0.0
        phi_dot = (lx * lyd - ly * lxd) / r2 if r2 > 0.0 else 0.0
        return DesiredOffset(r, l_dot, math.atan2(ly, lx), phi_dot, lx, ly, lxd, lyd)

    def polar(self, t: float) -> tuple[float, float, float, float]:
        d = self.at(t)
        return d.l, d.l_dot, d.phi, d.phi_dot

    def done(self, t: float) -> bool:
        return t >= self.t_c + self.duration


def transition(t_c: float, lx0: float, ly0: float, target: OffsetProfile, v_max: float | None) -> Transition:
    """The transition from (lx0, ly0) [m; the new leader's body frame] at ``t_c`` [s] to ``target``, timed by
    ``transition_time`` on the path to where the target is at ``t_c``."""
    g = target.at(t_c)
    polar_path = _chord_near_leader(lx0, ly0, g.lx_d, g.ly_d)
    dur = transition_time(path_length(lx0, ly0, g.lx_d, g.ly_d), v_max)
    return Transition(t_c, dur, lx0, ly0, target, polar_path)


def begin(
    a: Anchors,
    t_c: float,
    rel_leader: tuple[float, float] | None,
    rel_root: tuple[float, float] | None,
    v_max: float | None,
) -> Anchors:
    """``a`` with transitions from where the follower is at ``t_c`` [s]: ``rel_leader`` (l_x, l_y) [m] in its
    leader's body frame to its offset, ``rel_root`` in the root's frame to its composed root offset (root
    mode places the slot there).  None: that offset is taken as it is (unchanged, or no pose to start from).
    The ancestors' composed offsets (used only while the leader is lost) are not smoothed."""
    off, root_off = a.offset, a.root_offset
    if rel_leader is not None:
        off = transition(t_c, rel_leader[0], rel_leader[1], a.offset, v_max)
        if a.leader_is_root:
            root_off = off
    if rel_root is not None and not a.leader_is_root:
        root_off = transition(t_c, rel_root[0], rel_root[1], a.root_offset, v_max)
    return replace(a, offset=off, root_offset=root_off)


def _path(tree: Tree, name: str) -> list[str]:
    """``name`` and the robots above it, up to its root."""
    out = [name]
    while (up := tree[out[-1]].leader) is not None and len(out) <= len(tree):
        out.append(up)
    return out


def moved(old: Tree, new: Tree, name: str) -> tuple[bool, bool]:
    """Whether follower ``name``'s slot moves at the change from ``old`` to ``new``: (its own offset or leader
    changed, the offsets composed from its root changed: a robot on its path, or the path itself).  Each that
    moved gets a transition (``begin``); a follower whose own slot is unchanged follows its leader as before."""
    own = old.get(name) != new[name]
    p_old, p_new = _path(old, name), _path(new, name)
    root = own or p_old != p_new or any(old.get(n) != new[n] for n in p_new)
    return own, root


def check(base: Tree, new: Tree) -> None:
    """``new`` is a formation of the same fleet as ``base`` (a received tree is untrusted): the same robots,
    the same roots, every leader known, no cycle, not too deep; FormationError (robot, reason) otherwise."""
    for name in base:
        if name not in new:
            raise formation.FormationError(name, f"robot {name!r} is missing from the new tree")
    for name, s in new.items():
        b = base.get(name)
        if b is None:
            raise formation.FormationError(name, f"unknown robot {name!r}")
        if (b.leader is None) != (s.leader is None):
            what = "a root (it drives its motion) cannot be given a leader" if b.leader is None else "not a root"
            raise formation.FormationError(name, f"robot {name!r}: {what}")
    edits = {n: Edit(s.leader, s.l, s.phi, s.l_rate, s.phi_rate) for n, s in new.items() if s.leader is not None}
    apply(base, edits, 0.0)  # unknown leaders, cycles, depth


def tree_of(c: messages.FormationChange) -> dict[str, Slot]:
    """The tree a formation change message carries (its shape checked by its decoder; ``check`` it against the
    scenario's before use)."""
    return {s.name: Slot(s.leader, s.l, s.phi, s.l_rate, s.phi_rate, s.t0) for s in c.robots}


def message(
    version: int, at: float, tree: Tree, run_id: str = "", at_ns: int | None = None, source: str = "scenario"
) -> messages.FormationChange:
    """The announcement and record of a formation change: the whole ``tree``, its ``version``, the instant
    ``at`` [s since the run's start] and ``at_ns`` [ns since the epoch; default: ``at`` in ns, `fleet sim`'s
    sim time]."""
    slots = tuple(messages.TreeSlot(n, *s) for n, s in tree.items())
    return messages.FormationChange(version, round(at * 1e9) if at_ns is None else at_ns, at, slots, run_id, source)


def change_key(ns: str) -> str:
    """The Zenoh key of formation changes, ``<ns>/_run/formation`` (docs/zenoh.md); ``record.CHANGE_TOPIC``."""
    return f"{ns}/_run/formation"


def set_key(ns: str) -> str:
    """The Zenoh key of `fleet up`'s queryable that takes `fleet set`'s requests, ``<ns>/_run/set``."""
    return f"{ns}/_run/set"
