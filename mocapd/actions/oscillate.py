"""A sinusoid on chosen DOF: the test signal of the paper's Table 2."""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any, ClassVar

import numpy as np

from mocapd.animation.action import ActionParameterError, Param, SpecialisedAction


def dof_selection(skeleton: Any, dof_names: Iterable[str], parts: Iterable[str]) -> np.ndarray:
    """Sorted DOF indices named directly or through their body parts (clear errors)."""
    chosen: set[int] = set()
    for name in dof_names:
        try:
            chosen.add(int(skeleton.dof_index(name)))
        except KeyError:
            raise ActionParameterError(f"unknown DOF {name!r}") from None
    for part in parts:
        if part not in skeleton.body_parts:
            known = ", ".join(skeleton.body_part_names)
            raise ActionParameterError(f"unknown body part {part!r}; known: {known}")
        chosen.update(int(i) for i in skeleton.body_parts[part])
    return np.array(sorted(chosen), dtype=np.intp)


def parts_of(skeleton: Any, dof: np.ndarray) -> set[str]:
    """The body-part names the DOF belong to."""
    names = skeleton.body_part_names
    return {names[int(i)] for i in np.unique(np.asarray(skeleton.part_of_dof)[dof])}


class OscillateAction(SpecialisedAction):
    """Drives the chosen DOF with ``offset + amplitude * sin(phase + 2 pi f tau)``.

    ``tau`` is the time since activation; the phase accumulates frame by frame, so a
    frequency change while running bends the curve without a jump.
    """

    kind: ClassVar[str] = "oscillate"
    rehearsable = True  # (a function of the time: tests/animation/test_rehearse.py)
    PARAMS: ClassVar[tuple[Param, ...]] = (
        Param("dofs", "str_list", (), "DOF names to drive", runtime=False),
        Param("parts", "str_list", (), "body parts whose DOF to drive", runtime=False),
        Param("amplitude", "float", 0.5, "peak deviation from the offset", 0.0, math.pi,
              unit="rad"),
        Param("frequency", "float", 0.5, "oscillations per second", 0.0, 50.0, unit="Hz"),
        Param("phase", "float", 0.0, "phase at activation", -2 * math.pi, 2 * math.pi,
              unit="rad"),
        Param("offset", "float", 0.0, "centre value of the sinusoid", -2 * math.pi,
              2 * math.pi, unit="rad"),
    )

    def __init__(self, name: str, skeleton: Any, **params: Any) -> None:
        super().__init__(name, skeleton, **params)
        self._cycle = 0.0
        self._last_t: float | None = None

    def build_scope(self, skeleton: Any) -> tuple[set[str], np.ndarray, bool]:
        dof = dof_selection(skeleton, self.params["dofs"], self.params["parts"])
        if dof.size == 0:
            raise ActionParameterError("oscillate: give at least one DOF name or body part")
        return parts_of(skeleton, dof), dof, False

    def on_activate(self, t: float) -> None:
        self._cycle = 0.0
        self._last_t = t

    def generate(self, t: float) -> None:
        p = self.params
        dt = 0.0 if self._last_t is None else t - self._last_t
        self._last_t = t
        self._cycle += 2.0 * math.pi * p["frequency"] * dt
        self.scope.values.fill(p["offset"] + p["amplitude"] * math.sin(self._cycle + p["phase"]))
