"""The batch engine agrees with the scalar simulator (fleet sim) on the same initial conditions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleet import batch, control, report, scenario, sim
from fleet.model import unicycle_core, unicycle_step, wrap_angle
from fleet.ops import NumpyOps, wrap_array
from fleet.record import Recording


def test_wrap_array_is_wrap_angle_bit_for_bit():
    pi = math.pi
    vals = [0.0, -0.0, pi, -pi, 2 * pi, -2 * pi, 3 * pi, -3 * pi, 4 * pi, -4 * pi, 5 * pi + 0.1, -7.7, 1e3, -1e3]
    rng = np.random.default_rng(0)
    a = np.concatenate(
        [np.array(vals), rng.uniform(-4 * pi, 4 * pi, 5000), np.array([np.nextafter(pi, 4), -np.nextafter(pi, 4)])]
    )
    got = wrap_array(a)
    want = np.array([wrap_angle(float(x)) for x in a])
    assert np.array_equal(got, want)


def test_unicycle_and_limits_on_arrays_match_the_scalar_ones():
    rng = np.random.default_rng(1)
    n = 500
    x, y, th = rng.uniform(-5, 5, n), rng.uniform(-5, 5, n), rng.uniform(-math.pi, math.pi, n)
    v = rng.uniform(-1, 1, n)
    w = np.where(rng.random(n) < 0.2, rng.uniform(-1e-8, 1e-8, n), rng.uniform(-3, 3, n))  # some arcs too small
    w[:3] = 0.0
    x1, y1, th1 = unicycle_core(NumpyOps, x, y, th, np.sin(th), np.cos(th), v, w, 0.01)
    lim = control.Limits(v_max=0.8, w_max=2.0, v_min=-0.3, a_max=5.0, alpha_max=40.0)
    vp, wp = rng.uniform(-1, 1, n), rng.uniform(-3, 3, n)
    lv, lw = lim.apply(v, w, vp, wp, 0.01, NumpyOps)
    for i in range(n):
        p = unicycle_step(float(x[i]), float(y[i]), float(th[i]), float(v[i]), float(w[i]), 0.01)
        assert (x1[i], y1[i], th1[i]) == (p.x, p.y, p.theta)
        assert (lv[i], lw[i]) == lim.apply(float(v[i]), float(w[i]), float(vp[i]), float(wp[i]), 0.01)


CHAIN = """
step: 0.02
duration: 12.0
record_every: 2
control:
  law: %s
  beta: {kind: constant, value: 0.2}
  limits: {v_max: 1.0, w_max: 3.0, a_max: 4.0}
robots:
  - name: lead
    initial: {x: 1.0, y: -2.0, theta: 0.3}
    motion: {kind: segments, segments: [{duration: 4, v: 0.2}, {duration: 5, v: 0.2, w: 0.15}, {duration: 3, v: 0.1, w: -0.1}]}
  - {name: f1, leader: lead, offset: {l: 1.5, phi: 5*pi/4, phi_rate: 0.05}}
  - {name: f2, leader: f1, offset: {l: 1.2, phi: pi}}
sweep: {lx: [-3, 3], ly: [-3, 3], e_theta: [-pi, pi], seed: 7}
"""


class Mem:
    """An in-memory sink: the simulator's formation records as report.Recording arrays."""

    def __init__(self) -> None:
        self.rows: dict[str, list[tuple]] = {}
        self.leader: dict[str, str] = {}

    def pose(self, *a: object) -> None:
        pass

    def formation(self, robot: str, rec) -> None:
        c, t = rec, rec.t
        self.leader[robot] = rec.leader
        self.rows.setdefault(robot, []).append((t, rec.lx, rec.ly, c.ex, c.ey, c.e_theta, rec.v_cmd, rec.w_cmd))

    def recording(self) -> Recording:
        r = Recording("mem")
        keys = ("t", "lx", "ly", "ex", "ey", "e_theta", "v_cmd", "w_cmd")
        for name, rows in self.rows.items():
            a = np.array(rows)
            r.formations[name] = {k: a[:, i] for i, k in enumerate(keys)} | {"leader": self.leader[name]}
        return r


@pytest.mark.parametrize("law", scenario.LAW_NAMES)
def test_batch_agrees_with_fleet_sim_on_the_same_initial_conditions(law):
    sc = scenario.parse(CHAIN % law)
    ic = batch.sample_initial(sc, 5)
    res = batch.run(sc, ic)
    for i in range(ic.samples):
        s = sim.Simulator(batch.scenario_for_sample(sc, ic, i))
        mem = Mem()
        s.run(sink=mem)
        for r in s.robots:
            bx, by, bth = (float(a[i]) for a in res.final_pose[r.name])
            # Same arithmetic; numpy's and libm's cos may differ in the last bit, and where the safety filter
            # holds a robot at a bound that bit can decide which bound, so a sample may end 1e-8 m apart.
            assert (bx, by, bth) == pytest.approx((r.x, r.y, r.theta), abs=1e-6)
        rec = mem.recording()
        for name in ("f1", "f2"):
            m = report.follower_metrics(rec, name)
            fb = res.followers[name]
            for key in ("final_err", "tail_err", "tail_max", "rms_err", "e_theta_tail", "peak_v", "peak_w", "min_gap"):
                assert getattr(fb, key)[i] == pytest.approx(getattr(m, key), abs=1e-6), key
            if m.conv_time is None:
                assert math.isnan(fb.conv_time[i])
            else:
                assert fb.conv_time[i] == pytest.approx(m.conv_time, abs=1e-6)


def test_sampled_starts_follow_the_ranges_and_the_seed():
    sc = scenario.parse(CHAIN % "li_xiao")
    a, b = batch.sample_initial(sc, 1000), batch.sample_initial(sc, 1000)
    for name in ("f1", "f2"):
        lx, _ly, eth = a.rel[name]
        assert np.array_equal(lx, b.rel[name][0])
        assert lx.min() >= -3 and lx.max() <= 3 and eth.min() >= -math.pi and eth.max() <= math.pi
        assert lx.std() > 1.5  # spread over the range, not constant
    one = batch.scenario_for_sample(sc, a, 3).robot("f2").initial_relative
    assert (one.lx, one.ly, one.e_theta) == tuple(float(x[3]) for x in a.rel["f2"])


def test_passes_of_samples_give_the_same_results_as_one():
    sc = scenario.parse(CHAIN % "virtual_tracking").model_copy(update={"duration": 3.0})
    ic = batch.sample_initial(sc, 11)
    one, parts = batch.run(sc, ic), batch.run(sc, ic, chunk=4)
    for name in ("f1", "f2"):
        for key in ("tail_err", "rms_err", "final_err", "peak_w", "min_gap"):
            assert np.array_equal(getattr(one.followers[name], key), getattr(parts.followers[name], key))
    for r in one.final_pose:
        for a, b in zip(one.final_pose[r], parts.final_pose[r], strict=True):
            assert np.array_equal(a, b)
