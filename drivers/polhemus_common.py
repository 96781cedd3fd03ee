"""What the Polhemus drivers (FASTRAK, LIBERTY / PATRIOT / LATUS) share: serial waits,
the settings both declare (``PolhemusSettings``), the reset sequence's send-and-listen
steps, streaming reads, and the stream decoders' resynchronisation.

The trackers speak different command sets (docs/devices/fastrak.md,
docs/devices/liberty.md); only the parts whose logic is the same live here.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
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
from mocapd.drivers.settings import DriverSettings, setting
from mocapd.drivers.transports.protocols import ByteLink
from mocapd.faults import FaultCounter

CTRL_Y = b"\x19"
#: Serial link keys that may sit beside the driver's settings (a capture header's
#: settings): ignored by the settings, they belong to the link.
LINK_KEYS = frozenset({"port", "baudrate", "bytesize", "parity", "stopbits", "xonxoff",
                       "rtscts", "exclusive", "write_timeout"})
_READ_CHUNK = 4096


# -- waiting on a link -------------------------------------------------------------------

def link_clock(link: ByteLink) -> Callable[[], float]:
    """The clock a wait on ``link`` is measured on, seconds: the link's own
    ``monotonic()`` where it has one (a stepped link on a virtual clock,
    ``mocapd.simulators.stepping``), else ``time.monotonic``."""
    return getattr(link, "monotonic", None) or time.monotonic


def drain_for(link: ByteLink, seconds: float) -> bytes:
    """Read (and return) whatever arrives during ``seconds``: a wait that keeps the port
    empty and ends early when the link is cancelled (``LinkClosed``)."""
    now = link_clock(link)
    got = bytearray()
    end = now() + max(0.0, seconds)
    while True:
        left = end - now()
        if left <= 0:
            return bytes(got)
        got += link.read(_READ_CHUNK, left)


def wait_for_quiet(link: ByteLink, quiet: float, longest: float) -> bytes:
    """Discard input until the line stayed silent for ``quiet`` s; returns what was
    discarded. Raises ``DeviceError`` if it never goes quiet within ``longest`` s (a
    device that cannot be stopped)."""
    now = link_clock(link)
    got = bytearray()
    end = now() + longest
    while True:
        chunk = drain_for(link, quiet)
        if not chunk:
            return bytes(got)
        got += chunk
        if now() > end:
            raise DeviceError(f"{len(got)} bytes in {longest:g} s after the stop command: "
                              f"the device keeps sending ({bytes(got[:24])!r})")


def read_reply(link: ByteLink, *, timeout: float, terminator: bytes | None = None,
               max_len: int = 4096, quiet: float | None = None) -> bytes:
    """Bytes of one reply: until ``terminator`` appears, ``max_len`` bytes came, the line
    stayed quiet for ``quiet`` s after the first byte, or ``timeout`` passed."""
    now = link_clock(link)
    got = bytearray()
    end = now() + timeout
    while len(got) < max_len:
        left = end - now()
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

def number_list(count: int) -> Callable[[Any], str]:
    """A converter: ``""`` or ``count`` numbers (text ``"1,0,0"`` or an array) -> text."""
    def convert(value: Any) -> str:
        if isinstance(value, list | tuple):
            value = ",".join(str(v) for v in value)
        if not isinstance(value, str):
            raise ValueError(f"expected {count} comma-separated numbers, not {value!r}")
        text = value.replace(" ", "")
        if not text:
            return ""
        parts = text.split(",")
        try:
            [float(p) for p in parts]
        except ValueError:
            raise ValueError(f"expected {count} comma-separated numbers; got {value!r}") from None
        if len(parts) != count:
            raise ValueError(f"expected {count} comma-separated numbers; got {value!r}")
        return text
    return convert


def item_list(table: dict[int, Item]) -> Callable[[Any], tuple[int, ...]]:
    """A converter: an output list (``"2,11,0"`` or ``[2, 11, 0]``) checked against
    ``table``."""
    def convert(value: Any) -> tuple[int, ...]:
        if not isinstance(value, str | list | tuple):
            raise ValueError(f"expected an output list such as 2,11,0; got {value!r}")
        return parse_item_list(value, table)
    return convert


@dataclass(frozen=True)
class PolhemusSettings(DriverSettings):
    """The settings FASTRAK and LIBERTY share (config keys; CLI options use dashes).

    A subclass declares ``stations`` and ``items`` (their ranges and tables differ) and
    may redeclare a shared field to change its default or help.
    """

    ignored_keys: ClassVar[frozenset[str]] = LINK_KEYS

    units: str = setting("in", "device units: inches or centimetres", choices=("in", "cm"))
    filter: str = setting("0.2,0.2,0.8,0.8", "filter parameters F,FLOW,FHIGH,FACTOR "
                          "('' = leave as is)", convert=number_list(4))
    hemisphere: str = setting("", "hemisphere vector x,y,z sent per station ('' = none)",
                              convert=number_list(3))
    max_range: float = setting(5.0, "reject positions beyond this distance", minimum=0.0,
                               exclusive_minimum=True, unit="m")
    max_speed: float = setting(0.0, "reject jumps faster than this (0 = off)", minimum=0.0,
                               unit="m/s")
    max_turn_rate: float = setting(0.0, "reject turns faster than this (0 = off)",
                                   minimum=0.0, unit="rad/s")
    accept_status_errors: bool = setting(False, "keep readings whose record reports an error")
    char_gap: float = setting(2.0, "time between reset characters", minimum=0.0, unit="s")
    reset_wait: float = setting(10.0, "time to wait after ^Y", minimum=0.0, unit="s")
    silence: float = setting(2.0, "quiet line time that ends the reset", minimum=0.0, unit="s")
    command_gap: float = setting(0.05, "time after each set-up command", minimum=0.0,
                                 unit="s")
    filter_gap: float = setting(1.0, "time after each filter command", minimum=0.0, unit="s")


# -- the driver --------------------------------------------------------------------------

class PolhemusDriver(DeviceDriver):
    """Steps both Polhemus handshakes take, and streaming reads.

    A subclass sets ``settings_type`` (a ``PolhemusSettings``; the validated settings
    are ``config``), names the commands that start and stop the stream
    (``stream_commands``, each written on its own; ``stop_command``) and defines
    ``reset_characters(attempt)`` and ``new_decoder()``.
    """

    settings_type: ClassVar[type[PolhemusSettings]]
    stream_commands: ClassVar[tuple[bytes, ...]]
    stop_command: ClassVar[bytes]

    #: where ``reset_wait`` is spent: right after ``^Y`` (FASTRAK), or after the whole
    #: reset sequence when it contained ``^Y`` (LIBERTY, as VRPN)
    reset_wait_after_sequence: ClassVar[bool] = False
    read_chunk: ClassVar[int] = _READ_CHUNK

    config: PolhemusSettings

    def __init__(self, name: str, settings: Mapping[str, Any]) -> None:
        super().__init__(name, settings)
        self.config = self.settings_type.from_mapping(settings)
        #: the reset attempt (counts up while handshakes fail, back to 0 after one works)
        self.attempt = 0
        self._decoder: Any = None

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
        if units not in ("in", "cm"):
            raise ValueError(f"units must be 'in' or 'cm', not {units!r}")
        self.units = units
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
        #: the station of the record just accepted, while nothing has been discarded
        #: since; None: not known
        self._last_station_seen: int | None = None

    def _in_turn(self, station: int, next_station: int | None) -> bool | None:
        """Whether a record of ``station`` comes in the device's turn. Stations come in
        turn 1..N (docs/devices/fastrak.md, docs/devices/liberty.md): a flipped station
        byte gives a well-formed record of the wrong sensor, which its neighbours tell.
        A record that does not follow the record just before it (accepted, nothing
        discarded between) must be the one before the station of the record after it
        (``next_station``; None: not received yet, then this returns None: wait for it,
        at most one record time). With nothing known before it (the first record, the
        first after a discard) a record is accepted as it is."""
        n = len(self.stations)
        last = self._last_station_seen
        if n == 1 or last is None or station == last % n + 1:
            return True
        if next_station is None:
            return None
        return next_station == station % n + 1

    def _accepted(self, station: int) -> None:
        """A record of ``station`` was accepted: the next one follows it."""
        self._last_station_seen = station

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
        self._last_station_seen = None
        self.bytes_discarded += n
        if self._in_sync:
            self._in_sync = False
            self.faults.count("lost_sync", f"discarding bytes after record {self.records}")

    def _reject(self, reason: str, buf: bytes, pos: int) -> None:
        if self._in_sync:
            self.faults.count(reason, buf[pos:pos + 8].hex(" "))
        self._discard(1)
