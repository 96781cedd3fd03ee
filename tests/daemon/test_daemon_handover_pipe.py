"""The hand-over's wake-up pipe holds a byte exactly while a wake-up is signalled.

``FrameHandover`` writes its wake-up byte under its lock and ``take`` reads the pipe only
when one was written (a take after the loop's own puts reads nothing: no system call per
hosted frame). Device threads putting frames while the loop takes them must never leave
a frame without a readable pipe (a lost wake-up) nor a readable pipe with nothing
signalled (a loop that wakes for nothing, every iteration).
"""

from __future__ import annotations

import os
import select
import threading

from mocapd.daemon.frames import FrameHandover
from mocapd.drivers.frame import SensorFrame


def _readable(fd: int) -> bool:
    return bool(select.select([fd], [], [], 0)[0])


def _frame(device: str) -> SensorFrame:
    return SensorFrame.empty(device, 1)


def _device_frames(batch: object) -> int:
    return sum(len(v) for k, v in batch.frames.items() if k != "loop")  # type: ignore[attr-defined]


def test_a_take_after_the_hosts_own_puts_reads_nothing(monkeypatch) -> None:
    handover = FrameHandover(8)
    reads: list[int] = []
    real_read = os.read
    monkeypatch.setattr(os, "read", lambda fd, n: reads.append(fd) or real_read(fd, n))
    try:
        handover.start_hosting()
        handover.put(_frame("a"))
        assert not _readable(handover.fd)
        assert len(handover.take().frames["a"]) == 1
        assert reads == []
        done = threading.Thread(target=handover.put, args=(_frame("b"),))
        done.start()
        done.join()
        assert _readable(handover.fd)
        assert len(handover.take().frames["b"]) == 1
        assert reads == [handover.fd]
        assert not _readable(handover.fd)
    finally:
        handover.close()


def test_no_wake_up_is_lost_or_left_over_under_concurrent_puts() -> None:
    handover = FrameHandover(10_000)
    puts_each = 2000
    taken = 0

    def device(name: str) -> None:
        for _ in range(puts_each):
            handover.put(_frame(name))

    try:
        handover.start_hosting()
        threads = [threading.Thread(target=device, args=(f"d{k}",)) for k in range(3)]
        for t in threads:
            t.start()
        while any(t.is_alive() for t in threads):
            if select.select([handover.fd], [], [], 0.01)[0]:  # the loop's poll
                taken += _device_frames(handover.take())
                handover.put(_frame("loop"))  # the host's own put: no byte
                taken += _device_frames(handover.take())
        for t in threads:
            t.join()
        if taken < 3 * puts_each:  # frames still queued: the pipe must say so
            assert _readable(handover.fd)
            taken += _device_frames(handover.take())
        assert taken == 3 * puts_each
        assert not _readable(handover.fd)
        # a put from a device thread wakes the loop again
        t = threading.Thread(target=handover.put, args=(_frame("d0"),))
        t.start()
        t.join()
        assert _readable(handover.fd)
    finally:
        handover.close()
