"""The simulated flock: its own encoder against the byte vectors of
docs/devices/flock.md#flock-worked-examples, its command state
machine against the manual and VRPN's byte sequence, its timing under UART pacing.

Everything runs in-process on a virtual clock; no decoder of the driver is used.
"""

from __future__ import annotations

import numpy as np
import pytest

from mocapd.rotations import axis_angle_to_matrix, matrix_to_quat
from mocapd.simulators.flock import FlockDevice, encode_record, encode_words
from mocapd.simulators.source import StaticSource

IN = 0.0254


class VirtualLine:
    """Drives a device on a virtual clock with a UART at the device's baud rate."""

    def __init__(self, device: FlockDevice, t: float = 0.0) -> None:
        self.device = device
        self.t = t
        self.backlog = 0.0
        self.received = bytearray()

    def send(self, data: bytes) -> bytes:
        """Host bytes in; returns what the device answers within 50 ms."""
        start = len(self.received)
        self.device.receive(bytes(data), self.t)
        self.run(0.05)
        return bytes(self.received[start:])

    def run(self, seconds: float, step: float = 5e-4) -> None:
        rate = self.device.baudrate / 10
        end = self.t + seconds
        while self.t < end:
            out = self.device.transmit(self.t, int(np.ceil(self.backlog)))
            self.backlog += len(out)
            self.backlog -= min(self.backlog, rate * step)
            self.received += out
            self.t += step


def quat(axis, angle):
    return matrix_to_quat(axis_angle_to_matrix(np.asarray(axis, float), np.asarray(angle)))


def test_encoder_reproduces_worked_example_1():
    record = encode_record(0x5D, np.array([12.0, -6.5, 20.25]) * IN, [0.7071, 0, 0.7071, 0],
                           scale_in=36, address=2)
    assert record == bytes.fromhex("AA 15 39 74 00 24 20 2D 00 00 20 2D 00 00 02")


def test_encoder_reproduces_worked_example_2():
    az, el, roll = np.radians([90.001, -45.0, 179.99])
    rot = (axis_angle_to_matrix(np.array([0.0, 0, 1]), np.array(az))
           @ axis_angle_to_matrix(np.array([0.0, 1, 0]), np.array(el))
           @ axis_angle_to_matrix(np.array([1.0, 0, 0]), np.array(roll)))
    record = encode_record(0x59, np.array([0.0, 0.0, -18.0]) * IN, matrix_to_quat(rot),
                           scale_in=36, hemisphere=(0x0C, 0x01))  # upper: Z < 0 is kept
    assert record == bytes.fromhex("80 00 00 00 00 60 00 20 00 70 7F 3F")


def test_encoder_edge_values():
    assert encode_words(np.array([-1.0, -1e-9, -0.0, 0.0, 1.0, 2.0])).tobytes() == \
        bytes.fromhex("00 40 00 00 00 00 00 00 7F 3F 7F 3F")
    # the smallest negative value that survives: one step of 4 counts
    assert encode_words(np.array([-4 / 32768])).tobytes() == bytes.fromhex("7F 7F")


def test_encoder_mirrors_position_into_the_selected_hemisphere():
    p = np.array([-10.0, 2.0, 3.0]) * IN
    forward = encode_record(0x56, p, [1, 0, 0, 0], scale_in=36, hemisphere=(0, 0))
    aft = encode_record(0x56, p, [1, 0, 0, 0], scale_in=36, hemisphere=(0, 1))
    assert forward == encode_record(0x56, -p, [1, 0, 0, 0], scale_in=36, hemisphere=(0, 0))
    assert aft != forward
    assert aft == encode_record(0x56, p, [1, 0, 0, 0], scale_in=36, hemisphere=(0x06, 0x00))


def _vrpn_handshake(line: VirtualLine, birds: int, ert: bool) -> tuple[bytes, bytes]:
    line.send(b"\x42")
    line.run(0.1)
    line.send(bytes([0x50, 0x32, birds + int(ert)]))
    line.run(0.5)
    line.send(b"\x50\x23\x01")
    first = 2 if ert else 1
    for a in range(first, first + birds):
        line.send(bytes([0xF0 + a, 0x5D]))
    for a in range(first, first + birds):
        line.send(bytes([0xF0 + a, 0x4C, 0x00, 0x00]))
    status = line.send(b"\x4F\x24")
    rate = line.send(b"\x4F\x02\x4F\x06")
    return status, rate


@pytest.mark.parametrize("ert", [False, True])
def test_vrpn_sequence_status_rate_and_stream(ert):
    birds = 4
    line = VirtualLine(FlockDevice(birds=birds, ert=ert, autoconfig_s=0.3))
    status, rate = _vrpn_handshake(line, birds, ert)
    assert len(status) == 14
    units = birds + int(ert)
    for a in range(1, units + 1):
        assert status[a - 1] & 0xC0 == 0xC0
        assert bool(status[a - 1] & 0x20) == (not (ert and a == 1))
    assert status[units:] == bytes(14 - units)
    assert ert == bool(status[0] & 0x10)
    assert len(rate) == 4 and rate[0] == 25 and rate[1] == 0
    count = rate[2] | rate[3] << 8
    assert 1000 / (4 * (count * 8 / 25 / 1000) + 0.3) == pytest.approx(103.3, abs=0.1)
    start = len(line.received)
    line.send(b"\x40")
    line.run(0.2)
    data = bytes(line.received[start:])
    whole = len(data) // 15 * 15
    records = np.frombuffer(data[:whole], dtype=np.uint8).reshape(-1, 15)
    assert (records[:, 0] & 0x80).all() and not (records[:, 1:] & 0x80).any()
    first = 2 if ert else 1
    addresses = records[:, -1].reshape(-1, birds) if len(records) % birds == 0 else \
        records[: len(records) // birds * birds, -1].reshape(-1, birds)
    assert (addresses == np.arange(first, first + birds)).all()
    # shutdown: B then G; the flock sleeps and answers no POINT
    line.send(b"\x42\x47")
    line.run(0.05)
    assert line.send(b"\x42") == b""


def test_examine_replies_have_the_manuals_lengths():
    line = VirtualLine(FlockDevice(birds=1))
    lengths = {0: 2, 1: 2, 2: 2, 3: 2, 4: 2, 6: 2, 7: 2, 8: 1, 10: 1, 15: 10, 16: 2,
               19: 1, 21: 1, 22: 2, 35: 1, 36: 14, 50: 5}
    for param, n in lengths.items():
        assert len(line.send(bytes([0x4F, param]))) == n, param


def test_standalone_power_on_defaults_and_point_mode():
    line = VirtualLine(FlockDevice(StaticSource([[0.3, 0.1, 0.0]], [[1, 0, 0, 0]])))
    record = line.send(b"\x42")
    assert len(record) == 12  # POSITION/ANGLES is the power-on format
    status = int.from_bytes(line.send(b"\x4F\x00"), "little")
    assert (status >> 1) & 0xF == 4 and status & 0x1000 and not status & 0x0001
    line.send(b"\x5D")
    assert len(line.send(b"\x42")) == 14
    line.send(b"\x50\x03\x01\x00")  # 72 in full scale
    x72 = line.send(b"\x42")
    line.send(b"\x50\x03\x00\x00")
    x36 = line.send(b"\x42")
    w72 = ((x72[1] << 9) | ((x72[0] & 0x7F) << 2))
    w36 = ((x36[1] << 9) | ((x36[0] & 0x7F) << 2))
    assert w36 == pytest.approx(2 * w72, abs=4)


def test_reset_needs_auto_config_again_and_commands_are_ignored_while_configuring():
    dev = FlockDevice(birds=2, autoconfig_s=0.3)
    line = VirtualLine(dev)
    assert line.send(b"\x42") == b""  # a flock is not running before auto-config
    line.send(b"\x50\x32\x02")
    assert line.send(b"\x4F\x23") == b""  # deaf while configuring (0.05 s later)
    line.run(0.3)
    assert line.send(b"\x4F\x23") == b"\x00"
    dev.reset(line.t)
    assert line.send(b"\x4F\x24")[:2] == b"\xa1\xa0"  # accessible, not running


def test_unknown_command_and_missing_unit_set_error_codes():
    line = VirtualLine(FlockDevice(birds=2, autoconfig_s=0.0))
    line.send(b"\x50\x32\x02")
    line.send(b"\x7E")
    assert line.send(b"\x4F\x0A") == b"\x06"
    line.send(b"\xF9\x5D")  # address 9 is not on the bus
    assert line.send(b"\x4F\x0A") == bytes([13])
    assert line.send(b"\x4F\x0A") == b"\x00"  # reading the code clears it


def test_commands_while_streaming_are_refused_until_point():
    line = VirtualLine(FlockDevice(birds=1))
    line.send(b"\x40")
    line.run(0.05)
    before = len(line.received)
    line.device.receive(b"\x4F\x00", line.t)
    assert line.device.error_code == 6
    line.send(b"\x42")
    line.run(0.05)
    assert len(line.received) > before


def _stream_frames_per_second(device: FlockDevice, seconds: float = 1.0) -> float:
    line = VirtualLine(device)
    if device.units > 1:
        line.send(bytes([0x50, 0x32, device.units]))
        line.run(device.autoconfig_s + 0.01)
        line.send(b"\x50\x23\x01")
    for a in range(1, device.units + 1):
        line.send(bytes([0xF0 + a, 0x5D]) if device.units > 1 else b"\x5D")
    line.send(b"\x40")
    line.run(0.2)
    start, sent0 = line.t, device.records_sent
    line.run(seconds)
    return (device.records_sent - sent0) / device.birds / (line.t - start)


def test_stream_runs_at_the_measurement_rate_when_the_line_is_fast_enough():
    rate = _stream_frames_per_second(FlockDevice(birds=1, rate_hz=103.3))
    assert rate == pytest.approx(103.3, rel=0.03)


def test_twelve_birds_pos_quat_at_115200_are_limited_to_64_frames_per_second():
    dev = FlockDevice(birds=12, autoconfig_s=0.01)
    rate = _stream_frames_per_second(dev)
    assert rate == pytest.approx(64.0, rel=0.01)
    assert rate <= 64.0 * 1.01
    assert dev.measurements > dev.records_sent / 12  # measurements were skipped


def test_measurement_rate_parameter_7_and_report_rate_divisor():
    dev = FlockDevice(birds=1)
    line = VirtualLine(dev)
    value = 50 * 256
    line.send(bytes([0x50, 0x07, value & 0xFF, value >> 8]))
    assert line.send(b"\x4F\x07") == value.to_bytes(2, "little")
    count = int.from_bytes(line.send(b"\x4F\x06"), "little")
    assert 1000 / (4 * (count * 8 / 25 / 1000) + 0.3) == pytest.approx(50, abs=0.1)
    assert _stream_frames_per_second(dev) == pytest.approx(50, rel=0.03)
    dev2 = FlockDevice(birds=1)
    VirtualLine(dev2).send(b"\x52")  # R: every other measurement
    assert _stream_frames_per_second(dev2) == pytest.approx(103.3 / 2, rel=0.04)


def test_xoff_holds_output_until_xon():
    line = VirtualLine(FlockDevice(birds=1))
    line.send(b"\x13")
    assert line.send(b"\x42") == b""
    assert len(line.send(b"\x11")) == 12


def test_group_point_record_follows_the_source_pose():
    p = np.array([[0.5, -0.2, 0.1], [0.4, 0.3, -0.2]])
    q = np.array([quat([0, 0, 1], 0.5), quat([1, 0, 0], -1.0)])
    line = VirtualLine(FlockDevice(StaticSource(p, q), ert=True, autoconfig_s=0.0))
    line.send(b"\x50\x32\x03")
    line.send(b"\x50\x23\x01")
    line.send(b"\xF2\x5D")
    line.send(b"\xF3\x5D")
    data = line.send(b"\x42")
    assert len(data) == 30 and data[14] == 2 and data[29] == 3
    raw = np.frombuffer(data, dtype=np.uint8).reshape(2, 15)[:, :14]
    words = (((raw[:, 1::2].astype(np.int32) & 0x7F) << 9)
             | ((raw[:, 0::2].astype(np.int32) & 0x7F) << 2)).astype(np.uint16).view(np.int16)
    np.testing.assert_allclose(words[:, :3] / 32768 * 144 * IN, p, atol=144 * IN * 8 / 32768)
    np.testing.assert_allclose(words[:, 3:] / 32768, q, atol=8 / 32768)


def test_simulator_entry_point_options_and_life_cycle():
    import argparse
    import os

    from mocapd.simulators.flock import FlockSimulator

    parser = argparse.ArgumentParser()
    FlockSimulator.add_arguments(parser)
    sim = FlockSimulator.from_args(parser.parse_args(["--birds", "4", "--ert", "--rate", "90"]))
    assert (sim.device.birds, sim.device.ert, sim.device.rate_hz) == (4, True, 90.0)
    sim.start()
    try:
        info = sim.connection_info()
        assert info.startswith("serial port: ") and os.path.exists(info.split(": ", 1)[1])
    finally:
        sim.stop()
