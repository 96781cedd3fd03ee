"""Calibration: the constant sensor-to-segment rotations, taken in the reference posture.

The performer stands in the humanoid's rest posture (docs/skeleton.md: upright, arms
down the sides, palms to the thighs) facing the world's forward direction rotated by
``heading`` about Y. In that posture every segment's world orientation is known (the
heading rotation; all node frames of the humanoid are parallel at rest), so for each
sensor ``offset = q_sensor^-1 * q_segment_rest``. At run time
``q_segment = q_sensor * offset``.

The :class:`Calibrator` waits until every sensor is valid and still over a window
(angular and linear spread under thresholds), averages the window and builds a
:class:`Calibration`. It refuses a window with motion or a sensor missing for longer than
``max_gap_s``, saying which sensor and by how much; a sample with a sensor missing for a
moment (a lost CAN frame) is passed over, since the performer did not move for it.
"""

from __future__ import annotations

import contextlib
import json
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mocapd.rotations import (
    quat_conjugate,
    quat_left_product_matrix,
    quat_multiply,
    quat_normalize,
    quat_right_product_matrices,
    quat_to_matrix,
    rotvec_to_quat,
)

CALIBRATION_FORMAT = "mocapd-calibration"
CALIBRATION_VERSION = 1


class CalibrationError(ValueError):
    """A calibration that cannot be taken or loaded (moving, sensor missing, bad file)."""


@dataclass
class Calibration:
    """Per sensor the sensor-to-segment rotation, and where the pelvis node sits.

    ``offsets`` (S, 4) quaternions; ``location_offset`` (3,) the location segment's node
    position relative to its sensor, in that segment's frame (metres); residuals are the
    angular (degrees) and positional (millimetres) spread of each sensor over the window.
    """

    segments: list[str]
    offsets: np.ndarray
    heading: float = 0.0
    location_offset: np.ndarray | None = None
    pelvis_height: float | None = None
    angular_residual_deg: np.ndarray = field(default_factory=lambda: np.zeros(0))
    position_residual_mm: np.ndarray = field(default_factory=lambda: np.zeros(0))
    samples: int = 0
    created: float = field(default_factory=time.time)
    extras: dict[str, Any] = field(default_factory=dict)

    def segment_orientations(self, sensor_quat: np.ndarray) -> np.ndarray:
        """World orientations (S, 4) of the segments from sensor readings (S, 4)."""
        return quat_multiply(sensor_quat, self.offsets)

    def sensor_to_segment(self, pre: np.ndarray | None = None) -> np.ndarray:
        """(S, 4, 4) linear maps ``K`` with ``K[i] @ q = pre * q * offsets[i]``.

        ``pre`` (4,) a rotation applied before the offsets (the tracker-to-world
        alignment; default none). One batched product per frame then turns raw sensor
        quaternions into segment orientations.
        """
        right = quat_right_product_matrices(self.offsets)
        if pre is None:
            return right
        return right @ quat_left_product_matrix(np.asarray(pre, dtype=float))

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": CALIBRATION_FORMAT,
            "version": CALIBRATION_VERSION,
            "created": self.created,
            "segments": self.segments,
            "offsets": self.offsets.tolist(),
            "heading_rad": self.heading,
            "location_offset": None if self.location_offset is None
            else self.location_offset.tolist(),
            "pelvis_height": self.pelvis_height,
            "angular_residual_deg": np.asarray(self.angular_residual_deg).tolist(),
            "position_residual_mm": np.asarray(self.position_residual_mm).tolist(),
            "samples": self.samples,
            "extras": self.extras,
        }

    def save(self, path: str | Path) -> None:
        """Write the calibration as JSON (atomically: a failed write or a crash leaves the
        old file, and a failed write no ``.tmp`` beside it)."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        text = json.dumps(self.to_dict(), indent=2) + "\n"
        try:
            tmp.write_text(text, encoding="utf-8")
            tmp.replace(path)
        except BaseException:
            with contextlib.suppress(OSError):
                tmp.unlink()
            raise

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        path = Path(path)
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except OSError as exc:
            raise CalibrationError(f"{path}: {exc.strerror or exc}") from None
        except json.JSONDecodeError as exc:
            raise CalibrationError(f"{path}: not a calibration file ({exc})") from None
        return cls.from_dict(data, str(path))

    @classmethod
    def from_dict(cls, data: Any, source: str = "calibration") -> Calibration:
        if not isinstance(data, dict) or data.get("format") != CALIBRATION_FORMAT:
            raise CalibrationError(f"{source}: not a mocapd calibration")
        if data.get("version") != CALIBRATION_VERSION:
            raise CalibrationError(f"{source}: calibration version {data.get('version')!r}; "
                                   f"this mocapd reads version {CALIBRATION_VERSION}")
        try:
            segments = [str(s) for s in data["segments"]]
            offsets = quat_normalize(np.asarray(data["offsets"], dtype=float).reshape(-1, 4))
            if len(offsets) != len(segments):
                raise ValueError("one offset per segment")
            loc = data.get("location_offset")
            return cls(
                segments=segments,
                offsets=offsets,
                heading=float(data.get("heading_rad", 0.0)),
                location_offset=None if loc is None else np.asarray(loc, float).reshape(3),
                pelvis_height=data.get("pelvis_height"),
                angular_residual_deg=np.asarray(data.get("angular_residual_deg", []), float),
                position_residual_mm=np.asarray(data.get("position_residual_mm", []), float),
                samples=int(data.get("samples", 0)),
                created=float(data.get("created", 0.0)),
                extras=dict(data.get("extras", {})),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(f"{source}: malformed calibration ({exc})") from None


@dataclass
class CalibrationStatus:
    """Where a calibration in progress stands (for progress displays)."""

    state: str            # "waiting" (sensors missing or moving), "collecting", "done"
    progress: float       # 0..1 of the still window collected
    reason: str = ""      # why it waits: which sensor is missing or moving


class Calibrator:
    """Collects world-frame sensor samples until a still window, then calibrates.

    Args:
        segments: the sensed segments, in sensor order.
        window_s: how long everything must be still (seconds).
        still_deg / still_mm: largest allowed deviation of any sample from the window's
            mean orientation (degrees) / position (millimetres).
        heading: the performer's facing direction about world Y (radians; 0 = +Z).
        location_segment: the segment whose node position is tracked (pelvis), if sensed.
        rest_location: world position of that segment's node in the rest posture, with
            NaN for x / z meaning "straight over (under) its sensor" (no horizontal
            offset): the spot the performer stands on, if one is marked.
        has_position: False for orientation-only sensors (no position checks).
        max_gap_s: longest time without a sample of every sensor that the window spans;
            samples with a sensor missing are passed over, a longer gap restarts it.
    """

    def __init__(self, segments: list[str], *, window_s: float = 1.0, still_deg: float = 2.0,
                 still_mm: float = 10.0, heading: float = 0.0,
                 location_segment: str | None = "pelvis",
                 rest_location: np.ndarray | None = None, has_position: bool = True,
                 max_gap_s: float = 0.1) -> None:
        if window_s <= 0:
            raise ValueError("calibration window must be > 0 s")
        self.max_gap_s = float(max_gap_s)
        self.segments = list(segments)
        self.window_s = float(window_s)
        self.still_deg = float(still_deg)
        self.still_mm = float(still_mm)
        self.heading = float(heading)
        self.location_index = (self.segments.index(location_segment)
                               if location_segment in self.segments else -1)
        self.rest_location = (np.array([np.nan, 0.0, np.nan]) if rest_location is None
                              else np.asarray(rest_location, dtype=float))
        self.has_position = has_position
        self._samples: deque[tuple[float, np.ndarray, np.ndarray]] = deque()
        self.result: Calibration | None = None
        self.status = CalibrationStatus("waiting", 0.0, "no samples yet")

    def add(self, t: float, position: np.ndarray, orientation: np.ndarray,
            valid: np.ndarray) -> CalibrationStatus:
        """Add one world-frame sample of all sensors at time ``t`` (seconds)."""
        if self.result is not None:
            return self.status
        valid = np.asarray(valid, dtype=bool)
        t = float(t)
        if self._samples and t - self._samples[-1][0] > self.max_gap_s:
            self._samples.clear()
        if not valid.all():
            missing = [self.segments[i] for i in np.flatnonzero(~valid)]
            reason = f"no valid reading from sensor(s) on {', '.join(missing)}"
            if self._samples:  # a moment's gap: the window goes on
                span = self._samples[-1][0] - self._samples[0][0]
                self.status = CalibrationStatus("collecting", min(span / self.window_s, 1.0),
                                                reason)
            else:
                self.status = CalibrationStatus("waiting", 0.0, reason)
            return self.status
        q = quat_normalize(np.asarray(orientation, dtype=float))
        if self._samples:  # one hemisphere per sensor so averages are meaningful
            ref = self._samples[0][2]
            q = np.where(np.sum(q * ref, axis=1, keepdims=True) < 0, -q, q)
        self._samples.append((t, np.asarray(position, dtype=float).copy(), q))
        # Keep the shortest run of samples that still spans the window.
        while len(self._samples) > 1 and t - self._samples[1][0] >= self.window_s:
            self._samples.popleft()
        span = t - self._samples[0][0]
        moving = self._motion()
        if moving:
            self.status = CalibrationStatus("waiting", 0.0, moving)
            # Restart the window at the newest sample: stillness must be continuous.
            while len(self._samples) > 1:
                self._samples.popleft()
            return self.status
        progress = min(span / self.window_s, 1.0)
        if progress < 1.0:
            self.status = CalibrationStatus("collecting", progress)
            return self.status
        self.result = self._calibrate()
        self.status = CalibrationStatus("done", 1.0)
        return self.status

    def _spread(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        pos = np.array([s[1] for s in self._samples])       # (T, S, 3)
        quat = np.array([s[2] for s in self._samples])      # (T, S, 4)
        mean_q = quat_normalize(quat.mean(axis=0))
        dots = np.abs(np.sum(quat * mean_q, axis=-1)).clip(0, 1)
        ang = np.degrees(2 * np.arccos(dots)).max(axis=0)    # (S,)
        mean_p = pos.mean(axis=0)
        if self.has_position:
            lin = 1000 * np.linalg.norm(pos - mean_p, axis=-1).max(axis=0)
        else:
            lin = np.zeros(len(self.segments))
        return mean_p, mean_q, ang, lin

    def _motion(self) -> str:
        if len(self._samples) < 2:
            return ""
        _, _, ang, lin = self._spread()
        bad = [f"{self.segments[i]} turning {ang[i]:.1f} deg" for i in np.flatnonzero(
            ang > self.still_deg)]
        bad += [f"{self.segments[i]} moving {lin[i]:.0f} mm" for i in np.flatnonzero(
            lin > self.still_mm)]
        return ("stand still in the reference posture: " + ", ".join(bad)) if bad else ""

    def _calibrate(self) -> Calibration:
        mean_p, mean_q, ang, lin = self._spread()
        rest = rotvec_to_quat(np.array([0.0, self.heading, 0.0]))
        offsets = quat_multiply(quat_conjugate(mean_q), rest[None])
        location_offset = None
        pelvis_height = None
        if self.location_index >= 0 and self.has_position:
            sensor = mean_p[self.location_index]
            node = np.where(np.isnan(self.rest_location), sensor, self.rest_location)
            r_rest = quat_to_matrix(rest)
            location_offset = r_rest.T @ (node - sensor)
            pelvis_height = float(node[1])
        return Calibration(
            segments=self.segments, offsets=offsets, heading=self.heading,
            location_offset=location_offset, pelvis_height=pelvis_height,
            angular_residual_deg=ang, position_residual_mm=lin, samples=len(self._samples),
        )
