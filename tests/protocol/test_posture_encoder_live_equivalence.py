"""``PostureEncoder.encode_live`` casting float64 DOF and joints into its layouts' wire
vectors gives the frames and counts of the frozen copy (``reference_encoder_live``): over
random postures of every layout, magnitude, dtype and damage, one encoder each side for a
long run (layouts switching past the cache's size), every frame kept (a frame never
changes when a later one reuses the wire vector)."""

from __future__ import annotations

import types

import numpy as np
import reference_encoder_live as reference
from test_publisher_posture import _actions, _arrays, _gm, _stamps

from mocapd.protocol.posture_encoder import PostureEncoder

_MAGNITUDES = (1e-310, 1.0, 1e19, 3.4028235e38, 1e39, 1e155, 1e300, np.inf, -np.inf, np.nan)


def _damaged(rng: np.random.Generator, dof, joints):
    """Besides ``_arrays``' cases: a value of any magnitude, views, other node counts."""
    kind = int(rng.integers(8))
    with np.errstate(over="ignore"):  # a float32 array's value beyond float32: inf
        return _damage(rng, kind, dof, joints)


def _damage(rng: np.random.Generator, kind: int, dof, joints):
    if kind == 0 and type(dof) is np.ndarray and dof.ndim == 1 and dof.size and (
            dof.dtype.kind == "f"):
        dof = dof.copy()
        dof[int(rng.integers(dof.size))] = rng.choice(_MAGNITUDES) * rng.choice([-1, 1])
    elif kind == 1 and type(joints) is np.ndarray and joints.ndim == 2 and joints.size and (
            joints.dtype.kind == "f"):
        joints = joints.copy()
        joints.flat[int(rng.integers(joints.size))] = rng.choice(_MAGNITUDES)
    elif kind == 2 and type(dof) is np.ndarray and dof.ndim == 1:
        dof = np.repeat(dof, 2)[::2]  # not contiguous
    elif kind == 3:
        joints = rng.uniform(-2, 2, (int(rng.integers(0, 40)), 3))
    elif kind == 4 and type(joints) is np.ndarray and joints.ndim == 2:
        joints = np.asfortranarray(joints)
    return dof, joints


def test_live_frames_are_those_of_the_frozen_copy() -> None:
    rng = np.random.default_rng(2026)
    new, old = PostureEncoder("alice"), PostureEncoder("alice")
    old_encode = types.MethodType(reference.encode_live, old)
    frames_new, frames_old = [], []
    fast = 0
    for i in range(6000):
        dof, joints = _damaged(rng, *_arrays(rng, i * 7 + int(rng.integers(7))))
        gm = _gm(rng, i)
        actions = _actions(rng, i)
        seq = int(rng.choice([i, 127, 128, 255, 256, 65535, 65536, 2**32, 2**64 - 1]))
        version = int(rng.choice([3, 3, 3, 200, 70000]))
        outcomes = []
        for encode, frames in ((new.encode_live, frames_new), (old_encode, frames_old)):
            try:
                frame = encode(seq, version, dof, gm, joints, actions, _stamps(i))
            except Exception as exc:  # whatever it is, both must raise the same
                frame = (type(exc).__name__, str(exc))
            outcomes.append(frame)
            frames.append(frame)
        assert outcomes[0] == outcomes[1], i
        fast += type(outcomes[0]) is bytes
    assert frames_new == frames_old
    assert (new.fast, new.general) == (old.fast, old.general)
    assert fast > 2000 and fast == new.fast
