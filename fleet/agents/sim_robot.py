"""sim_robot: one simulated unicycle as its own process.

Obeys ``<ns>/<robot>/cmd_vel`` from the instant each command arrives and publishes
``<ns>/<robot>/pose`` (with v, w and its wall-clock stamp) right after every command
and on its own timer (``fleet.robot_rate_hz``) once no command has come for 1.5 control
periods, so while commands come their rate is the pose rate.  Publishing on
command lets a chain run like the simulator, leaders first, within one control
period.  Stops by itself when commands are older than ``fleet.cmd_timeout`` and for
good on `fleet up`'s stop order or at exit (``Runtime.session``: halt, then a last pose
at rest).

Commands are untrusted: one that does not decode (``messages.decode_cmd``: types, finite,
ranges) or is stamped in the future (beyond ``messages.FUTURE_TOLERANCE_S``) is dropped and
counted (``Runtime.rejects``: a log line at most every 5 s, ``rejected`` in the stats); the rest
is clamped to the robot's limits (its ``control.limits``; a root's: the scenario's), so no
message can drive it faster than its scenario allows.
"""

from __future__ import annotations

import collections
import sys

from fleet import messages, transport
from fleet.agents.common import AgentConfig, ExitStep, Runtime, Seq, cli
from fleet.build import build_dynamics, initial_poses
from fleet.clock import ns
from fleet.dynamics import Response
from fleet.robot import SimRobotCore


def main(cfg: AgentConfig) -> int:
    sc, name, clock = cfg.scenario, cfg.name, cfg.clock
    fc = sc.fleet
    rt = Runtime(cfg)
    keys = rt.keys
    # a restart by `fleet up` (docs/design.md, "Supervision") goes on from where the robot was, not from its home
    x0, y0, th0 = cfg.resume if cfg.resume is not None else initial_poses(sc)[name]
    inbox: collections.deque[tuple[float, bytes]] = collections.deque()
    wake = rt.wake

    def on_cmd(sample) -> None:  # tiny: stamp and queue
        inbox.append((clock.now(), sample.payload.to_bytes()))
        wake.set()

    latencies_ms: list[float] = []
    last_src = None
    published = 0
    bad = 0  # malformed commands dropped
    lim = (sc.control if sc.robot(name).leader is None else sc.control_of(name)).limits
    seq = Seq()
    core: SimRobotCore | None = None  # for the stats, which are written also when the run never started
    with rt.session(f"for sim_robot {name}") as s:
        rt.undeclare_at_exit(s.declare_subscriber(keys.cmd_vel(name), on_cmd))
        pub = transport.PoseOut(s, keys, name, fc.beacon_period)  # its pose; its beacon for the others' filters
        rt.stats_at_exit(
            lambda: {
                "published": published,
                "timed_out": core.timed_out if core else 0,
                "latency_ms": latencies_ms,
                "bad_cmd": bad,
                "clamped_cmd": core.clamped if core else 0,
                "rejected": rt.rejects.count,
            }
        )
        rt.declare_token(s)
        start = rt.wait_start()
        if start is None:
            return 0
        dyn = build_dynamics(sc, name)  # its response model (fleet.dynamics), as in fleet sim
        core = robot = SimRobotCore(
            x0, y0, th0, t=start, cmd_timeout=fc.cmd_timeout, v_max=lim.v_max, v_min=lim.v_min, w_max=lim.w_max,
            response=None if dyn is None else Response(dyn, start),
        )  # fmt: skip

        def final_pose() -> None:  # the robot at rest, for its followers and the recording
            now = clock.now()
            pub.put(
                messages.encode_pose_stamped(now - start, robot.x, robot.y, robot.theta, 0.0, 0.0, ns(now), seq()),
                now,
                last=True,
            )

        rt.on_exit(ExitStep.STOP_ROBOT, lambda: robot.halt(clock.now()))
        rt.on_exit(ExitStep.FINAL_STATUS, final_pose)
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
                except messages.MessageError as e:
                    bad += 1  # counted and dropped, never acted on
                    rt.rejects(keys.cmd_vel(name), str(e))
                    continue
                if messages.stamp_in_future(cmd.stamp, recv):
                    bad += 1
                    rt.rejects(keys.cmd_vel(name), "stamped in the future")
                    continue
                if not robot.command(recv, cmd.v, cmd.w):
                    bad += 1
                    rt.rejects(keys.cmd_vel(name), "not finite")
                    continue
                got = True
                src = cmd.src_stamp
                if src is not None and src != last_src:  # the first answer to each leader pose
                    latencies_ms.append((recv - src) * 1e3)
                    last_src = src
            if rt.run_stopped and not robot.halted:
                robot.halt(now)
                got = True
            if got or now >= deadline:
                robot.advance(now)
                pub.put(
                    messages.encode_pose_stamped(
                        now - start, robot.x, robot.y, robot.theta, robot.v, robot.w, ns(now), seq()
                    ),
                    now,
                )
                published += 1
                last_pub, by_cmd = now, got
        return 0


if __name__ == "__main__":
    sys.exit(cli("sim_robot"))
