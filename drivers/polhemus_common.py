"""What the FASTRAK and LIBERTY drivers share: serial waits, settings checks, the reset
sequence's send-and-listen steps, and the stream decoders' resynchronisation.

The two trackers speak different command sets (protocols.md 2 and 3); only the parts
whose logic is the same for both live here.
"""

from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Iterable, Mapping
from typing import Any, ClassVar

from mocapd.drivers.device_driver import DeviceDriver, DeviceError
from mocapd.drivers.frame import SensorFrame
from mocapd.drivers.polhemus_items import (
    CM_M,
    INCH_M,
    Item,
    PlausibilityCheck,
    StationFrameAssembler,
    parse_item_list,
)
from mocapd.drivers.transports.protocols import ByteLink
from mocapd.faults import FaultCounter

CTRL_Y = b"\x19"
#: Serial link keys that may sit beside the driver's settings (a capture header's
#: settings, a config table): ignored here, they belong to the link.
LINK_KEYS = frozenset({"port", "baudrate", "bytesize", "parity", "stopbits", "xonxoff",
                       "rtscts", "exclusive", "write_timeout"})
_READ_CHUNK = 4096


# -- waiting on a link -------------------------------------------------------------------

def drain_for(link: ByteLink, seconds: float) -> bytes:
    """Read (and return) whatever arrives during ``seconds``: a wait that keeps the port
    empty and ends early when the link is cancelled (``LinkClosed``)."""
    got = bytearray()
    end = time.monotonic() + max(0.0, seconds)
    while True:
        left = end - time.monotonic()
        if left <= 0:
            return bytes(got)
        got += link.read(_READ_CHUNK, left)


def wait_for_quiet(link: ByteLink, quiet: float, longest: float) -> bytes:
    """Discard input until the line stayed silent for ``quiet`` s; returns what was
    discarded. Raises ``DeviceError`` if it never goes quiet within ``longest`` s (a
    device that cannot be stopped)."""
    got = bytearray()
    end = time.monotonic() + longest
    while True:
        chunk = drain_for(link, quiet)
        if not chunk:
            return bytes(got)
        got += chunk
        if time.monotonic() > end:
            raise DeviceError(f"{len(got)} bytes in {longest:g} s after the stop command: "
                              f"the device keeps sending ({bytes(got[:24])!r})")


def read_reply(link: ByteLink, *, timeout: float, terminator: bytes | None = None,
               max_len: int = 4096, quiet: float | None = None) -> bytes:
    """Bytes of one reply: until ``terminator`` appears, ``max_len`` bytes came, the line
    stayed quiet for ``quiet`` s after the first byte, or ``timeout`` passed."""
    got = bytearray()
    end = time.monotonic() + timeout
    while len(got) < max_len:
        left = end - time.monotonic()
        if left <= 0:
            break
        wait = left if quiet is None or not got else min(left, quiet)
        data = link.read(max_len - len(got), wait)
        if not data:
            if got and quiet is not None:
                break
            continue
        got += data
        if terminator is not None and terminator in got:
            break
    return bytes(got)


# -- settings ----------------------------------------------------------------------------

def check_numbers(text: str, count: int, what: str) -> None:
    """Raise ValueError unless ``text`` is ``count`` comma-separated numbers."""
    parts = text.split(",")
    try:
        [float(p) for p in parts]
    except ValueError as exc:
        raise ValueError(f"{what} {text!r}: expected {count} comma-separated numbers") from exc
    if len(parts) != count:
        raise ValueError(f"{what} {text!r}: expected {count} comma-separated numbers")


def known_settings(model: str, fields: Iterable[str],
                   settings: Mapping[str, Any]) -> dict[str, Any]:
    """The driver's own keys of ``settings``; ``ValueError`` naming any key that is
    neither the driver's (``fields``) nor a serial link's (``LINK_KEYS``)."""
    known = set(fields)
    unknown = sorted(set(settings) - known - LINK_KEYS)
    if unknown:
        raise ValueError(f"unknown {model} settings: {', '.join(unknown)}")
    return {k: v for k, v in settings.items() if k in known}


def check_units(units: str) -> str:
    """``"in"`` or ``"cm"``, else ``ValueError``."""
    if units not in ("in", "cm"):
        raise ValueError(f"units must be 'in' or 'cm', not {units!r}")
    return units


def vector_setting(s: Mapping[str, Any], key: str, default: str, count: int) -> str:
    """Setting ``key`` as text: empty, or ``count`` comma-separated numbers."""
    text = str(s.get(key, default))
    if text:
        check_numbers(text, count, key)
    return text


def nonnegative_numbers(s: Mapping[str, Any], defaults: Any,
                        keys: Iterable[str]) -> dict[str, float]:
    """``keys`` of ``s`` (else ``defaults``' attribute) as floats >= 0; ``max_range``, when
    among them, must be positive."""
    numbers = {}
    for key in keys:
        value = float(s.get(key, getattr(defaults, key)))
        if value < 0:
            raise ValueError(f"{key} must be >= 0, not {value}")
        numbers[key] = value
    if numbers.get("max_range", 1.0) <= 0:
        raise ValueError("max_range must be positive")
    return numbers


def add_reset_timing_arguments(group: argparse._ArgumentGroup, defaults: Any) -> None:
    """``--char-gap`` and ``--reset-wait`` (settings ``char_gap``, ``reset_wait``)."""
    group.add_argument("--char-gap", type=float, default=defaults.char_gap,
                       help=f"seconds between reset characters (default {defaults.char_gap:g})")
    group.add_argument("--reset-wait", type=float, default=defaults.reset_wait,
                       help=f"seconds to wait after ^Y (default {defaults.reset_wait:g})")


def add_plausibility_arguments(group: argparse._ArgumentGroup, defaults: Any) -> None:
    """``--max-range``, ``--max-speed``, ``--max-turn-rate`` (settings ``max_*``)."""
    group.add_argument("--max-range", type=float, default=defaults.max_range,
                       help="reject positions beyond this many metres (default 5)")
    group.add_argument("--max-speed", type=float, default=defaults.max_speed,
                       help="reject jumps faster than this many m/s (0 = off)")
    group.add_argument("--max-turn-rate", type=float, default=defaults.max_turn_rate,
                       help="reject turns faster than this many rad/s (0 = off)")


# -- the driver --------------------------------------------------------------------------

class PolhemusDriver(DeviceDriver):
    """Steps both Polhemus handshakes take, and streaming reads.

    A subclass sets ``config`` (with ``char_gap``, ``reset_wait``, ``silence``,
    ``command_gap``, ``filter_gap``, ``filter``, ``stations``), ``attempt`` and
    ``_decoder``, names the commands that start and stop the stream
    (``stream_commands``, each written on its own; ``stop_command``) and defines
    ``reset_characters(attempt)`` and ``new_decoder()``.
    """

    stream_commands: ClassVar[tuple[bytes, ...]]
    stop_command: ClassVar[bytes]

    #: where ``reset_wait`` is spent: right after ``^Y`` (FASTRAK), or after the whole
    #: reset sequence when it contained ``^Y`` (LIBERTY, as VRPN)
    reset_wait_after_sequence: ClassVar[bool] = False
    read_chunk: ClassVar[int] = _READ_CHUNK

    config: Any
    attempt: int
    _decoder: Any

    def reset_characters(self, attempt: int) -> list[bytes]:
        """The characters attempt ``attempt`` sends, in order."""
        raise NotImplementedError

    def new_decoder(self) -> Any:
        """A stream decoder for the configured layout, counting into ``faults``."""
        raise NotImplementedError

    @property
    def sensor_count(self) -> int:
        return self.config.stations

    @property
    def _log(self) -> logging.Logger:
        return logging.getLogger(type(self).__module__)

    def send_reset(self, link: ByteLink) -> None:
        """Next reset attempt: its characters ``char_gap`` s apart (plus ``reset_wait``
        for ``^Y``), then flush and listen until the line has been quiet ``silence`` s."""
        cfg = self.config
        self.attempt += 1
        chars = self.reset_characters(self.attempt)
        self._log.info("%s: reset attempt %d: %r", self.name, self.attempt, b"".join(chars))
        for char in chars:
            link.write(char)
            drain_for(link, cfg.char_gap)
            if char == CTRL_Y and not self.reset_wait_after_sequence:
                drain_for(link, cfg.reset_wait)
        if self.reset_wait_after_sequence and CTRL_Y in chars:
            drain_for(link, cfg.reset_wait)
        link.reset_input_buffer()
        leftover = wait_for_quiet(link, cfg.silence, max(10 * cfg.silence, 1.0))
        if leftover:
            self._log.info("%s: %d bytes after reset discarded: %r", self.name,
                           len(leftover), leftover[:32])

    def send_filters(self, link: ByteLink, letters: str) -> None:
        """The filter parameters with each of ``letters`` (``filter_gap`` s apart); nothing
        when ``filter`` is empty."""
        cfg = self.config
        if cfg.filter:
            for letter in letters:
                link.write(f"{letter}{cfg.filter}\r".encode("ascii"))
                drain_for(link, cfg.filter_gap)

    def send_format(self, link: ByteLink, command: bytes) -> None:
        """The output format command, ``command_gap`` s, then flush the input."""
        link.write(command)
        drain_for(link, self.config.command_gap)
        link.reset_input_buffer()

    def start_streaming(self, link: ByteLink) -> None:
        link.reset_input_buffer()
        self._decoder = self.new_decoder()
        for command in self.stream_commands:
            link.write(command)

    def shutdown(self, link: ByteLink) -> None:
        link.write(self.stop_command)
        self._decoder = None

    @classmethod
    def decoder_for(cls, name: str, settings: Mapping[str, Any]) -> Any:
        return cls(name, settings).new_decoder()

    def read_frames(self, link: ByteLink, timeout: float) -> list[SensorFrame]:
        if self._decoder is None:
            raise DeviceError(f"{self.name}: read_frames before start_streaming")
        data = link.read(self.read_chunk, timeout)
        if not data:
            return []
        return self._decoder.feed(data, link.received_ns)


# -- the decoders ------------------------------------------------------------------------

class PolhemusStreamDecoder:
    """What both stream decoders share: the station/item/unit set-up with plausibility
    checks and frame assembly (``_init_stream``), resynchronisation (counting discarded
    bytes, one ``lost_sync`` per episode, rejecting a candidate record start), pending
    frames."""

    faults: FaultCounter
    records: int
    bytes_discarded: int
    _in_sync: bool
    _frames: StationFrameAssembler

    def _init_stream(self, device: str, *, table: dict[int, Item],
                     items: Iterable[int] | str, units: str, stations: int,
                     faults: FaultCounter | None, accept_status_errors: bool,
                     norm_tolerance: float, max_range_m: float, max_speed_m_s: float,
                     max_turn_rate_rad_s: float, min_dt_s: float) -> None:
        """Set the attributes both decoders have; ``table`` is the tracker's item table."""
        self.units = check_units(units)
        self.device = device
        self.items = parse_item_list(items, table)
        self.scale = INCH_M if units == "in" else CM_M
        self.stations = tuple(range(1, int(stations) + 1))
        self.faults = faults or FaultCounter(device)
        self.accept_status_errors = bool(accept_status_errors)
        kinds = [table[n].kind for n in self.items]
        self._has_quaternion = "quaternion" in kinds
        self._has_euler = "euler" in kinds and not self._has_quaternion
        self._end_check = kinds[-1] if kinds[-1] in ("space", "crlf") else None
        plaus = PlausibilityCheck(len(self.stations), self.faults,
                                  norm_tolerance=norm_tolerance, max_range_m=max_range_m,
                                  max_speed_m_s=max_speed_m_s,
                                  max_turn_rate_rad_s=max_turn_rate_rad_s,
                                  min_dt_s=min_dt_s)
        self._frames = StationFrameAssembler(device, self.stations, plaus,
                                             has_euler=self._has_euler,
                                             has_quaternion=self._has_quaternion)
        self._buf = b""
        self._in_sync = False
        self.records = 0
        self.bytes_discarded = 0

    def _skip_to(self, buf: bytes, pos: int, first: bytes) -> int:
        """Where the next ``first`` byte at or after ``pos`` is (``len(buf)``: none),
        discarding the bytes before it."""
        start = buf.find(first, pos)
        if start < 0:
            start = len(buf)
        self._discard(start - pos)
        return start

    def flush(self) -> list[SensorFrame]:
        """Frames still pending at the end of a stream (missing stations invalid)."""
        return self._frames.flush()

    def _discard(self, n: int) -> None:
        if n <= 0:
            return
        self.bytes_discarded += n
        if self._in_sync:
            self._in_sync = False
            self.faults.count("lost_sync", f"discarding bytes after record {self.records}")

    def _reject(self, reason: str, buf: bytes, pos: int) -> None:
        if self._in_sync:
            self.faults.count(reason, buf[pos:pos + 8].hex(" "))
        self._discard(1)
