"""FROZEN copy of the hosted read path before issue 12's per-frame savings: the
``HostedStream`` of ``mocapd.drivers.device`` (VMIN lowered to 1 before a read above
64, set after every read) and ``SerialLink.read`` of
``mocapd.drivers.transports.serial_link`` (every read through pyserial).

Do not edit: ``test_hosted_read_equivalence.py`` runs this implementation and the current
one side by side on ptys and requires the same bytes, frames, faults, reads and VMINs.
"""

# ruff: noqa

from __future__ import annotations

import contextlib
import math
import threading
import time
from typing import Any

import serial

from mocapd.drivers.device import _VMIN_MAX, _VMIN_WHOLE_READ, WAKE_AHEAD_S, Device
from mocapd.drivers.transports import Link
from mocapd.drivers.transports.errors import LinkClosed, LinkLost
from mocapd.drivers.transports.serial_link import SerialLink, _reason

try:
    import termios
except ImportError:  # not a POSIX system: hosted ports are read chunk by chunk
    termios = None  # type: ignore[assignment]


class HostedStream:
    """A device's streaming phase while its host's thread reads the port.

    The host registers :attr:`fd`, calls :meth:`on_readable` when it is readable and
    :meth:`check` once per iteration; when either returns False it unregisters the fd and
    then calls :meth:`finish` (only then may the reader thread touch the link again).

    A serial port trickles a frame in over milliseconds (a 12-bird Flock frame: 15.6 ms
    at 115200 baud), and its descriptor is readable as soon as a byte is in. When the
    driver knows how many bytes the next frame still needs (``bytes_to_frame``), the
    port's ``VMIN`` is set to that after each read (at most 255): a non-canonical tty's
    ``poll`` then reports readable only once that many bytes are in (a hang-up is
    reported at once), so the host reads a frame once or twice instead of once per chunk
    (twice when the frame still needs more than ``2 * WAKE_AHEAD_S`` of the line: a
    first read :data:`WAKE_AHEAD_S` before its end, which only frames bytes). A VMIN
    above 64 is lowered to 1 for the read itself (above 64 Linux hands a non-blocking
    read 64 bytes at a time and pyserial would wait for the rest). :meth:`finish` puts
    ``VMIN`` back before the reader thread takes the port again.
    """

    def __init__(self, device: Device, link: Link, fd: int) -> None:
        self.device = device
        self.name = device.name
        self.link = link
        self.fd = fd
        self.delivered = False
        self.valid = False
        #: why the host handed the stream back: a watchdog reason, or "" (stop, host gone)
        self.stalled = ""
        #: the error a read raised (re-raised in the reader thread)
        self.error: BaseException | None = None
        self.done = threading.Event()
        self._watchdog_ns = int(device.watchdog_s * 1e9)
        self._last_valid = time.monotonic_ns()
        self._ended = False
        #: reads by the host, and whether the last one delivered frames
        self.reads = 0
        self.fresh = False
        #: the port's termios attributes once its VMIN was changed, the VMIN set, the
        #: one to restore; ``_vmin_unusable``: not a tty that honours VMIN in poll
        self._attrs: list[Any] | None = None
        self._vmin = 0
        self._vmin_before = 0
        self._vmin_unusable = termios is None
        #: bytes the line carries in WAKE_AHEAD_S
        baudrate = getattr(link, "baudrate", None)
        rate = baudrate if isinstance(baudrate, int) and baudrate > 0 else 115200
        self._ahead = math.ceil(rate / 10 * WAKE_AHEAD_S)

    def on_readable(self) -> bool:
        """Read and deliver what the port has (host thread); False: hand it back."""
        self.fresh = False
        if self._ended:
            return False
        self.reads += 1
        driver = self.device.driver
        if self._vmin > _VMIN_WHOLE_READ:
            self._set_vmin(1)  # else a read returns 64 bytes (Linux) and pyserial waits
        try:
            frames = driver.read_frames(self.link, 0.0)
        except Exception as exc:  # LinkLost, DeviceError...: the reader thread handles it
            self.error = exc
            self._ended = True
            return False
        if frames:
            now = time.monotonic_ns()
            if any(frame.valid.any() for frame in frames):
                self._last_valid = now
                self.valid = True
            self.delivered = True
            self.fresh = True
            self.device._deliver(frames, now)
        if not self._vmin_unusable:
            wanted = max(1, int(driver.bytes_to_frame()))
            if wanted > 2 * self._ahead:
                wanted -= self._ahead  # a read shortly before the frame's end (framing)
            self._set_vmin(min(wanted, _VMIN_MAX))
        return True

    def _set_vmin(self, n: int) -> None:
        """Have the port report readable once ``n`` bytes are in (its VMIN)."""
        if n == self._vmin or (self._attrs is None and n == 1) or self._vmin_unusable:
            return
        try:
            attrs = self._attrs
            if attrs is None:
                attrs = termios.tcgetattr(self.fd)
                cc = attrs[6]
                # poll honours VMIN only in non-canonical mode without VTIME
                if attrs[3] & termios.ICANON or cc[termios.VTIME]:
                    self._vmin_unusable = True
                    return
                self._vmin_before = self._vmin = int(cc[termios.VMIN])
                self._attrs = attrs
                if n == self._vmin:
                    return
            attrs[6][termios.VMIN] = n
            termios.tcsetattr(self.fd, termios.TCSANOW, attrs)
            self._vmin = n
        except (termios.error, OSError, TypeError, ValueError):
            self._vmin_unusable = True  # not a tty (or gone): read each chunk as it comes

    def _restore_vmin(self) -> None:
        attrs = self._attrs
        if attrs is None or self._vmin == self._vmin_before:
            return
        attrs[6][termios.VMIN] = self._vmin_before
        with contextlib.suppress(termios.error, OSError, ValueError):
            termios.tcsetattr(self.fd, termios.TCSANOW, attrs)
        self._vmin = self._vmin_before

    def check(self, now_ns: int) -> bool:
        """The watchdog and the stop (host thread, every iteration); False: hand it back."""
        if self._ended or self.device._stop.is_set():
            return False
        if now_ns - self._last_valid > self._watchdog_ns:
            self.stalled = f"no valid reading for {self.device.watchdog_s:g} s"
            return False
        return True

    def timeout_s(self, now_ns: int) -> float:
        """Seconds until :meth:`check` must run again (the watchdog's deadline)."""
        return max(0.0, (self._last_valid + self._watchdog_ns - now_ns) / 1e9)

    def finish(self) -> None:
        """The host let go of the port (its fd unregistered): its VMIN as it was, then
        wake the reader thread."""
        self._ended = True
        if not self.done.is_set():
            self._restore_vmin()
        self.done.set()


class ReferenceSerialLink(SerialLink):
    """``SerialLink`` with its read as it was (pyserial's ``in_waiting`` and ``read``)."""

    def read(self, size: int, timeout: float) -> bytes:
        """Up to ``size`` bytes, waiting at most ``timeout`` s for the first; ``b""`` if none.

        Raises ``LinkLost`` when the port went away, ``LinkClosed`` after ``close``/``cancel``.
        """
        self._check_open()
        s = self._serial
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
        elif self._cancelled.is_set():
            raise LinkClosed(f"{self.port}: link cancelled")
        return bytes(data)
