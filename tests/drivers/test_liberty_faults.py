"""LIBERTY decoder under byte faults (hypothesis): what the format lets a decoder see.

Claims (also in docs/devices/liberty.md):

- a dropped or inserted byte never yields a wrong sample; it costs at most the record it
  hits and the one before it (whose end check sees the damage), ends in exactly one
  ``lost_sync`` episode, and the decoder is in sync again at the next intact record;
- a flipped bit in the preamble, station, command or size field drops the record; in the
  error byte it invalidates the reading (``tracker_error``); in the trailer it drops the
  record. A flip inside a value is rejected when the quaternion norm or the position
  range sees it, otherwise the position differs by that one bit and the orientation by
  less than the norm tolerance or by one component's sign (a sign-bit flip keeps the
  norm). Not detectable (no checksum): a station byte turned into
  another active station, the reserved byte, and the timestamp / frame-count values.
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

from mocapd.drivers.liberty.codec import LibertyDecoder
from mocapd.simulators.liberty import LibertyDevice

STATIONS = 4
CYCLES = 8
RECORDS = STATIONS * CYCLES
FULL = (2, 7, 8, 9, 0)  # 45 bytes
PLAIN = (2, 7, 0)  # 37 bytes

SETTINGS = settings(max_examples=60, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])


def encode(pos, quat, items) -> list[bytes]:
    out = []
    for i in range(len(pos)):
        values = dict(position=pos[i], quaternion=quat[i], timestamp=int(i // STATIONS * 4.17),
                      frame_count=i // STATIONS)
        out.append(LibertyDevice.encode_record(b"LY", i % STATIONS + 1, ord("C"), values,
                                               items))
    return out


def decode(stream: bytes, chunk: int, items):
    dec = LibertyDecoder("lib", stations=STATIONS, items=items, max_range_m=2.0)
    return dec, feed_in_chunks(dec, stream, chunk)


def readings(frames):
    assert len(frames) == CYCLES  # one frame per measured frame, lost records leave holes
    for j, frame in enumerate(frames):
        for i in np.flatnonzero(frame.valid):
            yield STATIONS * j + i, frame


@SETTINGS
@given(poses(RECORDS), spaced_faults(["drop", "insert"], 45, RECORDS),
       st.sampled_from([1, 13, 45, 8192]))
def test_drops_and_inserts_never_give_a_wrong_sample(pose, faults, chunk):
    pos, quat = pose
    records = encode(pos, quat, FULL)
    dec, frames = decode(damage(records, faults), chunk, FULL)
    seen = set()
    for k, frame in readings(frames):
        i = k % STATIONS
        p_true, q_true = expected(pos, quat, k)
        np.testing.assert_array_equal(frame.position[i], p_true)
        np.testing.assert_allclose(frame.orientation[i], q_true, rtol=0, atol=1e-15)
        assert frame.extras["frame_count"][i] == k // STATIONS
        seen.add(k)
    hit = {r for r, *_ in faults}
    assert set(range(len(records))) - seen <= hit | {r - 1 for r in hit}
    assert all(r + 1 in seen for r in hit)
    assert dec.faults["lost_sync"] == len(faults)


@SETTINGS
@given(poses(RECORDS), spaced_faults(["flip"], 37, RECORDS))
def test_flips_are_rejected_where_framing_or_plausibility_sees_them(pose, faults):
    pos, quat = pose
    for r, offset, _, value in faults:
        if offset == 2:  # station byte turned into another active station: undetectable
            assume(not 1 <= (r % STATIONS + 1) ^ (1 << (value % 8)) <= STATIONS)
        if offset in (3, 4):  # 'C' -> 'c' is still a valid command, 0 -> ' ' "no error"
            assume(1 << (value % 8) != 0x20)
    records = encode(pos, quat, PLAIN)
    dec, frames = decode(damage(records, faults), 64, PLAIN)
    seen = {k: frame for k, frame in readings(frames)}
    hit = {r for r, *_ in faults}
    for r, offset, _, _ in faults:
        if offset in (0, 1, 2, 3, 4, 6, 7, 36):
            assert r not in seen  # framing broken or error flagged: no sample from it
        if offset == 4:
            assert dec.faults["tracker_error"] >= 1
    for k, frame in seen.items():
        i = k % STATIONS
        p_true, q_true = expected(pos, quat, k)
        bits = position_bits(frame.position[i]) ^ position_bits(p_true)
        assert np.bitwise_count(bits).sum() <= (1 if k in hit else 0)
        assert close_or_one_sign_flipped(frame.orientation[i], q_true)
