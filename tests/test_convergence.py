"""virtual_tracking drives the slot error to (near) zero on a line and a circle from far-off starts."""

from __future__ import annotations

import math

import pytest

from fleet import scenario, sim

SCENARIO = """
step: 0.02
duration: 90.0
control:
  law: virtual_tracking
  limits: {v_max: 1.2, w_max: 5.0}
robots:
  - {name: leader, motion: {kind: constant, v: 0.2, w: %(w)s}}
  - name: follower
    leader: leader
    offset: {l: %(l)s, phi: %(phi)s}
    initial_relative: {lx: %(lx)s, ly: %(ly)s, e_theta: %(eth)s}
"""


class Tail:
    """Keeps the slot error of the last records (true errors, from the simulator's records)."""

    def __init__(self) -> None:
        self.err: list[float] = []

    def pose(self, *a: object) -> None:
        pass

    def formation(self, robot: str, rec) -> None:
        self.err.append(math.hypot(rec.ex, rec.ey))


@pytest.mark.parametrize("w", ["0.0", "0.05", "-0.1"], ids=["line", "circle-left", "circle-right"])
@pytest.mark.parametrize(
    "lx, ly, eth",
    [(8.0, -6.0, 3.0), (-10.0, 4.0, -2.0), (0.5, 7.0, math.pi)],
    ids=["ahead-facing-back", "far-behind", "beside-reversed"],
)
def test_virtual_tracking_converges_from_far_off(w, lx, ly, eth):
    text = SCENARIO % {"w": w, "l": 1.5, "phi": "pi", "lx": lx, "ly": ly, "eth": eth}
    sc = scenario.parse(text)
    tail = Tail()
    sim.Simulator(sc).run(sink=tail)
    start = tail.err[0]
    assert start > 5.0
    assert max(tail.err[-500:]) < 1e-3  # the last 10 s


def test_virtual_tracking_converges_on_a_rotating_slot():
    text = SCENARIO % {"w": "0.1", "l": 2.0, "phi": "7*pi/4", "lx": -4.0, "ly": 3.0, "eth": 2.0}
    text = text.replace("phi: 7*pi/4}", "phi: 7*pi/4, phi_rate: 0.05}")
    tail = Tail()
    sim.Simulator(scenario.parse(text)).run(sink=tail)
    assert max(tail.err[-500:]) < 1e-3
