"""The rover response model (fleet.dynamics, D1-D3), its place in `fleet sim`, and `fleet identify`.

Hand-computed cases for the model; identification of a known model from a `fleet sim` recording; the
fit on the committed SITL extract (tests/data/README.md); the law with the identified model holding
its slot in `fleet sim` (deterministic: the bounds are the goal of issue 14, not timing thresholds)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from fleet import cli, identify, record, report, scenario, sim
from fleet.dynamics import DynamicsParams, Predictor, Response, channel_step, lag_ramp
from fleet.record_memory import MemorySink
from fleet.scenario import DynamicsCfg, ScenarioError

ROOT = Path(__file__).resolve().parent.parent
SITL = ROOT / "tests" / "data" / "sitl_rovers3_120s.mcap"
ROVER_SKID = DynamicsCfg(tau_v=0.16, tau_w=0.0, dead_time=0.04, a_max=1.0, alpha_max=2.0)


# --------------------------------------------------------------------------- the model, by hand


def test_first_order_lag_step_response_is_one_minus_exp():
    r = Response(DynamicsParams(tau_v=0.5, tau_w=0.25))
    r.command(0.0, 1.0, 2.0)
    dist, turn = r.advance(0.5)
    assert r.v == pytest.approx(1.0 - math.exp(-1.0), abs=1e-12)
    assert r.w == pytest.approx(2.0 * (1.0 - math.exp(-2.0)), abs=1e-12)
    # the integral of 1 - exp(-t / tau) over [0, h] is h - tau (1 - exp(-h / tau))
    assert dist == pytest.approx(0.5 - 0.5 * (1.0 - math.exp(-1.0)), abs=1e-12)
    assert turn == pytest.approx(2.0 * (0.5 - 0.25 * (1.0 - math.exp(-2.0))), abs=1e-12)


def test_dead_time_delays_the_command_exactly():
    r = Response(DynamicsParams(dead_time=0.1))
    r.command(0.0, 1.0, -0.5)
    assert (r.v, r.w) == (0.0, 0.0)
    assert r.advance(0.05) == (0.0, 0.0)  # nothing before the dead time
    dist, turn = r.advance(0.25)
    assert (r.v, r.w) == (1.0, -0.5)
    assert dist == pytest.approx(0.15, abs=1e-12) and turn == pytest.approx(-0.075, abs=1e-12)


def test_without_dynamics_the_command_applies_at_once():
    r = Response(DynamicsParams())
    r.command(0.0, 0.7, 0.2)
    assert (r.v, r.w) == (0.7, 0.2)  # the right limit at the command's instant
    assert r.advance(2.0) == pytest.approx((1.4, 0.4))


def test_rate_limit_ramps_then_holds():
    r = Response(DynamicsParams(a_max=2.0, alpha_max=1.0))
    r.command(0.0, 1.0, -1.0)
    r.advance(0.25)
    assert (r.v, r.w) == pytest.approx((0.5, -0.25))
    dist, turn = r.advance(1.0)
    assert (r.v, r.w) == pytest.approx((1.0, -1.0))
    # v: from 0.5 at 0.25 s up to 1 at 0.5 s (area 0.1875), then 0.5 s at 1; w on its ramp to -1 at 1 s
    assert dist == pytest.approx(0.1875 + 0.5, abs=1e-12)
    assert turn == pytest.approx(-(0.25 + 1.0) / 2 * 0.75, abs=1e-12)
    r.advance(2.0)
    assert (r.v, r.w) == (1.0, -1.0)  # held at the command


def test_lag_of_a_ramp_matches_its_closed_form_and_small_steps():
    y, area = lag_ramp(0.2, 0.0, 1.5, 0.3, 0.9)
    ys, total, dt = 0.2, 0.0, 1e-5
    for k in range(90_000):  # explicit Euler at a tiny step: the closed form's reference
        r = 1.5 * k * dt
        total += ys * dt
        ys += dt * (r - ys) / 0.3
    assert y == pytest.approx(ys, abs=1e-4) and area == pytest.approx(total, abs=1e-4)


@pytest.mark.parametrize("dt", [0.001, 0.013, 0.04, 0.3, 2.5])
def test_a_step_of_any_length_is_exact(dt):
    """The same commands give the same state and the same integrals whatever the steps between."""
    p = DynamicsParams(tau_v=0.16, tau_w=0.05, dead_time=0.07, a_max=1.0, alpha_max=2.0)
    cmds = [(0.0, 1.0, 0.5), (0.8, -0.5, -1.0), (1.9, 0.3, 0.0)]
    one, fine = Response(p), Response(p)
    for t, v, w in cmds:
        one.command(t, v, w)
        fine.command(t, v, w)
    d1, t1 = one.advance(5.0)
    d2 = t2 = 0.0
    t = 0.0
    while t < 5.0:
        t = min(5.0, t + dt)
        a, b = fine.advance(t)
        d2, t2 = d2 + a, t2 + b
    assert (one.v, one.w, d1, t1) == pytest.approx((fine.v, fine.w, d2, t2), abs=1e-9)
    assert all(math.isfinite(x) for x in (one.v, one.w, d1, t1))


def test_channel_step_is_stable_for_a_step_much_longer_than_tau():
    y, r, area = channel_step(5.0, 5.0, 0.0, 0.01, None, 100.0)
    assert y == pytest.approx(0.0, abs=1e-12) and r == 0.0 and area == pytest.approx(0.05, abs=1e-9)


def test_predictor_with_the_true_model_predicts_the_motion():
    """The prediction from a measured state and the commands sent equals the model's own future."""
    p = DynamicsParams(tau_v=0.16, dead_time=0.04, a_max=1.0, alpha_max=2.0)
    truth, pr = Response(p), Predictor(p)
    x = y = th = 0.0
    t, dt = 0.0, 0.02
    for k in range(50):
        v_c, w_c = 1.0, (0.5 if k < 25 else -0.5)
        truth.command(t, v_c, w_c)
        pr.sent(t, v_c, w_c)
        dist, turn = truth.advance(t + dt)
        from fleet.model import unicycle_step

        x, y, th = unicycle_step(x, y, th, dist / dt, turn / dt, dt)
        t += dt
    px, py, pth, pv, pw = pr.predict(t, x, y, th, truth.v, truth.w)
    # the truth held at the last command: integrate over the horizon in the same sub-steps
    h = pr.horizon
    xs, ys, ths = x, y, th
    tt = t
    while tt < t + h - 1e-12:
        t1 = min(t + h, tt + 0.02)
        dist, turn = truth.advance(t1)
        xs, ys, ths = unicycle_step(xs, ys, ths, dist / (t1 - tt), turn / (t1 - tt), t1 - tt)
        tt = t1
    assert (px, py, pth, pv, pw) == pytest.approx((xs, ys, ths, truth.v, truth.w), abs=1e-9)


# --------------------------------------------------------------------------- the scenario


def _parse_with(text: str) -> scenario.Scenario:
    base = (ROOT / "configs" / "sitl_circle2ms.yaml").read_text()
    return scenario.parse(base.replace("dynamics: {tau_v: 0.16", text + "\nxdyn: {tau_v: 0.16", 1))


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("dynamics: {tau_v: -0.1}", "dynamics.tau_v"),
        ("dynamics: {dead_time: 11}", "dynamics.dead_time"),
        ("dynamics: {a_max: 0}", "dynamics.a_max"),
        ("dynamics: {lag: 0.1}", "dynamics.lag"),
    ],
)
def test_a_broken_dynamics_section_is_one_line_with_its_field(text, field):
    with pytest.raises(ScenarioError) as e:
        scenario.parse((ROOT / "configs" / "sitl_circle2ms.yaml").read_text().replace(
            "dynamics: {tau_v: 0.16, tau_w: 0.0, dead_time: 0.04, a_max: 1.0, alpha_max: 2.0}", text
        ), "x.yaml")  # fmt: skip
    assert field in str(e.value) and "\n" not in str(e.value)


def test_a_robots_dynamics_overrides_the_scenarios_key_by_key():
    sc = scenario.load(ROOT / "configs" / "sitl_circle2ms.yaml")
    own = DynamicsCfg(dead_time=0.2)
    robots = [r.model_copy(update={"dynamics": own}) if r.name == "f1" else r for r in sc.robots]
    sc2 = sc.model_copy(update={"robots": robots})
    got = sc2.dynamics_of("f1")
    assert got is not None and got.dead_time == 0.2 and got.tau_v == 0.16 and got.alpha_max == 2.0
    assert sc2.dynamics_of("leader") == sc.dynamics


def _sim(sc: scenario.Scenario, duration: float | None = None) -> record.Recording:
    mem = MemorySink("mem", {})
    sim.Simulator(sc).run(duration=duration, sink=mem)
    return mem.recording()


def test_no_dynamics_and_all_off_dynamics_give_the_ideal_run():
    sc = scenario.load(ROOT / "configs" / "sitl_rovers3.yaml").model_copy(update={"step": 0.04})
    ideal = sc.model_copy(update={"dynamics": None})
    off = sc.model_copy(update={"dynamics": DynamicsCfg()})
    a, b = _sim(ideal, 20.0), _sim(off, 20.0)
    for r in a.poses:
        for k in ("x", "y", "theta", "v", "w"):
            assert np.array_equal(a.poses[r][k], b.poses[r][k])


def test_fleet_sim_with_dynamics_applies_the_model():
    """The recorded (applied) speed of a robot with a dead time and a lag trails its command."""
    sc = scenario.load(ROOT / "configs" / "sitl_circle2ms.yaml")
    rec = _sim(sc, 4.0)
    p = rec.poses["leader"]
    assert p["v"][0] == 0.0  # the leader's 2 m/s command has not taken effect at t = 0
    # a_max = 1 m/s^2 after 0.04 s of dead time: 1 m/s at 1.04 s, less a lag of tau_v = 0.16 s
    i = int(np.argmin(np.abs(p["t"] - 1.04)))
    assert 0.8 < p["v"][i] < 1.0


# --------------------------------------------------------------------------- identify


def test_identify_recovers_a_known_model_from_a_fleet_sim_recording():
    """A model known to `fleet sim` comes back from its recording: dead time within one grid step (0.02 s),
    the lags within 0.05 s, the rate limits within 20 % (their grid is 26 % apart)."""
    # rate limits below the commands' own (the scenario's limits: 1 m/s^2, 2 rad/s^2), so that they act
    known = DynamicsCfg(tau_v=0.3, tau_w=0.1, dead_time=0.1, a_max=0.5, alpha_max=1.0)
    sc = scenario.load(ROOT / "configs" / "sitl_rovers3.yaml")
    sc = sc.model_copy(
        update={"step": 0.02, "dynamics": known, "control": sc.control.model_copy(update={"lag_compensation": False})}
    )
    rec = _sim(sc, 40.0)
    f, p = rec.formations["f2"], rec.poses["f2"]
    use = identify.scored(f["t"], np.array([s == "ok" for s in f["state"]]), p["t"])
    fit = identify.fit(f["t"], f["v_cmd"], f["w_cmd"], p["t"], p["v"], p["w"], use)
    got = fit.params()
    assert got["dead_time"] == pytest.approx(0.1, abs=0.021)
    assert got["tau_v"] == pytest.approx(0.3, abs=0.05) and got["tau_w"] == pytest.approx(0.1, abs=0.05)
    assert got["a_max"] == pytest.approx(0.5, rel=0.2) and got["alpha_max"] == pytest.approx(1.0, rel=0.2)
    assert fit.v.r2 > 0.99 and fit.w.r2 > 0.99


def test_identify_fits_the_sitl_recording_and_reports_its_residual(capsys):
    """Both followers of the committed SITL extract: a finite residual, most of the variance explained, better
    than the ideal unicycle; f2 through the CLI (--json), f1 through the same functions."""
    import json

    assert cli.main(["identify", str(SITL), "--robot", "f2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    rec = record.read(SITL)
    f, p = rec.formations["f1"], rec.poses["f1"]
    use = identify.scored(f["t"], np.array([s == "ok" for s in f["state"]]), p["t"])
    f1 = identify.fit(f["t"], f["v_cmd"], f["w_cmd"], p["t"], p["v"], p["w"], use).as_dict()
    for fit in (out, f1):
        for ch in ("v", "w"):
            c = fit[ch]
            assert math.isfinite(c["rms"]) and c["rms"] > 0.0
            assert c["r2"] > 0.9  # most of the measured variance
            assert c["r2"] > c["r2_ideal"] and c["rms"] < c["rms_ideal"]  # better than "it does what it is told"
        assert 0.0 <= fit["dynamics"]["dead_time"] <= 0.6


def test_identify_names_a_robot_that_is_not_recorded(capsys):
    assert cli.main(["identify", str(SITL), "--robot", "nobody"]) == 2
    assert "nobody" in capsys.readouterr().err


# --------------------------------------------------------------------------- the law with the model


def _slot(rec: record.Recording, follower: str, w_max: float) -> tuple[float, float]:
    """(mean slot error [m], share of control records with the turn command at its limit)."""
    f = rec.formations[follower]
    ok = np.array([s == "ok" for s in f["state"]])
    return float(np.mean(f["dist"])), float(np.mean(np.abs(f["w_cmd"][ok]) >= w_max - 1e-9))


def test_the_law_with_the_rover_model_holds_the_slot_on_the_circle_at_2_m_s():
    sc = scenario.load(ROOT / "configs" / "sitl_circle2ms.yaml")
    assert sc.dynamics is not None and sc.control.lag_compensation
    err, sat = _slot(_sim(sc), "f1", 1.0)
    assert err <= 0.3 and sat < 0.2  # issue 14's goal


def test_the_law_with_the_rover_model_holds_the_slots_on_the_s_curve():
    sc = scenario.load(ROOT / "configs" / "sitl_rovers3.yaml")
    assert sc.dynamics is not None
    rec = _sim(sc.model_copy(update={"step": 0.04}))  # the rovers' control rate (25 Hz), as on SITL
    for name in ("f1", "f2"):
        err, sat = _slot(rec, name, 1.0)
        assert err <= 0.3 and sat < 0.2, name
    assert report.metrics(rec)  # a recording the report reads


# --------------------------------------------------------------------------- the emulator and sim_robot


def _guided_rover(dyn: DynamicsParams | None):
    from mav_helpers import HOME

    from fleet.mavemu import RoverModel
    from fleet.mavproto import GUIDED, mavlink

    m = RoverModel(HOME, ekf_delay_s=1.0, dynamics=dyn)
    m.step(1.0)

    def cmd(command: int, *params: float) -> None:
        msg = mavlink.MAVLink_command_long_message(m.sysid, 1, command, 0, *params, *([0.0] * (7 - len(params))))
        msg._header = mavlink.MAVLink_header(msg.id, srcSystem=42, srcComponent=191)
        m.handle(msg)

    cmd(mavlink.MAV_CMD_DO_SET_MODE, 1, GUIDED)
    cmd(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert m.armed and m.mode == GUIDED

    def velocity(v: float, yaw_rate_ned: float) -> None:
        msg = mavlink.MAVLink_set_position_target_local_ned_message(
            0, m.sysid, 1, mavlink.MAV_FRAME_BODY_NED, 0x05C7, 0, 0, 0, v, 0, 0, 0, 0, 0, 0, yaw_rate_ned
        )
        msg._header = mavlink.MAVLink_header(msg.id, srcSystem=42, srcComponent=191)
        m.handle(msg)

    return m, velocity


def test_the_emulated_rover_follows_its_targets_through_the_model():
    p = DynamicsParams(tau_v=0.2, dead_time=0.1, a_max=1.0, alpha_max=2.0)
    m, velocity = _guided_rover(p)
    ref = Response(p)
    velocity(1.0, 0.5)
    north = 0.0
    for k in range(100):  # 1 s in 10 ms steps; the reference model gets the same held target
        ref.command(k * 0.01, 1.0, 0.5)
        dist, _ = ref.advance((k + 1) * 0.01)
        m.step(0.01)
        north += dist  # the path's length
        if k == 5:
            assert m.speed_m_s == 0.0 and m.yaw_rate_ned == 0.0  # inside the dead time
    assert m.speed_m_s == pytest.approx(ref.v, abs=1e-12) and m.yaw_rate_ned == pytest.approx(ref.w, abs=1e-12)
    assert 0.0 < m.speed_m_s < 0.9  # ramping at 1 m/s^2 after 0.1 s, behind a 0.2 s lag
    chord = math.hypot(m.north_m, m.east_m)  # the turn bends the path: its chord is a little shorter
    assert 0.99 * north < chord <= north


def test_the_ideal_emulated_rover_is_unchanged_by_an_all_off_model():
    a, va = _guided_rover(None)
    b, vb = _guided_rover(DynamicsParams())
    va(1.0, 0.3)
    vb(1.0, 0.3)
    for _ in range(50):
        a.step(0.02)
        b.step(0.02)
    assert (a.north_m, a.east_m, a.yaw_ned, a.speed_m_s) == (b.north_m, b.east_m, b.yaw_ned, b.speed_m_s)


def test_the_emulators_dynamics_flag_is_checked_like_a_scenario(capsys):
    from fleet.dynamics import spec
    from fleet.rover_emulator import _parse

    p = DynamicsParams(tau_v=0.16, dead_time=0.04, a_max=1.0, alpha_max=2.0)
    cfg = _parse(["--dynamics", spec(p)])
    assert cfg.dynamics == DynamicsCfg(tau_v=0.16, dead_time=0.04, a_max=1.0, alpha_max=2.0)
    for bad in ("tau_v=-1", "lag=0.1", "tau_v", "tau_v=x", "tau_v=0.1,tau_v=0.2"):
        with pytest.raises(SystemExit) as e:
            _parse(["--dynamics", bad])
        assert e.value.code == 2
        assert "--dynamics" in capsys.readouterr().err


def test_sim_robot_applies_its_model_and_stops_through_it():
    from fleet.robot import SimRobotCore

    p = DynamicsParams(dead_time=0.1, a_max=2.0)
    r = SimRobotCore(0.0, 0.0, 0.0, t=100.0, cmd_timeout=0.5, response=Response(p, 100.0))
    r.command(100.0, 1.0, 0.0)
    assert r.v == 0.0
    r.advance(100.6)  # 0.1 s dead, 0.5 s ramp to 1 m/s: 0.25 m; timeout at 100.5 s: ramps down after 100.6
    assert r.x == pytest.approx(0.25, abs=1e-9)
    assert r.timed_out == 1 and r.cmd == (0.0, 0.0)
    r.advance(102.0)
    assert r.v == 0.0 and r.x == pytest.approx(0.25 + 0.25, abs=1e-9)  # 0.5 s down from 1 m/s: 0.25 m
    r.halt(102.0)
    assert (r.v, r.w) == (0.0, 0.0) and r.halted


def test_fleet_sweep_refuses_a_rover_model_in_one_line(capsys, tmp_path):
    rc = cli.main(
        ["sweep", str(ROOT / "configs" / "sitl_rovers3.yaml"), "--samples", "2", "--out", str(tmp_path / "s")]
    )
    err = capsys.readouterr().err
    assert rc == 2 and "dynamics" in err and "fleet sim" in err and len(err.strip().splitlines()) == 1


def test_identify_prints_the_model_as_a_dynamics_line_and_each_channels_error():
    fit = identify.Fit(
        0.04,
        identify.ChannelFit(0.16, 1.0, 0.03, 0.99, 0.11, 0.88, 100),
        identify.ChannelFit(0.0, None, 0.06, 0.98, 0.49, -0.37, 100),
    )
    lines = identify.table(fit)
    assert lines[0] == "dynamics: {tau_v: 0.16, tau_w: 0, dead_time: 0.04, a_max: 1, alpha_max: null}"
    assert lines[2].split()[:4] == ["v", "0.0300", "m/s", "99.0"] and "(0.1100 m/s, 88.0 %)" in lines[2]
    assert lines[3].split()[:4] == ["w", "0.0600", "rad/s", "98.0"] and "(0.4900 rad/s, -37.0 %)" in lines[3]
