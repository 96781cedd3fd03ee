"""Forward kinematics of the ``bones`` field for clients (numpy only).

A posture that carries bones (``docs/protocol.md`` 4.1, schema 1.1) gives every bone's
local rotation; the skeleton message gives the bone tree once (4.2). With both, a client
rebuilds the world frame of every bone without knowing DOF axes or node offsets::

    world[root] = T(bones_root) @ R(q[root])
    world[i]    = world[parent[i]] @ T(bone_offsets[i]) @ R(q[i])

The translation of ``world[i]`` is the daemon's joint position of node ``bone_nodes[i]``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mocapd.protocol.schema import ProtocolError
from mocapd.rotations import quat_to_matrix_batch

__all__ = ["bone_transforms", "forward_kinematics"]


def bone_transforms(skeleton_message: Any, posture: Any) -> np.ndarray:
    """(n, 4, 4) float64 world transforms of the bones ``posture`` carries, in its order.

    ``skeleton_message`` is a :class:`~mocapd.protocol.SkeletonMessage` with bones,
    ``posture`` a :class:`~mocapd.protocol.PostureMessage` with bones (a subset is closed
    under ancestry, so every bone sent finds its parent). ProtocolError names what is
    missing or inconsistent.
    """
    info = getattr(skeleton_message, "bones", None)
    if info is None:
        raise ProtocolError("bone_names", "the skeleton message lists no bones")
    if getattr(posture, "bones", None) is None:
        raise ProtocolError("bones", "the posture carries no bones (set_bones, docs/protocol.md)")
    rig = getattr(posture, "bones_rig", None)
    if rig != info.rig:
        raise ProtocolError("bones_rig", f"the posture's bones are of {rig or 'the skeleton'}, "
                                         f"the skeleton message lists those of "
                                         f"{info.rig or 'the skeleton'} (a newer one is due)")
    q = np.asarray(posture.bones, dtype=np.float64)
    indices = posture.bone_indices
    indices = np.arange(info.n_bones) if indices is None else np.asarray(indices)
    if indices.shape != (q.shape[0],) or (indices.size and indices.max() >= info.n_bones):
        raise ProtocolError("bone_indices", f"{q.shape[0]} bones do not fit the skeleton's "
                                            f"{info.n_bones}")
    where = np.full(info.n_bones, -1)
    where[indices] = np.arange(indices.size)
    rotations = quat_to_matrix_batch(q / np.linalg.norm(q, axis=1, keepdims=True))
    out = np.zeros((indices.size, 4, 4))
    out[:, 3, 3] = 1.0
    offsets = np.asarray(info.offsets, dtype=np.float64)
    for k, bone in enumerate(indices):
        parent = int(info.parents[bone])
        if parent < 0:
            out[k, :3, :3] = rotations[k]
            out[k, :3, 3] = np.asarray(posture.bones_root, dtype=np.float64)
            continue
        p = where[parent]
        if p < 0 or p >= k:
            raise ProtocolError("bone_indices", f"bone {info.names[bone]} is sent without its "
                                                f"parent {info.names[parent]}")
        out[k, :3, :3] = out[p, :3, :3] @ rotations[k]
        out[k, :3, 3] = out[p, :3, :3] @ offsets[bone] + out[p, :3, 3]
    return out


def forward_kinematics(skeleton_message: Any, posture: Any) -> np.ndarray:
    """(n, 3) world positions (metres) of the bones ``posture`` carries (see
    :func:`bone_transforms`); bone ``k`` is node ``skeleton.bones.nodes[index k]``."""
    return bone_transforms(skeleton_message, posture)[:, :3, 3]
