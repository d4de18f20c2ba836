"""Runtime objects from a validated scenario: laws, limits, offsets, motions, start poses, ticks.

``fleet.scenario`` checks input and nothing else; this module turns its models into the
pure objects every engine runs (`fleet sim`, `fleet compare`, `fleet sweep`, the agents).
The law comes from ``control.LAWS``, the one registry of law names.
"""

from __future__ import annotations

from dataclasses import replace

from fleet import chain, control, dynamics, formation, motion, offset, reconfig, safety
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


def build_dynamics(sc: Scenario, name: str) -> dynamics.DynamicsParams | None:
    """Robot ``name``'s response model (``fleet.dynamics``); None: the ideal unicycle (no ``dynamics:``, or one
    with every element off)."""
    d = sc.dynamics_of(name)
    if d is None:
        return None
    p = dynamics.DynamicsParams(d.tau_v, d.tau_w, d.dead_time, d.a_max, d.alpha_max)
    return None if p.ideal else p


def _response_delay(sc: Scenario, name: str) -> float:
    """How late [s] robot ``name`` follows its command: its model's dead time and larger lag (0: ideal)."""
    d = build_dynamics(sc, name)
    return 0.0 if d is None else d.dead_time + max(d.tau_v, d.tau_w)


def top_speed(sc: Scenario) -> float:
    """The fastest any robot of the scenario may drive [m/s]: a follower's v_max (and -v_min), a root's
    largest |v| in its motion; how far a robot not heard from may have gone in a second."""
    speeds = [0.1]
    for r in sc.robots:
        if r.leader is None:
            m = r.motion
            if m is None:
                continue
            speeds += [abs(m.v)] if m.kind == "constant" else [abs(seg.v) for seg in m.segments]
        else:
            lim = sc.control_of(r.name).limits
            if lim.v_max is None:
                return 2.0 * max([*speeds, 1.0])  # an unlimited follower: no bound; assume a fast robot
            speeds += [lim.v_max, abs(lim.v_min or 0.0)]
    return max(speeds)


def build_safety(sc: Scenario, name: str, period: float) -> safety.SafetyParams | None:
    """Robot ``name``'s safety filter (None when its ``safety.enabled`` is false): the scenario's
    section, its actuator limits (a_max to brake with, w_max; a root, which has no control section,
    takes the scenario's), one control period of latency."""
    cfg = sc.safety_of(name)
    if not cfg.enabled:
        return None
    lim = sc.control_of(name).limits if sc.robot(name).leader is not None else sc.control.limits
    return safety.SafetyParams(
        min_distance=cfg.min_distance,
        sensing_radius=cfg.sensing_radius,
        gain=cfg.gain,
        a_brake=lim.a_max,
        w_max=lim.w_max,
        # a robot with a response model (dynamics:) reacts its dead time and lag later: the filter brakes earlier
        latency=period + _response_delay(sc, name),
        stale_after=sc.fleet.stale_after,
        growth_speed=cfg.growth_speed if cfg.growth_speed is not None else top_speed(sc),
        stale_horizon=cfg.stale_horizon,
        v_cap=None if lim.v_max is None else max(lim.v_max, abs(lim.v_min or 0.0)),
    )


def build_follower(sc: Scenario, name: str, start: float, period: float) -> FollowerCore:
    """Follower ``name``'s tick: its law, limits and offset; ``start`` [s] the run's t = 0 on the
    caller's clock, ``period`` [s] its nominal control period (rate limits act over it)."""
    r = sc.robot(name)
    if r.leader is None or r.offset is None:
        raise ValueError(f"robot {name!r} is a root, not a follower")
    ctl = sc.control_of(name)
    fm = sc.formation_of(name)
    a = anchors_in(sc, sc.tree, name)
    dyn = build_dynamics(sc, name)
    return FollowerCore(
        build_law(ctl),
        build_limits(ctl),
        a.offset,
        start,
        period,
        sc.fleet.stale_after,
        sc.fleet.latency_compensation,
        leader=a.leader,
        safe=build_safety(sc, name, period),
        mode=fm.reference,
        blend=fm.blend,
        leader_is_root=a.leader_is_root,
        root=a.root,
        root_offset=a.root_offset,
        ancestors=a.ancestors,
        on_lost_reattach=fm.on_leader_lost == "reattach",
        trail=chain.Trail(2.0 * a.offset.at(0.0).l + 1.0) if fm.frame == "path" else None,
        predictor=dynamics.Predictor(dyn) if dyn is not None and ctl.lag_compensation else None,
    )


def anchors_in(sc: Scenario, tree: reconfig.Tree, name: str) -> reconfig.Anchors:
    """Follower ``name``'s place in ``tree`` (the scenario's, ``sc.tree``, or one after a change): its leader,
    offset, root and composed offsets (``reconfig.anchors``); the robots above its leader only where its
    ``on_leader_lost`` is reattach (they are what it reattaches to)."""
    a = reconfig.tree_anchors(tree, name)
    return a if sc.formation_of(name).on_leader_lost == "reattach" else replace(a, ancestors=())


def build_leader(sc: Scenario, name: str, start: float, period: float) -> LeaderCore:
    """Root ``name``'s controller: its motion profile from ``start`` [s], through its safety filter
    at ``period`` [s]."""
    return LeaderCore(build_motion(sc.robot(name).motion), start, build_safety(sc, name, period), period)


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
