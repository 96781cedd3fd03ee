"""Transports: the links a ``DeviceDriver`` talks through (serial, CAN, USB HID).

A link owns one open port and nothing else: no threads, no protocol. Every failure is a
``LinkError`` with a text that names the port and the operating system's reason:

- ``LinkSettingsError``: the settings cannot work (unknown kind or interface, missing
  key); retrying will not help.
- ``LinkOpenError`` and its kinds ``PortNotFound``, ``PortPermissionDenied``,
  ``PortBusy``: the port could not be opened; it may appear later (hot plug).
- ``LinkLost``: an open port went away (unplugged adapter, closed pseudo-terminal,
  dropped socket).
- ``LinkClosed``: an operation on a link that was closed or cancelled by this process.

What drivers call on a link is typed by the protocols ``ByteLink`` (serial),
``MessageLink`` (CAN) and ``ReportLink`` (HID). Link kinds are entry points of the group
``mocapd.links`` (``mocapd.drivers.transports.kinds``); ``open_link(kind, settings)``
builds the link a driver's ``transport_kind`` names from a settings mapping (the
``[devices.<name>.link]`` table of the config, or CLI options). The link classes live in
their own modules (``serial_link``, ``can_link``, ``hid_link``), each importing its
library only when used.
"""

from __future__ import annotations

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
from mocapd.drivers.transports.kinds import link_class, link_kinds, open_link
from mocapd.drivers.transports.protocols import ByteLink, Link, MessageLink, ReportLink

__all__ = [
    "ByteLink",
    "Link",
    "LinkClosed",
    "LinkError",
    "LinkLost",
    "LinkOpenError",
    "LinkSettingsError",
    "MessageLink",
    "PortBusy",
    "PortNotFound",
    "PortPermissionDenied",
    "ReportLink",
    "link_class",
    "link_kinds",
    "open_error",
    "open_link",
]
