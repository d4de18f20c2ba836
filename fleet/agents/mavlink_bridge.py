"""mavlink_bridge: one ArduPilot rover (SITL or real) as a fleet robot, interchangeable with ``sim_robot``.

Same keys and messages as ``sim_robot``: it publishes ``<ns>/<robot>/pose`` (the
rover's pose in the fleet's ENU world frame about the scenario's ``mavlink.origin``,
with v, w and ``stamp_ns``, the wall-clock instant the newest telemetry arrived) after
every telemetry message, and obeys ``<ns>/<robot>/cmd_vel``.  Its own state goes to
``<ns>/<robot>/status/robot`` (connecting, arming with the autopilot's reasons, ready,
idle, ok, stale, link_lost, takeover, refused, stopped), so `fleet up` can show it.

Start-up, before the liveliness token (a token means "ready to drive"): connect by URL
(retrying while the autopilot boots, up to ``connect_timeout``), check it is ArduPilot
Rover, request the telemetry rates, set GUIDED and arm (``arm_timeout``; SITL accepts
arming ~40-45 s after it starts).  Then each command, clipped to the rover's limits, is
sent as a SET_POSITION_TARGET_LOCAL_NED (BODY_NED, 0x05C7) at once and re-sent at least
every ``1 / send_rate_hz`` (``VelocityStreamer.tick``, driven from this loop).

Failsafes, as sim_robot's: commands older than ``fleet.cmd_timeout``, a lost link, the
run's stop order or SIGINT/SIGTERM -> zero velocity, then HOLD.  After a stale stop it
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
from typing import Any

from fleet import geo, messages, transport
from fleet.agents.common import AgentConfig, Runtime, cli
from fleet.build import initial_poses
from fleet.clock import ns
from fleet.mavlink_link import CommandRefused, LinkError, LinkEvent, NoHeartbeat, RoverLink, VelocityStreamer
from fleet.mavproto import HOLD, load_signing_key, mode_name

log = logging.getLogger("mavlink_bridge")
RETRY_CONNECT_S = 1.0
HEARTBEAT_WAIT_S = 5.0  # per connection attempt; short enough that SIGTERM is noticed before fleet up's SIGKILL
REENGAGE_EVERY_S = 2.0
POSE_WAIT_S = 5.0  # after arming: telemetry asked for at 25 Hz has had seconds to start
START_POSE_TOLERANCE_M = 1.0  # warn when the rover is this far from the scenario's initial pose


class _Leave(Exception):
    """A signal (or the parent's death) arrived while connecting or arming."""


def clip_command(v_m_s: float, w_rad_s: float, v_max_m_s: float, w_max_rad_s: float) -> tuple[float, float]:
    """(v [m/s], w [rad/s; ENU CCW]) clipped to the rover's |v| <= WP_SPEED and |w| <= ATC_STR_RAT_MAX."""
    return max(-v_max_m_s, min(v_max_m_s, v_m_s)), max(-w_max_rad_s, min(w_max_rad_s, w_rad_s))


class _Status:
    """Publishes the bridge's state on ``<ns>/<robot>/status/robot`` and logs every change of it."""

    def __init__(self, pub: Any, name: str, url: str, rate_hz: float) -> None:
        self.pub, self.name, self.url = pub, name, url
        self.period = 1.0 / rate_hz
        self.state = ""
        self.text = ""
        self.next = 0.0
        self.elapsed_s: float | None = None  # sent with every status until the state changes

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
            if link is not None and link.mode is not None:
                mode, armed = mode_name(link.mode), link.armed
            self.pub.put(
                messages.encode_robot_status(
                    messages.RobotStatus(
                        self.name, "mavlink_bridge", state, text, self.url, mode, armed, self.elapsed_s, time.time()
                    )
                )
            )


def _connect(make_link: Any, timeout_s: float, rt: Runtime, status: _Status) -> RoverLink:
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


def main(cfg: AgentConfig) -> int:
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    sc, name, clock = cfg.scenario, cfg.name, cfg.clock
    fc = sc.fleet
    m = sc.mavlink_of(name)
    url = cfg.url or m.url
    assert url is not None and sc.mavlink is not None and sc.mavlink.origin is not None  # scenario.parse checked
    o = sc.mavlink.origin
    origin = geo.Geodetic(o.lat, o.lon, o.alt)
    try:
        key = load_signing_key(m.signing_key_file, m.signing_key_env)
    except OSError as e:
        raise ValueError(f"robot {name!r}: signing_key_file {m.signing_key_file}: {e.strerror or e}") from None
    if m.signing_key_env is not None and key is None:
        raise ValueError(f"robot {name!r}: signing_key_env {m.signing_key_env} is not set (or empty)")
    v_max, w_max = m.wp_speed, math.radians(m.turn_rate_max)
    rt = Runtime(cfg)
    keys = rt.keys
    wake = rt.wake
    inbox: collections.deque[tuple[float, bytes]] = collections.deque()
    events: collections.deque[LinkEvent] = collections.deque()

    def on_cmd(sample: Any) -> None:  # tiny: stamp and queue
        inbox.append((clock.now(), sample.payload.to_bytes()))
        wake.set()

    def on_event(ev: LinkEvent) -> None:  # reader thread: queue for the main loop
        events.append(ev)
        wake.set()

    def make_link() -> RoverLink:
        return RoverLink(
            url,
            origin,
            source_system=m.source_system,
            baud=m.baud,
            signing_key=key,
            on_event=on_event,
            on_telemetry=wake.set,  # publish a new pose at once
            tcp_retries=0,  # our own loop retries, and keeps noticing signals meanwhile
        )

    def mono_to_wall(t_mono: float) -> float:
        return t_mono + (clock.now() - time.monotonic())

    stats: dict[str, Any] = {
        "published": 0, "targets_sent": 0, "timed_out": 0, "resumed": 0, "takeovers": 0, "bad_cmd": 0,
    }  # fmt: skip
    latencies_ms: list[float] = []
    with transport.open_session(cfg.conf, f"for mavlink_bridge {name}") as s:
        run_subs = rt.subscribe_run(s)
        sub = s.declare_subscriber(keys.cmd_vel(name), on_cmd)
        pub = s.declare_publisher(keys.pose(name), express=True)
        status = _Status(s.declare_publisher(keys.robot_status(name)), name, url, fc.status_rate_hz)
        link: RoverLink | None = None
        streamer: VelocityStreamer | None = None
        token = None
        start = None
        last_pose = None
        try:
            status.set("connecting", url)
            link = _connect(make_link, m.connect_timeout, rt, status)
            status.set("connected", f"sys {link.target_system} on {url}", link)
            link.request_streams(m.stream_rate_hz)

            t_arm = time.monotonic()

            def progress(text: str) -> None:
                # engage() says "waiting for the autopilot (12 s): <reason>"; the status keeps the reason as its
                # text and the seconds apart, so a display can show each new reason once.
                head, sep, reason = text.partition("): ")
                waited = round(time.monotonic() - t_arm, 1)
                status.set("arming", reason if sep and head.startswith("waiting") else text, link, elapsed_s=waited)
                if not rt.check():
                    raise _Leave

            status.set("arming", f"GUIDED and arm (up to {m.arm_timeout:g} s)", link)
            link.engage(timeout_s=m.arm_timeout, progress=progress)
            # Armed means the EKF has a position, so the streams asked for above must be flowing by now;
            # a rover that sends none would otherwise sit "ready" while its followers see no pose.
            link.wait_pose(POSE_WAIT_S)
            status.set("ready", "GUIDED and armed; waiting for the run's start", link)
            token = s.liveliness().declare_token(keys.alive(name, "mavlink_bridge"))
            start = rt.wait_start()
            if start is None:
                return 0
            streamer = VelocityStreamer(link, rate_hz=m.send_rate_hz, stale_after_s=fc.cmd_timeout)
            wait_s = min(1.0 / fc.robot_rate_hz, 1.0 / m.send_rate_hz)
            send_period = 1.0 / m.send_rate_hz
            stale_s = 1.5 / m.stream_rate_hz
            last_send = -math.inf
            next_resume = 0.0
            halted = False
            last_src = None
            warned_start = False
            clock.sleep_until(start)
            inbox.clear()  # nothing before the start counts
            status.set("idle", "waiting for the first command", link)
            while rt.check():
                wake.wait(wait_s)
                wake.clear()
                mono = time.monotonic()
                cmd = None
                while inbox:
                    recv, data = inbox.popleft()
                    try:
                        msg = messages.decode_cmd(data)
                    except messages.MessageError:
                        stats["bad_cmd"] += 1  # counted and dropped, never acted on
                        continue
                    cmd = clip_command(msg.v, msg.w, v_max, w_max)
                    src = msg.src_stamp
                    if src is not None and src != last_src:
                        latencies_ms.append((recv - src) * 1e3)
                        last_src = src
                while events:
                    ev = events.popleft()
                    if ev.kind == "takeover":
                        stats["takeovers"] += 1
                        status.set("takeover", ev.text, link, warn=True)
                    elif ev.kind in ("link_lost", "link_restored", "statustext", "streams"):
                        log.info("%s: %s: %s", name, ev.kind, ev.text)
                was = streamer.state
                if rt.run_stopped and not halted:
                    halted = True
                    streamer.stop(hold=True)
                    status.set("stopped", "the run's stop order: zero velocity, then HOLD", link)
                elif cmd is not None and not halted:
                    if streamer.state == "stopped" and mono >= next_resume:
                        next_resume = mono + REENGAGE_EVERY_S
                        streamer = _resume(link, streamer, m.send_rate_hz, fc.cmd_timeout, status, stats)
                        was = streamer.state
                    streamer.set(*cmd)
                    _tick(streamer, mono, stats)
                    last_send = mono
                elif not halted and mono - last_send >= send_period:
                    _tick(streamer, mono, stats)
                    last_send = mono
                if was == "streaming" and streamer.state == "stopped" and not halted:
                    if link.link_lost:
                        status.set("link_lost", "no heartbeat: zero velocity, then HOLD", link, warn=True)
                    else:
                        stats["timed_out"] += 1
                        status.set("stale", f"no command for {fc.cmd_timeout:g} s: zero velocity, then HOLD", link)
                if streamer.state == "streaming" and status.state != "ok" and not link.takeover:
                    status.set("ok", "driving", link)
                elif streamer.state == "standing_down" and status.state != "takeover":
                    status.set("takeover", "someone else has the rover; the bridge sends nothing", link, warn=True)
                p = link.pose()
                if p is not None and _fresh(p, last_pose, stale_s):
                    last_pose = p
                    stamp = mono_to_wall(p.t_position)
                    pub.put(messages.encode_pose_stamped(stamp - start, p.x, p.y, p.theta, p.v, p.w, ns(stamp)))
                    stats["published"] += 1
                    if not warned_start:
                        warned_start = True
                        _check_start(sc, name, p)
                status.set(status.state, status.text, link)  # periodic repeat
            return 0
        except _Leave:
            return 0
        except CommandRefused as e:
            hint = ""
            if e.result is None and key is None:
                # A signing vehicle still sends (signed) heartbeats we can read, but drops our unsigned commands.
                hint = "; if the rover signs its MAVLink, give the bridge its key (signing_key_file or signing_key_env)"
            status.set("refused", f"{e}{hint}", link, warn=True)
            print(f"error: robot {name!r} ({url}): {e}{hint}", file=sys.stderr)
            return 1
        except LinkError as e:
            status.set("link_error", str(e), link, warn=True)
            print(f"error: robot {name!r}: {e}", file=sys.stderr)
            return 1
        finally:
            if streamer is not None:
                streamer.stop(hold=True)
            elif link is not None and link.engaged:
                link.stop_and_hold("bridge stopping")
            if link is not None:
                if start is not None:
                    p = link.pose()
                    if p is not None:
                        now = clock.now()
                        pub.put(messages.encode_pose_stamped(now - start, p.x, p.y, p.theta, p.v, p.w, ns(now)))
                if status.state not in ("refused", "link_error"):
                    status.set("stopped", "bridge exiting", link)
                link.close()
            if token is not None:
                token.undeclare()
            sub.undeclare()
            for r in run_subs:
                r.undeclare()
            rt.write_stats({**stats, "latency_ms": latencies_ms, "why": rt.why})


def _fresh(p: Any, last: Any, wait_s: float) -> bool:
    """Publish once per telemetry cycle: when a new GLOBAL_POSITION_INT and a new ATTITUDE have both come
    since the last pose (so position and heading are of about one instant), or a new position alone once
    ``wait_s`` has passed (an ATTITUDE stream that stopped must not freeze the pose)."""
    if last is None:
        return True
    if p.t_position == last.t_position:
        return False
    return p.t_attitude != last.t_attitude or p.t_position - last.t_position >= wait_s


def _tick(streamer: VelocityStreamer, mono: float, stats: dict[str, Any]) -> None:
    before = streamer.sent
    streamer.tick(mono)
    stats["targets_sent"] += streamer.sent - before


def _resume(
    link: RoverLink, old: VelocityStreamer, rate_hz: float, cmd_timeout: float, status: _Status, stats: dict[str, Any]
) -> VelocityStreamer:
    """Commands came back after a stale (or lost-link) stop: GUIDED again, if the rover is as we left it."""
    if link.link_lost or link.takeover:
        return old
    if link.mode != HOLD or not link.armed:
        # Not the HOLD we left it in: someone else changed it; stand down for good.
        link.stand_down()
        stats["takeovers"] += 1
        status.set(
            "takeover",
            f"the rover is in {mode_name(link.mode or 0)}{'' if link.armed else ', disarmed'} since the bridge "
            "stopped it; someone else has it: the bridge will not take it back",
            link,
            warn=True,
        )
        return old
    try:
        link.resume()
    except LinkError as e:
        status.set("stale", f"commands are back but GUIDED failed: {e}", link, warn=True)
        return old
    stats["resumed"] += 1
    status.set("ok", "commands are back: GUIDED again", link)
    return VelocityStreamer(link, rate_hz=rate_hz, stale_after_s=cmd_timeout)


def _check_start(sc: Any, name: str, p: Any) -> None:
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
