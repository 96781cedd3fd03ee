"""The Polhemus LIBERTY / PATRIOT / LATUS driver over a serial link (RS-232, or the USB
serial device of the legacy Liberty): VRPN's handshake
(docs/devices/liberty.md#liberty-commands, docs/devices/liberty.md#liberty-resync).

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

import dataclasses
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
    PolhemusSettings,
    drain_for,
    item_list,
    number_list,
    read_reply,
)
from mocapd.drivers.polhemus_items import LIBERTY_ITEMS
from mocapd.drivers.settings import setting
from mocapd.drivers.transports.protocols import ByteLink

_READ_CHUNK = 8192
_WHOAMI_MAX = 1024


@dataclass(frozen=True)
class LibertySettings(PolhemusSettings):
    """The LIBERTY / PATRIOT / LATUS settings (config keys; CLI options use dashes)."""

    driver_model: ClassVar[str] = "liberty"

    model: str = setting("liberty", "tracker model (record preamble LY / PA / LU)",
                         choices=tuple(sorted(PREAMBLES)))
    stations: int | None = setting(None, "active sensors (Liberty 1..16, default 8; "
                                   "Patriot 1..2, default 2; Latus 1..12, default 12)",
                                   minimum=1)
    items: tuple[int, ...] = setting(DEFAULT_ITEMS, "output list O* (position, quaternion, "
                                     "timestamp, frame count, space)",
                                     convert=item_list(LIBERTY_ITEMS))
    units: str = setting("in", "device units: inches (U0) or centimetres (U1)",
                         choices=("in", "cm"))
    rate: float = setting(240.0, "the tracker's frame rate (plausibility time step)",
                          choices=(120.0, 240.0), unit="Hz")
    filter: str = setting("0.2,0.2,0.8,0.8", "X/Y filter parameters F,FLOW,FHIGH,FACTOR "
                          "('' = leave as is)", convert=number_list(4))
    hemisphere: str = setting("", "hemisphere vector x,y,z sent with H* ('' = none)",
                              convert=number_list(3))
    accept_status_errors: bool = setting(False, "keep readings whose error byte is set")
    ctrl_y_from: int = setting(3, "reset attempt from which ^Y is sent (0 = never)",
                               minimum=0)
    reset_wait: float = setting(20.0, "time to wait after the reset sequence with ^Y",
                                minimum=0.0, unit="s")
    reply_wait: float = setting(1.0, "longest wait for a reply", minimum=0.0, unit="s")

    def checked(self) -> LibertySettings:
        stations = self.stations if self.stations is not None else DEFAULT_STATIONS[self.model]
        if not 1 <= stations <= MAX_STATIONS[self.model]:
            raise self.error("stations", f"a {self.model} has 1..{MAX_STATIONS[self.model]} "
                                         f"stations; got {stations}")
        return dataclasses.replace(self, stations=stations)


class LibertyDriver(PolhemusDriver):
    """Polhemus LIBERTY (240/8, 240/16), PATRIOT or LATUS in binary stream mode."""

    model: ClassVar[str] = "liberty"
    transport_kind: ClassVar[str] = "serial"
    has_position: ClassVar[bool] = True
    stream_commands: ClassVar[tuple[bytes, ...]] = (b"C\r", b"Q0\r")
    stop_command: ClassVar[bytes] = b"P"
    reset_wait_after_sequence: ClassVar[bool] = True
    read_chunk: ClassVar[int] = _READ_CHUNK

    settings_type: ClassVar[type[LibertySettings]] = LibertySettings
    settings_title: ClassVar[str] = "Polhemus LIBERTY / PATRIOT / LATUS"
    config: LibertySettings

    def __init__(self, name: str, settings: Mapping[str, Any]) -> None:
        super().__init__(name, settings)
        self.whoami: bytes = b""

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

    def start_streaming(self, link: ByteLink) -> None:
        super().start_streaming(link)
        rate = getattr(link, "baudrate", None)  # the records' time on the wire
        if isinstance(rate, int | float) and rate > 0:
            self._decoder.set_line_rate(rate)

    def new_decoder(self, *, faults_of_own: bool = False) -> LibertyDecoder:
        cfg = self.config
        return LibertyDecoder(self.name, stations=cfg.stations, items=cfg.items,
                              units=cfg.units, model=cfg.model,
                              faults=None if faults_of_own else self.faults,
                              frame_rate_hz=cfg.rate, max_range_m=cfg.max_range,
                              max_speed_m_s=cfg.max_speed,
                              max_turn_rate_rad_s=cfg.max_turn_rate,
                              accept_status_errors=cfg.accept_status_errors)
