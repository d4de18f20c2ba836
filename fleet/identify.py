"""Fitting a rover response model (``fleet.dynamics``, D1-D3) to a recording: commanded vs measured (v, w).

Inputs are two time series per robot: the commands it was sent (the formation records' ``v_cmd``,
``w_cmd`` at their ``t`` [s]; a command holds until the next, zero-order hold) and what it drove
(the poses' measured ``v``, ``w`` at their ``t``: on a rover, its telemetry at 25 Hz).  The commands
are replayed on a uniform grid of ``dt`` [s] through every model of a parameter grid at once (numpy,
one vector per grid point), and each model's output is compared with the measurement at the grid
instant nearest each pose's stamp (so the pose rate and the command rate need not match).

Per channel, the grid is the dead time (D1, in steps of ``dt``; one dead time shared by v and w,
chosen by the sum of both channels' unexplained variance), the rate limit (D2: none, or a log grid)
and the lag's time constant (D3: 0, or a log grid).  The fit's error is the RMS residual and the share
of the measured variance the model explains (R^2 = 1 - SS_res / SS_tot about the mean), also for the
ideal unicycle (measured = commanded) to compare with.

The model on the grid is (D2) as an exact rate-limited tracker of the held input and (D3) as the exact
discretisation of a first-order lag with its input held over each step; ``fleet.dynamics`` integrates
the ramp exactly, a difference of order dt * rate (a few mm/s at dt = 0.02 s, rate 1 m/s^2).

Pure: numpy only, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

DT = 0.02  # [s] the replay grid (and the dead time's resolution)
DEAD_TIMES_S = tuple(round(i * DT, 6) for i in range(0, 31))  # 0 .. 0.6 s
TAUS_S = (0.0, *np.geomspace(0.02, 2.0, 21).round(4).tolist())  # 0 = no lag
RATES = (math.inf, *np.geomspace(0.25, 16.0, 19).round(4).tolist())  # [unit/s^2]; inf = no rate limit


@dataclass(frozen=True)
class ChannelFit:
    """One channel's fit: its model (``tau`` [s], ``rate_max`` [unit/s^2], None = none) and its error."""

    tau: float
    rate_max: float | None
    rms: float  # RMS residual of the model [m/s or rad/s]
    r2: float  # share of the measured variance the model explains
    rms_ideal: float  # RMS residual of the ideal unicycle (measured = commanded)
    r2_ideal: float
    samples: int


@dataclass(frozen=True)
class Fit:
    """The fitted model (``fleet.dynamics.DynamicsParams``' fields) and both channels' error."""

    dead_time: float
    v: ChannelFit
    w: ChannelFit

    def params(self) -> dict[str, float | None]:
        """As a scenario's ``dynamics:`` section."""
        return {
            "tau_v": self.v.tau,
            "tau_w": self.w.tau,
            "dead_time": self.dead_time,
            "a_max": self.v.rate_max,
            "alpha_max": self.w.rate_max,
        }

    def as_dict(self) -> dict[str, object]:
        return {"dynamics": self.params(), "v": asdict(self.v), "w": asdict(self.w)}


def _grid_ss(
    c: np.ndarray,
    m_idx: np.ndarray,
    m_val: np.ndarray,
    dt: float,
    dead: np.ndarray,
    tau: np.ndarray,
    rate: np.ndarray,
) -> np.ndarray:
    """Sum of squared residuals of every (dead, tau, rate) model (flat arrays of one length P).

    ``c`` the held command on the grid (c[k] over [k dt, (k + 1) dt)); ``m_idx`` the grid index of each
    measurement (sorted), ``m_val`` its value.  The model starts at rest in the first command's state."""
    n_dead = np.round(dead / dt).astype(np.int64)
    a = np.where(tau > 0.0, 1.0 - np.exp(-dt / np.where(tau > 0.0, tau, 1.0)), 1.0)
    step = np.where(np.isfinite(rate), rate * dt, np.inf)
    y = np.full(dead.shape, m_val[0] if len(m_val) else c[0])
    r = y.copy()
    ss = np.zeros(dead.shape)
    k_max = int(m_idx[-1]) if len(m_idx) else -1
    j = 0
    n_m = len(m_idx)
    # y[k] is the output at the grid instant k dt (the state before step k's update)
    for k in range(k_max + 1):
        while j < n_m and m_idx[j] == k:
            d = y - m_val[j]
            ss += d * d
            j += 1
        u = c[np.maximum(k - n_dead, 0)]
        r += np.clip(u - r, -step, step)
        y += a * (r - y)
    return ss


def _held(t_cmd: np.ndarray, cmd: np.ndarray, t0: float, n: int, dt: float) -> np.ndarray:
    """The command held from each instant on (zero-order hold), sampled at t0 + k dt for k < n."""
    grid = t0 + dt * np.arange(n)
    i = np.searchsorted(t_cmd, grid, side="right") - 1
    return cmd[np.clip(i, 0, len(cmd) - 1)]


def fit(
    t_cmd: np.ndarray,
    v_cmd: np.ndarray,
    w_cmd: np.ndarray,
    t_meas: np.ndarray,
    v_meas: np.ndarray,
    w_meas: np.ndarray,
    use: np.ndarray | None = None,
    dt: float = DT,
    dead_times: tuple[float, ...] = DEAD_TIMES_S,
    taus: tuple[float, ...] = TAUS_S,
    rates_v: tuple[float, ...] = RATES,
    rates_w: tuple[float, ...] = RATES,
) -> Fit:
    """Fit (D1)-(D3) to commands (``t_cmd`` [s] sorted, ``v_cmd`` [m/s], ``w_cmd`` [rad/s]) and measurements
    (``t_meas``, ``v_meas``, ``w_meas``); ``use`` (per measurement, bool) marks the ones to score (e.g. where
    the robot was in control).  Measurements before the first command or after the last are not scored."""
    t_cmd, t_meas = np.asarray(t_cmd, float), np.asarray(t_meas, float)
    if len(t_cmd) < 2 or len(t_meas) < 2:
        raise ValueError("too few commands or measurements to fit a model")
    t0 = float(t_cmd[0])
    n = math.floor((float(t_cmd[-1]) - t0) / dt) + 1
    idx = np.round((t_meas - t0) / dt).astype(np.int64)
    ok = (idx >= 0) & (idx < n) & np.isfinite(v_meas) & np.isfinite(w_meas)
    if use is not None:
        ok &= np.asarray(use, bool)
    if ok.sum() < 10:
        raise ValueError("fewer than 10 measurements to score the fit")
    idx, vm, wm = idx[ok], np.asarray(v_meas, float)[ok], np.asarray(w_meas, float)[ok]
    order = np.argsort(idx, kind="stable")
    idx, vm, wm = idx[order], vm[order], wm[order]
    cv = _held(t_cmd, np.asarray(v_cmd, float), t0, n, dt)
    cw = _held(t_cmd, np.asarray(w_cmd, float), t0, n, dt)
    dead_g, tau_g, rate_g = np.meshgrid(np.array(dead_times), np.array(taus), np.array(rates_v), indexing="ij")
    ss_v = _grid_ss(cv, idx, vm, dt, dead_g.ravel(), tau_g.ravel(), rate_g.ravel()).reshape(dead_g.shape)
    dead_g, tau_g, rate_g = np.meshgrid(np.array(dead_times), np.array(taus), np.array(rates_w), indexing="ij")
    ss_w = _grid_ss(cw, idx, wm, dt, dead_g.ravel(), tau_g.ravel(), rate_g.ravel()).reshape(dead_g.shape)
    tot_v = float(np.sum((vm - vm.mean()) ** 2)) or 1.0
    tot_w = float(np.sum((wm - wm.mean()) ** 2)) or 1.0
    best_v = ss_v.reshape(len(dead_times), -1).min(axis=1)
    best_w = ss_w.reshape(len(dead_times), -1).min(axis=1)
    i_dead = int(np.argmin(best_v / tot_v + best_w / tot_w))  # one dead time for both channels
    m = len(idx)
    # the ideal unicycle: the command itself at each measurement's grid instant
    ideal_v = float(np.sum((cv[idx] - vm) ** 2))
    ideal_w = float(np.sum((cw[idx] - wm) ** 2))

    def channel(ss: np.ndarray, rates: tuple[float, ...], tot: float, ideal: float) -> ChannelFit:
        j_tau, j_rate = np.unravel_index(int(np.argmin(ss[i_dead])), ss[i_dead].shape)
        s = float(ss[i_dead][j_tau, j_rate])
        rate = float(rates[j_rate])
        return ChannelFit(
            tau=float(taus[j_tau]),
            rate_max=None if math.isinf(rate) else rate,
            rms=math.sqrt(s / m),
            r2=1.0 - s / tot,
            rms_ideal=math.sqrt(ideal / m),
            r2_ideal=1.0 - ideal / tot,
            samples=m,
        )

    return Fit(
        float(dead_times[i_dead]), channel(ss_v, rates_v, tot_v, ideal_v), channel(ss_w, rates_w, tot_w, ideal_w)
    )


def scored(t_cmd: np.ndarray, ok_cmd: np.ndarray, t_meas: np.ndarray) -> np.ndarray:
    """Per measurement: was the robot in control (the latest command before it ``ok``, and one exists)?"""
    i = np.searchsorted(t_cmd, t_meas, side="right") - 1
    return (i >= 0) & np.asarray(ok_cmd, bool)[np.clip(i, 0, len(t_cmd) - 1)]


def table(fit_: Fit) -> list[str]:
    """The fit as lines of text: the model as a ``dynamics:`` section, then each channel's error."""
    p = fit_.params()
    sec = ", ".join(f"{k}: {'null' if x is None else f'{x:.3g}'}" for k, x in p.items())
    lines = [f"dynamics: {{{sec}}}", "channel  RMS residual      explained   (ideal unicycle: RMS, explained)"]
    for name, c, unit in (("v", fit_.v, "m/s"), ("w", fit_.w, "rad/s")):
        lines.append(
            f"{name:<8} {c.rms:.4f} {unit:<6}    {100 * c.r2:6.1f} %    ({c.rms_ideal:.4f} {unit}, {100 * c.r2_ideal:.1f} %)"
        )
    return lines
