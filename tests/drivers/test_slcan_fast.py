"""The block-reading SLCAN bus: the same messages as python-can's own ``slcan`` interface,
from the simulated adapter over a real pty, in far fewer reads of the port."""

from __future__ import annotations

import time

import can
import pytest
from can.interfaces.slcan import slcanBus
from support import wait_until
from support.slcan_bus import ScriptedBus

from mocapd.drivers.transports.can_link import CanLink
from mocapd.drivers.transports.errors import LinkLost
from mocapd.drivers.transports.slcan_fast import FastSlcanBus
from mocapd.simulators.slcan import CanFrame, SlcanAdapter


@pytest.fixture
def adapter_with():
    adapters: list[SlcanAdapter] = []

    def make(bus, **kw) -> SlcanAdapter:
        adapters.append(SlcanAdapter(bus, **kw).start())
        return adapters[-1]

    yield make
    for a in adapters:
        a.stop()


def _frames(n: int) -> list[CanFrame]:
    """``n`` standard frames, an extended one and an empty one, in arbitration order (so a
    backlog the adapter sends by CAN priority keeps the order)."""
    assert n <= 0x600
    frames = [CanFrame(0x100 + i, bytes([i % 256, 0xAB, i // 256])) for i in range(n)]
    frames.append(CanFrame(0x7FF, b""))
    frames.append(CanFrame(0x19FF0021, bytes.fromhex("76420000000030FC"), extended=True))
    return frames


def _receive(bus: can.BusABC, count: int) -> list[can.Message]:
    got: list[can.Message] = []
    deadline = time.monotonic() + 60.0
    while len(got) < count and time.monotonic() < deadline:
        m = bus.recv(timeout=0.5)
        if m is not None:
            got.append(m)
    return got


def test_every_message_and_reply_as_python_can_parses_them(adapter_with):
    # python-can's own slcan bus is the reference for parsing and commands; it is not run
    # here because on a loaded machine its byte-per-read loop lets the adapter's FIFO
    # overflow (seen: 2 of 42 frames lost), the very reason for the block reader.
    assert issubclass(FastSlcanBus, slcanBus)
    frames = _frames(40)
    model = ScriptedBus(frames)
    adapter = adapter_with(model)
    with FastSlcanBus(channel=adapter.path, bitrate=1_000_000, sleep_after_open=0) as bus:
        model.start = time.monotonic() + 0.05
        got = _receive(bus, len(frames))
        assert bus.get_version(timeout=1.0) == (10, 13)
        assert bus.get_serial_number(timeout=1.0) == "SIM1"
        bus.send(can.Message(arbitration_id=0x7E0, data=b"\x01\x02", is_extended_id=False))
        assert wait_until(lambda: bus.recv(timeout=0.01) is None and bool(model.received),
                          60.0)
    assert [(m.arbitration_id, bytes(m.data), m.is_extended_id) for m in got] == [
        (f.arbitration_id, f.data, f.extended) for f in frames]
    assert model.received == [CanFrame(0x7E0, b"\x01\x02")]


def test_a_burst_is_read_whole_in_few_reads(adapter_with):
    frames = _frames(400)
    model = ScriptedBus(frames, period=0.001)  # 12 Xsens nodes at 100 Hz come to 1200/s
    adapter = adapter_with(model, rx_fifo=4096)  # a late adapter thread must not drop
    with FastSlcanBus(channel=adapter.path, bitrate=1_000_000, sleep_after_open=0) as bus:
        reads: list[int] = []
        original = bus._read_block

        def counted(fd: int) -> bytes:
            data = original(fd)
            reads.append(len(data))
            return data

        bus._read_block = counted  # type: ignore[method-assign]
        model.start = time.monotonic()
        got = _receive(bus, len(frames))
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
        (f.arbitration_id, f.data) for f in frames]
    # python-can's own reader makes one read per byte; this one takes what is waiting
    assert sum(reads) >= len(frames) * 10
    assert len(reads) <= sum(reads) / 4


def test_can_link_slcan_uses_the_block_reader_and_reports_a_lost_adapter(adapter_with):
    model = ScriptedBus(_frames(5))
    adapter = adapter_with(model)
    link = CanLink("slcan", adapter.path, 1_000_000, sleep_after_open=0)
    try:
        assert isinstance(link.bus, FastSlcanBus)
        model.start = time.monotonic()
        assert link.recv(timeout=30.0) is not None
        adapter.stop()  # the adapter is unplugged: its pty goes away
        with pytest.raises(LinkLost):
            deadline = time.monotonic() + 60.0
            while time.monotonic() < deadline:
                link.recv(timeout=0.2)
    finally:
        link.close()
