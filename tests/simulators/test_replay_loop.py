"""A looped replay serves its stream again while the host keeps streaming.

The replay is stepped in-process on a virtual clock (``simulators.stepping``): the Flock
driver's real handshake (its waits on the same clock) and stream run against it over a
stepped link, so 5 s of replay at 8x take no wall-clock time and no byte is lost to a
busy machine (a pty drops what a late host has not read).
"""

from importlib import resources

from mocapd.drivers.capture import open_capture
from mocapd.drivers.registry import get_driver
from mocapd.simulators.flock import stream_splice
from mocapd.simulators.replay import SerialReplayDevice
from mocapd.simulators.stepping import SerialStepper, StepClock, SteppedSerialLink

CAPTURE = resources.files("mocapd.data") / "captures" / "flock.mcr.gz"


def _frames(loop: bool, seconds: float, splice=None) -> tuple[int, SerialReplayDevice,
                                                               dict]:
    replay = SerialReplayDevice(open_capture(CAPTURE), speed=8.0, loop=loop, splice=splice)
    clock = StepClock()
    clock.go_virtual()
    link = SteppedSerialLink(SerialStepper(replay, clock.now()), clock)
    # At 8x the performer moves 8 times faster than a body can: no plausibility stage.
    settings = {**replay.header.settings, "plausibility": False}
    driver = get_driver("flock")("flock", settings, sleep=clock.sleep)
    driver.initialise(link)
    driver.start_streaming(link)
    end = clock.now() + seconds
    frames = 0
    while clock.now() < end:
        frames += len(driver.read_frames(link, 0.01))
    if not loop:
        assert driver.faults.snapshot() == {}
    return frames, replay, driver.faults.snapshot()


def test_loop_serves_the_stream_again_and_a_plain_replay_ends():
    # 23.6 s of capture at speed 8 is about 3 s: after 5 s a looped replay has started
    # over, a plain one has ended with exactly the capture's frames.
    looped, replay, _ = _frames(True, 5.0)
    plain, plain_replay, _ = _frames(False, 5.0)
    assert replay.loops >= 1
    assert plain_replay.finished or plain_replay.remaining_bytes == 0
    assert plain == 1472
    assert looped > plain + 200


def test_a_loop_spliced_at_whole_records_has_a_clean_seam():
    """The recording stops mid-frame: repeated as is, each seam cuts a record (a framing
    fault and six birds missing from a frame); cut to whole frames, nothing is lost."""
    _, cut_replay, cut_faults = _frames(True, 8.0, splice=stream_splice)
    _, raw_replay, raw_faults = _frames(True, 8.0)
    assert cut_replay.loops >= 2 and raw_replay.loops >= 2
    assert cut_faults == {}
    assert raw_faults  # the seam without the splice


def test_stream_splice_keeps_whole_group_frames():
    record = bytes([0x80 | 1, 2, 3, 4])  # a record: phasing byte, data, then the address
    frame = b"".join(record[:-1] + bytes([a]) for a in (2, 3, 4))
    assert stream_splice(frame * 3 + frame[:6]) == 3 * len(frame)
    assert stream_splice(frame[:3]) == 0  # no whole record
