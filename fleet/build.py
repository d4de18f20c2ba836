"""Runtime objects from a validated scenario: laws, limits, offsets, motions, start poses, ticks.

``fleet.scenario`` checks input and nothing else; this module turns its models into the
pure objects every engine runs (`fleet sim`, `fleet compare`, `fleet sweep`, the agents).
The law comes from ``control.LAWS``, the one registry of law names.
"""

from __future__ import annotations

from fleet import control, formation, motion, offset
from fleet.follower import FollowerCore, LeaderCore
from fleet.model import follower_from_relative, wrap_angle
from fleet.scenario import ConstantMotionCfg, ControlCfg, OffsetCfg, Scenario, SegmentsMotionCfg


def build_law(c: ControlCfg) -> control.ControlLaw:
    """The law ``c.law`` names, with its parameters."""
    return control.LAWS[c.law].from_config(c)


def build_limits(c: ControlCfg) -> control.Limits:
    return control.Limits.from_config(c)


def build_offset(o: OffsetCfg) -> offset.ConstantRateOffset:
    return offset.ConstantRateOffset(o.l, o.phi, o.l_rate, o.phi_rate)


def build_motion(m: ConstantMotionCfg | SegmentsMotionCfg | None) -> motion.Motion:
    if m is None:
        return motion.ConstantMotion(0.0, 0.0)
    if m.kind == "constant":
        return motion.ConstantMotion(m.v, m.w)
    return motion.SegmentMotion(
        tuple(s.duration for s in m.segments),
        tuple(s.v for s in m.segments),
        tuple(s.w for s in m.segments),
        m.repeat,
    )


def build_follower(sc: Scenario, name: str, start: float, period: float) -> FollowerCore:
    """Follower ``name``'s tick: its law, limits and offset; ``start`` [s] the run's t = 0 on the
    caller's clock, ``period`` [s] its nominal control period (rate limits act over it)."""
    r = sc.robot(name)
    if r.leader is None or r.offset is None:
        raise ValueError(f"robot {name!r} is a root, not a follower")
    ctl = sc.control_of(name)
    return FollowerCore(
        build_law(ctl),
        build_limits(ctl),
        build_offset(r.offset),
        start,
        period,
        sc.fleet.stale_after,
        sc.fleet.latency_compensation,
        leader=r.leader,
    )


def build_leader(sc: Scenario, name: str, start: float) -> LeaderCore:
    return LeaderCore(build_motion(sc.robot(name).motion), start)


def initial_poses(sc: Scenario) -> dict[str, tuple[float, float, float]]:
    """Every robot's start pose [m, m, rad; world ENU], leaders first so relative starts resolve."""
    poses: dict[str, tuple[float, float, float]] = {}
    for name in formation.order(sc.leaders):
        r = sc.robot(name)
        if r.initial_relative is not None and r.leader is not None:
            xl, yl, thl = poses[r.leader]
            rel = r.initial_relative
            p = follower_from_relative(xl, yl, thl, rel.lx, rel.ly, rel.e_theta)
            poses[name] = (p.x, p.y, p.theta)
        elif r.initial is not None:
            poses[name] = (r.initial.x, r.initial.y, wrap_angle(r.initial.theta))
        else:
            poses[name] = (0.0, 0.0, 0.0)
    return poses
