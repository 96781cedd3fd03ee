"""The hand-over of device frames from reader threads to the daemon loop.

Device reader threads call :meth:`FrameHandover.put` (and :meth:`notify` for state
changes); the loop thread polls :attr:`FrameHandover.fd` together with its ZeroMQ
sockets and calls :meth:`take` when it is readable.

Why a pipe and per-device deques rather than an inproc ZeroMQ socket: a ZeroMQ socket
may only be used by one thread, so every device thread would need its own PUSH socket
(and the loop a PULL), and an inproc queue holds messages the loop no longer wants.
Here each device has a bounded deque (``depth`` frames, drop-oldest, counted) behind one
lock held for a few list operations, and the loop is woken through the write end of a
non-blocking pipe, which the loop polls beside its sockets' descriptors. Only the first event after
the loop's last ``take`` writes a byte, so the pipe never fills and a device thread
never blocks on the loop, whatever the loop is doing.

Streaming serial ports skip the thread hand-off: a device thread offers its streaming
port with :meth:`FrameHandover.host` (``mocapd.drivers.device.HostedStream``), the loop
registers the port's file descriptor in its poller and reads it itself, so a frame is
decoded, handed over and solved in one thread without a wake-up between (frames put from
the loop thread do not write the pipe: the loop takes them in the same iteration). The
port goes back to its device thread for everything slow (watchdog, reset, unplug, stop).
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from mocapd.drivers.frame import SensorFrame


@dataclass
class Batch:
    """What the loop takes at once: frames per device (oldest first), state changes,
    whether a stop was asked, and callables to run on the loop thread."""

    frames: dict[str, list[SensorFrame]] = field(default_factory=dict)
    states_changed: bool = False
    stop: bool = False
    calls: list[Any] = field(default_factory=list)
    #: streams offered to the loop (:meth:`FrameHandover.host`) since the last take
    hosted: list[Any] = field(default_factory=list)


class FrameHandover:
    """Bounded, thread-safe, never-blocking hand-over from device threads to the loop."""

    def __init__(self, depth: int = 8) -> None:
        if depth < 1:
            raise ValueError("depth must be >= 1")
        self.depth = int(depth)
        self._lock = threading.Lock()
        self._queues: dict[str, deque[SensorFrame]] = {}
        self._states_changed = False
        self._stop = False
        self._calls: list[Any] = []
        self._hosted: list[Any] = []
        #: the loop thread's ident while it hosts streaming ports (None: not hosting)
        self._host_thread: int | None = None
        self._signalled = False
        #: frames dropped because their device's deque was full, by device
        self.dropped: dict[str, int] = {}
        #: frames handed over, by device
        self.received: dict[str, int] = {}
        self._read_fd, self._write_fd = os.pipe()
        os.set_blocking(self._read_fd, False)
        os.set_blocking(self._write_fd, False)
        #: the file descriptor the loop polls for reading (an attribute: the loop looks
        #: at it every iteration)
        self.fd = self._read_fd
        self._closed = False

    # -- producer side (any thread) ------------------------------------------------------

    def put(self, frame: SensorFrame) -> None:
        """Hand one frame over; drops (and counts) the oldest one of a full deque."""
        name = frame.device
        with self._lock:
            try:  # dict.get without its call: the device's deque is there but once
                q = self._queues[name]
            except KeyError:
                q = self._queues[name] = deque()
            if len(q) >= self.depth:
                q.popleft()
                self.dropped[name] = self.dropped.get(name, 0) + 1
            q.append(frame)
            try:
                self.received[name] += 1
            except KeyError:
                self.received[name] = 1
            if threading.get_ident() == self._host_thread:
                return  # put by the loop itself (a hosted stream): taken this iteration
            if not self._signalled:
                self._signalled = True
                self._wake()

    def put_hosted(self, frame: SensorFrame) -> None:
        """:meth:`put` from the hosting thread itself (a hosted stream's frames, which
        the loop takes in the same iteration: no wake-up). Without the lock where only
        that thread touches what changes: the device's deque (the loop's own ``take``
        empties it) and its existing counter; a new device or a full deque (a drop to
        count, a key another thread may be summing) take :meth:`put`."""
        name = frame.device
        try:
            q = self._queues[name]
            received = self.received[name]
        except KeyError:
            self.put(frame)
            return
        if len(q) >= self.depth:
            self.put(frame)
            return
        q.append(frame)
        self.received[name] = received + 1

    def notify(self) -> None:
        """A device changed state: the loop republishes the status."""
        self._event(states=True)

    def request_stop(self) -> None:
        """Ask the loop to end its current iteration and return."""
        self._event(stop=True)

    def call_soon(self, fn: Any) -> None:
        """Run ``fn()`` on the loop thread at its next iteration."""
        with self._lock:
            self._calls.append(fn)
        self._event()

    def host(self, stream: Any) -> bool:
        """Offer a streaming port to the loop; False when the loop is not hosting (the
        device thread then reads it itself)."""
        with self._lock:
            if self._host_thread is None or self._closed:
                return False
            self._hosted.append(stream)
        self._event()
        return True

    def release(self, stream: Any) -> None:
        """The device of a hosted stream stops: wake the loop, whose check hands it back."""
        self._event()

    def start_hosting(self) -> None:
        """The calling thread (the loop) hosts streaming ports from now on."""
        with self._lock:
            self._host_thread = threading.get_ident()

    def stop_hosting(self) -> list[Any]:
        """No more hosting; the streams offered but not taken yet (the loop finishes
        them, so their device threads read their ports again)."""
        with self._lock:
            self._host_thread = None
            pending, self._hosted = self._hosted, []
        return pending

    def _event(self, states: bool = False, stop: bool = False) -> None:
        with self._lock:
            self._states_changed |= states
            self._stop |= stop
            if not self._signalled:
                self._signalled = True
                self._wake()

    def _wake(self) -> None:
        # Under the lock (as take's read), so that the pipe holds a byte only while
        # _signalled is set: a take with nothing signalled has nothing to read.
        # Non-blocking: a full pipe already wakes the loop; a closed one means shutdown.
        with contextlib.suppress(BlockingIOError, OSError):
            os.write(self._write_fd, b"\1")

    # -- consumer side (the loop thread) -------------------------------------------------

    def take(self) -> Batch:
        """Everything handed over since the last call (and clear the wake-up)."""
        frames = {}
        with self._lock:
            if self._signalled:  # else the pipe is empty (the loop's own puts skip it)
                try:  # noqa: SIM105 - contextlib.suppress costs three calls
                    os.read(self._read_fd, 4096)
                except OSError:  # BlockingIOError included: nothing to read
                    pass
                self._signalled = False
            for name, q in self._queues.items():
                if q:
                    frames[name] = list(q)
                    q.clear()
            batch = Batch(frames=frames, states_changed=self._states_changed, stop=self._stop,
                          calls=self._calls, hosted=self._hosted)
            self._hosted = []
            self._states_changed = False
            self._calls = []
        return batch

    def total_dropped(self) -> int:
        with self._lock:
            return sum(self.dropped.values())

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Close the pipe (after every producer has stopped)."""
        if self._closed:
            return
        self._closed = True
        for fd in (self._read_fd, self._write_fd):
            with contextlib.suppress(OSError):
                os.close(fd)
