"""End to end: simulated FASTRAK on a pty -> SerialLink -> Device -> FastrakDriver -> frames."""

from __future__ import annotations

import time

import numpy as np
import pytest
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
from mocapd.drivers.fastrak.driver import FastrakDriver
from mocapd.simulators.fastrak import FastrakSimulator
from mocapd.simulators.faults import FaultInjector
from mocapd.simulators.polhemus_common import default_source
from mocapd.simulators.source import StaticSource

FAST = dict(char_gap=0.005, reset_wait=0.2, silence=0.05, status_wait=0.5,
            command_gap=0.005, filter_gap=0.005)


@pytest.fixture
def running():
    with running_devices(FastrakDriver, FAST, "fastrak") as run:
        yield run




def test_binary_four_stations_match_the_source(running):
    sim = FastrakSimulator(stations=4, reset_delay_s=0.1)
    truth = sim.device.source.sample(0.0)
    started = time.monotonic()
    device, driver, sink = running(sim, {"stations": 4})
    assert device.wait_for_state(DeviceState.STREAMING, 60.0)
    frames = sink.collect(15)
    assert len(frames) == 15
    for frame in frames:
        assert frame.valid.all() and frame.sensor_count == 4
        np.testing.assert_allclose(frame.position, truth.position, atol=1e-6)
        assert (same_rotation(frame.orientation, truth.orientation) > 1 - 1e-6).all()
        assert frame.received_ns <= frame.decoded_ns
    # what the driver sent: VRPN's sequence
    seen = sim.device.commands_seen
    assert seen[:2] == [b"c", b"S"]
    assert seen[2:6] == [f"O{s},2,11,0\r".encode() for s in range(1, 5)]
    assert seen[6:11] == [b"U", b"x0.2,0.2,0.8,0.8\r", b"v0.2,0.2,0.8,0.8\r", b"f", b"S"]
    assert seen[11] == b"C"
    assert len(driver.status) == 55
    # 120 Hz cycle shared by 4 stations: 30 frames a second at most, whenever we look
    # (a loaded host gets them later, never more; the rate itself: make bench)
    frames += sink.collect(30)
    assert len(frames) == 45
    assert len(frames) <= 30.5 * (time.monotonic() - started) + 2
    assert driver.faults.total() == 0


def test_ascii_centimetres_euler_list(running):
    sim = FastrakSimulator(stations=2, reset_delay_s=0.1)
    truth = sim.device.source.sample(0.0)
    _device, _driver, sink = running(sim, {"stations": 2, "format": "ascii", "units": "cm",
                                         "items": "2,4,1", "filter": ""})
    frames = sink.collect(5)
    assert len(frames) == 5
    for frame in frames:
        assert frame.valid.all()
        np.testing.assert_allclose(frame.position, truth.position, atol=0.00005 + 1e-9)
        # angles to 0.01 degree: half-angle cosine error well under 1e-7 * ...
        assert (same_rotation(frame.orientation, truth.orientation)
                > np.cos(np.radians(0.02))).all()
    assert sim.device.metric and not sim.device.binary
    assert b"x0.2,0.2,0.8,0.8\r" not in sim.device.commands_seen


def test_a_device_left_streaming_is_stopped_by_the_handshake(running):
    sim = FastrakSimulator(stations=1, reset_delay_s=0.1)
    sim.device.receive(b"O1,2,4,1\rC", time.monotonic())  # streams ASCII before the host comes
    _device, driver, sink = running(sim, {"stations": 1})
    frames = sink.collect(5)
    assert len(frames) == 5 and all(f.valid.all() for f in frames)
    assert driver.faults.total() == 0


def test_failed_handshakes_escalate_to_ctrl_y(running):
    sim = FastrakSimulator(stations=1, reset_delay_s=0.1)
    # deaf for a while: the first attempts get no status record
    sim.device.reset_delay_s = 1.2
    sim.device.receive(b"\x19", time.monotonic())
    sim.device.reset_delay_s = 0.1
    _device, driver, sink = running(sim, {"stations": 1, "status_wait": 0.2})
    frames = sink.collect(3, timeout=8.0)
    assert len(frames) == 3
    assert driver.faults["device_error"] >= 1
    assert b"\x19" in sim.device.commands_seen  # attempt 3 sent ^Y
    assert driver.attempt == 0  # reset after the successful handshake


def test_reset_characters_follow_vrpn():
    driver = FastrakDriver("ft", {})
    assert driver.reset_characters(1) == [b"c"]
    assert driver.reset_characters(2) == [b"\r", b"c"]
    assert driver.reset_characters(3) == [b"\r", b"\x19", b"c"]
    assert driver.reset_characters(5) == [b"\r", b"t", b"\x19", b"c"]
    assert driver.reset_characters(6) == [b"\r", b"Y", b"t", b"\x19", b"c"]
    never = FastrakDriver("ft", {"reset_steps": "ctrl_y:0,t:0,Y:0"})
    assert never.reset_characters(9) == [b"\r", b"c"]


def test_bad_settings_are_refused():
    for bad in ({"stations": 5}, {"format": "packed"}, {"units": "mm"}, {"items": "2,18,0"},
                {"filter": "0.2"}, {"hemisphere": "1,0"}, {"reset_steps": "ctrl_y"},
                {"reset_steps": "big:2"}, {"char_gap": -1}, {"colour": "red"}):
        with pytest.raises(ValueError):
            FastrakDriver("ft", bad)
    assert FastrakDriver("ft", {"baudrate": 9600, "port": "/dev/ttyS0"}).sensor_count == 4


def test_replug_reconnects_and_streams_again(running):
    sim = FastrakSimulator(stations=2, reset_delay_s=0.1)
    device, _driver, sink = running(sim, {"stations": 2})
    assert len(sink.collect(3)) == 3
    sim.server.unplug()
    assert device.wait_for_state(DeviceState.WAITING_FOR_PORT, 3.0)
    sim.server.replug()
    assert device.wait_for_state(DeviceState.STREAMING, 5.0)
    while not sink.frames.empty():
        sink.frames.get_nowait()
    frames = sink.collect(3)
    assert len(frames) == 3 and all(f.valid.all() for f in frames)


def test_three_units_are_three_devices_of_four_sensors(running):
    sims, devices = [], []
    for unit in range(3):
        base = default_source(4).sample(0.0)
        source = StaticSource(base.position + np.array([0.0, 0.5 * unit, 0.0]),
                              base.orientation)
        sim = FastrakSimulator(source, stations=4, reset_delay_s=0.1)
        devices.append(running(sim, {"stations": 4}, name=f"fastrak-{unit + 1}"))
        sims.append(sim)
    for unit, (_device, _driver, sink) in enumerate(devices):
        frames = sink.collect(3)
        assert len(frames) == 3
        assert {f.device for f in frames} == {f"fastrak-{unit + 1}"}
        np.testing.assert_allclose(frames[-1].position[:, 1], 0.1 + 0.5 * unit, atol=1e-6)
        assert frames[-1].extras["stations"].tolist() == [1, 2, 3, 4]


def test_wire_faults_never_give_a_wrong_sample(running):
    injector = FaultInjector(drop_rate=2e-3, insert_rate=2e-3, flip_rate=2e-3, seed=7)
    sim = FastrakSimulator(stations=4, reset_delay_s=0.1, faults=injector)
    truth = sim.device.source.sample(0.0)
    device, driver, sink = running(sim, {"stations": 4}, watchdog_s=3.0)
    assert device.wait_for_state(DeviceState.STREAMING, 10.0)
    frames = sink.collect(40, timeout=6.0)
    assert len(frames) >= 20
    valid = np.concatenate([f.valid for f in frames])
    assert valid.mean() > 0.5
    # A flipped bit that leaves framing intact and the values plausible cannot be seen by
    # any check: a valid position may differ from the truth by one bit of its floats on
    # the wire, never more; a valid orientation only within the norm tolerance.
    truth_bits = position_bits(truth.position)
    for frame in frames:
        v = frame.valid
        differing = np.bitwise_count(position_bits(frame.position[v]) ^ truth_bits[v])
        assert (differing.sum(axis=1) <= 1).all(), differing
        assert (same_rotation(frame.orientation[v], truth.orientation[v]) > 1 - 1e-4).all()
    injected = sum(injector.summary().get(k, 0) for k in ("drop", "insert", "flip"))
    assert injected > 0 and driver.faults.total() > 0
    # each resync episode starts at an injected fault (some faults hit the handshake or
    # merge into one episode, so this is an upper bound)
    assert 0 < driver.faults["lost_sync"] <= injected


def test_stop_sends_c_and_the_tracker_stops_streaming(running):
    sim = FastrakSimulator(stations=1, reset_delay_s=0.1)
    device, _driver, sink = running(sim, {"stations": 1})
    assert len(sink.collect(3)) == 3
    assert sim.device.continuous
    assert device.stop()
    wait_until_not_continuous(sim)
    assert not sim.device.continuous and sim.device.commands_seen[-1] == b"c"


def test_replayed_capture_decodes_to_the_recorded_frames(tmp_path):
    from mocapd.drivers.capture.format import CaptureHeader, CaptureWriter
    from mocapd.simulators.source import TrackSource

    t = np.linspace(0.0, 2.0, 41)
    n = 2
    pos = np.stack([np.stack([0.3 + 0.1 * np.sin(3 * t + k), 0.1 * t, 0.2 + 0.0 * t], axis=1)
                    for k in range(n)], axis=1)
    angle = 0.5 * t[:, None] + np.arange(n)[None, :]
    quat = np.stack([np.cos(angle / 2), 0 * angle, np.sin(angle / 2), 0 * angle], axis=-1)
    settings = {**FAST, "stations": n}
    path = tmp_path / "fastrak.mcr"
    writer = CaptureWriter(path, CaptureHeader.new("fastrak", "serial",
                                                   {**settings, "baudrate": 115200}))
    sim = FastrakSimulator(TrackSource(t, pos, quat), stations=n, reset_delay_s=0.1,
                           tap=lambda d, data, ns: writer.write_serial(d, data, ns))
    live_frames = stream_live(sim, FastrakDriver("fastrak", settings), 0.6, writer)

    decoder = FastrakDriver.decoder_for("fastrak", settings)
    recorded = decode_capture(path, decoder, lambda payload: payload == b"C",
                              FastrakDriver.stop_command)
    assert len(recorded) >= len(live_frames) > 15
    for a, b in zip(live_frames, recorded, strict=False):
        np.testing.assert_array_equal(a.position, b.position)
    moving = np.ptp(np.stack([f.position for f in recorded]), axis=0)
    assert (moving[:, 1] > 0.01).all()

    replayed, stats = replay_capture(path, FastrakDriver("fastrak", settings), len(recorded))
    assert stats.host_mismatches == 0
    assert len(replayed) == len(recorded)
    for a, b in zip(replayed, recorded, strict=True):
        np.testing.assert_array_equal(a.position, b.position)
        np.testing.assert_array_equal(a.orientation, b.orientation)
        np.testing.assert_array_equal(a.valid, b.valid)
