"""Frozen copy of ``_Template.read`` (``mocapd.protocol.posture_decoder``) before the uint16
``seq`` read inline and the arrays made on the joined bytes, as a function of the template
(the equivalence reference of the posture template's read). Do not edit."""

from __future__ import annotations

import math
import struct
from typing import Any

import numpy as np

from mocapd.protocol.posture_decoder import _stamps_of
from mocapd.protocol.schema import (
    QUATERNION_NORM_TOLERANCE,
    WIRE_FLOAT,
    ActionInfo,
    PostureMessage,
    Stamps,
)

_U16 = struct.Struct(">H")
_U32 = struct.Struct(">I")
_U64 = struct.Struct(">Q")
_QUATERNION = struct.Struct("<4f")
_NATIVE_WIRE = np.dtype(np.float32) == WIRE_FLOAT
_join = bytearray().join


def _read_uint(frame: bytes, at: int) -> tuple[int, int] | None:
    """``(value, next offset)`` of a msgpack non-negative int at ``at``, None if not one."""
    b = frame[at]
    if b < 0x80:
        return b, at + 1
    if b == 0xcd:
        return _U16.unpack_from(frame, at + 1)[0], at + 3
    if b == 0xce:
        return _U32.unpack_from(frame, at + 1)[0], at + 5
    if b == 0xcf:
        return _U64.unpack_from(frame, at + 1)[0], at + 9
    if b == 0xcc:
        return frame[at + 1], at + 2
    return None


def read(self: Any, frame: bytes) -> PostureMessage | None:
    """The posture in ``frame``, or None if the frame is not of this layout or any
    value needs the general decoder's checks (which then refuse or accept it). The
    caller has checked that ``frame`` starts with :attr:`start`."""
    at = self.start_len
    seq = frame[at]
    if seq < 0x80:  # a positive fixint, read inline (as skeleton_version's below)
        at += 1
    elif seq == 0xce:  # and a uint32: the daemon's seq after 17 minutes at 64 Hz
        seq = _U32.unpack_from(frame, at + 1)[0]
        at += 5
    else:
        got = _read_uint(frame, at)
        if got is None:
            return None
        seq, at = got
    if not frame.startswith(self.after_seq, at):
        return None
    at += self.after_seq_len
    version = frame[at]
    if version < 0x80:
        at += 1
    else:
        got = _read_uint(frame, at)
        if got is None:
            return None
        version, at = got
    if len(frame) - at != self.struct.size:
        return None
    values = self.struct.unpack_from(frame, at)
    if values[0::2] != self.constants:
        return None
    parts = values[1::2]
    for i in self.small:
        if parts[i] >= 0x80:
            return None
    n_arrays = self.n_arrays
    data = _join(parts[:n_arrays])
    # Every float finite, without numpy: one whose exponent bits are all ones carries
    # into its sign bit when one is added to its exponent (no carry crosses floats).
    if ((int.from_bytes(data, "little") & self.exponents) + self.exponent_ones) & self.signs:
        return None
    w, x, y, z = _QUATERNION.unpack_from(data, self.quaternion_at)
    if not abs(math.sqrt(w * w + x * x + y * y + z * z) - 1.0) <= QUATERNION_NORM_TOLERANCE:
        return None
    n_actions = len(self.actions)
    infos = []
    for (name, kind, state), weight in zip(self.actions,
                                           parts[n_arrays:n_arrays + n_actions],
                                           strict=True):
        if not 0.0 <= weight <= 1.0:  # NaN fails too
            return None
        infos.append(ActionInfo(name, kind, state, weight))
    stamp_values = parts[n_arrays + n_actions:]
    stamps = Stamps(*stamp_values) if self.all_stamps else _stamps_of(self, stamp_values)
    # The floats as the general decoder's (a float32 copy of the wire's), in one numpy
    # call: the joined bytes are already a native float32 copy on a little-endian host.
    floats = (np.frombuffer(data, np.float32) if _NATIVE_WIRE
              else np.frombuffer(data, WIRE_FLOAT).astype(np.float32))
    n_dof = self.n_dof
    return PostureMessage(
        self.name, seq, version, floats[:n_dof], floats[n_dof:n_dof + 3],
        floats[n_dof + 3:n_dof + 7],
        None if self.n_nodes is None else floats[n_dof + 7:].reshape(self.n_nodes, 3),
        infos, stamps,
    )
