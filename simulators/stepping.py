"""Simulated devices stepped in-process, on a clock the caller owns: no pty, no thread.

The servers (``pty_server``, ``slcan``) run a device on the wall clock in a thread of
their own, which is what a host's transport needs. A test or an evaluation that wants
results independent of the machine's load steps the same state machines itself:

- :class:`StepClock` is the one clock of such a run. It reads the wall clock while a
  host handshake needs real waits, and becomes virtual (:meth:`StepClock.go_virtual`):
  from then on time only moves when the caller advances it, so a loaded machine is
  slower but measures exactly what a quiet one measures.
- :class:`SerialStepper` runs a :class:`SimulatedSerialDevice` with the UART pacing of
  the pty server (``baudrate / 10`` bytes per second) and returns the bytes that are on
  the wire by a given time. :class:`SteppedSerialLink` gives it the shape of a driver's
  serial link (``read``, ``write``, ``reset_input_buffer``, ``set_rts``,
  ``received_ns``), so the real driver handshake runs against it.
- :class:`CanBusStepper` runs a ``CanBusModel`` (the nodes of a simulated bus) with the
  arbitration and bit timing of the SLCAN adapter and returns the frames whose
  transmission ended by a given time.

Bytes and frames come out of the simulators' own encoders; what reads them (a driver's
decoder) is the caller's business.
"""

from __future__ import annotations

import time
from collections import deque

from mocapd.simulators.base import SimulatedSerialDevice
from mocapd.simulators.pty_server import BITS_PER_BYTE
from mocapd.simulators.slcan import CanBusModel, CanFrame, frame_bits

#: the most device deadlines one :meth:`SerialStepper.advance` runs (a device that does
#: not move its deadline on must not hang the caller)
_MAX_STEPS = 100_000
#: the shortest wait of a stepped link for a device that is due but silent (as the pty
#: server's poll timeout floor)
_MIN_WAIT_S = 5e-4


class StepClock:
    """Monotonic seconds: the wall clock until :meth:`go_virtual`, then virtual time that
    moves only by :meth:`advance` / :meth:`sleep` (starting where the wall clock was).

    ``start``: virtual from the outset, at ``start`` seconds (a run that must measure the
    same on every machine and every run, handshakes included: a driver waiting on a
    :class:`SteppedSerialLink` measures its waits on this clock).
    """

    def __init__(self, start: float | None = None) -> None:
        self._virtual: float | None = None if start is None else float(start)

    @property
    def virtual(self) -> bool:
        """Whether time has stopped following the wall clock."""
        return self._virtual is not None

    def now(self) -> float:
        """The current time, seconds."""
        return time.monotonic() if self._virtual is None else self._virtual

    def now_ns(self) -> int:
        """The current time, integer nanoseconds (the host stamps of frames)."""
        return round(self.now() * 1e9)

    def go_virtual(self) -> None:
        """Stop following the wall clock; time stays where it is until advanced."""
        if self._virtual is None:
            self._virtual = time.monotonic()

    def advance(self, seconds: float) -> float:
        """Move virtual time on by ``seconds`` (>= 0); the new time."""
        if self._virtual is None:
            raise RuntimeError("advance() on a clock that follows the wall clock")
        if seconds < 0:
            raise ValueError("time does not go back")
        self._virtual += seconds
        return self._virtual

    def sleep(self, seconds: float) -> None:
        """Wait ``seconds``: a real sleep on the wall clock, an advance when virtual."""
        if self._virtual is None:
            time.sleep(max(0.0, seconds))
        else:
            self.advance(max(0.0, seconds))


class SerialStepper:
    """A simulated serial device and its UART, run up to the times the caller asks for.

    The device's deadlines run in order at the times it asked for; what it transmits is
    released at ``baudrate / 10`` bytes per second after what is already on the line, as
    the pty server does. :meth:`advance` returns the bytes whose stop bit was sent by
    then, which is what a host reading the port at that time would get.
    """

    def __init__(self, device: SimulatedSerialDevice, now: float | None = None) -> None:
        self.device = device
        if now is not None:
            device.power_on(now)
        # Runs of contiguous bytes on the line: [start time of the first byte, bytes].
        self._runs: deque[tuple[float, bytearray]] = deque()
        self._tail_done = 0.0
        self._queued = 0
        #: bytes the host wrote / read so far
        self.bytes_from_host = 0
        self.bytes_to_host = 0

    @property
    def byte_time(self) -> float:
        """Seconds one byte takes on the line (8N1)."""
        return BITS_PER_BYTE / self.device.baudrate

    def write(self, data: bytes, now: float) -> None:
        """The host sent ``data`` at ``now`` (the device runs up to ``now`` first)."""
        self._run_device(now)
        self.bytes_from_host += len(data)
        self.device.receive(bytes(data), now)
        self._hand(now, self.device.transmit(now, self._backlog_at(now)))

    def reset(self, now: float) -> None:
        """A hardware reset at ``now``: the device restarts, the UART loses its bytes."""
        self._runs.clear()
        self._queued = 0
        self._tail_done = 0.0
        self.device.reset(now)

    def advance(self, now: float) -> bytes:
        """Run the device up to ``now``; the bytes fully on the wire by then."""
        self._run_device(now)
        rate = 1.0 / self.byte_time
        out = bytearray()
        while self._runs:
            start, data = self._runs[0]
            n = min(len(data), int((now - start) * rate + 1e-6))
            if n <= 0:
                break
            out += data[:n]
            if n == len(data):
                self._runs.popleft()
            else:
                del data[:n]
                self._runs[0] = (start + n / rate, data)
            self._queued -= n
        self.bytes_to_host += len(out)
        return bytes(out)

    def next_event(self, now: float) -> float | None:
        """When the next byte completes or the device next wants to run (None: idle)."""
        times = []
        if self._runs:
            times.append(self._runs[0][0] + self.byte_time)
        deadline = self.device.next_deadline(now)
        if deadline is not None:
            times.append(deadline)
        return min(times) if times else None

    def _run_device(self, now: float) -> None:
        for _ in range(_MAX_STEPS):
            deadline = self.device.next_deadline(now)
            if deadline is None or deadline > now:
                return
            self._hand(deadline, self.device.transmit(deadline, self._backlog_at(deadline)))
            after = self.device.next_deadline(now)
            if after is not None and after <= deadline:
                return  # the device did not move on; the next call runs it again

    def _hand(self, t: float, data: bytes) -> None:
        if not data:
            return
        start = max(t, self._tail_done)
        self._tail_done = start + len(data) * self.byte_time
        if self._runs:
            last_start, last = self._runs[-1]
            if last_start + len(last) * self.byte_time >= start - 1e-12:
                last.extend(data)
                self._queued += len(data)
                return
        self._runs.append((start, bytearray(data)))
        self._queued += len(data)

    def _backlog_at(self, t: float) -> int:
        rate = 1.0 / self.byte_time
        sent = 0
        for start, data in self._runs:
            if start >= t:
                break
            sent += min(len(data), int((t - start) * rate + 1e-6))
        return self._queued - sent


class SteppedSerialLink:
    """A driver's serial link to a :class:`SerialStepper`, on a :class:`StepClock`.

    ``read(size, timeout)`` runs the device until it has sent something or ``timeout``
    has passed on the clock (waiting for the device's next event, never spinning);
    ``received_ns`` is the clock's time of the last read that returned bytes. Like a
    pty, it has no modem lines: ``set_rts`` returns False.
    """

    def __init__(self, stepper: SerialStepper, clock: StepClock,
                 label: str = "stepped serial") -> None:
        self.stepper = stepper
        self.clock = clock
        self.label = label
        self.received_ns = 0
        self._buffer = bytearray()
        self._closed = False

    @property
    def baudrate(self) -> int:
        """The device's line rate (as a serial port's)."""
        return int(self.stepper.device.baudrate)

    def monotonic(self) -> float:
        """The link's clock, seconds: what a driver's waits on this link are measured on
        (``mocapd.drivers.polhemus_common``), so that a virtual clock measures them."""
        return self.clock.now()

    def read(self, size: int, timeout: float) -> bytes:
        """Up to ``size`` bytes, waiting at most ``timeout`` seconds for the first."""
        self._check_open()
        end = self.clock.now() + max(0.0, timeout)
        while True:
            now = self.clock.now()
            self._buffer += self.stepper.advance(now)
            if self._buffer or now >= end:
                break
            wake = self.stepper.next_event(now)
            # A device whose deadline is due but that sends nothing yet (its UART is
            # busy) moves on by the pty server's floor, so that nothing spins.
            wake = end if wake is None else min(end, max(wake, now + _MIN_WAIT_S))
            self.clock.sleep(wake - now)
        out = bytes(self._buffer[:size])
        del self._buffer[:size]
        if out:
            self.received_ns = self.clock.now_ns()
        return out

    def write(self, data: bytes) -> None:
        """Bytes to the device, at the clock's time."""
        self._check_open()
        self.stepper.write(bytes(data), self.clock.now())

    def reset_input_buffer(self) -> None:
        """Discard what the device sent so far."""
        self._check_open()
        self.stepper.advance(self.clock.now())
        self._buffer.clear()

    def set_rts(self, level: bool) -> bool:
        """No modem lines (as on a pty): False, nothing happens."""
        return False

    def close(self) -> None:
        """Close the link (the device stays as it is)."""
        self._closed = True

    def _check_open(self) -> None:
        if self._closed:
            raise OSError(f"{self.label}: link closed")


class CanBusStepper:
    """The nodes of a simulated CAN bus, run up to the times the caller asks for.

    Frames the nodes queue wait for the bus; the lowest identifier among those ready when
    the bus frees up goes next and takes :func:`~mocapd.simulators.slcan.frame_bits` /
    ``bus.bitrate`` seconds, as in the SLCAN adapter. :meth:`advance` returns the frames
    whose transmission ended by the given time, each with that time.
    """

    def __init__(self, bus: CanBusModel) -> None:
        self.bus = bus
        self._queue: list[tuple[float, CanFrame]] = []
        self._bus_free = 0.0
        self._t: float | None = None

    def advance(self, now: float) -> list[tuple[float, CanFrame]]:
        """Run the bus up to ``now``: ``(end of transmission, frame)`` in bus order."""
        out: list[tuple[float, CanFrame]] = []
        t = now if self._t is None else self._t
        for _ in range(_MAX_STEPS):
            deadline = self.bus.next_deadline(t)
            horizon = now if deadline is None else min(deadline, now)
            self._transmit_until(horizon, out)
            if deadline is None or deadline > now:
                break
            self._queue.extend((deadline if f.ready is None else min(f.ready, deadline), f)
                               for f in self.bus.due_frames(deadline, len(self._queue)))
            t = deadline
        self._transmit_until(now, out)
        self._t = now
        return out

    def send(self, frame: CanFrame, now: float) -> None:
        """A frame the host transmitted at ``now``."""
        self.bus.receive(frame, now)

    def _transmit_until(self, horizon: float, out: list[tuple[float, CanFrame]]) -> None:
        while self._queue:
            start = max(self._bus_free, min(t for t, _ in self._queue))
            ready = [item for item in self._queue if item[0] <= start]
            item = min(ready, key=lambda it: (it[1].arbitration_id, it[0]))
            end = start + frame_bits(item[1]) / self.bus.bitrate
            if end > horizon:
                return
            self._queue.remove(item)
            self._bus_free = end
            out.append((end, item[1]))
