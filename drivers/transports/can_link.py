"""CAN link: any bus python-can has (socketcan, slcan, pcan, kvaser, vector, virtual...)."""

from __future__ import annotations

import errno
import logging
import time
from collections.abc import Callable
from typing import Any

import can

from mocapd.drivers.transports.errors import (
    LinkClosed,
    LinkError,
    LinkLost,
    LinkSettingsError,
    open_error,
)
from mocapd.drivers.transports.link_base import LinkBase

log = logging.getLogger(__name__)

# OS errors that mean the adapter or the interface is gone, not a transient hiccup.
_GONE = {errno.ENODEV, errno.ENXIO, errno.ENETDOWN, errno.EIO, errno.EBADF, errno.EPIPE}


class CanLink(LinkBase):
    """One open CAN bus: ``can.Bus(interface=..., channel=..., bitrate=..., **extra)``.

    ``extra`` goes to python-can unchanged (``sleep_after_open=0`` for a simulated slcan
    adapter in tests, ``receive_own_messages``, ``fd``...). Errors of python-can and of the
    OS become ``LinkError`` kinds naming the interface and channel.
    """

    kind = "can"
    close_errors = (can.CanError, OSError)

    def __init__(self, interface: str, channel: Any = None, bitrate: int | None = None, *,
                 bus_factory: Callable[..., can.BusABC] = can.Bus, **extra: Any) -> None:
        self.interface = interface
        self.channel = channel
        self.bitrate = bitrate
        self.received_ns = 0
        self._closed = False
        self._cancelled = False
        self.name = f"{interface}:{channel}"
        kwargs = dict(extra)
        if bitrate is not None:
            kwargs["bitrate"] = bitrate
        if interface == "slcan" and bus_factory is can.Bus:
            bus_factory = _fast_slcan
        try:
            self._bus = bus_factory(interface=interface, channel=channel, **kwargs)
        except can.CanInterfaceNotImplementedError as exc:
            raise LinkSettingsError(
                f"{self.name}: CAN interface not available: {exc}") from exc
        except (ValueError, TypeError) as exc:
            raise LinkSettingsError(f"{self.name}: bad CAN settings: {exc}") from exc
        except (can.CanError, OSError) as exc:
            code = _errno_of(exc)
            raise open_error(self.name, code, str(exc) or type(exc).__name__) from exc
        log.debug("opened CAN %s bitrate %s", self.name, bitrate)

    @property
    def bus(self) -> can.BusABC:
        """The python-can bus, for what the link does not wrap (filters, state)."""
        return self._bus

    def recv(self, timeout: float) -> can.Message | None:
        """The next message within ``timeout`` s, or None. ``LinkLost`` if the bus went away."""
        self._check_open()
        try:
            msg = self._bus.recv(timeout)
        except (can.CanError, OSError, ValueError) as exc:
            self._check_open()
            raise LinkLost(f"{self.name}: CAN bus lost: {exc}") from exc
        if msg is not None:
            self.received_ns = time.monotonic_ns()
        elif self._cancelled:
            raise LinkClosed(f"{self.name}: link cancelled")
        return msg

    def send(self, msg: can.Message, timeout: float | None = 1.0) -> None:
        """Transmit ``msg``. A full transmit queue is a ``LinkError``; a vanished adapter
        is ``LinkLost``."""
        self._check_open()
        try:
            self._bus.send(msg, timeout)
        except (can.CanError, OSError) as exc:
            self._check_open()
            code = _errno_of(exc)
            if code in _GONE or _serial_cause(exc):
                raise LinkLost(f"{self.name}: CAN bus lost on send: {exc}") from exc
            raise LinkError(f"{self.name}: CAN send failed: {exc}") from exc

    def _close_handle(self) -> None:
        self._bus.shutdown()


def _fast_slcan(*, interface: str, channel: Any, **kwargs: Any) -> can.BusABC:
    """python-can's slcan bus reading its port in blocks (``slcan_fast``): same wire."""
    from mocapd.drivers.transports.slcan_fast import FastSlcanBus

    return FastSlcanBus(channel=channel, **kwargs)


def _errno_of(exc: BaseException) -> int | None:
    """The OS error number behind a python-can error, looking through its cause chain."""
    seen: BaseException | None = exc
    while seen is not None:
        code = getattr(seen, "errno", None)
        if isinstance(code, int) and code > 0:
            return code
        code = getattr(seen, "error_code", None)
        if isinstance(code, int) and code > 0:
            return code
        seen = seen.__cause__ or seen.__context__
    return None


def _serial_cause(exc: BaseException) -> bool:
    """Whether a serial-port failure (slcan adapter unplugged) is behind ``exc``."""
    import serial

    seen: BaseException | None = exc
    while seen is not None:
        if isinstance(seen, serial.SerialException):
            return True
        seen = seen.__cause__ or seen.__context__
    return False

