"""The hosted read path against its frozen copy (``reference_hosted_stream.py``), on ptys.

Two Flocks' ports, one read the way it was (pyserial's read, VMIN lowered to 1 before a
read above 64, the recordable proxy's ``__getattr__``), one the current way (``os.read``,
VMIN lowered straight to what the frame will want, the serial proxy's own ``read``), get
the same bytes in the same chunks, damaged at random (the current one rearmed, its VMIN
set, after each read, as its host does once it handled the read's frames): both must
report readable alike
and read the same bytes, give the same frames, faults and VMINs, record the same bytes
while a recording runs, hand the port back as pyserial set it and fail alike when the
pty hangs up.
"""

from __future__ import annotations

import array
import fcntl
import os
import select
import sys
import termios
import threading
import tty
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from support import wait_until

from mocapd.daemon.config import DeviceConfig
from mocapd.daemon.service import DeviceRecording, _RecordableLink
from mocapd.drivers.capture.format import CaptureReader, Direction, RecordType
from mocapd.drivers.device import Device, DeviceStopped, HostedStream, _StoppableLink
from mocapd.drivers.flock.driver import FlockDriver
from mocapd.drivers.flock.words import pack_words
from mocapd.drivers.transports.errors import LinkLost
from mocapd.drivers.transports.serial_link import SerialLink

sys.path.insert(0, str(Path(__file__).resolve().parent))

import reference_hosted_stream as reference

BIRDS = 12


class _Flag(threading.Event):
    """The cancel flag as the frozen read had it (an event), true once set."""

    def __bool__(self) -> bool:
        return self.is_set()


class CancelledReferenceLink(reference.ReferenceSerialLink):
    def __init__(self, port: str) -> None:
        super().__init__(port)
        self._cancelled = _Flag()

    def cancel(self) -> None:
        self._cancelled.set()
        self._serial.cancel_read()


class Side:
    """One port, its device and its hosted stream, current or as it was."""

    def __init__(self, tmp: Path, name: str, as_it_was: bool) -> None:
        self.master, slave = os.openpty()
        tty.setraw(slave)
        port = os.ttyname(slave)
        self.link = (CancelledReferenceLink if as_it_was else SerialLink)(port)
        os.close(slave)
        self.frames: list[Any] = []
        self.driver = FlockDriver(name, {"birds": BIRDS})
        # the bytes read, as the decoder is fed them (the current read takes them from
        # the descriptor itself, not through the link's read)
        self.taken = 0
        feed = self.driver.decoder.feed

        def counted_feed(data: bytes, received_ns: int) -> list[Any]:
            self.taken += len(data)
            return feed(data, received_ns)

        self.driver.decoder.feed = counted_feed
        self.device = Device(self.driver, {"port": port}, self.frames.append)
        config = DeviceConfig(name=name, model="flock", link={"port": port})
        self.recording = DeviceRecording(config, "serial", BIRDS)
        proxy = _RecordableLink(self.link, self.recording) if as_it_was \
            else self.recording.wrap(self.link)
        #: reads through the recordable proxy (the current read: only while it records,
        #: or when the direct read got nothing)
        self.proxied = 0
        if not as_it_was:
            proxy_read = proxy.read

            def counted_read(size: int, timeout: float) -> bytes:
                self.proxied += 1
                return proxy_read(size, timeout)

            proxy.read = counted_read
        self.stoppable = _StoppableLink(proxy, self.device._stop, "serial")
        self.hosted_type = reference.HostedStream if as_it_was else HostedStream
        self.host()
        self.vmin_before = self.vmin()
        self.written = 0
        self.poller = select.poll()
        self.poller.register(self.stream.fd, select.POLLIN)
        self.tmp = tmp

    def host(self) -> None:
        self.stream = self.hosted_type(self.device, self.stoppable, self.link.fileno())

    def vmin(self) -> int:
        return int(termios.tcgetattr(self.link.fileno())[6][termios.VMIN])

    def waiting(self) -> int:
        buf = array.array("i", [0])
        fcntl.ioctl(self.link.fileno(), termios.FIONREAD, buf, True)
        return buf[0]

    def settled(self) -> bool:
        return self.waiting() == self.written - self.taken

    def readable(self) -> bool:
        return bool(self.poller.poll(0))

    def read(self) -> bool:
        """A read as the host does it: ``on_readable``, then (current) ``rearm``."""
        kept = self.stream.on_readable()
        rearm = getattr(self.stream, "rearm", None)
        if rearm is not None:
            rearm()
        return kept

    def close(self) -> None:
        self.link.close()
        if self.master >= 0:
            os.close(self.master)


def _record(x: int, y: int) -> bytes:
    words = np.array([x, y, -x, 32764, 0, 0, 0], dtype=np.int16)
    return pack_words(words[None])[0].tobytes()


def _stream(rng: np.random.Generator, frames: int) -> bytes:
    """``frames`` group-mode frames of slowly moving birds, a few of them damaged."""
    out = bytearray()
    for k in range(frames):
        frame = bytearray(b"".join(_record(100 + k + a, 50 - k) + bytes([a])
                                   for a in range(1, BIRDS + 1)))
        damage = rng.random()
        if damage < 0.04:
            frame[rng.integers(len(frame))] ^= 1 << int(rng.integers(8))
        elif damage < 0.07:
            del frame[rng.integers(len(frame))]
        elif damage < 0.09:
            frame.insert(int(rng.integers(len(frame))), int(rng.integers(256)))
        elif damage < 0.1:
            del frame[: int(rng.integers(1, 60))]
        out += frame
    return bytes(out)


def _chunks(rng: np.random.Generator, data: bytes) -> list[bytes]:
    out, pos = [], 0
    while pos < len(data):
        kind = rng.random()
        size = int(rng.integers(1, 12) if kind < 0.4 else rng.integers(12, 90) if kind < 0.8
                   else rng.integers(90, 420))
        out.append(data[pos:pos + size])
        pos += size
    return out


def _captured(path: Path) -> bytes:
    return b"".join(r.payload for r in CaptureReader(path)
                    if r.type is RecordType.SERIAL and r.direction is Direction.DEVICE_TO_HOST)


def _write_and_settle(sides: list[Any], chunk: bytes) -> None:
    """Write ``chunk`` to each side's port and wait until each has settled on it."""
    for side in sides:
        os.write(side.master, chunk)
        side.written += len(chunk)
    for side in sides:
        assert wait_until(side.settled, 10.0)


def _same_frames(a: list[Any], b: list[Any]) -> None:
    assert len(a) == len(b)
    for fa, fb in zip(a, b, strict=True):
        assert fa.sequence == fb.sequence
        np.testing.assert_array_equal(fa.position, fb.position)
        np.testing.assert_array_equal(fa.orientation, fb.orientation)
        np.testing.assert_array_equal(fa.valid, fb.valid)


@pytest.fixture
def sides(tmp_path):
    pair = [Side(tmp_path, "old", True), Side(tmp_path, "new", False)]
    yield pair
    for side in pair:
        side.close()


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_hosted_read_is_the_same_as_it_was(sides, tmp_path, seed):
    rng = np.random.default_rng(seed)
    chunks = _chunks(rng, _stream(rng, 400))
    start_rec, stop_rec = len(chunks) // 4, len(chunks) // 2
    window: dict[str, list[int]] = {}
    proxied = {"outside": 0, "inside": 0}
    for i, chunk in enumerate(chunks):
        if i in (start_rec, stop_rec):
            for side in sides:
                if i == start_rec:
                    side.recording.start(tmp_path / f"{side.driver.name}{seed}.mcr")
                else:
                    side.recording.stop()[1].close()
                window.setdefault(side.driver.name, []).append(side.taken)
        _write_and_settle(sides, chunk)
        for _ in range(4):
            readable = [side.readable() for side in sides]
            assert readable[0] == readable[1], f"chunk {i}"
            if not readable[0]:
                break
            before = sides[1].proxied
            old_fed, new_due = sides[0].stream._last_valid, sides[1].stream.watchdog_due_ns
            kept = [side.read() for side in sides]
            # the watchdog fed by the same reads (a valid reading in their frames)
            assert (sides[0].stream._last_valid != old_fed) == \
                (sides[1].stream.watchdog_due_ns != new_due), f"chunk {i}"
            assert sides[0].stream.valid == sides[1].stream.valid
            proxied["inside" if start_rec <= i < stop_rec else "outside"] += \
                sides[1].proxied - before
            assert kept == [True, True]
            assert [s.stream.fresh for s in sides] == [sides[0].stream.fresh] * 2
            assert sides[0].taken == sides[1].taken
            assert sides[0].vmin() == sides[1].vmin(), f"chunk {i}"
        else:
            pytest.fail("a port stayed readable after four reads")
    old, new = sides
    assert old.stream.reads == new.stream.reads
    # the current read goes through the link's layers while it records, else reads the
    # descriptor itself
    assert proxied["outside"] == 0, proxied
    assert proxied["inside"] > 0, proxied
    assert old.taken == new.taken == old.written
    _same_frames(old.frames, new.frames)
    assert len(new.frames) > 300
    # the device's counters as its _deliver keeps them (the current read delivers itself)
    for side in sides:
        assert side.device.stats().frames == len(side.frames)
        assert side.device._last_frame_ns is not None
        assert all(f.decoded_ns for f in side.frames)
    assert old.driver.faults.snapshot() == new.driver.faults.snapshot()
    assert sum(new.driver.faults.snapshot().values()) > 0  # the damage was seen
    sent = b"".join(chunks)
    for side in sides:
        a, b = window[side.driver.name]
        assert _captured(tmp_path / f"{side.driver.name}{seed}.mcr") == sent[a:b]
    # the port goes back as pyserial set it
    for side in sides:
        side.stream.finish()
        assert side.vmin() == side.vmin_before
    # the pty hangs up (a frame's VMIN set): both fail alike
    for side in sides:
        side.host()
        os.write(side.master, chunks[0][:20])
        side.written += 20
        assert wait_until(side.readable, 10.0)
        assert side.read() is True
        os.close(side.master)
        side.master = -1
        assert wait_until(side.readable, 10.0)
        assert side.read() is False
        side.stream.finish()
    assert type(old.stream.error) is type(new.stream.error) is LinkLost
    assert str(old.stream.error).replace(old.link.port, "") == \
        str(new.stream.error).replace(new.link.port, "")


def test_a_stop_ends_the_hosted_read_as_it_did(sides):
    for side in sides:
        os.write(side.master, _record(1, 2) + b"\x01")
        side.written += 15
        assert wait_until(side.settled, 10.0)
        side.device._stop.set()
        assert side.read() is False
        assert isinstance(side.stream.error, DeviceStopped)
        assert side.taken == 0


def test_a_consumer_error_counts_as_it_did(sides):
    """A consumer that raises on some frames: both reads count it alike and go on."""
    for side in sides:
        def flaky(frame: Any, seen: list[Any] = side.frames) -> None:
            seen.append(frame)
            if frame.sequence % 3 == 1:
                raise RuntimeError("consumer down")

        side.device._on_frame = flaky
    rng = np.random.default_rng(5)
    chunks = _chunks(rng, _stream(rng, 40))
    for chunk in chunks:
        _write_and_settle(sides, chunk)
        for _ in range(4):
            readable = [side.readable() for side in sides]
            assert readable[0] == readable[1]
            if not readable[0]:
                break
            assert [side.read() for side in sides] == [True, True]
    old, new = sides
    _same_frames(old.frames, new.frames)
    assert len(new.frames) > 20
    assert old.driver.faults.snapshot() == new.driver.faults.snapshot()
    assert new.driver.faults.snapshot()["consumer_error"] == (len(new.frames) + 1) // 3
    assert old.device.stats().frames == new.device.stats().frames == len(new.frames)
