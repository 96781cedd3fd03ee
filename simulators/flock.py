"""A simulated Ascension Flock of Birds: the flock's command state machine on one RS-232 port.

The host's port is attached to the master unit (FBB address 1). The flock has
``birds`` receivers; with ``ert`` an Extended Range Controller sits at address 1 and
the receivers at 2..N+1, otherwise the receivers are at 1..N (the master carries the
transmitter). One bird without ERT is a stand-alone bird.

Implemented as the manual describes (docs/devices/flock.md#flock-commands): POINT ``B``, STREAM
``@``, ``?``, the seven record formats ``V W X Y Z \\ ]``, CHANGE ``P`` / EXAMINE ``O``
of the parameters drivers use (exact reply lengths), HEMISPHERE ``L``, BUTTON MODE
``M`` / READ ``N``, RUN ``F`` / SLEEP ``G``, FBB RESET ``/``, REPORT RATE ``Q R S T``,
XON/XOFF, RS232-TO-FBB prefixes ``0xF0+a``, group mode (param 35), auto-configuration
(param 50), and the RTS reset. Unknown commands set error code 6 (EXAMINE 10).

Measurements happen at the flock's measurement rate (param 7, default 103.3 Hz). In
stream mode a measurement is handed to the UART only when the previous one has (all
but a FIFO's worth) left it, so a frame longer than one measurement period goes out
back-to-back at the line's rate and intermediate measurements are skipped (12 birds
pos/quat at 115200: 64/s).

The device encodes its own words; it shares no code with the driver's decoder.
"""

from __future__ import annotations

import argparse
import logging
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mocapd.simulators.base import (
    SimulatedSerialDevice,
    require_non_negative,
    require_positive,
)
from mocapd.simulators.source import SensorSource, StaticSource

log = logging.getLogger(__name__)

_INCH = 0.0254
_BITS_PER_BYTE = 10
#: The next measurement is handed over once the UART holds no more than its FIFO (the
#: 16 bytes of a 16550), so the line stays busy and nothing queues up beyond that.
_UART_FIFO = 16

# format command byte -> (words, has position, orientation kind, status-word format code)
_FORMATS: dict[int, tuple[int, bool, str | None, int]] = {
    0x56: (3, True, None, 1),  # V POSITION
    0x57: (3, False, "angles", 2),  # W ANGLES
    0x58: (9, False, "matrix", 3),  # X MATRIX
    0x59: (6, True, "angles", 4),  # Y POSITION/ANGLES (power-on default)
    0x5A: (12, True, "matrix", 5),  # Z POSITION/MATRIX
    0x5C: (4, False, "quaternion", 7),  # \ QUATERNION
    0x5D: (7, True, "quaternion", 8),  # ] POSITION/QUATERNION
}
_DEFAULT_FORMAT = 0x59

# CHANGE VALUE data bytes per parameter (normal addressing)
_CHANGE_LENGTH = {3: 2, 4: 2, 5: 14, 6: 2, 7: 2, 8: 1, 9: 1, 11: 1, 12: 14, 13: 14, 14: 1,
                  17: 1, 18: 1, 20: 1, 22: 2, 23: 6, 24: 6, 29: 1, 32: 2, 35: 1, 50: 1}
# EXAMINE VALUE reply bytes per parameter (normal addressing)
_EXAMINE_LENGTH = {0: 2, 1: 2, 2: 2, 3: 2, 4: 2, 5: 14, 6: 2, 7: 2, 8: 1, 9: 1, 10: 1, 11: 1,
                   12: 14, 13: 14, 14: 1, 15: 10, 16: 2, 17: 1, 18: 1, 19: 1, 20: 1, 21: 1,
                   22: 2, 23: 6, 24: 6, 25: 2, 26: 2, 27: 2, 28: 10, 29: 1, 32: 2, 35: 1,
                   36: 14, 50: 5}
# other commands that take data bytes: '0' next transmitter, 'A' sync, 'H'/'J' reference
# frame / angle align (12), 'r'/'q' their 6-byte forms, 'L' hemisphere, 'M' button mode
_DATA_LENGTH = {0x30: 1, 0x41: 1, 0x48: 12, 0x4A: 12, 0x72: 6, 0x71: 6, 0x4C: 2, 0x4D: 1}
_NO_DATA = {0x75, 0x76}  # boresight / remove boresight: accepted, no effect here
_REPORT_DIVISOR = {0x51: 1, 0x52: 2, 0x53: 8, 0x54: 32}
_HEMISPHERE_AXIS = {(0x00, 0x00): (1.0, 0.0, 0.0), (0x00, 0x01): (-1.0, 0.0, 0.0),
                    (0x0C, 0x00): (0.0, 0.0, 1.0), (0x0C, 0x01): (0.0, 0.0, -1.0),
                    (0x06, 0x00): (0.0, 1.0, 0.0), (0x06, 0x01): (0.0, -1.0, 0.0)}

ERR_INVALID_COMMAND = 6
ERR_NO_BIRDS_ACTIVE = 8
ERR_NOT_INITIALIZED = 9
ERR_NO_FBB_RESPONSE = 13
ERR_INVALID_FBB_COMMAND = 14


@dataclass
class _Unit:
    """One FBB unit's settings (a bird with a receiver, or the ERC)."""

    address: int
    receiver: bool
    erc: bool = False
    record_format: int = _DEFAULT_FORMAT
    hemisphere: tuple[int, int] = (0x00, 0x00)
    scaling: int = 0  # param 3: 0 = 36 in, 1 = 72 in (ignored with an ERT: 144 in)
    buttons: int = 0
    params: dict[int, bytes] = field(default_factory=dict)


def encode_words(values: np.ndarray) -> np.ndarray:
    """Unit-range values (value / full scale) to wire bytes, 2 per value, LS byte first.

    The device forms the 16-bit word by truncation, clips it to int16 (so +1.0 is sent
    as 0x7FFC) and drops its 2 LSBs; the phasing bit is not set here.
    """
    counts = np.clip(np.trunc(np.asarray(values, dtype=float) * 32768.0), -32768, 32767)
    w14 = (counts.astype(np.int32) >> 2) & 0x3FFF
    out = np.empty(2 * w14.size, dtype=np.uint8)
    out[0::2] = w14 & 0x7F
    out[1::2] = w14 >> 7
    return out


def _rotation(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (column vectors) of a unit quaternion w, x, y, z."""
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def encode_record(command: int, position_m: np.ndarray, orientation: np.ndarray, *,
                  scale_in: float, hemisphere: tuple[int, int] = (0, 0),
                  button: int | None = None, address: int | None = None) -> bytes:
    """One bird's record as the flock sends it, for record format ``command``.

    ``orientation`` is the sensor's orientation in the transmitter frame (w, x, y, z).
    The position is mirrored through the transmitter when it lies in the hemisphere
    opposite the selected one, as the real device resolves its hemisphere ambiguity.
    """
    words, has_position, kind, _code = _FORMATS[command]
    parts: list[np.ndarray] = []
    if has_position:
        p = np.asarray(position_m, dtype=float) / _INCH
        if float(np.dot(p, _HEMISPHERE_AXIS[hemisphere])) < 0.0:
            p = -p
        parts.append(p / scale_in)
    q = np.asarray(orientation, dtype=float)
    q = q / np.linalg.norm(q)
    if kind == "quaternion":
        parts.append(-q if q[0] < 0 else q)
    elif kind == "matrix":
        # M = R^T sent column by column: M11, M21, M31, M12... = R row by row.
        parts.append(_rotation(q).reshape(9))
    elif kind == "angles":
        r = _rotation(q)
        elevation = math.asin(max(-1.0, min(1.0, -r[2, 0])))
        azimuth = math.atan2(r[1, 0], r[0, 0])
        roll = math.atan2(r[2, 1], r[2, 2])
        parts.append(np.array([azimuth, elevation, roll]) / math.pi)
    data = encode_words(np.concatenate(parts))
    assert len(data) == 2 * words
    data[0] |= 0x80
    tail = bytes(([button] if button is not None else []) +
                 ([address] if address is not None else []))
    return data.tobytes() + tail


def default_source(sensors: int) -> StaticSource:
    """Sensors held still 0.3-0.9 m in front of the transmitter, each turned differently."""
    i = np.arange(sensors, dtype=float)
    position = np.stack([0.3 + 0.05 * i, 0.1 * np.cos(i), -0.05 * np.sin(i)], axis=1)
    angle = 0.2 * (i + 1)
    axis = np.stack([np.ones_like(i), 0.5 * np.sin(i), 0.5 * np.cos(i)], axis=1)
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    orientation = np.concatenate([np.cos(angle / 2)[:, None],
                                  axis * np.sin(angle / 2)[:, None]], axis=1)
    return StaticSource(position, orientation)


class FlockDevice(SimulatedSerialDevice):
    """The flock as seen from the master's RS-232 port (see the module docstring).

    Args:
        source: where the receivers are (sensor i is the i-th receiver); default static.
        birds: receivers (default: the source's sensor count, or 1).
        ert: an ERC/ERT at address 1 (receivers at 2..N+1, positions at 144 in full scale).
        baudrate: the DIP-switch line rate.
        rate_hz: power-on measurement rate (param 7).
        crystal_mhz: what EXAMINE 2 answers (UNCONFIRMED for real units; a choice here).
        autoconfig_s: how long the flock is deaf after CHANGE 50 (the manual asks hosts
            to wait; this device drops commands arriving earlier).
    """

    def __init__(self, source: SensorSource | None = None, *, birds: int | None = None,
                 ert: bool = False, baudrate: int = 115200, rate_hz: float = 103.3,
                 crystal_mhz: int = 25, autoconfig_s: float = 0.3) -> None:
        if birds is None:
            birds = source.sensor_count if source is not None else 1
        if not 1 <= birds + int(ert) <= 14:
            raise ValueError("a flock has 1..14 FBB units (receivers + ERT)")
        self.source = source if source is not None else default_source(birds)
        if self.source.sensor_count != birds:
            raise ValueError(f"source has {self.source.sensor_count} sensors, flock {birds}")
        require_positive(baudrate=baudrate, rate_hz=rate_hz)
        require_non_negative(autoconfig_s=autoconfig_s)
        self.birds = birds
        self.ert = bool(ert)
        self.baudrate = int(baudrate)
        self.crystal_mhz = int(crystal_mhz)
        self.power_on_rate_hz = float(rate_hz)
        self.autoconfig_s = float(autoconfig_s)
        self.units = birds + int(ert)
        self.standalone = self.units == 1
        self.measurements = 0  #: measurement cycles since power-on (sent or skipped)
        self.records_sent = 0
        self._time0: float | None = None
        self.reset(0.0)
        self._time0 = None  # the clock starts with the first call from the server

    # -- life cycle ---------------------------------------------------------------------

    def reset(self, now: float) -> None:
        """RTS reset: the master returns to power-on state; a flock needs auto-config."""
        self._units = [
            _Unit(a, receiver=not (self.ert and a == 1), erc=self.ert and a == 1)
            for a in range(1, self.units + 1)
        ]
        self.configured_units = 1 if self.standalone else 0
        self.group_mode = False
        self.streaming = False
        self.sleeping = False
        self.xoff = False
        self.error_code = 0
        self.expanded_error = 0
        self.rate_hz = self.power_on_rate_hz
        self.report_divisor = 1
        self._rx = bytearray()
        self._out = bytearray()
        self._deaf_until = 0.0
        self._time0 = now
        self._next_tick = now
        self._pending: float | None = None
        self._drain_at = now

    def _clock(self, now: float) -> None:
        if self._time0 is None:
            self._time0 = now
            self._next_tick = now
            self._drain_at = now

    @property
    def running(self) -> bool:
        return self.configured_units > 0 and not self.sleeping

    @property
    def measurement_period(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def rate_count(self) -> int:
        """EXAMINE 6, consistent with param 7 through VRPN's rate formula."""
        ms = (1000.0 / self.rate_hz - 0.3) / 4.0
        return max(0, round(ms * 1000.0 * self.crystal_mhz / 8.0))

    # -- SimulatedSerialDevice ----------------------------------------------------------

    def receive(self, data: bytes, now: float) -> None:
        self._clock(now)
        if now < self._deaf_until:
            log.debug("flock busy auto-configuring: %d bytes dropped", len(data))
            return
        self._rx += data
        while self._rx:
            used = self._command(now)
            if used == 0:
                break  # incomplete command: wait for its data bytes
            del self._rx[:used]

    def transmit(self, now: float, tx_backlog: int) -> bytes:
        self._clock(now)
        self._measure(now)
        byte_time = _BITS_PER_BYTE / self.baudrate
        if tx_backlog > _UART_FIFO:
            self._drain_at = now + (tx_backlog - _UART_FIFO) * byte_time
        elif (self._pending is not None and not self.xoff and self.streaming
              and self.running):
            self._out += self._frame(self._pending)
            self._pending = None
        if self.xoff or not self._out:
            return b""
        out = bytes(self._out)
        self._out.clear()
        self._drain_at = now + max(0, tx_backlog + len(out) - _UART_FIFO) * byte_time
        return out

    def next_deadline(self, now: float) -> float | None:
        if self._out and not self.xoff:
            return now
        if not (self.streaming and self.running):
            return None
        if self._pending is not None and not self.xoff:
            return max(self._drain_at, now)
        return self._next_tick

    # -- measurement --------------------------------------------------------------------

    def _measure(self, now: float) -> None:
        if not (self.streaming and self.running):
            self._next_tick = max(self._next_tick, now)
            return
        if now < self._next_tick:
            return
        period = self.measurement_period
        ticks = int((now - self._next_tick) / period) + 1
        latest = self._next_tick + (ticks - 1) * period
        first = self.measurements
        self.measurements += ticks
        # one in report_divisor measurements is reported; skipped ones are lost
        if any((first + k) % self.report_divisor == 0 for k in range(ticks)):
            self._pending = latest
        self._next_tick = latest + period

    def _reporting_units(self, target: _Unit | None) -> list[_Unit]:
        if self.group_mode:
            return [u for u in self._units[:self.configured_units] if u.receiver]
        unit = target or self._units[0]
        return [unit] if unit.receiver else []

    def _frame(self, t: float, target: _Unit | None = None) -> bytes:
        sample = self.source.sample(t - (self._time0 or 0.0))
        out = bytearray()
        first = 2 if self.ert else 1
        for unit in self._reporting_units(target):
            i = unit.address - first
            if not sample.valid[i]:
                continue  # unplugged receiver: no record (the host sees a missing bird)
            scale = 144.0 if self.ert else (72.0 if unit.scaling == 1 else 36.0)
            out += encode_record(
                unit.record_format, sample.position[i], sample.orientation[i],
                scale_in=scale, hemisphere=unit.hemisphere,
                button=0 if unit.buttons else None,
                address=unit.address if self.group_mode else None)
            self.records_sent += 1
        return bytes(out)

    # -- commands -----------------------------------------------------------------------

    def _command(self, now: float) -> int:
        """Execute the command at the head of ``_rx``; bytes used, 0 if incomplete."""
        rx = self._rx
        target: _Unit | None = None
        head = 0
        byte = rx[0]
        if 0xF1 <= byte <= 0xFE or 0xE0 <= byte <= 0xEF or byte == 0xA0:
            if len(rx) < 2:
                return 0
            if byte & 0xF0 != 0xF0:
                self._error(ERR_INVALID_FBB_COMMAND, "expanded addressing is not enabled")
                return 1
            address = byte - 0xF0
            head = 1
            if address > self.units:
                target = None
                missing = True
            else:
                target = self._units[address - 1]
                missing = False
            byte = rx[1]
        else:
            missing = False
        need = self._data_length(byte, rx, head)
        if need is None:
            return 0
        total = head + 1 + need
        if len(rx) < total:
            return 0
        data = bytes(rx[head + 1:total])
        if missing:
            self.expanded_error = address
            self._error(ERR_NO_FBB_RESPONSE, f"no unit at FBB address {address}")
            return total
        self._execute(byte, data, target, now)
        return total

    def _data_length(self, byte: int, rx: bytearray, head: int) -> int | None:
        if byte == 0x50:  # CHANGE: param, then that parameter's data
            if len(rx) < head + 2:
                return None
            return 1 + _CHANGE_LENGTH.get(rx[head + 1], 0)
        if byte == 0x4F:
            return 1
        return _DATA_LENGTH.get(byte, 0)

    def _error(self, code: int, why: str) -> None:
        self.error_code = code
        log.debug("flock error %d: %s", code, why)

    def _execute(self, cmd: int, data: bytes, target: _Unit | None, now: float) -> None:
        unit = target or self._units[0]
        if self.streaming and cmd not in (0x42, 0x3F, 0x47, 0x40, 0x11, 0x13):
            self._error(ERR_INVALID_COMMAND, f"command {cmd:#04x} while streaming")
            return
        if cmd == 0x42:  # POINT
            self.streaming = False
            self._pending = None
            if self.running:
                self._out += self._frame(now, target)
            else:
                self._error(ERR_NOT_INITIALIZED, "POINT before auto-configuration")
        elif cmd == 0x40:  # STREAM
            if self.running:
                self.streaming = True
                self._next_tick = max(self._next_tick, now)
            else:
                self._error(ERR_NO_BIRDS_ACTIVE, "STREAM while not running")
        elif cmd == 0x3F:
            self.streaming = False
            self._pending = None
        elif cmd in _FORMATS:
            unit.record_format = cmd
        elif cmd == 0x50:
            self._change(unit, data[0], data[1:], now)
        elif cmd == 0x4F:
            self._out += self._examine(unit, data[0])
        elif cmd == 0x4C:
            if (data[0], data[1]) in _HEMISPHERE_AXIS:
                unit.hemisphere = (data[0], data[1])
            else:
                self._error(ERR_INVALID_COMMAND, f"hemisphere bytes {data.hex()}")
        elif cmd == 0x4D:
            unit.buttons = data[0] & 1
        elif cmd == 0x4E:
            self._out += b"\x00"
        elif cmd == 0x46:  # RUN
            self.sleeping = False
        elif cmd == 0x47:  # SLEEP
            self.sleeping = True
            self.streaming = False
            self._pending = None
        elif cmd == 0x2F:  # FBB RESET: slaves restart, the flock needs auto-config again
            self.streaming = False
            self._units[1:] = [
                _Unit(u.address, receiver=u.receiver, erc=u.erc) for u in self._units[1:]]
            self.configured_units = 1 if self.standalone else 0
        elif cmd in _REPORT_DIVISOR:
            self.report_divisor = _REPORT_DIVISOR[cmd]
        elif cmd == 0x13:
            self.xoff = True
        elif cmd == 0x11:
            self.xoff = False
        elif cmd in _DATA_LENGTH or cmd in _NO_DATA:
            pass  # accepted; their effect (alignment, sync...) is not simulated
        else:
            self._error(ERR_INVALID_COMMAND, f"unknown command byte {cmd:#04x}")

    def _change(self, unit: _Unit, param: int, data: bytes, now: float) -> None:
        if param not in _CHANGE_LENGTH:
            self._error(ERR_INVALID_COMMAND, f"CHANGE of parameter {param}")
            return
        unit.params[param] = data
        value = int.from_bytes(data, "little") if data else 0
        if param == 3:
            unit.scaling = 1 if value == 1 else 0
        elif param == 7:
            if value <= 0:
                self._error(ERR_INVALID_COMMAND, "measurement rate 0")
            else:
                self.rate_hz = value / 256.0
        elif param == 6:
            period_ms = 4.0 * (value * (8.0 / self.crystal_mhz) / 1000.0) + 0.3
            self.rate_hz = 1000.0 / period_ms
        elif param == 22:
            if (data[0], data[1]) in _HEMISPHERE_AXIS:
                unit.hemisphere = (data[0], data[1])
        elif param == 35:
            self.group_mode = bool(value)
        elif param == 50:
            if not 1 <= value <= self.units:
                self.expanded_error = value
                self._error(ERR_NO_FBB_RESPONSE, f"auto-config of {value} units, "
                            f"{self.units} present")
                return
            self.configured_units = value
            self.streaming = False
            self.sleeping = False
            self._deaf_until = now + self.autoconfig_s

    def _examine(self, unit: _Unit, param: int) -> bytes:
        length = _EXAMINE_LENGTH.get(param)
        if length is None:
            self._error(ERR_INVALID_COMMAND, f"EXAMINE of parameter {param}")
            return b""
        if param == 0:
            status = 0x8000 if unit.address == 1 else 0
            if self.configured_units:
                status |= 0x4000
            if self.error_code:
                status |= 0x2000
            if self.running:
                status |= 0x1000
            if self.sleeping:
                status |= 0x0020
            if self.xoff:
                status |= 0x0040
            status |= _FORMATS[unit.record_format][3] << 1
            if self.streaming:
                status |= 0x0001
            value = status.to_bytes(2, "little")
        elif param == 1:
            value = bytes([67, 3])  # revision 3.67: fraction byte, then integer byte
        elif param == 2:
            value = bytes([self.crystal_mhz, 0])
        elif param == 3:
            value = bytes([unit.scaling, 0])
        elif param == 6:
            value = self.rate_count.to_bytes(2, "little")
        elif param == 7:
            value = round(self.rate_hz * 256).to_bytes(2, "little")
        elif param == 10:
            value = bytes([self.error_code])
            self.error_code = 0
        elif param == 15:
            value = (b"6DERC" if unit.erc else b"6DFOB").ljust(10)
        elif param == 16:
            value = bytes([self.error_code, self.expanded_error & 0x0F])
        elif param == 19:
            value = b"\x00"  # normal addressing
        elif param == 21:
            value = bytes([unit.address])
        elif param == 22:
            value = bytes(unit.hemisphere)
        elif param == 35:
            value = bytes([int(self.group_mode)])
        elif param == 36:
            value = bytes(self._unit_status(a) for a in range(1, 15))
        elif param == 50:
            value = bytes([self.configured_units, 0, 0, 0, 0])
        else:
            value = unit.params.get(param, b"")
        return value.ljust(length, b"\x00")[:length]

    def _unit_status(self, address: int) -> int:
        if address > self.units:
            return 0
        unit = self._units[address - 1]
        bits = 0x80
        if self.running and address <= self.configured_units:
            bits |= 0x40
        if unit.receiver:
            bits |= 0x20
        if unit.erc:
            bits |= 0x10 | 0x01
        elif address == 1 and not self.ert:
            bits |= 0x01  # the master drives the transmitter
        return bits


class FlockSimulator:
    """Entry point ``flock`` of ``mocapd.simulators``: a ``FlockDevice`` on a pty.

    ``birds`` defaults to the source's sensor count (1 without a source); ``faults``
    (a ``FaultInjector``) and ``tap`` go to the ``PtySerialServer``.
    """

    def __init__(self, birds: int | None = None, *, ert: bool = False, baudrate: int = 115200,
                 rate_hz: float = 103.3, source: SensorSource | None = None,
                 autoconfig_s: float = 0.3, faults: Any = None, tap: Any = None,
                 link_dir: str | None = None) -> None:
        self.device = FlockDevice(source, birds=birds, ert=ert, baudrate=baudrate,
                                  rate_hz=rate_hz, autoconfig_s=autoconfig_s)
        self._server_options = {"faults": faults, "tap": tap, "link_dir": link_dir}
        self.server: Any = None

    @staticmethod
    def add_arguments(parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--birds", type=int, default=None,
                            help="receivers (default: one per sensor of the source, i.e. "
                                 "of --motion's placement; 1 for the still pose)")
        parser.add_argument("--ert", action="store_true",
                            help="an extended range transmitter at FBB address 1")
        parser.add_argument("--baudrate", type=int, default=115200,
                            help="line rate of the DIP switches (default 115200)")
        parser.add_argument("--rate", type=float, default=103.3,
                            help="measurement rate in Hz (default 103.3)")

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> FlockSimulator:
        return cls(birds=args.birds, ert=args.ert, baudrate=args.baudrate, rate_hz=args.rate)

    @property
    def path(self) -> str:
        if self.server is None:
            raise RuntimeError("simulator not started")
        return str(self.server.path)

    def start(self) -> FlockSimulator:
        from mocapd.simulators.pty_server import PtySerialServer

        self.server = PtySerialServer(self.device, **self._server_options).start()
        return self

    def stop(self) -> None:
        if self.server is not None:
            self.server.stop()
            self.server = None

    def connection_info(self) -> str:
        return f"serial port: {self.path}"


def stream_splice(data: bytes) -> int:
    """How many of a recorded group-mode stream's bytes make whole frames (a looped
    replay repeats just those): records begin with the phasing bit set (the only bytes
    that have it) and end with the bird's address; a frame ends with the record of the
    highest address the stream holds (``docs/devices/flock.md#flock-group-mode``).
    0 when the bytes hold no whole frame."""
    starts = [i for i, b in enumerate(data) if b & 0x80]
    if len(starts) < 2:
        return 0
    ends = starts[1:] + [len(data)]
    addresses = [data[end - 1] for end in ends]
    last = max(addresses[:-1]) if len(addresses) > 1 else addresses[0]
    cut = 0
    for end, address in zip(ends[:-1], addresses[:-1], strict=True):
        if address == last:
            cut = end
    return cut

