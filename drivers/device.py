"""The life cycle of one device: open, initialise, stream, watchdog, reconnect, stop.

A ``Device`` owns one reader thread. That thread opens the link, runs the driver's
handshake, reads frames and hands each one to ``on_frame``; when the stream stalls
(watchdog), the link errors or the port vanishes (hot unplug), the same thread closes the
link and starts again after a back-off delay. A reset therefore never blocks another
device or the caller: each device resets in its own thread.

``on_frame(frame)`` runs in the reader thread. It must not block: while it runs, the
device is not read. The caller decides how frames cross threads (a ``queue.Queue`` with
``put_nowait``, a ZeroMQ inproc PUSH with ``NOBLOCK``...). An exception from
``on_frame`` is logged and counted (``consumer_error``), the stream goes on.

A stop is noticed at once in every state: the driver talks to the link through a
wrapper whose reads wait in slices of at most 50 ms and raise :class:`DeviceStopped`
once ``stop`` was asked, so a handshake wait of many seconds (a device that never
answers) ends within one slice; back-off pauses wait on the stop event itself. The
driver's ``shutdown`` then runs on the link itself, uninterrupted.

After a watchdog (no valid reading for ``watchdog_s`` while the port stays open) a
driver that has ``resume(link, within)`` gets the chance to bring the stream back with a
short handshake over the open port (the Flock: a POINT probe, then the stream command)
before the device falls back to the full reset: close, back-off, reopen, initialise.

With a ``stream_host`` (the daemon's frame hand-over), a streaming serial port is handed
to the host's thread (the daemon loop) while it streams: that thread polls the port's file
descriptor beside its own sockets and reads and decodes what is there without waiting
(``read_frames(link, 0)``), so a frame reaches the loop without a thread wake-up in
between. The reader thread keeps every slow phase (open, handshake, resume, reset,
back-off) and waits meanwhile; the stream comes back to it when the watchdog fires, a read
fails (the error is raised in the reader thread as if it had read itself), the device
stops, or the host stops hosting (the reader thread then reads the port itself again).

The log says once that a device failed (warning) and once that it streams again (info),
with how long it was without data; each reconnect attempt in between is at debug level.

States::

    closed --start--> opening --> initialising --> streaming
                         |  ^          |               |  watchdog / link or device error
                         |  |          v               v
                         |  +----- resetting <---------+
                         v  |                          |  port lost (unplug)
                    waiting_for_port <-----------------+
    any --stop--> stopped
"""

from __future__ import annotations

import contextlib
import enum
import logging
import math
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from types import SimpleNamespace
from typing import Any, Protocol

import numpy as np

from mocapd.drivers.device_driver import DeviceDriver, DeviceError
from mocapd.drivers.frame import SensorFrame
from mocapd.drivers.plausibility import PlausibilityFilter
from mocapd.drivers.transports import (
    Link,
    LinkError,
    LinkLost,
    LinkSettingsError,
    open_link,
)
from mocapd.os_thread_name import name_os_thread

try:
    import fcntl
    import termios
except ImportError:  # not a POSIX system: hosted ports are read chunk by chunk
    fcntl = None  # type: ignore[assignment]
    termios = None  # type: ignore[assignment]

log = logging.getLogger(__name__)

#: the largest VMIN of a tty (one byte of its termios c_cc)
_VMIN_MAX = 255
#: a hosted port whose frame still needs more than twice the bytes of this many seconds
#: wakes its host that long before the frame's last byte is due, for one read of what is
#: in (framed only): on a loaded machine a thread that slept through a whole frame
#: (15.6 ms for 12 Flock birds) took 40-70 us longer to read its last byte than one that
#: had run 3 ms before (pty micro-benchmark, docs/performance.md#latency)
WAKE_AHEAD_S = 0.003
#: the largest VMIN with which a non-blocking read still returns everything there: above
#: it Linux returns 64 bytes per read (its line discipline's chunk), so VMIN goes down to 1
#: for the read itself
_VMIN_WHOLE_READ = 64
#: Linux's struct termios as the TCGETS/TCSETS ioctls carry it (four flag words, the line
#: discipline byte, the control characters): ``termios.tcsetattr`` makes three or four
#: ioctls (a TCGETS of its own, glibc's), one TCSETS of the kernel's bytes sets the same.
#: The layout is checked against ``tcgetattr`` on each port before it is used.
_KERNEL_TERMIOS_BYTES = 36
_KERNEL_CC_AT = 17
#: the longest single wait on the link while the reader thread runs: how late a stop is
#: noticed, whatever the driver waits for
STOP_SLICE_S = 0.05
#: how long a stopping device waits for its stream host to hand the port back
HOST_RELEASE_S = 2.0
#: what ``ndarray.any`` calls, without its Python layer
_any_of = np.logical_or.reduce
_BOOL = np.dtype(bool)


class DeviceStopped(Exception):
    """Raised by the reader thread's link calls once the device was asked to stop: it
    ends whatever the driver was waiting for (a handshake reply, a settle time)."""


class _StopFlag(threading.Event):
    """A device's stop: an event (its waits end when it is set) whose state is also the
    plain attribute ``asked``, which the stream host's per-frame checks read without a
    call. ``wakes``: more events its :meth:`set` sets (a waiter that also waits for
    something else: the reader thread while its port is hosted)."""

    def __init__(self) -> None:
        super().__init__()
        self.asked = False
        self.wakes: list[threading.Event] = []

    def set(self) -> None:
        self.asked = True
        super().set()
        for wake in list(self.wakes):
            wake.set()

    def clear(self) -> None:
        super().clear()
        self.asked = False


#: the :attr:`HostedStream.stop_flag` of a stop event that has no ``asked``
_ALWAYS_ASKED = SimpleNamespace(asked=True)


class _StoppableLink:
    """The link as the driver sees it while the device runs: reads and receives wait in
    slices of at most :data:`STOP_SLICE_S` and raise :class:`DeviceStopped` once ``stop``
    is set; everything else goes to the link unchanged."""

    def __init__(self, link: Link, stop: threading.Event, kind: str) -> None:
        self._link = link
        self._stop = stop
        self._kind = kind

    def __getattr__(self, name: str) -> Any:
        return getattr(self._link, name)

    def read(self, size: int, timeout: float) -> bytes:
        read = self._link.read  # type: ignore[attr-defined]
        if timeout <= 0 and self._kind != "hid":  # what is there, never waiting (hosted)
            if self._stop.is_set():
                raise DeviceStopped("device stopping")
            return read(size, 0.0)
        if self._kind == "hid":  # HidLink.read takes milliseconds
            return self._sliced(lambda s: read(size, max(1, round(s * 1000))), timeout / 1000)
        return self._sliced(lambda s: read(size, s), timeout)

    def recv(self, timeout: float | None) -> Any:
        recv = self._link.recv  # type: ignore[attr-defined]
        return self._sliced(recv, timeout)

    def _sliced(self, call: Callable[[float], Any], timeout: float | None) -> Any:
        # None: wait until something comes (or the stop), as python-can's recv(None)
        end = math.inf if timeout is None else time.monotonic() + max(0.0, timeout)
        while True:
            if self._stop.is_set():
                raise DeviceStopped("device stopping")
            left = end - time.monotonic()
            got = call(min(max(left, 0.0), STOP_SLICE_S))
            if got or left <= STOP_SLICE_S:
                return got


class _HostedLink:
    """The link as the driver sees it in the stream host's thread: a read that does not
    wait checks the stop as :class:`_StoppableLink` does and goes straight to the link
    that one wraps, and the link's ``received_ns`` is copied here after each read, so
    that a driver finds it without a call through the wrappers' ``__getattr__``.
    Everything else is the given link's."""

    def __init__(self, link: Link) -> None:
        self._link = link
        self._raw: Any = link
        self._stop: threading.Event | None = None
        if isinstance(link, _StoppableLink) and link._kind != "hid":
            self._raw = link._link
            self._stop = link._stop
        self._flagged = isinstance(self._stop, _StopFlag)
        self._stamped = hasattr(self._raw, "received_ns")
        if self._stamped:
            self.received_ns = self._raw.received_ns

    def __getattr__(self, name: str) -> Any:
        return getattr(self._link, name)

    def read(self, size: int, timeout: float) -> bytes:
        if timeout > 0:
            data = self._link.read(size, timeout)  # type: ignore[attr-defined]
        elif self._stop is None:
            data = self._link.read(size, 0.0)  # type: ignore[attr-defined]
        else:
            stop = self._stop
            if stop.asked if self._flagged else stop.is_set():  # type: ignore[attr-defined]
                raise DeviceStopped("device stopping")
            data = self._raw.read(size, 0.0)
        if self._stamped:
            self.received_ns = self._raw.received_ns
        return data


class DeviceState(enum.StrEnum):
    """Where a device is in its life cycle (the strings appear in status messages)."""

    CLOSED = "closed"
    OPENING = "opening"
    INITIALISING = "initialising"
    STREAMING = "streaming"
    RESETTING = "resetting"
    WAITING_FOR_PORT = "waiting_for_port"
    STOPPED = "stopped"


#: states entered because something failed: their reason becomes ``last_error``.
_FAILURE_STATES = (DeviceState.RESETTING, DeviceState.WAITING_FOR_PORT)

StateCallback = Callable[["Device", DeviceState, DeviceState, str], None]


class StreamHost(Protocol):
    """A thread that reads streaming ports for devices (``mocapd.daemon.frames``)."""

    def host(self, stream: HostedStream) -> bool:
        """Take ``stream`` over (False: not hosting now; the device reads it itself)."""

    def release(self, stream: HostedStream) -> None:
        """Hand ``stream`` back soon (the device stops); the host calls ``finish``."""


_TCGETS = getattr(termios, "TCGETS", None)
_TCSETS = getattr(termios, "TCSETS", None)


def _kernel_termios(fd: int, attrs: list[Any]) -> bytearray | None:
    """The port's termios as the kernel's TCGETS gives it, if its layout is the one
    :data:`_KERNEL_CC_AT` assumes (flag words and every control character equal to what
    ``tcgetattr`` read into ``attrs``); None where it is not, or not Linux's."""
    if _TCGETS is None or _TCSETS is None:
        return None
    try:
        raw = bytearray(fcntl.ioctl(fd, _TCGETS, bytes(_KERNEL_TERMIOS_BYTES)))
    except (OSError, ValueError, TypeError):
        return None
    flags = [int.from_bytes(raw[4 * k:4 * k + 4], sys.byteorder) for k in range(4)]
    cc = attrs[6]
    n_cc = _KERNEL_TERMIOS_BYTES - _KERNEL_CC_AT
    if flags != [int(a) for a in attrs[:4]] or len(cc) < n_cc:
        return None
    for k in range(n_cc):  # VMIN and VTIME are ints, the other characters 1-byte bytes
        value = cc[k] if isinstance(cc[k], int) else cc[k][0]
        if raw[_KERNEL_CC_AT + k] != value:
            return None
    return raw


class HostedStream:
    """A device's streaming phase while its host's thread reads the port.

    The host registers :attr:`fd` and calls :meth:`on_readable` when it is readable, then
    :meth:`rearm` before it polls again (after it handled the frames the read delivered:
    the ``tcsetattr`` is not between a frame and its posture), and :meth:`check` once per
    iteration, or only when :attr:`ended` or :attr:`stop_flag`'s ``asked`` is true or
    :attr:`watchdog_due_ns` has passed (otherwise it returns True); when either returns
    False it unregisters the fd and then calls :meth:`finish` (only then may the reader
    thread touch the link again).

    A serial port trickles a frame in over milliseconds (a 12-bird Flock frame: 15.6 ms
    at 115200 baud), and its descriptor is readable as soon as a byte is in. When the
    driver knows how many bytes the next frame still needs (``bytes_to_frame``), the
    port's ``VMIN`` is set to that by the :meth:`rearm` after each read (at most 255):
    a non-canonical tty's ``poll`` then reports readable only once that many bytes are
    in (a hang-up is reported at once), so the host reads a frame once or twice instead
    of once per chunk (twice when the frame still needs more than ``2 * WAKE_AHEAD_S``
    of the line: a first read :data:`WAKE_AHEAD_S` before its end, which only frames
    bytes). A VMIN above 64 is lowered for the read itself (above 64 Linux hands a
    non-blocking read 64 bytes at a time): to the VMIN the frame will want after the read
    when the bytes in do not complete it (one ``tcsetattr`` where lowering to 1 and
    raising again took two), else to 1. A VMIN is set only when it changes.
    :meth:`finish` puts ``VMIN`` back before the reader thread takes the port again.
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
        #: set with ``done`` and by the device's stop: what the reader thread sleeps on
        self.wake = threading.Event()
        self._watchdog_ns = int(device.watchdog_s * 1e9)
        #: when the watchdog fires (monotonic ns): one watchdog period after the last
        #: frame with a valid reading
        self.watchdog_due_ns = time.monotonic_ns() + self._watchdog_ns
        self._stop = device._stop
        self._flagged = isinstance(self._stop, _StopFlag)
        #: whose ``asked`` tells the host that the device may be stopping (an event
        #: without that attribute: always, so the host calls :meth:`check` every time)
        self.stop_flag: Any = self._stop if self._flagged else _ALWAYS_ASKED
        #: the host must hand the stream back (a read failed, or it was finished)
        self.ended = False
        #: reads by the host, and whether the last one delivered frames
        self.reads = 0
        self.fresh = False
        #: the port's termios attributes once its VMIN was changed, the VMIN set, the
        #: one to restore; ``_vmin_unusable``: not a tty that honours VMIN in poll
        self._attrs: list[Any] | None = None
        self._vmin = 0
        self._vmin_before = 0
        self._vmin_unusable = termios is None
        #: the kernel's termios bytes of the port (Linux, layout checked), whose VMIN
        #: byte one ioctl sets; None: ``termios.tcsetattr`` with ``_attrs``
        self._raw: bytearray | None = None
        self._raw_vmin = _KERNEL_CC_AT + (termios.VMIN if termios is not None else 0)
        #: what the driver said the frame still needed after the last read
        self._needed = 1
        #: bytes the line carries in WAKE_AHEAD_S
        baudrate = getattr(link, "baudrate", None)
        rate = baudrate if isinstance(baudrate, int) and baudrate > 0 else 115200
        self._ahead = math.ceil(rate / 10 * WAKE_AHEAD_S)
        #: the link as the driver sees it in the host's thread
        view = self._view = _HostedLink(link)
        driver = device.driver
        #: a driver with a stream reader of its own reads only what is there (timeout
        #: 0): it reads the link the view wraps, and the stop is checked here, as the
        #: view's read would check it
        self._stop_checked = view._flagged and \
            type(driver).stream_reader is not DeviceDriver.stream_reader
        #: the stop flag on_readable looks at itself (None: the view's read does)
        self._read_stop: Any = view._stop if self._stop_checked else None
        #: ``read_frames(view, 0)`` as the driver offers it in one call, and the
        #: driver's ``bytes_to_frame`` (bound once: both run each read)
        self._read = driver.stream_reader(view._raw if self._stop_checked else view)
        self._bytes_to_frame = driver.bytes_to_frame
        #: what keeps ``bytes_to_frame()`` as its ``to_frame`` attribute (the driver's
        #: ``bytes_to_frame_source``, where it has one): rearm reads it without a call
        self._to_frame: Any = getattr(driver, "bytes_to_frame_source", None)
        #: the driver's enabled plausibility stage, which checks every frame a read
        #: returns and counts those that kept a valid reading (``valid_frames``): the
        #: watchdog compares the count instead of testing each frame's flags
        stage = getattr(driver, "plausibility", None)
        self._stage: PlausibilityFilter | None = stage if isinstance(
            stage, PlausibilityFilter) and stage.limits.enabled else None
        self._valid_frames = 0 if self._stage is None else self._stage.valid_frames
        #: the consumer of the frames this thread reads: the host's own put for frames
        #: of its thread (no lock, no wake-up) where the device hands its frames to the
        #: host's put; None: the device's consumer
        host = device._stream_host
        put_hosted = getattr(host, "put_hosted", None)
        self._on_frame: FrameCallback | None = put_hosted if put_hosted is not None and \
            device._on_frame == getattr(host, "put", None) else None

    def on_readable(self) -> bool:
        """Read and deliver what the port has (host thread); False: hand it back."""
        self.fresh = False
        if self.ended:
            return False
        self.reads += 1
        vmin = self._vmin
        if vmin > _VMIN_WHOLE_READ:
            # Else a read returns 64 bytes (Linux): the VMIN the frame will want once
            # the bytes in are read, as the usual wake-up has them (the VMIN's: what
            # the driver needed less that), if they do not complete it and it is at
            # most 64, else 1. No FIONREAD for the bytes in: a non-blocking read takes
            # all there are under a VMIN of 64 or less, and rearm sets the VMIN the
            # bytes read leave wanted before the next poll (where more had come).
            n = 1
            left = self._needed - vmin
            if left > 0:
                ahead = self._ahead
                wanted = left - ahead if left > 2 * ahead else left
                if wanted <= _VMIN_WHOLE_READ:
                    n = wanted
            raw = self._raw  # set: the VMIN above 64 is this stream's
            if raw is None:
                self._set_vmin(n)
            else:
                raw[self._raw_vmin] = n
                try:
                    fcntl.ioctl(self.fd, _TCSETS, raw)
                except (OSError, ValueError, TypeError):
                    self._vmin_unusable = True
                else:
                    self._vmin = n
        try:
            stop = self._read_stop
            if stop is not None and stop.asked:
                raise DeviceStopped("device stopping")
            frames = self._read()
        except Exception as exc:  # LinkLost, DeviceError...: the reader thread handles it
            self.error = exc
            self.ended = True
            return False
        if frames:
            now = time.monotonic_ns()
            stage = self._stage
            if stage is not None:
                # a frame of the read kept a valid reading: the stage counted it
                if stage.valid_frames != self._valid_frames:
                    self._valid_frames = stage.valid_frames
                    self.watchdog_due_ns = now + self._watchdog_ns
                    self.valid = True
            else:
                for frame in frames:
                    valid = frame.valid
                    if valid.__class__ is np.ndarray and valid.dtype is _BOOL:
                        # a valid reading: a nonzero byte (tobytes: a tenth of a reduce)
                        hit = any(valid.tobytes())
                    else:
                        hit = _any_of(valid, None)
                    if hit:
                        self.watchdog_due_ns = now + self._watchdog_ns
                        self.valid = True
                        break
            self.delivered = True
            self.fresh = True
            self.device._deliver(frames, now, self._on_frame)
        return True

    def rearm(self) -> None:
        """After a read (and what the host did with its frames), before the next poll:
        the port's VMIN to what the driver's next frame needs (host thread)."""
        if not self._vmin_unusable and not self.ended:
            source = self._to_frame
            if source is not None:
                needed = source.to_frame  # an int >= 1, kept by the decoder
            else:
                needed = int(self._bytes_to_frame())
                if needed < 1:
                    needed = 1
            self._needed = needed
            ahead = self._ahead
            # a read shortly before the frame's end (framing)
            wanted = needed - ahead if needed > 2 * ahead else needed
            if wanted > _VMIN_MAX:
                wanted = _VMIN_MAX
            if wanted != self._vmin:
                raw = self._raw
                if raw is None:
                    self._set_vmin(wanted)
                else:  # _set_vmin's usual case inline (one call less a frame)
                    raw[self._raw_vmin] = wanted
                    try:
                        fcntl.ioctl(self.fd, _TCSETS, raw)
                    except (OSError, ValueError, TypeError):
                        self._vmin_unusable = True
                    else:
                        self._vmin = wanted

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
                self._raw = _kernel_termios(self.fd, attrs)
                if n == self._vmin:
                    return
            raw = self._raw
            if raw is not None:
                raw[self._raw_vmin] = n
                fcntl.ioctl(self.fd, _TCSETS, raw)
            else:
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
        stop = self._stop
        if self.ended or (stop.asked if self._flagged else stop.is_set()):
            return False
        if now_ns > self.watchdog_due_ns:
            self.stalled = f"no valid reading for {self.device.watchdog_s:g} s"
            return False
        return True

    def timeout_s(self, now_ns: int) -> float:
        """Seconds until :meth:`check` must run again (the watchdog's deadline)."""
        left = (self.watchdog_due_ns - now_ns) / 1e9
        return left if left > 0.0 else 0.0  # max(0.0, left) without its call

    def finish(self) -> None:
        """The host let go of the port (its fd unregistered): its VMIN as it was, then
        wake the reader thread."""
        self.ended = True
        if not self.done.is_set():
            self._restore_vmin()
        self.done.set()
        self.wake.set()
FrameCallback = Callable[[SensorFrame], None]


@dataclass(frozen=True, slots=True)
class DeviceStats:
    """A snapshot of a device's counters (taken under the device's lock)."""

    name: str
    model: str
    state: str
    frames: int
    rate_hz: float
    last_frame_age_s: float | None
    resets: int
    faults: dict[str, int]
    reason: str
    last_error: str

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


class Device:
    """Runs ``driver`` over the link described by ``link_settings``.

    Args:
        driver: the device model's driver (its ``transport_kind`` picks the link).
        link_settings: keyword settings of ``open_link`` (``{"port": "/dev/ttyUSB0",
            "baudrate": 115200}``, ``{"interface": "slcan", "channel": ...}``...).
        on_frame: called in the reader thread with every frame; must not block.
        watchdog_s: no frame with a valid reading for this long while streaming -> close,
            reopen, re-initialise.
        backoff: delays in seconds before the 1st, 2nd... retry after a failure; the last
            one repeats. A session that delivered frames starts the sequence over.
        on_state: ``on_state(device, old, new, reason)`` on every state change, called in
            the thread that made the change (mostly the reader thread); must not block.
        link_wrapper: ``link_wrapper(link) -> link`` applied to every newly opened link
            (the recorder wraps it to keep both directions).
        read_timeout: the longest a single ``read_frames`` call waits; bounds how late
            ``stop`` and the watchdog are noticed.
        stream_host: reads the port while it streams (module docstring), if given.
    """

    def __init__(self, driver: DeviceDriver, link_settings: Mapping[str, Any],
                 on_frame: FrameCallback, *, watchdog_s: float = 2.0,
                 backoff: Sequence[float] = (0.5, 1, 2, 5),
                 on_state: StateCallback | None = None,
                 link_wrapper: Callable[[Link], Link] | None = None,
                 read_timeout: float = 0.05,
                 stream_host: StreamHost | None = None) -> None:
        if watchdog_s <= 0:
            raise ValueError("watchdog_s must be positive")
        if not backoff or any(b < 0 for b in backoff):
            raise ValueError("backoff must be a non-empty sequence of delays >= 0")
        self.driver = driver
        self.name = driver.name
        self.link_settings = dict(link_settings)
        self.watchdog_s = float(watchdog_s)
        self.backoff = tuple(float(b) for b in backoff)
        self.read_timeout = float(read_timeout)
        self._on_frame = on_frame
        self._on_state = on_state
        self._link_wrapper = link_wrapper
        self._stream_host = stream_host
        #: streaming phases read by the stream host's thread
        self.hosted_streams = 0
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._stop = _StopFlag()
        self._thread: threading.Thread | None = None
        self._link: Link | None = None
        self._state = DeviceState.CLOSED
        self._reason = ""
        self._last_error = ""
        self._frames = 0
        self._resets = 0
        self._last_frame_ns: int | None = None
        self._recent: deque[int] = deque()
        #: monotonic time the current outage began (None: none), attempts since then
        self._outage_since: float | None = None
        self._outage_attempts = 0
        self._streamed_before = False
        #: watchdog stalls that the driver's short resume handshake brought back
        self.resumes = 0

    # -- public API ---------------------------------------------------------------------

    @property
    def state(self) -> DeviceState:
        with self._lock:
            return self._state

    def start(self) -> None:
        """Start the reader thread (returns at once; watch ``state`` or ``on_state``)."""
        if self._thread is not None and self._thread.is_alive():
            raise RuntimeError(f"device {self.name} is already running")
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"mocapd-device-{self.name}",
                                        daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> bool:
        """Stop streaming, run ``driver.shutdown``, close the link and join the thread.

        Every wait of the reader thread ends within :data:`STOP_SLICE_S` of the stop, so
        this returns at once unless a driver blocks outside its link (a plugin's own
        sleep); False if the thread did not end within ``timeout``: the link is then
        cancelled so the thread ends at its next link operation. Not from the stream
        host's thread while it hosts this device's port: the reader thread waits for that
        thread to hand the port back (at most :data:`HOST_RELEASE_S`).
        """
        self._stop.set()
        thread = self._thread
        if thread is None:
            self._set_state(DeviceState.STOPPED, "stopped before start")
            return True
        if thread is threading.current_thread():
            return True  # called from on_frame / on_state: the thread ends on its own
        thread.join(timeout)
        if thread.is_alive():
            link = self._link
            cancel = getattr(link, "cancel", None)
            if cancel is not None:
                cancel()
            thread.join(min(1.0, max(timeout, 0.1)))
        if thread.is_alive():
            log.warning("%s: reader thread did not stop within %.1f s", self.name, timeout)
            return False
        return True

    def wait_for_state(self, states: DeviceState | Sequence[DeviceState],
                       timeout: float) -> bool:
        """Block until the device is in one of ``states`` (True) or ``timeout`` passes."""
        wanted = {states} if isinstance(states, DeviceState) else set(states)
        with self._changed:
            return self._changed.wait_for(lambda: self._state in wanted, timeout)

    def stats(self) -> DeviceStats:
        """Frames so far, rate over the last second, faults, resets, state, frame age."""
        now = time.monotonic_ns()
        with self._lock:
            self._trim(now)
            age = None if self._last_frame_ns is None else (now - self._last_frame_ns) / 1e9
            return DeviceStats(
                name=self.name,
                model=getattr(self.driver, "model", type(self.driver).__name__),
                state=str(self._state),
                frames=self._frames,
                rate_hz=float(len(self._recent)),
                last_frame_age_s=age,
                resets=self._resets,
                faults=self.driver.faults.snapshot(),
                reason=self._reason,
                last_error=self._last_error,
            )

    # -- reader thread ------------------------------------------------------------------

    def _run(self) -> None:
        name_os_thread(f"dev:{self.name}")  # (top -H and ps -L show it by that name)
        failures = 0
        try:
            while not self._stop.is_set():
                self._set_state(DeviceState.OPENING, "opening link")
                try:
                    link = self._open()
                except LinkSettingsError as exc:
                    self.driver.faults.count("link_settings", str(exc))
                    with self._lock:
                        self._last_error = str(exc)
                    self._set_state(DeviceState.STOPPED, str(exc))
                    return
                except LinkError as exc:
                    self.driver.faults.count("open_failed", str(exc))
                    self._set_state(DeviceState.WAITING_FOR_PORT, str(exc))
                    self._pause(failures)
                    failures += 1
                    continue
                delivered = self._session(link)
                if self._stop.is_set():
                    break
                with self._lock:
                    self._resets += 1
                if delivered:
                    failures = 0
                self._pause(failures)
                failures += 1
        except Exception as exc:  # a bug must not kill the thread silently
            log.exception("%s: reader thread failed", self.name)
            self.driver.faults.count("internal_error", repr(exc))
            with self._lock:
                self._last_error = f"reader thread failed: {exc!r}"
        finally:
            self._set_state(DeviceState.STOPPED, self._reason_if_stopped())

    def _open(self) -> Link:
        link = open_link(self.driver.transport_kind, self.link_settings)
        if self._link_wrapper is not None:
            try:
                link = self._link_wrapper(link)
            except Exception:
                link.close()
                raise
        self._link = link
        return link

    def _session(self, raw: Link) -> bool:
        """Initialise and stream until stop, a watchdog or an error; True if frames came."""
        delivered = False
        link = _StoppableLink(raw, self._stop, self.driver.transport_kind)
        try:
            self._set_state(DeviceState.INITIALISING, "handshake")
            self.driver.initialise(link)
            if self._stop.is_set():
                return delivered
            self.driver.start_streaming(link)
            self._set_state(DeviceState.STREAMING, "streaming")
            resumed = False
            while True:
                got, valid, stalled = self._stream(link)
                delivered = delivered or got
                if not stalled:
                    break
                self.driver.faults.count("watchdog", stalled)
                # A resume that brought no valid reading (a device that answers but lost
                # its settings) is not tried twice: the full handshake follows.
                if (resumed and not valid) or not self._resume(link, stalled):
                    self._set_state(DeviceState.RESETTING, f"watchdog: {stalled}")
                    break
                resumed = True
        except DeviceStopped:
            pass
        except LinkLost as exc:
            if not self._stop.is_set():
                self.driver.faults.count("link_lost", str(exc))
                self._set_state(DeviceState.WAITING_FOR_PORT, str(exc))
        except (LinkError, DeviceError) as exc:
            if not self._stop.is_set():
                # Drivers' tests and the codecs share "device_error": the device did not
                # behave as its manual says.
                kind = "device_error" if isinstance(exc, DeviceError) else "link_error"
                self.driver.faults.count(kind, str(exc))
                self._set_state(DeviceState.RESETTING, str(exc))
        except Exception as exc:
            log.exception("%s: driver %s failed", self.name, type(self.driver).__name__)
            self.driver.faults.count("driver_error", repr(exc))
            self._set_state(DeviceState.RESETTING, f"driver error: {exc!r}")
        finally:
            if self._stop.is_set():
                self._shutdown(raw)
            self._close(raw)
        return delivered

    def _resume(self, link: Link, stalled: str) -> bool:
        """After a watchdog on an open port: the driver's short resume handshake, if it
        has one (``resume(link, within) -> bool``); whether streaming resumed."""
        resume = getattr(self.driver, "resume", None)
        if resume is None:
            return False
        self._set_state(DeviceState.RESETTING, f"watchdog: {stalled}; probing the device "
                                               "on the open port")
        within = max(self.backoff[-1], self.watchdog_s)
        if not resume(link, within):
            return False
        with self._lock:
            self.resumes += 1
        self._set_state(DeviceState.STREAMING, "resumed by the short handshake")
        return True

    def _stream(self, link: Link) -> tuple[bool, bool, str]:
        """Read frames until stop (returns ``(delivered, valid, "")``) or the watchdog
        fires (returns ``(delivered, valid, reason)``); ``valid``: a valid reading came."""
        delivered = valid = False
        hosted = self._hosted(link)
        if hosted is not None:
            if hosted.error is not None:
                raise hosted.error
            if hosted.stalled or self._stop.is_set():
                return hosted.delivered, hosted.valid, hosted.stalled
            delivered, valid = hosted.delivered, hosted.valid  # the host stopped hosting
        watchdog_ns = int(self.watchdog_s * 1e9)
        last = time.monotonic_ns()
        while not self._stop.is_set():
            frames = self.driver.read_frames(link, self.read_timeout)
            now = time.monotonic_ns()
            if frames:
                # Frames of only invalid readings still go to the consumer (its sensors
                # are lost), but only a valid reading feeds the watchdog.
                if any(frame.valid.any() for frame in frames):
                    last = now
                    valid = True
                delivered = True
                self._deliver(frames, now)
            if now - last > watchdog_ns:
                return delivered, valid, f"no valid reading for {self.watchdog_s:g} s"
        return delivered, valid, ""

    def _hosted(self, link: Link) -> HostedStream | None:
        """Hand the streaming port to the stream host and wait until it comes back; None
        when not hosted (no host, not a serial port with a file descriptor, host idle)."""
        host = self._stream_host
        if host is None or self.driver.transport_kind != "serial":
            return None
        fileno = getattr(link, "fileno", None)
        fd = fileno() if callable(fileno) else None
        if not isinstance(fd, int) or fd < 0:
            return None
        stream = HostedStream(self, link, fd)
        if not host.host(stream):
            return None
        with self._lock:
            self.hosted_streams += 1
        # The thread sleeps until the port comes back or the device is asked to stop
        # (both set ``stream.wake``): no wake-ups of its own while the port streams.
        stop = self._stop
        wake = stream.wake
        watched = isinstance(stop, _StopFlag)
        if watched:
            stop.wakes.append(wake)
        try:
            released_at = None
            while not stream.done.is_set():
                if stop.is_set():
                    if released_at is None:
                        host.release(stream)
                        released_at = time.monotonic()
                    elif time.monotonic() - released_at > HOST_RELEASE_S:
                        log.warning("%s: the stream host did not hand the port back",
                                    self.name)
                        break
                    timeout: float | None = STOP_SLICE_S
                else:
                    timeout = None if watched else STOP_SLICE_S
                wake.wait(timeout)
                wake.clear()  # (done and the stop stay set: the loop reads them again)
        finally:
            if watched:
                stop.wakes.remove(wake)
        return stream

    def _deliver(self, frames: list[SensorFrame], now: int,
                 on_frame: FrameCallback | None = None) -> None:
        """Count ``frames`` (delivered at ``now``) and hand each to ``on_frame`` (by
        default the device's consumer; a hosted stream passes its host's own put)."""
        if on_frame is None:
            on_frame = self._on_frame
        with self._lock:
            recent = self._recent
            for frame in frames:
                frame.sequence = self._frames
                self._frames += 1
                if not frame.decoded_ns:
                    frame.decoded_ns = now
                recent.append(now)
            self._last_frame_ns = now
            horizon = now - 1_000_000_000  # the one-second window (_trim, inline)
            while recent and recent[0] <= horizon:
                recent.popleft()
        for frame in frames:
            try:
                on_frame(frame)
            except Exception as exc:
                log.debug("%s: on_frame raised", self.name, exc_info=True)
                self.driver.faults.count("consumer_error", repr(exc))

    def _trim(self, now: int) -> None:
        # Caller holds the lock; keeps the one-second window of frame times.
        horizon = now - 1_000_000_000
        recent = self._recent
        while recent and recent[0] <= horizon:
            recent.popleft()

    def _shutdown(self, link: Link) -> None:
        try:
            self.driver.shutdown(link)
        except (LinkError, DeviceError) as exc:
            log.info("%s: shutdown incomplete: %s", self.name, exc)
        except Exception:
            log.exception("%s: driver shutdown failed", self.name)

    def _close(self, link: Link) -> None:
        self._link = None
        try:
            link.close()
        except Exception:
            log.debug("%s: error closing link ignored", self.name, exc_info=True)

    def _pause(self, failures: int) -> None:
        delay = self.backoff[min(failures, len(self.backoff) - 1)]
        self._stop.wait(delay)

    def _reason_if_stopped(self) -> str:
        with self._lock:
            if self._state == DeviceState.STOPPED:
                return self._reason
        return "stopped"

    def _set_state(self, new: DeviceState, reason: str) -> None:
        with self._changed:
            old = self._state
            self._reason = reason
            if new in _FAILURE_STATES and old != DeviceState.STOPPED:
                self._last_error = reason
            if old == new:
                return
            self._state = new
            self._changed.notify_all()
        self._log_change(old, new, reason)
        if self._on_state is not None:
            try:
                self._on_state(self, old, new, reason)
            except Exception:
                log.exception("%s: on_state callback failed", self.name)


    def _log_change(self, old: DeviceState, new: DeviceState, reason: str) -> None:
        """Once per outage: a warning when it begins, an info line when the device
        streams again; every state change in between at debug level."""
        log.debug("%s: %s -> %s (%s)", self.name, old, new, reason)
        if new in _FAILURE_STATES:
            if self._outage_since is None:
                self._outage_since = time.monotonic()
                self._outage_attempts = 0
                log.warning("%s: %s; retrying", self.name, reason)
        elif new == DeviceState.OPENING and self._outage_since is not None:
            self._outage_attempts += 1
        elif new == DeviceState.STREAMING:
            if self._outage_since is not None:
                log.info("%s: streaming again after %.1f s (%s; %d reconnect attempts)",
                         self.name, time.monotonic() - self._outage_since, reason,
                         self._outage_attempts)
                self._outage_since = None
            elif not self._streamed_before:
                log.info("%s: streaming", self.name)
            self._streamed_before = True
        elif new == DeviceState.STOPPED:
            log.info("%s: stopped (%s)", self.name, reason)


__all__ = ["Device", "DeviceState", "DeviceStats", "DeviceStopped", "HostedStream",
           "StreamHost"]
