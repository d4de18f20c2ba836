"""leader: drives a root robot along the scenario's motion at ``fleet.control_rate_hz``.

Publishes ``cmd_vel`` = motion(t) with ``t`` = seconds since the run's start (through the
safety filter, with every robot's pose, when ``safety.enabled``: it slows or stops for a robot
in its way, as in `fleet sim`), on the grid
``start + k * period`` (``fleet.schedule.FixedRate``: a late tick skips the slots it
overran and counts them as missed), and a status (``ok``; ``stopped`` after the run's
stop order).  At exit (``Runtime.session``) it commands zero, then says ``stopped``.
Poses it receives (safety filter on) are untrusted: malformed, out of range or stamped in the
future ones are dropped and counted (``rejected`` in its status and stats); what it publishes
carries ``seq``.
"""

from __future__ import annotations

import sys

from fleet import messages, transport
from fleet.agents.common import AgentConfig, ExitStep, Runtime, Seq, cli, zero_commands
from fleet.build import build_leader
from fleet.clock import ns
from fleet.messages import OK, STOPPED, WAITING, ControllerStatus
from fleet.schedule import FixedRate, StatusEvery


def main(cfg: AgentConfig) -> int:
    sc, name, clock = cfg.scenario, cfg.name, cfg.clock
    fc = sc.fleet
    rt = Runtime(cfg)
    keys = rt.keys
    period = 1.0 / fc.control_rate_hz
    grid = FixedRate(0.0, period)  # replaced at the run's start; the stats read whichever is current
    rej = rt.rejects
    own = transport.Newest(messages.decode_pose, clock.now, rej, keys.pose(name))  # read at the tick
    # With the safety filter on: its own pose and every other robot's, so it stops for what is in its way.
    safe = sc.safety_of(name).enabled
    others = [r.name for r in sc.robots if r.name != name] if safe else []
    book = transport.PoseBook(keys, others, clock.now, rej, beacons=fc.beacon_period is not None)
    cmd_seq, st_seq = Seq(), Seq()
    with rt.session(f"for leader {name}") as s:
        if safe:
            rt.undeclare_at_exit(own.declare(s))
            for sub in book.declare(s):
                rt.undeclare_at_exit(sub)
        cmd_pub = s.declare_publisher(keys.cmd_vel(name), express=True)
        st_pub = s.declare_publisher(keys.status(name))
        rt.on_exit(ExitStep.STOP_ROBOT, lambda: zero_commands(cmd_pub, clock, cmd_seq))
        rt.on_exit(
            ExitStep.FINAL_STATUS,
            lambda: st_pub.put(
                messages.encode_status(
                    ControllerStatus(name, "leader", STOPPED, stamp=clock.now(), rejected=rej.count, seq=st_seq())
                )
            ),
        )
        rt.stats_at_exit(
            lambda: {"ticks": grid.ticks, "missed": grid.missed, "bad_pose": book.bad + own.bad, "rejected": rej.count}
        )
        rt.declare_token(s)
        st_pub.put(messages.encode_status(ControllerStatus(name, "leader", WAITING, seq=st_seq())))
        start = rt.wait_start()
        if start is None:
            return 0
        core = build_leader(sc, name, start, period)
        grid = FixedRate(start, period)
        every = StatusEvery(1.0 / fc.status_rate_hz)
        while rt.check():
            clock.sleep_until(grid.due, rt.wake)
            if not rt.check():
                break
            rt.wake.clear()
            now = clock.now()
            if not grid.on_tick(now):
                continue  # woken early (stop order): loop to re-check
            if rt.run_stopped:
                v, w = 0.0, 0.0
            elif safe:
                book.refresh()  # a root's loop has no hot path waiting on a pose: read them now
                v, w = core.step(now, own.poll(), book.others())
            else:
                v, w = core.step(now)
            cmd_pub.put(messages.encode_cmd(v, w, ns(now), seq=cmd_seq()))
            state = STOPPED if rt.run_stopped else OK
            if every.due(now, state):
                st = ControllerStatus(name, "leader", state, "", now - start, None, None, v, w, grid.rate_hz,
                                      grid.missed, grid.ticks, now, rej.count, st_seq())  # fmt: skip
                st_pub.put(messages.encode_status(st))
        return 0


if __name__ == "__main__":
    sys.exit(cli("leader"))
