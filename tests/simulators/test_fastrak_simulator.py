"""The simulated FASTRAK: its own encoder against the worked examples of
docs/devices/fastrak.md#fastrak-worked-examples, commands, timing.

These tests never use the driver's decoder: the simulator's bytes are compared with
the literal vectors, and its state with what the manual says.
"""

from __future__ import annotations

import struct

import numpy as np
from support.polhemus import FASTRAK_ASCII_EXAMPLE, FASTRAK_BINARY_EXAMPLE

from mocapd.simulators.fastrak import FastrakDevice, quat_to_polhemus_euler_deg
from mocapd.simulators.source import StaticSource

POS_IN = np.array([10.5, -3.25, 7.0])


def test_encoder_binary_worked_example():
    rec = FastrakDevice.encode_record(1, b" ", POS_IN, np.array([1.0, 0, 0, 0]), (2, 11, 0),
                                      True)
    assert rec == FASTRAK_BINARY_EXAMPLE


def test_encoder_ascii_worked_example():
    q = np.array([np.sqrt(0.5), 0, 0, np.sqrt(0.5)])  # az = 90
    rec = FastrakDevice.encode_record(1, b" ", POS_IN, q, (2, 4, 1), False)
    assert rec == FASTRAK_ASCII_EXAMPLE


def test_encoder_ascii_clamps_full_scale_and_never_prints_negative_zero():
    rec = FastrakDevice.encode_record(2, b" ", np.array([1500.0, -1500.0, -0.0001]),
                                      np.array([1.0, 0, 0, 0]), (2, 11, 0), False)
    assert rec == b"02 " + b" 999.99-999.99   0.00" + b" 1.0000 0.0000 0.0000 0.0000" + b" "


def test_euler_of_known_rotations():
    s = np.sqrt(0.5)
    cases = {(s, 0, 0, s): (90, 0, 0), (s, 0, s, 0): (0, 90, 0), (s, s, 0, 0): (0, 0, 90),
             (1, 0, 0, 0): (0, 0, 0)}
    for q, euler in cases.items():
        np.testing.assert_allclose(quat_to_polhemus_euler_deg(np.array(q)), euler, atol=1e-9)


def one_sensor_device(**kw) -> FastrakDevice:
    src = StaticSource(np.array([[10.5 * 0.0254, -3.25 * 0.0254, 7.0 * 0.0254]]),
                       np.array([[1.0, 0, 0, 0]]))
    return FastrakDevice(src, stations=1, **kw)


def test_point_record_follows_format_units_and_output_list():
    dev = one_sensor_device()
    dev.receive(b"P", 0.0)
    out = dev.transmit(0.0, 0)
    assert len(out) == 47 and out.startswith(b"01 ") and out.endswith(b"\r\n")  # power-up
    dev.receive(b"O1,2,11,0\rf", 0.1)
    dev.receive(b"P", 0.2)
    assert dev.transmit(0.2, 0) == FASTRAK_BINARY_EXAMPLE
    dev.receive(b"uP", 0.3)
    out = dev.transmit(0.3, 0)
    np.testing.assert_allclose(struct.unpack("<3f", out[3:15]), POS_IN * 2.54, rtol=1e-6)


def test_status_record_is_55_bytes_and_flags_follow_state():
    dev = one_sensor_device()
    dev.receive(b"S", 0.0)
    status = dev.transmit(0.0, 0)
    assert len(status) == 55 and status[:3] == b"21S" and status.endswith(b"\r\n")
    assert int(status[3:6], 16) & 0xF == 0x4  # ASCII, inches, compensation, not continuous
    dev.receive(b"fuC", 0.1)
    dev.receive(b"S", 0.1)
    status = dev.transmit(0.1, 0)
    assert int(status[3:6], 16) & 0xF == 0xF


def test_continuous_round_robin_gives_each_station_a_quarter_of_120_hz():
    dev = FastrakDevice(stations=4, cycle_hz=120.0)
    dev.receive(b"fO1,2,11,0\rO2,2,11,0\rO3,2,11,0\rO4,2,11,0\rC", 0.0)
    stations = []
    t = 0.0
    while t < 1.0:
        deadline = dev.next_deadline(t)
        assert deadline is not None and deadline > t - 1e-12
        t = deadline
        out = dev.transmit(t, 0)
        stations += [out[i + 1] - 0x30 for i in range(0, len(out), 32)]
    counts = np.bincount(stations, minlength=5)[1:]
    assert counts.sum() in (119, 120, 121)
    assert counts.min() >= 29 and counts.max() <= 31
    assert stations[:8] == [1, 2, 3, 4, 1, 2, 3, 4]


def test_a_busy_uart_skips_measurements():
    dev = one_sensor_device()
    dev.receive(b"fO1,2,11,0\rC", 0.0)
    t = dev.next_deadline(0.0)
    assert len(dev.transmit(t, 0)) == 32
    t = dev.next_deadline(t)
    assert dev.transmit(t, tx_backlog=10) == b""
    assert dev.cycles_skipped == 1
    t = dev.next_deadline(t)
    assert len(dev.transmit(t, 0)) == 32


def test_stop_continuous_and_ctrl_y_reset():
    dev = one_sensor_device(reset_delay_s=0.5)
    dev.receive(b"fC", 0.0)
    assert dev.continuous
    dev.receive(b"c", 0.05)
    assert not dev.continuous and dev.next_deadline(0.05) is None
    dev.receive(b"O1,2,11,0\r\x19", 0.1)
    dev.receive(b"S", 0.3)  # still re-initialising: ignored
    assert dev.transmit(0.3, 0) == b""
    dev.receive(b"S", 0.7)
    status = dev.transmit(0.7, 0)
    assert len(status) == 55 and int(status[3:6], 16) & 0x1 == 0  # back to ASCII
    assert dev.output_lists[1] == (2, 4, 1)


def test_station_off_and_parameter_commands():
    dev = FastrakDevice(stations=2)
    dev.receive(b"l2,0\rH1,0,0,1\rx0.2,0.2,0.8,0.8\rP", 0.0)
    out = dev.transmit(0.0, 0)
    assert len(out) == 47 and out[1:2] == b"1"
    assert dev.hemispheres[1] == (0.0, 0.0, 1.0)
    assert dev.filters["x"] == b"0.2,0.2,0.8,0.8"
    dev.receive(b"O1,2,99\r", 0.1)  # unknown item: refused, list unchanged
    assert dev.output_lists[1] == (2, 4, 1) and dev.unknown_commands == 1


def test_simulator_arguments():
    import argparse

    from mocapd.simulators.fastrak import FastrakSimulator

    parser = argparse.ArgumentParser()
    FastrakSimulator.add_arguments(parser)
    sim = FastrakSimulator.from_args(parser.parse_args(["--stations", "3", "--baud", "9600",
                                                        "--drop-rate", "0.001"]))
    assert sim.device.plugged == 3 and sim.device.baudrate == 9600
    assert sim._faults is not None and sim._faults.drop_rate == 0.001
