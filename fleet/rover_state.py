"""The link's state machine for one ArduPilot Rover: decoded MAVLink messages and times in, events out.

Its own module, as ``fleet.mavemu.RoverModel`` is on the emulator's side: every rule about what the
rover's messages mean for the bridge (whose they are, lost and restored links, a takeover by someone
else, ACKs and STATUSTEXT reasons) lives here, synchronous and testable without a socket.
``LinkState`` owns no sockets, threads or locks and reads no clock: the caller passes each decoded
message with its arrival time ``now`` [s; any monotonic clock, the same for every call] and gets a
``Reaction`` (the events to report, and whether the HOLD owed since a lost link must be sent now).
``fleet.mavlink_link.RoverLink`` calls it under its lock from the reader thread and the senders.

Rules, as the bridge's issue asks:
- only the vehicle we connected to (its system id; its autopilot component for HEARTBEATs) moves the
  state; other systems (a GCS, another vehicle, a forged packet) are only counted;
- no HEARTBEAT for ``heartbeat_timeout_s`` (or a closed connection) is a lost link; the next one
  restores it, and repeats a HOLD sent while it was down;
- a mode change or disarm by someone else while we drive is a takeover: stand down, never fight it;
- a HEARTBEAT that contradicts our own accepted change within ``OWN_CHANGE_GRACE_S`` was sent before the
  change took effect (UDP reorders), and is not a takeover.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

from fleet import mavproto
from fleet.mavproto import HOLD, mavlink
from fleet.rover_pose import Telemetry

# How long after our own accepted mode or arming change a contradicting HEARTBEAT is taken as stale [s].
# ArduPilot sends HEARTBEAT at 1 Hz; one in flight at the change arrives well within this.
OWN_CHANGE_GRACE_S = 0.5
STATUSTEXT_KEPT = 64


class LinkError(RuntimeError):
    """The link cannot be used: no heartbeat, wrong vehicle, no ACK, link lost."""


class NoHeartbeat(LinkError):
    """No autopilot heartbeat came (yet): the vehicle may still be booting, so a caller may retry."""


@dataclass(frozen=True)
class LinkEvent:
    """Something the bridge must report, at ``t`` [s; the link's monotonic clock].

    ``kind``: takeover, link_lost, link_restored, link_lost_stop, stale, stopped, streams, statustext, mode,
    reconnected.
    """

    kind: str
    text: str
    t: float


class Reaction(NamedTuple):
    """What one input to ``LinkState`` asks of the caller.

    ``events``: to report, in order; ``send_hold``: send HOLD now without waiting for its ACK (the one owed
    since the link was lost); ``telemetry``: a pose message arrived (a new pose may be published).
    """

    events: list[LinkEvent]
    send_hold: bool = False
    telemetry: bool = False


NOTHING = Reaction([])


def param_name(m: Any) -> str:
    """A PARAM_VALUE's (or PARAM_SET's) name: up to 16 characters, NUL-padded; pymavlink gives str or bytes."""
    pid = m.param_id
    if isinstance(pid, bytes | bytearray):
        pid = pid.decode("ascii", "replace")
    return str(pid).rstrip("\x00")


def is_gcs(hb: Any) -> bool:
    """A HEARTBEAT from a GCS or a companion computer (MAV_AUTOPILOT_INVALID), not from a vehicle."""
    return bool(hb.autopilot == mavproto.MAV_AUTOPILOT_INVALID)


def vehicle_error(hb: Any, url: str) -> str | None:
    """Why the vehicle of this HEARTBEAT is not one the bridge drives (ArduPilot Rover), or None if it is."""
    if hb.autopilot == mavproto.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.type in (
        mavproto.MAV_TYPE_GROUND_ROVER,
        mavproto.MAV_TYPE_SURFACE_BOAT,
    ):
        return None
    ap = mavlink.enums["MAV_AUTOPILOT"].get(hb.autopilot)
    ty = mavlink.enums["MAV_TYPE"].get(hb.type)
    return (
        f"{url}: sys {hb.get_srcSystem()} is {ty.name if ty else hb.type} running "
        f"{ap.name if ap else hb.autopilot}; the bridge drives only ArduPilot Rover "
        "(MAV_TYPE_GROUND_ROVER, MAV_AUTOPILOT_ARDUPILOTMEGA)"
    )


def _armed(hb: Any) -> bool:
    return bool(hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)


@dataclass
class LinkState:
    """The bridge's view of one rover.  ``name`` (the URL) prefixes link-loss texts.

    Public fields: ``mode`` (custom mode, None before a HEARTBEAT), ``armed``, ``last_heartbeat`` [s],
    ``link_lost``, ``takeover`` (someone else has the rover: the bridge sends nothing until restarted),
    ``engaged`` (we put it in GUIDED and armed it; cleared on takeover and on our own stop),
    ``received_from_others`` (packets from other systems, ignored), ``telemetry`` (the newest pose messages).
    """

    name: str
    source_system: int
    heartbeat_timeout_s: float = 3.0
    target_system: int = 0
    target_component: int = 0
    mode: int | None = None
    armed: bool = False
    last_heartbeat: float = -math.inf
    link_lost: bool = False
    takeover: bool = False
    engaged: bool = False
    received_from_others: int = 0
    telemetry: Telemetry = field(default_factory=Telemetry)
    # The mode we last asked for: a change to it is ours, any other while engaged is someone else's.
    expected_mode: int | None = None
    # command id -> (MAV_RESULT, arrival time [s]) of its newest COMMAND_ACK
    acks: dict[int, tuple[int, float]] = field(default_factory=dict)
    texts: collections.deque[tuple[float, int, str]] = field(
        default_factory=lambda: collections.deque(maxlen=STATUSTEXT_KEPT)
    )
    # A HOLD went out while the link was down (no ACK could come back): repeat it when the link returns.
    hold_on_restore: bool = False
    # When we last changed mode or arming ourselves [s]; a heartbeat already in flight then is stale.
    own_change_at: float = -math.inf
    # parameter name -> (value, MAV_PARAM_TYPE, arrival time [s]) of its newest PARAM_VALUE
    params: dict[str, tuple[float, int, float]] = field(default_factory=dict)
    params_rejected: int = 0  # PARAM_VALUEs whose value was not finite (dropped)

    # ------------------------------------------------------------------ inputs: messages

    def bind(self, hb: Any, now: float) -> Reaction:
        """The first HEARTBEAT of the vehicle (checked with ``vehicle_error``): from now on only its messages count."""
        self.target_system = hb.get_srcSystem()
        self.target_component = hb.get_srcComponent()
        return self.on_heartbeat(hb, now)

    def on_message(self, m: Any, now: float) -> Reaction:
        """One decoded message that arrived at ``now`` [s]."""
        mtype = m.get_type()
        if mtype == "BAD_DATA":
            return NOTHING
        if m.get_srcSystem() != self.target_system:
            # Another vehicle, a GCS or a forged packet: never let it move our state.
            self.received_from_others += 1
            return NOTHING
        if mtype == "HEARTBEAT":
            if m.get_srcComponent() == self.target_component:
                return self.on_heartbeat(m, now)
            return NOTHING
        tel = self.telemetry.with_message(m, now)
        if tel is not None:
            self.telemetry = tel
            return Reaction([], telemetry=True)
        if mtype == "COMMAND_ACK":
            if m.target_system in (0, self.source_system):  # broadcast, or an answer to us (not to a GCS)
                self.acks[m.command] = (m.result, now)
            return NOTHING
        if mtype == "PARAM_VALUE":
            value = float(m.param_value)
            if not math.isfinite(value):  # a NaN or inf parameter is no value: dropped, counted, never used
                self.params_rejected += 1
                return NOTHING
            self.params[param_name(m)] = (value, int(m.param_type), now)
            return NOTHING
        if mtype == "STATUSTEXT":
            text = mavproto.statustext_str(m)
            self.texts.append((now, m.severity, text))
            return Reaction([LinkEvent("statustext", text, now)])
        return NOTHING

    def on_heartbeat(self, m: Any, now: float) -> Reaction:
        """A HEARTBEAT of our vehicle: mode, arming, link restored, takeover."""
        if now - self.own_change_at < OWN_CHANGE_GRACE_S and (m.custom_mode != self.expected_mode or not _armed(m)):
            # Sent before our own accepted change took effect (UDP can reorder): neither a takeover
            # nor a disarm; the next heartbeat tells.
            self.last_heartbeat = now
            return NOTHING
        events: list[LinkEvent] = []
        send_hold = False
        old_mode = self.mode
        self.mode = m.custom_mode
        was_armed = self.armed
        self.armed = _armed(m)
        self.last_heartbeat = now
        if self.link_lost:
            self.link_lost = False
            events.append(LinkEvent("link_restored", f"heartbeat from sys {self.target_system} again", now))
            if self.hold_on_restore and self.mode != HOLD:
                # The HOLD sent while the link was down may be lost; repeat it, without waiting for the
                # ACK (the caller is the reader thread, which must not block on an ACK it would itself read).
                self.hold_on_restore = False
                send_hold = True
        if old_mode is not None and old_mode != self.mode:
            change = f"{mavproto.mode_name(old_mode)} -> {mavproto.mode_name(self.mode)}"
            if self.engaged and self.mode != self.expected_mode:
                # Someone else changed the mode: stand down and never fight it.
                self.engaged = False
                self.takeover = True
                events.append(
                    LinkEvent(
                        "takeover", f"mode changed {change} by someone else; the bridge stops sending targets", now
                    )
                )
            else:
                events.append(LinkEvent("mode", f"mode {change}", now))
        if was_armed and not self.armed and self.engaged:
            # Disarmed by a pilot, a GCS or a failsafe: same rule, stand down.
            self.engaged = False
            self.takeover = True
            events.append(LinkEvent("takeover", "disarmed by someone else; the bridge stops sending targets", now))
        return Reaction(events, send_hold=send_hold)

    # ------------------------------------------------------------------ inputs: time

    def check(self, now: float, closed: bool = False) -> Reaction:
        """The passing of time [s]: the link is lost after ``heartbeat_timeout_s`` without a HEARTBEAT, or at once
        when the connection is ``closed``."""
        if self.link_lost or not (closed or now - self.last_heartbeat > self.heartbeat_timeout_s):
            return NOTHING
        self.link_lost = True
        why = "connection closed" if closed else f"no HEARTBEAT for {self.heartbeat_timeout_s:.1f} s"
        return Reaction([LinkEvent("link_lost", f"{self.name}: {why}", now)])

    # ------------------------------------------------------------------ inputs: our own commands

    def expect_mode(self, custom_mode: int) -> None:
        """We are asking for ``custom_mode``: when the rover enters it, that is our change, not a takeover."""
        self.expected_mode = custom_mode

    def mode_accepted(self, custom_mode: int, now: float) -> None:
        """ArduPilot acks DO_SET_MODE ACCEPTED only once the mode has changed, so the ACK is the new mode."""
        self.mode = custom_mode
        self.own_change_at = now

    def arm_accepted(self, now: float) -> None:
        self.armed = True
        self.own_change_at = now

    def engaged_by_us(self) -> None:
        """GUIDED and armed by the bridge (engage, or resume after our own stop): targets may go out."""
        self.engaged = True
        self.takeover = False

    def stand_down(self) -> None:
        """Someone else has the rover (as the bridge found it on resuming): send nothing from now on."""
        self.engaged = False
        self.takeover = True

    def may_hold(self) -> bool:
        """Whether our stop (zero, then HOLD) applies: only while we drive it, never after a takeover."""
        return self.engaged and not self.takeover

    def disengage_for_hold(self) -> bool:
        """Our stop: no more targets.  Returns True when the link is lost, so the HOLD goes out without waiting
        for an ACK and is owed again when the link returns."""
        self.engaged = False
        if self.link_lost:
            self.hold_on_restore = True
        return self.link_lost

    # ------------------------------------------------------------------ queries

    def ack_since(self, command: int, t: float) -> int | None:
        """The MAV_RESULT of ``command``'s newest COMMAND_ACK if it arrived at or after ``t`` [s], else None."""
        a = self.acks.get(command)
        return a[0] if a is not None and a[1] >= t else None

    def param_since(self, name: str, t: float) -> tuple[float, int] | None:
        """(value, MAV_PARAM_TYPE) of ``name``'s newest PARAM_VALUE if it arrived at or after ``t`` [s], else None."""
        p = self.params.get(name)
        return (p[0], p[1]) if p is not None and p[2] >= t else None

    def statustexts(self, since: float = -math.inf) -> list[str]:
        """STATUSTEXTs that arrived at or after ``since`` [s], oldest first (the last ``STATUSTEXT_KEPT``)."""
        return [t for (ts, _, t) in self.texts if ts >= since]
