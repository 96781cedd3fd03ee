"""A looped replay serves its stream again while the host keeps streaming."""

import queue
import time
from importlib import resources

from mocapd.drivers.capture import open_capture
from mocapd.drivers.device import Device, DeviceState
from mocapd.drivers.registry import get_driver
from mocapd.simulators.pty_server import PtySerialServer
from mocapd.simulators.replay import SerialReplayDevice

CAPTURE = resources.files("mocapd.data") / "captures" / "flock.mcr.gz"


def _frames(loop: bool, seconds: float) -> tuple[int, SerialReplayDevice]:
    replay = SerialReplayDevice(open_capture(CAPTURE), speed=8.0, loop=loop)
    frames: queue.SimpleQueue = queue.SimpleQueue()
    with PtySerialServer(replay) as server:
        driver = get_driver("flock")("flock", replay.header.settings)
        device = Device(driver, {"port": server.path, "baudrate": 115200}, frames.put,
                        watchdog_s=30.0)
        device.start()
        try:
            assert device.wait_for_state(DeviceState.STREAMING, 30.0)
            time.sleep(seconds)
        finally:
            device.stop()
    return frames.qsize(), replay


def test_loop_serves_the_stream_again_and_a_plain_replay_ends():
    # 23.6 s of capture at speed 8 is about 3 s: after 5 s a looped replay has started
    # over, a plain one has ended with exactly the capture's frames.
    looped, replay = _frames(True, 5.0)
    plain, _ = _frames(False, 5.0)
    assert replay.loops >= 1
    assert plain == 1472
    assert looped > plain + 200
