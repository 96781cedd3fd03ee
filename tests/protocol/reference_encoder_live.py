"""FROZEN copy of ``PostureEncoder.encode_live`` (and the ``_LiveLayout`` it built) before
the float64 DOF and joints were cast into a per-layout wire buffer (no ``vdot``/
``concatenate`` dispatch): the equivalence reference of
``mocapd.protocol.posture_encoder.PostureEncoder.encode_live``. Do not edit.

``encode_live`` takes an encoder as ``self`` (the frozen layouts in ``self._live``: give it
an encoder of its own).
"""

# ruff: noqa
from __future__ import annotations

import math
import struct
from itertools import chain
from typing import Any

import numpy as np

from mocapd.protocol.posture_encoder import (
    _F64, _SQUARES_MAX, _LAYOUTS_MAX, _STAMP_SHAPES, _STAMP_VALUES, PostureLayout, _stamps,
    _wire, _wire_of, pack_uint,
)
from mocapd.protocol.schema import QUATERNION_NORM_TOLERANCE, UINT64_MAX, WIRE_FLOAT, Stamps
from mocapd.rotations import quat_of_floats

_vdot = np.vdot
_concatenate = np.concatenate


class _LiveLayout:
    """The constant parts of a layout without bones or timecode, as
    :meth:`PostureEncoder.encode_live` joins them, and the struct of the Global Motion
    position and quaternion with their heads."""

    def __init__(self, layout: PostureLayout) -> None:
        self.head = layout.head
        self.after_seq = layout.after_seq
        self.dof_head, self.position_head, self.quaternion_head = layout.floats_heads[:3]
        self.joints_head = layout.floats_heads[3] if layout.n_nodes is not None else b""
        self.gm = struct.Struct(f"<{len(self.position_head)}s3f{len(self.quaternion_head)}s4f")
        self.before_actions = layout.before_actions
        self.before_stamps = layout.before_stamps




def encode_live(self, seq: int, version: int, dof: np.ndarray, gm: np.ndarray,
                joints: np.ndarray | None, actions: Any, stamps: Any) -> bytes | None:
    """The frame of the posture of these parts, ``gm`` (4, 4) giving its Global Motion
    position and quaternion (:func:`mocapd.rotations.matrix_to_quat_single` of its
    rotation), no bones and no timecode: :meth:`encode`'s bytes for that message,
    built without the message, its position and quaternion arrays or numpy calls on
    them. None when unsure (the caller then builds the message and encodes it);
    counted in ``fast`` when it gives a frame."""
    if (type(seq) is not int or not 0 <= seq <= UINT64_MAX
            or type(version) is not int or not 0 <= version <= UINT64_MAX
            or type(dof) is not np.ndarray or dof.ndim != 1 or dof.dtype.kind != "f"
            or type(gm) is not np.ndarray or gm.shape != (4, 4) or gm.dtype.kind != "f"):
        return None
    (m00, m01, m02, px), (m10, m11, m12, py), (m20, m21, m22, pz), _ = gm.tolist()
    quaternion = quat_of_floats(m00, m01, m02, m10, m11, m12, m20, m21, m22)
    if quaternion is None or not math.isfinite(px + py + pz):
        return None
    w, x, y, z = quaternion
    if not abs(math.sqrt(w * w + x * x + y * y + z * z) - 1.0) <= QUATERNION_NORM_TOLERANCE:
        return None
    n_dof = dof.shape[0]
    if joints is None:
        n_nodes = None
        if dof.dtype is _F64 and _vdot(dof, dof) < _SQUARES_MAX:
            wire = dof.astype(WIRE_FLOAT)
        else:
            wire, finite = _wire_of(dof)
            if not finite:
                return None
    else:
        if not (type(joints) is np.ndarray and joints.ndim == 2 and joints.shape[1] == 3
                and joints.dtype.kind == "f"):
            return None
        n_nodes = joints.shape[0]
        if (dof.dtype is _F64 and joints.dtype is _F64
                and _vdot(dof, dof) + _vdot(joints, joints) < _SQUARES_MAX):
            wire = _concatenate((dof, joints), axis=None, dtype=WIRE_FLOAT)
        else:
            wire, finite = _wire([dof, joints.reshape(-1)])
            if not finite:
                return None
    actions = self._actions(actions)
    if actions is None or type(stamps) is not Stamps:
        return None
    # _stamps' usual case written out (every stamp an 8-byte uint), else _stamps
    values = _STAMP_VALUES(stamps)
    shape = _STAMP_SHAPES.get(tuple(map(type, values)))
    if shape is not None and shape[0] is not None:
        wide, present, keys = shape
        ints = present(values)
        if min(ints) > 0xFFFFFFFF and max(ints) <= UINT64_MAX:
            stamps = wide.pack(*chain.from_iterable(zip(keys, ints, strict=True)))
        else:
            stamps = _stamps(stamps)
    else:
        stamps = _stamps(stamps)
    if stamps is None:
        return None
    key = (n_dof, n_nodes)
    live = self._live.get(key)
    if live is None:
        if len(self._live) >= _LAYOUTS_MAX:
            self._live.clear()
        live = self._live[key] = _LiveLayout(PostureLayout(self.agent, n_dof, n_nodes,
                                                           None, None))
    try:  # the position and quaternion with their heads: float32 as numpy casts them
        gm_part = live.gm.pack(live.position_head, px, py, pz, live.quaternion_head,
                               w, x, y, z)
    except OverflowError:  # a coordinate beyond float32: the general path says so
        return None
    if version != self._version:
        self._packed_version, self._version = pack_uint(version), version
    # pack_uint(seq) written out for the daemon's seq of up to 2**32
    if seq < 0x80:
        packed_seq = bytes((seq,))
    elif seq < 0x100:
        packed_seq = b"\xcc" + bytes((seq,))
    elif seq < 0x10000:
        packed_seq = b"\xcd" + seq.to_bytes(2, "big")
    else:
        packed_seq = pack_uint(seq)
    if n_nodes is None:
        parts = (self.prefix, live.head, packed_seq, live.after_seq,
                 self._packed_version, live.dof_head, wire, gm_part, live.before_actions,
                 actions, live.before_stamps, stamps)
    else:
        floats = memoryview(wire)
        parts = (self.prefix, live.head, packed_seq, live.after_seq,
                 self._packed_version, live.dof_head, floats[:n_dof], gm_part,
                 live.joints_head, floats[n_dof:], live.before_actions, actions,
                 live.before_stamps, stamps)
    self.fast += 1
    return b"".join(parts)

