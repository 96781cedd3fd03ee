"""``mocapd eval-mocap --plot``: per-joint error over time beside the RMS per joint.

Left, each compared joint's angle error (degrees, the largest over its DOF) at every
compared frame (solid: sensed joints, dashed: the others); right, the table of the run
as bars: the RMS error of each joint, its largest error as a tick, the value written
beside it, coloured by the joint's kind (sensed, shared between sensors, or whatever
status the evaluation gives it).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mocapd.plots.canvas import new_figure, save

#: Joints named in the left panel's legend at most (the worst by RMS); the others are
#: drawn and read from the bars.
LEGEND_JOINTS = 10

#: Figure width in pixels; the height grows with the number of table rows.
WIDTH_PX = 1400


@dataclass(frozen=True)
class JointRow:
    """One row of the table: a joint, its RMS and largest error (None: not measured)."""

    name: str
    rms_deg: float | None
    max_deg: float | None
    kind: str


def size_px(n_rows: int) -> tuple[int, int]:
    """(width, height) in pixels of a figure with ``n_rows`` table rows."""
    return WIDTH_PX, max(700, 180 + 24 * n_rows)


def _measured(value: float | None) -> bool:
    return value is not None and math.isfinite(value)


def joint_error_figure(path: str | Path, times: np.ndarray, errors: Mapping[str, np.ndarray],
                       rows: Sequence[JointRow], *, title: str = "") -> Path:
    """Write the figure to ``path`` (PNG/SVG/PDF by suffix) and return the path.

    ``times`` (F,) seconds of the compared frames; ``errors`` per joint name the (F,)
    errors in degrees at those frames; ``rows`` the table, top to bottom.
    """
    times = np.asarray(times, dtype=float)
    for name, series in errors.items():
        if np.shape(series) != times.shape:
            raise ValueError(f"{name}: {np.shape(series)} errors for {times.shape} times")
    width, height = size_px(len(rows))
    fig = new_figure(width, height)
    grid = fig.add_gridspec(1, 2, width_ratios=(3, 2))
    ax_t = fig.add_subplot(grid[0, 0])
    ax_b = fig.add_subplot(grid[0, 1])
    kinds = list(dict.fromkeys(r.kind for r in rows))
    palette = ("tab:blue", "tab:orange", "tab:gray", "tab:green", "tab:red", "tab:purple")
    kind_colour = {k: palette[i % len(palette)] for i, k in enumerate(kinds)}
    kind_of = {r.name: r.kind for r in rows}
    rms_of = {r.name: r.rms_deg if _measured(r.rms_deg) else 0.0 for r in rows}

    rms = np.array([r.rms_deg if _measured(r.rms_deg) else np.nan for r in rows])
    peak = np.array([r.max_deg if _measured(r.max_deg) else np.nan for r in rows])
    # Errors of one run span decades (a sensed joint's hundredths of a degree beside a
    # shared joint's degrees): log axes show both (a frame of no error sits below them).
    values = np.concatenate([rms, peak])
    positive = values[np.isfinite(values) & (values > 0)]
    low = float(positive.min()) / 2 if positive.size else 1e-3
    high = float(positive.max()) if positive.size else 1.0

    labelled = set(sorted(errors, key=lambda n: -rms_of.get(n, 0.0))[:LEGEND_JOINTS])
    cycle = [f"C{i}" for i in range(10)]
    for i, (name, series) in enumerate(errors.items()):
        ax_t.plot(times, series, lw=1.0, color=cycle[i % len(cycle)],
                  ls="-" if kind_of.get(name, "sensed") == "sensed" else "--",
                  label=name if name in labelled else None)
    ax_t.set_yscale("log")
    ax_t.set_ylim(low, high * 2)
    ax_t.set_xlabel("time (s)")
    ax_t.set_ylabel("joint angle error (deg, log scale; largest over the joint's DOF)")
    ax_t.set_title("error over time" + (f" ({len(times)} frames)" if len(times) else ""))
    ax_t.grid(True, alpha=0.3)
    if labelled:
        ax_t.legend(loc="upper left", fontsize=8, ncols=2,
                    title=f"worst {len(labelled)} by RMS" if len(errors) > len(labelled)
                    else None)

    y = np.arange(len(rows))[::-1]
    ax_b.set_xscale("log")
    ax_b.barh(y, np.where(np.isfinite(rms), np.maximum(rms, low), low) - low, left=low,
              color=[kind_colour[r.kind] for r in rows], height=0.7)
    ax_b.plot(peak, y, "k|", ms=10)
    # the right third holds the values, in axes coordinates
    ax_b.set_xlim(low, high * (high / low) ** 0.5)
    for yi, row in zip(y, rows, strict=True):
        text = (f"{row.rms_deg:.3f} / {row.max_deg:.3f}"
                if _measured(row.rms_deg) and _measured(row.max_deg) else row.kind)
        ax_b.text(0.99, yi, text, va="center", ha="right", fontsize=8,
                  transform=ax_b.get_yaxis_transform())
    ax_b.set_ylim(-0.7, len(rows) - 0.3)
    ax_b.set_yticks(y, [r.name for r in rows], fontsize=8)
    ax_b.set_xlabel("error (deg, log scale): bar RMS, tick max; text rms / max")
    ax_b.grid(True, axis="x", alpha=0.3)
    from matplotlib.patches import Patch

    ax_b.legend(handles=[Patch(color=kind_colour[k], label=k) for k in kinds],
                loc="lower left", bbox_to_anchor=(0.0, 1.04), ncols=max(1, len(kinds)),
                fontsize=8, frameon=False)
    if title:
        fig.suptitle(title)
    return save(fig, path)
