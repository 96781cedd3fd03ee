"""Simulators stepped in-process: the UART pacing, the CAN bus order and the clock."""

import pytest

from mocapd.simulators.slcan import CanFrame, frame_bits
from mocapd.simulators.stepping import (
    CanBusStepper,
    SerialStepper,
    StepClock,
    SteppedSerialLink,
)


class _Echo:
    """A serial device that answers each byte with three bytes, at 9600 baud."""

    baudrate = 9600

    def __init__(self) -> None:
        self.powered_at = None
        self._out = bytearray()

    def receive(self, data: bytes, now: float) -> None:
        if self.powered_at is None:
            self.powered_at = now
        for b in data:
            self._out += bytes([b, b, b])

    def transmit(self, now: float, tx_backlog: int) -> bytes:
        out = bytes(self._out)
        self._out.clear()
        return out

    def next_deadline(self, now: float) -> float | None:
        return now if self._out else None

    def reset(self, now: float) -> None:
        self._out.clear()

    def power_on(self, now: float) -> None:
        self.receive(b"", now)


def test_serial_bytes_are_released_at_the_line_rate():
    device = _Echo()
    stepper = SerialStepper(device, now=10.0)
    assert device.powered_at == 10.0
    stepper.write(b"ab", 10.0)  # six bytes to send: 1/960 s each at 9600 baud
    assert stepper.advance(10.0) == b""
    assert stepper.advance(10.0 + 2.5 / 960) == b"aa"
    assert stepper.next_event(10.0 + 2.5 / 960) == pytest.approx(10.0 + 3 / 960)
    assert stepper.advance(10.0 + 5.5 / 960) == b"abb"
    assert stepper.advance(20.0) == b"b"
    assert stepper.next_event(20.0) is None


def test_a_link_read_waits_on_the_virtual_clock_for_the_device():
    clock = StepClock()
    clock.go_virtual()
    start = clock.now()
    link = SteppedSerialLink(SerialStepper(_Echo(), start), clock)
    link.write(b"x")
    assert link.read(2, timeout=1.0) == b"x"  # the first byte's stop bit
    assert clock.now() == pytest.approx(start + 1 / 960)
    assert link.received_ns == clock.now_ns()
    assert link.read(10, timeout=1.0) == b"x"
    assert link.read(10, timeout=0.5) == b"x"
    assert link.read(10, timeout=0.5) == b""  # nothing more: the whole timeout passes
    assert clock.now() == pytest.approx(start + 3 / 960 + 0.5)
    link.close()
    with pytest.raises(OSError):
        link.read(1, 0.0)


def test_the_step_clock_follows_the_wall_clock_until_virtual():
    clock = StepClock()
    assert not clock.virtual
    with pytest.raises(RuntimeError):
        clock.advance(1.0)
    clock.go_virtual()
    t = clock.now()
    assert clock.now() == t  # stopped
    clock.sleep(0.25)
    assert clock.advance(0.25) == pytest.approx(t + 0.5)
    with pytest.raises(ValueError):
        clock.advance(-1.0)


class _Bus:
    """Two nodes that both queue a frame at t = 1: the lower id wins arbitration."""

    bitrate = 1_000_000

    def __init__(self) -> None:
        self.sent = False
        self.received: list[CanFrame] = []

    def next_deadline(self, now: float) -> float | None:
        return None if self.sent else 1.0

    def due_frames(self, now: float, pending: int) -> list[CanFrame]:
        self.sent = True
        return [CanFrame(0x200, b"\x02" * 8, ready=now), CanFrame(0x100, b"\x01" * 8, ready=now)]

    def receive(self, frame: CanFrame, now: float) -> None:
        self.received.append(frame)


def test_can_frames_leave_in_arbitration_order_at_the_bit_rate():
    bus = _Bus()
    stepper = CanBusStepper(bus)
    assert stepper.advance(0.5) == []
    bits = frame_bits(CanFrame(0x100, b"\x01" * 8)) / 1e6
    first = stepper.advance(1.0 + bits)
    assert [(round(t, 9), f.arbitration_id) for t, f in first] == [(round(1.0 + bits, 9), 0x100)]
    second = stepper.advance(2.0)
    assert [f.arbitration_id for _, f in second] == [0x200]
    assert second[0][0] == pytest.approx(1.0 + 2 * bits)
    stepper.send(CanFrame(0x7FF), 2.0)
    assert bus.received == [CanFrame(0x7FF)]
