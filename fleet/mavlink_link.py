"""The MAVLink side of the rover bridge: one ArduPilot Rover, one link, one reader thread (the I/O part).

``RoverLink`` connects by URL (``tcp:HOST:PORT``, ``udpin:HOST:PORT``,
``udpout:HOST:PORT``, a serial device ``/dev/ttyUSB0`` with ``baud``), waits for an
ArduPilot ground rover's heartbeat, requests stream rates with
MAV_CMD_SET_MESSAGE_INTERVAL, keeps the latest pose in the fleet's ENU world frame,
sets GUIDED and arms (waiting, retrying, and reporting the autopilot's STATUSTEXT
reasons), and sends velocity targets.

Split as the emulator is (``fleet.mavemu`` the pure model, ``fleet.rover_emulator`` the socket loop):

- ``fleet.rover_state.LinkState``: the pure state machine (messages and times in, events out);
- ``fleet.rover_pose``: the pure telemetry record and its conversion to the fleet's ENU pose;
- ``fleet.rover_commander``: what is sent, and the ACK waits and re-sends (``Commander``);
- this module: the connection, the reader thread, the locks, logging and the event callback,
  wiring the three; and ``VelocityStreamer``, the thread that re-sends the latest target.

Threads: one reader thread owns ``recv`` on the pymavlink connection (mavutil has no
locks; two readers would split packets).  Senders take ``_send_lock`` because
pymavlink's sequence number and signing timestamp are shared state.  The ``LinkState``
is touched only under ``_cond``, which wakes ACK waiters after every message.

Failsafe rules of the bridge, as the issue asks:
- stale commands, a dropped link, or ``stop()``: command zero, then HOLD;
- a mode change made by someone else (a GCS taking over): report it and never fight
  it: targets stop, no HOLD, no mode change back.

``VelocityStreamer`` re-sends the latest (v, w) at a fixed rate on its own thread,
because Rover stops when no target arrives for 3 s (mode_guided.cpp).
"""

from __future__ import annotations

import collections
import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

# isort: off
# fleet.mavproto sets MAVLINK20 and MAVLINK_DIALECT, which pymavlink.mavutil reads when imported.
from fleet import geo, mavproto
from fleet.mavproto import HOLD, mavlink
from pymavlink import mavutil
# isort: on

from fleet.rover_commander import (
    LEGACY_STREAMS,
    STREAM_IDS,
    Commander,
    CommandRefused,
    heartbeat_message,
    result_name,
    streamer_step,
)
from fleet.rover_pose import RoverPose, enu_pose
from fleet.rover_state import LinkError, LinkEvent, LinkState, NoHeartbeat, Reaction, is_gcs, vehicle_error

__all__ = [
    "LEGACY_STREAMS",
    "STREAM_IDS",
    "CommandRefused",
    "LinkError",
    "LinkEvent",
    "LinkSnapshot",
    "NoHeartbeat",
    "RoverLink",
    "RoverPose",
    "VelocityStreamer",
    "result_name",
]

log = logging.getLogger("fleet.mavlink_link")
HEARTBEAT_EVERY_S = 1.0  # the bridge's own heartbeat
READ_TIMEOUT_S = 0.05  # one recv wait of the reader: bounds how late a link loss or close() is seen


@dataclass(frozen=True)
class LinkSnapshot:
    """The link's flags at one instant, read together: ``mode`` (custom mode, None before a HEARTBEAT),
    ``armed``, ``link_lost``, ``takeover``, ``engaged``."""

    mode: int | None
    armed: bool
    link_lost: bool
    takeover: bool
    engaged: bool


class RoverLink:
    """One ArduPilot Rover over MAVLink.  Use as a context manager, or call ``connect()`` and ``close()``."""

    def __init__(
        self,
        url: str,
        origin: geo.Geodetic,
        *,
        source_system: int = 245,
        source_component: int = mavproto.BRIDGE_COMPONENT,
        baud: int = 115200,
        signing_key: bytes | None = None,
        heartbeat_timeout_s: float = 3.0,
        on_event: Callable[[LinkEvent], None] | None = None,
        on_telemetry: Callable[[], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
        tcp_retries: int = 3,
    ) -> None:
        if source_system == 255:
            raise ValueError("source_system 255 is the usual GCS id; give the bridge its own")
        self.url = url
        self.origin = origin
        self.source_system = source_system
        self.source_component = source_component
        self.baud = baud
        self.signing_key = signing_key
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.on_event = on_event
        self.on_telemetry = on_telemetry  # called on the reader thread after each pose message: keep it tiny
        self.clock = clock
        self.tcp_retries = tcp_retries
        self.conn: Any = None
        self._send_lock = threading.Lock()
        self._cond = threading.Condition(threading.Lock())
        self._reader: threading.Thread | None = None
        self._stop = threading.Event()
        self._eof = False
        self._state = LinkState(url, source_system, heartbeat_timeout_s)
        self._cmd = Commander(self._state, self._cond, self._send, clock, self._stop.wait, self.report)
        self.events: collections.deque[LinkEvent] = collections.deque(maxlen=256)
        self.reopen_every_s = 1.0
        self.reopened = 0

    # ------------------------------------------------------------------ state, read under the lock

    def _read(self, attr: str) -> Any:
        with self._cond:
            return getattr(self._state, attr)

    @property
    def target_system(self) -> int:
        return int(self._read("target_system"))

    @property
    def target_component(self) -> int:
        return int(self._read("target_component"))

    @property
    def mode(self) -> int | None:
        """The rover's custom mode (``fleet.mavproto``: HOLD, GUIDED, ...), None before its first HEARTBEAT."""
        m: int | None = self._read("mode")
        return m

    @property
    def armed(self) -> bool:
        return bool(self._read("armed"))

    @property
    def last_heartbeat(self) -> float:
        """When the last HEARTBEAT of the rover arrived [s; ``clock``]."""
        return float(self._read("last_heartbeat"))

    @property
    def link_lost(self) -> bool:
        return bool(self._read("link_lost"))

    @property
    def takeover(self) -> bool:
        """Someone else changed the mode or disarmed while the bridge drove: it sends nothing any more."""
        return bool(self._read("takeover"))

    @property
    def engaged(self) -> bool:
        """The bridge put the rover in GUIDED and armed it; cleared on takeover and on the bridge's own stop."""
        return bool(self._read("engaged"))

    @property
    def received_from_others(self) -> int:
        """Packets from other systems (a GCS, another vehicle, forged), counted and ignored."""
        return int(self._read("received_from_others"))

    def snapshot(self) -> LinkSnapshot:
        """Mode, arming and the bridge's flags, read together (one consistent instant)."""
        with self._cond:
            s = self._state
            return LinkSnapshot(s.mode, s.armed, s.link_lost, s.takeover, s.engaged)

    @property
    def ack_timeout_s(self) -> float:
        """How long one COMMAND_LONG waits for its ACK before a re-send [s]."""
        return self._cmd.ack_timeout_s

    @ack_timeout_s.setter
    def ack_timeout_s(self, value: float) -> None:
        self._cmd.ack_timeout_s = value

    @property
    def command_retries(self) -> int:
        """Re-sends of a COMMAND_LONG that gets no ACK."""
        return self._cmd.command_retries

    @command_retries.setter
    def command_retries(self, value: int) -> None:
        self._cmd.command_retries = value

    # ------------------------------------------------------------------ connect

    def __enter__(self) -> RoverLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _open(self, retries: int) -> Any:
        conn = mavutil.mavlink_connection(
            self.url,
            baud=self.baud,
            source_system=self.source_system,
            source_component=self.source_component,
            dialect="ardupilotmega",
            autoreconnect=False,
            retries=retries,
        )
        # mavtcp prints and "reconnects" (a no-op) on EOF every recv; catch it as a lost link instead.
        if hasattr(conn, "handle_eof"):
            conn.handle_eof = self._handle_eof
            conn.handle_disconnect = self._handle_eof
        if self.signing_key is not None:
            # No allow_unsigned_callback: an unsigned vehicle is not accepted.
            conn.setup_signing(self.signing_key, sign_outgoing=True)
        return conn

    def connect(self, timeout_s: float = 30.0) -> RoverLink:
        """Open the URL, wait for an ArduPilot ground rover's HEARTBEAT, start the reader thread."""
        self.conn = self._open(self.tcp_retries)
        if self.url.startswith("udpout:"):
            # A udpout peer learns our address only from a packet we send.
            self._send(heartbeat_message())
        deadline = self.clock() + timeout_s
        hb = None
        others: list[str] = []
        while hb is None:
            left = deadline - self.clock()
            if left <= 0:
                seen = f"; saw only: {', '.join(sorted(set(others)))}" if others else ""
                sig = " (MAVLink signing: check both ends use the same key)" if self.signing_key else ""
                self.conn.close()
                raise NoHeartbeat(f"{self.url}: no autopilot HEARTBEAT within {timeout_s:.0f} s{seen}{sig}")
            m = self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=min(left, 0.5))
            if self._eof:
                self.conn.close()
                raise NoHeartbeat(f"{self.url}: connection closed by the peer")
            if m is None:
                if self.url.startswith("udpout:"):
                    self._send(heartbeat_message())
                continue
            if is_gcs(m):
                others.append(f"sys {m.get_srcSystem()} (a GCS or companion)")
                continue
            hb = m
        why = vehicle_error(hb, self.url)
        if why is not None:
            self.conn.close()
            raise LinkError(why)
        with self._cond:
            r = self._state.bind(hb, self.clock())
        self._react(r)
        self._reader = threading.Thread(target=self._read_loop, name=f"mavlink-reader-{self.url}", daemon=True)
        self._reader.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._reader is not None:
            self._reader.join(timeout=2)
        if self.conn is not None:
            with contextlib.suppress(OSError):
                self.conn.close()

    # ------------------------------------------------------------------ reader thread

    def _handle_eof(self) -> None:
        self._eof = True

    def _reopen(self) -> None:
        """The peer closed the connection (TCP) or the device vanished (serial): open the URL once more.

        SITL's TCP port takes a new client after a disconnect, so a dropped socket need not end the run.
        Called on the reader thread, so nothing here waits for an answer: the stream requests are sent
        again without waiting for their ACKs (ArduPilot keeps rates per serial port, but a rebooted
        vehicle or another port would not have them).  The link stays ``link_lost`` until a HEARTBEAT
        comes; what the rover is then (armed, in the HOLD the bridge left, or not) decides the rest.
        """
        try:
            conn = self._open(retries=0)
        except (OSError, mavlink.MAVError, ValueError) as e:
            log.debug("%s: reopen failed: %s", self.url, e)
            return
        with self._send_lock:
            old, self.conn = self.conn, conn
        with contextlib.suppress(OSError):
            old.close()
        self._eof = False
        self.reopened += 1
        self.report("reconnected", f"{self.url}: connection open again; waiting for a HEARTBEAT")
        self._cmd.resend_stream_requests()

    def _read_loop(self) -> None:
        next_hb = 0.0
        next_reopen = 0.0
        while not self._stop.is_set():
            now = self.clock()
            if self._eof and now >= next_reopen:
                next_reopen = now + self.reopen_every_s
                self._reopen()
            if now >= next_hb:
                # The bridge's own heartbeat, so the autopilot (and a GCS) can see it.
                self._send(heartbeat_message())
                next_hb = now + HEARTBEAT_EVERY_S
            try:
                m = None if self._eof else self.conn.recv_match(blocking=True, timeout=READ_TIMEOUT_S)
            except (OSError, mavlink.MAVError) as e:
                log.warning("%s: read error %s", self.url, e)
                m = None
                self._eof = True
            if self._eof:
                # A closed socket is a lost link; wait out the loop without spinning.
                self._stop.wait(READ_TIMEOUT_S)
            if m is not None:
                with self._cond:
                    r = self._state.on_message(m, self.clock())
                    self._cond.notify_all()  # an ACK or a STATUSTEXT may be awaited
                self._react(r)
            with self._cond:
                r = self._state.check(self.clock(), closed=self._eof)
            self._react(r)

    def _react(self, r: Reaction) -> None:
        """Carry out a ``LinkState`` reaction, outside the lock (callbacks and sends must not hold it)."""
        if r.send_hold:
            self._cmd.send_mode_no_wait(HOLD)
        for ev in r.events:
            self._announce(ev)
        if r.telemetry and self.on_telemetry is not None:
            self.on_telemetry()

    def report(self, kind: str, text: str) -> None:
        """Record and announce an event now (``events``, the log, ``on_event``); the streamer's stale and
        link_lost_stop go through here."""
        self._announce(LinkEvent(kind, text, self.clock()))

    def _announce(self, ev: LinkEvent) -> None:
        self.events.append(ev)
        if ev.kind in ("takeover", "link_lost"):
            log.warning("%s: %s", self.url, ev.text)
        else:
            log.info("%s: %s: %s", self.url, ev.kind, ev.text)
        if self.on_event is not None:
            try:
                self.on_event(ev)
            except Exception:
                log.exception("on_event callback failed")

    # ------------------------------------------------------------------ state

    def pose(self) -> RoverPose | None:
        """Latest pose in the fleet's ENU world frame, or None before a position fix (``rover_pose.enu_pose``)."""
        with self._cond:
            tel = self._state.telemetry  # immutable: converted outside the lock
        return enu_pose(tel, self.origin)

    def statustexts(self, since: float = -math.inf) -> list[str]:
        """The autopilot's STATUSTEXTs that arrived at or after ``since`` [s; ``clock``], oldest first."""
        return self._cmd.statustexts(since)

    def wait_pose(self, timeout_s: float) -> RoverPose:
        """The first pose (GLOBAL_POSITION_INT with a fix, and ATTITUDE); ``LinkError`` if none comes in time."""
        end = self.clock() + timeout_s
        while True:
            p = self.pose()
            if p is not None:
                return p
            if self.clock() >= end:
                raise LinkError(
                    f"no position from the rover within {timeout_s:g} s of asking "
                    "(GLOBAL_POSITION_INT with a fix and ATTITUDE; check its stream rates, SRn_POSITION, SRn_EXTRA1)"
                )
            time.sleep(0.02)

    # ------------------------------------------------------------------ sending

    def _send(self, msg: Any) -> None:
        with self._send_lock:
            self.conn.mav.send(msg)

    def command(
        self, command: int, *params: float, timeout_s: float | None = None, retries: int | None = None
    ) -> int | None:
        """Send a COMMAND_LONG and wait for its COMMAND_ACK; returns the MAV_RESULT, None if never acked.

        Re-sends (confirmation 1, 2, ...) when no ACK arrives: ACKs can be lost on UDP and serial.
        """
        return self._cmd.command(command, *params, timeout_s=timeout_s, retries=retries)

    def request_streams(self, rate_hz: float = 25.0) -> list[str]:
        """MAV_CMD_SET_MESSAGE_INTERVAL (511) for GLOBAL_POSITION_INT, ATTITUDE, LOCAL_POSITION_NED.

        No ACK at all means the link does not work (or signing is refused): ``CommandRefused``.  A
        refused rate (firmware older than the command answers UNSUPPORTED; a slow serial link can be
        capped) is asked for again the legacy way, REQUEST_DATA_STREAM of the stream group that
        carries it (no ACK exists for that), reported as a ``streams`` event and returned.  Whether
        telemetry then flows is the caller's to check (``wait_pose``).
        """
        return self._cmd.request_streams(rate_hz)

    def send_heartbeat(self) -> None:
        """The bridge's HEARTBEAT now, besides the reader's once a second (``_read_loop``)."""
        self._send(heartbeat_message())

    def read_param(self, name: str) -> tuple[float, int] | None:
        """PARAM_REQUEST_READ by name: (value, MAV_PARAM_TYPE), or None when no PARAM_VALUE answers."""
        return self._cmd.param(name)

    def set_param(self, name: str, value: float, param_type: int = mavlink.MAV_PARAM_TYPE_REAL32) -> float | None:
        """PARAM_SET, and the value the rover answers with (PARAM_VALUE), None when none comes."""
        r = self._cmd.param(name, value, param_type)
        return None if r is None else r[0]

    def set_mode(self, custom_mode: int) -> None:
        """MAV_CMD_DO_SET_MODE with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED (``CommandRefused`` unless ACCEPTED)."""
        self._cmd.set_mode(custom_mode)

    def arm(self) -> None:
        """MAV_CMD_COMPONENT_ARM_DISARM(1); on refusal raises with the ACK result and the STATUSTEXT reasons."""
        self._cmd.arm()

    def engage(
        self,
        timeout_s: float = 90.0,
        retry_every_s: float = 2.0,
        progress: Callable[[str], None] | None = None,
    ) -> None:
        """GUIDED, then arm, retrying until ``timeout_s`` (SITL needs ~40-45 s for its EKF to use GPS).

        ``progress`` gets a line per attempt with the autopilot's reason.  On giving up, raises
        ``CommandRefused`` carrying the last COMMAND_ACK result and STATUSTEXT reasons.
        """
        self._cmd.engage(timeout_s, retry_every_s, progress)

    def resume(self) -> None:
        """GUIDED again and engaged, after the bridge's own stop left the rover armed in HOLD (the caller checks
        that); ``LinkError`` if GUIDED is refused."""
        self._cmd.resume()

    def stand_down(self) -> None:
        """Someone else has the rover (the caller found it not as the bridge left it): never send targets again."""
        with self._cond:
            self._state.stand_down()

    def send_velocity(self, v_m_s: float, w_rad_s: float) -> bool:
        """SET_POSITION_TARGET_LOCAL_NED, MAV_FRAME_BODY_NED, type_mask 0x05C7: speed vx [m/s; body forward,
        sign = direction] and yaw_rate = NED yaw rate = -w (ENU CCW w -> NED clockwise).  Returns False (and
        sends nothing) unless engaged: after a takeover the bridge never sends targets."""
        return self._cmd.send_velocity(v_m_s, w_rad_s)

    def stop_and_hold(self, reason: str) -> None:
        """Zero velocity, then HOLD; skipped entirely after a takeover (never fight the other controller)."""
        self._cmd.stop_and_hold(reason)


class VelocityStreamer:
    """Re-sends the latest (v [m/s], w [rad/s; ENU CCW]) at ``rate_hz`` on its own thread.

    ``set(v, w)`` from the caller's loop; if no ``set`` for ``stale_after_s``, or the link is lost,
    the streamer commands zero and HOLD once and stops sending.  After a takeover it sends nothing.
    ``tick(now)`` holds the logic (``rover_commander.streamer_step``), so a caller can drive it from its
    own loop instead of ``start()``.
    """

    def __init__(self, link: RoverLink, rate_hz: float = 20.0, stale_after_s: float = 0.5) -> None:
        if rate_hz < 10.0:
            raise ValueError("rate_hz must be >= 10 Hz (Rover stops 3 s after the last target; targets jitter)")
        self.link = link
        self.period_s = 1.0 / rate_hz
        self.stale_after_s = stale_after_s
        self._lock = threading.Lock()
        self._cmd = (0.0, 0.0)
        self._t_cmd = -math.inf
        self.state = "idle"  # idle | streaming | stopped | standing_down
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.sent = 0

    def set(self, v_m_s: float, w_rad_s: float) -> None:
        with self._lock:
            self._cmd = (v_m_s, w_rad_s)
            self._t_cmd = self.link.clock()
            if self.state == "idle":
                self.state = "streaming"

    def tick(self, now: float) -> None:
        with self._lock:
            state, (v, w), t_cmd = self.state, self._cmd, self._t_cmd
        if state != "streaming":
            return
        s = self.link.snapshot()
        step = streamer_step(now, t_cmd, self.stale_after_s, s.takeover, s.link_lost)
        if step == "stand_down":
            with self._lock:
                self.state = "standing_down"
        elif step == "link_lost":
            self._halt("link_lost_stop", "link lost")
        elif step == "stale":
            self._halt("stale", f"no command for {self.stale_after_s:.2f} s")
        elif self.link.send_velocity(v, w):
            self.sent += 1

    def _halt(self, kind: str, reason: str) -> None:
        with self._lock:
            self.state = "stopped"
        self.link.report(kind, reason)
        self.link.stop_and_hold(reason)

    def start(self) -> VelocityStreamer:
        self._thread = threading.Thread(target=self._run, name="velocity-streamer", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        nxt = self.link.clock()
        while not self._stop.is_set():
            self.tick(self.link.clock())
            nxt += self.period_s
            delay = nxt - self.link.clock()
            if delay < 0:
                nxt = self.link.clock()
                delay = 0
            self._stop.wait(delay)

    def stop(self, hold: bool = True) -> None:
        """Stop the thread; with ``hold``, command zero then HOLD (unless someone else has the rover)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=3)
        with self._lock:
            was = self.state
            self.state = "stopped"
        if hold and was in ("streaming", "idle"):
            self.link.stop_and_hold("bridge stopping")
