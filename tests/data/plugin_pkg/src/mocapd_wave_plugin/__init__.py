"""A third-party specialised action: waves the right forearm (test fixture for plugins)."""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np

from mocapd.animation.action import Param, SpecialisedAction


class WaveAction(SpecialisedAction):
    """Swings the right elbow between ``low`` and ``high`` at ``rate`` waves per second."""

    kind: ClassVar[str] = "wave"
    PARAMS: ClassVar[tuple[Param, ...]] = (
        Param("rate", "float", 1.0, "waves per second", 0.1, 5.0, unit="Hz"),
        Param("low", "float", 0.3, "elbow flexion at the bottom", 0.0, 2.5, unit="rad"),
        Param("high", "float", 1.2, "elbow flexion at the top", 0.0, 2.5, unit="rad"),
    )

    def build_scope(self, skeleton: Any) -> tuple[set[str], np.ndarray, bool]:
        index = skeleton.dof_index("r_elbow_flexion")
        part = skeleton.body_part_names[int(skeleton.part_of_dof[index])]
        return {part}, np.array([index]), False

    def generate(self, t: float) -> None:
        p = self.params
        tau = t - (self.activated_at or 0.0)
        mid, half = (p["high"] + p["low"]) / 2, (p["high"] - p["low"]) / 2
        self.scope.values[0] = mid - half * math.cos(2 * math.pi * p["rate"] * tau)
