"""Measurement noise, delay and drops change what a follower sees, never what is recorded."""

from __future__ import annotations

import math

import pytest

from fleet import scenario, sim
from fleet.measure import Measurement
from fleet.model import relative_coordinates

BASE = """
step: 0.01
duration: 8.0
control: {law: virtual_tracking, limits: {v_max: 1.2, w_max: 5.0}}
robots:
  - {name: leader, motion: {kind: constant, v: 0.2, w: 0.05}}
  - name: follower
    leader: leader
    offset: {l: 1.5, phi: pi}
    initial_relative: {lx: -2.0, ly: 0.5, e_theta: 0.3}
"""


class Keep:
    def __init__(self) -> None:
        self.poses: dict[str, dict[float, tuple]] = {}
        self.forms: list[tuple] = []

    def pose(self, robot, t, x, y, theta, v, w) -> None:
        self.poses.setdefault(robot, {})[t] = (x, y, theta, v, w)

    def formation(self, robot, rec) -> None:
        self.forms.append((rec.t, rec))


def run(text: str) -> Keep:
    k = Keep()
    sim.Simulator(scenario.parse(text)).run(sink=k)
    return k


def test_inactive_measurement_changes_nothing():
    a, b = run(BASE), run(BASE + "measurement: {seed: 5}\n")
    assert a.poses == b.poses


@pytest.mark.parametrize(
    "meas",
    ["{pos_std: 0.05, theta_std: 0.02, v_std: 0.02, seed: 3}", "{delay: 0.1, drop: 0.3, seed: 3}"],
    ids=["noise", "delay-drop"],
)
def test_records_keep_true_errors_and_runs_are_deterministic(meas):
    text = BASE + f"measurement: {meas}\n"
    a, b = run(text), run(text)
    assert a.poses == b.poses  # seeded: same run twice
    assert a.poses != run(BASE).poses  # and it does change what happens
    for t, rec in a.forms:
        xl, yl, thl, *_ = a.poses["leader"][t]
        xf, yf, thf, *_ = a.poses["follower"][t]
        rel = relative_coordinates(xl, yl, thl, xf, yf, thf)
        assert (rec.lx, rec.ly) == (rel.lx, rel.ly)
        assert (rec.ex, rec.ey) == (rec.lx_d - rel.lx, rec.ly_d - rel.ly)
        assert rec.e_theta == rel.e_theta


def test_a_follower_whose_messages_are_lost_too_long_stops_as_in_fleet_up():
    # The follower process's rule: a zero command once the newest pose it holds is older than stale_after,
    # stale_pose for its own pose, leader_lost for its leader's.  At 10 ms steps with stale_after 25 ms that
    # takes three losses in a row: P = 0.3^3 = 0.027 for each message, 1 - (1 - 0.027)^2 = 0.053 for either.
    k = run(BASE + "fleet: {stale_after: 0.025}\nmeasurement: {drop: 0.3, seed: 11}\n")
    stale = [rec for _, rec in k.forms if rec.state in ("stale_pose", "leader_lost")]
    assert len(stale) / len(k.forms) == pytest.approx(1 - (1 - 0.3**3) ** 2, abs=0.02)
    assert {rec.state for rec in stale} == {"stale_pose", "leader_lost"}
    assert all(rec.v_cmd == 0.0 and rec.w_cmd == 0.0 for rec in stale)
    # With the default stale_after (0.5 s) the same losses never stop it: the held pose is extrapolated.
    assert {rec.state for _, rec in run(BASE + "measurement: {drop: 0.3, seed: 11}\n").forms} == {"ok"}


def test_delay_delivers_the_message_published_delay_earlier():
    m = Measurement(["a", "f"], 0.01, delay=0.03)
    for k in range(10):
        m.publish("a", 0.01 * k, float(k), 0.0, 0.0, 0.0, 0.0)
        m.set_velocity("a", 0.1 * k, 0.0)
        m.publish("f", 0.01 * k, 0.0, float(k), 0.0, 0.0, 0.0)
        t, x, _, _, v, _, stamp = m.receive("f", "a")
        assert x == max(0, k - 3) and v == pytest.approx(0.1 * max(0, k - 3))
        assert stamp == t == pytest.approx(0.01 * max(0, k - 3))  # stamped when it was published
        _, _, y, _, _, _, _ = m.receive("f", "f")
        assert y == max(0, k - 3)


def test_noise_has_the_configured_spread():
    m = Measurement(["a", "f"], 0.01, pos_std=0.1, theta_std=0.01, seed=2)
    m.publish("a", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    xs = [m.receive("f", "a")[1] for _ in range(4000)]
    mean = sum(xs) / len(xs)
    std = math.sqrt(sum((x - mean) ** 2 for x in xs) / len(xs))
    assert abs(mean) < 0.01 and std == pytest.approx(0.1, rel=0.05)
