"""Link kinds found through entry points (group ``mocapd.links``), as python-can finds
its interfaces: ``serial``, ``can`` and ``hid`` ship with mocapd, and a package can add a
kind without editing this one.

The entry points are read once per process; a link class is imported when its kind is
first opened (each pulls in its own library: pyserial, python-can, hidapi).
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Mapping
from importlib.metadata import EntryPoint, entry_points
from typing import Any

from mocapd.drivers.transports.errors import LinkSettingsError
from mocapd.drivers.transports.protocols import Link
from mocapd.entry_groups import forget, group_entry_points

LINK_GROUP = "mocapd.links"


def _entry_points() -> dict[str, EntryPoint]:
    return group_entry_points(LINK_GROUP, entry_points)


def refresh() -> None:
    """Forget what was read from the entry points (after installing a plugin in-process)."""
    forget(LINK_GROUP)
    link_class.cache_clear()


def link_kinds() -> tuple[str, ...]:
    """The registered link kinds, sorted (``("can", "hid", "serial")`` as shipped)."""
    return tuple(sorted(_entry_points()))


@functools.cache
def link_class(kind: str) -> type[Link]:
    """The class of link ``kind``; ``LinkSettingsError`` (one line) if unknown or broken."""
    ep = _entry_points().get(kind)
    if ep is None:
        known = ", ".join(link_kinds()) or "none registered"
        raise LinkSettingsError(f"unknown link kind {kind!r}; known: {known}")
    try:
        cls = ep.load()
    except Exception as exc:  # a plugin's import failure is reported, not a traceback
        raise LinkSettingsError(
            f"link kind {kind!r} unavailable: cannot import {ep.value}: "
            f"{type(exc).__name__}: {exc}") from exc
    if not isinstance(cls, type):
        raise LinkSettingsError(f"link kind {kind!r}: {ep.value} is not a class")
    return cls


def open_link(kind: str, settings: Mapping[str, Any]) -> Any:
    """Open a link of ``kind`` with ``settings`` as its constructor's keywords.

    Serial keys: ``port`` (any pyserial name or URL), ``baudrate``, ``bytesize``,
    ``parity``, ``stopbits``, ``xonxoff``, ``rtscts``, ``exclusive``, ``write_timeout``.
    CAN keys: ``interface``, ``channel``, ``bitrate``; every other key goes to
    ``can.Bus`` as is (``sleep_after_open``, ``receive_own_messages``...).
    HID keys: ``vendor_id`` and ``product_id`` (ints; ``serial_number`` optional) or
    ``path``; ``nonblocking``; ``hid_module`` (a replacement for ``hid``, for tests).

    Raises ``LinkSettingsError`` for an unknown kind or bad keys and the other
    ``LinkError`` kinds when opening fails.
    """
    cls = link_class(kind)
    options = dict(settings)
    try:
        inspect.signature(cls).bind(**options)
    except TypeError as exc:
        raise LinkSettingsError(f"bad {kind} link settings {sorted(options)}: {exc}") from exc
    return cls(**options)
