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
wrong type, not finite or out of range), so a receiver counts and drops it in one ``except``.
Unknown fields are ignored, so a newer sender does not break an older receiver.

Ranges (what a ground robot can mean; a value outside is a broken or hostile sender):

- positions ``x``, ``y``: ``|x|, |y| <= POS_MAX`` = 1e6 m (1000 km around the origin);
- headings ``theta``, ``e_theta``: ``|theta| <= ANGLE_MAX`` = 1e3 rad (senders wrap to (-pi, pi]);
- speeds ``v``: ``|v| <= SPEED_MAX`` = 100 m/s; turn rates ``w``: ``|w| <= TURN_MAX`` = 100 rad/s
  (a robot agent then clamps a command to its own, much smaller, limits);
- times ``t`` [s since the run's start, or sim time] and durations: ``|t| <= TIME_MAX`` = 1e7 s
  (~116 days), a duration in (0, TIME_MAX];
- stamps ``*_ns``: integers in [0, 2**63) ns since the epoch.  Whether a stamp is in the future
  needs "now", so the receiver checks it at the edge (``transport.Latest``, the agents), with
  ``FUTURE_TOLERANCE_S`` = 0.5 s of slack for clock skew between hosts (``stamp_in_future``);
- ``seq`` (every pose, cmd_vel, formation and status a process publishes): an integer in
  [0, 2**63), per publisher (per key), from 0, +1 per message; optional (missing: None);
- ``run_id`` (run control): 1-64 lowercase hex digits (``new_run_id``);
- strings: at most ``STR_MAX`` = 1000 characters.

The formation record's numeric fields are only required to be finite: its law terms are
unbounded by design (eq. 42's beta is clipped to 1e300 by ``encode_formation``).

Pure: encoding and decoding only, no I/O, no clock (but ``new_run_id``'s randomness).
"""

from __future__ import annotations

import math
import re
import secrets
from typing import Any, NamedTuple

import orjson

SCHEMA_VERSION = 1

POS_MAX = 1e6  # |x|, |y| [m]
ANGLE_MAX = 1e3  # |theta|, |e_theta| [rad]
SPEED_MAX = 100.0  # |v| [m/s]
TURN_MAX = 100.0  # |w| [rad/s]
TIME_MAX = 1e7  # |t|, durations [s]
DIST_MAX = 1e7  # distances [m] (status dist)
RATE_MAX = 1e6  # a measured loop rate [Hz]
INT_MAX = 2**63 - 1  # stamps [ns], seq, counters
STR_MAX = 1000  # characters of any string field
FUTURE_TOLERANCE_S = 0.5  # a stamp at most this far ahead of the receiver's clock is clock skew, not the future
RUN_ID = re.compile(r"[0-9a-f]{1,64}")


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


def _num(d: dict[str, Any], k: str, bound: float = math.inf, lo: float | None = None) -> float:
    """A finite number (bool is not a number here) in [-bound, bound] (or [lo, bound])."""
    v = d.get(k)
    if type(v) is float:
        f = v
    elif type(v) is int:
        try:
            f = float(v)
        except OverflowError:
            raise MessageError(f"{k}: not finite") from None
    elif v is None:
        raise MessageError(f"{k}: missing")
    else:
        raise MessageError(f"{k}: not a number ({type(v).__name__})")
    if not math.isfinite(f):
        raise MessageError(f"{k}: not finite")
    if not (-bound if lo is None else lo) <= f <= bound:
        raise MessageError(f"{k}: {f:g} out of range")
    return f


def _opt_num(d: dict[str, Any], k: str, bound: float = math.inf, lo: float | None = None) -> float | None:
    return None if d.get(k) is None else _num(d, k, bound, lo)


def _int(d: dict[str, Any], k: str) -> int:
    """An integer in [0, INT_MAX] (stamps, seq, counters)."""
    v = d.get(k)
    if type(v) is not int:
        raise MessageError(f"{k}: not an integer" if v is not None else f"{k}: missing")
    if not 0 <= v <= INT_MAX:
        raise MessageError(f"{k}: out of range")
    return v


def _opt_int(d: dict[str, Any], k: str) -> int | None:
    return None if d.get(k) is None else _int(d, k)


def _str(d: dict[str, Any], k: str, default: str | None = None) -> str:
    v = d.get(k, default)
    if not isinstance(v, str):
        raise MessageError(f"{k}: not a string" if v is not None else f"{k}: missing")
    if len(v) > STR_MAX:
        raise MessageError(f"{k}: longer than {STR_MAX} characters")
    return v


def _seq(d: dict[str, Any]) -> int | None:
    return _opt_int(d, "seq")


def _put_seq(d: dict[str, Any], seq: int | None) -> dict[str, Any]:
    if seq is not None:
        d["seq"] = seq
    return d


def stamp_in_future(stamp: float | None, now: float, tolerance: float = FUTURE_TOLERANCE_S) -> bool:
    """A stamp [s since the epoch] more than ``tolerance`` after the receiver's ``now``: not to be believed."""
    return stamp is not None and stamp > now + tolerance


def decode_seq(data: bytes | str) -> int | None:
    """The ``seq`` of any contract payload (None when it has none); raises MessageError as the decoders."""
    return _seq(_obj(data))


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
    seq: int | None = None  # the publisher's sequence number (None: a sender without one, or `fleet sim`)


def encode_pose(t: float, x: float, y: float, theta: float, v: float, w: float, seq: int | None = None) -> bytes:
    """The recording's pose message (no wall-clock stamp: `fleet sim`'s)."""
    d = {"v_schema": SCHEMA_VERSION, "t": t, "x": x, "y": y, "theta": theta, "v": v, "w": w}
    return orjson.dumps(_put_seq(d, seq))


def encode_pose_stamped(
    t: float, x: float, y: float, theta: float, v: float, w: float, stamp_ns: int, seq: int | None = None
) -> bytes:
    """A pose message on Zenoh: the recording's pose fields plus ``stamp_ns`` (wall clock, ns since the epoch)."""
    d = {"v_schema": SCHEMA_VERSION, "t": t, "x": x, "y": y, "theta": theta, "v": v, "w": w, "stamp_ns": stamp_ns}
    return orjson.dumps(_put_seq(d, seq))


def decode_pose(data: bytes | str) -> PoseMsg:
    """A pose from Zenoh (``stamp_ns`` required) or from a recording (``stamp`` then = ``t``)."""
    d = _obj(data)
    t = _num(d, "t", TIME_MAX)
    ns = _opt_int(d, "stamp_ns")
    return PoseMsg(
        t,
        _num(d, "x", POS_MAX),
        _num(d, "y", POS_MAX),
        _num(d, "theta", ANGLE_MAX),
        _num(d, "v", SPEED_MAX),
        _num(d, "w", TURN_MAX),
        t if ns is None else ns * 1e-9,
        _seq(d),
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
    seq: int | None = None


def encode_cmd(v: float, w: float, stamp_ns: int, src_stamp_ns: int | None = None, seq: int | None = None) -> bytes:
    d = {"v_schema": SCHEMA_VERSION, "v": v, "w": w, "stamp_ns": stamp_ns, "src_stamp_ns": src_stamp_ns}
    return orjson.dumps(_put_seq(d, seq))


def decode_cmd(data: bytes | str) -> CmdVel:
    d = _obj(data)
    src = _opt_int(d, "src_stamp_ns")
    return CmdVel(
        _num(d, "v", SPEED_MAX),
        _num(d, "w", TURN_MAX),
        _int(d, "stamp_ns") * 1e-9,
        None if src is None else src * 1e-9,
        _seq(d),
    )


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
    source: str = "pose"


FORMATION_FIELDS: tuple[str, ...] = FormationRecord._fields
FORMATION_TEXT = ("leader", "law", "state", "note", "source")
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
    source: str = "pose",
) -> FormationRecord:
    """The one builder: from eq. (1)'s (lx, ly) and e_theta, the desired offset ``off``
    (``offset.DesiredOffset``, eqs. 3-5), the errors ``ex``, ``ey``, the law's output ``law_out``
    (``control.LawOut``: its command, beta, f1, f2), the safety filter's output and what the robot
    is told.  dist and V (eq. 26) are computed here."""
    V = 0.5 * math.log1p(ex * ex + ey * ey) + 0.5 * e_theta * e_theta
    return _new(FormationRecord, (
        t, lx, ly, off.lx_d, off.ly_d, off.l, off.phi, ex, ey, math.hypot(ex, ey), e_theta, V, law_out.beta,
        law_out.f1, law_out.f2, law_out.v, law_out.w, v_safe, w_safe, v_cmd, w_cmd, d_min, leader, law, state, note,
        source,
    ))  # fmt: skip


def encode_formation(rec: FormationRecord, seq: int | None = None) -> bytes:
    """A formation record as JSON (orjson, in C: `fleet sim` writes one per follower-step); ``seq``: the
    publisher's sequence number (`fleet up`'s followers), not a formation field (``decode_seq`` reads it)."""
    d: dict[str, Any] = dict(zip(FORMATION_FIELDS, rec, strict=True))
    d["v_schema"] = SCHEMA_VERSION
    _put_seq(d, seq)
    data = orjson.dumps(d)
    if b":null" in data:  # orjson writes inf and NaN as null (a string value would read :"null")
        # JSON has no inf/NaN; only an unbounded law term (eq. 42's beta) can get here: clip it.
        for k in FORMATION_NUMERIC:
            d[k] = _finite(d[k])
        data = orjson.dumps(d)
    return data


def decode_formation(data: bytes | str) -> FormationRecord:
    """A formation record (its ``seq``, when any, checked here and read by ``decode_formation_seq``)."""
    return decode_formation_seq(data)[0]


def decode_formation_seq(data: bytes | str) -> tuple[FormationRecord, int | None]:
    """A formation record and its publisher's ``seq`` (None when it has none)."""
    d = _obj(data)
    return _formation(d), _seq(d)


def _formation(d: dict[str, Any]) -> FormationRecord:
    nums = [_num(d, k) for k in FORMATION_NUMERIC]
    return FormationRecord._make(
        [
            *nums,
            _str(d, "leader"),
            _str(d, "law", ""),
            _str(d, "state", "ok"),
            _str(d, "note", ""),
            _str(d, "source", "pose"),
        ]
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
    rejected: int | None = None  # malformed or out-of-range messages this agent received and dropped
    seq: int | None = None
    note: str = ""  # the last formation record's note: the law's and the safety filter's flags
    v_slot: float | None = None  # [m/s] the slot's speed when the note says slot_unreachable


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
        _opt_num(d, "t", TIME_MAX),
        _opt_num(d, "dist", DIST_MAX, 0.0),
        _opt_num(d, "e_theta", ANGLE_MAX),
        _opt_num(d, "v", SPEED_MAX),
        _opt_num(d, "w", TURN_MAX),
        _opt_num(d, "rate_hz", RATE_MAX, 0.0),
        _opt_int(d, "missed"),
        _opt_int(d, "ticks"),
        None if ns is None else ns * 1e-9,
        _opt_int(d, "rejected"),
        _seq(d),
        _str(d, "note", ""),
        _opt_num(d, "v_slot", SPEED_MAX, 0.0),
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
    seq: int | None = None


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
    if mode is not None and (not isinstance(mode, str) or len(mode) > STR_MAX):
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
        _opt_num(d, "elapsed_s", TIME_MAX),
        None if ns is None else ns * 1e-9,
        _seq(d),
    )


# --------------------------------------------------------------------------- run control


class RunStart(NamedTuple):
    """`fleet up`'s start order: ``start`` [s since the epoch] the run's t = 0, ``duration`` [s], ``run_id`` the
    run's random id (``new_run_id``; "" from a sender without one), which its stop order carries."""

    start_ns: int
    duration: float
    run_id: str = ""

    @property
    def start(self) -> float:
        return self.start_ns * 1e-9


class RunStop(NamedTuple):
    """`fleet up`'s stop order: every robot to zero velocity; ``at_ns`` [ns since the epoch] when it was sent,
    ``run_id`` the run it stops (an agent obeys only the stop of its own run: ``Runtime``)."""

    at_ns: int
    run_id: str = ""


def new_run_id() -> str:
    """A fresh run id: 16 random hex digits."""
    return secrets.token_hex(8)


def _run_id(d: dict[str, Any], required: bool) -> str:
    v = d.get("run_id")
    if v is None and not required:
        return ""
    if not isinstance(v, str) or not RUN_ID.fullmatch(v):
        raise MessageError("run_id: not 1-64 lowercase hex digits" if v is not None else "run_id: missing")
    return v


def encode_run_start(start_ns: int, duration: float, run_id: str = "") -> bytes:
    d: dict[str, Any] = {"v_schema": SCHEMA_VERSION, "start_ns": start_ns, "duration": duration}
    if run_id:
        d["run_id"] = run_id
    return orjson.dumps(d)


def decode_run_start(data: bytes | str) -> RunStart:
    d = _obj(data)
    duration = _num(d, "duration", TIME_MAX)
    if duration <= 0.0:
        raise MessageError("duration: not positive")
    return RunStart(_int(d, "start_ns"), duration, _run_id(d, required=False))


def encode_run_stop(at_ns: int, run_id: str = "") -> bytes:
    d: dict[str, Any] = {"v_schema": SCHEMA_VERSION, "at_ns": at_ns}
    if run_id:
        d["run_id"] = run_id
    return orjson.dumps(d)


def decode_run_stop(data: bytes | str) -> RunStop:
    """A stop order; its ``run_id`` is required (a stop of no run stops nothing)."""
    d = _obj(data)
    return RunStop(_int(d, "at_ns"), _run_id(d, required=True))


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
    "leader": "the robot the slot is placed on: the leader, the root (source root), or the robot above a lost leader (reattached)",
    "law": "control law name",
    "state": "ok | leader_lost | upstream_lost | stale_pose | stopped",
    "note": "comma-separated flags: the law's (eps when (42)'s eps rule fired, singular when a singularity was guarded, ref_stopped when the slot stood still) and the safety filter's (safety when it changed the speed, blocked when no safe speed reaches the slot, slot_unreachable when the slot moves faster than v_max: its world velocity averaged over 1 s), and reattached when the slot is placed on a robot above a lost leader",
    "source": "what the slot is placed on (formation.reference, docs/chains.md): pose (the leader's measured pose), reference (the leader's own reference), root (the root's pose through the composed offsets), blend (between the leader's reference and its pose); a follower whose reference or root is stale says pose; +path when the offset is read along the trail the source drove (formation.frame: path), where lx, ly, e_theta are relative to the trail point",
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


# --------------------------------------------------------------------------- changing the formation (docs/chains.md)

NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]{0,63}")  # a robot name (scenario.NAME_RE, at most 64 characters)
ROBOTS_MAX = 1000  # robots in a tree or a request (scenario.MAX_ROBOTS)
CHANGE_SOURCES = ("scenario", "fleet set")


class TreeSlot(NamedTuple):
    """One robot of a formation tree: ``leader`` (None: a root), desired offset l^d = l + l_rate (t - t0) [m],
    phi^d = phi + phi_rate (t - t0) [rad; CCW from the leader's heading], ``t0`` [s since the run's start]
    (``reconfig.Slot``; a root's numbers are 0)."""

    name: str
    leader: str | None
    l: float = 0.0
    phi: float = 0.0
    l_rate: float = 0.0
    phi_rate: float = 0.0
    t0: float = 0.0


class FormationChange(NamedTuple):
    """A new formation, on ``<ns>/_run/formation`` and in the recording's ``/<ns>/_run/formation``: the whole
    tree ``robots``, its ``version`` (0 is the scenario's, +1 a change), applied by every follower at
    ``at_ns`` [ns since the epoch; `fleet sim`: sim time], ``t`` [s since the run's start] the same instant,
    the ``run_id`` of the run ("" in `fleet sim`), and ``source``: ``scenario`` (its ``changes:``) or
    ``fleet set``."""

    version: int
    at_ns: int
    t: float
    robots: tuple[TreeSlot, ...]
    run_id: str = ""
    source: str = "scenario"


def _name(v: Any, what: str) -> str:
    if not isinstance(v, str) or not NAME.fullmatch(v):
        raise MessageError(f"{what}: not a robot name")
    return v


def _slot_json(s: TreeSlot) -> dict[str, Any]:
    d: dict[str, Any] = {"name": s.name, "leader": s.leader}
    if s.leader is not None:
        d.update(l=s.l, phi=s.phi, l_rate=s.l_rate, phi_rate=s.phi_rate, t0=s.t0)
    return d


def encode_formation_change(c: FormationChange) -> bytes:
    d: dict[str, Any] = {
        "v_schema": SCHEMA_VERSION, "version": c.version, "at_ns": c.at_ns, "t": c.t,
        "robots": [_slot_json(s) for s in c.robots], "source": c.source,
    }  # fmt: skip
    if c.run_id:
        d["run_id"] = c.run_id
    return orjson.dumps(d)


def _tree_slot(d: Any, i: int) -> TreeSlot:
    if not isinstance(d, dict):
        raise MessageError(f"robots.{i}: not an object")
    name = _name(d.get("name"), f"robots.{i}.name")
    lead = d.get("leader")
    if lead is None:
        return TreeSlot(name, None)
    lead = _name(lead, f"robots.{i}.leader")
    l = _num(d, "l", POS_MAX)
    if l <= 0.0:
        raise MessageError(f"robots.{i}.l: not positive")
    return TreeSlot(
        name, lead, l, _num(d, "phi", ANGLE_MAX), _num(d, "l_rate", SPEED_MAX), _num(d, "phi_rate", TURN_MAX),
        _num(d, "t0", TIME_MAX, 0.0),
    )  # fmt: skip


def decode_formation_change(data: bytes | str) -> FormationChange:
    """A formation change; the tree's shape (names, bounds, each robot once) is checked here, whether it is a
    formation of the receiver's scenario (known robots, no cycle, roots stay roots) by ``reconfig``."""
    d = _obj(data)
    robots = d.get("robots")
    if not isinstance(robots, list) or not 1 <= len(robots) <= ROBOTS_MAX:
        raise MessageError(f"robots: not a list of 1 to {ROBOTS_MAX} robots")
    slots = tuple(_tree_slot(r, i) for i, r in enumerate(robots))
    if len({s.name for s in slots}) != len(slots):
        raise MessageError("robots: a robot named twice")
    source = _str(d, "source", "scenario")
    if source not in CHANGE_SOURCES:
        raise MessageError(f"source: not one of {', '.join(CHANGE_SOURCES)}")
    return FormationChange(
        _int(d, "version"), _int(d, "at_ns"), _num(d, "t", TIME_MAX, 0.0), slots, _run_id(d, required=False), source
    )


class SetRequest(NamedTuple):
    """`fleet set`'s request to `fleet up` (the query on ``<ns>/_run/set``): per robot that changes, its new
    ``leader`` and/or offset ``l`` [m], ``phi`` [rad], ``l_rate`` [m/s], ``phi_rate`` [rad/s] (None: unchanged;
    the rates 0 when an offset is given without them), as ``(name, leader, l, phi, l_rate, phi_rate)``;
    ``run_id``: the run it is meant for ("" for whichever runs)."""

    robots: tuple[tuple[str, str | None, float | None, float | None, float | None, float | None], ...]
    run_id: str = ""


_EDIT_FIELDS = (("l", POS_MAX), ("phi", ANGLE_MAX), ("l_rate", SPEED_MAX), ("phi_rate", TURN_MAX))


def encode_set_request(r: SetRequest) -> bytes:
    robots: dict[str, dict[str, Any]] = {}
    for name, lead, *nums in r.robots:
        e: dict[str, Any] = {} if lead is None else {"leader": lead}
        e.update({k: v for (k, _), v in zip(_EDIT_FIELDS, nums, strict=True) if v is not None})
        robots[name] = e
    d: dict[str, Any] = {"v_schema": SCHEMA_VERSION, "robots": robots}
    if r.run_id:
        d["run_id"] = r.run_id
    return orjson.dumps(d)


def decode_set_request(data: bytes | str) -> SetRequest:
    d = _obj(data)
    robots = d.get("robots")
    if not isinstance(robots, dict) or not 1 <= len(robots) <= ROBOTS_MAX:
        raise MessageError(f"robots: not an object of 1 to {ROBOTS_MAX} robots")
    out = []
    for name, e in robots.items():
        _name(name, "robots")
        if not isinstance(e, dict):
            raise MessageError(f"robots.{name}: not an object")
        unknown = set(e) - {"leader", *(k for k, _ in _EDIT_FIELDS)}
        if unknown:
            raise MessageError(f"robots.{name}: unknown field {sorted(unknown)[0]!r}")
        lead = None if e.get("leader") is None else _name(e["leader"], f"robots.{name}.leader")
        nums = [_opt_num(e, k, b) for k, b in _EDIT_FIELDS]
        if lead is None and all(v is None for v in nums):
            raise MessageError(f"robots.{name}: nothing to change (give a leader or an offset)")
        if nums[0] is not None and nums[0] <= 0.0:
            raise MessageError(f"robots.{name}.l: not positive")
        out.append((name, lead, *nums))
    return SetRequest(tuple(out), _run_id(d, required=False))


class SetReply(NamedTuple):
    """`fleet up`'s answer to a ``SetRequest``: ``accepted``, else the ``reason``; when accepted the new tree's
    ``version`` and the instant every follower applies it, ``at_ns`` [ns since the epoch] and ``t`` [s since
    the run's start]; the ``run_id`` of the run that answered."""

    accepted: bool
    reason: str = ""
    version: int | None = None
    at_ns: int | None = None
    t: float | None = None
    run_id: str = ""


def encode_set_reply(r: SetReply) -> bytes:
    d: dict[str, Any] = {"v_schema": SCHEMA_VERSION, "accepted": r.accepted, "reason": r.reason[:STR_MAX]}
    for k in ("version", "at_ns", "t"):
        if getattr(r, k) is not None:
            d[k] = getattr(r, k)
    if r.run_id:
        d["run_id"] = r.run_id
    return orjson.dumps(d)


def decode_set_reply(data: bytes | str) -> SetReply:
    d = _obj(data)
    acc = d.get("accepted")
    if not isinstance(acc, bool):
        raise MessageError("accepted: not a boolean")
    return SetReply(
        acc, _str(d, "reason", ""), _opt_int(d, "version"), _opt_int(d, "at_ns"), _opt_num(d, "t", TIME_MAX, 0.0),
        _run_id(d, required=False),
    )  # fmt: skip


FORMATION_CHANGE_SCHEMA: dict[str, Any] = {
    "title": "fleet.FormationChange",
    "description": "A new formation tree, applied by every follower at one instant (docs/chains.md).",
    "type": "object",
    "properties": {
        "v_schema": {"type": "integer"},
        "version": {"type": "integer", "description": "0 the scenario's tree, +1 a change"},
        "at_ns": {"type": "integer", "description": "the instant it applies [ns since the epoch; fleet sim: sim time]"},
        "t": {"type": "number", "description": "the same instant [s since the run's start]"},
        "run_id": {"type": "string"},
        "source": {"type": "string", "description": "scenario (its changes:) or fleet set"},
        "robots": {
            "type": "array",
            "description": "every robot: name, leader (null for a root), l [m], phi [rad], l_rate [m/s], "
            "phi_rate [rad/s], t0 [s]: l^d = l + l_rate (t - t0)",
            "items": {"type": "object"},
        },
    },
    "required": ["version", "at_ns", "t", "robots"],
}


# --------------------------------------------------------------------------- supervision (fleet up)

AGENTS_TOPIC = "_run/agents"  # after <ns>/: the Zenoh key (and, after /<ns>/, the recording's topic) of AgentEvent
AGENT_EVENTS = ("died", "restarted", "gave_up")
AGENT_KINDS = ("sim_robot", "mavlink_bridge", "leader", "follower", "recorder", "foxglove_live")  # agents.common


class AgentEvent(NamedTuple):
    """`fleet up`'s record of an agent's death and restart, on ``<ns>/_run/agents`` (only the supervisor may put
    there: ``fleet.keys``) and in the recording's ``/<ns>/_run/agents``.  ``agent`` its kind, ``robot`` its robot
    (``_run`` for the run's agents), ``event``: ``died`` (it ended while the run was on), ``restarted`` (a new
    process, ``attempt`` 1, 2, ...) or ``gave_up`` (``fleet.restart.max_restarts`` reached, or restarts off: the
    robot stays stopped); ``exit_code`` (an exit status) or ``signal`` (the signal's name) of the death;
    ``t`` [s since the run's start] and ``stamp_ns`` [ns since the Unix epoch] when fleet up saw it; ``pid`` of
    the process that died or was started; ``text`` one line for people; ``run_id`` the run's."""

    agent: str
    robot: str
    event: str
    t: float
    stamp_ns: int
    attempt: int = 0
    exit_code: int | None = None
    signal: str | None = None
    pid: int | None = None
    text: str = ""
    run_id: str = ""


def encode_agent_event(e: AgentEvent) -> bytes:
    d: dict[str, Any] = {"v_schema": SCHEMA_VERSION}
    for k, v in zip(AgentEvent._fields, e, strict=True):
        if v is not None and not (k in ("text", "run_id") and v == ""):
            d[k] = v
    return orjson.dumps(d)


def decode_agent_event(data: bytes | str) -> AgentEvent:
    d = _obj(data)
    agent, event = _str(d, "agent"), _str(d, "event")
    if agent not in AGENT_KINDS:
        raise MessageError(f"agent: not one of {', '.join(AGENT_KINDS)}")
    if event not in AGENT_EVENTS:
        raise MessageError(f"event: not one of {', '.join(AGENT_EVENTS)}")
    robot = _str(d, "robot")
    if robot != "_run":
        _name(robot, "robot")
    sig = d.get("signal")
    if sig is not None and (not isinstance(sig, str) or not re.fullmatch(r"SIG[A-Z0-9+-]{1,16}|signal \d{1,3}", sig)):
        raise MessageError("signal: not a signal name")
    code = d.get("exit_code")
    if code is not None and (type(code) is not int or not -(2**31) <= code < 2**31):
        raise MessageError("exit_code: not an exit status")
    return AgentEvent(
        agent,
        robot,
        event,
        _num(d, "t", TIME_MAX),
        _int(d, "stamp_ns"),
        _int(d, "attempt"),
        code,
        sig,
        _opt_int(d, "pid"),
        _str(d, "text", ""),
        _run_id(d, required=False),
    )


AGENT_EVENT_SCHEMA: dict[str, Any] = {
    "title": "fleet.AgentEvent",
    "description": "fleet up's record of an agent's death, restart or the end of its restarts (docs/design.md).",
    "type": "object",
    "properties": {
        "v_schema": {"type": "integer", "description": "schema version"},
        "agent": {"type": "string", "description": "the agent's kind: " + ", ".join(AGENT_KINDS)},
        "robot": {"type": "string", "description": "its robot (_run for the run's agents)"},
        "event": {"type": "string", "description": "died | restarted | gave_up"},
        "t": {"type": "number", "description": "when fleet up saw it [s since the run's start]"},
        "stamp_ns": {"type": "integer", "description": "the same instant [ns since the Unix epoch]"},
        "attempt": {"type": "integer", "description": "restarts so far of this agent (restarted: this one's number)"},
        "exit_code": {"type": "integer", "description": "the exit status of the death (died)"},
        "signal": {"type": "string", "description": "the signal that killed it (died), e.g. SIGKILL"},
        "pid": {"type": "integer", "description": "the process that died, or the new one (restarted)"},
        "text": {"type": "string", "description": "one line for people"},
        "run_id": {"type": "string", "description": "the run's id (RunStart.run_id)"},
    },
    "required": ["agent", "robot", "event", "t", "stamp_ns", "attempt"],
}
