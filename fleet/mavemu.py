"""A simulated ArduPilot Rover as seen over MAVLink: the vehicle half of the emulator.

``RoverModel`` is synchronous and owns no sockets and no clock: the agent's loop
feeds it decoded messages (``handle``) and time (``step(dt)``), and sends what it
returns.  It reproduces what a bridge relies on, following ArduPilot's source
(see ``fleet.mavproto`` for the files):

- HEARTBEAT: MAV_TYPE_GROUND_ROVER, MAV_AUTOPILOT_ARDUPILOTMEGA, the custom mode,
  base_mode with CUSTOM_MODE_ENABLED, MANUAL_INPUT / GUIDED flags by mode and
  SAFETY_ARMED when armed; system_status STANDBY in HOLD, ACTIVE otherwise.
- COMMAND_LONG -> COMMAND_ACK for DO_SET_MODE, COMPONENT_ARM_DISARM and
  SET_MESSAGE_INTERVAL (others UNSUPPORTED; with ``message_interval=False`` that one too,
  as firmware older than the command); the SET_MODE message, acked as command 11;
  REQUEST_DATA_STREAM for the POSITION and EXTRA1 groups (no ACK, as in ArduPilot).
- A simulated EKF that is ready ``ekf_delay_s`` after boot (SITL: about 40-45 s).
  Before that, arming fails (MAV_RESULT_FAILED + "PreArm: Need Position Estimate", or with
  ``arm_texts = SITL_ARM_TEXTS`` the texts real SITL sends while it starts, in turn),
  entering a position mode while armed fails ("Flight mode change failed"), and
  there is no EKF origin, so GUIDED targets are ignored and LOCAL_POSITION_NED is
  not sent.  As in ArduPilot, a *disarmed* rover may enter GUIDED at any time.
- SET_POSITION_TARGET_LOCAL_NED read by ``mavproto.interpret_position_target``;
  the GUIDED timeout (3 s, hard-coded in Rover/mode_guided.cpp, not a parameter):
  "target not received last 3secs, stopping"; the rover stays GUIDED and armed.
- Limits: speed clipped to WP_SPEED [m/s], turn rate to ATC_STR_RAT_MAX [deg/s].
- Skid-steer unicycle kinematics (turning in place allowed), exact arcs; or, with
  ``ackermann=True``, a steered rover whose yaw rate is capped at |v| / TURN_RADIUS
  (no turning without speed; a kinematic bound, not ArduPilot's steering controller).
- GLOBAL_POSITION_INT, ATTITUDE, LOCAL_POSITION_NED at the requested intervals,
  per channel (ArduPilot keeps stream rates per link).

- Rover's GCS failsafe (``fleet.gcs_failsafe``: FS_GCS_ENABLE, FS_ACTION, FS_TIMEOUT,
  FS_GCS_TIMEOUT, FS_OPTIONS; "GCS seen" = a HEARTBEAT from SYSID_MYGCS), and the parameter
  protocol for those and WP_SPEED, ATC_STR_RAT_MAX, TURN_RADIUS: PARAM_REQUEST_READ (by name or
  index) and PARAM_SET answered with PARAM_VALUE (a set one to every link, as ``AP_Param::notify``).
  ``gcs_sysid_param`` names the GCS id as newer firmware does (``MAV_GCS_SYSID``) when asked.

- With ``dynamics`` (the agent's ``--dynamics``), the response of a real rover's speed and steering
  controllers to its targets: ``fleet.dynamics`` (a dead time, rate limits, first-order lags), the model
  `fleet sim` applies, identified from SITL (docs/sitl.md); without it, targets take effect at once.

Not modelled: missions, the rest of the parameters (unknown names get no answer), MAVLink routing
between links, failsafes other than the GUIDED timeout and the GCS failsafe (RTL and
SmartRTL actions enter the mode, which the emulator does not drive), wind, sensor noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

from fleet import gcs_failsafe, geo, mavproto
from fleet.dynamics import DynamicsParams, Response
from fleet.mavproto import GUIDED, HOLD, MANUAL, GuidedTarget, Ignored, mavlink
from fleet.model import unicycle_step

# Stream message ids the emulator can send, and their default intervals [ms] (0 = off until requested).
STREAMABLE: dict[int, int] = {
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 0,
}
HEARTBEAT_INTERVAL_S = 1.0
# REQUEST_DATA_STREAM groups (GCS_MAVLink_Rover.cpp: STREAM_POSITION, STREAM_EXTRA1, STREAM_EXTENDED_STATUS).
LEGACY_GROUPS: tuple[tuple[int, int], ...] = (
    (mavlink.MAV_DATA_STREAM_POSITION, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT),
    (mavlink.MAV_DATA_STREAM_POSITION, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
    (mavlink.MAV_DATA_STREAM_EXTRA1, mavlink.MAVLINK_MSG_ID_ATTITUDE),
    (mavlink.MAV_DATA_STREAM_EXTENDED_STATUS, mavlink.MAVLINK_MSG_ID_SYS_STATUS),
)


@dataclass(frozen=True)
class RoverParams:
    """The ArduPilot parameters the emulator honours (upper case: names as in ArduPilot)."""

    WP_SPEED: float = 2.0  # [m/s] default speed; GUIDED velocity targets are clipped to it (AR_WPNav default 2.0)
    ATC_STR_RAT_MAX: float = 120.0  # [deg/s] steering rate limit; 0 = unlimited (AR_AttitudeControl default 120)
    TURN_RADIUS: float = 0.9  # [m] ackermann minimum turn radius (Rover default 0.9); unused for skid steering
    # [s] GUIDED velocity/turn-rate targets older than this stop the rover.  Not a Rover
    # parameter (Copter's GUID_TIMEOUT has no Rover twin): mode_guided.cpp compares with 3000 ms.
    guided_timeout_s: float = 3.0


@dataclass
class GcsFailsafeParams:
    """Rover's GCS failsafe parameters, defaults as Rover/Parameters.cpp (names as in ArduPilot)."""

    SYSID_MYGCS: int = 255  # the GCS whose heartbeat counts (MAV_GCS_SYSID in newer firmware)
    FS_GCS_ENABLE: int = 0  # 0 disabled, 1 enabled, 2 enabled but AUTO continues its mission
    FS_ACTION: int = gcs_failsafe.FS_ACTION_HOLD  # 2 = Hold
    FS_TIMEOUT: float = 1.5  # [s] the condition must persist this long before the action
    FS_GCS_TIMEOUT: float = 5.0  # [s] no GCS heartbeat for this long is the condition
    FS_OPTIONS: int = 0  # bit 0: failsafe active in HOLD too


# MAV_PARAM_TYPE of each parameter the emulator knows (AP_Int8/AP_Int16/AP_Int32/AP_Float in the source).
PARAM_TYPES: dict[str, int] = {
    "SYSID_MYGCS": mavlink.MAV_PARAM_TYPE_INT16,
    "FS_GCS_ENABLE": mavlink.MAV_PARAM_TYPE_INT8,
    "FS_ACTION": mavlink.MAV_PARAM_TYPE_INT8,
    "FS_TIMEOUT": mavlink.MAV_PARAM_TYPE_REAL32,
    "FS_GCS_TIMEOUT": mavlink.MAV_PARAM_TYPE_REAL32,
    "FS_OPTIONS": mavlink.MAV_PARAM_TYPE_INT32,
    "WP_SPEED": mavlink.MAV_PARAM_TYPE_REAL32,
    "ATC_STR_RAT_MAX": mavlink.MAV_PARAM_TYPE_REAL32,
    "TURN_RADIUS": mavlink.MAV_PARAM_TYPE_REAL32,
}
_INT_TYPES = {mavlink.MAV_PARAM_TYPE_INT8, mavlink.MAV_PARAM_TYPE_INT16, mavlink.MAV_PARAM_TYPE_INT32}
_ROVER_PARAMS = ("WP_SPEED", "ATC_STR_RAT_MAX", "TURN_RADIUS")


@dataclass
class Outgoing:
    """A message to send: ``channel`` None means every connected link."""

    msg: Any
    channel: int | None = None


@dataclass
class ReceivedRecord:
    """What the emulator received and what it did with it (for tests and ``--record``)."""

    t: float
    channel: int
    src_system: int
    src_component: int
    type: str
    fields: dict[str, Any]
    outcome: str


@dataclass
class _Channel:
    intervals_ms: dict[int, int] = field(default_factory=lambda: dict(STREAMABLE))
    next_due: dict[int, float] = field(default_factory=dict)


# Arming refusals before the EKF is ready.  The emulator's own one, and what Rover 4.7.0-dev SITL
# (rover-skid) sent while it started (issue 14), in that order; SITL's timing of each was not recorded,
# so the emulator spreads them evenly over its EKF delay.
EMULATOR_ARM_TEXTS = ("PreArm: Need Position Estimate",)
SITL_ARM_TEXTS = (
    "Arm: System not initialised",
    "Accels inconsistent",
    "Gyros inconsistent",
    "AHRS: waiting for home",
    "AHRS: not using configured AHRS type",
)


# --------------------------------------------------------------------------- GCS failsafe and parameters


class GcsFailsafeMixin:
    """RoverModel's GCS failsafe and parameter protocol (its own section of the model, beside the rest).

    Uses the model's ``t``, ``mode``, ``armed``, ``target``, ``params``, ``received``, ``set_mode``,
    ``_text``, ``_record`` and ``_pending_texts``.
    """

    t: float
    ekf_delay_s: float
    mode: int
    armed: bool
    target: GuidedTarget | None
    params: RoverParams
    received: list[ReceivedRecord]
    _pending_texts: list[Outgoing]

    def set_mode(self, custom_mode: int) -> bool:
        raise NotImplementedError

    def _text(self, severity: int, text: str) -> Outgoing:
        raise NotImplementedError

    def _record(self, channel: int, msg: Any, outcome: str) -> None:
        raise NotImplementedError

    def arm_refusal_text(self) -> str:
        """The reason sent with an arming refusal before the EKF is ready: ``arm_texts`` in turn, each for an
        equal share of ``ekf_delay_s``."""
        texts = self.arm_texts
        share = self.t / self.ekf_delay_s if self.ekf_delay_s > 0 else 1.0
        return texts[min(len(texts) - 1, int(share * len(texts)))]

    def _init_gcs_failsafe(self) -> None:
        self.arm_texts: tuple[str, ...] = EMULATOR_ARM_TEXTS
        self.fs_params = GcsFailsafeParams()
        self.gcs_failsafe = gcs_failsafe.GcsFailsafe()
        # The GCS id parameter's name as this firmware has it: Rover 4.5/4.6 SYSID_MYGCS; master MAV_GCS_SYSID.
        self.gcs_sysid_param = "SYSID_MYGCS"

    def _gcs_heartbeat(self, src_system: int) -> None:
        """``GCS_MAVLINK::handle_heartbeat``: a heartbeat whose system id is SYSID_MYGCS is "GCS seen" (any
        component, any MAV_TYPE)."""
        if src_system == self.fs_params.SYSID_MYGCS:
            self.gcs_failsafe.seen(self.t)

    def _gcs_failsafe_step(self) -> list[Outgoing]:
        """``Rover::gcs_failsafe_check`` and ``failsafe_trigger`` at the current time; the action as failsafe.cpp."""
        p = self.fs_params
        fs = self.gcs_failsafe
        r = fs.update(
            self.t,
            enable=p.FS_GCS_ENABLE,
            gcs_timeout_s=p.FS_GCS_TIMEOUT,
            fs_timeout_s=p.FS_TIMEOUT,
            options=p.FS_OPTIONS,
            in_hold=self.mode == HOLD,
            in_rtl=self.mode == mavproto.ROVER_MODES["RTL"],
        )
        sev = {"INFO": mavlink.MAV_SEVERITY_INFO, "WARNING": mavlink.MAV_SEVERITY_WARNING}
        out = [self._text(sev[level], text) for level, text in r.texts]
        if not r.fire:
            return out
        before = self.mode
        self._pending_texts = []
        if before == mavproto.ROVER_MODES["AUTO"] and p.FS_GCS_ENABLE == gcs_failsafe.FS_GCS_ENABLED_CONTINUE_MISSION:
            out.append(self._text(mavlink.MAV_SEVERITY_WARNING, "Failsafe - Continuing Auto Mode"))
        else:
            self._failsafe_action(p.FS_ACTION)
        out += self._pending_texts
        self._pending_texts = []
        self.received.append(
            ReceivedRecord(
                self.t,
                -1,
                p.SYSID_MYGCS,
                0,
                "GCS_FAILSAFE",
                {"last_seen_t": fs.last_seen, "mode_before": mavproto.mode_name(before), "armed": self.armed},
                f"GCS Failsafe: {mavproto.mode_name(before)} -> {mavproto.mode_name(self.mode)}",
            )
        )
        return out

    def _failsafe_action(self, action: int) -> None:
        """``failsafe_trigger``'s switch on FS_ACTION, with its fall-throughs (SmartRTL -> RTL -> Hold)."""
        rtl, smart = mavproto.ROVER_MODES["RTL"], mavproto.ROVER_MODES["SMART_RTL"]
        if action == gcs_failsafe.FS_ACTION_NOTHING:
            return
        if action == gcs_failsafe.FS_ACTION_TERMINATE:
            if self.armed:
                self.armed = False
                self.target = None
            return
        if action == gcs_failsafe.FS_ACTION_SMARTRTL_RTL and self.set_mode(smart):
            return
        if action in (gcs_failsafe.FS_ACTION_RTL, gcs_failsafe.FS_ACTION_SMARTRTL_RTL) and self.set_mode(rtl):
            return
        if action == gcs_failsafe.FS_ACTION_SMARTRTL_HOLD and self.set_mode(smart):
            return
        self.set_mode(HOLD)

    def _param_names(self) -> list[str]:
        return [self.gcs_sysid_param if n == "SYSID_MYGCS" else n for n in PARAM_TYPES]

    def param_get(self, name: str) -> float | None:
        """A parameter's value by its ArduPilot name, None if the emulator does not have it."""
        if name == self.gcs_sysid_param:
            return float(self.fs_params.SYSID_MYGCS)
        if name in _ROVER_PARAMS:
            return float(getattr(self.params, name))
        if name in PARAM_TYPES and name != "SYSID_MYGCS":
            return float(getattr(self.fs_params, name))
        return None

    def param_set(self, name: str, value: float) -> bool:
        """Set a parameter (integers rounded, as the source's AP_Int set_float); False for an unknown name."""
        if self.param_get(name) is None or not math.isfinite(value):
            return False
        key = "SYSID_MYGCS" if name == self.gcs_sysid_param else name
        v: float = round(value) if PARAM_TYPES[key] in _INT_TYPES else float(value)
        if key in _ROVER_PARAMS:
            self.params = replace(self.params, **{key: float(v)})
        else:
            setattr(self.fs_params, key, v)
        return True

    def _param_value(self, name: str, index: int) -> Any:
        key = "SYSID_MYGCS" if name == self.gcs_sysid_param else name
        value = self.param_get(name)
        assert value is not None
        return mavlink.MAVLink_param_value_message(name.encode(), value, PARAM_TYPES[key], len(PARAM_TYPES), index)

    def _param_message(self, msg: Any, channel: int) -> list[Outgoing]:
        """PARAM_REQUEST_READ -> PARAM_VALUE on that link; PARAM_SET -> PARAM_VALUE to every link (ArduPilot's
        ``AP_Param::notify``: every GCS sees the change).  Unknown names: no answer."""
        names = self._param_names()
        pid = msg.param_id
        name = (pid.decode("ascii", "replace") if isinstance(pid, bytes | bytearray) else str(pid)).rstrip("\x00")
        if msg.get_type() == "PARAM_REQUEST_READ":
            if msg.param_index >= 0:
                name = names[msg.param_index] if msg.param_index < len(names) else ""
            if name not in names:
                self._record(channel, msg, "ignored: unknown parameter")
                return []
            self._record(channel, msg, f"PARAM_VALUE {name}")
            return [Outgoing(self._param_value(name, names.index(name)), channel)]
        if not self.param_set(name, float(msg.param_value)):
            self._record(channel, msg, "ignored: unknown parameter")
            return []
        self._record(channel, msg, f"set {name} = {self.param_get(name):g}")
        return [Outgoing(self._param_value(name, 65535), None)]


class RoverModel(GcsFailsafeMixin):
    """One emulated ArduPilot Rover.  Time [s] is the model's own boot time, advanced only by ``step``.

    State frames: ``north_m``, ``east_m`` [m; NED relative to home], ``yaw_ned`` [rad; clockwise from
    north], ``speed_m_s`` [m/s; signed, along the heading], ``yaw_rate_ned`` [rad/s; clockwise positive].
    """

    def __init__(
        self,
        home: geo.Geodetic,
        *,
        sysid: int = 1,
        compid: int = mavproto.AUTOPILOT_COMPONENT,
        params: RoverParams | None = None,
        ekf_delay_s: float = 3.0,
        initial_yaw_ned_rad: float = 0.0,
        ackermann: bool = False,
        message_interval: bool = True,
        dynamics: DynamicsParams | None = None,
    ) -> None:
        self.home = home
        # the rover's response to its targets (fleet.dynamics: dead time, rate limits, lags); None: at once
        self.response = None if dynamics is None or dynamics.ideal else Response(dynamics)
        self.message_interval = message_interval
        self.ackermann = ackermann
        self.sysid = sysid
        self.compid = compid
        self.params = params or RoverParams()
        self.ekf_delay_s = ekf_delay_s
        self.t = 0.0
        self.mode = MANUAL
        self.armed = False
        self.north_m = 0.0
        self.east_m = 0.0
        self.yaw_ned = geo.wrap_angle(initial_yaw_ned_rad)
        self.speed_m_s = 0.0
        self.yaw_rate_ned = 0.0
        self.guided_submode = "stop"
        self.target: GuidedTarget | None = None
        self.target_time = 0.0
        self.received: list[ReceivedRecord] = []
        self._channels: dict[int, _Channel] = {}
        self._next_heartbeat = 0.0
        self._ekf_announced = False
        # STATUSTEXTs produced while handling one message; ArduPilot sends them before the COMMAND_ACK.
        self._pending_texts: list[Outgoing] = []
        self._init_gcs_failsafe()

    # ------------------------------------------------------------------ state

    @property
    def ekf_ready(self) -> bool:
        """The simulated EKF has a position and an origin (SITL: once GPS is in use)."""
        return self.t >= self.ekf_delay_s

    def location(self) -> geo.Geodetic:
        """Current position as WGS-84, from NED offsets relative to home."""
        return geo.enu_to_geodetic(geo.ENU(self.east_m, self.north_m, 0.0), self.home)

    # ------------------------------------------------------------------ time

    def step(self, dt: float) -> list[Outgoing]:
        """Advance ``dt`` [s]: GUIDED timeout, limits, kinematics.  Returns STATUSTEXTs to broadcast."""
        out: list[Outgoing] = []
        self.t += dt
        if self.ekf_ready and not self._ekf_announced:
            self._ekf_announced = True
            out.append(self._text(mavlink.MAV_SEVERITY_INFO, "EKF3 IMU0 is using GPS"))
        out += self._gcs_failsafe_step()
        speed, rate = 0.0, 0.0
        if self.armed and self.mode == GUIDED and self.guided_submode == "turn_rate_and_speed":
            if self.target is not None and self.t - self.target_time > self.params.guided_timeout_s:
                out.append(
                    self._text(
                        mavlink.MAV_SEVERITY_WARNING,
                        f"target not received last {self.params.guided_timeout_s:g}secs, stopping",
                    )
                )
                self.target = None
            if self.target is not None:
                speed, rate = self.target.speed_m_s, self.target.turn_rate_ned_rad_s
        speed = max(-self.params.WP_SPEED, min(self.params.WP_SPEED, speed))
        if self.params.ATC_STR_RAT_MAX > 0:
            r = math.radians(self.params.ATC_STR_RAT_MAX)
            rate = max(-r, min(r, rate))
        if self.ackermann:
            # A steered rover turns on an arc of radius >= TURN_RADIUS: |yaw rate| <= |v| / R.
            r = abs(speed) / max(self.params.TURN_RADIUS, 1e-6)
            rate = max(-r, min(r, rate))
        resp = self.response
        if resp is not None and dt > 0.0:
            # The target, held over the step, through the response model; the mean (v, w) over the step moves it.
            resp.command(self.t - dt, speed, rate)
            dist, turn = resp.advance(self.t)
            speed, rate = dist / dt, turn / dt
            self.speed_m_s, self.yaw_rate_ned = resp.v, resp.w
        else:
            self.speed_m_s, self.yaw_rate_ned = speed, rate
        # Integrate in ENU with the shared exact-arc unicycle step, converting at the boundary.
        theta = geo.yaw_ned_to_theta_enu(self.yaw_ned)
        p = unicycle_step(self.east_m, self.north_m, theta, speed, geo.yaw_rate_ned_to_enu(rate), dt)
        self.east_m, self.north_m = p.x, p.y
        self.yaw_ned = geo.theta_enu_to_yaw_ned(p.theta)
        return out

    def due_telemetry(self, channel: int) -> list[Any]:
        """Messages due on ``channel`` now: HEARTBEAT at 1 Hz and the streams at their intervals."""
        ch = self._channel(channel)
        out: list[Any] = []
        for msg_id, interval_ms in ch.intervals_ms.items():
            if interval_ms <= 0:
                continue
            due = ch.next_due.get(msg_id, self.t)
            if self.t + 1e-9 >= due:
                m = self.telemetry(msg_id)
                if m is not None:
                    out.append(m)
                # Schedule from the due time, not from now, so the mean rate is kept despite loop jitter;
                # but never fall more than one interval behind.
                nxt = due + interval_ms / 1000.0
                ch.next_due[msg_id] = nxt if nxt > self.t else self.t + interval_ms / 1000.0
        return out

    def heartbeat_due(self) -> bool:
        """True once a second; the caller then sends ``heartbeat()`` on every channel."""
        if self.t + 1e-9 >= self._next_heartbeat:
            self._next_heartbeat = max(self._next_heartbeat + HEARTBEAT_INTERVAL_S, self.t)
            return True
        return False

    # ------------------------------------------------------------------ telemetry

    def base_mode(self) -> int:
        """``GCS_MAVLINK_Rover::base_mode()``: custom mode flag, manual/guided flags by mode, armed flag."""
        b = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.mode in mavproto.MANUAL_INPUT_MODES:
            b |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if self.mode in mavproto.AUTOPILOT_MODES:
            b |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            b |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        return b

    def heartbeat(self) -> Any:
        status = mavlink.MAV_STATE_STANDBY if self.mode == HOLD else mavlink.MAV_STATE_ACTIVE
        return mavlink.MAVLink_heartbeat_message(
            mavproto.MAV_TYPE_GROUND_ROVER, mavproto.MAV_AUTOPILOT_ARDUPILOTMEGA, self.base_mode(), self.mode, status, 3
        )

    def telemetry(self, msg_id: int) -> Any | None:
        """One telemetry message built from the kinematic state (NED, as ArduPilot sends it)."""
        ms = int(self.t * 1000) & 0xFFFFFFFF
        vn, ve = geo.velocity_ned_from_speed(self.speed_m_s, self.yaw_ned)
        if msg_id == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            if not self.ekf_ready:
                # No position yet: ArduPilot sends its last known location, zeros after boot.
                return mavlink.MAVLink_global_position_int_message(ms, 0, 0, 0, 0, 0, 0, 0, 0)
            loc = self.location()
            hdg = round(math.degrees(self.yaw_ned) * 100) % 36000
            return mavlink.MAVLink_global_position_int_message(
                ms,
                geo.deg_to_degrees_e7(loc.lat_deg),
                geo.deg_to_degrees_e7(loc.lon_deg),
                round(self.home.alt_m * 1000),
                0,
                round(vn * 100),
                round(ve * 100),
                0,
                hdg,
            )
        if msg_id == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            return mavlink.MAVLink_attitude_message(ms, 0.0, 0.0, self.yaw_ned, 0.0, 0.0, self.yaw_rate_ned)
        if msg_id == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            if not self.ekf_ready:
                return None  # ArduPilot sends it only when the EKF has a position relative to its origin
            return mavlink.MAVLink_local_position_ned_message(ms, self.north_m, self.east_m, 0.0, vn, ve, 0.0)
        if msg_id == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            return mavlink.MAVLink_sys_status_message(0, 0, 0, 0, 12600, -1, -1, 0, 0, 0, 0, 0, 0)
        return None

    # ------------------------------------------------------------------ input

    def handle(self, msg: Any, channel: int = 0) -> list[Outgoing]:
        """One decoded message from ``channel``; returns replies (ACKs to that channel, STATUSTEXTs to all)."""
        self._channel(channel)
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            return []
        self._pending_texts = []
        src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()
        target_sys = getattr(msg, "target_system", None)
        target_comp = getattr(msg, "target_component", None)
        if target_sys is not None and target_sys not in (0, self.sysid):
            self._record(channel, msg, "ignored: addressed to another system")
            return []
        if target_comp is not None and target_comp not in (0, self.compid) and mtype != "SET_MODE":
            self._record(channel, msg, "ignored: addressed to another component")
            return []
        if mtype == "COMMAND_LONG":
            return self._command_long(msg, channel)
        if mtype == "SET_MODE":
            result = self._set_mode_common(msg.base_mode, msg.custom_mode)
            out = [self._ack(mavlink.MAVLINK_MSG_ID_SET_MODE, result, src_sys, src_comp, channel)]
            self._record(channel, msg, f"ack {result}")
            return self._texts_first(out)
        if mtype == "SET_POSITION_TARGET_LOCAL_NED":
            return self._position_target(msg, channel)
        if mtype == "REQUEST_DATA_STREAM":
            self._request_data_stream(msg.req_stream_id, msg.req_message_rate, msg.start_stop, channel)
            self._record(channel, msg, "stream rate set")
            return []
        if mtype in ("PARAM_SET", "PARAM_REQUEST_READ"):
            return self._param_message(msg, channel)
        if mtype == "HEARTBEAT":
            self._gcs_heartbeat(src_sys)
            return []
        if mtype == "STATUSTEXT":
            return []
        self._record(channel, msg, "ignored: not handled by the emulator")
        return []

    # ------------------------------------------------------------------ handlers

    def _command_long(self, msg: Any, channel: int) -> list[Outgoing]:
        cmd = msg.command
        self._pending_texts = []
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            result = self._set_mode_common(int(msg.param1), int(msg.param2))
        elif cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            result = self._arm_disarm(msg.param1, msg.param2)
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL and self.message_interval:
            result = self._set_message_interval(int(msg.param1), msg.param2, channel)
        else:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        self._record(channel, msg, f"ack {result}")
        return self._texts_first([self._ack(cmd, result, msg.get_srcSystem(), msg.get_srcComponent(), channel)])

    def _texts_first(self, acks: list[Outgoing]) -> list[Outgoing]:
        texts, self._pending_texts = self._pending_texts, []
        return texts + acks

    def _set_mode_common(self, base_mode: int, custom_mode: int) -> int:
        """``GCS_MAVLINK::_set_mode_common``: custom modes only."""
        if not base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_DENIED
        return mavlink.MAV_RESULT_ACCEPTED if self.set_mode(custom_mode) else mavlink.MAV_RESULT_FAILED

    def set_mode(self, custom_mode: int) -> bool:
        """``Rover::set_mode``: unknown modes fail silently; position modes need the EKF when armed."""
        if custom_mode not in mavproto.MODE_NAMES or custom_mode == mavproto.INITIALISING:
            return False
        if custom_mode == self.mode:
            return True
        if self.armed and custom_mode in mavproto.POSITION_MODES and not self.ekf_ready:
            self._pending_texts.append(self._text(mavlink.MAV_SEVERITY_WARNING, "Flight mode change failed"))
            return False
        self.mode = custom_mode
        self.guided_submode = "stop"
        self.target = None
        return True

    def _arm_disarm(self, p1: float, p2: float) -> int:
        if p1 == 1.0:
            if self.armed:
                return mavlink.MAV_RESULT_ACCEPTED
            if not self.ekf_ready:
                self._pending_texts.append(self._text(mavlink.MAV_SEVERITY_CRITICAL, self.arm_refusal_text()))
                return mavlink.MAV_RESULT_FAILED
            self.armed = True
            self._pending_texts.append(self._text(mavlink.MAV_SEVERITY_INFO, "Throttle armed"))
            return mavlink.MAV_RESULT_ACCEPTED
        if p1 == 0.0:
            if self.armed:
                self.armed = False
                self.target = None
                self._pending_texts.append(self._text(mavlink.MAV_SEVERITY_INFO, "Throttle disarmed"))
            return mavlink.MAV_RESULT_ACCEPTED
        return mavlink.MAV_RESULT_UNSUPPORTED

    def _set_message_interval(self, msg_id: int, interval_us: float, channel: int) -> int:
        if msg_id not in STREAMABLE:
            return mavlink.MAV_RESULT_FAILED
        ch = self._channel(channel)
        ch.intervals_ms[msg_id] = mavproto.interval_ms_from_request(interval_us, STREAMABLE[msg_id])
        ch.next_due[msg_id] = self.t
        return mavlink.MAV_RESULT_ACCEPTED

    def _request_data_stream(self, stream_id: int, rate_hz: int, start_stop: int, channel: int) -> None:
        """``GCS_MAVLINK::handle_request_data_stream``: a group's rate [Hz]; stop (or rate 0) turns it off."""
        ch = self._channel(channel)
        interval_ms = round(1000 / rate_hz) if start_stop and rate_hz > 0 else 0
        for group, msg_id in LEGACY_GROUPS:
            if stream_id in (group, mavlink.MAV_DATA_STREAM_ALL):
                ch.intervals_ms[msg_id] = interval_ms
                ch.next_due[msg_id] = self.t

    def _position_target(self, msg: Any, channel: int) -> list[Outgoing]:
        r = mavproto.interpret_position_target(
            msg.coordinate_frame,
            msg.type_mask,
            msg.vx,
            msg.vy,
            msg.yaw,
            msg.yaw_rate,
            in_guided=self.mode == GUIDED,
            have_ekf_origin=self.ekf_ready,
            speed_max_m_s=self.params.WP_SPEED,
            yaw_ned_rad=self.yaw_ned,
        )
        if isinstance(r, Ignored):
            self._record(channel, msg, f"ignored: {r.reason}")
            return [self._text(mavlink.MAV_SEVERITY_INFO, r.statustext)] if r.statustext else []
        if r.kind != "turn_rate_and_speed":
            # Heading and position targets are valid ArduPilot input but outside what the emulator drives.
            self._record(channel, msg, f"ignored: {r.kind} targets are not emulated")
            return []
        self.guided_submode = "turn_rate_and_speed"
        self.target = r
        self.target_time = self.t
        self._record(channel, msg, "accepted")
        return []

    # ------------------------------------------------------------------ helpers

    def _channel(self, channel: int) -> _Channel:
        if channel not in self._channels:
            self._channels[channel] = _Channel()
        return self._channels[channel]

    def drop_channel(self, channel: int) -> None:
        self._channels.pop(channel, None)

    def _ack(self, command: int, result: int, sys: int, comp: int, channel: int) -> Outgoing:
        return Outgoing(mavlink.MAVLink_command_ack_message(command, result, 0, 0, sys, comp), channel)

    def _text(self, severity: int, text: str) -> Outgoing:
        return Outgoing(mavlink.MAVLink_statustext_message(severity, text.encode()[:50], 0, 0), None)

    def _record(self, channel: int, msg: Any, outcome: str) -> None:
        d = msg.to_dict()
        d.pop("mavpackettype", None)
        self.received.append(
            ReceivedRecord(self.t, channel, msg.get_srcSystem(), msg.get_srcComponent(), msg.get_type(), d, outcome)
        )
