"""recorder: writes the fleet's pose and formation messages to ``DIR/run.mcap``.

Topic = ``/`` + Zenoh key, log_time = wall-clock receive time [ns since the Unix epoch]: the
router's timestamp of the sample (its receipt there, Zenoh's HLC) when it is within ``TS_TRUST_S`` of
this recorder's clock, else the instant the loop read it (kept non-decreasing per channel); the publisher's own stamp stays in the payload
(``stamp_ns``).  It records what the contract says and nothing else: a message is written
(its bytes unchanged) only on a contract channel of a robot of the scenario (a pose of any
robot, a formation record of a follower, naming its leader) and only when it decodes
(``messages.decode_pose`` / ``decode_formation``) with numbers a robot can mean
(the decoders of ``fleet.messages``: types, finite numbers, bounds) and a stamp not in the future beyond ``messages.FUTURE_TOLERANCE_S``.  Everything else is
counted (``rejected``, by reason) and dropped; no value can end the recorder.

Nothing lost without a word: every contract message carries ``seq`` (per publisher, from
0, +1 a message); the recorder counts the missing numbers per channel (``lost``) and, per
robot, the longest stretch of the run without a pose (``longest_hole_s``, by the poses'
own stamps, from the run's start to the run's stop order, the end of the recording or the
robot agent's end, whichever came first: after the stop no robot is due to send a pose).
At the end it writes them to the MCAP (metadata record ``fleet_recorder``,
``record.RECORDER_STATS``) and to its stats JSON.

When a sim_robot ends (its liveliness token goes) and its last pose shows it moving,
the recorder writes a final at-rest pose (v = w = 0, the last pose's instant and place),
so a killed simulated robot (which ends with its process) is not recorded as driving.  Not
for a rover: it outlives its bridge, so nothing is claimed of it after its last pose; the
report reads the gap as no data (``report.pose_gaps``).

`fleet up`'s records of agents' deaths and restarts (``<ns>/_run/agents``,
``messages.AgentEvent``, of this run) are written on ``/<ns>/_run/agents``.

Poses and formation records (20 robots at 50 Hz: 2,000 a second) wait in Zenoh's own FIFO
(``FifoChannel``, ``FIFO_DEPTH`` per subscription, no Python callback per message) until the main loop
reads them every ``DRAIN_S``; the rare rest (formation changes, agents' records) comes by callback
into a queue.  The main loop writes, adds the Foxglove scene (``/fleet/scene``,
``/fleet/tf``, fleet.foxglove) every ``SCENE_S`` and flushes the MCAP every ``FLUSH_S`` so
a SIGKILLed recorder still leaves a file that ``record.read`` reads (``fleet repair`` makes
it readable by every MCAP reader).  On SIGINT/SIGTERM (``Runtime.session``) it undeclares
its token and subscribers, then drains the queue and finishes the file.
"""

from __future__ import annotations

import collections
import contextlib
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import orjson
import zenoh

from fleet import formation, messages, reconfig, record, transport
from fleet.agents.common import ROBOT_KIND, AgentConfig, ExitStep, Runtime, cli
from fleet.foxglove import SceneState

FLUSH_S = 0.25
SCENE_S = 0.1  # Foxglove scene (fleet.foxglove) at 10 Hz beside the contract's channels
CHUNK_BYTES = 64 * 1024
DRAIN_S = 0.02  # [s] the main loop reads the FIFOs this often
# Per subscription: 8 s of 20 robots at 50 Hz, about 60 MB for both when full (a machine too busy for its loop:
# 250 MB at 32,768).  A full FIFO makes Zenoh wait in the recorder's receiving thread, so the router drops what it
# cannot hand the recorder, and the recorder counts it as lost (the seq gaps): reported, never silent.
FIFO_DEPTH = 1 << 13
TS_TRUST_S = 1.0  # [s] a router timestamp further than this from our clock is not taken as the receipt time
MAX_REASONS = 20  # distinct rejection reasons kept (the rest counted under "other")


@dataclass
class Channel:
    """What arrived on one key: ``received`` (recorded), ``lost`` (missing seq numbers), ``restarts``
    (a seq that went back: a restarted publisher or a reordering), ``no_seq`` (messages without one)."""

    received: int = 0
    lost: int = 0
    restarts: int = 0
    no_seq: int = 0
    last_seq: int | None = None

    def seq(self, s: int | None) -> None:
        if s is None:
            self.no_seq += 1
            return
        if self.last_seq is not None:
            if s > self.last_seq:
                self.lost += s - self.last_seq - 1
            else:
                self.restarts += 1
        self.last_seq = s

    def figures(self) -> dict[str, int]:
        return {"received": self.received, "lost": self.lost, "restarts": self.restarts, "no_seq": self.no_seq}


@dataclass
class Robot:
    """One robot's pose stream by its stamps [s since the epoch]: the longest hole and where it began."""

    last_stamp: float | None = None
    last: messages.PoseMsg | None = None
    hole_s: float = 0.0
    hole_from: float | None = None
    ended_at: float | None = None  # the robot agent's token went
    at_rest_written: int = 0

    def pose(self, p: messages.PoseMsg, start: float) -> None:
        prev = start if self.last_stamp is None else max(start, self.last_stamp)
        if p.stamp - prev > self.hole_s:
            self.hole_s, self.hole_from = p.stamp - prev, prev
        if self.last_stamp is None or p.stamp >= self.last_stamp:
            self.last_stamp, self.last = p.stamp, p

    def close(self, end: float, start: float) -> None:
        """The stretch from the last pose to the end (the robot agent's end, when it ended first)."""
        until = end if self.ended_at is None else min(end, self.ended_at)
        prev = start if self.last_stamp is None else max(start, self.last_stamp)
        if until - prev > self.hole_s:
            self.hole_s, self.hole_from = until - prev, prev

    def figures(self, start: float) -> dict[str, Any]:
        return {
            "longest_hole_s": round(self.hole_s, 4),
            "hole_from_t": None if self.hole_from is None else round(self.hole_from - start, 4),
            "agent_ended_t": None if self.ended_at is None else round(self.ended_at - start, 4),
            "at_rest_written": self.at_rest_written,
        }


class Books:
    """The recorder's counts: per channel, per robot, and what it rejected (by reason)."""

    def __init__(self) -> None:
        self.channels: dict[str, Channel] = {}
        self.robots: dict[str, Robot] = {}
        self.rejected: dict[str, int] = {}

    def reject(self, why: str) -> None:
        if why not in self.rejected and len(self.rejected) >= MAX_REASONS:
            why = "other"
        self.rejected[why] = self.rejected.get(why, 0) + 1

    def metadata(self, start: float, end: float, stale_after: float, stopped: float | None = None) -> dict[str, str]:
        """The figures, the robots' stretches without a pose closed at ``end`` or at the run's stop order
        (``stopped``, when it came) [s since the epoch]."""
        # The stretches end at the stop order: the robots stop on it and their agents then take their time to
        # exit (0.7 s for 43 at once on two cores), which was no hole in any pose stream.
        until = end if stopped is None else min(end, stopped)
        for r in self.robots.values():
            r.close(until, start)
        chans = {"/" + k: c.figures() for k, c in sorted(self.channels.items())}
        robots = {n: r.figures(start) for n, r in sorted(self.robots.items())}
        return {
            "lost_total": orjson.dumps(sum(c.lost for c in self.channels.values())).decode(),
            "rejected_total": orjson.dumps(sum(self.rejected.values())).decode(),
            "rejected": orjson.dumps(self.rejected).decode(),
            "channels": orjson.dumps(chans).decode(),
            "robots": orjson.dumps(robots).decode(),
            "stale_after_s": orjson.dumps(stale_after).decode(),
            "duration_s": orjson.dumps(round(end - start, 4)).decode(),
        }


def receipt_ns(ts: Any, now_ns: int) -> int:
    """[ns since the Unix epoch] a sample's receipt: its router timestamp (NTP64: seconds << 32 | fraction) when
    within ``TS_TRUST_S`` of ``now_ns`` (when the loop read it), else ``now_ns``."""
    if ts is not None:
        with contextlib.suppress(Exception):
            v = ts.get_time_as_ntp64()
            t_ns = (v >> 32) * 1_000_000_000 + (((v & 0xFFFFFFFF) * 1_000_000_000) >> 32)
            if abs(t_ns - now_ns) <= TS_TRUST_S * 1e9:
                return int(t_ns)
    return now_ns


def main(cfg: AgentConfig) -> int:
    sc, clock = cfg.scenario, cfg.clock
    rt = Runtime(cfg)
    keys = rt.keys
    assert cfg.out is not None
    cfg.out.mkdir(parents=True, exist_ok=True)
    path = cfg.out / "run.mcap"
    inbox: collections.deque[tuple[str, bytes, int]] = collections.deque()
    leaders = {r.name: r.leader for r in sc.robots}
    # Per follower, every robot above it in any tree the run has had (the scenario's and each change's): a
    # record names its leader, or the robot its slot is placed on (the root in root mode, one above a lost
    # leader when reattached), so any of them is the contract.
    above: dict[str, set[str]] = {n: set() for n in leaders}
    change_key = reconfig.change_key(keys.ns)
    agents_key = f"{keys.ns}/{messages.AGENTS_TOPIC}"  # fleet up's records of deaths and restarts (supervisor only)
    versions: set[int] = set()  # the formation changes recorded (each version once; fleet up repeats them)

    def learn(tree: dict[str, str | None]) -> None:
        for n in tree:
            up = tree[n]
            while up is not None and up not in above[n] and len(above[n]) < len(tree):
                above[n].add(up)
                up = tree[up]

    learn(leaders)
    robot_kind = {r.name: ROBOT_KIND[sc.backend_of(r.name)] for r in sc.robots}
    ended: collections.deque[tuple[str, float]] = collections.deque()  # (robot, when) its robot agent's token went
    lock = threading.Lock()

    fifos: list[Any] = []  # the pose and formation subscriptions' handlers

    def on_msg(sample) -> None:  # tiny: stamp and queue
        inbox.append((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

    alive = transport.AliveWatch(keys)

    def on_alive(sample) -> None:
        with contextlib.suppress(Exception):
            alive(sample)
            robot, _ = keys.split(str(sample.key_expr))
            kind = str(sample.key_expr).rsplit("/", 1)[-1]
            if robot_kind.get(robot) == kind:
                with lock:
                    ended.append((robot, time.time() if sample.kind == zenoh.SampleKind.DELETE else -1.0))
            rt.wake.set()

    books = Books()
    written = 0
    state: dict[str, Any] = {"start": None, "meta_written": False}
    with rt.session("for the recorder") as s:
        # The subscriptions take every sample the publishers' congestion control lets through (docs/zenoh.md).
        for key in (keys.all_pose, keys.all_formation):
            sub = s.declare_subscriber(key, zenoh.handlers.FifoChannel(FIFO_DEPTH))
            rt.undeclare_at_exit(sub)
            fifos.append(sub.handler)  # readable after the undeclare, to its last sample
        rt.undeclare_at_exit(s.declare_subscriber(change_key, on_msg))
        rt.undeclare_at_exit(s.declare_subscriber(agents_key, on_msg))
        rt.undeclare_at_exit(s.liveliness().declare_subscriber(keys.all_alive, on_alive, history=True))
        w: record.McapWriter | None = None

        def figures() -> dict[str, Any]:
            d: dict[str, Any] = {"written": written, "path": str(path)}
            start = state["start"]
            if start is not None:
                d["channels"] = {"/" + k: c.figures() for k, c in sorted(books.channels.items())}
                d["robots"] = {n: r.figures(start) for n, r in sorted(books.robots.items())}
                d["lost_total"] = sum(c.lost for c in books.channels.values())
            d["rejected"] = dict(books.rejected)
            d["rejected_total"] = sum(books.rejected.values())
            return d

        rt.stats_at_exit(figures)
        rt.declare_token(s)
        start = rt.wait_start()
        if start is None:
            return 0
        state["start"] = start
        state["run_id"] = rt.run_id
        for r in sc.robots:
            books.robots[r.name] = Robot()
        meta = {
            "source": "fleet up",
            "scenario": sc.name,
            "scenario_path": cfg.scenario_path,
            "start_ns": str(round(start * 1e9)),
            "namespace": sc.fleet.namespace,
            "control_rate_hz": repr(sc.fleet.control_rate_hz),
            "latency_compensation": str(sc.fleet.latency_compensation).lower(),
        }
        with contextlib.suppress(OSError):
            meta["scenario_yaml"] = Path(cfg.scenario_path).read_text(encoding="utf-8")
        last_log: dict[str, int] = {}
        w = record.McapWriter(path, namespace=sc.fleet.namespace, metadata=meta, chunk_size=CHUNK_BYTES)
        scene = SceneState()

        def accept(key: str, data: bytes, log_ns: int) -> tuple[str, str, Any, int | None] | None:
            """(robot, kind, decoded, seq) of a message the contract allows, else None (counted).  The
            decoders (``fleet.messages``) check types, finiteness and the bounds a robot can mean."""
            robot, kind = keys.split(key)
            if key == change_key:
                return change(data, log_ns)
            if key == agents_key:
                try:
                    e = messages.decode_agent_event(data)
                except (messages.MessageError, OverflowError, TypeError, ValueError) as err:
                    books.reject(f"agent record: {str(err)[:60]}")
                    return None
                if state.get("run_id") and e.run_id != state["run_id"]:
                    books.reject("agent record: of another run")
                    return None
                return transport.RUN, "agents", e, None
            if robot not in leaders or key not in (keys.pose(robot), keys.formation(robot)):
                books.reject(f"{kind or 'key'}: not a contract channel of this scenario")
                return None
            try:
                if kind == "pose":
                    p = messages.decode_pose(data)
                    if messages.stamp_in_future(p.stamp, log_ns * 1e-9):
                        books.reject("pose: stamped in the future")
                        return None
                    return robot, kind, p, p.seq
                f, fseq = messages.decode_formation_seq(data)
                if leaders[robot] is None:
                    books.reject("formation: from a robot that follows no one")
                    return None
                if f.leader not in above[robot]:
                    books.reject("formation: names a robot that is not above it")
                    return None
                return robot, kind, f, fseq
            except (messages.MessageError, OverflowError, TypeError, ValueError) as e:
                why = "not JSON" if str(e).startswith("not JSON") else str(e)[:60]
                books.reject(f"{kind}: {why}")
                return None

        def change(data: bytes, log_ns: int) -> tuple[str, str, Any, int | None] | None:
            """A formation change of this run that is a formation of the scenario, the first time its version
            is heard (else counted, or a repeat, dropped)."""
            try:
                c = messages.decode_formation_change(data)
                if state.get("run_id") and c.run_id != state["run_id"]:
                    books.reject("formation change: of another run")
                    return None
                tree = reconfig.tree_of(c)
                reconfig.check(sc.tree, tree)
            except (messages.MessageError, formation.FormationError, OverflowError, TypeError, ValueError) as e:
                books.reject(f"formation change: {str(e)[:60]}")
                return None
            if c.version in versions:
                return None  # a repeat for late joiners
            versions.add(c.version)
            learn(reconfig.leaders_of(tree))
            return transport.RUN, "formation", c, None

        def write(key: str, data: bytes, log_ns: int) -> None:
            """Check, count and write one message (log_time kept non-decreasing per channel)."""
            nonlocal written
            got = accept(key, data, log_ns)
            if got is None:
                return
            robot, kind, msg, seq = got
            if robot == transport.RUN:  # a formation change or an agent record: its own channel, no seq
                assert w is not None
                (w.agent_event if kind == "agents" else w.change)(data, max(log_ns, last_log.get(key, 0)))
                last_log[key] = max(log_ns, last_log.get(key, 0))
                written += 1
                return
            ch = books.channels.get(key)
            if ch is None:
                ch = books.channels[key] = Channel()
            ch.received += 1
            ch.seq(seq)
            log_ns = max(log_ns, last_log.get(key, 0))
            last_log[key] = log_ns
            assert w is not None
            w.write(robot, kind, data, log_ns)
            written += 1
            with contextlib.suppress(Exception):  # the live scene is a view: no value of it may end the recorder
                if kind == "pose":
                    books.robots[robot].pose(msg, start)
                    scene.pose(robot, {"x": msg.x, "y": msg.y, "theta": msg.theta})
                else:
                    scene.formation(robot, {"leader": msg.leader, "lx_d": msg.lx_d, "ly_d": msg.ly_d})

        def at_rest() -> None:
            """A final at-rest pose for each robot whose robot agent ended while its last pose showed it moving."""
            nonlocal written
            with lock:
                evts = list(ended)
                ended.clear()
            for robot, when in evts:
                r = books.robots.get(robot)
                if r is None:
                    continue
                if when < 0:  # the agent is back (its poses' absence still counts as a hole)
                    r.ended_at = None
                    continue
                r.ended_at = when
                p = r.last
                if p is None or (p.v == 0.0 and p.w == 0.0):
                    continue
                if robot_kind.get(robot) != "sim_robot":
                    # a rover outlives its bridge (it drives on until its own failsafe): its last pose stays the
                    # last thing known, and the gap after it is no data (report.pose_gaps), not a rover at rest
                    continue
                data = messages.encode_pose_stamped(p.t, p.x, p.y, p.theta, 0.0, 0.0, round(p.stamp * 1e9))
                key = keys.pose(robot)
                log_ns = max(time.time_ns(), last_log.get(key, 0))
                last_log[key] = log_ns
                assert w is not None
                w.write(robot, "pose", data, log_ns)
                r.last = p._replace(v=0.0, w=0.0)
                r.at_rest_written += 1
                written += 1

        def drain() -> None:
            while inbox:
                key, data, log_ns = inbox.popleft()
                try:
                    write(key, data, log_ns)
                except Exception as e:  # never die on a value: count it and go on
                    books.reject(f"unwritable: {type(e).__name__}")
            now_ns = time.time_ns()
            for h in fifos:
                for _ in range(FIFO_DEPTH):  # at most what it held: a flood cannot keep the loop here
                    try:
                        smp = h.try_recv()
                    except zenoh.ZError:  # empty and closed (undeclared at exit)
                        break
                    if smp is None:
                        break
                    try:
                        write(str(smp.key_expr), smp.payload.to_bytes(), receipt_ns(smp.timestamp, now_ns))
                    except Exception as e:  # never die on a value: count it and go on
                        books.reject(f"unwritable: {type(e).__name__}")
            at_rest()

        def finish() -> None:  # after the subscribers are gone: what arrived before, the figures, then the file's end
            drain()
            assert w is not None
            with contextlib.suppress(Exception):
                figures = books.metadata(start, time.time(), sc.fleet.stale_after, rt.stopped_wall)
                w.write_metadata(record.RECORDER_STATS, figures)
            w.close()

        rt.on_exit(ExitStep.CLOSE, finish)
        next_flush = clock.now() + FLUSH_S
        next_scene = clock.now()
        while rt.check():
            rt.wake.wait(DRAIN_S)
            rt.wake.clear()
            drain()
            if clock.now() >= next_scene:
                t_ns = max(time.time_ns(), last_log.get("_scene", 0))
                try:
                    built = scene.build(t_ns)
                except Exception:  # a view: a value it cannot draw is skipped
                    built, scene = None, SceneState()
                if built is not None:
                    w.foxglove(t_ns, *built)
                    last_log["_scene"] = t_ns
                next_scene = clock.now() + SCENE_S
            if clock.now() >= next_flush:
                w.flush()
                next_flush = clock.now() + FLUSH_S
        return 0


if __name__ == "__main__":
    sys.exit(cli("recorder"))
