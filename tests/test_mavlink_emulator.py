"""The rover emulator: ArduPilot Rover's rules as pure functions and a model, then over real TCP.

The rules cited are ArduPilot's (Rover/GCS_MAVLink_Rover.cpp handle_set_position_target_local_ned,
Rover/mode_guided.cpp, GCS_Common.cpp set_message_interval / arm / set mode).
"""

import itertools
import math
import os
import signal
import subprocess
import sys
import time

import pytest
from mav_helpers import HOME, emulator, free_port, wait_for
from pymavlink import mavutil

from conftest import ROOT
from fleet import geo, mavproto
from fleet.mavemu import RoverModel, RoverParams
from fleet.mavproto import GUIDED, HOLD, Ignored, mavlink

BODY = mavlink.MAV_FRAME_BODY_NED


def _target(frame=BODY, mask=0x05C7, vx=1.0, vy=0.0, yaw=0.0, yaw_rate=0.0, guided=True, origin=True):
    return mavproto.interpret_position_target(
        frame, mask, vx, vy, yaw, yaw_rate, in_guided=guided, have_ekf_origin=origin, speed_max_m_s=2.0, yaw_ned_rad=0.3
    )


# --------------------------------------------------------------------------- rules (pure)


def test_0x05c7_body_ned_is_speed_and_turn_rate_with_sign_from_vx():
    assert _target(vx=1.5, yaw_rate=0.2) == mavproto.GuidedTarget("turn_rate_and_speed", 1.5, 0.2)
    assert _target(vx=-0.7, yaw_rate=-0.1) == mavproto.GuidedTarget("turn_rate_and_speed", -0.7, -0.1)


def test_speed_is_clipped_to_wp_speed():
    assert _target(vx=5.0).speed_m_s == 2.0
    assert _target(vx=-5.0).speed_m_s == -2.0


@pytest.mark.parametrize(
    ("kwargs", "reason"),
    [
        ({"guided": False}, "not in GUIDED"),
        ({"origin": False}, "no EKF origin"),
        ({"frame": mavlink.MAV_FRAME_GLOBAL}, "unsupported frame"),
        ({"frame": mavlink.MAV_FRAME_LOCAL_ENU}, "unsupported frame"),
        ({"mask": 0x05C7 & ~mavproto.ACC_IGNORE}, "acceleration not masked"),
    ],
)
def test_targets_are_ignored_as_ardupilot_ignores_them(kwargs, reason):
    r = _target(**kwargs)
    assert isinstance(r, Ignored) and r.reason.startswith(reason)


def test_each_type_mask_is_consumed_by_the_branch_rover_takes():
    # GCS_MAVLink_Rover.cpp: one branch per combination; velocity with both yaw and yaw rate has none.
    pos, vel, yaw, rate = mavproto.POS_IGNORE, mavproto.VEL_IGNORE, mavproto.YAW_IGNORE, mavproto.YAW_RATE_IGNORE
    acc = mavproto.ACC_IGNORE
    assert _target(mask=acc | yaw | rate | pos).kind == "heading_and_speed"  # velocity alone
    assert _target(mask=acc | rate | pos).kind == "heading_and_speed"  # velocity and heading
    assert _target(mask=acc | yaw | pos).kind == "turn_rate_and_speed"  # 0x05C7
    assert _target(mask=acc | vel | rate | pos).kind == "heading_and_speed"  # heading alone
    assert _target(mask=acc | vel | yaw | pos, vx=0.0).kind == "turn_rate_and_speed"  # turn rate alone
    assert _target(mask=acc | vel | yaw | rate).kind == "position"
    both = _target(mask=acc | pos)  # velocity, yaw and yaw rate all given
    assert isinstance(both, Ignored) and both.reason == "nothing to use in type_mask"


def test_unmasked_acceleration_says_why():
    r = _target(mask=0x0007 | mavproto.YAW_IGNORE)
    assert r.statustext == "Ignoring SET_POSITION_TARGET_LOCAL_NED; set ACC_IGNORE in mask"


def test_set_message_interval_semantics():
    assert mavproto.interval_ms_from_request(50_000, 250) == 50
    assert mavproto.interval_ms_from_request(0, 250) == 250  # 0: default rate
    assert mavproto.interval_ms_from_request(-1, 250) == 0  # -1: stop
    assert mavproto.interval_ms_from_request(500, 250) == 1  # sub-ms not squashed to "stop"
    assert mavproto.interval_ms_from_request(1e8, 250) == 60_000


# --------------------------------------------------------------------------- model (no sockets)


def _cmd(model, command, *p, src=42):
    p = [float(x) for x in p] + [0.0] * (7 - len(p))
    m = mavlink.MAVLink_command_long_message(model.sysid, 1, command, 0, *p)
    m._header = mavlink.MAVLink_header(m.id, srcSystem=src, srcComponent=191)
    return model.handle(m)


def _ack_result(out):
    acks = [o.msg for o in out if o.msg.get_type() == "COMMAND_ACK"]
    assert len(acks) == 1
    return acks[0].result


def _texts(out):
    return [mavproto.statustext_str(o.msg) for o in out if o.msg.get_type() == "STATUSTEXT"]


def _velocity(model, v, yaw_rate_ned, mask=0x05C7, frame=BODY):
    m = mavlink.MAVLink_set_position_target_local_ned_message(
        0, model.sysid, 1, frame, mask, 0, 0, 0, v, 0, 0, 0, 0, 0, 0, yaw_rate_ned
    )
    m._header = mavlink.MAVLink_header(m.id, srcSystem=42, srcComponent=191)
    return model.handle(m)


def _armed_guided(**kw):
    m = RoverModel(HOME, ekf_delay_s=1.0, **kw)
    m.step(1.0)
    assert _ack_result(_cmd(m, mavlink.MAV_CMD_DO_SET_MODE, 1, GUIDED)) == mavlink.MAV_RESULT_ACCEPTED
    assert _ack_result(_cmd(m, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == mavlink.MAV_RESULT_ACCEPTED
    return m


def test_arming_is_refused_until_the_ekf_is_ready_with_a_prearm_reason():
    m = RoverModel(HOME, ekf_delay_s=2.0)
    assert _ack_result(_cmd(m, mavlink.MAV_CMD_DO_SET_MODE, 1, GUIDED)) == mavlink.MAV_RESULT_ACCEPTED  # disarmed: ok
    out = _cmd(m, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert _ack_result(out) == mavlink.MAV_RESULT_FAILED
    assert _texts(out) == ["PreArm: Need Position Estimate"]
    assert out[0].msg.get_type() == "STATUSTEXT"  # the reason precedes the ACK
    m.step(2.0)
    out = _cmd(m, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert _ack_result(out) == mavlink.MAV_RESULT_ACCEPTED and m.armed
    assert m.base_mode() & mavlink.MAV_MODE_FLAG_SAFETY_ARMED


def test_with_sitls_texts_the_refusals_are_real_sitls_in_turn():
    from fleet.mavemu import SITL_ARM_TEXTS

    m = RoverModel(HOME, ekf_delay_s=5.0)
    m.arm_texts = SITL_ARM_TEXTS
    seen = []
    for _ in range(5):
        out = _cmd(m, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert _ack_result(out) == mavlink.MAV_RESULT_FAILED
        seen += _texts(out)
        m.step(1.0)
    assert seen == list(SITL_ARM_TEXTS)  # what Rover 4.7.0-dev SITL said while it started, in that order
    assert _ack_result(_cmd(m, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == mavlink.MAV_RESULT_ACCEPTED


def test_armed_rover_cannot_enter_guided_without_ekf():
    m = RoverModel(HOME, ekf_delay_s=1.0)
    m.armed = True  # e.g. armed in MANUAL by the pilot, EKF lost
    out = _cmd(m, mavlink.MAV_CMD_DO_SET_MODE, 1, GUIDED)
    assert _ack_result(out) == mavlink.MAV_RESULT_FAILED and _texts(out) == ["Flight mode change failed"]


def test_mode_needs_custom_mode_flag_and_a_known_number():
    m = RoverModel(HOME)
    assert _ack_result(_cmd(m, mavlink.MAV_CMD_DO_SET_MODE, 0, GUIDED)) == mavlink.MAV_RESULT_DENIED
    assert _ack_result(_cmd(m, mavlink.MAV_CMD_DO_SET_MODE, 1, 2)) == mavlink.MAV_RESULT_FAILED  # no mode 2
    assert _ack_result(_cmd(m, 12345)) == mavlink.MAV_RESULT_UNSUPPORTED


def test_guided_timeout_stops_the_rover_3_s_after_the_last_target():
    m = _armed_guided()
    _velocity(m, 1.0, 0.0)
    m.step(0.1)
    assert m.speed_m_s == 1.0
    out = []
    for _ in range(31):  # 3.1 s more without a target
        out += m.step(0.1)
    assert m.speed_m_s == 0.0 and m.target is None
    assert "target not received last 3secs, stopping" in _texts(out)


def test_speed_and_turn_rate_limits():
    m = _armed_guided(params=RoverParams(WP_SPEED=1.5, ATC_STR_RAT_MAX=90.0))
    _velocity(m, 4.0, 10.0)
    m.step(0.01)
    assert m.speed_m_s == 1.5
    assert abs(m.yaw_rate_ned - math.radians(90.0)) < 1e-12


def test_skid_steer_turns_in_place_and_drives_arcs():
    m = _armed_guided()
    _velocity(m, 0.0, 0.5)  # NED yaw rate +0.5: clockwise seen from above
    for _ in range(10):
        m.step(0.1)
    assert abs(m.yaw_ned - 0.5) < 1e-9 and abs(m.north_m) < 1e-12 and abs(m.east_m) < 1e-12


def test_ackermann_rover_cannot_turn_without_speed():
    m = _armed_guided(ackermann=True, params=RoverParams(TURN_RADIUS=2.0))
    _velocity(m, 0.0, 0.5)
    m.step(0.1)
    assert m.yaw_rate_ned == 0.0
    _velocity(m, 1.0, 0.9)
    m.step(0.1)
    assert m.yaw_rate_ned == pytest.approx(0.5)  # |v| / TURN_RADIUS


def test_targets_ignored_outside_guided_and_with_wrong_frame():
    m = RoverModel(HOME, ekf_delay_s=0.0)
    m.step(0.1)
    _cmd(m, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    _velocity(m, 1.0, 0.0)  # MANUAL
    assert m.received[-1].outcome == "ignored: not in GUIDED"
    _cmd(m, mavlink.MAV_CMD_DO_SET_MODE, 1, GUIDED)
    _velocity(m, 1.0, 0.0, frame=mavlink.MAV_FRAME_GLOBAL_INT)
    assert m.received[-1].outcome.startswith("ignored: unsupported frame")
    m.step(0.5)
    assert m.speed_m_s == 0.0


def test_messages_for_other_systems_are_ignored():
    m = RoverModel(HOME, ekf_delay_s=0.0)
    msg = mavlink.MAVLink_command_long_message(7, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, HOLD, 0, 0, 0, 0, 0)
    msg._header = mavlink.MAVLink_header(msg.id, srcSystem=42, srcComponent=191)
    assert m.handle(msg) == [] and m.mode != HOLD


# --------------------------------------------------------------------------- over TCP


def _client(port, sysid=42, key=None):
    c = mavutil.mavlink_connection(
        f"tcp:127.0.0.1:{port}", source_system=sysid, source_component=191, dialect="ardupilotmega"
    )
    if key is not None:
        c.setup_signing(key, sign_outgoing=True)
    return c


def _ack(c, command, timeout=2.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = c.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
        if m is not None and m.command == command:
            return m
    return None


@pytest.mark.system
def test_heartbeat_identifies_an_ardupilot_rover():
    with emulator() as srv:
        c = _client(srv.port)
        hb = c.recv_match(type="HEARTBEAT", blocking=True, timeout=3)
        c.close()
    assert hb.type == mavlink.MAV_TYPE_GROUND_ROVER and hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and hb.custom_mode == 0


@pytest.mark.system
def test_requested_rate_is_honoured_over_tcp():
    with emulator() as srv:
        c = _client(srv.port)
        c.recv_match(type="HEARTBEAT", blocking=True, timeout=3)
        c.mav.command_long_send(
            1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 30, 40_000, 0, 0, 0, 0, 0
        )  # ATTITUDE 25 Hz
        assert _ack(c, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL).result == mavlink.MAV_RESULT_ACCEPTED
        stamps = []
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            m = c.recv_match(type="ATTITUDE", blocking=True, timeout=0.2)
            if m is not None:
                stamps.append(m.time_boot_ms)
        c.close()
    gaps = sorted(b - a for a, b in itertools.pairwise(stamps))
    assert len(gaps) > 5 and gaps[len(gaps) // 2] == pytest.approx(40, abs=25)  # median gap in autopilot ms


@pytest.mark.system
def test_set_mode_message_is_acked_as_command_11():
    with emulator() as srv:
        c = _client(srv.port)
        c.recv_match(type="HEARTBEAT", blocking=True, timeout=3)
        c.mav.set_mode_send(1, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, HOLD)
        ack = _ack(c, mavlink.MAVLINK_MSG_ID_SET_MODE)
        c.close()
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED and srv.model.mode == HOLD


@pytest.mark.system
def test_garbage_bytes_and_other_system_ids_are_ignored_over_tcp():
    with emulator() as srv:
        c = _client(srv.port)
        c.recv_match(type="HEARTBEAT", blocking=True, timeout=3)
        # Noise with fake start bytes: a bogus length swallows what follows until the parser resyncs,
        # as in ArduPilot's C parser, so the command is repeated the way a bridge retries it.
        c.write(bytes(range(256)) + b"\xfd\x09garbage\xfe\x01\x02")
        ack = None
        for _ in range(20):
            c.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, GUIDED, 0, 0, 0, 0, 0)
            ack = _ack(c, mavlink.MAV_CMD_DO_SET_MODE, timeout=0.2)
            if ack is not None:
                break
        assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED
        for _ in range(3):
            c.mav.command_long_send(9, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, HOLD, 0, 0, 0, 0, 0)  # for sysid 9
        assert _ack(c, mavlink.MAV_CMD_DO_SET_MODE, timeout=1.0) is None
        c.close()
        with srv.lock:
            assert srv.model.mode == GUIDED
            assert any(r.outcome == "ignored: addressed to another system" for r in srv.model.received)


@pytest.mark.system
def test_signing_answers_signed_peers_and_refuses_unsigned_ones():
    key = mavproto.signing_key_from_text("formation test key")
    with emulator(signing_key=key) as srv:
        bad = _client(srv.port, sysid=43)
        bad.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, HOLD, 0, 0, 0, 0, 0)
        assert _ack(bad, mavlink.MAV_CMD_DO_SET_MODE, timeout=1.0) is None
        good = _client(srv.port, sysid=42, key=key)
        hb = good.recv_match(type="HEARTBEAT", blocking=True, timeout=3)
        assert hb is not None and hb._signed
        good.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, GUIDED, 0, 0, 0, 0, 0)
        ack = _ack(good, mavlink.MAV_CMD_DO_SET_MODE)
        bad.close()
        good.close()
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED and ack._signed
        assert srv.rejected_unsigned >= 1 and srv.model.mode == GUIDED


@pytest.mark.system
def test_command_line_emulator_runs_as_a_process_and_exits_cleanly_on_sigint(tmp_path):
    port = free_port()
    rec = tmp_path / "rx.jsonl"
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "fleet.rover_emulator",
            "--port",
            str(port),
            "--home",
            "47.4,8.5,400",
            "--ekf-delay",
            "0.2",
            "--sysid",
            "3",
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
        assert p.stdout.readline().startswith(f"listening tcp:127.0.0.1:{port} sysid=3")
        c = _client(port)
        hb = c.recv_match(type="HEARTBEAT", blocking=True, timeout=3)
        assert hb.get_srcSystem() == 3
        c.mav.command_long_send(3, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, GUIDED, 0, 0, 0, 0, 0)
        assert _ack(c, mavlink.MAV_CMD_DO_SET_MODE).result == mavlink.MAV_RESULT_ACCEPTED
        c.close()
        assert wait_for(lambda: rec.exists() and "COMMAND_LONG" in rec.read_text(), 3.0)
    finally:
        p.send_signal(signal.SIGINT)
        rc = p.wait(timeout=10)
    assert rc == 0


def test_location_follows_the_kinematics():
    m = _armed_guided(initial_yaw_ned_rad=math.pi / 4)
    _velocity(m, 1.0, 0.0)
    for _ in range(20):
        m.step(0.1)
    p = geo.geodetic_to_enu(m.location(), HOME)
    assert p.e == pytest.approx(2 / math.sqrt(2), abs=1e-6) and p.n == pytest.approx(2 / math.sqrt(2), abs=1e-6)
