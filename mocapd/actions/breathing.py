"""Breathing: a slow chest motion layered on top of whatever the spine does (added mode)."""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np

from mocapd.actions.oscillate import dof_selection, parts_of
from mocapd.animation.action import ADDED, ActionParameterError, Param, SpecialisedAction

BREATHING_PARTS = ("THORAX", "ABDOMEN")


class BreathingAction(SpecialisedAction):
    """Extends the thoracic and lumbar spine on each inhale, by ``depth`` in all.

    The default DOF are the flexion DOF of THORAX and ABDOMEN (``*_flexion``); the
    extension is shared equally among them. Each breath is a raised cosine
    ``depth * (1 - cos(2 pi rate tau)) / 2`` (inhale, then exhale back to neutral), so
    the contribution starts at zero. Added mode: it never conflicts with other actions.
    """

    kind: ClassVar[str] = "breathing"
    rehearsable = True  # (a function of the time: tests/animation/test_rehearse.py)
    modes: ClassVar[tuple[str, ...]] = (ADDED,)
    default_mode: ClassVar[str] = ADDED
    PARAMS: ClassVar[tuple[Param, ...]] = (
        Param("dofs", "str_list", (), "DOF to drive instead of the THORAX and ABDOMEN "
              "flexion DOF", runtime=False),
        Param("rate", "float", 0.25, "breaths per second", 0.02, 2.0, unit="Hz"),
        Param("depth", "float", 0.04, "total spine extension at full inhale", 0.0, 0.3,
              unit="rad"),
    )

    def __init__(self, name: str, skeleton: Any, **params: Any) -> None:
        super().__init__(name, skeleton, **params)
        self._cycle = 0.0
        self._last_t: float | None = None

    def build_scope(self, skeleton: Any) -> tuple[set[str], np.ndarray, bool]:
        if self.params["dofs"]:
            dof = dof_selection(skeleton, self.params["dofs"], ())
        else:
            dof = np.array(
                [i for part in BREATHING_PARTS if part in skeleton.body_parts
                 for i in skeleton.body_parts[part]
                 if skeleton.dof_names[int(i)].endswith("flexion")],
                dtype=np.intp,
            )
            dof.sort()
        if dof.size == 0:
            raise ActionParameterError(
                "breathing: the skeleton has no THORAX/ABDOMEN flexion DOF; name them in 'dofs'"
            )
        return parts_of(skeleton, dof), dof, False

    def on_activate(self, t: float) -> None:
        self._cycle = 0.0
        self._last_t = t

    def generate(self, t: float) -> None:
        p = self.params
        dt = 0.0 if self._last_t is None else t - self._last_t
        self._last_t = t
        self._cycle += 2.0 * math.pi * p["rate"] * dt
        # Extension is negative flexion; the depth is shared by the DOF of the scope.
        amount = -p["depth"] / self.scope.size * 0.5 * (1.0 - math.cos(self._cycle))
        self.scope.values.fill(amount)
