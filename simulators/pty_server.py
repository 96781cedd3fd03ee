"""Serve a simulated serial device on a pseudo-terminal, paced like a real UART.

The server owns the master end of a pty (raw mode) and keeps its own handle on the
slave end, so a host can close and reopen the port (as after a watchdog reset) while
the pty stays alive. Hosts open :attr:`PtySerialServer.path`, a symlink the server
keeps pointing at the current slave: after :meth:`unplug` the symlink is gone (opening
fails, an open port reads EIO), after :meth:`replug` it points at a fresh pty, as a
real USB-serial adapter usually comes back under the same name.

The symlink lives in a fresh ``mocapd-sim-*`` temporary directory (unless the caller
names one), removed by :meth:`PtySerialServer.stop`. A process killed without stopping
(``kill -9``) leaves its directory behind: the directory holds its owner's pid and
process start time (``owner``), and every server that starts removes the directories
whose owner is gone (:func:`remove_stale_dirs`); a live owner's directory is never
touched.

One thread per server blocks in ``poll`` on host input, a wake-up pipe and a timeout
computed from the device's ``next_deadline`` and the UART's pacing; it never spins.
Bytes the device transmits go through an optional fault injector into a UART model
that releases them at ``baudrate / 10`` bytes per second (8N1: start, 8 data, stop
bit), in batches of at most ``tick_s`` so the thread wakes at most ``1 / tick_s``
times a second while streaming.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import queue
import select
import shutil
import tempfile
import threading
import time
import tty
from collections import deque
from collections.abc import Callable
from typing import Protocol

from mocapd.drivers.capture.format import Direction
from mocapd.simulators.base import SimulatedSerialDevice

log = logging.getLogger(__name__)

#: ``tap(direction, data, monotonic_ns)``: sees every byte crossing the wire (towards the
#: host: stamped when its write began; from the host: when it was read).
Tap = Callable[[Direction, bytes, int], None]

BITS_PER_BYTE = 10  # 8N1
_READ_CHUNK = 4096
_MAX_STEPS_PER_WAKE = 10_000
_OVERRUN_LOG_INTERVAL_S = 5.0
#: prefix of the servers' own temporary directories, and the owner file inside each
DIR_PREFIX = "mocapd-sim-"
OWNER_FILE = "owner"
#: a directory without an owner file (left by an older version) older than this is stale
_UNOWNED_STALE_S = 3600.0


def _start_time(pid: int) -> str:
    """The process's start time in clock ticks since boot ('' where /proc cannot say):
    tells a pid that was reused from the process that wrote it."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            stat = f.read()
    except OSError:
        return ""
    fields = stat.rpartition(")")[2].split()
    return fields[19] if len(fields) > 19 else ""


def _alive(pid: int, started: str) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's live process
    return not started or not _start_time(pid) or _start_time(pid) == started


def make_owned_dir() -> str:
    """A fresh ``mocapd-sim-*`` temporary directory owned by this process (after
    removing the stale ones)."""
    remove_stale_dirs()
    path = tempfile.mkdtemp(prefix=DIR_PREFIX)
    pid = os.getpid()
    with open(os.path.join(path, OWNER_FILE), "w", encoding="ascii") as f:
        f.write(f"{pid} {_start_time(pid)}\n")
    return path


def remove_stale_dirs(root: str | None = None) -> list[str]:
    """Remove this user's ``mocapd-sim-*`` directories in ``root`` (the temporary
    directory) whose owning process is gone; returns the paths removed."""
    root = root or tempfile.gettempdir()
    removed = []
    try:
        entries = list(os.scandir(root))
    except OSError:
        return removed
    for entry in entries:
        if not entry.name.startswith(DIR_PREFIX):
            continue
        try:
            if not entry.is_dir(follow_symlinks=False) or entry.stat().st_uid != os.getuid():
                continue
            if not _stale(entry.path, entry.stat().st_mtime):
                continue
        except OSError:
            continue
        shutil.rmtree(entry.path, ignore_errors=True)
        if not os.path.exists(entry.path):
            log.info("removed %s, left by a simulator whose process is gone", entry.path)
            removed.append(entry.path)
    return removed


def _stale(path: str, mtime: float) -> bool:
    try:
        with open(os.path.join(path, OWNER_FILE), encoding="ascii") as f:
            words = f.read().split()
    except FileNotFoundError:
        # No owner file: an older version's directory (only its symlink inside), or one
        # being made this instant; old enough and holding nothing else, it is stale.
        try:
            names = os.listdir(path)
        except OSError:
            return False
        only_links = all(os.path.islink(os.path.join(path, n)) for n in names)
        return only_links and time.time() - mtime > _UNOWNED_STALE_S
    except OSError:
        return False
    if not words or not words[0].isdigit():
        return False
    return not _alive(int(words[0]), words[1] if len(words) > 1 else "")


class WireFaults(Protocol):
    """What the server needs of a fault injector (``simulators.faults.FaultInjector``).

    An injector may also have ``attach(wake)``: the server passes a callable that wakes
    its thread, for faults scheduled from another thread.
    """

    def process(self, data: bytes, now: float) -> bytes: ...

    def next_deadline(self, now: float) -> float | None: ...

    def due_actions(self, now: float) -> list[str]: ...


def open_raw_pty(stable_path: str) -> tuple[int, int, str]:
    """A raw pseudo-terminal ``(master fd, slave fd, slave path)``, with ``stable_path``
    made a symlink to the slave (replaced atomically: it never dangles on a replug)."""
    master, slave = os.openpty()
    tty.setraw(slave)  # no echo, no line editing, no CR/LF translation
    tty.setraw(master)
    os.set_blocking(master, False)
    slave_path = os.ttyname(slave)
    tmp = f"{stable_path}.{os.getpid()}.tmp"
    with contextlib.suppress(FileNotFoundError):
        os.unlink(tmp)
    os.symlink(slave_path, tmp)
    os.replace(tmp, stable_path)
    return master, slave, slave_path


class PtySerialServer:
    """A simulated serial device on a pty, paced at its baud rate.

    Args:
        device: the device state machine; its ``baudrate`` sets the pacing.
        faults: optional injector between the device's UART and the wire.
        tap: optional callable that sees both directions (e.g. a capture writer).
        link_dir: where the stable symlink lives (a fresh temporary directory,
            removed by :meth:`stop`, when None).
        link_name: the symlink's name inside ``link_dir``.
        tick_s: the longest the UART holds a byte that is due, i.e. the batching
            granularity of the pacing.
    """

    def __init__(self, device: SimulatedSerialDevice, *, faults: WireFaults | None = None,
                 tap: Tap | None = None, link_dir: str | os.PathLike[str] | None = None,
                 link_name: str = "ttySIM0", tick_s: float = 0.002) -> None:
        self.device = device
        self.faults = faults
        self.tap = tap
        self.tick_s = float(tick_s)
        self._own_dir = link_dir is None
        self._dir = str(link_dir) if link_dir is not None else ""
        self._link_name = link_name
        self._master: int | None = None
        self._slave: int | None = None
        self._slave_path: str | None = None
        self._wake_r, self._wake_w = -1, -1
        self._commands: queue.SimpleQueue[tuple[Callable[[], None], threading.Event]] = (
            queue.SimpleQueue())
        self._thread: threading.Thread | None = None
        self._running = False
        # Bytes handed to the UART and not yet written to the pty: runs of contiguous
        # bytes with the time their first byte starts on the wire.
        self._uart: deque[tuple[float, bytearray]] = deque()
        self._tail_done = 0.0  # when the last byte handed to the UART will have been sent
        self._uart_bytes = 0  # bytes in ``_uart``
        #: bytes the host sent / received, bytes lost because the host's buffer was full
        self.bytes_from_host = 0
        self.bytes_to_host = 0
        self.overrun_bytes = 0
        self._overrun_logged = -_OVERRUN_LOG_INTERVAL_S
        self.error: BaseException | None = None
        #: times the thread went round its loop (woke from ``poll``): an idle device
        #: costs none, a streaming one at most ``1 / tick_s`` a second
        self.wakeups = 0

    # -- public API ---------------------------------------------------------------------

    @property
    def path(self) -> str:
        """The stable path hosts open (a symlink to the current slave)."""
        return os.path.join(self._dir, self._link_name)

    @property
    def slave_path(self) -> str | None:
        """The current ``/dev/pts/N`` (None while unplugged)."""
        return self._slave_path

    @property
    def plugged(self) -> bool:
        return self._master is not None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def bytes_per_second(self) -> float:
        return self.device.baudrate / BITS_PER_BYTE

    def start(self) -> PtySerialServer:
        """Create the pty and start the server thread."""
        if self._thread is not None:
            raise RuntimeError("server already started")
        if self._own_dir:
            self._dir = make_owned_dir()
        os.makedirs(self._dir, exist_ok=True)
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._open_pty()
        attach = getattr(self.faults, "attach", None)
        if attach is not None:
            attach(self._wake)  # scheduled faults wake the thread
        self._running = True
        self._thread = threading.Thread(target=self._run, name=f"pty-{self._link_name}",
                                        daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the thread, close the pty, remove the symlink (and the temporary dir)."""
        if self._thread is None:
            return
        self._running = False
        self._wake()
        self._thread.join(timeout)
        if self._thread.is_alive():
            log.error("pty server thread for %s did not stop", self.path)
        self._thread = None
        self._close_pty()
        for fd in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._wake_r = self._wake_w = -1
        if self._own_dir:
            shutil.rmtree(self._dir, ignore_errors=True)

    def unplug(self) -> None:
        """Pull the cable: close both pty ends and remove the symlink.

        An open host port then reads EIO (pyserial raises ``SerialException``) and
        opening :attr:`path` fails.
        """
        self._call(self._do_unplug)

    def replug(self) -> None:
        """Plug the cable back: a new pty behind the same :attr:`path`, device powered up."""
        self._call(self._do_replug)

    def pulse_reset(self) -> None:
        """What raising RTS does on a real Flock: reset the device and its UART."""
        self._call(self._do_reset)

    def __enter__(self) -> PtySerialServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- control, executed on the server thread -----------------------------------------

    def _call(self, fn: Callable[[], None], timeout: float = 2.0) -> None:
        if not self.running:
            fn()
            return
        done = threading.Event()
        self._commands.put((fn, done))
        self._wake()
        if not done.wait(timeout):
            raise TimeoutError("pty server did not execute the command")

    def _wake(self) -> None:
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"\0")

    def _do_unplug(self) -> None:
        if self._master is None:
            return
        self._close_pty()
        self._clear_uart()
        log.info("simulated device unplugged from %s", self.path)

    def _do_replug(self) -> None:
        if self._master is not None:
            return
        self._open_pty()
        self._clear_uart()
        self.device.reset(time.monotonic())
        log.info("simulated device replugged at %s -> %s", self.path, self._slave_path)

    def _clear_uart(self) -> None:
        self._uart.clear()
        self._uart_bytes = 0
        self._tail_done = 0.0

    def _do_reset(self) -> None:
        self._clear_uart()
        self.device.reset(time.monotonic())

    # -- pty ----------------------------------------------------------------------------

    def _open_pty(self) -> None:
        self._master, self._slave, self._slave_path = open_raw_pty(self.path)

    def _close_pty(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)
        for fd in (self._master, self._slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = None
        self._slave_path = None

    # -- the loop -----------------------------------------------------------------------

    def _run(self) -> None:
        poller = select.poll()
        poller.register(self._wake_r, select.POLLIN)
        registered: int | None = None
        try:
            while self._running:
                self.wakeups += 1
                self._run_commands()
                received_at = self._read_host()
                now = time.monotonic() if received_at is None else received_at
                self._run_device(now, received_at is not None)
                self._emit(time.monotonic())
                timeout = self._timeout(time.monotonic())
                if registered != self._master:  # unplugged or replugged just now
                    if registered is not None:
                        with contextlib.suppress(KeyError, ValueError):
                            poller.unregister(registered)
                    if self._master is not None:
                        poller.register(self._master, select.POLLIN)
                    registered = self._master
                for fd, _events in poller.poll(None if timeout is None else timeout * 1e3):
                    if fd == self._wake_r:
                        with contextlib.suppress(BlockingIOError):
                            os.read(self._wake_r, 64)
        except Exception as exc:  # a device bug must not die silently
            self.error = exc
            log.exception("pty server for %s failed", self.path)
        finally:
            self._run_commands()

    def _run_commands(self) -> None:
        while True:
            try:
                fn, done = self._commands.get_nowait()
            except queue.Empty:
                return
            try:
                fn()
            finally:
                done.set()

    def _read_host(self) -> float | None:
        """Hand what the host wrote to the device; the time of the last read, or None.

        Each chunk is stamped when it was read, never with a time taken before: a
        thread preempted between the two would hand the device bytes "before" the host
        wrote them, and a fault scheduled in between (a stall) would miss them.
        """
        if self._master is None:
            return None
        got: float | None = None
        while True:
            try:
                data = os.read(self._master, _READ_CHUNK)
            except BlockingIOError:
                break
            except OSError as exc:
                if exc.errno == errno.EIO:  # cannot happen while we hold the slave
                    break
                raise
            if not data:
                break
            got = time.monotonic()
            self.bytes_from_host += len(data)
            if self.tap is not None:
                self.tap(Direction.HOST_TO_DEVICE, data, time.monotonic_ns())
            self.device.receive(data, got)
        return got

    def _run_device(self, now: float, received: bool) -> None:
        if self.faults is not None:
            for action in self.faults.due_actions(now):
                if action == "unplug":
                    self._do_unplug()
                elif action == "replug":
                    self._do_replug()
                else:
                    log.error("unknown fault action %r", action)
        if received:
            self._transmit(now, now)
        # Run the device at the times it asked for, even when the thread woke late, so
        # a record starts on the wire when the device would have handed it over.
        for _ in range(_MAX_STEPS_PER_WAKE):
            deadline = self.device.next_deadline(now)
            if deadline is None or deadline > now:
                return
            self._transmit(deadline, now)
            after = self.device.next_deadline(now)
            if after is not None and after <= deadline:
                return  # the device did not move on; the timeout floor avoids a spin

    def _transmit(self, t: float, now: float) -> None:
        if now - t > self.tick_s:
            # A late thread catching up on many deadlines: write out what was sent by
            # ``t`` so the queue (and the backlog count) stays short.
            self._emit(t)
        data = self.device.transmit(t, self._backlog_at(t))
        if not data:
            return
        if self.faults is not None:
            data = self.faults.process(data, t)
        if self._master is None or not data:
            return  # unplugged: the device talks into a loose cable
        start = max(t, self._tail_done)
        self._tail_done = start + len(data) / self.bytes_per_second
        if self._uart and self._uart[-1][0] + len(self._uart[-1][1]) / self.bytes_per_second \
                >= start - 1e-12:
            self._uart[-1][1].extend(data)  # contiguous with the previous bytes
        else:
            self._uart.append((start, bytearray(data)))
        self._uart_bytes += len(data)

    def _backlog_at(self, t: float) -> int:
        """Bytes handed to the UART whose stop bit has not been sent by time ``t``."""
        rate = self.bytes_per_second
        sent = 0
        for start, data in self._uart:  # in time order: stop at the first not begun
            if start >= t:
                break
            sent += min(len(data), int((t - start) * rate + 1e-6))
        return self._uart_bytes - sent

    def _emit(self, now: float) -> None:
        rate = self.bytes_per_second
        while self._uart and self._master is not None:
            start, data = self._uart[0]
            n = min(len(data), int((now - start) * rate + 1e-6))
            if n <= 0:
                return
            chunk = bytes(data[:n])
            if n == len(data):
                self._uart.popleft()
            else:
                del data[:n]
                self._uart[0] = (start + n / rate, data)
            self._uart_bytes -= n
            self._write_host(chunk)

    def _write_host(self, chunk: bytes) -> None:
        assert self._master is not None
        # Stamped before the write: the host may read the bytes (and, woken by them, take
        # this thread's CPU) before the write returns, so a stamp taken after it can come
        # later than the read (by 2 ms beside CPU-burning processes)
        sent_ns = time.monotonic_ns()
        try:
            written = os.write(self._master, chunk)
        except BlockingIOError:
            written = 0
        if written < len(chunk):
            # The host is not reading (or has the port closed) and the pty buffer is
            # full: bytes are lost, as on a real line. Logged at most every few seconds.
            self.overrun_bytes += len(chunk) - written
            now = time.monotonic()
            if now - self._overrun_logged >= _OVERRUN_LOG_INTERVAL_S:
                self._overrun_logged = now
                log.warning("%s: host not reading, pty buffer full: %d bytes lost so far",
                            self.path, self.overrun_bytes)
        if written:
            self.bytes_to_host += written
            if self.tap is not None:
                self.tap(Direction.DEVICE_TO_HOST, chunk[:written], sent_ns)

    def _timeout(self, now: float) -> float | None:
        wake: list[float] = []
        deadline = self.device.next_deadline(now)
        if deadline is not None:
            # Never a zero timeout: a device whose deadline stays in the past must not spin.
            wake.append(max(deadline, now + 5e-4))
        if self._uart and self._master is not None:
            next_byte = self._uart[0][0] + 1.0 / self.bytes_per_second
            wake.append(max(next_byte, now + self.tick_s))
        if self.faults is not None:
            fault_deadline = self.faults.next_deadline(now)
            if fault_deadline is not None:
                wake.append(fault_deadline)
        if not wake:
            return None
        return max(0.0, min(wake) - now)
