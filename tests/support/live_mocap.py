"""A live-mocap action calibrated at the rest posture and started, for tests that feed
it sensor frames of a known motion (``mocapd.evaluation.segment_poses``)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from mocapd.animation.agent import Agent
from mocapd.drivers.frame import SensorFrame
from mocapd.evaluation.segment_poses import segment_poses


def calibrated_live(skeleton: Any, segments: Sequence[str], *, name: str = "performer",
                    **params: Any) -> tuple[Agent, Any]:
    """An agent ``name`` and its live-mocap action ``live`` (``params``: the action's
    parameters), calibrated on still frames of the rest posture at 100 Hz from time 0,
    started at once and evaluated at time 0."""
    agent = Agent(name, skeleton)
    action = agent.create_action("live-mocap", "live", **params)
    cal = action.calibrate(window_s=0.05)
    pos, quat = segment_poses(skeleton, skeleton.rest_dof[None], skeleton.rest_gm[None],
                              segments)
    valid = np.ones(len(segments), dtype=bool)
    k = 0
    while cal.result is None:
        action.feed(SensorFrame("tracker", k, pos[0], quat[0], valid, int(k * 1e7)))
        k += 1
    agent.start("live", duration=0.0)
    agent.update(0.0)
    return agent, action
