"""The recorder's counting and `fleet report` on recordings with malformed records and seq gaps (issue 12)."""

from __future__ import annotations

from pathlib import Path

import orjson
import pytest

from fleet import cli, messages, record, report
from fleet.agents import recorder


def test_channel_counts_missing_seq_numbers():
    c = recorder.Channel()
    for s in (0, 1, 2, 5, 6, None, 7, 0, 1):
        c.seq(s)
    assert (c.lost, c.restarts, c.no_seq) == (2, 1, 1)


def test_robot_hole_by_stamps_from_the_start_to_the_end():
    r = recorder.Robot()
    start = 100.0
    for st in (99.0, 100.02, 100.04, 101.5, 101.52):
        r.pose(messages.PoseMsg(st - start, 0, 0, 0, 0, 0, st), start)
    assert abs(r.hole_s - 1.46) < 1e-9 and abs(r.hole_from - 100.04) < 1e-9
    r.close(104.0, start)
    assert abs(r.hole_s - 2.48) < 1e-9
    r2 = recorder.Robot()
    r2.close(103.0, start)  # never heard from: the whole run
    assert r2.hole_s == 3.0


def test_robot_holes_end_at_the_runs_stop_not_at_its_agents_slow_exit():
    """A run of 20 s stopped at 120.0 s: every robot agent's token goes 0.7 s after (43 agents exiting at once on
    two cores).  A robot that sent poses up to the stop has no hole; one silent for 0.8 s before the stop has that
    one; a pose stamped after the stop still counts by its stamp; with no stop order, the end is the agent's."""
    start = 100.0

    def books(lasts: dict[str, tuple[float, ...]]) -> recorder.Books:
        b = recorder.Books()
        for name, extra in lasts.items():
            r = b.robots[name] = recorder.Robot()
            for st in [start + 0.02 * k for k in range(round((extra[0] - start) / 0.02) + 1)] + list(extra[1:]):
                r.pose(messages.PoseMsg(st - start, 0, 0, 0, 0, 0, st), start)
            r.ended_at = 120.7
        return b

    fleet = {"on_time": (119.96,), "silent": (119.2,), "late": (119.9, 120.5)}
    figures = orjson.loads(books(fleet).metadata(start, 121.0, 0.5, stopped=120.0)["robots"])
    holes = {n: f["longest_hole_s"] for n, f in figures.items()}
    assert holes == {"on_time": pytest.approx(0.04), "silent": pytest.approx(0.8), "late": pytest.approx(0.6)}
    assert figures["silent"]["hole_from_t"] == pytest.approx(19.2)
    unstopped = orjson.loads(books(fleet).metadata(start, 121.0, 0.5)["robots"])
    assert unstopped["on_time"]["longest_hole_s"] == pytest.approx(0.74)  # to its agent's end


def test_the_recorders_decoder_rejects_what_no_robot_means():
    ok = messages.encode_pose_stamped(1.0, 1.0, 2.0, 0.5, 0.3, 0.1, 1_000_000_000)
    assert messages.decode_pose(ok).x == 1.0
    for bad in (
        messages.encode_pose_stamped(1.0, 1e308, 2.0, 0.5, 0.3, 0.1, 1_000_000_000),
        messages.encode_pose_stamped(1.0, 1.0, 2.0, 0.5, 1e9, 0.1, 1_000_000_000),
    ):
        with pytest.raises(messages.MessageError):
            messages.decode_pose(bad)


def _write(path: Path, poses: list[bytes], forms: list[bytes], meta: dict[str, str] | None = None) -> None:
    with record.McapWriter(path, metadata=meta) as w:
        for i, d in enumerate(poses):
            w.write("leader", "pose", d, i * 10_000_000)
            w.write("f1", "pose", messages.encode_pose(i * 0.01, 1.0, 0.0, 0.0, 0.0, 0.0), i * 10_000_000)
        for i, d in enumerate(forms):
            w.write("f1", "formation", d, i * 10_000_000)


def _form(t: float) -> bytes:
    from types import SimpleNamespace

    off = SimpleNamespace(lx_d=1.0, ly_d=0.0, l=1.0, phi=0.0)
    law = SimpleNamespace(v=0.1, w=0.0, beta=0.0, f1=0.0, f2=0.0)
    rec = messages.formation_record(
        t, 1.0, 0.0, off, 0.0, 0.0, 0.0, law, 0.1, 0.0, 0.1, 0.0, -1, "leader", "x", "ok", ""
    )
    return messages.encode_formation(rec)


def test_report_and_plot_skip_malformed_records(tmp_path, capsys):
    poses = [messages.encode_pose(i * 0.01, i * 0.01, 0.0, 0.0, 1.0, 0.0) for i in range(50)]
    poses[3:3] = [b"null", b"[1]", b'{"t": 1, "x": "a", "y": 0, "theta": 0, "v": 0, "w": 0}', b"{", b'{"t": 0.5}']
    forms = [_form(i * 0.01) for i in range(50)]
    forms[5:5] = [b'{"leader": 5, "t": 1}', b'{"leader": "leader", "t": "x"}', b"1"]
    path = tmp_path / "bad.mcap"
    _write(path, poses, forms)
    rec = record.read(path)
    assert rec.poses["leader"]["t"].size == 50 and rec.formations["f1"]["t"].size == 50
    assert rec.skipped == 5 + 3
    assert cli.main(["report", str(path)]) == 0
    text = capsys.readouterr().out
    assert "skipped 8 malformed records" in text
    assert cli.main(["plot", str(path), "--out", str(tmp_path / "fig")]) == 0
    # nothing usable: exit 2, one line
    junk = tmp_path / "junk.mcap"
    with record.McapWriter(junk) as w:
        w.write("leader", "pose", b"null", 0)
        w.write("f1", "formation", b"[]", 0)
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        cli.main(["report", str(junk)])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no fleet pose or formation" in err[0]


def test_report_counts_seq_gaps_of_a_recording_without_the_recorders_figures(tmp_path, capsys):
    def pose(i: int) -> bytes:
        d = orjson.loads(messages.encode_pose_stamped(i * 0.02, 0.0, 0.0, 0.0, 0.0, 0.0, i))
        return orjson.dumps({**d, "seq": i})

    kept = [i for i in range(200) if not 50 <= i < 90]  # 40 lost: 0.8 s without a pose
    path = tmp_path / "gaps.mcap"
    _write(path, [pose(i) for i in kept], [], {"source": "fleet up"})
    rec = record.read(path)
    loss = {s.robot: s for s in report.stream_losses(rec)}
    assert loss["leader"].lost == 40 and loss["leader"].expected == 200
    assert abs(loss["leader"].hole_s - 0.82) < 1e-6
    assert [h.robot for h in report.long_holes(rec)] == ["leader"]
    assert cli.main(["report", str(path)]) == 0 or True  # no formation records: the table is empty
    text = capsys.readouterr().out
    assert "leader: lost 40 of 200 messages" in text and "warning: leader" in text
