"""Xsens MTi CAN decoder: the worked example of docs/devices/xsens-can.md#xsens-worked-example,
grouping, validity, faults."""

from __future__ import annotations

import can
import numpy as np
import pytest

from mocapd.drivers.xsens.codec import (
    XsensCanDecoder,
    XsensCanLayout,
    quaternion_norm_bound,
)
from mocapd.drivers.xsens.driver import XsensCanDriver
from mocapd.simulators.source import StaticSource
from mocapd.simulators.xsens_can import MtiNode, encode_quaternion

YAW45 = (0.92388, 0.0, 0.0, 0.38268)


def msg(can_id: int, hexdata: str, extended: bool = False) -> can.Message:
    return can.Message(arbitration_id=can_id, data=bytes.fromhex(hexdata),
                       is_extended_id=extended)


def one_sensor(**kw) -> XsensCanDecoder:
    layout = XsensCanLayout(sensors=1, base_id=0, id_stride=0, id_map="xsens")
    return XsensCanDecoder("mti", layout, **kw)


def feed_all(decoder, messages, t0=1_000_000):
    frames = []
    for i, m in enumerate(messages):
        frames += decoder.feed(m, t0 + i * 1000)
    return frames


def test_worked_example_dbc_scale():
    dec = one_sensor()
    frames = feed_all(dec, [msg(0x005, "00002710"), msg(0x011, "00000003"),
                            msg(0x021, "76420000000030FC")])
    assert len(frames) == 1
    f = frames[0]
    assert f.valid.tolist() == [True]
    assert not f.has_position and np.isnan(f.position).all()
    np.testing.assert_allclose(f.orientation[0], YAW45, atol=2 * 2**-15)
    assert f.device_time == pytest.approx(0.01)
    assert f.extras["sample_time_us"].tolist() == [10000]
    assert f.received_ns == 1_000_000 + 2000
    assert f.decoded_ns >= f.received_ns or f.decoded_ns > 0
    assert dec.faults.total() == 0


def test_worked_example_32767_scale():
    dec = one_sensor(quat_scale="32767")
    frames = feed_all(dec, [msg(0x005, "00002710"), msg(0x021, "76410000000030FB")])
    np.testing.assert_allclose(frames[0].orientation[0], YAW45, atol=2 / 32767)
    # The same bytes decoded with the other divisor differ by less than the norm bound,
    # so a device using either convention is accepted by either setting.
    other = one_sensor(quat_scale="dbc")
    frames = feed_all(other, [msg(0x005, "00002710"), msg(0x021, "76410000000030FB")])
    assert frames[0].valid[0]


def test_simulator_encoder_matches_worked_examples():
    assert encode_quaternion(YAW45, "dbc").hex().upper() == "76420000000030FC"
    assert encode_quaternion(YAW45, "32767").hex().upper() == "76410000000030FB"


def test_edge_values_full_scale_and_negative_zero():
    # w = 1 cannot be encoded with 2^-15: it saturates at 0x7FFF, one step short; still
    # within the bound. -1 is exactly 0x8000.
    assert encode_quaternion((1, 0, 0, 0), "dbc").hex() == "7fff000000000000"
    assert encode_quaternion((-1, 0, 0, 0), "dbc").hex() == "8000000000000000"
    assert encode_quaternion((-0.0, -0.0, 0, 1), "32767").hex() == "0000000000007fff"
    dec = one_sensor()
    frames = feed_all(dec, [msg(0x005, "00000000"), msg(0x021, "7FFF000000000000"),
                            msg(0x005, "00002710"), msg(0x021, "8000000000000000")])
    assert [f.valid[0] for f in frames] == [True, True]
    np.testing.assert_allclose(frames[0].orientation[0], (1, 0, 0, 0))
    np.testing.assert_allclose(frames[1].orientation[0], (-1, 0, 0, 0))


def test_norm_bound_rejects_non_unit():
    assert quaternion_norm_bound(2**-15) == pytest.approx(6.1035e-5, rel=1e-3)
    dec = one_sensor()
    # w = 0x7000 alone: norm 0.875
    frames = feed_all(dec, [msg(0x005, "00000000"), msg(0x021, "7000000000000000")])
    assert frames[0].valid.tolist() == [False]
    assert dec.faults["quaternion_norm"] == 1


def test_status_word_and_error_feed_validity():
    dec = one_sensor()
    frames = feed_all(dec, [
        msg(0x005, "00000000"), msg(0x011, "00000001"), msg(0x021, "7FFF000000000000"),
        msg(0x001, "01"), msg(0x005, "00002710"), msg(0x011, "00000003"),
        msg(0x021, "7FFF000000000000"),
        msg(0x002, "05"), msg(0x005, "00004E20"), msg(0x011, "00000003"),
        msg(0x021, "7FFF000000000000"),
        # StatusWord lost: the sample is not trusted (the sensor always sends one).
        msg(0x005, "00007530"), msg(0x021, "7FFF000000000000"),
    ])
    assert [bool(f.valid[0]) for f in frames] == [False, False, True]
    assert frames[1].extras["error_code"].tolist() == [1]
    assert dec.faults["filter_invalid"] == 1
    assert dec.faults["device_error"] == 1
    assert dec.faults["device_warning"] == 1
    assert dec.faults["incomplete_sample"] == 1


def test_bad_dlc_unknown_id_and_frame_kinds_counted():
    dec = one_sensor()
    frames = feed_all(dec, [
        msg(0x005, "000000"),                 # DLC 3 for SampleTime
        msg(0x3FF, "00"),                     # not ours
        msg(0x021, "7FFF000000000000", extended=True),  # right number, wrong id format
        can.Message(arbitration_id=0x021, is_remote_frame=True, dlc=8, is_extended_id=False),
        can.Message(is_error_frame=True),
    ])
    assert frames == []
    snap = dec.faults.snapshot()
    assert snap == {"bad_dlc": 1, "unknown_id": 2, "unexpected_frame": 1, "bus_error": 1}


def test_lost_quaternion_and_lost_time_message():
    dec = one_sensor()
    frames = feed_all(dec, [
        msg(0x005, "00000000"), msg(0x006, "0000"),           # quaternion lost
        msg(0x005, "00002710"), msg(0x006, "0001"), msg(0x021, "7FFF000000000000"),
        msg(0x021, "7FFF000000000000"),                        # its time messages lost
        msg(0x005, "00007530"), msg(0x006, "0003"), msg(0x021, "7FFF000000000000"),
    ])
    assert [f.extras["group_counter"].tolist() for f in frames] == [[1], [3]]
    assert dec.faults["incomplete_sample"] == 1
    assert dec.faults["orphan_quaternion"] == 1
    assert dec.faults["sample_gap"] == 1  # counter 1 -> 3


def test_corrupted_sample_time_is_a_time_jump_and_does_not_poison_the_next():
    dec = one_sensor()
    frames = feed_all(dec, [
        msg(0x005, "00002710"), msg(0x021, "7FFF000000000000"),
        msg(0x005, "80004E20"), msg(0x021, "7FFF000000000000"),   # bit 31 flipped
        msg(0x005, "00007530"), msg(0x021, "7FFF000000000000"),
    ])
    assert [bool(f.valid[0]) for f in frames] == [True, False, True]
    assert dec.faults["time_jump"] == 1


def test_twelve_sensors_grouped_into_one_frame_per_sample():
    layout = XsensCanLayout()  # 12 sensors, base 0x100, stride 0x20, compact ids
    assert not layout.is_extended
    quats = [encode_quaternion((np.cos(a / 2), 0, 0, np.sin(a / 2))).hex()
                     for a in np.radians(15 * np.arange(12))]
    dec = XsensCanDecoder("bus", layout)
    frames = []
    t = 0
    for sample in range(3):
        for i in range(12):  # unsynchronised sensors: each has its own clock
            base = 0x100 + 0x20 * i
            us = (sample * 10000 + 777 * i).to_bytes(4, "big").hex()
            for m in (msg(base + 2, us), msg(base + 5, "00000003"), msg(base + 6, quats[i])):
                frames += dec.feed(m, t)
                t += 50_000
    assert len(frames) == 3
    assert all(f.valid.all() for f in frames)
    expected = np.radians(15 * np.arange(12))
    np.testing.assert_allclose(2 * np.arctan2(frames[2].orientation[:, 3],
                                              frames[2].orientation[:, 0]), expected, atol=1e-4)
    assert [f.sequence for f in frames] == [0, 1, 2]
    assert frames[1].extras["sample_time_us"].tolist() == [10000 + 777 * i for i in range(12)]


def test_missing_sensor_invalid_and_counted_when_the_next_sample_starts():
    layout = XsensCanLayout(sensors=3)
    dec = XsensCanDecoder("bus", layout)
    q = "7FFF000000000000"
    out = []
    t = 0
    for sample in range(2):
        for i in (0, 2):  # sensor 1 is silent
            base = 0x100 + 0x20 * i
            for m in (msg(base + 2, (sample * 10000).to_bytes(4, "big").hex()),
                      msg(base + 6, q)):
                out += dec.feed(m, t)
                t += 100_000
    assert len(out) == 1 and out[0].valid.tolist() == [True, False, True]
    assert dec.faults["missing_sensor"] == 1
    assert dec.poll(t + 20_000_000)[0].valid.tolist() == [True, False, True]  # window
    assert dec.flush() == []


def test_29_bit_ids_and_layout_validation():
    layout = XsensCanLayout(sensors=2, base_id=0x19FF0000, id_stride=0x100, id_map="xsens")
    assert layout.is_extended
    dec = XsensCanDecoder("bus", layout)
    frames = []
    for i in range(2):
        base = 0x19FF0000 + 0x100 * i
        frames += dec.feed(msg(base + 5, "00000000", True), 0)
        frames += dec.feed(msg(base + 0x21, "76420000000030FC", True), 0)
    assert len(frames) == 1 and frames[0].valid.all()
    with pytest.raises(ValueError, match="stride"):
        XsensCanLayout(sensors=12, id_stride=0x08)
    with pytest.raises(ValueError, match="11 bits"):
        XsensCanLayout(sensors=12, base_id=0x7F0, extended=False)
    with pytest.raises(ValueError):
        XsensCanDecoder("x", XsensCanLayout(), quat_scale="1/32768")


def test_jump_rejection_optional_and_counted():
    dec = one_sensor(max_angular_speed=10.0)  # rad/s
    half_turn = encode_quaternion((0, 0, 0, 1)).hex()
    frames = feed_all(dec, [
        msg(0x005, "00000000"), msg(0x021, "7FFF000000000000"),
        msg(0x005, "00002710"), msg(0x021, half_turn),          # pi rad in 10 ms
        msg(0x005, "00004E20"), msg(0x021, "7FFF000000000000"),
    ])
    assert [bool(f.valid[0]) for f in frames] == [True, False, True]
    assert dec.faults["jump"] == 1


def test_simulated_node_frames_decode_to_the_source():
    quats = np.array([[0.5, 0.5, 0.5, 0.5], [0.7071068, 0, 0.7071068, 0]])
    source = StaticSource(np.zeros((2, 3)), quats)
    nodes = [MtiNode(i, source, clock_offset_s=3.0 + i) for i in range(2)]
    dec = XsensCanDriver.decoder_for("bus", {"sensors": 2})
    frames = []
    for node in nodes:
        for f in node.sample_frames(0.0, index=0):
            frames += dec.feed(can.Message(arbitration_id=f.arbitration_id,
                                           data=f.data, is_extended_id=False), 0)
    assert len(frames) == 1
    np.testing.assert_allclose(frames[0].orientation, quats, atol=2**-15)
    assert frames[0].extras["sample_time_us"].tolist() == [3_000_000, 4_000_000]


def test_shipped_dbc_matches_the_protocols_md_table():
    import cantools

    from mocapd.drivers.xsens.codec import DBC_PATH

    db = cantools.database.load_file(str(DBC_PATH))
    # name: (id, DLC, scale of the first signal, signed), docs/devices/xsens-can.md#xsens-messages
    table = {
        "Error": (0x001, 1, 1, False), "Warning": (0x002, 1, 1, False),
        "SampleTime": (0x005, 4, 1, False), "GroupCounter": (0x006, 2, 1, False),
        "UtcTime": (0x007, 8, 1, False), "StatusWord": (0x011, 4, 1, False),
        "Quaternion": (0x021, 8, 2.0**-15, True), "EulerAngles": (0x022, 6, 2.0**-7, True),
        "RateOfTurn": (0x032, 6, 2.0**-9, True), "Acceleration": (0x034, 6, 2.0**-8, True),
        "FreeAcceleration": (0x035, 6, 2.0**-8, True),
        "MagneticField": (0x041, 6, 2.0**-10, True), "Temperature": (0x051, 2, 2.0**-8, True),
    }
    assert {m.name for m in db.messages} == set(table)
    for name, (frame_id, dlc, scale, signed) in table.items():
        m = db.get_message_by_name(name)
        assert (m.frame_id, m.length) == (frame_id, dlc), name
        assert all(s.byte_order == "big_endian" for s in m.signals), name
        assert m.signals[0].scale == scale and m.signals[0].is_signed == signed, name
        assert sum(s.length for s in m.signals) == 8 * dlc, name
    q = db.get_message_by_name("Quaternion")
    assert [s.name for s in q.signals] == ["Q1", "Q2", "Q3", "Q4"]  # w first
    assert [s.start for s in q.signals] == [7, 23, 39, 55]
