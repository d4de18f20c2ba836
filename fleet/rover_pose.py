"""Rover telemetry -> the fleet's pose: the latest GLOBAL_POSITION_INT, ATTITUDE and LOCAL_POSITION_NED, and
the one conversion of them into a ``RoverPose`` in the fleet's ENU world frame.

Its own module because the conversion is pure frame arithmetic (``fleet.geo`` underneath) that the link's
state machine and reader thread need not know about: ``Telemetry`` is an immutable record of the newest
message of each kind and when it arrived (times are passed in, no clock is read), and ``enu_pose`` turns
it into a pose.  No I/O, no threads; the link swaps a new ``Telemetry`` in under its lock, and a reader
takes the reference and converts outside it.

Frames: MAVLink's lat/lon [deg * 1e7] are geodetic WGS-84, alt [mm]; ATTITUDE.yaw [rad] is NED (clockwise
from north), yawspeed [rad/s] clockwise positive; LOCAL_POSITION_NED vx, vy [m/s] and GLOBAL_POSITION_INT
vx, vy [cm/s] are NED north, east.  The pose is ENU about the scenario's geodetic origin.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Protocol

from fleet import geo


class GlobalPositionInt(Protocol):
    """The fields of MAVLink GLOBAL_POSITION_INT the pose uses: lat, lon [deg * 1e7], alt [mm], vx, vy [cm/s; NED]."""

    time_boot_ms: int
    lat: int
    lon: int
    alt: int
    vx: int
    vy: int


class Attitude(Protocol):
    """The fields of MAVLink ATTITUDE the pose uses: yaw [rad; NED, clockwise from north], yawspeed [rad/s; NED]."""

    time_boot_ms: int
    yaw: float
    yawspeed: float


class LocalPositionNed(Protocol):
    """The fields of MAVLink LOCAL_POSITION_NED the pose uses: vx, vy [m/s; NED north, east]."""

    vx: float
    vy: float


@dataclass(frozen=True)
class RoverPose:
    """Latest rover state in the fleet's world frame.

    ``x``, ``y`` [m; ENU east/north of the scenario's geodetic origin], ``theta`` [rad; CCW from
    east], ``v`` [m/s; signed speed along the heading], ``w`` [rad/s; CCW positive], ``t`` [s; local
    monotonic clock when the newest message arrived], ``time_boot_ms`` [ms; autopilot clock];
    ``t_position``, ``t_attitude`` [s; same clock]: when the GLOBAL_POSITION_INT and the ATTITUDE used arrived.
    """

    t: float
    x: float
    y: float
    theta: float
    v: float
    w: float
    time_boot_ms: int
    t_position: float = math.nan
    t_attitude: float = math.nan


@dataclass(frozen=True)
class Telemetry:
    """The newest pose messages and their arrival times [s; the link's monotonic clock]; -inf: none yet.

    ``t`` is when any of the three last arrived, ``t_position`` the GLOBAL_POSITION_INT, ``t_attitude`` the ATTITUDE.
    """

    gpi: GlobalPositionInt | None = None
    att: Attitude | None = None
    lpn: LocalPositionNed | None = None
    t: float = -math.inf
    t_position: float = -math.inf
    t_attitude: float = -math.inf

    def with_message(self, m: Any, now: float) -> Telemetry | None:
        """This record with message ``m`` (arrived at ``now`` [s]) as the newest of its kind; None if ``m`` is
        not one of the three pose messages."""
        mtype = m.get_type()
        if mtype == "GLOBAL_POSITION_INT":
            return dataclasses.replace(self, gpi=m, t=now, t_position=now)
        if mtype == "ATTITUDE":
            return dataclasses.replace(self, att=m, t=now, t_attitude=now)
        if mtype == "LOCAL_POSITION_NED":
            return dataclasses.replace(self, lpn=m, t=now)
        return None

    @property
    def boot_ms(self) -> int:
        """The autopilot's clock [ms] of the newest ATTITUDE, 0 before one: the stamp for our targets."""
        return self.att.time_boot_ms if self.att is not None else 0


def enu_pose(tel: Telemetry, origin: geo.Geodetic) -> RoverPose | None:
    """The pose in the fleet's ENU world frame about geodetic ``origin``, or None before a position fix.

    Position from GLOBAL_POSITION_INT (geodetic -> ENU about the scenario origin), heading from
    ATTITUDE.yaw (NED -> ENU theta), v from LOCAL_POSITION_NED's NED velocity along the NED
    heading (GLOBAL_POSITION_INT's if no LOCAL_POSITION_NED yet), w = -ATTITUDE.yawspeed (NED -> ENU).
    """
    gpi, att, lpn = tel.gpi, tel.att, tel.lpn
    if gpi is None or att is None or (gpi.lat == 0 and gpi.lon == 0):
        return None  # ArduPilot reports 0, 0 until its EKF has a position
    p = geo.geodetic_to_enu(
        geo.Geodetic(geo.degrees_e7_to_deg(gpi.lat), geo.degrees_e7_to_deg(gpi.lon), gpi.alt / 1000.0),
        origin,
    )
    if lpn is not None:
        vn_m_s, ve_m_s = lpn.vx, lpn.vy
    else:
        vn_m_s, ve_m_s = gpi.vx / 100.0, gpi.vy / 100.0  # cm/s -> m/s
    return RoverPose(
        tel.t,
        p.e,
        p.n,
        geo.yaw_ned_to_theta_enu(att.yaw),
        geo.speed_along_heading_ned(vn_m_s, ve_m_s, att.yaw),
        geo.yaw_rate_ned_to_enu(att.yawspeed),
        max(gpi.time_boot_ms, att.time_boot_ms),
        tel.t_position,
        tel.t_attitude,
    )
