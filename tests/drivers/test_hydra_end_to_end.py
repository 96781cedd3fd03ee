"""Razer Hydra end to end: simulated base -> hid double -> HidLink -> Device -> HydraDriver."""

from __future__ import annotations

import argparse
import queue
import time

import numpy as np

from mocapd.drivers.device import Device, DeviceState
from mocapd.drivers.hydra.driver import GAMEPAD_MODE, HydraDriver, mode_command
from mocapd.drivers.transports import open_link
from mocapd.simulators.hydra import HydraSimulator
from mocapd.simulators.source import TrackSource

FAST = {"initial_wait": 0.1, "mode_switch_wait": 1.0}


def collect(frames: queue.Queue, n: int, timeout: float) -> list:
    got = []
    deadline = time.monotonic() + timeout
    while len(got) < n and time.monotonic() < deadline:
        try:
            got.append(frames.get(timeout=0.1))
        except queue.Empty:
            continue
    return got


def moving_source() -> TrackSource:
    times = np.linspace(0.0, 4.0, 401)
    pos = np.zeros((len(times), 2, 3))
    pos[:, 0] = [-0.2, 0.1, -0.1]
    pos[:, 1] = [0.2, 0.1, -0.1]
    pos[:, :, 1] += 0.05 * np.sin(times)[:, None]  # slow bob, well under the speed limit
    ang = 0.5 * times
    q = np.zeros((len(times), 2, 4))
    q[..., 0] = np.cos(ang / 2)[:, None]
    q[..., 3] = np.sin(ang / 2)[:, None]
    return TrackSource(times, pos, q, loop=False)


def test_handshake_switches_mode_and_frames_equal_the_source():
    source = moving_source()
    sim = HydraSimulator(source, mode_switch_s=0.1).start()
    driver = HydraDriver("hydra", FAST)
    frames: queue.Queue = queue.Queue()
    settings = {**driver.link_settings(), "hid_module": sim.hid}
    device = Device(driver, settings, frames.put_nowait, watchdog_s=1.0, backoff=(0.05,))
    device.start()
    try:
        got = collect(frames, 100, 5.0)
        t_first = time.monotonic()
        more = collect(frames, 100, 5.0)
        rate = len(more) / (time.monotonic() - t_first)
    finally:
        device.stop()
    assert driver.switched_mode is False  # restored to gamepad mode on stop
    assert not sim.base.in_motion_mode
    assert driver.serial_number == "SIMHYDRA000000001"
    assert len(got) == 100
    assert 150 < rate < 300, rate  # 250 Hz nominal, as paced by the simulated base
    # No device time: recover each report's sample time from its yaw (0.5 rad/s), then
    # the position must be the source's at that same time, within 1 mm quantisation.
    yaws = []
    for frame in got:
        assert frame.valid.all()
        yaw = 2 * np.arctan2(frame.orientation[0, 3], frame.orientation[0, 0])
        expected = source.sample(yaw / 0.5)
        np.testing.assert_allclose(frame.position, expected.position, atol=0.0005 + 1e-3 * 0.05)
        np.testing.assert_allclose(frame.orientation, expected.orientation, atol=1e-4)
        yaws.append(yaw)
    assert np.all(np.diff(yaws) >= -1e-4)  # reports in time order
    assert driver.faults.snapshot().get("jump", 0) == 0


def test_already_in_motion_mode_sends_no_mode_command():
    sim = HydraSimulator(start_in_motion_mode=True).start()
    link = open_link("hid", {"vendor_id": 0x1532, "product_id": 0x0300,
                             "hid_module": sim.hid})
    try:
        driver = HydraDriver("hydra", FAST)
        driver.initialise(link)
        assert not driver.switched_mode
        assert bytes(sim.base.feature[:91]) == bytes(91)  # never written
        frames = []
        while len(frames) < 5:
            frames += driver.read_frames(link, 0.1)
        np.testing.assert_allclose(frames[-1].position, [[-0.1, 0.05, -0.05],
                                                         [0.1, 0.05, -0.05]])
        driver.shutdown(link)
        assert bytes(sim.base.feature[:91]) == bytes(91)  # nothing to restore
    finally:
        link.close()


def test_wrong_size_report_reconnects_like_vrpn():
    sim = HydraSimulator(start_in_motion_mode=True).start()
    driver = HydraDriver("hydra", FAST)
    frames: queue.Queue = queue.Queue()
    device = Device(driver, {"path": sim.data_path, "hid_module": sim.hid},
                    frames.put_nowait, watchdog_s=1.0, backoff=(0.05,))
    device.start()
    try:
        assert len(collect(frames, 20, 3.0)) == 20
        sim.base.corrupt_next_reports([27])
        assert len(collect(frames, 20, 3.0)) == 20
        stats = device.stats()
    finally:
        device.stop()
    assert driver.faults["bad_report_size"] == 1
    assert stats.resets >= 1


def test_unplug_and_replug_resume_streaming():
    sim = HydraSimulator(mode_switch_s=0.05).start()
    driver = HydraDriver("hydra", FAST)
    frames: queue.Queue = queue.Queue()
    device = Device(driver, {"vendor_id": 0x1532, "product_id": 0x0300,
                             "hid_module": sim.hid},
                    frames.put_nowait, watchdog_s=1.0, backoff=(0.05,))
    device.start()
    try:
        assert len(collect(frames, 10, 3.0)) == 10
        sim.unplug()
        assert device.wait_for_state(DeviceState.WAITING_FOR_PORT, timeout=2.0)
        while not frames.empty():
            frames.get_nowait()
        sim.replug()  # back in gamepad mode: the driver must switch it again
        assert len(collect(frames, 10, 4.0)) == 10
    finally:
        device.stop()
    assert driver.faults["link_lost"] >= 1


def test_cli_options():
    parser = argparse.ArgumentParser()
    HydraDriver.add_arguments(parser)
    args = parser.parse_args(["--vid", "0x1532", "--pid", "0x0300", "--frame", "x-flip",
                              "--no-hemisphere-tracking"])
    settings = HydraDriver.settings_from_args(args)
    driver = HydraDriver("h", settings)
    assert driver.link_settings() == {"vendor_id": 0x1532, "product_id": 0x0300}
    assert driver.decoder.frame == "x-flip" and not driver.decoder.hemisphere_tracking
    args = parser.parse_args(["--path", "/dev/hidraw3"])
    assert HydraDriver.link_settings_from(HydraDriver.settings_from_args(args)) == {
        "path": "/dev/hidraw3"}
    assert mode_command(GAMEPAD_MODE)[9] == 0 and len(mode_command(GAMEPAD_MODE)) == 91


def test_simulator_cli_options_and_restart():
    parser = argparse.ArgumentParser()
    HydraSimulator.add_arguments(parser)
    sim = HydraSimulator.from_args(parser.parse_args(["--motion-mode", "--rate", "100"]))
    sim.start()
    assert [d["interface_number"] for d in sim.hid.enumerate(0x1532, 0x0300)] == [0, 1]
    sim.stop()
    assert sim.hid.enumerate() == []
    sim.start()
    link = open_link("hid", {"path": sim.data_path, "hid_module": sim.hid})
    try:
        assert not sim.base.in_motion_mode  # a restart is a power-up: gamepad mode
        driver = HydraDriver("h", FAST)
        driver.initialise(link)
        assert driver.switched_mode
        assert len(link.read(64, 100)) == 52
    finally:
        link.close()
