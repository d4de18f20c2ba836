"""mavlink_bridge: one ArduPilot rover (SITL or real) as a fleet robot, interchangeable with ``sim_robot``.

Same keys and messages as ``sim_robot``: it publishes ``<ns>/<robot>/pose`` (the
rover's pose in the fleet's ENU world frame about the scenario's ``mavlink.origin``,
with v, w and ``stamp_ns``, the wall-clock instant the newest telemetry arrived) after
every telemetry message, and obeys ``<ns>/<robot>/cmd_vel``.  Its own state goes to
``<ns>/<robot>/status/robot`` (connecting, arming with the autopilot's reasons, ready,
idle, ok, stale, link_lost, takeover, refused, stopped), so `fleet up` can show it.

Start-up, before the liveliness token (a token means "ready to drive"): connect by URL
(retrying while the autopilot boots, up to ``connect_timeout``), check it is ArduPilot
Rover, HOLD first if it is armed in GUIDED (a bridge before this one died mid-run),
request the telemetry rates, read (with ``configure_failsafe``: set, and read back) the
rover's GCS failsafe parameters so that a dead bridge leaves a rover that stops by itself
(``fleet.gcs_failsafe``), set GUIDED and arm (``arm_timeout``; SITL accepts arming
~40-45 s after it starts).  Then each command, clipped to the rover's limits, is
sent as a SET_POSITION_TARGET_LOCAL_NED (BODY_NED, 0x05C7) at once and re-sent at least
every ``1 / send_rate_hz`` (``VelocityStreamer.tick``, driven from this loop).

Failsafes, as sim_robot's: commands older than ``fleet.cmd_timeout``, a lost link, the
run's stop order or SIGINT/SIGTERM -> zero velocity, then HOLD (at exit, however it comes, the
first of ``Runtime.session``'s exit steps).  After a stale stop it
resumes (GUIDED again) when commands come back, but only if the rover is still armed in
the HOLD it left it in; a mode change or disarm by someone else (a GCS) is reported and
never fought: no targets, no mode change, until the bridge is restarted.
"""

from __future__ import annotations

import collections
import logging
import math
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

from fleet import gcs_failsafe, geo, messages, transport
from fleet.agents.common import AgentConfig, ExitStep, Runtime, Seq, cli
from fleet.build import initial_poses
from fleet.clock import ns
from fleet.mavlink_link import (
    CommandRefused,
    LinkError,
    LinkEvent,
    LinkSnapshot,
    NoHeartbeat,
    RoverLink,
    RoverPose,
    VelocityStreamer,
)
from fleet.mavproto import GUIDED, HOLD, load_signing_key, mavlink, mode_name

log = logging.getLogger("mavlink_bridge")
RETRY_CONNECT_S = 1.0
HEARTBEAT_WAIT_S = 5.0  # per connection attempt; short enough that SIGTERM is noticed before fleet up's SIGKILL
REENGAGE_EVERY_S = 2.0
POSE_WAIT_S = 5.0  # after arming: telemetry asked for at 25 Hz has had seconds to start
START_POSE_TOLERANCE_M = 1.0  # warn when the rover is this far from the scenario's initial pose


class FailsafeRefused(LinkError):
    """``--configure-failsafe``: the rover did not take one of the GCS failsafe parameters."""


class _Leave(Exception):
    """A signal (or the parent's death) arrived while connecting or arming."""


def clip_command(v_m_s: float, w_rad_s: float, v_max_m_s: float, w_max_rad_s: float) -> tuple[float, float]:
    """(v [m/s], w [rad/s; ENU CCW]) clipped to the rover's |v| <= WP_SPEED and |w| <= ATC_STR_RAT_MAX."""
    return max(-v_max_m_s, min(v_max_m_s, v_m_s)), max(-w_max_rad_s, min(w_max_rad_s, w_rad_s))


# --------------------------------------------------------------------------- settings


@dataclass(frozen=True)
class BridgeSettings:
    """One bridge's settings, from the scenario (its robot's ``mavlink`` section over the top-level one).

    Rates [Hz], times [s]; ``v_max_m_s`` is WP_SPEED, ``w_max_rad_s`` ATC_STR_RAT_MAX in rad/s.
    """

    name: str
    url: str
    origin: geo.Geodetic
    signing_key: bytes | None
    source_system: int
    baud: int
    connect_timeout_s: float
    arm_timeout_s: float
    stream_rate_hz: float
    send_rate_hz: float
    v_max_m_s: float
    w_max_rad_s: float
    cmd_timeout_s: float
    robot_rate_hz: float
    status_rate_hz: float
    configure_failsafe: bool = False
    gcs_failsafe_timeout_s: float = 2.0
    restarted: bool = False  # started again by `fleet up` after the bridge before it died

    @classmethod
    def from_config(cls, ac: AgentConfig) -> BridgeSettings:
        """``ValueError`` (exit 2) for a signing key that cannot be read."""
        sc, name = ac.scenario, ac.name
        m = sc.mavlink_of(name)
        url = ac.url or m.url
        assert url is not None and sc.mavlink is not None and sc.mavlink.origin is not None  # scenario.parse checked
        o = sc.mavlink.origin
        try:
            key = load_signing_key(m.signing_key_file, m.signing_key_env)
        except OSError as e:
            raise ValueError(f"robot {name!r}: signing_key_file {m.signing_key_file}: {e.strerror or e}") from None
        if m.signing_key_env is not None and key is None:
            raise ValueError(f"robot {name!r}: signing_key_env {m.signing_key_env} is not set (or empty)")
        fc = sc.fleet
        return cls(
            name=name,
            url=url,
            origin=geo.Geodetic(o.lat, o.lon, o.alt),
            signing_key=key,
            source_system=m.source_system,
            baud=m.baud,
            connect_timeout_s=m.connect_timeout,
            arm_timeout_s=m.arm_timeout,
            stream_rate_hz=m.stream_rate_hz,
            send_rate_hz=m.send_rate_hz,
            v_max_m_s=m.wp_speed,
            w_max_rad_s=math.radians(m.turn_rate_max),
            cmd_timeout_s=fc.cmd_timeout,
            robot_rate_hz=fc.robot_rate_hz,
            status_rate_hz=fc.status_rate_hz,
            configure_failsafe=m.configure_failsafe or ac.configure_failsafe,
            gcs_failsafe_timeout_s=m.gcs_failsafe_timeout,
            restarted=ac.restarted,
        )


# --------------------------------------------------------------------------- pure pieces of the drive loop


@dataclass
class CommandIntake:
    """``cmd_vel`` payloads -> the newest command, clipped to the rover's limits (pure: fed arrival times).

    Malformed payloads (``messages.decode_cmd``: types, finite, ranges) and commands stamped more than
    ``messages.FUTURE_TOLERANCE_S`` after their arrival are counted in ``bad`` (and ``rejects``, when
    given: a rate-limited log line) and never acted on; ``latencies_ms`` gets, once per leader
    pose answered, the time [ms] from that pose's stamp to the command's arrival (both wall clock).
    """

    v_max_m_s: float
    w_max_rad_s: float
    bad: int = 0
    latencies_ms: list[float] = field(default_factory=list)
    _last_src: float | None = None
    rejects: Any = None  # transport.Rejects
    what: str = "cmd_vel"

    def take(self, received: Iterable[tuple[float, bytes]]) -> tuple[float, float] | None:
        """The newest valid (v [m/s], w [rad/s]) of ``received`` ((arrival [s since the epoch], payload)), or None."""
        cmd = None
        for recv, data in received:
            try:
                msg = messages.decode_cmd(data)
            except messages.MessageError as e:
                self._reject(str(e))
                continue
            if messages.stamp_in_future(msg.stamp, recv):
                self._reject("stamped in the future")
                continue
            cmd = clip_command(msg.v, msg.w, self.v_max_m_s, self.w_max_rad_s)
            src = msg.src_stamp
            if src is not None and src != self._last_src:
                self.latencies_ms.append((recv - src) * 1e3)
                self._last_src = src
        return cmd

    def _reject(self, why: str) -> None:
        self.bad += 1
        if self.rejects is not None:
            self.rejects(self.what, why)


@dataclass
class PoseGate:
    """Publish once per telemetry cycle: when a new GLOBAL_POSITION_INT and a new ATTITUDE have both come
    since the last pose (so position and heading are of about one instant), or a new position alone once
    ``wait_s`` [s] has passed (an ATTITUDE stream that stopped must not freeze the pose)."""

    wait_s: float
    last: RoverPose | None = None

    def offer(self, p: RoverPose | None) -> bool:
        """Whether to publish ``p``; remembers it if so."""
        if p is None:
            return False
        last = self.last
        if last is not None and (
            p.t_position == last.t_position
            or (p.t_attitude == last.t_attitude and p.t_position - last.t_position < self.wait_s)
        ):
            return False
        self.last = p
        return True


class Status(NamedTuple):
    """A state for ``<ns>/<robot>/status/robot``: ``state``, ``text`` for a person, ``warn`` to log it as a warning."""

    state: str
    text: str
    warn: bool = False


def resume_verdict(s: LinkSnapshot) -> str:
    """Commands came back after the bridge's own stop (stale or lost link): ``wait`` (link still down, or a
    takeover already), ``stand_down`` (not in the armed HOLD the bridge left: someone else has it, for good),
    or ``guided`` (GUIDED again)."""
    if s.link_lost or s.takeover:
        return "wait"
    if s.mode != HOLD or not s.armed:
        return "stand_down"
    return "guided"


def restart_verdict(s: LinkSnapshot) -> str:
    """A bridge restarted after its predecessor died finds the rover: ``take_back`` when it is as a bridge
    leaves it (armed, in GUIDED, or in HOLD: its GCS failsafe, or the predecessor's stop), else
    ``stand_down``: disarmed or in another mode, someone (a GCS, the RC, a reboot) has it, and a supervisor's
    automatic restart must not take it back from them."""
    return "take_back" if s.armed and s.mode in (GUIDED, HOLD) else "stand_down"


def stand_down_text(s: LinkSnapshot) -> str:
    return (
        f"the rover is in {mode_name(s.mode or 0)}{'' if s.armed else ', disarmed'} since the bridge "
        "stopped it; someone else has it: the bridge will not take it back"
    )


@dataclass
class DriveRules:
    """The drive loop's decisions, pure (times [s] on the monotonic clock passed in).

    Each pass: ``plan`` says what to do with the streamer (``halt`` for the run's stop order, once;
    ``resume`` then set, when commands come back to a stopped streamer, at most every ``reengage_every_s``;
    ``set`` a new command; ``tick`` to re-send at least every ``send_period_s``; or ``none``), then
    ``after`` says which status the streamer's new state calls for.
    """

    send_period_s: float
    reengage_every_s: float = REENGAGE_EVERY_S
    cmd_timeout_s: float = 0.5
    halted: bool = False
    last_send: float = -math.inf
    next_resume: float = 0.0

    def plan(self, now: float, have_cmd: bool, run_stopped: bool, streamer_state: str) -> str:
        if self.halted:
            return "none"
        if run_stopped:
            self.halted = True
            return "halt"
        if have_cmd:
            self.last_send = now
            if streamer_state == "stopped" and now >= self.next_resume:
                self.next_resume = now + self.reengage_every_s
                return "resume"
            return "set"
        if now - self.last_send >= self.send_period_s:
            self.last_send = now
            return "tick"
        return "none"

    def after(self, was: str, state: str, link: LinkSnapshot, current: str) -> Status | None:
        """The status for the streamer going from ``was`` to ``state`` this pass, with the bridge's status
        ``current``; None to keep it.  ``stale`` is a stop for want of commands (counted as timed out)."""
        if was == "streaming" and state == "stopped" and not self.halted:
            if link.link_lost:
                return Status("link_lost", "no heartbeat: zero velocity, then HOLD", True)
            return Status("stale", f"no command for {self.cmd_timeout_s:g} s: zero velocity, then HOLD")
        if state == "streaming" and current != "ok" and not link.takeover:
            return Status("ok", "driving")
        if state == "standing_down" and current != "takeover":
            return Status("takeover", "someone else has the rover; the bridge sends nothing", True)
        return None


# --------------------------------------------------------------------------- I/O


class _Status:
    """Publishes the bridge's state on ``<ns>/<robot>/status/robot`` and logs every change of it."""

    def __init__(self, pub: Any, name: str, url: str, rate_hz: float) -> None:
        self.pub, self.name, self.url = pub, name, url
        self.period = 1.0 / rate_hz
        self.state = ""
        self.text = ""
        self.next = 0.0
        self.elapsed_s: float | None = None  # sent with every status until the state changes
        self.seq = Seq()

    def set(
        self,
        state: str,
        text: str = "",
        link: RoverLink | None = None,
        warn: bool = False,
        elapsed_s: float | None = None,
    ) -> None:
        changed = state != self.state or text != self.text
        if changed:
            (log.warning if warn else log.info)("%s: %s%s", self.name, state, f": {text}" if text else "")
        if state != self.state:
            self.elapsed_s = None
        if elapsed_s is not None:
            self.elapsed_s = elapsed_s
        self.state, self.text = state, text
        if changed or time.monotonic() >= self.next:
            self.next = time.monotonic() + self.period
            mode = armed = None
            if link is not None:
                s = link.snapshot()
                if s.mode is not None:
                    mode, armed = mode_name(s.mode), s.armed
            self.pub.put(
                messages.encode_robot_status(
                    messages.RobotStatus(
                        self.name,
                        "mavlink_bridge",
                        state,
                        text,
                        self.url,
                        mode,
                        armed,
                        self.elapsed_s,
                        time.time(),
                        self.seq(),
                    )
                )
            )


def _connect(make_link: Callable[[], RoverLink], timeout_s: float, rt: Runtime, status: _Status) -> RoverLink:
    """A connected link, retrying while nothing answers (the autopilot may still be booting)."""
    deadline = time.monotonic() + timeout_s
    tries = 0
    while True:
        if not rt.check():
            raise _Leave
        link = make_link()
        tries += 1
        try:
            # A refused TCP connect fails at once; once connected, give a booting autopilot a few seconds for
            # its first heartbeat (SITL's SERIAL0 waits for its first client before it boots).
            return link.connect(timeout_s=max(0.5, min(HEARTBEAT_WAIT_S, deadline - time.monotonic())))
        except (NoHeartbeat, OSError) as e:
            link.close()
            why = str(e) if isinstance(e, NoHeartbeat) else f"{link.url}: {e.strerror or e}"
            if time.monotonic() >= deadline:
                raise LinkError(f"{why} (gave up after {timeout_s:g} s, {tries} tries)") from None
            status.set("connecting", why)
            rt.wake.wait(RETRY_CONNECT_S)


class _Bridge:
    """One bridge's I/O: the Zenoh publishers, the link and the streamer, wired to the pure rules above.

    The subscriber and the link's reader thread only queue (``inbox``, ``events``) and set ``rt.wake``;
    everything else happens on the main thread, in ``start_up``, ``drive`` and the exit steps it registers
    with ``rt`` (``_stop_robot``, ``_final_status``, ``_close``, the stats), which ``rt.session`` runs on
    the way out however that happens.
    """

    def __init__(self, cfg: AgentConfig, bs: BridgeSettings, rt: Runtime, session: Any) -> None:
        self.cfg, self.bs, self.rt = cfg, bs, rt
        self.clock = cfg.clock
        self.inbox: collections.deque[tuple[float, bytes]] = collections.deque()
        self.events: collections.deque[LinkEvent] = collections.deque()
        self.intake = CommandIntake(bs.v_max_m_s, bs.w_max_rad_s, rejects=rt.rejects, what=rt.keys.cmd_vel(bs.name))
        self.seq = Seq()  # the pose publisher's
        self.stats: dict[str, Any] = {"published": 0, "targets_sent": 0, "timed_out": 0, "resumed": 0, "takeovers": 0}
        keys = rt.keys
        self.session = session  # rt.session's: already subscribed to the run's start and stop
        rt.undeclare_at_exit(session.declare_subscriber(keys.cmd_vel(bs.name), self._on_cmd))
        # its pose, and at fleet.neighbour_rate_hz its beacon for the other robots' safety filters
        self.pub = transport.PoseOut(session, keys, bs.name, cfg.scenario.fleet.beacon_period)
        self.status = _Status(session.declare_publisher(keys.robot_status(bs.name)), bs.name, bs.url, bs.status_rate_hz)
        # Read at exit: the current ones (a resume replaces the streamer; start_up sets the link).
        self.link: RoverLink | None = None
        self.streamer: VelocityStreamer | None = None
        self.start: float | None = None
        rt.on_exit(ExitStep.STOP_ROBOT, self._stop_robot)
        rt.on_exit(ExitStep.FINAL_STATUS, self._final_status)
        rt.on_exit(ExitStep.CLOSE, self._close)
        rt.stats_at_exit(
            lambda: {
                **self.stats,
                "bad_cmd": self.intake.bad,
                "latency_ms": self.intake.latencies_ms,
                "rejected": rt.rejects.count,
            }
        )

    # callbacks on other threads: tiny, stamp and queue

    def _on_cmd(self, sample: Any) -> None:
        self.inbox.append((self.clock.now(), sample.payload.to_bytes()))
        self.rt.wake.set()

    def _on_event(self, ev: LinkEvent) -> None:
        self.events.append(ev)
        self.rt.wake.set()

    def _make_link(self) -> RoverLink:
        bs = self.bs
        return RoverLink(
            bs.url,
            bs.origin,
            source_system=bs.source_system,
            baud=bs.baud,
            signing_key=bs.signing_key,
            on_event=self._on_event,
            on_telemetry=self.rt.wake.set,  # publish a new pose at once
            tcp_retries=0,  # our own loop retries, and keeps noticing signals meanwhile
        )

    def _new_streamer(self, link: RoverLink) -> VelocityStreamer:
        return VelocityStreamer(link, rate_hz=self.bs.send_rate_hz, stale_after_s=self.bs.cmd_timeout_s)

    # phases

    def start_up(self) -> RoverLink:
        """Connect, ask for the streams, GUIDED and arm, first pose, then the liveliness token ("ready")."""
        bs, status = self.bs, self.status
        status.set("connecting", bs.url)
        link = self.link = _connect(self._make_link, bs.connect_timeout_s, self.rt, status)
        status.set("connected", f"sys {link.target_system} on {bs.url}", link)
        if bs.restarted and restart_verdict(s := link.snapshot()) == "stand_down":
            link.stand_down()
            self.stats["takeovers"] += 1
            status.set(
                "takeover",
                f"restarted: the rover is in {mode_name(s.mode or 0)}{'' if s.armed else ', disarmed'}, not as "
                "the bridge before this one left it; someone else has it: the bridge will not take it back",
                link,
                warn=True,
            )
            raise _Leave
        self._hold_first(link)
        link.request_streams(bs.stream_rate_hz)
        self._gcs_failsafe(link)
        t_arm = time.monotonic()

        def progress(text: str) -> None:
            # engage() says "waiting for the autopilot (12 s): <reason>"; the status keeps the reason as its
            # text and the seconds apart, so a display can show each new reason once.
            head, sep, reason = text.partition("): ")
            waited = round(time.monotonic() - t_arm, 1)
            status.set("arming", reason if sep and head.startswith("waiting") else text, link, elapsed_s=waited)
            if not self.rt.check():
                raise _Leave

        status.set("arming", f"GUIDED and arm (up to {bs.arm_timeout_s:g} s)", link)
        link.engage(timeout_s=bs.arm_timeout_s, progress=progress)
        # Armed means the EKF has a position, so the streams asked for above must be flowing by now;
        # a rover that sends none would otherwise sit "ready" while its followers see no pose.
        link.wait_pose(POSE_WAIT_S)
        status.set("ready", "GUIDED and armed; waiting for the run's start", link)
        self.rt.declare_token(self.session)
        return link

    def _hold_first(self, link: RoverLink) -> None:
        """A rover found armed in GUIDED (the bridge before this one died mid-run, say) may still be driving
        on its last target: HOLD is the first command it gets, before anything else."""
        s = link.snapshot()
        if s.armed and s.mode == GUIDED:
            self.status.set("connected", "found armed in GUIDED (a bridge before this one died?): HOLD first", link)
            log.warning("%s: the rover was armed in GUIDED at connect: HOLD before the start-up", self.bs.name)
            link.set_mode(HOLD)
            self.stats["hold_first"] = True

    def _still_wanted(self) -> None:
        """Between the start-up's slow steps (a parameter read waits up to its timeout): leave at once on a
        signal or the run's stop, so a stop during the start-up is not a hung agent."""
        if not self.rt.check():
            raise _Leave

    def _gcs_failsafe(self, link: RoverLink) -> None:
        """Read the rover's GCS failsafe parameters; with ``configure_failsafe`` set them (GCS id = our system
        id, FS_GCS_ENABLE 1, FS_ACTION Hold, FS_GCS_TIMEOUT) and read each back (``FailsafeRefused`` if one is
        not taken); without it, warn once when a dead bridge would leave the rover unsupervised."""
        bs = self.bs
        values: dict[str, float | None] = {}
        types: dict[str, int] = {}
        gcs_param = None
        for name in gcs_failsafe.GCS_SYSID_PARAMS:  # SYSID_MYGCS (Rover 4.5/4.6), else MAV_GCS_SYSID (newer)
            self._still_wanted()
            r = link.read_param(name)
            if r is not None:
                gcs_param = name
                values[name], types[name] = r
                break
        for name in ("FS_GCS_ENABLE", "FS_ACTION", "FS_TIMEOUT", "FS_GCS_TIMEOUT"):
            self._still_wanted()
            r = link.read_param(name)
            values[name] = None if r is None else r[0]
            if r is not None:
                types[name] = r[1]
        if bs.configure_failsafe:
            if gcs_param is None:
                raise FailsafeRefused(
                    f"GCS failsafe: the rover answers neither {' nor '.join(gcs_failsafe.GCS_SYSID_PARAMS)} "
                    "(PARAM_REQUEST_READ): cannot make this bridge its GCS"
                )
            for w in gcs_failsafe.wanted(gcs_param, bs.source_system, bs.gcs_failsafe_timeout_s):
                if w.optional and values.get(w.name) is None:
                    log.warning(
                        "%s: the rover has no %s (firmware before Rover 4.4): its GCS timeout is a fixed %g s",
                        bs.name,
                        w.name,
                        gcs_failsafe.LEGACY_GCS_TIMEOUT_S,
                    )
                    continue
                got = link.set_param(w.name, w.value, types.get(w.name, mavlink.MAV_PARAM_TYPE_REAL32))
                if got is None or not gcs_failsafe.same_value(got, w.value):
                    back = "no PARAM_VALUE answered" if got is None else f"it reads back {got:g}"
                    raise FailsafeRefused(f"GCS failsafe: the rover refused {w.name} = {w.value:g} ({back})")
                values[w.name] = got
            # Rover never fails safe for a GCS it has not seen ("we've never seen the GCS", Rover.cpp): a
            # heartbeat now, under the new GCS id, arms the failsafe before anything can move the rover.
            link.send_heartbeat()
        probs = gcs_failsafe.problems(values, gcs_param, bs.source_system)
        after = gcs_failsafe.stop_after_s(values)
        within = f"HOLD {after:g} s after the bridge's last heartbeat" if after is not None else "HOLD"
        if not probs:
            done = "set" if bs.configure_failsafe else "in place"
            self.stats["gcs_failsafe"] = done
            self.status.set(
                "connected",
                f"GCS failsafe {done}: {gcs_param} = {bs.source_system}, FS_GCS_ENABLE {values['FS_GCS_ENABLE']:g}, "
                f"FS_ACTION {values['FS_ACTION']:g}: if this bridge dies, the rover goes to {within}",
                link,
            )
            return
        self.stats["gcs_failsafe"] = "not set"
        # A status (fleet up prints it), logged as a warning, once: the start-up runs once per bridge.
        self.status.set(
            "connected",
            f"the rover's GCS failsafe will not stop it if this bridge dies ({'; '.join(probs)}); with the user's "
            "consent, mavlink.configure_failsafe: true (or --configure-failsafe) lets the bridge set it (docs/sitl.md)",
            link,
            warn=True,
        )

    def drive(self, link: RoverLink, start: float) -> None:
        """From the run's start until told to leave: commands to targets, telemetry to poses."""
        bs, rt, status, stats = self.bs, self.rt, self.status, self.stats
        streamer = self.streamer = self._new_streamer(link)
        rules = DriveRules(1.0 / bs.send_rate_hz, REENGAGE_EVERY_S, bs.cmd_timeout_s)
        gate = PoseGate(1.5 / bs.stream_rate_hz)
        wait_s = min(1.0 / bs.robot_rate_hz, 1.0 / bs.send_rate_hz)
        warned_start = False
        self.clock.sleep_until(start)
        self.inbox.clear()  # nothing before the start counts
        status.set("idle", "waiting for the first command", link)
        while rt.check():
            rt.wake.wait(wait_s)
            rt.wake.clear()
            mono = time.monotonic()
            cmd = self.intake.take(self._drain(self.inbox))
            for ev in self._drain(self.events):
                if ev.kind == "takeover":
                    stats["takeovers"] += 1
                    status.set("takeover", ev.text, link, warn=True)
                elif ev.kind in ("link_lost", "link_restored", "statustext", "streams"):
                    log.info("%s: %s: %s", bs.name, ev.kind, ev.text)
            was = streamer.state
            step = rules.plan(mono, cmd is not None, rt.run_stopped, streamer.state)
            if step == "halt":
                streamer.stop(hold=True)
                status.set("stopped", "the run's stop order: zero velocity, then HOLD", link)
            elif step == "resume":
                streamer = self.streamer = self._resume(link, streamer)
                was = streamer.state
            if cmd is not None and step in ("resume", "set"):
                streamer.set(*cmd)
            if step in ("resume", "set", "tick"):
                self._tick(streamer, mono)
            st = rules.after(was, streamer.state, link.snapshot(), status.state)
            if st is not None:
                if st.state == "stale":
                    stats["timed_out"] += 1
                status.set(st.state, st.text, link, warn=st.warn)
            p = link.pose()
            if gate.offer(p):
                assert p is not None
                self._publish(p, self._mono_to_wall(p.t_position))
                if not warned_start:
                    warned_start = True
                    _check_start(self.cfg.scenario, bs.name, p)
            status.set(status.state, status.text, link)  # periodic repeat

    def _resume(self, link: RoverLink, old: VelocityStreamer) -> VelocityStreamer:
        """Commands came back after a stale (or lost-link) stop: GUIDED again, if the rover is as we left it."""
        s = link.snapshot()
        verdict = resume_verdict(s)
        if verdict == "wait":
            return old
        if verdict == "stand_down":
            link.stand_down()
            self.stats["takeovers"] += 1
            self.status.set("takeover", stand_down_text(s), link, warn=True)
            return old
        try:
            link.resume()
        except LinkError as e:
            self.status.set("stale", f"commands are back but GUIDED failed: {e}", link, warn=True)
            return old
        self.stats["resumed"] += 1
        self.status.set("ok", "commands are back: GUIDED again", link)
        return self._new_streamer(link)

    def _tick(self, streamer: VelocityStreamer, mono: float) -> None:
        before = streamer.sent
        streamer.tick(mono)
        self.stats["targets_sent"] += streamer.sent - before

    @staticmethod
    def _drain(q: collections.deque[Any]) -> list[Any]:
        out = []
        while q:
            out.append(q.popleft())
        return out

    def _mono_to_wall(self, t_mono: float) -> float:
        return t_mono + (self.clock.now() - time.monotonic())

    def _publish(self, p: RoverPose, stamp: float) -> None:
        assert self.start is not None
        self.pub.put(
            messages.encode_pose_stamped(stamp - self.start, p.x, p.y, p.theta, p.v, p.w, ns(stamp), self.seq()),
            self.clock.now(),
        )
        self.stats["published"] += 1

    def refused(self, e: CommandRefused) -> int:
        hint = ""
        if e.result is None and self.bs.signing_key is None:
            # A signing vehicle still sends (signed) heartbeats we can read, but drops our unsigned commands.
            hint = "; if the rover signs its MAVLink, give the bridge its key (signing_key_file or signing_key_env)"
        self.status.set("refused", f"{e}{hint}", self.link, warn=True)
        print(f"error: robot {self.bs.name!r} ({self.bs.url}): {e}{hint}", file=sys.stderr)
        return 1

    def link_error(self, e: LinkError) -> int:
        self.status.set("link_error", str(e), self.link, warn=True)
        print(f"error: robot {self.bs.name!r}: {e}", file=sys.stderr)
        return 1

    # exit steps (ExitStep order: stop, final status, undeclare, close, stats)

    def _stop_robot(self) -> None:
        """Zero velocity then HOLD, unless someone else has the rover (the streamer then sends nothing)."""
        link = self.link
        if self.streamer is not None:
            self.streamer.stop(hold=True)
        elif link is not None and link.engaged:
            link.stop_and_hold("bridge stopping")

    def _final_status(self) -> None:
        """A last pose (once the run started), then a last status, unless it already says why (refused,
        link_error)."""
        link = self.link
        if link is None:
            return
        if self.start is not None:
            p = link.pose()
            if p is not None:
                now = self.clock.now()
                self.pub.put(
                    messages.encode_pose_stamped(now - self.start, p.x, p.y, p.theta, p.v, p.w, ns(now), self.seq()),
                    now,
                    last=True,
                )
        if self.status.state not in ("refused", "link_error"):
            self.status.set("stopped", "bridge exiting", link)

    def _close(self) -> None:
        if self.link is not None:
            self.link.close()


def main(cfg: AgentConfig) -> int:
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    bs = BridgeSettings.from_config(cfg)
    rt = Runtime(cfg)
    # Leaving the session, however that happens, runs the exit steps _Bridge registered: after the except
    # clauses below, so a refused or link_error status is already set and kept.
    with rt.session(f"for mavlink_bridge {bs.name}") as s:
        b = _Bridge(cfg, bs, rt, s)
        try:
            link = b.start_up()
            b.start = rt.wait_start()
            if b.start is None:
                return 0
            b.pub.start_at(b.start)  # the beacons on the fleet's grid
            b.drive(link, b.start)
            return 0
        except _Leave:
            return 0
        except CommandRefused as e:
            return b.refused(e)
        except LinkError as e:
            return b.link_error(e)


def _check_start(sc: Any, name: str, p: RoverPose) -> None:
    """Say so when the rover is not where the scenario (and so `fleet sim`) starts it."""
    r = sc.robot(name)
    if r.initial is None and r.initial_relative is None:
        return
    x0, y0, _th0 = initial_poses(sc)[name]
    d = math.hypot(p.x - x0, p.y - y0)
    if d > START_POSE_TOLERANCE_M:
        log.warning(
            "%s: the rover starts at (%.2f, %.2f) m ENU, %.2f m from the scenario's initial pose (%.2f, %.2f): "
            "check its home (SITL -l) against the scenario's mavlink.origin",
            name,
            p.x,
            p.y,
            d,
            x0,
            y0,
        )


if __name__ == "__main__":
    sys.exit(cli("mavlink_bridge"))
