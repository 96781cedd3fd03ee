"""The Flock of Birds driver: handshake, stream, shutdown (entry point ``flock``).

Three wirings (docs/devices/flock.md):

- stand-alone: one bird, its own transmitter, no FBB commands;
- group mode on one port (the default with several birds): the host talks to the master
  (address 1); every bird's record ends with its FBB address byte;
- one port per bird: one ``FlockDriver`` per port with ``group = false``; the driver on
  the master's port (``master = true``) auto-configures the whole flock
  (``units = N``), the others (``master = false``) only set their bird's format and
  never send RUN/SLEEP, as VRPN's parallel driver does.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any, ClassVar

from mocapd.drivers.device_driver import DeviceDriver, DeviceError
from mocapd.drivers.flock import commands as c
from mocapd.drivers.flock.codec import QUATERNION_NORM_TOLERANCE, FlockDecoder
from mocapd.drivers.frame import SensorFrame
from mocapd.drivers.settings import DriverSettings, setting
from mocapd.drivers.transports.protocols import ByteLink

log = logging.getLogger(__name__)

BAUDRATES = (2400, 4800, 9600, 19200, 38400, 57600, 115200)
#: the short resume handshake: longest wait for the answer to one POINT probe, and the
#: silence that ends the answer
RESUME_PROBE_S = 0.25
RESUME_QUIET_S = 0.1

#: the tap of a link that has none (``direct_read``'s second item None)
_UNTAPPED = SimpleNamespace(tapped=False)

#: Handshake waits for a simulated flock, which answers at once (``--short-waits``).
SHORT_WAITS = {"reset_high_s": 0.05, "reset_low_s": 0.05, "point_wait_s": 0.05,
               "autoconfig_wait_s": 0.5, "status_wait_s": 0.05, "command_wait_s": 0.0}


@dataclass(frozen=True)
class FlockSettings(DriverSettings):
    """The Flock's settings; the names are the config keys (CLI options with dashes)."""

    driver_model: ClassVar[str] = "flock"

    birds: int = setting(1, "receivers", minimum=1, maximum=c.MAX_UNITS)
    ert: bool = setting(False, "an extended range transmitter at FBB address 1")
    format: str = setting("pos-quat", "record format", choices=tuple(c.FORMATS))
    group: bool | None = setting(None, "group mode on one port (default: on with several "
                                 "birds or an ERT)")
    scale: int | None = setting(None, "position full scale (default 36, 144 with an ERT)",
                                choices=c.SCALES_IN, unit="in")
    hemisphere: str = setting("forward", "hemisphere of the receivers",
                              choices=tuple(c.HEMISPHERES))
    baudrate: int = setting(115200, "the flock's line rate (its DIP switches)",
                            choices=BAUDRATES)
    buttons: bool = setting(False, "button mode byte on")
    conjugate: bool = setting(False, "conjugate quaternion records (see "
                              "docs/devices/flock.md)")
    max_speed: float | None = setting(None, "reject positions moving faster than this",
                                      minimum=0.0, exclusive_minimum=True, unit="m/s")
    rate: float | None = setting(None, "set the measurement rate (param 7; default: the "
                                 "flock's own)", minimum=20.0, maximum=144.0, unit="Hz")
    confirm_tail: bool | None = setting(None, "hold a record that ends a read until the "
                                        "next byte confirms it (default: stand-alone only)")
    quaternion_tolerance: float = setting(QUATERNION_NORM_TOLERANCE, "allowed | |q| - 1 |",
                                          minimum=0.0, exclusive_minimum=True, maximum=0.5)
    master: bool = setting(True, "one port per bird: this port's bird is the master "
                           "(auto-configures the flock, sends RUN/SLEEP)")
    units: int | None = setting(None, "units in the auto-configuration (default: birds + "
                                "ERT)", minimum=1, maximum=c.MAX_UNITS)
    rts_reset: bool = setting(True, "reset the flock by RTS before the handshake")
    reset_high_s: float = setting(1.0, "RTS high time of the reset", minimum=0.0, unit="s")
    reset_low_s: float = setting(2.0, "wait after the RTS reset", minimum=0.0, unit="s")
    point_wait_s: float = setting(5.0, "longest wait for a point record", minimum=0.0,
                                  unit="s")
    autoconfig_wait_s: float = setting(10.0, "wait after the auto-configuration",
                                       minimum=0.0, unit="s")
    command_wait_s: float = setting(0.05, "wait after each command", minimum=0.0, unit="s")
    status_wait_s: float = setting(0.5, "longest wait for a status reply", minimum=0.0,
                                   unit="s")
    reply_timeout_s: float = setting(2.0, "longest wait for an EXAMINE reply", minimum=0.0,
                                     unit="s")

    def checked(self) -> FlockSettings:
        most = c.MAX_UNITS - int(self.ert)
        if self.birds > most:
            raise self.error("birds", f"must be <= {most} with an ERT; got {self.birds}")
        if self.ert and self.scale not in (None, 144):
            raise self.error("scale", f"must be 144 with an ERT; got {self.scale}")
        if not self.ert and self.scale == 144:
            raise self.error("scale", "must be 36 or 72 without an ERT; got 144")
        if not (self.group_mode or self.birds == 1):
            raise self.error("group", "several birds on one port need group mode (one "
                                      "port per bird: birds = 1)")
        if not 1 <= self.fbb_units <= c.MAX_UNITS:
            raise self.error("units", f"must be 1..{c.MAX_UNITS}; got {self.fbb_units}")
        return self

    @property
    def group_mode(self) -> bool:
        return self.group if self.group is not None else (self.birds > 1 or self.ert)

    @property
    def scale_in(self) -> int:
        return self.scale if self.scale is not None else (144 if self.ert else 36)

    @property
    def fbb_units(self) -> int:
        return self.units if self.units is not None else self.birds + int(self.ert)

    @property
    def addresses(self) -> list[int]:
        return c.receiver_addresses(self.birds, self.ert)


class FlockDriver(DeviceDriver):
    """Ascension Flock of Birds on RS-232 (docs/devices/flock.md#flock-driver-handshake)."""

    model: ClassVar[str] = "flock"
    transport_kind: ClassVar[str] = "serial"
    has_position: ClassVar[bool] = True

    settings_type: ClassVar[type[FlockSettings]] = FlockSettings
    settings_title: ClassVar[str] = "Flock of Birds"
    #: the settings ``short_waits = true`` (config) / ``--short-waits`` (CLI) choose
    short_wait_settings: ClassVar[Mapping[str, float]] = SHORT_WAITS

    def __init__(self, name: str, settings: Mapping[str, Any], *,
                 sleep: Callable[[float], None] | None = None) -> None:
        """``sleep``: a clock's sleep for every handshake wait (a test on a virtual
        clock); by default the long waits listen on the link for their time instead
        (what arrives is discarded, as the reset of the input after each would), so
        that a stop of the device ends them at once."""
        super().__init__(name, settings)
        self.config = FlockSettings.from_mapping(settings)
        self._sleep = sleep
        self.decoder = self.decoder_for(name, settings, faults=self.faults)
        #: what keeps :meth:`bytes_to_frame` as its ``to_frame`` attribute (a stream
        #: host reads that after every read instead of calling), None: call it
        self.bytes_to_frame_source: Any = None
        if type(self).bytes_to_frame is FlockDriver.bytes_to_frame:
            # the decoder's own (the stream host asks it after every read): one call
            self.bytes_to_frame = self.decoder.bytes_to_frame  # type: ignore[method-assign]
            self.bytes_to_frame_source = self.decoder
        #: measurement rate read back from the flock (EXAMINE 2 and 6), Hz
        self.measurement_rate_hz: float | None = None
        #: flock status (EXAMINE 36, group mode) or bird status word (EXAMINE 0) as read
        self.unit_status: bytes = b""

    @property
    def sensor_count(self) -> int:
        return self.config.birds if self.config.group_mode else 1

    # -- handshake ----------------------------------------------------------------------

    def initialise(self, link: ByteLink) -> None:
        cfg = self.config
        if cfg.rts_reset and cfg.master:
            self._rts_reset(link)
        self._send(link, bytes([c.POINT]))  # stops a stream left running
        self._wait(link, cfg.point_wait_s)
        link.reset_input_buffer()
        if cfg.master and (cfg.group_mode or cfg.fbb_units > 1):
            self._send(link, bytes([c.CHANGE_VALUE, c.PARAM_AUTO_CONFIG, cfg.fbb_units]))
            self._wait(link, cfg.autoconfig_wait_s)
            self._send(link, bytes([c.CHANGE_VALUE, c.PARAM_GROUP_MODE, int(cfg.group_mode)]))
        fmt = c.FORMATS[cfg.format]
        axis, sign = c.HEMISPHERES[cfg.hemisphere]
        for address in self._configured_addresses():
            prefix = bytes([c.to_fbb(address)]) if cfg.group_mode else b""
            self._send(link, prefix + bytes([fmt.command]))
            self._send(link, prefix + bytes([c.HEMISPHERE, axis, sign]))
            if not cfg.ert:
                scaling = 1 if cfg.scale_in == 72 else 0
                self._send(link, prefix + bytes([c.CHANGE_VALUE, c.PARAM_POSITION_SCALING,
                                                 scaling, 0]))
            self._send(link, prefix + bytes([c.BUTTON_MODE, int(cfg.buttons)]))
        if cfg.rate is not None and cfg.master:
            value = round(cfg.rate * 256)
            self._send(link, bytes([c.CHANGE_VALUE, c.PARAM_MEASUREMENT_RATE,
                                    value & 0xFF, value >> 8]))
        self._wait(link, cfg.status_wait_s)
        link.reset_input_buffer()
        self._verify(link)
        self._read_rate(link)
        self.decoder.reset()

    def _configured_addresses(self) -> list[int]:
        return self.config.addresses if self.config.group_mode else [0]

    def _rts_reset(self, link: ByteLink) -> None:
        cfg = self.config
        if not link.set_rts(True):
            log.info("%s: no RTS line on this port; skipping the hardware reset", self.name)
            return
        self._wait(link, cfg.reset_high_s)
        link.set_rts(False)
        self._wait(link, cfg.reset_low_s)

    def _wait(self, link: ByteLink, seconds: float) -> None:
        """A handshake wait of ``seconds``: the injected clock's sleep, else listening
        on the link for that long (the bytes are discarded: each wait is followed by a
        reset of the input or precedes one), which a stop of the device interrupts."""
        if self._sleep is not None:
            self._sleep(seconds)
            return
        end = time.monotonic() + max(0.0, seconds)
        while (left := end - time.monotonic()) > 0:
            link.read(4096, left)

    def _verify(self, link: ByteLink) -> None:
        cfg = self.config
        if cfg.group_mode:
            status = self._examine(link, c.PARAM_FLOCK_STATUS)
            self.unit_status = status
            for address in range(1, cfg.fbb_units + 1):
                bits = status[address - 1]
                need = c.UNIT_ACCESSIBLE | c.UNIT_RUNNING
                if bits & need != need:
                    raise DeviceError(f"{self.name}: FBB unit {address} not accessible and "
                                      f"running (status {bits:#04x})")
            for address in cfg.addresses:
                if not status[address - 1] & c.UNIT_HAS_RECEIVER:
                    raise DeviceError(f"{self.name}: FBB unit {address} has no receiver "
                                      f"(status {status[address - 1]:#04x}); check --ert")
        else:
            word = int.from_bytes(self._examine(link, c.PARAM_BIRD_STATUS), "little")
            if word & c.STATUS_ERROR:
                code = self._examine(link, c.PARAM_ERROR_CODE)[0]
                raise DeviceError(f"{self.name}: bird reports error {code}")
            self.unit_status = word.to_bytes(2, "little")

    def _read_rate(self, link: ByteLink) -> None:
        crystal = self._examine(link, c.PARAM_CRYSTAL_SPEED)[0]
        count = int.from_bytes(self._examine(link, c.PARAM_MEASUREMENT_RATE_COUNT), "little")
        if crystal == 0:
            raise DeviceError(f"{self.name}: crystal speed reads 0 MHz")
        self.measurement_rate_hz = c.measurement_rate_hz(crystal, count)
        self.decoder.measurement_period_s = 1.0 / self.measurement_rate_hz
        log.info("%s: %d MHz crystal, measurement rate %.1f Hz", self.name, crystal,
                 self.measurement_rate_hz)

    def _examine(self, link: ByteLink, param: int) -> bytes:
        self._send(link, bytes([c.EXAMINE_VALUE, param]))
        size = c.EXAMINE_REPLY_LENGTH[param]
        reply = _read_exact(link, size, self.config.reply_timeout_s)
        if len(reply) != size:
            raise DeviceError(f"{self.name}: EXAMINE {param} answered {len(reply)} of "
                              f"{size} bytes ({reply.hex(' ') or 'nothing'})")
        return reply

    def _send(self, link: ByteLink, data: bytes) -> None:
        link.write(data)
        if self.config.command_wait_s:
            # A pure pause (50 ms by default): the reply to the command must stay unread.
            (self._sleep or time.sleep)(self.config.command_wait_s)

    # -- streaming ----------------------------------------------------------------------

    def start_streaming(self, link: ByteLink) -> None:
        if self.config.master:
            self._send(link, bytes([c.RUN]))
        self.decoder.reset()
        link.write(bytes([c.STREAM]))

    def resume(self, link: ByteLink, within: float) -> bool:
        """The short handshake after a stall on a port that stayed open: POINT probes,
        one every :data:`RESUME_PROBE_S` at most, until the flock answers with records
        in the configured format (it was not reset: it keeps its settings), then the
        stream command again. False when no probe was answered in about ``within`` s
        (the device then gets the full power-on handshake).

        Time is counted by the link's own waits, not by a clock of the driver's, so that
        a link on a virtual clock measures it."""
        probes = max(1, math.ceil(within / RESUME_PROBE_S))
        for _ in range(probes):
            link.reset_input_buffer()
            link.write(bytes([c.POINT]))
            reply = self._answer(link)
            if self._ends_with_records(reply):
                self.decoder.reset()
                link.write(bytes([c.STREAM]))
                log.info("%s: the flock answered a POINT probe: stream resumed without "
                         "a reset", self.name)
                return True
        return False

    def _answer(self, link: ByteLink) -> bytes:
        """What the flock sends after a probe: up to :data:`RESUME_PROBE_S` for the first
        byte, then until the line is quiet (stream records still in flight come first)."""
        limit = 64 * self.decoder.record_length * self.sensor_count
        out = bytearray(link.read(limit, RESUME_PROBE_S))
        while out and len(out) < limit:
            more = link.read(limit - len(out), RESUME_QUIET_S)
            if not more:
                break
            out += more
        return bytes(out)

    def _ends_with_records(self, data: bytes) -> bool:
        """Whether ``data`` ends with at least one whole record of the configured format:
        phasing bit on its first byte only, and a configured address as its last byte in
        group mode."""
        size = self.decoder.record_length
        if len(data) < size:
            return False
        record = data[-size:]
        if not record[0] & 0x80 or any(b & 0x80 for b in record[1:]):
            return False
        return not self.config.group_mode or record[-1] in self.config.addresses

    def read_frames(self, link: ByteLink, timeout: float) -> list[SensorFrame]:
        data = link.read(4096, timeout)
        if not data:
            return []
        received_ns = getattr(link, "received_ns", 0) or time.monotonic_ns()
        return self.decoder.feed(data, received_ns)

    def stream_reader(self, link: ByteLink) -> Callable[[], list[SensorFrame]]:
        """:meth:`read_frames` with timeout 0 and its plausibility stage (the wrapper of
        ``DeviceDriver``) in one function: two calls less per read of a stream host.

        The stage's ``check`` and where the link keeps its receive time are looked up
        here, once per streaming phase, not per read (each costs a call on a cold
        frame): a link that has ``received_ns`` as an instance attribute (a serial link,
        the recordable proxy once it read) is read as an attribute."""
        if type(self).read_frames is not FlockDriver.read_frames:
            return super().stream_reader(link)  # a subclass reads its own way
        read = link.read
        feed = self.decoder.feed
        stage = getattr(self, "plausibility", None)
        check = None if stage is None else stage.check
        # The link's own direct read, looked up on its class (a wrapper's __getattr__
        # must not hand out its inner link's): a descriptor to os.read and the tap that
        # must see every byte while it records.
        direct_read = getattr(type(link), "direct_read", None)
        source = direct_read(link) if direct_read is not None else None

        if source is not None:
            port, tap = source
            if tap is None:
                tap = _UNTAPPED
            os_read = os.read
            monotonic_ns = time.monotonic_ns

            def read_direct() -> list[SensorFrame]:
                # One os.read of the port's non-blocking descriptor, without the link's
                # layers, while no tap records and the port is open and not cancelled
                # (direct_fd None); anything but data goes the link's way, which says
                # what it is (nothing there, cancelled, lost).
                fd = port.direct_fd
                data = None
                if fd is not None and not tap.tapped:
                    try:
                        data = os_read(fd, 4096)
                    except OSError:
                        data = None
                if data:
                    received_ns = port.received_ns = monotonic_ns()
                else:
                    data = read(4096, 0.0)
                    if not data:
                        return []
                    received_ns = getattr(link, "received_ns", 0) or monotonic_ns()
                frames = feed(data, received_ns)
                if frames and check is not None:
                    for frame in frames:
                        check(frame)
                return frames

            return read_direct

        if "received_ns" in getattr(link, "__dict__", ()):
            def read_now() -> list[SensorFrame]:
                data = read(4096, 0.0)
                if not data:
                    return []
                frames = feed(data, link.received_ns or time.monotonic_ns())
                if frames and check is not None:
                    # _checked_read's stage, as at its outermost call (apply, inline)
                    for frame in frames:
                        check(frame)
                return frames

            return read_now

        def read_any() -> list[SensorFrame]:
            data = read(4096, 0.0)
            if not data:
                return []
            frames = feed(data, getattr(link, "received_ns", 0) or time.monotonic_ns())
            if frames and check is not None:
                for frame in frames:
                    check(frame)
            return frames

        return read_any

    def bytes_to_frame(self) -> int:
        return self.decoder.bytes_to_frame()

    def shutdown(self, link: ByteLink) -> None:
        link.write(bytes([c.POINT]))
        if self.config.master:
            link.write(bytes([c.SLEEP]))

    # -- settings -----------------------------------------------------------------------

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        super().add_arguments(parser)
        # A preset over several settings, not a setting of its own.
        parser.add_argument("--short-waits", action="store_true",
                            help="handshake waits of 0.05-0.5 s instead of the manual's "
                                 "seconds (for a simulated flock)")

    @classmethod
    def settings_from_args(cls, args: argparse.Namespace) -> dict[str, Any]:
        settings = super().settings_from_args(args)
        if getattr(args, "short_waits", False):
            settings.update(cls.short_wait_settings)
        return settings

    @classmethod
    def decoder_for(cls, name: str, settings: Mapping[str, Any], **kwargs: Any) -> FlockDecoder:
        cfg = FlockSettings.from_mapping(settings)
        return FlockDecoder(
            name, record_format=cfg.format,
            addresses=cfg.addresses if cfg.group_mode else None,
            scale_in=cfg.scale_in, buttons=cfg.buttons, conjugate=cfg.conjugate,
            max_speed=cfg.max_speed, confirm_tail=cfg.confirm_tail,
            quaternion_tolerance=cfg.quaternion_tolerance, **kwargs)


def _read_exact(link: ByteLink, size: int, timeout: float) -> bytes:
    """Up to ``size`` bytes, waiting at most ``timeout`` s in all."""
    deadline = time.monotonic() + timeout
    out = b""
    while len(out) < size:
        left = deadline - time.monotonic()
        if left <= 0:
            break
        out += link.read(size - len(out), left)
    return out
