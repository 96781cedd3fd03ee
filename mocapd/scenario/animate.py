"""Rendering a scenario to frames: what ``mocapd animate`` does, as a library function.

:func:`render` checks the timeline at the render rate (every refused command is an
error before the first frame), then plays one agent frame by frame through the real
agent (actions, blending, corrections, forward kinematics), keeping every posture and
handing each frame to an optional callback (the JSON-lines writer). The postures come
back as arrays ready for :func:`mocapd.io.bvh.write_bvh`.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mocapd.animation.agent import Agent
from mocapd.animation.skeleton import Skeleton
from mocapd.scenario.script import Scenario, check_timeline, frame_count, play

log = logging.getLogger(__name__)

FrameCallback = Callable[[int, float, Agent], None]
ProgressCallback = Callable[[int, int], None]


@dataclass
class ActionSpan:
    """When an action contributed during a render and how strongly."""

    kind: str
    first: float | None = None
    last: float | None = None
    peak: float = 0.0


@dataclass
class Rendering:
    """The rendered postures of one agent.

    ``times`` (F,) seconds, ``dof`` (F, n_dof) radians, ``gm`` (F, 4, 4) (only the
    last frame when rendered with ``keep_frames=False``; ``n_frames`` counts them all);
    ``spans`` per action when its effective weight was above zero; ``faults`` the
    agent's fault counts; ``seconds`` the wall time the render took.
    """

    agent: str
    skeleton: Skeleton
    rate: float
    times: np.ndarray
    dof: np.ndarray
    gm: np.ndarray
    spans: dict[str, ActionSpan] = field(default_factory=dict)
    faults: dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0
    #: frames rendered (``len(times)`` unless the frames were not kept)
    n_frames: int = -1

    def __post_init__(self) -> None:
        if self.n_frames < 0:
            self.n_frames = len(self.times)

    @property
    def duration(self) -> float:
        """Time of the last frame (seconds)."""
        return float(self.times[-1]) if len(self.times) else 0.0


def render(
    scenario: Scenario,
    rate: float | None = None,
    duration: float | None = None,
    agent: str | None = None,
    on_frame: FrameCallback | None = None,
    progress: ProgressCallback | None = None,
    kinematics: Any = None,
    keep_frames: bool = True,
) -> Rendering:
    """Render ``agent`` (default: the first) of ``scenario`` at ``rate`` frames/s.

    ``rate`` and ``duration`` default to the scenario's. With ``keep_frames=False``
    the postures are only handed to ``on_frame`` (a long render streamed to a file
    needs no memory for them): ``times``, ``dof`` and ``gm`` then hold the last frame
    only. Raises
    :class:`~mocapd.scenario.script.ScenarioError` for a command refused at the render rate
    (before any frame is rendered) and ``KeyError`` for an unknown agent.
    """
    rate = scenario.rate if rate is None else float(rate)
    duration = scenario.duration if duration is None else float(duration)
    if not (np.isfinite(rate) and rate > 0):
        raise ValueError(f"rate must be positive, got {rate!r}")
    if not (np.isfinite(duration) and duration >= 0):
        raise ValueError(f"duration must be >= 0 s, got {duration!r}")
    spec = scenario.agent(agent)
    check_timeline(scenario, rate, duration)
    n = frame_count(duration, rate)
    kept = n if keep_frames else 1
    times = np.empty(kept)
    dof = np.empty((kept, spec.skeleton.n_dof))
    gm = np.empty((kept, 4, 4))
    spans: dict[str, ActionSpan] = {}
    every = max(1, n // 100)
    started = time.perf_counter()
    agent_obj: Agent | None = None
    for k, t, agents in play(scenario, rate, duration, agents=[spec.name],
                             kinematics=kinematics):
        agent_obj = agents[spec.name]
        posture = agent_obj.posture
        row = k if keep_frames else 0
        times[row] = t
        dof[row] = posture.dof
        gm[row] = posture.gm
        _track_spans(spans, agent_obj, t)
        if on_frame is not None:
            on_frame(k, t, agent_obj)
        if progress is not None and (k % every == 0 or k == n - 1):
            progress(k + 1, n)
    seconds = time.perf_counter() - started
    faults = agent_obj.faults.snapshot() if agent_obj is not None else {}
    log.info("rendered %s: %d frames at %g Hz in %.2f s", spec.name, n, rate, seconds)
    return Rendering(spec.name, spec.skeleton, rate, times, dof, gm, spans, faults, seconds, n)


def _track_spans(spans: dict[str, ActionSpan], agent: Agent, t: float) -> None:
    for name, weight in agent.effective_weights().items():
        span = spans.get(name)
        if span is None:
            span = spans[name] = ActionSpan(agent.actions[name].kind)
        if weight > 0.0:
            if span.first is None:
                span.first = t
            span.last = t
            span.peak = max(span.peak, weight)
