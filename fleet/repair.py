"""`fleet repair RUN.mcap [--out FIXED.mcap]`: a recording cut short, rewritten as a valid MCAP file.

A recorder killed before it finishes its file (SIGKILL, power loss) leaves the chunk it was
filling with the writer's placeholder length (2^64-1) and no summary nor footer, which the
``mcap`` package's readers refuse ("CHUNK record has length 2^64-1").  ``repair`` walks the
file's records by hand, keeps every schema, channel, metadata record and every complete
message (those of the complete chunks, and as many as decompress from the chunk cut short),
and writes them with the ``mcap`` package's writer, summary and footer included, so every
MCAP reader (``mcap.reader.make_reader``, Foxglove) reads them.

Exit status: 0 when it wrote the repaired file (or the file needed no repair), 2 with one
line for a file that is not there, not MCAP, or an ``--out`` that exists.
"""

from __future__ import annotations

import argparse
import struct
import sys
from dataclasses import dataclass, field
from pathlib import Path

from fleet.mcapbits import _U16, _U32, _U64, _string, _string_map

_MAGIC = b"\x89MCAP0\r\n"
_SCHEMA, _CHANNEL, _MESSAGE, _CHUNK, _FOOTER, _METADATA = 0x03, 0x04, 0x05, 0x06, 0x02, 0x0C
_REC = struct.Struct("<BQ")


@dataclass
class Salvage:
    """What a file holds: schemas by id (name, encoding, data), channels by id (schema id, topic, encoding,
    metadata), messages (channel id, sequence, log_time, publish_time, data), metadata records; ``complete``
    when it ends in a footer and the closing magic; ``problem``: where and why reading stopped."""

    schemas: dict[int, tuple[str, str, bytes]] = field(default_factory=dict)
    channels: dict[int, tuple[int, str, str, dict[str, str]]] = field(default_factory=dict)
    messages: list[tuple[int, int, int, int, bytes]] = field(default_factory=list)
    metadata: list[tuple[str, dict[str, str]]] = field(default_factory=list)
    complete: bool = False
    problem: str = ""
    from_cut_chunk: int = 0  # messages recovered from the chunk cut short


def _record(s: Salvage, op: int, body: bytes) -> None:
    if op == _SCHEMA:
        (sid,) = _U16.unpack_from(body, 0)
        name, p = _string(body, 2)
        enc, p = _string(body, p)
        (n,) = _U32.unpack_from(body, p)
        s.schemas[sid] = (name, enc, bytes(body[p + 4 : p + 4 + n]))
    elif op == _CHANNEL:
        cid, sid = struct.unpack_from("<HH", body, 0)
        topic, p = _string(body, 4)
        enc, p = _string(body, p)
        meta = _string_map(body, p)
        s.channels[cid] = (sid, topic, enc, meta)
    elif op == _MESSAGE:
        if len(body) < 22:
            raise ValueError("a message record shorter than its header")
        cid, seq, log_time, pub_time = struct.unpack_from("<HIQQ", body, 0)
        s.messages.append((cid, seq, log_time, pub_time, bytes(body[22:])))
    elif op == _METADATA:
        name, p = _string(body, 0)
        meta = _string_map(body, p)
        s.metadata.append((name, meta))


def _records(s: Salvage, buf: bytes, partial: bool = False) -> int:
    """Every complete record of ``buf`` (a chunk's records); returns how many messages it added."""
    n0, pos = len(s.messages), 0
    while pos + 9 <= len(buf):
        op, length = _REC.unpack_from(buf, pos)
        end = pos + 9 + length
        if end > len(buf):
            if partial:
                break
            raise ValueError("a record runs past the end of its chunk")
        _record(s, op, buf[pos + 9 : end])
        pos = end
    return len(s.messages) - n0


def _cut_chunk(s: Salvage, buf: bytes, body: int) -> None:
    """The messages that decompress from a chunk whose writer never came back to finish it."""
    import zstandard

    compression, p = _string(buf, body + 28)
    data = buf[p + 8 :]
    if compression == "zstd":
        try:
            out = zstandard.ZstdDecompressor().decompressobj().decompress(data)
        except zstandard.ZstdError:
            return
    elif compression == "":
        out = data
    else:
        return
    s.from_cut_chunk = _records(s, out, partial=True)


def salvage(buf: bytes) -> Salvage:
    """Everything readable in ``buf`` (an MCAP file's bytes), complete or cut short."""
    import zstandard

    s = Salvage()
    if buf[:8] != _MAGIC:
        s.problem = "not an MCAP file (no magic)"
        return s
    pos, n = 8, len(buf)
    try:
        while True:
            if pos + 9 > n:
                raise EOFError(f"cut short at byte {pos} of {n}")
            op, length = _REC.unpack_from(buf, pos)
            body, end = pos + 9, pos + 9 + length
            if end > n:
                if op == _CHUNK and body + 40 <= n:
                    _cut_chunk(s, buf, body)
                raise EOFError(f"cut short inside a record at byte {pos} of {n}")
            if op == _CHUNK:
                (usize,) = _U64.unpack_from(buf, body + 16)
                compression, p = _string(buf, body + 28)
                (clen,) = _U64.unpack_from(buf, p)
                data = buf[p + 8 : p + 8 + clen]
                if compression == "zstd":
                    data = zstandard.ZstdDecompressor().decompress(data, max_output_size=usize)
                elif compression == "lz4":
                    import lz4.frame

                    data = lz4.frame.decompress(data)
                elif compression != "":
                    raise ValueError(f"unsupported chunk compression {compression!r}")
                _records(s, data)
            elif op == _FOOTER:
                s.complete = buf[end : end + 8] == _MAGIC
                if not s.complete:
                    raise EOFError("no closing magic after the footer")
                break
            else:
                _record(s, op, buf[body:end])
            pos = end
    except Exception as e:  # cut short or damaged: what came before stays
        s.problem = f"{type(e).__name__}: {e}"
    return s


def needs_repair(path: str | Path) -> bool:
    """True when ``path`` is an MCAP file that does not end in a footer and the closing magic."""
    with open(path, "rb") as f:
        head = f.read(8)
        f.seek(0, 2)
        size = f.tell()
        f.seek(max(0, size - 8))
        tail = f.read(8)
    return head == _MAGIC and tail != _MAGIC


def write(s: Salvage, out: str | Path) -> None:
    """``s`` as a complete MCAP file (zstd chunks, summary, footer) at ``out``."""
    from mcap.writer import CompressionType, Writer

    with open(out, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="fleet repair")
        sids = {sid: w.register_schema(name, enc, data) for sid, (name, enc, data) in s.schemas.items()}
        cids = {
            cid: w.register_channel(topic, enc, sids.get(sid, 0), meta)
            for cid, (sid, topic, enc, meta) in s.channels.items()
        }
        for name, meta in s.metadata:
            w.add_metadata(name, meta)
        for cid, seq, log_time, pub_time, data in s.messages:
            if cid in cids:
                w.add_message(cids[cid], log_time, data, pub_time, seq)
        w.finish()


def repair(src: str | Path, out: str | Path) -> Salvage:
    """Rewrite ``src``'s every complete message into a valid file ``out`` (written aside, then renamed)."""
    s = salvage(Path(src).read_bytes())
    tmp = Path(str(out) + ".tmp")
    write(s, tmp)
    tmp.replace(out)
    return s


def cmd_repair(args: argparse.Namespace) -> int:
    src = Path(args.recording)
    if not src.is_file():
        print(f"{src}: no such recording", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else src.with_name(src.stem + ".repaired.mcap")
    if out.exists() and not args.force:
        print(f"{out}: exists; give another --out or --force", file=sys.stderr)
        return 2
    s = salvage(src.read_bytes())
    if s.problem.startswith("not an MCAP"):
        print(f"{src}: {s.problem}", file=sys.stderr)
        return 2
    if s.complete:
        print(f"{src}: a complete MCAP file; nothing to repair")
        return 0
    tmp = Path(str(out) + ".tmp")
    write(s, tmp)
    tmp.replace(out)
    cut = f", {s.from_cut_chunk} of them from the chunk cut short" if s.from_cut_chunk else ""
    print(
        f"wrote {out}: {len(s.messages)} messages on {len(s.channels)} channels{cut} ({src} was cut short: {s.problem})"
    )
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "repair",
        help="rewrite a recording cut short (a killed recorder) as a valid MCAP file",
        description="Rewrite every complete message of a recording cut short into a valid MCAP file that every "
        "MCAP reader reads.  Exit 0 when written (or nothing to repair), 2 for a missing or non-MCAP file.",
    )
    p.add_argument("recording")
    p.add_argument("--out", default=None, metavar="FIXED.mcap", help="where to write (default RUN.repaired.mcap)")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    p.set_defaults(func=cmd_repair)
    add_notes(sub)


def add_notes(sub: object) -> None:
    """`fleet report` and `fleet plot` (fleet/cli.py) also print ``report.file_notes`` (malformed records skipped,
    a file that needs repair) and, for report, ``report.loss_lines`` (lost messages, longest holes)."""
    choices = getattr(sub, "choices", {})
    for name in ("report", "plot"):
        p = choices.get(name)
        if p is None:
            continue
        inner = p.get_default("func")
        if inner is None:
            continue

        def wrapped(args: object, inner=inner, name=name) -> int:
            from fleet import record
            from fleet.report import file_notes, loss_lines

            path = getattr(args, "recording", "")
            if Path(path).is_file():
                try:
                    rec = record.read(path)
                except Exception as e:  # the command itself says what it can
                    print(f"{path}: unreadable ({type(e).__name__})", file=sys.stderr)
                    return 2
                for line in file_notes(rec, path):
                    print(line)
                if name == "report" and (rec.poses or rec.formations):
                    rc = int(inner(args) or 0)
                    for line in loss_lines(rec):
                        print(line)
                    return rc
            return int(inner(args) or 0)

        p.set_defaults(func=wrapped)
