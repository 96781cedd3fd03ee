"""FROZEN copies of ``PostureEncoder.encode_live`` (and the ``_LiveLayout`` it builds),
``mocapd.rotations.quat_of_floats`` and ``Publisher.posture`` before the usual posture was
packed from a per-encoder template (one struct call, the actions and stamps checked
against the template's): the equivalence reference of those functions. Do not edit.

``encode_live`` and ``posture`` take an encoder / a publisher as ``self`` (give each
an object of its own: the frozen layouts go in ``self._live``).
"""

# ruff: noqa
from __future__ import annotations

import math
import struct
import time
from itertools import chain
from typing import Any

import numpy as np
import zmq

from mocapd.protocol import topics
from mocapd.protocol.posture_encoder import (
    _F64, _LAYOUTS_MAX, _SQUARES_MAX, _STAMP_SHAPES, _STAMP_VALUES, PostureEncoder, PostureLayout, _stamps,
    _vdot, _wire, _wire_of, pack_uint,
)
from mocapd.protocol.schema import (
    QUATERNION_NORM_TOLERANCE, UINT64_MAX, WIRE_FLOAT, ActionInfo, PostureMessage,
    ProtocolError, Stamps,
)
from mocapd.rotations import EPS, matrix_to_quat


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
        # The float32 wire vector of the DOF (and joints) that float64 arrays are cast
        # into, and its two parts as the frame joins them (its bytes are copied there).
        n_dof = layout.n_dof
        wire = np.empty(n_dof + (0 if layout.n_nodes is None else 3 * layout.n_nodes),
                        WIRE_FLOAT)
        self.dof_wire, self.joints_wire = wire[:n_dof], wire[n_dof:].reshape(-1, 3)
        view = memoryview(wire)
        self.dof_bytes, self.joints_bytes = view[:n_dof], view[n_dof:]


def matrix_to_quat_single(r: np.ndarray) -> np.ndarray:
    """The unit quaternion (4,) w,x,y,z (w >= 0) of one rotation matrix (3, 3).

    The same candidate choice and normalisation as :func:`matrix_to_quat`
    on Python floats: that function is vectorised for stacks and costs some 60 us for
    one matrix, once per published posture. A non-finite or degenerate matrix goes
    through ``matrix_to_quat`` itself.
    """
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = r.tolist()
    q = quat_of_floats(m00, m01, m02, m10, m11, m12, m20, m21, m22)
    if q is None:
        return matrix_to_quat(r)
    return np.array(q)


def quat_of_floats(m00: float, m01: float, m02: float, m10: float, m11: float, m12: float,
                   m20: float, m21: float, m22: float
                   ) -> tuple[float, float, float, float] | None:
    """:func:`matrix_to_quat_single` of a rotation matrix given as Python floats (row by
    row), as a tuple; None for a non-finite or degenerate matrix (``matrix_to_quat``'s)."""
    diag = (1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22,
            1 - m00 - m11 + m22)
    best = max(range(4), key=diag.__getitem__)  # the first of equal maxima, as argmax
    if best == 0:
        q = (diag[0], m21 - m12, m02 - m20, m10 - m01)
    elif best == 1:
        q = (m21 - m12, diag[1], m01 + m10, m02 + m20)
    elif best == 2:
        q = (m02 - m20, m01 + m10, diag[2], m12 + m21)
    else:
        q = (m10 - m01, m02 + m20, m12 + m21, diag[3])
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if not (math.isfinite(norm) and norm > EPS):
        return None
    if q[0] < 0:
        norm = -norm
    return (q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm)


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
    elif (type(joints) is np.ndarray and joints.ndim == 2 and joints.shape[1] == 3
            and joints.dtype.kind == "f"):
        n_nodes = joints.shape[0]
    else:
        return None
    key = (n_dof, n_nodes)
    live = self._live.get(key)
    if live is None:
        if len(self._live) >= _LAYOUTS_MAX:
            self._live.clear()
        live = self._live[key] = _LiveLayout(PostureLayout(self.agent, n_dof, n_nodes,
                                                           None, None))
    # float64 arrays whose sum of squares says no value overflows float32 are cast
    # into the layout's wire vector (item assignment: no numpy function call, no new
    # array); the others as before
    if n_nodes is None:
        if dof.dtype is _F64 and _vdot(dof, dof) < _SQUARES_MAX:
            live.dof_wire[...] = dof
            dof_part = live.dof_bytes
        else:
            dof_part, finite = _wire_of(dof)
            if not finite:
                return None
        joints_part = None
    else:
        if (dof.dtype is _F64 and joints.dtype is _F64
                and _vdot(dof, dof) + _vdot(joints, joints) < _SQUARES_MAX):
            live.dof_wire[...] = dof
            live.joints_wire[...] = joints
            dof_part, joints_part = live.dof_bytes, live.joints_bytes
        else:
            wire, finite = _wire([dof, joints.reshape(-1)])
            if not finite:
                return None
            floats = memoryview(wire)
            dof_part, joints_part = floats[:n_dof], floats[n_dof:]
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
    if joints_part is None:
        parts = (self.prefix, live.head, packed_seq, live.after_seq,
                 self._packed_version, live.dof_head, dof_part, gm_part,
                 live.before_actions, actions, live.before_stamps, stamps)
    else:
        parts = (self.prefix, live.head, packed_seq, live.after_seq,
                 self._packed_version, live.dof_head, dof_part, gm_part,
                 live.joints_head, joints_part, live.before_actions, actions,
                 live.before_stamps, stamps)
    self.fast += 1
    return b"".join(parts)


def posture(self, agent: str, skeleton_version: int, dof: np.ndarray, gm: np.ndarray,
            joints: np.ndarray | None, actions: list[ActionInfo], stamps: Stamps,
            bones: tuple[Any, ...] | None = None,
            timecode: tuple[str, int, str] | None = None) -> bool:
    """Publish one posture; ``stamps.publish_ns`` is taken here, just before encoding.
    ``bones``: (root position, local quaternions, bone indices or None, rig name or
    None), if sent; ``timecode``: (label, frame number, rate name), if any."""
    encoder = self._posture_encoders.get(agent)
    if encoder is None:
        encoder = self._posture_encoders[agent] = PostureEncoder(agent)
    topic = encoder.topic
    stamps.publish_ns = time.monotonic_ns()
    stamps.publish_wall_ns = time.time_ns()
    seq = self._seq.get(topic, 0)
    # The usual posture straight to its frame; the message only for the others.
    frame = None if bones is not None or timecode is not None else encoder.encode_live(
        seq, skeleton_version, dof, gm, joints, actions, stamps)
    if frame is None:
        message = PostureMessage(
            agent=agent, seq=seq, skeleton_version=skeleton_version, dof=dof,
            gm_position=gm[:3, 3], gm_quaternion=matrix_to_quat_single(gm[:3, :3]),
            joints=joints, actions=actions, stamps=stamps,
        )
        if bones is not None:
            (message.bones_root, message.bones, message.bone_indices,
             message.bones_rig) = bones
        if timecode is not None:
            message.timecode, message.frame, message.timecode_rate = timecode
        try:  # (no helper call in the way)
            frame = encoder.encode(message)
        except ProtocolError as exc:
            self._refused(encoder, exc)
            for rec in self.recordings.get(agent, ()):
                rec.errors += 1
            return False
    # _send_frame written out (every posture)
    try:
        self.sent = True
        self._frame_send(frame, zmq.NOBLOCK, len(frame) < 65536)
    except zmq.Again:
        self.dropped += 1
        sent = False
    else:
        self._seq[topic] = seq + 1
        self.published[topics.POSTURE] += 1
        sent = True
    recordings = self.recordings.get(agent)
    if recordings:
        payload = frame[len(encoder.prefix):]  # the payload exactly as sent
        for rec in recordings:
            rec.write_packed(payload)
    return sent
