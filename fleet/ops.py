"""The few operations the shared cores use, on floats (``ScalarOps``) or numpy arrays (``NumpyOps``).

The follower step, eq. (1), the laws, the limits and the unicycle step are each written
once, as functions of an ops namespace ``m``: `fleet sim`, the follower process and
`fleet compare` pass ``ScalarOps``, the batch engine (`fleet sweep`) passes ``NumpyOps``
over arrays of samples.  Both run the same arithmetic in the same order, so they cannot
drift apart.  Guards are written with ``m.where`` on safe operands (both branches are
evaluated), and boolean masks combine with ``&`` / ``|``, which work on bools and arrays.

Pure math: no I/O, no clock.
"""

from __future__ import annotations

import math

import numpy as np

_PI = math.pi
_TWO_PI = 2.0 * math.pi


def wrap_angle(a: float) -> float:
    """Wrap an angle [rad] to (-pi, pi]."""
    w = math.fmod(a + math.pi, _TWO_PI)
    if w <= 0.0:
        w += _TWO_PI
    # fmod keeps a's sign, so after the shift w is in (0, 2pi]; map back to (-pi, pi].
    return w - math.pi


def wrap_array(a: np.ndarray) -> np.ndarray:
    """``fleet.model.wrap_angle`` on an array, bit for bit: to (-pi, pi].

    fmod(s, 2 pi) for |s| < 4 pi is s -+ 2 pi exactly (Sterbenz), which is much cheaper
    than numpy's fmod; larger values (rare) go through fmod itself.
    """
    a = np.asarray(a, dtype=float)
    s = a + _PI
    if s.size and (s.min() <= -_TWO_PI or s.max() >= 2.0 * _TWO_PI):
        w = np.where(s >= _TWO_PI, s - _TWO_PI, s)
        w = np.where(s <= -_TWO_PI, s + _TWO_PI, w)
        big = np.abs(s) >= 2.0 * _TWO_PI
        if big.any():
            w = np.where(big, np.fmod(s, _TWO_PI), w)
    else:  # the usual case (a difference of two wrapped angles): s in (-2 pi, 4 pi)
        w = s
        np.subtract(w, _TWO_PI, out=w, where=w >= _TWO_PI)
    np.add(w, _TWO_PI, out=w, where=w <= 0.0)
    w -= _PI
    return w


def _scalar_where(cond: bool, a: float, b: float) -> float:
    return a if cond else b


class ScalarOps:
    """Floats (``math``)."""

    sin = staticmethod(math.sin)
    cos = staticmethod(math.cos)
    atan2 = staticmethod(math.atan2)
    sqrt = staticmethod(math.sqrt)
    fabs = staticmethod(abs)
    maximum = staticmethod(max)
    minimum = staticmethod(min)
    tanh = staticmethod(math.tanh)
    isfinite = staticmethod(math.isfinite)
    wrap = staticmethod(wrap_angle)
    where = staticmethod(_scalar_where)

    @staticmethod
    def sign(x: float) -> float:
        return float((x > 0.0) - (x < 0.0))


class NumpyOps:
    """Arrays over samples (numpy)."""

    sin = staticmethod(np.sin)
    cos = staticmethod(np.cos)
    atan2 = staticmethod(np.arctan2)
    sqrt = staticmethod(np.sqrt)
    fabs = staticmethod(np.abs)
    maximum = staticmethod(np.maximum)
    minimum = staticmethod(np.minimum)
    tanh = staticmethod(np.tanh)
    isfinite = staticmethod(np.isfinite)
    wrap = staticmethod(wrap_array)
    where = staticmethod(np.where)
    sign = staticmethod(np.sign)
