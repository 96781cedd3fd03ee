"""Fault injection on Razer Hydra reports: lost reports, reports of the wrong size, flipped
bits. Claims checked (docs/devices/hydra.md, "What a decoder can see"):

- a report of any size but 52 is counted (``bad_report_size``) and gives no frame;
- a lost report is invisible (the report has no counter) and changes nothing else;
- every report that was not flipped decodes to the source within quantisation (0.5 mm,
  2 lsb), also right after a fault (resync within one report);
- a flipped report is either rejected for the controller whose bytes changed (norm out of
  the bound, or a move faster than ``max_speed``), or its error stays below what those
  checks can see (position error <= max_speed * dt, norm within the bound); bytes the
  decoder does not interpret (0-7, 28-29, 50-51) and button/joystick/trigger bits cannot
  be checked.
"""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from mocapd.drivers.hydra.codec import NORM_BOUND, HydraDecoder
from mocapd.simulators.hydra import encode_report

REPORTS = 60
DT_NS = 4_000_000
MAX_SPEED = 20.0


def truth(k: int) -> tuple[np.ndarray, np.ndarray]:
    t = k * DT_NS * 1e-9
    pos = np.array([[-0.2 + 0.5 * t, 0.1, -0.1], [0.2, 0.1 - 0.3 * t, -0.1]])
    ang = np.array([2.0 * t, -1.0 * t])
    quat = np.zeros((2, 4))
    quat[:, 0] = np.cos(ang / 2)
    quat[0, 1] = np.sin(ang[0] / 2)
    quat[1, 3] = np.sin(ang[1] / 2)
    return pos, quat


CLEAN = [encode_report(*truth(k)) for k in range(REPORTS)]

op = st.tuples(st.sampled_from(["drop", "resize", "flip"]), st.integers(1, REPORTS - 1),
               st.integers(0, 52 * 8 - 1), st.integers(0, 60))


def controller_of(byte: int) -> int | None:
    if 8 <= byte < 28:
        return 0
    if 30 <= byte < 50:
        return 1
    return None


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(op, max_size=6))
@example(ops=[("drop", 43, 0, 0), ("flip", 44, 256, 0)])  # a true reading after a taken flip
def test_report_faults(ops):
    drops, resized, flips = set(), {}, {}
    for kind, k, bit, size in ops:
        if kind == "drop":
            drops.add(k)
        elif kind == "resize" and size != 52:
            resized[k] = size
        elif kind == "flip":
            flips.setdefault(k, set()).add(bit)
    dec = HydraDecoder("hydra", max_speed=MAX_SPEED)
    last_good_ns = np.full(2, 0)
    # whether the last reading the decoder took of a controller was a damaged one (a
    # flip that passed its checks): the next true reading may then be refused as a jump
    # from it (which of the two is wrong cannot be told from two readings)
    took_damaged = [False, False]
    for k in range(REPORTS):
        if k in drops:
            continue
        report = bytearray(CLEAN[k])
        for bit in flips.get(k, ()):
            report[bit // 8] ^= 0x80 >> (bit % 8)
        if k in resized:
            report = (bytes(report) * 2)[: resized[k]]
        frames = dec.feed(bytes(report), k * DT_NS)
        if k in resized:
            assert frames == []
            continue
        (frame,) = frames
        pos, quat = truth(k)
        touched = {controller_of(b // 8) for b in flips.get(k, ())} - {None}
        for c in range(2):
            if c not in touched:
                assert frame.valid[c] or took_damaged[c], (k, c, ops)
                if not frame.valid[c]:
                    continue
                np.testing.assert_allclose(frame.position[c], pos[c], atol=0.0005 + 1e-9)
                np.testing.assert_allclose(frame.orientation[c], quat[c], atol=2 / 32768 * 2)
            elif frame.valid[c]:
                raw = np.frombuffer(bytes(report), "<i2", count=4, offset=8 + 22 * c + 6)
                assert abs(np.linalg.norm(raw / 32768.0) - 1) <= NORM_BOUND
                dt = max((k * DT_NS - last_good_ns[c]) * 1e-9, 0.004)
                assert np.linalg.norm(frame.position[c] - pos[c]) <= MAX_SPEED * dt + 0.02
            if frame.valid[c]:
                last_good_ns[c] = k * DT_NS
                took_damaged[c] = c in touched
    assert dec.faults["bad_report_size"] == len([k for k in resized if k not in drops])
