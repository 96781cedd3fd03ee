"""Makes the figures of ``docs/fine-tuning.md`` (run by hand, results committed).

Each figure runs the real mocapd code on the setups of the tests of paper section 4
(``tests/animation/test_location_modes.py``, ``test_motion_flow.py``,
``test_attachment.py``, ``test_floor_contact.py``, ``test_buffer.py``): the agents,
actions, corrections and buffer planning are mocapd's; only the small test actions (a
line mover, a swing, a drift, a bob) and the two test clips are restated here. The
measurements printed with each figure are those the document quotes.
The SVG is written by hand (polylines, axes, labels, legend), with coordinates rounded
to 0.1 px, so a re-run writes identical files; ``tests/docs/test_fine_tuning_figures.py``
checks that.

    python tools/fine_tuning_figures.py [--out DIR] [FIGURE ...]
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mocapd.animation.agent import Agent
from mocapd.animation.attachment import Scene
from mocapd.animation.buffer import plan_buffer
from mocapd.animation.collision import SelfCollision
from mocapd.animation.floor_contact import FloorContact
from mocapd.animation.kinematics import forward_kinematics
from mocapd.animation.skeleton import Posture, Skeleton
from mocapd.models.humanoid import build_humanoid, foot_contact_points
from mocapd.models.objects import load_object

# The section-4 set-ups the tests use (tests/support/section4.py): the figures show them.
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from support.buffer_clips import (
    RATE,
    TRANSITION,
    hand_trunk,
    keyframes,
    sequence,
    write_clips,
)
from support.section4 import (
    INNER_START,
    INNER_VELOCITY,
    TO_B,
    A,
    Bob,
    C,
    Drift,
    S,
    hanging,
    nested,
    walk_then_keyframe,
)

DEFAULT_OUT = Path(__file__).resolve().parent.parent / "docs" / "figures"
DT = 1 / 60

# Colour-blind safe palette (Okabe-Ito).
BLUE, ORANGE, GREEN, PURPLE = "#0072B2", "#D55E00", "#009E73", "#CC79A7"
YELLOW, SKY, GREY, BLACK = "#E69F00", "#56B4E9", "#888888", "#000000"

# ---------------------------------------------------------------------------------------
# Hand-written SVG
# ---------------------------------------------------------------------------------------


def _n(v: float) -> str:
    """A coordinate rounded to 0.1 px, without a trailing ``.0`` (and never ``-0``)."""
    r = round(float(v), 1)
    if r == 0:
        return "0"
    return f"{r:.1f}".rstrip("0").rstrip(".")


def _escape(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


def nice_ticks(lo: float, hi: float, count: int = 5) -> list[float]:
    """Round tick values (1, 2 or 5 times a power of ten apart) covering ``[lo, hi]``."""
    span = hi - lo
    if span <= 0:
        return [lo]
    raw = span / count
    power = 10.0 ** math.floor(math.log10(raw))
    step = next(m * power for m in (1, 2, 5, 10) if m * power >= raw)
    first = math.ceil(lo / step - 1e-9)
    last = math.floor(hi / step + 1e-9)
    return [round(k * step, 10) for k in range(first, last + 1)]


def tiny(v: float, floor: float = 1e-9) -> str:
    """A measured error: ``< 1e-9`` below ``floor`` (a power of ten, rounding noise that
    may differ from one machine to another), else two significant digits."""
    if abs(v) < floor:
        return f"< 1e{round(math.log10(floor))}"
    return f"{v:.1e}"


def _label(v: float) -> str:
    text = f"{v:.6g}"
    return "0" if text in ("-0", "0") else text.replace("-", "\u2212")


def decimate(points: np.ndarray, most: int = 160) -> np.ndarray:
    """At most ``most`` evenly spaced rows of ``points``, the first and last kept."""
    points = np.asarray(points, dtype=float)
    if len(points) <= most:
        return points
    keep = np.unique(np.round(np.linspace(0, len(points) - 1, most)).astype(int))
    return points[keep]


@dataclass
class Panel:
    """One plot area of a figure: data ranges mapped onto a pixel box."""

    figure: Figure
    box: tuple[float, float, float, float]   # left, top, width, height (px)
    xlim: tuple[float, float]
    ylim: tuple[float, float]
    y_down: bool = False                    # data y grows downward (a top view's z)

    def px(self, x: float, y: float) -> tuple[float, float]:
        """Pixel coordinates of a data point."""
        left, top, width, height = self.box
        u = (x - self.xlim[0]) / (self.xlim[1] - self.xlim[0])
        v = (y - self.ylim[0]) / (self.ylim[1] - self.ylim[0])
        return left + u * width, (top + v * height) if self.y_down else (top + height - v * height)

    def _points(self, xy: Iterable[Sequence[float]]) -> str:
        return " ".join(f"{_n(a)},{_n(b)}" for a, b in (self.px(x, y) for x, y in xy))

    def line(self, xy: np.ndarray, colour: str, width: float = 2.0, dash: str = "",
             opacity: float = 1.0, most: int = 160) -> None:
        """A polyline through the data points ``xy`` (N, 2), decimated to ``most``."""
        extra = f' stroke-dasharray="{dash}"' if dash else ""
        if opacity < 1.0:
            extra += f' stroke-opacity="{_n(opacity)}"'
        self.figure.add(f'<polyline points="{self._points(decimate(xy, most))}" '
                        f'fill="none" stroke="{colour}" stroke-width="{_n(width)}"'
                        f' stroke-linejoin="round" stroke-linecap="round"{extra}/>')

    def band(self, x: tuple[float, float], y: tuple[float, float], colour: str,
             opacity: float = 0.15) -> None:
        """A filled rectangle over data ranges ``x`` and ``y``."""
        (a, b), (c, d) = self.px(x[0], y[0]), self.px(x[1], y[1])
        self.figure.add(f'<rect x="{_n(min(a, c))}" y="{_n(min(b, d))}" '
                        f'width="{_n(abs(c - a))}" height="{_n(abs(d - b))}" '
                        f'fill="{colour}" fill-opacity="{_n(opacity)}"/>')

    def polygon(self, xy: np.ndarray, colour: str, opacity: float = 0.3,
                stroke: str | None = None) -> None:
        """A filled polygon through the data points ``xy``."""
        edge = f' stroke="{stroke}" stroke-width="1"' if stroke else ""
        self.figure.add(f'<polygon points="{self._points(xy)}" fill="{colour}" '
                        f'fill-opacity="{_n(opacity)}"{edge}/>')

    def circle(self, x: float, y: float, colour: str, r: float = 4.0, data_r: float = 0.0,
               fill: bool = True, opacity: float = 1.0) -> None:
        """A dot (``r`` px) or a circle of data radius ``data_r``."""
        cx, cy = self.px(x, y)
        if data_r:
            r = abs(self.px(x + data_r, y)[0] - cx)
        paint = (f'fill="{colour}" fill-opacity="{_n(opacity)}"' if fill
                 else f'fill="none" stroke="{colour}" stroke-width="1.5"')
        self.figure.add(f'<circle cx="{_n(cx)}" cy="{_n(cy)}" r="{_n(r)}" {paint}/>')

    def capsule(self, ends: np.ndarray, radius: float, colour: str,
                opacity: float = 0.5) -> None:
        """A capsule seen side-on: its two (2,) end points ``ends`` and its data radius
        (a round-capped stroke as wide as the capsule)."""
        width = 2 * radius * self.box[2] / (self.xlim[1] - self.xlim[0])
        (a, b), (c, d) = self.px(*ends[0]), self.px(*ends[1])
        self.figure.add(f'<line x1="{_n(a)}" y1="{_n(b)}" x2="{_n(c)}" y2="{_n(d)}" '
                        f'stroke="{colour}" stroke-width="{_n(width)}" '
                        f'stroke-linecap="round" stroke-opacity="{_n(opacity)}"/>')

    def text(self, x: float, y: float, text: str, colour: str = BLACK, dx: float = 6,
             dy: float = -6, anchor: str = "start", size: int = 12) -> None:
        """A label next to a data point."""
        px, py = self.px(x, y)
        self.figure.add(f'<text x="{_n(px + dx)}" y="{_n(py + dy)}" fill="{colour}" '
                        f'font-size="{size}" text-anchor="{anchor}">{_escape(text)}</text>')

    def axes(self, xlabel: str, ylabel: str, title: str = "", grid: bool = True) -> None:
        """Frame, ticks with values, grid lines, axis labels and the panel title."""
        left, top, width, height = self.box
        fig = self.figure
        for value in nice_ticks(*self.xlim, count=max(3, int(width // 70))):
            x, _ = self.px(value, self.ylim[0])
            if grid:
                fig.add(f'<line x1="{_n(x)}" y1="{_n(top)}" x2="{_n(x)}" '
                        f'y2="{_n(top + height)}" stroke="#e4e4e4" stroke-width="1"/>')
            fig.add(f'<text x="{_n(x)}" y="{_n(top + height + 15)}" font-size="11" '
                    f'text-anchor="middle">{_label(value)}</text>')
        for value in nice_ticks(*self.ylim, count=max(3, int(height // 40))):
            _, y = self.px(self.xlim[0], value)
            if grid:
                fig.add(f'<line x1="{_n(left)}" y1="{_n(y)}" x2="{_n(left + width)}" '
                        f'y2="{_n(y)}" stroke="#e4e4e4" stroke-width="1"/>')
            fig.add(f'<text x="{_n(left - 5)}" y="{_n(y + 4)}" font-size="11" '
                    f'text-anchor="end">{_label(value)}</text>')
        fig.add(f'<rect x="{_n(left)}" y="{_n(top)}" width="{_n(width)}" '
                f'height="{_n(height)}" fill="none" stroke="#444" stroke-width="1"/>')
        fig.add(f'<text x="{_n(left + width / 2)}" y="{_n(top + height + 32)}" '
                f'font-size="12" text-anchor="middle">{_escape(xlabel)}</text>')
        cy = top + height / 2
        fig.add(f'<text x="{_n(left - 38)}" y="{_n(cy)}" font-size="12" text-anchor="middle" '
                f'transform="rotate(-90 {_n(left - 38)} {_n(cy)})">{_escape(ylabel)}</text>')
        if title:
            fig.add(f'<text x="{_n(left + width / 2)}" y="{_n(top - 8)}" font-size="13" '
                    f'font-weight="bold" text-anchor="middle">{_escape(title)}</text>')


@dataclass
class Figure:
    """An SVG document built element by element."""

    width: int
    height: int
    title: str
    subtitle: str = ""
    body: list[str] = field(default_factory=list)

    def add(self, element: str) -> None:
        """Append one SVG element."""
        self.body.append(element)

    def panel(self, box: tuple[float, float, float, float], xlim: tuple[float, float],
              ylim: tuple[float, float], equal: bool = False, y_down: bool = False,
              pad: float = 0.0) -> Panel:
        """A plot area; ``equal``: one metre is as long across as up (ranges widened)."""
        (x0, x1), (y0, y1) = xlim, ylim
        x0, x1, y0, y1 = x0 - pad, x1 + pad, y0 - pad, y1 + pad
        if equal:
            scale = min(box[2] / (x1 - x0), box[3] / (y1 - y0))
            cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
            hx, hy = box[2] / scale / 2, box[3] / scale / 2
            x0, x1, y0, y1 = cx - hx, cx + hx, cy - hy, cy + hy
        return Panel(self, box, (x0, x1), (y0, y1), y_down)

    def legend(self, x: float, y: float, entries: Sequence[tuple[str, str, str]],
               columns: int = 1, column_width: float = 210) -> None:
        """Legend rows ``(label, colour, dash)`` from the top-left corner ``(x, y)``."""
        rows = math.ceil(len(entries) / columns)
        for i, (label, colour, dash) in enumerate(entries):
            lx, ly = x + (i // rows) * column_width, y + (i % rows) * 18
            extra = f' stroke-dasharray="{dash}"' if dash else ""
            if dash == "dot":
                self.add(f'<circle cx="{_n(lx + 12)}" cy="{_n(ly)}" r="4" fill="{colour}"/>')
            else:
                self.add(f'<line x1="{_n(lx)}" y1="{_n(ly)}" x2="{_n(lx + 24)}" y2="{_n(ly)}" '
                         f'stroke="{colour}" stroke-width="3"{extra}/>')
            self.add(f'<text x="{_n(lx + 30)}" y="{_n(ly + 4)}" font-size="12">'
                     f'{_escape(label)}</text>')

    def note(self, x: float, y: float, text: str, size: int = 11, colour: str = "#333") -> None:
        """A line of text at pixel ``(x, y)``."""
        self.add(f'<text x="{_n(x)}" y="{_n(y)}" font-size="{size}" fill="{colour}">'
                 f'{_escape(text)}</text>')

    def svg(self) -> str:
        """The document."""
        head = (f'<svg xmlns="http://www.w3.org/2000/svg" width="{self.width}" '
                f'height="{self.height}" viewBox="0 0 {self.width} {self.height}" '
                'font-family="Helvetica, Arial, sans-serif">')
        return "\n".join([
            head, f"<title>{_escape(self.title)}</title>",
            f'<rect width="{self.width}" height="{self.height}" fill="white"/>',
            f'<text x="{_n(self.width / 2)}" y="22" font-size="15" font-weight="bold" '
            f'text-anchor="middle">{_escape(self.title)}</text>',
            f'<text x="{_n(self.width / 2)}" y="40" font-size="12" fill="#333" '
            f'text-anchor="middle">{_escape(self.subtitle)}</text>',
            *self.body, "</svg>", ""])


# ---------------------------------------------------------------------------------------
# The humanoid as a stick figure
# ---------------------------------------------------------------------------------------

STICK_CHAINS = (
    ("pelvis", "abdomen", "thorax", "neck", "head", "head_top"),
    ("thorax", "l_clavicle", "l_upper_arm", "l_forearm", "l_hand", "l_middle_tip"),
    ("thorax", "r_clavicle", "r_upper_arm", "r_forearm", "r_hand", "r_middle_tip"),
    ("pelvis", "l_thigh", "l_shank", "l_foot", "l_toes", "l_toes_tip"),
    ("pelvis", "r_thigh", "r_shank", "r_foot", "r_toes", "r_toes_tip"),
)


def stick(panel: Panel, skeleton: Skeleton, globals_: np.ndarray,
          view: Callable[[np.ndarray], np.ndarray], colour: str, opacity: float = 1.0,
          width: float = 2.0) -> None:
    """The humanoid's spine, arms and legs for one posture (``globals_``: (N, 4, 4)),
    projected onto the panel by ``view`` ((K, 3) world points -> (K, 2))."""
    for chain in STICK_CHAINS:
        nodes = [skeleton.resolve_node(name) for name in chain]
        panel.line(view(globals_[nodes, :3, 3]), colour, width, opacity=opacity)
    head = skeleton.resolve_node("head")
    top = skeleton.resolve_node("head_top")
    centre = (globals_[head, :3, 3] + globals_[top, :3, 3]) / 2
    radius = float(np.linalg.norm(globals_[top, :3, 3] - globals_[head, :3, 3])) / 2
    c = view(centre[None])[0]
    panel.circle(c[0], c[1], colour, data_r=radius, fill=False, opacity=opacity)


def side_view(points: np.ndarray) -> np.ndarray:
    """World points seen from +X: (z, y) (the humanoid faces +Z, so it looks right)."""
    return np.asarray(points)[..., [2, 1]]


def top_view(points: np.ndarray) -> np.ndarray:
    """World points seen from above: (x, z) (z drawn growing downward, +Y to the reader)."""
    return np.asarray(points)[..., [0, 2]]


# ---------------------------------------------------------------------------------------
# Floor contact (paper 4.4, Figures 14-15): the setup of test_floor_contact.py
# ---------------------------------------------------------------------------------------




def _legs_agent(skeleton: Skeleton, mode: str | None) -> Agent:
    agent = Agent("h", skeleton)
    agent.add_action(Bob("bob", skeleton))
    agent.create_action("oscillate", "ankles", dofs=["l_ankle_dorsiflexion",
                                                     "r_ankle_dorsiflexion"],
                        amplitude=0.35, frequency=0.7)
    agent.create_action("oscillate", "left_knee", dofs=["l_knee_flexion", "l_hip_flexion"],
                        amplitude=0.4, frequency=0.5, offset=0.45)
    if mode is not None:
        agent.corrections.append(FloorContact(skeleton, mode=mode))
    for name in ("bob", "ankles", "left_knee"):
        agent.start(name, duration=0.3)
    return agent


def _lowest_sensor(skeleton: Skeleton, postures: list[Posture]) -> np.ndarray:
    """Per posture, the height of the lowest foot contact point (full FK, metres)."""
    contacts = foot_contact_points(skeleton)
    out = []
    for posture in postures:
        g = forward_kinematics(skeleton, posture.dof, posture.gm)
        heights = [(g[e["node"], :3, :3] @ v + g[e["node"], :3, 3])[1]
                   for e in contacts.values() for k, v in e.items() if k != "node"]
        out.append(min(heights))
    return np.array(out)


def floor_contact(skeleton: Skeleton) -> tuple[Figure, dict[str, str]]:
    """Lowest contact point per frame: uncorrected, ``touch``, ``no_penetration``."""
    rate, seconds = 60.0, 4.0
    times = np.arange(round(seconds * rate) + 1) / rate
    lowest = {}
    for mode in (None, "touch", "no_penetration"):
        agent = _legs_agent(skeleton, mode)
        lowest[mode] = _lowest_sensor(skeleton, [agent.update(t).copy() for t in times]) * 1e3
    raw, touch, nopen = lowest[None], lowest["touch"], lowest["no_penetration"]
    floating = raw > 0.1
    m = {
        "frames": f"{len(times)}",
        "uncorrected_min_mm": f"{raw.min():.1f}", "uncorrected_max_mm": f"{raw.max():.1f}",
        "touch_error_mm": tiny(np.abs(touch).max()),
        "no_penetration_below_mm": tiny(max(0.0, -float(nopen.min()))),
        "no_penetration_float_change_mm": tiny(np.abs(nopen[floating] - raw[floating]).max()),
    }
    fig = Figure(760, 420, "Floor contact (paper 4.4, Figures 14-15)",
                 "the lowest of the six foot contact points per frame: a bobbing, travelling "
                 "body with swinging legs, 4 s at 60 Hz")
    lo, hi = min(raw.min(), 0.0) - 10, raw.max() + 10
    p = fig.panel((70, 60, 660, 250), (0.0, seconds), (lo, hi))
    p.band((0.0, seconds), (lo, 0.0), ORANGE, 0.08)
    p.axes("time (s)", "height above the floor (mm)")
    p.text(0.05, lo + 4, "below the floor: the foot sinks in", ORANGE, dy=0, size=11)
    p.line(np.column_stack([times, raw]), GREY, 4.0, most=241)
    p.line(np.column_stack([times, nopen]), ORANGE, 2.0, most=241)
    p.line(np.column_stack([times, touch]), BLUE, 2.0, dash="6 4", most=241)
    fig.legend(80, 355, [
        (f"uncorrected blend ({m['uncorrected_min_mm']} to +{m['uncorrected_max_mm']} mm)",
         GREY, ""),
        ("no_penetration: lifted only when below the floor", ORANGE, ""),
        ("touch: the lowest point kept on the floor", BLUE, "6 4"),
        (f"(error {m['touch_error_mm']} mm on all {m['frames']} frames)", "none", ""),
    ], columns=2, column_width=330)
    return fig, m


# ---------------------------------------------------------------------------------------
# Location modes (paper 4.1, Figures 8-10): the setup of test_location_modes.py
# ---------------------------------------------------------------------------------------










def _speeds(path: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.diff(path, axis=0), axis=1) / DT


def _second_marks(panel: Panel, times: np.ndarray, xy: np.ndarray, colour: str,
                  label: bool = False, since: float = 0.0, skip: Sequence[float] = (),
                  dx: float = 6, dy: float = -6, anchor: str = "start") -> None:
    """Dots on a path at every whole second (labelled ``t s`` from ``since`` on, except
    the seconds in ``skip``)."""
    for k, t in enumerate(times):
        if abs(t - round(t)) < 1e-6:
            panel.circle(xy[k, 0], xy[k, 1], colour, r=3.0)
            if label and t >= since - 1e-9 and round(t) not in skip:
                panel.text(xy[k, 0], xy[k, 1], f"{round(t)} s", colour, dx=dx, dy=dy,
                           size=10, anchor=anchor)


def location_modes(skeleton: Skeleton) -> tuple[Figure, dict[str, str]]:
    """Figure 8: walk S -> C, then a motion recorded at A heading for B."""
    paths = {mode: walk_then_keyframe(skeleton, mode) for mode in
             ("default", "offset", "dynamic")}
    times = paths["default"][0]
    slide = (times > 2.0) & (times < 2.5)
    ends = {mode: path[-1] for mode, (_, path) in paths.items()}
    b_prime = ends["offset"]
    m = {
        "default_slide_peak_m_s": f"{_speeds(paths['default'][1][slide]).max():.1f}",
        "default_end_xz_m": f"({ends['default'][0]:.2f}, {ends['default'][2]:.2f})",
        "b_prime_xz_m": f"({ends['offset'][0]:.2f}, {ends['offset'][2]:.2f})",
        "offset_peak_m_s": f"{_speeds(paths['offset'][1]).max():.3f}",
        "dynamic_peak_m_s": f"{_speeds(paths['dynamic'][1]).max():.3f}",
        "offset_dynamic_gap_m": tiny(np.linalg.norm(ends["offset"] - ends["dynamic"]), 1e-12),
    }
    fig = Figure(820, 480, "Location modes (paper 4.1, Figure 8)",
                 "walk from S to C (2 s), then a motion recorded at A heading for B "
                 "(2 s, 0.5 s transition)")
    p = fig.panel((70, 60, 430, 360), (-0.5, 7.5), (-3.6, 4.4), equal=True, y_down=True)
    p.axes("x (m)", "z (m)  (top view, +Y toward the reader)")
    recorded = np.array([A, A + 2.0 * TO_B])
    p.line(top_view(recorded), GREY, 6.0, dash="2 6", opacity=0.7)
    style = {"default": (ORANGE, 3.0, ""), "offset": (BLUE, 5.0, ""),
             "dynamic": (GREEN, 2.0, "5 4")}
    for mode, (t, path) in paths.items():
        colour, width, dash = style[mode]
        xy = top_view(path)
        p.line(xy, colour, width, dash=dash, most=241)
        if mode == "default":
            _second_marks(p, t, xy, colour, label=True, since=2.5, dx=0, dy=14)
        else:
            _second_marks(p, t, xy, colour, label=mode == "offset", dx=-8, dy=4,
                          anchor="end")
    for name, point, colour in (("S", S, BLACK), ("C", C, BLACK), ("A", A, GREY),
                                ("B", A + 2.0 * TO_B, GREY), ("B'", b_prime, BLUE)):
        p.circle(point[0], point[2], colour, r=5.0)
        p.text(point[0], point[2], name, colour, dx=-18 if name in ("C", "S") else 8,
               dy=-8, size=14)
    fig.legend(520, 70, [
        ("as recorded: A to B", GREY, "2 6"),
        ("default: slides from C to A", ORANGE, ""),
        ("offset: from C toward B'", BLUE, ""),
        ("dynamic: from C, frame by frame", GREEN, "5 4"),
        ("dots: every second", BLACK, "dot"),
    ])
    fig.note(520, 190, f"default: up to {m['default_slide_peak_m_s']} m/s during the")
    fig.note(520, 205, "0.5 s transition (the slide), ends at B")
    fig.note(520, 225, f"offset, dynamic: never above {m['offset_peak_m_s']} m/s,")
    fig.note(520, 240, f"they end at B', {m['offset_dynamic_gap_m']} m apart")
    fig.note(520, 260, "the recording turned to the agent's heading:")
    fig.note(520, 275, "it faced +X, the walk +Z")
    return fig, m


def location_drift(skeleton: Skeleton) -> tuple[Figure, dict[str, str]]:
    """Figures 9-10: a nested absolute action inside an offset / a dynamic one."""
    times, offset = nested(skeleton, "offset")
    _, dynamic = nested(skeleton, "dynamic")
    after = (times > 3.0) & (times < 3.6)
    drift = np.linalg.norm(np.diff(offset[after], axis=0), axis=1).sum()
    carried = np.linalg.norm(np.diff(dynamic[after], axis=0), axis=1).sum()
    steps = np.diff(dynamic[times >= 3.0], axis=0)
    m = {
        "offset_drift_m": f"{drift:.2f}", "dynamic_carried_m": f"{carried:.2f}",
        "offset_drift_peak_m_s": f"{_speeds(offset[after]).max():.1f}",
        "dynamic_step_change_mm": f"{np.abs(np.diff(steps, axis=0)).max() * 1e3:.2f}",
        "offset_end_xz_m": f"({offset[-1][0]:.2f}, {offset[-1][2]:.2f})",
        "dynamic_end_xz_m": f"({dynamic[-1][0]:.2f}, {dynamic[-1][2]:.2f})",
    }
    fig = Figure(760, 550, "Location modes: a nested action (paper 4.1, Figures 9-10)",
                 "the outer motion from 0 s; an absolute inner one with a higher priority "
                 "from 1 s to 3 s")
    inner = np.array([INNER_START, INNER_START + INNER_VELOCITY * 2.0])
    every = top_view(np.concatenate([offset, dynamic, inner]))
    p = fig.panel((70, 80, 400, 380), (float(every[:, 0].min()), float(every[:, 0].max())),
                  (float(every[:, 1].min()), float(every[:, 1].max())), equal=True,
                  y_down=True, pad=0.4)
    p.axes("x (m)", "z (m)  (top view, +Y toward the reader)", "paths on the floor")
    p.line(top_view(inner), GREY, 6.0, dash="2 6", opacity=0.7)
    p.text(INNER_START[0], INNER_START[2], "inner, absolute", GREY, dy=-10, size=10)
    p.line(top_view(offset), BLUE, 3.0, most=361)
    p.line(top_view(dynamic), GREEN, 2.5, dash="6 4", most=361)
    _second_marks(p, times, top_view(offset), BLUE, label=True, skip=(2, 3), dx=8, dy=4)
    _second_marks(p, times, top_view(dynamic), GREEN, label=True, since=2.0, dx=-8, dy=16)
    top = math.ceil(max(_speeds(offset).max(), _speeds(dynamic).max()) / 10 + 0.5) * 10
    q = fig.panel((555, 80, 180, 210), (0.0, 6.0), (0.0, top))
    q.band((1.0, 1.3), (0.0, top), GREY, 0.2)
    q.band((3.0, 3.3), (0.0, top), GREY, 0.2)
    q.axes("time (s)", "speed (m/s)", "speed")
    speed_t = times[1:]
    q.line(np.column_stack([speed_t, _speeds(offset)]), BLUE, 2.0, most=361)
    q.line(np.column_stack([speed_t, _speeds(dynamic)]), GREEN, 2.0, dash="6 4", most=361)
    fig.note(515, 342, "grey bands: the inner action's")
    fig.note(515, 356, "0.3 s fade-in and fade-out")
    fig.note(515, 372, "after the inner action ends")
    fig.note(515, 386, f"(3.0-3.6 s): offset drifts {m['offset_drift_m']} m")
    fig.note(515, 400, "back onto its own path (up to")
    fig.note(515, 414, f"{m['offset_drift_peak_m_s']} m/s); dynamic moves "
                       f"{m['dynamic_carried_m']} m")
    fig.note(515, 428, "on from where the inner one")
    fig.note(515, 442, "left it")
    fig.legend(80, 505, [
        ("outer motion in offset mode (Figure 9)", BLUE, ""),
        ("outer motion in dynamic mode (Figure 10)", GREEN, "6 4"),
        ("inner action (absolute, priority 1, 1-3 s)", GREY, "2 6"),
        ("dots: every second", BLACK, "dot"),
    ], columns=2, column_width=330)
    return fig, m


# ---------------------------------------------------------------------------------------
# Motion-flow root (paper 4.2, Algorithm 1, Tables 3-4): the setup of test_motion_flow.py
# ---------------------------------------------------------------------------------------






def motion_flow(skeleton: Skeleton) -> tuple[Figure, dict[str, str]]:
    """Hand and pelvis paths (side view) with the default, hand and shoulder-twist roots."""
    hand, pelvis = skeleton.resolve_node("r_hand"), skeleton.resolve_node("pelvis")
    twist = skeleton.resolve_node("r_arm_twist")
    roots = (("default root (GM node)", None), ("root: r_hand", "r_hand"),
             ("root: r_arm_twist (Table 4d)", "r_arm_twist"))
    runs = {root: hanging(skeleton, root) for _, root in roots}

    def wander(frames: np.ndarray, node: int) -> float:
        path = frames[:, node, :3, 3]
        return float(np.linalg.norm(path - path[0], axis=1).max())

    parents = np.asarray(skeleton.parents)
    child = np.nonzero(parents >= 0)[0]
    rest = forward_kinematics(skeleton, skeleton.rest_dof, skeleton.rest_gm)
    rest_bones = np.linalg.norm(rest[child, :3, 3] - rest[parents[child], :3, 3], axis=1)
    bone_error = max(float(np.abs(np.linalg.norm(
        f[child, :3, 3] - f[parents[child], :3, 3], axis=1) - rest_bones).max())
        for f in runs["r_arm_twist"])
    m = {
        "default_hand_mm": f"{wander(runs[None], hand) * 1e3:.0f}",
        "default_pelvis_mm": f"{wander(runs[None], pelvis) * 1e3:.0f}",
        "hand_root_hand_mm": tiny(wander(runs["r_hand"], hand) * 1e3),
        "hand_root_pelvis_mm": f"{wander(runs['r_hand'], pelvis) * 1e3:.0f}",
        "twist_root_twist_mm": tiny(wander(runs["r_arm_twist"], twist) * 1e3),
        "twist_root_hand_mm": f"{wander(runs['r_arm_twist'], hand) * 1e3:.0f}",
        "twist_root_pelvis_mm": f"{wander(runs['r_arm_twist'], pelvis) * 1e3:.0f}",
        "twist_root_bone_error_mm": tiny(bone_error * 1e3),
    }
    fig = Figure(900, 590, "Motion-flow root (paper 4.2, Algorithm 1, Tables 3-4)",
                 "a gymnast's swing recorded with the default root (the body turns about the "
                 "pelvis), arms overhead and flexing; side view, 4 s")
    every = np.concatenate([f[:, :, :3, 3].reshape(-1, 3) for f in runs.values()])
    zy = side_view(every)
    xlim = (float(zy[:, 0].min()), float(zy[:, 0].max()))
    ylim = (float(zy[:, 1].min()), float(zy[:, 1].max()))
    instants = (0.0, 0.5, 1.5)
    shades = (GREY, SKY, PURPLE)
    key = {None: "default", "r_hand": "hand_root", "r_arm_twist": "twist_root"}
    for i, (title, root) in enumerate(roots):
        frames = runs[root]
        p = fig.panel((60 + i * 285, 75, 245, 380), xlim, ylim, equal=True, pad=0.05)
        p.axes("z (m)", "y (m)  (side view)" if i == 0 else "", title)
        for t, colour in zip(instants, shades, strict=True):
            stick(p, skeleton, frames[round(t / DT)], side_view, colour, opacity=0.8,
                  width=1.5)
        p.line(side_view(frames[:, pelvis, :3, 3]), GREEN, 2.5, most=241)
        p.line(side_view(frames[:, hand, :3, 3]), ORANGE, 2.5, most=241)
        if root is not None:
            node = skeleton.resolve_node(root)
            held = side_view(frames[0, node, :3, 3])
            p.circle(held[0], held[1], BLACK, r=5.0, fill=False)
        k = key[root]
        hand_text = {"default": f"hand wanders {m['default_hand_mm']} mm",
                     "hand_root": f"hand moves {m['hand_root_hand_mm']} mm",
                     "twist_root": f"shoulder moves {m['twist_root_twist_mm']} mm"}[k]
        pelvis_text = f"pelvis moves {m[f'{k}_pelvis_mm']} mm"
        fig.note(65 + i * 285, 505, hand_text, size=12)
        fig.note(65 + i * 285, 520, pelvis_text, size=12)
    fig.legend(60, 545, [
        ("right hand (wrist) path over 4 s", ORANGE, ""),
        ("pelvis path", GREEN, ""),
        ("posture at t = 0 s", GREY, ""),
        ("t = 0.5 s (swing forward)", SKY, ""),
        ("t = 1.5 s (swing back)", PURPLE, ""),
        ("the node held still (the root)", BLACK, ""),
    ], columns=3, column_width=270)
    return fig, m


# ---------------------------------------------------------------------------------------
# Attachments (paper 4.3): the setups of test_attachment.py
# ---------------------------------------------------------------------------------------




def _human(skeleton: Skeleton) -> Agent:
    human = Agent("human", skeleton)
    human.create_action("oscillate", "arm", dofs=["r_shoulder_flexion", "r_elbow_flexion"],
                        amplitude=0.6, offset=0.8, frequency=0.6)
    human.add_action(Drift("offset_drift_m", skeleton))
    human.start("arm", duration=0.0, t=0.0)
    human.start("offset_drift_m", duration=0.0, t=0.0)
    return human


def _object(name: str, kind: str, velocity: tuple[float, float, float] = (0.0, 0.0, 0.0),
            start: tuple[float, float, float] = (0.0, 1.0, 0.5)) -> Agent:
    skeleton = load_object(kind)
    agent = Agent(name, skeleton)
    agent.add_action(Drift("own", skeleton, velocity=velocity, start=start))
    agent.start("own", duration=0.0, t=0.0)
    return agent


BOX_EDGES = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]


def _box_corners(gm: np.ndarray) -> np.ndarray:
    """(8, 3) world corners of the box body (40 x 30 x 30 cm, GM at the bottom centre)."""
    half = np.array([0.20, 0.15, 0.15])
    centre = np.array([0.0, 0.15, 0.0])
    corners = np.array([centre + half * [(-1) ** (k & 1), (-1) ** (k >> 1 & 1),
                                         (-1) ** (k >> 2 & 1)] for k in range(8)])
    return corners @ gm[:3, :3].T + gm[:3, 3]


def _draw_balloon(panel: Panel, skeleton: Skeleton, globals_: np.ndarray, colour: str,
                  label: str) -> None:
    """The balloon's string and sphere for one posture (side view)."""
    grip = globals_[skeleton.gm_node, :3, 3]
    knot = globals_[skeleton.resolve_node("balloon_knot")]
    centre = side_view(knot[:3, :3] @ np.array([0.0, 0.16, 0.0]) + knot[:3, 3])
    panel.line(side_view(np.array([grip, knot[:3, 3]])), colour, 1.0)
    panel.circle(centre[0], centre[1], colour, data_r=0.15, opacity=0.3)
    panel.circle(centre[0], centre[1], colour, data_r=0.15, fill=False)
    panel.text(centre[0], centre[1], label, colour, dx=14, dy=4, size=10)


def attachments(skeleton: Skeleton) -> tuple[Figure, dict[str, str]]:
    """A human carrying a box; then a balloon that lifts the human (roles reversed)."""
    hand, pelvis = skeleton.resolve_node("r_hand"), skeleton.resolve_node("pelvis")
    # The tests leave the carried object where its own action starts it; here it starts
    # in the hand (the box by its right handle, the balloon by its grip), for the picture.
    probe = _human(skeleton)
    probe.update(0.0)
    in_hand = probe.kinematics.global_[hand, :3, 3]
    box_start = in_hand - np.array([-0.20, 0.20, 0.0])   # the box's handle_right offset
    # (a) test_a_carried_agent_follows_its_node_in_the_same_frame: 3 s
    human = _human(skeleton)
    box = _object("box", "box", velocity=(1.0, 0.0, 0.0), start=tuple(box_start))
    scene = Scene([box, human])
    scene.update(0.0)
    relative = np.linalg.inv(human.kinematics.global_[hand]) @ box.posture.gm
    scene.attach("human", "r_hand", "box")
    carry = [(human.kinematics.global_.copy(), box.posture.gm.copy())]
    box_error = 0.0
    for k in range(1, 181):
        scene.update(k * DT)
        expected = human.kinematics.global_[hand] @ relative
        box_error = max(box_error, float(np.abs(box.posture.gm - expected).max()))
        carry.append((human.kinematics.global_.copy(), box.posture.gm.copy()))
    box_path = np.array([_box_corners(gm).mean(axis=0) for _, gm in carry])
    hand_path = np.array([g[hand, :3, 3] for g, _ in carry])
    own = float(box.actions["own"].scope.gm[0, 3])  # where the box's own action says

    # (b) test_roles_reverse_and_detach_leaves_the_agent_where_it_is: the hand holds the
    # balloon for 0.5 s and lets go; then the balloon's knot carries the human for 2 s
    human = _human(skeleton)
    balloon = _object("balloon", "balloon", velocity=(0.0, 0.5, 0.0), start=tuple(in_hand))
    scene = Scene([human, balloon])
    scene.update(0.0)
    scene.attach("human", "r_hand", "balloon")
    knot = balloon.skeleton.resolve_node("balloon_knot")
    pelvis_path, knot_path = [], []
    shown: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    human_error = 0.0
    start = rel = None
    for k in range(152):
        if k == 31:
            scene.detach("balloon")
        if k == 32:
            scene.attach("balloon", "balloon_knot", "human")
            start = human.posture.gm[:3, 3].copy()
            rel = np.linalg.inv(balloon.kinematics.global_[knot]) @ human.posture.gm
        if k > 0:
            scene.update(k * DT)
        if rel is not None and k >= 32:
            expected = balloon.kinematics.global_[knot] @ rel
            human_error = max(human_error, float(np.abs(human.posture.gm - expected).max()))
        pelvis_path.append(human.kinematics.global_[pelvis, :3, 3].copy())
        knot_path.append(balloon.kinematics.global_[knot, :3, 3].copy())
        if k in (0, 30, 91, 151):
            shown[k] = (human.kinematics.global_.copy(), balloon.kinematics.global_.copy())
    assert start is not None
    m = {
        "box_error_m": tiny(box_error, 1e-12),
        "box_travel_m": f"{np.linalg.norm(box_path[-1] - box_path[0]):.2f}",
        "box_own_x_m": f"{own:.1f}",
        "human_error_m": tiny(human_error, 1e-12),
        "lift_m": f"{human.posture.gm[1, 3] - start[1]:.2f}",
        "carried_away_m": f"{np.linalg.norm(human.posture.gm[:3, 3] - start):.2f}",
    }

    fig = Figure(900, 580, "Attachments (paper 4.3)",
                 "a carried agent follows its node in the same frame; side views, seen "
                 "from +X (the human faces +Z at first, then turns)")
    shades = (GREY, SKY, PURPLE, GREEN)
    # (a)
    pts = np.concatenate([np.concatenate([g[:, :3, 3], _box_corners(b)]) for g, b in carry])
    zy = side_view(pts)
    p = fig.panel((60, 75, 360, 380), (float(zy[:, 0].min()), float(zy[:, 0].max())),
                  (0.0, float(zy[:, 1].max())), equal=True, pad=0.08)
    p.axes("z (m)", "y (m)", "a human carrying a box (3 s)")
    for k, colour in zip((0, 90, 180), shades, strict=False):
        g, gm = carry[k]
        stick(p, skeleton, g, side_view, colour, opacity=0.9, width=1.5)
        corners = side_view(_box_corners(gm))
        for a, b in BOX_EDGES:
            p.line(corners[[a, b]], colour, 1.5)
        p.text(g[pelvis, 2, 3], 0.0, f"{k * DT:g} s", colour, dx=0, dy=-4, size=10)
    p.line(side_view(box_path), ORANGE, 2.5, most=181)
    p.line(side_view(hand_path), BLUE, 1.5, dash="4 3", most=181)
    # (b)
    every = np.concatenate([*(g[:, :3, 3] for g, _ in shown.values()),
                            *(b[:, :3, 3] for _, b in shown.values()),
                            np.array(knot_path) + [0.0, 0.31, 0.0]])
    zy = side_view(every)
    q = fig.panel((480, 75, 360, 380), (float(zy[:, 0].min()), float(zy[:, 0].max())),
                  (0.0, float(zy[:, 1].max())), equal=True, pad=0.08)
    q.axes("z (m)", "y (m)", "roles reversed: the balloon lifts the human")
    for (k, (g, b)), colour in zip(shown.items(), shades, strict=True):
        stick(q, skeleton, g, side_view, colour, opacity=0.9, width=1.5)
        _draw_balloon(q, balloon.skeleton, b, colour, f"{k * DT:.1f} s")
    q.line(side_view(np.array(knot_path)), ORANGE, 2.0, dash="4 3", most=152)
    q.line(side_view(np.array(pelvis_path)), BLACK, 2.5, most=152)
    fig.legend(60, 505, [
        ("box centre path (held by the right hand)", ORANGE, ""),
        ("right hand (wrist) path", BLUE, "4 3"),
        ("human and box at 0, 1.5 and 3 s", SKY, ""),
    ])
    fig.legend(480, 505, [
        ("human's pelvis path (carried from 0.53 s)", BLACK, ""),
        ("balloon knot path", ORANGE, "4 3"),
        ("0-0.5 s: the human holds the balloon", GREY, ""),
    ])
    return fig, m


# ---------------------------------------------------------------------------------------
# Buffer actions (paper 4.5, Figure 16): the setup of test_buffer.py
# ---------------------------------------------------------------------------------------

def _body(panel: Panel, skeleton: Skeleton, capsules: Any, globals_: np.ndarray,
          highlight: dict[str, str]) -> None:
    """Every geometry of the humanoid as a capsule, side view; ``highlight`` paints some."""
    left, top, width, height = panel.box
    clip = f"clip{len(panel.figure.body)}"
    panel.figure.add(f'<clipPath id="{clip}"><rect x="{_n(left)}" y="{_n(top)}" '
                     f'width="{_n(width)}" height="{_n(height)}"/></clipPath>')
    panel.figure.add(f'<g clip-path="url(#{clip})">')
    order = [n for n in capsules.names if n not in highlight] + list(highlight)
    for name in order:
        i = capsules.names.index(name)
        m = globals_[capsules.nodes[i]]
        centre, axis = capsules.centre[i], capsules.axis[i] * capsules.half_length[i]
        ends = np.array([centre - axis, centre + axis]) @ m[:3, :3].T + m[:3, 3]
        panel.capsule(side_view(ends), float(capsules.radius[i]), highlight.get(name, GREY),
                      0.8 if name in highlight else 0.3)
    panel.figure.add("</g>")


def buffer_actions(skeleton: Skeleton) -> tuple[Figure, dict[str, str]]:
    """Hand-trunk depth over the sequence: direct, with a rest-pose action, a rest frame."""
    with tempfile.TemporaryDirectory() as folder:
        clips = write_clips(skeleton, Path(folder))
        a, b = keyframes(skeleton, clips)
        plans = {"action": plan_buffer(skeleton, a, b, transition=TRANSITION, rate=RATE),
                 "frame": plan_buffer(skeleton, a, b, transition=TRANSITION, rate=RATE,
                                      strategy="frame")}
        runs = {"direct": sequence(skeleton, clips)}
        runs.update({name: sequence(skeleton, clips, plan) for name, plan in plans.items()})
    query = hand_trunk(skeleton)
    whole = SelfCollision(skeleton)
    depth = {name: query.depths(g).max(axis=1) * 1e3 for name, (_, g, _) in runs.items()}
    times, direct, switch = runs["direct"]
    worst = int(np.argmax(depth["direct"]))
    pair = query.pair_names[int(np.argmax(query.depths(direct[worst])))]
    m = {
        "auto_picks": plans["action"].buffer,
        "direct_mm": f"{depth['direct'].max():+.1f}",
        "action_mm": f"{depth['action'].max():+.1f}",
        "frame_mm": f"{depth['frame'].max():+.1f}",
        "action_whole_body_mm": f"{whole.depths(runs['action'][1]).max() * 1e3:+.1f}",
        "worst_at_s": f"{times[worst]:.2f}",
        "worst_pair": f"{pair[0]}-{pair[1]}",
        "action_delay_s": f"{plans['action'].delay:.2f}",
    }
    fig = Figure(900, 520, "Buffer actions (paper 4.5, Figure 16)",
                 "\"be attentive\" (hands behind the back) then \"what's the time?\" "
                 "(the left hand in front): hands against the trunk")
    lo = math.floor(min(d.min() for d in depth.values()) / 50) * 50
    hi = math.ceil(max(d.max() for d in depth.values()) / 50 + 0.2) * 50
    p = fig.panel((70, 75, 420, 330), (0.0, float(times[-1])), (lo, hi))
    p.band((0.0, float(times[-1])), (0.0, hi), ORANGE, 0.08)
    p.band((switch, switch + TRANSITION), (lo, hi), GREY, 0.15)
    p.axes("time (s)", "largest hand-trunk depth (mm)", "penetration over the sequence")
    p.text(0.05, hi, "above 0: a hand inside the trunk", ORANGE, dy=14, size=11)
    p.text(switch, lo, "switch", GREY, dx=4, dy=-6, size=10)
    style = {"direct": (ORANGE, ""), "action": (BLUE, ""), "frame": (GREEN, "6 4")}
    for name, d in depth.items():
        colour, dash = style[name]
        p.line(np.column_stack([runs[name][0], d]), colour, 2.5, dash=dash, most=241)
    capsules = query.capsules
    xlim, ylim = (-0.45, 0.45), (0.6, 1.8)
    for i, (name, title) in enumerate((("direct", "direct, at the worst frame"),
                                       ("action", "with the rest-pose action"))):
        g = runs[name][1][worst]
        q = fig.panel((555 + i * 180, 75, 140, 330), xlim, ylim, equal=True)
        q.axes("z (m)", "y (m)" if i == 0 else "", "")
        fig.note(555 + i * 180, 68, title, size=11)
        hot = {n: (ORANGE if d > 0 else SKY) for n, d in
               zip(capsules.names, _geometry_depths(query, g), strict=True)}
        _body(q, skeleton, capsules, g, {"pelvis": hot["pelvis"], "l_forearm": PURPLE,
                                        "l_hand": PURPLE})
    fig.legend(70, 455, [
        (f"direct transition (largest {m['direct_mm']} mm)", ORANGE, ""),
        (f"a rest-pose action between them ({m['action_mm']} mm; auto picks "
         f"'{m['auto_picks']}')", BLUE, ""),
        (f"rest frame merged into the second ({m['frame_mm']} mm)", GREEN, "6 4"),
    ])
    fig.note(555, 455, f"side views at {m['worst_at_s']} s (the collision model): the",
             size=11)
    fig.note(555, 470, "left forearm and hand (purple), the pelvis", size=11)
    fig.note(555, 485, "(orange when the hand is in it)", size=11)
    return fig, m


def _geometry_depths(query: SelfCollision, globals_: np.ndarray) -> np.ndarray:
    """Per geometry of the query, the largest depth of the pairs it is in (metres)."""
    depths = query.depths(globals_)
    out = np.full(len(query.capsules.names), -np.inf)
    for (i, j), d in zip(query.pairs, depths, strict=True):
        out[i] = max(out[i], d)
        out[j] = max(out[j], d)
    return out


# ---------------------------------------------------------------------------------------

FIGURES: dict[str, Callable[[Skeleton], tuple[Figure, dict[str, str]]]] = {
    "floor-contact": floor_contact,
    "location-modes": location_modes,
    "location-drift": location_drift,
    "motion-flow": motion_flow,
    "attachments": attachments,
    "buffer-actions": buffer_actions,
}


def make(names: Iterable[str], out: Path) -> dict[str, dict[str, str]]:
    """Write ``out/<name>.svg`` for each figure; returns its measurements by name."""
    out.mkdir(parents=True, exist_ok=True)
    skeleton = build_humanoid()
    measured = {}
    for name in names:
        figure, values = FIGURES[name](skeleton)
        path = out / f"{name}.svg"
        data = figure.svg().encode("utf-8")
        path.write_bytes(data)
        measured[name] = values
        shown = ", ".join(f"{k}={v}" for k, v in values.items())
        print(f"{path.name}: {len(data) / 1024:.1f} kB; {shown}", flush=True)
    return measured


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("figures", nargs="*", metavar="FIGURE",
                        help=f"figures to make (default all: {', '.join(FIGURES)})")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT,
                        help="folder the SVG files are written to (default docs/figures)")
    args = parser.parse_args(argv)
    unknown = [name for name in args.figures if name not in FIGURES]
    if unknown:
        parser.error(f"unknown figure {', '.join(unknown)} (figures: {', '.join(FIGURES)})")
    make(args.figures or list(FIGURES), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
