"""World poses of body segments along a motion: what a performer's sensors ride on.

The simulators' virtual performer (``mocapd.simulators.performer``) needs segment
poses over time and may not import the animation core; this is the core side: forward
kinematics of a DOF/GM motion (a BVH clip, a rendered scenario) at the named segments.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mocapd.animation.kinematics import forward_kinematics
from mocapd.animation.skeleton import Skeleton
from mocapd.rotations import matrix_to_quat


def segment_poses(skeleton: Skeleton, dof: np.ndarray, gm: np.ndarray,
                  segments: Sequence[str], chunk: int = 512) -> tuple[np.ndarray, np.ndarray]:
    """Positions (F, S, 3) and orientations (F, S, 4) of ``segments`` for a motion of
    ``dof`` (F, n_dof) and ``gm`` (F, 4, 4) frames (computed ``chunk`` frames at a time)."""
    dof = np.atleast_2d(np.asarray(dof, dtype=float))
    gm = np.asarray(gm, dtype=float).reshape(-1, 4, 4)
    if len(dof) != len(gm):
        raise ValueError(f"{len(dof)} DOF frames but {len(gm)} GM frames")
    nodes = np.array([skeleton.segment_node(s) for s in segments], dtype=np.intp)
    positions = np.empty((len(dof), len(nodes), 3))
    orientations = np.empty((len(dof), len(nodes), 4))
    for start in range(0, len(dof), chunk):
        stop = start + chunk
        g = forward_kinematics(skeleton, dof[start:stop], gm[start:stop])[:, nodes]
        positions[start:stop] = g[..., :3, 3]
        orientations[start:stop] = matrix_to_quat(g[..., :3, :3])
    return positions, orientations
