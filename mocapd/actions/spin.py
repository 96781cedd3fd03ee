"""Spin the agent about a world axis through where it stands (a location contribution)."""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np

from mocapd.animation.action import BLENDED, ActionParameterError, Param, SpecialisedAction


class SpinAction(SpecialisedAction):
    """Turns the agent at ``speed`` rad/s about ``axis`` (world frame) through its position.

    At activation the action takes the agent's current location; its contribution is
    that location rotated by the accumulated angle about the axis through its origin.
    It drives no DOF: only the location (pseudo body part ``GM``).
    """

    kind: ClassVar[str] = "spin"
    modes: ClassVar[tuple[str, ...]] = (BLENDED,)
    PARAMS: ClassVar[tuple[Param, ...]] = (
        Param("axis", "vec3", (0.0, 1.0, 0.0), "world axis to turn about (normalised)"),
        Param("speed", "float", math.pi / 2, "angular speed, positive by the right-hand "
              "rule about the axis", -20 * math.pi, 20 * math.pi, unit="rad/s"),
    )

    def __init__(self, name: str, skeleton: Any, **params: Any) -> None:
        super().__init__(name, skeleton, **params)
        self._set_axis(self.params["axis"])
        self._set_origin(np.eye(4))
        self._angle = 0.0
        self._last_t: float | None = None

    def _set_axis(self, axis: tuple[float, float, float]) -> None:
        # Rodrigues: R(angle) = I + sin(angle) K + (1 - cos(angle)) K^2, K the axis' skew.
        x, y, z = self._unit_axis(axis)
        self._k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
        self._k2 = self._k @ self._k

    def _set_origin(self, origin: np.ndarray) -> None:
        """Turn from ``origin`` (4, 4) from now on: R(angle) @ O = O + sin(angle) K O +
        (1 - cos(angle)) K^2 O, so each frame is one product of the coefficients
        (1, sin, 1 - cos) with the three matrices stacked here; the translation,
        constant, is written here too."""
        self._origin = origin
        rotation = origin[:3, :3]
        self._basis = np.stack([rotation, self._k @ rotation, self._k2 @ rotation]).reshape(3, 9)
        self._coefficients = np.ones(3)
        gm = self.scope.gm
        gm[:3, 3] = origin[:3, 3]
        gm[3] = (0.0, 0.0, 0.0, 1.0)

    @staticmethod
    def _unit_axis(axis: tuple[float, float, float]) -> np.ndarray:
        v = np.asarray(axis, dtype=float)
        n = float(np.linalg.norm(v))
        if n < 1e-9:
            raise ActionParameterError("spin: the axis must not be zero")
        return v / n

    def build_scope(self, skeleton: Any) -> tuple[set[str], np.ndarray, bool]:
        self._unit_axis(self.params["axis"])
        return set(), np.zeros(0, dtype=np.intp), True

    def set_params(self, **params: Any) -> None:
        if "axis" in params:
            checked = self.validate_params({"axis": params["axis"]}, creating=False)
            self._unit_axis(checked["axis"])
        super().set_params(**params)

    def on_params_changed(self, names: tuple[str, ...]) -> None:
        if "axis" in names:
            # Keep the turn made so far; continue about the new axis from here.
            origin = self.scope.gm.copy()
            self._angle = 0.0
            self._set_axis(self.params["axis"])
            self._set_origin(origin)

    def on_activate(self, t: float) -> None:
        self._set_origin(np.array(self.posture.gm, dtype=float))
        self._angle = 0.0
        self._last_t = t

    @property
    def angle(self) -> float:
        """The angle turned since activation or the last axis change (radians, unbounded)."""
        return self._angle

    def generate(self, t: float) -> None:
        dt = 0.0 if self._last_t is None else t - self._last_t
        self._last_t = t
        self._angle += self.params["speed"] * dt
        a = self._angle
        coefficients = self._coefficients
        coefficients[1] = math.sin(a)
        coefficients[2] = 1.0 - math.cos(a)
        self.scope.gm[:3, :3] = (coefficients @ self._basis).reshape(3, 3)
