"""A simulated SLCAN (LAWICEL) USB-CAN adapter on a pseudo-terminal, carrying a simulated bus.

The host opens the pty's slave path exactly as a real adapter's tty, e.g.
``can.Bus(interface="slcan", channel=adapter.path, bitrate=1000000, sleep_after_open=0)``.
Three layers, each testable alone:

- ``SlcanProtocol``: the adapter's line protocol
  (docs/devices/xsens-can.md#slcan-line-protocol): commands in, replies
  and received-frame lines out, no I/O and no clock.
- ``CanBusModel``: whatever sits on the bus (``simulators.xsens_can`` provides 12 MTi
  nodes): frames due at a time, frames sent by the host.
- ``SlcanAdapter``: owns the pty and a thread; moves frames over the bus one at a time
  (lowest id wins arbitration, each frame takes its approximate bit time), turns them
  into lines while the channel is open, and writes the lines at the serial line rate
  (``serial_baud``; None for a USB CDC adapter, which has no UART). Lines the host does
  not take in time fill the adapter's RX FIFO; when it is full frames are dropped and the
  overrun flag is raised, as on a real adapter. An optional ``FaultInjector`` damages
  those lines on their way to the host (a noisy serial link: bytes dropped, inserted,
  flipped), silences the adapter for its scheduled stalls (frames received meanwhile
  are lost) and carries out its scheduled unplugs and replugs.

Hosts open ``SlcanAdapter.path``, a symlink the adapter keeps pointing at its current
pty (as ``PtySerialServer`` does): after ``unplug()`` the symlink is gone (opening fails,
an open port reads EIO), after ``replug()`` it points at a fresh pty and the adapter is
back in its power-on state (channel closed, bit rate unset), as a USB-CAN adapter that
re-enumerates under the same udev name.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import selectors
import shutil
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar, Protocol

if TYPE_CHECKING:
    from mocapd.simulators.faults import FaultInjector

log = logging.getLogger(__name__)

CR = b"\r"
BEL = b"\x07"

#: ``Sn`` codes (LAWICEL; S9 is the common 83.3 k extension). S7 is 800 k in the LAWICEL
#: manual, while python-can sends S7 for 750 k
#: (docs/devices/xsens-can.md#slcan-line-protocol): the adapter accepts both
#: by treating S7 as 800 k and matching a bus within 10 %.
BITRATE_CODES = {
    0: 10_000, 1: 20_000, 2: 50_000, 3: 100_000, 4: 125_000,
    5: 250_000, 6: 500_000, 7: 800_000, 8: 1_000_000, 9: 83_333,
}

#: ``F`` status flag bits.
FLAG_RX_FIFO_FULL = 0x01
FLAG_TX_FIFO_FULL = 0x02
FLAG_ERROR_WARNING = 0x04
FLAG_DATA_OVERRUN = 0x08
FLAG_ERROR_PASSIVE = 0x20
FLAG_ARBITRATION_LOST = 0x40
FLAG_BUS_ERROR = 0x80

#: Longest line: T + 8 id + DLC + 16 data + 4 timestamp + CR (CANable SLCAN_MTU).
MAX_LINE = 30


@dataclass(frozen=True, slots=True)
class CanFrame:
    """One classic CAN frame on the simulated bus."""

    arbitration_id: int
    data: bytes = b""
    extended: bool = False
    remote: bool = False
    dlc: int | None = None
    #: when the node queued it (monotonic s); None: when the adapter picked it up. A node
    #: that stamps its frames keeps bus order right even if the adapter thread wakes late.
    ready: float | None = field(default=None, compare=False)

    @property
    def length(self) -> int:
        return len(self.data) if self.dlc is None else self.dlc


def frame_bits(frame: CanFrame) -> int:
    """Approximate bits one frame occupies on the wire: the fixed fields of a base (47) or
    extended (67) frame, including the 3-bit interframe space, plus 8 per data byte. Bit
    stuffing (content dependent, at most about 20 %) is left out."""
    data_bits = 0 if frame.remote else 8 * frame.length
    return (67 if frame.extended else 47) + data_bits


def bitrate_from_btr(btr0: int, btr1: int, clock_hz: int = 8_000_000) -> int:
    """Bit rate of SJA1000 BTR0/BTR1 values; ``clock_hz`` is the CAN clock in python-can's
    ``BitTiming`` sense (8 MHz: the SJA1000's 16 MHz crystal divided by 2)."""
    brp = (btr0 & 0x3F) + 1
    tseg1 = (btr1 & 0x0F) + 1
    tseg2 = ((btr1 >> 4) & 0x07) + 1
    return round(clock_hz / (brp * (1 + tseg1 + tseg2)))


class SlcanProtocol:
    """The adapter's command state machine (no I/O). ``handle(line)`` takes one command
    without its CR and returns the reply bytes; ``encode_received(frame, now)`` is the line
    of a frame received from the bus (None while the channel is closed)."""

    hardware_version = "10"
    software_version = "13"
    serial_number = "SIM1"

    def __init__(self) -> None:
        self.open = False
        self.listen_only = False
        self.bitrate: int | None = None
        self.timestamps = False
        self.flags = 0
        self.acceptance_code = 0x00000000
        self.acceptance_mask = 0xFFFFFFFF
        self.sent: deque[CanFrame] = deque()

    def handle(self, line: bytes) -> bytes:
        """Execute one command line (without CR); returns the reply (ending in CR or BEL)."""
        try:
            text = line.decode("ascii")
        except UnicodeDecodeError:
            return BEL
        if not text:
            return CR  # an empty line (python-can writes one when it sets no data rate)
        cmd, arg = text[0], text[1:]
        if cmd in "tTrR":
            return self._transmit(cmd, arg)
        handler = self._COMMANDS.get(cmd)
        if handler is None:
            log.debug("slcan: unsupported command %r", text)
            return BEL
        return handler(self, arg)

    # -- setup ----------------------------------------------------------------------------

    def _set_bitrate(self, arg: str) -> bytes:
        if self.open or len(arg) != 1 or not arg.isdigit():
            return BEL
        self.bitrate = BITRATE_CODES[int(arg)]
        return CR

    def _set_btr(self, arg: str) -> bytes:
        if self.open or len(arg) != 4 or not _is_hex(arg):
            return BEL
        self.bitrate = bitrate_from_btr(int(arg[:2], 16), int(arg[2:], 16))
        return CR

    def _open(self, arg: str, listen_only: bool = False) -> bytes:
        if self.open or arg or self.bitrate is None:
            return BEL
        self.open = True
        self.listen_only = listen_only
        self.flags = 0
        return CR

    def _open_listen(self, arg: str) -> bytes:
        return self._open(arg, listen_only=True)

    def _close(self, arg: str) -> bytes:
        if not self.open or arg:
            return BEL
        self.open = False
        return CR

    def _timestamp(self, arg: str) -> bytes:
        if self.open or arg not in ("0", "1"):
            return BEL
        self.timestamps = arg == "1"
        return CR

    def _acceptance(self, arg: str, mask: bool) -> bytes:
        if self.open or len(arg) != 8 or not _is_hex(arg):
            return BEL
        if mask:
            self.acceptance_mask = int(arg, 16)
        else:
            self.acceptance_code = int(arg, 16)
        return CR

    def _code(self, arg: str) -> bytes:
        return self._acceptance(arg, mask=False)

    def _mask(self, arg: str) -> bytes:
        return self._acceptance(arg, mask=True)

    # -- queries --------------------------------------------------------------------------

    def _version(self, arg: str) -> bytes:
        return b"V" + (self.hardware_version + self.software_version).encode() + CR

    def _detailed_version(self, arg: str) -> bytes:
        return b"vmocapd-slcan-sim" + CR

    def _serial(self, arg: str) -> bytes:
        return b"N" + self.serial_number.encode() + CR

    def _status(self, arg: str) -> bytes:
        if not self.open:
            return BEL
        flags, self.flags = self.flags, 0
        return b"F%02X" % flags + CR

    # -- frames from the host -------------------------------------------------------------

    def _transmit(self, cmd: str, arg: str) -> bytes:
        if not self.open or self.listen_only:
            return BEL
        extended = cmd in "TR"
        remote = cmd in "rR"
        id_len = 8 if extended else 3
        if len(arg) < id_len + 1 or not _is_hex(arg[:id_len]) or not arg[id_len].isdigit():
            return BEL
        can_id = int(arg[:id_len], 16)
        dlc = int(arg[id_len])
        if can_id > (0x1FFFFFFF if extended else 0x7FF) or dlc > 8:
            return BEL
        payload = arg[id_len + 1:]
        if remote:
            if payload:
                return BEL
            frame = CanFrame(can_id, b"", extended, remote=True, dlc=dlc)
        else:
            if len(payload) != 2 * dlc or not _is_hex(payload or "0"):
                return BEL
            frame = CanFrame(can_id, bytes.fromhex(payload), extended)
        self.sent.append(frame)
        return CR

    _COMMANDS: ClassVar[dict[str, Callable[[SlcanProtocol, str], bytes]]] = {
        "S": _set_bitrate, "s": _set_btr, "O": _open, "L": _open_listen, "C": _close,
        "Z": _timestamp, "M": _code, "m": _mask, "V": _version, "v": _detailed_version,
        "N": _serial, "F": _status,
    }

    # -- frames to the host ---------------------------------------------------------------

    def encode_received(self, frame: CanFrame, now: float) -> bytes | None:
        """The line the adapter sends for ``frame`` received at ``now`` (None: closed)."""
        if not self.open:
            return None
        if frame.extended:
            head = b"%c%08X%d" % (b"R" if frame.remote else b"T", frame.arbitration_id,
                                  frame.length)
        else:
            head = b"%c%03X%d" % (b"r" if frame.remote else b"t", frame.arbitration_id,
                                  frame.length)
        body = b"" if frame.remote else frame.data.hex().upper().encode()
        stamp = b"%04X" % (int(now * 1000) % 60000) if self.timestamps else b""
        return head + body + stamp + CR


def _is_hex(text: str) -> bool:
    return all(c in "0123456789abcdefABCDEF" for c in text)


class CanBusModel(Protocol):
    """The nodes of a simulated bus, as the adapter sees them."""

    #: the bit rate the nodes are configured for.
    bitrate: int

    def next_deadline(self, now: float) -> float | None:
        """When the nodes next have frames to send (None: nothing scheduled)."""
        ...

    def due_frames(self, now: float, pending: int) -> list[CanFrame]:
        """Frames the nodes queue for transmission at ``now``; ``pending`` is how many
        earlier frames still wait for the bus (a node skips a sample while its previous
        one is still queued)."""
        ...

    def receive(self, frame: CanFrame, now: float) -> None:
        """A frame the host transmitted."""
        ...


class SlcanAdapter:
    """An SLCAN adapter on a pty carrying ``bus``. ``start()``, ``path``, ``stop()``.

    ``serial_baud``: the UART rate between adapter and host (8N1, 10 bits per byte), or
    None for a USB CDC adapter (no UART; python-can's tty baud setting is then ignored as
    by CANable-style adapters). ``rx_fifo``: how many received frames the adapter buffers
    for a host that does not read. ``faults``: see the module docstring. ``link_dir``,
    ``link_name``: where the stable symlink :attr:`path` lives (a fresh temporary
    directory, removed by :meth:`stop`, when ``link_dir`` is None).
    """

    def __init__(self, bus: CanBusModel, *, serial_baud: int | None = None,
                 rx_fifo: int = 256, faults: FaultInjector | None = None,
                 link_dir: str | os.PathLike[str] | None = None,
                 link_name: str = "ttySLCAN0") -> None:
        if serial_baud is not None and serial_baud <= 0:
            raise ValueError("serial_baud must be > 0 or None")
        self.bus = bus
        self.protocol = SlcanProtocol()
        self.serial_baud = serial_baud
        self.rx_fifo = rx_fifo
        self.faults = faults
        self.frames_delivered = 0
        self.frames_dropped = 0
        #: received frames lost because the adapter was stalled or unplugged
        self.frames_lost = 0
        self._master = -1
        self._slave = -1
        self._slave_path: str | None = None
        self._own_dir = link_dir is None
        self._dir = str(link_dir) if link_dir is not None else ""
        self._link_name = link_name
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._wake_r, self._wake_w = -1, -1
        self._lock = threading.Lock()
        self._plug_requests: deque[tuple[str, threading.Event]] = deque()

    @property
    def path(self) -> str:
        """The stable path hosts open (a symlink to the current pty; "" before start)."""
        return os.path.join(self._dir, self._link_name) if self._dir else ""

    @property
    def slave_path(self) -> str | None:
        """The current ``/dev/pts/N`` (None while unplugged)."""
        return self._slave_path

    @property
    def plugged(self) -> bool:
        return self._master >= 0

    # -- life cycle -----------------------------------------------------------------------

    def start(self) -> SlcanAdapter:
        if self._own_dir:
            self._dir = tempfile.mkdtemp(prefix="mocapd-slcan-")
        os.makedirs(self._dir, exist_ok=True)
        self._open_pty()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_w, False)
        attach = getattr(self.faults, "attach", None)
        if attach is not None:
            attach(self._wake)  # faults scheduled from another thread wake the loop
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="slcan-adapter", daemon=True)
        self._thread.start()
        log.info("slcan adapter on %s -> %s", self.path, self._slave_path)
        return self

    def stop(self) -> None:
        self._stop.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self._close_pty()
        for fd in (self._wake_r, self._wake_w):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._wake_r = self._wake_w = -1
        if self._own_dir and self._dir:
            shutil.rmtree(self._dir, ignore_errors=True)

    def unplug(self, timeout: float = 2.0) -> None:
        """Pull the USB cable: the pty and the symlink vanish; frames on the bus are lost."""
        self._request("unplug", timeout)

    def replug(self, timeout: float = 2.0) -> None:
        """Plug it back: a fresh pty behind the same :attr:`path`, adapter in power-on
        state (the host sets the bit rate and opens the channel again)."""
        self._request("replug", timeout)

    def _request(self, action: str, timeout: float) -> None:
        done = threading.Event()
        if self._thread is None or not self._thread.is_alive():
            self._plug(action, None)
            return
        self._plug_requests.append((action, done))
        self._wake()
        if not done.wait(timeout):
            raise TimeoutError(f"slcan adapter did not {action} in time")

    def _wake(self) -> None:
        if self._wake_w >= 0:
            with contextlib.suppress(OSError):
                os.write(self._wake_w, b"x")

    def _open_pty(self) -> None:
        from mocapd.simulators.pty_server import open_raw_pty

        self._master, self._slave, self._slave_path = open_raw_pty(self.path)

    def _close_pty(self) -> None:
        if self._dir:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.path)
        for fd in (self._master, self._slave):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = -1
        self._slave_path = None

    def __enter__(self) -> SlcanAdapter:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- the adapter's loop ---------------------------------------------------------------

    def _run(self) -> None:
        selector = selectors.DefaultSelector()
        selector.register(self._wake_r, selectors.EVENT_READ, "wake")
        registered = -1  # the master fd in the selector (changes on replug)
        self._inbox = bytearray()
        self._out = bytearray()  # bytes accepted for the UART / USB pipe
        self._rx_lines: deque[bytes] = deque()  # received-frame lines in the RX FIFO
        inbox, out, rx_lines = self._inbox, self._out, self._rx_lines
        queue: list[tuple[float, CanFrame]] = []  # frames waiting for the bus
        bus_free = time.monotonic()
        uart_free = bus_free
        writable_registered = False
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                self._plug_actions(now)
                if registered != self._master:  # unplugged or replugged just now
                    if registered >= 0:
                        with contextlib.suppress(KeyError, ValueError):
                            selector.unregister(registered)
                    if self._master >= 0:
                        selector.register(self._master, selectors.EVENT_READ, "host")
                    registered, writable_registered = self._master, False
                # Nodes queue their frames; the bus carries them one at a time.
                queue.extend((now if f.ready is None else min(f.ready, now), f)
                             for f in self.bus.due_frames(now, len(queue)))
                while queue:
                    item, end = self._next_on_bus(queue, bus_free)
                    if end > now:
                        break
                    queue.remove(item)
                    bus_free = end
                    self._deliver(item[1], end, rx_lines)
                # The line to the host.
                uart_free = self._drain(rx_lines, out, now, uart_free)
                want_write = bool(out) and registered >= 0
                if want_write != writable_registered:
                    events = selectors.EVENT_READ | (selectors.EVENT_WRITE if want_write else 0)
                    selector.modify(registered, events, "host")
                    writable_registered = want_write
                deadlines = [d for d in (self.bus.next_deadline(now),) if d is not None]
                if queue:
                    deadlines.append(self._next_on_bus(queue, bus_free)[1])
                if rx_lines and self.serial_baud is not None:
                    deadlines.append(uart_free)
                if self.faults is not None:
                    fault_deadline = self.faults.next_deadline(now)
                    if fault_deadline is not None:
                        deadlines.append(fault_deadline)
                timeout = max(0.0, min(deadlines) - time.monotonic()) if deadlines else 0.5
                for key, mask in selector.select(min(timeout, 0.5)):
                    if key.data == "wake":
                        with contextlib.suppress(OSError):
                            os.read(self._wake_r, 64)
                        continue
                    if mask & selectors.EVENT_READ:
                        self._read_host(inbox, out, rx_lines)
                    if mask & selectors.EVENT_WRITE and out:
                        self._write(out)
                if out:
                    self._write(out)
        except Exception:  # the adapter thread must report, not die silently
            log.exception("slcan adapter loop failed")
        finally:
            selector.close()
            while self._plug_requests:  # nobody waits for a stopped adapter
                self._plug_requests.popleft()[1].set()

    def _plug_actions(self, now: float) -> None:
        """Carry out requested and scheduled unplugs and replugs (on the loop thread)."""
        while self._plug_requests:
            action, done = self._plug_requests.popleft()
            try:
                self._plug(action, now)
            finally:
                done.set()
        if self.faults is not None:
            for action in self.faults.due_actions(now):
                self._plug(action, now)

    def _plug(self, action: str, now: float | None) -> None:
        if action == "unplug":
            if self._master < 0:
                return
            self._close_pty()
            log.info("slcan adapter unplugged from %s", self.path)
        elif action == "replug":
            if self._master >= 0:
                return
            self._open_pty()
            log.info("slcan adapter replugged at %s -> %s", self.path, self._slave_path)
        else:
            log.error("slcan adapter: unknown fault action %r", action)
            return
        # Power lost either way: a fresh adapter, channel closed, buffers empty.
        self.protocol = SlcanProtocol()
        for buffer in (getattr(self, "_inbox", None), getattr(self, "_out", None),
                       getattr(self, "_rx_lines", None)):
            if buffer is not None:
                buffer.clear()

    def _next_on_bus(self, queue: list[tuple[float, CanFrame]],
                     bus_free: float) -> tuple[tuple[float, CanFrame], float]:
        """The frame that wins arbitration next (lowest id among those ready when the bus
        frees up) and the time its transmission ends."""
        start = max(bus_free, min(t for t, _ in queue))
        ready = [item for item in queue if item[0] <= start]
        item = min(ready, key=lambda it: (it[1].arbitration_id, it[0]))
        return item, start + frame_bits(item[1]) / self.bus.bitrate

    def _deliver(self, frame: CanFrame, now: float, rx_lines: deque[bytes]) -> None:
        """A frame completed on the bus at ``now``: the adapter receives it."""
        proto = self.protocol
        if not proto.open:
            if self._master < 0:
                self.frames_lost += 1
            return
        if proto.bitrate is None or abs(proto.bitrate - self.bus.bitrate) > 0.1 * self.bus.bitrate:
            # Wrong bit rate: the controller sees only errors.
            proto.flags |= FLAG_BUS_ERROR | FLAG_ERROR_PASSIVE
            return
        line = proto.encode_received(frame, now)
        if line is None:
            return
        if len(rx_lines) >= self.rx_fifo:
            proto.flags |= FLAG_RX_FIFO_FULL | FLAG_DATA_OVERRUN
            self.frames_dropped += 1
            return
        rx_lines.append(line)
        self.frames_delivered += 1

    def _drain(self, rx_lines: deque[bytes], out: bytearray, now: float,
               uart_free: float) -> float:
        """Move FIFO lines to the output at the UART rate; returns when the UART is free."""
        if self.serial_baud is None:
            while rx_lines and len(out) < 4096:
                out += self._damaged(rx_lines.popleft(), now)
            return now
        byte_time = 10.0 / self.serial_baud
        uart_free = max(uart_free, now - byte_time)  # an idle UART does not bank time
        while rx_lines and uart_free <= now and len(out) < 64:
            line = rx_lines.popleft()
            out += self._damaged(line, now)
            uart_free += len(line) * byte_time
        return uart_free

    def _damaged(self, line: bytes, now: float) -> bytes:
        if self.faults is None:
            return line
        damaged = self.faults.process(line, now)
        if not damaged:
            self.frames_lost += 1  # a stall swallowed it (or every byte was dropped)
        return damaged

    def _read_host(self, inbox: bytearray, out: bytearray, rx_lines: deque[bytes]) -> None:
        try:
            data = os.read(self._master, 4096)
        except BlockingIOError:
            return
        except OSError as exc:
            if exc.errno == errno.EIO:  # no process has the slave open right now
                time.sleep(0.01)
                return
            raise
        inbox += data
        now = time.monotonic()
        while True:
            end = inbox.find(CR)
            if end < 0:
                if len(inbox) > MAX_LINE:
                    del inbox[:]
                    out += BEL
                break
            line = bytes(inbox[:end])
            del inbox[: end + 1]
            was_open = self.protocol.open
            out += self.protocol.handle(line)
            if was_open and not self.protocol.open:
                rx_lines.clear()  # closing the channel empties the receive FIFO
            while self.protocol.sent:
                self.bus.receive(self.protocol.sent.popleft(), now)

    def _write(self, out: bytearray) -> None:
        if self._master < 0:
            out.clear()  # unplugged: nowhere to go
            return
        try:
            written = os.write(self._master, out)
        except BlockingIOError:
            return
        except OSError as exc:
            if exc.errno == errno.EIO:
                return
            raise
        del out[:written]
