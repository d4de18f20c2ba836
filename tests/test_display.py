"""`fleet up`'s live status: readable for 10+ robots on a terminal, plain lines without one."""

import io
import re

from rich.console import Console

from fleet import transport
from fleet.messages import ControllerStatus
from fleet.up import Display, Status

FOLLOWERS = [(f"f{i}", "leader" if i == 1 else f"f{i - 1}") for i in range(1, 13)]  # a chain of 12


def _status():
    st = Status(transport.Keys())
    for i, (name, _) in enumerate(FOLLOWERS, 1):
        st.by_robot[name] = ControllerStatus(
            name, "follower", "ok", dist=0.01 * i, e_theta=0.001, rate_hz=50.0, missed=0
        )
    st.by_robot["f7"] = ControllerStatus("f7", "follower", "leader_lost", dist=0.5, e_theta=0.0, rate_hz=50.0, missed=3)
    return st


def test_terminal_table_updates_in_place_and_shows_every_follower_when_it_fits():
    buf = io.StringIO()
    con = Console(file=buf, force_terminal=True, width=120, height=40, color_system=None)
    with Display(FOLLOWERS, 40.0, tty=True, console=con) as d:
        for k in range(3):
            d.update(10.0 * k, _status(), [])
            d.live.refresh()
    out = buf.getvalue()
    # rich redraws in place: cursor-up / erase-line sequences between frames, not a scrolling log.
    assert "\x1b[2K" in out and ("\x1b[1A" in out or "\x1b[A" in out)
    last = out.split("fleet up")[-1]
    for name, _ in FOLLOWERS:
        assert re.search(rf"\b{name}\b", last)
    assert "leader_lost" in last and "t =  20.0 / 40 s" in last


def test_terminal_table_keeps_to_a_short_terminal_and_shows_trouble_first():
    buf = io.StringIO()
    con = Console(file=buf, force_terminal=True, width=120, height=14, color_system=None)
    with Display(FOLLOWERS, 40.0, tty=True, console=con) as d:
        d.update(5.0, _status(), [])
        d.live.refresh()
    last = buf.getvalue().split("fleet up")[-1]
    assert "f7" in last and "leader_lost" in last  # the follower in trouble is never hidden
    assert re.search(r"\.\.\. \d+ more", last)
    frame = last.replace("\x1b[?25h", "").rstrip("\n")  # the cursor shown again at exit is not part of it
    assert len(frame.splitlines()) <= 14
    assert "error [m]" in last and "e_theta [rad]" in last


def test_plain_lines_without_a_terminal():
    buf = io.StringIO()
    with Display(FOLLOWERS, 40.0, tty=False, stream=buf) as d:
        d.update(0.0, _status(), [])
        d.update(2.0, _status(), [])  # within 5 s: nothing new
        d.update(5.0, _status(), [])
    lines = buf.getvalue().splitlines()
    assert "\x1b" not in buf.getvalue()
    assert len(lines) == 2 * (1 + len(FOLLOWERS))
    assert lines[0].startswith("t =   0.0 / 40 s")
    assert all(len(ln) < 100 for ln in lines)
    assert any("f7" in ln and "leader_lost" in ln for ln in lines)


def test_an_unreachable_slot_is_said_once_with_the_speed_it_needs():
    st = Status(transport.Keys())
    st.by_robot["outer"] = ControllerStatus("outer", "follower", "ok", note="safety,slot_unreachable", v_slot=1.54)
    st.by_robot["inner"] = ControllerStatus("inner", "follower", "ok", note="safety")
    assert st.unreachable_news() == [
        "outer: slot unreachable (it moves faster than the robot may drive): it needs 1.54 m/s"
    ]
    assert st.unreachable_news() == []  # once
