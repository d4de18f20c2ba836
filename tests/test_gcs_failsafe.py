"""Rover's GCS failsafe as the emulator has it, and the bridge's reading of the parameters (in-process).

The rule is ArduPilot's (Rover/Rover.cpp gcs_failsafe_check, Rover/failsafe.cpp failsafe_trigger,
GCS_Common.cpp handle_heartbeat; docs/sitl.md quotes them): no heartbeat from SYSID_MYGCS for
FS_GCS_TIMEOUT is the condition, FS_ACTION runs once it has lasted more than FS_TIMEOUT.  Time here is
the model's own, stepped by the test, so the instants are exact.
"""

from __future__ import annotations

import pytest

from fleet import gcs_failsafe, geo
from fleet.gcs_failsafe import GcsFailsafe, problems, wanted
from fleet.mavemu import RoverModel
from fleet.mavproto import GUIDED, HOLD, MANUAL, ROVER_MODES, mavlink

BRIDGE = 245
DT = 0.01  # [s] model step


def _decoded(msg, src_system: int = BRIDGE, src_component: int = 191):
    """``msg`` as the emulator receives it: packed by a sender with these ids and parsed back."""
    return mavlink.MAVLink(None).parse_char(
        msg.pack(mavlink.MAVLink(None, srcSystem=src_system, srcComponent=src_component))
    )


def _heartbeat(src_system: int = BRIDGE):
    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, 8, 0, 0, mavlink.MAV_STATE_ACTIVE, 3)
    return _decoded(hb, src_system)


def _param_set(name: str, value: float):
    return _decoded(mavlink.MAVLink_param_set_message(1, 1, name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32))


def _driving_rover(**params: float) -> RoverModel:
    """Armed in GUIDED at 1 m/s, parameters set over PARAM_SET as the bridge sets them."""
    m = RoverModel(geo.Geodetic(47.0, 8.0, 400.0), ekf_delay_s=0.0)
    m.step(DT)
    for name, value in params.items():
        m.handle(_param_set(name, value))
    m.set_mode(GUIDED)
    m.armed = True
    target = mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mavlink.MAV_FRAME_BODY_NED, 0x05C7, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0, 0
    )
    assert m.handle(_decoded(target)) == [] and m.received[-1].outcome == "accepted"
    return m


def _run(m: RoverModel, seconds: float, heartbeat_from: int | None = None) -> list[tuple[float, str]]:
    """Step ``seconds``; a heartbeat every 1 s from ``heartbeat_from``; returns (t, STATUSTEXT) sent."""
    texts = []
    next_hb = m.t
    for _ in range(round(seconds / DT)):
        if heartbeat_from is not None and m.t >= next_hb:
            m.handle(_heartbeat(heartbeat_from))
            next_hb += 1.0
        for o in m.step(DT):
            texts.append((m.t, o.msg.text))
    return texts


FS_ON = {"SYSID_MYGCS": BRIDGE, "FS_GCS_ENABLE": 1, "FS_GCS_TIMEOUT": 2.0}


def test_rover_defaults_are_rovers_own():
    p = RoverModel(geo.Geodetic(0.0, 0.0, 0.0)).fs_params
    assert (p.SYSID_MYGCS, p.FS_GCS_ENABLE, p.FS_ACTION, p.FS_TIMEOUT, p.FS_GCS_TIMEOUT) == (255, 0, 2, 1.5, 5.0)


def test_parameters_are_set_and_read_back_over_the_parameter_protocol():
    m = RoverModel(geo.Geodetic(0.0, 0.0, 0.0))
    out = m.handle(_param_set("FS_GCS_ENABLE", 1.0), channel=0)
    # a set parameter is announced on every link (channel None), with its own type
    assert len(out) == 1 and out[0].channel is None
    v = out[0].msg
    assert (v.param_id, v.param_value, v.param_type) == ("FS_GCS_ENABLE", 1.0, mavlink.MAV_PARAM_TYPE_INT8)
    read = mavlink.MAVLink_param_request_read_message(1, 1, b"SYSID_MYGCS", -1)
    out = m.handle(_decoded(read), channel=3)
    assert len(out) == 1 and out[0].channel == 3 and out[0].msg.param_value == 255.0
    unknown = mavlink.MAVLink_param_request_read_message(1, 1, b"NO_SUCH_PARAM", -1)
    assert m.handle(_decoded(unknown)) == []  # no answer, as for a name the firmware does not have
    m.handle(_param_set("SYSID_MYGCS", 245.4))
    assert m.fs_params.SYSID_MYGCS == 245  # an integer parameter is rounded


def test_newer_firmware_names_the_gcs_id_mav_gcs_sysid():
    m = RoverModel(geo.Geodetic(0.0, 0.0, 0.0))
    m.gcs_sysid_param = "MAV_GCS_SYSID"
    assert m.param_get("SYSID_MYGCS") is None
    assert m.handle(_param_set("MAV_GCS_SYSID", 245.0))[0].msg.param_id == "MAV_GCS_SYSID"
    assert m.fs_params.SYSID_MYGCS == 245


def test_silent_gcs_puts_a_driving_rover_in_hold_after_fs_gcs_timeout_plus_fs_timeout():
    m = _driving_rover(**FS_ON)
    _run(m, 3.0, heartbeat_from=BRIDGE)  # the bridge alive (its targets stop counting after 3 s: GUIDED timeout)
    last_hb = m.gcs_failsafe.last_seen
    assert m.mode == GUIDED and last_hb is not None
    texts = _run(m, 6.0)
    fired = [t for t, text in texts if text == "GCS Failsafe"]
    assert len(fired) == 1 and m.mode == HOLD and m.armed and m.speed_m_s == 0.0
    # the condition starts FS_GCS_TIMEOUT after the last heartbeat, the action more than FS_TIMEOUT later
    assert 2.0 + 1.5 < fired[0] - last_hb <= 2.0 + 1.5 + 2 * DT
    rec = [r for r in m.received if r.type == "GCS_FAILSAFE"]
    assert rec and rec[0].outcome == "GCS Failsafe: GUIDED -> HOLD" and rec[0].fields["last_seen_t"] == last_hb


def test_heartbeats_of_another_system_do_not_count_as_the_gcs():
    m = _driving_rover(**FS_ON)
    _run(m, 1.0, heartbeat_from=BRIDGE)
    texts = _run(m, 6.0, heartbeat_from=250)  # an observer (not SYSID_MYGCS) keeps talking
    assert "GCS Failsafe" in [t for _, t in texts] and m.mode == HOLD


def test_never_seen_gcs_and_disabled_failsafe_leave_the_rover_guided():
    never = _driving_rover(**FS_ON)
    assert "GCS Failsafe" not in [t for _, t in _run(never, 8.0)]  # "we've never seen the GCS": no failsafe
    off = _driving_rover(SYSID_MYGCS=BRIDGE)  # FS_GCS_ENABLE 0, Rover's default
    _run(off, 1.0, heartbeat_from=BRIDGE)
    texts = [t for _, t in _run(off, 8.0)]
    # Rover's GUIDED timeout stops it, and it stays GUIDED and armed: nothing puts it in HOLD
    assert "GCS Failsafe" not in texts and "target not received last 3secs, stopping" in texts
    assert off.mode == GUIDED and off.armed and off.speed_m_s == 0.0


def test_gcs_back_clears_the_failsafe_and_the_mode_stays_hold():
    m = _driving_rover(**FS_ON)
    _run(m, 1.0, heartbeat_from=BRIDGE)
    _run(m, 5.0)
    assert m.mode == HOLD
    texts = [t for _, t in _run(m, 2.0, heartbeat_from=BRIDGE)]
    assert texts == ["GCS Failsafe Cleared"] and m.mode == HOLD


@pytest.mark.parametrize(
    ("action", "mode", "armed"),
    [(0, GUIDED, True), (1, ROVER_MODES["RTL"], True), (4, ROVER_MODES["SMART_RTL"], True), (5, GUIDED, False)],
)
def test_fs_action_as_failsafe_cpp(action, mode, armed):
    m = _driving_rover(**FS_ON, FS_ACTION=action)
    _run(m, 1.0, heartbeat_from=BRIDGE)
    _run(m, 5.0)
    assert (m.mode, m.armed) == (mode, armed)


def test_no_failsafe_in_hold_unless_fs_options_says_so():
    fs = GcsFailsafe()
    fs.seen(0.0)
    kw = {"enable": 1, "gcs_timeout_s": 2.0, "fs_timeout_s": 1.5, "in_rtl": False}
    assert not any(fs.update(t / 10, options=0, in_hold=True, **kw).fire for t in range(100))
    fs2 = GcsFailsafe()
    fs2.seen(0.0)
    assert any(fs2.update(t / 10, options=1, in_hold=True, **kw).fire for t in range(100))


def test_disarmed_rover_is_switched_too_as_the_source_checks_no_arming():
    m = _driving_rover(**FS_ON)
    m.armed = False
    m.set_mode(MANUAL)
    _run(m, 1.0, heartbeat_from=BRIDGE)
    _run(m, 5.0)
    assert m.mode == HOLD and not m.armed


# --------------------------------------------------------------------------- the bridge's reading


def test_wanted_makes_the_bridge_the_gcs_with_hold_as_the_action():
    w = {x.name: x for x in wanted("SYSID_MYGCS", 245, 2.0)}
    assert w["SYSID_MYGCS"].value == 245 and w["FS_GCS_ENABLE"].value == 1 and w["FS_ACTION"].value == 2
    assert w["FS_GCS_TIMEOUT"].value == 2.0 and w["FS_GCS_TIMEOUT"].optional


def test_problems_say_why_a_dead_bridge_would_leave_the_rover_unsupervised():
    good = {"SYSID_MYGCS": 245.0, "FS_GCS_ENABLE": 1.0, "FS_ACTION": 2.0, "FS_TIMEOUT": 1.5, "FS_GCS_TIMEOUT": 2.0}
    assert problems(good, "SYSID_MYGCS", 245) == []
    assert gcs_failsafe.stop_after_s(good) == 3.5
    assert problems({**good, "SYSID_MYGCS": 255.0}, "SYSID_MYGCS", 245) == [
        "SYSID_MYGCS is 255, not the bridge's system id 245"
    ]
    assert problems({**good, "FS_GCS_ENABLE": 0.0}, "SYSID_MYGCS", 245) == [
        "FS_GCS_ENABLE is 0 (the GCS failsafe is off)"
    ]
    assert problems({**good, "FS_ACTION": 0.0}, "SYSID_MYGCS", 245) == ["FS_ACTION is 0 (Nothing), not 2 (Hold)"]
    unread = problems({"FS_GCS_ENABLE": None, "FS_ACTION": 2.0}, None, 245)
    assert unread == ["neither SYSID_MYGCS nor MAV_GCS_SYSID could be read", "FS_GCS_ENABLE could not be read"]
    # firmware before FS_GCS_TIMEOUT: Rover.cpp's fixed 2 s
    assert gcs_failsafe.stop_after_s({**good, "FS_GCS_TIMEOUT": None}) == 3.5


def test_only_hold_counts_as_a_failsafe_that_stops_the_rover_where_it_is():
    """RTL and SmartRTL drive the rover home by itself, through the formation: not a stop; nor is a NaN."""
    good = {"SYSID_MYGCS": 245.0, "FS_GCS_ENABLE": 1.0, "FS_ACTION": 2.0, "FS_TIMEOUT": 1.5, "FS_GCS_TIMEOUT": 2.0}
    assert problems({**good, "FS_ACTION": 1.0}, "SYSID_MYGCS", 245) == ["FS_ACTION is 1 (RTL), not 2 (Hold)"]
    for action in (3.0, 4.0, 6.0):
        assert problems({**good, "FS_ACTION": action}, "SYSID_MYGCS", 245)
    assert problems({**good, "FS_ACTION": float("nan")}, "SYSID_MYGCS", 245) == [
        "FS_ACTION is nan (not a number), not 2 (Hold)"
    ]


def test_a_non_finite_parameter_value_is_dropped_and_counted_not_stored():
    from fleet.rover_state import LinkState

    s = LinkState("tcp:rover", 245, target_system=1, target_component=1)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)

    def param_value(value: float):  # as the rover sends it: packed by system 1, decoded by the bridge
        m = mav.param_value_encode(b"FS_ACTION", value, mavlink.MAV_PARAM_TYPE_INT8, 3, 1)
        return mavlink.MAVLink(None).decode(bytearray(m.pack(mav)))

    for value in (float("nan"), float("inf")):
        s.on_message(param_value(value), 1.0)
    assert "FS_ACTION" not in s.params and s.params_rejected == 2
    s.on_message(param_value(2.0), 2.0)
    assert s.params["FS_ACTION"][0] == 2.0


@pytest.mark.parametrize(
    "mode, armed, verdict",
    [
        (GUIDED, True, "take_back"),  # as the dead bridge left it (its GUIDED timeout stopped the motors)
        (HOLD, True, "take_back"),  # its GCS failsafe, or the dead bridge's own stop
        (GUIDED, False, "stand_down"),  # disarmed: someone did it, or it rebooted
        (HOLD, False, "stand_down"),
        (MANUAL, True, "stand_down"),  # a person at the RC or a GCS has it
        (ROVER_MODES["RTL"], True, "stand_down"),
    ],
)
def test_a_restarted_bridge_takes_back_only_a_rover_left_as_a_bridge_leaves_it(mode, armed, verdict):
    from fleet.agents.mavlink_bridge import restart_verdict
    from fleet.mavlink_link import LinkSnapshot

    assert restart_verdict(LinkSnapshot(mode, armed, False, False, False)) == verdict
