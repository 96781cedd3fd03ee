"""Xsens MTi CAN output -> SensorFrame: the shipped DBC decodes each message, frames of one
sample are grouped per sensor, and the samples of all sensors of the bus become one frame.

Wire format (``docs/devices/xsens-can.md#xsens-messages``): one value group per CAN
message, Motorola (big-endian) fields. Each sensor owns a block of ``id_stride`` CAN ids
starting at ``base_id + index * id_stride``; inside the block a message sits at its slot
(``COMPACT_SLOTS``, or the factory data identifier itself with ``id_map="xsens"``).

Per sensor, the messages of one sample arrive in ascending data-identifier order
(Error, Warning, SampleTime, GroupCounter, StatusWord, Quaternion); a sample is complete
when its Quaternion arrives after a time message (SampleTime or GroupCounter) and holds
every regular message the sensor sent in its first complete sample. A message that does
not come later in that order than the open sample's last one, or that arrives more than
three quarters of an output period (``SAMPLE_SPAN``) after the open sample's first one
with other sensors' traffic in between (a message of each, or one received within that
span), starts the next sample (the open one lost its Quaternion). A host that reads the
adapter late stamps a burst of messages with one read time, after the gap: a sample
whose messages straddle two reads has no traffic of that kind between them and stays
whole. Complete samples of the sensors are grouped into one bus
frame; the group closes when every sensor contributed, when a sensor contributes a second
sample, or when ``group_window_s`` has passed since the group's first sample (on a
message, only with other traffic since the group's last sample: a burst read late
completes the group it continues).

Sample times: each MTi stamps its samples from its own sampling clock (SampleTimeFine).
Per sensor that clock is mapped to the host by
:class:`~mocapd.drivers.sample_clock.SampleClock` from the receive time of the sample's
first message; sensors whose samples carry the same time in one frame share a time base
(units on one sync line) and take the earliest estimate among them, since the bus
delays the others behind it. A frame's ``sample_ns`` holds each sensor's own time, so a
frame whose sensors a busy host read out of step still says when each was measured.
Sensors without SampleTime take their sample's first receive time.
"""

from __future__ import annotations

import functools
import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass
from itertools import chain
from pathlib import Path
from typing import Any

import cantools
import numpy as np

from mocapd.drivers.frame import SensorFrame
from mocapd.drivers.sample_clock import SampleClock
from mocapd.drivers.xsens.dbc_plan import MessagePlan, compile_plans
from mocapd.faults import FaultCounter

log = logging.getLogger(__name__)

DBC_PATH = Path(__file__).with_name("xsens_mti.dbc")

#: Offset of each message inside a sensor's id block (``id_map="compact"``, the default).
COMPACT_SLOTS: dict[str, int] = {
    "Error": 0x00,
    "Warning": 0x01,
    "SampleTime": 0x02,
    "GroupCounter": 0x03,
    "UtcTime": 0x04,
    "StatusWord": 0x05,
    "Quaternion": 0x06,
    "EulerAngles": 0x07,
    "RateOfTurn": 0x08,
    "Acceleration": 0x09,
    "FreeAcceleration": 0x0A,
    "MagneticField": 0x0B,
    "Temperature": 0x0C,
}

#: The factory data identifiers (``id_map="xsens"``), as in the DBC and
#: docs/devices/xsens-can.md#xsens-messages.
XSENS_SLOTS: dict[str, int] = {
    "Error": 0x001,
    "Warning": 0x002,
    "SampleTime": 0x005,
    "GroupCounter": 0x006,
    "UtcTime": 0x007,
    "StatusWord": 0x011,
    "Quaternion": 0x021,
    "EulerAngles": 0x022,
    "RateOfTurn": 0x032,
    "Acceleration": 0x034,
    "FreeAcceleration": 0x035,
    "MagneticField": 0x041,
    "Temperature": 0x051,
}

ID_MAPS = {"compact": COMPACT_SLOTS, "xsens": XSENS_SLOTS}

#: Quaternion divisors: the DBC's 2^-15 or the MT1604P notes' 1/32767
#: (docs/devices/xsens-can.md#xsens-quaternion-scale).
QUAT_SCALES = {"dbc": 2.0**-15, "32767": 1.0 / 32767.0}

#: The messages of one sample must arrive within this fraction of an output period (a
#: host stall shorter than that cannot split a sample; a sample pieced together from
#: two, a period apart, is caught).
SAMPLE_SPAN = 0.75
#: How far (in output periods) a SampleTime step may be from a whole number of periods.
TIME_TOLERANCE = 0.02
#: Longest gap (in periods) still taken as lost samples rather than a corrupted time.
MAX_LOST_PERIODS = 1000
#: Consecutive time rejections after which a sensor is re-anchored on its new time.
MAX_TIME_REJECTS = 3

#: StatusWord bit 1: the orientation filter output is valid.
STATUS_FILTER_VALID = 1 << 1

#: The kinds of the messages the decoder assembles (others are known and ignored); a
#: sample's messages are a bit mask of their indices here.
_SAMPLE_KINDS = ("Error", "Warning", "SampleTime", "GroupCounter", "StatusWord", "Quaternion")
_ERROR, _WARNING, _SAMPLE_TIME, _GROUP_COUNTER, _STATUS, _QUATERNION = range(6)
_IGNORED = -1

#: The regular (every-sample) messages whose absence makes a sample incomplete.
_PROFILE_KINDS = frozenset(("SampleTime", "GroupCounter", "StatusWord", "Quaternion"))
_PROFILE_MASK = sum(1 << _SAMPLE_KINDS.index(k) for k in _PROFILE_KINDS)
#: Incomplete samples in a row after which a sensor's message profile is learnt again.
MAX_PROFILE_MISSES = 3

#: Fault kinds this codec counts (documented in docs/devices/xsens-can.md).
FAULT_KINDS = (
    "unknown_id", "bad_dlc", "unexpected_frame", "bus_error", "orphan_quaternion",
    "incomplete_sample", "missing_sensor", "sample_gap", "quaternion_norm",
    "filter_invalid", "device_error", "device_warning", "time_jump", "jump",
)


def quaternion_norm_bound(lsb: float) -> float:
    """How far from 1 the norm of a correctly encoded int16 quaternion can be.

    Rounding each of the 4 components to the nearest step moves the vector by at most
    sqrt(4) * lsb / 2 = lsb. The two published divisors (2^-15 and 1/32767) differ by
    one step at full scale, so a device using the other divisor is off by up to one more
    lsb. Hence 2 lsb (about 6.1e-5); a flipped bit of weight >= 4 lsb in a component of
    magnitude >= 0.5 always exceeds it.
    """
    return 2.0 * lsb


@dataclass(frozen=True, slots=True)
class XsensCanLayout:
    """Which CAN id carries which message of which sensor."""

    sensors: int = 12
    base_id: int = 0x100
    id_stride: int = 0x20
    id_map: str = "compact"
    #: None: 29-bit ids iff some id does not fit in 11 bits.
    extended: bool | None = None

    def __post_init__(self) -> None:
        if not 1 <= self.sensors <= 64:
            raise ValueError(f"sensors must be 1..64, got {self.sensors}")
        if self.id_map not in ID_MAPS:
            raise ValueError(f"id_map must be one of {sorted(ID_MAPS)}, got {self.id_map!r}")
        slots = ID_MAPS[self.id_map]
        span = max(slots.values()) + 1
        if self.sensors > 1 and self.id_stride < span:
            raise ValueError(
                f"id_stride {self.id_stride:#x} is smaller than the id block of one sensor "
                f"({span:#x} ids with id_map={self.id_map!r})"
            )
        if self.base_id < 0:
            raise ValueError("base_id must be >= 0")
        top = self.base_id + (self.sensors - 1) * max(self.id_stride, 0) + span - 1
        if top > 0x1FFFFFFF:
            raise ValueError(f"ids reach {top:#x}, beyond 29 bits")
        if self.extended is False and top > 0x7FF:
            raise ValueError(f"ids reach {top:#x}, beyond 11 bits: use 29-bit ids")

    @property
    def is_extended(self) -> bool:
        if self.extended is not None:
            return self.extended
        span = max(ID_MAPS[self.id_map].values())
        return self.base_id + (self.sensors - 1) * self.id_stride + span > 0x7FF

    def can_id(self, sensor: int, message: str) -> int:
        """The arbitration id of ``message`` (a DBC message name) of ``sensor``."""
        return self.base_id + sensor * self.id_stride + ID_MAPS[self.id_map][message]

    def table(self) -> dict[int, tuple[int, str]]:
        """arbitration id -> (sensor index, message name)."""
        return {
            self.can_id(i, name): (i, name)
            for i in range(self.sensors)
            for name in ID_MAPS[self.id_map]
        }


def _kind_names(mask: int) -> list[str]:
    """The names of the message kinds in a bit mask, sorted."""
    return sorted(k for i, k in enumerate(_SAMPLE_KINDS) if mask >> i & 1)


#: An open sample per sensor is a list (no object per message or sample):
_SEEN, _LAST_ORDER, _FIRST_NS, _LAST_MESSAGE, _TIME, _COUNTER, _STATUS_WORD, _ERROR_CODE = (
    range(8))
#: ... seen (bit mask of kinds), last data identifier, first receive time, the decoder's
#: message count at its last message, SampleTime, GroupCounter, StatusWord, Error code.
_FRESH = (0, -1, 0, 0, None, None, None, None)
#: A group's row of a sensor: Q1..Q4 raw, SampleTime, GroupCounter, StatusWord, Error
#: code, sample time on the host (ns); the row of a sensor absent from the group:
_ABSENT = (0, 0, 0, 0, -1, -1, -1, 0, 0)
_ROW = len(_ABSENT)
_IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


@functools.lru_cache(maxsize=8)
def _load_dbc(path: str, mtime_ns: int, size: int) -> tuple[Any, dict[str, MessagePlan]]:
    """The DBC file at ``path`` and its messages' decoding plans, read once per version
    of the file (``mtime_ns``, ``size``): cantools' parser takes milliseconds, and every
    decoder (one per device start) reads it. Both are only read from then on."""
    database = cantools.database.load_file(path)
    return database, compile_plans(database.messages)


class XsensCanDecoder:
    """Streaming decoder of a bus of Xsens MTi sensors: ``feed(msg, received_ns)``.

    ``msg`` is a ``can.Message`` (live bus or ``can.LogReader``). Returns the bus frames
    completed by this message. ``poll(now_ns)`` closes a group whose window has passed
    (call it when the bus is quiet); ``flush()`` closes the open group.
    """

    def __init__(
        self,
        name: str,
        layout: XsensCanLayout,
        *,
        quat_scale: str = "dbc",
        rate_hz: float = 100.0,
        group_window_s: float | None = None,
        require_filter_valid: bool = True,
        max_angular_speed: float = 0.0,
        faults: FaultCounter | None = None,
        dbc_path: Path = DBC_PATH,
        plans: Mapping[str, MessagePlan] | None = None,
    ) -> None:
        if quat_scale not in QUAT_SCALES:
            raise ValueError(f"quat_scale must be one of {sorted(QUAT_SCALES)}")
        if not 1.0 <= rate_hz <= 400.0:
            raise ValueError(f"rate_hz must be 1..400 (MTi output rates), got {rate_hz}")
        if max_angular_speed < 0:
            raise ValueError("max_angular_speed must be >= 0 (0: off)")
        self.name = name
        self.layout = layout
        self.faults = faults or FaultCounter(name)
        self.rate_hz = float(rate_hz)
        self.period_us = 1e6 / self.rate_hz
        # 1.5 periods: unsynchronised sensors spread over a whole period, plus jitter.
        window = group_window_s if group_window_s is not None else 1.5 / self.rate_hz
        if window <= 0:
            raise ValueError("group_window_s must be > 0")
        self.window_ns = int(window * 1e9)
        #: the longest a sample's messages may take to arrive.
        self.sample_span_ns = int(SAMPLE_SPAN / self.rate_hz * 1e9)
        self.require_filter_valid = require_filter_valid
        self.max_angular_speed = float(max_angular_speed)
        stat = Path(dbc_path).stat()
        self._db, dbc_plans = _load_dbc(str(dbc_path), stat.st_mtime_ns, stat.st_size)
        self._messages = {m.name: m for m in self._db.messages}
        #: each message's decoding plan, compiled from the DBC (dbc_plan.py).
        self.plans = dict(plans if plans is not None else dbc_plans)
        if quat_scale == "dbc":
            scale = self._messages["Quaternion"].get_signal_by_name("Q1").scale
        else:
            scale = QUAT_SCALES[quat_scale]
        self.quat_scale = float(scale)
        self.norm_bound = quaternion_norm_bound(self.quat_scale)
        self._table = layout.table()
        #: arbitration id -> (sensor, message name, kind, data identifier, DLC, unpack).
        self._routes = {
            can_id: (sensor, name,
                     _SAMPLE_KINDS.index(name) if name in _SAMPLE_KINDS else _IGNORED,
                     XSENS_SLOTS[name], self.plans[name].length, self.plans[name].unpack)
            for can_id, (sensor, name) in self._table.items()}
        self._extended = layout.is_extended
        n = layout.sensors
        #: messages of the other sensors that close a group without a sample of its own,
        #: and that show a sample's gap was bus time, not a late read of a burst
        self._others = n - 1
        #: the receive times of the last sample messages, by their count modulo its
        #: length (_stale): whether the first message after a sample's last one came
        #: before the gap
        self._recent_ns = [0] * max(64, n)
        self._recent_size = len(self._recent_ns)
        self._open = [list(_FRESH) for _ in range(n)]
        self._new_group()
        self._sequence = 0
        self._last_counter = np.full(n, -1, dtype=np.int64)
        self._profile: list[int | None] = [None] * n   # bit masks of kinds
        self._profile_misses = [0] * n
        self._last_time = np.full(n, -1, dtype=np.int64)
        self._time_rejects = np.zeros(n, dtype=np.int64)
        self._time_tolerance = max(TIME_TOLERANCE, 2.0 / self.period_us)
        self._no_sensors = np.zeros(n, dtype=bool)   # read-only
        self._last_quat = np.zeros((n, 4))
        self._last_quat_time = np.full(n, -1, dtype=np.int64)
        self._no_position = np.full((n, 3), np.nan)
        self._clocks = [SampleClock() for _ in range(n)]
        self._messages_seen = 0   # sample messages of any sensor so far
        self._clock_raw = [-1] * n   # last SampleTime seen, us
        self._clock_ns = [0] * n     # unwrapped device time, ns

    @property
    def sensor_count(self) -> int:
        return self.layout.sensors

    # -- messages -------------------------------------------------------------------------

    def feed(self, msg: Any, received_ns: int) -> list[SensorFrame]:
        """Decode one CAN message; returns the bus frames it completed (maybe none)."""
        others = self._others
        if self._group_size and self._messages_seen - self._group_last_message >= others:
            frames = self.poll(received_ns)
        else:
            frames = []
        if getattr(msg, "is_error_frame", False):
            self.faults.count("bus_error", f"error frame id={msg.arbitration_id:#x}")
            return frames
        if getattr(msg, "is_remote_frame", False) or getattr(msg, "is_fd", False):
            self.faults.count("unexpected_frame", f"remote/FD frame id={msg.arbitration_id:#x}")
            return frames
        route = self._routes.get(msg.arbitration_id)
        if route is None or bool(msg.is_extended_id) != self._extended:
            kind = "29" if msg.is_extended_id else "11"
            self.faults.count("unknown_id", f"{kind}-bit id {msg.arbitration_id:#x}")
            return frames
        sensor, name, kind, order, length, unpack = route
        data = msg.data
        if len(data) != length or msg.dlc != length:
            self.faults.count(
                "bad_dlc", f"{name} of sensor {sensor}: {len(data)} bytes, expected {length}")
            return frames
        if kind < 0:
            return frames  # a known output this decoder does not use
        try:
            values = unpack(data)
        except TypeError:  # data given as a sequence of ints
            values = unpack(bytes(data))
        sample = self._open[sensor]
        self._messages_seen += 1
        recent = self._recent_ns
        recent[self._messages_seen % self._recent_size] = received_ns
        seen = sample[_SEEN]
        if seen:
            if (received_ns - sample[_FIRST_NS] > self.sample_span_ns
                    and self._stale(sample)):
                # An MTi sends a sample's messages back to back: the rest of this one is
                # lost.
                self.faults.count("incomplete_sample", f"sensor {sensor}: stale sample")
                sample[:] = _FRESH
                seen = 0
            elif order <= sample[_LAST_ORDER]:
                # Messages of a sample come in data-identifier order: this one starts the
                # next sample, so the open one never got its Quaternion.
                self.faults.count("incomplete_sample",
                                  f"sensor {sensor}: {name} before Quaternion")
                sample[:] = _FRESH
                seen = 0
        if not seen:
            sample[_FIRST_NS] = received_ns
        seen |= 1 << kind
        sample[_SEEN] = seen
        sample[_LAST_ORDER] = order
        sample[_LAST_MESSAGE] = self._messages_seen
        if kind == _QUATERNION:
            self._open[sensor] = list(_FRESH)
            if sample[_TIME] is None and sample[_COUNTER] is None:
                self.faults.count("orphan_quaternion", f"sensor {sensor}: no time message")
                return frames
            if not self._matches_profile(sensor, seen):
                return frames
            return self._contribute(sensor, sample, values, received_ns, frames)
        if kind == _SAMPLE_TIME:
            sample[_TIME] = values[0]
        elif kind == _GROUP_COUNTER:
            sample[_COUNTER] = values[0]
        elif kind == _STATUS:
            sample[_STATUS_WORD] = values[0]
        elif kind == _ERROR:
            sample[_ERROR_CODE] = values[0]
        else:  # Warning
            self.faults.count("device_warning", f"sensor {sensor}: code {values[0]:#04x}")
        return frames

    def _stale(self, sample: list[Any]) -> bool:
        """Whether the bus went on since the open ``sample``'s last message, the current
        one arriving more than ``SAMPLE_SPAN`` after its first: a message of each other
        sensor came between (a period's traffic), or one came before the gap opened
        (received within the span: a drop burst took the rest). A host that reads the
        adapter late stamps the messages of its late read alike, after the gap: with
        fewer than one per other sensor between, all of them after the gap, the sample
        stays whole."""
        between = self._messages_seen - 1 - sample[_LAST_MESSAGE]
        if between >= self._others:
            return True
        if between < 1:
            return False
        recent = self._recent_ns
        first_after = recent[(sample[_LAST_MESSAGE] + 1) % self._recent_size]
        return first_after - sample[_FIRST_NS] <= self.sample_span_ns

    def _matches_profile(self, sensor: int, seen: int) -> bool:
        """Whether a sample holds every regular message the sensor sent in the sample that
        set its profile (the first complete one). A sample that lacks one lost it, or was
        re-started by a stray message: it is not trusted (``incomplete_sample``). After
        ``MAX_PROFILE_MISSES`` in a row the profile is learnt again (outputs changed)."""
        kinds = seen & _PROFILE_MASK
        profile = self._profile[sensor]
        if profile is None or kinds & profile == profile:
            if profile is None:
                self._profile[sensor] = kinds
            self._profile_misses[sensor] = 0
            return True
        self._profile_misses[sensor] += 1
        if self._profile_misses[sensor] >= MAX_PROFILE_MISSES:
            log.info("%s: sensor %d now sends %s", self.name, sensor, _kind_names(kinds))
            self._profile[sensor] = kinds
            self._profile_misses[sensor] = 0
            return True
        self.faults.count("incomplete_sample",
                          f"sensor {sensor}: sample lacks {_kind_names(profile & ~kinds)}")
        return False

    def poll(self, now_ns: int) -> list[SensorFrame]:
        """Close the open group if its window has passed by ``now_ns``."""
        if self._group_size and now_ns - self._group_first_ns > self.window_ns:
            return [self._emit()]
        return []

    def flush(self) -> list[SensorFrame]:
        """Close the open group now (end of a capture)."""
        return [self._emit()] if self._group_size else []

    # -- grouping -------------------------------------------------------------------------

    def _new_group(self) -> None:
        self._rows: list[tuple[int, ...] | None] = [None] * self.layout.sensors
        self._group_size = 0          # sensors in the open group
        self._group_first_ns = 0
        self._group_last_ns = 0
        self._group_last_message = 0  # the decoder's message count at the last contribution

    def _contribute(self, sensor: int, sample: list[Any], raw: tuple[int, ...],
                    received_ns: int, frames: list[SensorFrame]) -> list[SensorFrame]:
        if self._rows[sensor] is not None:
            frames.append(self._emit())
        if not self._group_size:
            self._group_first_ns = received_ns
        self._group_last_ns = received_ns
        self._group_last_message = self._messages_seen
        sample_time, counter, status, error = sample[_TIME:]
        self._rows[sensor] = (
            *raw, -1 if sample_time is None else sample_time,
            -1 if counter is None else counter, -1 if status is None else status,
            0 if error is None else error, self._sample_ns(sensor, sample))
        self._group_size += 1
        if self._group_size == self.layout.sensors:
            frames.append(self._emit())
        return frames

    def _sample_ns(self, sensor: int, sample: list[Any]) -> int:
        """The host time the sensor measured ``sample`` at (module doc)."""
        raw = sample[_TIME]
        if raw is None:
            return sample[_FIRST_NS]
        last = self._clock_raw[sensor]
        if last >= 0:
            self._clock_ns[sensor] += ((raw - last) % (1 << 32)) * 1000
        self._clock_raw[sensor] = raw
        return self._clocks[sensor].stamp(self._clock_ns[sensor], sample[_FIRST_NS])

    @staticmethod
    def _shared_time_base(present: np.ndarray, times: np.ndarray,
                          sample_ns: np.ndarray) -> np.ndarray:
        """``sample_ns`` with sensors of equal SampleTime given the earliest among them."""
        out = sample_ns.copy()
        stamped = np.flatnonzero(present & (times >= 0))
        if stamped.size > 1:
            _, group = np.unique(times[stamped], return_inverse=True)
            earliest = np.full(int(group.max()) + 1, np.iinfo(np.int64).max)
            np.minimum.at(earliest, group, sample_ns[stamped])
            out[stamped] = earliest[group]
        return out

    def _emit(self) -> SensorFrame:
        rows = self._rows
        n = self.layout.sensors
        missing = n - self._group_size
        first_ns, last_ns = self._group_first_ns, self._group_last_ns
        self._new_group()
        if missing:
            self.faults.count("missing_sensor", f"{missing} of {n} sensors", n=missing)
        present = np.array([row is not None for row in rows])
        filled = [_ABSENT if row is None else row for row in rows]
        table = np.fromiter(chain.from_iterable(filled), dtype=np.int64,
                            count=n * _ROW).reshape(n, _ROW)
        columns = table[:, 4:].T.copy()   # one contiguous row per field
        times, counters, status, errors, sample_ns = columns
        quat = table[:, :4].astype(np.float64) * self.quat_scale
        norms = np.sqrt(np.add.reduce(quat * quat, axis=1))   # np.linalg.norm's formula

        bad_norm = present & (np.abs(norms - 1.0) > self.norm_bound)
        self._reject(bad_norm, "quaternion_norm", norms)
        valid = present & ~bad_norm

        if self.require_filter_valid:
            filt = valid & (status >= 0) & ((status & STATUS_FILTER_VALID) == 0)
            self._reject(filt, "filter_invalid", status)
            valid &= ~filt

        err = valid & (errors != 0)
        self._reject(err, "device_error", errors)
        valid &= ~err

        time_bad, lost_by_time = self._time_jumps(present, valid, times)
        valid &= ~time_bad
        self._count_gaps(present, counters, lost_by_time)

        safe = np.where(norms > 0, norms, 1.0)[:, None]
        orientation = np.where(valid[:, None], quat / safe, _IDENTITY)
        if self.max_angular_speed > 0:
            valid &= ~self._jumps(valid, orientation, times)
            orientation[~valid] = _IDENTITY
        np.copyto(self._last_quat, orientation, where=valid[:, None])
        np.copyto(self._last_quat_time, times, where=valid)

        timed = valid & (times >= 0)
        first = int(timed.argmax())
        device_time = float(times[first]) * 1e-6 if timed[first] else None
        if first_ns > 0:
            stamped = [row[4] for row in filled if row[4] >= 0]
            if len(set(stamped)) < len(stamped):  # sensors on one sync line
                sample_ns = self._shared_time_base(present, times, sample_ns)
            frame_sample_ns = np.where(present, sample_ns, last_ns)
        else:
            frame_sample_ns = None
        frame = SensorFrame(
            device=self.name,
            sequence=self._sequence,
            position=self._no_position.copy(),
            orientation=orientation,
            valid=valid,
            received_ns=last_ns,
            decoded_ns=time.monotonic_ns(),
            device_time=device_time,
            has_position=False,
            extras={
                "sample_time_us": times,
                "group_counter": counters,
                "status_word": status,
                "error_code": errors,
            },
            sample_ns=frame_sample_ns,
        )
        self._sequence += 1
        return frame

    def _reject(self, mask: np.ndarray, kind: str, values: np.ndarray) -> None:
        count = np.count_nonzero(mask)
        if count:
            sensors = np.flatnonzero(mask).tolist()
            self.faults.count(kind, f"sensors {sensors}: {values[mask].tolist()}", n=count)

    def _count_gaps(self, present: np.ndarray, counters: np.ndarray,
                    lost_by_time: np.ndarray) -> None:
        """Count samples a sensor skipped: from SampleTime steps where the sensor sends
        SampleTime (``lost_by_time`` >= 0), else from its GroupCounter."""
        has = present & (counters >= 0)
        previous = self._last_counter
        by_counter = (counters - previous - 1) % 65536
        by_counter = np.where(has & (previous >= 0) & (by_counter < 32768), by_counter, 0)
        lost = np.where(lost_by_time >= 0, lost_by_time, by_counter)
        if np.count_nonzero(lost):
            self.faults.count("sample_gap", f"sensors {np.flatnonzero(lost).tolist()}",
                              n=int(lost.sum()))
        np.copyto(self._last_counter, counters, where=has)

    def _time_jumps(self, present: np.ndarray, valid: np.ndarray,
                    times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Samples whose SampleTime step is not a whole number of output periods within
        ``TIME_TOLERANCE`` (a corrupted time, counted ``time_jump``), and per sensor the
        samples lost before this one (-1 where SampleTime tells nothing).

        The MTi stamps outputs from its own sampling clock, so steps are exact multiples
        of the period up to 1 us rounding; after ``MAX_TIME_REJECTS`` rejections in a row
        the sensor is re-anchored on its new time (a corrupted first sample cannot make
        every later one look wrong)."""
        previous = self._last_time
        stamped = present & (times >= 0)
        known = stamped & (previous >= 0)
        step = (times - previous) % (1 << 32)
        periods = step / self.period_us
        nearest = np.rint(periods)
        off = known & ((nearest < 1) | (nearest > MAX_LOST_PERIODS)
                       | (np.abs(periods - nearest) > self._time_tolerance))
        if not np.count_nonzero(off):  # the usual case: every step a whole number of periods
            self._time_rejects[:] = 0
            np.copyto(self._last_time, times, where=stamped)
            return self._no_sensors, np.where(known, nearest - 1, -1).astype(np.int64)
        held = off & (self._time_rejects < MAX_TIME_REJECTS)  # not re-anchored yet
        self._time_rejects = np.where(held, self._time_rejects + 1, 0)
        bad = held & valid
        self._reject(bad, "time_jump", step)
        np.copyto(self._last_time, times, where=stamped & ~held)
        lost = np.where(known & ~off, nearest - 1, -1).astype(np.int64)
        return bad, lost

    def _jumps(self, valid: np.ndarray, orientation: np.ndarray,
               times: np.ndarray) -> np.ndarray:
        """Orientations that turned faster than ``max_angular_speed`` since the sensor's
        last accepted sample (needs SampleTime)."""
        known = valid & (times >= 0) & (self._last_quat_time >= 0)
        dt = ((times - self._last_quat_time) % (1 << 32)) * 1e-6
        dot = np.abs(np.sum(orientation * self._last_quat, axis=1)).clip(0.0, 1.0)
        angle = 2.0 * np.arccos(dot)
        bad = known & (dt > 0) & (angle > self.max_angular_speed * np.maximum(dt, 1e-6))
        self._reject(bad, "jump", angle)
        return bad
