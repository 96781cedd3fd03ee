"""A simulated Polhemus FASTRAK: its command set, record formats and timing, on a pty.

The device answers the commands hosts send (docs/devices/fastrak.md#fastrak-commands,
docs/devices/fastrak.md#fastrak-handshake) and
encodes records on its own (it never uses the driver's decoder):

- one-character commands act at once: ``c`` / ``C`` stop / start continuous output,
  ``P`` one record per active station, ``f`` / ``F`` binary / ASCII, ``U`` / ``u``
  inches / centimetres, ``S`` the 55-byte status record, ``W`` factory defaults,
  ``^Y`` (0x19) re-initialise: silent for ``reset_delay_s``, then power-up state;
- parameter commands end with CR: ``O<st>,items`` output list, ``H<st>,x,y,z``
  hemisphere, ``x`` / ``v`` filters, ``l<st>,0|1`` station off / on; others are
  swallowed up to their CR (the real device has many more);
- measurement: a 120 Hz system cycle shared round-robin by the active stations (1
  station 120 Hz, 4 stations 30 Hz each). docs/devices/fastrak.md#fastrak-update-rate
  marks the division rule as
  an inference; this is the behaviour chosen. A cycle whose record would find the UART
  still busy is skipped, as the manual says the tracker discards solutions it cannot
  send.

Power-up state: ASCII, inches, output list ``2,4,1`` on every station, not continuous,
stations 1..N active where N is the number of receivers plugged in (the source's
sensor count, capped by ``stations``).
"""

from __future__ import annotations

import argparse
import logging
import struct
from typing import Any

import numpy as np

from mocapd.simulators.base import (
    SimulatedSerialDevice,
    require_non_negative,
    require_positive,
)
from mocapd.simulators.polhemus_common import (
    CM_M,
    CR,
    CTRL_Y,
    INCH_M,
    POWER_UP_LIST,
    PtySimulator,
    add_wire_fault_arguments,
    quat_to_polhemus_euler_deg,
    source_for,
    wire_faults_from_args,
)
from mocapd.simulators.source import SensorSource

log = logging.getLogger(__name__)

#: item -> (binary bytes, ASCII bytes); the simulator's own copy of FT-man p64.
_ITEM_SIZES = {0: (1, 1), 1: (2, 2), 2: (12, 21), 4: (12, 21), 11: (16, 28)}
_PARAMETER_COMMANDS = frozenset(b"OHxvleARBbGNroyIQVDJ#@")
_STATUS_LENGTH = 55


class FastrakDevice(SimulatedSerialDevice):
    """The FASTRAK's behaviour at its RS-232 connector (no I/O, no clock of its own).

    Args:
        source: where the receivers are (default: a still pose per station).
        stations: receivers plugged in (1..4); active at power-up.
        baudrate: the line rate (back-panel switches).
        reset_delay_s: how long ``^Y`` keeps the device silent (a real one: about 10 s).
        cycle_hz: system measurement cycle.
    """

    def __init__(self, source: SensorSource | None = None, *, stations: int = 4,
                 baudrate: int = 115200, reset_delay_s: float = 10.0,
                 cycle_hz: float = 120.0) -> None:
        if not 1 <= stations <= 4:
            raise ValueError("a FASTRAK has 1..4 stations")
        require_positive(baudrate=baudrate, cycle_hz=cycle_hz)
        require_non_negative(reset_delay_s=reset_delay_s)
        self.source = source_for(source, stations)
        self.plugged = stations
        self.baudrate = int(baudrate)
        self.reset_delay_s = float(reset_delay_s)
        self.cycle_s = 1.0 / float(cycle_hz)
        self.commands_seen: list[bytes] = []
        self.unknown_commands = 0
        self.records_sent = 0
        self.cycles_skipped = 0
        self._t0: float | None = None
        self._power_up(None)

    # -- state ------------------------------------------------------------------------

    def _power_up(self, now: float | None) -> None:
        self.binary = False
        self.metric = False
        self.continuous = False
        self.output_lists = {st: POWER_UP_LIST for st in range(1, 5)}
        self.active = {st: st <= self.plugged for st in range(1, 5)}
        self.hemispheres = {st: (1.0, 0.0, 0.0) for st in range(1, 5)}
        self.filters: dict[str, bytes] = {}
        self._line: bytearray | None = None
        self._out = bytearray()
        self._rr = 0
        self._next_cycle: float | None = None
        self._busy_until = -1.0 if now is None else now + self.reset_delay_s

    def _active_stations(self) -> list[int]:
        return [st for st in range(1, 5) if self.active[st]]

    def _clock(self, now: float) -> float:
        if self._t0 is None:
            self._t0 = now
        return now - self._t0

    # -- SimulatedSerialDevice --------------------------------------------------------

    def receive(self, data: bytes, now: float) -> None:
        self._clock(now)
        if now < self._busy_until:
            return  # re-initialising: the UART input is ignored
        for byte in data:
            if self._line is not None:
                if byte == CR:
                    self._parameter_command(bytes(self._line), now)
                    self._line = None
                else:
                    self._line.append(byte)
                continue
            if byte in _PARAMETER_COMMANDS:
                self._line = bytearray([byte])
            else:
                self._single_command(byte, now)
                if now < self._busy_until:
                    return

    def transmit(self, now: float, tx_backlog: int) -> bytes:
        out = bytes(self._out)
        self._out.clear()
        if now < self._busy_until or not self.continuous or self._next_cycle is None:
            return out
        if now - self._next_cycle > 1.0:  # the server was away: do not replay a backlog
            self._next_cycle = now
        busy = tx_backlog > 0 or bool(out)
        pieces = [out]
        stations = self._active_stations()
        while self._next_cycle <= now:
            t = self._next_cycle
            self._next_cycle += self.cycle_s
            if not stations:
                continue
            station = stations[self._rr % len(stations)]
            self._rr += 1
            if busy:
                self.cycles_skipped += 1
                continue
            pieces.append(self._records([station], t))
            busy = True
        return b"".join(pieces)

    def next_deadline(self, now: float) -> float | None:
        if self._out:
            return now
        if now < self._busy_until:
            return self._busy_until if self.continuous else None
        if self.continuous and self._next_cycle is not None:
            return self._next_cycle
        return None

    def reset(self, now: float) -> None:
        """Power cycle: back to power-up state after ``reset_delay_s``."""
        self._power_up(now)

    # -- commands ---------------------------------------------------------------------

    def _single_command(self, byte: int, now: float) -> None:
        self.commands_seen.append(bytes([byte]))
        if byte == ord("c"):
            self.continuous = False
        elif byte == ord("C"):
            if not self.continuous:
                self.continuous = True
                self._next_cycle = now + self.cycle_s
        elif byte == ord("P"):
            if not self.continuous:
                self._out += self._records(self._active_stations(), now)
        elif byte == ord("f"):
            self.binary = True
        elif byte == ord("F"):
            self.binary = False
        elif byte == ord("U"):
            self.metric = False
        elif byte == ord("u"):
            self.metric = True
        elif byte == ord("S"):
            self._out += self.status_record()
        elif byte == ord("W"):
            self._power_up(None)
        elif byte == CTRL_Y:
            log.info("fastrak sim: ^Y, re-initialising for %.1f s", self.reset_delay_s)
            self._power_up(now)
        elif byte in (CR, 0x0A, 0x0B, 0x11, 0x13):
            pass  # CR/LF between commands, ^K save, XON/XOFF: nothing to answer
        else:
            self.unknown_commands += 1

    def _parameter_command(self, line: bytes, now: float) -> None:
        self.commands_seen.append(line + b"\r")
        letter, args = chr(line[0]), line[1:].decode("ascii", "replace")
        fields = args.split(",")
        try:
            if letter == "O":
                station = int(fields[0])
                items = tuple(int(f) for f in fields[1:])
                if station in self.output_lists and items and all(i in _ITEM_SIZES for i in items):
                    self.output_lists[station] = items
                else:
                    self.unknown_commands += 1
            elif letter == "H":
                station = int(fields[0])
                self.hemispheres[station] = tuple(float(f) for f in fields[1:4])
            elif letter in "xv":
                self.filters[letter] = args.encode()
            elif letter == "l":
                station, on = int(fields[0]), int(fields[1])
                if 1 <= station <= self.plugged:
                    self.active[station] = bool(on)
        except (ValueError, IndexError, KeyError):
            self.unknown_commands += 1

    # -- encoding ---------------------------------------------------------------------

    def status_flags(self) -> int:
        """The 3-hex-digit flags of ``S``: bit0 binary, bit1 cm, bit2 compensation,
        bit3 continuous, upper bits as the manual's example ``3F5``."""
        return 0x3F0 | int(self.binary) | (int(self.metric) << 1) | 0x4 \
            | (int(self.continuous) << 3)

    def status_record(self) -> bytes:
        """``'2' '1' 'S'``, flags (3 hex), BIT errors (3 blanks = none), ID tag ``F3``,
        station map (4 chars), firmware version (6), system ID (32), CR LF: 55 bytes."""
        station_map = "".join("1" if self.active[st] else "0" for st in range(1, 5))
        text = (f"21S{self.status_flags():03X}   F3{station_map}{'  4.00':6s}"
                f"{'mocapd simulated FASTRAK':32s}\r\n")
        record = text.encode("ascii")
        assert len(record) == _STATUS_LENGTH
        return record

    def _records(self, stations: list[int], t: float) -> bytes:
        sample = self.source.sample(self._clock(t))
        scale = 1.0 / (CM_M if self.metric else INCH_M)
        out = []
        for st in stations:
            pos = sample.position[st - 1] * scale
            quat = sample.orientation[st - 1]
            status = b" " if sample.valid[st - 1] else b"x"  # 'x': receiver out of motion box
            out.append(self.encode_record(st, status, pos, quat, self.output_lists[st],
                                          self.binary))
            self.records_sent += 1
        return b"".join(out)

    @staticmethod
    def encode_record(station: int, status: bytes, position_units: np.ndarray,
                      quaternion: np.ndarray, items: tuple[int, ...], binary: bool) -> bytes:
        """One P&O record: ``'0'``, station digit, status char, then ``items``."""
        parts = [b"0", str(station).encode(), status]
        euler = quat_to_polhemus_euler_deg(quaternion)
        for item in items:
            if item == 0:
                parts.append(b" ")
            elif item == 1:
                parts.append(b"\r\n")
            elif item in (2, 4, 11):
                values = {2: position_units, 4: euler, 11: quaternion}[item]
                if binary:
                    parts.append(struct.pack(f"<{len(values)}f", *values))
                else:
                    fmt = "%7.4f" if item == 11 else "%7.2f"
                    limit = 9.9999 if item == 11 else 999.99
                    rounded = np.round(np.clip(values, -limit, limit), 4 if item == 11 else 2)
                    # + 0.0 turns -0.0 into 0.0: the tracker prints "   0.00", not "-0.00"
                    parts.append("".join(fmt % v for v in rounded + 0.0).encode("ascii"))
        return b"".join(parts)

    @staticmethod
    def record_size(items: tuple[int, ...], binary: bool) -> int:
        return 3 + sum(_ITEM_SIZES[i][0 if binary else 1] for i in items)


class FastrakSimulator(PtySimulator):
    """A simulated FASTRAK on a pseudo-terminal (entry point ``fastrak``)."""

    def __init__(self, source: SensorSource | None = None, *, stations: int = 4,
                 baudrate: int = 115200, reset_delay_s: float = 10.0,
                 cycle_hz: float = 120.0, faults: Any = None, tap: Any = None) -> None:
        self.device = FastrakDevice(source, stations=stations, baudrate=baudrate,
                                    reset_delay_s=reset_delay_s, cycle_hz=cycle_hz)
        super().__init__(faults, tap)

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--stations", type=int, default=4, choices=range(1, 5),
                            help="receivers plugged in (default 4)")
        parser.add_argument("--baud", type=int, default=115200, help="line rate (default 115200)")
        parser.add_argument("--reset-delay", type=float, default=10.0,
                            help="seconds the device stays silent after ^Y (default 10)")
        parser.add_argument("--cycle-hz", type=float, default=120.0,
                            help="system measurement cycle (default 120)")
        add_wire_fault_arguments(parser)

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> FastrakSimulator:
        return cls(stations=args.stations, baudrate=args.baud,
                   reset_delay_s=args.reset_delay, cycle_hz=args.cycle_hz,
                   faults=wire_faults_from_args(args))

    def link_name(self) -> str:
        return "ttyFASTRAK"

    def connection_info(self) -> str:
        return f"serial port: {self.path} ({self.device.baudrate} baud, FASTRAK, " \
               f"{self.device.plugged} stations)"
