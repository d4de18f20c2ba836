"""Where a follower's slot is placed (fleet.chain, docs/chains.md): the reference math against
hand-computed cases, the choice of source in the one follower tick (fallbacks, reattach), and the
batch engine against `fleet sim` in every mode."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from fleet import batch, build, chain, scenario, sim
from fleet.follower import LEADER_LOST, OK, REATTACHED, UPSTREAM_LOST
from fleet.messages import PoseMsg
from fleet.offset import ConstantRateOffset, desired
from fleet.ops import NumpyOps, ScalarOps

CHAIN4 = """
name: chain4
step: 0.01
duration: 20.0
control: {law: virtual_tracking, limits: {v_max: 1.2, w_max: 2.0}}
formation: {reference: MODE}
robots:
  - name: leader
    initial: {x: 0.0, y: 0.0, theta: 0.0}
    motion: {kind: segments, segments: [{duration: 5, v: 0.5, w: 0.0}, {duration: 5, v: 0.5, w: 0.2}, {duration: 10, v: 0.5, w: 0.0}]}
  - {name: f1, leader: leader, offset: {l: 1.5, phi: 5*pi/4}, initial_relative: {lx: -1.2, ly: -0.8, e_theta: 0.1}}
  - {name: f2, leader: f1, offset: {l: 1.5, phi: 5*pi/4}, initial_relative: {lx: -1.0, ly: -1.3, e_theta: -0.1}}
  - {name: f3, leader: f2, offset: {l: 1.5, phi: pi}, initial_relative: {lx: -1.7, ly: 0.2, e_theta: 0.0}}
"""


def _load(tmp_path, mode: str, extra: str = "") -> scenario.Scenario:
    p = tmp_path / f"{mode}.yaml"
    p.write_text(CHAIN4.replace("MODE", mode) + extra)
    return scenario.load(p)


def test_slot_of_a_trailing_slot_on_a_straight_is_behind_with_the_leaders_motion():
    off = desired(2.0, 0.0, math.pi, 0.0)  # 2 m straight behind
    x, y, th, v, w = chain.slot_of(ScalarOps, 1.0, 1.0, math.pi / 2, 0.5, 0.0, off)
    assert (x, y) == pytest.approx((1.0, -1.0))  # heading north: behind is south
    assert th == pytest.approx(math.pi / 2) and v == pytest.approx(0.5) and w == 0.0


def test_slot_of_a_turning_leader_swings_out_as_a_rigid_body():
    # leader at the origin heading east, v = 1, w = 0.5; slot 2 m behind: its velocity is
    # v e_x + w e_z x (-2 e_x) = (1, -1): speed sqrt(2), bearing -45 degrees, turning with the leader
    off = desired(2.0, 0.0, math.pi, 0.0)
    x, y, th, v, w = chain.slot_of(ScalarOps, 0.0, 0.0, 0.0, 1.0, 0.5, off)
    assert (x, y) == pytest.approx((-2.0, 0.0), abs=1e-12)
    assert th == pytest.approx(-math.pi / 4) and v == pytest.approx(math.sqrt(2.0)) and w == pytest.approx(0.5)


def test_slot_of_runs_on_arrays_as_on_floats():
    off = desired(1.5, 0.0, 5 * math.pi / 4, 0.0)
    xs = np.array([0.0, 1.0]), np.array([0.0, -2.0]), np.array([0.3, -2.0]), np.array([0.4, 0.0]), np.array([0.2, -1.0])
    arr = chain.slot_of(NumpyOps, *xs, off)
    for i in range(2):
        one = chain.slot_of(ScalarOps, *(float(a[i]) for a in xs), off)
        assert [float(a[i]) for a in arr] == pytest.approx(one)


def test_compose_sums_the_offsets_in_the_first_robots_frame():
    a, b = ConstantRateOffset(1.0, math.pi), ConstantRateOffset(1.0, math.pi / 2)  # 1 m behind, then 1 m left
    d = chain.compose([a, b]).at(3.0)
    assert (d.lx_d, d.ly_d) == pytest.approx((-1.0, 1.0))
    assert d.l == pytest.approx(math.sqrt(2.0)) and d.phi == pytest.approx(3 * math.pi / 4)
    assert chain.compose([a]) is a


def test_compose_of_a_rotating_offset_keeps_its_rate():
    a, b = ConstantRateOffset(1.0, 0.0), ConstantRateOffset(1.0, 0.0, phi_rate=0.5)
    d = chain.compose([a, b]).at(0.0)  # (2, 0) with (0, 0.5) m/s of lateral rate
    assert (d.lx_d, d.ly_d, d.lx_d_dot, d.ly_d_dot) == pytest.approx((2.0, 0.0, 0.0, 0.5))
    assert d.phi_dot == pytest.approx(0.25) and d.l_dot == pytest.approx(0.0)


def test_blend_is_reference_at_0_pose_at_1_and_turns_the_short_way():
    ref, pose = (0.0, 0.0, 3.0, 1.0, 0.0), (2.0, 4.0, -3.0, 0.0, 1.0)
    assert chain.blend_source(ScalarOps, 0.0, ref, pose) == pytest.approx(ref)
    assert chain.blend_source(ScalarOps, 1.0, ref, pose) == pytest.approx(pose)
    x, y, th, v, w = chain.blend_source(ScalarOps, 0.5, ref, pose)
    assert (x, y, v, w) == pytest.approx((1.0, 2.0, 0.5, 0.5))
    assert abs(th) == pytest.approx(math.pi, abs=1e-9)  # across +-pi, not through 0


def _pose(x: float, y: float, th: float, v: float, w: float, stamp: float) -> PoseMsg:
    return PoseMsg(stamp, x, y, th, v, w, stamp)


def test_reference_mode_tracks_the_leaders_reference_and_falls_back_to_its_pose(tmp_path):
    sc = _load(tmp_path, "reference")
    core = build.build_follower(sc, "f2", 0.0, 0.01)
    assert core.mode == "reference" and not core.leader_is_root
    lead, own = _pose(0.0, 0.0, 0.0, 0.5, 0.0, 1.0), _pose(-3.0, -1.0, 0.0, 0.0, 0.0, 1.0)
    ref = _pose(1.0, 0.5, 0.0, 0.5, 0.0, 1.0)  # where f1 should be: 1 m ahead of where it is, 0.5 m left
    tick = core.step(1.0, lead, own, ref=ref)
    assert tick.state == OK and tick.record is not None and tick.record.source == "reference"
    # the slot is placed on the reference: eq. (1) from it
    assert (tick.record.lx, tick.record.ly) == pytest.approx((-4.0, -1.5))
    assert core.reference() is not None  # and its own reference goes out for f3
    stale = core.step(1.6, lead._replace(stamp=1.5), own._replace(stamp=1.6), ref=ref)  # ref 0.6 s old
    assert stale.state == OK and stale.record is not None and stale.record.source == "pose"


def test_a_follower_of_the_root_places_its_slot_on_the_roots_pose_in_every_mode(tmp_path):
    for mode in ("reference", "root", "blend"):
        core = build.build_follower(_load(tmp_path, mode), "f1", 0.0, 0.01)
        tick = core.step(1.0, _pose(0.0, 0.0, 0.0, 0.5, 0.0, 1.0), _pose(-1.0, -1.0, 0.0, 0.5, 0.0, 1.0))
        assert tick.record is not None and tick.record.source == "pose", mode


def test_root_mode_places_the_slot_on_the_root_with_the_composed_offset(tmp_path):
    core = build.build_follower(_load(tmp_path, "root"), "f3", 0.0, 0.01)
    root = _pose(0.0, 0.0, 0.0, 0.5, 0.0, 1.0)
    tick = core.step(1.0, _pose(-2.0, -2.0, 0.0, 0.5, 0.0, 1.0), _pose(-5.0, -2.0, 0.0, 0.5, 0.0, 1.0), root=root)
    rec = tick.record
    assert rec is not None and rec.source == "root" and rec.leader == "leader"
    c = 1.5 * math.cos(5 * math.pi / 4)
    assert (rec.lx_d, rec.ly_d) == pytest.approx((2 * c - 1.5, 2 * c))


def test_reattach_follows_the_robot_above_a_lost_leader_and_rejoins_when_it_is_back(tmp_path):
    sc = _load(tmp_path, "pose", "")
    sc = sc.model_copy(update={"formation": sc.formation.model_copy(update={"on_leader_lost": "reattach"})})
    core = build.build_follower(sc, "f2", 0.0, 0.01)
    assert [a for a, _ in core.ancestors] == ["leader"]  # f2 -> f1 -> leader: the robot above f1
    own = _pose(-3.0, -2.0, 0.0, 0.5, 0.0, 2.0)
    dead = _pose(-1.0, -1.0, 0.0, 0.5, 0.0, 1.0)  # f1's last pose, 1 s old
    top = _pose(0.0, 0.0, 0.0, 0.5, 0.0, 2.0)
    tick = core.step(2.0, dead, own, leader_alive=False, above=[(top, True, True)])
    rec = tick.record
    assert tick.state == OK and rec is not None and REATTACHED in rec.note and rec.leader == "leader"
    c = 1.5 * math.cos(5 * math.pi / 4)
    assert (rec.lx_d, rec.ly_d) == pytest.approx((2 * c, 2 * c))  # the two offsets composed
    # the robot above not ok either (stopped by its own failsafe): nothing to follow, the failsafe
    assert core.step(2.0, dead, own, leader_alive=False, above=[(top, True, False)]).state == LEADER_LOST
    # f1 back: its pose again, and its controller ok
    back = core.step(2.0, dead._replace(stamp=2.0), own, above=[(top, True, True)])
    assert back.state == OK and back.record is not None and back.record.leader == "f1"
    assert REATTACHED not in back.record.note
    # f1 back but not yet ok: f2 stays with the robot above rather than stopping
    wait = core.step(2.0, dead._replace(stamp=2.0), own, upstream_ok=False, above=[(top, True, True)])
    assert wait.state == OK and wait.record is not None and REATTACHED in wait.record.note


def test_stop_is_the_default_and_a_lost_root_stops_everyone(tmp_path):
    sc = _load(tmp_path, "pose")
    core = build.build_follower(sc, "f2", 0.0, 0.01)
    own, dead = _pose(-3.0, -2.0, 0.0, 0.5, 0.0, 2.0), _pose(-1.0, -1.0, 0.0, 0.5, 0.0, 1.0)
    top = _pose(0.0, 0.0, 0.0, 0.5, 0.0, 2.0)
    assert core.ancestors == () and core.step(2.0, dead, own, above=[(top, True, True)]).state == LEADER_LOST
    sc = sc.model_copy(update={"formation": sc.formation.model_copy(update={"on_leader_lost": "reattach"})})
    core = build.build_follower(sc, "f2", 0.0, 0.01)
    assert core.step(2.0, dead, own, above=[(top._replace(stamp=1.0), True, True)]).state == LEADER_LOST
    assert core.step(2.0, own, own, upstream_ok=False, above=[(top._replace(stamp=1.0), True, True)]).state == (
        UPSTREAM_LOST
    )


def test_a_per_follower_formation_section_overrides_the_scenarios(tmp_path):
    text = CHAIN4.replace("MODE", "pose").replace(
        "{name: f3, leader: f2,", "{name: f3, leader: f2, formation: {reference: root},"
    )
    p = tmp_path / "mixed.yaml"
    p.write_text(text)
    sc = scenario.load(p)
    assert sc.formation_of("f2").reference == "pose" and sc.formation_of("f3").reference == "root"


def test_a_root_with_a_formation_section_is_a_one_line_error(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text(CHAIN4.replace("MODE", "pose").replace("  - name: leader\n", "  - name: leader\n    formation: {}\n"))
    with pytest.raises(scenario.ScenarioError, match="formation"):
        scenario.load(p)


@pytest.mark.parametrize("mode", ["pose", "reference", "root", "blend"])
def test_the_batch_engine_matches_fleet_sim_in_every_mode(tmp_path, mode):
    sc = _load(tmp_path, mode)
    sc = sc.model_copy(update={"safety": sc.safety.model_copy(update={"enabled": False}), "duration": 8.0})
    res = sim.Simulator(sc).run()
    ic = batch.InitialConditions(1)  # no random starts: every follower keeps the scenario's
    out = batch.run(sc, ic)
    for name, f in res.followers.items():
        assert float(out.followers[name].final_err[0]) == pytest.approx(f.final_error, abs=1e-9), name


def test_modes_differ_down_the_chain(tmp_path):
    """The mode matters (else this file tests nothing): f3's run differs between pose and reference."""
    a = sim.Simulator(_load(tmp_path, "pose")).run().followers["f3"].max_error
    b = sim.Simulator(_load(tmp_path, "reference")).run().followers["f3"].max_error
    assert abs(a - b) > 1e-3


def test_a_trail_gives_the_point_a_travel_behind_and_goes_on_straight_before_its_start():
    tr = chain.Trail(keep=5.0)
    for i in range(101):  # 1 m east, then north along a quarter circle of radius 1 m
        tr.add(i * 0.01, 0.0, 0.0, 0.5, 0.0)
    for i in range(1, 158):
        a = i * 0.01
        tr.add(1.0 + math.sin(a), 1.0 - math.cos(a), a, 0.5, 0.5)
    x, y, th, k = tr.at(1.57)  # back along the arc to where it began
    assert (x, y) == pytest.approx((1.0, 0.0), abs=0.01) and th == pytest.approx(0.0, abs=0.02)
    x, y, th, k = tr.at(2.07)  # half a metre down the straight
    assert (x, y, th, k) == pytest.approx((0.5, 0.0, 0.0, 0.0), abs=0.01)
    x, y, th, _ = tr.at(3.57)  # 1 m before the trail's first point: straight back along its heading
    assert (x, y, th) == pytest.approx((-1.0, 0.0, 0.0), abs=0.01)
    assert tr.at(0.0)[:2] == pytest.approx((1.0 + math.sin(1.57), 1.0 - math.cos(1.57)))


def test_a_trail_keeps_only_what_it_needs():
    tr = chain.Trail(keep=2.0)
    for i in range(5000):  # 50 m
        tr.add(i * 0.01, 0.0, 0.0, 1.0, 0.0)
    assert len(tr.pts) <= 2.0 / chain.TRAIL_DS + 3
    for _ in range(1000):  # standing still adds nothing
        tr.add(49.99, 0.0, 0.0, 0.0, 0.0)
    assert len(tr.pts) <= 2.0 / chain.TRAIL_DS + 3


def test_path_offset_splits_an_offset_into_travel_behind_and_the_rest():
    back, back_dot, rest = chain.path_offset(desired(2.0, 0.0, math.pi, 0.0))
    assert back == pytest.approx(2.0) and back_dot == 0.0 and (rest.lx_d, rest.ly_d) == pytest.approx((0.0, 0.0))
    c = math.sqrt(0.5)
    back, _, rest = chain.path_offset(desired(1.0, 0.0, 5 * math.pi / 4, 0.0))  # behind and to the right
    assert back == pytest.approx(c) and (rest.lx_d, rest.ly_d) == pytest.approx((0.0, -c))
    back, _, rest = chain.path_offset(desired(1.0, 0.0, math.pi / 4, 0.0))  # ahead: all in the body frame
    assert back == 0.0 and (rest.lx_d, rest.ly_d) == pytest.approx((c, c))


LINE6 = """
name: line6
step: 0.01
duration: 40.0
control: {law: virtual_tracking, limits: {v_max: 1.2, w_max: 2.0}}
safety: {enabled: false}
formation: {reference: MODE}
robots:
  - name: leader
    initial: {x: 0.0, y: 0.0, theta: 0.0}
    motion:
      kind: segments
      segments: [{duration: 5, v: 0.5, w: 0.0}, {duration: 8, v: 0.5, w: 0.2}, {duration: 8, v: 0.5, w: -0.2},
                 {duration: 19, v: 0.5, w: 0.0}]
""" + "".join(
    f"  - {{name: f{i}, leader: {'leader' if i == 1 else f'f{i - 1}'}, offset: {{l: 1.5, phi: pi}}, "
    f"initial: {{x: {-1.5 * i}, y: 0.0, theta: 0.0}}}}\n"
    for i in range(1, 7)
)


def test_in_the_path_frame_a_chain_on_an_s_curve_holds_every_slot_as_the_first(tmp_path):
    """The point of the path frame (docs/chains.md): no follower's error grows down the chain, where in the
    body frame it does."""
    peaks = {}
    for mode in ("reference, frame: path", "pose"):
        p = tmp_path / "line6.yaml"
        p.write_text(LINE6.replace("MODE", mode))
        res = sim.Simulator(scenario.load(p)).run().followers
        peaks[mode] = [res[f"f{i}"].max_error for i in range(1, 7)]
        if mode != "pose":
            assert all(f.final_error < 0.05 for f in res.values())
    path, body = peaks["reference, frame: path"], peaks["pose"]
    assert max(path) <= 2.0 * path[0], path
    assert body[-1] > 2.0 * body[0], body  # the body frame's growth, which the path frame removes


def test_fleet_sweep_refuses_the_path_frame_in_one_line(tmp_path):
    from fleet.compare import run_sweep

    p = tmp_path / "path.yaml"
    p.write_text(CHAIN4.replace("MODE", "pose, frame: path"))
    with pytest.raises(scenario.ScenarioError, match=r"formation\.frame"):
        run_sweep(str(p), 2, tmp_path / "out")


def test_fleet_sweep_refuses_formation_changes_in_one_line():
    from fleet.compare import run_sweep

    path = str(Path(__file__).resolve().parent.parent / "configs" / "reconfigure.yaml")
    with pytest.raises(scenario.ScenarioError, match="changes"):
        run_sweep(path, 2, Path("/nonexistent-never-written"))
