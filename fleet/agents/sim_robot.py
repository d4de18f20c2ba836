"""sim_robot: one simulated unicycle as its own process.

Obeys ``<ns>/<robot>/cmd_vel`` from the instant each command arrives and publishes
``<ns>/<robot>/pose`` (with v, w and its wall-clock stamp) right after every command
and on its own timer (``fleet.robot_rate_hz``) once no command has come for 1.5 control
periods, so while commands come their rate is the pose rate.  Publishing on
command lets a chain run like the simulator, leaders first, within one control
period.  Stops by itself when commands are older than ``fleet.cmd_timeout`` and for
good on `fleet up`'s stop order or at exit.
"""

from __future__ import annotations

import collections
import sys

from fleet import messages, transport
from fleet.agents.common import AgentConfig, Runtime, cli
from fleet.build import initial_poses
from fleet.clock import ns
from fleet.robot import SimRobotCore


def main(cfg: AgentConfig) -> int:
    sc, name, clock = cfg.scenario, cfg.name, cfg.clock
    fc = sc.fleet
    rt = Runtime(cfg)
    keys = rt.keys
    x0, y0, th0 = initial_poses(sc)[name]
    inbox: collections.deque[tuple[float, bytes]] = collections.deque()
    wake = rt.wake

    def on_cmd(sample) -> None:  # tiny: stamp and queue
        inbox.append((clock.now(), sample.payload.to_bytes()))
        wake.set()

    latencies_ms: list[float] = []
    last_src = None
    published = 0
    bad = 0  # malformed commands dropped
    with transport.open_session(cfg.conf, f"for sim_robot {name}") as s:
        run_subs = rt.subscribe_run(s)
        sub = s.declare_subscriber(keys.cmd_vel(name), on_cmd)
        pub = s.declare_publisher(keys.pose(name), express=True)
        token = s.liveliness().declare_token(keys.alive(name, "sim_robot"))
        start = rt.wait_start()
        core: SimRobotCore | None = None
        try:
            if start is None:
                return 0
            core = SimRobotCore(x0, y0, th0, t=start, cmd_timeout=fc.cmd_timeout)
            period = 1.0 / fc.robot_rate_hz
            # While commands come, they set the pose cadence; the timer takes over 1.5 control periods after one.
            after_cmd = max(1.25 * period, 1.5 / fc.control_rate_hz)
            clock.sleep_until(start)
            inbox.clear()  # nothing before the start counts
            last_pub = None
            by_cmd = False
            while rt.check():
                deadline = start if last_pub is None else last_pub + (after_cmd if by_cmd else period)
                clock.sleep_until(deadline, wake)
                wake.clear()
                now = clock.now()
                got = False
                while inbox:
                    recv, data = inbox.popleft()
                    try:
                        cmd = messages.decode_cmd(data)
                    except messages.MessageError:
                        bad += 1  # counted and dropped, never acted on
                        continue
                    core.command(recv, cmd.v, cmd.w)
                    got = True
                    src = cmd.src_stamp
                    if src is not None and src != last_src:  # the first answer to each leader pose
                        latencies_ms.append((recv - src) * 1e3)
                        last_src = src
                if rt.run_stopped and not core.halted:
                    core.halt(now)
                    got = True
                if got or now >= deadline:
                    core.advance(now)
                    pub.put(
                        messages.encode_pose_stamped(now - start, core.x, core.y, core.theta, core.v, core.w, ns(now))
                    )
                    published += 1
                    last_pub, by_cmd = now, got
            return 0
        finally:
            if core is not None:
                now = clock.now()
                core.halt(now)
                pub.put(messages.encode_pose_stamped(now - start, core.x, core.y, core.theta, 0.0, 0.0, ns(now)))
            token.undeclare()
            sub.undeclare()
            for r in run_subs:
                r.undeclare()
            rt.write_stats(
                {
                    "published": published,
                    "timed_out": core.timed_out if core else 0,
                    "latency_ms": latencies_ms,
                    "bad_cmd": bad,
                    "why": rt.why,
                }
            )


if __name__ == "__main__":
    sys.exit(cli("sim_robot"))
