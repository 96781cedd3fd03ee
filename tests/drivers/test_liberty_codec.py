"""LIBERTY-family decoder against the worked examples of
docs/devices/liberty.md#liberty-worked-examples and edge cases."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from support.polhemus import LIBERTY_EXAMPLE_CONTINUOUS, LIBERTY_EXAMPLE_SINGLE

from mocapd.drivers.liberty.codec import LibertyDecoder, payload_length

POS_M = np.array([10.0, -2.5, 5.0]) * 0.0254


def record(station, pos, quat, *, ts=0, frame=0, preamble=b"LY", error=0, size=None,
           command=b"C") -> bytes:
    """An O*,2,7,8,9,0 record (45 bytes)."""
    payload = struct.pack("<3f4fII", *pos, *quat, ts, frame) + b" "
    size = len(payload) if size is None else size
    return preamble + struct.pack("<BcBBH", station, command, error, 0, size) + payload


def test_continuous_worked_example_byte_for_byte():
    assert len(LIBERTY_EXAMPLE_CONTINUOUS) == 48 == 8 + payload_length((8, 9, 11, 3, 7))
    dec = LibertyDecoder("lib", items="8,9,11,3,7")
    (frame,) = dec.feed(LIBERTY_EXAMPLE_CONTINUOUS, 99)
    np.testing.assert_allclose(frame.position[0], POS_M)
    np.testing.assert_array_equal(frame.orientation[0], [1, 0, 0, 0])
    assert frame.device_time == pytest.approx(123.454)
    assert frame.extras["frame_count"].tolist() == [29629]
    assert frame.extras["timestamp_ms"].tolist() == [123454]
    assert frame.extras["distortion"].tolist() == [0]
    assert frame.valid.all() and frame.received_ns == 99
    assert dec.size_semantics_seen == {"payload"} and dec.faults.total() == 0


def test_single_record_worked_example_euler():
    dec = LibertyDecoder("lib", items="2,4,1")
    (frame,) = dec.feed(LIBERTY_EXAMPLE_SINGLE, 0)
    np.testing.assert_allclose(frame.position[0], POS_M)
    np.testing.assert_allclose(frame.orientation[0], [np.sqrt(0.5), 0, 0, np.sqrt(0.5)])
    assert frame.device_time is None


def test_size_field_counting_the_whole_record_is_tolerated():
    rec = bytearray(LIBERTY_EXAMPLE_CONTINUOUS)
    rec[6:8] = struct.pack("<H", 48)
    dec = LibertyDecoder("lib", items="8,9,11,3,7")
    (frame,) = dec.feed(bytes(rec), 0)
    assert frame.valid.all() and dec.size_semantics_seen == {"record"}


def test_wrong_size_field_drops_the_record():
    q = (1, 0, 0, 0)
    good = record(1, (1, 2, 3), q)
    bad = record(1, (1, 2, 3), q, size=36)
    dec = LibertyDecoder("lib")
    frames = dec.feed(good + bad + good, 0)
    assert len(frames) == 2 and dec.faults["bad_size"] == 1 and dec.faults["lost_sync"] == 1


@pytest.mark.parametrize("model, preamble, stations", [("patriot", b"PA", 2),
                                                       ("latus", b"LU", 12)])
def test_other_models_preamble_and_station_limit(model, preamble, stations):
    q = (1, 0, 0, 0)
    stream = b"".join(record(s, (s, 0, 0), q, preamble=preamble) for s in range(1, stations + 1))
    dec = LibertyDecoder("x", model=model, stations=stations)
    (frame,) = dec.feed(stream, 0)
    assert frame.valid.all() and frame.sensor_count == stations
    with pytest.raises(ValueError):
        LibertyDecoder("x", model=model, stations=stations + 1)
    # a Liberty record is not a record of this model
    assert LibertyDecoder("x", model=model, stations=1).feed(record(1, (1, 0, 0), q), 0) == []


def test_sixteen_stations_centimetres():
    q = (0.5, 0.5, 0.5, 0.5)
    stream = b"".join(record(s, (s, -s, 0.5), q) for s in range(1, 17))
    (frame,) = LibertyDecoder("lib", stations=16, units="cm").feed(stream, 0)
    assert frame.valid.all()
    np.testing.assert_allclose(frame.position[:, 0], np.arange(1, 17) * 0.01, rtol=1e-6)


def test_frame_count_closes_frames():
    q = (1, 0, 0, 0)
    # station 2's record of frame 10 is lost: frame 11's station 2 must not join frame 10
    stream = record(1, (1, 0, 0), q, frame=10) + record(1, (1, 0, 0), q, frame=11) \
        + record(2, (2, 0, 0), q, frame=11)
    frames = LibertyDecoder("lib", stations=3).feed(stream, 0)
    assert len(frames) == 1
    assert frames[0].valid.tolist() == [True, False, False]
    (last,) = LibertyDecoder("lib", stations=3).feed(stream, 0)[:1]
    assert last.extras["frame_count"].tolist()[0] == 10


def test_ly_inside_float_data_does_not_fool_the_resync():
    # x = 129.35 in, whose little-endian bytes spell a header start: 'L' 'Y' 01 'C'
    x = struct.unpack("<f", b"LY\x01C")[0]
    tricky = record(1, (x, 2.0, 3.0), (1, 0, 0, 0))
    assert tricky[8:12] == b"LY\x01C"
    dec = LibertyDecoder("lib")
    # start mid-record (as when opening a port mid-stream), just before the embedded 'LY'
    frames = dec.feed(tricky[6:] + tricky + tricky, 0)
    assert len(frames) == 2 and all(f.valid.all() for f in frames)
    np.testing.assert_allclose(frames[0].position[0, 0], x * 0.0254)
    assert dec.records == 2


def test_error_byte_marks_the_sensor_invalid():
    rec = record(1, (1, 2, 3), (1, 0, 0, 0), error=ord("u"))
    dec = LibertyDecoder("lib")
    (frame,) = dec.feed(rec, 0)
    assert frame.valid.tolist() == [False] and dec.faults["tracker_error"] == 1
    assert frame.extras["error"].tolist() == [ord("u")]
    # a space is "no error" in some modes
    (frame,) = LibertyDecoder("lib").feed(record(1, (1, 2, 3), (1, 0, 0, 0), error=0x20), 0)
    assert frame.valid.all()


def test_bad_station_and_command_bytes():
    q = (1, 0, 0, 0)
    good = record(1, (1, 2, 3), q)
    dec = LibertyDecoder("lib", stations=2)
    frames = dec.feed(good + record(3, (1, 2, 3), q) + good + record(2, (1, 2, 3), q,
                                                                     command=b"Z") + good, 0)
    assert dec.faults["bad_header"] == 2 and dec.records == 3
    # station 2 never came: each station-1 record closes the previous frame
    assert len(frames) == 2 and len(dec.flush()) == 1


def test_byte_by_byte_equals_whole():
    q = (0.5, -0.5, 0.5, -0.5)
    stream = b"".join(record(s, (s, 2 * s, 3 * s), q, ts=5 * f, frame=f)
                      for f in range(3) for s in (1, 2))
    whole = LibertyDecoder("lib", stations=2).feed(stream, 0)
    dec = LibertyDecoder("lib", stations=2)
    pieces = [f for i in range(len(stream)) for f in dec.feed(stream[i:i + 1], i)]
    assert len(whole) == len(pieces) == 3
    for a, b in zip(whole, pieces, strict=True):
        np.testing.assert_array_equal(a.position, b.position)
        assert a.device_time == b.device_time
    assert [f.device_time for f in pieces] == [0.0, 0.005, 0.01]


def test_quaternion_norm_check():
    dec = LibertyDecoder("lib")
    (frame,) = dec.feed(record(1, (1, 2, 3), (1.0, 0.02, 0, 0)), 0)
    assert frame.valid.tolist() == [False] and dec.faults["quaternion_norm"] == 1


def test_unsupported_item_lists():
    with pytest.raises(ValueError, match="unsupported"):
        LibertyDecoder("lib", items="2,6,0")
    with pytest.raises(ValueError, match="position"):
        LibertyDecoder("lib", items="2,3,7")
    with pytest.raises(ValueError, match="quaternion"):
        LibertyDecoder("lib", items="2,4,5")


def test_a_position_word_with_shifted_bytes_is_refused():
    """A byte dropped in one position word and one inserted in the next keep the record's
    length; the first word then takes its exponent from a neighbouring byte and is
    typically far below anything a tracker resolves (seen: -1.46e-35 in). Refused as
    out_of_range; an exact zero (a sensor on the transmitter's axis plane) is kept."""
    q = (1.0, 0.0, 0.0, 0.0)
    dec = LibertyDecoder("lib")
    frames = dec.feed(record(1, (34.1, -1.46e-35, 40.9), q, frame=1)
                      + record(1, (34.1, 0.0, 40.9), q, frame=2)
                      + record(1, (34.1, 0.8, 40.9), q, frame=3), 1)
    assert [bool(f.valid[0]) for f in frames[:2]] == [False, True]
    assert dec.faults["out_of_range"] == 1
