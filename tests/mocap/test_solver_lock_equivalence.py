"""The solver against a frozen copy of itself from before its per-frame buffers and the
usual frame's fast check (``reference_solver_lock``: with the gimbal-lock handling the
older ``reference_solver`` lacks).

Same DOF values (within 1e-12 rad) and the same refusals with the lock handling on, over
poses near a shoulder's and a hip's lock, exactly at it, random and arbitrary
orientations, held sensors, a NaN reading, a ``lock_resolution`` changed between frames,
and with or without the location segment.
"""

import numpy as np
import pytest
import reference_solver_lock
import solver_poses

from mocapd.mocap.placement import load_profile
from mocapd.mocap.solver import DEFAULT_LOCK_RESOLUTION, OrientationSolver

SEGMENTS = load_profile("default-12").segments
ATOL = 1e-12


def _frames(skeleton, nodes, rng, n):
    """Near-lock poses (offsets down to 0), small steps, random poses, arbitrary
    orientations."""
    return solver_poses.frames(skeleton, nodes, rng, n,
                               cycle=("random", "step", "step", "same", "arbitrary"),
                               step=0.01, lock_at=(1, 2, 3, 4), lock_exponents=(-9, -2),
                               exact_lock_every=7)


@pytest.mark.parametrize("location", ["pelvis", None])
@pytest.mark.parametrize("lock", [DEFAULT_LOCK_RESOLUTION, 0.02])
def test_solver_equals_the_frozen_copy_near_gimbal_lock(skeleton, location, lock):
    rng = np.random.default_rng(31)
    kw = dict(location_segment=location, max_step=np.radians(45.0), lock_resolution=lock)
    new = OrientationSolver(skeleton, SEGMENTS, **kw)
    old = reference_solver_lock.OrientationSolver(skeleton, SEGMENTS, **kw)
    frames = _frames(skeleton, new.nodes, rng, 400)
    for k, rot, gm_rot, free, held in solver_poses.inputs(
            frames, rng, len(new.scope_dof), held_every=9, nan_every=53):
        if k == 200:                           # the parameter changed at run time
            new.lock_resolution = old.lock_resolution = 2.0 * lock
        if k == 300:
            new.lock_resolution = old.lock_resolution = 0.0
        got = new.solve(rot, gm_rot, free, held)
        want = old.solve(rot, gm_rot, free, held)
        np.testing.assert_allclose(got, want, rtol=0.0, atol=ATOL, equal_nan=True)
        np.testing.assert_array_equal(new.refused_now, old.refused_now)
        assert new.refused == old.refused
        # the same input again (the loop faster than the device)
        np.testing.assert_allclose(new.solve(rot, gm_rot, free, held),
                                   old.solve(rot, gm_rot, free, held),
                                   rtol=0.0, atol=ATOL, equal_nan=True)


def test_solver_returns_arrays_of_its_own(skeleton):
    """The buffers made once never leak: a kept result stays as it was."""
    rng = np.random.default_rng(32)
    new = OrientationSolver(skeleton, SEGMENTS, max_step=np.radians(45.0))
    old = reference_solver_lock.OrientationSolver(skeleton, SEGMENTS,
                                                  max_step=np.radians(45.0))
    kept_new, kept_old = [], []
    for rot, gm_rot in _frames(skeleton, new.nodes, rng, 60):
        kept_new.append(new.solve(rot, gm_rot))
        kept_old.append(old.solve(rot, gm_rot))
    np.testing.assert_allclose(kept_new, kept_old, rtol=0.0, atol=ATOL)
