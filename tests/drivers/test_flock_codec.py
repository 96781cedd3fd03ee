"""Flock of Birds decoder against the worked examples of
docs/devices/flock.md#flock-worked-examples, edge values and faults."""

from __future__ import annotations

import numpy as np
import pytest

from mocapd.drivers.flock.codec import (
    QUATERNION_NORM_TOLERANCE,
    FlockDecoder,
    angles_to_quat,
)
from mocapd.drivers.flock.commands import FORMATS, measurement_rate_hz, receiver_addresses
from mocapd.drivers.flock.words import pack_words, phasing_ok, unpack_words
from mocapd.rotations import axis_angle_to_matrix, quat_to_matrix

IN = 0.0254
EXAMPLE_1 = bytes.fromhex("AA 15 39 74 00 24 20 2D 00 00 20 2D 00 00 02")
EXAMPLE_2 = bytes.fromhex("80 00 00 00 00 60 00 20 00 70 7F 3F")


def rz(a):
    return axis_angle_to_matrix(np.array([0.0, 0, 1]), np.array(a))


def ry(a):
    return axis_angle_to_matrix(np.array([0.0, 1, 0]), np.array(a))


def rx(a):
    return axis_angle_to_matrix(np.array([1.0, 0, 0]), np.array(a))


def test_edge_words_of_section_1_11():
    raw = np.frombuffer(bytes.fromhex("80 40 FF 7F 80 00"), dtype=np.uint8)
    assert unpack_words(raw).tolist() == [-32768, -4, 0]


def test_pack_is_the_inverse_of_unpack_on_transmittable_words():
    words = np.arange(-32768, 32768, 4, dtype=np.int32).astype(np.int16).reshape(-1, 8)
    packed = pack_words(words)
    assert np.array_equal(unpack_words(packed), words)
    assert phasing_ok(packed).all()
    assert pack_words(np.array([0x2AA8, -5916], dtype=np.int16)).tobytes() == \
        bytes.fromhex("AA 15 39 74")


def test_worked_example_1_pos_quat_group_address_2():
    decoder = FlockDecoder(addresses=[2], record_format="pos-quat")
    frames = decoder.feed(EXAMPLE_1, 123)
    assert len(frames) == 1
    f = frames[0]
    np.testing.assert_allclose(f.position[0] / IN,
                               [0x2AA8 / 32768 * 36, (0xE8E4 - 65536) / 32768 * 36, 20.25])
    np.testing.assert_allclose(f.position[0] / IN, [11.997, -6.4995, 20.25], atol=5e-4)
    np.testing.assert_allclose(f.orientation[0], [2**-0.5, 0, 2**-0.5, 0], atol=1e-12)
    assert f.valid.tolist() == [True]
    assert f.received_ns == 123 and f.decoded_ns >= 0
    assert decoder.faults.snapshot() == {}


def test_worked_example_2_pos_angles_standalone():
    decoder = FlockDecoder(record_format="pos-angles")
    assert decoder.feed(EXAMPLE_2, 1) == []  # held until the next byte confirms the end
    frames = decoder.feed(b"\x80", 2)
    assert len(frames) == 1
    f = frames[0]
    assert f.received_ns == 1  # when its own last byte came, not the confirming one
    np.testing.assert_allclose(f.position[0] / IN, [0, 0, -18.0])
    roll = 0x7FFC / 32768 * np.pi
    assert np.degrees(roll) == pytest.approx(179.978, abs=1e-3)
    expected = rz(np.pi / 2) @ ry(-np.pi / 4) @ rx(roll)
    np.testing.assert_allclose(quat_to_matrix(f.orientation[0]), expected, atol=1e-12)
    assert decoder.buffered == 1


def test_full_scale_positions_for_36_72_144_inches():
    record = pack_words(np.array([[-32768, 32764, 0]], dtype=np.int16))[0].tobytes()
    for scale in (36, 72, 144):
        d = FlockDecoder(record_format="position", scale_in=scale, confirm_tail=False)
        (f,) = d.feed(record, 0)
        np.testing.assert_allclose(f.position[0] / IN, [-scale, scale * 32764 / 32768, 0])
        assert f.has_position


def test_w_equal_one_is_sent_as_7ffc_and_accepted():
    # q = (1, 0, 0, 0) cannot be encoded: the device sends 0x7FFC (0.99988).
    record = pack_words(np.array([[0x7FFC, 0, 0, 0]], dtype=np.int16))[0].tobytes()
    assert record == bytes.fromhex("FF 3F 00 00 00 00 00 00")
    d = FlockDecoder(record_format="quaternion", confirm_tail=False)
    (f,) = d.feed(record, 0)
    assert f.valid[0]
    np.testing.assert_allclose(f.orientation[0], [1, 0, 0, 0])
    assert not f.has_position and np.isnan(f.position).all()


def test_smallest_negative_word_is_minus_one_step_not_zero():
    record = bytes.fromhex("FF 7F 00 00 00 00")  # X = -4 counts, Y = Z = 0
    d = FlockDecoder(record_format="position", confirm_tail=False)
    (f,) = d.feed(record, 0)
    assert f.position[0, 0] / IN == pytest.approx(-4 / 32768 * 36)
    assert f.position[0, 1] == 0.0 and not np.signbit(f.position[0, 1])


def _words_for(rot: np.ndarray) -> dict[str, np.ndarray]:
    """Words of each orientation format for rotation ``rot`` (sensor -> transmitter)."""
    def w(v):
        return (np.trunc(np.clip(np.asarray(v) * 32768, -32768, 32767)) // 4 * 4).astype(
            np.int16)
    from mocapd.rotations import matrix_to_quat
    q = matrix_to_quat(rot)
    elevation = np.arcsin(-rot[2, 0])
    azimuth = np.arctan2(rot[1, 0], rot[0, 0])
    roll = np.arctan2(rot[2, 1], rot[2, 2])
    return {
        "quaternion": w(q),
        "matrix": w(rot.reshape(9)),  # M^T column by column = rot row by row
        "angles": w(np.array([azimuth, elevation, roll]) / np.pi),
    }


@pytest.mark.parametrize("seed", range(5))
def test_all_orientation_formats_agree_with_the_manuals_matrix(seed):
    rng = np.random.default_rng(seed)
    a, e, r = rng.uniform(-np.pi, np.pi), rng.uniform(-1.2, 1.2), rng.uniform(-np.pi, np.pi)
    rot = rz(a) @ ry(e) @ rx(r)
    words = _words_for(rot)
    for kind, fmt_name in (("quaternion", "quaternion"), ("matrix", "matrix"),
                           ("angles", "angles")):
        d = FlockDecoder(record_format=fmt_name, confirm_tail=False)
        (f,) = d.feed(pack_words(words[kind][None])[0].tobytes(), 0)
        assert f.valid[0], (kind, d.faults.snapshot())
        np.testing.assert_allclose(quat_to_matrix(f.orientation[0]), rot, atol=2e-3)


def test_angles_to_quat_is_z_then_y_then_x():
    zyx = np.array([[0.3, -0.4, 1.1]])
    np.testing.assert_allclose(quat_to_matrix(angles_to_quat(zyx))[0],
                               rz(0.3) @ ry(-0.4) @ rx(1.1), atol=1e-12)


def test_conjugate_switch_inverts_quaternion_records():
    record = EXAMPLE_1
    plain = FlockDecoder(addresses=[2]).feed(record, 0)[0]
    conj = FlockDecoder(addresses=[2], conjugate=True).feed(record, 0)[0]
    np.testing.assert_allclose(conj.orientation[0], plain.orientation[0] * [1, -1, -1, -1])


def _group_record(address: int, x_in: float, q=(0.5, 0.5, 0.5, 0.5)) -> bytes:
    words = np.array([round(x_in / 36 * 8192) * 4, 0, 0, *[round(v * 8192) * 4 for v in q]])
    return pack_words(words.astype(np.int16)[None])[0].tobytes() + bytes([address])


def test_group_frames_by_address_order_and_missing_bird():
    addresses = receiver_addresses(3, ert=True)
    assert addresses == [2, 3, 4]
    d = FlockDecoder(addresses=addresses, scale_in=144)
    stream = b"".join(_group_record(a, a) for a in addresses)
    frames = d.feed(stream, 10)
    assert len(frames) == 1 and frames[0].valid.tolist() == [True] * 3
    np.testing.assert_allclose(frames[0].position[:, 0] / IN, [8, 12, 16], atol=0.02)
    # bird 3 missing: the frame closes when bird 2 of the next frame arrives
    frames = d.feed(_group_record(2, 1) + _group_record(4, 1) + _group_record(2, 1), 20)
    assert len(frames) == 1
    assert frames[0].valid.tolist() == [True, False, True]
    assert d.faults["missing_bird"] == 1
    assert frames[0].sequence == 1


def test_bad_address_is_counted_and_rejected():
    d = FlockDecoder(addresses=[1, 2])
    frames = d.feed(_group_record(1, 1) + _group_record(9, 1) + _group_record(2, 1), 0)
    assert len(frames) == 1 and frames[0].valid.tolist() == [True, True]
    assert d.faults["bad_address"] == 1


def test_resync_after_lost_byte_keeps_the_next_record():
    d = FlockDecoder(addresses=[1])
    good = [_group_record(1, x) for x in (1, 2, 3)]
    broken = good[1][:5] + good[1][6:]  # one byte lost
    frames = d.feed(good[0] + broken + good[2], 0)
    np.testing.assert_allclose([f.position[0, 0] / IN for f in frames], [1, 3], atol=0.01)
    assert d.faults["lost_sync"] == 1
    assert d.faults["discarded_bytes"] == len(broken)


def test_phasing_bit_inside_a_record_resyncs_on_it():
    d = FlockDecoder(addresses=[1])
    rec = _group_record(1, 5)
    corrupt = bytearray(rec)
    corrupt[6] |= 0x80
    frames = d.feed(bytes(corrupt) + rec, 0)
    assert len(frames) == 1 and frames[0].position[0, 0] / IN == pytest.approx(5, abs=0.01)
    assert d.faults["lost_sync"] == 1


def test_garbage_before_the_first_record_is_discarded_and_counted():
    d = FlockDecoder(addresses=[1])
    frames = d.feed(b"\x01\x02\x03" + _group_record(1, 2), 0)
    assert len(frames) == 1
    assert d.faults["lost_sync"] == 1 and d.faults["discarded_bytes"] == 3


def test_received_ns_is_the_time_of_each_frames_last_byte():
    d = FlockDecoder(addresses=[1, 2])
    a, b = _group_record(1, 1), _group_record(2, 1)
    assert d.feed(a + b[:3], 100) == []
    (f1,) = d.feed(b[3:] + a, 200)
    (f2,) = d.feed(b, 300)
    assert (f1.received_ns, f2.received_ns) == (200, 300)


def test_any_split_of_the_stream_gives_the_same_frames():
    d_whole = FlockDecoder(addresses=[1, 2])
    stream = b"".join(_group_record(a, x) for x in (1, 2, 3) for a in (1, 2))
    whole = d_whole.feed(stream, 0)
    d_split = FlockDecoder(addresses=[1, 2])
    split = [f for i in range(len(stream)) for f in d_split.feed(stream[i:i + 1], 0)]
    assert len(whole) == len(split) == 3
    for a, b in zip(whole, split, strict=True):
        np.testing.assert_array_equal(a.position, b.position)
        np.testing.assert_array_equal(a.orientation, b.orientation)


def test_a_frame_read_piece_by_piece_comes_out_with_its_last_record():
    # A read usually holds a record or two of a 12-bird frame: the frame is decoded and
    # handed out by the read that completes it, never earlier and never later, with the
    # values, receive times and faults one whole read gives.
    addresses = list(range(1, 13))
    records = [_group_record(a, a, q=(0.5, -0.5, 0.5, -0.5)) for a in addresses]
    bad_quat = bytearray(records[4])
    bad_quat[7] ^= 0x20  # a flipped bit in bird 5's w: fails the norm check
    stream = b"".join(records[:4]) + bytes(bad_quat) + b"".join(records[5:])
    stream += _group_record(77, 1) + stream  # a bad address, then a second frame
    whole = FlockDecoder(addresses=addresses)
    expected = whole.feed(stream, 5)
    assert len(expected) == 2
    split = FlockDecoder(addresses=addresses)
    got, reads_with_frames = [], []
    for k, start in enumerate(range(0, len(stream), 22)):
        frames = split.feed(stream[start:start + 22], 5)
        if frames:
            reads_with_frames.append(k)
        got += frames
    # bird 12's records end at bytes 180 and 375: reads 8 and 17 (22 bytes each)
    assert reads_with_frames == [8, 17]
    for a, b in zip(expected, got, strict=True):
        np.testing.assert_array_equal(a.position, b.position)
        np.testing.assert_array_equal(a.orientation, b.orientation)
        assert a.valid.tolist() == b.valid.tolist()
        assert a.received_ns == b.received_ns and a.sample_ns.tolist() == b.sample_ns.tolist()
    assert got[0].valid.tolist() == [True] * 4 + [False] + [True] * 7
    assert split.faults.snapshot() == whole.faults.snapshot()
    assert split.faults["quaternion_norm"] == 2 and split.faults["bad_address"] == 1


def test_faults_of_a_frame_cut_short_by_a_reset_still_count():
    d = FlockDecoder(addresses=[1, 2, 3])
    stream = _group_record(1, 1) + _group_record(99, 1) + _group_record(2, 1)[:4]
    assert d.feed(stream, 0) == []  # bird 3 never comes: the device is reset
    d.reset()
    assert d.faults["bad_address"] == 1
    (frame,) = d.feed(b"".join(_group_record(a, a) for a in (1, 2, 3)), 0)
    assert frame.valid.all() and frame.sequence == 0


def test_standalone_record_with_an_inserted_byte_never_passes():
    d = FlockDecoder(record_format="pos-quat")
    rec = _group_record(1, 3)[:-1]
    bad = rec[:4] + b"\x11" + rec[4:]
    assert d.feed(bad, 0) == []
    frames = d.feed(rec + rec[:1], 1)
    assert len(frames) == 1 and frames[0].position[0, 0] / IN == pytest.approx(3, abs=0.01)
    assert d.faults["lost_sync"] == 1


def test_flipped_quaternion_bit_fails_the_norm_check_other_birds_still_count():
    d = FlockDecoder(addresses=[1, 2])
    rec = bytearray(_group_record(2, 1))
    rec[9] ^= 0x04  # a bit of q1's MS byte: framing intact
    frames = d.feed(_group_record(1, 1) + bytes(rec), 0)
    assert frames[0].valid.tolist() == [True, False]
    assert d.faults["quaternion_norm"] == 1


def test_quaternion_tolerance_is_the_quantisation_bound():
    assert pytest.approx(2 * 4 / 32768) == QUATERNION_NORM_TOLERANCE
    rng = np.random.default_rng(1)
    q = rng.normal(size=(2000, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    words = (np.trunc(np.clip(q * 32768, -32768, 32767)) // 4 * 4)
    # truncation and floor to a multiple of 4: every transmitted quaternion passes
    err = np.abs(np.linalg.norm(words / 32768, axis=1) - 1)
    assert err.max() <= QUATERNION_NORM_TOLERANCE


def test_elevation_beyond_90_degrees_is_rejected():
    words = np.array([[0, 16384 + 4, 0]], dtype=np.int16)
    d = FlockDecoder(record_format="angles", confirm_tail=False)
    (f,) = d.feed(pack_words(words)[0].tobytes(), 0)
    assert not f.valid[0] and d.faults["elevation_range"] == 1


def test_matrix_that_is_not_a_rotation_is_rejected():
    reflect = np.diag([1.0, 1.0, -1.0]) * 0.99988
    words = (np.round(reflect.reshape(9) * 8192) * 4).astype(np.int16)
    d = FlockDecoder(record_format="matrix", confirm_tail=False)
    (f,) = d.feed(pack_words(words[None])[0].tobytes(), 0)
    assert not f.valid[0] and d.faults["matrix_not_rotation"] == 1


def test_speed_limit_rejects_jumps_and_recovers():
    d = FlockDecoder(addresses=[1], max_speed=5.0)
    ms = 1_000_000
    assert d.feed(_group_record(1, 1), 0)[0].valid[0]
    assert not d.feed(_group_record(1, 30), 10 * ms)[0].valid[0]  # 0.74 m in 10 ms
    assert d.faults["jump"] == 1
    assert d.feed(_group_record(1, 1.5), 20 * ms)[0].valid[0]


def test_buttons_byte_is_checked_and_reported():
    d = FlockDecoder(addresses=[1], buttons=True)
    rec = _group_record(1, 1)
    frames = d.feed(rec[:-1] + b"\x10" + rec[-1:] + rec[:-1] + b"\x22" + rec[-1:], 0)
    assert len(frames) == 1 and frames[0].extras["buttons"].tolist() == [0x10]
    assert d.faults["bad_button"] == 1


def test_record_lengths_follow_the_format_table():
    sizes = {name: FlockDecoder(record_format=name).record_length for name in FORMATS}
    assert sizes == {"position": 6, "angles": 6, "matrix": 18, "pos-angles": 12,
                     "pos-matrix": 24, "quaternion": 8, "pos-quat": 14}
    assert FlockDecoder(addresses=[1], buttons=True).record_length == 16


def test_measurement_rate_formula_of_vrpn():
    assert measurement_rate_hz(25, 7329) == pytest.approx(103.3, abs=0.05)


def test_bad_configuration_is_refused():
    with pytest.raises(ValueError, match="format"):
        FlockDecoder(record_format="euler")
    with pytest.raises(ValueError, match="addresses"):
        FlockDecoder(addresses=[3, 2])
