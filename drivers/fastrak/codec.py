"""Stream decoder of Polhemus FASTRAK position/orientation records (binary ``f`` and ASCII ``F``).

A record is ``'0'``, the station ``'1'..'4'``, a status character (space, or a letter
naming the last BIT error), then the items of the station's ``O`` list
(docs/devices/fastrak.md#fastrak-output-items, docs/devices/fastrak.md#fastrak-record).
The record length is not transmitted: it follows from the list,
so decoder and device must agree on it (the driver sets the list during the handshake).
One record comes per station; records of the active stations are grouped into frames.

Sample times: the tracker measures one station per 120 Hz system cycle, the active
stations in turn, and sends each record as soon as it is measured
(docs/devices/fastrak.md#fastrak-update-rate). The station order tells how many cycles
passed between two records (the least number consistent with it and with the record's
time on the wire); cycles times their period is the device's clock, mapped to the host
by :class:`~mocapd.drivers.sample_clock.SampleClock`. Each frame's ``sample_ns`` holds
its stations' own times, up to a cycle apart per station.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterable

import numpy as np

from mocapd.drivers.frame import SensorFrame
from mocapd.drivers.polhemus_common import PolhemusStreamDecoder
from mocapd.drivers.polhemus_items import (
    ASCII_QUATERNION_TOLERANCE,
    BINARY_QUATERNION_TOLERANCE,
    FASTRAK_ITEMS,
)
from mocapd.drivers.sample_clock import SampleClock, byte_ns
from mocapd.faults import FaultCounter

log = logging.getLogger(__name__)

MAX_STATIONS = 4
RECORD_START = 0x30  # '0'
HEADER_SIZE = 3
DEFAULT_ITEMS = (2, 11, 0)
#: 120 Hz system cycle shared by the active stations (docs/devices/fastrak.md#fastrak-update-rate).
SYSTEM_RATE_HZ = 120.0

_STATUS_OK = frozenset(b" " + bytes(range(ord("A"), ord("Z") + 1))
                       + bytes(range(ord("a"), ord("z") + 1)))
_FIELD_PATTERN = {  # one group per value, fixed width 7
    "position": rb"([ \-0-9]{4}\.[0-9]{2})" * 3,
    "euler": rb"([ \-0-9]{4}\.[0-9]{2})" * 3,
    "quaternion": rb"([ \-0-9]{2}\.[0-9]{4})" * 4,
    "space": b" ",
    "crlf": b"\r\n",
}


def record_length(items: Iterable[int], binary: bool) -> int:
    """Bytes of one record for output list ``items`` in binary or ASCII format."""
    size = (lambda it: it.binary_size) if binary else (lambda it: it.ascii_size)
    return HEADER_SIZE + sum(size(FASTRAK_ITEMS[n]) for n in items)


class FastrakDecoder(PolhemusStreamDecoder):
    """Bytes from a FASTRAK in stream (or point) mode -> ``SensorFrame`` list.

    Args:
        device: device name put into frames.
        stations: how many stations are active (1..4): stations 1..N, sensor i = station i+1.
        items: the ``O`` list every station was given (default ``2,11,0``).
        binary: ``f`` (float32 little-endian) records, else ``F`` ASCII.
        units: ``"in"`` (``U``, default) or ``"cm"`` (``u``).
        max_range_m, max_speed_m_s, max_turn_rate_rad_s: plausibility limits (see
            ``PlausibilityCheck``).
        baudrate: the line rate (how long a record takes on the wire: sample times).
        cycle_hz: the system measurement cycle.

    Fault kinds (``faults``): ``lost_sync`` (bytes discarded to find the next record
    after being in sync; once per episode), ``bad_header`` (expected record start with a
    wrong ``'0'``, station or status byte, or a station out of turn: neither the one due
    after the record before nor the one before the record after), ``bad_trailer``
    (end item not space / CRLF,
    or the record not followed by another record start), ``bad_value`` (ASCII field not
    a number), ``tracker_error`` (a status letter: a BIT error such as ``x`` receiver out of
    the motion box; the reading is ``valid=False`` unless ``accept_status_errors``, the
    character goes to ``extras["status"]``), ``quaternion_norm``, ``out_of_range``, ``jump``.
    Bytes before the very first record (opening mid-stream) are discarded silently
    (``bytes_discarded`` still counts them).
    """

    def __init__(self, device: str, *, stations: int = MAX_STATIONS,
                 items: Iterable[int] | str = DEFAULT_ITEMS, binary: bool = True,
                 units: str = "in", faults: FaultCounter | None = None,
                 max_range_m: float = 5.0, max_speed_m_s: float = 0.0,
                 max_turn_rate_rad_s: float = 0.0, norm_tolerance: float | None = None,
                 accept_status_errors: bool = False, baudrate: float = 115200.0,
                 cycle_hz: float = SYSTEM_RATE_HZ) -> None:
        if not 1 <= int(stations) <= MAX_STATIONS:
            raise ValueError(f"stations must be 1..{MAX_STATIONS}, not {stations}")
        self.binary = bool(binary)
        if norm_tolerance is None:
            norm_tolerance = (BINARY_QUATERNION_TOLERANCE if self.binary
                              else ASCII_QUATERNION_TOLERANCE)
        self._init_stream(device, table=FASTRAK_ITEMS, items=items, units=units,
                          stations=stations, faults=faults,
                          accept_status_errors=accept_status_errors,
                          norm_tolerance=norm_tolerance, max_range_m=max_range_m,
                          max_speed_m_s=max_speed_m_s,
                          max_turn_rate_rad_s=max_turn_rate_rad_s,
                          min_dt_s=int(stations) / SYSTEM_RATE_HZ)
        self.length = record_length(self.items, self.binary)
        self._station_bytes = frozenset(ord(str(s)) for s in self.stations)
        self._dtype = self._binary_dtype() if self.binary else None
        self._ascii_re = self._ascii_regex() if not self.binary else None
        self.set_line_rate(baudrate)
        self.cycle_ns = 1e9 / float(cycle_hz)
        self.sample_clock = SampleClock(ambiguity_ns=round(len(self.stations) * self.cycle_ns))
        self._cycles = 0
        self._last_station_index: int | None = None

    def set_line_rate(self, baudrate: float) -> None:
        """The serial line's rate (the driver passes its link's)."""
        self.byte_ns = byte_ns(baudrate)

    def _sample_ns(self, station: int, upper_ns: int) -> int:
        """The host time the record of ``station`` was measured at (module doc)."""
        n = len(self.stations)
        i = station - 1
        last = self._last_station_index
        self._last_station_index = i
        if last is None:
            step = 1
        else:
            # At least the cycles the previous record took on the wire (a slow line makes
            # the tracker skip cycles), then the next cycle that measures this station.
            least = max(1, int(np.ceil(self.length * self.byte_ns / self.cycle_ns - 1e-9)))
            step = least + (i - last - least) % n
        self._cycles += step
        return self.sample_clock.stamp(round(self._cycles * self.cycle_ns), upper_ns)

    # -- layout ---------------------------------------------------------------------------

    def _binary_dtype(self) -> np.dtype:
        fields: list[tuple] = [("header", "S3")]
        for k, n in enumerate(self.items):
            item = FASTRAK_ITEMS[n]
            if item.kind in ("space", "crlf"):
                fields.append((f"end{k}", f"S{item.binary_size}"))
            else:
                fields.append((item.kind, "<f4", (item.values,)))
        return np.dtype(fields)

    def _ascii_regex(self) -> re.Pattern[bytes]:
        body = b"".join(_FIELD_PATTERN[FASTRAK_ITEMS[n].kind] for n in self.items)
        return re.compile(body, re.DOTALL)

    # -- streaming ------------------------------------------------------------------------

    def feed(self, data: bytes, received_ns: int) -> list[SensorFrame]:
        """Decode ``data`` (any split); ``received_ns`` = host time its last byte arrived."""
        buf = self._buf + bytes(data)
        out: list[SensorFrame] = []
        pos = 0
        length = self.length
        while True:
            pos = self._skip_to(buf, pos, b"0")
            if pos == len(buf):
                break
            available = len(buf) - pos
            if available < length:
                if available >= HEADER_SIZE and not self._header_ok(buf, pos):
                    self._reject("bad_header", buf, pos)
                    pos += 1
                    continue
                break
            if available == length and self._end_check is None:
                break  # nothing marks this record's end: wait for the next record's start
            reason = self._validate(buf, pos, available > length)
            if reason is None:
                turn = self._in_turn(buf[pos + 1] - 0x30, buf[pos + length + 1] - 0x30
                                     if available > length + 1 else None)
                if turn is None:
                    break
                reason = None if turn else "bad_header"
            if reason is not None:
                self._reject(reason, buf, pos)
                pos += 1
                continue
            upper_ns = received_ns - round((len(buf) - pos) * self.byte_ns)
            decoded = self._decode(buf, pos, received_ns, upper_ns)
            if decoded is None:
                self._reject("bad_value", buf, pos)
                pos += 1
                continue
            out.extend(decoded)
            self.records += 1
            self._in_sync = True
            self._accepted(buf[pos + 1] - 0x30)
            pos += length
        self._buf = buf[pos:]
        return out

    def _header_ok(self, buf: bytes, pos: int) -> bool:
        return buf[pos + 1] in self._station_bytes and buf[pos + 2] in _STATUS_OK

    def _validate(self, buf: bytes, pos: int, has_next: bool) -> str | None:
        if not self._header_ok(buf, pos):
            return "bad_header"
        end = pos + self.length
        if self._end_check == "space" and buf[end - 1] != 0x20:
            return "bad_trailer"
        if self._end_check == "crlf" and buf[end - 2:end] != b"\r\n":
            return "bad_trailer"
        if has_next and buf[end] != RECORD_START:
            return "bad_trailer"
        return None

    def _decode(self, buf: bytes, pos: int, received_ns: int,
                upper_ns: int) -> list[SensorFrame] | None:
        station = buf[pos + 1] - 0x30
        status = buf[pos + 2]
        position = quaternion = euler = None
        if self._dtype is not None:
            rec = np.frombuffer(buf, dtype=self._dtype, count=1, offset=pos)[0]
            # A damaged float32 can be a signalling NaN: widening it raises the invalid
            # flag. Non-finite readings are refused after decoding (polhemus_items).
            with np.errstate(invalid="ignore"):
                position = rec["position"].astype(np.float64)
                if self._has_quaternion:
                    quaternion = rec["quaternion"].astype(np.float64)
                if "euler" in rec.dtype.names:
                    euler = rec["euler"].astype(np.float64)
        else:
            match = self._ascii_re.fullmatch(buf, pos + HEADER_SIZE, pos + self.length)
            if match is None:
                return None
            try:
                values = np.array(match.groups()).astype(np.float64)
            except ValueError:
                return None
            offset = 0
            for n in self.items:
                item = FASTRAK_ITEMS[n]
                chunk = values[offset:offset + item.values]
                offset += item.values
                if item.kind == "position":
                    position = chunk
                elif item.kind == "quaternion":
                    quaternion = chunk
                elif item.kind == "euler":
                    euler = chunk
        if status != 0x20:
            self.faults.count("tracker_error", f"station {station} status {chr(status)!r}")
        return self._frames.add(station, position * self.scale, quaternion,
                                euler if self._has_euler else None, received_ns,
                                extras={"status": np.uint8(status)},
                                usable=status == 0x20 or self.accept_status_errors,
                                sample_ns=(self._sample_ns(station, upper_ns)
                                           if received_ns > 0 else None))
