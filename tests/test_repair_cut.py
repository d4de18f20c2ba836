"""`fleet repair` on files cut short at every kind of place, in-process (the SIGKILLed recorder: test_repair.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
from mcap.reader import NonSeekingReader, make_reader

from fleet import cli, messages, record, repair


def _cut_copy(tmp_path: Path) -> tuple[Path, int]:
    """A file as a writer killed mid-chunk leaves it: flushed chunks, then one with the placeholder length."""
    path = tmp_path / "live.mcap"
    w = record.McapWriter(path, metadata={"scenario": "s"}, chunk_size=4096)
    for i in range(500):
        w.write("r1", "pose", messages.encode_pose(i * 0.01, 0.0, 0.0, 0.0, 0.0, 0.0), i * 10_000_000)
    w.flush()
    for i in range(500, 520):
        w.write("r1", "pose", messages.encode_pose(i * 0.01, 0.0, 0.0, 0.0, 0.0, 0.0), i * 10_000_000)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes())
    w.close()
    return cut, 500


def test_the_mcap_readers_refuse_a_cut_file_and_read_the_repaired_one(tmp_path):
    cut, flushed = _cut_copy(tmp_path)
    assert repair.needs_repair(cut)
    with open(cut, "rb") as f, pytest.raises(Exception):  # noqa: B017 - what the issue reports
        list(make_reader(f).iter_messages())
    s = repair.repair(cut, tmp_path / "fixed.mcap")
    assert not s.complete and len(s.messages) >= flushed
    for reader in (make_reader, NonSeekingReader):
        with open(tmp_path / "fixed.mcap", "rb") as f:
            assert len(list(reader(f).iter_messages())) == len(s.messages)
    rec = record.read(tmp_path / "fixed.mcap")
    assert not rec.truncated and rec.poses["r1"]["t"].size == len(s.messages) and rec.metadata["scenario"] == "s"


def test_repair_cli_errors_are_one_line(tmp_path, capsys):
    assert cli.main(["repair", str(tmp_path / "none.mcap")]) == 2
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not mcap at all")
    assert cli.main(["repair", str(junk)]) == 2
    cut, _ = _cut_copy(tmp_path)
    assert cli.main(["repair", str(cut)]) == 0
    assert (tmp_path / "cut.repaired.mcap").is_file()
    assert cli.main(["repair", str(cut)]) == 2  # --out exists
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and "no such recording" in err[0] and "not an MCAP" in err[1] and "exists" in err[2]
