"""A tiny simulated serial device and a read helper, for the pty server, recorder and
replay tests."""

from __future__ import annotations

import time

import serial

from mocapd.simulators.base import SimulatedSerialDevice


class TinyDevice(SimulatedSerialDevice):
    """A test device: ``?`` answers ``OK\\r``, ``S`` streams numbered 16-byte records at a
    fixed rate (skipping while the UART is busy, as trackers do), ``s`` stops, any
    other byte is echoed upper-cased."""

    record_size = 16

    def __init__(self, baudrate: int = 115200, rate_hz: float = 2000.0) -> None:
        self.baudrate = baudrate
        self.period = 1.0 / rate_hz
        self.pending = bytearray()
        self.streaming = False
        self.next_t = 0.0
        self.counter = 0
        self.resets = 0
        self.received = bytearray()

    def receive(self, data: bytes, now: float) -> None:
        self.received += data
        for b in data:
            if b == ord("?"):
                self.pending += b"OK\r"
            elif b == ord("S"):
                self.streaming, self.next_t = True, now
            elif b == ord("s"):
                self.streaming = False
            else:
                self.pending += bytes([b]).upper()

    def record(self) -> bytes:
        self.counter = (self.counter + 1) % 65536
        body = self.counter.to_bytes(2, "little") + bytes(range(self.record_size - 3))
        return b"\xaa" + body

    def transmit(self, now: float, tx_backlog: int) -> bytes:
        out = bytes(self.pending)
        self.pending.clear()
        if self.streaming and now >= self.next_t:
            while self.next_t <= now:
                self.next_t += self.period
            if tx_backlog == 0:
                out += self.record()
        return out

    def next_deadline(self, now: float) -> float | None:
        if self.pending:
            return now
        return self.next_t if self.streaming else None

    def reset(self, now: float) -> None:
        self.resets += 1
        self.streaming = False
        self.pending.clear()


def read_exactly(port: serial.Serial, n: int, timeout: float = 2.0) -> bytes:
    out = bytearray()
    end = time.monotonic() + timeout
    while len(out) < n and time.monotonic() < end:
        out += port.read(n - len(out))
    return bytes(out)
