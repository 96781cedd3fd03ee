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
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

from mocapd.drivers.device_driver import DeviceDriver, DeviceError
from mocapd.drivers.flock import commands as c
from mocapd.drivers.flock.codec import QUATERNION_NORM_TOLERANCE, FlockDecoder
from mocapd.drivers.frame import SensorFrame
from mocapd.drivers.transports.protocols import ByteLink

log = logging.getLogger(__name__)

BAUDRATES = (2400, 4800, 9600, 19200, 38400, 57600, 115200)

#: Handshake waits for a simulated flock, which answers at once (``--short-waits``).
SHORT_WAITS = {"reset_high_s": 0.05, "reset_low_s": 0.05, "point_wait_s": 0.05,
               "autoconfig_wait_s": 0.5, "status_wait_s": 0.05, "command_wait_s": 0.0}


@dataclass(frozen=True, slots=True)
class FlockSettings:
    """Validated settings; the names are the config keys (CLI options with dashes)."""

    birds: int = 1
    ert: bool = False
    format: str = "pos-quat"
    group: bool | None = None  # None: on with several birds or an ERT
    scale: int | None = None  # None: 144 with an ERT, else 36
    hemisphere: str = "forward"
    baudrate: int = 115200
    buttons: bool = False
    conjugate: bool = False
    max_speed: float | None = None
    rate: float | None = None  # Hz; None keeps the flock's own measurement rate
    confirm_tail: bool | None = None  # None: hold a record ending a read only stand-alone
    quaternion_tolerance: float = QUATERNION_NORM_TOLERANCE  # allowed | |q| - 1 |
    master: bool = True
    units: int | None = None  # auto-config count; None: birds + ERT
    rts_reset: bool = True
    reset_high_s: float = 1.0
    reset_low_s: float = 2.0
    point_wait_s: float = 5.0
    autoconfig_wait_s: float = 10.0
    command_wait_s: float = 0.05
    status_wait_s: float = 0.5
    reply_timeout_s: float = 2.0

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

    @classmethod
    def from_mapping(cls, settings: Mapping[str, Any]) -> FlockSettings:
        """Check types and ranges; raises ``ValueError`` naming the bad key."""
        values = {str(k).replace("-", "_"): v for k, v in settings.items()}
        unknown = set(values) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"flock: unknown setting(s) {', '.join(sorted(unknown))}")
        s = cls(**values)
        _check(isinstance(s.birds, int) and 1 <= s.birds <= c.MAX_UNITS - int(s.ert),
               "birds", f"1..{c.MAX_UNITS - int(s.ert)} receivers", s.birds)
        _check(s.format in c.FORMATS, "format", ", ".join(c.FORMATS), s.format)
        _check(s.scale is None or s.scale in c.SCALES_IN, "scale", "36, 72 or 144", s.scale)
        _check(not (s.ert and s.scale not in (None, 144)), "scale",
               "144 with an ERT", s.scale)
        _check(not (not s.ert and s.scale == 144), "scale", "36 or 72 without an ERT",
               s.scale)
        _check(s.hemisphere in c.HEMISPHERES, "hemisphere", ", ".join(c.HEMISPHERES),
               s.hemisphere)
        _check(s.baudrate in BAUDRATES, "baudrate", "a DIP-switch rate", s.baudrate)
        _check(s.group_mode or s.birds == 1, "group",
               "group mode for several birds on one port (one port per bird: birds = 1)",
               s.group)
        _check(s.max_speed is None or s.max_speed > 0, "max_speed", "> 0 m/s", s.max_speed)
        _check(s.rate is None or 20.0 <= s.rate <= 144.0, "rate", "20..144 Hz", s.rate)
        _check(0 < s.quaternion_tolerance < 0.5, "quaternion_tolerance", "0..0.5",
               s.quaternion_tolerance)
        _check(1 <= s.fbb_units <= c.MAX_UNITS, "units", f"1..{c.MAX_UNITS}", s.units)
        for key in ("reset_high_s", "reset_low_s", "point_wait_s", "autoconfig_wait_s",
                    "command_wait_s", "status_wait_s", "reply_timeout_s"):
            _check(getattr(s, key) >= 0, key, ">= 0 s", getattr(s, key))
        return s


def _check(ok: bool, key: str, expected: str, value: Any) -> None:
    if not ok:
        raise ValueError(f"flock: setting {key} = {value!r}: expected {expected}")


class FlockDriver(DeviceDriver):
    """Ascension Flock of Birds on RS-232 (protocols.md section 1, VRPN's sequence in 10)."""

    model: ClassVar[str] = "flock"
    transport_kind: ClassVar[str] = "serial"
    has_position: ClassVar[bool] = True

    def __init__(self, name: str, settings: Mapping[str, Any], *,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        super().__init__(name, settings)
        self.config = FlockSettings.from_mapping(settings)
        self._sleep = sleep
        self.decoder = self.decoder_for(name, settings, faults=self.faults)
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
        self._sleep(cfg.point_wait_s)
        link.reset_input_buffer()
        if cfg.master and (cfg.group_mode or cfg.fbb_units > 1):
            self._send(link, bytes([c.CHANGE_VALUE, c.PARAM_AUTO_CONFIG, cfg.fbb_units]))
            self._sleep(cfg.autoconfig_wait_s)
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
        self._sleep(cfg.status_wait_s)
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
        self._sleep(cfg.reset_high_s)
        link.set_rts(False)
        self._sleep(cfg.reset_low_s)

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
            self._sleep(self.config.command_wait_s)

    # -- streaming ----------------------------------------------------------------------

    def start_streaming(self, link: ByteLink) -> None:
        if self.config.master:
            self._send(link, bytes([c.RUN]))
        self.decoder.reset()
        link.write(bytes([c.STREAM]))

    def read_frames(self, link: ByteLink, timeout: float) -> list[SensorFrame]:
        data = link.read(4096, timeout)
        if not data:
            return []
        received_ns = getattr(link, "received_ns", 0) or time.monotonic_ns()
        return self.decoder.feed(data, received_ns)

    def shutdown(self, link: ByteLink) -> None:
        link.write(bytes([c.POINT]))
        if self.config.master:
            link.write(bytes([c.SLEEP]))

    # -- settings -----------------------------------------------------------------------

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        g = parser.add_argument_group("Flock of Birds")
        g.add_argument("--birds", type=int, default=1, help="receivers (default 1)")
        g.add_argument("--ert", action="store_true",
                       help="an extended range transmitter at FBB address 1")
        g.add_argument("--format", choices=list(c.FORMATS), default="pos-quat",
                       help="record format (default pos-quat)")
        g.add_argument("--group", action=argparse.BooleanOptionalAction, default=None,
                       help="group mode on one port (default: on with several birds)")
        g.add_argument("--scale", type=int, choices=c.SCALES_IN, default=None,
                       help="position full scale in inches (default 36, 144 with --ert)")
        g.add_argument("--hemisphere", choices=list(c.HEMISPHERES), default="forward")
        g.add_argument("--baudrate", type=int, choices=BAUDRATES, default=115200)
        g.add_argument("--buttons", action="store_true", help="button mode byte on")
        g.add_argument("--conjugate", action="store_true",
                       help="conjugate quaternion records (see docs/devices/flock.md)")
        g.add_argument("--max-speed", type=float, default=None, metavar="M/S",
                       help="reject positions moving faster than this")
        g.add_argument("--rate", type=float, default=None, metavar="HZ",
                       help="set the measurement rate (param 7)")
        g.add_argument("--short-waits", action="store_true",
                       help="handshake waits of 0.05-0.5 s instead of the manual's "
                            "seconds (for a simulated flock)")

    @classmethod
    def settings_from_args(cls, args: argparse.Namespace) -> dict[str, Any]:
        keys = ("birds", "ert", "format", "group", "scale", "hemisphere", "baudrate",
                "buttons", "conjugate", "max_speed", "rate")
        settings = {k: getattr(args, k) for k in keys
                    if hasattr(args, k) and getattr(args, k) is not None}
        if getattr(args, "short_waits", False):
            settings.update(SHORT_WAITS)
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
