"""``mocapd animate --png``: a strip of stick-figure frames above each action's weights.

Table 2 of the paper as a picture: the top row draws the agent at a few instants (front
view: world X to the right, Y up, each frame centred on its root node so a moving agent
stays in its cell, numbered), the panel below the effective weight of every action over
time, with the instants of the drawn frames marked by their numbers.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from mocapd.plots.canvas import new_figure, save

#: Figure height in pixels; the width grows with the number of frames drawn.
HEIGHT_PX = 900


def size_px(n_frames: int) -> tuple[int, int]:
    """(width, height) in pixels of a strip of ``n_frames`` stick figures."""
    return max(1200, 160 * n_frames), HEIGHT_PX


def action_strip_figure(path: str | Path, *, frame_times: np.ndarray, points: np.ndarray,
                        parents: np.ndarray, times: np.ndarray,
                        weights: Mapping[str, np.ndarray],
                        kinds: Mapping[str, str] | None = None, title: str = "") -> Path:
    """Write the strip to ``path`` (PNG/SVG/PDF by suffix) and return the path.

    ``frame_times`` (K,) seconds and ``points`` (K, N, 3) world positions (metres) of the
    skeleton's N nodes at the K frames drawn; ``parents`` (N,) each node's parent (-1:
    the root); ``times`` (F,) seconds and ``weights`` per action its (F,) effective
    weight; ``kinds`` per action its kind (for the legend).
    """
    frame_times = np.asarray(frame_times, dtype=float)
    points = np.asarray(points, dtype=float)
    parents = np.asarray(parents)
    times = np.asarray(times, dtype=float)
    if points.ndim != 3 or points.shape[0] != len(frame_times) or points.shape[2] != 3:
        raise ValueError(f"points {points.shape} for {len(frame_times)} frames: want (K, N, 3)")
    if parents.shape != (points.shape[1],):
        raise ValueError(f"{parents.shape} parents for {points.shape[1]} nodes")
    for name, curve in weights.items():
        if np.shape(curve) != times.shape:
            raise ValueError(f"{name}: {np.shape(curve)} weights for {times.shape} times")
    width, height = size_px(len(frame_times))
    x = points[..., 0] - points[:, :1, 0]        # each frame centred on its root
    y = points[..., 1]
    span = float(np.ptp(x)) if x.size else 1.0
    step = max(span, 0.3) * 1.25
    # The strip is drawn to scale: give it the height its width allows (a long strip of
    # small figures is flat), the weights the rest.
    tall = max(float(np.ptp(y)) if y.size else 1.0, 0.3) * 1.3
    wide = step * max(len(frame_times), 1)
    share = float(np.clip(0.9 * width * tall / wide / (height - 150), 0.3, 0.6))
    fig = new_figure(width, height)
    ax_s, ax_w = fig.subplots(2, 1, height_ratios=(share, 1 - share))
    edges = [(i, int(p)) for i, p in enumerate(parents) if p >= 0]
    for k in range(len(frame_times)):
        xs = x[k] + k * step
        segments = np.array([[(xs[i], y[k, i]), (xs[p], y[k, p])] for i, p in edges])
        if len(segments):
            ax_s.plot(segments[:, :, 0].T, segments[:, :, 1].T, color="k", lw=1.4,
                      solid_capstyle="round")
        ax_s.plot(xs, y[k], "o", color="tab:red", ms=1.5)
        ax_s.text(k * step, float(np.min(y)) - 0.08 * max(float(np.ptp(y)), 0.3),
                  f"{k + 1}: {frame_times[k]:.2f} s", ha="center", va="top", fontsize=9)
    ax_s.set_aspect("equal", adjustable="datalim")
    ax_s.axhline(0.0, color="0.75", lw=0.8, zorder=0)
    ax_s.set_axis_off()
    ax_s.set_title("the agent at the marked instants (front view)")

    for name, curve in weights.items():
        kind = (kinds or {}).get(name)
        ax_w.plot(times, curve, lw=1.6, label=f"{name} ({kind})" if kind else name)
    for k, t in enumerate(frame_times):
        ax_w.axvline(float(t), color="0.6", ls=":", lw=0.9)
        ax_w.text(float(t), 1.06, str(k + 1), ha="center", va="bottom", fontsize=8,
                  color="0.4")
    ax_w.set_ylim(-0.05, 1.12)
    if len(times):
        ax_w.set_xlim(float(times[0]), float(times[-1]))
    ax_w.set_xlabel("time (s)")
    ax_w.set_ylabel("effective weight")
    ax_w.grid(True, alpha=0.3)
    if weights:
        ax_w.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=9)
    if title:
        fig.suptitle(title)
    return save(fig, path)
