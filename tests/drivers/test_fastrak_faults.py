"""FASTRAK decoder under byte faults (hypothesis): what the format lets a decoder see.

The claims tested (and written in docs/devices/fastrak.md):

- a dropped or inserted byte never yields a wrong sample; each one costs at most the
  record it hits and the record before it, ends in exactly one ``lost_sync`` episode,
  and the decoder is back in sync at the next intact record;
- a flipped bit in the header or the trailer drops the record (counted); a flipped bit
  inside a value is rejected when it moves the quaternion norm beyond the format's
  tolerance or the position out of range; otherwise the reading differs from the truth
  by that one bit (position), or by less than the tolerance or one component's sign
  (orientation: a sign-bit flip keeps the norm; ``max_turn_rate`` can catch it). A flip that
  turns a station digit into another active station's digit is not detectable
  (no checksum in the format) and is excluded.
"""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from support.polhemus import (
    close_or_one_sign_flipped,
    damage,
    expected,
    feed_in_chunks,
    poses,
    position_bits,
    spaced_faults,
)

from mocapd.drivers.fastrak.codec import FastrakDecoder
from mocapd.simulators.fastrak import FastrakDevice

STATIONS = 4
CYCLES = 8
RECORDS = STATIONS * CYCLES
RECORD = 32
ITEMS = (2, 11, 0)

def encode(pos: np.ndarray, quat: np.ndarray) -> list[bytes]:
    return [FastrakDevice.encode_record(i % STATIONS + 1, b" ", pos[i], quat[i], ITEMS, True)
            for i in range(len(pos))]


def decode(stream: bytes, chunk: int):
    dec = FastrakDecoder("ft", stations=STATIONS, max_range_m=2.0)
    return dec, feed_in_chunks(dec, stream, chunk)


def readings(frames):
    """(record index, position, orientation) of every valid sensor reading.

    One frame per cycle: a lost record leaves its sensor invalid but never shifts the
    others, so frame j, sensor i is record 4 j + i.
    """
    assert len(frames) == CYCLES
    for j, frame in enumerate(frames):
        for i in np.flatnonzero(frame.valid):
            yield STATIONS * j + i, frame.position[i], frame.orientation[i]


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                  HealthCheck.filter_too_much])
@given(poses(RECORDS), spaced_faults(["drop", "insert"], RECORD, RECORDS),
       st.sampled_from([1, 7, 32, 4096]))
def test_drops_and_inserts_never_give_a_wrong_sample(pose, faults, chunk):
    pos, quat = pose
    records = encode(pos, quat)
    dec, frames = decode(damage(records, faults), chunk)
    seen = set()
    for k, p, q in readings(frames):
        p_true, q_true = expected(pos, quat, k)
        np.testing.assert_array_equal(p, p_true)
        np.testing.assert_allclose(q, q_true, rtol=0, atol=1e-15)
        seen.add(k)
    lost = set(range(len(records))) - seen
    hit = {r for r, *_ in faults}
    assert lost <= hit | {r - 1 for r in hit}  # at most the record hit and the one before
    assert all(r + 1 in seen for r in hit)  # back in sync at the next intact record
    assert dec.faults["lost_sync"] == len(faults)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                  HealthCheck.filter_too_much])
@given(poses(RECORDS), spaced_faults(["flip"], RECORD, RECORDS))
def test_flips_are_rejected_where_framing_or_plausibility_sees_them(pose, faults):
    pos, quat = pose
    for r, offset, _, value in faults:
        if offset == 1:  # station digit turned into another active station: undetectable
            flipped = (0x31 + r % STATIONS) ^ (1 << (value % 8))
            assume(not 0x31 <= flipped <= 0x30 + STATIONS)
    records = encode(pos, quat)
    dec, frames = decode(damage(records, faults), 64)
    seen = {}
    for k, p, q in readings(frames):
        seen[k] = (p, q)
    for r, offset, _, _value in faults:
        if offset in (0, 1, 2, RECORD - 1):
            assert r not in seen  # framing broken: no sample from that record
    for k, (p, q) in seen.items():
        p_true, q_true = expected(pos, quat, k)
        bits = position_bits(p) ^ position_bits(p_true)
        assert np.bitwise_count(bits).sum() <= (1 if k in {r for r, *_ in faults} else 0)
        assert close_or_one_sign_flipped(q, q_true)
    hit_values = [f for f in faults if 3 <= f[1] < RECORD - 1]
    rejected = (dec.faults["quaternion_norm"] + dec.faults["out_of_range"])
    assert rejected <= len(hit_values)


ASCII_ITEMS = (2, 11, 0)
ASCII_RECORD = 53  # 3 + 21 + 28 + 1


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                  HealthCheck.filter_too_much])
@given(poses(RECORDS), spaced_faults(["drop", "insert"], RECORD, RECORDS),
       st.sampled_from([1, 29, 4096]))
def test_ascii_drops_and_inserts_never_give_a_wrong_sample(pose, faults, chunk):
    """ASCII records are full of '0' and digit pairs that look like a header; the field
    format, the trailer and the next record's '0' must still reject every shifted record.
    The reference is the decode of the undamaged stream."""
    pos, quat = pose
    records = [FastrakDevice.encode_record(i % STATIONS + 1, b" ", pos[i], quat[i],
                                           ASCII_ITEMS, False) for i in range(len(pos))]
    assert {len(r) for r in records} == {ASCII_RECORD}
    faults = [(r, off * ASCII_RECORD // RECORD, kind, value) for r, off, kind, value in faults]

    def run(stream):
        dec = FastrakDecoder("ft", stations=STATIONS, items=ASCII_ITEMS, binary=False,
                             max_range_m=2.0)
        return dec, feed_in_chunks(dec, stream, chunk)

    _, clean = run(b"".join(records))
    dec, frames = run(damage(records, faults))
    reference = {k: (p, q) for k, p, q in readings(clean)}
    assert len(reference) == len(records)
    seen = set()
    for k, p, q in readings(frames):
        np.testing.assert_array_equal(p, reference[k][0])
        np.testing.assert_array_equal(q, reference[k][1])
        seen.add(k)
    hit = {r for r, *_ in faults}
    assert set(range(len(records))) - seen <= hit | {r - 1 for r in hit}
    assert all(r + 1 in seen for r in hit)
    assert dec.faults["lost_sync"] == len(faults)
