"""``Subscriber.recv`` over many random and damaged posture frames gives what the frozen
receive gave, the frozen template read included.

The frozen side: ``recv`` and ``recv_frame`` of ``reference_subscriber_recv``, ``_accept``
of ``reference_subscriber_receive``, and every template its decoder learns reading with
``reference_posture_template.read``. Over layouts (DOF counts, joints or not, 0 to 2
actions, every stamp kind, small stamps among them), every ``seq`` and version width, and
frames cut short, with a byte changed, a float made NaN or infinite, a weight out of
range, for the subscriber dtypes float64 (the default), float32 and float16: the same
messages (every field, array dtypes, shapes, strides, flags and bytes), the same
timeouts set, the same counters and the same split between template and general reads.
"""

from __future__ import annotations

import struct
import time
import types
from typing import Any

import numpy as np
import pytest
import reference_posture_template
import reference_subscriber_receive
import reference_subscriber_recv
from test_posture_decoder import BOUNDARIES, STAMP_KINDS, _posture
from test_subscriber_receive import _FakeSocket, _message

from mocapd.protocol import Subscriber
from mocapd.protocol.codec import pack
from mocapd.protocol.posture_decoder import FrameDecoder, _Template
from mocapd.protocol.posture_encoder import PostureEncoder
from mocapd.protocol.schema import STAMP_FIELDS


def _frozen(sub: Subscriber) -> None:
    """Make ``sub`` receive with the frozen copies, its templates reading with the frozen
    read (an instance attribute: the class's ``read`` is the one under test)."""
    for name in ("recv_frame", "recv"):
        setattr(sub, name, types.MethodType(getattr(reference_subscriber_recv, name), sub))
    sub._accept = types.MethodType(reference_subscriber_receive._accept, sub)
    decoder = sub.decoder
    learn = decoder._learn

    def frozen_learn(prefix: bytes, decoded: Any) -> None:
        learn(prefix, decoded)
        template = decoder._templates.get(prefix)
        if type(template) is _Template and "read" not in vars(template):
            template.read = types.MethodType(reference_posture_template.read, template)

    decoder._learn = frozen_learn  # type: ignore[method-assign]


def _damaged(rng: np.random.Generator, frame: bytes, n_floats_at: int) -> list[bytes]:
    """Variants of ``frame``: cut, a byte changed, a float NaN or inf, a byte appended."""
    out = [frame[:int(rng.integers(len(frame)))], frame + b"\0"]
    for _ in range(3):
        spoiled = bytearray(frame)
        at = int(rng.integers(len(frame)))
        spoiled[at] = int(rng.choice([spoiled[at] ^ 0xFF, spoiled[at] ^ 0x01, 0x7F, 0x80,
                                      0xC0, 0xCB, 0xCD, 0xCE, 0xCF]))
        out.append(bytes(spoiled))
    for key in STAMP_FIELDS:  # a stamp's byte (a positive fixint or a type byte) changed
        at = frame.find(pack(key))
        if at >= 0:
            at += len(pack(key))
            for value in (0xC0, 0x80, 0xFF, 0x7F):
                out.append(frame[:at] + bytes((value,)) + frame[at + 1:])
    for bad in (np.nan, np.inf, -np.inf, 3.0e38):
        spoiled = bytearray(frame)
        at = n_floats_at + 4 * int(rng.integers(8))
        spoiled[at:at + 4] = struct.pack("<f", bad)
        out.append(bytes(spoiled))
    return out


def _pick(rng: np.random.Generator, values: list[int]) -> int:
    """One of ``values`` (Python ints: ``rng.choice`` would make them floats)."""
    return values[int(rng.integers(len(values)))]


def _frames(rng: np.random.Generator) -> list[bytes | None]:
    """Posture streams of several layouts one after another, damaged frames and receive
    timeouts (None) among them."""
    frames: list[bytes | None] = []
    layouts = [(n_dof, joints, actions, stamps) for n_dof in (0, 1, 12, 128)
               for joints in (False, True) for actions in (0, 1, 2) for stamps in STAMP_KINDS]
    for n_dof, joints, actions, stamps in [layouts[int(i)] for i in
                                           rng.permutation(len(layouts))[:40]]:
        encoder = PostureEncoder("alice")
        seq = _pick(rng, BOUNDARIES[:-1])
        for i in range(12):
            seq = _pick(rng, BOUNDARIES) if i % 5 == 4 else (seq + 1) % 2**64
            version = _pick(rng, BOUNDARIES)
            frame = encoder.encode(_posture(rng, seq, n_dof=n_dof, joints=joints,
                                            stamps=stamps, actions=actions, version=version))
            frames.append(frame)
            if i % 3 == 1:
                # the first float's bytes: after the "dof" key and its bin header
                head = frame.find(b"\xa3dof") + 4
                floats_at = head + (2 if frame[head] == 0xc4 else 3)
                frames += _damaged(rng, frame, floats_at)
            if i % 4 == 0:
                frames.append(None)
    return frames


# (float16 holds no value beyond 65504: numpy's cast warns of the random frames' larger
# ones, in both receivers alike; the test compares what they make of them)
@pytest.mark.parametrize("dtype", [
    np.float64, np.float32,
    pytest.param(np.float16, marks=pytest.mark.filterwarnings(
        "ignore:overflow encountered in cast:RuntimeWarning"))])
def test_recv_over_random_and_damaged_frames(monkeypatch, dtype):
    clock = [0]

    def monotonic() -> float:  # from 0 at each receive (each subscriber reads the same)
        clock[0] += 1
        return clock[0] * 0.0004

    monkeypatch.setattr(time, "monotonic", monotonic)
    rng = np.random.default_rng(int(np.dtype(dtype).itemsize) * 101)
    frames = _frames(rng)
    # (no warm-up: its clock readings would move the virtual clock; its own tests)
    new = Subscriber("tcp://127.0.0.1:1", topics=("posture",), dtype=dtype, warm_up=False)
    old = Subscriber("tcp://127.0.0.1:1", topics=("posture",), dtype=dtype)
    _frozen(old)
    real = [new._single, old._single]
    new._single, old._single = _FakeSocket(frames), _FakeSocket(frames)
    try:
        got = 0
        while new._single.frames or old._single.frames:
            timeout = (None, 5.0, 0.002, 0.0, -1.0, -0.003)[got % 6]
            clock[0] = 0
            mine = new.recv(timeout)
            clock[0] = 0
            theirs = old.recv(timeout)
            assert _message(mine) == _message(theirs)
            if mine is not None:
                got += 1
                # a message's own arrays, writeable as before and not shared
                assert mine.dof.flags.writeable and mine.dof.dtype == np.dtype(dtype)
                assert mine.dof is not mine.body.dof
        assert new._single.timeouts == old._single.timeouts
        for counter in ("received", "gaps", "restarts", "errors"):
            assert getattr(new, counter) == getattr(old, counter), counter
        assert (new.decoder.fast, new.decoder.general) == (old.decoder.fast,
                                                           old.decoder.general)
        assert type(new.decoder) is FrameDecoder and new.decoder.fast > 200
        assert sum(new.errors.values()) > 20 and got > 300
    finally:
        new._single, old._single = real
        new.close()
        old.close()
