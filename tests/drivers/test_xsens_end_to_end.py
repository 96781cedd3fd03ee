"""Xsens MTi bus end to end: simulated MTi nodes -> simulated SLCAN adapter on a pty ->
python-can slcan -> CanLink -> Device -> XsensCanDriver -> frames equal to the source."""

from __future__ import annotations

import argparse
import queue
import time

import can
import numpy as np
import pytest
from support import wait_until

from mocapd.drivers.device import Device, DeviceState
from mocapd.drivers.device_driver import DeviceError
from mocapd.drivers.transports import open_link
from mocapd.drivers.xsens.driver import XsensCanDriver
from mocapd.simulators.source import StaticSource, TrackSource
from mocapd.simulators.xsens_can import MtiNode, XsensCanSimulator, default_orientations

LSB = 2.0**-15


def link_settings(sim):
    return {"interface": "slcan", "channel": sim.path, "bitrate": 1_000_000,
            "sleep_after_open": 0}


def test_twelve_sensors_through_device_equal_the_source():
    outputs = ("SampleTime", "StatusWord", "Quaternion")
    with XsensCanSimulator(sensors=12, rate_hz=20.0, outputs=outputs) as sim:
        driver = XsensCanDriver("mti-bus", {"sensors": 12, "rate": 20.0,
                                           "group_window": 1.0})  # robust to host stalls
        frames: queue.Queue = queue.Queue()
        device = Device(driver, link_settings(sim), frames.put_nowait, watchdog_s=2.0)
        device.start()
        try:
            # Six frames in a row with every reading valid. A host stall longer than the
            # simulator's catch-up loses a sample, and the node sends its next one with
            # Error 0x01 (buffer overflow), flagged invalid: such a frame starts the run
            # again; any other invalid reading fails.
            got = []
            deadline = time.monotonic() + 60.0
            while len(got) < 6 and time.monotonic() < deadline:
                try:
                    frame = frames.get(timeout=0.5)
                except queue.Empty:
                    continue
                if frame.valid.all():
                    got.append(frame)
                    continue
                errors = np.asarray(frame.extras["error_code"])[~frame.valid]
                assert np.all(errors == 1), f"invalid readings without an overflow: {frame}"
                got = []
            assert device.state == DeviceState.STREAMING
        finally:
            device.stop()
    assert len(got) >= 6
    truth = default_orientations(12)
    for frame in got:
        assert frame.sensor_count == 12 and not frame.has_position
        np.testing.assert_allclose(frame.orientation, truth, atol=2 * LSB)
        assert frame.received_ns > 0 and frame.device_time is not None
    # Consecutive frames: every sensor advanced by exactly one period (50 000 us).
    steps = np.diff(np.stack([f.extras["sample_time_us"] for f in got]), axis=0)
    assert np.all(steps == 50_000)
    assert driver.faults.snapshot().get("missing_sensor", 0) == 0


def test_moving_source_decoded_within_quantisation():
    times = np.linspace(0.0, 2.0, 201)
    angles = np.stack([times * 1.0, -times * 0.5], axis=1)  # rad, two sensors
    q = np.zeros((len(times), 2, 4))
    q[..., 0] = np.cos(angles / 2)
    q[..., 1] = np.sin(angles / 2)
    source = TrackSource(times, np.zeros((len(times), 2, 3)), q, loop=False)
    # 50 Hz: python-can's slcan reader takes one byte per call, and a loaded machine's
    # adapter thread falling behind makes a node skip a sample (flagged, invalid).
    sim = XsensCanSimulator(sensors=2, rate_hz=50.0, source=source).start()
    try:
        link = open_link("can", link_settings(sim))
        driver = XsensCanDriver("mti", {"sensors": 2, "rate": 50.0, "group_window": 1.0})
        try:
            driver.initialise(link)
            driver.start_streaming(link)
            got = []
            deadline = time.monotonic() + 60.0
            while sum(f.valid.all() for f in got) < 20 and time.monotonic() < deadline:
                got += driver.read_frames(link, 0.1)
        finally:
            driver.shutdown(link)
            link.close()
    finally:
        sim.stop()
    assert sum(f.valid.all() for f in got) >= 20
    for frame in got:  # every valid reading is the source's, within quantisation
        for i, node in enumerate(sim.nodes):
            if not frame.valid[i]:
                continue
            t = (frame.extras["sample_time_us"][i] * 1e-6) - node.clock_offset_s
            expected = source.sample(t).orientation[i]
            assert abs(abs(np.dot(frame.orientation[i], expected)) - 1) < 1e-6


def test_handshake_names_silent_sensors_and_fails_on_an_empty_bus():
    with XsensCanSimulator(sensors=2, rate_hz=50.0) as sim:
        link = open_link("can", link_settings(sim))
        try:
            driver = XsensCanDriver("mti", {"sensors": 3, "rate": 50.0,
                                            "handshake_timeout": 0.3})
            driver.initialise(link)
            assert driver.present.tolist() == [True, True, False]
            assert driver.faults["sensor_absent"] == 1
            other = XsensCanDriver("mti", {"sensors": 2, "base_id": 0x400,
                                           "handshake_timeout": 0.2})
            with pytest.raises(DeviceError, match="no MTi sample"):
                other.initialise(link)
        finally:
            link.close()


def test_decoder_for_reads_a_python_can_log(tmp_path):
    """The recorder writes python-can's own formats; decoder_for decodes LogReader output."""
    quats = default_orientations(3)
    source = StaticSource(np.zeros((3, 3)), quats)
    nodes = [MtiNode(i, source, clock_offset_s=float(i)) for i in range(3)]
    path = tmp_path / "bus.log"
    with can.Logger(str(path)) as logger:
        for k in range(5):
            for node in nodes:
                for f in node.sample_frames(k * 0.01, k):
                    logger.on_message_received(can.Message(
                        timestamp=1000.0 + k * 0.01, arbitration_id=f.arbitration_id,
                        data=f.data, is_extended_id=f.extended, channel="can0"))
    decoder = XsensCanDriver.decoder_for("replay", {"sensors": 3})
    frames = []
    for m in can.LogReader(str(path)):
        frames += decoder.feed(m, int(m.timestamp * 1e9))
    assert len(frames) == 5
    for f in frames:
        assert f.valid.all()
        np.testing.assert_allclose(f.orientation, quats, atol=2 * LSB)
    assert decoder.faults.total() == 0


def test_cli_options_give_settings_and_link():
    parser = argparse.ArgumentParser()
    XsensCanDriver.add_arguments(parser)
    args = parser.parse_args(["--sensors", "4", "--base-id", "0x200", "--id-stride", "0x10",
                              "--quat-scale", "32767", "--channel", "/dev/ttyACM0"])
    settings = XsensCanDriver.settings_from_args(args)
    assert settings["base_id"] == 0x200 and settings["quat_scale"] == "32767"
    driver = XsensCanDriver("x", settings)
    assert driver.sensor_count == 4
    assert driver.decoder.quat_scale == pytest.approx(1 / 32767)
    assert driver.link_settings() == {"interface": "slcan", "channel": "/dev/ttyACM0",
                                      "bitrate": 1_000_000}
    with pytest.raises(ValueError):
        XsensCanDriver("x", {"sensors": 12, "id_stride": 4})


def test_noisy_slcan_line_never_gives_a_wrong_reading_and_the_stream_survives():
    """Byte faults on the adapter's serial line: python-can drops or mis-parses lines (a
    non-hex character makes it raise, CanLink turns that into LinkLost and Device
    reopens); whatever reaches the decoder is checked by framing and plausibility."""
    from mocapd.simulators.faults import FaultInjector

    faults = FaultInjector(drop_rate=2e-5, insert_rate=2e-5, flip_rate=2e-4, seed=7)
    sim = XsensCanSimulator(sensors=3, rate_hz=50.0)
    sim.adapter.faults = faults
    sim.start()
    driver = XsensCanDriver("mti", {"sensors": 3, "rate": 50.0, "handshake_timeout": 0.5})
    frames: queue.Queue = queue.Queue()
    device = Device(driver, link_settings(sim), frames.put_nowait, watchdog_s=1.0,
                    backoff=(0.05,))
    device.start()
    got: list = []

    def enough() -> bool:  # the stream survives: readings keep coming, faults and all
        while not frames.empty():
            got.append(frames.get_nowait())
        injected = sum(faults.summary().get(k, 0) for k in ("drop", "insert", "flip"))
        return sum(int(f.valid.sum()) for f in got) >= 240 and injected > 0 \
            and driver.faults.total() > 0

    try:
        assert wait_until(enough, 60.0)
    finally:
        device.stop()
        sim.stop()
    truth = default_orientations(3)
    for f in got:
        for i in np.flatnonzero(f.valid):
            # A flipped hex digit of a near-zero component (x, y here) moves it by up to
            # 256 lsb with the norm inside the bound: invisible, but never more.
            angle = 2 * np.arccos(min(1.0, abs(float(np.dot(f.orientation[i], truth[i])))))
            assert angle < 0.03, (i, f.orientation[i])
    injected = sum(faults.summary().get(k, 0) for k in ("drop", "insert", "flip"))
    assert injected > 0
    assert driver.faults.total() > 0


def test_simulator_cli_options():
    parser = argparse.ArgumentParser()
    XsensCanSimulator.add_arguments(parser)
    args = parser.parse_args(["--sensors", "2", "--rate", "200", "--base-id", "0x19FF0000",
                              "--id-stride", "0x100", "--id-map", "xsens",
                              "--serial-baud", "115200"])
    sim = XsensCanSimulator.from_args(args)
    assert len(sim.nodes) == 2 and sim.nodes[0].extended
    assert sim.nodes[1].ids["Quaternion"] == 0x19FF0121
    assert sim.adapter.serial_baud == 115200
    with pytest.raises(ValueError):
        XsensCanSimulator(sensors=2, rate_hz=1000.0)


def test_quiet_bus_closes_the_group_after_the_window_virtual_bus():
    """In-process, over python-can's virtual bus: a sensor that falls silent does not hold
    the frame back longer than the grouping window."""
    link = open_link("can", {"interface": "virtual", "channel": "h6-xsens-window"})
    sender = can.Bus(interface="virtual", channel="h6-xsens-window")
    try:
        driver = XsensCanDriver("mti", {"sensors": 3, "rate": 100.0})
        driver.start_streaming(link)
        source = StaticSource(np.zeros((3, 3)), default_orientations(3))
        for i in (0, 1):  # sensor 2 is silent
            for f in MtiNode(i, source).sample_frames(0.0, 0):
                sender.send(can.Message(arbitration_id=f.arbitration_id, data=f.data,
                                        is_extended_id=False))
        t0 = time.monotonic()
        frames = []
        while not frames and time.monotonic() - t0 < 1.0:
            frames = driver.read_frames(link, 0.005)
        waited = time.monotonic() - t0
    finally:
        sender.shutdown()
        link.close()
    assert len(frames) == 1 and frames[0].valid.tolist() == [True, True, False]
    assert waited < 0.5  # window 15 ms + read timeouts, not the watchdog
    assert driver.faults["missing_sensor"] == 1
