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


def test_commands_reach_device_and_replies_come_back(server):
    with serial.serial_for_url(server.path, baudrate=115200, timeout=1.0) as port:
        port.write(b"?ab")
        assert read_exactly(port, 5) == b"OK\rAB"
    assert bytes(server.device.received) == b"?ab"
    assert server.bytes_from_host == 3 and server.bytes_to_host == 5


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
def test_throughput_is_paced_at_the_baud_rate(baud):
    with PtySerialServer(TinyDevice(baudrate=baud, rate_hz=5000.0)) as srv, \
            serial.serial_for_url(srv.path, timeout=0.05) as port:
        port.write(b"S")
        read_exactly(port, 2000, timeout=0.3)  # let the stream settle
        t0 = time.monotonic()
        n = 0
        while time.monotonic() - t0 < 0.5:
            n += len(port.read(4096))
        rate = n / (time.monotonic() - t0)
        port.write(b"s")
    expected = baud / 10
    assert rate == pytest.approx(expected, rel=0.04)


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


def test_host_close_and_reopen_while_server_runs(server):
    port = serial.serial_for_url(server.path, timeout=1.0)
    port.write(b"?")
    assert read_exactly(port, 3) == b"OK\r"
    # The reply to this one arrives while nobody has the port open: the pty must survive.
    port.write(b"late")
    port.close()
    time.sleep(0.05)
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
        time.sleep(0.05)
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


def test_idle_server_does_not_spin():
    with PtySerialServer(TinyDevice()) as srv:
        c0 = time.thread_time()
        t0 = time.process_time()
        time.sleep(0.3)
        busy = time.process_time() - t0
        assert srv.running
    assert busy < 0.05, busy
    assert c0 >= 0


def test_host_not_reading_loses_bytes_but_server_survives():
    # Stream into a port nobody reads: the pty fills up, the overrun is counted, and a
    # host that comes back still talks to the device.
    with PtySerialServer(TinyDevice(baudrate=4_000_000, rate_hz=20000.0)) as srv:
        with serial.serial_for_url(srv.path, timeout=0.5) as port:
            port.write(b"S")
        deadline = time.monotonic() + 3.0
        while srv.overrun_bytes == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert srv.overrun_bytes > 0
        with serial.serial_for_url(srv.path, timeout=0.1) as port:
            port.write(b"s")
            time.sleep(0.05)
            port.reset_input_buffer()
            port.write(b"?")
            # Stale stream bytes still in the kernel's pty buffers may come first.
            got = bytearray()
            deadline = time.monotonic() + 2.0
            while not got.endswith(b"OK\r") and time.monotonic() < deadline:
                got += port.read(4096)
            assert got.endswith(b"OK\r")
        assert srv.running
