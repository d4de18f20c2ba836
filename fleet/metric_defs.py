"""Definitions shared by every place that computes formation metrics.

``fleet.report`` (from a recording), ``fleet.batch`` (over samples) and ``fleet compare``
use these, so a metric means the same everywhere (docs/laws.md defines each metric).
"""

TAIL_FRAC = 0.2  # the tail window: the last 20 % of the run
CONV_TOL_M = 0.05  # [m] converged: the slot error stays under this from some instant on
