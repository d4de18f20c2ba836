"""The laws against hand-computed values, their array form against their scalar form, and scenario selection.

Li & Xiao (33), (36); Kanayama et al. (1990) eq. 6 on the slot; Desai et al. (2001) eq. 8.
"""

from __future__ import annotations

import math
import typing

import numpy as np
import pytest

from fleet import build, control, scenario
from fleet.offset import desired
from fleet.ops import NumpyOps, ScalarOps


def test_li_xiao_hand_computed_eqs_33_36():
    # e_x = 2 - (-1) = 3, e_y = 0 - 0.5 = -0.5, E = 1 + 9 + 0.25 = 10.25, e_th = 0.2 > 0 so sign = 1.
    law = control.LiXiao(control.Gains(10.0, 3.9, 1.5), control.BetaConstant(0.15))
    c = law.command(-1.0, 0.5, 0.2, 0.15, 0.1, desired(2.0, 0.0, 0.0, 0.0))
    assert c.ex == pytest.approx(3.0) and c.ey == pytest.approx(-0.5)
    assert c.w == pytest.approx(0.1 - 10.0 * 0.2 - (3.9 / 10.25) * 0.25)  # (36)
    assert c.v == pytest.approx(1.5 * (3.0 * math.cos(0.2) + 0.5 * math.sin(0.2)) + 0.15)  # (33)
    lyap = c.V
    assert lyap == pytest.approx(0.5 * math.log(10.25) + 0.5 * 0.04)  # (26)


# ----------------------------------------------------------------------------- virtual_tracking


def test_virtual_tracking_straight_line_hand_computed():
    # Leader straight at 0.2 m/s, slot 1 m behind: the slot drives at v_r = 0.2 along the leader's heading.
    # Follower 0.5 m behind its slot and 0.3 m to its right, parallel: e_1 = 0.5, e_2 = -0.3, e_3 = 0.
    law = control.VirtualTracking(control.KanayamaGains(kx=2.0, ky=10.0, kth=6.0))
    c = law.command(-1.5, 0.3, 0.0, 0.2, 0.0, desired(1.0, 0.0, math.pi, 0.0))
    assert c.v == pytest.approx(0.2 + 2.0 * 0.5)  # v = v_r cos e_3 + K_x e_1
    assert c.w == pytest.approx(0.2 * (10.0 * -0.3))  # w = w_r + v_r (K_y e_2 + K_th sin e_3)
    assert (c.ex, c.ey) == pytest.approx((0.5, -0.3))
    assert c.note == "" and c.beta == 0.0


def test_virtual_tracking_on_slot_of_a_circle_gives_the_slots_motion():
    # Leader on a circle (v = 0.2, w = 0.05), slot 1.5 m behind: the slot moves at (f1, f2) = (0.2, -0.075)
    # in the leader's axes; a follower on the slot, heading along that motion, gets exactly (v_r, w_L).
    off = desired(1.5, 0.0, math.pi, 0.0)
    psi = math.atan2(-0.075, 0.2)
    c = control.VirtualTracking().command(off.lx_d, off.ly_d, psi, 0.2, 0.05, off)
    assert c.v == pytest.approx(math.hypot(0.2, 0.075), abs=1e-12)
    assert c.w == pytest.approx(0.05, abs=1e-12)
    assert (c.f1, c.f2) == pytest.approx((0.2, -0.075))


def test_virtual_tracking_rotating_offset_feeds_forward_the_slots_turn_rate():
    # Leader at rest, l^d = 1, phi^d = 0 turning at 0.5 rad/s: the slot circles the leader at 0.5 rad/s,
    # speed 0.5 m/s, heading pi/2.  psi_r' = (f1 f2' - f2 f1') / |f|^2 = (0 - 0.5 * -0.25) / 0.25 = 0.5.
    off = desired(1.0, 0.0, 0.0, 0.5)
    c = control.VirtualTracking().command(1.0, 0.0, math.pi / 2, 0.0, 0.0, off)
    assert c.v == pytest.approx(0.5, abs=1e-12)
    assert c.w == pytest.approx(0.5, abs=1e-12)


def test_virtual_tracking_turns_around_for_a_slot_moving_backwards():
    # Leader reversing at 0.2 m/s: the slot moves backwards (psi_r = pi, v_r = 0.2 >= 0).  A follower on its
    # slot heading 0.1 rad off the leader's heading has e_3 = pi - 0.1: it turns towards heading pi (w > 0 here).
    off = desired(1.0, 0.0, math.pi, 0.0)
    c = control.VirtualTracking(control.KanayamaGains(2.0, 10.0, 6.0)).command(off.lx_d, off.ly_d, 0.1, -0.2, 0.0, off)
    assert c.w == pytest.approx(0.2 * 6.0 * math.sin(math.pi - 0.1), rel=1e-9)
    assert c.w > 0.0


def test_virtual_tracking_standing_slot_is_flagged_not_nan():
    off = desired(1.0, 0.0, math.pi, 0.0)
    c = control.VirtualTracking().command(-2.0, 0.5, 1.0, 0.0, 0.0, off)
    assert c.note == "ref_stopped"
    assert math.isfinite(c.v) and math.isfinite(c.w)
    assert c.w == 0.0  # v_r = 0: Kanayama corrects only e_1 when the reference stands still


# ----------------------------------------------------------------------------- desai_lpsi


def desai_published(lx, ly, e_theta, v_l, w_l, l_t, psi_t, g: control.DesaiGains):
    """Desai, Ostrowski, Kumar (2001) eq. 8 as printed, for a constant target (l_t, psi_t)."""
    px, py = lx + g.d * math.cos(e_theta), ly + g.d * math.sin(e_theta)
    l, psi = math.hypot(px, py), math.atan2(py, px)
    gamma = psi - e_theta  # theta_L + psi - theta_F
    rho = (g.k_l * (l_t - l) + v_l * math.cos(psi)) / math.cos(gamma)
    dpsi = math.remainder(psi_t - psi, 2 * math.pi)
    w = math.cos(gamma) / g.d * (g.k_psi * l * dpsi - v_l * math.sin(psi) + l * w_l + rho * math.sin(gamma))
    v = rho - g.d * w * math.tan(gamma)
    return v, w


@pytest.mark.parametrize(
    "lx, ly, e_theta, v_l, w_l",
    [(-2.3, 0.7, 0.4, 0.15, 0.0), (1.1, -1.9, -1.2, 0.3, 0.0), (-0.4, 2.2, 2.5, 0.1, 0.0)],
)
def test_desai_matches_the_published_formula(lx, ly, e_theta, v_l, w_l):
    # Straight leader, constant offset: the target of the off-axle point is d ahead of the slot (psi_r = 0).
    g = control.DesaiGains(k_l=1.3, k_psi=0.7, d=0.25)
    off = desired(2.0, 0.0, 5 * math.pi / 4, 0.0)
    tx, ty = off.lx_d + g.d, off.ly_d
    v_ref, w_ref = desai_published(lx, ly, e_theta, v_l, w_l, math.hypot(tx, ty), math.atan2(ty, tx), g)
    c = control.DesaiLpsi(g).command(lx, ly, e_theta, v_l, w_l, off)
    assert (c.v, c.w) == pytest.approx((v_ref, w_ref), rel=1e-9, abs=1e-12)
    assert c.note == ""


def test_desai_on_target_drives_with_the_leader():
    # Off-axle point on its target, parallel to a straight leader: v = v_L, w = 0 (hand: u1 = u2 = 0, gamma - psi = 0).
    g = control.DesaiGains(d=0.2)
    off = desired(1.5, 0.0, math.pi, 0.0)
    c = control.DesaiLpsi(g).command(off.lx_d, off.ly_d, 0.0, 0.25, 0.0, off)
    assert c.v == pytest.approx(0.25, abs=1e-12) and c.w == pytest.approx(0.0, abs=1e-12)


def test_desai_reports_its_singularity_instead_of_inf_or_nan():
    g = control.DesaiGains(d=0.2)
    off = desired(1.5, 0.0, math.pi, 0.0)
    law = control.DesaiLpsi(g)
    # l = 0: the off-axle point sits on the leader's centre, the bearing psi is undefined.
    c = law.command(-0.2, 0.0, 0.0, 0.2, 0.05, off)
    assert c.note == "singular" and math.isfinite(c.v) and math.isfinite(c.w)
    # cos gamma = 0: point P = (0, 1.5) straight left of the leader, heading along the leader's, target
    # T = (1, 0) (slot 0.8 m ahead, d = 0.2).  By hand, A = k_l (1 - 1.5) + v_L cos(pi/2) = -0.5,
    # B = 1.5 (0 - pi/2) - v_L sin(pi/2), so v = -B = 0.75 pi + 0.2 and w = A / d = -2.5.
    off_t = desired(0.8, 0.0, 0.0, 0.0)
    c = law.command(-0.2, 1.5, 0.0, 0.2, 0.0, off_t)
    assert c.note == "singular"
    assert (c.v, c.w) == pytest.approx((0.75 * math.pi + 0.2, -2.5), abs=1e-12)
    # The published formulas divide -0.5 by cos gamma ~ 6e-17 and lose the answer to cancellation.
    v_pub, _ = desai_published(-0.2, 1.5, 0.0, 0.2, 0.0, 1.0, 0.0, g)
    assert abs(v_pub - c.v) > 0.1
    # Over a grid through both singular sets, never inf or NaN.
    for lx in np.linspace(-1, 1, 21):
        for eth in np.linspace(-math.pi, math.pi, 13):
            c = law.command(float(lx) - 0.2, 0.0, float(eth), 0.2, 0.1, off)
            assert math.isfinite(c.v) and math.isfinite(c.w)


# ----------------------------------------------------------------------------- arrays == scalars


def _random_inputs(n, seed=3):
    rng = np.random.default_rng(seed)
    return (
        rng.uniform(-4, 4, n),
        rng.uniform(-4, 4, n),
        rng.uniform(-math.pi, math.pi, n),
        rng.uniform(-0.3, 0.5, n),
        rng.uniform(-0.5, 0.5, n),
    )


LAW_OBJECTS = [
    control.LiXiao(beta=control.BetaConstant(0.15)),
    control.LiXiao(beta=control.BetaEq42()),
    control.LiXiao(sign=control.SmoothSign(0.05)),
    control.VirtualTracking(),
    control.DesaiLpsi(),
]


@pytest.mark.parametrize("law", LAW_OBJECTS, ids=lambda x: f"{x.name}-{type(getattr(x, 'beta', x)).__name__}")
@pytest.mark.parametrize("offset", [(2.0, 0.0, 7 * math.pi / 4, 0.0), (1.5, 0.05, 1.0, 0.2 * math.pi)])
def test_array_form_equals_scalar_form(law, offset):
    off = desired(*offset)
    lx, ly, eth, vl, wl = _random_inputs(200)
    v, w, ex, ey, _beta, _f1, _f2, _flag = law.core(NumpyOps, lx, ly, eth, vl, wl, off)
    for i in range(lx.size):
        c = law.command(float(lx[i]), float(ly[i]), float(eth[i]), float(vl[i]), float(wl[i]), off)
        assert v[i] == pytest.approx(c.v, rel=1e-12, abs=1e-12)
        assert w[i] == pytest.approx(c.w, rel=1e-12, abs=1e-12)
        assert (ex[i], ey[i]) == (c.ex, c.ey)


def test_scalar_ops_and_numpy_ops_have_the_same_names():
    names = {n for n in vars(ScalarOps) if not n.startswith("_")}
    assert names <= set(vars(NumpyOps))


# ----------------------------------------------------------------------------- scenario


BASE = """
step: 0.01
duration: 1.0
control: {law: %s}
robots:
  - {name: a, motion: {kind: constant, v: 0.2}}
  - {name: b, leader: a, offset: {l: 1.0, phi: pi}}
  - name: c
    leader: b
    offset: {l: 1.0, phi: pi}
    control: {law: desai_lpsi, desai_lpsi: {d: 0.3, k_l: 2}}
"""


def test_law_is_selected_per_follower_and_paper_law_is_default():
    sc = scenario.parse(BASE % "virtual_tracking")
    assert isinstance(build.build_law(sc.control_of("b")), control.VirtualTracking)
    law_c = build.build_law(sc.control_of("c"))
    assert isinstance(law_c, control.DesaiLpsi) and law_c.gains.d == 0.3 and law_c.gains.k_l == 2.0
    assert scenario.ControlCfg().law == "li_xiao"
    assert isinstance(build.build_law(scenario.ControlCfg()), control.LiXiao)
    assert set(control.LAWS) == set(scenario.LAW_NAMES)
    assert typing.get_args(scenario.LawName) == control.LAW_NAMES  # pydantic's literal is the registry's names


def test_with_law_switches_every_follower():
    sc = scenario.with_law(scenario.parse(BASE % "li_xiao"), "virtual_tracking")
    assert {sc.control_of(n).law for n in ("b", "c")} == {"virtual_tracking"}
    assert sc.control_of("c").desai_lpsi.d == 0.3  # the rest of the override is kept


def test_a_followers_control_overrides_the_fleets_key_by_key():
    text = (BASE % "li_xiao").replace(
        "control: {law: li_xiao}",
        "control: {law: li_xiao, gains: {k1: 5, k2: 2, k3: 1}, limits: {v_max: 0.8, w_max: 2}}",
    )
    sc = scenario.parse(text)
    c = sc.control_of("c")
    assert c.law == "desai_lpsi" and c.desai_lpsi.d == 0.3  # what c sets
    assert (c.limits.v_max, c.limits.w_max) == (0.8, 2.0)  # what it does not: the fleet's, limits above all
    assert c.gains.k1 == 5.0
    assert sc.control_of("b") == sc.control


@pytest.mark.parametrize(
    "text, where",
    [
        (BASE % "pid", "control.law"),
        ((BASE % "li_xiao").replace("{d: 0.3, k_l: 2}", "{d: 0.3, gain: 2}"), "desai_lpsi.gain"),
        ((BASE % "li_xiao").replace("{d: 0.3, k_l: 2}", "{d: -1}"), "desai_lpsi.d"),
        ((BASE % "li_xiao") + "measurement: {drop: 1.5}\n", "measurement.drop"),
        ((BASE % "li_xiao") + "sweep: {lx: [2, 1]}\n", "sweep"),
    ],
)
def test_bad_law_sections_are_scenario_errors(text, where):
    with pytest.raises(scenario.ScenarioError) as e:
        scenario.parse(text, "x.yaml")
    assert where in str(e.value)
