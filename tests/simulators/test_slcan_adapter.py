"""The simulated SLCAN adapter: LAWICEL line protocol, and python-can's own ``slcan``
interface connecting to it over a pty as to a real adapter."""

from __future__ import annotations

import os
import time

import can
import numpy as np
import pytest
from support import wait_until
from support.slcan_bus import ScriptedBus

from mocapd.simulators.faults import FaultInjector
from mocapd.simulators.slcan import (
    BEL,
    CR,
    FLAG_DATA_OVERRUN,
    CanFrame,
    SlcanAdapter,
    SlcanProtocol,
    bitrate_from_btr,
    frame_bits,
)


def test_open_sequence_and_replies():
    p = SlcanProtocol()
    assert p.handle(b"C") == BEL          # already closed
    assert p.handle(b"O") == BEL          # no bit rate yet
    assert p.handle(b"S8") == CR and p.bitrate == 1_000_000
    assert p.handle(b"") == CR
    assert p.handle(b"O") == CR and p.open
    assert p.handle(b"S6") == BEL         # bit rate only while closed
    assert p.handle(b"O") == BEL
    assert p.handle(b"V") == b"V1013\r"
    assert p.handle(b"N") == b"NSIM1\r"
    assert p.handle(b"F") == b"F00\r"
    assert p.handle(b"C") == CR and not p.open
    assert p.handle(b"F") == BEL
    assert p.handle(b"Q1") == BEL         # not implemented
    assert p.handle(b"\xff") == BEL


def test_host_frames_and_their_validation():
    p = SlcanProtocol()
    p.handle(b"S8")
    assert p.handle(b"t12320102") == BEL  # closed
    p.handle(b"O")
    assert p.handle(b"t12320102") == CR
    assert p.handle(b"T19FF00213AABBCC") == CR
    assert p.handle(b"r1238") == CR
    assert p.handle(b"t1232010") == BEL   # odd data length
    assert p.handle(b"t80010") == BEL     # id beyond 11 bits
    assert p.handle(b"t1239") == BEL      # DLC 9
    assert p.handle(b"t12Z0") == BEL
    assert list(p.sent) == [
        CanFrame(0x123, b"\x01\x02"),
        CanFrame(0x19FF0021, b"\xaa\xbb\xcc", extended=True),
        CanFrame(0x123, b"", remote=True, dlc=8),
    ]
    p.handle(b"C")
    p.handle(b"L")
    assert p.handle(b"t12320102") == BEL  # listen only


def test_received_frame_lines_match_protocols_md_examples():
    p = SlcanProtocol()
    p.handle(b"S8")
    assert p.encode_received(CanFrame(0x021, bytes.fromhex("76410000000030FB")), 0) is None
    p.handle(b"O")
    q = bytes.fromhex("76410000000030FB")
    assert p.encode_received(CanFrame(0x021, q), 0) == b"t021876410000000030FB\r"
    assert (p.encode_received(CanFrame(0x19FF0021, q, extended=True), 0)
            == b"T19FF0021876410000000030FB\r")
    p.handle(b"C")
    assert p.handle(b"Z1") == CR
    p.handle(b"O")
    assert p.encode_received(CanFrame(0x021, q), 4.660) == b"t021876410000000030FB1234\r"
    assert p.encode_received(CanFrame(0x021, q), 64.660) == b"t021876410000000030FB1234\r"


def test_bit_timing_helpers():
    assert bitrate_from_btr(0x00, 0x14) == 1_000_000  # 8 MHz, BRP 1, 1+5+2 tq
    assert bitrate_from_btr(0x01, 0x1C) == 250_000
    assert frame_bits(CanFrame(0x21, bytes(8))) == 111
    assert frame_bits(CanFrame(0x19FF0021, bytes(8), extended=True)) == 131


@pytest.fixture
def adapter_with(request):
    adapters = []

    def make(bus, **kw):
        a = SlcanAdapter(bus, **kw).start()
        adapters.append(a)
        return a

    yield make
    for a in adapters:
        a.stop()


def test_python_can_slcan_receives_and_sends(adapter_with):
    frames = [CanFrame(0x100 + i, bytes([i, 0xAB])) for i in range(20)]
    frames.append(CanFrame(0x19FF0021, bytes.fromhex("76420000000030FC"), extended=True))
    bus_model = ScriptedBus(frames)
    adapter = adapter_with(bus_model)
    with can.Bus(interface="slcan", channel=adapter.path, bitrate=1_000_000,
                 sleep_after_open=0) as bus:
        bus_model.start = time.monotonic() + 0.05  # frames begin once the channel is open
        got = []
        deadline = time.monotonic() + 60.0
        while len(got) < len(frames) and time.monotonic() < deadline:
            m = bus.recv(timeout=0.5)
            if m is not None:
                got.append(m)
        assert bus.get_version(timeout=1.0) == (10, 13)
        assert bus.get_serial_number(timeout=1.0) == "SIM1"
        bus.send(can.Message(arbitration_id=0x7E0, data=b"\x01\x02", is_extended_id=False))
        deadline = time.monotonic() + 60.0
        while not bus_model.received and time.monotonic() < deadline:
            bus.recv(timeout=0.05)
    assert [(m.arbitration_id, bytes(m.data), m.is_extended_id) for m in got] == [
        (f.arbitration_id, f.data, f.extended) for f in frames]
    assert bus_model.received == [CanFrame(0x7E0, b"\x01\x02")]
    # the adapter thread handles python-can's closing "C"
    assert wait_until(lambda: adapter.protocol.open is False)


def test_wrong_bitrate_sees_no_frames(adapter_with):
    bus_model = ScriptedBus([CanFrame(0x100, b"\x01")] * 5, bitrate=500_000)
    adapter = adapter_with(bus_model)
    with can.Bus(interface="slcan", channel=adapter.path, bitrate=1_000_000,
                 sleep_after_open=0) as bus:
        bus_model.start = time.monotonic()
        assert bus.recv(timeout=0.3) is None
    assert adapter.frames_delivered == 0


def test_uart_rate_limits_and_fifo_overflow_is_flagged(adapter_with):
    # 200 frames at 100 us spacing = 20 000 frames/s; a 115200 baud UART carries about
    # 11 520 bytes/s, i.e. ~720 lines of 16 bytes per second: the FIFO must overflow.
    frames = [CanFrame(0x100, bytes([i % 256, 1])) for i in range(200)]
    bus_model = ScriptedBus(frames, period=0.0001)
    adapter = adapter_with(bus_model, serial_baud=115200, rx_fifo=16)
    with can.Bus(interface="slcan", channel=adapter.path, bitrate=1_000_000,
                 sleep_after_open=0) as bus:
        bus_model.start = time.monotonic()
        got = 0
        deadline = time.monotonic() + 60.0
        # The adapter notices the scripted start within its 0.5 s idle wait; read until
        # every frame was put on the bus, then drain what the UART still delivers.
        while bus_model.sent < len(frames) and time.monotonic() < deadline:
            if bus.recv(timeout=0.05) is not None:
                got += 1
        t_sent = time.monotonic()
        first_frame = bus_model.start
        while time.monotonic() - t_sent < 0.2:
            if bus.recv(timeout=0.05) is not None:
                got += 1
        elapsed = time.monotonic() - first_frame
    assert adapter.frames_dropped > 0
    assert got <= adapter.frames_delivered
    assert got <= elapsed * 11520 / 16 + 2  # not faster than the UART
    assert adapter.protocol.flags & FLAG_DATA_OVERRUN or not adapter.protocol.open


# -- unplug, replug, stalls ---------------------------------------------------------------


class CountingBus:
    """One frame every ``period`` s from the first call on, its payload a 16-bit counter."""

    def __init__(self, period=0.005, bitrate=1_000_000):
        self.period = period
        self.bitrate = bitrate
        self.next = None
        self.count = 0

    def next_deadline(self, now):
        return now if self.next is None else self.next

    def due_frames(self, now, pending):
        if self.next is None:
            self.next = now
        out = []
        while self.next <= now:
            out.append(CanFrame(0x123, self.count.to_bytes(2, "big")))
            self.count += 1
            self.next += self.period
        return out

    def receive(self, frame, now):
        pass


def read_lines(port, seconds):
    """Everything the port gives during ``seconds`` (for what must not come)."""
    end = time.monotonic() + seconds
    data = b""
    while time.monotonic() < end:
        data += port.read(4096)
    return data


def read_until(port, done, timeout: float = 60.0) -> bytes:
    """What the port gives until ``done(data)`` (or the deadline of a loaded machine)."""
    end = time.monotonic() + timeout
    data = b""
    while not done(data) and time.monotonic() < end:
        data += port.read(4096)
    return data


def test_unplug_removes_the_path_and_replug_restores_the_power_on_state(adapter_with):
    import serial

    adapter = adapter_with(CountingBus())
    path = adapter.path
    assert os.path.islink(path) and os.path.realpath(path) == adapter.slave_path
    with serial.Serial(path, timeout=0.05) as port:
        port.write(b"S8\rO\r")
        # frames flow while the channel is open
        assert b"t1232" in read_until(port, lambda d: b"t1232" in d)
        adapter.unplug()
        assert not os.path.lexists(path) and not adapter.plugged
        with pytest.raises(serial.SerialException):
            read_lines(port, 0.2)  # an open port reads EIO
    with pytest.raises(serial.SerialException):
        serial.Serial(path)
    lost = adapter.frames_lost
    # the bus keeps going; the dead adapter loses it all
    assert wait_until(lambda: adapter.frames_lost > lost)
    adapter.replug()
    assert os.path.realpath(path) == adapter.slave_path
    with serial.Serial(path, timeout=0.05) as port:
        assert read_lines(port, 0.2) == b""  # channel closed after the power cycle
        port.write(b"O\r")
        assert read_until(port, lambda d: len(d) > 0) == BEL  # no bit rate since power-on
        port.write(b"S8\rO\r")
        assert b"t1232" in read_until(port, lambda d: b"t1232" in d)
    adapter.replug()  # already plugged: nothing happens
    assert os.path.realpath(path) == adapter.slave_path


def test_scheduled_stall_loses_frames_and_scheduled_unplug_replugs(adapter_with):
    faults = FaultInjector()
    adapter = adapter_with(CountingBus(), faults=faults)
    with can.Bus(interface="slcan", channel=adapter.path, bitrate=1_000_000,
                 sleep_after_open=0) as bus:
        faults.stall(0.3, time.monotonic() + 0.15)
        counters: list[int] = []

        def past_the_stall() -> bool:
            m = bus.recv(timeout=0.05)
            if m is not None:
                counters.append(int.from_bytes(m.data, "big"))
            jumps = np.diff(counters)
            return bool(jumps.size) and jumps.max() >= 45 and \
                len(jumps) - int(np.argmax(jumps)) > 5

        assert wait_until(past_the_stall, 60.0, interval=0.0), counters
    jumps = np.diff(counters)
    # 0.3 s of 5 ms frames swallowed, not delayed: the counter jumps by about 60 (more
    # if a loaded adapter thread was late around the stall)
    assert jumps.max() >= 45
    assert adapter.frames_lost >= 45
    assert faults.summary()["stall"] == 1
    path = adapter.path
    faults.unplug(time.monotonic() + 0.05, 1.0)  # long enough to be seen
    assert wait_until(lambda: not os.path.lexists(path))
    assert wait_until(lambda: os.path.exists(path))
    with can.Bus(interface="slcan", channel=path, bitrate=1_000_000,
                 sleep_after_open=0) as bus:
        assert bus.recv(timeout=1.0) is not None
    assert faults.summary() == {"stall": 1, "unplug": 1, "replug": 1}
