"""Animation of a recording: robots as oriented triangles, their slots and trails.

Works from any recording that follows the contract (poses; formation records add
the slots).  Writes a GIF with Pillow (a matplotlib dependency), or an MP4 where
matplotlib finds ffmpeg.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from fleet.record import Recording


def _triangle(x: float, y: float, th: float, size: float) -> np.ndarray:
    """Vertices [m; world ENU] of a triangle pointing along heading th [rad]."""
    pts = np.array([[1.0, 0.0], [-0.6, 0.5], [-0.6, -0.5]]) * size
    c, s = np.cos(th), np.sin(th)
    return pts @ np.array([[c, s], [-s, c]]) + [x, y]


def animate(
    rec: Recording,
    out: str | Path,
    fps: int = 10,
    max_frames: int = 200,
    trail_s: float = 15.0,
    progress: Callable[[int, int], None] | None = None,
) -> Path:
    """Write the animation to ``out`` (.gif or .mp4); returns the path.  ``progress(frame, frames)`` is called
    as each frame is written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import animation
    from matplotlib.patches import Polygon

    out = Path(out)
    if out.suffix.lower() not in (".gif", ".mp4"):
        raise ValueError(f"{out}: want a .gif or .mp4 file name")
    names = list(rec.poses)
    if not names:
        raise ValueError(f"{rec.path}: no poses to animate")
    t0 = max(float(rec.poses[n]["t"][0]) for n in names)
    t1 = min(float(rec.poses[n]["t"][-1]) for n in names)
    frames = np.linspace(t0, t1, max(2, min(max_frames, int((t1 - t0) * fps) + 1)))
    allx = np.concatenate([rec.poses[n]["x"] for n in names])
    ally = np.concatenate([rec.poses[n]["y"] for n in names])
    span = max(float(np.ptp(allx)), float(np.ptp(ally)), 1.0)
    size = 0.03 * span + 0.1

    fig, ax = plt.subplots(figsize=(6.4, 6.0))
    ax.set_xlim(allx.min() - 0.1 * span, allx.max() + 0.1 * span)
    ax.set_ylim(ally.min() - 0.1 * span, ally.max() + 0.1 * span)
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.set_xlabel("x [m, east]")
    ax.set_ylabel("y [m, north]")
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    tris: dict[str, Polygon] = {}
    trails, slots, links = {}, {}, {}
    for i, n in enumerate(names):
        col = colors[i % len(colors)]
        tris[n] = Polygon(_triangle(0, 0, 0, size), closed=True, color=col, label=n)
        ax.add_patch(tris[n])
        (trails[n],) = ax.plot([], [], "-", color=col, lw=1, alpha=0.6)
    for i, f in enumerate(rec.followers):
        col = colors[names.index(f) % len(colors)] if f in names else colors[i % len(colors)]
        (slots[f],) = ax.plot([], [], "o", mfc="none", mec=col, ms=9)
        (links[f],) = ax.plot([], [], ":", color=col, lw=1)
    title = ax.set_title("")
    ax.legend(loc="upper left", fontsize=8)
    label = rec.metadata.get("scenario", Path(rec.path).stem)

    def at(n: str, t: float) -> int:
        ts = rec.poses[n]["t"]
        return min(int(np.searchsorted(ts, t)), ts.size - 1)

    def draw(t: float):
        for n in names:
            p, i = rec.poses[n], at(n, t)
            tris[n].set_xy(_triangle(p["x"][i], p["y"][i], p["theta"][i], size))
            j = at(n, t - trail_s)
            trails[n].set_data(p["x"][j : i + 1], p["y"][j : i + 1])
        for f in rec.followers:
            fr = rec.formations[f]
            lead = str(fr["leader"])
            if lead not in rec.poses or f not in rec.poses:
                continue
            k = int(min(np.searchsorted(fr["t"], t), fr["t"].size - 1))
            pl, il = rec.poses[lead], at(lead, t)
            c, s = np.cos(pl["theta"][il]), np.sin(pl["theta"][il])
            sx = pl["x"][il] + fr["lx_d"][k] * c - fr["ly_d"][k] * s  # eq. (3) placed by the leader's pose
            sy = pl["y"][il] + fr["lx_d"][k] * s + fr["ly_d"][k] * c
            slots[f].set_data([sx], [sy])
            pf, i = rec.poses[f], at(f, t)
            links[f].set_data([pf["x"][i], sx], [pf["y"][i], sy])
        title.set_text(f"{label}   t = {t:5.1f} s   (o = slot)")
        return [*tris.values(), *trails.values(), *slots.values(), *links.values(), title]

    anim = animation.FuncAnimation(fig, draw, frames=frames, blit=False)
    if out.suffix.lower() == ".gif":
        writer: animation.AbstractMovieWriter = animation.PillowWriter(fps=fps)
    else:
        if not animation.writers.is_available("ffmpeg"):
            plt.close(fig)
            raise ValueError("no ffmpeg found for .mp4; use a .gif file name")
        writer = animation.FFMpegWriter(fps=fps)
    out.parent.mkdir(parents=True, exist_ok=True)
    anim.save(str(out), writer=writer, dpi=80, progress_callback=progress)
    plt.close(fig)
    return out
