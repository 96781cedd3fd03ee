"""Unplug and replug end to end: the cable of a simulated LIBERTY (pty serial port) and the
USB cable of the SLCAN adapter carrying Xsens MTi nodes are pulled and plugged back;
``mocapd.drivers.device.Device`` waits for the port and streams correct frames again."""

from __future__ import annotations

import os
import queue
import time

import numpy as np
import pytest
from support import wait_until

from mocapd.drivers.device import Device, DeviceState
from mocapd.drivers.liberty.driver import LibertyDriver
from mocapd.drivers.xsens.driver import XsensCanDriver
from mocapd.simulators.faults import FaultInjector
from mocapd.simulators.liberty import LibertySimulator
from mocapd.simulators.xsens_can import XsensCanSimulator, default_orientations

LIBERTY_FAST = dict(char_gap=0.005, reset_wait=0.2, silence=0.05, reply_wait=0.5,
                    command_gap=0.005, filter_gap=0.005)
LSB = 2.0**-15


def drain(frames: queue.Queue) -> None:
    while not frames.empty():
        frames.get_nowait()


def collect(frames: queue.Queue, n: int, timeout: float = 60.0) -> list:
    """``n`` frames, waiting at most ``timeout`` s (generous: a loaded machine)."""
    out, end = [], time.monotonic() + timeout
    while len(out) < n and time.monotonic() < end:
        try:
            out.append(frames.get(timeout=max(0.0, end - time.monotonic())))
        except queue.Empty:
            break
    return out


@pytest.fixture
def running():
    """Starts a simulator and a Device on it; stops both after the test."""
    started: list = []

    def run(sim, driver, link_settings, **device_kw):
        sim.start()
        frames: queue.Queue = queue.Queue()
        device = Device(driver, link_settings(sim), frames.put_nowait,
                        **{"watchdog_s": 1.0, "backoff": (0.05,), **device_kw})
        started.append((device, sim))
        device.start()
        return device, frames

    yield run
    for device, sim in started:
        device.stop()
        sim.stop()


# -- LIBERTY on a pty serial port --------------------------------------------------------


def liberty_link(sim: LibertySimulator) -> dict:
    return {"port": sim.path, "baudrate": sim.device.baudrate}


def test_liberty_unplug_waits_for_the_port_and_replug_streams_again(running):
    sim = LibertySimulator(stations=4, baudrate=921600, reset_delay_s=0.1)
    truth = sim.device.source.sample(0.0)
    device, frames = running(sim, LibertyDriver("liberty", {**LIBERTY_FAST, "stations": 4}),
                             liberty_link)
    assert len(collect(frames, 5)) == 5
    path = sim.path
    sim.server.unplug()
    assert not os.path.lexists(path)
    assert device.wait_for_state(DeviceState.WAITING_FOR_PORT, 60.0)
    drain(frames)
    time.sleep(0.3)  # a window in which nothing may arrive over a pulled cable
    assert frames.empty()
    sim.server.replug()
    assert sim.path == path and os.path.exists(path)
    assert device.wait_for_state(DeviceState.STREAMING, 60.0)
    after = collect(frames, 5)
    assert len(after) == 5
    for frame in after:
        assert frame.valid.all()
        np.testing.assert_allclose(frame.position, truth.position, atol=1e-5)
    stats = device.stats()
    assert stats.faults.get("link_lost") == 1
    assert stats.last_error, "the reconnect reason is kept"


def test_liberty_scheduled_unplug_through_its_fault_injector(running):
    faults = FaultInjector()
    sim = LibertySimulator(stations=2, baudrate=921600, reset_delay_s=0.1, faults=faults)
    device, frames = running(sim, LibertyDriver("liberty", {**LIBERTY_FAST, "stations": 2}),
                             liberty_link)
    assert device.wait_for_state(DeviceState.STREAMING, 60.0)
    faults.unplug(time.monotonic() + 0.2, 0.8)
    assert device.wait_for_state(DeviceState.WAITING_FOR_PORT, 60.0)
    assert device.wait_for_state(DeviceState.STREAMING, 60.0)
    drain(frames)
    assert len(collect(frames, 5)) == 5
    assert faults.summary() == {"unplug": 1, "replug": 1}


# -- Xsens MTi nodes behind an SLCAN adapter ---------------------------------------------


def xsens_link(sim: XsensCanSimulator) -> dict:
    return {"interface": "slcan", "channel": sim.path, "bitrate": 1_000_000,
            "sleep_after_open": 0}


def xsens_driver(sensors: int) -> XsensCanDriver:
    # A sample's messages reach the host over python-can's slcan reader, one byte per
    # call: on a loaded machine they may take longer than the default 1.5 periods to
    # come in, so a generous group window keeps them in one frame.
    return XsensCanDriver("mti", {"sensors": sensors, "rate": 50.0, "handshake_timeout": 0.5,
                                  "group_window": 1.0})


def check_xsens(frames: list, sensors: int) -> None:
    truth = default_orientations(sensors)
    for frame in frames:
        assert frame.valid.all(), frame.valid
        np.testing.assert_allclose(frame.orientation, truth, atol=2 * LSB)


def valid_xsens_frames(frames: queue.Queue, n: int, timeout: float = 60.0) -> list:
    """The next ``n`` frames whose readings are all valid. A node whose sample was lost
    while the bus was busy (a loaded host reads the adapter late) sends its next one
    with Error 0x01, buffer overflow, and that reading is flagged invalid: such frames
    are passed over, any other invalid reading fails."""
    out, end = [], time.monotonic() + timeout
    while len(out) < n and time.monotonic() < end:
        batch = collect(frames, 1, max(0.0, end - time.monotonic()))
        if not batch:
            break
        frame = batch[0]
        if frame.valid.all():
            out.append(frame)
        else:
            errors = np.asarray(frame.extras["error_code"])[~frame.valid]
            assert np.all(errors == 1), f"invalid readings without an overflow: {frame}"
    return out


def test_xsens_adapter_unplug_and_replug_streams_again(running):
    sim = XsensCanSimulator(sensors=3, rate_hz=50.0)
    device, frames = running(sim, xsens_driver(3), xsens_link)
    check_xsens(valid_xsens_frames(frames, 5), 3)
    path = sim.path
    assert os.path.realpath(path) == sim.adapter.slave_path
    sim.unplug()
    assert not os.path.lexists(path) and not sim.adapter.plugged
    assert device.wait_for_state(DeviceState.WAITING_FOR_PORT, 60.0)
    drain(frames)
    # the nodes keep sending into a dead adapter; nothing reaches the host meanwhile
    assert wait_until(lambda: sim.adapter.frames_lost > 0, 60.0)
    time.sleep(0.3)  # a window in which nothing may arrive
    assert frames.empty()
    sim.replug()
    assert sim.path == path and os.path.exists(path)
    assert os.path.realpath(path) == sim.adapter.slave_path
    assert device.wait_for_state(DeviceState.STREAMING, 60.0)
    drain(frames)
    after = valid_xsens_frames(frames, 5)
    assert len(after) == 5
    check_xsens(after, 3)
    assert device.stats().faults.get("link_lost", 0) >= 1


def test_xsens_scheduled_stall_and_unplug_through_the_adapter_faults(running):
    faults = FaultInjector()
    sim = XsensCanSimulator(sensors=2, rate_hz=50.0, faults=faults)
    device, frames = running(sim, xsens_driver(2), xsens_link, watchdog_s=2.0)
    check_xsens(valid_xsens_frames(frames, 3), 2)
    # A stall shorter than the watchdog: a gap in the stream, no reconnect.
    drain(frames)
    stall_end = time.monotonic() + 0.1 + 0.6
    faults.stall(0.6, stall_end - 0.6)
    got: list = []

    def after_the_stall() -> bool:
        while not frames.empty():
            got.append(frames.get_nowait())
        return bool(got) and got[-1].received_ns > stall_end * 1e9 + 0.1e9

    assert wait_until(after_the_stall, 60.0)
    gaps = np.diff([f.received_ns for f in got]) / 1e9
    assert gaps.max() > 0.45
    assert device.stats().faults.get("link_lost", 0) == 0
    lost = sim.adapter.frames_lost
    assert lost > 0
    # A scheduled unplug and replug: the Device reconnects on its own (the link loss is
    # counted; the unplugged state itself may be too short to be seen on a loaded
    # machine).
    faults.unplug(time.monotonic() + 0.1, 0.7)
    assert wait_until(lambda: device.stats().faults.get("link_lost", 0) >= 1, 60.0)
    assert device.wait_for_state(DeviceState.STREAMING, 60.0)
    drain(frames)
    after = valid_xsens_frames(frames, 5)
    assert len(after) == 5
    check_xsens(after, 2)
    assert faults.summary() == {"stall": 1, "unplug": 1, "replug": 1}
