"""The posture template's ``read`` gives what its frozen former copy gave, exactly.

Over postures of every layout and ``seq`` width (the uint16 now read inline) and damaged
frames (cut anywhere, bytes changed): the same message (every field, array dtypes,
shapes, strides, flags and bytes), the same refusal (None), or a cut-short frame raising
(IndexError or struct.error, which the callers treat alike).
"""

from __future__ import annotations

import itertools
import struct
from typing import Any

import numpy as np
import pytest
import reference_posture_template as reference
from test_posture_decoder import BOUNDARIES, STAMP_KINDS, _describe, _posture

from mocapd.protocol.posture_decoder import FrameDecoder, _Template
from mocapd.protocol.posture_encoder import PostureEncoder


def _outcome(read: Any, frame: bytes) -> Any:
    try:
        message = read(frame)
    except (IndexError, struct.error):
        return "cut short"
    return None if message is None else _describe(message)


def _template(frame: bytes) -> _Template:
    decoder = FrameDecoder()
    decoder.decode(frame)
    (template,) = decoder._templates.values()
    assert type(template) is _Template
    return template


def _check(template: _Template, frame: bytes) -> Any:
    if not frame.startswith(template.start):
        return "not this topic"
    expected = _outcome(lambda f: reference.read(template, f), frame)
    assert _outcome(template.read, frame) == expected
    return expected


@pytest.mark.parametrize(("n_dof", "joints", "actions", "stamps"),
                         list(itertools.product([0, 1, 40, 128], [False, True], [0, 1, 2],
                                                STAMP_KINDS)))
def test_postures_of_every_layout_and_seq_width(n_dof, joints, actions, stamps):
    rng = np.random.default_rng(abs(hash((n_dof, joints, actions, stamps, 1))) % 10_000)
    encoder = PostureEncoder("alice")
    seqs = BOUNDARIES + [int(s) for s in rng.integers(0, 2**63, 6)] + [
        int(s) for s in rng.integers(0, 2**16, 6)]
    first = encoder.encode(_posture(rng, 1000, n_dof=n_dof, joints=joints, stamps=stamps,
                                    actions=actions, version=1))
    template = _template(first)
    read = 0
    for seq, version in zip(seqs, itertools.cycle(BOUNDARIES[::-1]), strict=False):
        frame = encoder.encode(_posture(rng, seq, n_dof=n_dof, joints=joints, stamps=stamps,
                                        actions=actions, version=version))
        read += _check(template, frame) not in (None, "cut short")
    assert read > (0 if stamps == "small" else len(seqs) // 2)


@pytest.mark.parametrize(("n_dof", "joints", "actions", "seq"),
                         [(40, False, 2, 1000), (1, True, 1, 300), (0, False, 0, 70_000),
                          (128, True, 2, 60_000), (12, True, 1, 100)])
def test_damaged_frames(n_dof, joints, actions, seq):
    rng = np.random.default_rng(n_dof + actions + seq)
    encoder = PostureEncoder("alice")
    frames = [encoder.encode(_posture(rng, seq + i, n_dof=n_dof, joints=joints,
                                      actions=actions, version=3)) for i in range(2)]
    template = _template(frames[0])
    frame = frames[1]
    assert _check(template, frame) not in (None, "cut short")
    damaged = [frame[:cut] for cut in range(len(frame))]
    damaged += [frame + tail for tail in (b"\0", b"\xc0", frame)]
    positions = range(len(frame)) if len(frame) < 700 else sorted(
        {*range(200), *range(len(frame) - 300, len(frame)),
         *(int(i) for i in rng.integers(0, len(frame), 100))})
    for at in positions:
        for value in {frame[at] ^ 0xFF, frame[at] ^ 0x01, 0x00, 0x7F, 0x80, 0xC0, 0xCB,
                      0xCC, 0xCD, 0xCE, 0xCF, 0xFF}:
            damaged.append(frame[:at] + bytes((value,)) + frame[at + 1:])
    outcomes = {_check(template, bad) is None for bad in damaged}
    assert outcomes == {True, False}
