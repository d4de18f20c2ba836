"""`fleet compare` and `fleet sweep` from the command line; compare.json checked against the recorded poses."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from fleet import batch, cli, scenario, sim
from fleet.metric_defs import TAIL_FRAC

ROOT = Path(__file__).resolve().parents[1]
LAWS = "li_xiao,virtual_tracking,desai_lpsi"


def read_poses(path: Path) -> dict[str, dict[str, np.ndarray]]:
    """Poses straight from the MCAP (not through fleet.record), by the recording contract."""
    rows: dict[str, list[tuple[float, ...]]] = {}
    with open(path, "rb") as f:
        for _s, ch, msg in make_reader(f).iter_messages():
            parts = ch.topic.strip("/").split("/")
            if parts[-1] == "pose":
                d = json.loads(msg.data)
                rows.setdefault(parts[-2], []).append((d["t"], d["x"], d["y"], d["theta"]))
    out = {}
    for robot, r in rows.items():
        a = np.array(sorted(r))
        out[robot] = {"t": a[:, 0], "x": a[:, 1], "y": a[:, 2], "theta": a[:, 3]}
    return out


def test_compare_behind_circle_agrees_with_recorded_poses(tmp_path, capsys):
    out = tmp_path / "bc"
    path = ROOT / "configs/compare/behind_circle.yaml"
    assert cli.main(["compare", str(path), "--laws", LAWS, "--out", str(out), "--duration", "30"]) == 0
    assert "virtual_tracking" in capsys.readouterr().out
    res = json.loads((out / "compare.json").read_text())
    assert (out / "compare.png").stat().st_size > 10_000
    assert list(res["laws"]) == LAWS.split(",")
    sc = scenario.load(path)
    o = sc.robot("follower").offset
    lx_d, ly_d = o.l * math.cos(o.phi), o.l * math.sin(o.phi)
    for lr in res["laws"].values():
        p = read_poses(out / lr["recording"])
        L, F = p["leader"], p["follower"]
        assert np.array_equal(L["t"], F["t"])
        dx, dy = L["x"] - F["x"], L["y"] - F["y"]
        lx = -dx * np.cos(L["theta"]) - dy * np.sin(L["theta"])
        ly = dx * np.sin(L["theta"]) - dy * np.cos(L["theta"])
        dist = np.hypot(lx_d - lx, ly_d - ly)
        t = L["t"]
        tail = t >= t[-1] - 0.2 * (t[-1] - t[0])
        m = lr["followers"]["follower"]
        assert m["tail_err"] == pytest.approx(dist[tail].mean(), abs=1e-9)
        assert m["rms_err"] == pytest.approx(math.sqrt(np.mean(dist**2)), abs=1e-9)
        assert m["final_err"] == pytest.approx(dist[-1], abs=1e-9)
        assert m["min_dist"] == pytest.approx(np.hypot(dx, dy).min(), abs=1e-9)
        assert m["formation_vs_pose"] < 1e-9
        for key in ("tail_err", "rms_err", "conv_time", "peak_v", "peak_w", "chatter", "min_dist", "flags"):
            assert key in m
    lt = res["laws"]
    # The case docs/paper.md flags: the paper's law drifts off a slot behind a turning leader; the tracking law holds it.
    assert lt["li_xiao"]["followers"]["follower"]["tail_err"] > 0.5
    assert lt["virtual_tracking"]["followers"]["follower"]["tail_err"] < 0.01


def test_compare_delayed_variant_follows_the_delayed_poses_and_records_true_errors(tmp_path):
    out = tmp_path / "d"
    path = ROOT / "configs/compare/behind_circle_delayed.yaml"
    assert (
        cli.main(
            ["compare", str(path), "--laws", "virtual_tracking", "--out", str(out), "--duration", "5", "--no-figures"]
        )
        == 0
    )
    res = json.loads((out / "compare.json").read_text())
    assert res["measurement"]["delay"] == 0.1
    m = res["laws"]["virtual_tracking"]["followers"]["follower"]
    # 0.1 s of delay and 20 % losses keep the newest pose younger than stale_after (0.5 s): the follower
    # extrapolates it (latency compensation, as in `fleet up`) and never stops; the records hold the true errors.
    assert m["lost_frac"] == 0.0
    assert m["formation_vs_pose"] < 1e-9


@pytest.mark.parametrize(
    "args",
    [
        ["compare", "configs/compare/behind_circle.yaml", "--laws", "li_xiao,pid", "--out", "X"],
        ["compare", "configs/compare/behind_circle.yaml", "--laws", "li_xiao,li_xiao", "--out", "X"],
        ["compare", "no/such.yaml", "--out", "X"],
        ["sweep", "configs/compare/behind_circle.yaml", "--samples", "0", "--out", "X"],
        ["sweep", "configs/compare/behind_circle.yaml", "--samples", "3", "--lx", "3,1", "--out", "X"],
        ["sweep", "configs/compare/behind_circle.yaml", "--samples", "3", "--law", "nope", "--out", "X"],
        ["sweep", "configs/compare/behind_circle_noisy.yaml", "--samples", "3", "--out", "X"],
        ["sweep", "SOLO", "--samples", "3", "--out", "X"],
    ],
    ids=[
        "unknown-law",
        "law-twice",
        "no-file",
        "zero-samples",
        "empty-range",
        "bad-law",
        "measurement",
        "no-followers",
    ],
)
def test_bad_input_exits_2_with_one_message(args, tmp_path, capsys, monkeypatch):
    (tmp_path / "solo.yaml").write_text("robots: [{name: a, motion: {kind: constant, v: 0.1}}]\n")
    monkeypatch.chdir(ROOT)
    args = [{"X": str(tmp_path / "x"), "SOLO": str(tmp_path / "solo.yaml")}.get(a, a) for a in args]
    assert cli.main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:")
    assert "Traceback" not in err[0]


SWEEP = """
name: sweep-test
step: 0.02
duration: 25.0
control:
  law: virtual_tracking
  limits: {v_max: 1.2, w_max: 5.0}
robots:
  - {name: leader, motion: {kind: constant, v: 0.2, w: 0.05}}
  - {name: follower, leader: leader, offset: {l: 1.5, phi: pi}}
sweep: {lx: [-4, 4], ly: [-4, 4], seed: 4, tol: 0.05}
"""


def test_sweep_writes_summary_and_its_worst_case_replays_in_fleet_sim(tmp_path, capsys):
    scen = tmp_path / "s.yaml"
    scen.write_text(SWEEP)
    out = tmp_path / "sw"
    assert cli.main(["sweep", str(scen), "--samples", "40", "--out", str(out), "--e-theta=-pi/2,pi/2"]) == 0
    assert "converge" in capsys.readouterr().out
    s = json.loads((out / "sweep.json").read_text())
    assert s["samples"] == 40 and s["ranges"]["e_theta"] == pytest.approx([-math.pi / 2, math.pi / 2])
    assert 0.0 <= s["converged_frac"] <= 1.0
    assert (out / "sweep_hist.png").stat().st_size > 10_000
    arr = np.load(out / "sweep.npz")
    tails = arr["follower.tail_err"]
    assert s["converged_frac"] == pytest.approx(float((tails < 0.05).mean()))
    assert s["worst"]["tail_err"] == pytest.approx(float(tails.max()))
    # worst.yaml is a scenario fleet sim runs as is; its tail error is the sweep's worst.
    worst = scenario.load(out / "worst.yaml")
    ini = worst.robot("follower").initial_relative
    assert (ini.lx, ini.ly, ini.e_theta) == pytest.approx(tuple(s["worst"]["initial"]["follower"].values()), abs=0)

    class Mem:
        def __init__(self):
            self.t, self.d = [], []

        def pose(self, *a):
            pass

        def formation(self, robot, rec):
            self.t.append(rec.t)
            self.d.append(math.hypot(rec.ex, rec.ey))

    mem = Mem()
    sim.Simulator(worst).run(sink=mem)
    t, d = np.array(mem.t), np.array(mem.d)
    tail = t >= t[-1] - TAIL_FRAC * (t[-1] - t[0])
    assert float(d[tail].mean()) == pytest.approx(s["worst"]["tail_err"], abs=1e-9)


def test_sweep_of_the_paper_law_finds_the_drift(tmp_path):
    # behind_circle's slot: the paper's law does not converge from most starts (docs/paper.md), the tracking law does.
    path = ROOT / "configs/compare/behind_circle.yaml"
    # The laws alone, as the paper studies them: random starts within min_distance of the leader would have the
    # safety filter hold leader and follower apart first (then 88 % converge in 40 s, all of them in 120 s).
    sc = scenario.load(path).model_copy(
        update={"step": 0.02, "duration": 40.0, "safety": scenario.SafetyCfg(enabled=False)}
    )
    ic = batch.sample_initial(sc, 200, scenario.SweepCfg(lx=(-3, 3), ly=(-3, 3), e_theta=(-1, 1), seed=1))
    paper = batch.run(scenario.with_law(sc, "li_xiao"), ic).followers["follower"].tail_err
    vt = batch.run(scenario.with_law(sc, "virtual_tracking"), ic).followers["follower"].tail_err
    assert (vt < 0.05).mean() > 0.95
    assert (paper < 0.05).mean() < 0.2
