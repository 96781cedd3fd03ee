"""``PostureEncoder.encode_live`` on float64 DOF and joints of every magnitude.

The float64 arrays are cast to float32 without ``errstate`` when their sum of squares
(``vdot``) says no value can overflow; everything else goes the former way. Over values
up to float32's largest and past it, past float64's square root (an infinite sum), NaN
and infinities, in the DOF or the joints: the frame is ``codec.encode``'s of the same
message or None (then the general encoder, which the publisher falls back to), and no
warning is raised (warnings are errors here).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from mocapd.protocol import codec
from mocapd.protocol.posture_encoder import PostureEncoder
from mocapd.protocol.schema import ActionInfo, PostureMessage, ProtocolError, Stamps
from mocapd.rotations import matrix_to_quat_single

_MAGNITUDES = (0.0, 1e-310, 1.0, 1e19, 3e37, 1e38, 2e38, 3.4028234e38, 3.4028235e38,
               3.40282357e38, 3.5e38, 1e39, 1e154, 1e155, 1e300, np.inf, np.nan)


def _general(encoder: PostureEncoder, seq: int, dof: np.ndarray, gm: np.ndarray,
             joints: np.ndarray | None, actions: list[ActionInfo], stamps: Stamps) -> bytes | None:
    message = PostureMessage(agent=encoder.agent, seq=seq, skeleton_version=3, dof=dof,
                             gm_position=gm[:3, 3],
                             gm_quaternion=matrix_to_quat_single(gm[:3, :3]),
                             joints=joints, actions=actions, stamps=stamps)
    try:
        return codec.encode(message)
    except ProtocolError:
        return None


@pytest.mark.parametrize("with_joints", [False, True])
def test_live_frames_of_every_magnitude_are_the_general_encoders(with_joints):
    rng = np.random.default_rng(5)
    encoder = PostureEncoder("alice")
    gm = np.eye(4)
    gm[:3, 3] = (0.5, 1.0, -0.25)
    fast = refused = 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for i in range(600):
            dof = rng.uniform(-3, 3, (0, 1, 7, 40)[i % 4])
            joints = rng.uniform(-2, 2, (dof.size // 3 + 1, 3)) if with_joints else None
            value = _MAGNITUDES[i % len(_MAGNITUDES)] * (-1 if i % 2 else 1)
            target = joints if joints is not None and (i // len(_MAGNITUDES)) % 2 else dof
            if target.size:
                target.flat[i % target.size] = value
            actions = [ActionInfo("live", "live_mocap", "active", 1.0)]
            stamps = Stamps(blend_ns=10**15 + i, publish_ns=10**15 + i + 7)
            frame = encoder.encode_live(i, 3, dof, gm, joints, actions, stamps)
            expected = _general(encoder, i, dof, gm, joints, actions, stamps)
            if frame is None:
                refused += 1
            else:
                fast += 1
                assert frame == expected, (i, value)
            if expected is None:
                assert frame is None, (i, value)
    assert fast > 200 and refused > 50
