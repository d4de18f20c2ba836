"""The few operations the shared cores use, on floats (``ScalarOps``) or numpy arrays (``NumpyOps``).

The follower step, eq. (1), the laws, the limits and the unicycle step are each written
once, as functions of an ops namespace ``m``: `fleet sim`, the follower process and
`fleet compare` pass ``ScalarOps``, the batch engine (`fleet sweep`) passes ``NumpyOps``
over arrays of samples.  Both run the same arithmetic in the same order, so they cannot
drift apart.  Guards are written with ``m.where`` on safe operands (both branches are
evaluated), and boolean masks combine with ``&`` / ``|``, which work on bools and arrays.

``NumpyOps`` and ``wrap_array`` live in ``fleet.npops`` and are imported from here only when asked
for (``__getattr__``): the agents run ``ScalarOps`` alone and do not pay numpy's import (about
0.1 s and 10 MB of every agent process; docs/performance.md).

Pure math: no I/O, no clock.
"""

from __future__ import annotations

import math
from typing import Any

_PI = math.pi
_TWO_PI = 2.0 * math.pi


def wrap_angle(a: float) -> float:
    """Wrap an angle [rad] to (-pi, pi]."""
    w = math.fmod(a + math.pi, _TWO_PI)
    if w <= 0.0:
        w += _TWO_PI
    # fmod keeps a's sign, so after the shift w is in (0, 2pi]; map back to (-pi, pi].
    return w - math.pi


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


def __getattr__(name: str) -> Any:
    """``NumpyOps``, ``wrap_array``: from ``fleet.npops``, imported on first use (numpy is not loaded before)."""
    if name in ("NumpyOps", "wrap_array"):
        from fleet import npops

        return getattr(npops, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
