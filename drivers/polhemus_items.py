"""Output-list items of Polhemus trackers (FASTRAK, LIBERTY family) and what both
Polhemus codecs do with them: item sizes and meaning, the az/el/roll convention,
plausibility checks, and grouping one record per station into a ``SensorFrame``.

Item numbers and sizes come from docs/devices/fastrak.md#fastrak-output-items (FASTRAK)
and docs/devices/liberty.md#liberty-output-items (LIBERTY, PATRIOT, LATUS). A record
carries the items of its station's ``O`` list in list order, after the device's header.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from mocapd.drivers.frame import SensorFrame
from mocapd.faults import FaultCounter
from mocapd.rotations import zyx_euler_to_quat

INCH_M = 0.0254
CM_M = 0.01


@dataclass(frozen=True, slots=True)
class Item:
    """One output-list item.

    ``kind``: ``space`` / ``crlf`` (end checks), ``position`` (x, y, z), ``euler``
    (azimuth, elevation, roll in degrees), ``quaternion`` (w, x, y, z), ``uint32`` /
    ``int32`` (one 32-bit integer, LIBERTY only). ``values``: how many numbers it
    carries. ``binary_size`` / ``ascii_size``: bytes on the wire (ascii 0: no ASCII
    decoding implemented for that device).
    """

    number: int
    name: str
    kind: str
    values: int
    binary_size: int
    ascii_size: int = 0


#: FASTRAK items [FT-man p64]: binary = float32 little-endian per value; ASCII = 7
#: characters per value (``Sxxx.xx`` for positions and angles, ``Sx.xxxx`` for the
#: quaternion).
FASTRAK_ITEMS: dict[int, Item] = {
    0: Item(0, "space", "space", 0, 1, 1),
    1: Item(1, "crlf", "crlf", 0, 2, 2),
    2: Item(2, "position", "position", 3, 12, 21),
    4: Item(4, "euler", "euler", 3, 12, 21),
    11: Item(11, "quaternion", "quaternion", 4, 16, 28),
}

#: LIBERTY / PATRIOT / LATUS binary (``F1``) items [PDI PDImdat.h; TUM/ipab]: floats are
#: float32 little-endian, counters 32-bit little-endian.
LIBERTY_ITEMS: dict[int, Item] = {
    0: Item(0, "space", "space", 0, 1),
    1: Item(1, "crlf", "crlf", 0, 2),
    2: Item(2, "position", "position", 3, 12),
    3: Item(3, "position_ep", "position", 3, 12),
    4: Item(4, "euler", "euler", 3, 12),
    5: Item(5, "euler_ep", "euler", 3, 12),
    7: Item(7, "quaternion", "quaternion", 4, 16),
    8: Item(8, "timestamp", "uint32", 1, 4),
    9: Item(9, "frame_count", "uint32", 1, 4),
    10: Item(10, "stylus", "uint32", 1, 4),
    11: Item(11, "distortion", "int32", 1, 4),
    12: Item(12, "external_sync", "uint32", 1, 4),
}

#: Worst-case norm error of a unit quaternion sent as float32: rounding is at most
#: 2**-24 relative per component, and the tracker's own float32 arithmetic adds a few
#: ulps; 1e-4 leaves two orders of magnitude for that arithmetic while any flip of an
#: exponent bit or of the top mantissa bits of a component larger than 0.01 moves the
#: norm further than this.
BINARY_QUATERNION_TOLERANCE = 1e-4
#: Four decimals per component (``Sx.xxxx``): each rounding error is at most 5e-5, so
#: |norm - 1| <= 5e-5 * sum(|q_i|) <= 1e-4 to first order; 1.5e-4 adds margin for the
#: second-order term and the tracker's own normalisation.
ASCII_QUATERNION_TOLERANCE = 1.5e-4


def parse_item_list(text: str | list[int] | tuple[int, ...],
                    table: dict[int, Item]) -> tuple[int, ...]:
    """``"2,11,0"`` (or a sequence of ints) -> validated tuple of item numbers.

    Raises ValueError for unknown items, a list without a position item, or a list
    without an orientation item (the codec would have nothing to put in the frame).
    """
    if isinstance(text, str):
        try:
            numbers = tuple(int(part) for part in text.replace(" ", "").split(",") if part)
        except ValueError as exc:
            raise ValueError(f"output list {text!r}: items must be integers") from exc
    else:
        numbers = tuple(int(n) for n in text)
    unknown = [n for n in numbers if n not in table]
    if unknown:
        raise ValueError(f"output list {numbers}: unsupported items {unknown} "
                         f"(supported: {sorted(table)})")
    kinds = [table[n].kind for n in numbers]
    if kinds.count("position") != 1:
        raise ValueError(f"output list {numbers}: needs exactly one position item")
    if kinds.count("quaternion") + kinds.count("euler") < 1:
        raise ValueError(f"output list {numbers}: needs an orientation item")
    if kinds.count("quaternion") > 1 or kinds.count("euler") > 1:
        raise ValueError(f"output list {numbers}: at most one quaternion and one Euler item")
    counters = [n for n in numbers if table[n].kind in ("uint32", "int32")]
    if len(set(counters)) != len(counters):
        raise ValueError(f"output list {numbers}: an integer item appears twice")
    return numbers


def euler_deg_to_quat(angles_deg: np.ndarray) -> np.ndarray:
    """Polhemus azimuth, elevation, roll (degrees, (..., 3)) -> quaternion w, x, y, z.

    Polhemus convention [FT-man attitude matrix]: the receiver's orientation is the
    rotation by azimuth about the transmitter Z axis, then by elevation about the new
    Y axis, then by roll about the new X axis: R = Rz(az) Ry(el) Rx(roll). The first
    column of R, the receiver X axis in transmitter coordinates, is
    (cos az cos el, sin az cos el, -sin el), the manual's X direction cosines.
    """
    return zyx_euler_to_quat(np.radians(np.asarray(angles_deg, dtype=float)))


#: The smallest non-zero position component a reading can have, m (``PlausibilityCheck``).
MIN_COMPONENT_M = 1e-9


class PlausibilityCheck:
    """Rejects readings that framing cannot catch (a flipped bit inside a value).

    - ``quaternion_norm``: | |q| - 1 | above ``norm_tolerance`` (from the format).
    - ``out_of_range``: a position component beyond ``max_range_m``, an azimuth or roll
      outside [-180, 180] degrees, an elevation outside [-90, 90], a non-finite value; or
      a position component that is not zero but smaller than ``MIN_COMPONENT_M`` (a
      nanometre: no tracker resolves it, while a float32 whose bytes were shifted by a
      dropped and an inserted byte takes its exponent from a neighbouring byte and is
      that small about four times in ten).
    - ``jump``: a sensor moved faster than ``max_speed_m_s`` (0 disables) or turned faster
      than ``max_turn_rate_rad_s`` (0 disables; a flipped sign bit of a quaternion
      component keeps the norm, only this check can see it) since its last accepted
      reading. Time is the host receive time, floored at ``min_dt_s`` (the device's frame
      period) because bytes arrive in bursts. After ``reanchor_after`` consecutive jumps
      the new pose is accepted: the sensor really moved (or the previous reading was the
      bad one).
    """

    def __init__(self, sensors: int, faults: FaultCounter, *, norm_tolerance: float,
                 max_range_m: float, max_speed_m_s: float = 0.0,
                 max_turn_rate_rad_s: float = 0.0, min_dt_s: float = 1 / 240,
                 reanchor_after: int = 3) -> None:
        self.faults = faults
        self.norm_tolerance = float(norm_tolerance)
        self.max_range_m = float(max_range_m)
        self.max_speed_m_s = float(max_speed_m_s)
        self.max_turn_rate_rad_s = float(max_turn_rate_rad_s)
        self.min_dt_s = float(min_dt_s)
        self.reanchor_after = int(reanchor_after)
        self._last_pos = np.full((sensors, 3), np.nan)
        self._last_quat = np.full((sensors, 4), np.nan)
        self._last_ns = np.zeros(sensors, dtype=np.int64)
        self._rejections = np.zeros(sensors, dtype=np.int64)

    def check(self, position: np.ndarray, quaternion: np.ndarray | None,
              euler_deg: np.ndarray | None, valid: np.ndarray, received_ns: int,
              orientation: np.ndarray | None = None) -> np.ndarray:
        """The subset of ``valid`` that passes every check (counts each rejection).

        ``quaternion`` / ``euler_deg``: the values as decoded (for the norm and range
        checks); ``orientation``: the unit quaternions they give (for the turn rate).
        """
        ok = valid.copy()
        finite = np.isfinite(position).all(axis=1)
        size = np.abs(np.where(finite[:, None], position, 0.0))
        in_range = finite & (size <= self.max_range_m).all(axis=1) \
            & ~((size > 0.0) & (size < MIN_COMPONENT_M)).any(axis=1)
        if euler_deg is not None:
            e_finite = np.isfinite(euler_deg).all(axis=1)
            e = np.where(e_finite[:, None], euler_deg, 0.0)
            in_range &= e_finite & (np.abs(e[:, 0]) <= 180.0) & (np.abs(e[:, 1]) <= 90.0) \
                & (np.abs(e[:, 2]) <= 180.0)
        bad = ok & ~in_range
        if bad.any():
            self.faults.count("out_of_range", f"sensors {np.flatnonzero(bad).tolist()}",
                              int(bad.sum()))
            ok &= ~bad
        if quaternion is not None:
            with np.errstate(invalid="ignore", over="ignore"):
                norm = np.sqrt(np.sum(np.square(quaternion, dtype=np.float64), axis=1))
            bad = ok & ~(np.abs(norm - 1.0) <= self.norm_tolerance)
            if bad.any():
                self.faults.count("quaternion_norm",
                                  f"sensors {np.flatnonzero(bad).tolist()} norms "
                                  f"{np.round(norm[bad], 6).tolist()}", int(bad.sum()))
                ok &= ~bad
        if self.max_speed_m_s > 0 or (self.max_turn_rate_rad_s > 0 and orientation is not None):
            ok = self._check_motion(position, orientation, ok, received_ns)
        return ok

    def _check_motion(self, position: np.ndarray, orientation: np.ndarray | None,
                      ok: np.ndarray, received_ns: int) -> np.ndarray:
        dt = np.maximum((received_ns - self._last_ns) * 1e-9, self.min_dt_s)
        too_fast = np.zeros_like(ok)
        if self.max_speed_m_s > 0:
            dist = np.linalg.norm(position - self._last_pos, axis=1)
            too_fast |= np.isfinite(dist) & (dist > self.max_speed_m_s * dt)
        if self.max_turn_rate_rad_s > 0 and orientation is not None:
            dot = np.abs(np.sum(orientation * self._last_quat, axis=1))
            with np.errstate(invalid="ignore"):
                angle = 2.0 * np.arccos(np.clip(dot, 0.0, 1.0))
            too_fast |= np.isfinite(dot) & (angle > self.max_turn_rate_rad_s * dt)
        too_fast &= ok
        reanchor = too_fast & (self._rejections + 1 >= self.reanchor_after)
        rejected = too_fast & ~reanchor
        if rejected.any():
            self.faults.count("jump", f"sensors {np.flatnonzero(rejected).tolist()}",
                              int(rejected.sum()))
        self._rejections = np.where(rejected, self._rejections + 1, 0)
        ok = ok & ~rejected
        self._last_pos[ok] = position[ok]
        if orientation is not None:
            self._last_quat[ok] = orientation[ok]
        self._last_ns[ok] = received_ns
        return ok


class StationFrameAssembler:
    """Groups one record per active station into frames (one ``SensorFrame`` each).

    A frame is complete when the last active station's record arrives; it is also
    closed early (missing stations invalid) when a record comes for a station already
    in the frame or earlier in the station order, or when ``frame_id`` (a device frame
    counter, if the output list has one) changes.
    """

    def __init__(self, device: str, stations: tuple[int, ...], plausibility: PlausibilityCheck,
                 *, has_euler: bool, has_quaternion: bool) -> None:
        self.device = device
        self.stations = stations
        self._index = {st: i for i, st in enumerate(stations)}
        self.plausibility = plausibility
        self.has_euler = has_euler
        self.has_quaternion = has_quaternion
        self.sequence = 0
        n = len(stations)
        self._pos = np.full((n, 3), np.nan)
        self._quat = np.zeros((n, 4))
        self._euler = np.zeros((n, 3))
        self._present = np.zeros(n, dtype=bool)  # a usable reading came for the station
        self._seen = np.zeros(n, dtype=bool)  # any record came for the station
        self._extras: dict[str, np.ndarray] = {}
        self._last_index = -1
        self._frame_id: int | None = None
        self._device_time: float | None = None
        self._received_ns = 0
        self._sample_ns = np.zeros(n, dtype=np.int64)
        self._has_sample_ns = False

    @property
    def pending(self) -> bool:
        return bool(self._seen.any())

    def add(self, station: int, position_m: np.ndarray, quaternion: np.ndarray | None,
            euler_deg: np.ndarray | None, received_ns: int, *, frame_id: int | None = None,
            device_time: float | None = None, extras: dict[str, Any] | None = None,
            usable: bool = True, sample_ns: int | None = None) -> list[SensorFrame]:
        """Add one decoded record; returns the frames this closes (zero, one or two).

        ``usable`` False: the record is well framed (it counts for grouping, its extras
        are kept) but its reading must not be used (the device flagged an error).
        ``sample_ns``: the host time the record's station was measured at (the frame's
        ``sample_ns``; stations without one take ``received_ns``).
        """
        out: list[SensorFrame] = []
        i = self._index[station]
        new_frame_id = (frame_id is not None and self._frame_id is not None
                        and frame_id != self._frame_id)
        if self.pending and (i <= self._last_index or new_frame_id):
            out.append(self._emit())
        self._pos[i] = position_m
        if quaternion is not None:
            self._quat[i] = quaternion
        if euler_deg is not None:
            self._euler[i] = euler_deg
        self._present[i] = usable
        self._seen[i] = True
        self._last_index = i
        self._received_ns = received_ns
        if sample_ns is not None:
            self._sample_ns[i] = sample_ns
            self._has_sample_ns = True
        if frame_id is not None:
            self._frame_id = frame_id
        if device_time is not None and self._device_time is None:
            self._device_time = device_time
        for key, value in (extras or {}).items():
            arr = self._extras.get(key)
            if arr is None:
                dtype = np.asarray(value).dtype
                arr = self._extras[key] = np.zeros(len(self.stations), dtype=dtype)
            arr[i] = value
        if i == len(self.stations) - 1:
            out.append(self._emit())
        return out

    def flush(self) -> list[SensorFrame]:
        """The pending, incomplete frame (if any), missing stations invalid."""
        return [self._emit()] if self.pending else []

    def _emit(self) -> SensorFrame:
        quat_in = self._quat if self.has_quaternion else None
        euler_in = self._euler if self.has_euler else None
        if self.has_quaternion:
            with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
                norm = np.linalg.norm(self._quat, axis=1, keepdims=True)
                unit = self._quat / np.where(norm > 0, norm, 1.0)
        else:
            unit = euler_deg_to_quat(self._euler)
        valid = self.plausibility.check(self._pos, quat_in, euler_in, self._present,
                                        self._received_ns, orientation=unit)
        orientation = np.where(valid[:, None], unit, np.array([1.0, 0.0, 0.0, 0.0]))
        position = np.where(valid[:, None], self._pos, np.nan)
        extras: dict[str, Any] = {"stations": np.asarray(self.stations, dtype=np.int64)}
        extras.update({k: v.copy() for k, v in self._extras.items()})
        frame = SensorFrame(
            device=self.device,
            sequence=self.sequence,
            position=position,
            orientation=orientation,
            valid=valid,
            received_ns=self._received_ns,
            decoded_ns=time.monotonic_ns(),
            device_time=self._device_time,
            extras=extras,
            sample_ns=(np.where(self._seen, self._sample_ns, self._received_ns)
                       if self._has_sample_ns else None),
        )
        self.sequence += 1
        self._has_sample_ns = False
        self._pos[:] = np.nan
        self._quat[:] = 0.0
        self._euler[:] = 0.0
        self._present[:] = False
        self._seen[:] = False
        self._extras = {}
        self._last_index = -1
        self._frame_id = None
        self._device_time = None
        return frame
