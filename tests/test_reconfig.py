"""Changing the formation while it runs, in-process: the tree change (``fleet.reconfig.apply``), the
transition (no jump, within the share of v_max), the scenario's ``changes:`` checks and the payloads."""

from __future__ import annotations

import contextlib
import copy
import itertools
import math

import numpy as np
import pytest
import yaml

from conftest import CONFIGS
from fleet import formation, messages, reconfig, scenario

RECONF = CONFIGS / "reconfigure.yaml"
BASE = yaml.safe_load(RECONF.read_text())


def line_tree() -> dict[str, reconfig.Slot]:
    return scenario.load(RECONF).tree


# --------------------------------------------------------------------------- the tree


def test_apply_changes_only_what_it_names_and_leaves_the_old_tree():
    old = line_tree()
    before = dict(old)
    new = reconfig.apply(old, {"f2": reconfig.Edit("leader", 1.5, 3 * math.pi / 4)}, 20.0, 60.0)
    assert old == before
    assert new["f2"] == reconfig.Slot("leader", 1.5, 3 * math.pi / 4, 0.0, 0.0, 20.0)
    assert {n: s for n, s in new.items() if n != "f2"} == {n: s for n, s in old.items() if n != "f2"}
    assert reconfig.changed(old, new) == ["f2"]


@pytest.mark.parametrize(
    ("edits", "robot", "words"),
    [
        ({"f1": reconfig.Edit("f4")}, "f1", "cycle"),
        ({"f2": reconfig.Edit("f2")}, "f2", "cannot follow itself"),
        ({"f9": reconfig.Edit("leader")}, "f9", "unknown robot 'f9'"),
        ({"f1": reconfig.Edit("ghost")}, "f1", "unknown robot 'ghost'"),
        ({"leader": reconfig.Edit("f1")}, "leader", "is a root"),
        ({"f1": reconfig.Edit(None, -1.0, 0.0)}, "f1", "l must be"),
        ({"f1": reconfig.Edit(None, 1.0, 0.0, -0.1)}, "f1", "reaches 0 before the run ends"),
        ({"f1": reconfig.Edit(None, None, None, 0.1)}, "f1", "needs its offset"),
    ],
)
def test_apply_rejects_with_a_reason_and_the_old_tree_stays(edits, robot, words):
    old = line_tree()
    before = dict(old)
    with pytest.raises(formation.FormationError) as e:
        reconfig.apply(old, edits, 20.0, 60.0)
    assert words in e.value.reason
    assert old == before


def test_an_offset_given_in_part_keeps_the_rest_as_it_stands_at_the_change():
    tree = {"a": reconfig.Slot(None), "b": reconfig.Slot("a", 1.0, 0.5, 0.1, 0.0)}
    new = reconfig.apply(tree, {"b": reconfig.Edit(None, None, 2.0)}, 10.0)
    assert new["b"].l == pytest.approx(2.0) and new["b"].phi == 2.0  # l^d at t = 10 was 1 + 0.1 x 10
    assert new["b"].offset().polar(10.0)[0] == pytest.approx(2.0)


def test_anchors_follow_the_new_tree():
    sc = scenario.load(RECONF)
    (_, wedge), (_, line) = sc.trees()
    a = reconfig.tree_anchors(wedge, "f4")
    assert (a.leader, a.leader_is_root, a.root) == ("f2", False, "leader")
    assert [n for n, _ in a.ancestors] == ["leader"]
    # the composed offset from the root is the sum of f2's and f4's offsets (both 1.5 m at 3 pi / 4)
    d = a.root_offset.at(30.0)
    assert (d.lx_d, d.ly_d) == pytest.approx((2 * 1.5 * math.cos(3 * math.pi / 4), 2 * 1.5 * math.sin(3 * math.pi / 4)))
    b = reconfig.tree_anchors(line, "f4")
    assert (b.leader, [n for n, _ in b.ancestors]) == ("f3", ["f2", "f1", "leader"])
    assert reconfig.tree_anchors(line, "f1").leader_is_root


# --------------------------------------------------------------------------- the transition


def _sample(tr: reconfig.Transition, n: int = 4001) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ts = np.linspace(tr.t_c, tr.t_c + tr.duration * 1.2, n)
    ds = [tr.at(float(t)) for t in ts]
    return ts, np.array([(d.lx_d, d.ly_d) for d in ds]), np.array([(d.lx_d_dot, d.ly_d_dot) for d in ds])


@pytest.mark.parametrize("v_max", [1.2, 0.5, None])
@pytest.mark.parametrize(
    ("start", "target"),
    [((-2.4, 0.0), (1.5, 3 * math.pi / 4)), ((-1.2, 0.0), (1.5, 5 * math.pi / 4)), ((2.0, 0.1), (1.5, math.pi))],
)
def test_transition_starts_where_the_follower_is_ends_on_the_slot_within_the_speed_share(start, target, v_max):
    goal = reconfig.Slot("a", target[0], target[1], 0.0, 0.0, 20.0).offset()
    tr = reconfig.transition(20.0, start[0], start[1], goal, v_max)
    ts, xy, vel = _sample(tr)
    assert xy[0] == pytest.approx(start)
    g = goal.at(tr.t_c + tr.duration)
    assert xy[-1] == pytest.approx((g.lx_d, g.ly_d))
    assert tr.at(tr.t_c + tr.duration + 1.0) == goal.at(tr.t_c + tr.duration + 1.0)
    # no jump: consecutive samples move by at most the peak speed times their spacing
    speed = np.hypot(vel[:, 0], vel[:, 1])
    cap = reconfig.SPEED_SHARE * (reconfig.V_UNLIMITED if v_max is None else v_max)
    assert speed.max() <= cap * (1 + 1e-9) or tr.duration == reconfig.MIN_TRANSITION_S
    step = np.hypot(*np.diff(xy, axis=0).T)
    assert step.max() <= speed.max() * (ts[1] - ts[0]) * 1.01 + 1e-12
    # the rates are the derivatives of the offsets (what the law's feed-forward is given)
    num = np.gradient(xy, ts, axis=0)
    assert np.abs(num[1:-1] - vel[1:-1]).max() < 1e-3
    assert speed[0] == pytest.approx(0.0, abs=1e-12)  # it starts at rest relative to the leader


def test_a_path_across_the_leader_goes_around_it():
    goal = reconfig.Slot("a", 1.5, math.pi).offset()  # behind
    tr = reconfig.transition(0.0, 1.5, 0.0, goal, 1.2)  # from in front
    assert tr.polar_path
    _, xy, _ = _sample(tr)
    assert np.hypot(xy[:, 0], xy[:, 1]).min() == pytest.approx(1.5)


def test_transition_time_is_what_the_speed_share_allows():
    assert reconfig.transition_time(2.0, 1.0) == pytest.approx(1.5 * 2.0 / (reconfig.SPEED_SHARE * 1.0))
    assert reconfig.transition_time(1e-6, 1.0) == reconfig.MIN_TRANSITION_S
    assert reconfig.transition_time(1e9, 1.0) == reconfig.MAX_TRANSITION_S


def test_begin_replaces_the_offsets_it_is_given_a_start_for():
    _, wedge = scenario.load(RECONF).trees()[0]
    a = reconfig.tree_anchors(wedge, "f4")
    b = reconfig.begin(a, 20.0, (-2.4, 0.0), (-3.6, 0.0), 1.2)
    assert isinstance(b.offset, reconfig.Transition) and isinstance(b.root_offset, reconfig.Transition)
    assert (b.offset.at(20.0).lx_d, b.root_offset.at(20.0).lx_d) == pytest.approx((-2.4, -3.6))
    assert b.ancestors == a.ancestors and b.leader == a.leader
    assert reconfig.begin(a, 20.0, None, None, 1.2) == a


# --------------------------------------------------------------------------- the scenario's changes


def test_reconfigure_config_goes_line_wedge_line():
    sc = scenario.load(RECONF)
    (t1, wedge), (t2, line) = sc.trees()
    assert (t1, t2) == (30.0, 60.0)
    assert reconfig.leaders_of(wedge) == {"leader": None, "f1": "leader", "f2": "leader", "f3": "f1", "f4": "f2"}
    assert reconfig.leaders_of(line) == sc.leaders


def _text(fn) -> str:
    d = copy.deepcopy(BASE)
    fn(d)
    return yaml.safe_dump(d, sort_keys=False)


def _set_change(i, path, value):
    def f(d):
        node = d["changes"][i]
        for p in path[:-1]:
            node = node[p]
        node[path[-1]] = value

    return f


@pytest.mark.parametrize(
    ("fn", "words"),
    [
        (_set_change(1, ["robots", "f1", "leader"], "f4"), ["changes.1.robots.f1.leader", "cycle"]),
        (_set_change(0, ["robots", "f9"], {"leader": "f1"}), ["changes.0.robots.f9", "unknown robot 'f9'"]),
        (_set_change(1, ["robots", "f3", "leader"], "ghost"), ["changes.1.robots.f3.leader", "unknown robot 'ghost'"]),
        (_set_change(0, ["robots", "leader"], {"leader": "f1"}), ["changes.0.robots.leader", "is a root"]),
        (_set_change(1, ["at"], 10.0), ["changes.1.at", "not after the previous change"]),
        (_set_change(1, ["at"], 90.0), ["changes.1.at", "not within the run"]),
        (_set_change(0, ["at"], -1.0), ["changes.0.at", "greater than 0"]),
        (_set_change(0, ["robots", "f1"], {}), ["changes.0.robots.f1", "needs a 'leader', an 'offset'"]),
        (_set_change(0, ["robots", "f1", "offset", "l"], 0.0), ["changes.0.robots.f1.offset.l", "greater than 0"]),
        (_set_change(0, ["robots", "f1", "speed"], 1.0), ["changes.0.robots.f1.speed", "unknown key"]),
        (_set_change(0, ["robots", "9x"], {"leader": "f1"}), ["changes.0.robots.9x", "robot name"]),
    ],
)
def test_a_bad_change_is_one_line_naming_file_field_and_reason(fn, words):
    with pytest.raises(scenario.ScenarioError) as e:
        scenario.parse(_text(fn), "r.yaml")
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("r.yaml:")
    for w in words:
        assert w in msg, msg
    assert e.value.line is not None


# --------------------------------------------------------------------------- the payloads


def _change() -> messages.FormationChange:
    _, wedge = scenario.load(RECONF).trees()[0]
    slots = tuple(messages.TreeSlot(n, *s) for n, s in wedge.items())
    return messages.FormationChange(1, 1_800_000_000_000_000_000, 20.0, slots, "0123abcd", "fleet set")


def test_formation_change_round_trips():
    c = _change()
    assert messages.decode_formation_change(messages.encode_formation_change(c)) == c


def test_set_request_and_reply_round_trip():
    r = messages.SetRequest((("f1", "f2", 1.0, 2.356, None, None), ("f3", None, None, 0.5, None, None)), "ab")
    assert messages.decode_set_request(messages.encode_set_request(r)) == r
    a = messages.SetReply(True, "", 3, 123, 4.5, "ab")
    assert messages.decode_set_reply(messages.encode_set_reply(a)) == a
    n = messages.SetReply(False, "cycle in the formation: f1 -> f2 -> f1")
    assert messages.decode_set_reply(messages.encode_set_reply(n)) == n


BAD_CHANGES = [
    b"not json",
    b"[]",
    b'{"version": 1, "at_ns": 1, "t": 0, "robots": []}',
    b'{"version": 1, "at_ns": 1, "t": 0, "robots": [{"name": "a", "leader": null}, {"name": "a", "leader": null}]}',
    b'{"version": 1, "at_ns": 1, "t": 0, "robots": [{"name": "a/b", "leader": null}]}',
    b'{"version": 1, "at_ns": 1, "t": 0, "robots": [{"name": "b", "leader": "a", "l": 0, "phi": 0, "l_rate": 0,'
    b' "phi_rate": 0, "t0": 0}]}',
    b'{"version": 1, "at_ns": 1, "t": 0, "robots": [{"name": "b", "leader": "a", "l": 1e300, "phi": 0, "l_rate": 0,'
    b' "phi_rate": 0, "t0": 0}]}',
    b'{"version": -1, "at_ns": 1, "t": 0, "robots": [{"name": "a", "leader": null}]}',
    b'{"version": 1, "at_ns": 1, "t": 0, "robots": [{"name": "a", "leader": null}], "run_id": "XYZ"}',
    b'{"version": 1, "at_ns": 1, "t": 0, "robots": [{"name": "a", "leader": null}], "source": "me"}',
]


@pytest.mark.parametrize("data", BAD_CHANGES)
def test_a_bad_formation_change_is_a_message_error(data):
    with pytest.raises(messages.MessageError):
        messages.decode_formation_change(data)


@pytest.mark.parametrize(
    "data",
    [
        b'{"robots": {}}',
        b'{"robots": {"f1": {}}}',
        b'{"robots": {"f1": {"leader": 3}}}',
        b'{"robots": {"f1": {"l": -1}}}',
        b'{"robots": {"f1": {"l": 1, "speed": 2}}}',
        b'{"robots": {"f1": {"phi": 1e9}}}',
        b'{"robots": ["f1"]}',
    ],
)
def test_a_bad_set_request_is_a_message_error(data):
    with pytest.raises(messages.MessageError):
        messages.decode_set_request(data)


# --------------------------------------------------------------------------- fleet sim runs them; the report splits


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    """configs/reconfigure.yaml in fleet sim for 65 s (both changes), written to MCAP and read back."""
    from fleet import record, sim

    sc = scenario.load(RECONF)
    out = tmp_path_factory.mktemp("rc") / "run.mcap"
    meta = record.sim_metadata("fleet sim", sc, RECONF, 65.0)
    with record.McapWriter(out, metadata=meta) as w:
        sim.Simulator(sc).run(duration=65.0, sink=record.SimSink(w))
    return sc, record.read(out)


@pytest.mark.slow
def test_fleet_sim_records_each_change_and_every_follower_applies_it_at_its_instant(sim_run):
    sc, rec = sim_run
    assert [(c.version, c.t, c.source) for c in rec.changes] == [(1, 30.0, "scenario"), (2, 60.0, "scenario")]
    trees = [sc.tree, *(t for _, t in sc.trees())]
    for c, (old, new) in zip(rec.changes, itertools.pairwise(trees), strict=True):
        assert reconfig.tree_of(c) == new
        for name in reconfig.changed(old, new):
            f = rec.formations[name]
            t, notes = f["t"], f["note"]
            after = np.nonzero(t >= c.t - 1e-9)[0]
            # the first record at the change instant is in transition; none in the second before it is
            assert "transition" in notes[after[0]], name
            assert not any("transition" in n for n, x in zip(notes, t, strict=True) if c.t - 1.0 < x < c.t - 1e-9)


@pytest.mark.slow
def test_no_jump_at_a_change_the_slot_error_stays_small(sim_run):
    _, rec = sim_run
    for name, f in rec.formations.items():
        d = np.hypot(f["ex"], f["ey"])
        for tc in (30.0, 60.0):
            i = int(np.searchsorted(f["t"], tc - 1e-9))
            # the transition starts from where the follower is: the error just after equals the one just before
            assert abs(d[i] - d[i - 1]) < 0.01, (name, tc, d[i - 1], d[i])


@pytest.mark.slow
def test_report_splits_the_metrics_at_the_changes(sim_run):
    from fleet import report

    _, rec = sim_run
    ms = report.metrics(rec)
    segs = sorted({m.segment for m in ms})
    assert segs == ["30.00-60.00 s (v1)", "60.00-end s (v2)", "start-30.00 s (v0)"]
    by = {(m.segment, m.follower): m for m in ms}
    assert by[("30.00-60.00 s (v1)", "f4")].leader == "f2" and by[("60.00-end s (v2)", "f4")].leader == "f3"
    assert by[("start-30.00 s (v0)", "f1")].duration < 30.0 <= by[("30.00-60.00 s (v1)", "f1")].duration + 0.02
    headers, rows = report.table_rows(ms)
    assert headers[0] == "segment" and len(rows) == 12


# --------------------------------------------------------------------------- the follower's tick after a switch


def _as_scenario(sc: scenario.Scenario, tree: reconfig.Tree) -> scenario.Scenario:
    """The scenario with ``tree`` as its formation (the robots' leaders and offsets)."""
    robots = [
        r
        if tree[r.name].leader is None
        else r.model_copy(
            update={
                "leader": tree[r.name].leader,
                "offset": scenario.OffsetCfg(l=tree[r.name].l, phi=tree[r.name].phi),
                "initial_relative": None,
            }
        )
        for r in sc.robots
    ]
    return sc.model_copy(update={"robots": robots, "changes": []})


@pytest.mark.parametrize("reference", ["pose", "root", "reference", "blend"])
@pytest.mark.parametrize("on_lost", ["stop", "reattach"])
def test_switch_gives_the_core_the_place_a_core_built_on_the_new_tree_has(reference, on_lost):
    from fleet import build
    from fleet.messages import PoseMsg

    sc0 = scenario.load(RECONF)
    sc = sc0.model_copy(
        update={"formation": sc0.formation.model_copy(update={"reference": reference, "on_leader_lost": on_lost})}
    )
    (_, wedge), _ = sc.trees()
    for name in ("f1", "f2", "f3", "f4"):
        core = build.build_follower(sc, name, 0.0, 0.02)
        want = build.build_follower(_as_scenario(sc, wedge), name, 0.0, 0.02)
        core.switch(build.anchors_in(sc, wedge, name), *reconfig.moved(sc.tree, wedge, name))
        assert (core.leader, core.leader_is_root, core.root) == (want.leader, want.leader_is_root, want.root)
        assert [n for n, _ in core.ancestors] == [n for n, _ in want.ancestors]
        assert bool(core.ancestors) == (on_lost == "reattach" and not want.leader_is_root)
        t = 50.0  # the offsets, once the transitions are over, are the new tree's
        assert core.offset.at(t) == want.offset.at(t)
        assert core.root_offset is not None and want.root_offset is not None
        assert core.root_offset.at(t) == pytest.approx(want.root_offset.at(t))
        for (_, p), (_, q) in zip(core.ancestors, want.ancestors, strict=True):
            assert p.at(t) == pytest.approx(q.at(t))
        # the first tick with the poses starts the transitions from where the follower is
        assert core.pending is not None
        lead = PoseMsg(30.0, 0.0, 0.0, 0.0, 0.3, 0.0, 30.0)
        own = PoseMsg(30.0, -2.0, 0.5, 0.0, 0.3, 0.0, 30.0)
        tick = core.step(30.0, lead, own, neighbours=(), root=lead, ref=lead)
        assert core.pending is None and "transition" in tick.record.note
        src = core.root_offset if reference == "root" and not core.leader_is_root else core.offset
        d = src.at(30.0)
        assert (d.lx_d, d.ly_d) == pytest.approx((-2.0, 0.5))
        assert abs(tick.record.ex) < 1e-9 and abs(tick.record.ey) < 1e-9  # no jump: the slot is where it is


def test_a_switch_waits_for_the_new_leaders_pose():
    from fleet import build
    from fleet.messages import PoseMsg

    sc = scenario.load(RECONF)
    (_, wedge), _ = sc.trees()
    core = build.build_follower(sc, "f2", 0.0, 0.02)
    core.switch(build.anchors_in(sc, wedge, "f2"), *reconfig.moved(sc.tree, wedge, "f2"))
    own = PoseMsg(30.0, -2.0, 0.5, 0.0, 0.3, 0.0, 30.0)
    tick = core.step(30.0, None, own)
    assert tick.state == "leader_lost" and core.pending is not None
    lead = PoseMsg(30.1, 0.0, 0.0, 0.0, 0.3, 0.0, 30.1)
    core.step(30.1, lead, own._replace(stamp=30.1))
    assert core.pending is None


# --------------------------------------------------------------------------- fleet set's flags, in-process


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["set", "fleet"], "give --robot NAME"),
        (["set", "fleet", "--robot", "f1"], "nothing to change"),
        (["set", "fleet", "--robot", "f1", "--l", "-1"], "--l -1.0: want a distance > 0 m"),
        (["set", "fleet", "--robot", "f1", "--phi", "nan"], "want a finite number"),
        (["set", "fleet", "--robot", "9x", "--leader", "f1"], "not a robot name"),
        (["set", "fleet", "--robot", "f1", "--leader", "f2"], "a namespace needs --connect"),
        (["set", "no such/../dir", "--robot", "f1", "--leader", "f2"], "neither a run folder nor a namespace"),
        (["set", "fleet", "--robot", "f1", "--leader", "f2", "--timeout", "0"], "--timeout 0.0"),
    ],
)
def test_fleet_set_bad_flags_are_one_line_and_exit_2(args, words, capsys):
    from fleet import cli

    assert cli.main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0], err


def test_fleet_set_on_a_folder_without_a_running_fleet(tmp_path, capsys):
    from fleet import cli

    assert cli.main(["set", str(tmp_path), "--robot", "f1", "--leader", "f2"]) == 2
    assert "no control.json of a running `fleet up`" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("robots: {f1: {leader: f2, speed: 3}}\n", ["c.yaml:1", "robots.f1.speed", "unknown key"]),
        ("robots: {f1: {offset: {l: 0}}}\n", ["robots.f1.offset.l", "greater than 0"]),
        ("robots: {}\n", ["robots", "at least 1"]),
        ("- f1\n", ["want a mapping"]),
        ("robots: [a\n", ["not valid YAML"]),
    ],
)
def test_fleet_set_file_errors_are_one_line(tmp_path, text, words, capsys):
    from fleet import cli

    f = tmp_path / "c.yaml"
    f.write_text(text)
    assert cli.main(["set", "fleet", "--file", str(f)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and all(w in err[0] for w in words), err


# --------------------------------------------------------------------------- decoders: untrusted input


def _json_values():
    from hypothesis import strategies as st

    scalars = st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats() | st.text(max_size=20)
    return st.recursive(
        scalars, lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=5), max_leaves=20
    )


def test_the_new_decoders_raise_only_message_error_on_anything():
    import orjson
    from hypothesis import given, settings
    from hypothesis import strategies as st

    keys = st.sampled_from(["robots", "version", "at_ns", "t", "run_id", "source", "leader", "l", "phi", "name"])
    doc = st.dictionaries(keys, _json_values(), max_size=6)

    @settings(max_examples=300, deadline=None)
    @given(doc)
    def check(d):
        try:
            data = orjson.dumps(d, option=orjson.OPT_NON_STR_KEYS)
        except (TypeError, orjson.JSONEncodeError):
            return
        for decode in (messages.decode_formation_change, messages.decode_set_request, messages.decode_set_reply):
            with contextlib.suppress(messages.MessageError):
                decode(data)

    check()


def test_reconfig_is_pure_and_of_the_library():
    from test_layers import APP, IO, MODULES, _is

    found = MODULES["fleet.reconfig"]
    assert not [m for m in found if _is(m, IO) or _is(m, APP)], found
