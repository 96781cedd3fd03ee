"""Bones: the BVH joints of a skeleton as a tree of rigid frames with local rotations.

A skeleton that :func:`mocapd.io.bvh.write_bvh` can write (the humanoid: the Global
Motion node as root and its 68 joints) is also a bone tree: bone ``i`` hangs from bone
``parents[i]`` at the constant translation ``offsets[i]`` and turns by a local rotation,
the product of its joint's DOF rotations in chain order. This is the ``bones`` field of
the protocol (``docs/protocol.md`` 4.1) and the source of outbound retargeting:

    world[0] = T(root_position) @ R(q[0])
    world[i] = world[parents[i]] @ T(offsets[i]) @ R(q[i])

``world[i]`` is the world transform of the joint's last node (all nodes of a joint share
one origin), so its translation is the daemon's joint position of that node.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from mocapd.animation.skeleton import Skeleton
from mocapd.io.bvh import BvhError, _bvh_layout
from mocapd.rotations import matrix_to_quat, matrix_to_quat_single, quat_to_matrix_batch

__all__ = ["BoneLayout", "BoneStream", "BoneTree", "bone_layout"]


@dataclass(frozen=True)
class BoneLayout:
    """The bone tree of a skeleton (parents first; bone 0 is the Global Motion root).

    Attributes:
        names: bone names (the root is the GM node's name, the others joint names).
        parents: (B,) parent bone, -1 for the root.
        offsets: (B, 3) metres, translation from the parent bone's frame (the root's:
            its rest position, for reference only).
        nodes: (B,) the skeleton node whose world frame the bone is (a joint's last node).
        dofs: (B, 3) DOF indices of each bone in chain order, -1 where a bone has fewer.
        end_sites: per bone the offsets of its leaf neutral nodes (BVH End Sites).
    """

    names: tuple[str, ...]
    parents: np.ndarray
    offsets: np.ndarray
    nodes: np.ndarray
    dofs: np.ndarray
    end_sites: tuple[tuple[np.ndarray, ...], ...]

    @property
    def n_bones(self) -> int:
        """Number of bones."""
        return len(self.names)

    def index(self, name: str) -> int:
        """Index of bone ``name``; KeyError listing a few names if absent."""
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no bone {name!r} (bones: {', '.join(self.names[:6])}, ...)") from None

    def closed_subset(self, names: Iterable[str]) -> np.ndarray:
        """Sorted indices of ``names`` and every ancestor of them (so FK stays exact)."""
        return _closed_subset(self.names, self.parents, names)


def _closed_subset(all_names: tuple[str, ...], parents: np.ndarray,
                   names: Iterable[str]) -> np.ndarray:
    keep: set[int] = set()
    for name in names:
        if name not in all_names:
            raise KeyError(f"no bone {name!r} (bones: {', '.join(all_names[:6])}, ...)")
        i = all_names.index(name)
        while i >= 0 and i not in keep:
            keep.add(i)
            i = int(parents[i])
    return np.array(sorted(keep), dtype=np.int64)


@dataclass(frozen=True)
class BoneTree:
    """The bone tree a skeleton message lists when the bones are of a target rig
    (``rig``: the rig map's name); see :class:`BoneLayout` for the fields."""

    names: tuple[str, ...]
    parents: np.ndarray
    offsets: np.ndarray
    nodes: np.ndarray
    rig: str | None = None


def bone_layout(skeleton: Skeleton) -> BoneLayout:
    """The bone tree of ``skeleton``; :class:`BvhError` if it is not one (see bvh.py)."""
    layout = _bvh_layout(skeleton)
    dofs = np.full((len(layout), 3), -1, dtype=np.int64)
    for i, bj in enumerate(layout):
        dofs[i, :len(bj.dofs)] = bj.dofs
    nodes = [skeleton.gm_node] + [int(skeleton.joint(bj.name).node) for bj in layout[1:]]
    return BoneLayout(
        names=tuple(bj.name for bj in layout),
        parents=np.array([bj.parent for bj in layout], dtype=np.int64),
        offsets=np.array([bj.offset for bj in layout], dtype=np.float64),
        nodes=np.array(nodes, dtype=np.int64),
        dofs=dofs,
        end_sites=tuple(tuple(e.copy() for e in bj.end_sites) for bj in layout),
    )


def _axis_quaternions(axes: np.ndarray, angles: np.ndarray) -> np.ndarray:
    half = 0.5 * angles
    out = np.empty((*angles.shape, 4))
    out[..., 0] = np.cos(half)
    out[..., 1:] = axes * np.sin(half)[..., None]
    return out


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], axis=-1)


class BoneStream:
    """The local bone rotations of one agent's postures, for all bones or a subset.

    ``indices`` are the bones sent (None: all); a subset is closed under ancestry.
    :meth:`compute` costs a few numpy operations per posture (no per-bone Python loop).
    With a ``retargeter`` (``mocapd.io.retarget.Retargeter``) the bones are the target
    rig's: ``tree`` lists them (rest offsets), the rotations turn the rig's rest pose.
    """

    def __init__(self, skeleton: Skeleton, subset: Iterable[str] | None = None,
                 retargeter: Any = None) -> None:
        self.layout = bone_layout(skeleton)
        self.retargeter = retargeter
        if retargeter is None:
            self.tree: BoneLayout | BoneTree = self.layout
            self.rig: str | None = None
        else:
            self.rig = retargeter.rig.name
            self.tree = BoneTree(tuple(retargeter.names), retargeter.parents,
                                 retargeter.offsets, self.layout.nodes[retargeter.sources],
                                 self.rig)
        self.subset = None if subset is None else list(subset)
        self.indices = None if subset is None else _closed_subset(
            self.tree.names, self.tree.parents, self.subset)
        #: the skeleton version this stream belongs to (a changed skeleton needs a new one)
        self.version = int(getattr(skeleton, "version", 0))
        dofs = self.layout.dofs[1:]
        self._valid = dofs >= 0
        self._dofs = np.where(self._valid, dofs, 0)
        axes = np.asarray(skeleton.dof_axes, dtype=np.float64)[self._dofs]
        self._axes = np.where(self._valid[..., None], axes, 0.0)
        self._root_offset = self.layout.offsets[0]

    @property
    def names(self) -> list[str]:
        """Names of the bones sent, in order."""
        names = self.tree.names
        return list(names) if self.indices is None else [names[i] for i in self.indices]

    def compute(self, dof: np.ndarray, gm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(root_position (3,), quaternions (n, 4) w,x,y,z)`` of one posture."""
        angles = np.where(self._valid, np.asarray(dof, dtype=np.float64)[self._dofs], 0.0)
        q = _axis_quaternions(self._axes, angles)  # padding: angle 0 -> identity
        joints = _qmul(_qmul(q[:, 0], q[:, 1]), q[:, 2])
        quats = np.empty((self.layout.n_bones, 4))
        quats[0] = matrix_to_quat_single(np.asarray(gm)[:3, :3])
        quats[1:] = joints
        # one sign per quaternion (w >= 0) so that clients see no flips
        quats *= np.where(quats[:, :1] < 0.0, -1.0, 1.0)
        root = np.asarray(gm)[:3, 3] + self._root_offset  # world = T(offset) @ gm
        if self.retargeter is not None:
            root, quats = self._on_rig(root, quats)
        if self.indices is not None:
            quats = quats[self.indices]
        return root, quats


    def _on_rig(self, root: np.ndarray, quats: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The native bones' posture carried over to the target rig."""
        lay = self.layout
        rotations = quat_to_matrix_batch(quats)
        world = np.zeros((lay.n_bones, 4, 4))
        world[:, 3, 3] = 1.0
        world[0, :3, :3], world[0, :3, 3] = rotations[0], root
        for i in range(1, lay.n_bones):
            parent = world[lay.parents[i]]
            world[i, :3, :3] = parent[:3, :3] @ rotations[i]
            world[i, :3, 3] = parent[:3, :3] @ lay.offsets[i] + parent[:3, 3]
        rig_rot, rig_pos = self.retargeter.solve(world[None])
        local = self.retargeter.locals(rig_rot)[0]
        return rig_pos[0, 0], matrix_to_quat(local)


def bones_available(skeleton: Skeleton) -> str | None:
    """None when ``skeleton`` has bones, else why not (one line)."""
    try:
        _bvh_layout(skeleton)
    except BvhError as exc:
        return str(exc)
    return None
