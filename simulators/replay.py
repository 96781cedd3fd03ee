"""Replay captures bit-exactly at the recorded pace, anchored to what the host does.

A capture interleaves what the host sent with what the device answered. Replaying the
device side on a fixed clock would break as soon as the live host is faster or slower
than the recorded one (its handshake would get replies before it asked). So the device's
output is cut into *segments*: segment 0 is what the device sent before the host's first
recorded transmission, segment k what it sent after the host's k-th transmission and
before the next. Segment 0 starts when the replay starts (a CAN replay can wait for the
host to open the channel), with its first item; segment k starts when the live
host has sent everything up to the end of its recorded k-th transmission (matched by byte
count for serial, by operation count for HID and CAN). Within a segment each item keeps
its recorded delay from the anchor, divided by ``speed``; items never overtake each
other across segments. Every recorded device byte, report or frame is served once, in
order, so a driver reading the replay decodes exactly the frames of the capture.

- :class:`SerialReplayDevice`: a ``SimulatedSerialDevice`` for ``PtySerialServer``. A
  capture stamps device bytes with the host's read time, i.e. when the last byte of a
  chunk had arrived; the replay hands each chunk to the server's UART ``len / rate``
  earlier (at the recorded baud rate), so its last byte arrives at the recorded time.
  The server paces at ``baudrate`` = recorded baud x ``speed``.
- :class:`HidReplayDevice`: a ``SimulatedHidDevice`` for ``simulators.hid_double``: input
  reports at their times, feature-report replies as recorded.
- :class:`CanReplayBus`: a ``CanBusModel`` for ``simulators.slcan.SlcanAdapter`` fed from
  a python-can log; :func:`replay_to_bus` plays the device frames into any python-can bus.

``speed=math.inf`` replays as fast as the host takes it.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import can

from mocapd.drivers.capture.can_log import CanCaptureReader
from mocapd.drivers.capture.format import (
    CaptureReader,
    Direction,
    HidKind,
    RecordType,
    encode_feature_request,
    open_capture,
)
from mocapd.simulators.base import SimulatedSerialDevice

log = logging.getLogger(__name__)

T = TypeVar("T")
H2D, D2H = Direction.HOST_TO_DEVICE, Direction.DEVICE_TO_HOST
#: The UART rate used for ``speed=math.inf`` (bytes are then limited only by the pty).
FASTEST_BAUD = 1_000_000_000


@dataclass(slots=True)
class ReplayStats:
    """How the live host followed the capture."""

    host_items_matched: int = 0  # recorded host transmissions the live host completed
    host_mismatches: int = 0  # host bytes / operations that differ from the recording
    host_extra: int = 0  # host bytes / operations beyond the end of the recording
    items_served: int = 0  # device chunks, reports or frames handed out


class AnchoredSchedule(Generic[T]):
    """Device output in segments, each released relative to the moment it is anchored.

    ``segments[0]`` is anchored by :meth:`start`, ``segments[k]`` by ``anchor(k - 1)``
    (the host's k-th recorded transmission, counted from 0). Items are ``(delay, item)``
    with ``delay`` in recorded seconds from the anchor.
    """

    def __init__(self, segments: Sequence[Sequence[tuple[float, T]]], speed: float) -> None:
        if not speed > 0:
            raise ValueError("speed must be > 0 (math.inf: as fast as possible)")
        self.segments = [list(s) for s in segments]
        self.speed = float(speed)
        self._queue: deque[tuple[float, T]] = deque()
        self._last_release = -math.inf
        self._anchored = 0  # segments scheduled so far
        self.started = False

    def start(self, now: float) -> None:
        if not self.started:
            self.started = True
            self._schedule(0, now)

    def anchor(self, host_index: int, now: float) -> None:
        """The host completed its recorded transmission ``host_index`` at ``now``."""
        self._schedule(host_index + 1, now)

    def _schedule(self, segment: int, now: float) -> None:
        if segment >= len(self.segments) or segment < self._anchored:
            return
        self._anchored = segment + 1
        for delay, item in self.segments[segment]:
            release = now if math.isinf(self.speed) else now + max(delay, 0.0) / self.speed
            release = max(release, self._last_release)  # never overtake earlier items
            self._last_release = release
            self._queue.append((release, item))

    def repeat(self, segment: int, now: float) -> None:
        """Schedule ``segment`` once more, from ``now`` (a looped replay)."""
        first = self.segments[segment][0][0] if self.segments[segment] else 0.0
        for delay, item in self.segments[segment]:
            release = now if math.isinf(self.speed) else now + max(delay - first, 0.0) / self.speed
            release = max(release, self._last_release)
            self._last_release = release
            self._queue.append((release, item))

    def due(self, now: float) -> list[T]:
        out = []
        while self._queue and self._queue[0][0] <= now:
            out.append(self._queue.popleft()[1])
        return out

    def peek_due(self, now: float) -> T | None:
        """The first item if it is due at ``now``, left in place."""
        if self._queue and self._queue[0][0] <= now:
            return self._queue[0][1]
        return None

    def pop_due(self, now: float) -> T | None:
        """The first item if it is due at ``now``."""
        if self._queue and self._queue[0][0] <= now:
            return self._queue.popleft()[1]
        return None

    def next_release(self) -> float | None:
        return self._queue[0][0] if self._queue else None

    @property
    def pending(self) -> int:
        return len(self._queue)

    @property
    def finished(self) -> bool:
        """Every segment anchored and every item released."""
        return self._anchored >= len(self.segments) and not self._queue


def _segments(records: Sequence[Any], is_host: Callable[[Any], bool],
              item: Callable[[Any], tuple[float, Any] | None], t: Callable[[Any], float]
              ) -> tuple[list[Any], list[list[tuple[float, Any]]]]:
    """Split records (file order) into the host's transmissions and device segments."""
    hosts: list[Any] = []
    segments: list[list[tuple[float, Any]]] = [[]]
    anchor_t = 0.0
    for rec in records:
        if is_host(rec):
            hosts.append(rec)
            segments.append([])
            anchor_t = t(rec)
            continue
        entry = item(rec)
        if entry is not None:
            lead, value = entry
            segments[-1].append((t(rec) - anchor_t - lead, value))
    if segments[0]:
        # Before the host's first transmission the device was already talking; the time
        # from the capture start to its first item is the host's start-up, not the
        # device's: segment 0 starts with its first item.
        first = segments[0][0][0]
        segments[0] = [(delay - first, value) for delay, value in segments[0]]
    return hosts, segments


def _load(capture: CaptureReader | str | os.PathLike[str], transport: str) -> CaptureReader:
    reader = capture if isinstance(capture, CaptureReader) else open_capture(capture)
    if reader.header.transport != transport:
        raise ValueError(f"{reader.path}: a {reader.header.transport} capture, not {transport}")
    return reader


def _spliced(segment: Sequence[tuple[float, bytes]],
             splice: Callable[[bytes], int]) -> list[tuple[float, bytes]]:
    """The segment's items cut after the bytes ``splice`` keeps (whole records)."""
    left = splice(b"".join(p for _, p in segment))
    cut: list[tuple[float, bytes]] = []
    for delay, payload in segment:
        if left <= 0:
            break
        cut.append((delay, payload[:left]))
        left -= len(payload)
    return cut


class SerialReplayDevice(SimulatedSerialDevice):
    """Serves a serial capture's device->host bytes to a live host (see module doc).

    Args:
        capture: a path or an open ``CaptureReader`` of a serial capture.
        speed: recorded pace multiplier (``math.inf``: as fast as possible).
        baudrate: the recorded line rate; defaults to the header's ``settings.baudrate``.
        loop: when the stream (the longest segment, what followed the host's stream
            command) has been served and the host is still streaming, serve it again,
            until the host sends its next recorded command. A capture that ends where it
            began (a performer back in the reference posture) loops without a jump.
        splice: with ``loop``, how many of the stream's bytes make whole device records
            (the device family's rule, e.g. ``simulators.flock.stream_splice``): the
            repeats end there, so the seam cuts no record; without it a record cut at
            the seam is a framing fault for the host to resync on.
    """

    def __init__(self, capture: CaptureReader | str | os.PathLike[str], *,
                 speed: float = 1.0, baudrate: int | None = None, loop: bool = False,
                 splice: Callable[[bytes], int] | None = None) -> None:
        reader = _load(capture, "serial")
        self.header = reader.header
        records = [r for r in reader if r.type is RecordType.SERIAL]
        self.capture_problem = reader.problem
        recorded_baud = baudrate or self.header.settings.get("baudrate")
        self.recorded_baudrate = int(recorded_baud) if recorded_baud else None
        rate = self.recorded_baudrate / 10 if self.recorded_baudrate else None
        hosts, segments = _segments(
            records, lambda r: r.direction is H2D,
            lambda r: (len(r.payload) / rate if rate else 0.0, r.payload),
            lambda r: r.t)
        self._host = b"".join(r.payload for r in hosts)
        self._host_ends: list[int] = []
        total = 0
        for r in hosts:
            total += len(r.payload)
            self._host_ends.append(total)
        self.device_bytes = sum(len(p) for s in segments for _, p in s)
        self.schedule: AnchoredSchedule[bytes] = AnchoredSchedule(segments, speed)
        self.speed = speed
        base = self.recorded_baudrate or 115200
        self.baudrate = int(min(base * speed, FASTEST_BAUD))
        self.stats = ReplayStats()
        self.bytes_served = 0
        self._host_pos = 0
        self._next_host = 0
        self.loop = loop
        self.loops = 0
        sizes = [sum(len(p) for _, p in seg) for seg in segments]
        self._stream_segment = max(range(len(sizes)), key=sizes.__getitem__) if sizes else 0
        if loop and splice is not None and self._stream_segment > 0:
            # The stream ends on a whole record, the first time through and every repeat
            # (the recording's cut-off record tail is never served).
            cut = _spliced(segments[self._stream_segment], splice)
            self.schedule.segments[self._stream_segment] = cut
            self.device_bytes = sum(len(p) for s in self.schedule.segments for _, p in s)

    @property
    def finished(self) -> bool:
        """All recorded host bytes came and all device bytes went out."""
        return self.schedule.finished

    @property
    def remaining_bytes(self) -> int:
        """Recorded device bytes not served yet."""
        return self.device_bytes - self.bytes_served

    def receive(self, data: bytes, now: float) -> None:
        self.schedule.start(now)
        expected = self._host[self._host_pos:self._host_pos + len(data)]
        if len(expected) < len(data):
            self.stats.host_extra += len(data) - len(expected)
        bad = sum(a != b for a, b in zip(expected, data, strict=False))
        if bad:
            if not self.stats.host_mismatches:
                log.warning("replay: host diverges from the capture at host byte %d "
                            "(sent %r, recorded %r)", self._host_pos, bytes(data[:16]),
                            expected[:16])
            self.stats.host_mismatches += bad
        self._host_pos += len(data)
        while self._next_host < len(self._host_ends) and \
                self._host_ends[self._next_host] <= self._host_pos:
            self.schedule.anchor(self._next_host, now)
            self._next_host += 1
            self.stats.host_items_matched += 1

    def transmit(self, now: float, tx_backlog: int) -> bytes:
        # The backlog is ignored on purpose: a replay skips nothing.
        self.schedule.start(now)
        if (self.loop and not self.schedule.pending and self._stream_segment > 0
                and self._next_host == self._stream_segment):
            # The host is past the stream command and has not sent the next one.
            self.schedule.repeat(self._stream_segment, now)
            self.loops += 1
        data = b"".join(chunks := self.schedule.due(now))
        self.stats.items_served += len(chunks)
        self.bytes_served += len(data)
        return data

    def next_deadline(self, now: float) -> float | None:
        self.schedule.start(now)
        if (self.loop and not self.schedule.pending and self._stream_segment > 0
                and self._next_host == self._stream_segment):
            return now
        return self.schedule.next_release()

    def reset(self, now: float) -> None:
        log.info("replay: device reset (RTS pulse / replug) ignored; the capture goes on")


@dataclass(frozen=True, slots=True)
class _HostOp:
    kind: HidKind
    payload: bytes


class HidReplayDevice:
    """A ``SimulatedHidDevice`` (``simulators.hid_double``) serving a HID capture.

    Input reports come at their recorded times, anchored to the host's output and
    feature reports; ``get_feature`` returns the recorded reply of the matching request.
    ``info`` is the enumeration dict (from ``settings`` ``vendor_id``/``product_id`` of
    the header unless given). ``clock`` gives the device's time in seconds (the wall
    clock; a ``simulators.stepping.StepClock``'s ``now`` to step it in-process, where a
    read with a zero timeout returns the report due at that time, if any).
    """

    def __init__(self, capture: CaptureReader | str | os.PathLike[str], *,
                 speed: float = 1.0, info: dict[str, Any] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        reader = _load(capture, "hid")
        self.header = reader.header
        records = [r for r in reader if r.type is RecordType.HID]
        self.capture_problem = reader.problem
        replies: dict[int, bytes] = {}
        hosts: list[Any] = []
        for rec in records:
            if rec.direction is H2D:
                hosts.append(rec)
            elif rec.kind is HidKind.FEATURE_GET and hosts and \
                    hosts[-1].kind is HidKind.FEATURE_GET:
                replies[len(hosts) - 1] = rec.payload
        host_records, segments = _segments(
            [r for r in records if r.direction is H2D or r.kind is HidKind.INPUT],
            lambda r: r.direction is H2D, lambda r: (0.0, r.payload), lambda r: r.t)
        self._host_ops = [_HostOp(r.kind, r.payload) for r in host_records]
        self.reports_total = sum(len(seg) for seg in segments)
        self._replies = replies
        self.schedule: AnchoredSchedule[bytes] = AnchoredSchedule(segments, speed)
        self.stats = ReplayStats()
        self._next_host = 0
        self._cond = threading.Condition()
        settings = self.header.settings
        self.info = info or {
            "path": str(settings.get("path", "replay")).encode(),
            "vendor_id": int(settings.get("vendor_id", 0)),
            "product_id": int(settings.get("product_id", 0)),
            "serial_number": str(settings.get("serial_number", "")),
            "release_number": 0, "manufacturer_string": "", "product_string": "replay",
            "usage_page": 0, "usage": 0, "interface_number": 0,
        }

    @property
    def finished(self) -> bool:
        """All recorded host operations came and all input reports were read."""
        with self._cond:
            return self.schedule.finished

    @property
    def remaining_reports(self) -> int:
        """Recorded input reports not read yet."""
        return self.reports_total - self.stats.items_served

    # -- SimulatedHidDevice -------------------------------------------------------------

    def read_report(self, timeout_s: float | None, gone: threading.Event) -> bytes | None:
        end = None if timeout_s is None else self._clock() + timeout_s
        with self._cond:
            while True:
                now = self._clock()
                self.schedule.start(now)
                report = self.schedule.pop_due(now)
                if report is not None:
                    self.stats.items_served += 1
                    return report
                release = self.schedule.next_release()
                if gone.is_set() or (end is not None and now >= end):
                    return None
                wait = [0.1]  # re-check ``gone`` at least this often
                if end is not None:
                    wait.append(end - now)
                if release is not None:
                    wait.append(release - now)
                self._cond.wait(max(min(wait), 0.0))

    def write_report(self, data: bytes) -> int:
        self._host_op(HidKind.OUTPUT, bytes(data))
        return len(data)

    def set_feature(self, data: bytes) -> int:
        self._host_op(HidKind.FEATURE_SEND, bytes(data))
        return len(data)

    def get_feature(self, report_id: int, max_length: int) -> bytes | None:
        index = self._host_op(HidKind.FEATURE_GET,
                              encode_feature_request(report_id, max_length))
        return None if index is None else self._replies.get(index)

    # -- internals ----------------------------------------------------------------------

    def _host_op(self, kind: HidKind, payload: bytes) -> int | None:
        with self._cond:
            now = self._clock()
            self.schedule.start(now)
            if self._next_host >= len(self._host_ops):
                self.stats.host_extra += 1
                return None
            index = self._next_host
            expected = self._host_ops[index]
            if expected.kind is not kind or expected.payload != payload:
                if not self.stats.host_mismatches:
                    log.warning("replay: host HID operation %d is %s %r, recorded %s %r",
                                index, kind.name, payload[:16], expected.kind.name,
                                expected.payload[:16])
                self.stats.host_mismatches += 1
            self._next_host += 1
            self.stats.host_items_matched += 1
            self.schedule.anchor(index, now)
            self._cond.notify_all()
            return index


class CanReplayBus:
    """A ``CanBusModel`` (``simulators.slcan``) whose nodes replay a CAN capture.

    Frames the host received in the capture (``is_rx``) are sent on the bus at their
    recorded times, anchored to the frames the host sent (matched in order). The bus
    bit rate comes from the sidecar's ``settings.bitrate`` unless given.

    ``ready``: the replay starts at the first poll where ``ready()`` is true (without it,
    at the first poll). An adapter discards frames while its channel is closed, so a
    capture of a driver that only listens must wait for the host to open the channel:
    :func:`slcan_replay` wires this up.
    """

    def __init__(self, capture: CanCaptureReader | str | os.PathLike[str], *,
                 speed: float = 1.0, bitrate: int | None = None,
                 ready: Callable[[], bool] | None = None) -> None:
        from mocapd.simulators.slcan import CanFrame

        reader = capture if isinstance(capture, CanCaptureReader) else CanCaptureReader(capture)
        self.header = reader.header
        records = reader.records()
        self.capture_problem = reader.problem
        settings = self.header.settings if self.header is not None else {}
        self.bitrate = int(bitrate or settings.get("bitrate", 500_000))

        def frame(msg: can.Message) -> CanFrame:
            return CanFrame(msg.arbitration_id, bytes(msg.data), msg.is_extended_id,
                            msg.is_remote_frame, msg.dlc if msg.is_remote_frame else None)

        hosts, segments = _segments(
            records, lambda r: r.direction is H2D, lambda r: (0.0, frame(r.message)),
            lambda r: r.t)
        self._host_frames = [frame(r.message) for r in hosts]
        self.frames_total = sum(len(seg) for seg in segments)
        self.schedule: AnchoredSchedule[Any] = AnchoredSchedule(segments, speed)
        self.stats = ReplayStats()
        self.ready = ready
        self._next_host = 0

    @property
    def finished(self) -> bool:
        """All recorded host frames came and all device frames went on the bus."""
        return self.schedule.finished

    @property
    def remaining_frames(self) -> int:
        """Recorded device frames not sent yet."""
        return self.frames_total - self.stats.items_served

    def _start(self, now: float) -> bool:
        if not self.schedule.started:
            if self.ready is not None and not self.ready():
                return False
            self.schedule.start(now)
        return True

    def next_deadline(self, now: float) -> float | None:
        if not self._start(now):
            return None
        return self.schedule.next_release()

    def due_frames(self, now: float, pending: int) -> list[Any]:
        """Due frames in recorded order. The adapter sends queued frames by arbitration
        (lowest id first), so frames are handed over only when its queue is empty, and
        only a run of non-decreasing ids: the bus then keeps the recorded order."""
        if not self._start(now) or pending:
            return []
        frames: list[Any] = []
        while True:
            head = self.schedule.peek_due(now)
            if head is None or (frames and head.arbitration_id < frames[-1].arbitration_id):
                break
            frames.append(self.schedule.pop_due(now))
        self.stats.items_served += len(frames)
        return frames

    def receive(self, frame: Any, now: float) -> None:
        self.schedule.start(now)  # a host frame means the channel is open
        if self._next_host >= len(self._host_frames):
            self.stats.host_extra += 1
            return
        expected = self._host_frames[self._next_host]
        if (expected.arbitration_id, expected.data, expected.extended) != (
                frame.arbitration_id, bytes(frame.data), frame.extended):
            if not self.stats.host_mismatches:
                log.warning("replay: host CAN frame %d is %s, recorded %s", self._next_host,
                            frame, expected)
            self.stats.host_mismatches += 1
        self.schedule.anchor(self._next_host, now)
        self._next_host += 1
        self.stats.host_items_matched += 1


def slcan_replay(capture: CanCaptureReader | str | os.PathLike[str], *, speed: float = 1.0,
                 **adapter_options: Any) -> Any:
    """A (not yet started) ``SlcanAdapter`` whose bus replays ``capture``; the replay
    starts when the host opens the CAN channel. The ``CanReplayBus`` is ``adapter.bus``."""
    from mocapd.simulators.slcan import SlcanAdapter

    holder: list[Any] = []
    bus = CanReplayBus(capture, speed=speed, ready=lambda: bool(holder and
                                                              holder[0].protocol.open))
    adapter = SlcanAdapter(bus, **adapter_options)
    holder.append(adapter)
    return adapter


def replay_to_bus(capture: CanCaptureReader | str | os.PathLike[str], bus: can.BusABC, *,
                  speed: float = 1.0, stop: threading.Event | None = None) -> int:
    """Send a CAN capture's device frames (``is_rx``) into ``bus`` at their recorded
    times from now (no anchoring to host frames: for in-process buses such as
    python-can's ``virtual``). Blocks until done or ``stop`` is set; returns the count.
    """
    reader = capture if isinstance(capture, CanCaptureReader) else CanCaptureReader(capture)
    stop = stop or threading.Event()
    start = time.monotonic()
    sent = 0
    for rec in reader:
        if rec.direction is not D2H:
            continue
        if not math.isinf(speed):
            delay = start + rec.t / speed - time.monotonic()
            if delay > 0 and stop.wait(delay):
                break
        if stop.is_set():
            break
        msg = rec.message
        bus.send(can.Message(arbitration_id=msg.arbitration_id, data=msg.data,
                             is_extended_id=msg.is_extended_id,
                             is_remote_frame=msg.is_remote_frame, dlc=msg.dlc))
        sent += 1
    return sent
