"""The shared cores' operations on numpy arrays over samples (``NumpyOps``), beside ``fleet.ops.ScalarOps``.

Split from ``fleet.ops`` so that the agents, which run ``ScalarOps`` on floats, never import numpy;
``fleet.ops.NumpyOps`` still works (imported from here on first use).  Pure math: no I/O, no clock.
"""

from __future__ import annotations

import numpy as np

from fleet.ops import _PI, _TWO_PI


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
