"""A looped replay serves its stream again while the host keeps streaming.

The replay is stepped in-process on a virtual clock (``simulators.stepping``): the Flock
driver's real handshake (its waits on the same clock) and stream run against it over a
stepped link, so 5 s of replay at 8x take no wall-clock time and no byte is lost to a
busy machine (a pty drops what a late host has not read).
"""

from importlib import resources

from mocapd.drivers.capture import open_capture
from mocapd.drivers.registry import get_driver
from mocapd.simulators.replay import SerialReplayDevice
from mocapd.simulators.stepping import SerialStepper, StepClock, SteppedSerialLink

CAPTURE = resources.files("mocapd.data") / "captures" / "flock.mcr.gz"


def _frames(loop: bool, seconds: float) -> tuple[int, SerialReplayDevice]:
    replay = SerialReplayDevice(open_capture(CAPTURE), speed=8.0, loop=loop)
    clock = StepClock()
    clock.go_virtual()
    link = SteppedSerialLink(SerialStepper(replay, clock.now()), clock)
    driver = get_driver("flock")("flock", replay.header.settings, sleep=clock.sleep)
    driver.initialise(link)
    driver.start_streaming(link)
    end = clock.now() + seconds
    frames = 0
    while clock.now() < end:
        frames += len(driver.read_frames(link, 0.01))
    if not loop:  # (a loop's seam cuts a record: the decoder resynchronises there)
        assert driver.faults.snapshot() == {}
    return frames, replay


def test_loop_serves_the_stream_again_and_a_plain_replay_ends():
    # 23.6 s of capture at speed 8 is about 3 s: after 5 s a looped replay has started
    # over, a plain one has ended with exactly the capture's frames.
    looped, replay = _frames(True, 5.0)
    plain, plain_replay = _frames(False, 5.0)
    assert replay.loops >= 1
    assert plain_replay.finished or plain_replay.remaining_bytes == 0
    assert plain == 1472
    assert looped > plain + 200
