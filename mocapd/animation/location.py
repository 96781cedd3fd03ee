"""Location modes (paper section 4.1): how an action's absolute location reaches the agent.

An action that drives the Global Motion node writes an absolute placement each frame
(``scope.gm``). Its *location mode*, chosen when it starts, decides what the agent
blends:

- ``default``: the placement as written. The agent slides from where it is to where the
  action says (Figure 8); absolute control, e.g. a path that avoids furniture.
- ``offset`` (Offset Adjust): at activation, the floor-plane motion that takes the
  action's first placement onto the agent's location is computed once and applied to
  every later placement (one matrix product per frame). Another action that moves the
  agent and ends before this one leaves the agent drifting back onto this one's path
  (Figure 9).
- ``dynamic`` (Dynamic Adjust): each frame the action's motion since its previous frame
  is applied to where the agent is (one inversion, two products per frame): coherent
  whatever the order of activation (Figure 10).

The correction is a motion in the floor plane: a turn about the world's up axis (+Y)
and a horizontal translation. The action keeps its own height, tilt and roll, which
belong to its motion, not to where it happens.
"""

from __future__ import annotations

import math

import numpy as np

DEFAULT = "default"
OFFSET = "offset"
DYNAMIC = "dynamic"
LOCATION_MODES = (DEFAULT, OFFSET, DYNAMIC)


def heading(placement: np.ndarray) -> float:
    """The turn about world +Y of a placement's forward axis (+Z; +X when it points up)."""
    r = placement[:3, :3]
    x, z = float(r[0, 2]), float(r[2, 2])
    if x * x + z * z < 1e-12:  # lying along the vertical: use the side axis instead
        return math.atan2(-float(r[2, 0]), float(r[0, 0]))
    return math.atan2(x, z)


def floor_motion(to: np.ndarray, frm: np.ndarray) -> np.ndarray:
    """(4, 4) the floor-plane motion taking placement ``frm`` onto ``to``: a turn about
    +Y by the heading difference, about ``frm``'s position, then the horizontal move."""
    turn = heading(to) - heading(frm)
    c, s = math.cos(turn), math.sin(turn)
    rot = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    out = np.eye(4)
    out[:3, :3] = rot
    source = np.array([frm[0, 3], 0.0, frm[2, 3]])
    target = np.array([to[0, 3], 0.0, to[2, 3]])
    out[:3, 3] = target - rot @ source
    return out


class LocationAdjust:
    """The location mode of one action and its state (the correction in use)."""

    __slots__ = ("_correction", "_previous", "mode")

    def __init__(self, mode: str = DEFAULT) -> None:
        self.mode = check_mode(mode)
        self._correction: np.ndarray | None = None
        self._previous: np.ndarray | None = None

    def reset(self, mode: str) -> None:
        """A new activation in ``mode``: the correction is taken at its first frame."""
        self.mode = check_mode(mode)
        self._correction = None
        self._previous = None

    def apply(self, placement: np.ndarray, agent: np.ndarray) -> np.ndarray:
        """The placement the agent blends, from the action's ``placement`` and the agent's
        current (last blended) location ``agent``."""
        if self.mode == DEFAULT:
            return placement
        if self.mode == OFFSET:
            if self._correction is None:
                self._correction = floor_motion(agent, placement)
            return self._correction @ placement
        # dynamic: this frame's motion of the action, from where the agent is
        previous = placement if self._previous is None else self._previous
        self._previous = placement.copy()
        return floor_motion(agent, previous) @ placement

    @property
    def correction(self) -> np.ndarray | None:
        """The offset correction in use (``offset`` mode, after its first frame)."""
        return None if self._correction is None else self._correction.copy()


def check_mode(mode: str) -> str:
    """``mode`` if it is a location mode; ValueError naming the modes otherwise."""
    if mode not in LOCATION_MODES:
        raise ValueError(f"unknown location mode {mode!r}; modes are "
                         f"{', '.join(LOCATION_MODES)}")
    return mode
