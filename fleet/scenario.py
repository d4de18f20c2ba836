"""Scenario files: YAML validated by pydantic, the one place input is checked.

A scenario names the robots, each follower's leader and desired offset, the
control law with its gains, beta, sign() and actuator limits, the leader's
motion, the step and the duration.  ``load`` turns a file into a validated,
frozen ``Scenario`` or raises ``ScenarioError`` carrying the file, the line, the
field and the reason, so the CLI can print one line and exit 2.

Numbers may be written as arithmetic on ``pi`` (``7*pi/4``, ``0.1*pi``), since
the paper states its angles and rates that way.

Every number is bounded to what a robot can mean (the ``MAX_*`` constants below, listed in the
README): a file that is too large, nested too deep, or not a regular file is refused before
it is parsed, and a duplicated key is an error.
"""

from __future__ import annotations

import ast
import math
import operator
import os
import re
import stat
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field, ValidationError, model_validator

from fleet import control, formation, reconfig

# --------------------------------------------------------------------------- bounds (README: Scenarios)

MAX_FILE_BYTES = 1_000_000  # a scenario file [bytes], checked before it is read
MAX_YAML_DEPTH = 32  # nesting of YAML mappings and lists
MAX_INT_DIGITS = 20  # digits of a YAML integer
MAX_EXPR_CHARS = 200  # length of a number written as arithmetic ('7*pi/4')
MAX_EXPR_DEPTH = 20  # nesting of that arithmetic
MAX_POSITION = 1e6  # |x|, |y|, distances, offsets, sweep ranges [m]
MAX_SPEED = 100.0  # |v|, speed limits, l_rate, beta [m/s]
MAX_TURN_RATE = 100.0  # |w|, turn-rate limits, phi_rate [rad/s]
MAX_ANGLE = 1e4  # |theta|, |phi|, |e_theta| [rad]
MAX_ACCEL = 1e4  # a_max [m/s^2], alpha_max [rad/s^2]
MAX_GAIN = 1e4  # control gains
MAX_DURATION = 1e5  # duration, segment durations, timeouts, delays [s]
MIN_STEP = 1e-5  # step [s]
MAX_STEPS = 10_000_000  # steps per run = duration / step
MAX_ROBOTS = 1000  # robots per fleet
MAX_CHAIN_DEPTH = 100  # followers between a robot and its root
MAX_NAME = 64  # characters of a robot name
MAX_OTHER = 1e6  # any other number
# What `fleet sim` and `fleet compare` (one Python step per robot) take on in one run: robot-steps, and
# robot-pair-steps when the safety filter is on (each filtered robot hears every other): ~15 minutes each at the
# ~2.5e4 robot-steps per second (5e5 pair-steps per second) of a 2-core machine.
MAX_ROBOT_STEPS = 20_000_000
MAX_PAIR_STEPS = 200_000_000
NAME_RE = r"^[A-Za-z][A-Za-z0-9_]*$"


def _clip(text: str, n: int = 300) -> str:
    """One line, at most ``n`` characters: a message never carries a 10 kB value or a newline."""
    one = " ".join(str(text).splitlines())
    return one if len(one) <= n else one[: n - 3] + "..."


class ScenarioError(Exception):
    """A scenario that cannot be used: ``path:line: field: reason``."""

    def __init__(self, path: str, reason: str, loc: str = "", line: int | None = None) -> None:
        path, reason, loc = _clip(path, 1000), _clip(reason), _clip(loc, 200)
        self.path, self.reason, self.loc, self.line = path, reason, loc, line
        where = f"{path}:{line}" if line is not None else path
        super().__init__(f"{where}: {loc}: {reason}" if loc else f"{where}: {reason}")


# --------------------------------------------------------------------------- numbers

_OPS: dict[type[ast.AST], Callable[..., float]] = {
    ast.Add: operator.add,
    ast.Sub: operator.sub,
    ast.Mult: operator.mul,
    ast.Div: operator.truediv,
    ast.Pow: operator.pow,
    ast.USub: operator.neg,
    ast.UAdd: operator.pos,
}
_NAMES = {"pi": math.pi, "tau": math.tau}


def _eval(node: ast.AST, depth: int = 0) -> float:
    if depth > MAX_EXPR_DEPTH:
        raise ValueError(f"nested deeper than {MAX_EXPR_DEPTH} levels")
    if isinstance(node, ast.Expression):
        return _eval(node.body, depth + 1)
    if isinstance(node, ast.Constant) and isinstance(node.value, int | float) and not isinstance(node.value, bool):
        return float(node.value)
    if isinstance(node, ast.Name) and node.id in _NAMES:
        return _NAMES[node.id]
    if isinstance(node, ast.BinOp) and type(node.op) in _OPS:
        left, right = _eval(node.left, depth + 1), _eval(node.right, depth + 1)
        if isinstance(node.op, ast.Pow) and left < 0 and not right.is_integer():
            raise ValueError("a negative number to a fractional power")
        return _OPS[type(node.op)](left, right)
    if isinstance(node, ast.UnaryOp) and type(node.op) in _OPS:
        return _OPS[type(node.op)](_eval(node.operand, depth + 1))
    raise ValueError("not a number or an arithmetic expression of numbers and pi")


def _number(v: Any) -> Any:
    """Accept numbers and strings like '7*pi/4'; refuse booleans; leave the rest to pydantic's float check."""
    if isinstance(v, bool):
        raise ValueError(f"want a number, got {str(v).lower()}")
    if isinstance(v, str):
        if len(v) > MAX_EXPR_CHARS:
            raise ValueError(f"a number written in more than {MAX_EXPR_CHARS} characters")
        try:
            x = _eval(ast.parse(v.strip(), mode="eval"))
        except (SyntaxError, ValueError, ZeroDivisionError, OverflowError, TypeError, MemoryError, RecursionError) as e:
            raise ValueError(f"{_clip(repr(v), 60)} is not a number ({_clip(str(e), 80)})") from None
        if isinstance(x, complex) or not math.isfinite(x):
            raise ValueError(f"{_clip(repr(v), 60)} is not a finite number")
        return x
    return v


_N = BeforeValidator(_number)
Num = Annotated[float, _N, Field(ge=-MAX_OTHER, le=MAX_OTHER)]
PosNum = Annotated[float, _N, Field(gt=0, le=MAX_OTHER)]
NonNegNum = Annotated[float, _N, Field(ge=0, le=MAX_OTHER)]
Position = Annotated[float, _N, Field(ge=-MAX_POSITION, le=MAX_POSITION)]
Distance = Annotated[float, _N, Field(gt=0, le=MAX_POSITION)]
Speed = Annotated[float, _N, Field(ge=-MAX_SPEED, le=MAX_SPEED)]
PosSpeed = Annotated[float, _N, Field(gt=0, le=MAX_SPEED)]
NonNegSpeed = Annotated[float, _N, Field(ge=0, le=MAX_SPEED)]
TurnRate = Annotated[float, _N, Field(ge=-MAX_TURN_RATE, le=MAX_TURN_RATE)]
PosTurnRate = Annotated[float, _N, Field(gt=0, le=MAX_TURN_RATE)]
NonNegTurnRate = Annotated[float, _N, Field(ge=0, le=MAX_TURN_RATE)]
Angle = Annotated[float, _N, Field(ge=-MAX_ANGLE, le=MAX_ANGLE)]
PosAngle = Annotated[float, _N, Field(gt=0, le=MAX_ANGLE)]
NonNegAngle = Annotated[float, _N, Field(ge=0, le=MAX_ANGLE)]
Accel = Annotated[float, _N, Field(gt=0, le=MAX_ACCEL)]
Gain = Annotated[float, _N, Field(gt=0, le=MAX_GAIN)]
Duration = Annotated[float, _N, Field(gt=0, le=MAX_DURATION)]
NonNegDuration = Annotated[float, _N, Field(ge=0, le=MAX_DURATION)]
Seed = Annotated[int, Field(ge=0, le=2**32 - 1, strict=True)]


def _robot_name(v: str) -> str:
    if len(v) > MAX_NAME:
        raise ValueError(f"a robot name has at most {MAX_NAME} characters, got {len(v)}")
    if not re.fullmatch(NAME_RE, v):
        raise ValueError(
            f"robot name {_clip(repr(v), 70)}: want a letter, then letters, digits or '_' ([A-Za-z][A-Za-z0-9_]*)"
        )
    return v


RobotName = Annotated[str, AfterValidator(_robot_name)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


# --------------------------------------------------------------------------- control


class GainsCfg(_Strict):
    """Gains of (30), (33), (35) [1/s]; the paper's k1 = 10, k2 = 3.9, k3 = 1.5."""

    k1: Gain = Field(10.0, description="heading gain of (30)/(36) [1/s]")
    k2: Gain = Field(3.9, description="gain of alpha (35); must exceed k3")
    k3: Gain = Field(1.5, description="speed gain of (33)")

    @model_validator(mode="after")
    def _k2_gt_k3(self) -> GainsCfg:
        if not self.k2 > self.k3:
            raise ValueError(
                f"k2 must be greater than k3 (the paper's condition k2 > k3 > 0), got k2={self.k2}, k3={self.k3}"
            )
        return self


class BetaConstantCfg(_Strict):
    """beta of (33) as a constant [m/s]."""

    kind: Literal["constant"] = "constant"
    value: Speed = Field(0.0, description="beta [m/s]")


class BetaEq42Cfg(_Strict):
    """beta from eq. (42) with its eps rule (eps used only when the denominator is exactly 0)."""

    kind: Literal["eq42"]
    eps: PosSpeed = Field(1.0, description="eps of (42) when e_x cos e_th + e_y sin e_th == 0")


class BetaF1Cfg(_Strict):
    """beta = f1 of (19), the slot's speed along the leader's heading (bounded; not in the paper)."""

    kind: Literal["f1"]


BetaCfg = Annotated[BetaConstantCfg | BetaEq42Cfg | BetaF1Cfg, Field(discriminator="kind")]


class SignCfg(_Strict):
    """sign() of (36): ``exact`` (the paper) or ``tanh`` with a width [rad]."""

    kind: Literal["exact", "tanh"] = "exact"
    width: PosAngle | None = Field(None, description="tanh width [rad]; required for kind: tanh")

    @model_validator(mode="after")
    def _width(self) -> SignCfg:
        if self.kind == "tanh" and self.width is None:
            raise ValueError("kind 'tanh' needs a width > 0 [rad]")
        if self.kind == "exact" and self.width is not None:
            raise ValueError("width applies only to kind 'tanh'")
        return self


class LimitsCfg(_Strict):
    """Actuator limits, applied after the law; omit a field for no limit."""

    v_max: PosSpeed | None = Field(None, description="|v| limit [m/s]")
    w_max: PosTurnRate | None = Field(None, description="|w| limit [rad/s]")
    v_min: Speed | None = Field(None, description="lowest speed [m/s]; default -v_max (reverse allowed)")
    a_max: Accel | None = Field(None, description="|dv/dt| limit [m/s^2]")
    alpha_max: Accel | None = Field(None, description="|dw/dt| limit [rad/s^2]")

    @model_validator(mode="after")
    def _vmin(self) -> LimitsCfg:
        if self.v_min is not None and self.v_max is not None and self.v_min > self.v_max:
            raise ValueError(f"v_min ({self.v_min}) must not exceed v_max ({self.v_max})")
        return self


class VirtualTrackingCfg(_Strict):
    """Gains of ``virtual_tracking``: Kanayama et al. (1990) applied to the follower's slot."""

    kx: Gain = Field(2.0, description="along-track gain K_x [1/s]")
    ky: Gain = Field(10.0, description="cross-track gain K_y [1/m^2]")
    kth: Gain = Field(6.0, description="heading gain K_theta [1/m]")
    v_stop: PosSpeed = Field(1e-3, description="slot speed [m/s] below which the slot counts as standing still")


class DesaiCfg(_Strict):
    """Gains of ``desai_lpsi``: the l-psi controller of Desai, Ostrowski and Kumar."""

    k_l: Gain = Field(1.0, description="separation gain [1/s]")
    k_psi: Gain = Field(1.0, description="bearing gain [1/s]")
    d: Distance = Field(0.2, description="off-axle distance of the controlled point [m]")
    l_min: Distance = Field(1e-3, description="separation [m] below which the bearing is undefined (guarded)")
    cos_min: PosNum = Field(1e-3, description="|cos gamma| below which the published formulas are singular")
    v_stop: PosSpeed = Field(1e-3, description="slot speed [m/s] below which the slot counts as standing still")


LAW_NAMES = control.LAW_NAMES  # the registry is control.LAWS
LawName = Literal["li_xiao", "virtual_tracking", "desai_lpsi"]  # pydantic's check and message; a test ties it to LAWS


class ControlCfg(_Strict):
    """The law a follower runs, with its parameters (each law reads only its own section)."""

    law: LawName = Field(
        "li_xiao",
        description="control law: li_xiao (the paper's (33), (36)), virtual_tracking (Kanayama 1990 on the slot), "
        "desai_lpsi (Desai, Ostrowski, Kumar l-psi)",
    )
    gains: GainsCfg = GainsCfg()
    beta: BetaCfg = BetaConstantCfg()
    sign: SignCfg = SignCfg()
    limits: LimitsCfg = LimitsCfg()
    virtual_tracking: VirtualTrackingCfg = VirtualTrackingCfg()
    desai_lpsi: DesaiCfg = DesaiCfg()
    lag_compensation: bool = Field(
        True,
        strict=True,
        description="with the follower's own `dynamics:` given: feed the law its own pose predicted over the "
        "model's dead time and lag from the commands already sent (docs/sitl.md); no effect without `dynamics:`",
    )


# --------------------------------------------------------------------------- rover response


MAX_DEAD_TIME = 10.0  # [s] a dead time beyond this is not a rover's command path


class DynamicsCfg(_Strict):
    """A robot's response to its commands (``fleet.dynamics``, eqs. D1-D3): a dead time, rate limits and a
    first-order lag per channel, between the commanded (v, w) and the applied one.  Absent: the ideal unicycle."""

    tau_v: NonNegDuration = Field(0.0, le=100.0, description="time constant of the speed's first-order lag [s]")
    tau_w: NonNegDuration = Field(0.0, le=100.0, description="time constant of the turn rate's first-order lag [s]")
    dead_time: NonNegDuration = Field(
        0.0, le=MAX_DEAD_TIME, description="delay from a command to the start of its effect [s]"
    )
    a_max: Accel | None = Field(None, description="rate limit of the speed target [m/s^2]; omit for none")
    alpha_max: Accel | None = Field(None, description="rate limit of the turn-rate target [rad/s^2]; omit for none")


# --------------------------------------------------------------------------- robots


class OffsetCfg(_Strict):
    """Desired offset (3)-(6): l^d = l + l_rate t [m], phi^d = phi + phi_rate t [rad; CCW from leader heading]."""

    kind: Literal["constant_rate"] = "constant_rate"
    l: Distance = Field(description="desired distance l^d at t = 0 [m]")
    phi: Angle = Field(0.0, description="desired angle phi^d at t = 0 [rad]")
    l_rate: Speed = Field(0.0, description="dl^d/dt [m/s]")
    phi_rate: TurnRate = Field(0.0, description="dphi^d/dt [rad/s]")


class PoseCfg(_Strict):
    """A world pose: x, y [m; ENU], theta [rad; CCW from east]."""

    x: Position = 0.0
    y: Position = 0.0
    theta: Angle = 0.0


class RelativeCfg(_Strict):
    """A follower's start relative to its leader's start: lx, ly [m; leader body frame], e_theta [rad]."""

    lx: Position
    ly: Position
    e_theta: Angle = 0.0


class ConstantMotionCfg(_Strict):
    """Leader drives constant (v [m/s], w [rad/s])."""

    kind: Literal["constant"]
    v: Speed
    w: TurnRate = 0.0


class SegmentCfg(_Strict):
    duration: Duration = Field(description="[s]")
    v: Speed = Field(0.0, description="[m/s]")
    w: TurnRate = Field(0.0, description="[rad/s]")


class SegmentsMotionCfg(_Strict):
    """Leader drives timed segments (a square, an S-curve); stops after the last unless ``repeat``."""

    kind: Literal["segments"]
    segments: list[SegmentCfg] = Field(min_length=1, max_length=10_000)
    repeat: bool = Field(False, strict=True)


MotionCfg = Annotated[ConstantMotionCfg | SegmentsMotionCfg, Field(discriminator="kind")]


# --------------------------------------------------------------------------- MAVLink rovers

Backend = Literal["sim", "mavlink"]
# pymavlink connection strings a bridge accepts: network links as SCHEME:HOST:PORT, or a serial device.
URL_SCHEMES = ("tcp", "tcpin", "udp", "udpin", "udpout", "udpbcast")


def check_mavlink_url(url: str) -> str:
    """``tcp:HOST:PORT``, ``tcpin:``, ``udp:``/``udpin:``, ``udpout:``, ``udpbcast:``, or a serial device
    (``/dev/ttyUSB0``, ``COM3``); raises ValueError naming what is wrong."""
    u = url.strip()
    if u.startswith("/dev/") or (u.upper().startswith("COM") and u[3:].isdigit()):
        return u
    scheme, sep, rest = u.partition(":")
    if not sep or scheme not in URL_SCHEMES:
        raise ValueError(
            f"{url!r}: want SCHEME:HOST:PORT with SCHEME one of {', '.join(URL_SCHEMES)}, or a serial device "
            "such as /dev/ttyUSB0"
        )
    host, sep, port = rest.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"{url!r}: want {scheme}:HOST:PORT with a port in 1..65535")
    return u


MavlinkUrl = Annotated[str, BeforeValidator(lambda v: check_mavlink_url(v) if isinstance(v, str) else v)]


class GeodeticCfg(_Strict):
    """A WGS-84 point: the fleet's ENU world frame is the tangent plane here (x east, y north)."""

    lat: Annotated[float, BeforeValidator(_number), Field(ge=-90.0, le=90.0)] = Field(description="latitude [deg]")
    lon: Annotated[float, BeforeValidator(_number), Field(ge=-180.0, le=180.0)] = Field(description="longitude [deg]")
    alt: Annotated[float, _N, Field(ge=-1e5, le=1e5)] = Field(
        0.0, description="altitude [m; same datum as the rovers' GLOBAL_POSITION_INT.alt, MSL]"
    )


class MavlinkLinkCfg(_Strict):
    """How a bridge reaches and drives one ArduPilot rover.  The top-level ``mavlink:`` section gives the
    defaults; a robot's own ``mavlink:`` section overrides the fields it sets."""

    url: MavlinkUrl | None = Field(None, description="pymavlink URL: tcp:HOST:PORT, udpin:HOST:PORT, /dev/ttyUSB0")
    baud: int = Field(115200, gt=0, le=100_000_000, strict=True, description="serial links only [bit/s]")
    source_system: int = Field(
        245, ge=1, le=254, strict=True, description="the bridge's own MAVLink system id (not 255, the usual GCS id)"
    )
    signing_key_file: str | None = Field(
        None, max_length=4096, description="MAVLink 2 signing key file (64 hex digits or a passphrase)"
    )
    signing_key_env: str | None = Field(
        None, max_length=256, description="environment variable holding the signing key"
    )
    connect_timeout: Duration = Field(60.0, description="give up when no autopilot heartbeat comes within this [s]")
    arm_timeout: Duration = Field(
        90.0, description="give up arming after this [s]; SITL accepts arming ~40-45 s after start (EKF on GPS)"
    )
    stream_rate_hz: Annotated[float, BeforeValidator(_number), Field(ge=20.0, le=100.0)] = Field(
        25.0, description="GLOBAL_POSITION_INT, ATTITUDE, LOCAL_POSITION_NED rate asked of the autopilot [Hz]"
    )
    send_rate_hz: Annotated[float, BeforeValidator(_number), Field(ge=10.0, le=100.0)] = Field(
        20.0, description="velocity targets are re-sent at least this often [Hz] (Rover stops 3 s after the last one)"
    )
    wp_speed: PosSpeed = Field(2.0, description="the rover's WP_SPEED [m/s]: it clips GUIDED speed targets to this")
    turn_rate_max: Annotated[float, _N, Field(gt=0, le=36000.0)] = Field(
        120.0, description="the rover's ATC_STR_RAT_MAX [deg/s]: its turn-rate limit (Rover default 120)"
    )
    configure_failsafe: bool = Field(
        False,
        strict=True,
        description="at start the bridge sets the rover's GCS failsafe (SYSID_MYGCS = source_system, FS_GCS_ENABLE 1, "
        "FS_ACTION 2 Hold, FS_GCS_TIMEOUT = gcs_failsafe_timeout) and reads each back; it changes the autopilot's "
        "stored parameters, so only with the user's consent (default off: the bridge only checks and warns)",
    )
    gcs_failsafe_timeout: Annotated[float, _N, Field(ge=2.0, le=120.0)] = Field(
        2.0, description="FS_GCS_TIMEOUT the bridge sets [s] (Rover's range 2-120, default 5)"
    )


class MavlinkCfg(MavlinkLinkCfg):
    """Top-level ``mavlink:``: the scenario's one geodetic origin and the defaults of every mavlink robot."""

    origin: GeodeticCfg | None = Field(
        None, description="geodetic origin of the shared ENU world frame (one for the whole scenario)"
    )


class SafetyCfg(_Strict):
    """The safety filter (``fleet.safety``, docs/safety.md): every follower keeps ``min_distance`` from
    every robot it knows of.  On by default; the paper's cases turn it off to reproduce the paper."""

    enabled: bool = Field(True, strict=True, description="run the safety filter after every follower's law")
    min_distance: Distance = Field(0.5, description="safety distance between robot centres [m]")
    sensing_radius: Distance = Field(5.0, description="robots farther than this are not considered [m]")
    gain: PosNum = Field(
        2.0, le=1000.0, description="barrier gain gamma [1/s]: a gap to min_distance closes at most at gamma * gap"
    )
    stale_horizon: Duration = Field(
        3.0,
        description="how long a robot not heard from may keep moving [s] (ArduPilot Rover's GUIDED timeout is "
        "3 s): its last pose grows by growth_speed for that long, then stays that size",
    )
    growth_speed: PosSpeed | None = Field(
        None,
        description="how fast a robot not heard from for fleet.stale_after may have moved [m/s]; default: the "
        "fastest speed any robot of the scenario may drive (its v_max or its motion), at least 0.1",
    )


class FormationCfg(_Strict):
    """Where a follower's slot is placed and what it does when its leader is lost (``fleet.chain``,
    docs/chains.md).  A scenario-wide section, and a per-follower one that overrides it key by key."""

    reference: Literal["pose", "reference", "root", "blend"] = Field(
        "pose",
        description="the slot is placed on: the leader's measured pose (pose, the paper), the leader's own "
        "reference (reference: the pose it would have on its slot), the root's pose through the composed "
        "offsets (root), or between the leader's reference and its pose (blend)",
    )
    blend: Annotated[float, BeforeValidator(_number), Field(ge=0.0, le=1.0)] = Field(
        0.3,
        description="blend only: how far from the leader's reference toward its pose the slot is placed "
        "(0 = reference, 1 = pose); the share of the leader's error that enters this follower's slot",
    )
    frame: Literal["body", "path"] = Field(
        "body",
        description="body: the offset (l, phi) is in the leader's body frame (eq. 3, the paper); path: the part "
        "behind the leader is travel along the path it drove, the rest square to that path (a train; docs/chains.md)",
    )
    on_leader_lost: Literal["stop", "reattach"] = Field(
        "stop",
        description="stop: the follower and its subtree stop when its leader is lost; reattach: it follows "
        "the nearest live robot above its leader with the offsets in between composed, and rejoins its "
        "leader when it is back",
    )


class RobotCfg(_Strict):
    """One robot: a root (with ``motion``) or a follower (with ``leader`` and ``offset``)."""

    name: RobotName = Field(
        description="robot name: a letter, then letters, digits or _, at most 64; used in Zenoh keys, topics, "
        "file names and command lines"
    )
    leader: RobotName | None = Field(None, description="name of the robot this one follows")
    offset: OffsetCfg | None = None
    initial: PoseCfg | None = Field(None, description="start pose in the world frame")
    initial_relative: RelativeCfg | None = Field(None, description="start relative to the leader's start")
    motion: MotionCfg | None = Field(None, description="root robots only: what it drives")
    control: ControlCfg | None = Field(
        None, description="followers only: overrides the scenario's control, key by key (see Scenario.control_of)"
    )
    safety: SafetyCfg | None = Field(None, description="overrides the scenario's safety section, key by key")
    formation: FormationCfg | None = Field(
        None, description="followers only: overrides the scenario's formation section, key by key"
    )
    backend: Backend | None = Field(
        None,
        description="what moves this robot: sim (sim_robot) or mavlink (an ArduPilot rover); default: the scenario's",
    )
    mavlink: MavlinkLinkCfg | None = Field(
        None, description="mavlink robots: overrides of the top-level mavlink section"
    )
    dynamics: DynamicsCfg | None = Field(
        None,
        description="its response to commands (fleet sim, sim_robot, the emulator); overrides the scenario's "
        "dynamics key by key",
    )

    @model_validator(mode="after")
    def _roles(self) -> RobotCfg:
        if self.leader is None:
            for f in ("offset", "initial_relative", "control", "formation"):
                if getattr(self, f) is not None:
                    raise ValueError(f"'{f}' applies only to a follower (a robot with a leader)")
        else:
            if self.offset is None:
                raise ValueError("a follower needs an 'offset' (l, phi)")
            if self.motion is not None:
                raise ValueError("'motion' applies only to a root robot; a follower's motion comes from its law")
        if self.initial is not None and self.initial_relative is not None:
            raise ValueError("give 'initial' or 'initial_relative', not both")
        return self


class RestartCfg(_Strict):
    """`fleet up`'s supervision (docs/design.md, "Supervision"): what it does when a robot's agent dies while the
    run is on (an exit status other than 0, or a signal; never while the run stops).  ``on-failure``: start it
    again after ``backoff_s``, doubling each time up to ``backoff_max_s``, at most ``max_restarts`` times per
    agent; then (or with ``never``) the robot stays stopped and its followers stop by their failsafes."""

    policy: Literal["on-failure", "never"] = Field(
        "on-failure",
        description="on-failure: restart a robot's agent (sim_robot, mavlink_bridge, leader, follower) that died; "
        "never: leave it dead (the followers' failsafes stop what depends on it)",
    )
    max_restarts: int = Field(3, ge=0, le=1000, strict=True, description="restarts per agent, at most")
    backoff_s: Annotated[float, _N, Field(ge=0, le=600.0)] = Field(
        0.5, description="wait before the first restart [s]; doubled for each next one"
    )
    backoff_max_s: Annotated[float, _N, Field(ge=0, le=3600.0)] = Field(
        8.0, description="the longest wait before a restart [s]"
    )

    def backoff(self, attempt: int) -> float:
        """The wait [s] before restart number ``attempt`` (1, 2, ...): backoff_s * 2^(attempt-1), capped."""
        return min(self.backoff_s * 2.0 ** min(max(attempt - 1, 0), 60), self.backoff_max_s)


class FleetCfg(_Strict):
    """How the distributed fleet (`fleet up`, `fleet agent`) runs a scenario; `fleet sim` ignores it."""

    namespace: str = Field(
        "fleet",
        pattern=r"^[A-Za-z][A-Za-z0-9_-]*(/[A-Za-z][A-Za-z0-9_-]*)*$",
        max_length=200,
        description="first chunk(s) of every Zenoh key, so two fleets can share one network",
    )
    control_rate_hz: PosNum = Field(50.0, le=2000.0, description="follower and leader control rate [Hz]")
    robot_rate_hz: PosNum = Field(50.0, le=2000.0, description="sim_robot integration and pose publish rate [Hz]")
    stale_after: Duration = Field(
        0.5, description="a follower stops when its leader's (or its own) pose is older than this [s]"
    )
    cmd_timeout: Duration = Field(0.5, description="a sim_robot stops when its last cmd_vel is older than this [s]")
    latency_compensation: bool = Field(
        True, strict=True, description="extrapolate poses to the control instant from their timestamp, v and w"
    )
    status_rate_hz: PosNum = Field(5.0, le=100.0, description="status messages per second [Hz]")
    neighbour_rate_hz: PosNum | None = Field(
        None,
        le=2000.0,
        description="how often each robot's pose goes to the other robots' safety filters (its beacon) [Hz]; "
        "default: 10, or twice per stale_after when that is faster; at robot_rate_hz or above, the filters read the "
        'full-rate poses (docs/safety.md, "Neighbours\' poses")',
    )
    zenoh_config: str | None = Field(
        None,
        min_length=1,
        max_length=4096,
        description="a Zenoh config file (JSON5, Zenoh's format) for every process of the fleet, relative to the "
        "scenario's folder; --zenoh-config and ZENOH_CONFIG come first (docs/zenoh.md)",
    )
    restart: RestartCfg = Field(
        default_factory=RestartCfg, description="fleet up: what it does when a robot's agent dies mid-run"
    )

    @model_validator(mode="after")
    def _neighbour_rate(self) -> FleetCfg:
        # A neighbour's pose is "fresh" (moved along its arc to the control instant, not grown) while it is younger
        # than stale_after: the beacon must come at least twice in that time, so one lost beacon is no stale pose.
        r = self.neighbour_rate_hz
        if r is not None and 2.0 / r > self.stale_after:
            raise ValueError(
                f"neighbour_rate_hz {r:g} is too slow for stale_after {self.stale_after:g} s: a neighbour's pose "
                f"must come at least twice within stale_after (at least {2.0 / self.stale_after:g} Hz)"
            )
        return self

    @property
    def neighbour_hz(self) -> float:
        """[Hz] the beacons' rate: ``neighbour_rate_hz``, by default 10 Hz or twice per ``stale_after`` if faster."""
        return self.neighbour_rate_hz if self.neighbour_rate_hz is not None else max(10.0, 2.0 / self.stale_after)

    @property
    def beacon_period(self) -> float | None:
        """[s] between a robot's beacons (``Keys.beacon``), or None: the safety filters read the full-rate poses."""
        return None if self.neighbour_hz >= self.robot_rate_hz else 1.0 / self.neighbour_hz


class MeasurementCfg(_Strict):
    """What a follower *sees*: noisy, delayed, dropped pose messages (the recording keeps true poses).

    Every pose message (the leader's, and the follower's own) is delayed by ``delay``
    (rounded to whole steps), lost with probability ``drop`` (the follower keeps the last
    one it received; the first is always received), and, when received, perturbed by
    Gaussian noise.  Seeded, so a run is deterministic.
    """

    pos_std: Annotated[float, _N, Field(ge=0, le=MAX_POSITION)] = Field(
        0.0, description="position noise, standard deviation [m]"
    )
    theta_std: NonNegAngle = Field(0.0, description="heading noise, standard deviation [rad]")
    v_std: NonNegSpeed = Field(0.0, description="noise on the leader's reported speed [m/s]")
    w_std: NonNegTurnRate = Field(0.0, description="noise on the leader's reported turn rate [rad/s]")
    delay: NonNegDuration = Field(0.0, description="transport delay of every pose message [s]")
    drop: Annotated[float, BeforeValidator(_number), Field(ge=0.0, lt=1.0)] = Field(
        0.0, description="probability that a pose message is lost"
    )
    seed: Seed = Field(0, description="seed of the measurement noise and drops")

    @property
    def active(self) -> bool:
        return bool(self.pos_std or self.theta_std or self.v_std or self.w_std or self.delay or self.drop)


class SweepCfg(_Strict):
    """Random initial conditions for ``fleet sweep``: each follower's start relative to its leader's start."""

    lx: tuple[Position, Position] = Field((-3.0, 3.0), description="range of l_x at t = 0 [m; leader frame]")
    ly: tuple[Position, Position] = Field((-3.0, 3.0), description="range of l_y at t = 0 [m; leader frame]")
    e_theta: tuple[Angle, Angle] = Field((-math.pi, math.pi), description="range of e_theta at t = 0 [rad]")
    seed: Seed = Field(0, description="seed of the initial conditions")
    tol: Distance = Field(0.05, description="a sample converges when its tail error is under tol [m]")

    @model_validator(mode="after")
    def _ranges(self) -> SweepCfg:
        for name in ("lx", "ly", "e_theta"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"{name}: range [{lo}, {hi}] is empty (low > high)")
        return self


class ChangeRobotCfg(_Strict):
    """One robot in a change of the formation: its new leader and/or its new offset (at the change instant:
    l^d = l + l_rate (t - at)); what it omits stays as it was."""

    leader: RobotName | None = Field(None, description="the robot it follows from the change on")
    offset: OffsetCfg | None = Field(None, description="its desired offset from the change on (l, phi, rates)")

    @model_validator(mode="after")
    def _something(self) -> ChangeRobotCfg:
        if self.leader is None and self.offset is None:
            raise ValueError("a change of a robot needs a 'leader', an 'offset' or both")
        return self


class ChangeCfg(_Strict):
    """A change of the formation while the run goes on (docs/chains.md): at ``at`` [s since the start] the
    robots it names take their new leader and offset; every follower approaches its new slot, no jump."""

    at: Duration = Field(description="when the change applies [s since the run's start]")
    robots: dict[RobotName, ChangeRobotCfg] = Field(
        min_length=1, max_length=MAX_ROBOTS, description="only the robots that change"
    )

    def edits(self) -> dict[str, reconfig.Edit]:
        """The change as ``reconfig.Edit`` per robot."""
        out = {}
        for name, c in self.robots.items():
            o = c.offset
            out[name] = (
                reconfig.Edit(c.leader) if o is None else reconfig.Edit(c.leader, o.l, o.phi, o.l_rate, o.phi_rate)
            )
        return out


class Scenario(_Strict):
    """A whole scenario file."""

    name: str = Field("scenario", max_length=200, description="short name, used in reports")
    description: str = Field("", max_length=100_000)
    step: Annotated[float, _N, Field(ge=MIN_STEP, le=MAX_DURATION)] = Field(
        0.001, description="simulation and control step [s]"
    )
    duration: Duration = Field(60.0, description="run length [s]")
    record_every: int = Field(
        1, ge=1, le=MAX_STEPS, strict=True, description="record every n-th step (1 = every control step)"
    )
    control: ControlCfg = ControlCfg()
    safety: SafetyCfg = SafetyCfg()
    formation: FormationCfg = FormationCfg()
    fleet: FleetCfg = FleetCfg()
    robots: list[RobotCfg] = Field(min_length=1, max_length=MAX_ROBOTS)
    measurement: MeasurementCfg | None = Field(None, description="noise, delay, drops on what followers see")
    backend: Backend = Field("sim", description="default backend of robots that do not name one")
    mavlink: MavlinkCfg | None = Field(None, description="the geodetic origin and defaults of mavlink robots")
    sweep: SweepCfg | None = Field(None, description="random initial conditions for `fleet sweep`")
    changes: list[ChangeCfg] = Field(
        default_factory=list, max_length=1000, description="changes of the formation while it runs, by time"
    )
    dynamics: DynamicsCfg | None = Field(
        None, description="every robot's response to commands (a robot's own `dynamics:` overrides it key by key)"
    )

    def robot(self, name: str) -> RobotCfg:
        for r in self.robots:
            if r.name == name:
                return r
        raise KeyError(name)

    @property
    def leaders(self) -> dict[str, str | None]:
        return {r.name: r.leader for r in self.robots}

    @property
    def tree(self) -> dict[str, reconfig.Slot]:
        """The formation at the start (``reconfig.Tree``): every robot's leader and offset."""
        return {
            r.name: reconfig.Slot(None)
            if r.offset is None
            else reconfig.Slot(r.leader, r.offset.l, r.offset.phi, r.offset.l_rate, r.offset.phi_rate)
            for r in self.robots
        }

    def trees(self) -> list[tuple[float, dict[str, reconfig.Slot]]]:
        """The formation after each of ``changes``: (at [s], tree), in order (checked at load)."""
        out, tree = [], self.tree
        for c in self.changes:
            tree = reconfig.apply(tree, c.edits(), c.at, self.duration)
            out.append((c.at, tree))
        return out

    def backend_of(self, name: str) -> str:
        """``sim`` or ``mavlink``: the robot's own backend, else the scenario's default."""
        b = self.robot(name).backend
        return b if b is not None else self.backend

    def mavlink_of(self, name: str) -> MavlinkLinkCfg:
        """The robot's link settings: the top-level ``mavlink:`` defaults with the robot's own fields on top."""
        base = MavlinkLinkCfg.model_validate(
            (self.mavlink or MavlinkCfg()).model_dump(include=set(MavlinkLinkCfg.model_fields))
        )
        own = self.robot(name).mavlink
        if own is None:
            return base
        return base.model_copy(update={k: getattr(own, k) for k in own.model_fields_set})

    @property
    def mavlink_robots(self) -> list[str]:
        return [r.name for r in self.robots if self.backend_of(r.name) == "mavlink"]

    def control_of(self, name: str) -> ControlCfg:
        """A follower's control: the scenario's, with each key its own ``control:`` sets put in its place.

        Key by key (law, gains, beta, sign, limits, a law's section), each replaced whole: a
        follower that sets only its gains keeps the fleet's limits.  Replacing the whole section
        would silently drop actuator limits whenever one gain is tuned, on real rovers too.
        """
        r = self.robot(name)
        if r.control is None:
            return self.control
        return self.control.model_copy(update={k: getattr(r.control, k) for k in r.control.model_fields_set})

    def formation_of(self, name: str) -> FormationCfg:
        """A follower's formation section: the scenario's, with the keys its own ``formation:`` sets in their place."""
        r = self.robot(name)
        if r.formation is None:
            return self.formation
        return self.formation.model_copy(update={k: getattr(r.formation, k) for k in r.formation.model_fields_set})

    def dynamics_of(self, name: str) -> DynamicsCfg | None:
        """A robot's response model: the scenario's ``dynamics:`` with the keys its own sets in their place;
        None (the ideal unicycle) when neither is given."""
        own = self.robot(name).dynamics
        if own is None:
            return self.dynamics
        if self.dynamics is None:
            return own
        return self.dynamics.model_copy(update={k: getattr(own, k) for k in own.model_fields_set})

    def safety_of(self, name: str) -> SafetyCfg:
        """A follower's safety section: the scenario's, with the keys its own ``safety:`` sets put in their place."""
        r = self.robot(name)
        if r.safety is None:
            return self.safety
        return self.safety.model_copy(update={k: getattr(r.safety, k) for k in r.safety.model_fields_set})


# --------------------------------------------------------------------------- transforms


def with_law(sc: Scenario, law: str) -> Scenario:
    """The same scenario with every follower running ``law`` (its gains, limits etc. kept)."""
    robots = [
        r if r.control is None else r.model_copy(update={"control": r.control.model_copy(update={"law": law})})
        for r in sc.robots
    ]
    return sc.model_copy(update={"control": sc.control.model_copy(update={"law": law}), "robots": robots})


# --------------------------------------------------------------------------- loading


def _locate(root: yaml.Node | None, loc: tuple[Any, ...]) -> tuple[str, int | None]:
    """Field path as written in the file, and the 1-based line of its YAML node.

    pydantic's ``loc`` also holds union tags (``constant``, ``eq42``) that are not
    keys of the file; a part with no matching key or index is such a tag and is skipped.
    """
    node = root
    line = node.start_mark.line + 1 if node is not None else None
    parts: list[str] = []
    for part in loc:
        if isinstance(node, yaml.MappingNode):
            for k, v in node.value:
                if isinstance(k, yaml.ScalarNode) and k.value == str(part):
                    node = v
                    line = k.start_mark.line + 1  # for an unknown key this points at the key itself
                    parts.append(str(part))
                    break
            else:
                if not (isinstance(part, str) and part.startswith(("function-", "constant", "eq42", "f1", "segments"))):
                    parts.append(str(part))  # a missing field: still name it
                continue
        elif isinstance(node, yaml.SequenceNode) and isinstance(part, int) and 0 <= part < len(node.value):
            node = node.value[part]
            line = node.start_mark.line + 1
            parts.append(str(part))
        else:
            parts.append(str(part))
    return ".".join(parts), line


def _reason(err: dict[str, Any]) -> str:
    if err["type"] == "extra_forbidden":
        return "unknown key"
    if err["type"] == "missing":
        return "required field is missing"
    msg = str(err["msg"])
    for prefix in ("Value error, ", "Assertion failed, "):
        if msg.startswith(prefix):
            msg = msg[len(prefix) :]
    return msg


class _DuplicateKey(yaml.MarkedYAMLError):
    def __init__(self, key: str, first_line: int, mark: Any) -> None:
        super().__init__(problem=f"duplicate key (first on line {first_line})", problem_mark=mark)
        self.key = key


class _Loader(yaml.SafeLoader):
    """yaml's SafeLoader with limits: nesting depth, integer digits, no aliases, and duplicate keys an error."""

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent: Any, index: Any) -> Any:
        if self.check_event(yaml.AliasEvent):
            raise yaml.MarkedYAMLError(
                problem="aliases (*name) are not supported; write the value out",
                problem_mark=self.peek_event().start_mark,
            )
        self._depth += 1
        try:
            if self._depth > MAX_YAML_DEPTH:
                raise yaml.MarkedYAMLError(
                    problem=f"nested deeper than {MAX_YAML_DEPTH} levels", problem_mark=self.peek_event().start_mark
                )
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_mapping(self, node: Any, deep: bool = False) -> Any:
        if isinstance(node, yaml.MappingNode):
            first: dict[Any, int] = {}
            for k, _ in node.value:
                if isinstance(k, yaml.ScalarNode):
                    key = (k.tag, k.value)
                    if key in first:
                        raise _DuplicateKey(str(k.value), first[key], k.start_mark)
                    first[key] = k.start_mark.line + 1
        return super().construct_mapping(node, deep)

    def construct_bounded_int(self, node: Any) -> Any:
        text = str(node.value)
        if sum(c.isdigit() for c in text) > MAX_INT_DIGITS:
            raise yaml.MarkedYAMLError(
                problem=f"an integer with more than {MAX_INT_DIGITS} digits", problem_mark=node.start_mark
            )
        return self.construct_yaml_int(node)


_Loader.add_constructor("tag:yaml.org,2002:int", _Loader.construct_bounded_int)


def _yaml(text: str) -> tuple[yaml.Node | None, Any]:
    """The document's node tree (for line numbers) and its data."""
    loader = _Loader(text)
    try:
        root = loader.get_single_node()
        data = loader.construct_document(root) if root is not None else None
    finally:
        loader.dispose()
    return root, data


def parse(text: str, path: str = "<scenario>") -> Scenario:
    """Validate YAML text; raise ScenarioError naming ``path``, the line, the field and the reason."""
    if len(text) > MAX_FILE_BYTES:
        raise ScenarioError(path, f"{len(text)} characters: a scenario may be at most {MAX_FILE_BYTES} bytes")
    if not text.strip():
        raise ScenarioError(path, "the file is empty; a scenario is a YAML mapping with at least 'robots'")
    try:
        root, data = _yaml(text)
    except _DuplicateKey as e:
        line = e.problem_mark.line + 1 if e.problem_mark is not None else None
        raise ScenarioError(path, str(e.problem), e.key, line) from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        line = mark.line + 1 if mark is not None else None
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise ScenarioError(path, f"not valid YAML: {problem}", line=line) from None
    except (ValueError, RecursionError, MemoryError) as e:  # a value yaml's constructors cannot make
        raise ScenarioError(path, f"not valid YAML: {type(e).__name__}: {e}") from None
    if not isinstance(data, dict):
        kind = "empty" if data is None else type(data).__name__
        raise ScenarioError(path, f"the document is {kind}, want a mapping (robots:, control:, ...)", line=1)
    try:
        sc = Scenario.model_validate(data)
    except ValidationError as e:
        err = e.errors(include_url=False, include_input=False)[0]
        loc = tuple(err["loc"])
        raise ScenarioError(path, _reason(dict(err)), *_locate(root, loc)) from None

    def fail(loc: tuple[Any, ...], reason: str) -> ScenarioError:
        return ScenarioError(path, reason, *_locate(root, loc))

    seen: dict[str, int] = {}
    for i, r in enumerate(sc.robots):
        if r.name in seen:
            raise fail(("robots", i, "name"), f"duplicate robot name {r.name!r} (first at robots.{seen[r.name]})")
        seen[r.name] = i
    try:
        depth = formation.depths(sc.leaders)
    except formation.FormationError as e:
        raise fail(("robots", seen[e.robot], "leader"), e.reason) from None
    deepest = max(depth, key=depth.__getitem__)
    if depth[deepest] > MAX_CHAIN_DEPTH:
        raise fail(
            ("robots", seen[deepest], "leader"),
            f"robot {deepest!r} is {depth[deepest]} followers down from its root; a chain may be at most "
            f"{MAX_CHAIN_DEPTH} deep",
        )
    for i, r in enumerate(sc.robots):
        if r.offset is not None and r.offset.l + min(r.offset.l_rate, 0.0) * sc.duration <= 0.0:
            raise fail(
                ("robots", i, "offset", "l_rate"),
                f"l^d reaches 0 before the run ends (t = {r.offset.l / -r.offset.l_rate:g} s)",
            )
    if sc.step > sc.duration:
        raise fail(("step",), f"step {sc.step:g} s is longer than the duration {sc.duration:g} s")
    try:
        check_steps(sc.step, sc.duration)
    except ValueError as e:
        raise fail(("duration",) if "duration" in sc.model_fields_set else ("step",), str(e)) from None
    if sc.record_every * sc.step > sc.duration:
        raise fail(("record_every",), "records less than once per run")
    _check_mavlink(sc, fail)
    _check_changes(sc, fail)
    return sc


class ChangeFileCfg(_Strict):
    """A `fleet set --file` change: ``robots:`` as in a scenario's change, without ``at`` (it applies when
    `fleet up` accepts it)."""

    robots: dict[RobotName, ChangeRobotCfg] = Field(min_length=1, max_length=MAX_ROBOTS)


def load_change(path: str | Path) -> dict[str, reconfig.Edit]:
    """A `fleet set --file` YAML (``robots: {name: {leader, offset: {l, phi, ...}}}``, the robots that change)
    as edits; ScenarioError (file, line, field, reason) when it is not one.  Whether it is a formation of the
    running fleet is `fleet up`'s to say (it knows the current tree)."""
    p = str(path)
    try:
        st = os.stat(p)
    except OSError as e:
        raise ScenarioError(
            p, "no such file" if isinstance(e, FileNotFoundError) else f"cannot read: {e.strerror}"
        ) from None
    if not stat.S_ISREG(st.st_mode) or st.st_size > MAX_FILE_BYTES:
        raise ScenarioError(p, f"want a regular YAML file of at most {MAX_FILE_BYTES} bytes")
    try:
        text = Path(p).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ScenarioError(p, f"cannot read: {e}") from None
    try:
        root, data = _yaml(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise ScenarioError(p, f"not valid YAML: {problem}", line=mark.line + 1 if mark is not None else None) from None
    if not isinstance(data, dict):
        raise ScenarioError(p, "want a mapping with 'robots:' (the robots that change)", line=1)
    try:
        c = ChangeFileCfg.model_validate(data)
    except ValidationError as e:
        err = e.errors(include_url=False, include_input=False)[0]
        raise ScenarioError(p, _reason(dict(err)), *_locate(root, tuple(err["loc"]))) from None
    return ChangeCfg(at=1.0, robots=c.robots).edits()


def _check_changes(sc: Scenario, fail: Any) -> None:
    """The scenario's ``changes``: in time order within the run, each a formation (``reconfig.apply``: known
    robots, no cycle, roots stay roots, l^d > 0 to the end), one line naming the change and the field."""
    prev = 0.0
    tree = sc.tree
    for i, c in enumerate(sc.changes):
        if c.at >= sc.duration:
            raise fail(("changes", i, "at"), f"at {c.at:g} s is not within the run (duration {sc.duration:g} s)")
        if c.at <= prev and i > 0:
            raise fail(("changes", i, "at"), f"at {c.at:g} s is not after the previous change's {prev:g} s")
        prev = c.at
        try:
            tree = reconfig.apply(tree, c.edits(), c.at, sc.duration)
        except formation.FormationError as e:
            field = "leader" if e.robot in c.robots and c.robots[e.robot].leader is not None else ""
            loc: tuple[Any, ...] = ("changes", i, "robots", e.robot, field) if e.robot in c.robots else ("changes", i)
            raise fail(tuple(x for x in loc if x != ""), e.reason) from None


def _check_mavlink(sc: Scenario, fail: Any) -> None:
    """Cross-field rules of mavlink robots: one origin, a URL each (not shared), limits within the rover's."""
    # A sim robot's own mavlink section is not an error: switching a scenario between rovers and unicycles is
    # then a one-line change of `backend`.
    idx = {r.name: i for i, r in enumerate(sc.robots)}
    names = sc.mavlink_robots
    if not names:
        return
    first = idx[names[0]]
    if sc.mavlink is None or sc.mavlink.origin is None:
        loc = ("mavlink", "origin") if sc.mavlink is not None else ("robots", first, "backend")
        raise fail(
            loc,
            f"robot {names[0]!r} is a mavlink robot: the scenario needs mavlink.origin {{lat, lon, alt}}, the "
            "geodetic origin of the shared ENU frame",
        )
    urls: dict[str, str] = {}
    for name in names:
        i = idx[name]
        m = sc.mavlink_of(name)
        if m.url is None:
            raise fail(
                ("robots", i, "mavlink", "url"),
                f"mavlink robot {name!r} has no url (set robots.{i}.mavlink.url, e.g. tcp:127.0.0.1:5760)",
            )
        if m.url in urls:
            raise fail(
                ("robots", i, "mavlink", "url"),
                f"{m.url} is also robot {urls[m.url]!r}'s: one bridge per rover (a SITL TCP port serves one client)",
            )
        urls[m.url] = name
        if m.signing_key_file is not None and m.signing_key_env is not None:
            raise fail(("robots", i, "mavlink"), "give signing_key_file or signing_key_env, not both")
        w_max = math.radians(m.turn_rate_max)
        r = sc.robot(name)
        if r.leader is None:
            mo = r.motion
            segs = [] if mo is None else [mo] if mo.kind == "constant" else list(mo.segments)
            for s in segs:
                if abs(s.v) > m.wp_speed or abs(s.w) > w_max:
                    raise fail(
                        ("robots", i, "motion"),
                        f"motion (v {s.v:g} m/s, w {s.w:g} rad/s) exceeds the rover's limits (wp_speed "
                        f"{m.wp_speed:g} m/s, turn_rate_max {m.turn_rate_max:g} deg/s = {w_max:.3g} rad/s)",
                    )
        else:
            lim = sc.control_of(name).limits
            own = r.control is not None and "limits" in r.control.model_fields_set
            where = ("robots", i, "control", "limits") if own else ("control", "limits")
            if lim.v_max is None or lim.v_max > m.wp_speed or (lim.v_min is not None and -lim.v_min > m.wp_speed):
                raise fail(
                    where,
                    f"mavlink robot {name!r}: v_max (and -v_min) must be set and at most the rover's wp_speed "
                    f"{m.wp_speed:g} m/s (it clips faster targets), got v_max {lim.v_max}",
                )
            if lim.w_max is None or lim.w_max > w_max + 1e-12:
                raise fail(
                    where,
                    f"mavlink robot {name!r}: w_max must be set and at most the rover's turn_rate_max "
                    f"{m.turn_rate_max:g} deg/s = {w_max:.4g} rad/s, got w_max {lim.w_max}",
                )


def check_steps(step: float, duration: float) -> int:
    """The number of steps of a run; ValueError when it is more than MAX_STEPS or not finite."""
    if not (math.isfinite(step) and math.isfinite(duration)) or step <= 0 or duration <= 0:
        raise ValueError(f"want a finite step and duration > 0, got step {step:g} s, duration {duration:g} s")
    n = duration / step
    if n > MAX_STEPS:
        raise ValueError(
            f"duration / step = {duration:g} / {step:g} = {n:.3g} steps; a run may have at most {MAX_STEPS:.0e}"
        )
    return round(n)


def check_duration(sc: Scenario, path: str, duration: float | None, flag: str = "--duration") -> float:
    """A run length given on the command line (or the scenario's): finite, in (0, MAX_DURATION], steps bounded."""
    if duration is None:
        return sc.duration
    if not (math.isfinite(duration) and 0 < duration <= MAX_DURATION):
        raise ScenarioError(path, f"want a finite number of seconds in (0, {MAX_DURATION:g}], got {duration}", flag)
    try:
        check_steps(sc.step, duration)
    except ValueError as e:
        raise ScenarioError(path, str(e), flag) from None
    return duration


def check_sim_work(sc: Scenario, path: str, duration: float | None = None) -> None:
    """Refuse a run the in-process simulator would take hours on (robot-steps and, with safety, pair-steps)."""
    steps = check_steps(sc.step, sc.duration if duration is None else duration)
    n = len(sc.robots)
    if n * steps > MAX_ROBOT_STEPS:
        raise ScenarioError(
            path,
            f"{n} robots x {steps} steps = {n * steps:.3g} robot-steps; `fleet sim` takes at most "
            f"{MAX_ROBOT_STEPS:.0e} (a longer step or a shorter duration)",
            "robots",
        )
    if any(sc.safety_of(r.name).enabled for r in sc.robots) and n * n * steps > MAX_PAIR_STEPS:
        raise ScenarioError(
            path,
            f"{n} robots with the safety filter (each hears every other) x {steps} steps = {n * n * steps:.3g} "
            f"pair-steps; `fleet sim` takes at most {MAX_PAIR_STEPS:.0e} (fewer robots, a longer step, a shorter "
            "duration, or safety.enabled: false)",
            "robots",
        )


def load(path: str | Path) -> Scenario:
    """Read and validate a scenario file (see ``parse``): a regular file of at most MAX_FILE_BYTES."""
    p = str(path)
    try:
        # O_NONBLOCK: opening a FIFO does not wait for a writer; fstat then refuses it.
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except FileNotFoundError:
        raise ScenarioError(p, "no such file") from None
    except IsADirectoryError:
        raise ScenarioError(p, "is a directory, want a YAML file") from None
    except OSError as e:
        raise ScenarioError(p, f"cannot read: {e.strerror}") from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        if stat.S_ISDIR(st.st_mode):
            raise ScenarioError(p, "is a directory, want a YAML file")
        kind = "a FIFO" if stat.S_ISFIFO(st.st_mode) else "a device or socket"
        raise ScenarioError(p, f"is {kind}, not a regular file; want a YAML file")
    with os.fdopen(fd, "rb") as f:
        if st.st_size > MAX_FILE_BYTES:
            raise ScenarioError(p, f"{st.st_size} bytes: a scenario file may be at most {MAX_FILE_BYTES} bytes")
        try:
            raw = f.read(MAX_FILE_BYTES + 1)
        except OSError as e:
            raise ScenarioError(p, f"cannot read: {e.strerror}") from None
    if len(raw) > MAX_FILE_BYTES:
        raise ScenarioError(p, f"more than {MAX_FILE_BYTES} bytes: a scenario file may be at most that")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise ScenarioError(p, "not a text file (not UTF-8)") from None
    return parse(text, p)
