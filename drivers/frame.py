"""The unit of data a driver hands over: one time sample of all sensors of one device."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(slots=True)
class SensorFrame:
    """One sample of every sensor of one device, in SI units.

    Attributes:
        device: the configured device name (``"flock"``, ``"fastrak-2"``...).
        sequence: frame counter of this device, incremented by the driver per frame.
        position: (N, 3) float64 metres, tracker (transmitter) frame. NaN for
            orientation-only devices (``has_position`` False).
        orientation: (N, 4) float64 unit quaternions w, x, y, z, tracker frame.
        valid: (N,) bool, False for a sensor whose reading is missing or rejected.
        received_ns: host ``time.monotonic_ns()`` when the last byte of the frame arrived.
        decoded_ns: host ``time.monotonic_ns()`` when decoding finished.
        device_time: the device's own time stamp in seconds, if the device has one.
        has_position: whether the device measures position at all.
        extras: per-device additions (buttons, analog values, error codes...).
        sample_ns: (N,) int64 host ``time.monotonic_ns()`` at which each sensor was
            measured, as the driver estimates it from what the device tells (its clock
            or sample counter, or the order its protocol samples the sensors in: see
            ``mocapd.drivers.sample_clock``); None: not known, take ``received_ns``.
            Sensors of one frame may have been measured at different instants (a
            FASTRAK samples its stations in turn).
    """

    device: str
    sequence: int
    position: np.ndarray
    orientation: np.ndarray
    valid: np.ndarray
    received_ns: int
    decoded_ns: int = 0
    device_time: float | None = None
    has_position: bool = True
    extras: dict[str, Any] = field(default_factory=dict)
    sample_ns: np.ndarray | None = None

    @property
    def sensor_count(self) -> int:
        return int(self.valid.shape[0])

    def sample_times_ns(self) -> np.ndarray:
        """(N,) int64 sample time of each sensor: ``sample_ns``, else ``received_ns``."""
        if self.sample_ns is not None:
            return np.asarray(self.sample_ns, dtype=np.int64)
        return np.full(self.sensor_count, self.received_ns, dtype=np.int64)

    @classmethod
    def empty(cls, device: str, sensors: int, *, has_position: bool = True) -> SensorFrame:
        """A frame of ``sensors`` invalid readings (identity orientation, NaN position)."""
        orientation = np.zeros((sensors, 4))
        orientation[:, 0] = 1.0
        return cls(
            device=device,
            sequence=0,
            position=np.full((sensors, 3), np.nan),
            orientation=orientation,
            valid=np.zeros(sensors, dtype=bool),
            received_ns=0,
            has_position=has_position,
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python form (lists, floats) for JSON lines."""
        return {
            "device": self.device,
            "sequence": self.sequence,
            "position": None if not self.has_position else np.round(self.position, 7).tolist(),
            "orientation": np.round(self.orientation, 7).tolist(),
            "valid": self.valid.tolist(),
            "device_time": self.device_time,
            "received_ns": self.received_ns,
            "decoded_ns": self.decoded_ns,
            "sample_ns": None if self.sample_ns is None else np.asarray(self.sample_ns).tolist(),
            "extras": {k: _plain(v) for k, v in self.extras.items()},
        }


def _plain(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value
