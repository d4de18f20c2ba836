"""Every message is untrusted input (issue 12): the decoders, the edge checks and the agents' cores, in-process.

One test per row of the issue's table (what was received -> what must not happen), plus the
sequence numbers, the run id and the early-SIGINT path.  The same rows against a running fleet:
tests/test_untrusted_fleet.py.
"""

from __future__ import annotations

import faulthandler
import json
import math
import os
import signal
import sys
import time
from pathlib import Path

import pytest

from fleet import messages, scenario, transport
from fleet.agents import common
from fleet.clock import FakeClock
from fleet.foxglove import SceneBuilder, SceneState
from fleet.messages import MessageError
from fleet.robot import SimRobotCore

CHAIN5 = scenario.load(Path(__file__).resolve().parent.parent / "configs" / "chain5.yaml")
NOW = 1_700_000_000.0


class _Payload:
    def __init__(self, data: bytes) -> None:
        self.data = data

    def to_bytes(self) -> bytes:
        return self.data


class _Sample:
    def __init__(self, data: bytes, key: str = "fleet/leader/status") -> None:
        self.payload = _Payload(data)
        self.key_expr = key


def _j(d: object) -> bytes:
    return json.dumps(d).encode()


@pytest.fixture
def runtime():
    """A Runtime (kind follower, robot f1) on a FakeClock; the handlers it installs are restored after."""
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    interval = sys.getswitchinterval()
    made: list[common.Runtime] = []

    def make(start_at: float | None = None, run_id: str | None = None) -> common.Runtime:
        cfg = common.AgentConfig(
            "follower", CHAIN5, "chain5.yaml", "f1", conf=None, clock=FakeClock(NOW), start_at=start_at, run_id=run_id
        )
        rt = common.Runtime(cfg)
        made.append(rt)
        return rt

    yield make
    for sig, h in saved.items():
        signal.signal(sig, h)
    sys.setswitchinterval(interval)
    faulthandler.unregister(signal.SIGUSR1)
    common._EARLY.clear()


def _start(rt: common.Runtime, run_id: str) -> None:
    rt._start(_Sample(messages.encode_run_start(round(NOW * 1e9), 10.0, run_id), "fleet/_run/start"))
    assert rt.wait_start() == pytest.approx(NOW)


# --------------------------------------------------------------------------- row 1: fleet/_run/stop


def test_row_stop_any_payload_does_not_stop_the_run(runtime):
    rt = runtime()
    _start(rt, "ab12")
    bad = [b"x", b"", b"null", b"[1]", _j({"at_ns": "x"}), _j({"at_ns": 1}), _j({"at_ns": -1, "run_id": "ab12"})]
    bad += [_j({"at_ns": round(NOW * 1e9), "run_id": "cd34"}), _j({"at_ns": round(NOW * 1e9), "run_id": "AB12"})]
    bad += [_j({"at_ns": round((NOW + 60) * 1e9), "run_id": "ab12"})]  # stamped a minute in the future
    for data in bad:
        rt._on_stop(_Sample(data, "fleet/_run/stop"))
        assert not rt.run_stopped, data
    assert rt.bad_run == len(bad) and rt.rejects.count >= len(bad)
    rt._on_stop(_Sample(messages.encode_run_stop(round(NOW * 1e9), "ab12"), "fleet/_run/stop"))
    assert rt.run_stopped  # the run's own stop is obeyed


def test_stop_before_the_start_counts_only_for_the_announced_run(runtime):
    rt = runtime()
    rt._on_stop(_Sample(messages.encode_run_stop(round(NOW * 1e9), "ab12"), "fleet/_run/stop"))
    assert not rt.run_stopped  # no run yet
    rt._start(_Sample(messages.encode_run_start(round((NOW + 1) * 1e9), 10.0, "ab12"), "fleet/_run/start"))
    rt._on_stop(_Sample(messages.encode_run_stop(round(NOW * 1e9), "ab12"), "fleet/_run/stop"))
    assert rt.run_stopped


def test_hand_started_agent_stop_rules(runtime):
    # with --run-id: only that run's stops
    rt = runtime(start_at=NOW - 5, run_id="ab12")
    rt._on_stop(_Sample(messages.encode_run_stop(round(NOW * 1e9), "cd34"), "fleet/_run/stop"))
    assert not rt.run_stopped
    rt._on_stop(_Sample(messages.encode_run_stop(round(NOW * 1e9), "ab12"), "fleet/_run/stop"))
    assert rt.run_stopped
    # without: a well-formed stop of any run, sent after --start-at
    rt = runtime(start_at=NOW - 5)
    rt._on_stop(_Sample(messages.encode_run_stop(round((NOW - 60) * 1e9), "cd34"), "fleet/_run/stop"))
    assert not rt.run_stopped
    rt._on_stop(_Sample(b"x", "fleet/_run/stop"))
    assert not rt.run_stopped
    rt._on_stop(_Sample(messages.encode_run_stop(round(NOW * 1e9), "cd34"), "fleet/_run/stop"))
    assert rt.run_stopped


def test_run_id_round_trip_and_form():
    rid = messages.new_run_id()
    assert messages.RUN_ID.fullmatch(rid)
    st = messages.decode_run_start(messages.encode_run_start(5, 10.0, rid))
    assert st == (5, 10.0, rid)
    assert messages.decode_run_stop(messages.encode_run_stop(7, rid)) == (7, rid)
    assert messages.decode_run_start(messages.encode_run_start(5, 10.0)).run_id == ""  # an old sender's start
    for bad in (messages.encode_run_stop(7), _j({"at_ns": 7, "run_id": 5}), _j({"at_ns": 7, "run_id": "x" * 65})):
        with pytest.raises(MessageError):
            messages.decode_run_stop(bad)
    for d in (0.0, -1.0, 1e308):
        with pytest.raises(MessageError):
            messages.decode_run_start(_j({"start_ns": 5, "duration": d, "run_id": rid}))


# --------------------------------------------------------------------------- rows 2-4: cmd_vel


def _core() -> SimRobotCore:
    lim = CHAIN5.control.limits
    return SimRobotCore(0.0, 0.0, 0.0, t=NOW, v_max=lim.v_max, v_min=lim.v_min, w_max=lim.w_max)


def test_row_cmd_nan_strings_rejected_and_nan_ignored():
    with pytest.raises(MessageError):
        messages.decode_cmd(_j({"v": "nan", "w": "nan", "stamp_ns": 1}))
    with pytest.raises(MessageError):
        messages.decode_cmd(b'{"v": NaN, "w": NaN, "stamp_ns": 1}')
    core = _core()
    assert not core.command(NOW, math.nan, 0.0) and not core.command(NOW, 0.1, math.inf)
    core.advance(NOW + 1.0)
    assert (core.x, core.y, core.theta, core.v, core.w) == (0.0, 0.0, 0.0, 0.0, 0.0)
    assert core.ignored == 2


def test_row_cmd_huge_rejected_and_fast_clamped():
    for v, w in ((1e308, 1e308), (101.0, 0.0), (0.0, -101.0)):
        with pytest.raises(MessageError):
            messages.decode_cmd(_j({"v": v, "w": w, "stamp_ns": 1}))
    with pytest.raises(MessageError):
        messages.decode_cmd(_j({"v": 10**400, "w": 0, "stamp_ns": 1}))  # a huge integer: not JSON orjson reads
    cmd = messages.decode_cmd(_j({"v": 5, "w": 3, "stamp_ns": 1}))  # in range for a message ...
    core = _core()
    core.command(NOW, cmd.v, cmd.w)
    assert (core.v, core.w) == (1.2, 3.0)  # ... clamped to chain5's v_max 1.2 m/s (w_max 5)
    core.command(NOW, -5.0, -9.0)
    assert (core.v, core.w) == (-1.2, -5.0)
    core.advance(NOW + 0.4)
    assert math.hypot(core.x, core.y) <= 1.2 * 0.4 + 1e-9
    assert core.clamped == 2


def test_clamp_respects_v_min():
    core = SimRobotCore(0.0, 0.0, 0.0, t=NOW, v_max=1.0, v_min=0.0, w_max=2.0)
    core.command(NOW, -1.0, 0.0)
    assert core.v == 0.0


def test_row_cmd_bad_src_stamp_rejected():
    for src in ("oops", -1, 1.5, 2**64, True):
        with pytest.raises(MessageError):
            messages.decode_cmd(_j({"v": 0.1, "w": 0.0, "stamp_ns": 1, "src_stamp_ns": src}))


# --------------------------------------------------------------------------- rows 5-6: status


def test_row_status_list_on_a_leader_status_key():
    from fleet.agents.follower import upstream_ok

    lstatus = transport.Latest(messages.decode_status, lambda: NOW)
    for data in (b"[1]", b"null", b"1", b'"ok"', b"\xff\xfe", _j({"robot": 1, "kind": "leader", "state": "ok"})):
        lstatus(_Sample(data))
    assert lstatus.value is None and lstatus.bad == 6
    assert upstream_ok(lstatus, NOW, 1.0) is False


def test_row_status_bad_field_is_dropped_by_fleet_up():
    from fleet.up import Status

    st = Status(transport.Keys("fleet"))
    for d in ({"dist": "x"}, {"robot": "f1", "kind": "follower", "state": "ok", "dist": "x"},
              {"robot": "f1", "kind": "follower", "state": "ok", "dist": 1e308},
              {"robot": "f1", "kind": "follower", "state": "ok", "missed": -3}):  # fmt: skip
        st(_Sample(_j(d), "fleet/f1/status"))
    assert st.by_robot == {} and st.bad == 4


# --------------------------------------------------------------------------- row 7: the future


def test_row_pose_stamped_in_the_future_is_not_fresh():
    lead = transport.Latest(messages.decode_pose, lambda: NOW, rejects=transport.Rejects("test"), what="k")
    ahead = messages.encode_pose_stamped(1.0, 0.0, 0.0, 0.0, 0.0, 0.0, round((NOW + 5.0) * 1e9))
    lead(_Sample(ahead))
    assert lead.value is None and lead.count == 0 and lead.bad == 1 and lead.rejects.count == 1
    skew = messages.encode_pose_stamped(1.0, 0.0, 0.0, 0.0, 0.0, 0.0, round((NOW + 0.2) * 1e9))
    lead(_Sample(skew))  # within the clock-skew tolerance
    assert lead.count == 1


def test_poses_of_neighbours_in_the_future_are_dropped():
    class _Sub:
        def __init__(self, data: bytes) -> None:
            self.data: bytes | None = data

        def try_recv(self):
            d, self.data = self.data, None
            return None if d is None else _Sample(d)

    book = transport.PoseBook(transport.Keys("fleet"), ["a", "b", "c"], lambda: NOW)
    book.subs = [
        ("a", _Sub(messages.encode_pose_stamped(1.0, 1.0, 0.0, 0.0, 0.0, 0.0, round((NOW + 9) * 1e9)))),
        ("b", _Sub(messages.encode_pose_stamped(1.0, 1e308, 0.0, 0.0, 0.0, 0.0, round(NOW * 1e9)))),
        ("c", _Sub(messages.encode_pose_stamped(1.0, 2.0, 0.0, 0.0, 0.0, 0.0, round(NOW * 1e9)))),
    ]
    book.refresh()
    assert list(book.latest) == ["c"] and book.bad == 2


def test_own_pose_read_at_the_tick_keeps_the_last_good_one_and_counts_the_bad():
    """A controller's own pose (``transport.Newest``, polled at the tick, no callback): what does not decode, is
    out of range or stamped in the future is counted and dropped, and the last good pose stays."""

    class _Sub:
        def __init__(self) -> None:
            self.data: list[bytes] = []

        def try_recv(self):
            return _Sample(self.data.pop(0)) if self.data else None

    own = transport.Newest(messages.decode_pose, lambda: NOW, transport.Rejects("test"), "fleet/f1/pose")
    assert own.poll() is None  # not declared yet: nothing
    sub = own._sub = _Sub()
    good = messages.encode_pose_stamped(1.0, 2.0, 0.0, 0.0, 0.0, 0.0, round(NOW * 1e9))
    sub.data.append(good)
    assert own.poll().x == 2.0 and own.count == 1
    for bad in (
        b"not json",
        messages.encode_pose_stamped(1.0, 1e308, 0.0, 0.0, 0.0, 0.0, round(NOW * 1e9)),
        messages.encode_pose_stamped(1.0, 3.0, 0.0, 0.0, 0.0, 0.0, round((NOW + 9) * 1e9)),
    ):
        sub.data.append(bad)
        assert own.poll().x == 2.0  # the last good pose
    assert own.bad == 3 and own.rejects.count == 3 and own.count == 1


def test_cmd_stamped_in_the_future_is_dropped_by_the_bridge_intake():
    from fleet.agents.mavlink_bridge import CommandIntake

    intake = CommandIntake(1.0, 1.0)
    ahead = messages.encode_cmd(0.5, 0.0, round((NOW + 10) * 1e9))
    assert intake.take([(NOW, ahead)]) is None and intake.bad == 1
    assert intake.take([(NOW, messages.encode_cmd(5.0, -5.0, round(NOW * 1e9)))]) == (1.0, -1.0)


# --------------------------------------------------------------------------- row 8: a pose at 1e308


def test_row_pose_huge_rejected_and_the_scene_survives():
    for k, v in (("x", 1e308), ("y", -1e7), ("theta", 1e308), ("v", 1e3), ("w", -1e3), ("t", 1e308)):
        d = {"t": 1.0, "x": 0.0, "y": 0.0, "theta": 0.0, "v": 0.0, "w": 0.0, "stamp_ns": 1, k: v}
        with pytest.raises(MessageError):
            messages.decode_pose(_j(d))
    scene = SceneState()
    assert scene.pose("a", {"x": 1.0, "y": 2.0, "theta": 0.5})
    for d in ({"x": 1e308, "y": 0.0, "theta": 0.0}, {"x": "1", "y": 0.0, "theta": 0.0}, {"x": None},
              [1], None, "x", {"x": True, "y": 0, "theta": 0}, {"x": 10**400, "y": 0, "theta": 0}):  # fmt: skip
        assert not scene.pose("b", d)
    for d in ({"leader": "a", "lx_d": 1e308, "ly_d": 0.0}, {"leader": 3, "lx_d": 0.0, "ly_d": 0.0}, [], {}):
        assert not scene.formation("b", d)
    assert scene.formation("c", {"leader": "a", "lx_d": -1.0, "ly_d": 0.5})
    built = scene.build(time.time_ns())
    assert built is not None and scene.skipped == 12


def test_scene_builder_skips_what_it_cannot_draw():
    b = SceneBuilder(["a"])
    poses = {"a": (0.0, 0.0, 0.0), "b": (1e308, 1e308, 0.0), "c": (math.nan, 0.0, 0.0), "d": ("x", 0.0, 0.0)}
    slots = {"e": ("a", math.inf, 0.0), "f": ("a", 1.0, 1.0)}
    scene, tf = b.update(1, poses, slots)  # type: ignore[arg-type]
    assert scene and tf and b.skipped == 4
    b.update(2, {"a": (1e6, -1e6, 3.0)})  # the far corner: still drawn (no overflow in the trail)


# --------------------------------------------------------------------------- the other decoders and seq


def test_status_and_robot_status_bounds():
    ok = {"robot": "f1", "kind": "follower", "state": "ok"}
    assert messages.decode_status(_j(ok)).state == "ok"
    for extra in ({"t": 1e308}, {"e_theta": 1e9}, {"v": 1e3}, {"rate_hz": -1.0}, {"ticks": 1.5}, {"robot": "x" * 2000},
                  {"stamp_ns": -5}, {"rejected": "3"}, {"seq": -1}):  # fmt: skip
        with pytest.raises(MessageError):
            messages.decode_status(_j({**ok, **extra}))
    with pytest.raises(MessageError):
        messages.decode_robot_status(_j({"robot": "r", "state": "ok", "elapsed_s": 1e308}))


def test_seq_on_every_contract_message():
    p = messages.decode_pose(messages.encode_pose_stamped(1.0, 1.0, 2.0, 0.1, 0.2, 0.0, 5, seq=7))
    assert p.seq == 7 and p[:7] == (1.0, 1.0, 2.0, 0.1, 0.2, 0.0, 5e-9)
    assert messages.decode_pose(messages.encode_pose(1.0, 1.0, 2.0, 0.1, 0.2, 0.0)).seq is None
    assert messages.decode_cmd(messages.encode_cmd(0.1, 0.0, 5, seq=0)).seq == 0
    assert messages.decode_cmd(messages.encode_cmd(0.1, 0.0, 5)).seq is None
    st = messages.ControllerStatus("f1", "follower", "ok", "leader", rejected=3, seq=9)
    back = messages.decode_status(messages.encode_status(st))
    assert (back.rejected, back.seq) == (3, 9)
    rec = messages.FormationRecord._make(
        [0.0] * len(messages.FORMATION_NUMERIC) + ["leader", "li_xiao", "ok", "", "pose"]
    )
    data = messages.encode_formation(rec, seq=4)
    assert messages.decode_formation(data) == rec  # the record's fields unchanged
    assert messages.decode_formation_seq(data) == (rec, 4) and messages.decode_seq(data) == 4
    assert messages.decode_formation_seq(messages.encode_formation(rec))[1] is None
    with pytest.raises(MessageError):
        messages.decode_seq(_j({"seq": "1"}))
    rs = messages.RobotStatus("r", "mavlink_bridge", "ok", stamp=1.0, seq=2)
    assert messages.decode_robot_status(messages.encode_robot_status(rs)).seq == 2


def test_seq_counts_from_zero_and_zero_commands_carry_it():
    seq = common.Seq()
    assert [seq(), seq(), seq()] == [0, 1, 2]
    sent: list[bytes] = []

    class _Pub:
        def put(self, data: bytes) -> None:
            sent.append(data)

    common.zero_commands(_Pub(), FakeClock(NOW), seq)
    assert [messages.decode_cmd(d).seq for d in sent] == [3, 4, 5]


def test_rejects_log_is_rate_limited(capsys):
    r = transport.Rejects("sim_robot f1", every_s=60.0)
    for _ in range(100):
        r("fleet/f1/cmd_vel", "v: not a number (str)")
    err = capsys.readouterr().err.strip().splitlines()
    assert r.count == 100 and len(err) == 1 and "fleet/f1/cmd_vel" in err[0]


# --------------------------------------------------------------------------- the early SIGINT


def test_a_signal_before_the_runtime_handlers_ends_the_agent_cleanly(runtime):
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        common.install_early_signals()
        os.kill(os.getpid(), signal.SIGINT)  # the handler runs at the next bytecode: no KeyboardInterrupt
        time.sleep(0.01)
        assert common._EARLY == [signal.SIGINT]
    finally:
        for sig, h in saved.items():
            signal.signal(sig, h)
    rt = runtime()
    assert rt.stopping and rt.why == "SIGINT" and not rt.check()
    assert rt.wait_start() is None  # the agent returns before the run starts: exit 0, robot never driven
