"""What the bridge sends a rover, and how it waits for answers: mode, arming, stream rates, velocity targets.

Its own module so that the send/ACK/re-send rules are apart from the socket and the reader thread:

- message builders (pure): the bridge's HEARTBEAT, COMMAND_LONG, REQUEST_DATA_STREAM and the
  SET_POSITION_TARGET_LOCAL_NED velocity target (ENU w -> NED yaw rate);
- ``AckRetry`` (pure): one command's schedule of sends and ACK waits, fed times and ACKs;
- ``streamer_step`` (pure): what the velocity streamer does at one tick (send, stand down, stop);
- ``Commander``: those rules driven through what the link gives it (a ``send`` callable, the
  ``LinkState`` behind a condition variable the reader notifies, a clock and an interruptible pause).
  It opens nothing and starts no thread; ``fleet.mavlink_link.RoverLink`` wires it to the connection.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from fleet import geo, mavproto
from fleet.mavproto import GUIDED, HOLD, mavlink
from fleet.rover_state import LinkError, LinkState

STREAM_IDS = {
    "GLOBAL_POSITION_INT": mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    "ATTITUDE": mavlink.MAVLINK_MSG_ID_ATTITUDE,
    "LOCAL_POSITION_NED": mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
}
# The legacy stream groups that carry them (ArduPilot's GCS_MAVLink_Rover.cpp: STREAM_POSITION sends
# MSG_LOCATION and MSG_LOCAL_POSITION, STREAM_EXTRA1 sends MSG_ATTITUDE), for REQUEST_DATA_STREAM.
LEGACY_STREAMS = {
    "GLOBAL_POSITION_INT": mavlink.MAV_DATA_STREAM_POSITION,
    "ATTITUDE": mavlink.MAV_DATA_STREAM_EXTRA1,
    "LOCAL_POSITION_NED": mavlink.MAV_DATA_STREAM_POSITION,
}
log = logging.getLogger("fleet.mavlink_link")  # the link's logger: one name for everything a link says
ACK_TIMEOUT_S = 1.5
COMMAND_RETRIES = 3
# ArduPilot sends a refusal's reason (e.g. "PreArm: Need Position Estimate") as STATUSTEXT before the ACK;
# over a lossy link it may trail a little, so wait this long [s] before collecting the reasons.
REASON_TRAIL_S = 0.05
# A PARAM_VALUE answers a PARAM_REQUEST_READ or PARAM_SET at once; an unknown name is never answered, so
# keep the wait short (the bridge asks for a few names, some absent in one firmware or another).
PARAM_TIMEOUT_S = 0.7
PARAM_RETRIES = 1


def result_name(result: int) -> str:
    e = mavlink.enums["MAV_RESULT"].get(result)
    return e.name if e is not None else str(result)


class CommandRefused(LinkError):
    """The autopilot answered a command with a refusal; ``result`` and ``reasons`` say why."""

    def __init__(self, what: str, result: int | None, reasons: list[str]) -> None:
        self.what, self.result, self.reasons = what, result, reasons
        res = "no COMMAND_ACK" if result is None else f"COMMAND_ACK {result_name(result)}"
        why = "; ".join(reasons) if reasons else "no STATUSTEXT reason received"
        super().__init__(f"{what} refused: {res} ({why})")


# --------------------------------------------------------------------------- message builders (pure)


def heartbeat_message() -> Any:
    """The bridge's own HEARTBEAT (an onboard controller, not a vehicle), so the autopilot and a GCS see it."""
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavproto.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3
    )


def command_long(
    target_system: int, target_component: int, command: int, params: tuple[float, ...], confirmation: int = 0
) -> Any:
    """A COMMAND_LONG, params padded to seven; ``confirmation`` counts re-sends (0 first)."""
    p = [float(x) for x in params] + [0.0] * (7 - len(params))
    return mavlink.MAVLink_command_long_message(target_system, target_component, command, confirmation, *p)


def request_data_stream(target_system: int, target_component: int, stream_id: int, rate_hz: float) -> Any:
    """The legacy REQUEST_DATA_STREAM (start) of one stream group at ``rate_hz`` [Hz] (whole Hz, at least 1)."""
    return mavlink.MAVLink_request_data_stream_message(
        target_system, target_component, stream_id, max(1, round(rate_hz)), 1
    )


def velocity_target(target_system: int, target_component: int, boot_ms: int, v_m_s: float, w_rad_s: float) -> Any:
    """SET_POSITION_TARGET_LOCAL_NED, MAV_FRAME_BODY_NED, type_mask 0x05C7: speed vx [m/s; body forward,
    sign = direction] and yaw_rate = NED yaw rate = -w (ENU CCW ``w_rad_s`` -> NED clockwise)."""
    return mavlink.MAVLink_set_position_target_local_ned_message(
        boot_ms,
        target_system,
        target_component,
        mavlink.MAV_FRAME_BODY_NED,
        mavproto.TYPE_MASK_VELOCITY_YAW_RATE,
        0.0,
        0.0,
        0.0,
        float(v_m_s),
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
        geo.yaw_rate_enu_to_ned(float(w_rad_s)),
    )


def param_request_read(target_system: int, target_component: int, name: str) -> Any:
    """PARAM_REQUEST_READ by name (param_index -1)."""
    return mavlink.MAVLink_param_request_read_message(target_system, target_component, name.encode(), -1)


def param_set(target_system: int, target_component: int, name: str, value: float, param_type: int) -> Any:
    """PARAM_SET; ArduPilot takes the value as a float (not bytewise) and the type from its own table."""
    return mavlink.MAVLink_param_set_message(target_system, target_component, name.encode(), float(value), param_type)


# --------------------------------------------------------------------------- one command's ACK and re-sends (pure)


@dataclass(frozen=True)
class Send:
    """Send the command now, with this COMMAND_LONG ``confirmation`` (0 first, 1, 2, ... for re-sends)."""

    confirmation: int


@dataclass(frozen=True)
class Wait:
    """No ACK yet: wait for one until ``until`` [s]."""

    until: float


@dataclass(frozen=True)
class Done:
    """Answered with MAV_RESULT ``result``, or None: never acked after all re-sends."""

    result: int | None


@dataclass
class AckRetry:
    """One COMMAND_LONG: send, wait up to ``timeout_s`` [s] for an ACK newer than the send, re-send up to
    ``retries`` times (ACKs can be lost on UDP and serial).  Fed times and the command's newest ACK."""

    command: int
    timeout_s: float = ACK_TIMEOUT_S
    retries: int = COMMAND_RETRIES
    attempt: int = -1  # the confirmation number last sent; -1 before the first send
    sent_at: float = -math.inf

    def step(self, now: float, ack: tuple[int, float] | None) -> Send | Wait | Done:
        """What to do at ``now`` [s], given the command's newest ACK as (MAV_RESULT, arrival time [s]) or None."""
        if self.attempt >= 0:
            if ack is not None and ack[1] >= self.sent_at:  # an older ACK answers an earlier command
                return Done(ack[0])
            if now < self.sent_at + self.timeout_s:
                return Wait(self.sent_at + self.timeout_s)
            if self.attempt >= self.retries:
                return Done(None)
        self.attempt += 1
        self.sent_at = now
        return Send(self.attempt)


# --------------------------------------------------------------------------- the velocity streamer's tick (pure)


def streamer_step(now: float, t_cmd: float, stale_after_s: float, takeover: bool, link_lost: bool) -> str:
    """What a streaming ``VelocityStreamer`` does at ``now`` [s] with its last command set at ``t_cmd`` [s]:
    ``stand_down`` (someone else has the rover: send nothing, no HOLD), ``link_lost`` or ``stale`` (command
    zero, then HOLD, once), or ``send`` (re-send the latest target)."""
    if takeover:
        return "stand_down"
    if link_lost:
        return "link_lost"
    if now - t_cmd > stale_after_s:
        return "stale"
    return "send"


# --------------------------------------------------------------------------- the commander


class Commander:
    """Mode, arming, stream rates and targets for one rover, with ACK waits and re-sends.

    ``state`` is read and written only under ``cond``, which the reader notifies after each message.
    ``send`` puts one message on the link (thread safe); ``clock`` [s] is the one ``state`` is fed with;
    ``pause(s)`` sleeps unless the link is closing; ``report(kind, text)`` announces an event.
    """

    def __init__(
        self,
        state: LinkState,
        cond: threading.Condition,
        send: Callable[[Any], None],
        clock: Callable[[], float],
        pause: Callable[[float], object],
        report: Callable[[str, str], None],
    ) -> None:
        self.state = state
        self.cond = cond
        self.send = send
        self.clock = clock
        self.pause = pause
        self.report = report
        self.ack_timeout_s = ACK_TIMEOUT_S
        self.command_retries = COMMAND_RETRIES
        # What request_streams asked for, to ask again on a reopened connection.
        self.stream_rate_hz: float | None = None
        self.legacy_streams: set[int] = set()

    def _command_long(self, command: int, params: tuple[float, ...], confirmation: int = 0) -> Any:
        return command_long(self.state.target_system, self.state.target_component, command, params, confirmation)

    def command(
        self, command: int, *params: float, timeout_s: float | None = None, retries: int | None = None
    ) -> int | None:
        """Send a COMMAND_LONG and wait for its COMMAND_ACK; returns the MAV_RESULT, None if never acked."""
        retry = AckRetry(
            command,
            self.ack_timeout_s if timeout_s is None else timeout_s,
            self.command_retries if retries is None else retries,
        )
        while True:
            with self.cond:
                step = retry.step(self.clock(), self.state.acks.get(command))
                if isinstance(step, Wait):
                    # Woken by the reader on every message; the next step looks at the ACK again.
                    self.cond.wait(max(0.0, step.until - self.clock()))
                    continue
            if isinstance(step, Done):
                return step.result
            self.send(self._command_long(command, params, step.confirmation))

    def param(
        self, name: str, value: float | None = None, param_type: int = mavlink.MAV_PARAM_TYPE_REAL32
    ) -> tuple[float, int] | None:
        """Read (``value`` None) or set a parameter; the (value, MAV_PARAM_TYPE) of the PARAM_VALUE that
        answers, None if none comes (an unknown name gets no answer).  Re-sent as a command is."""
        retry = AckRetry(-1, PARAM_TIMEOUT_S, PARAM_RETRIES)
        while True:
            with self.cond:
                p = self.state.params.get(name)
                step = retry.step(self.clock(), None if p is None else (0, p[2]))
                if isinstance(step, Wait):
                    self.cond.wait(max(0.0, step.until - self.clock()))
                    continue
            if isinstance(step, Done):
                with self.cond:
                    return None if step.result is None else self.state.param_since(name, retry.sent_at)
            t, c = self.state.target_system, self.state.target_component
            self.send(param_request_read(t, c, name) if value is None else param_set(t, c, name, value, param_type))

    def statustexts(self, since: float = -math.inf) -> list[str]:
        with self.cond:
            return self.state.statustexts(since)

    def request_streams(self, rate_hz: float) -> list[str]:
        """MAV_CMD_SET_MESSAGE_INTERVAL for each of ``STREAM_IDS``; refused ones by REQUEST_DATA_STREAM.

        No ACK at all: ``CommandRefused``.  Returns the refusals (also reported as a ``streams`` event).
        """
        refused: list[str] = []
        legacy: set[int] = set()
        for name, msg_id in STREAM_IDS.items():
            r = self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, mavproto.interval_us_for_rate(rate_hz))
            if r is None:
                raise CommandRefused(f"SET_MESSAGE_INTERVAL {name} {rate_hz:g} Hz", r, self.statustexts())
            if r != mavlink.MAV_RESULT_ACCEPTED:
                refused.append(f"{name} {rate_hz:g} Hz: {result_name(r)}")
                legacy.add(LEGACY_STREAMS[name])
        self.send_legacy_requests(rate_hz, legacy)
        self.stream_rate_hz, self.legacy_streams = rate_hz, legacy
        if refused:
            groups = ", ".join(mavlink.enums["MAV_DATA_STREAM"][i].name for i in sorted(legacy))
            self.report(
                "streams", "stream rates refused: " + "; ".join(refused) + f"; asked by REQUEST_DATA_STREAM ({groups})"
            )
        return refused

    def send_legacy_requests(self, rate_hz: float, stream_ids: set[int]) -> None:
        for stream_id in sorted(stream_ids):
            self.send(request_data_stream(self.state.target_system, self.state.target_component, stream_id, rate_hz))

    def resend_stream_requests(self) -> None:
        """What ``request_streams`` asked for, again, without waiting for ACKs (for the reader thread, which
        reads them); nothing if it was never asked."""
        if self.stream_rate_hz is None:
            return
        for msg_id in STREAM_IDS.values():
            us = mavproto.interval_us_for_rate(self.stream_rate_hz)
            self.send(self._command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, us)))
        self.send_legacy_requests(self.stream_rate_hz, self.legacy_streams)

    def set_mode(self, custom_mode: int) -> None:
        """MAV_CMD_DO_SET_MODE with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED; ``CommandRefused`` unless ACCEPTED.

        ArduPilot acks ACCEPTED only after the mode has changed (``_set_mode_common``), so the ACK is
        taken as the new mode without waiting up to a second for the next 1 Hz heartbeat.
        """
        with self.cond:
            self.state.expect_mode(custom_mode)
        since = self.clock()
        r = self.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode)
        if r != mavlink.MAV_RESULT_ACCEPTED:
            raise CommandRefused(f"mode {mavproto.mode_name(custom_mode)}", r, self.statustexts(since))
        with self.cond:
            self.state.mode_accepted(custom_mode, self.clock())

    def send_mode_no_wait(self, custom_mode: int) -> None:
        """DO_SET_MODE without waiting for its ACK (the link is down, or this is the reader thread)."""
        with self.cond:
            self.state.expect_mode(custom_mode)
        self.send(
            self._command_long(mavlink.MAV_CMD_DO_SET_MODE, (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode))
        )

    def arm(self) -> None:
        """MAV_CMD_COMPONENT_ARM_DISARM(1); on refusal raises with the ACK result and the STATUSTEXT reasons."""
        since = self.clock()
        r = self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if r != mavlink.MAV_RESULT_ACCEPTED:
            self.pause(REASON_TRAIL_S)
            raise CommandRefused("arm", r, self.statustexts(since))
        with self.cond:
            self.state.arm_accepted(self.clock())

    def engage(self, timeout_s: float, retry_every_s: float, progress: Callable[[str], None] | None) -> None:
        """GUIDED, then arm, retrying every ``retry_every_s`` [s] until ``timeout_s`` [s]; see ``RoverLink.engage``."""
        start = self.clock()
        deadline = start + timeout_s
        last: CommandRefused | None = None
        while True:
            self._still_answering()
            try:
                with self.cond:
                    mode, armed = self.state.mode, self.state.armed
                if mode != GUIDED:
                    self.set_mode(GUIDED)
                if not armed:
                    self.arm()
                with self.cond:
                    self.state.engaged_by_us()
                if progress is not None:
                    progress(f"GUIDED and armed after {self.clock() - start:.1f} s")
                return
            except CommandRefused as e:
                last = e
                self._still_answering()  # no ACK because nobody is there: say that, not a refusal
                if progress is not None:
                    progress(f"waiting for the autopilot ({self.clock() - start:.0f} s): {e}")
            if self.clock() + retry_every_s > deadline:
                assert last is not None
                raise last
            self.pause(retry_every_s)

    def _still_answering(self) -> None:
        """``LinkError`` when the rover stopped answering while it was being engaged (``LinkState.check``: no
        HEARTBEAT for ``heartbeat_timeout_s``, or its connection closed): an autopilot that exited after the
        bridge connected (SITL did, issue 14) is said within a command's ACK wait, not after ``arm_timeout``."""
        with self.cond:
            lost, name, hb = self.state.link_lost, self.state.name, self.state.heartbeat_timeout_s
        if lost:
            raise LinkError(
                f"{name}: the rover stopped answering while being armed (no HEARTBEAT for {hb:g} s, or its "
                "connection closed)"
            )

    def resume(self) -> None:
        """GUIDED again after our own stop (the rover armed in the HOLD we left): targets may go out again.
        ``LinkError`` if GUIDED is refused or not acked."""
        self.set_mode(GUIDED)
        with self.cond:
            self.state.engaged_by_us()

    def send_velocity(self, v_m_s: float, w_rad_s: float) -> bool:
        """One velocity target (``velocity_target``); False (nothing sent) unless engaged: after a takeover the
        bridge never sends targets."""
        with self.cond:
            if not self.state.engaged:
                return False
            boot_ms = self.state.telemetry.boot_ms
            target = (self.state.target_system, self.state.target_component)
        self.send(velocity_target(*target, boot_ms, v_m_s, w_rad_s))
        return True

    def stop_and_hold(self, reason: str) -> None:
        """Zero velocity, then HOLD, reported as ``stopped``; nothing after a takeover (never fight the other
        controller) or when not engaged.  A HOLD that fails is logged: the zero has gone out, and Rover's own
        GUIDED timeout stops it 3 s after the last target anyway."""
        with self.cond:
            if not self.state.may_hold():
                return
        self.send_velocity(0.0, 0.0)
        with self.cond:
            lost = self.state.disengage_for_hold()
        try:
            if lost:
                # No ACK can come back: send HOLD now, and again when the heartbeat returns.
                self.send_mode_no_wait(HOLD)
            else:
                self.set_mode(HOLD)
        except LinkError as e:
            log.warning("%s: HOLD after %s failed: %s", self.state.name, reason, e)
        self.report("stopped", f"zero velocity and HOLD: {reason}")
