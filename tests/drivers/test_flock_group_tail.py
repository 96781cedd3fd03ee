"""Group mode: a record that ends a read is trusted only when it is the bird due next."""

import logging

import numpy as np

from mocapd.drivers.flock.codec import FlockDecoder
from mocapd.simulators.flock import encode_record

ADDRESSES = list(range(2, 14))   # 12 birds behind an ERT


def _records():
    out = []
    for i, a in enumerate(ADDRESSES):
        q3 = 5 * 512 / 32768 + 0.0001       # the quaternion's MS byte is 0x05, an address
        out.append(encode_record(0x5D, np.array([0.3 + 0.05 * i, 0.1, -0.2]),
                                 np.array([np.sqrt(1 - q3 * q3), 0, 0, q3]), scale_in=144,
                                 address=a))
    return out


def test_an_insert_before_a_read_boundary_never_gives_a_wrong_valid_sample(caplog):
    caplog.set_level(logging.ERROR)
    records = _records()
    k = 7
    bad = bytearray(records[k])
    bad.insert(13, records[k][13])       # one duplicated byte inside bird 9's record
    decoder = FlockDecoder(addresses=ADDRESSES, record_format="pos-quat", scale_in=144)
    frames = decoder.feed(b"".join(records[:k]) + bytes(bad[:15]), 1)   # read ends here
    frames += decoder.feed(bytes(bad[15:]) + b"".join(records[k + 1:]) + records[0], 2)
    assert frames
    for frame in frames:
        for i in np.flatnonzero(frame.valid):
            assert abs(frame.position[i][0] - (0.3 + 0.05 * i)) < 0.01, (frame.sequence, i)
    assert decoder.faults["lost_sync"] == 1


def test_a_clean_record_ending_a_read_is_not_held_back():
    records = _records()
    decoder = FlockDecoder(addresses=ADDRESSES, record_format="pos-quat", scale_in=144)
    frames = decoder.feed(b"".join(records), 1)        # the frame ends with the read
    assert len(frames) == 1 and frames[0].valid.all()
    assert decoder.faults.total() == 0
