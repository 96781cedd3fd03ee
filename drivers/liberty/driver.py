"""The Polhemus LIBERTY / PATRIOT / LATUS driver over a serial link (RS-232, or the USB
serial device of the legacy Liberty): VRPN's handshake (protocols.md 3.2 and 3.6).

Handshake, attempt n (attempts count up while handshakes fail, back to 1 after one
succeeds); characters go one at a time, ``char_gap`` s apart, as VRPN sends them:

1. CR ``F0`` CR (ASCII, out of any half-typed command); from attempt ``ctrl_y`` (3)
   ``^Y`` CR then ``reset_wait`` s; then ``P`` (stops continuous output);
2. flush input, listen ``silence`` s (bytes then are logged and flushed);
3. ``^V`` CR (who am I): the reply must start with ``'0'``;
4. ``O*,<items>`` CR, ``U0``/``U1`` CR, optional ``H*,x,y,z`` CR, optional filters
   ``X<f>`` CR and ``Y<f>`` CR, ``F1`` CR;
5. ``P``: one binary frame must come back, with a record for every configured station
   in the configured layout (this checks the list, the units' preamble and the count).

``start_streaming`` sends ``C`` CR then ``Q0`` CR (zero the timestamp, as VRPN);
``shutdown`` sends ``P`` (back to polled mode).
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

from mocapd.drivers.device_driver import DeviceError
from mocapd.drivers.liberty.codec import (
    DEFAULT_ITEMS,
    DEFAULT_STATIONS,
    MAX_STATIONS,
    PREAMBLES,
    LibertyDecoder,
)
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
from mocapd.drivers.polhemus_items import LIBERTY_ITEMS, parse_item_list
from mocapd.drivers.transports.protocols import ByteLink

_READ_CHUNK = 8192
_WHOAMI_MAX = 1024


@dataclass(frozen=True, slots=True)
class LibertySettings:
    """Validated LIBERTY settings (config keys; CLI options use dashes)."""

    model: str = "liberty"
    stations: int = 8
    items: tuple[int, ...] = DEFAULT_ITEMS
    units: str = "in"
    rate: float = 240.0
    filter: str = "0.2,0.2,0.8,0.8"
    hemisphere: str = ""
    max_range: float = 5.0
    max_speed: float = 0.0
    max_turn_rate: float = 0.0
    accept_status_errors: bool = False
    ctrl_y_from: int = 3
    char_gap: float = 2.0
    reset_wait: float = 20.0
    silence: float = 2.0
    reply_wait: float = 1.0
    command_gap: float = 0.05
    filter_gap: float = 1.0

    @classmethod
    def from_mapping(cls, settings: Mapping[str, Any]) -> LibertySettings:
        s = known_settings("liberty", cls.__dataclass_fields__, settings)
        d = cls()
        model = str(s.get("model", d.model))
        if model not in PREAMBLES:
            raise ValueError(f"model must be one of {', '.join(sorted(PREAMBLES))}, not {model!r}")
        given = s.get("stations")
        stations = int(given) if given else DEFAULT_STATIONS[model]
        if not 1 <= stations <= MAX_STATIONS[model]:
            raise ValueError(f"a {model} has 1..{MAX_STATIONS[model]} stations, not {stations}")
        units = check_units(str(s.get("units", d.units)))
        rate = float(s.get("rate", d.rate))
        if rate not in (120.0, 240.0):
            raise ValueError(f"rate must be 240 or 120, not {rate:g}")
        items = parse_item_list(s.get("items", DEFAULT_ITEMS), LIBERTY_ITEMS)
        filt = vector_setting(s, "filter", d.filter, 4)
        hemisphere = vector_setting(s, "hemisphere", d.hemisphere, 3)
        ctrl_y_from = int(s.get("ctrl_y_from", d.ctrl_y_from))
        if ctrl_y_from < 0:
            raise ValueError("ctrl_y_from must be >= 0 (0 = never)")
        numbers = nonnegative_numbers(s, d, (
            "char_gap", "reset_wait", "silence", "reply_wait", "command_gap", "filter_gap",
            "max_range", "max_speed", "max_turn_rate"))
        return cls(model=model, stations=stations, items=items, units=units, rate=rate,
                   filter=filt, hemisphere=hemisphere,
                   accept_status_errors=bool(s.get("accept_status_errors", False)),
                   ctrl_y_from=ctrl_y_from, **numbers)


class LibertyDriver(PolhemusDriver):
    """Polhemus LIBERTY (240/8, 240/16), PATRIOT or LATUS in binary stream mode."""

    model: ClassVar[str] = "liberty"
    transport_kind: ClassVar[str] = "serial"
    has_position: ClassVar[bool] = True
    stream_commands: ClassVar[tuple[bytes, ...]] = (b"C\r", b"Q0\r")
    stop_command: ClassVar[bytes] = b"P"
    reset_wait_after_sequence: ClassVar[bool] = True
    read_chunk: ClassVar[int] = _READ_CHUNK

    def __init__(self, name: str, settings: Mapping[str, Any]) -> None:
        super().__init__(name, settings)
        self.config = LibertySettings.from_mapping(settings)
        self.attempt = 0
        self.whoami: bytes = b""
        self._decoder: LibertyDecoder | None = None

    def reset_characters(self, attempt: int) -> list[bytes]:
        """What attempt ``attempt`` sends, one character at a time (VRPN's order)."""
        chars = [b"\r", b"F", b"0", b"\r"]
        if self.config.ctrl_y_from and attempt >= self.config.ctrl_y_from:
            chars += [CTRL_Y, b"\r"]
        chars.append(b"P")
        return chars

    def initialise(self, link: ByteLink) -> None:
        cfg = self.config
        self.send_reset(link)
        link.write(b"\x16\r")
        self.whoami = read_reply(link, timeout=cfg.reply_wait, max_len=_WHOAMI_MAX,
                                 quiet=0.2)
        if self.whoami[:1] != b"0":
            raise DeviceError(f"{self.name}: bad who-am-I reply ({len(self.whoami)} bytes): "
                              f"{self.whoami[:40]!r}")
        items = ",".join(str(n) for n in cfg.items)
        commands = [f"O*,{items}", "U1" if cfg.units == "cm" else "U0"]
        if cfg.hemisphere:
            commands.append(f"H*,{cfg.hemisphere}")
        for command in commands:
            link.write(command.encode("ascii") + b"\r")
            drain_for(link, cfg.command_gap)
        self.send_filters(link, "XY")
        self.send_format(link, b"F1\r")
        self._check_single_frame(link)
        self.attempt = 0

    def _check_single_frame(self, link: ByteLink) -> None:
        cfg = self.config
        link.write(b"P")
        decoder = self.new_decoder(faults_of_own=True)
        reply = read_reply(link, timeout=cfg.reply_wait, max_len=_READ_CHUNK, quiet=0.1)
        frames = decoder.feed(reply, link.received_ns) + decoder.flush()
        expected = decoder.length * cfg.stations
        if len(frames) != 1 or len(reply) != expected or decoder.records != cfg.stations:
            raise DeviceError(f"{self.name}: single frame check: {len(reply)} bytes "
                              f"(= {len(reply) / decoder.length:g} records of "
                              f"{decoder.length} bytes), {decoder.records} usable; expected "
                              f"{cfg.stations} records ({cfg.stations} stations set)")

    def new_decoder(self, *, faults_of_own: bool = False) -> LibertyDecoder:
        cfg = self.config
        return LibertyDecoder(self.name, stations=cfg.stations, items=cfg.items,
                              units=cfg.units, model=cfg.model,
                              faults=None if faults_of_own else self.faults,
                              frame_rate_hz=cfg.rate, max_range_m=cfg.max_range,
                              max_speed_m_s=cfg.max_speed,
                              max_turn_rate_rad_s=cfg.max_turn_rate,
                              accept_status_errors=cfg.accept_status_errors)

    # -- settings ---------------------------------------------------------------------

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        d = LibertySettings()
        g = parser.add_argument_group("Polhemus LIBERTY / PATRIOT / LATUS")
        g.add_argument("--model", choices=sorted(PREAMBLES), default=d.model,
                       help="tracker model (record preamble LY / PA / LU)")
        g.add_argument("--stations", type=int, default=None,
                       help="active sensors (Liberty 1..16, default 8; Patriot 1..2, "
                            "default 2; Latus 1..12, default 12)")
        g.add_argument("--items", default=",".join(map(str, d.items)),
                       help="output list O* (default 2,7,8,9,0: position, quaternion, "
                            "timestamp, frame count, space)")
        g.add_argument("--units", choices=("in", "cm"), default=d.units,
                       help="device units: inches (U0) or centimetres (U1)")
        g.add_argument("--rate", type=float, choices=(120.0, 240.0), default=d.rate,
                       help="the tracker's frame rate in Hz (plausibility time step)")
        g.add_argument("--filter", default=d.filter,
                       help="X/Y filter parameters F,FLOW,FHIGH,FACTOR ('' = leave as is)")
        g.add_argument("--hemisphere", default=d.hemisphere,
                       help="hemisphere vector x,y,z sent with H* ('' = none)")
        add_plausibility_arguments(g, d)
        g.add_argument("--accept-status-errors", action="store_true",
                       help="keep readings whose error byte is set")
        g.add_argument("--ctrl-y-from", type=int, default=d.ctrl_y_from,
                       help="reset attempt from which ^Y is sent (0 = never; default 3)")
        add_reset_timing_arguments(g, d)

    @classmethod
    def settings_from_args(cls, args: argparse.Namespace) -> dict[str, Any]:
        return {
            "model": args.model, "stations": args.stations, "items": args.items,
            "units": args.units, "rate": args.rate, "filter": args.filter,
            "hemisphere": args.hemisphere, "max_range": args.max_range,
            "max_speed": args.max_speed, "max_turn_rate": args.max_turn_rate,
            "accept_status_errors": args.accept_status_errors,
            "ctrl_y_from": args.ctrl_y_from, "char_gap": args.char_gap,
            "reset_wait": args.reset_wait,
        }
