"""Serial link: any port name or URL pyserial knows, with errors a user can act on."""

from __future__ import annotations

import contextlib
import logging
import os
import time
from collections.abc import Callable
from typing import Any

import serial

from mocapd.drivers.transports.errors import LinkClosed, LinkError, LinkLost, open_error
from mocapd.drivers.transports.link_base import LinkBase

try:
    from serial.serialposix import Serial as _PosixSerial
except ImportError:  # not a POSIX system: every read goes through pyserial
    _PosixSerial = None

log = logging.getLogger(__name__)


class SerialLink(LinkBase):
    """One open serial port: a device node, a pty path or a URL (``socket://``, ``rfc2217://``,
    ``loop://``), opened with ``serial.serial_for_url`` at 8N1 by default.

    ``read`` waits at most ``timeout`` seconds for the first byte and then returns at once
    with whatever else is already buffered (up to ``size``): a driver gets data as soon as
    it arrives instead of waiting for ``size`` bytes. A read that does not wait
    (``timeout`` 0, as a stream host's) of a device node or pty is one ``os.read`` of
    pyserial's non-blocking descriptor; anything but data or "nothing there" goes the
    pyserial way, so errors are pyserial's.

    Not thread-safe, except ``cancel`` which another thread may call to abort a read.
    """

    kind = "serial"
    close_errors = (serial.SerialException, OSError)

    def __init__(self, port: str, baudrate: int = 115200, *, bytesize: int = 8,
                 parity: str = "N", stopbits: float = 1, xonxoff: bool = False,
                 rtscts: bool = False, exclusive: bool = True, write_timeout: float = 2.0,
                 serial_for_url: Callable[..., Any] = serial.serial_for_url) -> None:
        self.port = str(port)
        self.received_ns = 0
        self._timeout: float | None = 0.0
        self._rts_unsupported_logged = False
        self._closed = False
        #: set by ``cancel`` (a plain flag: a read looks at it without a call)
        self._cancelled = False
        options: dict[str, Any] = dict(
            baudrate=baudrate, bytesize=bytesize, parity=parity, stopbits=stopbits,
            xonxoff=xonxoff, rtscts=rtscts, timeout=self._timeout, write_timeout=write_timeout,
        )
        if exclusive and "://" not in self.port:
            # An advisory lock: a second mocapd (or a terminal program) gets "busy", not
            # half the bytes.
            options["exclusive"] = True
        try:
            self._serial = serial_for_url(self.port, **options)
        except ValueError as exc:
            from mocapd.drivers.transports.errors import LinkSettingsError

            raise LinkSettingsError(f"{self.port}: bad serial settings: {exc}") from exc
        except (serial.SerialException, OSError) as exc:
            code = getattr(exc, "errno", None)
            raise open_error(self.port, code, _reason(exc)) from exc
        #: pyserial's own POSIX port, whose descriptor it opened non-blocking
        self._direct = _PosixSerial is not None and type(self._serial) is _PosixSerial
        #: that descriptor while the link is open and not cancelled (None: not such a
        #: port, or closed or cancelled): what :meth:`direct_read` offers a reader
        self.direct_fd: int | None = self._serial.fd if self._direct else None
        log.debug("opened %s at %s baud", self.port, baudrate)

    @property
    def baudrate(self) -> int:
        return int(self._serial.baudrate)

    def fileno(self) -> int | None:
        """The port's file descriptor for a poller: readable when :meth:`read` returns bytes
        at once. None for a URL port (``loop://``, ``socket://``: pyserial may buffer)."""
        if "://" in self.port or self._closed:
            return None
        try:
            return int(self._serial.fileno())
        except (AttributeError, TypeError, ValueError, OSError, serial.SerialException):
            return None

    def read(self, size: int, timeout: float) -> bytes:
        """Up to ``size`` bytes, waiting at most ``timeout`` s for the first; ``b""`` if none.

        Raises ``LinkLost`` when the port went away, ``LinkClosed`` after ``close``/``cancel``.
        """
        if self._closed or self._cancelled:
            self._check_open()
        s = self._serial
        if timeout == 0 and self._direct:
            fd = s.fd
            if fd is not None:
                try:
                    data = os.read(fd, size)
                except BlockingIOError:
                    data = None  # nothing there
                except (OSError, TypeError):
                    data = b""  # pyserial's read below says what it is
                if data:
                    self.received_ns = time.monotonic_ns()
                    return data
                if data is None:
                    if self._cancelled:
                        raise LinkClosed(f"{self.port}: link cancelled")
                    return b""
        try:
            waiting = s.in_waiting
            if waiting:
                data = s.read(min(waiting, size))
            else:
                if timeout != self._timeout:
                    s.timeout = timeout
                    self._timeout = timeout
                data = s.read(1)
                if data and size > 1:
                    more = s.in_waiting
                    if more:
                        data += s.read(min(more, size - 1))
        except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
            # TypeError/AttributeError: pyserial's fd became None under a concurrent close.
            self._check_open()
            raise LinkLost(f"{self.port}: port lost: {_reason(exc)}") from exc
        if data:
            self.received_ns = time.monotonic_ns()
        elif self._cancelled:
            raise LinkClosed(f"{self.port}: link cancelled")
        return bytes(data)

    def direct_read(self) -> tuple[SerialLink, None]:
        """For a stream reader that reads what is there itself (the Flock driver's, in
        the daemon loop): this link, whose :attr:`direct_fd` it may ``os.read`` (4096
        bytes at most) while that is not None, stamping :attr:`received_ns` when it
        gets data, and whose :meth:`read` it calls for anything else (an error, nothing
        there, ``direct_fd`` None); no tap (the second item: something whose
        ``tapped`` is true while the bytes must go through :meth:`read`)."""
        return self, None

    def write(self, data: bytes) -> None:
        """Send all of ``data``; raises ``LinkLost`` if the port went away, ``LinkError``
        if the device did not take the bytes within the write timeout."""
        self._check_open()
        try:
            self._serial.write(data)
        except serial.SerialTimeoutException as exc:
            raise LinkError(f"{self.port}: write timed out ({len(data)} bytes)") from exc
        except (serial.SerialException, OSError) as exc:
            self._check_open()
            raise LinkLost(f"{self.port}: port lost on write: {_reason(exc)}") from exc

    def reset_input_buffer(self) -> None:
        """Discard bytes received but not read yet."""
        self._check_open()
        try:
            self._serial.reset_input_buffer()
        except (serial.SerialException, OSError) as exc:
            raise LinkLost(f"{self.port}: port lost: {_reason(exc)}") from exc

    def set_rts(self, level: bool) -> bool:
        """Drive the RTS line; False (logged once, at debug) where the port has no modem
        lines, as a pseudo-terminal or a cable with only TX/RX/GND wired to a USB adapter
        without them."""
        self._check_open()
        try:
            self._serial.rts = bool(level)
        except (serial.SerialException, OSError, ValueError) as exc:
            if not self._rts_unsupported_logged:
                log.debug("%s: no RTS line (%s); modem-line control skipped", self.port,
                          _reason(exc))
                self._rts_unsupported_logged = True
            return False
        return True

    def cancel(self) -> None:
        """From another thread: abort a blocking read; later reads raise ``LinkClosed``."""
        self._cancelled = True
        self.direct_fd = None
        cancel_read = getattr(self._serial, "cancel_read", None)
        if cancel_read is not None:
            with contextlib.suppress(serial.SerialException, OSError, NotImplementedError):
                cancel_read()

    @property
    def label(self) -> str:
        return self.port

    def close(self) -> None:
        """Close the port (idempotent); a direct reader stops at once."""
        self.direct_fd = None
        super().close()

    def _close_handle(self) -> None:
        self.direct_fd = None
        self._serial.close()


def _reason(exc: BaseException) -> str:
    """The OS reason of a pyserial error without pyserial's repeated prefix."""
    text = str(exc) or type(exc).__name__
    return text
