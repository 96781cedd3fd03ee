"""A simulated Polhemus LIBERTY / PATRIOT / LATUS on a serial port (RS-232 model).

Commands (docs/devices/liberty.md#liberty-commands; letters case-insensitive, lines end
with CR):

- ``P`` as the first character of a line acts at once (no CR needed): while
  continuous it stops the output (VRPN's "polled mode"), otherwise it sends one frame;
- ``C`` continuous output; ``F0`` / ``F1`` ASCII / binary; ``U0`` / ``U1`` inches / cm;
  ``O<st|*>,items`` output list; ``H<st|*>,x,y,z`` hemisphere; ``X...`` / ``Y...``
  filters (stored); ``Q0`` zeroes the timestamp and frame counter; ``^V`` (0x16) who am
  I; ``^Y`` (0x19) re-initialise: silent for ``reset_delay_s``, then power-up state.
- anything else gets an error reply (binary: a header with error code 1, "invalid
  command", and no payload; ASCII: a text line). Reply formats other than the binary
  P&O record are not documented in the sources and are this simulator's choice.

Timing: one frame of all active stations every ``1 / rate_hz`` s (240 Hz, or 120); the
frame counter counts every measured frame, also those skipped because the UART was
still sending the previous one, so on a slow link (12 sensors on 115200 baud, 3.4) the
host sees the link's rate and gaps in the frame count.

Power-up state: ASCII, inches, ``O*,2,4,1``, not continuous, stations 1..N active where
N receivers are plugged in.
"""

from __future__ import annotations

import argparse
import logging
import struct
from typing import Any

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

PREAMBLES = {"liberty": b"LY", "patriot": b"PA", "latus": b"LU"}
MAX_STATIONS = {"liberty": 16, "patriot": 2, "latus": 12}
DEFAULT_STATIONS = {"liberty": 8, "patriot": 2, "latus": 12}
WHOAMI_LENGTH = {"liberty": 195, "patriot": 195, "latus": 288}
#: the simulator's own copy of the item sizes (PDI PDImdat.h): item -> bytes
_ITEM_SIZES = {0: 1, 1: 2, 2: 12, 3: 12, 4: 12, 5: 12, 7: 16, 8: 4, 9: 4, 10: 4, 11: 4, 12: 4}
_CTRL_V = 0x16
ERROR_INVALID_COMMAND = 1
ERROR_INVALID_PARAMETER = 3


class LibertyDevice(SimulatedSerialDevice):
    """The tracker's behaviour at its serial connector (no I/O, no clock of its own).

    Args:
        source: where the sensors are (default: a still pose per station).
        stations: sensors plugged in (1..16 Liberty, 2 Patriot, 12 Latus; default the
            source's sensor count, else 8 / 2 / 12).
        model: ``"liberty"``, ``"patriot"`` or ``"latus"`` (preamble, limits).
        baudrate: the line rate.
        rate_hz: frames per second (240 or 120).
        reset_delay_s: how long ``^Y`` keeps the device silent.
    """

    def __init__(self, source: SensorSource | None = None, *, stations: int | None = None,
                 model: str = "liberty", baudrate: int = 115200, rate_hz: float = 240.0,
                 reset_delay_s: float = 10.0) -> None:
        if model not in PREAMBLES:
            raise ValueError(f"model must be one of {sorted(PREAMBLES)}")
        if stations is None:
            stations = source.sensor_count if source is not None else DEFAULT_STATIONS[model]
        if not 1 <= stations <= MAX_STATIONS[model]:
            raise ValueError(f"a {model} has 1..{MAX_STATIONS[model]} stations")
        require_positive(baudrate=baudrate, rate_hz=rate_hz)
        require_non_negative(reset_delay_s=reset_delay_s)
        self.source = source_for(source, stations)
        self.model = model
        self.preamble = PREAMBLES[model]
        self.plugged = stations
        self.baudrate = int(baudrate)
        self.rate_hz = float(rate_hz)
        self.reset_delay_s = float(reset_delay_s)
        self.commands_seen: list[bytes] = []
        self.errors_sent = 0
        self.frames_sent = 0
        #: measurements not sent because the UART was busy, and those measured while the
        #: server's thread was away for more than a second
        self.frames_skipped = 0
        self.frames_missed = 0
        self._t0: float | None = None
        self._power_up(None)

    # -- state ------------------------------------------------------------------------

    def _power_up(self, now: float | None) -> None:
        self.binary = False
        self.metric = False
        self.continuous = False
        self.output_list = {st: POWER_UP_LIST for st in range(1, 17)}
        self.hemisphere = {st: (1.0, 0.0, 0.0) for st in range(1, 17)}
        self.filters: dict[str, bytes] = {}
        self._line = bytearray()
        self._out = bytearray()
        self._next_frame: float | None = None
        self._busy_until = -1.0 if now is None else now + self.reset_delay_s
        # timestamp / frame counter origin: power-up (first contact), end of ^Y, or Q0
        self._zero: float | None = None if now is None else self._busy_until
        self._frame_number = 0  # frames measured since the origin (skipped ones too)

    def _clock(self, now: float) -> float:
        if self._t0 is None:
            self._t0 = now
        if self._zero is None:
            self._zero = now
        return now - self._t0

    # -- SimulatedSerialDevice --------------------------------------------------------

    def receive(self, data: bytes, now: float) -> None:
        self._clock(now)
        if now < self._busy_until:
            return
        for byte in data:
            if not self._line and byte in (ord("P"), ord("p")):
                self.commands_seen.append(b"P")
                self._single(now)
            elif byte == CR:
                line = bytes(self._line)
                self._line.clear()
                if line:
                    self.commands_seen.append(line + b"\r")
                    self._command(line, now)
                    if now < self._busy_until:
                        return
            else:
                self._line.append(byte)

    def transmit(self, now: float, tx_backlog: int) -> bytes:
        out = bytes(self._out)
        self._out.clear()
        if now < self._busy_until or not self.continuous or self._next_frame is None:
            return out
        period = 1.0 / self.rate_hz
        if now - self._next_frame > 1.0:
            # The server was away (a stalled thread): no backlog is replayed, but the
            # tracker measured on meanwhile, so its frame counter runs on with the
            # timestamp, as over frames the UART had no room for
            missed = int((now - self._next_frame) / period)
            self._next_frame += missed * period
            self._frame_number = (self._frame_number + missed) & 0xFFFFFFFF
            self.frames_missed += missed
        busy = tx_backlog > 0 or bool(out)
        pieces = [out]
        while self._next_frame <= now:
            t = self._next_frame
            self._next_frame += period
            self._frame_number = (self._frame_number + 1) & 0xFFFFFFFF
            if busy:
                self.frames_skipped += 1
                continue
            pieces.append(self._frame(t, b"C"))
            busy = True
        return b"".join(pieces)

    def next_deadline(self, now: float) -> float | None:
        if self._out:
            return now
        if now < self._busy_until:
            return None
        if self.continuous and self._next_frame is not None:
            return self._next_frame
        return None

    def reset(self, now: float) -> None:
        self._power_up(now)

    # -- commands ---------------------------------------------------------------------

    def _single(self, now: float) -> None:
        if self.continuous:
            self.continuous = False
        else:
            self._frame_number = self._frames_since_zero(now)
            self._out += self._frame(now, b"P")

    def _frames_since_zero(self, now: float) -> int:
        # the tracker measures all the time; output only samples its frames
        zero = self._zero if self._zero is not None else now
        return int(max(0.0, now - zero) * self.rate_hz + 1e-6) & 0xFFFFFFFF

    def _command(self, line: bytes, now: float) -> None:
        head = line[:1]
        letter = head.upper()
        args = line[1:].decode("ascii", "replace").strip()
        if head[0] == CTRL_Y:
            log.info("liberty sim: ^Y, re-initialising for %.1f s", self.reset_delay_s)
            self._power_up(now)
            return
        if head[0] == _CTRL_V:
            self._out += self._whoami()
            return
        try:
            if letter == b"C" and not args:
                if not self.continuous:
                    self.continuous = True
                    self._frame_number = self._frames_since_zero(now)
                    self._next_frame = now + 1.0 / self.rate_hz
            elif letter == b"F" and args in ("0", "1"):
                self.binary = args == "1"
            elif letter == b"U" and args in ("0", "1"):
                self.metric = args == "1"
            elif letter == b"O":
                stations, *items_text = args.split(",")
                items = tuple(int(i) for i in items_text)
                if not items or any(i not in _ITEM_SIZES for i in items):
                    raise ValueError("unsupported item")
                for st in self._stations(stations):
                    self.output_list[st] = items
            elif letter == b"H":
                stations, *vec = args.split(",")
                hemisphere = tuple(float(v) for v in vec)
                if len(hemisphere) != 3:
                    raise ValueError("hemisphere needs 3 numbers")
                for st in self._stations(stations):
                    self.hemisphere[st] = hemisphere
            elif letter in (b"X", b"Y"):
                self.filters[letter.decode()] = args.encode()
            elif letter == b"Q":
                self._zero = now
                self._frame_number = 0
            else:
                self._error(line, ERROR_INVALID_COMMAND)
        except (ValueError, IndexError):
            self._error(line, ERROR_INVALID_PARAMETER)

    def _stations(self, text: str) -> list[int]:
        if text.strip() == "*":
            return list(range(1, 17))
        station = int(text)
        if not 1 <= station <= MAX_STATIONS[self.model]:
            raise ValueError("station out of range")
        return [station]

    # -- encoding ---------------------------------------------------------------------

    def _header(self, station: int, command: int, error: int, size: int) -> bytes:
        return self.preamble + struct.pack("<BBBBH", station, command, error, 0, size)

    def _error(self, line: bytes, code: int) -> None:
        self.errors_sent += 1
        if self.binary:
            self._out += self._header(0, line[0], code, 0)
        else:
            self._out += b"0 " + line[:1] + f" error {code}\r\n".encode()

    def _whoami(self) -> bytes:
        text = (f"0  {self.model.upper()} (mocapd simulator)\r\n"
                f"Serial number: SIM-0001\r\nStations: {self.plugged}\r\n"
                f"Frame rate: {self.rate_hz:g} Hz\r\n")
        length = WHOAMI_LENGTH[self.model]
        body = text.encode("ascii")[:length - 2].ljust(length - 2, b" ") + b"\r\n"
        if self.binary:
            return self._header(0, _CTRL_V, 0, len(body)) + body
        return body

    def _frame(self, t: float, command: bytes) -> bytes:
        sample = self.source.sample(self._clock(t))
        elapsed = max(0.0, t - (self._zero if self._zero is not None else t))
        timestamp = int(elapsed * 1000.0) & 0xFFFFFFFF
        frame_count = self._frame_number
        scale = 1.0 / (CM_M if self.metric else INCH_M)
        out = []
        for st in range(1, self.plugged + 1):
            values = {
                "position": sample.position[st - 1] * scale,
                "quaternion": sample.orientation[st - 1],
                "timestamp": timestamp,
                "frame_count": frame_count,
                "error": 0 if sample.valid[st - 1] else ord("u"),  # 'u': out of map
            }
            if self.binary:
                out.append(self.encode_record(self.preamble, st, command[0], values,
                                              self.output_list[st]))
            else:
                out.append(self._ascii_record(st, command, values))
        self.frames_sent += 1
        return b"".join(out)

    @staticmethod
    def encode_record(preamble: bytes, station: int, command: int, values: dict[str, Any],
                      items: tuple[int, ...]) -> bytes:
        """One binary P&O record: 8-byte header (size = bytes after it), then ``items``.

        ``values``: ``position`` (device units), ``quaternion`` (w, x, y, z),
        ``timestamp`` (ms), ``frame_count``, optional ``error``, ``distortion``,
        ``stylus``, ``external_sync``.
        """
        euler = quat_to_polhemus_euler_deg(values["quaternion"])
        parts = []
        for item in items:
            if item == 0:
                parts.append(b" ")
            elif item == 1:
                parts.append(b"\r\n")
            elif item in (2, 3):
                parts.append(struct.pack("<3f", *values["position"]))
            elif item in (4, 5):
                parts.append(struct.pack("<3f", *euler))
            elif item == 7:
                parts.append(struct.pack("<4f", *values["quaternion"]))
            elif item == 8:
                parts.append(struct.pack("<I", values["timestamp"]))
            elif item == 9:
                parts.append(struct.pack("<I", values["frame_count"]))
            elif item == 10:
                parts.append(struct.pack("<I", values.get("stylus", 0)))
            elif item == 11:
                parts.append(struct.pack("<i", values.get("distortion", 0)))
            elif item == 12:
                parts.append(struct.pack("<I", values.get("external_sync", 0)))
        payload = b"".join(parts)
        header = preamble + struct.pack("<BBBBH", station, command, values.get("error", 0), 0,
                                        len(payload))
        return header + payload

    def _ascii_record(self, station: int, command: bytes, values: dict[str, Any]) -> bytes:
        # ASCII P&O layout is not in the sources; mocapd decodes binary only.
        numbers: list[float] = []
        for item in self.output_list[station]:
            if item in (2, 3):
                numbers.extend(values["position"])
            elif item in (4, 5):
                numbers.extend(quat_to_polhemus_euler_deg(values["quaternion"]))
            elif item == 7:
                numbers.extend(values["quaternion"])
        text = f"{station:2d}{command.decode()} " + "".join(f"{v:9.3f}" for v in numbers)
        return text.encode("ascii") + b"\r\n"

    @staticmethod
    def record_size(items: tuple[int, ...]) -> int:
        return 8 + sum(_ITEM_SIZES[i] for i in items)


class LibertySimulator(PtySimulator):
    """A simulated LIBERTY / PATRIOT / LATUS on a pseudo-terminal (entry point ``liberty``)."""

    def __init__(self, source: SensorSource | None = None, *, stations: int | None = None,
                 model: str = "liberty", baudrate: int = 115200, rate_hz: float = 240.0,
                 reset_delay_s: float = 10.0, faults: Any = None, tap: Any = None) -> None:
        self.device = LibertyDevice(source, stations=stations, model=model, baudrate=baudrate,
                                    rate_hz=rate_hz, reset_delay_s=reset_delay_s)
        super().__init__(faults, tap)

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--stations", type=int, default=None,
                            help="sensors plugged in (Liberty 1..16, default 8; Patriot 1..2, "
                                 "default 2; Latus 1..12, default 12)")
        # dest differs from "model": ``mocapd sim`` keeps the simulator's name there
        parser.add_argument("--model", dest="tracker_model", choices=sorted(PREAMBLES),
                            default="liberty", help="which tracker to be (preamble LY / PA / LU)")
        parser.add_argument("--baud", type=int, default=115200, help="line rate (default 115200)")
        parser.add_argument("--rate-hz", type=float, default=240.0, choices=(120.0, 240.0),
                            help="frames per second (default 240)")
        parser.add_argument("--reset-delay", type=float, default=10.0,
                            help="seconds the device stays silent after ^Y (default 10)")
        add_wire_fault_arguments(parser)

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> LibertySimulator:
        return cls(stations=args.stations, model=args.tracker_model, baudrate=args.baud,
                   rate_hz=args.rate_hz, reset_delay_s=args.reset_delay,
                   faults=wire_faults_from_args(args))

    def link_name(self) -> str:
        return f"tty{self.device.model.upper()}"

    def connection_info(self) -> str:
        return (f"serial port: {self.path} ({self.device.baudrate} baud, "
                f"{self.device.model.upper()}, {self.device.plugged} stations, "
                f"{self.device.rate_hz:g} Hz)")
