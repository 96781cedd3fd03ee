"""What the main thread sleeps on while the daemon runs: a socket pair that a signal and
the daemon's end both write to, so that the thread wakes only for those.

A Python signal handler runs in the main thread, and only once that thread runs Python
again; a signal the kernel hands to another thread does not end the main thread's lock
wait. ``signal.set_wakeup_fd`` has the C-level handler write the signal's number to a
descriptor whichever thread the signal hit: the main thread waits in ``select`` on it and
runs the handler when it returns (before, it woke every 50 ms to let a handler run).
"""

from __future__ import annotations

import contextlib
import select
import signal
import socket


class SignalWakeup:
    """The wake-up descriptor of signals (``signal.set_wakeup_fd``) for the duration of
    a ``with`` block (main thread only: ``ValueError`` elsewhere, as the standard
    library's); :meth:`wake` wakes the waiter from any thread."""

    def __init__(self) -> None:
        self._reader, self._writer = socket.socketpair()
        self._reader.setblocking(False)
        self._writer.setblocking(False)
        self._previous: int | None = None

    def __enter__(self) -> SignalWakeup:
        try:
            self._previous = signal.set_wakeup_fd(self._writer.fileno(),
                                                  warn_on_full_buffer=False)
        except BaseException:
            self._close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        if self._previous is not None:
            signal.set_wakeup_fd(self._previous)
            self._previous = None
        self._close()

    def wait(self, timeout: float | None = None) -> None:
        """Sleep until a signal came, :meth:`wake` was called or ``timeout`` passed (the
        Python handler of a signal has run when this returns)."""
        select.select([self._reader], [], [], timeout)
        with contextlib.suppress(BlockingIOError, InterruptedError):
            while self._reader.recv(4096):
                pass

    def wake(self) -> None:
        """Wake :meth:`wait` (any thread; a full buffer wakes it already)."""
        with contextlib.suppress(BlockingIOError, OSError):
            self._writer.send(b"\0")

    def _close(self) -> None:
        self._reader.close()
        self._writer.close()


__all__ = ["SignalWakeup"]
