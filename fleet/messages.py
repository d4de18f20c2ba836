"""The data contract: every payload the fleet sends, records or reads, in one module.

One named type per payload, one encoder and one strict decoder for each: ``PoseMsg``,
``CmdVel``, ``FormationRecord`` (with its one builder, ``formation_record``),
``ControllerStatus``, ``RobotStatus``, ``RunStart`` / ``RunStop``.  Which key carries which
payload, who publishes and who listens: the key table in docs/zenoh.md (the only place the
keys are listed; ``transport.Keys`` builds them).

The recording (MCAP) carries the pose and formation payloads with the JSON schemas
below (``POSE_SCHEMA``, ``FORMATION_SCHEMA``); docs/design.md states the recording
contract.  JSON, so ``z_sub``, Foxglove and a person can read the bytes; orjson writes
floats in their shortest round-trip form, so a recording can be recomputed exactly.

Nothing received is trusted: every ``decode_*`` raises ``MessageError`` (a ValueError)
for anything that is not the contract (not JSON, not an object, a field missing, of the
wrong type or not finite), so a receiver counts and drops it in one ``except``.
Unknown fields are ignored, so a newer sender does not break an older receiver.

Pure: encoding and decoding only, no I/O, no clock.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import orjson

SCHEMA_VERSION = 1


class MessageError(ValueError):
    """A payload that does not follow the contract (the reason in one line)."""


# --------------------------------------------------------------------------- strict field readers


def _obj(data: bytes | str) -> dict[str, Any]:
    try:
        d = orjson.loads(data)
    except orjson.JSONDecodeError as e:
        raise MessageError(f"not JSON: {e}") from None
    if not isinstance(d, dict):
        raise MessageError(f"not a JSON object but {type(d).__name__}")
    return d


def _num(d: dict[str, Any], k: str) -> float:
    """A finite number (bool is not a number here)."""
    v = d.get(k)
    if type(v) is float:
        if not math.isfinite(v):
            raise MessageError(f"{k}: not finite")
        return v
    if type(v) is int:
        f = float(v)  # may overflow for huge ints: OverflowError is not a ValueError
        if not math.isfinite(f):
            raise MessageError(f"{k}: not finite")
        return f
    if v is None:
        raise MessageError(f"{k}: missing")
    raise MessageError(f"{k}: not a number ({type(v).__name__})")


def _opt_num(d: dict[str, Any], k: str) -> float | None:
    return None if d.get(k) is None else _num(d, k)


def _int(d: dict[str, Any], k: str) -> int:
    v = d.get(k)
    if type(v) is not int:
        raise MessageError(f"{k}: not an integer" if v is not None else f"{k}: missing")
    return v


def _opt_int(d: dict[str, Any], k: str) -> int | None:
    return None if d.get(k) is None else _int(d, k)


def _str(d: dict[str, Any], k: str, default: str | None = None) -> str:
    v = d.get(k, default)
    if not isinstance(v, str):
        raise MessageError(f"{k}: not a string" if v is not None else f"{k}: missing")
    return v


def _finite(x: float) -> float:
    # JSON has no inf/NaN; an unbounded law term (eq. 42's beta) is clipped to a huge finite value.
    if math.isfinite(x):
        return x
    return 0.0 if math.isnan(x) else math.copysign(1e300, x)


# --------------------------------------------------------------------------- pose

POSE_FIELDS = ("t", "x", "y", "theta", "v", "w")


class PoseMsg(NamedTuple):
    """A robot's pose: ``t`` [s; sim time in `fleet sim`, since the run's start in `fleet up`],
    ``x``, ``y`` [m; world ENU], ``theta`` [rad; CCW from east, in (-pi, pi]], ``v`` [m/s] and
    ``w`` [rad/s] being applied, and ``stamp`` [s] the instant the pose holds for (wall clock,
    since the Unix epoch, on Zenoh; equal to ``t`` in `fleet sim`)."""

    t: float
    x: float
    y: float
    theta: float
    v: float
    w: float
    stamp: float


def encode_pose(t: float, x: float, y: float, theta: float, v: float, w: float) -> bytes:
    """The recording's pose message (no wall-clock stamp: `fleet sim`'s)."""
    return orjson.dumps({"v_schema": SCHEMA_VERSION, "t": t, "x": x, "y": y, "theta": theta, "v": v, "w": w})


def encode_pose_stamped(t: float, x: float, y: float, theta: float, v: float, w: float, stamp_ns: int) -> bytes:
    """A pose message on Zenoh: the recording's pose fields plus ``stamp_ns`` (wall clock, ns since the epoch)."""
    return orjson.dumps(
        {"v_schema": SCHEMA_VERSION, "t": t, "x": x, "y": y, "theta": theta, "v": v, "w": w, "stamp_ns": stamp_ns}
    )


def decode_pose(data: bytes | str) -> PoseMsg:
    """A pose from Zenoh (``stamp_ns`` required) or from a recording (``stamp`` then = ``t``)."""
    d = _obj(data)
    t = _num(d, "t")
    ns = _opt_int(d, "stamp_ns")
    return PoseMsg(
        t, _num(d, "x"), _num(d, "y"), _num(d, "theta"), _num(d, "v"), _num(d, "w"), t if ns is None else ns * 1e-9
    )


# --------------------------------------------------------------------------- velocity command


class CmdVel(NamedTuple):
    """A velocity command: ``v`` [m/s] along the heading, ``w`` [rad/s; CCW], ``stamp`` [s since the epoch]
    when it was sent, ``src_stamp`` [s since the epoch] the stamp of the leader pose it answers (None for a
    root's command or a stop; what the latency benchmark measures from)."""

    v: float
    w: float
    stamp: float
    src_stamp: float | None = None


def encode_cmd(v: float, w: float, stamp_ns: int, src_stamp_ns: int | None = None) -> bytes:
    return orjson.dumps(
        {"v_schema": SCHEMA_VERSION, "v": v, "w": w, "stamp_ns": stamp_ns, "src_stamp_ns": src_stamp_ns}
    )


def decode_cmd(data: bytes | str) -> CmdVel:
    d = _obj(data)
    src = _opt_int(d, "src_stamp_ns")
    return CmdVel(_num(d, "v"), _num(d, "w"), _int(d, "stamp_ns") * 1e-9, None if src is None else src * 1e-9)


# --------------------------------------------------------------------------- formation record


class FormationRecord(NamedTuple):
    """One follower's formation state at one instant (the recording contract's formation channel).

    Lengths [m; leader body frame], angles [rad], speeds [m/s], rates [rad/s].  ``v_law``/``w_law``
    are the law's command, ``v_safe``/``w_safe`` the safety filter's output (the law's when it is off),
    ``v_cmd``/``w_cmd`` what the robot is told (after the limits; zero in a failsafe); ``d_min`` the
    distance to the nearest robot the follower knows of (-1 with the filter off).
    ``FORMATION_DESC`` says what each field is.
    """

    t: float
    lx: float
    ly: float
    lx_d: float
    ly_d: float
    l_d: float
    phi_d: float
    ex: float
    ey: float
    dist: float
    e_theta: float
    V: float
    beta: float
    f1: float
    f2: float
    v_law: float
    w_law: float
    v_safe: float
    w_safe: float
    v_cmd: float
    w_cmd: float
    d_min: float
    leader: str
    law: str
    state: str
    note: str


FORMATION_FIELDS: tuple[str, ...] = FormationRecord._fields
FORMATION_TEXT = ("leader", "law", "state", "note")
FORMATION_NUMERIC: tuple[str, ...] = tuple(k for k in FORMATION_FIELDS if k not in FORMATION_TEXT)


_new = tuple.__new__  # builds a NamedTuple from a tuple without its keyword-checking __new__ (the hot path)


def formation_record(
    t: float,
    lx: float,
    ly: float,
    off: Any,
    ex: float,
    ey: float,
    e_theta: float,
    law_out: Any,
    v_safe: float,
    w_safe: float,
    v_cmd: float,
    w_cmd: float,
    d_min: float,
    leader: str,
    law: str,
    state: str,
    note: str,
) -> FormationRecord:
    """The one builder: from eq. (1)'s (lx, ly) and e_theta, the desired offset ``off``
    (``offset.DesiredOffset``, eqs. 3-5), the errors ``ex``, ``ey``, the law's output ``law_out``
    (``control.LawOut``: its command, beta, f1, f2), the safety filter's output and what the robot
    is told.  dist and V (eq. 26) are computed here."""
    V = 0.5 * math.log1p(ex * ex + ey * ey) + 0.5 * e_theta * e_theta
    return _new(FormationRecord, (
        t, lx, ly, off.lx_d, off.ly_d, off.l, off.phi, ex, ey, math.hypot(ex, ey), e_theta, V, law_out.beta,
        law_out.f1, law_out.f2, law_out.v, law_out.w, v_safe, w_safe, v_cmd, w_cmd, d_min, leader, law, state, note,
    ))  # fmt: skip


def encode_formation(rec: FormationRecord) -> bytes:
    """A formation record as JSON (orjson, in C: `fleet sim` writes one per follower-step)."""
    d: dict[str, Any] = dict(zip(FORMATION_FIELDS, rec, strict=True))
    d["v_schema"] = SCHEMA_VERSION
    data = orjson.dumps(d)
    if b":null" in data:  # orjson writes inf and NaN as null (a string value would read :"null")
        # JSON has no inf/NaN; only an unbounded law term (eq. 42's beta) can get here: clip it.
        for k in FORMATION_NUMERIC:
            d[k] = _finite(d[k])
        data = orjson.dumps(d)
    return data


def decode_formation(data: bytes | str) -> FormationRecord:
    d = _obj(data)
    nums = [_num(d, k) for k in FORMATION_NUMERIC]
    return FormationRecord._make(
        [*nums, _str(d, "leader"), _str(d, "law", ""), _str(d, "state", "ok"), _str(d, "note", "")]
    )


# --------------------------------------------------------------------------- status

# Controller states (``ControllerStatus.state``, ``FormationRecord.state``).
OK = "ok"
LEADER_LOST = "leader_lost"
UPSTREAM_LOST = "upstream_lost"
STALE_POSE = "stale_pose"
STOPPED = "stopped"
WAITING = "waiting"
FAILSAFE_STATES = (LEADER_LOST, UPSTREAM_LOST, STALE_POSE)


class ControllerStatus(NamedTuple):
    """A controller's live state on ``<ns>/<robot>/status`` (for `fleet up`'s table and the robot's
    followers, whose ``upstream_lost`` failsafe reads ``state``).  ``t`` [s since the run's start],
    ``dist`` [m] and ``e_theta`` [rad] from the last formation record, ``v``, ``w`` the last command
    [m/s, rad/s], ``rate_hz`` the measured control rate, ``missed`` deadlines, ``ticks`` so far,
    ``stamp`` [s since the epoch]."""

    robot: str
    kind: str  # "leader" | "follower"
    state: str
    leader: str = ""
    t: float | None = None
    dist: float | None = None
    e_theta: float | None = None
    v: float | None = None
    w: float | None = None
    rate_hz: float | None = None
    missed: int | None = None
    ticks: int | None = None
    stamp: float | None = None


def encode_status(s: ControllerStatus) -> bytes:
    d: dict[str, Any] = {"v_schema": SCHEMA_VERSION}
    for k, v in zip(ControllerStatus._fields, s, strict=True):
        if v is not None and k != "stamp":
            d[k] = _finite(v) if isinstance(v, float) else v
    if s.stamp is not None:
        d["stamp_ns"] = round(s.stamp * 1e9)
    return orjson.dumps(d)


def decode_status(data: bytes | str) -> ControllerStatus:
    d = _obj(data)
    ns = _opt_int(d, "stamp_ns")
    return ControllerStatus(
        _str(d, "robot"),
        _str(d, "kind"),
        _str(d, "state"),
        _str(d, "leader", ""),
        _opt_num(d, "t"),
        _opt_num(d, "dist"),
        _opt_num(d, "e_theta"),
        _opt_num(d, "v"),
        _opt_num(d, "w"),
        _opt_num(d, "rate_hz"),
        _opt_int(d, "missed"),
        _opt_int(d, "ticks"),
        None if ns is None else ns * 1e-9,
    )


class RobotStatus(NamedTuple):
    """A robot agent's own state on ``<ns>/<robot>/status/robot`` (the MAVLink bridge: connecting,
    arming, ready, idle, ok, stale, link_lost, takeover, stopped, refused, link_error), with a
    human-readable ``text``, the rover's ``url``, its flight ``mode`` and ``armed`` flag when known,
    ``elapsed_s`` [s] of a wait that goes on, and ``stamp`` [s since the epoch]."""

    robot: str
    kind: str
    state: str
    text: str = ""
    url: str = ""
    mode: str | None = None
    armed: bool | None = None
    elapsed_s: float | None = None
    stamp: float | None = None


def encode_robot_status(s: RobotStatus) -> bytes:
    d: dict[str, Any] = {"v_schema": SCHEMA_VERSION}
    for k, v in zip(RobotStatus._fields, s, strict=True):
        if v is not None and k != "stamp":
            d[k] = v
    if s.stamp is not None:
        d["stamp_ns"] = round(s.stamp * 1e9)
    return orjson.dumps(d)


def decode_robot_status(data: bytes | str) -> RobotStatus:
    d = _obj(data)
    armed = d.get("armed")
    if armed is not None and not isinstance(armed, bool):
        raise MessageError("armed: not a boolean")
    mode = d.get("mode")
    if mode is not None and not isinstance(mode, str):
        raise MessageError("mode: not a string")
    ns = _opt_int(d, "stamp_ns")
    return RobotStatus(
        _str(d, "robot"),
        _str(d, "kind", "robot"),
        _str(d, "state"),
        _str(d, "text", ""),
        _str(d, "url", ""),
        mode,
        armed,
        _opt_num(d, "elapsed_s"),
        None if ns is None else ns * 1e-9,
    )


# --------------------------------------------------------------------------- run control


class RunStart(NamedTuple):
    """`fleet up`'s start order: ``start`` [s since the epoch] the run's t = 0, ``duration`` [s]."""

    start_ns: int
    duration: float

    @property
    def start(self) -> float:
        return self.start_ns * 1e-9


class RunStop(NamedTuple):
    """`fleet up`'s stop order: every robot to zero velocity; ``at_ns`` [ns since the epoch] when it was sent."""

    at_ns: int


def encode_run_start(start_ns: int, duration: float) -> bytes:
    return orjson.dumps({"v_schema": SCHEMA_VERSION, "start_ns": start_ns, "duration": duration})


def decode_run_start(data: bytes | str) -> RunStart:
    d = _obj(data)
    return RunStart(_int(d, "start_ns"), _num(d, "duration"))


def encode_run_stop(at_ns: int) -> bytes:
    return orjson.dumps({"v_schema": SCHEMA_VERSION, "at_ns": at_ns})


def decode_run_stop(data: bytes | str) -> RunStop:
    return RunStop(_int(_obj(data), "at_ns"))


# --------------------------------------------------------------------------- schemas (MCAP, Foxglove)

POSE_SCHEMA: dict[str, Any] = {
    "title": "fleet.Pose",
    "description": "A robot's pose and applied velocity.",
    "type": "object",
    "properties": {
        "v_schema": {"type": "integer", "description": "schema version"},
        "t": {
            "type": "number",
            "description": "time [s]; sim time in `fleet sim`, since start in `fleet up`",
        },
        "x": {"type": "number", "description": "position east [m; world ENU]"},
        "y": {"type": "number", "description": "position north [m; world ENU]"},
        "theta": {"type": "number", "description": "heading [rad; CCW from east, in (-pi, pi]]"},
        "v": {"type": "number", "description": "speed along the heading [m/s]"},
        "w": {"type": "number", "description": "turn rate [rad/s; CCW positive]"},
        "stamp_ns": {"type": "integer", "description": "wall clock [ns since the Unix epoch] (Zenoh only)"},
    },
    "required": list(POSE_FIELDS),
}

FORMATION_DESC = {
    "t": "time [s]",
    "leader": "the leader's robot name",
    "law": "control law name",
    "state": "ok | leader_lost | upstream_lost | stale_pose | stopped",
    "note": "comma-separated flags: the law's (eps when (42)'s eps rule fired, singular when a singularity was guarded, ref_stopped when the slot stood still) and the safety filter's (safety when it changed the speed, blocked when no safe speed reaches the slot, slot_unreachable when the slot moves faster than v_max, on average over 2 s)",
    "lx": "follower x in the leader's body frame, eq. (1) [m]",
    "ly": "follower y in the leader's body frame, eq. (1) [m]",
    "lx_d": "desired lx, eq. (3) [m]",
    "ly_d": "desired ly, eq. (3) [m]",
    "l_d": "desired distance l^d [m]",
    "phi_d": "desired angle phi^d [rad]",
    "ex": "lx_d - lx [m]",
    "ey": "ly_d - ly [m]",
    "dist": "slot error sqrt(ex^2 + ey^2) [m]",
    "e_theta": "theta_F - theta_L, wrapped to (-pi, pi] [rad]",
    "V": "Lyapunov function, eq. (26)",
    "beta": "beta of eq. (33) [m/s]",
    "f1": "eq. (19) [m/s]",
    "f2": "eq. (20) [m/s]",
    "v_law": "speed from the law, before limits [m/s]",
    "w_law": "turn rate from the law, before limits [rad/s]",
    "v_safe": "speed after the safety filter, before limits [m/s] (v_law with the filter off)",
    "w_safe": "turn rate after the safety filter, before limits [rad/s] (w_law with the filter off)",
    "d_min": "distance to the nearest robot the follower knows of [m]; -1 with the filter off",
    "v_cmd": "speed commanded, after saturation [m/s]",
    "w_cmd": "turn rate commanded, after saturation [rad/s]",
}
assert set(FORMATION_DESC) == set(FORMATION_FIELDS), "every formation field is described"

FORMATION_SCHEMA: dict[str, Any] = {
    "title": "fleet.Formation",
    "description": "A follower's formation errors and law terms at one instant.",
    "type": "object",
    "properties": {
        "v_schema": {"type": "integer"},
        **{k: {"type": "string", "description": FORMATION_DESC[k]} for k in FORMATION_TEXT},
        **{k: {"type": "number", "description": FORMATION_DESC[k]} for k in FORMATION_NUMERIC},
    },
    "required": ["t", "leader", "lx", "ly", "lx_d", "ly_d", "ex", "ey", "e_theta", "V", "beta", "v_cmd", "w_cmd"],
}

JSON_SCHEMAS: dict[str, tuple[str, dict[str, Any]]] = {
    "pose": ("fleet.Pose", POSE_SCHEMA),
    "formation": ("fleet.Formation", FORMATION_SCHEMA),
}
"""Channel kind -> (schema name, JSON schema): what the recorder and the live view register."""
