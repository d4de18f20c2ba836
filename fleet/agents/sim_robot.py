"""sim_robot: one simulated unicycle as its own process.

Obeys ``<ns>/<robot>/cmd_vel`` from the instant each command arrives and publishes
``<ns>/<robot>/pose`` (with v, w and its wall-clock stamp: the instant it goes out, once the command is
checked and applied) right after every command, in Zenoh's
callback of the command (``transport.direct``: no thread hand-off; one lock keeps it and the loop
one at a time), and on its own timer (``fleet.robot_rate_hz``) once no command has come for 1.5
control periods, so while commands come their rate is the pose rate.  Its timer also sends its
beacon (``<ns>/<robot>/beacon``, ``transport.PoseOut``) on the fleet's grid at
``fleet.neighbour_rate_hz``, for the other robots' safety filters.  Publishing on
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

import sys
import threading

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
    lim = (sc.control if sc.robot(name).leader is None else sc.control_of(name)).limits
    lock = threading.Lock()  # the callback's commands and the loop's timer, one at a time
    seq, beacon_seq = Seq(), Seq()
    latencies_ms: list[float] = []
    n = {"published": 0, "bad": 0}  # bad: malformed commands dropped
    st: dict = {"core": None, "last_src": None, "last_pub": None, "by_cmd": False, "start": None, "on": False}

    def payload(now: float, number: Seq, at_rest: bool = False) -> bytes:  # the robot's pose at now
        robot = st["core"]
        v, w = (0.0, 0.0) if at_rest else (robot.v, robot.w)
        return messages.encode_pose_stamped(now - st["start"], robot.x, robot.y, robot.theta, v, w, ns(now), number())

    def publish(now: float, last: bool = False) -> None:  # under the lock
        pub.put(payload(now, seq, at_rest=last), now, last=last)
        n["published"] += 1

    def serve(recv: float, data: bytes) -> None:  # under the lock, while the run is on
        robot = st["core"]
        try:
            cmd = messages.decode_cmd(data)
        except messages.MessageError as e:
            n["bad"] += 1  # counted and dropped, never acted on
            rt.rejects(keys.cmd_vel(name), str(e))
            return
        if messages.stamp_in_future(cmd.stamp, recv):
            n["bad"] += 1
            rt.rejects(keys.cmd_vel(name), "stamped in the future")
            return
        if not robot.command(recv, cmd.v, cmd.w):
            n["bad"] += 1
            rt.rejects(keys.cmd_vel(name), "not finite")
            return
        src = cmd.src_stamp
        if src is not None and src != st["last_src"]:  # the first answer to each leader pose
            latencies_ms.append((recv - src) * 1e3)
            st["last_src"] = src
        if rt.run_stopped:
            return  # the loop halts it
        # The pose as of the instant it goes out: the command applies from its arrival (``recv``), and the robot
        # moves on it until now.  Checking the command took ~100 µs on a busy 2-core machine: stamped at ``recv``,
        # every pose was that much older than it had to be when it left (docs/performance.md, "Third round").
        now = clock.now()
        robot.advance(now)
        publish(now)
        st["last_pub"], st["by_cmd"] = now, True

    def on_cmd(sample) -> None:
        recv = clock.now()
        data = sample.payload.to_bytes()
        with lock:
            if st["on"]:  # nothing before the start counts, nothing after the exit's stop
                serve(recv, data)

    with rt.session(f"for sim_robot {name}") as s:
        rt.undeclare_at_exit(s.declare_subscriber(keys.cmd_vel(name), transport.direct(on_cmd)))
        # its pose; on its timer, its beacon for the others' safety filters (the fleet's beacons together)
        pub = transport.PoseOut(s, keys, name, fc.beacon_period, timed=True)
        rt.stats_at_exit(
            lambda: {
                "published": n["published"],
                "timed_out": st["core"].timed_out if st["core"] else 0,
                "latency_ms": latencies_ms,
                "bad_cmd": n["bad"],
                "clamped_cmd": st["core"].clamped if st["core"] else 0,
                "rejected": rt.rejects.count,
            }
        )
        rt.declare_token(s)
        start = rt.wait_start()
        if start is None:
            return 0
        dyn = build_dynamics(sc, name)  # its response model (fleet.dynamics), as in fleet sim
        robot = SimRobotCore(
            x0, y0, th0, t=start, cmd_timeout=fc.cmd_timeout, v_max=lim.v_max, v_min=lim.v_min, w_max=lim.w_max,
            response=None if dyn is None else Response(dyn, start),
        )  # fmt: skip
        st["core"], st["start"] = robot, start
        pub.start_at(start)

        def stop_robot() -> None:  # the exit's first step: no command moves it after this
            with lock:
                st["on"] = False
                robot.halt(clock.now())

        def final_pose() -> None:  # the robot at rest, for its followers and the recording
            with lock:
                publish(clock.now(), last=True)

        rt.on_exit(ExitStep.STOP_ROBOT, stop_robot)
        rt.on_exit(ExitStep.FINAL_STATUS, final_pose)
        period = 1.0 / fc.robot_rate_hz
        # While commands come, they set the pose cadence; the timer takes over 1.5 control periods after one.
        after_cmd = max(1.25 * period, 1.5 / fc.control_rate_hz)
        clock.sleep_until(start)
        with lock:
            st["on"] = True
        while rt.check():
            with lock:
                last = st["last_pub"]
                deadline = start if last is None else last + (after_cmd if st["by_cmd"] else period)
            clock.sleep_until(min(deadline, pub.next_beacon), rt.wake)
            rt.wake.clear()
            with lock:
                now = clock.now()
                halt = rt.run_stopped and not robot.halted
                if halt:
                    robot.halt(now)
                last = st["last_pub"]
                due = start if last is None else last + (after_cmd if st["by_cmd"] else period)
                if halt or now >= due:  # a command since the loop slept moved the deadline
                    robot.advance(now)
                    publish(now)
                    st["last_pub"], st["by_cmd"] = now, halt
                if now >= pub.next_beacon:  # its pose at this instant, for the others' safety filters
                    robot.advance(now)
                    pub.put_beacon(payload(now, beacon_seq), now)
        return 0


if __name__ == "__main__":
    sys.exit(cli("sim_robot"))
