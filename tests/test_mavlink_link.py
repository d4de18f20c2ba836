"""fleet.mavlink_link against the rover emulator over real TCP on loopback."""

import itertools
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest
from mav_helpers import HOME, TcpRelay, emulator, free_port, wait_for
from pymavlink import mavutil

from conftest import ROOT
from fleet import geo, mavproto
from fleet.mavlink_link import CommandRefused, LinkError, RoverLink, VelocityStreamer
from fleet.mavproto import GUIDED, HOLD, MANUAL, mavlink

BRIDGE_SYSID = 245


def _link(port, origin=HOME, **kw):
    kw.setdefault("heartbeat_timeout_s", 2.0)
    return RoverLink(f"tcp:127.0.0.1:{port}", origin, source_system=BRIDGE_SYSID, **kw)


def _engaged(port, origin=HOME, **kw):
    link = _link(port, origin, **kw).connect(5)
    link.request_streams(25)
    link.engage(timeout_s=10, retry_every_s=0.3)
    return link


def _targets_from_bridge(srv, since=0.0):
    with srv.lock:
        return [
            r
            for r in srv.model.received
            if r.type == "SET_POSITION_TARGET_LOCAL_NED" and r.src_system == BRIDGE_SYSID and r.t >= since
        ]


# --------------------------------------------------------------------------- connect


def test_no_heartbeat_is_a_clear_error_within_the_timeout():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        t0 = time.monotonic()
        with pytest.raises(LinkError, match="no autopilot HEARTBEAT within 1 s"):
            _link(s.getsockname()[1]).connect(1.0)
        assert time.monotonic() - t0 < 5


def test_a_vehicle_that_is_not_an_ardupilot_rover_is_refused():
    # A quadcopter's heartbeat, from a tiny listening peer: the link must say what it found.
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]

        def serve():
            c, _ = s.accept()
            mav = mavlink.MAVLink(None, 1, 1)
            hb = mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 1, 0, 3, 3
            )
            for _ in range(20):
                try:
                    c.sendall(hb.pack(mav))
                except OSError:
                    break
                time.sleep(0.1)
            c.close()

        th = threading.Thread(target=serve, daemon=True)
        th.start()
        with pytest.raises(LinkError, match="MAV_TYPE_QUADROTOR running MAV_AUTOPILOT_ARDUPILOTMEGA"):
            _link(port).connect(3)
        th.join(3)


def test_bridge_refuses_the_gcs_system_id():
    with pytest.raises(ValueError, match="255"):
        RoverLink("tcp:127.0.0.1:1", HOME, source_system=255)


# --------------------------------------------------------------------------- mode and arming


def test_arming_waits_through_refusals_then_succeeds_with_progress():
    with emulator(ekf_delay_s=1.5) as srv:
        lines: list[str] = []
        link = _link(srv.port).connect(5)
        link.request_streams(25)
        link.engage(timeout_s=10, retry_every_s=0.3, progress=lines.append)
        assert link.engaged and link.armed and link.mode == GUIDED
        with srv.lock:
            assert srv.model.armed and srv.model.mode == GUIDED
            arm_acks = [r for r in srv.model.received if r.type == "COMMAND_LONG" and r.fields["command"] == 400]
        link.close()
    refusals = [ln for ln in lines if "MAV_RESULT_FAILED" in ln and "PreArm: Need Position Estimate" in ln]
    assert refusals, lines  # it was refused at least once, with the autopilot's reason
    assert lines[-1].startswith("GUIDED and armed")
    assert arm_acks[0].outcome == f"ack {mavlink.MAV_RESULT_FAILED}" and arm_acks[-1].outcome == "ack 0"


def test_giving_up_on_arming_raises_with_ack_result_and_statustext():
    with emulator(ekf_delay_s=60.0) as srv:
        link = _link(srv.port).connect(5)
        with pytest.raises(CommandRefused) as ei:
            link.engage(timeout_s=1.0, retry_every_s=0.3)
        link.close()
    e = ei.value
    assert e.result == mavlink.MAV_RESULT_FAILED and "PreArm: Need Position Estimate" in e.reasons
    assert "arm refused: COMMAND_ACK MAV_RESULT_FAILED (PreArm: Need Position Estimate" in str(e)


def test_firmware_without_set_message_interval_gets_streams_by_request_data_stream():
    # A rover that answers MAV_CMD_SET_MESSAGE_INTERVAL with UNSUPPORTED (firmware older than the
    # command) still streams once asked the legacy way, and the refusal is reported.
    with emulator(message_interval=False) as srv:
        link = _link(srv.port).connect(5)
        refused = link.request_streams(25)
        assert [r.split(":")[0] for r in refused] == [
            "GLOBAL_POSITION_INT 25 Hz",
            "ATTITUDE 25 Hz",
            "LOCAL_POSITION_NED 25 Hz",
        ]
        assert all("MAV_RESULT_UNSUPPORTED" in r for r in refused)
        pose = link.wait_pose(5.0)
        with srv.lock:
            asked = [r.outcome for r in srv.model.received if r.type == "REQUEST_DATA_STREAM"]
            gpi_ms = srv.model._channel(0).intervals_ms[mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT]
        events = [e.text for e in link.events if e.kind == "streams"]
        link.close()
    assert pose is not None and asked == ["stream rate set", "stream rate set"]  # POSITION and EXTRA1
    assert gpi_ms == 40  # 25 Hz
    assert events and "REQUEST_DATA_STREAM (MAV_DATA_STREAM_POSITION, MAV_DATA_STREAM_EXTRA1)" in events[0]


def test_no_telemetry_after_asking_is_a_clear_error():
    # The rover acks the rates but its GLOBAL_POSITION_INT never arrives (here: turned off again
    # behind the bridge's back, as a GCS on the same link could do).
    with emulator() as srv:
        link = _link(srv.port).connect(5)
        link.request_streams(25)
        with srv.lock:
            srv.model._request_data_stream(mavlink.MAV_DATA_STREAM_ALL, 0, 0, 0)
        t0 = time.monotonic()
        with pytest.raises(LinkError, match=r"no position from the rover within 0.5 s of asking"):
            link.wait_pose(0.5)
        assert time.monotonic() - t0 < 3
        link.close()


# --------------------------------------------------------------------------- pose


def test_rover_driving_north_east_shows_up_at_the_right_enu_pose():
    # Heading 45 deg in NED (clockwise from north) is 45 deg in ENU (CCW from east): north-east.
    with emulator(yaw_ned_rad=math.pi / 4) as srv:
        link = _engaged(srv.port)
        streamer = VelocityStreamer(link, rate_hz=20).start()
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            streamer.set(1.0, 0.0)
            time.sleep(0.05)
        pose = link.pose()
        with srv.lock:
            truth = geo.geodetic_to_enu(srv.model.location(), HOME)
        streamer.stop()
        link.close()
    assert pose.x > 1.0 and pose.y > 1.0
    assert pose.x == pytest.approx(pose.y, abs=0.03)  # 1e-7 deg integer lat/lon: about 1 cm
    assert math.hypot(pose.x - truth.e, pose.y - truth.n) < 0.2  # within one telemetry period of driving
    assert pose.theta == pytest.approx(math.pi / 4, abs=1e-6)
    assert pose.v == pytest.approx(1.0, abs=1e-6) and pose.w == pytest.approx(0.0, abs=1e-9)


def test_turn_rate_sign_ccw_positive_in_enu():
    with emulator() as srv:
        link = _engaged(srv.port)
        streamer = VelocityStreamer(link, rate_hz=20).start()
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            streamer.set(0.5, 0.3)  # ENU: turning left
            time.sleep(0.05)
        pose = link.pose()
        with srv.lock:
            yaw_rate_ned = srv.model.yaw_rate_ned
        streamer.stop()
        link.close()
    assert yaw_rate_ned == pytest.approx(-0.3, abs=1e-6)  # NED: counter-clockwise is negative
    assert pose.w == pytest.approx(0.3, abs=1e-6) and pose.theta > math.pi / 2  # started facing north


def test_two_rovers_with_different_homes_share_one_frame():
    origin = HOME
    home_a = geo.enu_to_geodetic(geo.ENU(10.0, 0.0, 0.0), origin)
    home_b = geo.enu_to_geodetic(geo.ENU(-3.0, 20.0, 0.0), origin)
    with emulator(home_a, sysid=1) as a, emulator(home_b, sysid=2) as b:
        la = _link(a.port, origin).connect(5)
        lb = _link(b.port, origin).connect(5)
        la.request_streams(25)
        lb.request_streams(25)
        assert wait_for(lambda: la.pose() is not None and lb.pose() is not None, 5.0)
        pa, pb = la.pose(), lb.pose()
        la.close()
        lb.close()
    assert (pa.x, pa.y) == pytest.approx((10.0, 0.0), abs=0.02)
    assert (pb.x, pb.y) == pytest.approx((-3.0, 20.0), abs=0.02)


# --------------------------------------------------------------------------- commands


def test_velocity_commands_are_body_ned_0x05c7_at_the_streamer_rate():
    with emulator() as srv:
        link = _engaged(srv.port)
        with srv.lock:
            t0 = srv.model.t
        streamer = VelocityStreamer(link, rate_hz=20).start()
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            streamer.set(0.8, -0.25)
            time.sleep(0.05)
        streamer.stop(hold=False)
        link.close()
        rx = _targets_from_bridge(srv, t0)
    assert len(rx) > 10
    for r in rx:
        f = r.fields
        assert f["coordinate_frame"] == mavlink.MAV_FRAME_BODY_NED and f["type_mask"] == 0x05C7
        assert f["vx"] == pytest.approx(0.8) and f["vy"] == 0.0 and f["yaw_rate"] == pytest.approx(0.25)
        assert f["target_system"] == 1 and r.outcome == "accepted"
    gaps = sorted(b.t - a.t for a, b in itertools.pairwise(rx))
    assert gaps[len(gaps) // 2] <= 0.1  # median re-send period meets the >= 10 Hz requirement


def test_guided_timeout_stops_the_rover_when_targets_stop():
    with emulator() as srv:
        link = _engaged(srv.port)
        assert link.send_velocity(1.0, 0.0)
        assert wait_for(lambda: srv.model.speed_m_s == 1.0, 2.0)
        t_sent = time.monotonic()
        assert wait_for(lambda: srv.model.speed_m_s == 0.0, 6.0)
        waited = time.monotonic() - t_sent
        assert wait_for(lambda: any("target not received last 3secs" in t for t in link.statustexts()), 2.0)
        link.close()
    assert waited > 2.5  # it kept driving on the last target until the GUIDED timeout (3 s)


def test_stale_commands_command_zero_then_hold():
    with emulator() as srv:
        link = _engaged(srv.port)
        streamer = VelocityStreamer(link, rate_hz=20, stale_after_s=0.3).start()
        streamer.set(1.0, 0.0)  # and then nothing more
        assert wait_for(lambda: srv.model.mode == HOLD, 5.0)
        rx = _targets_from_bridge(srv)
        streamer.stop()
        link.close()
    assert rx[-1].fields["vx"] == 0.0 and rx[-1].fields["yaw_rate"] == 0.0
    assert [e.kind for e in link.events if e.kind in ("stale", "stopped")] == ["stale", "stopped"]


def test_stop_commands_zero_then_hold():
    with emulator() as srv:
        link = _engaged(srv.port)
        streamer = VelocityStreamer(link, rate_hz=20).start()
        streamer.set(1.0, 0.0)
        time.sleep(0.2)
        streamer.stop()
        with srv.lock:
            mode = srv.model.mode
        rx = _targets_from_bridge(srv)
        link.close()
    assert mode == HOLD and rx[-1].fields["vx"] == 0.0


def test_dropped_link_stops_the_robot_and_is_reported():
    with emulator() as srv:
        relay = TcpRelay(srv.port)
        link = _engaged(relay.port, heartbeat_timeout_s=1.0)
        streamer = VelocityStreamer(link, rate_hz=20).start()
        feeding = threading.Event()

        def feed():
            while not feeding.is_set():
                streamer.set(1.0, 0.0)
                time.sleep(0.05)

        th = threading.Thread(target=feed, daemon=True)
        th.start()
        assert wait_for(lambda: srv.model.speed_m_s == 1.0, 3.0)
        relay.cut = True  # the radio goes silent both ways
        assert wait_for(lambda: link.link_lost, 4.0)
        assert wait_for(lambda: srv.model.speed_m_s == 0.0, 6.0)  # the GUIDED timeout on the rover's side
        assert streamer.state == "stopped"
        relay.cut = False  # link back: the bridge repeats HOLD, it does not resume driving
        assert wait_for(lambda: srv.model.mode == HOLD, 5.0)
        feeding.set()
        th.join(2)
        streamer.stop()
        link.close()
        relay.close()
    kinds = [e.kind for e in link.events]
    assert "link_lost" in kinds and "link_restored" in kinds
    assert srv.model.speed_m_s == 0.0


def test_a_closed_connection_is_reopened_and_the_rover_found_as_the_bridge_left_it():
    # The TCP connection resets while driving: zero and HOLD cannot reach the rover, which stops on
    # its own GUIDED timeout; the link opens the URL again, asks for its streams again, and sends the
    # HOLD it owes.  Driving again is the bridge's call (GUIDED only if armed in that HOLD).
    with emulator() as srv:
        link = _engaged(srv.port, heartbeat_timeout_s=1.0)
        link.reopen_every_s = 0.3
        streamer = VelocityStreamer(link, rate_hz=20).start()
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            streamer.set(1.0, 0.0)
            time.sleep(0.05)
        assert srv.model.speed_m_s == 1.0
        srv.drop_clients()
        assert wait_for(lambda: link.link_lost, 3.0)
        assert wait_for(lambda: streamer.state == "stopped", 3.0)
        assert wait_for(lambda: link.reopened >= 1 and not link.link_lost, 5.0)
        assert wait_for(lambda: srv.model.mode == HOLD and srv.model.speed_m_s == 0.0, 5.0)
        t_back = time.monotonic()
        assert wait_for(lambda: (p := link.pose()) is not None and p.t > t_back, 3.0)  # streams flow again
        assert srv.model.armed
        link.resume()  # what the bridge does: GUIDED again, and engaged
        again = VelocityStreamer(link, rate_hz=20).start()
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            again.set(0.5, 0.0)
            time.sleep(0.05)
        driving = srv.model.speed_m_s
        again.stop()
        streamer.stop(hold=False)
        link.close()
    kinds = [e.kind for e in link.events]
    assert kinds.index("link_lost") < kinds.index("reconnected") < kinds.index("link_restored")
    assert driving == 0.5


def test_mode_change_by_a_gcs_is_reported_and_never_fought():
    with emulator() as srv:
        link = _engaged(srv.port)
        streamer = VelocityStreamer(link, rate_hz=20).start()
        stop = threading.Event()

        def feed():
            while not stop.is_set():
                streamer.set(0.5, 0.0)
                time.sleep(0.05)

        th = threading.Thread(target=feed, daemon=True)
        th.start()
        time.sleep(0.3)
        gcs = mavutil.mavlink_connection(
            f"tcp:127.0.0.1:{srv.port}", source_system=255, source_component=190, dialect="ardupilotmega"
        )
        gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=3)
        gcs.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, MANUAL, 0, 0, 0, 0, 0)
        assert wait_for(lambda: link.takeover, 3.0)
        with srv.lock:
            t_takeover = srv.model.t
        time.sleep(1.0)
        stop.set()
        th.join(2)
        streamer.stop()  # must not put it in HOLD: someone else has it
        with srv.lock:
            mode = srv.model.mode
        late = [r for r in _targets_from_bridge(srv, t_takeover + 0.2)]
        gcs.close()
        link.close()
    assert mode == MANUAL and late == []
    assert streamer.state == "stopped" and not link.engaged
    takeover = [e for e in link.events if e.kind == "takeover"]
    assert takeover and "GUIDED -> MANUAL" in takeover[0].text


def test_garbage_and_packets_from_other_systems_do_not_reach_the_link_state():
    with emulator() as srv:
        relay = TcpRelay(srv.port)
        link = _engaged(relay.port)
        mav = mavlink.MAVLink(None, 42, 1)  # another vehicle on the same radio, claiming MANUAL
        forged = mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 1, MANUAL, 4, 3
        )
        relay.inject_to_client(bytes(range(256)) + b"\x00\xffnoise\xfd\x03")
        relay.inject_to_server(b"\xfe\x10more noise" * 4)
        time.sleep(0.5)  # the rover's own traffic resynchronises the parser
        for _ in range(5):
            relay.inject_to_client(forged.pack(mav))
            time.sleep(0.05)
        assert wait_for(lambda: link.received_from_others > 0, 3.0)
        time.sleep(0.3)
        assert link.engaged and not link.takeover and link.mode == GUIDED
        assert link.send_velocity(0.2, 0.0)
        assert wait_for(lambda: srv.model.speed_m_s == pytest.approx(0.2), 3.0)
        link.close()
        relay.close()


# --------------------------------------------------------------------------- signing


def test_signing_on_both_ends_works():
    key = mavproto.signing_key_from_text("a shared passphrase")
    with emulator(signing_key=key) as srv:
        link = _engaged(srv.port, signing_key=key)
        assert link.send_velocity(0.3, 0.0)
        assert wait_for(lambda: srv.model.speed_m_s == pytest.approx(0.3), 3.0)
        link.close()


def test_an_unsigned_bridge_is_refused_by_a_signing_rover():
    key = mavproto.signing_key_from_text("a shared passphrase")
    with emulator(signing_key=key) as srv:
        link = _link(srv.port).connect(5)  # it hears the (signed) heartbeats, but gets no answers
        link.ack_timeout_s, link.command_retries = 0.5, 1
        with pytest.raises(CommandRefused, match="no COMMAND_ACK"):
            link.request_streams(25)
        link.close()
    assert srv.rejected_unsigned > 0


def test_a_signing_bridge_refuses_an_unsigned_rover():
    key = mavproto.signing_key_from_text("a shared passphrase")
    with emulator() as srv, pytest.raises(LinkError, match="signing"):
        _link(srv.port, signing_key=key).connect(1.5)


# --------------------------------------------------------------------------- emulator as a process


def test_link_drives_the_emulator_process(tmp_path):
    port = free_port()
    key_file = tmp_path / "key"
    key_file.write_text("ab" * 32)
    rec = tmp_path / "rx.jsonl"
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "fleet.rover_emulator",
            "--port",
            str(port),
            "--home",
            f"{HOME.lat_deg},{HOME.lon_deg},{HOME.alt_m}",
            "--heading",
            "90",
            "--ekf-delay",
            "1.0",
            "--signing-key-file",
            str(key_file),
            "--record",
            str(rec),
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    try:
        assert "signing=on" in p.stdout.readline()
        link = _link(port, signing_key=bytes.fromhex("ab" * 32)).connect(5)
        link.request_streams(25)
        link.engage(timeout_s=10, retry_every_s=0.3)
        streamer = VelocityStreamer(link, rate_hz=20).start()
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            streamer.set(1.0, 0.0)
            time.sleep(0.05)
        pose = link.pose()
        streamer.stop()
        link.close()
    finally:
        p.send_signal(signal.SIGINT)
        rc = p.wait(timeout=10)
    assert rc == 0
    assert pose.x > 0.5 and abs(pose.y) < 0.05 and pose.theta == pytest.approx(0.0, abs=1e-6)  # heading east
    lines = rec.read_text().splitlines()
    assert any('"SET_POSITION_TARGET_LOCAL_NED"' in ln and '"accepted"' in ln for ln in lines)


# =========================================================================== the pure pieces, without sockets
# Real pymavlink messages, packed by a sender and decoded by a parser as the reader thread gets them, and times
# passed in: the state machine, the pose conversion and the commander's ACK/re-send rules on their own.

ROVER = 1


def _rx(msg, sysid=ROVER, compid=1):
    """``msg`` as the link receives it: packed by system ``sysid`` / component ``compid``, then decoded."""
    return mavlink.MAVLink(None, BRIDGE_SYSID, 191).decode(bytearray(msg.pack(mavlink.MAVLink(None, sysid, compid))))


def _hb(mode, armed=True, sysid=ROVER, compid=1):
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    msg = mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, base, mode, 4, 3
    )
    return _rx(msg, sysid, compid)


def _ack(command, result, target_system=BRIDGE_SYSID):
    return _rx(mavlink.MAVLink_command_ack_message(command, result, 0, 0, target_system, 191))


def _text(text, severity=mavlink.MAV_SEVERITY_WARNING):
    return _rx(mavlink.MAVLink_statustext_message(severity, text.encode()))


def _state(**kw):
    from fleet.rover_state import LinkState

    s = LinkState("tcp:rover", BRIDGE_SYSID, heartbeat_timeout_s=2.0, **kw)
    assert s.bind(_hb(GUIDED), 0.0).events == []
    return s


def _kinds(r):
    return [e.kind for e in r.events]


@pytest.mark.unit
def test_state_a_lost_heartbeat_is_a_lost_link_and_the_next_restores_it():
    s = _state()
    assert s.check(1.9).events == [] and not s.link_lost
    r = s.check(2.1)
    assert _kinds(r) == ["link_lost"] and r.events[0].text == "tcp:rover: no HEARTBEAT for 2.0 s"
    assert r.events[0].t == 2.1 and s.link_lost
    assert s.check(3.0).events == []  # reported once
    r = s.on_message(_hb(GUIDED), 3.5)
    assert _kinds(r) == ["link_restored"] and not s.link_lost and s.last_heartbeat == 3.5
    assert not r.send_hold  # no HOLD was owed


@pytest.mark.unit
def test_state_a_closed_connection_is_a_lost_link_at_once():
    s = _state()
    r = s.check(0.1, closed=True)
    assert _kinds(r) == ["link_lost"] and "connection closed" in r.events[0].text


@pytest.mark.unit
def test_state_a_mode_change_by_someone_else_while_engaged_is_a_takeover():
    s = _state()
    s.expect_mode(GUIDED)
    s.engaged_by_us()
    r = s.on_message(_hb(MANUAL), 1.0)
    assert _kinds(r) == ["takeover"] and "GUIDED -> MANUAL by someone else" in r.events[0].text
    assert s.takeover and not s.engaged and s.mode == MANUAL
    assert not s.may_hold()  # never fight it: no HOLD


@pytest.mark.unit
def test_state_our_own_mode_change_is_not_a_takeover_even_with_a_stale_heartbeat_in_flight():
    s = _state()
    s.engaged_by_us()
    s.expect_mode(HOLD)
    s.mode_accepted(HOLD, 1.0)  # the ACK said HOLD
    assert s.on_message(_hb(GUIDED), 1.2).events == []  # sent before the change: ignored within the grace
    assert s.mode == HOLD and not s.takeover
    r = s.on_message(_hb(HOLD), 2.0)
    assert r.events == [] and s.mode == HOLD and s.engaged and not s.takeover


@pytest.mark.unit
def test_state_a_disarm_by_someone_else_is_a_takeover_and_a_mode_change_while_not_engaged_is_reported_only():
    s = _state()
    s.engaged_by_us()
    r = s.on_message(_hb(GUIDED, armed=False), 1.0)
    assert _kinds(r) == ["takeover"] and "disarmed" in r.events[0].text and s.takeover
    s2 = _state()
    r = s2.on_message(_hb(MANUAL), 1.0)
    assert _kinds(r) == ["mode"] and r.events[0].text == "mode GUIDED -> MANUAL" and not s2.takeover


@pytest.mark.unit
def test_state_other_systems_and_components_never_move_the_state():
    s = _state()
    s.engaged_by_us()
    assert s.on_message(_hb(MANUAL, sysid=42), 1.0).events == []
    assert s.on_message(_hb(MANUAL, compid=190), 1.0).events == []  # our vehicle's system, not its autopilot
    assert s.on_message(_ack(mavlink.MAV_CMD_DO_SET_MODE, 0, target_system=255), 1.0).events == []  # a GCS's ACK
    assert s.received_from_others == 1 and s.mode == GUIDED and s.engaged and s.last_heartbeat == 0.0
    assert s.ack_since(mavlink.MAV_CMD_DO_SET_MODE, 0.0) is None


@pytest.mark.unit
def test_state_acks_answer_only_commands_sent_before_them_and_statustexts_are_kept_with_times():
    s = _state()
    s.on_message(_ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_RESULT_FAILED), 1.0)
    assert s.ack_since(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) == mavlink.MAV_RESULT_FAILED
    assert s.ack_since(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.1) is None  # an older ACK, not this send's
    r = s.on_message(_text("PreArm: Need Position Estimate"), 2.0)
    assert _kinds(r) == ["statustext"] and r.events[0].text == "PreArm: Need Position Estimate"
    assert s.statustexts(2.0) == ["PreArm: Need Position Estimate"] and s.statustexts(2.1) == []


@pytest.mark.unit
def test_state_a_hold_sent_while_the_link_was_down_is_repeated_when_it_returns():
    s = _state()
    s.engaged_by_us()
    s.check(3.0)
    assert s.may_hold() and s.disengage_for_hold()  # lost: HOLD goes out without waiting, and is owed
    r = s.on_message(_hb(GUIDED), 4.0)
    assert _kinds(r) == ["link_restored"] and r.send_hold
    s.check(7.0)
    assert not s.on_message(_hb(GUIDED), 8.0).send_hold  # owed once


@pytest.mark.unit
def test_state_pose_messages_are_telemetry():
    s = _state()
    att = _rx(mavlink.MAVLink_attitude_message(1234, 0.0, 0.0, 0.5, 0.0, 0.0, 0.1))
    r = s.on_message(att, 1.0)
    assert r.telemetry and r.events == [] and s.telemetry.t_attitude == 1.0 and s.telemetry.boot_ms == 1234


@pytest.mark.unit
def test_pose_is_enu_about_the_origin_with_ned_heading_and_rates_converted():
    from fleet.rover_pose import Telemetry, enu_pose

    p_geo = geo.enu_to_geodetic(geo.ENU(3.0, 4.0, 0.0), HOME)
    lat, lon = geo.deg_to_degrees_e7(p_geo.lat_deg), geo.deg_to_degrees_e7(p_geo.lon_deg)
    yaw_ned = math.pi / 2  # facing east
    gpi = _rx(mavlink.MAVLink_global_position_int_message(100, lat, lon, round(HOME.alt_m * 1000), 0, 0, 150, 0, 9000))
    att = _rx(mavlink.MAVLink_attitude_message(120, 0.0, 0.0, yaw_ned, 0.0, 0.0, 0.2))
    tel = Telemetry().with_message(gpi, 1.0)
    assert tel is not None and enu_pose(tel, HOME) is None  # no heading yet
    tel = tel.with_message(att, 1.01)
    p = enu_pose(tel, HOME)
    assert (p.x, p.y) == pytest.approx((3.0, 4.0), abs=0.02)
    assert p.theta == pytest.approx(0.0, abs=1e-6) and p.w == pytest.approx(-0.2)  # NED clockwise -> ENU CCW (float32)
    assert p.v == pytest.approx(1.5)  # GLOBAL_POSITION_INT's 150 cm/s east, along an east heading
    assert (p.t, p.t_position, p.t_attitude, p.time_boot_ms) == (1.01, 1.0, 1.01, 120)
    lpn = _rx(mavlink.MAVLink_local_position_ned_message(130, 0.0, 0.0, 0.0, 0.0, -0.5, 0.0))
    assert enu_pose(tel.with_message(lpn, 1.02), HOME).v == pytest.approx(-0.5)  # LOCAL_POSITION_NED wins: reversing
    no_fix = _rx(mavlink.MAVLink_global_position_int_message(100, 0, 0, 0, 0, 0, 0, 0, 0))
    assert enu_pose(tel.with_message(no_fix, 1.03), HOME) is None  # 0, 0 until the EKF has a position


@pytest.mark.unit
def test_ack_retry_resends_with_rising_confirmation_then_gives_up():
    from fleet.rover_commander import AckRetry, Done, Send, Wait

    r = AckRetry(mavlink.MAV_CMD_DO_SET_MODE, timeout_s=1.0, retries=2)
    assert r.step(10.0, None) == Send(0)
    assert r.step(10.5, None) == Wait(11.0)
    assert r.step(10.9, (0, 9.0)) == Wait(11.0)  # an ACK from before the send answers an earlier command
    assert r.step(11.0, None) == Send(1)
    assert r.step(12.0, None) == Send(2)
    assert r.step(12.5, None) == Wait(13.0)
    assert r.step(13.0, None) == Done(None)


@pytest.mark.unit
def test_ack_retry_takes_the_first_ack_after_a_send():
    from fleet.rover_commander import AckRetry, Done, Send

    r = AckRetry(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, timeout_s=1.0, retries=3)
    assert r.step(0.0, None) == Send(0)
    assert r.step(1.0, None) == Send(1)
    assert r.step(1.2, (mavlink.MAV_RESULT_FAILED, 1.1)) == Done(mavlink.MAV_RESULT_FAILED)


class _Autopilot:
    """A scripted peer for ``Commander``: answers what it is sent straight into the ``LinkState``, dropping the
    first ``lose`` commands (a lossy radio); ``refuse_arm`` answers arming with a reason and FAILED."""

    def __init__(self, state, lose=0, refuse_arm=False):
        self.state, self.lose, self.refuse_arm = state, lose, refuse_arm
        self.sent = []

    def send(self, msg):
        self.sent.append(msg)
        if msg.get_type() != "COMMAND_LONG":
            return
        if self.lose > 0:
            self.lose -= 1
            return
        now = time.monotonic()
        result = mavlink.MAV_RESULT_ACCEPTED
        if msg.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and self.refuse_arm:
            self.state.on_message(_text("PreArm: Need Position Estimate"), now)
            result = mavlink.MAV_RESULT_FAILED
        self.state.on_message(_ack(msg.command, result), now)


def _commander(**kw):
    from fleet.rover_commander import Commander

    state = _state()
    ap = _Autopilot(state, **kw)
    reports = []
    c = Commander(state, threading.Condition(), ap.send, time.monotonic, lambda s: None, lambda k, t: reports.append(k))
    c.ack_timeout_s = 0.02  # real waits, kept short
    return c, state, ap, reports


@pytest.mark.unit
def test_commander_resends_a_lost_command_and_takes_the_ack_as_the_new_mode():
    c, state, ap, _ = _commander(lose=2)
    state.mode = MANUAL
    c.set_mode(HOLD)
    assert [m.confirmation for m in ap.sent] == [0, 1, 2] and state.mode == HOLD and state.expected_mode == HOLD
    assert all(m.command == mavlink.MAV_CMD_DO_SET_MODE and m.param2 == HOLD for m in ap.sent)


@pytest.mark.unit
def test_commander_with_no_ack_at_all_raises_no_command_ack():
    c, _, ap, _ = _commander(lose=100)
    c.command_retries = 1
    with pytest.raises(CommandRefused, match="mode HOLD refused: no COMMAND_ACK"):
        c.set_mode(HOLD)
    assert len(ap.sent) == 2


@pytest.mark.unit
def test_commander_engage_reports_the_refusal_reason_then_gives_up():
    c, state, _, _ = _commander(refuse_arm=True)
    state.armed = False
    lines = []
    with pytest.raises(CommandRefused) as ei:
        c.engage(timeout_s=0.0, retry_every_s=1.0, progress=lines.append)
    assert ei.value.result == mavlink.MAV_RESULT_FAILED and ei.value.reasons == ["PreArm: Need Position Estimate"]
    assert len(lines) == 1 and "PreArm: Need Position Estimate" in lines[0] and not state.engaged


@pytest.mark.unit
def test_commander_sends_targets_only_while_engaged_and_stops_with_zero_then_hold():
    c, state, ap, reports = _commander()
    assert not c.send_velocity(1.0, 0.5) and ap.sent == []
    state.armed = False
    c.engage(timeout_s=1.0, retry_every_s=1.0, progress=None)  # GUIDED already: arm only
    assert state.engaged and [m.command for m in ap.sent] == [mavlink.MAV_CMD_COMPONENT_ARM_DISARM]
    assert c.send_velocity(1.0, 0.5)
    t = ap.sent[-1]
    assert t.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and (t.vx, t.yaw_rate) == (1.0, -0.5)  # ENU -> NED
    c.stop_and_hold("test")
    zero, hold = ap.sent[-2:]
    assert (zero.vx, zero.yaw_rate) == (0.0, 0.0) and hold.param2 == HOLD
    assert state.mode == HOLD and not state.engaged and reports == ["stopped"]
    c.stop_and_hold("again")  # not engaged: nothing
    assert reports == ["stopped"] and not c.send_velocity(1.0, 0.0)


@pytest.mark.unit
def test_commander_after_a_takeover_sends_nothing_not_even_hold():
    c, state, ap, reports = _commander()
    c.engage(timeout_s=1.0, retry_every_s=1.0, progress=None)
    n = len(ap.sent)
    state.on_message(_hb(MANUAL), 5.0)
    c.stop_and_hold("bridge stopping")
    assert len(ap.sent) == n and reports == [] and state.takeover


@pytest.mark.unit
def test_streamer_step_rules():
    from fleet.rover_commander import streamer_step

    assert streamer_step(1.0, 0.8, 0.5, takeover=False, link_lost=False) == "send"
    assert streamer_step(1.4, 0.8, 0.5, takeover=False, link_lost=False) == "stale"
    assert streamer_step(1.0, 0.8, 0.5, takeover=False, link_lost=True) == "link_lost"
    assert streamer_step(1.4, 0.8, 0.5, takeover=True, link_lost=True) == "stand_down"  # never fight: no HOLD


# --------------------------------------------------------------------------- the bridge's drive rules


def _snap(mode=HOLD, armed=True, link_lost=False, takeover=False, engaged=False):
    from fleet.mavlink_link import LinkSnapshot

    return LinkSnapshot(mode, armed, link_lost, takeover, engaged)


@pytest.mark.unit
def test_bridge_resumes_only_a_rover_armed_in_the_hold_it_left():
    from fleet.agents.mavlink_bridge import resume_verdict, stand_down_text

    assert resume_verdict(_snap()) == "guided"
    assert resume_verdict(_snap(link_lost=True)) == "wait"
    assert resume_verdict(_snap(takeover=True)) == "wait"
    assert resume_verdict(_snap(mode=MANUAL)) == "stand_down"
    assert resume_verdict(_snap(armed=False)) == "stand_down"
    assert "in HOLD, disarmed since the bridge stopped it" in stand_down_text(_snap(armed=False))


@pytest.mark.unit
def test_bridge_drive_rules_halt_once_resume_at_most_every_reengage_period_and_resend():
    from fleet.agents.mavlink_bridge import DriveRules

    r = DriveRules(send_period_s=0.1, reengage_every_s=2.0, cmd_timeout_s=0.5)
    assert r.plan(0.0, have_cmd=True, run_stopped=False, streamer_state="idle") == "set"
    assert r.plan(0.05, have_cmd=False, run_stopped=False, streamer_state="streaming") == "none"
    assert r.plan(0.1, have_cmd=False, run_stopped=False, streamer_state="streaming") == "tick"
    assert r.plan(1.0, have_cmd=True, run_stopped=False, streamer_state="stopped") == "resume"
    assert r.plan(2.9, have_cmd=True, run_stopped=False, streamer_state="stopped") == "set"  # too soon again
    assert r.plan(3.0, have_cmd=True, run_stopped=False, streamer_state="stopped") == "resume"
    assert r.plan(3.1, have_cmd=True, run_stopped=True, streamer_state="streaming") == "halt"
    assert r.plan(3.2, have_cmd=True, run_stopped=True, streamer_state="stopped") == "none"  # halted for good


@pytest.mark.unit
def test_bridge_status_follows_the_streamer():
    from fleet.agents.mavlink_bridge import DriveRules

    r = DriveRules(send_period_s=0.05, cmd_timeout_s=0.5)
    assert r.after("streaming", "stopped", _snap(), "ok").state == "stale"
    assert r.after("streaming", "stopped", _snap(link_lost=True), "ok").state == "link_lost"
    assert r.after("idle", "streaming", _snap(), "idle").state == "ok"
    assert r.after("streaming", "streaming", _snap(), "ok") is None
    assert r.after("streaming", "streaming", _snap(takeover=True), "takeover") is None
    assert r.after("streaming", "standing_down", _snap(takeover=True), "ok").state == "takeover"
    r.halted = True
    assert r.after("streaming", "stopped", _snap(), "stopped") is None  # the run's stop order said why


@pytest.mark.unit
def test_bridge_pose_gate_publishes_once_per_telemetry_cycle():
    from fleet.agents.mavlink_bridge import PoseGate
    from fleet.rover_pose import RoverPose

    def pose(t_pos, t_att):
        return RoverPose(max(t_pos, t_att), 0.0, 0.0, 0.0, 0.0, 0.0, 0, t_pos, t_att)

    g = PoseGate(wait_s=0.06)
    assert not g.offer(None)
    assert g.offer(pose(1.0, 1.0))
    assert not g.offer(pose(1.0, 1.04))  # no new position
    assert not g.offer(pose(1.04, 1.0))  # a new position, the attitude not yet
    assert g.offer(pose(1.04, 1.04))
    assert g.offer(pose(1.1, 1.04))  # attitude stopped: a position alone once wait_s has passed


@pytest.mark.unit
def test_bridge_command_intake_keeps_the_newest_clipped_command_and_drops_bad_ones():
    from fleet import messages
    from fleet.agents.mavlink_bridge import CommandIntake

    c = CommandIntake(v_max_m_s=2.0, w_max_rad_s=1.0)
    cmds = [
        (10.0, messages.encode_cmd(1.0, 0.0, 9_000_000_000, 9_900_000_000)),
        (10.1, b"{not json"),
        (10.2, messages.encode_cmd(3.0, -2.0, 10_000_000_000, 9_900_000_000)),  # answers the same leader pose
    ]
    assert c.take(cmds) == (2.0, -1.0)
    assert c.bad == 1 and c.latencies_ms == pytest.approx([100.0])
    assert c.take([]) is None
