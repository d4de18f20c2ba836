"""follower: the control law as its own process, at ``fleet.control_rate_hz`` (50 Hz by default).

Subscribes to its leader's pose and status, its own robot's pose, and the leader's
liveliness tokens; publishes ``cmd_vel``, its formation record and its status.

Timing: a tick runs as soon as a new leader pose arrives, if at least half a
period has passed since the last tick (at once if the last tick had no new pose),
or on a timer 2 periods after the last tick when no pose comes (so failsafes keep
ticking; one period when not ``ok``).  A chain thus runs leaders first within one
period, like the simulator, and the leader pose -> cmd_vel path waits on no timer.
The timer waits two periods, not one, so a late leader pose is used when it comes
rather than doubling the tick rate (which, down a long chain, feeds on itself).
A tick that starts more than half a period after its trigger (the new leader pose,
or the timer) is a missed deadline; a tick more than 1.5 periods after the previous
one is a gap (a late upstream robot shows up as gaps all the way down the chain).
"""

from __future__ import annotations

import sys

from fleet import messages, transport
from fleet.agents.common import AgentConfig, Runtime, cli, robot_kinds
from fleet.build import build_follower
from fleet.clock import ns
from fleet.follower import OK, STOPPED, Tick
from fleet.messages import ControllerStatus

EARLY = 0.5  # a new leader pose triggers a tick once this many periods have passed since the last one ...
FALLBACK = 2.0  # ... and without one, the timer ticks this many periods after the last tick


def main(cfg: AgentConfig) -> int:
    sc, name, clock = cfg.scenario, cfg.name, cfg.clock
    fc = sc.fleet
    rcfg = sc.robot(name)
    leader = rcfg.leader
    assert leader is not None and rcfg.offset is not None
    rt = Runtime(cfg)
    keys = rt.keys
    period = 1.0 / fc.control_rate_hz
    lead = transport.Latest(messages.decode_pose, clock.now, rt.wake)
    own = transport.Latest(messages.decode_pose, clock.now)
    lstatus = transport.Latest(messages.decode_status, clock.now)
    alive = transport.AliveWatch(keys)
    need = robot_kinds(sc, leader)
    status_timeout = max(1.0, 3.0 / fc.status_rate_hz)
    ticks = missed = gaps = 0
    ok_ticks = 0
    ok_span = [0.0, 0.0]  # first and last ``ok`` tick [s since the epoch]
    hop_in_ms: list[float] = []
    react_ms: list[float] = []
    with transport.open_session(cfg.conf, f"for follower {name}") as s:
        run_subs = rt.subscribe_run(s)
        subs = [
            s.declare_subscriber(keys.pose(leader), lead),
            s.declare_subscriber(keys.pose(name), own),
            s.declare_subscriber(keys.status(leader), lstatus),
            s.liveliness().declare_subscriber(keys.alive_of(leader), alive, history=True),
        ]
        cmd_pub = s.declare_publisher(keys.cmd_vel(name), express=True)
        form_pub = s.declare_publisher(keys.formation(name))
        st_pub = s.declare_publisher(keys.status(name))
        token = s.liveliness().declare_token(keys.alive(name, "follower"))
        st_pub.put(messages.encode_status(ControllerStatus(name, "follower", messages.WAITING, leader)))
        start = rt.wait_start()
        try:
            if start is None:
                return 0
            core = build_follower(sc, name, start, period)
            clock.sleep_until(start)
            last_tick: float | None = None
            last_fresh = True
            seen = lead.count
            state = ""
            next_status = start
            rate = 0.0
            dt_avg = 0.0
            tick = Tick(0.0, 0.0, messages.WAITING, None)
            while rt.check():
                if last_tick is None:
                    deadline = start
                else:
                    deadline = last_tick + (FALLBACK * period if state == OK else period)
                    if lead.count != seen:  # a new leader pose: tick now, or once EARLY periods have passed
                        deadline = min(deadline, last_tick + EARLY * period if last_fresh else 0.0)
                if clock.now() < deadline:
                    clock.sleep_until(deadline, rt.wake)
                    rt.wake.clear()
                    continue  # woken by a pose, a signal or the deadline: decide again
                if not rt.check():
                    break
                now = clock.now()
                last_fresh = lead.count != seen
                seen = lead.count
                st = lstatus.value
                upstream_ok = (
                    st is not None
                    and st.state == OK
                    and lstatus.received is not None
                    and now - lstatus.received < status_timeout
                )
                lp = lead.value
                tick = core.step(now, lp, own.value, alive.has(leader, need), upstream_ok)
                if lp is None and tick.record is None:
                    tick = tick._replace(state=messages.WAITING)
                if rt.run_stopped:
                    rec = tick.record
                    if rec is not None:
                        rec = rec._replace(v_cmd=0.0, w_cmd=0.0, state=STOPPED)
                    tick = Tick(0.0, 0.0, STOPPED, rec)
                    core.v_prev = core.w_prev = 0.0
                cmd_pub.put(messages.encode_cmd(tick.v, tick.w, ns(now), ns(lp.stamp) if lp is not None else None))
                if last_fresh and lp is not None and lead.received is not None:
                    # where the leader pose -> cmd_vel time goes: transport in, then this process
                    hop_in_ms.append((lead.received - lp.stamp) * 1e3)
                    react_ms.append((clock.now() - lead.received) * 1e3)
                if tick.record is not None:
                    form_pub.put(messages.encode_formation(tick.record))
                # Missed deadline: this process acted more than half a period after its trigger (the new leader
                # pose, or the timer); an upstream robot's lateness is counted where it happens, not again here.
                due = max(deadline, lead.received) if last_fresh and lead.received is not None else deadline
                if now - due > 0.5 * period:
                    missed += 1
                if last_tick is not None:
                    dt = now - last_tick
                    if dt > 1.5 * period:
                        gaps += 1
                    if dt > 0:
                        # Average the period, not 1/dt: two ticks a few ms apart would inflate a mean of 1/dt.
                        dt_avg = dt if dt_avg == 0.0 else 0.9 * dt_avg + 0.1 * dt
                        rate = 1.0 / dt_avg
                ticks += 1
                if tick.state == OK:
                    ok_ticks += 1
                    if ok_ticks == 1:
                        ok_span[0] = now
                    ok_span[1] = now
                last_tick = now
                if tick.state != state or now >= next_status:
                    state = tick.state
                    next_status = now + 1.0 / fc.status_rate_hz
                    rec = tick.record
                    st_pub.put(
                        messages.encode_status(
                            ControllerStatus(
                                name, "follower", state, leader, now - start,
                                rec.dist if rec else None, rec.e_theta if rec else None,
                                tick.v, tick.w, rate, missed, ticks, now,
                            )
                        )
                    )  # fmt: skip
            return 0
        finally:
            now = clock.now()
            for _ in range(3):
                cmd_pub.put(messages.encode_cmd(0.0, 0.0, ns(now)))
            st_pub.put(messages.encode_status(ControllerStatus(name, "follower", STOPPED, leader, stamp=now)))
            token.undeclare()
            for x in (*subs, *run_subs):
                x.undeclare()
            span = ok_span[1] - ok_span[0]
            rt.write_stats(
                {"ticks": ticks, "missed": missed, "gaps": gaps, "period_s": period, "ok_ticks": ok_ticks,
                 "ok_rate_hz": (ok_ticks - 1) / span if span > 0 else 0.0, "why": rt.why,
                 "hop_in_ms": hop_in_ms, "react_ms": react_ms}
            )  # fmt: skip


if __name__ == "__main__":
    sys.exit(cli("follower"))
