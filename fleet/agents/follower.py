"""follower: the control law as its own process, at ``fleet.control_rate_hz`` (50 Hz by default).

Subscribes to its leader's pose and status, its own robot's pose, and the leader's
liveliness tokens; publishes ``cmd_vel``, its formation record and its status.

Timing (``fleet.schedule.FollowerSchedule``, where each rule is written and tested): a
tick runs as soon as a new leader pose arrives, if at least half a period has passed
since the last tick (at once if the last tick had no new pose), or on a timer 1.4 periods
after the last tick when no pose comes (so a late pose is bridged before it is a gap, and
failsafes keep ticking; one period when not ``ok``); a pose stamped within a quarter period of
the one it answered, or one that comes within half a period after such a timer tick, waits
for the next tick.  A chain thus runs leaders first within one period, like the simulator, and the
leader pose -> cmd_vel path waits on no timer: the command goes out before the tick's
formation record, status and figures.  The hot path has no thread hand-off: a new leader pose
whose tick is due runs the tick in Zenoh's callback itself (``HotWake``); the loop runs the
ticks the callback leaves (a pose within half a period of the last tick, one that comes while a
tick runs, a formation change to apply) and the timer's, one lock keeping them one at a time.  A tick more than half a period after its trigger
(the new leader pose, or the timer) is a missed deadline; a tick more than 1.5 periods
after the previous one is a gap.  At exit (``Runtime.session``): zero commands, a
``stopped`` status, then the undeclares and the stats.

What it receives is untrusted (``transport.Latest``, ``transport.PoseBook``): a pose or status that
does not decode, is out of range or stamped in the future is dropped and counted (``rejected`` in
its status and stats, a log line at most every 5 s).  Every message it publishes carries ``seq``.
"""

from __future__ import annotations

import contextlib
import math
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from fleet import formation, messages, reconfig, transport
from fleet.agents.common import AgentConfig, ExitStep, Runtime, Seq, cli, robot_kinds, zero_commands
from fleet.build import anchors_in, build_follower
from fleet.clock import ns
from fleet.follower import OK, REATTACHED, STOPPED, FollowerCore, Tick
from fleet.messages import ControllerStatus, PoseMsg
from fleet.schedule import FollowerSchedule, StatusEvery


def upstream_ok(lstatus: transport.Latest, now: float, timeout_s: float) -> bool:
    """The leader's controller says ``ok`` in a status received less than ``timeout_s`` before ``now``."""
    st = lstatus.value
    return st is not None and st.state == OK and lstatus.received is not None and now - lstatus.received < timeout_s


def stopped(tick: Tick, core: FollowerCore) -> Tick:
    """The tick after the run's stop order: zero command, ``stopped``, the formation record kept (as stopped)."""
    rec = tick.record
    if rec is not None:
        rec = rec._replace(v_cmd=0.0, w_cmd=0.0, state=STOPPED)
    core.v_prev = core.w_prev = 0.0  # the rate limits start again from standstill
    return Tick(0.0, 0.0, STOPPED, rec)


def status(
    name: str, leader: str, start: float, now: float, tick: Tick, sched: FollowerSchedule, rejected: int | None = None
) -> ControllerStatus:
    """The follower's status after ``tick`` at ``now`` [s since the epoch] (``rejected``: messages it dropped)."""
    rec = tick.record
    note = rec.note if rec else ""
    # the speed the slot needs, said once by fleet up (bounded to what the contract's decoder accepts)
    v_slot = min(math.hypot(rec.f1, rec.f2), messages.SPEED_MAX) if rec and "slot_unreachable" in note else None
    return ControllerStatus(
        name, "follower", tick.state, leader, now - start, rec.dist if rec else None, rec.e_theta if rec else None,
        tick.v, tick.w, sched.rate_hz, sched.missed, sched.ticks, now, rejected, None, note, v_slot,
    )  # fmt: skip


class HotWake:
    """What a new leader pose sets (``transport.Latest``'s ``event``): ``tick`` (the follower's, once its run
    started) runs the tick right there in Zenoh's callback thread when it is due, so the pose -> cmd_vel path
    has no thread hand-off; when it is not due (half a period since the last tick has not passed:
    ``fleet.schedule``), or a tick is running, it wakes the loop (``wake``), which runs it at its due instant.
    The loop keeps the timer (the failsafes' ticks without a pose) and everything else that wakes it."""

    def __init__(self, wake: threading.Event) -> None:
        self.wake = wake
        self.on = True  # False once the exit began: no more ticks from the callback
        self.tick: Callable[[], bool] | None = None  # True when it ticked

    def set(self) -> None:
        t = self.tick
        if t is None or not t():
            self.wake.set()

    def is_set(self) -> bool:
        return self.wake.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        return self.wake.wait(timeout)

    def clear(self) -> None:
        self.wake.clear()

    def close(self, lock: threading.Lock) -> Callable[[], None]:
        """The exit step that ends the callback's ticks (once a running one is done)."""

        def off() -> None:
            with lock:
                self.on = False

        return off


_IDLE = threading.Event()  # the event of a subscriber that wakes no one (set by its callback, waited on by none)


@dataclass
class Links:
    """What a follower listens to for its place in the tree (``FollowerCore``'s leader, root, ancestors): its
    leader's pose (which wakes the loop), status and tokens, the leader's reference (reference and blend
    modes), the root's pose (root mode), and for reattach every robot above its leader (pose, status, tokens,
    nearest first).  A formation change declares the new links when the change is announced, so their poses
    are there at the change instant, and undeclares the old ones once it is applied."""

    leader: str
    need: tuple[str, ...]  # the leader's agent kinds whose tokens say it is alive
    lead: transport.Latest
    lstatus: transport.Latest
    ref: transport.Latest | None
    top: transport.Latest | None
    above: list[tuple[str, transport.Latest, transport.Latest, tuple[str, ...]]]
    subs: list[Any] = field(default_factory=list)

    @classmethod
    def of(cls, sc: Any, a: reconfig.Anchors, mode: str, rt: Runtime, hot: HotWake | None = None) -> Links:
        """The links of a follower at the place ``a`` in a tree, whose slot ``mode`` (formation.reference) places;
        a new leader pose sets ``hot`` (the tick in the callback), else ``rt.wake``."""
        keys, clock, rej = rt.keys, rt.cfg.clock, rt.rejects
        lead = a.leader
        wants_ref = mode in ("reference", "blend") and not a.leader_is_root
        wants_root = mode == "root" and not a.leader_is_root
        return cls(
            lead,
            robot_kinds(sc, lead),
            transport.Latest(messages.decode_pose, clock.now, hot or rt.wake, rej, keys.pose(lead)),
            transport.Latest(messages.decode_status, clock.now, None, rej, keys.status(lead)),
            transport.Latest(messages.decode_pose, clock.now, None, rej, keys.reference(lead)) if wants_ref else None,
            transport.Latest(messages.decode_pose, clock.now, None, rej, keys.pose(a.root)) if wants_root else None,
            [
                (
                    n,
                    # wakes the loop only while the follower is reattached to it (``follow``)
                    transport.Latest(messages.decode_pose, clock.now, _IDLE, rej, keys.pose(n)),
                    transport.Latest(messages.decode_status, clock.now, None, rej, keys.status(n)),
                    robot_kinds(sc, n),
                )
                for n, _ in a.ancestors
            ],
        )

    def names(self) -> tuple[Any, ...]:
        """Whom these links listen to (two links of the same names are the same links)."""
        return self.leader, self.ref is None, self.top and self.top.what, [x[0] for x in self.above]

    def declare(self, s: Any, keys: transport.Keys, alive: transport.AliveWatch) -> None:
        add = self.subs.append
        add(s.declare_subscriber(keys.pose(self.leader), transport.direct(self.lead)))  # the hot path: no hand-off
        add(s.declare_subscriber(keys.status(self.leader), self.lstatus))
        add(s.liveliness().declare_subscriber(keys.alive_of(self.leader), alive, history=True))
        if self.ref is not None:
            add(s.declare_subscriber(keys.reference(self.leader), self.ref))
        if self.top is not None:
            add(s.declare_subscriber(self.top.what, self.top))
        for a, apose, astatus, _ in self.above:
            add(s.declare_subscriber(keys.pose(a), apose))
            add(s.declare_subscriber(keys.status(a), astatus))
            add(s.liveliness().declare_subscriber(keys.alive_of(a), alive, history=True))

    def undeclare(self) -> None:
        subs, self.subs = self.subs, []
        for x in subs:
            with contextlib.suppress(Exception):  # a subscriber of a session already closing
                x.undeclare()

    def follow(self, anchor: str | None, wake: threading.Event) -> None:
        """Let the poses of ``anchor`` (the robot above that a reattached follower follows; None: its leader)
        wake the loop, and no other robot's above: they arrive at every robot's rate, for nothing."""
        for n, apose, _, _ in self.above:
            apose.event = wake if n == anchor else _IDLE

    def count(self, anchor: str | None) -> int:
        """What a tick answers: a new leader pose, or, while reattached, a new pose of the robot it follows."""
        return self.lead.count + sum(a[1].count for a in self.above if a[0] == anchor)

    def newest(self, anchor: str | None) -> tuple[float | None, float | None]:
        """The stamp and the arrival of the newest pose of those ``count`` counts: the leader's, or while reattached
        the robot's it follows [s since the epoch]."""
        lt = next((a[1] for a in self.above if a[0] == anchor), None) if anchor is not None else self.lead
        p = lt.value if lt is not None else None
        return (p.stamp, lt.received) if p is not None and lt is not None else (None, None)


@dataclass
class Changes:
    """Formation changes (``<ns>/_run/formation``) for one follower: the newest announced tree of its run that
    is a formation of its scenario (``reconfig.check``; anything else counted and dropped), prepared when it
    is announced (the new links declared) and applied at its instant."""

    sc: Any
    name: str
    rt: Runtime
    tree: reconfig.Tree  # the tree the follower runs
    version: int = 0  # of ``tree``
    latest: transport.Latest | None = None
    hot: HotWake | None = None  # what the new links' leader poses set
    pending: tuple[messages.FormationChange, reconfig.Tree, Links | None] | None = None

    def poll(self, core: FollowerCore, links: Links, session: Any, alive: transport.AliveWatch) -> None:
        """Take a new announcement: check it, build and declare what the follower will listen to from then on."""
        assert self.latest is not None
        c = self.latest.value
        if (
            c is None
            or c.version <= self.version
            or (self.pending is not None and c.version <= self.pending[0].version)
        ):
            return
        rt = self.rt
        what = reconfig.change_key(rt.keys.ns)
        if rt.run_id and c.run_id != rt.run_id:
            self.latest.value = None
            rt.rejects(what, f"a formation change of another run ({c.run_id or 'none'})")
            return
        new = reconfig.tree_of(c)
        try:
            reconfig.check(self.tree, new)
        except formation.FormationError as e:
            self.latest.value = None
            rt.rejects(what, f"not a formation of this scenario: {e.reason}")
            return
        self.undeclare()  # a newer change replaces one not applied yet
        nl = Links.of(self.sc, anchors_in(self.sc, new, self.name), core.mode, rt, self.hot)
        if nl.names() == links.names():
            self.pending = (c, new, None)
        else:
            nl.declare(session, rt.keys, alive)
            self.pending = (c, new, nl)

    def undeclare(self) -> None:
        """The links of a change announced and not applied (at exit)."""
        if self.pending is not None and self.pending[2] is not None:
            self.pending[2].undeclare()

    def due(self, now: float, core: FollowerCore, links: Links) -> Links:
        """At the change instant ``now`` [s since the epoch] or after: switch the core and the links."""
        if self.pending is None:
            return links
        c, new, nl = self.pending
        if now < c.at_ns * 1e-9:
            return links
        core.switch(anchors_in(self.sc, new, self.name), *reconfig.moved(self.tree, new, self.name))
        self.tree, self.version, self.pending = new, c.version, None
        if nl is None:
            return links
        links.undeclare()
        return nl


def main(cfg: AgentConfig) -> int:
    sc, name, clock = cfg.scenario, cfg.name, cfg.clock
    fc = sc.fleet
    rcfg = sc.robot(name)
    assert rcfg.leader is not None and rcfg.offset is not None
    rt = Runtime(cfg)
    keys = rt.keys
    period = 1.0 / fc.control_rate_hz
    rej = rt.rejects
    own = transport.Newest(messages.decode_pose, clock.now, rej, keys.pose(name))  # read at the tick, wakes no one
    cmd_seq, form_seq, st_seq, ref_seq = Seq(), Seq(), Seq(), Seq()
    alive = transport.AliveWatch(keys)
    status_timeout = max(1.0, 3.0 / fc.status_rate_hz)
    # Replaced at the run's start; the stats read whichever is current, so a follower that never started reports 0.
    sched = FollowerSchedule(0.0, period)
    hop_in_ms: list[float] = []  # leader pose stamp -> its arrival here [ms]
    react_ms: list[float] = []  # its arrival -> the cmd_vel put [ms]
    # Where the slot is placed (docs/chains.md): what the follower listens to for its place in the tree.
    core = build_follower(sc, name, 0.0, period)
    changes = Changes(sc, name, rt, sc.tree)
    changes.latest = transport.Latest(  # wakes the loop, which takes it (not the callbacks' ticks)
        messages.decode_formation_change, clock.now, rt.wake, rej, reconfig.change_key(keys.ns)
    )
    # With the safety filter on, every other robot's pose too, read by the loop (docs/safety.md: the cost);
    # every one, its leader's too: a formation change may give it another leader.
    # The tick runs in the Zenoh callback of a new leader pose when it is due (``HotWake``), else in this loop;
    # ``lock`` keeps them one at a time, and the exit takes it to stop the callback's ticks before the zero commands.
    lock = threading.Lock()
    hot = HotWake(rt.wake)
    links = Links.of(sc, anchors_in(sc, sc.tree, name), core.mode, rt, hot)
    changes.hot = hot
    safe = sc.safety_of(name).enabled
    others = [r.name for r in sc.robots if r.name != name] if safe else []
    book = transport.PoseBook(keys, others, clock.now, rej, beacons=fc.beacon_period is not None)
    with rt.session(f"for follower {name}") as s:
        links.declare(s, keys, alive)
        rt.on_exit(ExitStep.UNDECLARE, lambda: links.undeclare())  # the links current at exit
        rt.on_exit(ExitStep.UNDECLARE, changes.undeclare)
        rt.undeclare_at_exit(own.declare(s))
        rt.undeclare_at_exit(s.declare_subscriber(reconfig.change_key(keys.ns), changes.latest))
        for sub in book.declare(s):
            rt.undeclare_at_exit(sub)
        cmd_pub = s.declare_publisher(keys.cmd_vel(name), express=True)
        # Its reference only where some follower places its slot on a leader's reference (its mode reference or
        # blend; any follower of the scenario, since a formation change may make it that one's leader): no one else
        # reads it, and at 50 Hz it was one message in three this process sent.
        uses_ref = any(
            sc.formation_of(r.name).reference in ("reference", "blend") for r in sc.robots if r.leader is not None
        )
        ref_pub = s.declare_publisher(keys.reference(name), express=True) if uses_ref else None
        form_pub = s.declare_publisher(keys.formation(name))
        st_pub = s.declare_publisher(keys.status(name))
        rt.on_exit(ExitStep.STOP_ROBOT, lambda: zero_commands(cmd_pub, clock, cmd_seq))
        rt.on_exit(ExitStep.STOP_ROBOT, hot.close(lock))  # registered after: runs first (no tick after the zeros)
        rt.on_exit(
            ExitStep.FINAL_STATUS,
            lambda: st_pub.put(
                messages.encode_status(
                    ControllerStatus(
                        name, "follower", STOPPED, core.leader, stamp=clock.now(), rejected=rej.count, seq=st_seq()
                    )
                )
            ),
        )
        rt.stats_at_exit(
            lambda: {
                **sched.stats(),
                "hop_in_ms": hop_in_ms,
                "react_ms": react_ms,
                "bad_pose": book.bad + links.lead.bad + own.bad,
                "rejected": rej.count,
                "formation_version": changes.version,
            }
        )
        rt.declare_token(s)
        st_pub.put(
            messages.encode_status(ControllerStatus(name, "follower", messages.WAITING, core.leader, seq=st_seq()))
        )
        start = rt.wait_start()
        if start is None:
            return 0
        core = build_follower(sc, name, start, period)
        sched = FollowerSchedule(start, period)
        every = StatusEvery(1.0 / fc.status_rate_hz)
        clock.sleep_until(start)
        anchor: str | None = None  # the robot above that it follows while reattached
        seen = links.count(anchor)

        def tick(now: float, deadline: float) -> None:
            """One tick at ``now``, due at ``deadline`` [s since the epoch]; the caller holds ``lock``.  A formation
            change (declaring and undeclaring subscribers) is taken by the loop only, never in a callback."""
            nonlocal links, anchor, seen
            # ---- hot path: the new leader pose -> cmd_vel; nothing that can wait comes before the put
            if changes.pending is not None:
                old = links
                links = changes.due(now, core, links)
                if links is not old:
                    anchor, seen = None, -1  # the new leader's pose is new to this follower
                    sched.last_src = None
            count = links.count(anchor)
            src, received = links.newest(anchor)
            came = count != seen
            fresh, seen = sched.new_pose(came, src, received), count
            lead, top = links.lead, links.top
            lp = lead.value
            nbs = (
                ([lp] if lp is not None else []) + [p for r, p in book.latest.items() if r != links.leader]
                if safe
                else ()
            )
            t = core.step(
                now, lp, own.poll(), alive.has(links.leader, links.need),
                upstream_ok(links.lstatus, now, status_timeout), neighbours=nbs,
                ref=links.ref.value if links.ref is not None else None, root=top.value if top is not None else None,
                above=[(ap.value, alive.has(a, k), upstream_ok(ast, now, status_timeout)) for a, ap, ast, k in links.above],
            )  # fmt: skip
            if lp is None and t.record is None:
                t = t._replace(state=messages.WAITING)
            if rt.run_stopped:
                t = stopped(t, core)
            cmd_pub.put(messages.encode_cmd(t.v, t.w, ns(now), ns(lp.stamp) if lp is not None else None, cmd_seq()))
            # ---- after the put
            r = core.reference() if t.state == OK and ref_pub is not None else None
            if r is not None and ref_pub is not None:
                ref_pub.put(messages.encode_pose_stamped(r.t, r.x, r.y, r.theta, r.v, r.w, ns(now), ref_seq()))
            rec = t.record
            now_anchor = rec.leader if rec is not None and REATTACHED in rec.note else None
            if now_anchor != anchor:
                anchor = now_anchor
                links.follow(anchor, rt.wake)
                sched.last_src = None  # another robot's stamps
            _after_tick(lead, lp, fresh, clock.now(), hop_in_ms, react_ms)
            if t.record is not None:
                form_pub.put(messages.encode_formation(t.record, form_seq()))
            sched.on_tick(now, deadline, fresh, lead.received, t.state == OK, src, came)
            if every.due(now, t.state):
                st = status(name, core.leader, start, now, t, sched, rej.count)
                st_pub.put(messages.encode_status(st._replace(seq=st_seq())))
            book.refresh()  # the neighbours for the next tick (moved to its instant by their stamps)

        def on_pose() -> bool:
            """In Zenoh's callback, right after a new leader pose is stored: the tick, when it is due now and no
            other tick runs (no thread hand-off); False leaves it to the loop (due later, or busy)."""
            if rt.stopping or not lock.acquire(blocking=False):
                return False
            try:
                if not hot.on or changes.pending is not None:
                    return False  # exiting, or a formation change to apply: the loop's
                now = clock.now()
                deadline = sched.deadline(new_pose=sched.new_pose(links.count(anchor) != seen, *links.newest(anchor)))
                if now < deadline:
                    return False  # half a period since the last tick not yet passed: the loop waits for it
                tick(now, deadline)
                return True
            finally:
                lock.release()

        hot.tick = on_pose
        while rt.check():
            with lock:
                changes.poll(core, links, s, alive)  # a formation change announced: ready its links
                deadline = sched.deadline(new_pose=sched.new_pose(links.count(anchor) != seen, *links.newest(anchor)))
                due = clock.now() >= deadline and rt.check()
                if due:
                    tick(clock.now(), deadline)  # the timer's tick, or a pose the callback left to the loop
            if not due:
                clock.sleep_until(deadline, rt.wake)
                rt.wake.clear()  # woken by a pose, a signal or the deadline: decide again
        return 0


def _after_tick(
    lead: transport.Latest, lp: PoseMsg | None, fresh: bool, now: float, hop_in_ms: list[float], react_ms: list[float]
) -> None:
    """Where the leader pose -> cmd_vel time went: transport in, then this process [ms]."""
    if fresh and lp is not None and lead.received is not None:
        hop_in_ms.append((lead.received - lp.stamp) * 1e3)
        react_ms.append((now - lead.received) * 1e3)


if __name__ == "__main__":
    sys.exit(cli("follower"))
