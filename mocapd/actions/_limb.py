"""Analytic limb kinematics shared by the walk and reach actions.

Two pieces, both made once per skeleton and cheap per frame:

- :class:`JointAngles` splits a rotation onto a 3-DOF joint's axes (exact Tait-Bryan
  angles, as :func:`mocapd.animation.joint_decomposition.decompose`), picks of the two
  equivalent angle triples the one nearer to the joint limits and clamps it;
- :class:`TwoBoneLimb` is the analytic two-bone inverse kinematics of a limb whose root
  is a 3-DOF joint (hip, shoulder) and whose middle is a hinge (knee, elbow): the law of
  cosines gives the hinge angle, and a "pole" direction (where the knee or elbow should
  point) fixes the swivel of the limb about the root-target line.

Frames: a limb's *root frame* is the frame of its root joint before the joint's own
rotation (its parent's frame moved by the joint offset); targets and poles are given in
it. The limb is straight at rest (the humanoid's legs and arms are), the bones lie in
the plane perpendicular to the hinge axis, and the DOF between root and hinge (thigh or
arm twist) and the hinge joint's other DOF (about the bone) stay at 0.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from mocapd.animation.kinematics import forward_kinematics

__all__ = ["JointAngles", "Rows", "TwoBoneLimb", "apply", "apply_t", "axis_matrix", "mul",
           "mul_tn", "root_frame", "rotate_by", "turn_about"]

_TWO_PI = 2.0 * math.pi


#: A 3x3 matrix as three rows of floats: the per-frame math of these small limbs runs
#: on Python floats, several times faster than numpy on 3-vectors.
Rows = list[list[float]]


def axis_matrix(axis: np.ndarray | tuple[float, float, float], angle: float) -> Rows:
    """The 3x3 rotation (rows) about unit ``axis`` by ``angle`` (Rodrigues)."""
    x, y, z = float(axis[0]), float(axis[1]), float(axis[2])
    c, s = math.cos(angle), math.sin(angle)
    t = 1.0 - c
    return [
        [t * x * x + c, t * x * y - s * z, t * x * z + s * y],
        [t * x * y + s * z, t * y * y + c, t * y * z - s * x],
        [t * x * z - s * y, t * y * z + s * x, t * z * z + c],
    ]


def rotate_by(rot: Rows, axis: tuple[float, float, float], angle: float) -> Rows:
    """``rot @ R(axis, angle)``: in place for a signed coordinate axis, else a product."""
    for k in range(3):
        if abs(axis[k]) == 1.0:
            turn_about(rot, k, axis[k] * angle)
            return rot
    return mul(rot, axis_matrix(axis, angle))


def turn_about(rot: Rows, axis: int, angle: float) -> None:
    """``rot <- rot @ R(e_axis, angle)`` in place, for a coordinate axis (0, 1, 2)."""
    if angle == 0.0:
        return
    c, s = math.cos(angle), math.sin(angle)
    i, j = ((1, 2), (2, 0), (0, 1))[axis]
    for row in rot:
        a, b = row[i], row[j]
        row[i], row[j] = c * a + s * b, c * b - s * a


def mul(a: Rows, b: Rows) -> Rows:
    """The product ``a @ b`` of two 3x3 row matrices."""
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = a
    (b00, b01, b02), (b10, b11, b12), (b20, b21, b22) = b
    return [
        [a00 * b00 + a01 * b10 + a02 * b20, a00 * b01 + a01 * b11 + a02 * b21,
         a00 * b02 + a01 * b12 + a02 * b22],
        [a10 * b00 + a11 * b10 + a12 * b20, a10 * b01 + a11 * b11 + a12 * b21,
         a10 * b02 + a11 * b12 + a12 * b22],
        [a20 * b00 + a21 * b10 + a22 * b20, a20 * b01 + a21 * b11 + a22 * b21,
         a20 * b02 + a21 * b12 + a22 * b22],
    ]


def mul_tn(a: Rows, b: Rows) -> Rows:
    """The product ``a.T @ b`` of two 3x3 row matrices."""
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = a
    (b00, b01, b02), (b10, b11, b12), (b20, b21, b22) = b
    return [
        [a00 * b00 + a10 * b10 + a20 * b20, a00 * b01 + a10 * b11 + a20 * b21,
         a00 * b02 + a10 * b12 + a20 * b22],
        [a01 * b00 + a11 * b10 + a21 * b20, a01 * b01 + a11 * b11 + a21 * b21,
         a01 * b02 + a11 * b12 + a21 * b22],
        [a02 * b00 + a12 * b10 + a22 * b20, a02 * b01 + a12 * b11 + a22 * b21,
         a02 * b02 + a12 * b12 + a22 * b22],
    ]


def apply(a: Rows, v: tuple[float, float, float]) -> tuple[float, float, float]:
    """``a @ v``."""
    x, y, z = v
    r0, r1, r2 = a
    return (r0[0] * x + r0[1] * y + r0[2] * z, r1[0] * x + r1[1] * y + r1[2] * z,
            r2[0] * x + r2[1] * y + r2[2] * z)


def apply_t(a: Rows, v: tuple[float, float, float]) -> tuple[float, float, float]:
    """``a.T @ v``."""
    x, y, z = v
    r0, r1, r2 = a
    return (r0[0] * x + r1[0] * y + r2[0] * z, r0[1] * x + r1[1] * y + r2[1] * z,
            r0[2] * x + r1[2] * y + r2[2] * z)


def _wrap(a: float) -> float:
    """``a`` wrapped to (-pi, pi]."""
    return a - _TWO_PI * math.ceil((a - math.pi) / _TWO_PI) if abs(a) > math.pi else a


def _nearest(angle: float, lo: float, hi: float) -> tuple[float, float]:
    """(the 2 pi equivalent of ``angle`` nearest to [lo, hi], its distance outside)."""
    best, best_out = angle, math.inf
    for cand in (angle, angle - _TWO_PI, angle + _TWO_PI):
        out = max(lo - cand, 0.0) + max(cand - hi, 0.0)
        if out < best_out:
            best, best_out = cand, out
    return best, best_out


def root_frame(skeleton: Any, joint: str) -> tuple[int, np.ndarray]:
    """``(parent node, offset)`` of a joint: its root frame is parent global @ offset."""
    first = int(skeleton.dof_node[skeleton.joint(joint).dofs[0]])
    return int(skeleton.parents[first]), np.array(skeleton.local_offsets[first])


class JointAngles:
    """Angles of a 3-DOF joint (or of three DOF in a row) from its rotation, in limits.

    ``R = R(a0, t0) R(a1, t1) R(a2, t2)`` for the joint's three orthonormal axes (chain
    order). Both angle triples giving ``R`` are tried, ``(t0, t1, t2)`` and
    ``(t0 + pi, pi - t1, t2 + pi)``; the one nearer to the limits is kept and clamped.
    """

    def __init__(self, skeleton: Any, joint: str | list[str]) -> None:
        if isinstance(joint, str):
            dofs = np.asarray(skeleton.joint(joint).dofs)
        else:  # consecutive DOF of several joints, with no rotation between them
            dofs = np.asarray([skeleton.dof_index(name) for name in joint])
        if dofs.size != 3:
            raise ValueError(f"{joint}: three DOF are needed, there are {dofs.size}")
        axes = np.asarray(skeleton.dof_axes)[dofs]
        if not np.allclose(axes @ axes.T, np.eye(3), atol=1e-9):
            raise ValueError(f"{joint}: the axes are not orthonormal")
        self.dofs = dofs
        self.axes = axes
        self.basis = axes.T.copy()
        self.basis_t = axes.copy()
        self.handed = float(np.sign(np.linalg.det(self.basis)))
        self.limits = np.asarray(skeleton.dof_limits)[dofs].copy()
        self._lims = [(float(lo), float(hi)) for lo, hi in self.limits]
        self._within_pi = all(-math.pi <= lo and hi <= math.pi for lo, hi in self._lims)
        # B^T R B picks and signs entries of R when the axes are coordinate axes.
        self._perm: list[tuple[int, float]] | None = None
        if np.all(np.isclose(np.abs(axes), 1.0) | np.isclose(axes, 0.0)):
            self._perm = [(int(np.argmax(np.abs(a))), float(np.sign(a[np.argmax(np.abs(a))])))
                          for a in axes]

    def angles(self, rotation: Rows | np.ndarray) -> tuple[list[float], bool]:
        """``([t0, t1, t2], clamped)``: the joint's angles for ``rotation`` (3x3)."""
        angles, outside = self.fit(rotation)
        return angles, outside > 1e-9

    def fit(self, rotation: Rows | np.ndarray) -> tuple[list[float], float]:
        """``([t0, t1, t2], outside)``: the clamped angles and how far (rad, summed over
        the DOF) the exact ones lay outside the limits."""
        if self._perm is not None:
            rows = rotation.tolist() if isinstance(rotation, np.ndarray) else rotation
            r = [[si * sj * rows[i][j] for j, sj in self._perm] for i, si in self._perm]
        else:
            r = (self.basis_t @ np.asarray(rotation) @ self.basis).tolist()
        cos_b = math.hypot(r[0][0], r[0][1])
        b = math.atan2(r[0][2], cos_b)
        if cos_b < 1e-9:
            a, c = math.atan2(r[2][1], r[1][1]), 0.0
        else:
            a = math.atan2(-r[1][2], r[2][2])
            c = math.atan2(-r[0][1], r[0][0])
        h = self.handed
        first = [h * a, h * b, h * c]
        (lo0, hi0), (lo1, hi1), (lo2, hi2) = self._lims
        if (lo0 <= first[0] <= hi0 and lo1 <= first[1] <= hi1 and lo2 <= first[2] <= hi2):
            return first, 0.0
        second = [_wrap(h * a + math.pi), _wrap(math.pi - h * b), _wrap(h * c + math.pi)]
        best: list[float] = []
        best_out = math.inf
        for cand in (first, second):
            if self._within_pi:  # angles in (-pi, pi] are their own nearest equivalents
                chosen = cand
                out = (max(lo0 - cand[0], 0.0) + max(cand[0] - hi0, 0.0)
                       + max(lo1 - cand[1], 0.0) + max(cand[1] - hi1, 0.0)
                       + max(lo2 - cand[2], 0.0) + max(cand[2] - hi2, 0.0))
            else:
                chosen, out = [], 0.0
                for value, (lo, hi) in zip(cand, self._lims, strict=True):
                    v, o = _nearest(value, lo, hi)
                    chosen.append(v)
                    out += o
            if out < best_out - 1e-12:
                best, best_out = chosen, out
        if best_out > 0.0:
            best = [min(max(v, lo), hi) for v, (lo, hi) in zip(best, self._lims, strict=True)]
        return best, best_out

    def matrix(self, angles: list[float]) -> Rows:
        """``R(a0, t0) R(a1, t1) R(a2, t2)`` (rows)."""
        a = self.axes
        return mul(mul(axis_matrix(a[0], angles[0]), axis_matrix(a[1], angles[1])),
                   axis_matrix(a[2], angles[2]))


class TwoBoneLimb:
    """Two-bone IK of a limb: a 3-DOF root joint, a twist, a hinge, an end node.

    ``root`` (``l_hip``, ``l_shoulder``), ``hinge`` (``l_knee``, ``l_elbow``: its first DOF
    is the hinge), ``end`` the joint or node whose origin is the limb's end (``l_ankle``,
    ``l_wrist``). Vectors are in the root frame (see the module docstring).
    """

    def __init__(self, skeleton: Any, root: str, hinge: str, end: str) -> None:
        rest = skeleton.rest_posture()
        g = forward_kinematics(skeleton, rest.dof, np.eye(4))
        parent, offset = root_frame(skeleton, root)
        frame = g[parent] @ offset
        inv_rot = frame[:3, :3].T
        hinge_joint = skeleton.joint(hinge)
        hinge_dof = int(hinge_joint.dofs[0])
        hinge_node = int(skeleton.dof_node[hinge_dof])
        end_node = (int(skeleton.joint(end).dofs[0]) if skeleton.has_joint(end) else None)
        end_node = (int(skeleton.dof_node[end_node]) if end_node is not None
                    else skeleton.node_index(end))
        p_root = frame[:3, 3]
        p_mid = g[hinge_node][:3, 3]
        p_end = g[end_node][:3, 3]
        self.upper = inv_rot @ (p_mid - p_root)
        self.lower = inv_rot @ (p_end - p_mid)
        self.hinge_axis = inv_rot @ g[hinge_node][:3, :3] @ np.asarray(
            skeleton.dof_axes[hinge_dof])
        self.l1 = float(np.linalg.norm(self.upper))
        self.l2 = float(np.linalg.norm(self.lower))
        if abs(float(self.upper @ self.hinge_axis)) > 1e-9 or abs(
                float(self.lower @ self.hinge_axis)) > 1e-9:
            raise ValueError(f"{root}-{hinge}: the bones are not perpendicular to the hinge")
        straight = float(self.upper @ self.lower) / (self.l1 * self.l2)
        if straight < 1.0 - 1e-9:
            raise ValueError(f"{root}-{hinge}: the limb is not straight at rest")
        self.reach = self.l1 + self.l2
        self.hinge_dof = hinge_dof
        self.hinge_limits = (float(skeleton.dof_limits[hinge_dof, 0]),
                             float(skeleton.dof_limits[hinge_dof, 1]))
        self.root_angles = JointAngles(skeleton, root)
        k = _skew(self.hinge_axis)
        self._k_lower = k @ self.lower
        self._k2_lower = k @ self._k_lower
        # The side of the root-end line the middle joint lies on, for a positive bend.
        e = self.end_point(1.0)
        self._side = 1.0 if float(np.cross(self.hinge_axis, e) @ self.upper) > 0 else -1.0
        self._axis = tuple(float(v) for v in self.hinge_axis)
        self._sums = (tuple(float(v) for v in self.upper + self.lower),
                      tuple(float(v) for v in self._k_lower),
                      tuple(float(v) for v in self._k2_lower))

    def end_point(self, hinge: float) -> np.ndarray:
        """The end's position in the root frame for the root at rest, hinge bent."""
        return self.upper + self.lower + math.sin(hinge) * self._k_lower + (
            1.0 - math.cos(hinge)) * self._k2_lower

    def hinge_for(self, distance: float) -> float:
        """The hinge angle that puts the end at ``distance`` from the root (clamped)."""
        l1, l2 = self.l1, self.l2
        cos_t = (distance * distance - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
        t = math.acos(min(1.0, max(-1.0, cos_t)))
        lo, hi = self.hinge_limits
        return min(max(t, lo), hi)

    def solve(self, target: np.ndarray | tuple[float, float, float],
              pole: np.ndarray | tuple[float, float, float],
              swivel: float = 0.0) -> tuple[Rows, float, bool]:
        """``(root rotation (rows), hinge angle, reached)`` putting the end at ``target``.

        ``pole``: the direction the middle joint should point to, away from the
        root-target line; ``swivel`` turns that direction further about the line (rad,
        right-handed about the root-to-target direction). A target out of reach gets
        the limb at full stretch (or as far as the hinge limits allow) pointing at it,
        and ``reached`` False.
        """
        tx, ty, tz = float(target[0]), float(target[1]), float(target[2])
        dist = math.sqrt(tx * tx + ty * ty + tz * tz)
        if dist < 1e-9:
            tx, ty, tz, dist = 0.0, -1e-9, 0.0, 1e-9
        hinge = self.hinge_for(dist)
        s, c1 = math.sin(hinge), 1.0 - math.cos(hinge)
        (ux, uy, uz), (kx, ky, kz), (qx, qy, qz) = self._sums
        ex, ey, ez = ux + s * kx + c1 * qx, uy + s * ky + c1 * qy, uz + s * kz + c1 * qz
        e_len = math.sqrt(ex * ex + ey * ey + ez * ez)
        reached = abs(e_len - dist) <= 1e-9
        ex, ey, ez = ex / e_len, ey / e_len, ez / e_len
        dx, dy, dz = tx / dist, ty / dist, tz / dist
        ax, ay, az = self._axis
        side = self._side
        # the middle joint's side of the root-end line, at rest and wanted
        lx, ly, lz = (side * (ay * ez - az * ey), side * (az * ex - ax * ez),
                      side * (ax * ey - ay * ex))
        px, py, pz = float(pole[0]), float(pole[1]), float(pole[2])
        along = px * dx + py * dy + pz * dz
        wx, wy, wz = px - along * dx, py - along * dy, pz - along * dz
        n = math.sqrt(wx * wx + wy * wy + wz * wz)
        if n < 1e-9:  # the pole along the target: bend about the hinge's rest axis
            wx, wy, wz = dy * az - dz * ay, dz * ax - dx * az, dx * ay - dy * ax
            n = math.sqrt(wx * wx + wy * wy + wz * wz)
            if n < 1e-9:
                wx, wy, wz, n = dy, -dx, 0.0, math.hypot(dx, dy) or 1.0
        wx, wy, wz = wx / n, wy / n, wz / n
        # third axes: d x w and e x l
        mx, my, mz = dy * wz - dz * wy, dz * wx - dx * wz, dx * wy - dy * wx
        if swivel:
            cw, sw = math.cos(swivel), math.sin(swivel)
            wx, wy, wz, mx, my, mz = (cw * wx + sw * mx, cw * wy + sw * my, cw * wz + sw * mz,
                                      cw * mx - sw * wx, cw * my - sw * wy, cw * mz - sw * wz)
        nx, ny, nz = ey * lz - ez * ly, ez * lx - ex * lz, ex * ly - ey * lx
        rotation = [
            [dx * ex + wx * lx + mx * nx, dx * ey + wx * ly + mx * ny,
             dx * ez + wx * lz + mx * nz],
            [dy * ex + wy * lx + my * nx, dy * ey + wy * ly + my * ny,
             dy * ez + wy * lz + my * nz],
            [dz * ex + wz * lx + mz * nx, dz * ey + wz * ly + mz * ny,
             dz * ez + wz * lz + mz * nz],
        ]
        return rotation, hinge, reached


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
