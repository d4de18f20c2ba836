"""A follower's (and a leader's) control tick, without I/O or a clock.

``FollowerCore.step(now, leader, own, leader_alive, upstream_ok)`` is everything a
follower process does at a control instant ``now`` [s since the epoch]:

1. failsafes: no own pose, or one older than ``stale_after`` [s] -> ``stale_pose``;
   no leader pose, one older than ``stale_after``, or the leader's processes gone
   (``leader_alive`` False, from Zenoh liveliness) -> ``leader_lost``; the leader
   itself stopped by a failsafe (``upstream_ok`` False: its status is not ``ok``)
   -> ``upstream_lost``.  Each commands zero velocity; the follower resumes by
   itself when the cause goes away.  ``upstream_lost`` is what stops a whole
   subtree when a robot high in a chain or tree fails: a follower of a stopped
   robot would otherwise keep driving on the law's feed-forward speed beta.
2. latency compensation (switchable): both poses are moved forward to ``now``
   along their unicycle arcs from their stamp with their v and w.
2b. lag compensation (``predictor``: the follower's own robot has ``dynamics:`` and ``control.lag_compensation``
   is on): its own pose is predicted over its model's dead time and lag from its measured pose and velocity
   and the commands it has already sent (``dynamics.Predictor``), its leader's moved along its arc by the same
   horizon h, and the law is given those and the offset at t + h; the record keeps the errors at ``now``
   (the law's V, beta, f1, f2 are at t + h), and the safety filter acts on the present pose.
3. ``control_step``: eq. (1) relative coordinates, the desired offset (3)-(5) at ``t = now - start``,
   the law with the leader's *measured* (v, w) from its pose message (a leader may
   itself be a follower), then actuator limits; a non-finite command becomes zero.

``control_step`` is step 3 alone, written once for floats and for arrays: the batch
engine (`fleet sweep`) runs it over samples, ``FollowerCore.step`` on floats.  `fleet sim`
and the follower process both drive ``FollowerCore.step``, so a change to the step shows
in every engine.  The formation record it returns is ``messages.FormationRecord``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

from fleet import chain, dynamics, reconfig, safety
from fleet.control import ControlLaw, LawOut, Limits
from fleet.messages import (
    LEADER_LOST,
    OK,
    STALE_POSE,
    STOPPED,
    UPSTREAM_LOST,
    FormationRecord,
    PoseMsg,
    formation_record,
)
from fleet.model import relative_coordinates, relative_core, unicycle_step
from fleet.motion import Motion
from fleet.offset import DesiredOffset, OffsetProfile
from fleet.ops import ScalarOps

__all__ = ["LEADER_LOST", "OK", "STALE_POSE", "STOPPED", "UPSTREAM_LOST", "FollowerCore", "LeaderCore", "Tick"]


class Tick(NamedTuple):
    """One control instant's output: the command [m/s, rad/s], the state, and the formation record
    (None when a pose is missing).  The follower's own reference is ``FollowerCore.reference()``."""

    v: float
    w: float
    state: str
    record: FormationRecord | None


class Step(NamedTuple):
    """``control_step``'s output (floats or arrays): eq. (1)'s ``lx``, ``ly`` [m; leader frame] and
    ``e_theta`` [rad], the law's output ``law`` (before limits), the safety filter's output ``safe``
    (None when it is off), and the command ``v``, ``w`` after limits."""

    lx: Any
    ly: Any
    e_theta: Any
    law: LawOut
    safe: safety.Filtered | None
    v: Any
    w: Any


def control_step(
    m: Any,
    law: ControlLaw,
    limits: Limits,
    off: DesiredOffset,
    leader: tuple[Any, Any, Any, Any, Any, Any, Any],
    own: tuple[Any, Any, Any],
    v_prev: Any,
    w_prev: Any,
    dt: float,
    safe: safety.SafetyParams | None = None,
    neighbours: Sequence[safety.Neighbour] = (),
    safe_own: tuple[Any, Any, Any] | None = None,
) -> Step:
    """Eq. (1), the law, the safety filter, the actuator limits, and the non-finite guard, for floats
    or arrays (``fleet.ops``).

    ``leader`` is (x, y, sin th, cos th, th, v, w) [m, m, -, -, rad, m/s, rad/s] (sin and cos passed
    in because the batch engine computes them once per robot and step); ``own`` is (x, y, th).
    ``v_prev``, ``w_prev`` the command applied over the last ``dt`` [s], for rate limits and the
    filter's braking.  ``safe`` the filter's parameters (None: off) and ``neighbours`` every other
    robot the follower knows of (its leader among them); ``safe_own`` the pose the filter acts on when
    the law is given a predicted one in ``own`` (lag compensation; default ``own``).  A non-finite law output (an unbounded
    term) becomes a zero command, never a robot's input.
    """
    xl, yl, sl, cl, thl, vl, wl = leader
    lx, ly, eth = relative_core(m, xl, yl, sl, cl, thl, own[0], own[1], own[2])
    o = law.core(m, lx, ly, eth, vl, wl, off)
    v_law, w_law = o.v, o.w
    f = None
    if safe is not None:
        good = m.isfinite(v_law) & m.isfinite(w_law)  # the filter's arithmetic must not see NaN either
        v_law, w_law = m.where(good, v_law, 0.0), m.where(good, w_law, 0.0)
        so = own if safe_own is None else safe_own
        f = safety.apply(m, safe, so[0], so[1], so[2], v_prev, v_law, w_law, dt, list(neighbours))
        v_law, w_law = f.v, f.w
    v, w = limits.apply(v_law, w_law, v_prev, w_prev, dt, m)
    good = m.isfinite(v) & m.isfinite(w)
    return _new(Step, (lx, ly, eth, o, f, m.where(good, v, 0.0), m.where(good, w, 0.0)))


def fresh(p: PoseMsg | None, now: float, stale_after: float) -> bool:
    return p is not None and now - p.stamp <= stale_after


REATTACHED = "reattached"  # the note's flag while the slot is placed on a robot above a lost leader
TRANSITION = "transition"  # the note's flag while the slot is on its way to a new one (a formation change)


def extrapolate(p: PoseMsg, now: float) -> tuple[float, float, float]:
    """The pose moved along its unicycle arc from its stamp to ``now`` with its own (v, w)."""
    dt = now - p.stamp
    if dt <= 0.0 or (p.v == 0.0 and p.w == 0.0):
        return p.x, p.y, p.theta
    return unicycle_step(p.x, p.y, p.theta, p.v, p.w, dt)


_new = tuple.__new__  # NamedTuples from tuples, without their slower keyword __new__: the hot path


def _join(note: str, flag: str) -> str:
    return f"{note},{flag}" if note else flag


SLOT_AVG_S = 1.0  # [s] the averaging time of the slot's velocity for slot_unreachable


def nearby(sp: safety.SafetyParams, now: float, x: float, y: float, poses: Sequence[PoseMsg]) -> list[safety.Neighbour]:
    """The neighbours that can constrain a robot at (x, y) [m] at ``now`` [s], from their pose messages
    (moved to ``now``, or grown when stale: ``safety.neighbour_from_pose``).  Those beyond the
    filter's reach are skipped (a cheap test first): the filter's result is the same without them."""
    out = []
    for n in poses:
        age = now - n.stamp
        if age > sp.stale_after:
            # its last pose, grown by how far it could have gone; the growth counts as approach while it grows
            slack = sp.growth_speed * min(age, sp.stale_horizon)
            speed = sp.growth_speed if age < sp.stale_horizon else 0.0
        else:
            slack, speed = abs(n.v) * max(age, 0.0), abs(n.v)  # extrapolation moves it this far at most
        if math.hypot(n.x - x, n.y - y) - slack > safety.reach(sp, speed):
            continue
        out.append(safety.neighbour_from_pose(sp, now, n.x, n.y, n.theta, n.v, n.w, n.stamp))
    return out


@dataclass(slots=True)
class FollowerCore:
    """A follower's tick (module docstring); ``law_name`` and ``leader`` go into its records."""

    law: ControlLaw
    limits: Limits
    offset: OffsetProfile
    start: float  # the run's start [s since the epoch]; t = now - start
    period: float = 0.02  # nominal control period [s], for rate limits
    stale_after: float = 0.5
    latency_compensation: bool = True
    leader: str = ""
    safe: safety.SafetyParams | None = None  # the safety filter (None: off, as in the paper's cases)
    mode: str = "pose"  # formation.reference: what the slot is placed on (fleet.chain)
    blend: float = 0.3  # blend mode: how far from the leader's reference toward its pose
    leader_is_root: bool = True  # a root's reference is its pose: every mode is pose
    root: str = ""  # root mode: the root's name and the offsets from it composed (chain.compose)
    root_offset: OffsetProfile | None = None
    # on_leader_lost = reattach: the robots above the leader, nearest first, each with the offsets from it
    # to this follower composed; empty: stop (the default)
    ancestors: tuple[tuple[str, OffsetProfile], ...] = ()
    on_lost_reattach: bool = False  # on_leader_lost = reattach: a formation change keeps the new robots above
    # formation.frame = path: the trail its source drove (chain.Trail; None: offsets in the body frame, eq. 3)
    trail: chain.Trail | None = None
    trail_of: tuple[str, str] = ("", "")  # (the robot, the source) the trail is of: a new one starts a new trail
    ref_of: tuple[Any, ...] | None = None  # the last ok tick's source and offset, for ``reference()``
    v_prev: float = 0.0
    w_prev: float = 0.0
    last_now: float | None = None
    slot_vx_avg: float = 0.0  # [m/s; world ENU] the slot's velocity, averaged over SLOT_AVG_S
    slot_vy_avg: float = 0.0
    # a formation change (``switch``) whose transitions wait for the poses to start from: (own, root) offsets
    pending: tuple[bool, bool] | None = None
    # lag compensation (control.lag_compensation with the robot's ``dynamics:``): the law acts on the own robot's
    # state predicted over its model's dead time and lag, and the leader's and the slot's at the same instant
    predictor: dynamics.Predictor | None = None

    def switch(self, a: reconfig.Anchors, own_changed: bool, root_changed: bool) -> None:
        """Take the place ``a`` in a new formation tree (``reconfig.anchors``) from now on: leader, offsets, root,
        the robots above.  The offsets that changed (``own_changed``: to its leader; ``root_changed``: the
        one composed from the root, which root mode places the slot by) are approached, not jumped to: their
        ``reconfig.Transition`` starts at the next tick that has the poses to start from (docs/chains.md)."""
        self.leader, self.offset, self.leader_is_root = a.leader, a.offset, a.leader_is_root
        self.root, self.root_offset = a.root, a.root_offset
        self.ancestors = a.ancestors if self.on_lost_reattach else ()
        root_changed = root_changed and self.mode == "root" and not a.leader_is_root
        self.pending = (own_changed, root_changed) if own_changed or root_changed else None

    def _begin(
        self, now: float, leader: PoseMsg | None, own: PoseMsg | None, root: PoseMsg | None, ref: PoseMsg | None
    ) -> None:
        """Start the pending transitions from where this follower is at ``now``, relative to what its slot is
        placed on (its leader's pose, or in reference and blend modes the leader's reference or the point
        between, when fresh; the root), once those poses are fresh; until then the change waits (the tick
        is in failsafe)."""
        assert self.pending is not None
        own_changed, root_changed = self.pending
        if own is None or not fresh(own, now, self.stale_after):
            return
        xo, yo, tho = extrapolate(own, now)

        def rel(p: PoseMsg | None) -> tuple[float, float] | None:
            if p is None or not fresh(p, now, self.stale_after):
                return None
            xl, yl, thl = extrapolate(p, now)
            r = relative_coordinates(xl, yl, thl, xo, yo, tho)
            return r.lx, r.ly

        src = leader
        if not self.leader_is_root and self.mode in ("reference", "blend") and fresh(ref, now, self.stale_after):
            if self.mode == "reference":
                src = ref
            elif leader is not None and fresh(leader, now, self.stale_after):
                src = self._blend(now, ref, leader)  # type: ignore[arg-type]
        rl = rel(src) if own_changed else None
        rr = rel(root) if root_changed else None
        if (own_changed and rl is None) or (root_changed and rr is None):
            return
        a = reconfig.Anchors(
            self.leader, self.offset, self.leader_is_root, self.root, self.root_offset or self.offset, self.ancestors
        )
        b = reconfig.begin(a, now - self.start, rl, rr, self.limits.v_max)
        self.offset, self.root_offset = b.offset, b.root_offset
        self.pending = None

    def step(
        self,
        now: float,
        leader: PoseMsg | None,
        own: PoseMsg | None,
        leader_alive: bool = True,
        upstream_ok: bool = True,
        truth: tuple[PoseMsg, PoseMsg] | None = None,
        neighbours: Sequence[PoseMsg] = (),
        ref: PoseMsg | None = None,
        root: PoseMsg | None = None,
        above: Sequence[tuple[PoseMsg | None, bool, bool]] = (),
    ) -> Tick:
        """The tick at ``now``; ``truth`` (the simulator's true leader and own poses at ``now``), when the
        poses given are measured ones, makes the record carry the true errors (eq. 1, 26) while the law
        acts on what was measured.  ``neighbours``: the latest pose of every other robot the follower
        hears (its leader included), for the safety filter.  ``ref``: the leader's latest reference
        (reference and blend modes), ``root``: the root's latest pose (root mode); either stale or
        missing, the slot is placed on the leader's pose.  ``above``: for reattach, per robot of
        ``ancestors`` (pose, alive, its controller ``ok``)."""
        dt = self.period if self.last_now is None else min(max(now - self.last_now, 0.0), 2.0 * self.period)
        self.last_now = now
        if self.pending is not None:
            self._begin(now, leader, own, root, ref)
        stale_after = self.stale_after
        src, off_p, anchor, source, flag = leader, self.offset, self.leader, "pose", ""
        if own is None or now - own.stamp > stale_after:
            state = STALE_POSE
        elif not fresh(leader, now, stale_after) or not leader_alive:
            state = LEADER_LOST
        elif not upstream_ok:
            state = UPSTREAM_LOST
        else:
            state = OK
        if state in (LEADER_LOST, UPSTREAM_LOST):
            # reattach: the nearest robot above that can be followed (live, fresh, its controller ok; a root's
            # "ok" is its own), with the offsets in between composed; none (the root lost too): the failsafe
            for (name, prof), (p, alive, up_ok) in zip(self.ancestors, above, strict=False):
                if alive and up_ok and fresh(p, now, stale_after):
                    src, off_p, anchor, flag, state = p, prof, name, REATTACHED, OK
                    break
        if not flag and state in (OK, UPSTREAM_LOST) and not self.leader_is_root and self.mode != "pose":
            mode = self.mode
            if mode == "root" and fresh(root, now, stale_after):
                src, off_p, anchor, source = root, self.root_offset or self.offset, self.root, "root"
            elif mode in ("reference", "blend") and fresh(ref, now, stale_after) and src is not None:
                source = mode
                src = ref if mode == "reference" else self._blend(now, ref, src)  # type: ignore[arg-type]
        if src is None or own is None:
            self.v_prev = self.w_prev = 0.0
            self.ref_of = None
            if self.predictor is not None:
                self.predictor.sent(now, 0.0, 0.0)
            return Tick(0.0, 0.0, state, None)
        leader = src
        if state == OK and self.latency_compensation and (leader.stamp < now or own.stamp < now):
            xl, yl, thl = extrapolate(leader, now)
            own_xyt = extrapolate(own, now)
        else:  # a failsafe acts on the poses as they are; a pose stamped now needs no moving
            xl, yl, thl = leader.x, leader.y, leader.theta
            own_xyt = (own.x, own.y, own.theta)
        t = now - self.start
        off = off_p.at(t)
        tr = self.trail
        if tr is not None:
            # path frame: the part of the offset behind the source is travel along the trail it drove; the law
            # follows the trail point (a virtual leader at the source's speed, turning with the path there)
            if self.trail_of != (anchor, source):
                tr.reset()
                self.trail_of = (anchor, source)
            tr.add(xl, yl, thl, leader.v, leader.w)
            back, back_dot, off = chain.path_offset(off)
            tr.keep = max(tr.keep, back + 1.0)
            xl, yl, thl, kappa = tr.at(back)
            v_t = abs(leader.v) - back_dot
            leader = _new(PoseMsg, (leader.t, xl, yl, thl, v_t, kappa * v_t, now))
            source += "+path"
        law = self.law
        sp = self.safe
        pr = self.predictor
        now_xy = None  # the poses at ``now`` when the law acts on predicted ones (for the record, the reference)
        off_now = off
        cur = own_xyt  # the robot as it is now: the safety filter's pose (the barrier is about the present gap)
        if pr is not None and state == OK and tr is None:
            # The command given now takes effect over the dead time and the lag: act on the state then (the own
            # robot by its model and the commands already sent, the leader along its arc, the slot at t + h).
            now_xy = (xl, yl, thl, cur)
            h = pr.horizon
            px, py, pth, _, _ = pr.predict(now, own_xyt[0], own_xyt[1], own_xyt[2], own.v, own.w)
            own_xyt = (px, py, pth)
            xl, yl, thl = unicycle_step(xl, yl, thl, leader.v, leader.w, h)
            off = off_p.at(t + h)
        nbs = nearby(sp, now, cur[0], cur[1], neighbours) if sp is not None else []
        st = control_step(
            ScalarOps, law, self.limits, off,
            (xl, yl, math.sin(thl), math.cos(thl), thl, leader.v, leader.w), own_xyt,
            self.v_prev, self.w_prev, dt, sp, nbs, safe_own=cur,
        )  # fmt: skip
        v, w = (st.v, st.w) if state == OK else (0.0, 0.0)  # a failsafe stop ignores rate limits
        self.v_prev, self.w_prev = v, w
        if pr is not None:
            pr.sent(now, v, w)
        o = st.law
        f = st.safe
        note = law.flag_note if o.flag else ""
        if flag:
            note = _join(note, flag)
        if type(off_p) is reconfig.Transition and not off_p.done(t):
            note = _join(note, TRANSITION)
        if f is None:
            v_safe, w_safe, d_min = o.v, o.w, -1.0
        else:
            v_safe, w_safe, d_min = f.v, f.w, f.d_min
            if f.blocked or f.acting:
                note = _join(note, safety.BLOCKED if f.blocked else safety.ACTING)
        v_max = self.limits.v_max
        if state == OK and v_max is not None:
            # A slot faster than v_max for a moment (a weaving leader swings it) is caught up later; one
            # that stays faster (the outer slot of a fast circle) is not: flag the speed of its velocity averaged
            # over SLOT_AVG_S, in the world frame, so a slot that a chattering leader swings to and fro (fast,
            # going nowhere) is not flagged.  (f1, f2) is the slot's velocity in the leader's axes, (19), (20).
            a = min(dt / SLOT_AVG_S, 1.0)
            c, s = math.cos(thl), math.sin(thl)
            self.slot_vx_avg += a * (c * o.f1 - s * o.f2 - self.slot_vx_avg)
            self.slot_vy_avg += a * (s * o.f1 + c * o.f2 - self.slot_vy_avg)
            if math.hypot(self.slot_vx_avg, self.slot_vy_avg) > v_max * (1.0 + 1e-9) + 1e-12:
                note = _join(note, safety.SLOT_UNREACHABLE)  # the slot moves faster than the robot may drive
        if now_xy is not None:
            xl, yl, thl, cur = now_xy  # the record and the reference are of now, not of the predicted instant
            off = off_now
        if now_xy is not None and (truth is None or source != "pose" or flag):
            lx, ly, eth = relative_coordinates(xl, yl, thl, cur[0], cur[1], cur[2])
            ex, ey = off.lx_d - lx, off.ly_d - ly
        elif truth is None or source != "pose" or flag or tr is not None:  # the truth is the leader's pose: only then
            lx, ly, eth, ex, ey = st.lx, st.ly, st.e_theta, o.ex, o.ey
        else:
            lt, ot = truth
            lx, ly, eth = relative_coordinates(lt.x, lt.y, lt.theta, ot.x, ot.y, ot.theta)
            ex, ey = off.lx_d - lx, off.ly_d - ly
        rec = formation_record(
            t, lx, ly, off, ex, ey, eth, o, v_safe, w_safe, v, w, d_min, anchor, law.name, state, note, source
        )
        # what the reference is made of; made only when asked (after the command is out, and only by a robot
        # some follower places its slot on)
        self.ref_of = (t, now, xl, yl, thl, leader.v, leader.w, off) if state == OK else None
        return _new(Tick, (v, w, state, rec))

    def reference(self) -> PoseMsg | None:
        """The follower's reference after its last tick (``chain.slot_of``: its slot as a unicycle state at that
        tick's instant, for its followers); None when that tick was not ``ok``."""
        r = self.ref_of
        if r is None:
            return None
        t, now, xl, yl, thl, v, w, off = r
        xs, ys, ths, vs, ws = chain.slot_of(ScalarOps, xl, yl, thl, v, w, off)
        return _new(PoseMsg, (t, xs, ys, ths, vs, ws, now))

    def _blend(self, now: float, ref: PoseMsg, pose: PoseMsg) -> PoseMsg:
        """The blend source at ``now``: both moved to ``now`` first (they are stamped apart)."""
        a = (*extrapolate(ref, now), ref.v, ref.w)
        b = (*extrapolate(pose, now), pose.v, pose.w)
        x, y, th, v, w = chain.blend_source(ScalarOps, self.blend, a, b)
        return _new(PoseMsg, (now - self.start, x, y, th, v, w, now))


@dataclass(slots=True)
class LeaderCore:
    """A root robot's controller: the scenario's motion profile at ``t = now - start``, through the
    safety filter when ``safe`` is set (a root runs no law, but it must not run a robot over: it
    slows or stops for what is in its way, and never turns off its path)."""

    motion: Motion
    start: float
    safe: safety.SafetyParams | None = None
    period: float = 0.02  # [s] its control period: the filter's step
    v_prev: float = 0.0
    note: str = ""  # "safety" or "blocked" while the filter holds it

    def step(self, now: float, own: PoseMsg | None = None, neighbours: Sequence[PoseMsg] = ()) -> tuple[float, float]:
        """(v [m/s], w [rad/s]) at ``now``; ``own`` its robot's pose and ``neighbours`` every other robot's,
        for the filter (without its own pose it drives the profile as it is)."""
        v, w = self.motion.at(now - self.start)
        sp = self.safe
        if sp is None or own is None:
            self.v_prev, self.note = v, ""
            return v, w
        x, y, th = extrapolate(own, now)
        f = safety.apply(ScalarOps, sp, x, y, th, self.v_prev, v, w, self.period, nearby(sp, now, x, y, neighbours))
        self.v_prev = f.v
        self.note = safety.BLOCKED if f.blocked else safety.ACTING if f.acting else ""
        return f.v, f.w
