"""leader: drives a root robot along the scenario's motion at ``fleet.control_rate_hz``.

Publishes ``cmd_vel`` = motion(t) with ``t`` = seconds since the run's start, and a
status (``ok``; ``stopped`` after the run's stop order).  At exit it commands zero.
"""

from __future__ import annotations

import math
import sys

from fleet import messages, transport
from fleet.agents.common import AgentConfig, Runtime, cli
from fleet.build import build_leader
from fleet.clock import ns
from fleet.messages import OK, STOPPED, WAITING, ControllerStatus


def main(cfg: AgentConfig) -> int:
    sc, name, clock = cfg.scenario, cfg.name, cfg.clock
    fc = sc.fleet
    rt = Runtime(cfg)
    keys = rt.keys
    period = 1.0 / fc.control_rate_hz
    ticks = missed = 0
    with transport.open_session(cfg.conf, f"for leader {name}") as s:
        run_subs = rt.subscribe_run(s)
        cmd_pub = s.declare_publisher(keys.cmd_vel(name), express=True)
        st_pub = s.declare_publisher(keys.status(name))
        token = s.liveliness().declare_token(keys.alive(name, "leader"))
        st_pub.put(messages.encode_status(ControllerStatus(name, "leader", WAITING)))
        start = rt.wait_start()
        try:
            if start is None:
                return 0
            core = build_leader(sc, name, start)
            k = 0
            next_status = start
            state = ""
            while rt.check():
                clock.sleep_until(start + k * period, rt.wake)
                if not rt.check():
                    break
                if rt.wake.is_set():
                    rt.wake.clear()
                now = clock.now()
                if now < start + k * period:
                    continue  # woken early (stop order): loop to re-check
                late = math.floor((now - start) / period) - k
                if late > 0:
                    missed += late
                k += late + 1
                v, w = (0.0, 0.0) if rt.run_stopped else core.step(now)
                cmd_pub.put(messages.encode_cmd(v, w, ns(now)))
                ticks += 1
                new_state = STOPPED if rt.run_stopped else OK
                if new_state != state or now >= next_status:
                    state = new_state
                    next_status = now + 1.0 / fc.status_rate_hz
                    rate = fc.control_rate_hz * ticks / max(ticks + missed, 1)
                    st_pub.put(
                        messages.encode_status(
                            ControllerStatus(name, "leader", state, "", now - start, None, None, v, w, rate, missed,
                                             ticks, now)
                        )
                    )  # fmt: skip
            return 0
        finally:
            now = clock.now()
            for _ in range(3):
                cmd_pub.put(messages.encode_cmd(0.0, 0.0, ns(now)))
            st_pub.put(messages.encode_status(ControllerStatus(name, "leader", STOPPED, stamp=now)))
            token.undeclare()
            for r in run_subs:
                r.undeclare()
            rt.write_stats({"ticks": ticks, "missed": missed, "why": rt.why})


if __name__ == "__main__":
    sys.exit(cli("leader"))
