"""The agents' ticks without Zenoh: follower step (failsafes, eq. (1), latency compensation),
the sim robot's command timeout, the pose message, and a lockstep fleet on a FakeClock."""

from __future__ import annotations

import math

import orjson
import pytest

from fleet import build, formation, messages, scenario, sim
from fleet.clock import FakeClock
from fleet.control import Limits
from fleet.follower import LEADER_LOST, OK, STALE_POSE, UPSTREAM_LOST, FollowerCore, LeaderCore, extrapolate
from fleet.messages import PoseMsg
from fleet.model import relative_coordinates, unicycle_step
from fleet.robot import SimRobotCore

CHAIN5 = scenario.load(scenario.Path(__file__).resolve().parent.parent / "configs" / "chain5.yaml")


def _core(sc=CHAIN5, name="f1", start=0.0, period=0.02, comp=True) -> FollowerCore:
    r = sc.robot(name)
    c = sc.control_of(name)
    return FollowerCore(
        build.build_law(c), build.build_limits(c), build.build_offset(r.offset), start, period, 0.5, comp
    )


def _pose(x, y, th, v=0.0, w=0.0, stamp=0.0) -> PoseMsg:
    return PoseMsg(stamp, x, y, th, v, w, stamp)


# --------------------------------------------------------------------------- follower step


def test_step_ok_uses_eq1_and_the_law():
    core = _core(comp=False)
    lead, own = _pose(0.0, 0.0, 0.3, 0.2, 0.05, 1.0), _pose(-1.0, -1.2, 0.1, 0.1, 0.0, 1.0)
    tk = core.step(1.0, lead, own)
    assert tk.state == OK
    rel = relative_coordinates(0.0, 0.0, 0.3, -1.0, -1.2, 0.1)
    off = build.build_offset(CHAIN5.robot("f1").offset).at(1.0)
    cmd = build.build_law(CHAIN5.control).command(rel.lx, rel.ly, rel.e_theta, 0.2, 0.05, off)
    v, w = build.build_limits(CHAIN5.control).apply(cmd.v, cmd.w, 0.0, 0.0, 0.02)
    assert (tk.v, tk.w) == (v, w)
    rec = tk.record
    assert rec is not None
    assert rec.lx == rel.lx and rec.ly == rel.ly and rec.v_cmd == v and rec.w_cmd == w
    assert (rec.v_law, rec.w_law) == (cmd.v, cmd.w)
    assert rec.dist == pytest.approx(math.hypot(off.lx_d - rel.lx, off.ly_d - rel.ly))


def test_stale_leader_pose_stops_and_resumes():
    core = _core()
    own = _pose(-1.0, -1.0, 0.0, stamp=10.0)
    old = _pose(0.0, 0.0, 0.0, 0.2, 0.0, stamp=9.4)  # 0.6 s old > stale_after 0.5 s
    tk = core.step(10.0, old, own)
    assert tk.state == LEADER_LOST and (tk.v, tk.w) == (0.0, 0.0)
    assert tk.record is not None and (tk.record.v_cmd, tk.record.w_cmd) == (0.0, 0.0)
    tk = core.step(10.02, _pose(0.0, 0.0, 0.0, 0.2, 0.0, stamp=10.0), own._replace(stamp=10.0))
    assert tk.state == OK and tk.v != 0.0


def test_leader_liveliness_gone_stops_even_with_a_fresh_pose():
    core = _core()
    tk = core.step(5.0, _pose(0, 0, 0, 0.2, 0, 5.0), _pose(-1, -1, 0, 0.2, 0, 5.0), leader_alive=False)
    assert tk.state == LEADER_LOST and (tk.v, tk.w) == (0.0, 0.0)


def test_upstream_failsafe_stops_the_subtree():
    core = _core()
    tk = core.step(5.0, _pose(0, 0, 0, 0.0, 0, 5.0), _pose(-1, -1, 0, 0.2, 0, 5.0), upstream_ok=False)
    assert tk.state == UPSTREAM_LOST and (tk.v, tk.w) == (0.0, 0.0)


def test_stale_own_pose_stops():
    core = _core()
    tk = core.step(5.0, _pose(0, 0, 0, 0.2, 0, 5.0), _pose(-1, -1, 0, 0.2, 0, 4.0))
    assert tk.state == STALE_POSE and (tk.v, tk.w) == (0.0, 0.0)
    assert core.step(5.0, _pose(0, 0, 0, 0.2, 0, 5.0), None).state == STALE_POSE


def test_no_leader_pose_yet_gives_no_record():
    tk = _core().step(5.0, None, _pose(-1, -1, 0, 0, 0, 5.0))
    assert tk.record is None and (tk.v, tk.w) == (0.0, 0.0)


def test_extrapolate_moves_along_the_unicycle_arc():
    p = _pose(1.0, 2.0, 0.5, 0.3, 0.2, stamp=100.0)
    assert extrapolate(p, 100.07) == tuple(unicycle_step(1.0, 2.0, 0.5, 0.3, 0.2, 100.07 - 100.0))
    assert extrapolate(p, 99.0) == (1.0, 2.0, 0.5)


def test_latency_compensation_switch():
    lead = _pose(0.0, 0.0, 0.0, 0.5, 0.3, stamp=1.0)
    own = _pose(-1.0, -1.0, 0.0, 0.5, 0.0, stamp=1.0)
    on, off = _core(comp=True), _core(comp=False)
    a, b = on.step(1.05, lead, own), off.step(1.05, lead, own)
    xl, yl, thl = extrapolate(lead, 1.05)
    xf, yf, thf = extrapolate(own, 1.05)
    assert a.record.lx == relative_coordinates(xl, yl, thl, xf, yf, thf).lx
    assert b.record.lx == relative_coordinates(0.0, 0.0, 0.0, -1.0, -1.0, 0.0).lx
    assert a.record.lx != b.record.lx


def test_rate_limits_apply_relative_to_the_previous_command():
    core = _core()
    core.limits = Limits(v_max=1.2, w_max=5.0, a_max=1.0)
    tk = core.step(1.0, _pose(0, 0, 0, 0.2, 0, 1.0), _pose(-3.0, -1.0, 0, 0, 0, 1.0))
    assert tk.v == pytest.approx(1.0 * 0.02)


# --------------------------------------------------------------------------- sim robot tick


def test_robot_stops_exactly_at_the_command_timeout():
    r = SimRobotCore(0.0, 0.0, 0.0, t=0.0, cmd_timeout=0.5)
    r.command(0.0, 1.0, 0.0)
    r.advance(2.0)
    assert (r.v, r.w) == (0.0, 0.0) and r.x == pytest.approx(0.5) and r.timed_out == 1


def test_robot_integrates_exactly_between_commands():
    r = SimRobotCore(0.0, 0.0, 0.0, t=0.0, cmd_timeout=10.0)
    r.command(0.0, 0.4, 0.2)
    r.command(0.3, 0.1, -0.5)
    r.advance(0.7)
    p = unicycle_step(0.0, 0.0, 0.0, 0.4, 0.2, 0.3)
    p = unicycle_step(*p, 0.1, -0.5, 0.4)
    assert (r.x, r.y, r.theta) == pytest.approx(tuple(p), abs=1e-12)


def test_robot_halt_ignores_later_commands():
    r = SimRobotCore(0.0, 0.0, 0.0, t=0.0)
    r.command(0.0, 1.0, 0.0)
    r.halt(0.1)
    r.command(0.2, 1.0, 1.0)
    assert (r.v, r.w) == (0.0, 0.0) and r.halted


def test_pose_message_round_trip_keeps_contract_fields_and_stamp():
    data = messages.encode_pose_stamped(1.25, 1.0, -2.0, 0.5, 0.2, -0.1, 1_700_000_001_250_000_000)
    d = orjson.loads(data)
    assert set(messages.POSE_FIELDS) | {"stamp_ns", "v_schema"} == set(d)
    p = messages.decode_pose(data)
    assert p[:6] == (1.25, 1.0, -2.0, 0.5, 0.2, -0.1) and p.stamp == pytest.approx(1_700_000_001.25)


# --------------------------------------------------------------------------- lockstep fleet


class _Sink:
    def __init__(self):
        self.dist: dict[str, list[tuple[float, float]]] = {}

    def pose(self, *a):
        pass

    def formation(self, robot, rec):
        self.dist.setdefault(robot, []).append((rec.t, rec.dist))


def _lockstep(sc, rate_hz: float, duration: float, latency: float = 0.0, comp: bool = True):
    """Every agent's tick on one FakeClock, leaders first: a robot publishes its pose right after each command
    (as sim_robot does).  With ``latency`` > 0 every pose a follower gets is stamped ``latency`` s before the tick
    and holds the robot's pose at that stamp on its current arc (a pure, known transport delay)."""
    clock = FakeClock(1000.0)
    start, period = clock.now(), 1.0 / rate_hz
    init = build.initial_poses(sc)
    robots = {n: SimRobotCore(*init[n], t=start) for n in init}
    ctl = {}
    for r in sc.robots:
        if r.leader is None:
            ctl[r.name] = LeaderCore(build.build_motion(r.motion), start)
        else:
            ctl[r.name] = _core(sc, r.name, start, period, comp)
    dist: dict[str, list[tuple[float, float]]] = {}
    for k in range(round(duration / period) + 1):
        clock.sleep_until(start + k * period)
        now = clock.now()
        seen: dict[str, PoseMsg] = {}

        def delayed(rb: SimRobotCore, now: float = now) -> PoseMsg:
            x, y, th = unicycle_step(rb.x, rb.y, rb.theta, rb.v, rb.w, -latency) if latency else (rb.x, rb.y, rb.theta)
            return PoseMsg(now - latency - start, x, y, th, rb.v, rb.w, now - latency)

        for name in formation.order(sc.leaders):
            r = sc.robot(name)
            rb = robots[name]
            rb.advance(now)
            own = delayed(rb)
            if r.leader is None:
                v, w = ctl[name].step(now)
            else:
                tk = ctl[name].step(now, seen[r.leader], own)
                v, w = tk.v, tk.w
                dist.setdefault(name, []).append((tk.record.t, tk.record.dist))
            rb.command(now, v, w)
            seen[name] = delayed(rb)
    return dist


def test_lockstep_agents_at_the_sim_step_reproduce_fleet_sim():
    """The agents' code at the scenario's step, leaders first, gives fleet sim's formation errors."""
    dur = 15.0
    sink = _Sink()
    sim.Simulator(CHAIN5).run(duration=dur, sink=sink)
    got = _lockstep(CHAIN5, 1.0 / CHAIN5.step, dur)
    for name, rows in sink.dist.items():
        assert [d for _, d in got[name]] == pytest.approx([d for _, d in rows], abs=1e-9)


def test_latency_compensation_removes_a_constant_pose_delay():
    dur = 10.0
    ref = _lockstep(CHAIN5, 50.0, dur)
    comp = _lockstep(CHAIN5, 50.0, dur, latency=0.015, comp=True)
    raw = _lockstep(CHAIN5, 50.0, dur, latency=0.015, comp=False)
    for name in ref:
        a = [d for _, d in ref[name]]
        assert [d for _, d in comp[name]] == pytest.approx(a, abs=1e-6)
        assert max(abs(x - y) for x, y in zip(a, (d for _, d in raw[name]), strict=True)) > 1e-4


def test_fleet_section_defaults_and_errors():
    sc = scenario.parse("robots: [{name: a}]\n")
    assert sc.fleet.control_rate_hz == 50.0 and sc.fleet.stale_after == 0.5 and sc.fleet.latency_compensation
    with pytest.raises(scenario.ScenarioError, match=r":2: fleet.rate: unknown key"):
        scenario.parse("robots: [{name: a}]\nfleet: {rate: 5}\n")
    with pytest.raises(scenario.ScenarioError, match=r"fleet.namespace"):
        scenario.parse("robots: [{name: a}]\nfleet: {namespace: 'a b'}\n")


# --------------------------------------------------------------------------- the agents' exit, and the follower's helpers


def test_exit_steps_run_in_the_fixed_order_whatever_the_registration_order():
    from fleet.agents.common import ExitStep, ExitSteps

    done: list[str] = []
    ex = ExitSteps()
    ex.add(ExitStep.STATS, lambda: done.append("stats"))
    ex.add(ExitStep.UNDECLARE, lambda: done.append("run subscribers"))
    ex.add(ExitStep.UNDECLARE, lambda: done.append("subscriber"))
    ex.add(ExitStep.CLOSE, lambda: done.append("close"))
    ex.add(ExitStep.UNDECLARE, lambda: done.append("token"))
    ex.add(ExitStep.FINAL_STATUS, lambda: done.append("status"))
    ex.add(ExitStep.STOP_ROBOT, lambda: done.append("zero commands"))
    ex.run()
    assert done == ["zero commands", "status", "token", "subscriber", "run subscribers", "close", "stats"]
    ex.run()  # each step runs once
    assert len(done) == 7


def test_exit_steps_all_run_when_one_fails_and_the_first_error_is_raised():
    from fleet.agents.common import ExitStep, ExitSteps

    done: list[str] = []
    ex = ExitSteps()

    def fail(what: str) -> None:
        done.append(what)
        raise RuntimeError(what)

    ex.add(ExitStep.STOP_ROBOT, lambda: fail("stop"))
    ex.add(ExitStep.FINAL_STATUS, lambda: fail("status"))
    ex.add(ExitStep.STATS, lambda: done.append("stats"))
    with pytest.raises(RuntimeError, match="stop"):
        ex.run()
    assert done == ["stop", "status", "stats"]


class _FakeSession:
    def __init__(self, log: list[str]) -> None:
        self.log = log
        self.open = True

    def declare_subscriber(self, key, handler):
        log, s = self.log, self

        class Sub:
            def undeclare(self) -> None:
                log.append(f"undeclare {key} (session {'open' if s.open else 'closed'})")

        return Sub()


@pytest.fixture
def runtime_factory(monkeypatch):
    """Runtime on a fake Zenoh session; the signal handlers and switch interval it sets are restored after."""
    import contextlib
    import faulthandler
    import signal
    import sys

    from fleet import transport
    from fleet.agents import common

    log: list[str] = []
    fail_open = []

    @contextlib.contextmanager
    def open_session(conf, what):
        if fail_open:
            raise transport.TransportError("cannot open the Zenoh session")
        s = _FakeSession(log)
        try:
            yield s
        finally:
            s.open = False
            log.append("session closed")

    monkeypatch.setattr(transport, "open_session", open_session)
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    interval = sys.getswitchinterval()

    def make() -> common.Runtime:
        cfg = common.AgentConfig("follower", CHAIN5, "chain5.yaml", "f1", conf=None, clock=FakeClock())
        return common.Runtime(cfg)

    yield make, log, fail_open
    for sig, h in saved.items():
        signal.signal(sig, h)
    sys.setswitchinterval(interval)
    faulthandler.unregister(signal.SIGUSR1)


def test_runtime_session_runs_the_exit_inside_the_session_on_an_error(runtime_factory):
    from fleet.agents.common import ExitStep

    make, log, _ = runtime_factory
    rt = make()
    with pytest.raises(ZeroDivisionError), rt.session("for a test") as s:
        rt.on_exit(ExitStep.STOP_ROBOT, lambda: log.append(f"zero commands (session {'open' if s.open else 'closed'})"))
        rt.undeclare_at_exit(s.declare_subscriber("fleet/f0/pose", None))
        _ = 1 / 0
    assert log == [
        "zero commands (session open)",
        "undeclare fleet/f0/pose (session open)",
        "undeclare fleet/_run/stop (session open)",
        "undeclare fleet/_run/start (session open)",
        "session closed",
    ]


def test_runtime_session_that_cannot_open_still_runs_what_was_registered(runtime_factory):
    from fleet import transport
    from fleet.agents.common import ExitStep

    make, log, fail_open = runtime_factory
    fail_open.append(True)
    rt = make()
    rt.on_exit(ExitStep.CLOSE, lambda: log.append("server stopped"))
    with pytest.raises(transport.TransportError), rt.session("for a test"):
        pass
    assert log == ["server stopped"]


def test_zero_commands_are_sent_three_times():
    from fleet.agents.common import ZERO_COMMANDS, zero_commands

    sent: list[bytes] = []

    class Pub:
        def put(self, data: bytes) -> None:
            sent.append(data)

    zero_commands(Pub(), FakeClock(5.0))
    assert len(sent) == ZERO_COMMANDS == 3
    assert all(messages.decode_cmd(d)[:2] == (0.0, 0.0) for d in sent)


def test_the_follower_status_carries_the_tick_and_the_schedules_figures():
    from fleet.agents.follower import status
    from fleet.schedule import FollowerSchedule

    core = _core(start=100.0)
    tk = core.step(101.0, _pose(0, 0, 0, 0.2, 0, 101.0), _pose(-1, -1, 0, 0.2, 0, 101.0))
    sched = FollowerSchedule(100.0, 0.02)
    sched.on_tick(101.0, 101.0, True, 101.0, True)
    st = messages.decode_status(messages.encode_status(status("f1", "leader", 100.0, 101.0, tk, sched)))
    assert (st.robot, st.kind, st.state, st.leader) == ("f1", "follower", OK, "leader")
    assert st.t == pytest.approx(1.0) and st.dist == pytest.approx(tk.record.dist)
    assert (st.v, st.w, st.missed, st.ticks) == (tk.v, tk.w, 0, 1)
    assert st.stamp == pytest.approx(101.0)


def test_the_stop_order_zeroes_the_command_and_keeps_the_record_as_stopped():
    from fleet.agents.follower import stopped
    from fleet.follower import STOPPED

    core = _core()
    tk = core.step(5.0, _pose(0, 0, 0, 0.2, 0, 5.0), _pose(-1, -1, 0, 0.2, 0, 5.0))
    assert tk.v != 0.0
    st = stopped(tk, core)
    assert (st.v, st.w, st.state) == (0.0, 0.0, STOPPED)
    assert st.record is not None and (st.record.v_cmd, st.record.w_cmd, st.record.state) == (0.0, 0.0, STOPPED)
    assert st.record.dist == tk.record.dist
    assert (core.v_prev, core.w_prev) == (0.0, 0.0)
