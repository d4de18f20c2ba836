"""Scenario fields of mavlink robots: defaults and overrides, and bad fields failing with one line (exit 2)."""

from __future__ import annotations

import copy
import subprocess

import pytest
import yaml
from fleetcheck import FLEET, REPO

from fleet import scenario
from fleet.agents.mavlink_bridge import clip_command

SITL3 = REPO / "configs" / "sitl_rovers3.yaml"
BASE = yaml.safe_load(SITL3.read_text())


def mutate(fn) -> str:
    d = copy.deepcopy(BASE)
    fn(d)
    return yaml.safe_dump(d, sort_keys=False)


def _set(*path_value):
    *path, value = path_value

    def f(d):
        node = d
        for p in path[:-1]:
            node = node[p]
        node[path[-1]] = value

    return f


def _drop(*path):
    def f(d):
        node = d
        for p in path[:-1]:
            node = node[p]
        del node[path[-1]]

    return f


def test_robot_link_settings_are_the_top_level_defaults_with_its_own_on_top():
    sc = scenario.load(SITL3)
    assert sc.mavlink_robots == ["leader", "f1", "f2"]
    m = sc.mavlink_of("f1")
    assert m.url == "tcp:127.0.0.1:5770" and m.wp_speed == 3.0 and m.arm_timeout == 90.0 and m.source_system == 245
    sc2 = scenario.parse(mutate(_set("robots", 1, "mavlink", {"url": "udpin:0.0.0.0:14551", "arm_timeout": 5})))
    m2 = sc2.mavlink_of("f1")
    assert m2.url == "udpin:0.0.0.0:14551" and m2.arm_timeout == 5.0 and m2.stream_rate_hz == 25.0
    assert sc2.mavlink_of("leader").arm_timeout == 90.0
    # the GCS failsafe step: asked for in sitl_rovers3 (SITL's parameters), off unless a file says so
    assert m.configure_failsafe and m.gcs_failsafe_timeout == 2.0
    sc3 = scenario.parse(mutate(_drop("mavlink", "configure_failsafe")))
    assert not sc3.mavlink_of("f1").configure_failsafe
    sc4 = scenario.parse(
        mutate(_set("robots", 2, "mavlink", {"url": "tcp:127.0.0.1:5780", "configure_failsafe": False}))
    )
    assert not sc4.mavlink_of("f2").configure_failsafe and sc4.mavlink_of("f1").configure_failsafe


def test_backend_per_robot_overrides_the_scenario_default():
    sc = scenario.parse(mutate(_set("robots", 0, "backend", "sim")))
    assert sc.backend_of("leader") == "sim" and sc.backend_of("f1") == "mavlink"
    # one line turns the whole scenario into unicycles; the robots' mavlink sections then do not matter
    sc = scenario.parse(mutate(_set("backend", "sim")))
    assert sc.mavlink_robots == []


@pytest.mark.parametrize(
    ("text", "expect"),
    [
        (mutate(_drop("robots", 1, "mavlink")), ["robots.1.mavlink.url", "mavlink robot 'f1' has no url"]),
        (mutate(_set("robots", 0, "mavlink", "url", "http://x:1")), ["robots.0.mavlink.url", "SCHEME:HOST:PORT"]),
        (mutate(_set("robots", 0, "mavlink", "url", "tcp:localhost")), ["robots.0.mavlink.url", "HOST:PORT"]),
        (mutate(_set("robots", 2, "mavlink", "url", "tcp:127.0.0.1:5760")), ["robots.2.mavlink.url", "one bridge"]),
        (mutate(_drop("mavlink", "origin")), ["mavlink.origin", "geodetic origin"]),
        (mutate(_drop("mavlink")), ["robots.0.backend", "mavlink.origin"]),
        (mutate(_set("mavlink", "origin", "lat", 95.0)), ["mavlink.origin.lat", "less than or equal to 90"]),
        (mutate(_set("mavlink", "source_system", 255)), ["mavlink.source_system", "254"]),
        (mutate(_set("mavlink", "stream_rate_hz", 5)), ["mavlink.stream_rate_hz", "20"]),
        (mutate(_set("mavlink", "wp_spede", 2)), ["mavlink.wp_spede", "unknown key"]),
        (mutate(_set("robots", 0, "mavlink", "origin", {"lat": 0, "lon": 0})), ["robots.0.mavlink.origin", "unknown"]),
        (mutate(_set("control", "limits", "v_max", 3.5)), ["control.limits", "wp_speed 3 m/s"]),
        (mutate(_drop("control", "limits", "w_max")), ["control.limits", "w_max must be set"]),
        (mutate(_set("robots", 0, "motion", "segments", 0, "v", 3.5)), ["robots.0.motion", "exceeds"]),
        (mutate(_set("mavlink", "gcs_failsafe_timeout", 1.0)), ["mavlink.gcs_failsafe_timeout", "2"]),
        (mutate(_set("mavlink", "configure_failsafe", "yes")), ["mavlink.configure_failsafe", "boolean"]),
        (mutate(_set("backend", "ros")), ["backend", "'sim' or 'mavlink'"]),
    ],
)
def test_bad_mavlink_field_names_the_field_and_the_reason(text, expect):
    with pytest.raises(scenario.ScenarioError) as e:
        scenario.parse(text, "s.yaml")
    msg = str(e.value)
    assert msg.startswith("s.yaml:") and all(x in msg for x in expect), msg


def test_commands_are_clipped_to_the_rovers_limits():
    assert clip_command(3.0, -2.0, 2.0, 1.5) == (2.0, -1.5)
    assert clip_command(-0.5, 0.25, 2.0, 1.5) == (-0.5, 0.25)


def _run(args: list[str]) -> tuple[int, list[str]]:
    p = subprocess.run([*FLEET, *args], cwd=REPO, capture_output=True, timeout=60)
    return p.returncode, (p.stdout + p.stderr).decode().strip().splitlines()


@pytest.mark.system
def test_bad_mavlink_scenario_or_flag_exits_2_with_one_line(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(mutate(_drop("robots", 1, "mavlink")))
    for args in (
        ["check", str(bad)],
        ["up", str(bad), "--out", str(tmp_path / "o")],
        ["agent", "mavlink_bridge", "--scenario", str(SITL3), "--name", "f1", "--url", "tcp:nohost"],
        ["agent", "sim_robot", "--scenario", str(SITL3), "--name", "f1"],
        ["agent", "follower", "--scenario", str(SITL3), "--name", "f1", "--configure-failsafe"],
    ):
        rc, lines = _run(args)
        assert rc == 2 and len(lines) == 1 and lines[0].startswith("error:"), (args, lines)
