"""The bundled captures: each decodes with its driver, carries how it was made, replays
bit-exactly through the real driver stack, and calibrates the live-mocap action."""

import queue
from importlib import resources

import numpy as np
import pytest

from mocapd.animation.agent import Agent
from mocapd.drivers.capture import open_can_capture, open_capture
from mocapd.drivers.device import Device, DeviceState
from mocapd.drivers.registry import get_driver
from mocapd.models.humanoid import build_humanoid
from mocapd.simulators.pty_server import PtySerialServer
from mocapd.simulators.replay import SerialReplayDevice

CAPTURES = resources.files("mocapd.data") / "captures"
SERIAL = {"flock.mcr.gz": 12, "fastrak-0.mcr.gz": 4, "fastrak-1.mcr.gz": 4,
          "fastrak-2.mcr.gz": 4, "liberty.mcr.gz": 12, "hydra.mcr.gz": 2}


def _decode(name):
    path = CAPTURES / name
    if name.endswith(".log.gz"):
        reader = open_can_capture(path)
        header = reader.header
        decoder = get_driver(header.device_model).decoder_for("x", header.settings)
        frames = []
        for record in reader:
            if record.direction.name == "DEVICE_TO_HOST":
                frames += decoder.feed(record.message, int(record.t * 1e9))
        frames += decoder.flush()
        return header, frames, decoder
    reader = open_capture(path)
    header = reader.header
    decoder = get_driver(header.device_model).decoder_for("x", header.settings)
    frames = []
    for record in reader:
        if getattr(record, "direction", None) is None or record.direction.name != "DEVICE_TO_HOST":
            continue
        if header.transport == "hid" and record.kind.name != "INPUT":
            continue
        frames += decoder.feed(record.payload, int(record.t * 1e9))
    return header, frames, decoder


@pytest.mark.parametrize("name", [*SERIAL, "xsens.log.gz"])
def test_capture_decodes_with_its_driver(name):
    header, frames, decoder = _decode(name)
    assert header.extra["performer"]["motion"] == "warm_up"
    seconds = header.extra["performer"]["seconds"] + header.extra["performer"]["still_s"]
    assert seconds >= 20.0
    assert len(frames) > 15 * seconds        # tens of seconds at the device's rate
    sensors = SERIAL.get(name, 12)
    assert all(f.sensor_count == sensors for f in frames)
    valid = np.mean([f.valid.mean() for f in frames])
    assert valid > 0.97
    # The only faults a clean capture may show are the handshake replies met before the
    # stream (counted once as lost framing).
    assert decoder.faults.total() <= 25, decoder.faults.snapshot()


def test_flock_capture_replays_bit_exactly_through_the_driver():
    path = CAPTURES / "flock.mcr.gz"
    _, offline, _ = _decode("flock.mcr.gz")
    replay = SerialReplayDevice(open_capture(path), speed=4.0)
    frames: queue.SimpleQueue = queue.SimpleQueue()
    with PtySerialServer(replay) as server:
        header = replay.header
        driver = get_driver("flock")("flock", header.settings)
        device = Device(driver, {"port": server.path, "baudrate": 115200}, frames.put,
                        watchdog_s=5.0)
        device.start()
        try:
            assert device.wait_for_state(DeviceState.STREAMING, 30.0)
            got = []
            while len(got) < len(offline):
                try:
                    got.append(frames.get(timeout=5.0))
                except queue.Empty:
                    break
        finally:
            device.stop()
    assert len(got) == len(offline)
    for a, b in zip(got, offline, strict=True):
        np.testing.assert_array_equal(a.orientation, b.orientation)
        np.testing.assert_array_equal(a.position, b.position)


def test_flock_capture_calibrates_and_drives_the_humanoid():
    header, frames, _ = _decode("flock.mcr.gz")
    performer = header.extra["performer"]
    skeleton = build_humanoid()
    agent = Agent("performer", skeleton)
    action = agent.create_action("live-mocap", "live", devices=["x"],
                                 placement=performer["placement"],
                                 tracker_axes=performer["tracker_axes"],
                                 tracker_origin=performer["tracker_origin"])
    calibrator = action.calibrate(window_s=1.0)
    t0 = frames[0].received_ns
    moving = []
    for frame in frames:
        action.feed(frame)
        if calibrator.result is None:
            continue
        if not action.running:
            agent.start("live", duration=0.0)
        posture = agent.update((frame.received_ns - t0) * 1e-9)
        moving.append(posture.dof[skeleton.dof_index("l_knee_flexion")])
    assert calibrator.result is not None
    assert calibrator.result.angular_residual_deg.max() < 1.0
    # The warm-up marches: the knee bends well past 30 degrees at some point.
    assert np.degrees(max(moving)) > 30.0
