"""Supervision in-process (the fleet itself: test_supervision.py): the restart decision, the agent record's
contract, the scenario's ``fleet.restart``, who may put the records, and the report's gaps as no data."""

from __future__ import annotations

import math
import re

import pytest

from fleet import keys, messages, record, report, scenario, supervise
from fleet.messages import AgentEvent, MessageError

BASE = """
name: s
duration: 10.0
robots:
  - name: leader
    initial: {x: 0.0, y: 0.0, theta: 0.0}
    motion: {kind: segments, segments: [{duration: 10.0, v: 0.2, w: 0.0}]}
  - name: f1
    leader: leader
    offset: {l: 1.0, phi: pi}
"""


def _policy(text: str = "") -> scenario.RestartCfg:
    return scenario.parse(BASE + text, "s.yaml").fleet.restart


def test_default_policy_restarts_robot_agents_with_a_doubling_back_off_then_gives_up():
    p = _policy()
    assert (p.policy, p.max_restarts, p.backoff_s, p.backoff_max_s) == ("on-failure", 3, 0.5, 8.0)
    waits = []
    for n in range(3):
        d = supervise.decide(p, "sim_robot", n, -9)
        assert d.restart and not d.gave_up and d.attempt == n + 1
        waits.append(d.wait_s)
    assert waits == [0.5, 1.0, 2.0]
    d = supervise.decide(p, "sim_robot", 3, -9)
    assert d.gave_up and not d.restart and "max_restarts" in d.why


def test_back_off_is_capped():
    p = _policy("fleet: {restart: {backoff_s: 3, backoff_max_s: 5, max_restarts: 10}}")
    assert [p.backoff(n) for n in (1, 2, 3, 9)] == [3.0, 5.0, 5.0, 5.0]


@pytest.mark.parametrize("kind", supervise.RESTARTABLE)
def test_every_robot_agent_is_restarted_on_failure(kind):
    assert supervise.decide(_policy(), kind, 0, 1).restart


def test_never_gives_up_at_once_and_a_clean_exit_or_the_recorder_is_not_restarted():
    d = supervise.decide(_policy("fleet: {restart: {policy: never}}"), "mavlink_bridge", 0, 1)
    assert d.gave_up and not d.restart and "never" in d.why
    d = supervise.decide(_policy(), "follower", 0, 0)
    assert not d.restart and not d.gave_up
    for kind in ("recorder", "foxglove_live"):
        d = supervise.decide(_policy(), kind, 0, -9)
        assert not d.restart and not d.gave_up


@pytest.mark.parametrize(
    "text, where",
    [
        ("fleet: {restart: {policy: always}}", "fleet.restart.policy"),
        ("fleet: {restart: {max_restarts: -1}}", "fleet.restart.max_restarts"),
        ("fleet: {restart: {backoff_s: .nan}}", "fleet.restart.backoff_s"),
        ("fleet: {restart: {tries: 3}}", "fleet.restart.tries"),
    ],
)
def test_a_bad_restart_section_is_one_line_naming_the_field(text, where):
    with pytest.raises(scenario.ScenarioError) as ei:
        scenario.parse(BASE + text, "s.yaml")
    msg = str(ei.value)
    assert msg.startswith("s.yaml:") and where in msg and "\n" not in msg


def test_agent_event_round_trips_and_rejects_what_is_not_the_contract():
    e = AgentEvent("sim_robot", "f1", "died", 3.25, 1_700_000_000_000_000_000, 0, None, "SIGKILL", 4242, "x", "ab12")
    assert messages.decode_agent_event(messages.encode_agent_event(e)) == e
    ok = messages.encode_agent_event(e)
    for bad in (
        ok.replace(b'"died"', b'"exploded"'),
        ok.replace(b'"sim_robot"', b'"toaster"'),
        ok.replace(b'"f1"', b'"1f/../x"'),
        ok.replace(b'"SIGKILL"', b'"rm -rf"'),
        ok.replace(b'"attempt":0', b'"attempt":-1'),
        b"[]",
        b"not json",
    ):
        with pytest.raises(MessageError):
            messages.decode_agent_event(bad)


def _matches(pattern: str, key: str) -> bool:
    rx = "^" + re.escape(pattern).replace(r"\*\*", ".*").replace(r"\*", "[^/]*") + "$"
    return re.match(rx, key) is not None


def test_only_the_supervisor_may_put_agent_records_and_the_recorder_may_read_them():
    sc = scenario.parse(BASE, "s.yaml")
    key = f"{sc.fleet.namespace}/{messages.AGENTS_TOPIC}"
    putters = {g.cn for g in keys.grants(sc) if any(_matches(p, key) for p in g.put)}
    assert putters == {keys.SUPERVISOR, keys.ROUTER}  # the router only forwards what its own policy let through
    rec = next(g for g in keys.grants(sc) if g.cn == keys.cn_of("_run", "recorder"))
    assert any(_matches(p, key) for p in rec.subscribe)


def _formation(t: float, dist: float, state: str) -> bytes:
    r = messages.FormationRecord(
        t, -1.0, 0.0, -1.0, 0.0, 1.0, math.pi, dist, 0.0, dist, 0.0, 0.0, 0.0, 0.0, 0.0, 0.2, 0.0, 0.2, 0.0,
        0.2 if state == "ok" else 0.0, 0.0, 1.0, "leader", "li_xiao", state, "",
    )  # fmt: skip
    return messages.encode_formation(r)


def _recording(tmp_path, events: bool = True) -> record.Recording:
    """A `fleet up` recording at 10 Hz for 10 s where f1's robot is silent from t = 4 to 6 s (its agent killed
    and restarted) while its follower agent goes on recording a frozen 1 m error as stale_pose."""
    path = tmp_path / "run.mcap"
    start_ns = 1_700_000_000_000_000_000
    meta = {"source": "fleet up", "scenario": "s", "scenario_yaml": BASE, "start_ns": str(start_ns)}
    with record.McapWriter(path, metadata=meta) as w:
        for i in range(101):
            t = i / 10
            ns = start_ns + round(t * 1e9)
            w.write("leader", "pose", messages.encode_pose(t, 0.2 * t, 0.0, 0.0, 0.2, 0.0), ns)
            gap = 4.0 < t < 6.0
            if not gap:
                w.write("f1", "pose", messages.encode_pose(t, 0.2 * t - 1.0, 0.0, 0.0, 0.2, 0.0), ns)
            w.write("f1", "formation", _formation(t, 1.0 if gap else 0.01, "stale_pose" if gap else "ok"), ns)
        if events:
            for ev, t, sig in (("died", 4.05, "SIGKILL"), ("restarted", 4.6, None)):
                e = AgentEvent("sim_robot", "f1", ev, t, start_ns + round(t * 1e9), int(ev == "restarted"), None, sig)
                w.agent_event(messages.encode_agent_event(e), start_ns + round(t * 1e9))
    return record.read(path)


def test_a_gap_in_the_poses_is_no_data_in_the_metrics_and_said_with_its_cause(tmp_path):
    rec = _recording(tmp_path)
    assert [e.event for e in rec.agent_events] == ["died", "restarted"]
    gaps = report.pose_gaps(rec)
    assert len(gaps) == 1
    g = gaps[0]
    assert g.robot == "f1" and g.t0 == pytest.approx(4.0) and g.t1 == pytest.approx(6.0) and not g.to_end
    assert "killed by SIGKILL" in g.cause and "restarted" in g.cause
    lines = report.gap_lines(rec)
    assert any(ln.startswith("f1: no pose for 2.00 s from t = 4.00 s") and "not a robot at rest" in ln for ln in lines)
    (m,) = report.metrics(rec)
    # the records made once f1's last pose was older than stale_after are left out (neither an error nor a
    # failsafe record); those before it (the follower did not know yet) stay, as stale_pose
    t = rec.formations["f1"]["t"]
    limit = report.stale_after(rec)
    dropped = int(((t > 4.0 + limit) & (t < 6.0)).sum())
    stale_kept = int(((t > 4.0) & (t < 6.0)).sum()) - dropped
    assert dropped > 0 and m.lost_frac == pytest.approx(stale_kept / (t.size - dropped))
    assert m.rms_err < 0.5
    assert m.final_err == pytest.approx(0.01)


def test_the_closest_approach_skips_the_instants_a_robot_was_not_heard_from(tmp_path):
    rec = _recording(tmp_path, events=False)
    ap = report.closest_approach(rec)
    assert ap is not None and not (4.5 < ap.t < 6.0)
    assert report.pose_gaps(rec)[0].cause == ""


def test_a_simulated_recording_has_no_gaps(tmp_path):
    rec = _recording(tmp_path)
    rec.metadata["source"] = "fleet sim"
    assert report.pose_gaps(rec) == []
