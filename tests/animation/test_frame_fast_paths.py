"""The per-frame fast paths of the animation core give what the general routines give.

- ``KinematicState.update`` on float64 arrays with an affine GM takes a preallocated
  path (the locals kept between frames, the global transforms squared on first read):
  equal to ``forward_kinematics`` and to the node-by-node definition, also after a
  non-affine GM, and what it handed out for one frame is not changed by the next.
"""

from __future__ import annotations

import numpy as np
import pytest

from mocapd.animation.kinematics import KinematicState, forward_kinematics, local_transforms
from mocapd.models.humanoid import build_humanoid
from mocapd.rotations import quat_to_matrix

RNG = np.random.default_rng(20261223)


@pytest.fixture(scope="module")
def human():
    return build_humanoid()


def _random_gm() -> np.ndarray:
    q = RNG.normal(size=4)
    gm = np.eye(4)
    gm[:3, :3] = quat_to_matrix(q / np.linalg.norm(q))
    gm[:3, 3] = RNG.normal(size=3)
    return gm


def _reference_globals(skel, dof: np.ndarray, gm: np.ndarray) -> np.ndarray:
    """Parents before children, one product per node, from the local transforms."""
    local = local_transforms(skel, dof, gm)
    g = np.empty_like(local)
    for i in range(skel.n_nodes):
        p = skel.parents[i]
        g[i] = local[i] if p < 0 else g[p] @ local[i]
    return g


def test_kinematic_state_fast_update_equals_the_general_routines(human) -> None:
    lo, hi = human.dof_limits.T
    state = KinematicState(human)
    kept = []
    for frame in range(12):
        dof = RNG.uniform(lo, hi)
        gm = _random_gm()
        if frame == 5:  # a projective GM: the general path, then back to the fast one
            gm[3] = (0.01, 0.0, 0.0, 1.0)
        # as lists on odd frames: through the input checks, the same result
        state.update(dof.tolist() if frame % 2 else dof, gm.tolist() if frame % 2 else gm)
        want = forward_kinematics(human, dof, gm)
        np.testing.assert_allclose(want, _reference_globals(human, dof, gm), rtol=0,
                                   atol=1e-12)
        positions = state.joint_positions()  # read before the square array exists
        index = int(RNG.integers(human.n_nodes))
        np.testing.assert_array_equal(state.node_global(index), want[index])
        np.testing.assert_array_equal(positions, want[:, :3, 3])
        np.testing.assert_array_equal(state.global_, want)
        np.testing.assert_array_equal(state.local, local_transforms(human, dof, gm))
        np.testing.assert_array_equal(state.dof, dof)
        np.testing.assert_array_equal(state.gm, gm)
        kept.append((positions, state.global_, state.local, want))
    # what one frame handed out stays that frame's (the arrays are the caller's)
    for positions, global_, local, want in kept:
        np.testing.assert_array_equal(positions, want[:, :3, 3])
        np.testing.assert_array_equal(global_, want)
    assert not np.array_equal(kept[0][2], kept[1][2])


def test_kinematic_state_node_global_negative_index_is_the_last_node(human) -> None:
    state = KinematicState(human)
    state.update(RNG.uniform(*human.dof_limits.T), _random_gm())
    np.testing.assert_array_equal(state.node_global(-1), state.global_[-1])
