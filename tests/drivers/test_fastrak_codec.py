"""FASTRAK decoder against the worked examples of
docs/devices/fastrak.md#fastrak-worked-examples and edge values."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from support.polhemus import FASTRAK_ASCII_EXAMPLE, FASTRAK_BINARY_EXAMPLE

from mocapd.drivers.fastrak.codec import FastrakDecoder, record_length
from mocapd.drivers.polhemus_items import FASTRAK_ITEMS, euler_deg_to_quat, parse_item_list


def binary_record(station: int, pos, quat, status: bytes = b" ") -> bytes:
    return b"0" + str(station).encode() + status + struct.pack("<7f", *pos, *quat) + b" "


def test_binary_worked_example_byte_for_byte():
    assert len(FASTRAK_BINARY_EXAMPLE) == 32 == record_length((2, 11, 0), True)
    dec = FastrakDecoder("ft", stations=1)
    (frame,) = dec.feed(FASTRAK_BINARY_EXAMPLE, 1234)
    np.testing.assert_allclose(frame.position[0], np.array([10.5, -3.25, 7.0]) * 0.0254)
    np.testing.assert_array_equal(frame.orientation[0], [1.0, 0.0, 0.0, 0.0])
    assert frame.valid.tolist() == [True]
    assert frame.received_ns == 1234 and frame.decoded_ns > 0
    assert frame.device == "ft" and frame.device_time is None
    assert dec.faults.total() == 0


def test_ascii_worked_example_byte_for_byte():
    assert len(FASTRAK_ASCII_EXAMPLE) == 47 == record_length((2, 4, 1), False)
    dec = FastrakDecoder("ft", stations=1, items="2,4,1", binary=False)
    (frame,) = dec.feed(FASTRAK_ASCII_EXAMPLE, 5)
    np.testing.assert_allclose(frame.position[0], np.array([10.5, -3.25, 7.0]) * 0.0254)
    # az = 90 degrees about Z
    np.testing.assert_allclose(frame.orientation[0], [np.sqrt(0.5), 0, 0, np.sqrt(0.5)])
    assert frame.valid.all() and dec.faults.total() == 0


def test_binary_euler_list():
    rec = b"01 " + struct.pack("<6f", 10.5, -3.25, 7.0, 90.0, 0.0, 0.0) + b" "
    dec = FastrakDecoder("ft", stations=1, items="2,4,0")
    assert dec.length == len(rec) == 28
    (frame,) = dec.feed(rec, 0)
    np.testing.assert_allclose(frame.orientation[0], [np.sqrt(0.5), 0, 0, np.sqrt(0.5)])
    bad = b"01 " + struct.pack("<6f", 10.5, -3.25, 7.0, 90.0, 95.0, 0.0) + b" "  # el > 90
    (frame,) = dec.feed(bad, 1)
    assert not frame.valid[0] and dec.faults["out_of_range"] == 1


def test_centimetres():
    dec = FastrakDecoder("ft", stations=1, units="cm")
    (frame,) = dec.feed(FASTRAK_BINARY_EXAMPLE, 0)
    np.testing.assert_allclose(frame.position[0], [0.105, -0.0325, 0.07])


def test_byte_by_byte_feed_gives_the_same_frames():
    stream = b"".join(binary_record(s, (s, -s, 2.0 * s), (0.5, 0.5, 0.5, 0.5))
                      for _ in range(3) for s in (1, 2, 3, 4))
    whole = FastrakDecoder("ft", stations=4).feed(stream, 1)
    dec = FastrakDecoder("ft", stations=4)
    pieces = [f for i in range(len(stream)) for f in dec.feed(stream[i:i + 1], i)]
    assert len(whole) == len(pieces) == 3
    for a, b in zip(whole, pieces, strict=True):
        np.testing.assert_array_equal(a.position, b.position)
        np.testing.assert_array_equal(a.orientation, b.orientation)
    # the frame is complete when station 4's last byte arrived
    assert pieces[0].received_ns == 4 * 32 - 1
    assert [f.sequence for f in pieces] == [0, 1, 2]


def test_missing_station_closes_the_frame_with_it_invalid():
    q = (1.0, 0.0, 0.0, 0.0)
    stream = (binary_record(1, (1, 1, 1), q) + binary_record(2, (2, 2, 2), q)
              + binary_record(4, (4, 4, 4), q) + binary_record(1, (1, 1, 1), q))
    frames = FastrakDecoder("ft", stations=4).feed(stream, 0)
    assert len(frames) == 1
    assert frames[0].valid.tolist() == [True, True, False, True]
    assert np.isnan(frames[0].position[2]).all()
    np.testing.assert_array_equal(frames[0].orientation[2], [1, 0, 0, 0])


def test_edge_values_full_scale_and_negative_zero_ascii():
    rec = (b"01 " + b" 999.99" + b"-999.99" + b"  -0.00" + b" 180.00" + b" -90.00"
           + b"-180.00" + b"\r\n")
    dec = FastrakDecoder("ft", stations=1, items="2,4,1", binary=False, max_range_m=30.0)
    (frame,) = dec.feed(rec, 0)
    np.testing.assert_allclose(frame.position[0], [999.99 * 0.0254, -999.99 * 0.0254, 0.0])
    assert frame.valid.all()
    np.testing.assert_allclose(frame.orientation[0], euler_deg_to_quat(np.array([180, -90, -180])))


def test_negative_zero_and_exact_unit_quaternion_binary():
    rec = binary_record(1, (-0.0, -0.0, -0.0), (-1.0, 0.0, -0.0, 0.0))
    (frame,) = FastrakDecoder("ft", stations=1).feed(rec, 0)
    assert frame.valid.all()
    np.testing.assert_array_equal(frame.position[0], [0, 0, 0])
    np.testing.assert_array_equal(np.abs(frame.orientation[0]), [1, 0, 0, 0])


def test_ascii_quaternion_list_and_its_rounding_tolerance():
    # q = (0.5, 0.5, 0.5, 0.5) rounded to 4 decimals is exact; (0.7071, 0, 0, 0.7071) has
    # |q| - 1 = -1.3e-5, within the 4-decimal bound
    rec = b"01 " + b"   1.00   2.00   3.00" + b" 0.7071 0.0000 0.0000 0.7071" + b" "
    dec = FastrakDecoder("ft", stations=1, items="2,11,0", binary=False)
    assert dec.length == len(rec)
    (frame,) = dec.feed(rec, 0)
    assert frame.valid.all()
    np.testing.assert_allclose(frame.orientation[0], [np.sqrt(0.5), 0, 0, np.sqrt(0.5)],
                               atol=1e-4)


def test_euler_convention_matches_direction_cosines():
    # FT-man: X direction cosines = (cos az cos el, sin az cos el, -sin el)
    az, el, roll = 30.0, 20.0, 10.0
    q = euler_deg_to_quat(np.array([az, el, roll]))
    w, x, y, z = q
    x_axis = np.array([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)])
    a, e = np.radians(az), np.radians(el)
    np.testing.assert_allclose(x_axis, [np.cos(a) * np.cos(e), np.sin(a) * np.cos(e),
                                        -np.sin(e)], atol=1e-12)


def test_status_letter_marks_the_sensor_invalid_and_counts():
    rec = binary_record(1, (1, 2, 3), (1, 0, 0, 0), status=b"x")
    dec = FastrakDecoder("ft", stations=1)
    (frame,) = dec.feed(rec, 0)
    assert frame.valid.tolist() == [False]
    assert frame.extras["status"].tolist() == [ord("x")]
    assert dec.faults["tracker_error"] == 1
    dec = FastrakDecoder("ft", stations=1, accept_status_errors=True)
    (frame,) = dec.feed(rec, 0)
    assert frame.valid.tolist() == [True]


def test_flipped_exponent_bit_is_caught_by_the_norm_check():
    rec = bytearray(binary_record(1, (1, 2, 3), (1, 0, 0, 0)))
    rec[3 + 12 + 3] ^= 0x01  # w: 0x3F800000 (1.0) -> 0x3E800000 (0.25)
    dec = FastrakDecoder("ft", stations=1)
    (frame,) = dec.feed(bytes(rec), 0)
    assert frame.valid.tolist() == [False]
    assert dec.faults["quaternion_norm"] == 1
    assert np.isnan(frame.position).all()


def test_sign_bit_flip_keeps_the_norm_but_not_the_turn_rate():
    s = np.sqrt(0.5)
    good = binary_record(1, (1, 2, 3), (s, 0.0, s, 0.0))
    flipped = bytearray(good)
    flipped[3 + 12 + 8 + 3] ^= 0x80  # sign of y: a 180-degree different rotation, same norm
    plain = FastrakDecoder("ft", stations=1)
    assert plain.feed(good + bytes(flipped), 0)[1].valid.all()  # invisible to the norm
    dec = FastrakDecoder("ft", stations=1, max_turn_rate_rad_s=30.0)
    frames = dec.feed(good, 0) + dec.feed(bytes(flipped), 8_000_000) + dec.feed(good, 16_000_000)
    assert [f.valid[0] for f in frames] == [True, False, True]
    assert dec.faults["jump"] == 1


def test_out_of_range_position_and_jump():
    dec = FastrakDecoder("ft", stations=1, max_range_m=2.0, max_speed_m_s=10.0)
    q = (1, 0, 0, 0)
    far = dec.feed(binary_record(1, (200.0, 0, 0), q), 0)  # 5.08 m
    assert far[0].valid.tolist() == [False] and dec.faults["out_of_range"] == 1
    ok = dec.feed(binary_record(1, (10.0, 0, 0), q), 1_000_000_000)
    assert ok[0].valid.all()
    # 1 m in 1/30 s (the frame period floor) is 30 m/s: rejected, three times re-anchors
    t = 1_000_000_000
    results = []
    for _ in range(3):
        t += 1_000_000
        results.append(dec.feed(binary_record(1, (10.0 + 39.37, 0, 0), q), t)[0].valid[0])
    assert results == [False, False, True]
    assert dec.faults["jump"] == 2


def test_list_without_end_item_waits_for_the_next_record_start():
    dec = FastrakDecoder("ft", stations=1, items="2,11")
    rec = binary_record(1, (1, 2, 3), (1, 0, 0, 0))[:-1]
    assert dec.feed(rec, 0) == []
    frames = dec.feed(b"0", 1)
    assert len(frames) == 1 and frames[0].valid.all()


def test_garbage_between_records_is_counted_once_and_skipped():
    q = (1, 0, 0, 0)
    good = binary_record(1, (1, 2, 3), q)
    dec = FastrakDecoder("ft", stations=1)
    frames = dec.feed(good + b"\x30\x39junk" + good + good, 0)
    assert len(frames) == 3 and all(f.valid.all() for f in frames)
    assert dec.faults["lost_sync"] == 1
    assert dec.faults["bad_header"] == 1
    assert dec.bytes_discarded == 6


def test_leading_partial_record_is_not_a_fault():
    good = binary_record(1, (1, 2, 3), (1, 0, 0, 0))
    dec = FastrakDecoder("ft", stations=1)
    frames = dec.feed(good[10:] + good, 0)
    assert len(frames) == 1
    assert dec.faults.total() == 0 and dec.bytes_discarded == 22


@pytest.mark.parametrize("items, message", [
    ("2,3,0", "unsupported"),
    ("11,0", "position"),
    ("2,0", "orientation"),
    ("2,x", "integers"),
])
def test_bad_output_lists_are_refused(items, message):
    with pytest.raises(ValueError, match=message):
        parse_item_list(items, FASTRAK_ITEMS)


def test_bad_decoder_settings_are_refused():
    with pytest.raises(ValueError):
        FastrakDecoder("ft", stations=5)
    with pytest.raises(ValueError):
        FastrakDecoder("ft", units="mm")


def test_a_station_out_of_turn_is_refused_and_its_neighbours_kept():
    """A flipped station byte ('1' -> '3') makes a well-formed record of the wrong sensor:
    it follows neither the record before it nor precedes the one after it, so it is
    refused; the records around it, and the next frame, are published."""
    q = (0.5, 0.5, 0.5, 0.5)
    frame = [binary_record(s, (s, 0.0, 0.0), q) for s in (1, 2, 3, 4)]
    flipped = bytearray(frame[0])
    flipped[1] = ord("3")
    stream = b"".join(frame) + bytes(flipped) + b"".join(frame[1:]) + b"".join(frame)
    dec = FastrakDecoder("ft", stations=4)
    frames = dec.feed(stream, 1) + dec.flush()
    assert dec.faults["bad_header"] == 1
    assert dec.records == 11
    # station 3 never shows station 1's x (1 in): the refused record was not published
    for f in frames:
        if f.valid[2]:
            assert f.position[2, 0] == pytest.approx(3 * 0.0254)
    assert sum(int(f.valid.sum()) for f in frames) == 11


def test_a_skipped_station_waits_for_the_next_record_then_passes():
    """A record that does not follow the one before it (the device skipped a station) is
    published once the record after it shows it came in turn."""
    q = (0.5, 0.5, 0.5, 0.5)
    one, two, four = (binary_record(s, (s, 0.0, 0.0), q) for s in (1, 2, 4))
    dec = FastrakDecoder("ft", stations=4)
    dec.feed(one + two, 1)
    assert dec.records == 2
    dec.feed(four, 2)
    assert dec.records == 2                    # waits: 4 does not follow 2
    dec.feed(one[:2], 3)
    assert dec.records == 3 and not dec.faults["bad_header"]
