"""The paper's law (30), (33), (35), (36), f1/f2 (19)-(20), beta (42), V (26), limits."""

import math

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from fleet.control import BetaConstant, BetaEq42, Gains, Limits, LiXiao, SmoothSign, f1_f2, lyapunov, sign_exact
from fleet.model import relative_rates
from fleet.offset import ConstantRateOffset, desired

PAPER = Gains(10.0, 3.9, 1.5)


def test_law_33_36_hand_computed():
    # lx = 0.5, ly = 0.3, e_th = 0.2; leader v = 0.15, w = 0.1; l^d = 2, phi^d = pi/2; beta = 0.15.
    # e_x = 0 - 0.5 = -0.5, e_y = 2 - 0.3 = 1.7, E = 1 + 0.25 + 2.89 = 4.14
    # w = 0.1 - 10 * 0.2 - (3.9 / 4.14) * 2.89 * sign(0.2) = -1.9 - 2.7224637681 = -4.6224637681   (36)
    # v = 1.5 * (-0.5 cos 0.2 - 1.7 sin 0.2) + 0.15 = 1.5 * (-0.8277711513) + 0.15 = -1.0916567270 (33)
    # V = ln(4.14) / 2 + 0.2^2 / 2 = 0.7103479 + 0.02 = 0.7303479                                    (26)
    # f1 = 0 - 0.1 * 2 + 0.15 = -0.05, f2 = 0.1 * 2 cos(pi/2) = 0                                    (19), (20)
    law = LiXiao(PAPER, BetaConstant(0.15))
    c = law.command(0.5, 0.3, 0.2, 0.15, 0.1, desired(2.0, 0.0, math.pi / 2, 0.0))
    assert c.ex == pytest.approx(-0.5)
    assert c.ey == pytest.approx(1.7)
    assert c.w == pytest.approx(-4.6224637681, abs=1e-9)
    assert c.v == pytest.approx(-1.0916567270, abs=1e-9)
    assert pytest.approx(0.7303479, abs=1e-6) == c.V
    assert c.f1 == pytest.approx(-0.05)
    assert c.f2 == pytest.approx(0.0, abs=1e-12)
    assert c.beta == 0.15


def test_beta_42_hand_computed():
    # Same state: D = e_x cos e_th + e_y sin e_th = -0.4900332889 + 0.3377378624 = -0.1522954265
    # beta = (e_x f1 + e_y f2 + e_y^2) / D = (0.025 + 0 + 2.89) / -0.1522954265 = -19.14043...
    law = LiXiao(PAPER, BetaEq42())
    c = law.command(0.5, 0.3, 0.2, 0.15, 0.1, desired(2.0, 0.0, math.pi / 2, 0.0))
    assert c.beta == pytest.approx(2.915 / -0.1522954265, rel=1e-8)
    assert c.note == ""


def test_beta_42_eps_rule_fires_only_at_exact_zero():
    # e_x = e_y = 0 makes the denominator exactly 0: eps = 1 is used, beta = 0 / 1.
    beta, fired = BetaEq42(1.0)(0.0, 0.0, 0.3, 0.2, 0.1)
    assert fired and beta == 0.0
    beta, fired = BetaEq42(1.0)(1e-12, 0.0, 0.0, 0.2, 0.1)
    assert not fired and beta == pytest.approx((1e-12 * 0.2) / 1e-12)


def test_sign_is_exact_by_default_and_smooth_on_request():
    assert [sign_exact(x) for x in (-2.0, 0.0, 3.0)] == [-1, 0, 1]
    s = SmoothSign(0.1)
    assert s(0.0) == 0.0
    assert s(0.1) == pytest.approx(math.tanh(1.0))
    law = LiXiao(PAPER, BetaConstant(0.0), sign=s)
    c = law.command(0.5, 0.3, 0.05, 0.0, 0.0, desired(2.0, 0.0, math.pi / 2, 0.0))
    E = 1 + 0.25 + 1.7**2
    assert c.w == pytest.approx(-10 * 0.05 - 3.9 / E * 1.7**2 * math.tanh(0.5))


@pytest.mark.parametrize("k", [(0.0, 3.9, 1.5), (10, -1, 1.5), (10, 1.5, 1.5), (10, 1.0, 1.5), (math.nan, 3.9, 1.5)])
def test_gains_enforce_k1_positive_and_k2_gt_k3_gt_0(k):
    with pytest.raises(ValueError):
        Gains(*k)


def test_f1_f2_use_the_corrected_derivative():
    """(19), (20) with l^d phi^d' (docs/paper.md), i.e. f1 = l_x^d' - w_L l_y^d + v_L, f2 = l_y^d' + w_L l_x^d."""
    l, ldot, phi, phidot, vl, wl = 2.0, 0.1, 0.3, 0.5, 0.2, 0.3
    f1, f2 = f1_f2(desired(l, ldot, phi, phidot), vl, wl)
    assert f1 == pytest.approx(ldot * math.cos(phi) - l * phidot * math.sin(phi) - wl * l * math.sin(phi) + vl)
    assert f2 == pytest.approx(ldot * math.sin(phi) + l * phidot * math.cos(phi) + wl * l * math.cos(phi))


def test_offset_rates_4_5_are_derivatives_of_3():
    prof = ConstantRateOffset(2.0, 0.7, l_rate=0.05, phi_rate=0.2 * math.pi)
    t, h = 3.0, 1e-6
    a, b, m = prof.at(t + h), prof.at(t - h), prof.at(t)
    assert (a.lx_d - b.lx_d) / (2 * h) == pytest.approx(m.lx_d_dot, rel=1e-6)
    assert (a.ly_d - b.ly_d) / (2 * h) == pytest.approx(m.ly_d_dot, rel=1e-6)
    assert m.lx_d == pytest.approx(m.l * math.cos(m.phi))


err = st.floats(min_value=-5, max_value=5, allow_nan=False)
eth = st.floats(min_value=-3.1, max_value=3.1, allow_nan=False)


def _vdot(law, lx, ly, e_theta, vl, wl, off):
    """V' by the chain rule through the model (13)-(15), i.e. eq. (27)."""
    c = law.command(lx, ly, e_theta, vl, wl, off)
    dlx, dly, deth = relative_rates(lx, ly, e_theta, vl, wl, c.v, c.w)
    dex, dey = off.lx_d_dot - dlx, off.ly_d_dot - dly
    E = 1 + c.ex**2 + c.ey**2
    return (c.ex * dex + c.ey * dey) / E + c.e_theta * deth, c


@settings(max_examples=300)
@given(err, err, eth, st.floats(0, 0.5), st.floats(-0.5, 0.5), st.floats(0, 2 * math.pi), st.floats(-0.5, 0.5))
def test_vdot_with_beta_42_equals_43_and_is_negative(lx, ly, e_theta, vl, wl, phi, phidot):
    """With (42), V' is exactly the right side of (43) where its denominator is not 0: V' <= 0."""
    off = desired(2.0, 0.0, phi, phidot)
    law = LiXiao(PAPER, BetaEq42())
    ex, ey = off.lx_d - lx, off.ly_d - ly
    assume(abs(ex * math.cos(e_theta) + ey * math.sin(e_theta)) > 1e-3)
    vdot, c = _vdot(law, lx, ly, e_theta, vl, wl, off)
    E = 1 + ex**2 + ey**2
    gamma2 = 3.9 * abs(e_theta) - 1.5 * math.sin(e_theta) ** 2  # (39)
    rhs = -10 * e_theta**2 - 1.5 / E * ex**2 * math.cos(e_theta) ** 2 - ey**2 / E * (gamma2 + 1)  # (43)
    assert vdot == pytest.approx(rhs, rel=1e-6, abs=1e-6 * (1 + abs(c.beta)))
    assert vdot <= 1e-9


@settings(max_examples=300)
@given(err, err, eth)
def test_vdot_nonpositive_when_f_terms_and_beta_vanish(lx, ly, e_theta):
    """Leader at rest, constant offset, beta = 0: f1 = f2 = 0 and (38) gives V' <= 0."""
    off = desired(1.5, 0.0, 0.8, 0.0)
    vdot, _ = _vdot(LiXiao(PAPER, BetaConstant(0.0)), lx, ly, e_theta, 0.0, 0.0, off)
    assert vdot <= 1e-12


def test_limits_saturate_after_the_law():
    lim = Limits(v_max=1.0, w_max=2.0)
    assert lim.apply(5.0, -9.0, 0.0, 0.0, 0.01) == (1.0, -2.0)
    assert lim.apply(-5.0, 1.0, 0.0, 0.0, 0.01) == (-1.0, 1.0)
    assert Limits(v_max=1.0, v_min=0.0).apply(-0.5, 0.0, 0.0, 0.0, 0.01) == (0.0, 0.0)
    assert Limits().apply(123.0, -45.0, 0.0, 0.0, 0.01) == (123.0, -45.0)


def test_acceleration_limits_ramp_from_previous_command():
    lim = Limits(v_max=1.0, w_max=2.0, a_max=0.5, alpha_max=4.0)
    v, w = lim.apply(1.0, 2.0, 0.0, 0.0, 0.1)
    assert (v, w) == pytest.approx((0.05, 0.4))


def test_lyapunov_26():
    assert lyapunov(0.0, 0.0, 0.0) == 0.0
    assert lyapunov(1.0, 2.0, 0.5) == pytest.approx(0.5 * math.log(6.0) + 0.125)
