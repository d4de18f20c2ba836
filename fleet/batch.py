"""The batch simulator: N copies of a scenario at once, vectorized over samples (numpy).

``fleet sweep`` uses it to check stability claims empirically: every follower of the
scenario starts at a random (l_x, l_y, e_theta) relative to its leader's start (ranges
from the scenario's ``sweep`` section or the command line), every sample runs the same
law, leader motion, offsets, limits and step, and each sample's metrics are those
``fleet.report`` computes from a recording (tail, RMS and final error, convergence
time, peaks, closest approach to the leader).

Step semantics are those of ``fleet.sim`` exactly: at t_k, leaders first, a follower's
law sees eq. (1) from the current poses and its leader's applied (v, w) at t_k, then the
limits act, then every robot moves along the exact unicycle arc.  The step is the
follower tick's own ``follower.control_step`` (eq. 1, the law's core, the limits, the
non-finite guard) and ``model.unicycle_core``, run on arrays (``fleet.ops.NumpyOps``), so
a sample matches ``fleet sim`` on the same initial conditions to rounding (a test checks
it).  The failsafes of the tick do not apply: every pose is known exactly.

Root robots without a safety filter drive the same motion in every sample, so they are
simulated once, as floats, by ``fleet.model.unicycle_step`` itself; a root with its filter
slows for each sample's followers, so it is an array like them (shape (N,)).
Measurement noise, delay and drops (``measurement:``) are not modelled here.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fleet import chain, formation, safety
from fleet.build import build_follower, build_leader, build_motion, initial_poses
from fleet.follower import FollowerCore, LeaderCore, control_step
from fleet.metric_defs import CONV_TOL_M, TAIL_FRAC
from fleet.model import follower_from_relative, relative_coordinates, unicycle_core, unicycle_step
from fleet.motion import Motion
from fleet.npops import NumpyOps
from fleet.safety import Neighbour
from fleet.scenario import RelativeCfg, Scenario, SweepCfg

# --------------------------------------------------------------------------- initial conditions


@dataclass
class InitialConditions:
    """Per follower, arrays (N,) of l_x, l_y [m; leader frame] and e_theta [rad] at t = 0."""

    samples: int
    rel: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=dict)


def sample_initial(sc: Scenario, n: int, cfg: SweepCfg | None = None) -> InitialConditions:
    """Uniform random starts from ``cfg`` (default: the scenario's ``sweep`` section, else its defaults)."""
    cfg = cfg or sc.sweep or SweepCfg()
    rng = np.random.default_rng(cfg.seed)
    ic = InitialConditions(n)
    for name in formation.order(sc.leaders):
        if sc.robot(name).leader is None:
            continue
        ic.rel[name] = (
            rng.uniform(cfg.lx[0], cfg.lx[1], n),
            rng.uniform(cfg.ly[0], cfg.ly[1], n),
            rng.uniform(cfg.e_theta[0], cfg.e_theta[1], n),
        )
    return ic


def scenario_for_sample(sc: Scenario, ic: InitialConditions, i: int) -> Scenario:
    """The scenario with sample ``i``'s initial conditions, for ``fleet sim``."""
    robots = []
    for r in sc.robots:
        if r.name in ic.rel:
            lx, ly, eth = (float(a[i]) for a in ic.rel[r.name])
            r = r.model_copy(update={"initial": None, "initial_relative": RelativeCfg(lx=lx, ly=ly, e_theta=eth)})
        robots.append(r)
    return sc.model_copy(update={"robots": robots})


# --------------------------------------------------------------------------- the engine


@dataclass
class FollowerBatch:
    """Metrics per sample, arrays (N,), with ``fleet.report``'s definitions (conv_time NaN = never)."""

    name: str
    leader: str
    final_err: np.ndarray
    tail_err: np.ndarray
    tail_max: np.ndarray
    rms_err: np.ndarray
    e_theta_tail: np.ndarray
    peak_v: np.ndarray
    peak_w: np.ndarray
    conv_time: np.ndarray
    min_gap: np.ndarray
    flag_frac: np.ndarray


@dataclass
class BatchResult:
    samples: int
    steps: int
    records: int
    followers: dict[str, FollowerBatch]
    final_pose: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]
    ic: InitialConditions


class _B:
    """One robot in the batch: pose, sin/cos of its heading and applied (v, w), floats (a root without a
    filter) or arrays over samples; a follower's tick (``core``) or a root's (``motion``, ``root``)."""

    __slots__ = ("c", "core", "flag", "lead", "motion", "name", "ref", "root", "s", "th", "top", "v", "w", "x", "y")
    c: Any
    s: Any
    th: Any
    v: Any
    w: Any
    x: Any
    y: Any
    flag: Any
    core: FollowerCore
    motion: Motion | None
    root: LeaderCore

    def __init__(self, name: str) -> None:
        self.name = name
        self.ref: tuple[Any, ...] | None = None  # a follower's reference after its step (chain.slot_of)
        self.top: _B | None = None  # its root
        self.lead: _B | None = None


CHUNK = 4096  # samples per pass: arrays of this size keep numpy's temporaries in cache


def run(
    sc: Scenario,
    ic: InitialConditions,
    duration: float | None = None,
    tail_frac: float = TAIL_FRAC,
    conv_tol: float = CONV_TOL_M,
    chunk: int = CHUNK,
    progress: Callable[[int, int], None] | None = None,
) -> BatchResult:
    """Simulate every sample of ``ic``; records (for the metrics) every ``sc.record_every`` steps.

    Samples are independent, so they run in passes of ``chunk`` samples (faster than one
    pass over very long arrays); the results are the same either way.  ``progress(done, total)``
    (optional) is called now and then with the samples x steps done so far.
    """
    if ic.samples <= chunk:
        return _run(sc, ic, duration, tail_frac, conv_tol, progress, 0, ic.samples)
    parts = []
    for lo in range(0, ic.samples, chunk):
        hi = min(lo + chunk, ic.samples)
        sub = InitialConditions(hi - lo, {k: tuple(a[lo:hi] for a in v) for k, v in ic.rel.items()})  # type: ignore[misc]
        parts.append(_run(sc, sub, duration, tail_frac, conv_tol, progress, lo, ic.samples))
    first = parts[0]
    fol = {
        name: FollowerBatch(
            name=name,
            leader=fb.leader,
            **{
                k: np.concatenate([getattr(p.followers[name], k) for p in parts])
                for k in FollowerBatch.__dataclass_fields__
                if k not in ("name", "leader")
            },
        )
        for name, fb in first.followers.items()
    }
    poses = {r: tuple(np.concatenate([p.final_pose[r][i] for p in parts]) for i in range(3)) for r in first.final_pose}
    return BatchResult(ic.samples, first.steps, first.records, fol, poses, ic)  # type: ignore[arg-type]


def _run(
    sc: Scenario,
    ic: InitialConditions,
    duration: float | None,
    tail_frac: float,
    conv_tol: float,
    progress: Callable[[int, int], None] | None = None,
    done_before: int = 0,
    samples_total: int = 0,
) -> BatchResult:
    n_s = ic.samples
    dt = sc.step
    dur = sc.duration if duration is None else duration
    n = round(dur / dt)
    every = sc.record_every
    start = initial_poses(sc)
    robots: list[_B] = []
    by: dict[str, _B] = {}
    for name in formation.order(sc.leaders):
        cfg = sc.robot(name)
        b = _B(name)
        if cfg.leader is None:
            b.motion = build_motion(cfg.motion)
            b.root = build_leader(sc, name, 0.0, dt)
            b.x, b.y, b.th = start[name]
            b.v = b.w = 0.0
            if b.root.safe is not None:  # its filter answers each sample's followers: one root per sample
                b.x, b.y, b.th = (np.full(n_s, val) for val in start[name])
                b.v, b.w = np.zeros(n_s), np.zeros(n_s)
                b.c, b.s = np.cos(b.th), np.sin(b.th)
            else:
                b.c, b.s = math.cos(b.th), math.sin(b.th)
        else:
            lead = by[cfg.leader]
            b.motion = None
            b.core, b.lead = build_follower(sc, name, 0.0, dt), lead
            b.top = by[b.core.root]
            if name in ic.rel:
                lx, ly, eth = ic.rel[name]
            else:  # a follower without random start keeps the scenario's start relative to its leader
                xl0, yl0, tl0 = start[cfg.leader]
                rel = relative_coordinates(xl0, yl0, tl0, *start[name])
                lx, ly, eth = (np.full(n_s, val) for val in rel)
            xs, ys, ts = np.empty(n_s), np.empty(n_s), np.empty(n_s)
            lxa, lya, lta = np.broadcast_to(lead.x, n_s), np.broadcast_to(lead.y, n_s), np.broadcast_to(lead.th, n_s)
            for i in range(n_s):
                xs[i], ys[i], ts[i] = follower_from_relative(
                    float(lxa[i]), float(lya[i]), float(lta[i]), float(lx[i]), float(ly[i]), float(eth[i])
                )
            b.x, b.y, b.th = xs, ys, ts
            b.v, b.w = np.zeros(n_s), np.zeros(n_s)
            b.c, b.s = np.cos(ts), np.sin(ts)
            b.flag = np.zeros(n_s)
        by[name] = b
        robots.append(b)
    followers = [b for b in robots if b.motion is None]
    if any(sc.dynamics_of(r.name) is not None for r in sc.robots):
        raise ValueError("the batch engine does not run a rover response model (dynamics:); it drives ideal unicycles")
    if any(b.core.trail is not None for b in followers):
        raise ValueError("the batch engine does not run formation.frame: path (it keeps no trail per sample)")
    # the robots whose reference a follower places its slot on (reference and blend modes)
    needs_ref = {b.lead.name for b in followers if b.lead is not None and b.core.mode in ("reference", "blend")}

    rec_k = list(range(0, n + 1, every))
    t_rec = np.array([k * dt for k in rec_k])
    t0, t1 = float(t_rec[0]), float(t_rec[-1])
    tail_rec = t_rec >= t1 - tail_frac * (t1 - t0)
    if not tail_rec.any():
        tail_rec[-1] = True
    n_rec, n_tail = len(rec_k), int(tail_rec.sum())
    z = {b.name: np.zeros(n_s) for b in followers}
    acc = {
        b.name: {
            "d2": np.zeros(n_s),
            "tail": np.zeros(n_s),
            "tail_max": np.zeros(n_s),
            "eth_tail": np.zeros(n_s),
            "pv": np.zeros(n_s),
            "pw": np.zeros(n_s),
            "gap2": np.full(n_s, np.inf),
            "last_above": np.full(n_s, -1, dtype=np.int64),
            "final": z[b.name],
        }
        for b in followers
    }
    j = 0  # record index
    total = samples_total * (n + 1)
    for k in range(n + 1):
        if progress is not None and k % 200 == 0:
            progress(done_before * (n + 1) + k * n_s, total)
        t = k * dt
        recording = k % every == 0
        in_tail = recording and bool(tail_rec[j])
        for b in robots:
            if b.motion is not None:
                v, w = b.motion.at(t)
                sp = b.root.safe
                if sp is None:
                    b.v, b.w = v, w
                else:
                    nbs = [Neighbour(o.x, o.y, o.v * o.c, o.v * o.s, 0.0, False) for o in robots if o is not b]
                    f = safety.apply(NumpyOps, sp, b.x, b.y, b.th, b.v, v + 0.0 * b.x, w + 0.0 * b.x, dt, nbs)
                    b.v, b.w = f.v, f.w
                continue
            lead_b, core = b.lead, b.core
            assert lead_b is not None  # a follower (no motion) has its leader
            lead = lead_b
            nbs = (
                [Neighbour(o.x, o.y, o.v * o.c, o.v * o.s, 0.0, False) for o in robots if o is not b]
                if core.safe is not None
                else []
            )  # every other robot, exactly known (as in fleet sim)
            # where the slot is placed (fleet.chain, as FollowerCore.step; every pose is known, nothing is stale)
            src: tuple[Any, ...] = (lead.x, lead.y, lead.th, lead.v, lead.w)
            off = core.offset.at(t)
            mode = "pose" if core.leader_is_root else core.mode
            if mode == "root" and b.top is not None and core.root_offset is not None:
                top = b.top
                src, off = (top.x, top.y, top.th, top.v, top.w), core.root_offset.at(t)
            elif mode in ("reference", "blend") and lead.ref is not None:
                src = lead.ref if mode == "reference" else chain.blend_source(NumpyOps, core.blend, lead.ref, src)
            xl, yl, thl, vl, wl = src
            sl, cl = (lead.s, lead.c) if mode == "pose" else (np.sin(thl), np.cos(thl))
            st = control_step(
                NumpyOps, core.law, core.limits, off, (xl, yl, sl, cl, thl, vl, wl), (b.x, b.y, b.th),
                b.v, b.w, dt, core.safe, nbs,
            )  # fmt: skip
            if b.name in needs_ref:  # (a root without its filter is floats: its follower's source made arrays)
                zs = np.zeros(n_s)
                b.ref = chain.slot_of(NumpyOps, xl + zs, yl + zs, thl + zs, vl + zs, wl + zs, off)
            b.v, b.w = st.v, st.w
            lx, ly, eth = st.lx, st.ly, st.e_theta
            ex, ey, flag = st.law.ex, st.law.ey, st.law.flag
            if recording:
                a = acc[b.name]
                d2 = ex * ex + ey * ey
                dist = np.sqrt(d2)
                a["d2"] += d2
                np.copyto(a["last_above"], j, where=dist >= conv_tol)
                np.maximum(a["pv"], np.abs(b.v), out=a["pv"])
                np.maximum(a["pw"], np.abs(b.w), out=a["pw"])
                np.minimum(a["gap2"], lx * lx + ly * ly, out=a["gap2"])
                b.flag += flag
                if in_tail:
                    a["tail"] += dist
                    np.maximum(a["tail_max"], dist, out=a["tail_max"])
                    np.maximum(a["eth_tail"], np.abs(eth), out=a["eth_tail"])
                if j == n_rec - 1:
                    a["final"] = dist
        if recording:
            j += 1
        if k < n:
            for b in robots:
                if b.motion is not None and b.root.safe is None:
                    b.x, b.y, b.th = unicycle_step(b.x, b.y, b.th, b.v, b.w, dt)
                    b.c, b.s = math.cos(b.th), math.sin(b.th)
                else:
                    b.x, b.y, b.th = unicycle_core(NumpyOps, b.x, b.y, b.th, b.s, b.c, b.v, b.w, dt)
                    b.c, b.s = np.cos(b.th), np.sin(b.th)
    out: dict[str, FollowerBatch] = {}
    t_next = np.append(t_rec, np.nan)
    for b in followers:
        assert b.lead is not None
        a = acc[b.name]
        la = a["last_above"]
        conv = np.where(la < 0, t0, np.where(la == n_rec - 1, np.nan, t_next[np.minimum(la + 1, n_rec)]))
        out[b.name] = FollowerBatch(
            name=b.name,
            leader=b.lead.name,
            final_err=a["final"],
            tail_err=a["tail"] / n_tail,
            tail_max=a["tail_max"],
            rms_err=np.sqrt(a["d2"] / n_rec),
            e_theta_tail=a["eth_tail"],
            peak_v=a["pv"],
            peak_w=a["pw"],
            conv_time=conv,
            min_gap=np.sqrt(a["gap2"]),
            flag_frac=b.flag / n_rec,
        )
    final_pose = {
        b.name: tuple(np.broadcast_to(np.asarray(val, dtype=float), n_s).copy() for val in (b.x, b.y, b.th))
        for b in robots
    }
    return BatchResult(n_s, n, n_rec, out, final_pose, ic)  # type: ignore[arg-type]
