"""``make bench``: a benchmark's figures as bars, beside its JSON, with the reference.

Every number of the benchmark's JSON whose key (or an enclosing key) names a unit
(``median_us``, ``decode_frames_per_s``, ``stages_median_us: {stage: value}``...) is a
bar, grouped in one panel per unit on a log axis (a run's figures span decades); the
committed reference figure of the same key, when there is one, is drawn beside it in a
lighter shade. Other numbers (counts, versions, load averages) are left to the JSON.
A reference of another setup (another :data:`SETUP_KEYS` value: the latency benchmark's
rig or actions, say) is not drawn: the title names what differs.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from mocapd.plots.canvas import new_figure, save

#: key suffix -> the unit it names, in the order the panels are drawn (a key takes the
#: first that matches: ``_per_s`` before ``_s``)
UNITS = {"_us": "microseconds", "_ms": "milliseconds", "_per_s": "per second",
         "_msg_s": "messages per second", "_hz": "Hz", "_bytes": "bytes", "_mm": "mm",
         "_deg": "degrees", "_s": "seconds"}

#: top-level keys that say what a run measured: a reference differing in one is not drawn
SETUP_KEYS = ("rig", "actions", "daemon_warm_up", "client_warm_up", "handoff", "device")

#: Figure width in pixels; the height grows with the bars.
WIDTH_PX = 1200


def _unit_of(key: str) -> str | None:
    for suffix in UNITS:
        if key.endswith(suffix):
            return suffix
    return None


def _leaves(value: Any, path: tuple[str, ...], unit: str | None
            ) -> Iterator[tuple[str, str, float]]:
    if isinstance(value, Mapping):
        for key, item in value.items():
            yield from _leaves(item, (*path, str(key)), _unit_of(str(key)) or unit)
    elif (isinstance(value, (int, float)) and not isinstance(value, bool)
          and unit is not None and value > 0):
        yield unit, ".".join(path), float(value)


def figures(result: Mapping[str, Any]) -> dict[str, dict[str, float]]:
    """Per unit suffix (``"_us"``...), the benchmark's figures: dotted key -> value."""
    out: dict[str, dict[str, float]] = {}
    for unit, key, value in _leaves(result, (), None):
        out.setdefault(unit, {})[key] = value
    return {u: out[u] for u in UNITS if u in out}


def size_px(n_bars: int, n_panels: int) -> tuple[int, int]:
    """(width, height) in pixels of a figure of ``n_bars`` labels in ``n_panels``."""
    return WIDTH_PX, max(400, 90 + 70 * n_panels + 22 * n_bars)


def setup_differences(result: Mapping[str, Any], reference: Mapping[str, Any]
                      ) -> list[str]:
    """The :data:`SETUP_KEYS` on which ``reference`` measured something else than
    ``result`` (a key the run has and the reference lacks differs too), as
    ``key: run's / reference's``."""
    return [f"{key}: {result[key]} / {reference.get(key, 'not said')}"
            for key in SETUP_KEYS if key in result and reference.get(key) != result[key]]


def benchmark_figure(path: str | Path, name: str, result: Mapping[str, Any],
                     reference: Mapping[str, Any] | None = None) -> Path | None:
    """Write the figure of benchmark ``name`` to ``path``; None (nothing written) when its
    JSON has no figure with a unit."""
    latest = figures(result)
    if not latest:
        return None
    differs = setup_differences(result, reference) if reference else []
    ref = figures(reference) if reference and not differs else {}
    n_bars = sum(len(v) for v in latest.values())
    fig = new_figure(*size_px(n_bars, len(latest)))
    axes = fig.subplots(len(latest), 1, squeeze=False,
                        height_ratios=[len(v) + 1 for v in latest.values()])[:, 0]
    for ax, (unit, values) in zip(axes, latest.items(), strict=True):
        keys = list(values)
        y = list(range(len(keys)))[::-1]
        shown = [values[k] for k in keys]
        ax.barh([v + 0.18 for v in y], shown, height=0.36, color="tab:blue", label="this run")
        old = ref.get(unit, {})
        if any(k in old for k in keys):
            ax.barh([v - 0.18 for v in y], [old.get(k, 0.0) for k in keys], height=0.36,
                    color="tab:blue", alpha=0.35, label="reference")
        for yi, value in zip(y, shown, strict=True):
            ax.text(value, yi + 0.18, f" {value:.4g}", va="center", fontsize=7)
        ax.set_xscale("log")
        top = max([*shown, *(old.get(k, 0.0) for k in keys)])
        ax.set_xlim(right=top * 4)          # room for the values written past the bars
        ax.set_yticks(y, keys, fontsize=8)
        ax.set_xlabel(UNITS[unit] + " (log scale)")
        ax.grid(True, axis="x", alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    fig.suptitle(f"benchmark {name}" + (f" (reference not drawn, another setup: "
                                         f"{'; '.join(differs)})" if differs else ""))
    return save(fig, path)
