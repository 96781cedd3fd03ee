"""Split a joint rotation onto the joint's own DOF axes (live mocap, BVH import).

A joint with DOF axes ``a0, a1, ...`` (chain order, orthonormal) produces the rotation
``R = R(a0, t0) @ R(a1, t1) @ ...``. :func:`decompose` inverts that:

- k = 3: exact Tait-Bryan angles for any order of three orthogonal axes (signed, any
  handedness): t0, t2 in (-pi, pi], t1 in [-pi/2, pi/2]; at gimbal lock (|t1| = pi/2)
  t2 is set to 0 and t0 carries the combined angle.
- k = 2: the angles whose rotation is nearest to R (minimum residual angle). With unit
  quaternions, <q, q(a0,t0) q(a1,t1)> = u^T M v with u = (cos t0/2, sin t0/2),
  v = (cos t1/2, sin t1/2) and a 2x2 matrix M from q; its largest singular value and
  vectors give the optimum in closed form.
- k = 1: the twist about the axis (nearest rotation about it, closed form).

A rotation has two sets of Tait-Bryan angles, ``(t0, t1, t2)`` and
``(t0 + pi, pi - t1, t2 + pi)`` (sign-adjusted for the axes' handedness).
:func:`decompose_within_limits` takes the one that the joint's limits allow, or that
they clip least, so that a shoulder raised sideways is not read as a full flexion with a
90 degree twist that its limits then cut.

Everything is vectorised over leading axes.
"""

from __future__ import annotations

import numpy as np

from mocapd.rotations import axis_angle_to_matrix, matrix_to_quat, matrix_to_rotvec

__all__ = ["clamp_to_limits", "compose_angles", "decompose", "decompose_within_limits",
           "residual_angle", "wrap_angle"]


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to (-pi, pi]."""
    a = np.asarray(a, dtype=np.float64)
    return np.pi - np.mod(np.pi - a, 2.0 * np.pi)


def _check_axes(axes: np.ndarray) -> np.ndarray:
    axes = np.asarray(axes, dtype=np.float64)
    if axes.ndim != 2 or axes.shape[1] != 3 or not 1 <= axes.shape[0] <= 3:
        raise ValueError(f"axes must be (k, 3) with k in 1..3, got {axes.shape}")
    gram = axes @ axes.T
    if not np.allclose(gram, np.eye(axes.shape[0]), atol=1e-9):
        raise ValueError("joint axes must be orthonormal (unit length, mutually orthogonal)")
    return axes


def compose_angles(angles: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation R(a0, t0) @ R(a1, t1) @ ... for angles (..., k), axes (k, 3)."""
    angles = np.asarray(angles, dtype=np.float64)
    axes = np.asarray(axes, dtype=np.float64)
    r = axis_angle_to_matrix(axes[0], angles[..., 0])
    for i in range(1, axes.shape[0]):
        r = r @ axis_angle_to_matrix(axes[i], angles[..., i])
    return r


def residual_angle(rotation: np.ndarray, axes: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Angle (radians) of the rotation left over after the DOF rotation: the fit error."""
    fitted = compose_angles(angles, axes)
    delta = np.swapaxes(fitted, -1, -2) @ np.asarray(rotation, dtype=np.float64)
    return np.linalg.norm(matrix_to_rotvec(delta), axis=-1)


def _twist(rotation: np.ndarray, axis: np.ndarray) -> np.ndarray:
    r = rotation
    w = np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0],
                  r[..., 1, 0] - r[..., 0, 1]], axis=-1)
    along = np.einsum("...i,i->...", w, axis)
    trace = r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2]
    ara = np.einsum("i,...ij,j->...", axis, r, axis)
    return np.arctan2(along, trace - ara)


def _two_axes(rotation: np.ndarray, a0: np.ndarray, a1: np.ndarray) -> np.ndarray:
    q = matrix_to_quat(rotation)
    w, v = q[..., 0], q[..., 1:]
    m = np.empty(q.shape[:-1] + (2, 2))
    m[..., 0, 0] = w
    m[..., 0, 1] = v @ a1
    m[..., 1, 0] = v @ a0
    m[..., 1, 1] = v @ np.cross(a0, a1)
    u, _, vt = np.linalg.svd(m)
    t0 = 2.0 * np.arctan2(u[..., 1, 0], u[..., 0, 0])
    t1 = 2.0 * np.arctan2(vt[..., 0, 1], vt[..., 0, 0])
    return wrap_angle(np.stack([t0, t1], axis=-1))


def _three_axes(rotation: np.ndarray, axes: np.ndarray) -> np.ndarray:
    basis = axes.T  # columns a0, a1, a2
    handed = np.sign(np.linalg.det(basis))
    r = basis.T @ rotation @ basis  # = Rx(h t0) Ry(h t1) Rz(h t2) in the axes' frame
    cos_b = np.hypot(r[..., 0, 0], r[..., 0, 1])
    b = np.arctan2(r[..., 0, 2], cos_b)
    lock = cos_b < 1e-9
    a = np.where(lock, np.arctan2(r[..., 2, 1], r[..., 1, 1]),
                 np.arctan2(-r[..., 1, 2], r[..., 2, 2]))
    c = np.where(lock, 0.0, np.arctan2(-r[..., 0, 1], r[..., 0, 0]))
    return wrap_angle(handed * np.stack([a, b, c], axis=-1))


def decompose(rotation: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """Angles (..., k) such that R(a0, t0) @ R(a1, t1) @ ... best matches ``rotation``.

    ``rotation`` is (..., 3, 3); ``axes`` (k, 3) orthonormal, k = 1, 2 or 3 (see the
    module docstring for ranges and the best-fit rule). Angles are in (-pi, pi].
    """
    axes = _check_axes(axes)
    rotation = np.asarray(rotation, dtype=np.float64)
    if rotation.shape[-2:] != (3, 3):
        raise ValueError(f"rotation must be (..., 3, 3), got {rotation.shape}")
    k = axes.shape[0]
    if k == 1:
        return _twist(rotation, axes[0])[..., None]
    if k == 2:
        return _two_axes(rotation, axes[0], axes[1])
    return _three_axes(rotation, axes)


def clamp_to_limits(angles: np.ndarray, limits: np.ndarray) -> np.ndarray:
    """Angles (..., k) brought into ``limits`` (k, 2) [min, max] radians.

    Each angle is first replaced by its 2*pi equivalent nearest to the limit interval (so
    a decomposed -170 degrees meets a [0, 200] degree range as 190), then clipped.
    """
    angles = np.asarray(angles, dtype=np.float64)
    limits = np.asarray(limits, dtype=np.float64)
    lo, hi = limits[..., 0], limits[..., 1]
    # The unchanged angle comes first so that it wins ties.
    candidates = angles[..., None] + np.array([0.0, -2.0 * np.pi, 2.0 * np.pi])
    distance = np.maximum(lo[..., None] - candidates, 0.0) + np.maximum(
        candidates - hi[..., None], 0.0)
    best = np.take_along_axis(candidates, np.argmin(distance, axis=-1)[..., None], axis=-1)
    return np.clip(best[..., 0], lo, hi)


def _limit_excess(angles: np.ndarray, limits: np.ndarray) -> np.ndarray:
    """(...,) how far (radians, summed over the DOF) angles lie outside their limits,
    each taken at its 2 pi equivalent nearest to the interval."""
    lo, hi = limits[..., 0], limits[..., 1]
    candidates = angles[..., None] + np.array([0.0, -2.0 * np.pi, 2.0 * np.pi])
    distance = np.maximum(lo[..., None] - candidates, 0.0) + np.maximum(
        candidates - hi[..., None], 0.0)
    return distance.min(axis=-1).sum(axis=-1)


def decompose_within_limits(rotation: np.ndarray, axes: np.ndarray,
                            limits: np.ndarray) -> np.ndarray:
    """:func:`decompose` then :func:`clamp_to_limits`, choosing for three axes the set of
    angles (of the two that give the same rotation) that the limits clip least."""
    axes = _check_axes(axes)
    limits = np.asarray(limits, dtype=np.float64)
    first = decompose(rotation, axes)
    if axes.shape[0] != 3:
        return clamp_to_limits(first, limits)
    handed = np.sign(np.linalg.det(axes.T))
    second = wrap_angle(first * np.array([1.0, -1.0, 1.0]) + handed * np.pi)
    use_second = _limit_excess(second, limits) < _limit_excess(first, limits) - 1e-12
    best = np.where(use_second[..., None], second, first)
    return clamp_to_limits(best, limits)
