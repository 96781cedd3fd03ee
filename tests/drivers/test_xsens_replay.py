"""Record a live Xsens bus through Device, replay the capture on the simulated SLCAN
adapter, and check the replayed frames are the capture's content."""

from __future__ import annotations

import queue
import time

import can
import numpy as np

from mocapd.drivers.capture.format import CaptureHeader
from mocapd.drivers.capture.recorder import recording_wrapper
from mocapd.drivers.device import Device
from mocapd.drivers.xsens.driver import XsensCanDriver
from mocapd.simulators.replay import CanReplayBus
from mocapd.simulators.slcan import SlcanAdapter
from mocapd.simulators.source import TrackSource
from mocapd.simulators.xsens_can import XsensCanSimulator

SETTINGS = {"sensors": 3, "rate": 50.0, "bitrate": 1_000_000, "group_window": 1.0}


def collect(device_frames: queue.Queue, n: int, timeout: float = 60.0) -> list:
    """``n`` frames, waiting at most ``timeout`` s (a deadline for a loaded machine:
    python-can's slcan reader is slow there, never a reason to fail)."""
    got, deadline = [], time.monotonic() + timeout
    while len(got) < n and time.monotonic() < deadline:
        try:
            got.append(device_frames.get(timeout=0.1))
        except queue.Empty:
            continue
    return got


def run_device(path: str, n: int, wrapper=None) -> list:
    driver = XsensCanDriver("mti", SETTINGS)
    frames: queue.Queue = queue.Queue()
    device = Device(driver, {"interface": "slcan", "channel": path, "bitrate": 1_000_000,
                             "sleep_after_open": 0}, frames.put_nowait, watchdog_s=2.0,
                    link_wrapper=wrapper)
    device.start()
    try:
        return collect(frames, n)
    finally:
        device.stop()


def test_replayed_capture_gives_the_recorded_frames(tmp_path):
    times = np.linspace(0, 3, 301)
    q = np.zeros((len(times), 3, 4))
    q[..., 0] = np.cos(np.outer(times, [1.0, 2.0, 3.0]) / 2)
    q[..., 3] = np.sin(np.outer(times, [1.0, 2.0, 3.0]) / 2)
    source = TrackSource(times, np.zeros((len(times), 3, 3)), q, loop=False)
    capture = tmp_path / "xsens.log"
    header = CaptureHeader.new("xsens-can", "can", SETTINGS, sensor_count=3)
    recorder = recording_wrapper(capture, header)
    with XsensCanSimulator(sensors=3, rate_hz=50.0, source=source) as sim:
        live = run_device(sim.path, 15, recorder)
    recorder.close()
    assert len(live) == 15

    # The capture decoded offline holds every live frame, bit for bit.
    decoder = XsensCanDriver.decoder_for("offline", SETTINGS)
    offline = []
    for m in can.LogReader(str(capture)):
        if m.is_rx:
            offline += decoder.feed(m, int(m.timestamp * 1e9))
    offline += decoder.flush()
    recorded = readings(offline)
    live_readings = readings(live)
    assert live_readings and all(recorded[k] == v for k, v in live_readings.items())

    # Replayed through the SLCAN adapter into the same driver stack: every reading after
    # the handshake is the capture's, and they come in the recorded order. (How readings
    # are grouped into frames depends on arrival times, so readings are compared.)
    bus = CanReplayBus(capture)
    assert bus.bitrate == 1_000_000
    with SlcanAdapter(bus) as adapter:
        replayed = run_device(adapter.path, 8)
    assert len(replayed) == 8
    replay_readings = readings(replayed)
    assert len(replay_readings) >= 8 * 3 - 3
    assert all(recorded[k] == v for k, v in replay_readings.items())
    for i in range(3):
        times = [t for (s, t) in replay_readings if s == i]
        assert times == sorted(times)
        all_times = sorted(t for (s, t) in recorded if s == i)
        start = all_times.index(times[0])
        assert times == all_times[start:start + len(times)]  # none skipped


def readings(frames) -> dict[tuple[int, int], tuple[float, ...]]:
    """(sensor, SampleTime) -> orientation of every valid reading."""
    out = {}
    for f in frames:
        for i in np.flatnonzero(f.valid):
            out[(int(i), int(f.extras["sample_time_us"][i]))] = tuple(f.orientation[i])
    return out
