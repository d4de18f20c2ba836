"""Desired offsets of a follower from its leader, eqs. (3)-(6).

A profile gives l^d(t) [m] and phi^d(t) [rad; CCW from the leader's heading]
and their rates; ``desired`` projects them on the leader's body axes:

  l_x^d = l^d cos phi^d,  l_y^d = l^d sin phi^d                          (3)
  l_x^d' = l^d' cos phi^d - l^d phi^d' sin phi^d                         (4)
  l_y^d' = l^d' sin phi^d + l^d phi^d' cos phi^d                         (5)

with (6) the special case l^d' = 0.  A new profile only has to provide
``polar(t) -> (l, l_dot, phi, phi_dot)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple, Protocol


class DesiredOffset(NamedTuple):
    """The desired offset at one instant; lengths [m], angles [rad], rates per second."""

    l: float
    l_dot: float
    phi: float
    phi_dot: float
    lx_d: float
    ly_d: float
    lx_d_dot: float
    ly_d_dot: float


def desired(l_d: float, l_d_dot: float, phi_d: float, phi_d_dot: float) -> DesiredOffset:
    """Eqs. (3)-(5): Cartesian desired offset and its rates from the polar one."""
    c = math.cos(phi_d)
    s = math.sin(phi_d)
    return tuple.__new__(
        DesiredOffset,
        (
            l_d,
            l_d_dot,
            phi_d,
            phi_d_dot,
            l_d * c,
            l_d * s,
            l_d_dot * c - l_d * phi_d_dot * s,
            l_d_dot * s + l_d * phi_d_dot * c,
        ),
    )


class OffsetProfile(Protocol):
    """Anything that gives the polar desired offset at time t [s]."""

    def polar(self, t: float) -> tuple[float, float, float, float]:
        """(l^d [m], l^d' [m/s], phi^d [rad], phi^d' [rad/s]) at time t."""
        ...

    def at(self, t: float) -> DesiredOffset: ...


@dataclass(frozen=True, slots=True)
class ConstantRateOffset:
    """l^d and phi^d each constant or changing at a constant rate.

    l^d(t) = l0 + l_rate t, phi^d(t) = phi0 + phi_rate t.  The paper's cases 2 and 4
    use phi_rate = 0.1 pi and 0.2 pi rad/s with l_rate = 0 (eq. 6).
    """

    l0: float
    phi0: float
    l_rate: float = 0.0
    phi_rate: float = 0.0
    _fixed: DesiredOffset | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        # A constant offset (both rates 0, as most formations) is computed once: every step asks for it.
        if self.l_rate == 0.0 and self.phi_rate == 0.0:
            object.__setattr__(self, "_fixed", desired(self.l0, 0.0, self.phi0, 0.0))

    def polar(self, t: float) -> tuple[float, float, float, float]:
        return (self.l0 + self.l_rate * t, self.l_rate, self.phi0 + self.phi_rate * t, self.phi_rate)

    def at(self, t: float) -> DesiredOffset:
        f = self._fixed
        return f if f is not None else desired(*self.polar(t))
