"""`fleet sim`: the recording contract, recomputed from the recorded poses alone; the paper's cases."""

import math
import subprocess

import numpy as np
import pytest

from conftest import CONFIGS
from fleet import record, report, scenario, sim
from fleet.model import wrap_angle
from fleet.record_memory import MemorySink


def _run(path, tmp_path, duration=None, **over):
    """A run recorded to MCAP and read back (the recording contract end to end)."""
    sc = scenario.load(path)
    if over:
        sc = sc.model_copy(update=over)
    out = tmp_path / "run.mcap"
    with record.McapWriter(out) as w:
        sim.Simulator(sc).run(duration=duration, sink=record.SimSink(w))
    return sc, record.read(out)


def _run_in_memory(path, duration=None):
    """A run's records as ``record.read`` gives them back, without the file: the paper cases' claims are
    about the numbers (tests/test_record_memory.py holds the copy to the file's values)."""
    sc = scenario.load(path)
    sink = MemorySink()
    sim.Simulator(sc).run(duration=duration, sink=sink)
    return sc, sink.recording()


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    return _run(CONFIGS / "chain5.yaml", tmp_path_factory.mktemp("chain"), duration=20.0)


def test_every_formation_record_shares_its_instant_with_poses(chain):
    _, rec = chain
    assert not rec.truncated
    for f in rec.followers:
        lead = rec.leader_of(f)
        tf = rec.formations[f]["t"]
        assert np.array_equal(tf, rec.poses[f]["t"]) and np.array_equal(tf, rec.poses[lead]["t"])
        assert np.array_equal(rec.poses[f]["log_time"], np.round(tf * 1e9).astype(np.int64))


def test_poses_follow_unicycle_kinematics(chain):
    """x_{k+1} from x_k and the recorded (v, w) at t_k by the exact arc (zero-order hold)."""
    sc, rec = chain
    dt = sc.step
    for p in rec.poses.values():
        x, y, th, v, w = p["x"], p["y"], p["theta"], p["v"], p["w"]
        dth = w[:-1] * dt
        small = np.abs(dth) < 1e-9
        r = np.where(small, 0.0, v[:-1] / np.where(small, 1.0, w[:-1]))
        mid = th[:-1] + 0.5 * dth
        x1 = np.where(small, x[:-1] + v[:-1] * dt * np.cos(mid), x[:-1] + r * (np.sin(th[:-1] + dth) - np.sin(th[:-1])))
        y1 = np.where(small, y[:-1] + v[:-1] * dt * np.sin(mid), y[:-1] - r * (np.cos(th[:-1] + dth) - np.cos(th[:-1])))
        assert np.max(np.abs(x1 - x[1:])) < 1e-9
        assert np.max(np.abs(y1 - y[1:])) < 1e-9
        assert np.max(np.abs(np.vectorize(wrap_angle)(th[:-1] + dth - th[1:]))) < 1e-9


def test_formation_fields_recomputed_from_poses(chain):
    """Eqs. (1), (3), (33), (36), (26) recomputed from the poses and the scenario alone."""
    sc, rec = chain
    g = sc.control.gains
    for name in rec.followers:
        f = rec.formations[name]
        P, L = rec.poses[name], rec.poses[rec.leader_of(name)]
        dx, dy, c, s = L["x"] - P["x"], L["y"] - P["y"], np.cos(L["theta"]), np.sin(L["theta"])
        lx, ly = -dx * c - dy * s, dx * s - dy * c  # (1)
        eth = np.vectorize(wrap_angle)(P["theta"] - L["theta"])
        off = sc.robot(name).offset
        phi = off.phi + off.phi_rate * f["t"]
        lxd, lyd = off.l * np.cos(phi), off.l * np.sin(phi)  # (3)
        ex, ey = lxd - lx, lyd - ly
        E = 1 + ex**2 + ey**2
        w = L["w"] - g.k1 * eth - g.k2 / E * ey**2 * np.sign(eth)  # (36)
        v = g.k3 * (ex * np.cos(eth) - ey * np.sin(eth)) + sc.control.beta.value  # (33)
        np.testing.assert_allclose(f["lx"], lx, atol=1e-9)
        np.testing.assert_allclose(f["ly"], ly, atol=1e-9)
        np.testing.assert_allclose(f["e_theta"], eth, atol=1e-9)
        np.testing.assert_allclose(f["ex"], ex, atol=1e-9)
        np.testing.assert_allclose(f["w_law"], w, atol=1e-8)
        np.testing.assert_allclose(f["v_law"], v, atol=1e-8)
        np.testing.assert_allclose(f["V"], 0.5 * np.log1p(ex**2 + ey**2) + 0.5 * eth**2, atol=1e-9)  # (26)
        lim = sc.control.limits
        np.testing.assert_allclose(f["v_cmd"], np.clip(v, -lim.v_max, lim.v_max), atol=1e-8)
        np.testing.assert_allclose(f["w_cmd"], np.clip(w, -lim.w_max, lim.w_max), atol=1e-8)
        np.testing.assert_array_equal(f["v_cmd"], P["v"])  # the robot applies what was commanded


def test_simulator_is_deterministic(tmp_path):
    runs = []
    for sub in ("a", "b"):
        (tmp_path / sub).mkdir()
        runs.append(_run(CONFIGS / "paper/case4.yaml", tmp_path / sub, duration=5.0)[1])
    for k in ("x", "y", "theta", "v", "w"):
        assert np.array_equal(runs[0].poses["follower"][k], runs[1].poses["follower"][k])


def test_segment_leader_drives_the_square_of_segments(tmp_path):
    sc, rec = _run(CONFIGS / "chain5.yaml", tmp_path, duration=60.0, record_every=10)
    L = rec.poses["leader"]
    # 10 s straight at 0.2 m/s: 2 m east, heading unchanged.
    i = np.searchsorted(L["t"], 10.0)
    assert L["x"][i] == pytest.approx(2.0, abs=1e-9) and L["y"][i] == pytest.approx(0.0, abs=1e-12)
    # then 15 s at w = 0.1: heading 1.5 rad; then 15 s at -0.1 brings it back to 0.
    assert L["theta"][np.searchsorted(L["t"], 25.0)] == pytest.approx(1.5, abs=1e-9)
    assert L["theta"][-1] == pytest.approx(0.0, abs=1e-9)
    assert L["t"][1] - L["t"][0] == pytest.approx(10 * sc.step)


@pytest.mark.slow
def test_fleet_sim_cli_writes_recording_figures_and_one_line_per_follower(tmp_path, fleet_cmd, env):
    out = tmp_path / "out"
    p = subprocess.run(
        [*fleet_cmd, "sim", str(CONFIGS / "chain5.yaml"), "--out", str(out), "--duration", "6"],
        capture_output=True, text=True, env=env, timeout=120,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    lines = [ln for ln in p.stdout.splitlines() if "final error" in ln]
    assert [ln.split()[0] for ln in lines] == ["f1", "f2", "f3", "f4"]
    for f in ("f1", "f2", "f3", "f4"):
        assert (out / f"{f}_states.png").stat().st_size > 10_000
        assert (out / f"{f}_trajectory.png").stat().st_size > 10_000
    rec = record.read(out / "run.mcap")
    assert rec.metadata["source"] == "fleet sim" and rec.poses["leader"]["t"][-1] == pytest.approx(6.0)

    r = subprocess.run([*fleet_cmd, "report", str(out / "run.mcap")], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    for f in ("f1", "f2", "f3", "f4"):
        assert f in r.stdout
    m = report.follower_metrics(rec, "f1")
    assert f"{m.final_err:.3f}" in r.stdout

    p2 = subprocess.run([*fleet_cmd, "plot", str(out / "run.mcap"), "--out", str(tmp_path / "plots")],
                        capture_output=True, text=True, env=env)  # fmt: skip
    assert p2.returncode == 0, p2.stderr
    assert (tmp_path / "plots" / "f4_states.png").exists()


def test_report_reads_a_recording_cut_short(tmp_path):
    sc = scenario.load(CONFIGS / "paper/case1.yaml")
    path = tmp_path / "cut.mcap"
    w = record.McapWriter(path, chunk_size=4096)
    sim.Simulator(sc).run(duration=5.0, sink=record.SimSink(w))
    w.flush()
    data = path.read_bytes()  # what a writer that died here leaves: no summary, no footer
    w.close()
    path.write_bytes(data[: len(data) - 1000])
    rec = record.read(path)
    assert rec.truncated
    assert rec.formations["follower"]["t"].size > 100
    report.follower_metrics(rec, "follower")


# --------------------------------------------------------------------------- the paper's four cases


@pytest.fixture(scope="module")
def cases():
    out = {}
    for n in (1, 2, 3, 4):
        sc, rec = _run_in_memory(CONFIGS / f"paper/case{n}.yaml")
        out[n] = (sc, report.follower_metrics(rec, "follower"), rec)
    return out


@pytest.mark.slow
@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_paper_case_config_is_the_papers(cases, n):
    sc, _, rec = cases[n]
    g = sc.control.gains
    assert (g.k1, g.k2, g.k3) == (10.0, 3.9, 1.5)
    f = sc.robot("follower")
    assert f.offset.l == 2.0 and sc.duration >= 60.0
    v_l = {1: 0.15, 2: 0.15, 3: 0.10, 4: 0.15}[n]
    w_l = {1: 0.0, 2: 0.0, 3: 0.1 * math.pi, 4: 0.1 * math.pi}[n]
    assert (sc.robot("leader").motion.v, sc.robot("leader").motion.w) == pytest.approx((v_l, w_l))
    lx, ly = {1: (-0.5, 1.0), 2: (1.0, -0.5), 3: (-0.5, -1.0), 4: (1.0, -0.5)}[n]
    fm = rec.formations["follower"]
    assert (fm["lx"][0], fm["ly"][0], fm["e_theta"][0]) == pytest.approx((lx, ly, math.pi / 3))
    assert f.offset.phi_rate == pytest.approx({1: 0.0, 2: 0.1 * math.pi, 3: 0.0, 4: 0.2 * math.pi}[n])


@pytest.mark.slow
@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_paper_claim_distance_error_stays_bounded(cases, n):
    """The paper's claim that holds: the distance error stays bounded (no growth in the tail)."""
    _, m, rec = cases[n]
    d = np.hypot(rec.formations["follower"]["ex"], rec.formations["follower"]["ey"])
    half = d.size // 2
    assert d[half:].max() <= d[:half].max() + 1e-9
    assert m.tail_max < 4.0


@pytest.mark.slow
@pytest.mark.parametrize("n", [1, 3])
def test_paper_claim_e_theta_converges_in_cases_1_and_3(cases, n):
    _, m, _ = cases[n]
    assert m.e_theta_tail < 0.01


@pytest.mark.slow
@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_paper_law_does_not_bring_the_follower_to_its_slot(cases, n):
    """Where the paper's claims do not hold: with e_theta -> 0, e_y' = -w_L e_x + f2 whatever the
    control does, so the lateral error is never corrected; the slot error stays near a metre or more."""
    _, m, _ = cases[n]
    assert m.tail_err > 0.5
    assert m.conv_time is None


@pytest.mark.slow
def test_case3_follower_nearly_collides_with_its_leader(cases):
    _, m, _ = cases[3]
    assert m.min_gap < 0.1


@pytest.mark.slow
@pytest.mark.parametrize("n", [2, 4])
def test_e_theta_converges_in_cases_2_and_4_too(cases, n):
    """The paper says e_theta does not converge in cases 2 and 4; with (36) and no saturation in the
    tail, e_theta' = -k1 e_theta - (k2/E) e_y^2 sign(e_theta) drives it to 0 anyway (up to chattering)."""
    _, m, _ = cases[n]
    assert m.e_theta_tail < 0.01
    assert m.chatter > 10.0  # sign() in (36) flips w every few steps: the chattering of the paper's Remark


def test_beta_f1_reaches_the_slot_on_the_circle_of_case3(tmp_path):
    """beta = f1 (bounded, fleet.control.BetaFeedforward) makes case 3's slot an equilibrium: the
    follower gets there, where a constant beta = v_L parks it on the leader."""
    sc = scenario.load(CONFIGS / "paper/case3.yaml")
    sc = sc.model_copy(update={"control": sc.control.model_copy(update={"beta": scenario.BetaF1Cfg(kind="f1")})})
    res = sim.Simulator(sc).run()
    assert res.followers["follower"].final_error < 0.1
