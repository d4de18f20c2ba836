"""Control laws behind one interface, the paper's first (Li & Xiao, Section 3).

A law maps the relative state of a pair to the follower's command:

    law.core(m, lx, ly, e_theta, v_l, w_l, off) -> LawOut      (floats or arrays, ``fleet.ops``)
    law.command(lx, ly, e_theta, v_l, w_l, off) -> Command     (floats, with V and the note)

with ``lx, ly`` [m; leader body frame], ``e_theta`` [rad], the leader's speed
``v_l`` [m/s] and turn rate ``w_l`` [rad/s], and the desired offset ``off``
(eqs. 3-5, with its rates).  Every law the project offers can be written from
those numbers alone, and each is written once (``core``), so the simulator, the
follower process and the batch engine all run the same arithmetic.  Actuator limits
are applied afterwards by ``Limits.apply``; they are not part of any law.
``LAWS`` is the one registry of law names.

Pure math: no I/O, no clock.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar, NamedTuple, Protocol

from fleet.offset import DesiredOffset
from fleet.ops import ScalarOps


class Command(NamedTuple):
    """A law's output before actuator limits.

    ``v`` [m/s] and ``w`` [rad/s] are the follower's commanded speed and turn rate;
    ``ex``, ``ey`` [m] and ``e_theta`` [rad] the errors the law saw; ``beta`` [m/s]
    the feed-forward speed term of (33) (0 for laws without one); ``V`` the
    Lyapunov function (26) evaluated at these errors; ``f1``, ``f2`` [m/s] of
    (19), (20); ``note`` a short flag (e.g. ``"eps"`` when (42)'s eps rule fired,
    ``"singular"`` for a guarded singularity), empty otherwise.
    """

    v: float
    w: float
    ex: float
    ey: float
    e_theta: float
    beta: float
    V: float
    f1: float
    f2: float
    note: str = ""


class LawOut(NamedTuple):
    """A law core's output, floats or arrays alike: ``v`` [m/s], ``w`` [rad/s], the leader-frame errors
    ``ex``, ``ey`` [m], ``beta`` [m/s] of (33) (0 for laws without one), ``f1``, ``f2`` [m/s] of (19),
    (20), and ``flag`` (bool or bool array): the law's note applies (``LawBase.flag_note``)."""

    v: Any
    w: Any
    ex: Any
    ey: Any
    beta: Any
    f1: Any
    f2: Any
    flag: Any


_new = tuple.__new__  # a NamedTuple from a tuple, without its slower keyword __new__ (every step makes one)


class ControlLaw(Protocol):
    """The one interface every formation law implements."""

    flag_note: ClassVar[str]  # the note a set ``LawOut.flag`` stands for

    @property
    def name(self) -> str: ...

    def core(self, m: Any, lx: Any, ly: Any, e_theta: Any, v_l: Any, w_l: Any, off: DesiredOffset) -> LawOut: ...

    def command(self, lx: float, ly: float, e_theta: float, v_l: float, w_l: float, off: DesiredOffset) -> Command: ...


class LawBase:
    """``command`` from ``core``: the scalar call with eq. (26)'s V and the law's note."""

    __slots__ = ()
    flag_note: ClassVar[str] = ""

    def core(self, m: Any, lx: Any, ly: Any, e_theta: Any, v_l: Any, w_l: Any, off: DesiredOffset) -> LawOut:
        raise NotImplementedError

    def command(self, lx: float, ly: float, e_theta: float, v_l: float, w_l: float, off: DesiredOffset) -> Command:
        o = self.core(ScalarOps, lx, ly, e_theta, v_l, w_l, off)
        note = self.flag_note if o.flag else ""
        return Command(o.v, o.w, o.ex, o.ey, e_theta, o.beta, lyapunov(o.ex, o.ey, e_theta), o.f1, o.f2, note)


# --------------------------------------------------------------------------- paper's pieces


@dataclass(frozen=True, slots=True)
class Gains:
    """Gains of (30), (33), (35): k1 > 0 [1/s], k2 > k3 > 0 [1/s]."""

    k1: float = 10.0
    k2: float = 3.9
    k3: float = 1.5

    def __post_init__(self) -> None:
        for name in ("k1", "k2", "k3"):
            val = getattr(self, name)
            if not math.isfinite(val) or val <= 0.0:
                raise ValueError(f"{name} must be a finite number > 0, got {val!r}")
        if not self.k2 > self.k3:
            # (38)-(39): k2 |e_th| >= k3 sin^2 e_th needs k2 > k3.
            raise ValueError(
                f"k2 must be greater than k3 (the proof's condition after (36)), got k2={self.k2}, k3={self.k3}"
            )


def f1_f2(off: DesiredOffset, v_l: float, w_l: float) -> tuple[float, float]:
    """Eqs. (19), (20) with the text's slip corrected (l^d phi^d', not l^d' phi^d'; docs/paper.md):

    f1 = l^d' cos phi^d - l^d phi^d' sin phi^d - w_L l^d sin phi^d + v_L
    f2 = l^d' sin phi^d + l^d phi^d' cos phi^d + w_L l^d cos phi^d

    Written through (4), (5): f1 = l_x^d' - w_L l_y^d + v_L, f2 = l_y^d' + w_L l_x^d.
    """
    return off.lx_d_dot - w_l * off.ly_d + v_l, off.ly_d_dot + w_l * off.lx_d


def lyapunov(ex: float, ey: float, e_theta: float) -> float:
    """Eq. (26): V = 1/2 ln(1 + e_x^2 + e_y^2) + 1/2 e_theta^2."""
    return 0.5 * math.log1p(ex * ex + ey * ey) + 0.5 * e_theta * e_theta


def sign_exact(x: float) -> float:
    """sign() of (35)/(36) as the paper has it: -1, 0 or +1."""
    return (x > 0.0) - (x < 0.0)


@dataclass(frozen=True, slots=True)
class SmoothSign:
    """tanh(x / width): a smooth stand-in for sign() to study the chattering the paper mentions."""

    width: float

    def __post_init__(self) -> None:
        if not self.width > 0.0:
            raise ValueError(f"width must be > 0, got {self.width!r}")

    def __call__(self, x: float) -> float:
        return math.tanh(x / self.width)


@dataclass(frozen=True, slots=True)
class BetaConstant:
    """beta of (33) as a constant [m/s] (the paper: "a constant or bounded function")."""

    value: float

    def __call__(self, ex: float, ey: float, e_theta: float, f1: float, f2: float) -> tuple[float, bool]:
        return self.value, False


@dataclass(frozen=True, slots=True)
class BetaFeedforward:
    """beta = f1 of (19): the slot's speed along the leader's heading [m/s].

    Not in the paper, but within its terms: f1 is bounded whenever v_L, w_L, l^d and phi^d'
    are, so (41) still applies.  Once e_th = 0, (21)-(22) with this beta read
    e_x' = -k3 e_x + w_L e_y and e_y' = -w_L e_x + f2: for a constant w_L != 0 and f2 = 0
    (a circle, phi^d = +-pi/2) that is asymptotically stable (s^2 + k3 s + w_L^2 = 0), so the
    follower reaches its slot.  A constant beta != f1 instead settles where w_L e_y = beta - f1,
    and on a straight line (w_L = 0) e_y stays wherever it is, whatever beta.
    """

    def __call__(self, ex: float, ey: float, e_theta: float, f1: float, f2: float) -> tuple[float, bool]:
        return f1, False


@dataclass(frozen=True, slots=True)
class BetaEq42:
    """Eq. (42): beta = (e_x f1 + e_y f2 + e_y^2) / (e_x cos e_th + e_y sin e_th + eps).

    The paper's eps rule: eps = ``eps`` (1 in the paper) only when the denominator is
    exactly 0, else 0.  The denominator does pass near 0, so beta is unbounded:
    this choice is only usable behind actuator saturation (docs/paper.md).
    Returns (beta, eps_fired).
    """

    eps: float = 1.0

    def __call__(self, ex: float, ey: float, e_theta: float, f1: float, f2: float) -> tuple[float, bool]:
        den = ex * math.cos(e_theta) + ey * math.sin(e_theta)
        fired = den == 0.0
        if fired:
            den = self.eps
        return (ex * f1 + ey * f2 + ey * ey) / den, fired


SignFn = Callable[[float], float]  # sign_exact or SmoothSign


@dataclass(frozen=True, slots=True)
class LiXiao(LawBase):
    """The paper's law, eqs. (30), (33), (35), (36).

    w_F = w_L - k1 e_th + alpha,  alpha = -(k2 / E) e_y^2 sign(e_th)      (30), (35) -> (36)
    v_F = k3 (e_x cos e_th - e_y sin e_th) + beta                         (33)
    with e_x = l_x^d - l_x, e_y = l_y^d - l_y, E = 1 + e_x^2 + e_y^2 (28).
    ``flag``: (42)'s eps rule fired.
    """

    gains: Gains = field(default_factory=Gains)
    beta: BetaConstant | BetaEq42 | BetaFeedforward = field(default_factory=lambda: BetaConstant(0.0))
    sign: SignFn = sign_exact
    name: str = "li_xiao"
    flag_note: ClassVar[str] = "eps"

    def core(self, m: Any, lx: Any, ly: Any, e_theta: Any, v_l: Any, w_l: Any, off: DesiredOffset) -> LawOut:
        ex = off.lx_d - lx
        ey = off.ly_d - ly
        e2 = ex * ex + ey * ey
        big_e = 1.0 + e2
        f1, f2 = f1_f2(off, v_l, w_l)
        ce = m.cos(e_theta)
        se = m.sin(e_theta)
        b = self.beta
        if isinstance(b, BetaEq42):
            den = ex * ce + ey * se
            fired = den == 0.0
            beta = (ex * f1 + ey * f2 + ey * ey) / m.where(fired, b.eps, den)
        elif isinstance(b, BetaFeedforward):
            beta, fired = f1, m.fabs(ex) < 0.0  # never: a False of the operands' shape
        else:
            beta, fired = b.value, m.fabs(ex) < 0.0
        s = self.sign
        sg = m.tanh(e_theta / s.width) if isinstance(s, SmoothSign) else m.sign(e_theta)
        g = self.gains
        w = w_l - g.k1 * e_theta - (g.k2 / big_e) * ey * ey * sg
        v = g.k3 * (ex * ce - ey * se) + beta
        return _new(LawOut, (v, w, ex, ey, beta, f1, f2, fired))

    @classmethod
    def from_config(cls, c: Any) -> LiXiao:
        """From a scenario's control section (``fleet.scenario.ControlCfg``)."""
        beta: BetaConstant | BetaEq42 | BetaFeedforward
        if c.beta.kind == "constant":
            beta = BetaConstant(c.beta.value)
        elif c.beta.kind == "eq42":
            beta = BetaEq42(c.beta.eps)
        else:
            beta = BetaFeedforward()
        sign: SignFn = sign_exact if c.sign.kind == "exact" else SmoothSign(c.sign.width or 0.0)
        return cls(Gains(c.gains.k1, c.gains.k2, c.gains.k3), beta, sign)


# --------------------------------------------------------------------------- limits


@dataclass(frozen=True, slots=True)
class Limits:
    """Actuator limits applied after the law: |v| <= v_max [m/s], |w| <= w_max [rad/s],
    and optionally |dv/dt| <= a_max [m/s^2], |dw/dt| <= alpha_max [rad/s^2].

    ``None`` means no limit.  Reverse is allowed down to -v_max unless ``v_min`` says
    otherwise (an ackermann rover or a robot that must not reverse sets v_min = 0).
    """

    v_max: float | None = None
    w_max: float | None = None
    v_min: float | None = None
    a_max: float | None = None
    alpha_max: float | None = None

    def apply(self, v: Any, w: Any, v_prev: Any, w_prev: Any, dt: float, m: Any = ScalarOps) -> tuple[Any, Any]:
        """Saturate (v, w) (floats, or arrays with ``m = NumpyOps``); rate limits act relative to the
        previous applied command over dt [s]."""
        if self.a_max is not None:
            dv = self.a_max * dt
            v = m.minimum(m.maximum(v, v_prev - dv), v_prev + dv)
        if self.alpha_max is not None:
            dw = self.alpha_max * dt
            w = m.minimum(m.maximum(w, w_prev - dw), w_prev + dw)
        if self.v_max is not None:
            lo = -self.v_max if self.v_min is None else self.v_min
            v = m.minimum(m.maximum(v, lo), self.v_max)
        elif self.v_min is not None:
            v = m.maximum(v, self.v_min)
        if self.w_max is not None:
            w = m.minimum(m.maximum(w, -self.w_max), self.w_max)
        return v, w

    @classmethod
    def from_config(cls, c: Any) -> Limits:
        """From a scenario's control section (``fleet.scenario.ControlCfg``)."""
        lim = c.limits
        return cls(lim.v_max, lim.w_max, lim.v_min, lim.a_max, lim.alpha_max)


# --------------------------------------------------------------------------- laws that hold


def slot_reference(m, v_l, w_l, off: DesiredOffset, v_stop: float):
    """The follower's slot as a virtual reference robot, in the leader's body axes.

    The slot is s = p_L + R(th_L) (l_x^d, l_y^d).  Its velocity, written in the
    leader's axes, is (f1, f2) of (19), (20):

      f1 = l_x^d' - w_L l_y^d + v_L,   f2 = l_y^d' + w_L l_x^d

    so the reference robot drives at v_r = |(f1, f2)| >= 0 along the bearing
    psi_r = atan2(f2, f1) from the leader's heading, and turns at

      w_r = w_L + psi_r',  psi_r' = (f1 f2' - f2 f1') / (f1^2 + f2^2)

    with f1' = l_x^d'' - w_L l_y^d', f2' = l_y^d'' + w_L l_x^d' (the leader's
    acceleration is unknown to a follower and taken as 0; l^d'' = phi^d'' = 0, true
    for every offset profile the project has).  The denominator is kept above
    v_stop^2.  A slot that moves backwards relative to the leader is followed by
    *turning around*: v_r is never negative, psi_r points where the slot goes.

    Returns (f1, f2, v_r, cos psi_r, sin psi_r, psi_r').
    """
    f1 = off.lx_d_dot - w_l * off.ly_d + v_l
    f2 = off.ly_d_dot + w_l * off.lx_d
    c = math.cos(off.phi)
    s = math.sin(off.phi)
    pd = off.phi_dot
    ld = off.l_dot
    lx_dd = -2.0 * ld * pd * s - off.l * pd * pd * c
    ly_dd = 2.0 * ld * pd * c - off.l * pd * pd * s
    f1d = lx_dd - w_l * off.ly_d_dot
    f2d = ly_dd + w_l * off.lx_d_dot
    vr2 = f1 * f1 + f2 * f2
    v_r = m.sqrt(vr2)
    moving = v_r > 0.0
    vr_safe = m.where(moving, v_r, 1.0)
    # Bearing of the slot's motion; straight ahead (the leader's heading) when it stands still.
    cr = m.where(moving, f1 / vr_safe, 1.0)
    sr = m.where(moving, f2 / vr_safe, 0.0)
    psi_dot = (f1 * f2d - f2 * f1d) / m.maximum(vr2, v_stop * v_stop)
    return f1, f2, v_r, cr, sr, psi_dot


@dataclass(frozen=True, slots=True)
class KanayamaGains:
    """Gains of Kanayama et al. (1990): kx [1/s], ky [1/m^2], kth [1/m]; v_stop [m/s] guards psi_r'."""

    kx: float = 2.0
    ky: float = 10.0
    kth: float = 6.0
    v_stop: float = 1e-3

    def __post_init__(self) -> None:
        for name in ("kx", "ky", "kth", "v_stop"):
            val = getattr(self, name)
            if not math.isfinite(val) or val <= 0.0:
                raise ValueError(f"{name} must be a finite number > 0, got {val!r}")


def virtual_tracking_core(m, lx, ly, e_theta, v_l, w_l, off: DesiredOffset, g: KanayamaGains):
    """Kanayama's tracking law on the slot (see ``VirtualTracking``); returns (v, w, ex, ey, f1, f2, v_r)."""
    f1, f2, v_r, cr, sr, psi_dot = slot_reference(m, v_l, w_l, off, g.v_stop)
    ex = off.lx_d - lx
    ey = off.ly_d - ly
    ce = m.cos(e_theta)
    se = m.sin(e_theta)
    # Posture error in the follower's frame: rotate the leader-frame error by -e_theta.
    e1 = ce * ex + se * ey
    e2 = ce * ey - se * ex
    # Heading error th_r - th_F = psi_r - e_theta, through its cosine and sine.
    c3 = cr * ce + sr * se
    s3 = sr * ce - cr * se
    v = v_r * c3 + g.kx * e1
    w = (w_l + psi_dot) + v_r * (g.ky * e2 + g.kth * s3)
    return v, w, ex, ey, f1, f2, v_r


@dataclass(frozen=True, slots=True)
class VirtualTracking(LawBase):
    """Kanayama, Kimura, Miyazaki, Noguchi (1990), applied to the follower's slot.

    The slot (l_x^d, l_y^d) in the leader's frame is a virtual reference robot with
    speed v_r, heading th_r = th_L + psi_r and turn rate w_r (``slot_reference``).
    With the posture error in the follower's frame

      (e_1, e_2) = R(-e_th) (e_x, e_y),   e_3 = th_r - th_F = psi_r - e_th

    the law is Kanayama's (eq. 6 of the 1990 paper):

      v = v_r cos e_3 + K_x e_1
      w = w_r + v_r (K_y e_2 + K_th sin e_3)

    V_K = (e_1^2 + e_2^2)/2 + (1 - cos e_3)/K_y gives V_K' = -K_x e_1^2 - v_r K_th sin^2 e_3 / K_y <= 0:
    global convergence while the slot keeps moving (v_r > 0, persistently).  When the
    slot stands still (v_r = 0) only e_1 is corrected (Brockett: no smooth static law
    can do better).  A slot moving backwards is tracked by turning around (v_r >= 0).
    ``ex``, ``ey``, ``e_theta`` in the Command are the paper's (leader-frame) errors, so
    every law is measured the same way; ``beta`` is 0; ``V`` is eq. (26).
    """

    gains: KanayamaGains = field(default_factory=KanayamaGains)
    name: str = "virtual_tracking"
    flag_note: ClassVar[str] = "ref_stopped"

    def core(self, m: Any, lx: Any, ly: Any, e_theta: Any, v_l: Any, w_l: Any, off: DesiredOffset) -> LawOut:
        """``flag``: the slot stands still (v_r < v_stop)."""
        v, w, ex, ey, f1, f2, v_r = virtual_tracking_core(m, lx, ly, e_theta, v_l, w_l, off, self.gains)
        return _new(LawOut, (v, w, ex, ey, 0.0, f1, f2, v_r < self.gains.v_stop))

    @classmethod
    def from_config(cls, c: Any) -> VirtualTracking:
        vt = c.virtual_tracking
        return cls(KanayamaGains(vt.kx, vt.ky, vt.kth, vt.v_stop))


@dataclass(frozen=True, slots=True)
class DesaiGains:
    """Gains of the l-psi controller: k_l, k_psi [1/s]; d [m] the off-axle point; guards l_min [m], cos_min."""

    k_l: float = 1.0
    k_psi: float = 1.0
    d: float = 0.2
    l_min: float = 1e-3
    cos_min: float = 1e-3
    v_stop: float = 1e-3

    def __post_init__(self) -> None:
        for name in ("k_l", "k_psi", "d", "l_min", "cos_min", "v_stop"):
            val = getattr(self, name)
            if not math.isfinite(val) or val <= 0.0:
                raise ValueError(f"{name} must be a finite number > 0, got {val!r}")


def desai_lpsi_core(m, lx, ly, e_theta, v_l, w_l, off: DesiredOffset, g: DesaiGains):
    """Desai's l-psi law (see ``DesaiLpsi``); returns (v, w, ex, ey, f1, f2, singular)."""
    d = g.d
    f1, f2, _v_r, cr, sr, psi_dot = slot_reference(m, v_l, w_l, off, g.v_stop)
    # Target of the follower's off-axle point: d ahead of the slot along the slot's motion,
    # so that zero (l, psi) error with the heading settled puts the robot's centre on the slot.
    tx = off.lx_d + d * cr
    ty = off.ly_d + d * sr
    tdx = off.lx_d_dot - d * psi_dot * sr
    tdy = off.ly_d_dot + d * psi_dot * cr
    lt2 = tx * tx + ty * ty
    lt = m.sqrt(lt2)
    lt_dot = (tx * tdx + ty * tdy) / m.maximum(lt, g.l_min)
    psit_dot = (tx * tdy - ty * tdx) / m.maximum(lt2, g.l_min * g.l_min)
    # The follower's off-axle point P in the leader's frame, in polar form (l, psi).
    ce = m.cos(e_theta)
    se = m.sin(e_theta)
    px = lx + d * ce
    py = ly + d * se
    l = m.sqrt(px * px + py * py)
    bad_l = (l < g.l_min) | (lt < g.l_min)  # bitwise or: works on bools and on arrays
    # (cos psi, sin psi); below l_min, where psi is undefined, a vector shorter than 1 that keeps
    # the command finite (and the record is flagged singular).
    l_safe = m.maximum(l, g.l_min)
    cp = px / l_safe
    sp = py / l_safe
    # gamma = th_L + psi - th_F = psi - e_theta
    cg = cp * ce + sp * se
    sg = sp * ce - cp * se
    # psi^d - psi wrapped to (-pi, pi]: the angle from P to T; undefined (held at 0) when l or l^d -> 0.
    e_psi = m.where(bad_l, 0.0, m.atan2(px * ty - py * tx, px * tx + py * ty))
    u1 = lt_dot + g.k_l * (lt - l)
    u2 = psit_dot + g.k_psi * e_psi
    a = u1 + v_l * cp
    b = l * (u2 + w_l) - v_l * sp
    v = cg * a - sg * b
    w = (sg * a + cg * b) / d
    ex = off.lx_d - lx
    ey = off.ly_d - ly
    singular = bad_l | (m.fabs(cg) < g.cos_min)
    return v, w, ex, ey, f1, f2, singular


@dataclass(frozen=True, slots=True)
class DesaiLpsi(LawBase):
    """The l-psi controller of Desai, Ostrowski and Kumar (ICRA 1998; IEEE T-RA 17(6), 2001).

    The follower's off-axle point P (distance d ahead of its axle) is held at distance l
    and bearing psi from the leader's centre.  With gamma = th_L + psi - th_F, their
    kinematics are (Desai 2001, eq. 3)

      l'   = v_F cos gamma - v_L cos psi + d w_F sin gamma
      psi' = (v_L sin psi - v_F sin gamma + d w_F cos gamma - l w_L) / l

    and input-output linearization imposes l' = l_t' + k_l (l_t - l),
    psi' = psi_t' + k_psi (psi_t - psi).  The published law (eq. 8)

      rho = (k_l (l^d - l) + v_L cos psi) / cos gamma
      w_F = cos gamma / d (k_psi l (psi^d - psi) - v_L sin psi + l w_L + rho sin gamma)
      v_F = rho - d w_F tan gamma

    divides by cos gamma; it is computed here in the equivalent form obtained by
    inverting the decoupling matrix (determinant d, never 0):

      A = u1 + v_L cos psi,  B = l (u2 + w_L) - v_L sin psi
      v_F = A cos gamma - B sin gamma,  w_F = (A sin gamma + B cos gamma) / d

    (with the desired rates added as feed-forward).  The target (l_t, psi_t) is the point
    d ahead of the slot along the slot's motion (``slot_reference``), so the robot's
    centre ends on the slot.  Singularities, guarded and reported with
    ``note = "singular"``: l < l_min, where psi is undefined (psi error held at 0), and
    |cos gamma| < cos_min, where the published formulas divide by ~0.  The command
    stays finite.  Stability is local (zero dynamics of the heading), as the paper says.
    """

    gains: DesaiGains = field(default_factory=DesaiGains)
    name: str = "desai_lpsi"
    flag_note: ClassVar[str] = "singular"

    def core(self, m: Any, lx: Any, ly: Any, e_theta: Any, v_l: Any, w_l: Any, off: DesiredOffset) -> LawOut:
        """``flag``: a singularity was guarded."""
        v, w, ex, ey, f1, f2, singular = desai_lpsi_core(m, lx, ly, e_theta, v_l, w_l, off, self.gains)
        return _new(LawOut, (v, w, ex, ey, 0.0, f1, f2, singular))

    @classmethod
    def from_config(cls, c: Any) -> DesaiLpsi:
        ds = c.desai_lpsi
        return cls(DesaiGains(ds.k_l, ds.k_psi, ds.d, ds.l_min, ds.cos_min, ds.v_stop))


# The one registry of laws: a scenario's ``control.law`` names one of these.
LAWS: dict[str, type[LiXiao] | type[VirtualTracking] | type[DesaiLpsi]] = {
    "li_xiao": LiXiao,
    "virtual_tracking": VirtualTracking,
    "desai_lpsi": DesaiLpsi,
}
LAW_NAMES: tuple[str, ...] = tuple(LAWS)
