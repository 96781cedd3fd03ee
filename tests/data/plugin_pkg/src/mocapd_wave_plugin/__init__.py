"""Third-party specialised actions (test fixture for plugins): one waves the right
forearm, one bends it by as much as a tracker sensor is turned."""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np

from mocapd.animation.action import Param, SpecialisedAction
from mocapd.animation.frame_consumer import FrameConsumer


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


class SensorElbowAction(SpecialisedAction, FrameConsumer):
    """Bends the right elbow by the rotation angle of one sensor of a device."""

    kind: ClassVar[str] = "sensor-elbow"
    PARAMS: ClassVar[tuple[Param, ...]] = (
        Param("devices", "str_list", ("tracker",), "the device read", runtime=False),
        Param("sensor", "int", 0, "which sensor of the device", 0, 63),
    )

    def __init__(self, name: str, skeleton: Any, **params: Any) -> None:
        super().__init__(name, skeleton, **params)
        self.devices = list(self.params["devices"])
        self.angle: float | None = None

    def build_scope(self, skeleton: Any) -> tuple[set[str], np.ndarray, bool]:
        return WaveAction.build_scope(self, skeleton)

    def feed(self, frame: Any) -> None:
        if frame.device != self.devices[0] or self.params["sensor"] >= frame.sensor_count:
            return
        w = float(np.clip(abs(frame.orientation[self.params["sensor"]][0]), 0.0, 1.0))
        self.angle = 2.0 * math.acos(w)

    def generate(self, t: float) -> None:
        if self.angle is not None:
            self.scope.values[0] = min(self.angle, 2.5)
