"""End to end: simulated LIBERTY family on a pty -> SerialLink -> Device -> LibertyDriver."""

from __future__ import annotations

import numpy as np
import pytest
from support import wait_until
from support.polhemus import (
    decode_capture,
    position_bits,
    replay_capture,
    running_devices,
    same_rotation,
    stream_live,
    wait_until_not_continuous,
)

from mocapd.drivers.device import DeviceState
from mocapd.drivers.liberty.driver import LibertyDriver
from mocapd.simulators.faults import FaultInjector
from mocapd.simulators.liberty import LibertySimulator

FAST = dict(char_gap=0.005, reset_wait=0.2, silence=0.05, reply_wait=0.5,
            command_gap=0.005, filter_gap=0.005)


@pytest.fixture
def running():
    with running_devices(LibertyDriver, FAST, "liberty") as run:
        yield run



def test_eight_stations_match_the_source_with_device_time(running):
    sim = LibertySimulator(stations=8, baudrate=921600, reset_delay_s=0.1)
    truth = sim.device.source.sample(0.0)
    device, driver, sink = running(sim, {"stations": 8})
    assert device.wait_for_state(DeviceState.STREAMING, 5.0)
    frames = sink.collect(30)
    assert len(frames) == 30
    for frame in frames:
        assert frame.valid.all() and frame.sensor_count == 8
        np.testing.assert_allclose(frame.position, truth.position, atol=1e-6)
        assert (same_rotation(frame.orientation, truth.orientation) > 1 - 1e-6).all()
        assert len(set(frame.extras["frame_count"].tolist())) == 1
    times = np.array([f.device_time for f in frames])
    counts = np.array([f.extras["frame_count"][0] for f in frames], dtype=np.int64)
    assert (np.diff(times) > 0).all() and (np.diff(counts) >= 1).all()
    # timestamp (ms) and frame count agree at 240 Hz
    np.testing.assert_allclose(times - times[0], (counts - counts[0]) / 240.0, atol=0.0051)
    seen = sim.device.commands_seen
    assert seen[:3] == [b"F0\r", b"P", b"\x16\r"]
    assert seen[3:8] == [b"O*,2,7,8,9,0\r", b"U0\r", b"X0.2,0.2,0.8,0.8\r",
                         b"Y0.2,0.2,0.8,0.8\r", b"F1\r"]
    assert seen[8:11] == [b"P", b"C\r", b"Q0\r"]
    assert driver.whoami[:1] == b"0" and driver.faults.total() == 0


def test_fast_link_gives_240_hz(running):
    # Every 240 Hz measurement reaches the host: the frame counter of consecutive frames
    # goes up by one (in the tracker's time, so a loaded host reads them later, not
    # fewer; the wall-clock rate is a figure of make bench).
    sim = LibertySimulator(stations=4, baudrate=921600, reset_delay_s=0.1)
    _device, _driver, sink = running(sim, {"stations": 4})
    frames = sink.collect(240)
    assert len(frames) == 240
    counts = np.array([f.extras["frame_count"][0] for f in frames], dtype=np.int64)
    assert (np.diff(counts) == 1).mean() >= 0.9
    assert sim.device.frames_skipped <= sim.device.frames_sent // 10


def test_twelve_sensors_on_115200_are_limited_by_the_link(running):
    sim = LibertySimulator(stations=12, baudrate=115200, reset_delay_s=0.1)
    _device, driver, sink = running(sim, {"stations": 12})
    frames = sink.collect(24)
    assert len(frames) == 24 and all(f.valid.all() for f in frames)
    # 12 records of 45 bytes take 47 ms at 115200 baud (21.3 frames/s): the tracker,
    # measuring at 240 Hz regardless, skips the 10-11 measurements due meanwhile
    counts = np.array([f.extras["frame_count"][0] for f in frames], dtype=np.int64)
    assert 10 <= np.median(np.diff(counts)) <= 13
    assert driver.faults.total() == 0


def test_patriot_in_centimetres(running):
    sim = LibertySimulator(stations=2, model="patriot", reset_delay_s=0.1)
    truth = sim.device.source.sample(0.0)
    _device, _driver, sink = running(sim, {"stations": 2, "model": "patriot", "units": "cm",
                                           "items": "3,7,0"})
    frames = sink.collect(5)
    assert len(frames) == 5
    for frame in frames:
        np.testing.assert_allclose(frame.position, truth.position, atol=1e-6)
        assert frame.device_time is None
    assert sim.device.metric


def test_missing_sensors_fail_the_handshake(running):
    sim = LibertySimulator(stations=2, reset_delay_s=0.1)
    device, driver, sink = running(sim, {"stations": 3})
    assert wait_until(lambda: driver.faults["device_error"] >= 1, 60.0)
    assert device.state != DeviceState.STREAMING
    assert driver.faults["device_error"] >= 1
    assert sink.frames.empty()


def test_escalation_sends_ctrl_y_from_the_third_attempt():
    driver = LibertyDriver("lib", {})
    assert driver.reset_characters(1) == [b"\r", b"F", b"0", b"\r", b"P"]
    assert driver.reset_characters(3) == [b"\r", b"F", b"0", b"\r", b"\x19", b"\r", b"P"]
    assert b"\x19" not in driver.reset_characters(9)[:4]
    never = LibertyDriver("lib", {"ctrl_y_from": 0})
    assert b"\x19" not in never.reset_characters(9)


def test_station_count_defaults_to_the_model():
    assert LibertyDriver("lib", {}).sensor_count == 8
    assert LibertyDriver("lib", {"model": "patriot"}).sensor_count == 2
    assert LibertyDriver("lib", {"model": "latus"}).sensor_count == 12
    assert LibertySimulator(model="patriot").device.plugged == 2
    assert LibertySimulator().device.plugged == 8


def test_bad_settings_are_refused():
    for bad in ({"stations": 17}, {"model": "patriot", "stations": 3}, {"units": "mm"},
                {"rate": 60}, {"items": "2,6"}, {"filter": "1,2"}, {"colour": "red"}):
        with pytest.raises(ValueError):
            LibertyDriver("lib", bad)
    # link keys beside the settings (a capture header's) are the link's business
    assert LibertyDriver("lib", {"baudrate": 115200, "port": "/dev/ttyUSB0"}).sensor_count == 8


def test_wire_faults_never_give_a_wrong_sample(running):
    injector = FaultInjector(drop_rate=1e-3, insert_rate=1e-3, flip_rate=1e-3, seed=11)
    sim = LibertySimulator(stations=4, baudrate=460800, reset_delay_s=0.1, faults=injector)
    truth = sim.device.source.sample(0.0)
    device, driver, sink = running(sim, {"stations": 4}, watchdog_s=3.0)
    assert device.wait_for_state(DeviceState.STREAMING, 10.0)
    frames = sink.collect(200, timeout=6.0)
    assert len(frames) >= 100
    assert np.concatenate([f.valid for f in frames]).mean() > 0.5
    truth_bits = position_bits(truth.position)
    for frame in frames:
        v = frame.valid
        bits = position_bits(frame.position[v]) ^ truth_bits[v]
        assert (np.bitwise_count(bits).sum(axis=1) <= 1).all()
        assert (same_rotation(frame.orientation[v], truth.orientation[v]) > 1 - 1e-4).all()
    injected = sum(injector.summary().get(k, 0) for k in ("drop", "insert", "flip"))
    assert 0 < driver.faults["lost_sync"] <= injected


def test_stop_sends_p_and_the_tracker_stops_streaming(running):
    sim = LibertySimulator(stations=2, reset_delay_s=0.1)
    device, _driver, sink = running(sim, {"stations": 2})
    assert len(sink.collect(3)) == 3
    assert sim.device.continuous
    assert device.stop()
    wait_until_not_continuous(sim)
    assert not sim.device.continuous and sim.device.commands_seen[-1] == b"P"


def test_replayed_capture_decodes_to_the_recorded_frames(tmp_path):
    from mocapd.drivers.capture.format import CaptureHeader, CaptureWriter
    from mocapd.simulators.source import TrackSource

    t = np.linspace(0.0, 2.0, 41)
    n = 3
    pos = np.stack([np.stack([0.3 + 0.1 * np.sin(t + k), 0.1 * t, 0.2 + 0.0 * t], axis=1)
                    for k in range(n)], axis=1)
    angle = 0.5 * t[:, None] + np.arange(n)[None, :]
    quat = np.stack([np.cos(angle / 2), 0 * angle, 0 * angle, np.sin(angle / 2)], axis=-1)
    settings = {**FAST, "stations": n}
    path = tmp_path / "liberty.mcr"
    writer = CaptureWriter(path, CaptureHeader.new("liberty", "serial",
                                                   {**settings, "baudrate": 115200}))
    sim = LibertySimulator(TrackSource(t, pos, quat), stations=n, reset_delay_s=0.1,
                           tap=lambda d, data, ns: writer.write_serial(d, data, ns))
    live_frames = stream_live(sim, LibertyDriver("liberty", settings), 0.5, writer)

    # What the capture holds after the host's C command, decoded offline.
    decoder = LibertyDriver.decoder_for("liberty", settings)
    recorded = decode_capture(path, decoder, lambda payload: b"C\r" in payload,
                              LibertyDriver.stop_command)
    assert len(recorded) > 20
    assert len(recorded) >= len(live_frames) > 20
    for a, b in zip(live_frames, recorded, strict=False):
        np.testing.assert_array_equal(a.position, b.position)
    moving = np.ptp(np.stack([f.position for f in recorded]), axis=0)
    assert (moving[:, 1] > 0.01).all()  # the sensors really moved

    replayed, stats = replay_capture(path, LibertyDriver("liberty", settings), len(recorded))
    assert stats.host_mismatches == 0
    assert len(replayed) == len(recorded)
    for a, b in zip(replayed, recorded, strict=True):
        np.testing.assert_array_equal(a.position, b.position)
        np.testing.assert_array_equal(a.orientation, b.orientation)
        np.testing.assert_array_equal(a.valid, b.valid)
        assert a.device_time == b.device_time
