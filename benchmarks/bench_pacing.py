"""Benchmark of the simulated serial line on a pty: how close the server comes to the
line rate, what it costs in CPU idle and streaming, and the rates a host reaches
through it (a standalone bird, 12 birds in group mode on one 115200 baud port).

The tests check what holds on any machine (never faster than the line, an idle server
asleep in ``poll``, the in-process UART model exact); these wall-clock figures depend
on the machine and its load, so they are measured here.

Run: ``.venv/bin/python benchmarks/bench_pacing.py [--out FILE] [--seconds S]``.
Prints a JSON object; with ``--out`` (default ``benchmarks/results/latest/pacing.json``) also
writes it there.
"""

from __future__ import annotations

import argparse
import json
import queue
import time
from pathlib import Path

import numpy as np
import serial
from _results import result_path

from mocapd.drivers.device import Device, DeviceState
from mocapd.drivers.flock.driver import SHORT_WAITS, FlockDriver
from mocapd.simulators.base import SimulatedSerialDevice
from mocapd.simulators.flock import FlockSimulator
from mocapd.simulators.pty_server import PtySerialServer

HERE = Path(__file__).resolve().parent


class _Streamer(SimulatedSerialDevice):
    """``S`` starts 16-byte records at ``rate_hz`` (skipped while the UART is busy),
    ``s`` stops."""

    def __init__(self, baudrate: int, rate_hz: float) -> None:
        self.baudrate = baudrate
        self.period = 1.0 / rate_hz
        self.streaming = False
        self.next_t = 0.0

    def receive(self, data: bytes, now: float) -> None:
        for b in data:
            if b == ord("S"):
                self.streaming, self.next_t = True, now
            elif b == ord("s"):
                self.streaming = False

    def transmit(self, now: float, tx_backlog: int) -> bytes:
        if not self.streaming or now < self.next_t:
            return b""
        while self.next_t <= now:
            self.next_t += self.period
        return b"\xaa" + bytes(15) if tx_backlog == 0 else b""

    def next_deadline(self, now: float) -> float | None:
        return self.next_t if self.streaming else None


def throughput(baud: int, seconds: float) -> dict:
    """Bytes per second a host reads from a device streaming faster than the line, and
    the process CPU time per second meanwhile (server thread and reader)."""
    with PtySerialServer(_Streamer(baud, 5000.0)) as srv, \
            serial.serial_for_url(srv.path, timeout=0.05) as port:
        port.write(b"S")
        time.sleep(0.3)
        port.reset_input_buffer()
        t0, c0, w0, n = time.monotonic(), time.process_time(), srv.wakeups, 0
        while time.monotonic() - t0 < seconds:
            n += len(port.read(4096))
        elapsed = time.monotonic() - t0
        cpu = time.process_time() - c0
        wakeups = srv.wakeups - w0
        port.write(b"s")
    return {"line_bytes_per_s": baud / 10, "read_bytes_per_s": round(n / elapsed, 1),
            "ratio": round(n / elapsed / (baud / 10), 4),
            "cpu_s_per_s": round(cpu / elapsed, 4), "server_wakeups_per_s":
            round(wakeups / elapsed, 1)}


def idle_cost(seconds: float) -> dict:
    """CPU time per second and wake-ups of a server whose device has nothing to send."""
    with PtySerialServer(_Streamer(115200, 100.0)) as srv:
        c0 = time.process_time()
        time.sleep(seconds)
        cpu = time.process_time() - c0
    return {"cpu_s_per_s": round(cpu / seconds, 5), "wakeups": srv.wakeups}


def flock_rate(birds: int, seconds: float) -> dict:
    """Frames per second a host gets from ``birds`` receivers on one 115200 baud port
    (slope of arrival time against frame index, steady state)."""
    sim = FlockSimulator(birds=birds, autoconfig_s=0.05).start()
    frames: queue.SimpleQueue = queue.SimpleQueue()
    driver = FlockDriver("flock", {**SHORT_WAITS, "birds": birds})
    device = Device(driver, {"port": sim.path, "baudrate": 115200}, frames.put,
                    watchdog_s=1.0, backoff=(0.2,))
    try:
        device.start()
        if not device.wait_for_state(DeviceState.STREAMING, 30.0):
            raise RuntimeError(f"flock did not stream: {device.stats()}")
        time.sleep(seconds + 0.2)
    finally:
        device.stop(3.0)
        sim.stop()
    got = [frames.get() for _ in range(frames.qsize())]
    steady = [f for f in got if f.received_ns >= got[0].received_ns + 200_000_000]
    t = np.array([f.received_ns for f in steady]) / 1e9
    rate = float(np.polyfit(t - t[0], np.arange(len(t)), 1)[0]) if len(t) > 2 else 0.0
    return {"birds": birds, "frames": len(got), "frames_per_s": round(rate, 2),
            "measurement_rate_hz": driver.measurement_rate_hz}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(result_path("pacing")))
    parser.add_argument("--seconds", type=float, default=2.0)
    args = parser.parse_args(argv)
    result = {
        "throughput": {str(baud): throughput(baud, args.seconds) for baud in (115200, 38400)},
        "idle_server": idle_cost(args.seconds),
        # 12 birds pos-quat at 115200 baud: the line carries about 64 frames a second
        "flock_1_bird": flock_rate(1, args.seconds),
        "flock_12_birds": flock_rate(12, args.seconds),
    }
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
