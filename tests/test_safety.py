"""The safety filter in `fleet sim`: no law brings two robots closer than min_distance where they
started apart, robots that start too close separate, and what cannot be made safe is reported."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fleet import report, safety, scenario, sim
from fleet.build import build_follower
from fleet.control import LAW_NAMES
from fleet.messages import PoseMsg
from fleet.record_memory import MemorySink

ROOT = Path(__file__).resolve().parent.parent
D = 0.5
# One 20 ms step at the limits' 1.2 m/s, for two robots closing: 2 * 1.2 * 0.02 = 0.048 m.
TOL = 0.05


def run(sc: scenario.Scenario) -> MemorySink:
    mem = MemorySink()
    sim.Simulator(sc).run(sink=mem)
    return mem


def approach(mem: MemorySink) -> report.Approach:
    ap = report.closest_approach(mem.recording())
    assert ap is not None
    return ap


@st.composite
def fleets(draw, law: str):
    n = draw(st.integers(2, 8))
    # Random starts at least D apart: distinct cells of a 1 m grid, each jittered by up to 0.25 m.
    cells = draw(st.lists(st.integers(0, 80), min_size=n, max_size=n, unique=True))
    jitter = st.floats(-0.25, 0.25)
    pts = [(c % 9 - 4 + draw(jitter), c // 9 - 4 + draw(jitter)) for c in cells]
    v, w = draw(st.floats(0.0, 1.0)), draw(st.floats(-0.4, 0.4))
    lines = [
        "step: 0.02",
        "duration: 20.0",
        f"control: {{law: {law}, beta: {{kind: f1}}, limits: {{v_max: 1.2, w_max: 5.0}}}}",
        f"safety: {{min_distance: {D}}}",
        "robots:",
        f"  - {{name: r0, motion: {{kind: constant, v: {v!r}, w: {w!r}}}, initial: {{x: {pts[0][0]!r}, y: {pts[0][1]!r}, theta: 0.0}}}}",
    ]
    for i in range(1, n):
        lead = draw(st.integers(0, i - 1))
        l, phi = draw(st.floats(0.6, 3.0)), draw(st.floats(-math.pi, math.pi))
        th = draw(st.floats(-math.pi, math.pi))
        lines.append(
            f"  - {{name: r{i}, leader: r{lead}, offset: {{l: {l!r}, phi: {phi!r}}}, "
            f"initial: {{x: {pts[i][0]!r}, y: {pts[i][1]!r}, theta: {th!r}}}}}"
        )
    return scenario.parse("\n".join(lines) + "\n")


@pytest.mark.parametrize("law", LAW_NAMES)
def test_random_fleets_keep_min_distance_with_every_law(law):
    @settings(
        max_examples=12,
        deadline=None,
        derandomize=True,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.large_base_example],
    )
    @given(fleets(law))
    def check(sc):
        mem = run(sc)
        ap = approach(mem)
        assert report.too_close(ap, D, TOL) == []
        for r in mem.recording().formations.values():
            assert all(math.isfinite(x) for x in r["v_cmd"])

    check()


def test_robots_that_start_too_close_separate_and_never_come_closer():
    sc = scenario.load(ROOT / "configs/safety/wedge7_overlap.yaml").model_copy(update={"duration": 30.0})
    ap = approach(run(sc))
    assert report.too_close(ap, D, TOL) == []
    starts_close = {pair: d0 for pair, (_, d0) in ap.pairs.items() if d0 < D}
    assert starts_close  # the scenario does start them inside min_distance
    mem = run(sc)
    rec = mem.recording()
    names = sorted(rec.poses)
    for a, b in starts_close:
        pa, pb = rec.poses[a], rec.poses[b]
        d_end = math.hypot(pa["x"][-1] - pb["x"][-1], pa["y"][-1] - pb["y"][-1])
        assert d_end >= D - TOL, (a, b, d_end)  # separated by the end
    assert len(names) == 7


def test_head_on_followers_end_blocked_not_crashed():
    sc = scenario.parse(
        """
step: 0.02
duration: 20.0
control: {law: virtual_tracking, limits: {v_max: 1.0, w_max: 3.0}}
robots:
  - {name: post, initial: {x: 0.0, y: 5.0, theta: 0.0}}
  - {name: a, leader: post, offset: {l: 5.385164807134504, phi: -1.1902899496825317}, initial: {x: -2.0, y: 0.0, theta: 0.0}}
  - {name: b, leader: post, offset: {l: 5.385164807134504, phi: -1.9513027039072615}, initial: {x: 2.0, y: 0.0, theta: pi}}
"""
    )
    # A standing leader; a's slot is (2, 0), where b starts, and b's (-2, 0), where a starts: face to face.
    mem = run(sc)
    ap = approach(mem)
    assert ap.d >= D - TOL
    notes = [n for r in mem.recording().formations.values() for n in r["note"]]
    assert any(safety.BLOCKED in n for n in notes)


def test_a_leader_stopping_at_full_speed_is_not_hit():
    ap = approach(run(scenario.load(ROOT / "configs/safety/sudden_stop.yaml")))
    assert ap.d >= D - TOL


def test_a_slot_faster_than_v_max_is_reported_with_the_speed_it_needs():
    mem = run(scenario.load(ROOT / "configs/safety/fast_circle.yaml").model_copy(update={"duration": 10.0}))
    m = report.follower_metrics(mem.recording(), "outer")
    assert m.unreachable > 0 and m.v_slot_max == pytest.approx(1.1 * 4.2 / 3.0, rel=1e-6)
    assert report.follower_metrics(mem.recording(), "inner").unreachable == 0


def test_a_stale_neighbour_is_still_avoided_grown_by_how_far_it_could_have_gone():
    sc = scenario.load(ROOT / "configs/safety/crossing.yaml")
    core = build_follower(sc, "a", 0.0, 0.02)
    assert core.safe is not None
    lead = PoseMsg(10.0, 0.0, 0.0, 0.0, 0.3, 0.0, 10.0)
    own = PoseMsg(10.0, -3.0, 0.0, 0.0, 1.0, 0.0, 10.0)
    ahead = PoseMsg(8.0, -1.8, 0.0, 0.0, 0.0, 0.0, 8.0)  # standing 1.2 m ahead, last heard 2 s ago
    fresh = core.step(10.0, lead, own, neighbours=[lead, ahead._replace(stamp=10.0)])
    core = build_follower(sc, "a", 0.0, 0.02)
    stale = core.step(10.0, lead, own, neighbours=[lead, ahead])
    # Fresh, the 1.2 m gap allows 2 * (1.2 - 0.5) = 1.4 m/s; stale, it is grown by growth_speed * 2 s: stop or back off.
    assert fresh.record is not None and stale.record is not None
    assert stale.record.v_safe <= 0.0 < fresh.record.v_safe
    assert "safety" in stale.record.note or "blocked" in stale.record.note


def test_filter_off_lets_the_paper_case_park_the_follower_on_its_leader():
    sc = scenario.load(ROOT / "configs/paper/case3.yaml").model_copy(update={"step": 0.002})
    assert not sc.safety.enabled
    assert approach(run(sc)).d < 0.1
    on = sc.model_copy(update={"safety": sc.safety.model_copy(update={"enabled": True})})
    assert approach(run(on)).d >= D - TOL
