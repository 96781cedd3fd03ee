"""The Polhemus FASTRAK driver: VRPN's handshake (protocols.md 2.8 and 10), stream, stop.

Handshake, attempt n (attempts count up while handshakes fail, back to 1 after one
succeeds):

1. reset characters, ``char_gap`` s apart, cumulative as VRPN: CR from attempt
   ``cr`` (2), ``Y`` from ``Y`` (6), ``t`` from ``t`` (5), ``^Y`` from ``ctrl_y`` (3,
   then ``reset_wait`` s), always ``c`` (stop continuous output) last;
2. flush input, listen ``silence`` s (bytes then are logged and flushed);
3. ``S``: the status record must start with ``'2'`` and end with LF, 54 or 55 bytes;
4. per station ``O<st>,<items>\\r`` (``command_gap`` s apart), ``U``/``u``, optional
   ``H<st>,x,y,z\\r`` hemisphere, optional filters ``x<f>\\r`` and ``v<f>\\r``
   (``filter_gap`` s apart), ``f``/``F``;
5. ``S`` again: its flags must show the format and units asked for.

``start_streaming`` sends ``C``; ``shutdown`` sends ``c``.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

from mocapd.drivers.device_driver import DeviceError
from mocapd.drivers.fastrak.codec import DEFAULT_ITEMS, MAX_STATIONS, FastrakDecoder
from mocapd.drivers.polhemus_common import (
    CTRL_Y,
    PolhemusDriver,
    add_plausibility_arguments,
    add_reset_timing_arguments,
    check_units,
    drain_for,
    known_settings,
    nonnegative_numbers,
    read_reply,
    vector_setting,
)
from mocapd.drivers.polhemus_items import FASTRAK_ITEMS, parse_item_list
from mocapd.drivers.transports.protocols import ByteLink

STATUS_LENGTHS = (54, 55)  # 55 per the manual; VRPN accepts 54 (an IS-900 quirk)
DEFAULT_RESET_STEPS = {"cr": 2, "ctrl_y": 3, "t": 5, "Y": 6}


def parse_reset_steps(text: str | Mapping[str, int]) -> dict[str, int]:
    """``"cr:2,ctrl_y:3,t:5,Y:6"`` -> attempt from which each reset step is sent (0 never)."""
    if isinstance(text, Mapping):
        pairs = dict(text)
    else:
        pairs = {}
        for part in filter(None, (p.strip() for p in text.split(","))):
            key, sep, value = part.partition(":")
            if not sep:
                raise ValueError(f"reset step {part!r}: expected name:attempt")
            pairs[key.strip()] = value
    steps = dict(DEFAULT_RESET_STEPS)
    for key, value in pairs.items():
        if key not in DEFAULT_RESET_STEPS:
            known = ", ".join(DEFAULT_RESET_STEPS)
            raise ValueError(f"unknown reset step {key!r} (known: {known})")
        try:
            steps[key] = int(value)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"reset step {key}: attempt must be an integer") from exc
        if steps[key] < 0:
            raise ValueError(f"reset step {key}: attempt must be >= 0")
    return steps


@dataclass(frozen=True, slots=True)
class FastrakSettings:
    """Validated FASTRAK settings (config keys; CLI options use dashes)."""

    stations: int = MAX_STATIONS
    format: str = "binary"
    units: str = "in"
    items: tuple[int, ...] = DEFAULT_ITEMS
    filter: str = "0.2,0.2,0.8,0.8"
    hemisphere: str = ""
    max_range: float = 5.0
    max_speed: float = 0.0
    max_turn_rate: float = 0.0
    accept_status_errors: bool = False
    reset_steps: tuple[tuple[str, int], ...] = tuple(DEFAULT_RESET_STEPS.items())
    char_gap: float = 2.0
    reset_wait: float = 10.0
    silence: float = 2.0
    status_wait: float = 1.0
    command_gap: float = 0.05
    filter_gap: float = 1.0

    @classmethod
    def from_mapping(cls, settings: Mapping[str, Any]) -> FastrakSettings:
        s = known_settings("fastrak", cls.__dataclass_fields__, settings)
        defaults = cls()
        stations = int(s.get("stations", MAX_STATIONS))
        if not 1 <= stations <= MAX_STATIONS:
            raise ValueError(f"stations must be 1..{MAX_STATIONS}, not {stations}")
        fmt = str(s.get("format", "binary"))
        if fmt not in ("binary", "ascii"):
            raise ValueError(f"format must be 'binary' or 'ascii', not {fmt!r}")
        units = check_units(str(s.get("units", "in")))
        items = parse_item_list(s.get("items", DEFAULT_ITEMS), FASTRAK_ITEMS)
        hemisphere = vector_setting(s, "hemisphere", "", 3)
        filt = vector_setting(s, "filter", defaults.filter, 4)
        steps = parse_reset_steps(s.get("reset_steps", DEFAULT_RESET_STEPS))
        times = nonnegative_numbers(s, defaults, (
            "char_gap", "reset_wait", "silence", "status_wait", "command_gap", "filter_gap",
            "max_range", "max_speed", "max_turn_rate"))
        return cls(stations=stations, format=fmt, units=units, items=items, filter=filt,
                   hemisphere=hemisphere,
                   accept_status_errors=bool(s.get("accept_status_errors", False)),
                   reset_steps=tuple(steps.items()), **times)


class FastrakDriver(PolhemusDriver):
    """Polhemus FASTRAK over RS-232 (one driver per unit: 3 units = 3 devices)."""

    model: ClassVar[str] = "fastrak"
    transport_kind: ClassVar[str] = "serial"
    has_position: ClassVar[bool] = True
    stream_commands: ClassVar[tuple[bytes, ...]] = (b"C",)
    stop_command: ClassVar[bytes] = b"c"

    def __init__(self, name: str, settings: Mapping[str, Any]) -> None:
        super().__init__(name, settings)
        self.config = FastrakSettings.from_mapping(settings)
        self.attempt = 0
        self.status: bytes = b""
        self._decoder: FastrakDecoder | None = None

    # -- handshake --------------------------------------------------------------------

    def reset_characters(self, attempt: int) -> list[bytes]:
        """The characters attempt ``attempt`` sends, in order (VRPN's escalation)."""
        steps = dict(self.config.reset_steps)
        chars = []
        for key, char in (("cr", b"\r"), ("Y", b"Y"), ("t", b"t"), ("ctrl_y", CTRL_Y)):
            if steps[key] and attempt >= steps[key]:
                chars.append(char)
        chars.append(b"c")
        return chars

    def initialise(self, link: ByteLink) -> None:
        cfg = self.config
        self.send_reset(link)
        self.status = self._status(link)
        for station in range(1, cfg.stations + 1):
            items = ",".join(str(n) for n in cfg.items)
            link.write(f"O{station},{items}\r".encode("ascii"))
            drain_for(link, cfg.command_gap)
        link.write(b"U" if cfg.units == "in" else b"u")
        if cfg.hemisphere:
            for station in range(1, cfg.stations + 1):
                link.write(f"H{station},{cfg.hemisphere}\r".encode("ascii"))
                drain_for(link, cfg.command_gap)
        self.send_filters(link, "xv")
        self.send_format(link, b"f" if cfg.format == "binary" else b"F")
        flags = self._flags(self._status(link))
        binary, metric = bool(flags & 0x1), bool(flags & 0x2)
        if binary != (cfg.format == "binary") or metric != (cfg.units == "cm"):
            raise DeviceError(f"{self.name}: status flags {flags:03X} do not show "
                              f"{cfg.format} output in {cfg.units}")
        self.attempt = 0

    def _status(self, link: ByteLink) -> bytes:
        link.write(b"S")
        reply = read_reply(link, timeout=self.config.status_wait, terminator=b"\n",
                           max_len=max(STATUS_LENGTHS))
        if len(reply) not in STATUS_LENGTHS or reply[:1] != b"2" or reply[-1:] != b"\n":
            raise DeviceError(f"{self.name}: bad status record ({len(reply)} bytes): "
                              f"{reply[:60]!r}")
        return reply

    def _flags(self, status: bytes) -> int:
        try:
            return int(status[3:6], 16)
        except ValueError as exc:
            raise DeviceError(f"{self.name}: status flags {status[3:6]!r} are not hex") from exc

    # -- streaming --------------------------------------------------------------------

    def new_decoder(self) -> FastrakDecoder:
        cfg = self.config
        return FastrakDecoder(self.name, stations=cfg.stations, items=cfg.items,
                              binary=cfg.format == "binary", units=cfg.units,
                              faults=self.faults, max_range_m=cfg.max_range,
                              max_speed_m_s=cfg.max_speed,
                              max_turn_rate_rad_s=cfg.max_turn_rate,
                              accept_status_errors=cfg.accept_status_errors)

    # -- settings ---------------------------------------------------------------------

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        d = FastrakSettings()
        g = parser.add_argument_group("Polhemus FASTRAK")
        g.add_argument("--stations", type=int, default=d.stations,
                       help="active receivers 1..4 (default 4)")
        g.add_argument("--format", choices=("binary", "ascii"), default=d.format,
                       help="record format: binary floats (f) or ASCII (F)")
        g.add_argument("--units", choices=("in", "cm"), default=d.units,
                       help="device units: inches (U) or centimetres (u)")
        g.add_argument("--items", default=",".join(map(str, d.items)),
                       help="output list per station (default 2,11,0: position, "
                            "quaternion, space)")
        g.add_argument("--filter", default=d.filter,
                       help="x/v filter parameters F,FLOW,FHIGH,FACTOR ('' = leave as is)")
        g.add_argument("--hemisphere", default=d.hemisphere,
                       help="hemisphere vector x,y,z sent with H per station ('' = none)")
        add_plausibility_arguments(g, d)
        g.add_argument("--accept-status-errors", action="store_true",
                       help="keep readings whose status character reports a BIT error")
        g.add_argument("--reset-steps", default="cr:2,ctrl_y:3,t:5,Y:6",
                       help="attempt from which each reset step is sent (0 = never)")
        add_reset_timing_arguments(g, d)

    @classmethod
    def settings_from_args(cls, args: argparse.Namespace) -> dict[str, Any]:
        return {
            "stations": args.stations, "format": args.format, "units": args.units,
            "items": args.items, "filter": args.filter, "hemisphere": args.hemisphere,
            "max_range": args.max_range, "max_speed": args.max_speed,
            "max_turn_rate": args.max_turn_rate,
            "accept_status_errors": args.accept_status_errors,
            "reset_steps": args.reset_steps, "char_gap": args.char_gap,
            "reset_wait": args.reset_wait,
        }
