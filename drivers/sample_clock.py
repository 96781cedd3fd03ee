"""When a reading was measured, on the host's clock: a device clock mapped by its lower
envelope.

A driver knows two things about each reading:

- its time on the device's own clock (``device_ns``): the device's time stamp (LIBERTY /
  PATRIOT item 8, Xsens SampleTimeFine), or a count of measurement cycles times their
  period where the protocol implies one (a FASTRAK measures one station per 120 Hz
  cycle, in turn);
- the latest host time it can have been measured at (``upper_ns``): the host receive
  time of its bytes less the time the bytes after its first one took on the wire.

The host time of a reading is ``device_ns + offset``. Every reading's ``upper_ns -
device_ns`` is the offset plus that reading's delay (line, adapter, the host reading
late), which is never negative; the smallest over a sliding window is the best estimate
of the offset, so one promptly read record in the window is enough, however late the
others were read. The window (default 1 s) follows the drift between the two clocks;
a device clock that goes back or leaps forward (a reset, a corrupted stamp) starts the
estimate again. Where the device time is known only up to a whole number of rounds (a
FASTRAK's station order tells cycles modulo the station count, so records lost in a row
go uncounted), ``ambiguity_ns`` is that round: when :data:`CONFIRM` readings in a row
all come more than half a round later than the estimate says, the estimate starts again
from them (a late estimate corrects itself at the next promptly read reading).
"""

from __future__ import annotations

from collections import deque

#: Default span of device time over which the smallest delay is taken.
WINDOW_S = 1.0
#: A device-time step beyond this (or backwards) restarts the estimate.
MAX_STEP_S = 10.0
#: Readings in a row, all later than the estimate by half an ambiguity, that restart it.
CONFIRM = 8


class SampleClock:
    """Host sample times of one device clock's readings (module doc)."""

    def __init__(self, window_s: float = WINDOW_S, max_step_s: float = MAX_STEP_S,
                 ambiguity_ns: int | None = None) -> None:
        if window_s <= 0:
            raise ValueError("window_s must be > 0")
        self.window_ns = int(window_s * 1e9)
        self.max_step_ns = int(max_step_s * 1e9)
        self.ambiguity_ns = ambiguity_ns
        self._late = 0
        # (device_ns, upper_ns - device_ns), offsets increasing: the front is the minimum.
        self._window: deque[tuple[int, int]] = deque()
        self._last_device: int | None = None
        #: estimates restarted because the device clock went back or leapt forward
        self.restarts = 0

    def reset(self) -> None:
        """Forget the offset (a new stream)."""
        self._window.clear()
        self._last_device = None
        self._late = 0

    def stamp(self, device_ns: int, upper_ns: int) -> int:
        """The host time (ns) at which the reading at ``device_ns`` was measured."""
        last = self._last_device
        if last is not None and not 0 <= device_ns - last <= self.max_step_ns:
            self._window.clear()
            self.restarts += 1
        self._last_device = device_ns
        offset = upper_ns - device_ns
        window = self._window
        if window and self.ambiguity_ns:
            self._late = self._late + 1 if offset - window[0][1] > self.ambiguity_ns // 2 else 0
            if self._late >= CONFIRM:
                window.clear()
                self._late = 0
                self.restarts += 1
        while window and window[-1][1] >= offset:
            window.pop()
        window.append((device_ns, offset))
        while window[0][0] < device_ns - self.window_ns:
            window.popleft()
        return device_ns + window[0][1]


def wire_bound_ns(received_ns: int, bytes_after_start: int, byte_ns: float) -> int:
    """The latest host time a record can have been measured at: it began going out at
    least ``bytes_after_start`` byte times (``byte_ns`` each) before the last byte read
    at ``received_ns``."""
    return received_ns - round(bytes_after_start * byte_ns)


def byte_ns(baudrate: float, bits_per_byte: int = 10) -> float:
    """Nanoseconds one byte takes on a serial line (8N1: 10 bits)."""
    return bits_per_byte * 1e9 / float(baudrate)
