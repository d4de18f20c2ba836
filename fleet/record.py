"""MCAP recording and reading, by the recording contract (docs/design.md).

One MCAP file per run; topic = ``/`` + Zenoh key (``/fleet/<robot>/pose``,
``/fleet/<follower>/formation``); JSON messages with a jsonschema schema;
log_time in nanoseconds (simulated time in ``fleet sim``, Unix-epoch wall time in
``fleet up``).  The run's scenario and source go in an MCAP metadata record named
``fleet``.

The reader accepts a recording cut short (a writer killed before ``finish``):
it returns what could be read and says ``truncated``.
"""

from __future__ import annotations

import json
import math
import operator
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import foxglove
import numpy as np
import orjson
import zstandard
from foxglove.mcap import MCAPCompression, MCAPWriteOptions

from fleet import formation, messages
from fleet.mcapbits import _U16, _U64, _string, _string_map  # shared with fleet.repair
from fleet.model import follower_from_relative

NAMESPACE = "fleet"
CHANGE_TOPIC = "_run/formation"  # after /<ns>/: the formation changes (messages.FormationChange)
AGENTS_TOPIC = messages.AGENTS_TOPIC  # after /<ns>/: fleet up's records of agents' deaths and restarts


def json_schemas() -> dict[str, foxglove.Schema]:
    """The contract's channel schemas (``messages.JSON_SCHEMAS``) as foxglove-sdk schemas."""
    return {
        kind: foxglove.Schema(name=name, encoding="jsonschema", data=json.dumps(schema).encode())
        for kind, (name, schema) in messages.JSON_SCHEMAS.items()
    }


class McapWriter:
    """Writes pose and formation channels; ``chunk_size`` small keeps a crash from losing much.

    The writing is foxglove-sdk's MCAP writer (Rust): about 1.5 us a message here against
    8 us for the pure-Python ``mcap`` writer, which was most of a recorded ``fleet sim`` run.
    Each writer has its own foxglove ``Context``, so its channels reach this file only
    (never a live server in the same process).  log_time is ours; the SDK sets
    publish_time = log_time.
    """

    def __init__(
        self,
        path: str | Path,
        namespace: str = NAMESPACE,
        metadata: dict[str, str] | None = None,
        chunk_size: int = 1024 * 1024,
    ) -> None:
        self.path = Path(path)
        self.ns = namespace
        self._ctx = foxglove.Context()
        # compression_threads=0: compress on the writing thread; the other core belongs to the
        # fleet's agents (fleet up) or to the next simulation (fleet compare).
        opts = MCAPWriteOptions(
            compression=MCAPCompression.Zstd, chunk_size=chunk_size, profile="", compression_threads=0
        )
        self._w = foxglove.open_mcap(self.path, allow_overwrite=True, context=self._ctx, writer_options=opts)
        self._schema = json_schemas()
        self._chan: dict[tuple[str, str], Callable[[bytes, int], None]] = {}
        self._fox: dict[str, Callable[[bytes, int], None]] | None = None
        self._change: Callable[[bytes, int], None] | None = None
        self._agents: Callable[[bytes, int], None] | None = None
        if metadata:
            self._w.write_metadata("fleet", metadata)
        self._closed = False

    def _open(self, topic: str, encoding: str, schema: foxglove.Schema) -> Callable[[bytes, int], None]:
        ch = foxglove.Channel(topic, message_encoding=encoding, schema=schema, context=self._ctx)
        # The channel's Rust ``log(bytes, log_time)``: the Python wrapper's type dispatch
        # costs twice the write itself, and our payloads are always encoded bytes.  ``base``
        # is not documented API, so the documented wrapper stands in if a release drops it.
        base = getattr(ch, "base", None)
        if base is not None and callable(getattr(base, "log", None)):
            return base.log
        return lambda data, log_time_ns: ch.log(data, log_time=log_time_ns)

    def channel(self, robot: str, kind: str) -> Callable[[bytes, int], None]:
        """The writer of one channel (``kind``: pose or formation): ``log(data, log_time_ns)``."""
        key = (robot, kind)
        log = self._chan.get(key)
        if log is None:
            log = self._chan[key] = self._open(f"/{self.ns}/{robot}/{kind}", "json", self._schema[kind])
        return log

    def write(self, robot: str, kind: str, data: bytes, log_time_ns: int) -> None:
        """Write one already-encoded message (``kind``: pose or formation)."""
        self.channel(robot, kind)(data, log_time_ns)

    def change(self, data: bytes, log_time_ns: int) -> None:
        """Write one formation change (``messages.encode_formation_change``'s bytes) on ``/<ns>/_run/formation``."""
        if self._change is None:
            sch = foxglove.Schema(
                name="fleet.FormationChange",
                encoding="jsonschema",
                data=json.dumps(messages.FORMATION_CHANGE_SCHEMA).encode(),
            )
            self._change = self._open(f"/{self.ns}/{CHANGE_TOPIC}", "json", sch)
        self._change(data, log_time_ns)

    def agent_event(self, data: bytes, log_time_ns: int) -> None:
        """Write one of fleet up's agent records (``messages.encode_agent_event``'s bytes) on ``/<ns>/_run/agents``."""
        if self._agents is None:
            sch = foxglove.Schema(
                name="fleet.AgentEvent", encoding="jsonschema", data=json.dumps(messages.AGENT_EVENT_SCHEMA).encode()
            )
            self._agents = self._open(f"/{self.ns}/{AGENTS_TOPIC}", "json", sch)
        self._agents(data, log_time_ns)

    def write_metadata(self, name: str, data: dict[str, str]) -> None:
        """One more MCAP metadata record (the recorder's end-of-run figures, ``RECORDER_STATS``)."""
        self._w.write_metadata(name, data)

    def flush(self) -> None:
        """Close the open chunk and push everything to the OS: a crash after this loses nothing written before."""
        if not self._closed:
            self._w.flush()

    def foxglove(self, t_ns: int, scene: bytes, tf: bytes) -> None:
        """Write one instant of the Foxglove scene (``fleet.foxglove.SceneBuilder.update``'s output)."""
        if self._fox is None:
            from fleet import foxglove as scene_mod

            self._fox = {
                topic: self._open(f"/{self.ns}/{topic}", "protobuf", sch) for topic, sch in scene_mod.schemas().items()
            }
        self._fox["scene"](scene, t_ns)
        self._fox["tf"](tf, t_ns)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._w.close()

    def __enter__(self) -> McapWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def sim_metadata(
    source: str, sc: Any, scenario_path: str | Path, duration: float | None, **extra: str
) -> dict[str, str]:
    """The ``fleet`` metadata record of a simulated run: where it came from and the scenario's YAML as given."""
    return {
        "source": source,
        "scenario": sc.name,
        "scenario_path": str(scenario_path),
        **extra,
        "step_s": repr(sc.step),
        "duration_s": repr(sc.duration if duration is None else duration),
        "scenario_yaml": Path(scenario_path).read_text(encoding="utf-8"),
    }


class SimSink:
    """A ``fleet.sim.Sink`` that writes the simulator's records to MCAP (log_time = sim time [ns]).

    On the simulator's hot path (three messages per follower-step), so it caches
    each channel's writer and calls it directly.  With ``scene_hz`` > 0 it also
    writes the Foxglove scene (fleet.foxglove) at that rate of simulated time.
    """

    def __init__(self, writer: McapWriter, scene_hz: float = 10.0) -> None:
        self.w = writer
        self._pose_log: dict[str, Callable[[bytes, int], None]] = {}
        self._form_log: dict[str, Callable[[bytes, int], None]] = {}
        self._scene_dt = 1.0 / scene_hz if scene_hz > 0 else math.inf
        self._next_scene = 0.0
        self._builder: Any = None  # a fleet.foxglove.SceneBuilder once the first scene is due
        self._poses: dict[str, tuple[float, float, float]] = {}
        self._slots: dict[str, tuple[str, float, float]] = {}

    def pose(self, robot: str, t: float, x: float, y: float, theta: float, v: float, w: float) -> None:
        log = self._pose_log.get(robot)
        if log is None:
            log = self._pose_log[robot] = self.w.channel(robot, "pose")
        log(messages.encode_pose(t, x, y, theta, v, w), round(t * 1e9))
        if t >= self._next_scene:
            self._poses[robot] = (x, y, theta)

    def formation(self, robot: str, rec: messages.FormationRecord) -> None:
        log = self._form_log.get(robot)
        if log is None:
            log = self._form_log[robot] = self.w.channel(robot, "formation")
        t = rec.t
        log(messages.encode_formation(rec), round(t * 1e9))
        if t >= self._next_scene and rec.leader in self._poses:
            xl, yl, thl = self._poses[rec.leader]
            slot = follower_from_relative(xl, yl, thl, rec.lx_d, rec.ly_d, 0.0)
            self._slots[robot] = (rec.leader, slot.x, slot.y)

    def change(self, c: messages.FormationChange) -> None:
        """A formation change of the scenario's ``changes:``, at its instant (log_time = sim time [ns])."""
        self.w.change(messages.encode_formation_change(c), c.at_ns)

    def end_step(self, t: float) -> None:
        if t < self._next_scene:
            return
        if self._builder is None:
            from fleet.foxglove import SceneBuilder

            self._builder = SceneBuilder(list(self._poses))
        scene, tf = self._builder.update(round(t * 1e9), self._poses, self._slots)
        self.w.foxglove(round(t * 1e9), scene, tf)
        self._poses, self._slots = {}, {}
        self._next_scene += self._scene_dt * max(1, math.floor((t - self._next_scene) / self._scene_dt) + 1)


# --------------------------------------------------------------------------- reading


@dataclass
class Recording:
    """A run read back: per robot, arrays of pose fields; per follower, arrays of formation fields."""

    path: str
    poses: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    formations: dict[str, dict[str, Any]] = field(default_factory=dict)
    metadata: dict[str, str] = field(default_factory=dict)
    truncated: bool = False
    problem: str = ""
    skipped: int = 0  # contract messages dropped on reading (not JSON, not an object, a field missing or mistyped)
    recorder: dict[str, Any] = field(default_factory=dict)  # the recorder's end-of-run figures (``RECORDER_STATS``)
    seqs: dict[tuple[str, str], list[int | None]] = field(default_factory=dict)  # (robot, kind): "seq", arrival order
    # the formation changes recorded on /<ns>/_run/formation, by version (each once; ``messages.FormationChange``)
    changes: list[messages.FormationChange] = field(default_factory=list)
    # fleet up's records of agents' deaths and restarts on /<ns>/_run/agents, by time (``messages.AgentEvent``)
    agent_events: list[messages.AgentEvent] = field(default_factory=list)

    @property
    def followers(self) -> list[str]:
        """Followers by depth in the formation tree (a root's followers first), then by first record.

        ``fleet up``'s recorder sees channels in arrival order; tables and figures should not.
        """
        leaders: dict[str, str | None] = {}
        for name in self.formations:
            lead = self.leader_of(name)
            leaders[name] = lead
            if lead not in self.formations:
                leaders[lead] = None  # a root
        try:
            ordered = formation.order(leaders)
        except formation.FormationError:  # a recording no valid scenario makes (a cycle): as recorded
            return list(self.formations)
        return [name for name in ordered if name in self.formations]

    def leader_of(self, follower: str) -> str:
        return str(self.formations[follower]["leader"])


def _iter(f: BinaryIO, rec: Recording):
    """Every message in ``f`` as ``(topic, log_time_ns, data)``, in file order.

    One pass over the file's records (no summary, no index): the ``fleet`` metadata record
    goes to ``rec.metadata``, and a file that does not end in a footer and the closing
    magic (a writer killed before ``finish``) sets ``rec.truncated`` and ``rec.problem``
    and yields every message of every complete chunk before the cut.
    """
    for topic, datas, logs in _scan(f.read(), rec, want=None):
        for lt, data in zip(logs, datas, strict=True):
            yield topic, lt, data


_MAGIC = b"\x89MCAP0\r\n"
_OP_FOOTER, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_METADATA = 0x02, 0x04, 0x05, 0x06, 0x0C
_REC = struct.Struct("<BQ")  # every record: opcode, body length
_MSG = struct.Struct("<HIQ")  # a message body's start: channel id, sequence, log_time (then publish_time, data)


def _decompress(compression: str, data: memoryview, size: int) -> bytes | memoryview:
    if compression == "zstd":
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame  # a dependency of mcap; our writer uses zstd

        return lz4.frame.decompress(data)
    if compression == "":
        return data
    raise ValueError(f"unsupported chunk compression {compression!r}")


def _scan(buf: bytes, rec: Recording, want: Callable[[str], bool] | None) -> list[tuple[str, list[bytes], list[int]]]:
    """The messages of every channel whose topic ``want`` accepts (None: every channel), by topic,
    each as (topic, [data], [log_time_ns]) in file order.  Sets ``rec.metadata`` and, for a
    file cut short or damaged, ``rec.truncated`` and ``rec.problem``.

    The MCAP records are walked by hand (opcode, length, fixed-offset fields): the ``mcap``
    reader builds a Python object per message, which was most of the time of a read.
    """
    mv = memoryview(buf)
    n = len(buf)
    by_topic: dict[str, tuple[list[bytes], list[int]]] = {}
    sinks: dict[int, tuple[list[bytes], list[int]] | None] = {}

    def channel(body: memoryview) -> None:
        (cid,) = _U16.unpack_from(body, 0)
        topic, _ = _string(body, 4)
        if want is not None and not want(topic):
            sinks[cid] = None
        else:
            sinks[cid] = by_topic.setdefault(topic, ([], []))

    def messages(recs: bytes | memoryview) -> None:
        pos, end = 0, len(recs)
        unpack_rec, unpack_msg = _REC.unpack_from, _MSG.unpack_from
        get = sinks.get
        while pos < end:
            op, length = unpack_rec(recs, pos)
            body = pos + 9
            pos = body + length
            if pos > end:
                raise ValueError("a record runs past the end of its chunk")
            if op == _OP_MESSAGE:
                if length < 22:
                    raise ValueError("a message record shorter than its header")
                cid, _seq, log_time = unpack_msg(recs, body)
                dst = get(cid)
                if dst is not None:
                    dst[0].append(recs[body + 22 : pos])
                    dst[1].append(log_time)
            elif op == _OP_CHANNEL:
                channel(memoryview(recs)[body:pos])

    if buf[:8] != _MAGIC:
        rec.truncated, rec.problem = True, "not an MCAP file (no magic)"
        return []
    pos, complete = 8, False
    try:
        while True:
            if pos + 9 > n:
                raise EOFError(f"cut short at byte {pos} of {n}")
            op, length = _REC.unpack_from(buf, pos)
            body = pos + 9
            end = body + length
            if end > n:
                raise EOFError(f"cut short inside a record at byte {pos} of {n}")
            if op == _OP_CHUNK:
                (usize,) = _U64.unpack_from(buf, body + 16)
                compression, p = _string(mv, body + 28)
                (clen,) = _U64.unpack_from(buf, p)
                if p + 8 + clen > end:
                    raise ValueError("chunk data past the end of its record")
                messages(_decompress(compression, mv[p + 8 : p + 8 + clen], usize))
            elif op == _OP_MESSAGE:  # outside a chunk
                messages(mv[pos:end])
            elif op == _OP_CHANNEL:
                channel(mv[body:end])
            elif op == _OP_METADATA:
                name, p = _string(mv, body)
                if name == "fleet":
                    rec.metadata = _string_map(mv, p)
                elif name == RECORDER_STATS:
                    rec.recorder = _recorder_stats(_string_map(mv, p))
            elif op == _OP_FOOTER:
                complete = buf[end : end + 8] == _MAGIC
                if not complete:
                    raise EOFError("no closing magic after the footer")
                break
            pos = end
    except Exception as e:  # a file cut short, or a damaged record: keep what came before
        rec.problem = f"{type(e).__name__}: {e}"
    rec.truncated = not complete
    return [(topic, datas, logs) for topic, (datas, logs) in by_topic.items() if datas]


RECORDER_STATS = "fleet_recorder"
"""Name of the MCAP metadata record the recorder writes at the end: its counts (JSON values)."""


def _recorder_stats(m: dict[str, str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in m.items():
        try:
            out[k] = orjson.loads(v)
        except orjson.JSONDecodeError:
            out[k] = v
    return out


def _is_num(v: object) -> bool:
    return (type(v) is float and math.isfinite(v)) or type(v) is int


def _pose_ok(d: dict[str, Any]) -> bool:
    return all(_is_num(d.get(k)) for k in messages.POSE_FIELDS)


def _formation_ok(d: dict[str, Any]) -> bool:
    if not isinstance(d.get("leader"), str):
        return False
    if any(not isinstance(d.get(k, ""), str) for k in ("law", "state", "note")):
        return False
    return all(k not in d or _is_num(d[k]) for k in messages.FORMATION_NUMERIC)


def _texts_ok(rows: list[dict[str, Any]]) -> bool:
    """Every formation row's text fields are strings (the fast check; numbers are checked by ``_columns``)."""
    return all(
        type(d.get("leader")) is str
        and type(d.get("state", "")) is str
        and type(d.get("note", "")) is str
        and type(d.get("law", "")) is str
        for d in rows
    )


def _valid(rows: list[dict[str, Any]], kept: list[int] | None, ok: Callable[[dict[str, Any]], bool]):
    """``rows`` (and the indices kept) without the ones ``ok`` rejects."""
    idx = list(range(len(rows))) if kept is None else kept
    pairs = [(d, i) for d, i in zip(rows, idx, strict=True) if ok(d)]
    return [d for d, _ in pairs], [i for _, i in pairs]


def _seq(d: dict[str, Any]) -> int | None:
    s = d.get("seq")
    return s if type(s) is int and s >= 0 else None


def _contract_topic(topic: str) -> tuple[str, str] | None:
    """(robot, kind) of a contract channel's topic ``/<ns>/<robot>/pose|formation``, else None."""
    parts = topic.strip("/").split("/")
    if len(parts) < 3 or parts[-1] not in ("pose", "formation") or parts[-2] == "_run":
        return None  # /<ns>/_run/formation is the formation changes' channel, not a robot's
    return parts[-2], parts[-1]


def _is_change_topic(topic: str) -> bool:
    return topic.endswith("/" + CHANGE_TOPIC)


def _is_agents_topic(topic: str) -> bool:
    return topic.endswith("/" + AGENTS_TOPIC)


def _changes(datas: list[bytes]) -> tuple[list[messages.FormationChange], int]:
    """The formation changes of the change channel, by version, each version once (the recorder writes every
    announcement it hears; `fleet up` repeats them), and how many messages did not decode."""
    by_version: dict[int, messages.FormationChange] = {}
    bad = 0
    for data in datas:
        try:
            c = messages.decode_formation_change(data)
        except (messages.MessageError, OverflowError, TypeError, ValueError):
            bad += 1
            continue
        by_version.setdefault(c.version, c)
    return [by_version[v] for v in sorted(by_version)], bad


def _decode(datas: list[bytes]) -> tuple[list[dict[str, Any]], list[int] | None]:
    """The JSON objects of ``datas`` and, when some were not (dropped), the indices of those kept.

    One orjson call on the messages joined into one JSON array; only if that fails (a
    message that is not JSON) or does not give one object per message, one call each.
    """
    try:
        rows = orjson.loads(b"[" + b",".join(datas) + b"]")
    except orjson.JSONDecodeError:
        rows = None
    if rows is not None and len(rows) == len(datas) and all(type(d) is dict for d in rows):
        return rows, None
    rows, kept = [], []
    for i, data in enumerate(datas):
        try:
            d = orjson.loads(data)
        except orjson.JSONDecodeError:
            continue
        if type(d) is dict:
            rows.append(d)
            kept.append(i)
    return rows, kept


def _columns(rows: list[dict[str, Any]], keys: tuple[str, ...], default: float | None) -> np.ndarray:
    """A (len(keys), len(rows)) float array; a missing key is ``default`` (None: KeyError)."""
    try:
        flat = list(map(operator.itemgetter(*keys), rows))
    except KeyError:
        if default is None:
            raise
        flat = [tuple(d.get(k, default) for k in keys) for d in rows]
    arr = np.array(flat, dtype=float).reshape(len(rows), len(keys))
    return np.ascontiguousarray(arr.T)


def _is_sorted(t: np.ndarray) -> bool:
    return bool(np.all(t[1:] >= t[:-1]))


def read(path: str | Path) -> Recording:
    """Read a recording; tolerant of a file that was never finished (``truncated`` is then True).

    Per robot ``poses[robot]``: float arrays ``POSE_FIELDS`` and int64 ``log_time``; per
    follower ``formations[follower]``: float arrays ``FORMATION_NUMERIC`` (a missing field is
    NaN), ``leader`` and ``law`` of its first record, lists ``state``, ``note``, ``source`` and ``leaders``
    (each record's ``leader``); both by
    ``t`` (stable: records of one instant stay in file order).  A message that is not JSON
    is skipped.
    """
    rec = Recording(str(path))
    with open(path, "rb") as f:
        buf = f.read()
    pose_in: dict[str, list[tuple[list[bytes], list[int]]]] = {}
    form_in: dict[str, list[list[bytes]]] = {}
    for topic, datas, logs in _scan(
        buf,
        rec,
        want=lambda topic: _contract_topic(topic) is not None or _is_change_topic(topic) or _is_agents_topic(topic),
    ):
        if _is_agents_topic(topic):
            for data in datas:
                try:
                    rec.agent_events.append(messages.decode_agent_event(data))
                except (messages.MessageError, OverflowError, TypeError, ValueError):
                    rec.skipped += 1
            rec.agent_events.sort(key=lambda e: e.t)
            continue
        if _is_change_topic(topic):
            got, bad = _changes(datas)
            rec.changes = sorted({c.version: c for c in [*rec.changes, *got]}.values(), key=lambda c: c.version)
            rec.skipped += bad
            continue
        robot, kind = _contract_topic(topic)  # type: ignore[misc]
        if kind == "pose":
            pose_in.setdefault(robot, []).append((datas, logs))
        else:
            form_in.setdefault(robot, []).append(datas)
    for robot, parts in pose_in.items():
        # Channels of one robot (two namespaces, a recorder's reopened channel) in file order, as written.
        datas = [d for ds, _ in parts for d in ds] if len(parts) > 1 else parts[0][0]
        logs = [x for _, ls in parts for x in ls] if len(parts) > 1 else parts[0][1]
        rows, kept = _decode(datas)
        try:
            cols = _columns(rows, messages.POSE_FIELDS, None) if rows else None
        except (KeyError, TypeError, ValueError):  # a record of the wrong shape: keep the well-formed ones
            cols = None
        if cols is None or not np.isfinite(cols).all():
            rows, kept = _valid(rows, kept, _pose_ok)
            cols = _columns(rows, messages.POSE_FIELDS, None) if rows else None
        rec.skipped += len(datas) - len(rows)
        if cols is None:
            continue
        rec.seqs[(robot, "pose")] = [_seq(d) for d in rows]
        log_time = np.array(logs if kept is None else [logs[i] for i in kept], dtype=np.int64)
        if not _is_sorted(cols[0]):
            order = np.argsort(cols[0], kind="stable")
            cols, log_time = cols[:, order], log_time[order]
        rec.poses[robot] = {k: cols[i] for i, k in enumerate(messages.POSE_FIELDS)}
        rec.poses[robot]["log_time"] = log_time
    for robot, fparts in form_in.items():
        fdatas = [d for ds in fparts for d in ds] if len(fparts) > 1 else fparts[0]
        rows, kept = _decode(fdatas)
        try:
            cols = _columns(rows, messages.FORMATION_NUMERIC, math.nan) if rows else None
        except (KeyError, TypeError, ValueError):
            cols = None
        if cols is None or not _texts_ok(rows):
            rows, kept = _valid(rows, kept, _formation_ok)
            cols = _columns(rows, messages.FORMATION_NUMERIC, math.nan) if rows else None
        rec.skipped += len(fdatas) - len(rows)
        if cols is None:
            continue
        rec.seqs[(robot, "formation")] = [_seq(d) for d in rows]
        t = cols[messages.FORMATION_NUMERIC.index("t")]
        if not _is_sorted(t):
            order = np.argsort(t, kind="stable")
            cols = cols[:, order]
            rows = [rows[i] for i in order]
        out: dict[str, Any] = {k: cols[i] for i, k in enumerate(messages.FORMATION_NUMERIC)}
        out["leader"] = rows[0]["leader"]
        out["law"] = rows[0].get("law", "li_xiao")
        out["state"] = [d.get("state", "ok") for d in rows]
        out["note"] = [d.get("note", "") for d in rows]
        out["source"] = [d.get("source", "pose") for d in rows]
        out["leaders"] = [d.get("leader", "") for d in rows]  # per record: it changes on reattach and reconfiguration
        rec.formations[robot] = out
    return rec
