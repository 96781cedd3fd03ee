"""Frozen copy of ``Publisher.posture`` (and the ``matrix_to_quat_single`` it called) before
the usual posture went straight to its frame (``PostureEncoder.encode_live``): the
equivalence reference of ``mocapd.daemon.publisher.Publisher.posture``. Do not edit."""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from mocapd.protocol import topics
from mocapd.protocol.posture_encoder import PostureEncoder
from mocapd.protocol.schema import ActionInfo, PostureMessage, ProtocolError, Stamps
from mocapd.rotations import EPS, matrix_to_quat


def matrix_to_quat_single(r: np.ndarray) -> np.ndarray:
    """The unit quaternion (4,) w,x,y,z (w >= 0) of one rotation matrix (3, 3).

    The same candidate choice and normalisation as :func:`matrix_to_quat`
    on Python floats: that function is vectorised for stacks and costs some 60 us for
    one matrix, once per published posture. A non-finite or degenerate matrix goes
    through ``matrix_to_quat`` itself.
    """
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = r.tolist()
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
        return matrix_to_quat(r)
    if q[0] < 0:
        norm = -norm
    return np.array([q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm])


def posture(self: Any, agent: str, skeleton_version: int, dof: np.ndarray, gm: np.ndarray,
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
    message = PostureMessage(
        agent=agent, seq=self._seq.get(topic, 0), skeleton_version=skeleton_version,
        dof=dof, gm_position=gm[:3, 3], gm_quaternion=matrix_to_quat_single(gm[:3, :3]),
        joints=joints, actions=actions, stamps=stamps,
    )
    if bones is not None:
        (message.bones_root, message.bones, message.bone_indices,
         message.bones_rig) = bones
    if timecode is not None:
        message.timecode, message.frame, message.timecode_rate = timecode
    try:  # (no helper call in the way: every posture)
        frame = encoder.encode(message)
    except ProtocolError as exc:
        self._refused(encoder, exc)
        for rec in self.recordings.get(agent, ()):
            rec.errors += 1
        return False
    sent = self._send_frame(topics.POSTURE, topic, frame)
    recordings = self.recordings.get(agent)
    if recordings:
        payload = frame[len(encoder.prefix):]  # the payload exactly as sent
        for rec in recordings:
            rec.write_packed(payload)
    return sent
