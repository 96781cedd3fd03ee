"""An SLCAN bus that reads the serial port in blocks: python-can's ``slcan`` interface, faster.

python-can's ``slcanBus`` reads its serial port one byte per call and polls with a 1 ms
port timeout. At 12 Xsens nodes x 100 Hz (about 33 kB/s of ASCII frames) that costs
tens of thousands of reads a second, and a loaded host falls behind the adapter: samples
are lost in the kernel buffer. This subclass changes only how bytes come in: it waits on
the port's file descriptor with ``select`` and takes everything waiting in one read,
then hands out the terminated SLCAN strings one by one. Parsing, sending, bit-rate and
open/close commands are python-can's own, so the wire behaviour is unchanged.

It stands in for ``interface = "slcan"`` in a ``CanLink`` (see docs/devices/xsens-can.md).
"""

from __future__ import annotations

import select
import time

from can.exceptions import error_check
from can.interfaces.slcan import slcanBus

#: Largest block taken from the port in one read.
_READ_BLOCK = 65536


class FastSlcanBus(slcanBus):
    """``can.interfaces.slcan.slcanBus`` with block reads of the serial port."""

    def _read(self, timeout: float | None) -> str | None:
        """The next SLCAN string (with its ``\\r`` or ``\\a`` terminator), or None once
        ``timeout`` seconds have passed without one (None: wait for ever)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with error_check("Could not read from serial device"):
            while True:
                string = self._take_string()
                if string is not None:
                    return string
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return None
                self._fill(left)

    def _take_string(self) -> str | None:
        """Cut the first terminated string off the buffer, if there is one."""
        ends = [i for i in (self._buffer.find(self._OK), self._buffer.find(self._ERROR))
                if i >= 0]
        if not ends:
            return None
        end = min(ends) + 1
        string = self._buffer[:end].decode()
        del self._buffer[:end]
        return string

    def _fill(self, timeout: float | None) -> None:
        """Wait up to ``timeout`` s for bytes and append all that are waiting."""
        port = self.serialPortOrig
        try:
            fd = port.fileno()
        except Exception:  # a port without a descriptor (a URL handler): poll it
            fd = None
        if fd is not None:
            ready, _, _ = select.select([fd], [], [], timeout)
            if not ready:
                return
            waiting = port.in_waiting
            self._buffer.extend(port.read(max(1, min(waiting, _READ_BLOCK))))
            return
        waiting = port.in_waiting
        if waiting:
            self._buffer.extend(port.read(min(waiting, _READ_BLOCK)))
        else:
            self._buffer.extend(port.read(1))  # waits the port's own timeout
