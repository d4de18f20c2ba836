"""Metrics and figures from a recording (any MCAP that follows the contract).

Metrics, per follower (all from the formation channel; ``dist`` = |(e_x, e_y)|, the
distance from the follower to its slot):

- ``final_err`` [m]: dist at the last record;
- ``tail_err`` [m]: mean dist over the tail window (the last ``tail_frac`` of the run,
  20 % by default), ``tail_max`` [m] its maximum;
- ``rms_err`` [m]: RMS of dist over the whole run;
- ``e_theta_tail`` [rad]: max |e_theta| over the tail window;
- ``peak_v`` [m/s], ``peak_w`` [rad/s]: max |v_cmd|, |w_cmd| (after saturation);
- ``chatter`` [1/s]: sign reversals of w_cmd's increments per second in the tail, the
  chattering the paper's Remark expects from sign() in (36); ``w_tv`` [rad/s^2]: total
  variation of w_cmd per second in the tail;
- ``conv_time`` [s]: first time after which dist stays under ``tol`` (0.05 m), or None;
- ``min_gap`` [m]: closest approach to the leader, min sqrt(l_x^2 + l_y^2);
- ``lost_frac``: fraction of records whose state is not ``ok`` (leader lost, stale pose);
- ``sat_frac``: fraction of the records in state ``ok`` where the actuator limits changed
  the command given to them (the safety filter's, else the law's; a failsafe's zero command is
  not saturation; ``lost_frac`` counts it);
- ``safety_frac``: fraction of the records in state ``ok`` where the safety filter changed the
  law's command; ``blocked`` and ``unreachable``: how many records say ``blocked`` (no safe
  speed reaches the slot) and ``slot_unreachable`` (the slot moves faster than v_max), and
  ``v_slot_max`` [m/s] the fastest the slot moved in those.

And over the whole fleet, from the pose channel (``closest_approach``): the closest approach
of any two robots [m], which pair and when, and each pair's distance at the start.

A gap in a robot's recorded poses longer than ``fleet.stale_after`` (``pose_gaps``: its agent died, a
hole in the stream, a robot given up on) is no data, not a robot at rest: in a `fleet up` recording the
formation records of a follower made while its own pose or the pose of the robot its slot is placed on was
older than stale_after are left out of every metric above (neither in formation nor stopped, nor ``lost_frac``),
the closest approach skips the instants a robot of the pair was not heard from, and ``gap_lines`` says each
gap with its cause from fleet up's agent records (``/<ns>/_run/agents``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from fleet.metric_defs import CONV_TOL_M, TAIL_FRAC
from fleet.record import Recording


@dataclass
class Metrics:
    follower: str
    leader: str
    law: str
    duration: float
    final_err: float
    tail_err: float
    tail_max: float
    rms_err: float
    e_theta_tail: float
    peak_v: float
    peak_w: float
    chatter: float
    w_tv: float
    conv_time: float | None
    min_gap: float
    lost_frac: float
    sat_frac: float
    safety_frac: float = math.nan
    blocked: int = 0
    unreachable: int = 0
    v_slot_max: float = math.nan
    segment: str = ""  # "t0-t1 s (formation vN)" when the run's formation changed (``segments``), else ""

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


def _min_gap(rec: Recording, follower: str, f: dict) -> float:
    """Closest approach to the leader [m]: from the records' (lx, ly) when every slot was placed on the
    leader's pose, else (root, reference, path frame, reattach: lx, ly are relative to something else)
    from the recorded poses, the leader's interpolated to the follower's instants."""
    gap = np.hypot(f["lx"], f["ly"])
    sources, leaders = f.get("source"), f.get("leaders")
    on_pose = (sources is None or all(x == "pose" for x in sources)) and (
        leaders is None or all(x == f["leader"] for x in leaders)
    )
    lp, fp = rec.poses.get(str(f["leader"])), rec.poses.get(follower)
    if on_pose or lp is None or fp is None or lp["t"].size < 2:
        return float(gap.min())
    xl, yl = np.interp(fp["t"], lp["t"], lp["x"]), np.interp(fp["t"], lp["t"], lp["y"])
    inside = (fp["t"] >= lp["t"][0]) & (fp["t"] <= lp["t"][-1])
    d = np.hypot(fp["x"] - xl, fp["y"] - yl)[inside]
    return float(d.min()) if d.size else float(gap.min())


def follower_metrics(
    rec: Recording, follower: str, tail_frac: float = TAIL_FRAC, tol: float = CONV_TOL_M, dw_eps: float = 0.0
) -> Metrics:
    """Metrics of one follower (see the module docstring).

    ``dw_eps`` [rad/s]: increments of w_cmd no larger than this count as zero for ``chatter``,
    so rounding noise on a converged, constant w is not counted as chattering (0: every change counts).
    """
    f = rec.formations[follower]
    t = f["t"]
    dist = np.hypot(f["ex"], f["ey"])
    t0, t1 = float(t[0]), float(t[-1])
    tail = t >= t1 - tail_frac * (t1 - t0)
    if not tail.any():
        tail[-1] = True
    w = f["w_cmd"][tail]
    dw = np.diff(w)
    tail_span = max(float(t[tail][-1] - t[tail][0]), 1e-9)
    nz = dw[np.abs(dw) > dw_eps]
    flips = int(np.count_nonzero(np.diff(np.sign(nz)) != 0)) if nz.size > 1 else 0
    above = np.nonzero(dist >= tol)[0]
    if above.size == 0:
        conv: float | None = t0
    elif above[-1] == dist.size - 1:
        conv = None
    else:
        conv = float(t[above[-1] + 1])
    states = f.get("state")
    ok = np.ones(t.size, bool) if states is None else np.asarray(states) == "ok"
    lost = 1.0 - float(ok.mean())
    v_law, w_law = f.get("v_law"), f.get("w_law")
    v_in, w_in = f.get("v_safe", v_law), f.get("w_safe", w_law)  # what the limits were given
    safety_frac = math.nan
    if v_in is not None and w_in is not None and ok.any() and np.isfinite(v_in[ok]).all():
        sat = (f["v_cmd"] != v_in) | (f["w_cmd"] != w_in)
        sat_frac = float(sat[ok].mean())
        if "v_safe" in f and v_law is not None and w_law is not None:
            acted = (f["v_safe"] != v_law) | (f["w_safe"] != w_law)
            safety_frac = float(acted[ok].mean())
    else:  # records without the law's raw command (the batch engine's), or a run never in control
        sat_frac = math.nan
    notes = f.get("note")
    blocked = unreachable = 0
    v_slot_max = math.nan
    if notes is not None:
        blocked = sum("blocked" in n for n in notes)
        unr = np.fromiter(("slot_unreachable" in n for n in notes), dtype=bool, count=len(notes))
        unreachable = int(unr.sum())
        if unreachable and "f1" in f and "f2" in f:
            v_slot_max = float(np.hypot(f["f1"], f["f2"])[unr].max())
    return Metrics(
        follower=follower,
        leader=str(f["leader"]),
        law=str(f.get("law", "li_xiao")),
        duration=t1 - t0,
        final_err=float(dist[-1]),
        tail_err=float(dist[tail].mean()),
        tail_max=float(dist[tail].max()),
        rms_err=float(math.sqrt(float(np.mean(dist**2)))),
        e_theta_tail=float(np.abs(f["e_theta"][tail]).max()),
        peak_v=float(np.abs(f["v_cmd"]).max()),
        peak_w=float(np.abs(f["w_cmd"]).max()),
        chatter=flips / tail_span,
        w_tv=float(np.abs(dw).sum()) / tail_span,
        conv_time=conv,
        min_gap=_min_gap(rec, follower, f),
        lost_frac=lost,
        sat_frac=sat_frac,
        safety_frac=safety_frac,
        blocked=blocked,
        unreachable=unreachable,
        v_slot_max=v_slot_max,
    )


@dataclass
class Gap:
    """A stretch without a pose of ``robot``: from its last pose at ``t0`` [s] to the next at ``t1`` [s] (or the
    recording's end, ``to_end``); ``cause``: what fleet up's agent records say of it ("" when they say nothing)."""

    robot: str
    t0: float
    t1: float
    to_end: bool = False
    cause: str = ""

    @property
    def length(self) -> float:
        return self.t1 - self.t0


def _recording_end(rec: Recording) -> float:
    ends = [float(p["t"][-1]) for p in rec.poses.values() if p["t"].size]
    ends += [float(f["t"][-1]) for f in rec.formations.values() if f["t"].size]
    return max(ends) if ends else 0.0


def _cause(rec: Recording, robot: str, t0: float, t1: float) -> str:
    """What the agent records of ``robot`` between ``t0`` and ``t1`` [s] say, in words."""
    said = []
    for e in rec.agent_events:
        if e.robot != robot or not t0 - 1.0 <= e.t <= t1 + 0.5:
            continue
        how = f"killed by {e.signal}" if e.signal else f"exited with status {e.exit_code}"
        if e.event == "died":
            said.append(f"its {e.agent} {how} at t = {e.t:.2f} s")
        elif e.event == "restarted":
            said.append(f"restarted at t = {e.t:.2f} s")
        else:
            said.append(f"fleet up gave up on it at t = {e.t:.2f} s")
    return "; ".join(said)


def pose_gaps(rec: Recording, limit: float | None = None) -> list[Gap]:
    """Every stretch longer than ``limit`` [s] (default: the run's ``stale_after``) without a recorded pose of a
    robot of a `fleet up` recording, from the run's start to the recording's end (a simulated run has none)."""
    if rec.metadata.get("source") != "fleet up":
        return []
    limit = stale_after(rec) if limit is None else limit
    end = _recording_end(rec)
    out = []
    for robot in sorted(rec.poses):
        t = rec.poses[robot]["t"]
        t = t[t >= 0.0]
        if t.size == 0:
            continue
        d = np.diff(t)
        for k in np.nonzero(d > limit)[0]:
            a, b = float(t[k]), float(t[k + 1])
            out.append(Gap(robot, a, b, False, _cause(rec, robot, a, b)))
        if end - float(t[-1]) > limit:
            a = float(t[-1])
            out.append(Gap(robot, a, end, True, _cause(rec, robot, a, end)))
    return out


def gap_lines(rec: Recording, gaps: list[Gap] | None = None) -> list[str]:
    """One line per gap: "f1: no pose for 2.10 s from t = 40.30 s (its sim_robot killed by SIGKILL ...)"."""
    gaps = pose_gaps(rec) if gaps is None else gaps
    lines = [f"fleet up's agent records: {len(rec.agent_events)}"] if rec.agent_events else []
    for e in rec.agent_events:
        lines.append(f"  t = {e.t:7.2f} s  {e.agent} {e.robot}: {e.event}" + (f": {e.text}" if e.text else ""))
    for g in gaps:
        span = f"to the end ({g.length:.2f} s)" if g.to_end else f"for {g.length:.2f} s"
        why = f" ({g.cause})" if g.cause else ""
        lines.append(f"{g.robot}: no pose {span} from t = {g.t0:.2f} s{why}: no data, not a robot at rest")
    return lines


def _in_gaps(t: np.ndarray, gaps: list[Gap], limit: float) -> np.ndarray:
    """Which instants ``t`` [s] fall where the robot's last pose was older than ``limit``: in (t0 + limit, t1)."""
    out = np.zeros(t.size, bool)
    for g in gaps:
        out |= (t > g.t0 + limit) & (t < g.t1 if not g.to_end else t >= g.t0 + limit)
    return out


def _without_gaps(rec: Recording) -> Recording:
    """``rec`` with every follower's records made while its own pose or its slot's robot's was a gap left out."""
    gaps = pose_gaps(rec)
    if not gaps:
        return rec
    limit = stale_after(rec)
    by_robot: dict[str, list[Gap]] = {}
    for g in gaps:
        by_robot.setdefault(g.robot, []).append(g)
    part = Recording(
        rec.path, poses=rec.poses, metadata=rec.metadata, truncated=rec.truncated, changes=rec.changes,
        agent_events=rec.agent_events, recorder=rec.recorder,
    )  # fmt: skip
    for name, f in rec.formations.items():
        t = f["t"]
        drop = _in_gaps(t, by_robot.get(name, []), limit)
        leaders = f.get("leaders") or [f["leader"]] * t.size
        for lead in set(leaders):
            if lead in by_robot:
                mine = np.fromiter((x == lead for x in leaders), dtype=bool, count=t.size)
                drop |= mine & _in_gaps(t, by_robot[lead], limit)
        keep = ~drop
        if not keep.any():
            continue
        if keep.all():
            part.formations[name] = f
            continue
        idx = np.nonzero(keep)[0]
        part.formations[name] = {
            k: (v[keep] if isinstance(v, np.ndarray) else [v[i] for i in idx] if isinstance(v, list) else v)
            for k, v in f.items()
        }
    return part


def metrics(rec: Recording) -> list[Metrics]:
    """Every follower's metrics; when the formation changed during the run (``rec.changes``), per segment
    between the changes (``segments``), segment by segment, each labelled, with the leader of that tree.
    Records made in a gap of the poses (``pose_gaps``) are no data: left out."""
    rec = _without_gaps(rec)
    if not rec.changes:
        return [follower_metrics(rec, name) for name in rec.followers]
    out = []
    for lo, hi, version, leaders in segments(rec):
        part = _between(rec, lo, hi)
        label = f"{_t(lo)}-{_t(hi)} s (v{version})"
        for name in _ordered(part.followers, leaders):
            m = follower_metrics(part, name)
            m.segment = label
            m.leader = leaders.get(name) or m.leader
            out.append(m)
    return out


def _t(x: float) -> str:
    return ("start" if x < 0 else "end") if math.isinf(x) else f"{x:.2f}"


def _ordered(names: list[str], leaders: dict[str, str | None]) -> list[str]:
    """``names`` leaders-first in the segment's tree (the records' order when the tree is not known)."""
    from fleet import formation

    try:
        order = formation.order(leaders)
    except (formation.FormationError, KeyError):
        return names
    rank = {n: i for i, n in enumerate(order)}
    return sorted(names, key=lambda n: rank.get(n, len(rank)))


def segments(rec: Recording) -> list[tuple[float, float, int, dict[str, str | None]]]:
    """The stretches of the run between formation changes: (from, to) [s, recording time; the first from
    -inf, the last to +inf], the formation's version, and each follower's leader in it (the scenario's for
    version 0, from the recording's ``fleet`` metadata, else what its records name)."""
    cuts = [(c.t, c.version, {s.name: s.leader for s in c.robots}) for c in rec.changes]
    first = _initial_leaders(rec)
    out = []
    lo, version, leaders = -math.inf, 0, first
    for t, v, tree in cuts:
        out.append((lo, t, version, leaders))
        lo, version, leaders = t, v, tree
    out.append((lo, math.inf, version, leaders))
    return out


def _initial_leaders(rec: Recording) -> dict[str, str | None]:
    try:
        import yaml

        sc = yaml.safe_load(rec.metadata.get("scenario_yaml", "")) or {}
        return {str(r["name"]): r.get("leader") for r in sc.get("robots", []) if isinstance(r, dict) and "name" in r}
    except Exception:  # a scenario text we cannot read: the records say their leader
        return {}


def _between(rec: Recording, lo: float, hi: float) -> Recording:
    """The recording's formation records with lo <= t < hi [s] (poses as they are)."""
    part = Recording(rec.path, poses=rec.poses, metadata=rec.metadata, truncated=rec.truncated)
    for name, f in rec.formations.items():
        keep = (f["t"] >= lo) & (f["t"] < hi)
        if not keep.any():
            continue
        idx = np.nonzero(keep)[0]
        g = {k: (v[keep] if isinstance(v, np.ndarray) else [v[i] for i in idx] if isinstance(v, list) else v)
             for k, v in f.items()}  # fmt: skip
        if isinstance(g.get("leaders"), list) and g["leaders"]:
            g["leader"] = g["leaders"][0]
        part.formations[name] = g
    return part


@dataclass
class Approach:
    """The closest two robots came [m], which two (``a``, ``b``), when [s, recording time], and
    ``pairs``: every pair's (closest [m], at the start [m])."""

    d: float
    a: str
    b: str
    t: float
    pairs: dict[tuple[str, str], tuple[float, float]]


def closest_approach(rec: Recording) -> Approach | None:
    """Closest approach over every pair of robots, from the recorded poses.

    Poses of `fleet sim` share their instants; a distributed run's do not, so each robot's
    position is interpolated (linearly) on the instants of the robot recorded most often,
    within the span every robot was recorded.  None with fewer than two robots.
    """
    names = sorted(n for n, p in rec.poses.items() if p["t"].size)
    if len(names) < 2:
        return None
    t0 = max(float(rec.poses[n]["t"][0]) for n in names)
    t1 = min(float(rec.poses[n]["t"][-1]) for n in names)
    ref = max(names, key=lambda n: rec.poses[n]["t"].size)
    grid = rec.poses[ref]["t"]
    grid = grid[(grid >= t0) & (grid <= t1)]
    if grid.size == 0:
        return None
    xy = {}
    for n in names:
        p = rec.poses[n]
        if p["t"].size == grid.size and np.array_equal(p["t"], grid):
            xy[n] = (p["x"], p["y"])
        else:
            xy[n] = (np.interp(grid, p["t"], p["x"]), np.interp(grid, p["t"], p["y"]))
    # an instant where a robot was not heard from for longer than stale_after is no data (``pose_gaps``)
    gaps = pose_gaps(rec)
    limit = stale_after(rec) if gaps else 0.0
    heard = {n: ~_in_gaps(grid, [g for g in gaps if g.robot == n], limit) for n in names}
    best = Approach(math.inf, "", "", math.nan, {})
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            raw = np.hypot(xy[a][0] - xy[b][0], xy[a][1] - xy[b][1])
            d = np.where(heard[a] & heard[b], raw, np.inf)
            if not np.isfinite(d).any():
                continue
            k = int(np.argmin(d))
            best.pairs[(a, b)] = (float(d[k]), float(raw[0]))
            if d[k] < best.d:
                best.d, best.a, best.b, best.t = float(d[k]), a, b, float(grid[k])
    return best


def too_close(ap: Approach | None, min_distance: float, tol: float) -> list[str]:
    """The pairs that broke the safety rule, in words: a pair that started at least ``min_distance``
    [m] apart came closer than ``min_distance - tol``, or a pair that started closer came closer than
    it started, minus ``tol`` [m]."""
    if ap is None:
        return []
    bad = []
    for (a, b), (d, d0) in ap.pairs.items():
        floor = min_distance if d0 >= min_distance else d0
        if not d >= floor - tol:  # NaN counts as broken
            bad.append(f"{a}-{b}: {d:.3f} m (started {d0:.3f} m apart)")
    return bad


def approach_line(ap: Approach | None) -> str:
    if ap is None:
        return "closest approach: fewer than two robots recorded"
    return f"closest approach of any two robots: {ap.d:.3f} m ({ap.a} and {ap.b}, at t = {ap.t:.2f} s)"


COLUMNS = [
    ("follower", "follower", "{}"),
    ("leader", "leader", "{}"),
    ("final_err", "final err [m]", "{:.3f}"),
    ("tail_err", "tail err [m]", "{:.3f}"),
    ("rms_err", "RMS err [m]", "{:.3f}"),
    ("e_theta_tail", "|e_th| tail [rad]", "{:.3f}"),
    ("peak_v", "peak |v| [m/s]", "{:.2f}"),
    ("peak_w", "peak |w| [rad/s]", "{:.2f}"),
    ("chatter", "chatter [1/s]", "{:.1f}"),
    ("min_gap", "min gap [m]", "{:.2f}"),
    ("sat_frac", "saturated", "{:.1%}"),
    ("safety_frac", "safety", "{:.1%}"),
    ("blocked", "blocked", "{:d}"),
    ("unreachable", "unreachable", "{:d}"),
    ("lost_frac", "not ok", "{:.1%}"),
]


def _fmt(m: Metrics, key: str, fmt: str) -> str:
    val = getattr(m, key)
    return "-" if val is None or (isinstance(val, float) and math.isnan(val)) else fmt.format(val)


def table_rows(ms: list[Metrics]) -> tuple[list[str], list[list[str]]]:
    """The table's headers and rows; a "segment" column first when the formation changed during the run."""
    cols = ([("segment", "segment", "{}")] if any(m.segment for m in ms) else []) + COLUMNS
    return [c[1] for c in cols], [[_fmt(m, k, f) for k, _, f in cols] for m in ms]


def summary_line(m: Metrics) -> str:
    conv = "never" if m.conv_time is None else f"{m.conv_time:.1f} s"
    return (
        f"{m.follower} (follows {m.leader}, {m.law}): final error {m.final_err:.3f} m, tail {m.tail_err:.3f} m, "
        f"RMS {m.rms_err:.3f} m, |e_theta| tail {m.e_theta_tail:.3f} rad, peak |v| {m.peak_v:.2f} m/s, "
        f"|w| {m.peak_w:.2f} rad/s, within {CONV_TOL_M} m: {conv}, min gap {m.min_gap:.2f} m"
        + (f", safety filter acted {m.safety_frac:.1%}" if m.safety_frac > 0 else "")
        + (f", blocked {m.blocked} records" if m.blocked else "")
        + (
            f", slot unreachable in {m.unreachable} records (it needs up to {m.v_slot_max:.2f} m/s)"
            if m.unreachable
            else ""
        )
    )


# --------------------------------------------------------------------------- figures


def _decimate(n: int, target: int = 4000) -> slice:
    return slice(None, None, max(1, n // target))


def plot(rec: Recording, out: str | Path) -> list[Path]:
    """Per follower: the paper's four stacked plots and the trajectory plot; returns the files."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []
    title = rec.metadata.get("scenario", Path(rec.path).stem)
    for name in rec.followers:
        f = rec.formations[name]
        lead = str(f["leader"])
        t = f["t"]
        s = _decimate(t.size)
        fig, ax = plt.subplots(4, 1, sharex=True, figsize=(7, 8.5))
        ax[0].plot(t[s], f["lx"][s], label="$l_x$")
        ax[0].plot(t[s], f["lx_d"][s], "--", label="$l_x^d$")
        ax[0].set_ylabel("$l_x$ [m]")
        ax[1].plot(t[s], f["ly"][s], label="$l_y$")
        ax[1].plot(t[s], f["ly_d"][s], "--", label="$l_y^d$")
        ax[1].set_ylabel("$l_y$ [m]")
        l_act = np.hypot(f["lx"], f["ly"])
        ax[2].plot(t[s], np.hypot(f["ex"], f["ey"])[s], label="slot error $|e|$")
        ax[2].plot(t[s], (l_act - f["l_d"])[s], label="$l - l^d$")
        ax[2].set_ylabel("distance error [m]")
        ax[3].plot(t[s], f["e_theta"][s], label=r"$e_\theta$")
        ax[3].set_ylabel(r"$e_\theta$ [rad]")
        ax[3].set_xlabel("t [s]")
        for a in ax:
            a.grid(alpha=0.3)
            a.legend(loc="upper right", fontsize=8)
        ax[0].set_title(f"{title}: {name} following {lead} ({f.get('law', 'li_xiao')})")
        fig.tight_layout()
        p = out / f"{name}_states.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        files.append(p)

        fig, a = plt.subplots(figsize=(7, 6.5))
        for robot, style, mk in ((lead, "-", "*"), (name, "-", "o")):
            if robot not in rec.poses:
                continue
            pz = rec.poses[robot]
            x, y = pz["x"], pz["y"]
            sm = _decimate(x.size, 40)
            sl = _decimate(x.size)  # a 1 ms run has 60,000 points; 4,000 draw the same line, much faster
            (line,) = a.plot(x[sl], y[sl], style, lw=1, label=f"{robot} ({mk})")
            a.plot(x[sm], y[sm], mk, color=line.get_color(), ms=5, mfc="none" if mk == "o" else None)
            a.annotate("ini", (x[0], y[0]), textcoords="offset points", xytext=(4, 4), fontsize=8)
            a.annotate("end", (x[-1], y[-1]), textcoords="offset points", xytext=(4, 4), fontsize=8)
            a.plot([x[0]], [y[0]], "s", color=line.get_color(), ms=7)
            a.plot([x[-1]], [y[-1]], "X", color=line.get_color(), ms=8)
        a.set_aspect("equal", adjustable="datalim")
        a.set_xlabel("x [m, east]")
        a.set_ylabel("y [m, north]")
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
        a.set_title(f"{title}: trajectories ({lead} *, {name} o; square = start, X = end)")
        fig.tight_layout()
        p = out / f"{name}_trajectory.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        files.append(p)
    if len(rec.poses) > 2:
        files.append(_plot_all(rec, out, title, plt))
    return files


def _plot_all(rec: Recording, out: Path, title: str, plt) -> Path:
    """Every robot's path in one figure, with the formation drawn at a few instants."""
    fig, a = plt.subplots(figsize=(8, 7))
    names = list(rec.poses)
    for name in names:
        pz = rec.poses[name]
        sl = _decimate(pz["x"].size)
        a.plot(pz["x"][sl], pz["y"][sl], lw=1, label=name)
        a.plot([pz["x"][0]], [pz["y"][0]], "s", color=a.lines[-1].get_color(), ms=5)
    t_end = min(float(p["t"][-1]) for p in rec.poses.values())
    for tk in np.linspace(0.0, t_end, 6):
        for f in rec.followers:
            lead = rec.leader_of(f)
            if lead not in rec.poses:
                continue
            pf, pl = rec.poses[f], rec.poses[lead]
            i, j = np.searchsorted(pf["t"], tk), np.searchsorted(pl["t"], tk)
            i, j = min(i, pf["t"].size - 1), min(j, pl["t"].size - 1)
            a.plot([pl["x"][j], pf["x"][i]], [pl["y"][j], pf["y"][i]], "k-", lw=0.6, alpha=0.5)
    a.set_aspect("equal", adjustable="datalim")
    a.set_xlabel("x [m, east]")
    a.set_ylabel("y [m, north]")
    a.grid(alpha=0.3)
    a.legend(fontsize=8)
    a.set_title(f"{title}: all robots (square = start; grey: leader-follower links at 6 instants)")
    fig.tight_layout()
    p = out / "formation.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


# --------------------------------------------------------------------------- what the recording lost

WARN_LOST_FRAC = 0.01  # warn when a robot's streams lost more than this share of their messages
DEFAULT_STALE_S = 0.5  # the hole threshold when the recording does not say its fleet.stale_after


@dataclass
class StreamLoss:
    """One robot's recorded streams: messages ``lost`` (missing ``seq`` numbers, pose and formation) of
    ``expected`` (received + lost), and the longest stretch without a pose, ``hole_s`` [s], from ``hole_t``
    [s since the run's start]."""

    robot: str
    lost: int
    expected: int
    hole_s: float
    hole_t: float | None
    no_seq: int = 0  # messages without a seq number (gaps among them cannot be counted)


def _gaps(seqs: list[int | None]) -> int:
    lost, last = 0, None
    for s in seqs:
        if s is None:
            continue
        if last is not None and s > last:
            lost += s - last - 1
        last = s
    return lost


def stream_losses(rec: Recording) -> list[StreamLoss]:
    """Per robot, what its recorded streams lost: the recorder's own figures when the file has them (a
    finished `fleet up` recording), else recomputed from the messages' ``seq`` and the poses' ``t``."""
    stats = rec.recorder
    out: dict[str, StreamLoss] = {}
    robots = stats.get("robots") if isinstance(stats.get("robots"), dict) else None
    chans = stats.get("channels") if isinstance(stats.get("channels"), dict) else None
    if robots is not None and chans is not None:
        for name, r in robots.items():
            if isinstance(r, dict):
                hole = r.get("longest_hole_s")
                t = r.get("hole_from_t")
                out[name] = StreamLoss(
                    name,
                    0,
                    0,
                    float(hole) if isinstance(hole, int | float) else math.nan,
                    float(t) if isinstance(t, int | float) else None,
                )
        for topic, c in chans.items():
            parts = topic.strip("/").split("/")
            if len(parts) < 2 or not isinstance(c, dict) or parts[-2] not in out:
                continue
            lost, got, bare = c.get("lost", 0), c.get("received", 0), c.get("no_seq", 0)
            if isinstance(lost, int) and isinstance(got, int) and isinstance(bare, int):
                out[parts[-2]].lost += lost
                out[parts[-2]].expected += lost + got
                out[parts[-2]].no_seq += bare
        return list(out.values())
    names = sorted(set(rec.poses) | set(rec.formations))
    for name in names:
        lost = sum(_gaps(rec.seqs.get((name, k), [])) for k in ("pose", "formation"))
        got = len(rec.seqs.get((name, "pose"), [])) + len(rec.seqs.get((name, "formation"), []))
        hole, at = 0.0, None
        p = rec.poses.get(name)
        if p is not None and p["t"].size > 1:
            t = p["t"][p["t"] >= 0.0] if rec.metadata.get("source") == "fleet up" else p["t"]
            if t.size > 1:
                d = np.diff(t)
                k = int(np.argmax(d))
                hole, at = float(d[k]), float(t[k])
        bare = sum(rec.seqs.get((name, k), []).count(None) for k in ("pose", "formation"))
        out[name] = StreamLoss(name, lost, lost + got, hole, at, bare)
    return list(out.values())


def stale_after(rec: Recording) -> float:
    """The run's ``fleet.stale_after`` [s] as the recording says it (the hole threshold)."""
    v = rec.recorder.get("stale_after_s")
    if isinstance(v, int | float) and v > 0:
        return float(v)
    try:
        import yaml

        sc = yaml.safe_load(rec.metadata.get("scenario_yaml", "")) or {}
        v = sc.get("fleet", {}).get("stale_after")
        if isinstance(v, int | float) and not isinstance(v, bool) and v > 0:
            return float(v)
    except Exception:  # a scenario text we cannot read: the default
        pass
    return DEFAULT_STALE_S


def long_holes(rec: Recording, limit: float | None = None) -> list[StreamLoss]:
    """The robots whose recorded pose stream has a hole longer than ``limit`` (default: ``stale_after``)."""
    limit = stale_after(rec) if limit is None else limit
    return [s for s in stream_losses(rec) if not s.hole_s <= limit]


def loss_lines(rec: Recording, name: str = "") -> list[str]:
    """`fleet report`'s and `fleet up`'s lines on lost data: per robot, lost messages and the longest hole,
    then a warning per robot above the thresholds (a share ``WARN_LOST_FRAC`` lost, a hole > stale_after)."""
    if rec.metadata.get("source") != "fleet up" and not rec.recorder:
        return []  # a simulated run: nothing travelled, nothing was lost
    limit = stale_after(rec)
    lines, warn = [], []
    rej = rec.recorder.get("rejected_total")
    for s in sorted(stream_losses(rec), key=lambda s: s.robot):
        at = "" if s.hole_t is None else f" from t = {s.hole_t:.2f} s"
        lost = f"lost {s.lost} of {s.expected} messages"
        if s.no_seq:
            lost += f" ({s.no_seq} without a seq number: gaps among them not counted)"
        lines.append(f"  {s.robot}: {lost}; longest hole {s.hole_s:.3f} s{at}")
        if s.expected and s.lost > WARN_LOST_FRAC * s.expected:
            warn.append(f"warning: {s.robot}: {s.lost} of {s.expected} messages lost ({s.lost / s.expected:.1%})")
        if not s.hole_s <= limit:
            warn.append(f"warning: {s.robot}: no pose recorded for {s.hole_s:.2f} s{at} (> stale_after {limit:g} s)")
    head = f"recorded streams{' of ' + name if name else ''}:"
    if isinstance(rej, int) and rej:
        head += f" {rej} messages rejected by the recorder (not the contract)"
    return [head, *lines, *warn]


def file_notes(rec: Recording, path: str | Path) -> list[str]:
    """Notes on the file itself: malformed records skipped, a file cut short that needs `fleet repair`."""
    out = []
    if rec.skipped:
        out.append(f"{path}: skipped {rec.skipped} malformed records")
    if rec.truncated:
        out.append(
            f"{path}: needs repair for standard MCAP readers ({rec.problem or 'no footer'}); "
            f"`fleet repair {path}` rewrites every complete message into a valid file"
        )
    return out
