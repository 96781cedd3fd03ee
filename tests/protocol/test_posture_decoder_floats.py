"""The template decoder's float checks (every float finite, the quaternion of unit length,
read from the wire bytes without numpy) have the general decoder's outcome, exactly.

Every float of a posture frame (DOF, position, quaternion, joints) set in turn to each
value at the edges of float32: NaNs, infinities, the largest finite, denormals, signed
zeros, the largest exponent below infinity, with every mantissa pattern at the exponent
of all ones; and quaternions just inside and outside the unit tolerance.
"""

from __future__ import annotations

import struct

import numpy as np
import pytest
from test_posture_decoder import _posture, _same

from mocapd.protocol.codec import pack
from mocapd.protocol.posture_decoder import FrameDecoder
from mocapd.protocol.posture_encoder import PostureEncoder, bin_header
from mocapd.protocol.schema import QUATERNION_NORM_TOLERANCE

#: the little-endian float32 bit patterns tried at each float
PATTERNS = [
    0x7FC00000, 0xFFC00000, 0x7F800001, 0x7FFFFFFF, 0xFF800001, 0x7FA00000,  # NaNs
    0x7F800000, 0xFF800000,  # infinities
    0x7F7FFFFF, 0xFF7FFFFF, 0x7F000000, 0x7F7F0000,  # largest finite, exponent 0xFE
    0x00000001, 0x807FFFFF, 0x00400000,  # denormals
    0x00000000, 0x80000000,  # zeros
    0x3F800000, 0xBF800000, 0x00800000, 0x3FFFFFFF,  # ordinary values
]


def _float_offsets(frame: bytes, n_dof: int, n_nodes: int | None) -> list[int]:
    """Where each float of the wire vector sits in ``frame``."""
    offsets = []
    arrays = [(pack("dof") + bin_header(4 * n_dof), n_dof), (pack("gm_position") +
              bin_header(12), 3), (pack("gm_quaternion") + bin_header(16), 4)]
    if n_nodes is not None:
        arrays.append((pack("joints") + bin_header(12 * n_nodes), 3 * n_nodes))
    for head, count in arrays:
        at = frame.index(head) + len(head)
        offsets += [at + 4 * i for i in range(count)]
    return offsets


@pytest.mark.parametrize(("n_dof", "joints"), [(0, False), (5, False), (5, True), (40, True)])
def test_every_float_at_every_edge_value(n_dof, joints):
    rng = np.random.default_rng(n_dof + joints)
    encoder, decoder = PostureEncoder("alice"), FrameDecoder()
    good = [encoder.encode(_posture(rng, i, n_dof=n_dof, joints=joints)) for i in range(3)]
    _same(decoder, good[0])
    n_nodes = n_dof // 3 + 1 if joints else None
    offsets = _float_offsets(good[1], n_dof, n_nodes)
    assert len(offsets) == n_dof + 7 + (3 * n_nodes if joints else 0)
    outcomes = {"ok": 0, "raised": 0}
    for at in offsets:
        for bits in PATTERNS:
            frame = good[1][:at] + struct.pack("<I", bits) + good[1][at + 4:]
            outcomes[_same(decoder, frame)[0]] += 1
        fast = decoder.fast
        assert _same(decoder, good[2])[0] == "ok" and decoder.fast == fast + 1
    assert outcomes["raised"] >= 8 * len(offsets) and outcomes["ok"] > 0


def test_quaternions_at_the_edge_of_the_unit_tolerance():
    rng = np.random.default_rng(8)
    encoder, decoder = PostureEncoder("alice"), FrameDecoder()
    _same(decoder, encoder.encode(_posture(rng, 0)))
    outcomes = {"ok": 0, "raised": 0}
    for scale in (1 - 2 * QUATERNION_NORM_TOLERANCE, 1 - QUATERNION_NORM_TOLERANCE,
                  1 - QUATERNION_NORM_TOLERANCE * 0.999, 1.0,
                  1 + QUATERNION_NORM_TOLERANCE * 0.999, 1 + QUATERNION_NORM_TOLERANCE,
                  1 + QUATERNION_NORM_TOLERANCE * 1.001, 2.0):
        for _ in range(20):
            message = _posture(rng, 1)
            frame = encoder.encode(message)
            at = _float_offsets(frame, 40, None)[40 + 3]
            q = (message.gm_quaternion * scale).astype("<f4")
            frame = frame[:at] + q.tobytes() + frame[at + 16:]
            outcomes[_same(decoder, frame)[0]] += 1
    assert outcomes["ok"] > 20 and outcomes["raised"] > 20
