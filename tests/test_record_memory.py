"""The in-memory copy `fleet sim` and `fleet compare` compute from is what the MCAP file holds."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fleet import record, scenario, sim
from fleet.record_memory import MemorySink, Tee

ROOT = Path(__file__).resolve().parent.parent


def test_memory_copy_equals_the_recording_read_back(tmp_path):
    sc = scenario.load(ROOT / "configs/tree7.yaml").model_copy(update={"duration": 5.0})
    path = tmp_path / "run.mcap"
    mem = MemorySink(str(path), {"scenario": sc.name})
    with record.McapWriter(path, metadata={"scenario": sc.name}) as w:
        sim.Simulator(sc).run(sink=Tee(record.SimSink(w), mem))
    got, want = mem.recording(), record.read(path)
    assert got.poses.keys() == want.poses.keys() and got.formations.keys() == want.formations.keys()
    for r, d in want.poses.items():
        for k, a in d.items():
            assert np.array_equal(got.poses[r][k], a), (r, k)
    for r, d in want.formations.items():
        for k, a in d.items():
            if isinstance(a, np.ndarray):
                assert np.array_equal(got.formations[r][k], a), (r, k)
            else:
                assert got.formations[r][k] == a, (r, k)
    assert got.followers == want.followers
