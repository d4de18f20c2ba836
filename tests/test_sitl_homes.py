"""The SITL homes documented for configs/sitl_rovers3.yaml start the formation on its slots.

Every `-l LAT,LON,ALT,HEADING` (sim_vehicle.py) and `--home LAT,LON,ALT` (the emulator) line in the
scenario's comments, docs/sitl.md, docs/mavlink.md and README.md, converted with ``fleet.geo`` about
``mavlink.origin``, must be the robot's ``initial`` pose, and each follower's ``initial`` pose its slot at
t = 0 (the offset placed on the robot it follows, ``fleet.model.follower_from_relative``), within 0.05 m.
"""

from __future__ import annotations

import math
import re

import pytest

from conftest import CONFIGS, ROOT
from fleet import build, geo, scenario
from fleet.model import follower_from_relative

SITL3 = CONFIGS / "sitl_rovers3.yaml"
TOL_M = 0.05
SC = scenario.load(SITL3)
ORIGIN = geo.Geodetic(SC.mavlink.origin.lat, SC.mavlink.origin.lon, SC.mavlink.origin.alt)
SITL_LINE = re.compile(r"-I(\d) .*?-l (-?[\d.]+),(-?[\d.]+),([\d.]+),([\d.]+)")
EMU_LINE = re.compile(r"--port 57([678])0 --home[ =](-?[\d.]+),(-?[\d.]+),([\d.]+) --heading ([\d.]+)")
NAMES = ["leader", "f1", "f2"]  # instance N = robot N (ports 5760 + 10 N)


def _homes(path) -> list[tuple[str, float, float, float]]:
    """(robot, lat, lon, heading) of every documented start line."""
    out = []
    for line in path.read_text().splitlines():
        for rx, first in ((SITL_LINE, 0), (EMU_LINE, 6)):  # -I N; --port 5760 + 10 N
            m = rx.search(line)
            if m:
                n, lat, lon, _alt, hdg = m.groups()
                out.append((NAMES[int(n) - first], float(lat), float(lon), float(hdg)))
    return out


def test_followers_start_on_their_slots():
    poses = build.initial_poses(SC)
    for r in SC.robots:
        if r.leader is None:
            continue
        off = build.build_offset(r.offset).at(0.0)
        slot = follower_from_relative(*poses[r.leader], off.lx_d, off.ly_d, 0.0)
        x, y, th = poses[r.name]
        assert math.hypot(x - slot.x, y - slot.y) < TOL_M and th == slot.theta, r.name


@pytest.mark.parametrize(
    "path", [SITL3, ROOT / "docs" / "sitl.md", ROOT / "docs" / "mavlink.md", ROOT / "README.md"], ids=lambda p: p.name
)
def test_documented_homes_are_the_initial_poses(path):
    homes = _homes(path)
    assert {h[0] for h in homes} == set(NAMES), homes  # every robot's home is given
    poses = build.initial_poses(SC)
    for name, lat, lon, hdg in homes:
        e = geo.geodetic_to_enu(geo.Geodetic(lat, lon, ORIGIN.alt_m), ORIGIN)
        x, y, th = poses[name]
        assert math.hypot(e.e - x, e.n - y) < TOL_M, (path.name, name, e, (x, y))
        assert geo.yaw_ned_to_theta_enu(math.radians(hdg)) == pytest.approx(th, abs=1e-9), name
