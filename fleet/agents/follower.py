"""follower: the control law as its own process, at ``fleet.control_rate_hz`` (50 Hz by default).

Subscribes to its leader's pose and status, its own robot's pose, and the leader's
liveliness tokens; publishes ``cmd_vel``, its formation record and its status.

Timing (``fleet.schedule.FollowerSchedule``, where each rule is written and tested): a
tick runs as soon as a new leader pose arrives, if at least half a period has passed
since the last tick (at once if the last tick had no new pose), or on a timer 2 periods
after the last tick when no pose comes (so failsafes keep ticking; one period when not
``ok``).  A chain thus runs leaders first within one period, like the simulator, and the
leader pose -> cmd_vel path waits on no timer: the command goes out before the tick's
formation record, status and figures.  A tick more than half a period after its trigger
(the new leader pose, or the timer) is a missed deadline; a tick more than 1.5 periods
after the previous one is a gap.  At exit (``Runtime.session``): zero commands, a
``stopped`` status, then the undeclares and the stats.

What it receives is untrusted (``transport.Latest``, ``transport.PoseBook``): a pose or status that
does not decode, is out of range or stamped in the future is dropped and counted (``rejected`` in
its status and stats, a log line at most every 5 s).  Every message it publishes carries ``seq``.
"""

from __future__ import annotations

import math
import sys

from fleet import messages, transport
from fleet.agents.common import AgentConfig, ExitStep, Runtime, Seq, cli, robot_kinds, zero_commands
from fleet.build import build_follower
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


def main(cfg: AgentConfig) -> int:
    sc, name, clock = cfg.scenario, cfg.name, cfg.clock
    fc = sc.fleet
    rcfg = sc.robot(name)
    leader = rcfg.leader
    assert leader is not None and rcfg.offset is not None
    rt = Runtime(cfg)
    keys = rt.keys
    period = 1.0 / fc.control_rate_hz
    rej = rt.rejects
    lead = transport.Latest(messages.decode_pose, clock.now, rt.wake, rej, keys.pose(leader))
    own = transport.Latest(messages.decode_pose, clock.now, None, rej, keys.pose(name))
    lstatus = transport.Latest(messages.decode_status, clock.now, None, rej, keys.status(leader))
    cmd_seq, form_seq, st_seq, ref_seq = Seq(), Seq(), Seq(), Seq()
    alive = transport.AliveWatch(keys)
    need = robot_kinds(sc, leader)
    status_timeout = max(1.0, 3.0 / fc.status_rate_hz)
    # Replaced at the run's start; the stats read whichever is current, so a follower that never started reports 0.
    sched = FollowerSchedule(0.0, period)
    hop_in_ms: list[float] = []  # leader pose stamp -> its arrival here [ms]
    react_ms: list[float] = []  # its arrival -> the cmd_vel put [ms]
    # Where the slot is placed (docs/chains.md): the leader's reference, the root's pose, and for reattach
    # every robot above the leader (pose, controller status, liveliness), nearest first.
    core0 = build_follower(sc, name, 0.0, period)
    wants_ref = core0.mode in ("reference", "blend") and not core0.leader_is_root
    ref = transport.Latest(messages.decode_pose, clock.now, None, rej, keys.reference(leader))
    top = transport.Latest(messages.decode_pose, clock.now, None, rej, keys.pose(core0.root))
    wants_root = core0.mode == "root" and not core0.leader_is_root
    above = [
        (
            a,
            transport.Latest(messages.decode_pose, clock.now, rt.wake, rej, keys.pose(a)),
            transport.Latest(messages.decode_status, clock.now, None, rej, keys.status(a)),
            robot_kinds(sc, a),
        )
        for a, _ in core0.ancestors
    ]
    # With the safety filter on, every other robot's pose too, read by the loop (docs/safety.md: the cost).
    safe = sc.safety_of(name).enabled
    others = [r.name for r in sc.robots if r.name not in (leader, name)] if safe else []
    book = transport.PoseBook(keys, others, clock.now, rej)
    with rt.session(f"for follower {name}") as s:
        rt.undeclare_at_exit(s.declare_subscriber(keys.pose(leader), lead))
        rt.undeclare_at_exit(s.declare_subscriber(keys.pose(name), own))
        for sub in book.declare(s):
            rt.undeclare_at_exit(sub)
        rt.undeclare_at_exit(s.declare_subscriber(keys.status(leader), lstatus))
        rt.undeclare_at_exit(s.liveliness().declare_subscriber(keys.alive_of(leader), alive, history=True))
        if wants_ref:
            rt.undeclare_at_exit(s.declare_subscriber(keys.reference(leader), ref))
        if wants_root:
            rt.undeclare_at_exit(s.declare_subscriber(keys.pose(core0.root), top))
        for a, apose, astatus, _ in above:
            rt.undeclare_at_exit(s.declare_subscriber(keys.pose(a), apose))
            rt.undeclare_at_exit(s.declare_subscriber(keys.status(a), astatus))
            rt.undeclare_at_exit(s.liveliness().declare_subscriber(keys.alive_of(a), alive, history=True))
        cmd_pub = s.declare_publisher(keys.cmd_vel(name), express=True)
        ref_pub = s.declare_publisher(keys.reference(name), express=True)
        form_pub = s.declare_publisher(keys.formation(name))
        st_pub = s.declare_publisher(keys.status(name))
        rt.on_exit(ExitStep.STOP_ROBOT, lambda: zero_commands(cmd_pub, clock, cmd_seq))
        rt.on_exit(
            ExitStep.FINAL_STATUS,
            lambda: st_pub.put(
                messages.encode_status(
                    ControllerStatus(
                        name, "follower", STOPPED, leader, stamp=clock.now(), rejected=rej.count, seq=st_seq()
                    )
                )
            ),
        )
        rt.stats_at_exit(
            lambda: {
                **sched.stats(),
                "hop_in_ms": hop_in_ms,
                "react_ms": react_ms,
                "bad_pose": book.bad + lead.bad + own.bad,
                "rejected": rej.count,
            }
        )
        rt.declare_token(s)
        st_pub.put(messages.encode_status(ControllerStatus(name, "follower", messages.WAITING, leader, seq=st_seq())))
        start = rt.wait_start()
        if start is None:
            return 0
        core = build_follower(sc, name, start, period)
        sched = FollowerSchedule(start, period)
        every = StatusEvery(1.0 / fc.status_rate_hz)
        clock.sleep_until(start)

        def trigger() -> int:
            """What a tick answers: a new leader pose, or, while reattached, a new pose of a robot above."""
            return lead.count + sum(a[1].count for a in above) if reattached else lead.count

        reattached = False
        seen = trigger()
        while rt.check():
            deadline = sched.deadline(new_pose=trigger() != seen)
            if clock.now() < deadline:
                clock.sleep_until(deadline, rt.wake)
                rt.wake.clear()
                continue  # woken by a pose, a signal or the deadline: decide again
            if not rt.check():
                break
            # ---- hot path: the new leader pose -> cmd_vel; nothing that can wait comes before the put
            now = clock.now()
            fresh = trigger() != seen
            seen = trigger()
            lp = lead.value
            nbs = ([lp] if lp is not None else []) + book.others() if safe else ()
            tick = core.step(
                now, lp, own.value, alive.has(leader, need), upstream_ok(lstatus, now, status_timeout), neighbours=nbs,
                ref=ref.value if wants_ref else None, root=top.value if wants_root else None,
                above=[(ap.value, alive.has(a, k), upstream_ok(ast, now, status_timeout)) for a, ap, ast, k in above],
            )  # fmt: skip
            if lp is None and tick.record is None:
                tick = tick._replace(state=messages.WAITING)
            if rt.run_stopped:
                tick = stopped(tick, core)
            cmd_pub.put(
                messages.encode_cmd(tick.v, tick.w, ns(now), ns(lp.stamp) if lp is not None else None, cmd_seq())
            )
            # ---- after the put
            if tick.ref is not None:
                r = tick.ref
                ref_pub.put(messages.encode_pose_stamped(r.t, r.x, r.y, r.theta, r.v, r.w, ns(now), ref_seq()))
            reattached = tick.record is not None and REATTACHED in tick.record.note
            _after_tick(lead, lp, fresh, clock.now(), hop_in_ms, react_ms)
            if tick.record is not None:
                form_pub.put(messages.encode_formation(tick.record, form_seq()))
            sched.on_tick(now, deadline, fresh, lead.received, tick.state == OK)
            if every.due(now, tick.state):
                st = status(name, leader, start, now, tick, sched, rej.count)
                st_pub.put(messages.encode_status(st._replace(seq=st_seq())))
            book.refresh()  # the neighbours for the next tick (moved to its instant by their stamps)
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
