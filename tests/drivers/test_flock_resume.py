"""After a stall on a port that stays open, the Flock resumes with a short handshake (a
POINT probe, then STREAM) instead of the full power-on one.

On a virtual clock (``simulators.stepping``), the simulated flock's transmissions go
through a ``FaultInjector`` stall, as the pty server's do; the host side is the real
driver with the device's watchdog rule (no valid reading for ``WATCHDOG`` s). Then the
same through a real pty and ``Device``: one resume, no second handshake, no reset.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from support import wait_until

from mocapd.drivers.capture.format import Direction
from mocapd.drivers.device import Device, DeviceState
from mocapd.drivers.flock.driver import RESUME_PROBE_S, RESUME_QUIET_S, SHORT_WAITS, FlockDriver
from mocapd.simulators.faults import FaultInjector
from mocapd.simulators.flock import FlockDevice, FlockSimulator, encode_record
from mocapd.simulators.stepping import SerialStepper, StepClock, SteppedSerialLink

WATCHDOG = 2.0
STALL = 3.0
RATE_HZ = 103.3


class _Stalling:
    """A simulated device whose transmissions pass a fault injector at the time they are
    made; it records what the host sent it, with the time."""

    def __init__(self, device: FlockDevice, faults: FaultInjector) -> None:
        self._device = device
        self._faults = faults
        self.received: list[tuple[float, bytes]] = []

    def __getattr__(self, name: str):
        return getattr(self._device, name)

    def receive(self, data: bytes, now: float) -> None:
        self.received.append((now, bytes(data)))
        self._device.receive(data, now)

    def transmit(self, now: float, tx_backlog: int) -> bytes:
        return self._faults.process(self._device.transmit(now, tx_backlog), now)


def _run(birds: int, stall_at: float, seconds: float, stall: float = STALL):
    clock = StepClock()
    clock.go_virtual()
    faults = FaultInjector()
    device = _Stalling(FlockDevice(birds=birds, rate_hz=RATE_HZ, autoconfig_s=0.05), faults)
    link = SteppedSerialLink(SerialStepper(device, clock.now()), clock)
    driver = FlockDriver("flock", {"birds": birds, **SHORT_WAITS}, sleep=clock.sleep)
    driver.initialise(link)
    driver.start_streaming(link)
    start = clock.now()
    faults.stall(stall, at=start + stall_at)
    stall_end = start + stall_at + stall
    frames: list[tuple[float, object]] = []
    resumes: list[tuple[float, bool]] = []
    last_valid = clock.now()
    handshake_done = len(device.received)
    while clock.now() < start + seconds:
        for frame in driver.read_frames(link, 0.01):
            frames.append((clock.now(), frame))
            if frame.valid.any():
                last_valid = clock.now()
        if clock.now() - last_valid > WATCHDOG:  # the device's watchdog rule
            asked = clock.now()
            resumes.append((asked, driver.resume(link, 5.0), clock.now() - asked))
            last_valid = clock.now()
    sent_after = b"".join(data for _, data in device.received[handshake_done:])
    return frames, resumes, stall_end, sent_after, driver


@pytest.mark.parametrize("birds", [1, 4])
def test_data_resumes_within_a_few_records_of_the_stall_end(birds):
    frames, resumes, stall_end, sent_after, driver = _run(birds, 1.0, 7.0)
    # The watchdog fired once, in the stall; one resume brought the stream back.
    assert len(resumes) == 1
    fired_at, resumed, _ = resumes[0]
    assert resumed and stall_end - STALL + WATCHDOG <= fired_at + 0.05 < stall_end
    after = [t for t, f in frames if t > stall_end and f.valid.all()]
    assert after, "no data after the stall"
    records_late = (after[0] - stall_end) * RATE_HZ
    # At most one unanswered probe's wait, the answer's quiet and a record or two.
    bound = (RESUME_PROBE_S + RESUME_QUIET_S) * RATE_HZ + 5
    assert records_late <= bound, (records_late, bound)
    # The stream goes on at its rate after the resume (no second stall of the stream).
    tail = [t for t, f in frames if t > after[0]]
    assert len(tail) >= 0.9 * (frames[-1][0] - after[0]) * RATE_HZ
    # Only POINT probes and one STREAM were sent: no reset, no auto-configuration.
    assert set(sent_after) <= {0x42, 0x40} and sent_after.count(0x40) == 1
    assert sent_after.startswith(b"\x42")
    assert driver.faults.snapshot().get("device_error", 0) == 0


def test_a_flock_that_never_answers_is_not_resumed():
    """Probing lasts about the window asked (5 s), on the virtual clock, then gives up:
    the device would go on with the full handshake."""
    _frames, resumes, _end, sent_after, _driver = _run(1, 0.5, 9.0, stall=100.0)
    assert resumes and not any(ok for _, ok, _ in resumes)
    for _, _, spent in resumes:
        assert 5.0 <= spent <= 5.0 + RESUME_PROBE_S + 0.05
    assert 0x40 not in sent_after  # no STREAM to a flock that did not answer


def test_an_answer_in_another_format_is_not_a_resume():
    driver = FlockDriver("flock", {"birds": 1, "format": "pos-quat", **SHORT_WAITS})
    good = encode_record(0x5D, np.zeros(3), np.array([1.0, 0, 0, 0]), scale_in=36.0)
    other = encode_record(0x59, np.zeros(3), np.array([1.0, 0, 0, 0]), scale_in=36.0)
    assert driver._ends_with_records(good)
    assert driver._ends_with_records(b"\x01\x02" + good)  # stream bytes before the point
    assert not driver._ends_with_records(other)  # 12-byte pos-angles after power-on
    assert not driver._ends_with_records(b"")
    group = FlockDriver("flock", {"birds": 2, **SHORT_WAITS})
    assert group._ends_with_records(encode_record(0x5D, np.zeros(3), np.array([1.0, 0, 0, 0]),
                                                  scale_in=36.0, address=2))
    assert not group._ends_with_records(encode_record(
        0x5D, np.zeros(3), np.array([1.0, 0, 0, 0]), scale_in=36.0, address=9))


def test_device_resumes_a_stalled_flock_on_a_pty_without_a_new_handshake():
    faults = FaultInjector()
    sent = bytearray()

    def tap(direction, data, ns):
        if direction == Direction.HOST_TO_DEVICE:
            sent.extend(data)

    sim = FlockSimulator(birds=2, autoconfig_s=0.05, faults=faults, tap=tap).start()
    states: list[str] = []
    frames: list[object] = []
    driver = FlockDriver("flock", {"birds": 2, **SHORT_WAITS})
    device = Device(driver, {"port": sim.path}, frames.append, watchdog_s=0.5,
                    backoff=[2.0],
                    on_state=lambda d, old, new, reason: states.append(str(new)))
    try:
        device.start()
        assert wait_until(lambda: len(frames) >= 20, 60.0), device.stats()
        handshake = len(sent)
        faults.stall(1.5, at=time.monotonic())
        stall_end = (time.monotonic() + 1.5) * 1e9
        assert wait_until(lambda: device.resumes == 1 and frames[-1].received_ns > stall_end
                          and device.state == DeviceState.STREAMING, 60.0), device.stats()
        assert states.count("initialising") == 1  # the power-on handshake only
        assert device.stats().resets == 0  # the port was never closed
        assert set(bytes(sent[handshake:])) <= {0x42, 0x40}
    finally:
        device.stop()  # (its reader thread would go on reopening the removed port)
        sim.stop()


def test_a_resume_that_brings_no_valid_reading_is_not_tried_twice():
    """A device that answers the probe but then sends nothing valid (it lost its
    settings) gets the full handshake at the next watchdog, not resume after resume."""

    class Optimist(FlockDriver):
        calls = 0

        def resume(self, link, within):  # "answered": but the flock stays silent
            Optimist.calls += 1
            return True

    faults = FaultInjector()
    sim = FlockSimulator(birds=1, autoconfig_s=0.05, faults=faults).start()
    states: list[str] = []
    frames: list[object] = []
    device = Device(Optimist("flock", dict(SHORT_WAITS)), {"port": sim.path},
                    frames.append, watchdog_s=0.3, backoff=[0.05],
                    on_state=lambda d, old, new, reason: states.append(str(new)))
    try:
        device.start()
        assert wait_until(lambda: len(frames) >= 5, 60.0), device.stats()
        faults.stall(1.5, at=time.monotonic())
        assert wait_until(lambda: states.count("initialising") >= 2, 60.0), states
        assert Optimist.calls == 1 and device.resumes == 1
        assert device.stats().faults["watchdog"] >= 2
    finally:
        device.stop()
        sim.stop()
