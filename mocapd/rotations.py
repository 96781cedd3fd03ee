"""Rotation algebra over numpy arrays: quaternions (w, x, y, z), 3x3 matrices, axis-angle.

Every generic function accepts a single value or a stack (leading axes broadcast), so
per-frame code can work on all sensors or all nodes at once. The per-frame fast paths
live here too, each beside the generic function it equals (tests in
``tests/mocap/test_mocap_perf_equivalence.py`` and
``tests/animation/test_perf_equivalence_core.py``): :func:`quat_to_matrix_batch` (a
stack in four numpy calls), :func:`matrix_to_quat_single` (one matrix on Python floats)
and the quaternion product matrices.
"""

from __future__ import annotations

import math

import numpy as np

EPS = 1e-12
_INF = math.inf


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternions; a zero quaternion becomes the identity."""
    q = np.asarray(q, dtype=float)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    out = np.where(n > EPS, q / np.where(n > EPS, n, 1.0), 0.0)
    out[..., 0] = np.where(n[..., 0] > EPS, out[..., 0], 1.0)
    return out


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b (apply b first, then a)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """The inverse of a unit quaternion."""
    q = np.array(q, dtype=float)
    q[..., 1:] *= -1.0
    return q


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions to (..., 3, 3) rotation matrices."""
    q = np.asarray(q, dtype=float)
    w, x, y, z = np.moveaxis(q, -1, 0)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    m = np.stack(
        [
            1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
            2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
            2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
        ],
        axis=-1,
    )
    return m.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices to (..., 4) unit quaternions with w >= 0."""
    m = np.asarray(m, dtype=float)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    # Four candidate solutions; take for each matrix the best-conditioned one.
    cand = np.stack(
        [
            np.stack([1 + m00 + m11 + m22, m[..., 2, 1] - m[..., 1, 2],
                      m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
            np.stack([m[..., 2, 1] - m[..., 1, 2], 1 + m00 - m11 - m22,
                      m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
            np.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0],
                      1 - m00 + m11 - m22, m[..., 1, 2] + m[..., 2, 1]], -1),
            np.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0],
                      m[..., 1, 2] + m[..., 2, 1], 1 - m00 - m11 + m22], -1),
        ],
        axis=-2,
    )
    diag = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22,
                     1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    best = np.argmax(diag, axis=-1)
    q = np.take_along_axis(cand, best[..., None, None], axis=-2)[..., 0, :]
    q = quat_normalize(q)
    return np.where(q[..., :1] < 0, -q, q)


def axis_angle_to_matrix(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotation matrices about unit ``axis`` (..., 3) by ``angle`` (...) radians (Rodrigues)."""
    axis = np.asarray(axis, dtype=float)
    angle = np.asarray(angle, dtype=float)
    x, y, z = np.moveaxis(axis, -1, 0)
    c, s = np.cos(angle), np.sin(angle)
    t = 1 - c
    m = np.stack(
        [
            t * x * x + c, t * x * y - s * z, t * x * z + s * y,
            t * x * y + s * z, t * y * y + c, t * y * z - s * x,
            t * x * z - s * y, t * y * z + s * x, t * z * z + c,
        ],
        axis=-1,
    )
    return m.reshape(np.broadcast_shapes(axis.shape[:-1], angle.shape) + (3, 3))


def rotvec_to_matrix(v: np.ndarray) -> np.ndarray:
    """Rotation vectors (axis * angle, (..., 3)) to (..., 3, 3) matrices."""
    v = np.asarray(v, dtype=float)
    angle = np.linalg.norm(v, axis=-1)
    safe = np.where(angle > EPS, angle, 1.0)
    axis = np.where(angle[..., None] > EPS, v / safe[..., None], np.array([1.0, 0.0, 0.0]))
    return axis_angle_to_matrix(axis, angle)


def matrix_to_rotvec(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices to rotation vectors with angle in [0, pi]."""
    q = matrix_to_quat(m)
    return quat_to_rotvec(q)


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Unit quaternions to rotation vectors with angle in [0, pi] (q and -q agree)."""
    q = np.asarray(q, dtype=float)
    q = np.where(q[..., :1] < 0, -q, q)
    s = np.linalg.norm(q[..., 1:], axis=-1)
    angle = 2.0 * np.arctan2(s, q[..., 0])
    scale = np.where(s > EPS, angle / np.where(s > EPS, s, 1.0), 2.0)
    return q[..., 1:] * scale[..., None]


def rotvec_to_quat(v: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) to unit quaternions."""
    v = np.asarray(v, dtype=float)
    angle = np.linalg.norm(v, axis=-1)
    half = 0.5 * angle
    k = np.where(angle > EPS, np.sin(half) / np.where(angle > EPS, angle, 1.0), 0.5)
    return np.concatenate([np.cos(half)[..., None], v * k[..., None]], axis=-1)


def zyx_euler_to_quat(angles: np.ndarray) -> np.ndarray:
    """(..., 3) angles (radians) about Z, then the new Y, then the new X -> quaternions.

    The rotation ``Rz(a0) Ry(a1) Rx(a2)``: the azimuth, elevation, roll convention of
    the magnetic trackers (``docs/devices/flock.md``, ``docs/devices/fastrak.md``).
    """
    half = 0.5 * np.asarray(angles, dtype=float)
    c, s = np.cos(half), np.sin(half)
    cz, cy, cx = c[..., 0], c[..., 1], c[..., 2]
    sz, sy, sx = s[..., 0], s[..., 1], s[..., 2]
    return np.stack(
        [
            cz * cy * cx + sz * sy * sx,
            cz * cy * sx - sz * sy * cx,
            cz * sy * cx + sz * cy * sx,
            sz * cy * cx - cz * sy * sx,
        ],
        axis=-1,
    )


def translation_matrix(t: np.ndarray) -> np.ndarray:
    """(..., 3) translations to (..., 4, 4) homogeneous matrices."""
    t = np.asarray(t, dtype=float)
    m = np.broadcast_to(np.eye(4), t.shape[:-1] + (4, 4)).copy()
    m[..., :3, 3] = t
    return m


def rigid_matrix(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """4x4 homogeneous matrices from (..., 3, 3) rotations and (..., 3) translations."""
    rotation = np.asarray(rotation, dtype=float)
    translation = np.asarray(translation, dtype=float)
    shape = np.broadcast_shapes(rotation.shape[:-2], translation.shape[:-1])
    m = np.zeros(shape + (4, 4))
    m[..., :3, :3] = rotation
    m[..., :3, 3] = translation
    m[..., 3, 3] = 1.0
    return m


def rigid_inverse(m: np.ndarray) -> np.ndarray:
    """Inverse of rigid 4x4 transforms (rotation transposed, translation rotated back)."""
    m = np.asarray(m, dtype=float)
    r_t = np.swapaxes(m[..., :3, :3], -1, -2)
    t = -np.einsum("...ij,...j->...i", r_t, m[..., :3, 3])
    return rigid_matrix(r_t, t)


# -- per-frame fast paths -----------------------------------------------------------

def quat_left_product_matrix(a: np.ndarray) -> np.ndarray:
    """(4, 4) ``L`` with ``L @ b = a * b`` (Hamilton product, w x y z)."""
    w, x, y, z = a
    return np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])


def quat_right_product_matrices(b: np.ndarray) -> np.ndarray:
    """(N, 4, 4) ``R`` with ``R[i] @ a = a * b[i]`` (Hamilton product, w x y z)."""
    w, x, y, z = np.moveaxis(np.asarray(b, dtype=float), -1, 0)
    return np.stack([np.stack([w, -x, -y, -z], -1), np.stack([x, w, z, -y], -1),
                     np.stack([y, -z, w, x], -1), np.stack([z, y, -x, w], -1)], -2)


# Rotation matrix entries (flattened) as a linear map of the products q_i q_j.
_QUAT_PRODUCT_COEF = np.zeros((4, 4, 9))
for _entry, _terms in enumerate((
        ((2, 2, -2), (3, 3, -2)), ((1, 2, 2), (0, 3, -2)), ((1, 3, 2), (0, 2, 2)),
        ((1, 2, 2), (0, 3, 2)), ((1, 1, -2), (3, 3, -2)), ((2, 3, 2), (0, 1, -2)),
        ((1, 3, 2), (0, 2, -2)), ((2, 3, 2), (0, 1, 2)), ((1, 1, -2), (2, 2, -2)))):
    for _i, _j, _c in _terms:
        _QUAT_PRODUCT_COEF[_i, _j, _entry] = _c
_QUAT_PRODUCT_COEF = _QUAT_PRODUCT_COEF.reshape(16, 9)
_IDENTITY_FLAT = np.eye(3).reshape(9)


def quat_to_matrix_batch(q: np.ndarray) -> np.ndarray:
    """(N, 4) or (N, 4, 1) unit quaternions to (N, 3, 3) matrices in four numpy calls.

    The same matrices as :func:`quat_to_matrix` (to rounding), for the
    per-frame path where that generic helper's call count dominates.
    """
    column = q if q.ndim == 3 else q[:, :, None]
    outer = column * column.transpose(0, 2, 1)
    m = outer.reshape(len(q), 16) @ _QUAT_PRODUCT_COEF
    m += _IDENTITY_FLAT
    return m.reshape(len(q), 3, 3)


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
    d0, d1 = 1 + m00 + m11 + m22, 1 + m00 - m11 - m22
    d2, d3 = 1 - m00 + m11 - m22, 1 - m00 - m11 + m22
    # the first of equal maxima, as argmax (a NaN never replaces the best so far), in
    # comparisons: once per published posture, where a max() with a key costs more
    best, top = 0, d0
    if d1 > top:
        best, top = 1, d1
    if d2 > top:
        best, top = 2, d2
    if d3 > top:
        best = 3
    if best == 0:
        q0, q1, q2, q3 = d0, m21 - m12, m02 - m20, m10 - m01
    elif best == 1:
        q0, q1, q2, q3 = m21 - m12, d1, m01 + m10, m02 + m20
    elif best == 2:
        q0, q1, q2, q3 = m02 - m20, m01 + m10, d2, m12 + m21
    else:
        q0, q1, q2, q3 = m10 - m01, m02 + m20, m12 + m21, d3
    norm = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
    if not EPS < norm < _INF:  # finite and not degenerate (NaN fails both)
        return None
    if q0 < 0:
        norm = -norm
    return (q0 / norm, q1 / norm, q2 / norm, q3 / norm)
