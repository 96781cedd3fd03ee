"""The Polhemus FASTRAK driver: VRPN's handshake (docs/devices/fastrak.md#fastrak-handshake),
stream, stop.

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

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

from mocapd.drivers.device_driver import DeviceError
from mocapd.drivers.fastrak.codec import DEFAULT_ITEMS, MAX_STATIONS, FastrakDecoder
from mocapd.drivers.polhemus_common import (
    CTRL_Y,
    PolhemusDriver,
    PolhemusSettings,
    drain_for,
    item_list,
    number_list,
    read_reply,
)
from mocapd.drivers.polhemus_items import FASTRAK_ITEMS
from mocapd.drivers.settings import setting
from mocapd.drivers.transports.protocols import ByteLink

STATUS_LENGTHS = (54, 55)  # 55 per the manual; VRPN accepts 54 (an IS-900 quirk)
DEFAULT_RESET_STEPS = {"cr": 2, "ctrl_y": 3, "t": 5, "Y": 6}


def parse_reset_steps(value: str | Mapping[str, int] | tuple[tuple[str, int], ...]
                      ) -> tuple[tuple[str, int], ...]:
    """``"cr:2,ctrl_y:3,t:5,Y:6"`` (or a table, or pairs) -> the attempt from which each
    reset step is sent (0 never), every step present."""
    if isinstance(value, Mapping | tuple | list):
        pairs = dict(value)
    elif isinstance(value, str):
        pairs = {}
        for part in filter(None, (p.strip() for p in value.split(","))):
            key, sep, number = part.partition(":")
            if not sep:
                raise ValueError(f"reset step {part!r}: expected name:attempt")
            pairs[key.strip()] = number
    else:
        raise ValueError(f"expected steps such as cr:2,ctrl_y:3; got {value!r}")
    steps = dict(DEFAULT_RESET_STEPS)
    for key, number in pairs.items():
        if key not in DEFAULT_RESET_STEPS:
            known = ", ".join(DEFAULT_RESET_STEPS)
            raise ValueError(f"unknown reset step {key!r} (known: {known})")
        try:
            steps[key] = int(number)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"reset step {key}: attempt must be an integer") from exc
        if steps[key] < 0:
            raise ValueError(f"reset step {key}: attempt must be >= 0")
    return tuple(steps.items())


@dataclass(frozen=True)
class FastrakSettings(PolhemusSettings):
    """The FASTRAK's settings (config keys; CLI options use dashes)."""

    driver_model: ClassVar[str] = "fastrak"

    stations: int = setting(MAX_STATIONS, "active receivers", minimum=1,
                            maximum=MAX_STATIONS)
    format: str = setting("binary", "record format: binary floats (f) or ASCII (F)",
                          choices=("binary", "ascii"))
    units: str = setting("in", "device units: inches (U) or centimetres (u)",
                         choices=("in", "cm"))
    items: tuple[int, ...] = setting(DEFAULT_ITEMS, "output list per station (position, "
                                     "quaternion, space)", convert=item_list(FASTRAK_ITEMS))
    filter: str = setting("0.2,0.2,0.8,0.8", "x/v filter parameters F,FLOW,FHIGH,FACTOR "
                          "('' = leave as is)", convert=number_list(4))
    hemisphere: str = setting("", "hemisphere vector x,y,z sent with H per station "
                              "('' = none)", convert=number_list(3))
    accept_status_errors: bool = setting(False, "keep readings whose status character "
                                         "reports a BIT error")
    reset_steps: tuple[tuple[str, int], ...] = setting(
        tuple(DEFAULT_RESET_STEPS.items()),
        "attempt from which each reset step is sent (0 = never)", convert=parse_reset_steps)
    status_wait: float = setting(1.0, "longest wait for a status record", minimum=0.0,
                                 unit="s")


class FastrakDriver(PolhemusDriver):
    """Polhemus FASTRAK over RS-232 (one driver per unit: 3 units = 3 devices)."""

    model: ClassVar[str] = "fastrak"
    transport_kind: ClassVar[str] = "serial"
    has_position: ClassVar[bool] = True
    stream_commands: ClassVar[tuple[bytes, ...]] = (b"C",)
    stop_command: ClassVar[bytes] = b"c"

    settings_type: ClassVar[type[FastrakSettings]] = FastrakSettings
    settings_title: ClassVar[str] = "Polhemus FASTRAK"
    config: FastrakSettings

    def __init__(self, name: str, settings: Mapping[str, Any]) -> None:
        super().__init__(name, settings)
        self.status: bytes = b""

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

    def start_streaming(self, link: ByteLink) -> None:
        super().start_streaming(link)
        rate = getattr(link, "baudrate", None)  # the records' time on the wire
        if isinstance(rate, int | float) and rate > 0:
            self._decoder.set_line_rate(rate)

    def new_decoder(self) -> FastrakDecoder:
        cfg = self.config
        return FastrakDecoder(self.name, stations=cfg.stations, items=cfg.items,
                              binary=cfg.format == "binary", units=cfg.units,
                              faults=self.faults, max_range_m=cfg.max_range,
                              max_speed_m_s=cfg.max_speed,
                              max_turn_rate_rad_s=cfg.max_turn_rate,
                              accept_status_errors=cfg.accept_status_errors)
