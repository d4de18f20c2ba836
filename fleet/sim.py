"""The in-process deterministic simulator: unicycles driven by the follower processes' own tick.

Fixed step ``dt`` [s].  At each instant t_k, leaders first (``formation.order``):

1. a root robot takes (v, w) from its motion profile, through its safety filter
   (``follower.LeaderCore``: it slows or stops for a robot in its way);
2. a follower runs ``follower.FollowerCore.step`` (the code the follower process runs)
   on its leader's pose message and its own, stamped t_k: eq. (1) from the current poses,
   its law with the leader's *applied* (v, w) at t_k, then the actuator limits;
3. every robot's pose at t_k is reported with the (v, w) it applies over
   [t_k, t_k + dt), and every follower's formation record at the same t_k;
4. each unicycle moves exactly over the step (``model.unicycle_step``).

A robot with a ``dynamics:`` model (``fleet.dynamics``) applies not its command but the model's response
to it: its pose message and recorded pose carry the applied (v, w), as a rover's telemetry carries the
measured ones, its formation record the command; it moves with the model's mean (v, w) over the step.

With a ``measurement:`` section (``fleet.measure``) the step in 2 gets instead the pose
messages as they arrive: noisy, delayed (stamped when they were published), possibly
dropped, exactly as a follower process gets them, so its failsafes (``stale_pose`` when
the newest message is older than ``fleet.stale_after``) and its latency compensation act
as they do in `fleet up`; the records keep the true poses and the true errors.

So a recording is self-consistent: the pose of a robot at t_{k+1} follows from
its pose and (v, w) at t_k by unicycle kinematics, and every formation record can
be recomputed from the poses at its own instant.  Nothing here reads a clock or
does I/O; records go to a ``Sink``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

from fleet import formation, messages, reconfig
from fleet.build import anchors_in, build_dynamics, build_follower, build_leader, initial_poses
from fleet.dynamics import Response
from fleet.follower import FollowerCore, LeaderCore
from fleet.measure import Measurement
from fleet.messages import OK, FormationRecord, PoseMsg
from fleet.model import unicycle_step
from fleet.scenario import Scenario

_new = tuple.__new__  # a PoseMsg from a tuple, without the NamedTuple's slower keyword __new__


class Sink(Protocol):
    """Where the simulator's records go (the recording contract's two channels)."""

    def pose(self, robot: str, t: float, x: float, y: float, theta: float, v: float, w: float) -> None: ...

    def formation(self, robot: str, rec: FormationRecord) -> None: ...

    # Optional: ``end_step(t)``, called after every recorded instant's poses and formation records, and
    # ``change(c)`` (``messages.FormationChange``), at each formation change of the scenario's ``changes:``.


@dataclass(slots=True)
class _Robot:
    name: str
    leader: str | None
    x: float
    y: float
    theta: float
    v: float = 0.0
    w: float = 0.0
    root: LeaderCore | None = None
    core: FollowerCore | None = None
    lead: _Robot | None = None
    top: _Robot | None = None  # its root (root mode places its slot on the root's pose)
    msg: PoseMsg | None = None  # its pose message at the current instant, with the (v, w) it applies
    resp: Response | None = None  # its response model (``dynamics:``); None: it applies its command at once


@dataclass
class FollowerSummary:
    """Per-follower figures the CLI prints after a run."""

    name: str
    leader: str
    final_error: float
    max_error: float
    final_e_theta: float
    peak_v: float
    peak_w: float
    saturated_steps: int = 0
    steps: int = 0


@dataclass
class SimResult:
    steps: int
    duration: float
    followers: dict[str, FollowerSummary] = field(default_factory=dict)


class Simulator:
    """Fixed-step simulation of a validated scenario; deterministic for a given scenario."""

    def __init__(self, sc: Scenario) -> None:
        self.sc = sc
        self.dt = sc.step
        start = initial_poses(sc)
        by_name: dict[str, _Robot] = {}
        self.robots: list[_Robot] = []
        for name in formation.order(sc.leaders):
            cfg = sc.robot(name)
            x, y, th = start[name]
            r = _Robot(name, cfg.leader, x, y, th)
            dyn = build_dynamics(sc, name)
            if dyn is not None:
                r.resp = Response(dyn)
            if cfg.leader is None:
                r.root = build_leader(sc, name, 0.0, self.dt)
            else:
                # The follower process's tick, at the simulator's step: period = dt for rate limits.
                r.core = build_follower(sc, name, 0.0, self.dt)
                r.lead = by_name[cfg.leader]
                r.top = by_name[r.core.root]
            by_name[name] = r
            self.robots.append(r)
        self.by_name = by_name
        self.tree: reconfig.Tree = sc.tree
        self.changes = sc.trees()  # (at [s], the tree from then on): the scenario's `changes:`
        m = sc.measurement
        self.meas: Measurement | None = None
        if m is not None and m.active:
            self.meas = Measurement(
                [r.name for r in self.robots],
                self.dt,
                m.pos_std,
                m.theta_std,
                m.v_std,
                m.w_std,
                m.delay,
                m.drop,
                m.seed,
            )

    def run(
        self,
        duration: float | None = None,
        sink: Sink | None = None,
        record_every: int | None = None,
        progress: Callable[[int, int], None] | None = None,
        progress_every: int = 1000,
    ) -> SimResult:
        """Simulate ``duration`` [s] (default: the scenario's); records go to ``sink``.

        ``progress(k, n)``, if given, is called every ``progress_every`` steps and once at the end
        (k = n), so a caller can show how far the run is; the simulator itself does no I/O."""
        dur = self.sc.duration if duration is None else duration
        every = self.sc.record_every if record_every is None else record_every
        end_step = getattr(sink, "end_step", None)
        dt = self.dt
        n = round(dur / dt)
        res = SimResult(steps=n, duration=n * dt)
        summ: dict[str, FollowerSummary] = {}
        for r in self.robots:
            if r.leader is not None:
                summ[r.name] = FollowerSummary(r.name, r.leader, 0.0, 0.0, 0.0, 0.0, 0.0)
        res.followers = summ
        recs: dict[str, FormationRecord] = {}
        meas = self.meas
        robots = self.robots
        # With a safety filter anywhere, every robot hears every other: each needs its pose message at the
        # start of the step.  Otherwise only a robot with followers does, once it has stepped.
        hear_all = any((r.root or r.core).safe is not None for r in robots)  # type: ignore[union-attr]
        heard = {r.lead.name for r in robots if r.lead is not None}
        summs = [summ.get(r.name) for r in robots]
        changes = [c for c in self.changes if c[0] <= dur + 1e-9]
        version = 0
        every_p = max(1, progress_every)
        next_p = 0 if progress is not None else n + 1
        for k in range(n + 1):
            t = k * dt
            if k == next_p:
                assert progress is not None
                progress(k, n)
                next_p += every_p
            recording = sink is not None and k % every == 0
            while version < len(changes) and t >= changes[version][0] - 1e-9 * max(1.0, t):
                # A formation change: every follower takes its new place at this instant, leaders first again.
                at, tree = changes[version]
                version += 1
                self._switch(tree)
                robots = self.robots
                summs = [summ.get(r.name) for r in robots]
                heard = {r.lead.name for r in robots if r.lead is not None}
                for r in robots:
                    if r.leader is not None:
                        summ[r.name].leader = r.leader
                if sink is not None:
                    _emit_change(sink, reconfig.message(version, at, tree))
            if hear_all or meas is not None:
                for r in robots:
                    # Every robot's pose message at t_k; a robot stepped below replaces its own with the (v, w)
                    # it applies from t_k, so later robots hear the leaders' new commands, as in `fleet up`.
                    r.msg = _new(PoseMsg, (t, r.x, r.y, r.theta, r.v, r.w, t))
                    if meas is not None:
                        meas.publish(r.name, t, r.x, r.y, r.theta, r.v, r.w)
            for r, s in zip(robots, summs, strict=True):
                if r.root is not None:
                    if r.root.safe is not None:
                        nbs = [o.msg for o in robots if o is not r and o.msg is not None]
                        r.v, r.w = r.root.step(t, r.msg, nbs)
                    else:
                        r.v, r.w = r.root.step(t)
                    if r.resp is not None:
                        r.v, r.w = _command(r.resp, t, r.v, r.w)
                    r.msg = _new(PoseMsg, (t, r.x, r.y, r.theta, r.v, r.w, t))
                    if meas is not None:
                        meas.set_velocity(r.name, r.v, r.w)
                    continue
                lead, core = r.lead, r.core
                own = r.msg if hear_all or meas is not None else _new(PoseMsg, (t, r.x, r.y, r.theta, r.v, r.w, t))
                assert lead is not None and lead.msg is not None and core is not None and own is not None and s
                # The safety filter hears every other robot (true poses, also under `measurement:`).
                nbs = [o.msg for o in robots if o is not r and o.msg is not None] if core.safe else []
                # A reference arrives as it was computed this instant (leaders first), without measurement effects.
                top = r.top.msg if core.mode == "root" and r.top is not None else None
                ref = lead.core.reference() if lead.core is not None and core.mode in ("reference", "blend") else None
                if meas is None:
                    tick = core.step(t, lead.msg, own, neighbours=nbs, ref=ref, root=top)
                else:
                    # The tick acts on what the follower sees; the record keeps the true errors.
                    seen_l = PoseMsg(*meas.receive(r.name, lead.name))
                    seen_o = PoseMsg(*meas.receive(r.name, r.name))
                    if top is not None and r.top is not None:
                        top = PoseMsg(*meas.receive(r.name, r.top.name))
                    tick = core.step(t, seen_l, seen_o, truth=(lead.msg, own), neighbours=nbs, ref=ref, root=top)
                rec = tick.record
                assert rec is not None  # the simulator always has both poses
                v, w = tick.v, tick.w
                if tick.state == OK and (v != rec.v_safe or w != rec.w_safe):
                    s.saturated_steps += 1  # the limits changed what they were given
                r.v, r.w = (v, w) if r.resp is None else _command(r.resp, t, v, w)
                if hear_all or r.name in heard:
                    r.msg = _new(PoseMsg, (t, r.x, r.y, r.theta, r.v, r.w, t))
                if meas is not None:
                    meas.set_velocity(r.name, r.v, r.w)
                err = rec.dist
                s.final_error, s.final_e_theta = err, rec.e_theta
                if err > s.max_error:
                    s.max_error = err
                if abs(v) > s.peak_v:
                    s.peak_v = abs(v)
                if abs(w) > s.peak_w:
                    s.peak_w = abs(w)
                s.steps += 1
                if recording:
                    recs[r.name] = rec
            if recording:
                assert sink is not None
                for r in self.robots:
                    sink.pose(r.name, t, r.x, r.y, r.theta, r.v, r.w)
                for name, rec in recs.items():
                    sink.formation(name, rec)
                recs.clear()
                if end_step is not None:
                    end_step(t)
            if k < n:
                for r in robots:
                    resp = r.resp
                    if resp is None:
                        r.x, r.y, r.theta = unicycle_step(r.x, r.y, r.theta, r.v, r.w, dt)
                    else:
                        # the model's mean (v, w) over the step (fleet.dynamics): the heading exact
                        dist, turn = resp.advance((k + 1) * dt)
                        r.x, r.y, r.theta = unicycle_step(r.x, r.y, r.theta, dist / dt, turn / dt, dt)
                        r.v, r.w = resp.v, resp.w
        if progress is not None:
            progress(n, n)
        return res

    def _switch(self, tree: reconfig.Tree) -> None:
        """Every follower to its place in ``tree`` (``FollowerCore.switch``: its moved slots approached, not
        jumped to), and the robots in the new tree's leaders-first order."""
        old, sc, by_name = self.tree, self.sc, self.by_name
        for r in self.robots:
            if r.core is None:
                continue
            r.core.switch(anchors_in(sc, tree, r.name), *reconfig.moved(old, tree, r.name))
            r.leader = r.core.leader
            r.lead = by_name[r.core.leader]
            r.top = by_name[r.core.root]
        self.robots = [by_name[n] for n in formation.order(reconfig.leaders_of(tree))]
        self.tree = tree


def _command(resp: Response, t: float, v: float, w: float) -> tuple[float, float]:
    """The command (v, w) at ``t`` into the robot's response model: the (v, w) it applies just after."""
    resp.command(t, v, w)
    return resp.v, resp.w


def _emit_change(sink: Sink, c: messages.FormationChange) -> None:
    """The change record to the sink, and to each sink of a tee (``record_memory.Tee``), that takes one."""
    fn = getattr(sink, "change", None)
    if fn is not None:
        fn(c)
        return
    for s in getattr(sink, "sinks", ()):
        fn = getattr(s, "change", None)
        if fn is not None:
            fn(c)
