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

from mocapd.animation.kinematics import forward_kinematics
from mocapd.mocap.placement import load_profile
from mocapd.mocap.solver import DEFAULT_LOCK_RESOLUTION, DEFAULT_ZERO_SHARE, OrientationSolver
from mocapd.rotations import rotvec_to_matrix

SEGMENTS = load_profile("default-12").segments
ATOL = 1e-12
LOCK_DOF = ("l_shoulder_abduction", "r_shoulder_abduction", "l_hip_abduction")


def _frames(skeleton, nodes, rng, n):
    """Segment rotations: near-lock poses (offsets down to 0), small steps, random poses,
    arbitrary orientations."""
    lim = skeleton.dof_limits
    lock = [skeleton.dof_index(name) for name in LOCK_DOF]
    # the joints the solver leaves at rest stay there: the lock is the fitted joint's
    rest = [int(d) for j in skeleton.joints for d in j.dofs
            if (j.name[2:] if j.name[:2] in ("l_", "r_") else j.name) in DEFAULT_ZERO_SHARE]
    dof = skeleton.rest_dof.copy()
    gm = skeleton.rest_gm.copy()
    out = []
    for k in range(n):
        kind = k % 5
        if kind == 0:
            dof = rng.uniform(lim[:, 0], lim[:, 1])
        elif kind in (1, 2):
            dof = np.clip(dof + rng.normal(0.0, 0.01, len(dof)), lim[:, 0], lim[:, 1])
        dof[rest] = skeleton.rest_dof[rest]
        for d in lock:
            if kind != 0:
                # at the lock: pi/2 off by 0, 1e-9 .. 1e-2 rad
                off = 0.0 if k % 7 == 0 else 10.0 ** rng.uniform(-9, -2) * rng.choice([-1, 1])
                dof[d] = np.pi / 2 + off
        gm[:3, :3] = rotvec_to_matrix(rng.normal(0.0, 1.0, 3))
        rot = forward_kinematics(skeleton, dof, gm)[nodes, :3, :3]
        if kind == 4:
            v = rng.normal(size=(len(nodes), 3))
            v *= (rng.uniform(0.0, 3.0, len(nodes)) / np.linalg.norm(v, axis=1))[:, None]
            rot = rotvec_to_matrix(v)
        out.append((rot, gm[:3, :3].copy()))
    return out


@pytest.mark.parametrize("location", ["pelvis", None])
@pytest.mark.parametrize("lock", [DEFAULT_LOCK_RESOLUTION, 0.02])
def test_solver_equals_the_frozen_copy_near_gimbal_lock(skeleton, location, lock):
    rng = np.random.default_rng(31)
    kw = dict(location_segment=location, max_step=np.radians(45.0), lock_resolution=lock)
    new = OrientationSolver(skeleton, SEGMENTS, **kw)
    old = reference_solver_lock.OrientationSolver(skeleton, SEGMENTS, **kw)
    s_count = len(SEGMENTS)
    for k, (rot, gm_rot) in enumerate(_frames(skeleton, new.nodes, rng, 400)):
        held = None
        if k % 9 in (3, 4, 5):                # a sensor (or two) held for a while
            held = np.zeros(s_count, dtype=bool)
            held[rng.choice(s_count, 1 + k % 2, replace=False)] = True
        free = None if held is None else rng.random(len(new.scope_dof)) < 0.3
        if k % 53 == 52:
            rot = rot.copy()
            rot[rng.integers(s_count)] = np.nan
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
