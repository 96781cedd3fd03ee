"""The optional matplotlib: a figure on the Agg canvas and saving it by file suffix.

No display is needed and no global backend is chosen: each figure gets its own Agg
canvas, so drawing works in a server, a test or beside a user's own matplotlib session.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

#: What a user runs to get the figures.
INSTALL_HINT = "pip install 'mocapd[plot]'"

#: The file kinds a figure can be written as (by the path's suffix).
SUFFIXES = (".png", ".svg", ".pdf")


class PlotUnavailable(RuntimeError):
    """matplotlib is not installed; the message is one line with the install hint."""


def require() -> None:
    """Raise :class:`PlotUnavailable` unless matplotlib can be imported."""
    try:
        import matplotlib  # noqa: F401
    except ImportError as exc:
        raise PlotUnavailable(f"figures need matplotlib, which is not installed: "
                              f"{INSTALL_HINT}") from exc


def available() -> bool:
    """Whether matplotlib can be imported."""
    try:
        require()
    except PlotUnavailable:
        return False
    return True


def check_path(path: str | Path) -> str | None:
    """Why ``path`` cannot take a figure (a one-line message), or None when it can."""
    path = Path(path)
    if path.suffix.lower() not in SUFFIXES:
        return (f"{path.name}: a figure is written as {', '.join(SUFFIXES)} "
                f"(by the file's suffix)")
    if not path.resolve().parent.is_dir():
        return f"no directory {str(path.parent)!r} to write {path.name} in"
    return None


def new_figure(width_px: int, height_px: int, dpi: int = 100) -> Any:
    """A matplotlib ``Figure`` of exactly ``width_px`` x ``height_px`` on an Agg canvas."""
    require()
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_px / dpi, height_px / dpi), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save(fig: Any, path: str | Path) -> Path:
    """Write ``fig`` to ``path`` (PNG, SVG or PDF by suffix) at its own size."""
    path = Path(path)
    problem = check_path(path)
    if problem:
        raise ValueError(problem)
    fig.savefig(path, format=path.suffix.lower().lstrip("."))
    return path
