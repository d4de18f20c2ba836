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
