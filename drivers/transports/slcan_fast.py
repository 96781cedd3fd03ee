"""An SLCAN bus that reads the serial port in blocks: python-can's ``slcan`` interface, faster.

python-can's ``slcanBus`` reads its serial port one byte per call and polls with a 1 ms
port timeout. At 12 Xsens nodes x 100 Hz (about 70 kB/s of ASCII frames) that costs
tens of thousands of reads a second, and a loaded host falls behind the adapter: samples
are lost in the kernel buffer. This subclass changes only how bytes come in: it waits on
the port's file descriptor with ``select``, takes everything waiting in one ``read``,
cuts the block into its terminated SLCAN strings at once and hands them out one by one
(a string costs a deque pop, not a scan of the buffer), and parses the classic data
frames a sensor bus sends (``t``, ``T``) on a short path. Every other string (remote and
FD frames, replies), sending, bit-rate and open/close commands are python-can's own, so
the wire behaviour is unchanged.

It stands in for ``interface = "slcan"`` in a ``CanLink`` (see docs/devices/xsens-can.md).
"""

from __future__ import annotations

import os
import re
import select
import time
from collections import deque
from typing import Any

import serial
from can import Message
from can.exceptions import error_check
from can.interfaces.slcan import slcanBus

#: Largest block taken from the port in one read.
_READ_BLOCK = 65536
#: One SLCAN string with its terminator: ``\r`` (a frame, an OK reply) or ``\a`` (error).
_STRING = re.compile(r"[^\r\a]*[\r\a]")
#: The data length codes of a classic CAN frame.
_CLASSIC_DLC = frozenset("012345678")


class FastSlcanBus(slcanBus):
    """``can.interfaces.slcan.slcanBus`` with block reads of the serial port."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        #: terminated strings cut off the buffer, not handed out yet
        self._strings: deque[str] = deque()
        super().__init__(*args, **kwargs)

    def _read(self, timeout: float | None) -> str | None:
        """The next SLCAN string (with its ``\\r`` or ``\\a`` terminator), or None once
        ``timeout`` seconds have passed without one (None: wait for ever)."""
        strings = self._strings
        if strings:
            return strings.popleft()
        deadline = None if timeout is None else time.monotonic() + timeout
        with error_check("Could not read from serial device"):
            while True:
                left = None if deadline is None else max(0.0, deadline - time.monotonic())
                self._fill(left)
                if strings:
                    return strings.popleft()
                if left is not None and left <= 0:
                    return None

    def _recv_internal(self, timeout: float | None) -> tuple[Message | None, bool]:
        """python-can's parse, with a short path for the data frames a bus of sensors
        sends (``t``: 11-bit, ``T``: 29-bit); every other string goes to python-can's."""
        if self._queue.qsize():  # replies python-can queued while waiting for another
            return super()._recv_internal(timeout)
        string = self._read(timeout)
        if not string:
            return None, False
        kind = string[0]
        try:
            if kind == "t" and string[4] in _CLASSIC_DLC:
                dlc = int(string[4])
                can_id, data, extended = int(string[1:4], 16), string[5:5 + 2 * dlc], False
            elif kind == "T" and string[9] in _CLASSIC_DLC:
                dlc = int(string[9])
                can_id, data, extended = int(string[1:9], 16), string[10:10 + 2 * dlc], True
            else:
                kind = ""
        except (IndexError, ValueError):
            kind = ""
        if not kind:
            self._strings.appendleft(string)  # python-can parses (or refuses) it
            return super()._recv_internal(timeout)
        return Message(arbitration_id=can_id, is_extended_id=extended,
                       timestamp=time.time(), dlc=dlc,
                       data=bytearray.fromhex(data)), False

    def flush(self) -> None:
        """Drop what was received and not handed out (python-can's flush, and the cut
        strings)."""
        self._strings.clear()
        super().flush()

    def _fill(self, timeout: float | None) -> None:
        """Wait up to ``timeout`` s for bytes, take all that are waiting and cut the
        complete strings off the buffer."""
        port = self.serialPortOrig
        try:
            fd = port.fileno()
        except Exception:  # a port without a descriptor (a URL handler): poll it
            fd = None
        if fd is None:
            waiting = port.in_waiting
            data = port.read(min(waiting, _READ_BLOCK) if waiting else 1)  # port timeout
        else:
            ready, _, _ = select.select([fd], [], [], timeout)
            if not ready:
                return
            data = self._read_block(fd)
        if not data:
            return
        buffer = self._buffer
        buffer += data
        end = max(buffer.rfind(b"\r"), buffer.rfind(b"\a")) + 1
        if end:
            self._strings.extend(_STRING.findall(buffer[:end].decode()))
            del buffer[:end]

    @staticmethod
    def _read_block(fd: int) -> bytes:
        """Everything waiting on ``fd`` (up to a block), as pyserial's read would fail."""
        try:
            data = os.read(fd, _READ_BLOCK)
        except BlockingIOError:
            return b""
        except OSError as exc:
            raise serial.SerialException(f"read failed: {exc}") from exc
        if not data:  # readable but empty: the device is gone (pyserial says the same)
            raise serial.SerialException("device reports readiness to read but returned no "
                                         "data (device disconnected?)")
        return data
