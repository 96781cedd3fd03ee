"""The simulated LIBERTY family: its own encoder against the worked examples of
docs/devices/liberty.md#liberty-worked-examples, commands, timing.

No driver decoder here: bytes are compared with the literal vectors and the unpacked
header fields with the layout of docs/devices/liberty.md#liberty-record-header.
"""

from __future__ import annotations

import struct

import numpy as np
import pytest
from support.polhemus import LIBERTY_EXAMPLE_CONTINUOUS, LIBERTY_EXAMPLE_SINGLE

from mocapd.simulators.liberty import LibertyDevice, LibertySimulator
from mocapd.simulators.source import StaticSource

POS_IN = np.array([10.0, -2.5, 5.0])


def test_encoder_continuous_worked_example():
    values = dict(position=POS_IN, quaternion=np.array([1.0, 0, 0, 0]), timestamp=123454,
                  frame_count=29629)
    assert LibertyDevice.encode_record(b"LY", 1, ord("C"), values, (8, 9, 11, 3, 7)) \
        == LIBERTY_EXAMPLE_CONTINUOUS


def test_encoder_single_record_worked_example():
    values = dict(position=POS_IN, quaternion=np.array([np.sqrt(0.5), 0, 0, np.sqrt(0.5)]),
                  timestamp=0, frame_count=0)
    assert LibertyDevice.encode_record(b"LY", 1, ord("P"), values, (2, 4, 1)) \
        == LIBERTY_EXAMPLE_SINGLE


def device(stations=2, **kw) -> LibertyDevice:
    pos = np.array([POS_IN * 0.0254 * (s + 1) for s in range(stations)])
    quat = np.tile([1.0, 0, 0, 0], (stations, 1))
    return LibertyDevice(StaticSource(pos, quat), stations=stations, **kw)


def records(data: bytes, size: int) -> list[tuple]:
    assert len(data) % size == 0
    return [struct.unpack_from("<2sBBBBH", data, i) for i in range(0, len(data), size)]


def test_power_up_is_ascii_then_binary_single_frame_after_f1():
    dev = device()
    dev.receive(b"P", 0.0)
    ascii_frame = dev.transmit(0.0, 0)
    assert ascii_frame.count(b"\r\n") == 2 and not ascii_frame.startswith(b"LY")
    dev.receive(b"O*,2,7,8,9,0\rF1\rP", 0.1)
    out = dev.transmit(0.1, 0)
    assert [(r[0], r[1], r[2], r[5]) for r in records(out, 45)] == [(b"LY", 1, ord("P"), 37),
                                                                   (b"LY", 2, ord("P"), 37)]


@pytest.mark.parametrize("model, preamble", [("patriot", b"PA"), ("latus", b"LU")])
def test_model_preambles(model, preamble):
    dev = device(stations=2, model=model)
    dev.receive(b"f1\rp", 0.0)  # lower case works too
    assert dev.transmit(0.0, 0)[:2] == preamble


def test_units_command_switches_to_centimetres():
    dev = device(stations=1)
    dev.receive(b"F1\rO*,2,7,0\rU1\rP", 0.0)
    out = dev.transmit(0.0, 0)
    np.testing.assert_allclose(struct.unpack_from("<3f", out, 8), POS_IN * 2.54, rtol=1e-6)


def test_continuous_rate_frame_count_and_timestamp():
    dev = device(stations=1, rate_hz=240.0)
    dev.receive(b"F1\rO*,2,7,8,9,0\rQ0\rC\r", 0.0)
    t, out = 0.0, []
    while t < 0.5:
        t = dev.next_deadline(t)
        chunk = dev.transmit(t, 0)
        out += [struct.unpack_from("<II", chunk, 8 + 28) for _ in range(len(chunk) // 45)]
    assert 118 <= len(out) <= 121  # 240 Hz for half a second
    timestamps, counts = zip(*out, strict=True)
    assert list(counts) == list(range(counts[0], counts[0] + len(counts)))
    assert timestamps[-1] - timestamps[0] == pytest.approx(len(out) * 1000 / 240, abs=6)


def test_slow_uart_skips_frames_but_the_frame_count_runs_on():
    dev = device(stations=2)
    dev.receive(b"F1\rO*,2,7,8,9,0\rC\r", 0.0)
    t = dev.next_deadline(0.0)
    first = dev.transmit(t, 0)
    t = dev.next_deadline(t)
    assert dev.transmit(t, tx_backlog=50) == b""
    t = dev.next_deadline(t)
    third = dev.transmit(t, 0)
    f1 = struct.unpack_from("<I", first, 8 + 32)[0]
    f3 = struct.unpack_from("<I", third, 8 + 32)[0]
    assert f3 - f1 == 2 and dev.frames_skipped == 1


def test_after_a_stall_of_the_server_the_frame_count_still_follows_the_timestamp():
    # A server thread away for seconds replays no backlog; the tracker measured on, so
    # the next frame's count and timestamp agree as the frames before did (240 Hz, ms).
    dev = device(stations=1, rate_hz=240.0)
    dev.receive(b"F1\rO*,2,7,8,9,0\rQ0\rC\r", 0.0)
    t = dev.next_deadline(0.0)
    before = struct.unpack_from("<II", dev.transmit(t, 0), 8 + 28)
    after_chunk = dev.transmit(t + 3.0, 0)
    assert len(after_chunk) == 45  # one frame, not the three seconds' backlog
    after = struct.unpack_from("<II", after_chunk, 8 + 28)
    assert after[1] - before[1] == pytest.approx((after[0] - before[0]) * 240 / 1000, abs=1.3)
    assert after[1] - before[1] >= 719 and dev.frames_missed >= 718 and dev.frames_skipped == 0


def test_p_stops_continuous_output():
    dev = device()
    dev.receive(b"F1\rC\r", 0.0)
    assert dev.continuous
    dev.receive(b"P", 0.1)
    assert not dev.continuous and dev.next_deadline(0.1) is None


def test_whoami_reply_and_length():
    dev = device()
    dev.receive(b"\x16\r", 0.0)
    reply = dev.transmit(0.0, 0)
    assert reply[:1] == b"0" and len(reply) == 195 and reply.endswith(b"\r\n")
    latus = device(model="latus")
    latus.receive(b"\x16\r", 0.0)
    assert len(latus.transmit(0.0, 0)) == 288


def test_ctrl_y_resets_after_its_delay():
    dev = device(reset_delay_s=0.5)
    dev.receive(b"F1\rU1\r\x19\r", 0.0)
    dev.receive(b"\x16\r", 0.2)  # ignored while re-initialising
    assert dev.transmit(0.2, 0) == b""
    dev.receive(b"P", 0.6)
    out = dev.transmit(0.6, 0)
    assert not out.startswith(b"LY") and not dev.metric  # ASCII and inches again


def test_invalid_command_gets_an_error_header_in_binary_mode():
    dev = device()
    dev.receive(b"F1\rZ9\rO*,2,6\r", 0.0)
    out = dev.transmit(0.0, 0)
    assert records(out, 8) == [(b"LY", 0, ord("Z"), 1, 0, 0), (b"LY", 0, ord("O"), 3, 0, 0)]
    assert dev.errors_sent == 2


def test_simulator_arguments():
    import argparse

    parser = argparse.ArgumentParser()
    LibertySimulator.add_arguments(parser)
    sim = LibertySimulator.from_args(parser.parse_args(
        ["--stations", "12", "--model", "latus", "--rate-hz", "120"]))
    assert sim.device.plugged == 12 and sim.device.preamble == b"LU"
    assert sim.device.rate_hz == 120.0
    assert sim._faults is None
    faulty = LibertySimulator.from_args(parser.parse_args(["--flip-rate", "0.01"]))
    assert faulty._faults is not None and faulty._faults.flip_rate == 0.01
    with pytest.raises(ValueError):
        LibertyDevice(stations=3, model="patriot")
