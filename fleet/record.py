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
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import foxglove
import numpy as np
import orjson
from foxglove.mcap import MCAPCompression, MCAPWriteOptions
from mcap.reader import NonSeekingReader, make_reader

from fleet import formation, messages
from fleet.model import follower_from_relative

NAMESPACE = "fleet"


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
        self._builder = None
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
    yielded = 0
    try:
        reader = make_reader(f)
        for md in reader.iter_metadata():
            if md.name == "fleet":
                rec.metadata = dict(md.metadata)
        for item in reader.iter_messages(log_time_order=False):
            yielded += 1
            yield item
        return
    except Exception as e:  # a file cut short has no footer or summary
        rec.truncated = True
        rec.problem = f"{type(e).__name__}: {e}"
        if yielded:
            return
    # Re-read front to back and keep every complete chunk before the cut.
    f.seek(0)
    try:
        for item in NonSeekingReader(f).iter_messages(log_time_order=False):
            yield item
    except Exception as e:
        rec.problem = f"cut short ({type(e).__name__})"


def read(path: str | Path) -> Recording:
    """Read a recording; tolerant of a file that was never finished (``truncated`` is then True)."""
    rec = Recording(str(path))
    pose_rows: dict[str, list[tuple[float, ...]]] = {}
    pose_log: dict[str, list[int]] = {}
    form_rows: dict[str, list[dict[str, Any]]] = {}
    with open(path, "rb") as f:
        for _schema, channel, msg in _iter(f, rec):
            parts = channel.topic.strip("/").split("/")
            if len(parts) < 3 or parts[-1] not in ("pose", "formation"):
                continue
            robot, kind = parts[-2], parts[-1]
            try:
                d = orjson.loads(msg.data)
            except orjson.JSONDecodeError:
                continue
            if kind == "pose":
                pose_rows.setdefault(robot, []).append((d["t"], d["x"], d["y"], d["theta"], d["v"], d["w"]))
                pose_log.setdefault(robot, []).append(msg.log_time)
            else:
                form_rows.setdefault(robot, []).append(d)
    for robot, rows in pose_rows.items():
        arr = np.array(rows, dtype=float)
        order = np.argsort(arr[:, 0], kind="stable")
        arr = arr[order]
        rec.poses[robot] = {k: arr[:, i] for i, k in enumerate(messages.POSE_FIELDS)}
        rec.poses[robot]["log_time"] = np.array(pose_log[robot], dtype=np.int64)[order]
    for robot, rows in form_rows.items():
        rows.sort(key=lambda d: d["t"])
        out: dict[str, Any] = {}
        nan = float("nan")
        for k in messages.FORMATION_NUMERIC:
            out[k] = np.fromiter((d.get(k, nan) for d in rows), dtype=float, count=len(rows))
        out["leader"] = rows[0]["leader"]
        out["law"] = rows[0].get("law", "li_xiao")
        out["state"] = [d.get("state", "ok") for d in rows]
        out["note"] = [d.get("note", "") for d in rows]
        rec.formations[robot] = out
    return rec
