"""Nodding the head: a simple generator living inside its specialised action."""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np

from mocapd.animation.action import (
    ADDED,
    ActionParameterError,
    ActionState,
    Param,
    SpecialisedAction,
)


class NodAction(SpecialisedAction):
    """Nods ``count`` times (0: until stopped), then stops itself over ``release`` s.

    Each nod is one raised-cosine cycle of the head flexion DOF:
    ``amplitude * (1 - cos(2 pi frequency tau)) / 2`` on top of the rest value (blended
    mode) or of whatever the head does (added mode). Body part: HEAD.
    """

    kind: ClassVar[str] = "nod"
    rehearsable = True  # (a function of the time: tests/animation/test_rehearse.py)
    PARAMS: ClassVar[tuple[Param, ...]] = (
        Param("dof", "str", "head_flexion", "the DOF that nods", runtime=False),
        Param("amplitude", "float", 0.25, "how far the head goes down", 0.0, 1.0, unit="rad"),
        Param("frequency", "float", 1.0, "nods per second", 0.05, 5.0, unit="Hz"),
        Param("count", "int", 2, "number of nods, 0 for endless", 0, 1000),
        Param("release", "float", 0.3, "fade-out after the last nod", 0.0, 10.0, unit="s"),
    )

    def __init__(self, name: str, skeleton: Any, **params: Any) -> None:
        super().__init__(name, skeleton, **params)
        self._rest = float(skeleton.rest_dof[self.scope.dof[0]])
        self._cycle = 0.0
        self._last_t: float | None = None

    def build_scope(self, skeleton: Any) -> tuple[set[str], np.ndarray, bool]:
        try:
            index = int(skeleton.dof_index(self.params["dof"]))
        except KeyError:
            raise ActionParameterError(f"nod: unknown DOF {self.params['dof']!r}") from None
        part = skeleton.body_part_names[int(skeleton.part_of_dof[index])]
        return {part}, np.array([index], dtype=np.intp), False

    @property
    def nods_done(self) -> float:
        """How many nods have been made since activation (fractional)."""
        return self._cycle / (2.0 * math.pi)

    def on_activate(self, t: float) -> None:
        self._cycle = 0.0
        self._last_t = t

    def generate(self, t: float) -> None:
        p = self.params
        dt = 0.0 if self._last_t is None else t - self._last_t
        self._last_t = t
        count = p["count"]
        self._cycle += 2.0 * math.pi * p["frequency"] * dt
        if count and self._cycle >= 2.0 * math.pi * count:
            self._cycle = 2.0 * math.pi * count  # the last nod ends at rest and stays there
            if self.state != ActionState.STOPPING:
                self.stop(p["release"], t=t)
        base = 0.0 if self.mode == ADDED else self._rest
        self.scope.values[0] = base + p["amplitude"] * 0.5 * (1.0 - math.cos(self._cycle))
