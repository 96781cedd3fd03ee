"""Simulated flock on a pty -> SerialLink -> Device -> FlockDriver -> frames.

The handshake waits are set short (the simulator answers at once); the defaults are the
manual's seconds for real hardware.
"""

from __future__ import annotations

import queue
import time

import numpy as np
import pytest
from support import wait_until

from mocapd.drivers.device import Device, DeviceState
from mocapd.drivers.flock.driver import FlockDriver
from mocapd.drivers.frame import SensorFrame
from mocapd.simulators.flock import FlockDevice, FlockSimulator, default_source

FAST = {"point_wait_s": 0.05, "autoconfig_wait_s": 0.15, "status_wait_s": 0.05,
        "command_wait_s": 0.0, "reply_timeout_s": 1.0}
IN = 0.0254


def _run(sim: FlockSimulator, settings: dict, count: int
         ) -> tuple[list[SensorFrame], Device, float]:
    """Stream until ``count`` frames came; the frames, the device and the seconds from
    the stream's start (the driver's STREAM command) to the last frame."""
    frames: queue.SimpleQueue[SensorFrame] = queue.SimpleQueue()
    driver = FlockDriver("flock", {**FAST, **settings})
    device = Device(driver, {"port": sim.path, "baudrate": sim.device.baudrate},
                    frames.put, watchdog_s=1.0, backoff=(0.2,))
    t0 = time.monotonic()
    device.start()
    try:
        assert wait_until(lambda: frames.qsize() >= count, 60.0), device.stats()
        elapsed = time.monotonic() - t0
    finally:
        assert device.stop(3.0)
    out = []
    while not frames.empty():
        out.append(frames.get())
    return out, device, elapsed


def _quat_close(a: np.ndarray, b: np.ndarray, atol: float) -> bool:
    return bool(np.all(np.minimum(np.abs(a - b).max(-1), np.abs(a + b).max(-1)) <= atol))


@pytest.fixture
def sim_factory():
    started: list[FlockSimulator] = []

    def make(**kwargs) -> FlockSimulator:
        sim = FlockSimulator(autoconfig_s=0.05, **kwargs).start()
        started.append(sim)
        return sim

    yield make
    for sim in started:
        sim.stop()


@pytest.mark.parametrize("fmt", ["pos-quat", "pos-angles", "pos-matrix"])
def test_group_mode_with_ert_frames_equal_the_source(sim_factory, fmt):
    sim = sim_factory(birds=3, ert=True)
    frames, device, _ = _run(sim, {"birds": 3, "ert": True, "format": fmt}, 15)
    assert len(frames) >= 15, device.stats()
    truth = sim.device.source.sample(0.0)
    step = 144 * IN * 4 / 32768
    for f in frames:
        assert f.valid.all() and f.position.shape == (3, 3)
        np.testing.assert_allclose(f.position, truth.position, atol=step)
        assert _quat_close(f.orientation, truth.orientation, 2e-3), f.orientation
    assert [f.sequence for f in frames] == list(range(len(frames)))
    assert all(f.received_ns <= f.decoded_ns for f in frames)
    assert device.stats().faults == {}
    # the driver read the measurement rate back and shut the flock down with B G
    assert device.driver.measurement_rate_hz == pytest.approx(103.3, abs=0.1)
    assert wait_until(lambda: sim.device.sleeping and not sim.device.streaming)


def test_standalone_bird_pos_quat(sim_factory):
    sim = sim_factory(birds=1)
    frames, device, elapsed = _run(sim, {"birds": 1, "format": "pos-quat",
                                         "scale": 72}, 50)
    truth = sim.device.source.sample(0.0)
    # never faster than the bird measures (how close a machine gets: make bench)
    assert len(frames) <= 103.3 * elapsed + 2
    for f in frames:
        np.testing.assert_allclose(f.position, truth.position, atol=72 * IN * 4 / 32768)
        assert _quat_close(f.orientation, truth.orientation, 2e-3)
    assert device.stats().faults == {}


def test_twelve_birds_on_one_port_are_limited_by_the_line(sim_factory):
    # 12 pos-quat records of group mode take 15.6 ms at 115200 baud: at most 64 frames
    # a second reach the host, whenever it looks (a loaded host reads later, never
    # more; the rate a machine reaches is a figure of make bench). The simulator's own
    # tests count the 64 frames a second on a virtual clock.
    sim = sim_factory(birds=12)
    frames, device, elapsed = _run(sim, {"birds": 12}, 128)
    assert len(frames) <= 64.5 * elapsed + 2, (len(frames), elapsed)
    assert all(f.valid.all() for f in frames)
    assert device.stats().faults == {}


def test_wrong_bird_count_fails_the_flock_status_check(sim_factory):
    sim = sim_factory(birds=2)
    driver = FlockDriver("flock", {**FAST, "birds": 2, "ert": True})
    device = Device(driver, {"port": sim.path}, lambda f: None, watchdog_s=1.0,
                    backoff=(5.0,))
    states = []
    device._on_state = lambda d, old, new, why: states.append((new, why))
    device.start()
    try:
        assert device.wait_for_state(DeviceState.RESETTING, 5.0)
    finally:
        device.stop(3.0)
    assert any("FBB unit 1 not accessible and running" in why for _, why in states), states


def test_unplug_and_replug_recover_the_stream(sim_factory):
    sim = sim_factory(birds=2)
    frames: queue.SimpleQueue[SensorFrame] = queue.SimpleQueue()
    driver = FlockDriver("flock", {**FAST, "birds": 2})
    device = Device(driver, {"port": sim.path}, frames.put, watchdog_s=0.5, backoff=(0.2,))
    device.start()
    try:
        assert device.wait_for_state(DeviceState.STREAMING, 60.0)
        assert wait_until(lambda: frames.qsize() > 5, 60.0)
        sim.server.unplug()
        # the reader sees the cable gone (the watchdog or the port's error)
        assert wait_until(lambda: device.state != DeviceState.STREAMING, 60.0)
        sim.server.replug()
        assert device.wait_for_state(DeviceState.STREAMING, 60.0)
        while not frames.empty():
            frames.get()
        assert wait_until(lambda: frames.qsize() > 5, 60.0)
    finally:
        device.stop(3.0)


def test_default_source_sits_in_the_forward_hemisphere():
    sample = default_source(12).sample(0.0)
    assert (sample.position[:, 0] > 0).all()


class DirectLink:
    """A SerialLink stand-in wired straight to a FlockDevice on a virtual clock."""

    def __init__(self, device, rts: bool = False) -> None:
        self.device = device
        self.t = 0.0
        self.sent = bytearray()
        self.rts_levels: list[bool] = []
        self.rts = rts
        self.received_ns = 0
        self._rx = bytearray()

    def sleep(self, seconds: float) -> None:
        self.t += seconds
        self._pump()

    def _pump(self) -> None:
        self._rx += self.device.transmit(self.t, 0)

    def write(self, data: bytes) -> None:
        self.sent += data
        self.device.receive(bytes(data), self.t)
        self._pump()

    def read(self, size: int, timeout: float) -> bytes:
        self.sleep(min(timeout, 0.01))
        out = bytes(self._rx[:size])
        del self._rx[:size]
        self.received_ns = int(self.t * 1e9)
        return out

    def reset_input_buffer(self) -> None:
        self._pump()
        self._rx.clear()

    def set_rts(self, level: bool) -> bool:
        self.rts_levels.append(level)
        return self.rts


def _handshake(settings: dict, device, rts: bool = False):
    link = DirectLink(device, rts=rts)
    sleeps: list[float] = []

    def sleep(s: float) -> None:
        sleeps.append(s)
        link.sleep(s)

    driver = FlockDriver("flock", settings, sleep=sleep)
    driver.initialise(link)
    return driver, link, sleeps


def test_group_handshake_sends_vrpns_sequence_with_the_manuals_waits():
    driver, link, sleeps = _handshake({"birds": 2}, FlockDevice(birds=2), rts=True)
    per_bird = [bytes([0xF0 + a, 0x5D, 0xF0 + a, 0x4C, 0, 0, 0xF0 + a, 0x50, 3, 0, 0,
                       0xF0 + a, 0x4D, 0]) for a in (1, 2)]
    assert bytes(link.sent) == (b"\x42" + b"\x50\x32\x02" + b"\x50\x23\x01"
                                + b"".join(per_bird) + b"\x4f\x24\x4f\x02\x4f\x06")
    assert link.rts_levels == [True, False]
    waits = [s for s in sleeps if s != 0.05]  # 0.05: the pause after each command
    assert waits == [1.0, 2.0, 5.0, 10.0, 0.5]
    assert driver.measurement_rate_hz == pytest.approx(103.3, abs=0.1)
    assert driver.unit_status[:2] == bytes([0xE1, 0xE0])
    link.sent.clear()
    driver.start_streaming(link)
    frames = []
    for _ in range(10):
        frames += driver.read_frames(link, 0.01)
    assert bytes(link.sent) == b"\x46\x40" and len(frames) >= 5
    link.sent.clear()
    driver.shutdown(link)
    assert bytes(link.sent) == b"\x42\x47"


def test_standalone_handshake_uses_no_fbb_commands():
    settings = {"format": "pos-angles", "hemisphere": "lower", "scale": 72,
                "rate": 120.0, **FAST}
    device = FlockDevice(birds=1)
    _driver, link, _ = _handshake(settings, device)
    assert bytes(link.sent) == (b"\x42\x59\x4c\x0c\x00\x50\x03\x01\x00\x4d\x00"
                                + b"\x50\x07\x00\x78" + b"\x4f\x00\x4f\x02\x4f\x06")
    assert device.rate_hz == 120.0 and device._units[0].hemisphere == (0x0C, 0x00)


def test_parallel_slave_port_never_runs_or_sleeps_the_flock():
    settings = {"group": False, "master": False, **FAST}
    driver, link, _ = _handshake(settings, FlockDevice(birds=1))
    assert b"\x50\x32" not in link.sent
    link.sent.clear()
    driver.start_streaming(link)
    driver.shutdown(link)
    assert bytes(link.sent) == b"\x40\x42"


def test_short_examine_reply_is_a_device_error():
    from mocapd.drivers.device_driver import DeviceError
    device = FlockDevice(birds=2)
    device.autoconfig_s = 100.0  # deaf for the whole handshake: no status comes back
    with pytest.raises(DeviceError, match="EXAMINE 36 answered 0 of 14 bytes"):
        _handshake({"birds": 2, **FAST, "reply_timeout_s": 0.05}, device)


@pytest.mark.parametrize("bad", [
    {"birds": 0}, {"birds": 14, "ert": True}, {"format": "euler"}, {"scale": 50},
    {"scale": 144}, {"ert": True, "scale": 36}, {"hemisphere": "up"}, {"baudrate": 1234},
    {"birds": 3, "group": False}, {"max_speed": -1.0}, {"rate": 500.0}, {"colour": 1},
])
def test_bad_settings_are_refused_with_the_key_named(bad):
    with pytest.raises(ValueError, match="flock"):
        FlockDriver("flock", bad)


def test_cli_options_become_settings():
    import argparse

    parser = argparse.ArgumentParser()
    FlockDriver.add_arguments(parser)
    args = parser.parse_args(["--birds", "12", "--ert", "--format", "pos-angles",
                              "--no-group", "--hemisphere", "aft", "--max-speed", "8"])
    settings = FlockDriver.settings_from_args(args)
    assert settings["birds"] == 12 and settings["ert"] is True
    assert settings["group"] is False and settings["max_speed"] == 8.0
    assert "scale" not in settings  # the default follows --ert
    args = parser.parse_args(["--birds", "12", "--ert"])
    decoder = FlockDriver.decoder_for("f", FlockDriver.settings_from_args(args))
    assert decoder.addresses == list(range(2, 14)) and decoder.record_length == 15
    assert decoder.position_scale == pytest.approx(144 * IN / 32768)


def test_hemisphere_setting_reaches_the_device(sim_factory):
    sim = sim_factory(birds=2)
    frames, _device, _ = _run(sim, {"birds": 2, "hemisphere": "aft"}, 10)
    truth = sim.device.source.sample(0.0)
    assert frames
    for f in frames:  # the sensors are at +X: in the aft hemisphere they read mirrored
        np.testing.assert_allclose(f.position, -truth.position, atol=36 * IN * 4 / 32768)


def test_replayed_capture_decodes_to_the_recorded_frames(tmp_path):
    from mocapd.drivers.capture.format import CaptureHeader, CaptureWriter, Direction, open_capture
    from mocapd.simulators.pty_server import PtySerialServer
    from mocapd.simulators.replay import SerialReplayDevice

    settings = {**FAST, "birds": 3, "ert": True, "format": "pos-angles"}
    path = tmp_path / "flock.mcr"
    writer = CaptureWriter(path, CaptureHeader.new("flock", "serial",
                                                   {**settings, "baudrate": 115200}))
    sim = FlockSimulator(birds=3, ert=True, autoconfig_s=0.05,
                         tap=lambda d, data, ns: writer.write_serial(d, data, ns)).start()
    try:
        live, _, _ = _run(sim, settings, 30)
    finally:
        sim.stop()
        writer.close()

    # What the capture holds between the host's STREAM command and its next command (the
    # stop at the end of the live run), decoded offline. The replay serves what the device
    # sent after that stop only once a host sends it, which the replayed host, still
    # streaming, never does.
    decoder = FlockDriver.decoder_for("flock", settings)
    recorded = []
    streaming = False
    for record in open_capture(path):
        if record.direction is Direction.HOST_TO_DEVICE:
            if streaming:
                break
            streaming = record.payload.endswith(b"\x40")
        elif streaming:
            recorded += decoder.feed(record.payload, 0)
    assert len(recorded) >= len(live) > 10
    for a, b in zip(live, recorded, strict=False):
        np.testing.assert_array_equal(a.position, b.position)

    replay = SerialReplayDevice(path)
    server = PtySerialServer(replay).start()
    got: queue.SimpleQueue[SensorFrame] = queue.SimpleQueue()
    device = Device(FlockDriver("flock", settings), {"port": server.path}, got.put,
                    watchdog_s=2.0, backoff=(0.5,))
    try:
        device.start()
        assert device.wait_for_state(DeviceState.STREAMING, 60.0)
        wait_until(lambda: got.qsize() >= len(recorded), 60.0)
    finally:
        device.stop(3.0)
        server.stop()
    replayed = [got.get() for _ in range(got.qsize())]
    # The host sends what the recording holds; on a loaded machine a reply the replay
    # paces late may make the driver ask again, each such retry after a counted error.
    retries = device.stats().faults.get("device_error", 0)
    assert replay.stats.host_mismatches <= retries, (replay.stats, retries)
    assert len(replayed) == len(recorded), (device.stats(), replay.stats)
    for a, b in zip(replayed, recorded, strict=True):
        np.testing.assert_array_equal(a.position, b.position)
        np.testing.assert_array_equal(a.orientation, b.orientation)
        np.testing.assert_array_equal(a.valid, b.valid)


def test_short_waits_option_sets_every_handshake_wait():
    import argparse

    from mocapd.drivers.flock.driver import SHORT_WAITS, FlockSettings

    parser = argparse.ArgumentParser()
    FlockDriver.add_arguments(parser)
    settings = FlockDriver.settings_from_args(parser.parse_args(["--short-waits"]))
    cfg = FlockSettings.from_mapping(settings)
    assert all(getattr(cfg, k) == v for k, v in SHORT_WAITS.items())
    assert FlockSettings().autoconfig_wait_s == 10.0  # the manual's wait stays the default


def test_moving_sensors_arrive_in_order_on_their_tracks(sim_factory):
    from mocapd.simulators.source import TrackSource

    times = np.array([0.0, 10.0])
    start = np.array([[0.2, 0.1, 0.0], [0.3, -0.1, 0.05]])
    position = np.stack([start, start + [0.5, 0.0, 0.0]])  # 5 cm/s along +X
    orientation = np.tile([1.0, 0.0, 0.0, 0.0], (2, 2, 1))
    sim = sim_factory(source=TrackSource(times, position, orientation, loop=False))
    frames, _, _ = _run(sim, {"birds": 2}, 50)
    step = 36 * IN * 4 / 32768
    x = np.array([f.position[:, 0] for f in frames])
    assert len(frames) > 20
    assert np.all(np.diff(x, axis=0) >= -step)  # never backwards
    assert x[-1, 0] - x[0, 0] > 0.01  # it moved (50 frames: 0.5 s at 5 cm/s)
    for f in frames:
        np.testing.assert_allclose(f.position[:, 1:], start[:, 1:], atol=step)
        np.testing.assert_allclose(f.position[1, 0] - f.position[0, 0], 0.1, atol=2 * step)


def test_confirm_tail_setting_reaches_the_decoder():
    assert FlockDriver.decoder_for("f", {"birds": 2}).confirm_tail is False
    assert FlockDriver.decoder_for("f", {"birds": 2, "confirm_tail": True}).confirm_tail
    assert FlockDriver.decoder_for("f", {}).confirm_tail is True
    assert FlockDriver.decoder_for("f", {"quaternion_tolerance": 1e-3}).quaternion_tolerance \
        == 1e-3
