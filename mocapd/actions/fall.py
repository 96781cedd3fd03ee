"""Falling under gravity onto a floor, with optional bounces (a physics-based generator).

The object keeps its shape and orientation from the moment of activation; only its
height changes. Its lowest geometry point starts at height ``h0`` above the floor
plane ``y = floor`` and moves as a free fall, ``h(tau) = h0 - g tau^2 / 2``, until it
meets the floor at ``t_hit = sqrt(2 h0 / g)`` with speed ``v0 = sqrt(2 g h0)``. With a
restitution ``e > 0`` it leaves the floor again at ``v1 = e v0`` and flies for
``2 v1 / g``, and so on, until a rebound would be slower than ``min_speed``: from then
on it rests with its lowest point on the floor. Every height is a closed-form function
of the time since activation, so the path does not depend on the frame rate.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np

from mocapd.animation.action import (
    BLENDED,
    ActionParameterError,
    ActionState,
    Param,
    SpecialisedAction,
)
from mocapd.animation.kinematics import forward_kinematics

__all__ = ["FallAction", "bounce_schedule", "lowest_point"]

#: Bounces are cut after this many (restitution <= 0.95 and min_speed > 0 keep far below).
MAX_BOUNCES = 10_000


def lowest_point(skeleton: Any, globals_: np.ndarray) -> float:
    """The lowest world height (y) of the skeleton's geometry for the node transforms
    ``globals_`` (n_nodes, 4, 4); raises ValueError for a skeleton without geometry.

    Shapes as in :class:`~mocapd.animation.skeleton.Geometry`: a sphere's centre minus
    its radius; a box's centre minus the vertical reach of its half extents; a capsule's
    lower axis end minus its radius; a cylinder's lower rim.
    """
    if not skeleton.geometries:
        raise ValueError(f"{skeleton.name}: no geometry to put on the floor")
    lowest = math.inf
    for geo in skeleton.geometries:
        frame = globals_[geo.node] @ geo.offset
        rot_y = frame[1, :3]  # world y of the geometry frame's axes
        centre = float(frame[1, 3])
        size = geo.size
        if geo.shape == "sphere":
            low = centre - float(size[0])
        elif geo.shape == "box":
            low = centre - 0.5 * float(np.abs(rot_y) @ np.asarray(size[:3], dtype=float))
        else:
            radius, length = float(size[0]), float(size[1])
            axis_y = abs(float(rot_y[1]))
            if geo.shape == "capsule":
                low = centre - 0.5 * length * axis_y - radius
            else:  # cylinder: the lowest point of the lower end disc
                low = centre - 0.5 * length * axis_y - radius * math.sqrt(
                    max(0.0, 1.0 - axis_y * axis_y))
        lowest = min(lowest, low)
    return lowest


def bounce_schedule(drop: float, gravity: float, restitution: float,
                    min_speed: float) -> tuple[np.ndarray, np.ndarray]:
    """Floor contacts of a fall from ``drop`` metres: ``(times, rebound speeds)``.

    ``times[0]`` is the first impact, ``sqrt(2 drop / g)``; ``speeds[k]`` the upward speed
    leaving the floor at ``times[k]`` (0 for the last contact, after which the object
    rests). A rebound slower than ``min_speed`` is not made.
    """
    if drop <= 0.0:
        return np.zeros(1), np.zeros(1)
    times = [math.sqrt(2.0 * drop / gravity)]
    speeds: list[float] = []
    v = restitution * math.sqrt(2.0 * gravity * drop)
    while v >= min_speed and v > 0.0 and len(times) < MAX_BOUNCES:
        speeds.append(v)
        times.append(times[-1] + 2.0 * v / gravity)
        v *= restitution
    speeds.append(0.0)
    return np.asarray(times), np.asarray(speeds)


class FallAction(SpecialisedAction):
    """Lets the agent fall under gravity until its lowest geometry point meets the floor.

    At activation the action takes the agent's placement and posture; its location
    contribution is that placement moved down (and up again on bounces) so that the
    lowest point of the geometry follows a ballistic path onto the horizontal floor
    ``y = floor``; restitution makes it bounce until a rebound would be slower than
    ``min_speed``. It drives no DOF: only the location (pseudo body part ``GM``). An
    agent whose geometry already touches or crosses the floor stays where it is.
    """

    kind: ClassVar[str] = "fall"
    modes: ClassVar[tuple[str, ...]] = (BLENDED,)
    PARAMS: ClassVar[tuple[Param, ...]] = (
        Param("floor", "float", 0.0, "height of the floor plane (world y)", -1e3, 1e3,
              unit="m"),
        Param("gravity", "float", 9.81, "downward acceleration", 0.01, 100.0,
              unit="m/s^2"),
        Param("restitution", "float", 0.0, "rebound speed / impact speed (0: no bounce)",
              0.0, 0.95),
        Param("min_speed", "float", 0.05, "rebounds slower than this are not made", 1e-3,
              100.0, unit="m/s"),
        Param("at_rest", "str", "hold", "once at rest: hold the placement or stop",
              choices=("hold", "stop")),
        Param("release", "float", 0.3, "fade-out when stopping at rest", 0.0, 10.0,
              unit="s"),
    )

    def __init__(self, name: str, skeleton: Any, **params: Any) -> None:
        super().__init__(name, skeleton, **params)
        self._origin = np.array(skeleton.rest_gm, dtype=float)
        self._start_low = 0.0
        self._times = np.zeros(1)
        self._speeds = np.zeros(1)
        self._activated = 0.0
        self._tau = 0.0
        self._low = 0.0
        self._g = float(self.params["gravity"])
        self._drop = self._apex = self._shift = 0.0

    def build_scope(self, skeleton: Any) -> tuple[set[str], np.ndarray, bool]:
        if not skeleton.geometries:
            raise ActionParameterError(
                f"fall: {skeleton.name} has no geometry to put on the floor")
        return set(), np.zeros(0, dtype=np.intp), True

    # -- the fall ------------------------------------------------------------------------

    def on_activate(self, t: float) -> None:
        self._origin = np.array(self.posture.gm, dtype=float)
        globals_ = forward_kinematics(self.skeleton, np.asarray(self.posture.dof, dtype=float),
                                      self._origin)
        self._start_low = lowest_point(self.skeleton, globals_)
        self._activated = t
        self._plan()

    def on_params_changed(self, names: tuple[str, ...]) -> None:
        if self.activated_at is None or not {"floor", "gravity", "restitution",
                                             "min_speed"} & set(names):
            return
        # Continue from where the object is now: a new fall from its current lowest
        # point and vertical speed, under the new floor, gravity or restitution.
        _, speed = self._state(self._tau)
        self._origin[1, 3] += self._low - self._start_low
        self._start_low = self._low
        self._activated += self._tau
        self._tau = 0.0
        self._plan(speed)

    def _plan(self, speed: float = 0.0) -> None:
        """Contact times of a fall from the current start height with upward ``speed``."""
        p = self.params
        g = self._g = p["gravity"]
        drop = self._drop = self._start_low - p["floor"]
        if drop > 0.0 or (drop >= 0.0 and speed > 0.0):
            # Moving at `speed` (up > 0) from `drop`: a fall from the apex of that
            # flight, which comes ``speed / g`` later (earlier when moving down).
            self._apex = drop + speed * speed / (2.0 * g)
            self._shift = speed / g
            times, self._speeds = bounce_schedule(self._apex, g, p["restitution"],
                                                  p["min_speed"])
            self._times = times + self._shift
        else:  # on or below the floor: nothing to fall to
            self._apex, self._shift = 0.0, 0.0
            self._times, self._speeds = np.zeros(1), np.zeros(1)

    def _state(self, tau: float) -> tuple[float, float]:
        """Height of the lowest point above the floor and its upward speed at ``tau``."""
        if self._apex <= 0.0:
            return self._drop, 0.0
        g = self._g
        times = self._times
        if tau < times[0]:  # the first flight, through the apex at ``shift``
            s = tau - self._shift
            return self._apex - 0.5 * g * s * s, -g * s
        k = int(np.searchsorted(times, tau, side="right")) - 1
        v = float(self._speeds[k])
        if v == 0.0:
            return 0.0, 0.0
        s = tau - float(times[k])
        return max(v * s - 0.5 * g * s * s, 0.0), v - g * s

    @property
    def rest_time(self) -> float:
        """Seconds from activation (or the last parameter change) to coming to rest."""
        return max(float(self._times[-1]), 0.0) if self._apex > 0.0 else 0.0

    @property
    def resting(self) -> bool:
        """Whether the object has come to rest on the floor (at the last frame)."""
        return self._tau >= self.rest_time

    def generate(self, t: float) -> None:
        self._tau = tau = t - self._activated
        height, _ = self._state(tau)
        gm = self.scope.gm
        gm[:] = self._origin
        gm[1, 3] += height - self._drop
        self._low = self._start_low + height - self._drop
        if (self.resting and self.params["at_rest"] == "stop"
                and self.state in (ActionState.STARTING, ActionState.ACTIVE)):
            self.stop(self.params["release"], t=t)

    def describe_state(self) -> dict[str, Any]:
        out = super().describe_state()
        bounces = int(np.count_nonzero(self._times[:-1] <= self._tau)) if self._apex > 0 else 0
        out.update({"height": self._low - self.params["floor"], "resting": self.resting,
                    "bounces": bounces, "rest_time": self.rest_time})
        return out
