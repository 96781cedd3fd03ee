"""The errors of every link, each with a text that names the port and the reason."""

from __future__ import annotations

import errno
import os


class LinkError(Exception):
    """A transport failed; the message names the port and the reason."""


class LinkSettingsError(LinkError):
    """The link settings are wrong (unknown interface, missing or unknown key)."""


class LinkOpenError(LinkError):
    """The port could not be opened (it may exist later)."""


class PortNotFound(LinkOpenError):
    """No such port (not plugged in, wrong name)."""


class PortPermissionDenied(LinkOpenError):
    """The port exists but this user may not open it (e.g. not in group ``dialout``)."""


class PortBusy(LinkOpenError):
    """Another process holds the port."""


class LinkLost(LinkError):
    """An open port went away (hot unplug, closed pseudo-terminal, dropped connection)."""


class LinkClosed(LinkError):
    """The link was closed or cancelled by this process."""


_NOT_FOUND = {errno.ENOENT, errno.ENODEV, errno.ENXIO}
_DENIED = {errno.EACCES, errno.EPERM}
_BUSY = {errno.EBUSY, errno.EAGAIN, errno.EWOULDBLOCK}


def open_error(port: str, code: int | None, reason: str) -> LinkOpenError:
    """The ``LinkOpenError`` kind that an OS error number means, with a clear text."""
    if code in _NOT_FOUND:
        cls: type[LinkOpenError] = PortNotFound
        hint = "no such port"
    elif code in _DENIED:
        cls = PortPermissionDenied
        hint = "permission denied (is the user in the port's group, e.g. dialout?)"
    elif code in _BUSY:
        cls = PortBusy
        hint = "port busy (another process has it open)"
    else:
        cls = LinkOpenError
        hint = "could not open"
    if code is not None and code > 0:
        reason = os.strerror(code)
    return cls(f"{port}: {hint} ({reason})")
