"""The pty server: commands in, replies out, UART pacing, close/reopen, unplug/replug."""

from __future__ import annotations

import os
import time

import pytest
import serial
from support.tiny_device import TinyDevice, read_exactly

from mocapd.drivers.capture.format import Direction
from mocapd.simulators.pty_server import PtySerialServer


@pytest.fixture
def server():
    srv = PtySerialServer(TinyDevice()).start()
    yield srv
    srv.stop()


def test_commands_reach_device_and_replies_come_back(server, wait_until):
    with serial.serial_for_url(server.path, baudrate=115200, timeout=1.0) as port:
        port.write(b"?ab")
        assert read_exactly(port, 5) == b"OK\rAB"
    assert bytes(server.device.received) == b"?ab"
    assert server.bytes_from_host == 3
    # Counted once the write that delivers the bytes returns, which can be just after
    # the host has read them.
    assert wait_until(lambda: server.bytes_to_host == 5, 10.0), server.bytes_to_host


def test_no_echo_and_binary_transparent(server):
    # Raw mode: CR, LF, 0x03 (^C), 0x11/0x13 (XON/XOFF) and 0xFF pass unchanged.
    payload = bytes([0x0D, 0x0A, 0x03, 0x11, 0x13, 0x7F, 0xFF, 0x00])
    with serial.serial_for_url(server.path, timeout=1.0) as port:
        port.write(payload)
        got = read_exactly(port, len(payload))
    expected = bytes(payload).upper()
    assert got == expected
    assert bytes(server.device.received) == payload


@pytest.mark.parametrize("baud", [115200, 38400])
def test_the_stream_is_never_faster_than_the_baud_rate(baud, wait_until):
    # The UART releases bytes at baud / 10 per second from the moment streaming starts:
    # whenever we look, no more than that has reached the host (a late, loaded server
    # can only send less; how close to the line rate it gets is ``make bench``).
    with PtySerialServer(TinyDevice(baudrate=baud, rate_hz=5000.0)) as srv, \
            serial.serial_for_url(srv.path, timeout=0.05) as port:
        before = srv.bytes_to_host
        started = time.monotonic()
        port.write(b"S")
        got = bytearray()

        def read_and_check() -> bool:
            got.extend(port.read(4096))
            sent = srv.bytes_to_host - before
            assert sent <= baud / 10 * (time.monotonic() - started) + TinyDevice.record_size
            return len(got) >= baud // 20  # half a second's worth on a quiet machine

        assert wait_until(read_and_check, 60.0)
        port.write(b"s")
        assert wait_until(lambda: not srv.device.streaming)
    assert got[0] == 0xAA  # whole records from the start


def test_device_skips_records_while_uart_busy():
    # 16-byte records at 2000 Hz want 32 kB/s; 115200 baud carries 11.52 kB/s, so the
    # host sees at most 720 records/s and every record it sees is whole.
    with PtySerialServer(TinyDevice(rate_hz=2000.0)) as srv, \
            serial.serial_for_url(srv.path, timeout=0.05) as port:
        port.write(b"S")
        data = read_exactly(port, 16 * 300, timeout=2.0)
        port.write(b"s")
    assert len(data) == 16 * 300
    records = [data[i:i + 16] for i in range(0, len(data), 16)]
    assert all(r[0] == 0xAA and r[3:] == bytes(range(13)) for r in records)


def test_host_close_and_reopen_while_server_runs(server, wait_until):
    port = serial.serial_for_url(server.path, timeout=1.0)
    port.write(b"?")
    assert read_exactly(port, 3) == b"OK\r"
    # The reply to this one arrives while nobody has the port open: the pty must survive.
    port.write(b"late")
    port.close()
    assert wait_until(lambda: server.bytes_to_host == 3 + 4)  # "LATE" into the closed port
    port = serial.serial_for_url(server.path, timeout=1.0)
    port.reset_input_buffer()
    port.write(b"?")
    assert read_exactly(port, 3) == b"OK\r"
    port.close()
    assert server.running


def test_unplug_then_replug_on_the_same_path(server):
    port = serial.serial_for_url(server.path, timeout=0.5)
    first_slave = server.slave_path
    server.unplug()
    assert not os.path.exists(server.path)
    with pytest.raises(serial.SerialException):
        port.read(1)
    port.close()
    with pytest.raises(serial.SerialException):
        serial.serial_for_url(server.path)
    server.replug()
    assert os.path.islink(server.path)
    assert os.readlink(server.path) == server.slave_path
    assert server.device.resets == 1  # a replug is a power cycle
    with serial.serial_for_url(server.path, timeout=1.0) as port:
        port.write(b"?")
        assert read_exactly(port, 3) == b"OK\r"
    assert first_slave is not None


def test_pulse_reset_resets_device_and_drops_uart_backlog(server):
    with serial.serial_for_url(server.path, timeout=0.2) as port:
        port.write(b"S")
        assert len(read_exactly(port, 64)) == 64
        server.pulse_reset()
        assert server.device.resets == 1
        assert not server.device.streaming
        # pulse_reset returns once the server thread has reset the device and emptied the
        # UART: whatever the host has not read yet is already in the pty
        port.reset_input_buffer()
        assert port.read(16) == b""


def test_tap_sees_both_directions():
    seen: list[tuple[Direction, bytes]] = []
    with PtySerialServer(TinyDevice(), tap=lambda d, b, t: seen.append((d, b))) as srv, \
            serial.serial_for_url(srv.path, timeout=1.0) as port:
        port.write(b"?x")
        read_exactly(port, 4)
    sent = b"".join(b for d, b in seen if d is Direction.HOST_TO_DEVICE)
    got = b"".join(b for d, b in seen if d is Direction.DEVICE_TO_HOST)
    assert sent == b"?x" and got == b"OK\rX"


def test_stop_removes_link_and_thread():
    srv = PtySerialServer(TinyDevice()).start()
    path = srv.path
    assert os.path.islink(path)
    srv.stop()
    assert not srv.running
    assert not os.path.exists(path)
    assert not os.path.exists(os.path.dirname(path))


def test_an_idle_server_sleeps_in_poll():
    # An idle device has no deadline: the thread blocks in poll until the host or a
    # command wakes it. (What streaming costs in CPU is a figure of ``make bench``.)
    with PtySerialServer(TinyDevice()) as srv:
        time.sleep(0.3)  # the idle time under test, not a synchronisation
        idle_wakeups = srv.wakeups
        assert srv.running
    assert idle_wakeups <= 3, idle_wakeups


def test_host_not_reading_loses_bytes_but_server_survives(wait_until):
    # Stream into a port nobody reads: the pty fills up, the overrun is counted, and a
    # host that comes back still talks to the device.
    with PtySerialServer(TinyDevice(baudrate=4_000_000, rate_hz=20000.0)) as srv:
        with serial.serial_for_url(srv.path, timeout=0.5) as port:
            port.write(b"S")
        assert wait_until(lambda: srv.overrun_bytes > 0)
        with serial.serial_for_url(srv.path, timeout=0.1) as port:
            port.write(b"s")
            assert wait_until(lambda: not srv.device.streaming)
            port.reset_input_buffer()
            port.write(b"?")
            # Stale stream bytes still in the kernel's pty buffers may come first.
            got = bytearray()
            assert wait_until(lambda: (got.extend(port.read(4096)), got.endswith(b"OK\r"))[1])
        assert srv.running


def test_the_device_hears_host_bytes_no_earlier_than_they_were_written(wait_until):
    # A fault scheduled on the server clock (a stall from "now") must see a command the
    # host wrote after it: the device is never handed bytes stamped before their write.
    class StampingDevice(TinyDevice):
        def __init__(self) -> None:
            super().__init__()
            self.heard_at: list[float] = []

        def receive(self, data: bytes, now: float) -> None:
            self.heard_at.append(now)
            super().receive(data, now)

    device = StampingDevice()
    with PtySerialServer(device) as srv, \
            serial.serial_for_url(srv.path, timeout=1.0) as port:
        for i in range(20):
            written = time.monotonic()
            port.write(b"a")
            assert wait_until(lambda: len(device.heard_at) > i, 10.0)  # noqa: B023
            assert device.heard_at[-1] >= written


def test_bytes_to_the_host_are_stamped_when_their_write_begins(monkeypatch):
    # The host can read bytes (and, woken by them, take the server thread's CPU) before
    # the write that delivers them returns: the tap's time is taken before the write, so
    # a latency measured from it never starts after the host already had the bytes.
    from mocapd.simulators import pty_server

    stamps: list[int] = []
    srv = PtySerialServer(TinyDevice(), tap=lambda d, b, t: stamps.append(t)
                          if d is Direction.DEVICE_TO_HOST else None)
    write, began = os.write, []

    def timed_write(fd: int, data: bytes) -> int:
        if fd == srv._master:
            began.append(time.monotonic_ns())
        return write(fd, data)

    monkeypatch.setattr(pty_server.os, "write", timed_write)
    with srv, serial.serial_for_url(srv.path, timeout=1.0) as port:
        for _ in range(5):
            port.write(b"?x")
            assert read_exactly(port, 4) == b"OK\rX"
    assert len(stamps) >= 5 and len(began) == len(stamps)
    assert all(t <= start for t, start in zip(stamps, began, strict=True))
