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
others were read.

The two clocks drift apart (a device's crystal is some ten to a hundred ppm off the
host's), so the offset is a line in device time, not a constant: its slope (``skew``) is
fitted to the lower envelope over the last :data:`DRIFT_SPAN_S` of device time (the
smallest offset of each :data:`BIN_S` bin; least squares over all bins, then again over
the lower half of them so that bins read late throughout do not tilt it), once the bins
span :data:`MIN_DRIFT_SPAN_S`. The window's readings are moved along that line to the
newest one before the smallest is taken: a window-long old minimum no longer lags the
offset by the drift over the window (100 us a second at 100 ppm). A device clock that
goes back or leaps forward (a reset, a corrupted stamp) starts the offset estimate
again (the skew, a property of the two crystals, is kept).

Where the device time is known only up to a whole number of rounds (a FASTRAK's station
order tells cycles modulo the station count, so records lost in a row go uncounted),
``ambiguity_ns`` is that round: when :data:`CONFIRM` readings in a row
all come more than half a round later than the estimate says, the estimate starts again
from them (a late estimate corrects itself at the next promptly read reading).
"""

from __future__ import annotations

from collections import deque

import numpy as np

#: Default span of device time over which the smallest delay is taken.
WINDOW_S = 1.0
#: A device-time step beyond this (or backwards) restarts the estimate.
MAX_STEP_S = 10.0
#: Readings in a row, all later than the estimate by half an ambiguity, that restart it.
CONFIRM = 8
#: Device time over which the lower envelope's slope (the drift) is fitted.
DRIFT_SPAN_S = 30.0
#: Width of the bins whose smallest offsets the drift is fitted to.
BIN_S = 0.25
#: Span of bins needed before a drift is estimated (none before: offset only).
MIN_DRIFT_SPAN_S = 4.0
#: Largest drift believed (crystals are within some 100 ppm; beyond is a bad fit).
MAX_SKEW = 1e-3


class SampleClock:
    """Host sample times of one device clock's readings (module doc)."""

    def __init__(self, window_s: float = WINDOW_S, max_step_s: float = MAX_STEP_S,
                 ambiguity_ns: int | None = None, drift: bool = True) -> None:
        if window_s <= 0:
            raise ValueError("window_s must be > 0")
        self.window_ns = int(window_s * 1e9)
        self.max_step_ns = int(max_step_s * 1e9)
        self.ambiguity_ns = ambiguity_ns
        self._late = 0
        # Every reading of the window: (device_ns, upper_ns - device_ns).
        self._raw: deque[tuple[int, int]] = deque()
        # (device_ns, offset moved along the drift to the reference time), increasing
        # second members: the front is the minimum.
        self._window: deque[tuple[int, float]] = deque()
        self._last_device: int | None = None
        #: drift of the device clock against the host's: host ns per device ns, less 1
        self.skew = 0.0
        self._ref = 0  # device time the moved offsets are referred to
        self._bins: deque[tuple[int, int]] = deque()  # (device_ns, offset): bin minima
        self._bin: tuple[int, int, int] | None = None  # (bin index, device_ns, offset)
        self.bin_ns = int(BIN_S * 1e9)
        #: whether the drift is estimated (False: the offset only, as a constant)
        self.drift = drift
        #: estimates restarted because the device clock went back or leapt forward
        self.restarts = 0

    def reset(self) -> None:
        """Forget the offset and the drift (a new stream, maybe another device)."""
        self._clear()
        self._last_device = None
        self._late = 0
        self.skew = 0.0

    def _clear(self) -> None:
        self._raw.clear()
        self._window.clear()
        self._bins.clear()
        self._bin = None

    def stamp(self, device_ns: int, upper_ns: int) -> int:
        """The host time (ns) at which the reading at ``device_ns`` was measured."""
        last = self._last_device
        if last is not None and not 0 <= device_ns - last <= self.max_step_ns:
            self._clear()
            self.restarts += 1
        self._last_device = device_ns
        offset = upper_ns - device_ns
        window = self._window
        if window and self.ambiguity_ns:
            estimate = window[0][1] + self.skew * (device_ns - self._ref)
            self._late = self._late + 1 if offset - estimate > self.ambiguity_ns // 2 else 0
            if self._late >= CONFIRM:
                self._clear()
                self._late = 0
                self.restarts += 1
        if not window:
            self._ref = device_ns
        if self.drift:
            self._note_bin(device_ns, offset)
        raw = self._raw
        raw.append((device_ns, offset))
        while raw[0][0] < device_ns - self.window_ns:
            raw.popleft()
        moved = offset - self.skew * (device_ns - self._ref)
        while window and window[-1][1] >= moved:
            window.pop()
        window.append((device_ns, moved))
        while window[0][0] < device_ns - self.window_ns:
            window.popleft()
        return device_ns + round(window[0][1] + self.skew * (device_ns - self._ref))

    # -- drift ---------------------------------------------------------------------------

    def _note_bin(self, device_ns: int, offset: int) -> None:
        index = device_ns // self.bin_ns
        current = self._bin
        if current is not None and current[0] == index:
            if offset < current[2]:
                self._bin = (index, device_ns, offset)
            return
        self._bin = (index, device_ns, offset)
        if current is None:
            return
        bins = self._bins
        bins.append(current[1:])
        while bins[0][0] < device_ns - DRIFT_SPAN_S * 1e9:
            bins.popleft()
        if bins[-1][0] - bins[0][0] >= MIN_DRIFT_SPAN_S * 1e9:
            self._set_skew(_lower_slope(bins))

    def _set_skew(self, skew: float) -> None:
        """A new drift: the window's readings moved along it again."""
        self.skew = max(-MAX_SKEW, min(MAX_SKEW, skew))
        window = self._window
        window.clear()
        if not self._raw:
            return
        self._ref = ref = self._raw[-1][0]
        for device_ns, offset in self._raw:
            moved = offset - self.skew * (device_ns - ref)
            while window and window[-1][1] >= moved:
                window.pop()
            window.append((device_ns, moved))


def _lower_slope(points: deque[tuple[int, int]]) -> float:
    """The slope of a line under most of ``points`` (device_ns, offset): least squares,
    then least squares over the points on or below that line (the lower half or so)."""
    x = np.array([p[0] for p in points], dtype=np.float64)
    y = np.array([p[1] for p in points], dtype=np.float64)
    x -= x[0]
    y -= y[0]
    slope, intercept = np.polyfit(x, y, 1)
    below = y - (slope * x + intercept) <= 0
    if below.sum() >= 3 and np.ptp(x[below]) > 0:
        slope = np.polyfit(x[below], y[below], 1)[0]
    return float(slope)


def wire_bound_ns(received_ns: int, bytes_after_start: int, byte_ns: float) -> int:
    """The latest host time a record can have been measured at: it began going out at
    least ``bytes_after_start`` byte times (``byte_ns`` each) before the last byte read
    at ``received_ns``."""
    return received_ns - round(bytes_after_start * byte_ns)


def byte_ns(baudrate: float, bits_per_byte: int = 10) -> float:
    """Nanoseconds one byte takes on a serial line (8N1: 10 bits)."""
    return bits_per_byte * 1e9 / float(baudrate)
