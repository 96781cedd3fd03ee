"""Transports: the links a ``DeviceDriver`` talks through (serial, CAN, USB HID).

A link owns one open port and nothing else: no threads, no protocol. Every failure is a
``LinkError`` with a text that names the port and the operating system's reason:

- ``LinkSettingsError``: the settings cannot work (unknown interface, missing key);
  retrying will not help.
- ``LinkOpenError`` and its kinds ``PortNotFound``, ``PortPermissionDenied``,
  ``PortBusy``: the port could not be opened; it may appear later (hot plug).
- ``LinkLost``: an open port went away (unplugged adapter, closed pseudo-terminal,
  dropped socket).
- ``LinkClosed``: an operation on a link that was closed or cancelled by this process.

``open_link(kind, settings)`` builds the link a driver's ``transport_kind`` names from a
settings mapping (the ``[devices.<name>.link]`` table of the config, or CLI options).
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from mocapd.drivers.transports.errors import (
    LinkClosed,
    LinkError,
    LinkLost,
    LinkOpenError,
    LinkSettingsError,
    PortBusy,
    PortNotFound,
    PortPermissionDenied,
    open_error,
)

if TYPE_CHECKING:
    from mocapd.drivers.transports.can_link import CanLink
    from mocapd.drivers.transports.hid_link import HidLink
    from mocapd.drivers.transports.serial_link import SerialLink

__all__ = [
    "LINK_KINDS",
    "CanLink",
    "HidLink",
    "LinkClosed",
    "LinkError",
    "LinkLost",
    "LinkOpenError",
    "LinkSettingsError",
    "PortBusy",
    "PortNotFound",
    "PortPermissionDenied",
    "SerialLink",
    "open_error",
    "open_link",
]


LINK_KINDS = ("serial", "can", "hid")


def open_link(kind: str, settings: Mapping[str, Any]) -> Any:
    """Open the link of ``kind`` (``"serial"``, ``"can"``, ``"hid"``) from ``settings``.

    Serial keys: ``port`` (any pyserial name or URL), ``baudrate``, ``bytesize``,
    ``parity``, ``stopbits``, ``xonxoff``, ``rtscts``, ``exclusive``, ``write_timeout``.
    CAN keys: ``interface``, ``channel``, ``bitrate``; every other key goes to
    ``can.Bus`` as is (``sleep_after_open``, ``receive_own_messages``...).
    HID keys: ``vendor_id`` and ``product_id`` (ints; ``serial_number`` optional) or
    ``path``; ``nonblocking``; ``hid_module`` (a replacement for ``hid``, for tests).

    Raises ``LinkSettingsError`` for an unknown kind or bad keys and the other
    ``LinkError`` kinds when opening fails.
    """
    options = dict(settings)
    if kind == "serial":
        from mocapd.drivers.transports.serial_link import SerialLink

        return _construct(SerialLink, kind, options)
    if kind == "can":
        from mocapd.drivers.transports.can_link import CanLink

        return _construct(CanLink, kind, options)
    if kind == "hid":
        from mocapd.drivers.transports.hid_link import HidLink

        return _construct(HidLink, kind, options)
    raise LinkSettingsError(f"unknown link kind {kind!r}; known: {', '.join(LINK_KINDS)}")


def _construct(cls: type, kind: str, options: dict[str, Any]) -> Any:
    try:
        inspect.signature(cls).bind(**options)
    except TypeError as exc:
        raise LinkSettingsError(f"bad {kind} link settings {sorted(options)}: {exc}") from exc
    return cls(**options)


def __getattr__(name: str) -> Any:
    # The link classes import pyserial / python-can / hidapi; load each on first use only.
    if name == "SerialLink":
        from mocapd.drivers.transports.serial_link import SerialLink

        return SerialLink
    if name == "CanLink":
        from mocapd.drivers.transports.can_link import CanLink

        return CanLink
    if name == "HidLink":
        from mocapd.drivers.transports.hid_link import HidLink

        return HidLink
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
