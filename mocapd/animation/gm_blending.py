"""Blending of the Global Motion (location) matrix (paper section 3.4, Matrix Blending).

For each location contribution ``C_i`` (a 4x4 rigid transform) and the current GM
matrix ``G`` (the previous frame's blended location):

1. the delta rotation ``D_i = R_G^T R_i`` (in the current frame, Figure 7) becomes an
   axis-angle vector ``u_i``;
2. ``u_i`` is unwrapped against the same contribution's vector of the previous frame
   (``u_i + 2 pi n`` along its axis, the ``n`` that lands nearest), so the angle runs
   over (-inf, inf) and never jumps when it passes pi or 2 pi;
3. the rotation is scaled by the weight: ``exp(w_i u_i)``;
4. the scaled deltas are multiplied onto ``R_G`` in the contributions' fixed order;
   translations blend as the DOF do: ``t = t_G + sum_i w_i (t_i - t_G)``.

The unwrapping state of a contribution lives with it (:class:`LocationTrack`, one per
action scope). ``docs/blending.md`` gives the reasons.
"""

from __future__ import annotations

import math

import numpy as np

from mocapd.rotations import matrix_to_rotvec

TWO_PI = 2.0 * np.pi
_NEAR_PI_COS = math.cos(math.pi - 0.1)
_TINY_ANGLE = 1e-9
_IDENTITY = np.eye(3)
_X_AXIS = np.array([1.0, 0.0, 0.0])
# Flat (row-major) 3x3 positions: one gather picks the skew part of R (plus, minus)
# and its diagonal; the skew matrix [[0, -z, y], [z, 0, -x], [-y, x, 0]] of (x, y, z).
_LOG_GATHER = np.array([7, 2, 3, 5, 6, 1, 0, 4, 8])
_SKEW_INDEX = np.array([0, 2, 1, 2, 0, 0, 1, 0, 0])
_SKEW_SIGN = np.array([0.0, -1.0, 1.0, 1.0, 0.0, -1.0, -1.0, 1.0, 0.0])


class LocationTrack:
    """Per-contribution memory: the unwrapped delta rotation vector of the last frame."""

    __slots__ = ("rotvec",)

    def __init__(self) -> None:
        self.rotvec: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the history (a new activation starts from the principal angle)."""
        self.rotvec = None


def unwrap_rotvec(v: np.ndarray, previous: np.ndarray) -> np.ndarray:
    """The rotation vector equivalent to ``v`` (same rotation) nearest to ``previous``.

    ``v`` (..., 3) has its angle in [0, pi]; the candidates are ``axis * (angle + 2 pi n)``
    for integer ``n`` (negative ``n`` covers the opposite axis). Where ``v`` is the
    identity its axis is undefined and the previous vector's axis is used.
    """
    shape = np.shape(v)
    v = np.asarray(v, dtype=float).reshape(-1, 3)
    previous = np.broadcast_to(np.asarray(previous, dtype=float), shape).reshape(-1, 3)
    angle = np.sqrt((v * v).sum(axis=-1))
    axis = v / np.maximum(angle, _TINY_ANGLE)[:, None]
    axis, angle = _fill_identity_axes(axis, angle, previous)
    return (axis * _unwrapped_angle(axis, angle, previous)[:, None]).reshape(shape)


def _fill_identity_axes(axis: np.ndarray, angle: np.ndarray,
                        previous: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Give identity rotations (no axis of their own) the previous vector's axis."""
    tiny = angle < _TINY_ANGLE
    if tiny.any():
        axis = axis.copy()
        fallback = np.broadcast_to(_X_AXIS, axis.shape)
        if previous is not None:
            norm = np.sqrt((previous * previous).sum(axis=-1))
            usable = norm > _TINY_ANGLE
            fallback = np.where(usable[:, None],
                                previous / np.where(usable, norm, 1.0)[:, None], fallback)
        axis[tiny] = fallback[tiny]
        angle = np.where(tiny, 0.0, angle)
    return axis, angle


def _unwrapped_angle(axis: np.ndarray, angle: np.ndarray, previous: np.ndarray) -> np.ndarray:
    """``angle + 2 pi n`` with the ``n`` putting ``axis * angle`` nearest to ``previous``."""
    along = (axis * previous).sum(axis=-1)
    return angle + TWO_PI * np.round((along - angle) / TWO_PI)


def _axis_angle(r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit axes (C, 3) and angles in [0, pi] (C,) of rotation matrices (C, 3, 3).

    The angle comes from the trace and the skew part (a dozen array operations). Within
    0.1 rad of a half turn, where the skew part vanishes, the rows go through
    :func:`mocapd.rotations.matrix_to_rotvec`. Identity rows get a zero axis (the caller
    decides which axis they take).
    """
    g = r.reshape(-1, 9)[:, _LOG_GATHER]
    skew = g[:, :3] - g[:, 3:6]  # 2 sin(angle) * axis
    cos = 0.5 * (g[:, 6:].sum(axis=-1) - 1.0)
    two_sin = np.sqrt((skew * skew).sum(axis=-1))
    angle = np.arctan2(0.5 * two_sin, cos)
    axis = skew / np.maximum(two_sin, 1e-300)[:, None]
    near_pi = cos < _NEAR_PI_COS
    if near_pi.any():
        v = matrix_to_rotvec(r[near_pi])
        angle[near_pi] = np.sqrt((v * v).sum(axis=-1))
        axis[near_pi] = v / angle[near_pi][:, None]
    return axis, angle


def log_rotations(r: np.ndarray) -> np.ndarray:
    """Rotation vectors (angle in [0, pi]) of a stack of rotation matrices (C, 3, 3)."""
    axis, angle = _axis_angle(np.asarray(r, dtype=float).reshape(-1, 3, 3))
    return axis * angle[:, None]


def _rotations_about(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """``cos a I + sin a K + (1 - cos a) axis axis^T`` for unit axes (C, 3), angles (C,)."""
    k = (axis[:, _SKEW_INDEX] * _SKEW_SIGN).reshape(-1, 3, 3)
    c = np.cos(angle)[:, None, None]
    return c * _IDENTITY + np.sin(angle)[:, None, None] * k + (1.0 - c) * (
        axis[:, :, None] * axis[:, None, :]
    )


def exp_rotations(v: np.ndarray) -> np.ndarray:
    """Rotation matrices (C, 3, 3) of rotation vectors (C, 3), by Rodrigues' formula."""
    v = np.asarray(v, dtype=float).reshape(-1, 3)
    angle = np.sqrt((v * v).sum(axis=-1))
    axis, angle = _fill_identity_axes(v / np.maximum(angle, _TINY_ANGLE)[:, None], angle, None)
    return _rotations_about(axis, angle)


def orthonormalise(r: np.ndarray) -> np.ndarray:
    """One Newton step towards the nearest rotation (removes round-off drift)."""
    return 1.5 * r - 0.5 * r @ r.T @ r


def blend_gm(
    current: np.ndarray,
    contributions: np.ndarray,
    weights: np.ndarray,
    tracks: list[LocationTrack],
    renormalise: bool = True,
) -> np.ndarray:
    """The blended GM matrix from ``current`` (4, 4) and contributions (C, 4, 4).

    ``weights`` (C,) are the effective location weights (summing to at most 1). Each
    track is updated with its contribution's unwrapped delta vector. ``renormalise``
    applies the orthonormalising step to the result (the agent does it every few
    frames: drift grows by round-off only). With no contribution the current matrix is
    returned unchanged (a copy).
    """
    if len(contributions) == 0:
        return np.array(current, dtype=float)
    if len(contributions) == 1 and weights[0] == 1.0:
        # A sole contribution at full weight is reached exactly (R_G D = R_1, t = t_1).
        # The blend then follows it, so its next delta is one frame of its motion, whose
        # nearest equivalent vector is the principal one: no history is needed.
        tracks[0].rotvec = None
        out = np.array(contributions[0], dtype=float)
        if renormalise:
            out[:3, :3] = orthonormalise(out[:3, :3])
        return out
    r_cur = current[:3, :3]
    t_cur = current[:3, 3]
    axis, angle = _axis_angle(r_cur.T @ contributions[:, :3, :3])
    known = [tr.rotvec is not None for tr in tracks]
    if all(known):
        previous = np.array([tr.rotvec for tr in tracks])
        axis, angle = _fill_identity_axes(axis, angle, previous)
        angle = _unwrapped_angle(axis, angle, previous)
    else:  # a contribution without history starts from its principal angle
        previous = np.array([tr.rotvec if k else np.zeros(3)
                             for tr, k in zip(tracks, known, strict=True)])
        axis, angle = _fill_identity_axes(axis, angle, previous)
        angle = np.where(known, _unwrapped_angle(axis, angle, previous), angle)
    unwrapped = axis * angle[:, None]
    for track, vec in zip(tracks, unwrapped, strict=True):
        track.rotvec = vec
    steps = _rotations_about(axis, angle * weights)
    rotation = r_cur
    for step in steps:  # the order of the contributions never changes
        rotation = rotation @ step
    out = np.empty((4, 4))
    out[:3, :3] = orthonormalise(rotation) if renormalise else rotation
    out[:3, 3] = t_cur + weights @ (contributions[:, :3, 3] - t_cur)
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out
