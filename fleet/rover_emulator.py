"""MAVLink rover emulator: a listening TCP MAVLink 2 peer around ``fleet.mavemu.RoverModel``.

Like SITL's ``tcp:5760``: it listens, accepts any number of links, and talks to
each with its own MAVLink parser (own sequence numbers, own signing state, own
stream rates).  Garbage bytes are skipped by pymavlink's robust parser; with
signing on, unsigned or wrongly signed packets are dropped and counted, and the
peer gets no answer (ArduPilot's behaviour).  The loop owns time: every tick it
steps the model by the measured wall-clock dt and sends what is due.

    python -m fleet.rover_emulator --port 5760 --home 47.397742,8.545594,488 --ekf-delay 3

``--record FILE`` writes one JSON line per received message (what it was, what the
emulator did with it), so a test or a person can check what a bridge sent.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import selectors
import signal
import socket
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Literal, TextIO

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from fleet import geo, mavproto
from fleet.dynamics import DynamicsParams, parse_spec
from fleet.mavemu import EMULATOR_ARM_TEXTS, SITL_ARM_TEXTS, Outgoing, RoverModel, RoverParams
from fleet.mavproto import mavlink
from fleet.scenario import DynamicsCfg

log = logging.getLogger("mavlink_rover_emulator")


@dataclass
class _Client:
    sock: socket.socket
    addr: Any
    mav: Any
    channel: int
    rejected: int = 0
    outbuf: bytearray = field(default_factory=bytearray)


class EmulatorServer:
    """The socket loop.  ``lock`` guards ``model`` (tests read it from another thread)."""

    def __init__(
        self,
        model: RoverModel,
        host: str = "127.0.0.1",
        port: int = 5760,
        *,
        signing_key: bytes | None = None,
        record: TextIO | None = None,
        tick_s: float = 0.02,
    ) -> None:
        self.model = model
        self.signing_key = signing_key
        self.record = record
        self.tick_s = tick_s
        self.lock = threading.Lock()
        self.rejected_unsigned = 0
        self._stop = threading.Event()
        self._drop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sel = selectors.DefaultSelector()
        self._listen = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listen.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._listen.bind((host, port))
        self._listen.listen(8)
        self._listen.setblocking(False)
        self.port = self._listen.getsockname()[1]
        self._sel.register(self._listen, selectors.EVENT_READ, None)
        self._clients: dict[int, _Client] = {}
        self._next_channel = 0
        self._recorded = 0

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> EmulatorServer:
        """Run the loop on a background thread (tests); ``stop()`` ends it."""
        self._thread = threading.Thread(target=self.run, name="rover-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def drop_clients(self) -> None:
        """Close every client's socket (a network reset); the rover keeps its state and its port."""
        self._drop.set()

    def __enter__(self) -> EmulatorServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def run(self) -> None:
        last = time.monotonic()
        try:
            while not self._stop.is_set():
                if self._drop.is_set():
                    self._drop.clear()
                    for c in list(self._clients.values()):
                        self._close(c)
                deadline = last + self.tick_s
                while True:
                    timeout = deadline - time.monotonic()
                    if timeout <= 0:
                        break
                    for key, _ in self._sel.select(timeout):
                        if key.data is None:
                            self._accept()
                        else:
                            self._read(key.data)
                now = time.monotonic()
                with self.lock:
                    out = self.model.step(now - last)
                    last = now
                    self._send(out)
                    hb = self.model.heartbeat_due()
                    for c in list(self._clients.values()):
                        if hb:
                            self._write(c, self.model.heartbeat())
                        for m in self.model.due_telemetry(c.channel):
                            self._write(c, m)
                self._flush_record()
        finally:
            for c in list(self._clients.values()):
                self._close(c)
            self._sel.close()
            self._listen.close()

    # ------------------------------------------------------------------ sockets

    def _accept(self) -> None:
        try:
            sock, addr = self._listen.accept()
        except OSError:
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        mav = mavlink.MAVLink(None, srcSystem=self.model.sysid, srcComponent=self.model.compid)
        mav.robust_parsing = True  # garbage and bad signatures become BAD_DATA instead of exceptions
        if self.signing_key is not None:
            mav.signing.secret_key = self.signing_key
            mav.signing.sign_outgoing = True
            mav.signing.link_id = 0
            mav.signing.timestamp = int((max(time.time(), 1420070400) - 1420070400) * 1e5)
        c = _Client(sock, addr, mav, self._next_channel)
        self._next_channel += 1
        self._clients[c.channel] = c
        self._sel.register(sock, selectors.EVENT_READ, c)
        log.info("link %d connected from %s", c.channel, addr)

    def _read(self, c: _Client) -> None:
        try:
            data = c.sock.recv(4096)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if not data:
            log.info("link %d closed", c.channel)
            self._close(c)
            return
        msgs = c.mav.parse_buffer(data) or []
        with self.lock:
            for m in msgs:
                if m.get_type() == "BAD_DATA":
                    if "signature" in str(getattr(m, "reason", "")).lower():
                        c.rejected += 1
                        self.rejected_unsigned += 1
                    continue
                self._send(self.model.handle(m, c.channel))

    def _send(self, out: list[Outgoing]) -> None:
        for o in out:
            targets = self._clients.values() if o.channel is None else [self._clients.get(o.channel)]
            for c in list(targets):
                if c is not None:
                    self._write(c, o.msg)

    def _write(self, c: _Client, msg: Any) -> None:
        try:
            c.sock.sendall(msg.pack(c.mav))
        except OSError:
            self._close(c)

    def _close(self, c: _Client) -> None:
        if self._clients.pop(c.channel, None) is None:
            return
        with contextlib.suppress(KeyError, ValueError):
            self._sel.unregister(c.sock)
        c.sock.close()
        self.model.drop_channel(c.channel)

    def _flush_record(self) -> None:
        if self.record is None:
            return
        with self.lock:
            new = self.model.received[self._recorded :]
            self._recorded = len(self.model.received)
        for r in new:
            self.record.write(json.dumps(asdict(r), default=str) + "\n")
        if new:
            self.record.flush()


class EmulatorCfg(BaseModel):
    """Validated settings of one emulated rover (the agent receives only this)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    host: str = Field("127.0.0.1", description="address to listen on")
    port: int = Field(5760, ge=0, le=65535, description="TCP port; SITL instance N uses 5760+10N; 0 = any free")
    home: tuple[float, float, float] = Field(
        (-35.363262, 149.165237, 584.0), description="home lat [deg], lon [deg], alt [m]"
    )
    heading_deg: float = Field(0.0, description="initial heading [deg; clockwise from north, NED]")
    ekf_delay_s: float = Field(3.0, ge=0, description="seconds until arming is possible (SITL: about 40-45)")
    sysid: int = Field(1, ge=1, le=255, description="MAVLink system id (SYSID_THISMAV)")
    wp_speed_m_s: float = Field(RoverParams.WP_SPEED, gt=0, description="WP_SPEED [m/s]")
    str_rat_max_deg_s: float = Field(RoverParams.ATC_STR_RAT_MAX, ge=0, description="ATC_STR_RAT_MAX [deg/s]")
    guided_timeout_s: float = Field(
        RoverParams.guided_timeout_s, ge=0.1, description="GUIDED target timeout [s] (Rover: 3)"
    )
    frame: Literal["skid", "ackermann"] = Field("skid", description="skid: turns in place; ackermann: |w| <= |v|/R")
    turn_radius_m: float = Field(RoverParams.TURN_RADIUS, gt=0, description="TURN_RADIUS [m] (ackermann only)")
    signing_key_file: str | None = Field(None, description="MAVLink 2 signing key file (64 hex digits or a passphrase)")
    signing_key_env: str | None = Field(None, description="environment variable holding the signing key")
    record: str | None = Field(None, description="JSON-lines file of received messages")
    # Rover's GCS failsafe (fleet.gcs_failsafe), defaults as Rover/Parameters.cpp.
    sysid_mygcs: int = Field(255, ge=1, le=255, description="SYSID_MYGCS: the GCS whose heartbeat counts")
    fs_gcs_enable: int = Field(0, ge=0, le=2, description="FS_GCS_ENABLE: 0 off, 1 on, 2 on but AUTO continues")
    fs_action: int = Field(2, ge=0, le=5, description="FS_ACTION: 0 Nothing, 1 RTL, 2 Hold, ... 5 Terminate")
    fs_timeout_s: float = Field(1.5, ge=0, description="FS_TIMEOUT [s]: persistence before the action")
    fs_gcs_timeout_s: float = Field(5.0, ge=0, description="FS_GCS_TIMEOUT [s]: no GCS heartbeat for this long")
    arm_texts: Literal["emulator", "sitl"] = Field(
        "emulator", description="arming refusal texts before the EKF is ready: the emulator's, or real SITL's"
    )
    gcs_sysid_param: Literal["SYSID_MYGCS", "MAV_GCS_SYSID"] = Field(
        "SYSID_MYGCS", description="the GCS id parameter's name (Rover 4.5/4.6; master: MAV_GCS_SYSID)"
    )
    dynamics: DynamicsCfg | None = Field(None, description="the rover's response model (fleet.dynamics); None: ideal")


def main(cfg: EmulatorCfg) -> int:
    """Run one emulated rover until SIGINT/SIGTERM; exit 0."""
    lat, lon, alt = cfg.home
    params = RoverParams(cfg.wp_speed_m_s, cfg.str_rat_max_deg_s, cfg.turn_radius_m, cfg.guided_timeout_s)
    model = RoverModel(
        geo.Geodetic(lat, lon, alt),
        sysid=cfg.sysid,
        params=params,
        ekf_delay_s=cfg.ekf_delay_s,
        initial_yaw_ned_rad=math.radians(cfg.heading_deg),
        ackermann=cfg.frame == "ackermann",
        dynamics=None
        if (d := cfg.dynamics) is None
        else DynamicsParams(d.tau_v, d.tau_w, d.dead_time, d.a_max, d.alpha_max),
    )
    _set_failsafe_params(model, cfg)
    key = mavproto.load_signing_key(cfg.signing_key_file, cfg.signing_key_env)
    with contextlib.ExitStack() as stack:
        record = stack.enter_context(open(cfg.record, "a", encoding="utf-8")) if cfg.record else None
        server = EmulatorServer(model, cfg.host, cfg.port, signing_key=key, record=record)

        def _stop(signum: int, frame: object) -> None:
            server._stop.set()

        signal.signal(signal.SIGINT, _stop)
        signal.signal(signal.SIGTERM, _stop)
        # A line on stdout once listening, so a parent process can wait for it.
        print(f"listening tcp:{cfg.host}:{server.port} sysid={cfg.sysid} signing={'on' if key else 'off'}", flush=True)
        server.run()
    return 0


def _set_failsafe_params(model: RoverModel, cfg: EmulatorCfg) -> None:
    """The GCS failsafe parameters the rover boots with (as if stored in its eeprom)."""
    model.gcs_sysid_param = cfg.gcs_sysid_param
    model.arm_texts = SITL_ARM_TEXTS if cfg.arm_texts == "sitl" else EMULATOR_ARM_TEXTS
    for name, value in (
        (cfg.gcs_sysid_param, cfg.sysid_mygcs),
        ("FS_GCS_ENABLE", cfg.fs_gcs_enable),
        ("FS_ACTION", cfg.fs_action),
        ("FS_TIMEOUT", cfg.fs_timeout_s),
        ("FS_GCS_TIMEOUT", cfg.fs_gcs_timeout_s),
    ):
        model.param_set(name, float(value))


def _add_failsafe_args(ap: argparse.ArgumentParser) -> None:
    g = ap.add_argument_group("GCS failsafe (ArduPilot Rover's parameters; defaults as Rover's)")
    g.add_argument("--sysid-mygcs", type=int, default=255, help="SYSID_MYGCS: the GCS whose heartbeat counts")
    g.add_argument("--fs-gcs-enable", type=int, default=0, help="FS_GCS_ENABLE: 0 off, 1 on, 2 on (AUTO continues)")
    g.add_argument("--fs-action", type=int, default=2, help="FS_ACTION: 0 Nothing, 1 RTL, 2 Hold, ..., 5 Terminate")
    g.add_argument("--fs-timeout", type=float, default=1.5, help="FS_TIMEOUT [s]: persistence before the action")
    g.add_argument("--fs-gcs-timeout", type=float, default=5.0, help="FS_GCS_TIMEOUT [s]: no GCS heartbeat this long")
    g.add_argument(
        "--gcs-sysid-param",
        choices=["SYSID_MYGCS", "MAV_GCS_SYSID"],
        default="SYSID_MYGCS",
        help="the GCS id parameter's name: SYSID_MYGCS (Rover 4.5/4.6) or MAV_GCS_SYSID (newer firmware)",
    )


def _parse(argv: list[str] | None = None, prog: str = "mavlink_rover_emulator") -> EmulatorCfg:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    ap.add_argument("--host", default="127.0.0.1", help="address to listen on")
    ap.add_argument("--port", type=int, default=5760, help="TCP port to listen on (SITL instance N uses 5760+10N)")
    ap.add_argument("--home", default="-35.363262,149.165237,584", help="LAT,LON[,ALT] [deg, deg, m]")
    ap.add_argument("--heading", type=float, default=0.0, help="initial heading [deg; clockwise from north, NED]")
    ap.add_argument("--ekf-delay", type=float, default=3.0, help="seconds until arming is possible (SITL: ~40-45)")
    ap.add_argument("--sysid", type=int, default=1, help="MAVLink system id (SYSID_THISMAV)")
    ap.add_argument("--wp-speed", type=float, default=RoverParams.WP_SPEED, help="WP_SPEED [m/s]")
    ap.add_argument("--str-rat-max", type=float, default=RoverParams.ATC_STR_RAT_MAX, help="ATC_STR_RAT_MAX [deg/s]")
    ap.add_argument(
        "--guided-timeout",
        type=float,
        default=RoverParams.guided_timeout_s,
        help="GUIDED target timeout [s] (Rover: 3)",
    )
    ap.add_argument("--frame", choices=["skid", "ackermann"], default="skid", help="steering kind")
    ap.add_argument("--turn-radius", type=float, default=RoverParams.TURN_RADIUS, help="TURN_RADIUS [m] (ackermann)")
    ap.add_argument("--signing-key-file", help="MAVLink 2 signing key (64 hex digits or a passphrase)")
    ap.add_argument("--signing-key-env", default=None, help="environment variable holding the signing key")
    ap.add_argument("--record", help="write received messages as JSON lines to this file")
    ap.add_argument(
        "--arm-texts",
        choices=["emulator", "sitl"],
        default="emulator",
        help="arming refusals before the EKF is ready: the emulator's one text, or real SITL's in turn",
    )
    _add_failsafe_args(ap)
    ap.add_argument(
        "--dynamics",
        default=None,
        metavar="tau_v=S,tau_w=S,dead_time=S,a_max=M/S2,alpha_max=RAD/S2",
        help="the rover's response to its targets (a scenario's dynamics:, docs/sitl.md); default: at once",
    )
    # "--home -35.36,149.16" would read as an option (argparse takes only plain negative numbers as values).
    args = list(sys.argv[1:] if argv is None else argv)
    for i in range(len(args) - 1):
        if args[i] == "--home" and args[i + 1].startswith("-"):
            args[i : i + 2] = [f"--home={args[i + 1]}", ""]
    a = ap.parse_args([x for x in args if x != ""])
    try:
        dyn = None
        if a.dynamics is not None:
            try:
                dyn = DynamicsCfg(**parse_spec(a.dynamics))
            except ValueError as e:  # pydantic's ValidationError too: one line either way
                msg = e.errors()[0] if isinstance(e, ValidationError) else None
                why = f"{'.'.join(str(x) for x in msg['loc'])}: {msg['msg']}" if msg else str(e)
                ap.error(f"--dynamics {a.dynamics!r}: {why}")
        home = [float(p) for p in a.home.split(",")]
        if len(home) == 2:
            home.append(0.0)
        return EmulatorCfg(
            host=a.host,
            port=a.port,
            home=tuple(home),
            heading_deg=a.heading,
            ekf_delay_s=a.ekf_delay,
            sysid=a.sysid,
            wp_speed_m_s=a.wp_speed,
            str_rat_max_deg_s=a.str_rat_max,
            guided_timeout_s=a.guided_timeout,
            frame=a.frame,
            turn_radius_m=a.turn_radius,
            signing_key_file=a.signing_key_file,
            signing_key_env=a.signing_key_env,
            record=a.record,
            sysid_mygcs=a.sysid_mygcs,
            fs_gcs_enable=a.fs_gcs_enable,
            fs_action=a.fs_action,
            fs_timeout_s=a.fs_timeout,
            fs_gcs_timeout_s=a.fs_gcs_timeout,
            gcs_sysid_param=a.gcs_sysid_param,
            arm_texts=a.arm_texts,
            dynamics=dyn,
        )
    except ValidationError as e:
        err = e.errors()[0]
        ap.error(f"{'.'.join(str(x) for x in err['loc'])}: {err['msg']}")
    except ValueError as e:
        ap.error(f"--home {a.home!r}: {e}")
    raise AssertionError("unreachable: ap.error exits")


EMULATOR = "mavlink-rover-emulator"  # `fleet agent mavlink-rover-emulator`: its own flags, not a scenario's


def run_emulator(argv: list[str]) -> int:
    """`fleet agent mavlink-rover-emulator ...`: a TCP MAVLink peer that behaves like ArduPilot Rover."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    return main(_parse(argv, prog=f"fleet agent {EMULATOR}"))


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    sys.exit(main(_parse()))
