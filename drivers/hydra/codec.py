"""Razer Hydra input reports -> SensorFrame (``docs/devices/hydra.md#hydra-input-report``).

A motion-controller-mode input report is exactly 52 bytes. Controller 0 starts at byte 8,
controller 1 at byte 30; each block is little-endian: int16 x, y, z (mm), int16 quaternion
w, x, y, z (x 1/32768), uint8 buttons, int16 joystick x, y (x 1/32768), uint8 trigger
(x 1/255), then 2 bytes this decoder does not interpret. Bytes 0-7 are not interpreted
either (their meaning is not published).
"""

from __future__ import annotations

import time

import numpy as np

from mocapd.drivers.frame import SensorFrame
from mocapd.faults import FaultCounter

REPORT_SIZE = 52
CONTROLLER_OFFSETS = (8, 30)
QUAT_LSB = 1.0 / 32768.0
MM = 1e-3

CONTROLLER = np.dtype([
    ("position", "<i2", (3,)),
    ("quaternion", "<i2", (4,)),
    ("buttons", "u1"),
    ("joystick", "<i2", (2,)),
    ("trigger", "u1"),
    ("unknown", "u1", (2,)),
])
assert CONTROLLER.itemsize == CONTROLLER_OFFSETS[1] - CONTROLLER_OFFSETS[0]

#: Button bits (docs/devices/hydra.md#hydra-buttons).
BUTTONS = {"bumper": 0x01, "3": 0x02, "1": 0x04, "2": 0x08, "4": 0x10, "start": 0x20,
           "joystick": 0x40}

#: Output frames: "device" as reported; "x-flip" turns both position and orientation by
#: 180 degrees about x (y and z negated), the frame some VRPN versions publish. Both are
#: proper rotations, so the result stays right-handed.
FRAMES = ("device", "x-flip")

#: Fault kinds this codec counts (documented in docs/devices/hydra.md).
FAULT_KINDS = ("bad_report_size", "quaternion_norm", "jump", "hemisphere_flip")

#: |norm - 1| allowed: rounding 4 components moves the vector by at most one step
#: (sqrt(4) * lsb / 2), and +1.0 saturates at 32767 (one more step).
NORM_BOUND = 2.0 * QUAT_LSB

#: Consecutive speed rejections after which a controller is re-anchored.
MAX_REJECTS = 3


class HydraDecoder:
    """Streaming decoder of Hydra input reports: ``feed(report, received_ns)``.

    A report of the wrong size is counted (``bad_report_size``), sets ``reconnect_needed``
    (VRPN reconnects: the Razer software may have changed the device's mode) and gives no
    frame. ``hemisphere_tracking`` resolves the magnetic field's point symmetry as VRPN
    does: the first report assumes the controllers docked left (x < 0) and right (x > 0),
    later a reading whose mirror image is closer to the previous position is mirrored.
    ``max_speed`` (m/s, 0 = off) rejects positions that moved faster than a hand can.
    """

    sensor_count = 2

    def __init__(self, name: str, *, frame: str = "device", hemisphere_tracking: bool = True,
                 max_speed: float = 20.0, rate_hz: float = 250.0,
                 faults: FaultCounter | None = None) -> None:
        if frame not in FRAMES:
            raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")
        if max_speed < 0:
            raise ValueError("max_speed must be >= 0 (0: off)")
        if rate_hz <= 0:
            raise ValueError("rate_hz must be > 0")
        self.name = name
        self.frame = frame
        self.hemisphere_tracking = hemisphere_tracking
        self.max_speed = float(max_speed)
        self.min_dt = 1.0 / float(rate_hz)
        self.faults = faults or FaultCounter(name)
        self.reconnect_needed = False
        self._sequence = 0
        self._mirror = np.ones(2)
        self._calibrated = False
        self._last_pos = np.zeros((2, 3))
        self._last_ns = np.full(2, -1, dtype=np.int64)
        self._rejects = np.zeros(2, dtype=np.int64)

    def reset(self) -> None:
        """Forget the hemisphere calibration and motion history (after a reconnect)."""
        self.reconnect_needed = False
        self._mirror[:] = 1.0
        self._calibrated = False
        self._last_ns[:] = -1
        self._rejects[:] = 0

    def feed(self, report: bytes | bytearray | list[int],
             received_ns: int) -> list[SensorFrame]:
        """Decode one input report; returns one frame, or none for a bad report."""
        data = bytes(report)
        if len(data) != REPORT_SIZE:
            self.faults.count("bad_report_size",
                              f"{len(data)} bytes, expected {REPORT_SIZE}: reconnect")
            self.reconnect_needed = True
            return []
        blocks = np.frombuffer(data, dtype=CONTROLLER, count=2, offset=CONTROLLER_OFFSETS[0])
        position = blocks["position"].astype(np.float64) * MM
        quat = blocks["quaternion"].astype(np.float64) * QUAT_LSB
        if self.frame == "x-flip":
            position[:, 1:] *= -1.0
            quat[:, 2:] *= -1.0
        norms = np.linalg.norm(quat, axis=1)
        valid = np.abs(norms - 1.0) <= NORM_BOUND
        if not valid.all():
            bad = np.flatnonzero(~valid).tolist()
            self.faults.count("quaternion_norm", f"controllers {bad}: {norms[~valid]}",
                              n=len(bad))
        position, rejected = self._resolve(position, valid, received_ns)
        valid &= ~rejected
        orientation = np.where(valid[:, None], quat / np.where(norms > 0, norms, 1)[:, None],
                               np.array([1.0, 0.0, 0.0, 0.0]))
        position = np.where(valid[:, None], position, np.nan)
        self._last_pos[valid] = position[valid]
        self._last_ns[valid] = received_ns
        frame = SensorFrame(
            device=self.name,
            sequence=self._sequence,
            position=position,
            orientation=orientation,
            valid=valid,
            received_ns=received_ns,
            decoded_ns=time.monotonic_ns(),
            device_time=None,
            has_position=True,
            extras={
                "buttons": blocks["buttons"].copy(),
                "joystick": blocks["joystick"].astype(np.float64) * QUAT_LSB,
                "trigger": blocks["trigger"].astype(np.float64) / 255.0,
            },
        )
        self._sequence += 1
        return [frame]

    def _resolve(self, position: np.ndarray, valid: np.ndarray,
                 received_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """Apply the hemisphere choice and the speed limit: (positions, rejected mask).

        The mirror is changed only for a reading that passes the speed limit, so a
        corrupted reading cannot leave the hemisphere flipped. After ``MAX_REJECTS``
        rejections in a row the controller is re-anchored (a real fast move is dropped
        for a few reports, not forever)."""
        pos = position * self._mirror[:, None]
        rejected = np.zeros(2, dtype=bool)
        if not self._calibrated:
            if self.hemisphere_tracking and valid.all():
                # Docked: controller 0 left of the base (x < 0), controller 1 right (x > 0).
                wrong = np.array([pos[0, 0] > 0, pos[1, 0] < 0])
                self._mirror = np.where(wrong, -self._mirror, self._mirror)
                self._calibrated = True
                pos = position * self._mirror[:, None]
            return pos, rejected
        known = valid & (self._last_ns >= 0)
        direct = np.linalg.norm(pos - self._last_pos, axis=1)
        mirrored = np.linalg.norm(-pos - self._last_pos, axis=1)
        use_mirror = known & (mirrored < direct) & self.hemisphere_tracking
        distance = np.where(use_mirror, mirrored, direct)
        if self.max_speed > 0:
            dt = np.maximum((received_ns - self._last_ns) * 1e-9, self.min_dt)
            too_fast = known & (distance / dt > self.max_speed)
            rejected = too_fast & (self._rejects < MAX_REJECTS)
            self._rejects = np.where(rejected, self._rejects + 1, 0)
            if rejected.any():
                self.faults.count("jump", f"controllers {np.flatnonzero(rejected).tolist()}: "
                                  f"{(distance / dt)[rejected].round(1).tolist()} m/s",
                                  n=int(rejected.sum()))
        flip = use_mirror & ~rejected
        if flip.any():
            self.faults.count("hemisphere_flip", f"controllers {np.flatnonzero(flip).tolist()}",
                              n=int(flip.sum()))
            self._mirror[flip] *= -1.0
            pos[flip] *= -1.0
        return pos, rejected
