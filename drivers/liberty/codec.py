"""Stream decoder of Polhemus LIBERTY / PATRIOT / LATUS binary (``F1``) P&O records.

Each record (docs/devices/liberty.md#liberty-record-header) is an 8-byte little-endian
header

    preamble (2: ``LY`` Liberty, ``PA`` Patriot, ``LU`` Latus) · station (1, binary
    1..16) · initiating command (1: ``C`` continuous, ``P`` single) · error (1: 0, or a
    space, = none) · reserved (1) · size (uint16)

then the items of the station's ``O`` list in list order (float32 / 32-bit integers,
little-endian). One record per active station and frame, concatenated.

Size field (UNCONFIRMED, docs/devices/liberty.md#liberty-unconfirmed): decided to mean
"bytes after the header" (40 for ``O*,8,9,11,3,7``, as the struct layouts of the PDI
and ROS drivers imply). The decoder also accepts the other reading, "bytes of the whole
record" (header included), and reports which one it met in ``size_semantics_seen``.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable

import numpy as np

from mocapd.drivers.frame import SensorFrame
from mocapd.drivers.polhemus_common import PolhemusStreamDecoder
from mocapd.drivers.polhemus_items import (
    BINARY_QUATERNION_TOLERANCE,
    LIBERTY_ITEMS,
)
from mocapd.drivers.sample_clock import SampleClock, byte_ns
from mocapd.faults import FaultCounter

log = logging.getLogger(__name__)

HEADER_SIZE = 8
PREAMBLES = {"liberty": b"LY", "patriot": b"PA", "latus": b"LU"}
MAX_STATIONS = {"liberty": 16, "patriot": 2, "latus": 12}
#: stations when none are configured: a LIBERTY 240/8, a PATRIOT's 2, a LATUS's 12 markers
DEFAULT_STATIONS = {"liberty": 8, "patriot": 2, "latus": 12}
DEFAULT_ITEMS = (2, 7, 8, 9, 0)
_COMMANDS = frozenset(b"CcPp")
_NO_ERROR = frozenset((0x00, 0x20))
_EXTRAS = {8: "timestamp_ms", 9: "frame_count", 10: "stylus", 11: "distortion",
           12: "external_sync"}


def payload_length(items: Iterable[int]) -> int:
    """Bytes after the header for output list ``items``."""
    return sum(LIBERTY_ITEMS[n].binary_size for n in items)


class LibertyDecoder(PolhemusStreamDecoder):
    """Bytes from a LIBERTY-family tracker in binary mode -> ``SensorFrame`` list.

    Args:
        device: device name put into frames.
        stations: active stations 1..N (sensor i = station i+1).
        items: the ``O*`` list (default ``2,7,8,9,0``: position, quaternion, timestamp,
            frame count, space).
        units: ``"in"`` (default) or ``"cm"`` (``U1``).
        model: ``"liberty"``, ``"patriot"`` or ``"latus"`` (preamble, station limit).
        frame_rate_hz: the device's frame rate (floor of the jump check's time step).

    ``device_time`` is the timestamp item (ms -> s) of the frame's first record when the
    list has item 8. Grouping into frames uses the frame count (item 9) when present.

    Sample times: the tracker measures every station of a frame at once. A frame's
    ``sample_ns`` is its frame count (item 9) times the frame period, else its time stamp
    (item 8, ms), on the device's clock mapped to the host by
    :class:`~mocapd.drivers.sample_clock.SampleClock` from each record's time on the
    wire (``baudrate``); without either item, the first record's latest possible
    measurement time.
    Fault kinds: ``lost_sync``, ``bad_header`` (station outside the active set or
    initiating command not C/P, or a station out of turn: neither the one due after the
    record before nor the one before the record after), ``bad_size``, ``bad_trailer``
    (end item wrong, or the
    record is followed by something other than a preamble), ``tracker_error`` (error
    byte set: the reading is invalid unless ``accept_status_errors``; the code is in
    ``extras["error"]``), ``quaternion_norm``, ``out_of_range``, ``jump``.
    """

    def __init__(self, device: str, *, stations: int = 1,
                 items: Iterable[int] | str = DEFAULT_ITEMS, units: str = "in",
                 model: str = "liberty", faults: FaultCounter | None = None,
                 frame_rate_hz: float = 240.0, max_range_m: float = 5.0,
                 max_speed_m_s: float = 0.0, max_turn_rate_rad_s: float = 0.0,
                 norm_tolerance: float = BINARY_QUATERNION_TOLERANCE,
                 accept_status_errors: bool = False, baudrate: float = 115200.0) -> None:
        if model not in PREAMBLES:
            raise ValueError(f"model must be one of {sorted(PREAMBLES)}, not {model!r}")
        if not 1 <= int(stations) <= MAX_STATIONS[model]:
            raise ValueError(f"a {model} has 1..{MAX_STATIONS[model]} stations, not {stations}")
        self._init_stream(device, table=LIBERTY_ITEMS, items=items, units=units,
                          stations=stations, faults=faults,
                          accept_status_errors=accept_status_errors,
                          norm_tolerance=norm_tolerance, max_range_m=max_range_m,
                          max_speed_m_s=max_speed_m_s,
                          max_turn_rate_rad_s=max_turn_rate_rad_s,
                          min_dt_s=1.0 / frame_rate_hz)
        self.model = model
        self.preamble = PREAMBLES[model]
        self.payload = payload_length(self.items)
        self.length = HEADER_SIZE + self.payload
        self._sizes = {self.payload: "payload", self.length: "record"}
        self.size_semantics_seen: set[str] = set()
        self._station_set = frozenset(self.stations)
        self._dtype = self._record_dtype()
        self.frame_ns = 1e9 / float(frame_rate_hz)
        self._last_station = 1 << 16
        self.set_line_rate(baudrate)
        self.sample_clock = SampleClock()
        self._device_count: int | None = None   # the last frame count or time stamp
        self._device_ns = 0                     # unwrapped device time, ns
        self._frame_sample_ns: int | None = None

    def set_line_rate(self, baudrate: float) -> None:
        """The serial line's rate (the driver passes its link's)."""
        self.byte_ns = byte_ns(baudrate)

    def _sample_ns(self, frame_id: int | None, stamp_ms: int | None, new_frame: bool,
                   upper_ns: int) -> int:
        """The host time the record's frame was measured at (class doc)."""
        count, unit = ((frame_id, self.frame_ns) if frame_id is not None else
                       (stamp_ms, 1e6) if stamp_ms is not None else (None, 0.0))
        if count is None:
            if new_frame or self._frame_sample_ns is None:
                self._frame_sample_ns = upper_ns
            return min(self._frame_sample_ns, upper_ns)
        if self._device_count is not None:
            self._device_ns += round(((count - self._device_count) % (1 << 32)) * unit)
        self._device_count = count
        return self.sample_clock.stamp(self._device_ns, upper_ns)

    def _record_dtype(self) -> np.dtype:
        fields: list[tuple] = [("preamble", "S2"), ("station", "u1"), ("command", "u1"),
                               ("error", "u1"), ("reserved", "u1"), ("size", "<u2")]
        for k, n in enumerate(self.items):
            item = LIBERTY_ITEMS[n]
            if item.kind in ("space", "crlf"):
                fields.append((f"end{k}", f"S{item.binary_size}"))
            elif item.kind in ("uint32", "int32"):
                fields.append((item.name, "<u4" if item.kind == "uint32" else "<i4"))
            else:
                fields.append((item.kind, "<f4", (item.values,)))
        return np.dtype(fields)

    # -- streaming ------------------------------------------------------------------------

    def feed(self, data: bytes, received_ns: int) -> list[SensorFrame]:
        """Decode ``data`` (any split); ``received_ns`` = host time its last byte arrived."""
        buf = self._buf + bytes(data)
        out: list[SensorFrame] = []
        pos = 0
        first = self.preamble[:1]
        while True:
            pos = self._skip_to(buf, pos, first)
            if pos == len(buf):
                break
            available = len(buf) - pos
            if available >= 2 and buf[pos:pos + 2] != self.preamble:
                self._reject("bad_header", buf, pos)
                pos += 1
                continue
            if available < HEADER_SIZE:
                break
            reason = self._check_header(buf, pos)
            if reason is None and available >= self.length:
                reason = self._check_end(buf, pos)
            if reason is None and available >= self.length:
                turn = self._in_turn(buf[pos + 2], buf[pos + self.length + 2]
                                     if available > self.length + 2 else None)
                if turn is None:
                    break
                reason = None if turn else "bad_header"
            if reason is not None:
                self._reject(reason, buf, pos)
                pos += 1
                continue
            if available < self.length:
                break
            upper_ns = received_ns - round((len(buf) - pos) * self.byte_ns)
            out.extend(self._decode(buf, pos, received_ns, upper_ns))
            self.records += 1
            self._in_sync = True
            self._accepted(buf[pos + 2])
            pos += self.length
        self._buf = buf[pos:]
        return out

    def _check_header(self, buf: bytes, pos: int) -> str | None:
        if buf[pos + 2] not in self._station_set or buf[pos + 3] not in _COMMANDS:
            return "bad_header"
        size = int.from_bytes(buf[pos + 6:pos + 8], "little")
        semantics = self._sizes.get(size)
        if semantics is None:
            return "bad_size"
        if semantics not in self.size_semantics_seen:
            self.size_semantics_seen.add(semantics)
            if semantics != "payload":
                log.info("%s: size field counts the whole record (%d bytes)", self.device, size)
        return None

    def _check_end(self, buf: bytes, pos: int) -> str | None:
        end = pos + self.length
        if self._end_check == "space" and buf[end - 1] != 0x20:
            return "bad_trailer"
        if self._end_check == "crlf" and buf[end - 2:end] != b"\r\n":
            return "bad_trailer"
        following = buf[end:end + 2]
        if following and not self.preamble.startswith(following):
            return "bad_trailer"
        return None

    def _decode(self, buf: bytes, pos: int, received_ns: int,
                upper_ns: int) -> list[SensorFrame]:
        rec = np.frombuffer(buf, dtype=self._dtype, count=1, offset=pos)[0]
        names = rec.dtype.names
        station = int(rec["station"])
        error = int(rec["error"])
        # A damaged float32 can be a signalling NaN; widening it raises the FPU's invalid
        # flag. Non-finite readings are refused after decoding (polhemus_items), so quiet.
        with np.errstate(invalid="ignore"):
            position = rec["position"].astype(np.float64) * self.scale
            quaternion = rec["quaternion"].astype(np.float64) if self._has_quaternion else None
            euler = rec["euler"].astype(np.float64) if self._has_euler else None
        extras = {"error": np.uint8(error)}
        for n, key in _EXTRAS.items():
            name = LIBERTY_ITEMS[n].name
            if name in names:
                extras[key] = rec[name]
        if error not in _NO_ERROR:
            self.faults.count("tracker_error", f"station {station} error code {error}")
        device_time = float(rec["timestamp"]) / 1000.0 if "timestamp" in names else None
        frame_id = int(rec["frame_count"]) if "frame_count" in names else None
        stamp_ms = int(rec["timestamp"]) if "timestamp" in names else None
        new_frame = station <= self._last_station
        self._last_station = station
        # No receive time (a raw capture): no sample time either.
        sample_ns = (self._sample_ns(frame_id, stamp_ms, new_frame, upper_ns)
                     if received_ns > 0 else None)
        return self._frames.add(station, position, quaternion, euler, received_ns,
                                frame_id=frame_id, device_time=device_time, extras=extras,
                                usable=error in _NO_ERROR or self.accept_status_errors,
                                sample_ns=sample_ns)
