"""A recording kept in memory: the simulator's sink that gives back a ``record.Recording`` directly.

`fleet sim` and `fleet compare` write the MCAP file for the user and compute their metrics
and figures from this copy instead of reading the file back (which costs more than the
simulation).  The values are the ones the file holds: the same non-finite clipping as
``messages.encode_formation`` (JSON has no inf/NaN), the same arrays and keys as
``record.read``.  ``Tee`` sends the simulator's records to several sinks at once.
"""

from __future__ import annotations

from typing import Any, cast

import numpy as np

from fleet import messages
from fleet.record import Recording


def _json_clip(a: np.ndarray) -> np.ndarray:
    # What a round trip through the recording gives: NaN -> 0, +-inf -> +-1e300 (messages._finite).
    if not np.isfinite(a).all():
        a = np.where(np.isnan(a), 0.0, np.where(np.isinf(a), np.sign(a) * 1e300, a))
    return a


class MemorySink:
    """Keeps every pose and formation record; ``recording()`` returns them as a ``Recording``.

    Numbers go into flat lists (one ``extend`` per record): numpy turns a flat list of floats into
    an array many times faster than a list of tuples, and the simulator calls this every step.
    """

    _N = len(messages.FORMATION_NUMERIC)

    def __init__(self, path: str = "<memory>", metadata: dict[str, str] | None = None) -> None:
        self.path = path
        self.metadata = dict(metadata or {})
        self._poses: dict[str, list[float]] = {}
        self._nums: dict[str, list[float]] = {}
        # leader, law, then per record: states, notes, sources, leaders
        self._texts: dict[str, tuple[str, str, list[str], list[str], list[str], list[str]]] = {}

    def pose(self, robot: str, t: float, x: float, y: float, theta: float, v: float, w: float) -> None:
        rows = self._poses.get(robot)
        if rows is None:
            rows = self._poses[robot] = []
        rows.extend((t, x, y, theta, v, w))

    def formation(self, robot: str, rec: messages.FormationRecord) -> None:
        nums = self._nums.get(robot)
        if nums is None:
            nums = self._nums[robot] = []
            self._texts[robot] = (rec.leader, rec.law, [], [], [], [])
        nums.extend(cast(tuple[float, ...], rec[: self._N]))  # the numeric fields come first
        txt = self._texts[robot]
        txt[2].append(rec.state)
        txt[3].append(rec.note)
        txt[4].append(rec.source)
        txt[5].append(rec.leader)

    def recording(self) -> Recording:
        rec = Recording(self.path, metadata=dict(self.metadata))
        for robot, rows in self._poses.items():
            arr = _json_clip(np.array(rows, dtype=float).reshape(-1, len(messages.POSE_FIELDS)))
            d = {k: arr[:, i].copy() for i, k in enumerate(messages.POSE_FIELDS)}
            d["log_time"] = np.round(arr[:, 0] * 1e9).astype(np.int64)
            rec.poses[robot] = d
        for robot, nums in self._nums.items():
            arr = _json_clip(np.array(nums, dtype=float).reshape(-1, self._N))
            out: dict[str, Any] = {k: arr[:, i].copy() for i, k in enumerate(messages.FORMATION_NUMERIC)}
            leader, law, states, notes, sources, leaders = self._texts[robot]
            out["leader"], out["law"], out["state"], out["note"] = leader, law, list(states), list(notes)
            out["source"], out["leaders"] = list(sources), list(leaders)
            rec.formations[robot] = out
        return rec


class Tee:
    """Every record to each of ``sinks`` (``end_step`` to those that have it)."""

    def __init__(self, *sinks: Any) -> None:
        self.sinks = sinks
        self._ends = [s.end_step for s in sinks if hasattr(s, "end_step")]

    def pose(self, robot: str, t: float, x: float, y: float, theta: float, v: float, w: float) -> None:
        for s in self.sinks:
            s.pose(robot, t, x, y, theta, v, w)

    def formation(self, robot: str, rec: messages.FormationRecord) -> None:
        for s in self.sinks:
            s.formation(robot, rec)

    def end_step(self, t: float) -> None:
        for e in self._ends:
            e(t)
