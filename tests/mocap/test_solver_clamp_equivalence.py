"""The solver against a frozen copy of itself from before the clamped-first-branch path
(``reference_solver_clamp``): a joint whose first Tait-Bryan branch misses its limits by
what a clamp mends, the other branch certainly worse, takes the clamped first branch
without the branch choice.

The same DOF values BIT FOR BIT with ``MOCAPD_JIT=0`` (the numpy path; with JIT on,
the compiled solve, within 1e-12 rad: its sums and libm's arc tangents are not numpy's,
tests/mocap/test_solver_jit.py), the same last-frame angles (the continuity's reference,
likewise), the same branches and refusals, over poses with the readings' rounding
(joints on a limit, a straight elbow or knee, a few thousandths of a degree past it),
joints far past limits,
shoulders abducted past 90 degrees (the other branch wins), near-lock poses,
arbitrary orientations, held sensors, NaN readings, the rotation limit on and off, with
or without the location segment.
"""

import numpy as np
import pytest
import reference_solver_clamp
import solver_poses

from mocapd.animation.kinematics import forward_kinematics
from mocapd.mocap.placement import load_profile
from mocapd.mocap.solver import OrientationSolver

SEGMENTS = load_profile("default-12").segments
#: the compiled solve's tolerance against the numpy path's values
JIT_ATOL = 1e-12


def _equal(solver, got, want) -> None:
    """Bit for bit when ``solver`` runs the numpy path, within JIT_ATOL when compiled."""
    if solver._solve_kernel is None:
        np.testing.assert_array_equal(got, want)
    else:
        np.testing.assert_allclose(got, want, rtol=0.0, atol=JIT_ATOL, equal_nan=True)


def _frames(skeleton, nodes, rng, n):
    """Segment rotations and GM rotations of many kinds of pose (module doc)."""
    return solver_poses.frames(
        skeleton, nodes, rng, n,
        cycle=("random", "step", "step", "on_limit", "past_limit", "same", "same", "arbitrary"),
        step=0.02, lock_at=(5, 6), lock_exponents=(-9, -0.3), exact_lock_every=11,
        rounding_every=3)


def _path(solver) -> str:
    if solver._previous_alt is solver._cf_alt:
        return "clamped"
    if any(solver._previous is v for v in solver._chosen_views):
        return "usual"
    return "general"


@pytest.mark.parametrize("location", ["pelvis", None])
@pytest.mark.parametrize("max_step", [np.radians(45.0), None])
def test_solver_equals_the_frozen_copy_bit_for_bit(skeleton, location, max_step):
    rng = np.random.default_rng(41)
    kw = dict(location_segment=location, max_step=max_step)
    new = OrientationSolver(skeleton, SEGMENTS, **kw)
    old = reference_solver_clamp.OrientationSolver(skeleton, SEGMENTS, **kw)
    paths = {"usual": 0, "clamped": 0, "general": 0}
    paths_held = dict.fromkeys(paths, 0)
    frames = _frames(skeleton, new.nodes, rng, 800)
    for k, rot, gm_rot, free, held in solver_poses.inputs(
            frames, rng, len(new.scope_dof), held_every=13, nan_every=37):
        if k == 500:                           # the parameter changed at run time
            new.lock_resolution = old.lock_resolution = 0.02
        if k == 650:
            new.lock_resolution = old.lock_resolution = 0.0
        got = new.solve(rot, gm_rot, free, held)
        want = old.solve(rot, gm_rot, free, held)
        paths[_path(new)] += 1
        if held is not None:
            paths_held[_path(new)] += 1
        _equal(new, got, want)
        _equal(new, new._previous, old._previous)
        np.testing.assert_array_equal(new._previous_alt, old._previous_alt)
        np.testing.assert_array_equal(new.refused_now, old.refused_now)
        assert new.refused == old.refused
        # the same input again (the loop faster than the device)
        _equal(new, new.solve(rot, gm_rot, free, held), old.solve(rot, gm_rot, free, held))
    # every path taken often
    assert min(paths.values()) > 30, paths
    assert paths_held["clamped"] > 5, paths_held     # (after the lock handling)


def test_straight_limbs_take_the_clamped_first_branch(skeleton):
    """Elbows and knees straight (flexion on its limit 0): the readings' rounding alone
    puts them a few thousandths of a degree past it, and that no longer needs the branch
    choice: the clamped first branch, as the frozen copy's branch choice gives."""
    rng = np.random.default_rng(42)
    new = OrientationSolver(skeleton, SEGMENTS)
    old = reference_solver_clamp.OrientationSolver(skeleton, SEGMENTS)
    lim = skeleton.dof_limits
    straight = [skeleton.dof_index(f"{s}_{j}_flexion") for s in "lr" for j in ("elbow", "knee")]
    clamped = 0
    for _ in range(200):
        dof = lim.mean(axis=1) + 0.2 * (lim[:, 1] - lim[:, 0]) / 2 * rng.uniform(-1, 1, len(lim))
        dof[straight] = lim[straight, 0]
        rot = forward_kinematics(skeleton, dof, skeleton.rest_gm)[new.nodes, :3, :3]
        rot = rot @ solver_poses.turns(rng, len(new.nodes), 2.4e-4)
        _equal(new, new.solve(rot), old.solve(rot))
        _equal(new, new._previous, old._previous)
        clamped += _path(new) == "clamped"
    assert clamped > 100


def _shoulder_poses(skeleton):
    """Shoulder DOF (flexion, abduction, medial rotation) in degrees, both shoulders:
    flexion and abduction swept near and past 90 degrees and across both sides of each
    limit, the rotation near its limits and near +-180 degrees."""
    flexion = (-75, -61, -59, -30, 0, 45, 89, 90, 91, 120, 150, 170, 179, 181, 190)
    abduction = (-60, -46, -44, -10, 0, 30, 80, 89, 89.9, 90, 90.1, 91, 100, 135, 179)
    rotation = (-179.9, -120, -91, -89, -45, 0, 45, 70, 89, 91, 120, 179.9, 180)
    for k, (f, a, r) in enumerate((f, a, r) for f in flexion for a in abduction
                                  for r in rotation):
        if k % 2:
            yield f, a, r


@pytest.mark.parametrize("max_step", [np.radians(45.0), None])
def test_shoulder_sweeps_equal_the_frozen_copy(skeleton, max_step):
    """Shoulder-heavy poses (``_shoulder_poses``) with the readings' rounding, elbows
    straight (on their limit, rounded past it), some frames with a sensor held (the
    first too): the same values bit for bit, and every
    path taken: the usual one, the clamped first branch (also where a flexion beyond
    [0, 120] or a rotation past a limit made the old certificate's bound fail), and the
    branch choice (where the other branch wins: the shoulder abducted past 90)."""
    rng = np.random.default_rng(43)
    new = OrientationSolver(skeleton, SEGMENTS, max_step=max_step)
    old = reference_solver_clamp.OrientationSolver(skeleton, SEGMENTS, max_step=max_step)
    lim = skeleton.dof_limits
    sides = [[skeleton.dof_index(f"{s}_shoulder_{d}") for d in
              ("flexion", "abduction", "medial_rotation")] for s in "lr"]
    straight = [skeleton.dof_index(f"{s}_elbow_flexion") for s in "lr"]
    paths = {"usual": 0, "clamped": 0, "general": 0}
    paths_held = dict.fromkeys(paths, 0)
    won_by_alt = beyond_old_bound = 0
    full = np.flatnonzero(new._full)
    n = len(new._full)
    half = (new._hi2[:n] - new._lo2[:n])[full] / 2.0
    for k, pose in enumerate(_shoulder_poses(skeleton)):
        dof = skeleton.rest_dof.copy()
        dof[sides[k % 2]] = np.radians(pose)
        other = np.radians(pose) + np.radians(rng.normal(0.0, 3.0, 3))
        dof[sides[1 - k % 2]] = np.clip(other, lim[sides[1 - k % 2], 0],
                                        lim[sides[1 - k % 2], 1])
        if k % 3 == 0:
            dof[straight] = lim[straight, 0]
        rot = forward_kinematics(skeleton, dof, skeleton.rest_gm)[new.nodes, :3, :3]
        if k % 4:
            rot = rot @ solver_poses.turns(rng, len(new.nodes), (-5.0, -3.0), log=True)
        held = None
        if k % 7 in (0, 1):                   # a sensor held (from the first frame on)
            held = np.zeros(len(SEGMENTS), dtype=bool)
            held[rng.integers(len(SEGMENTS))] = True
        _equal(new, new.solve(rot, None, None, held), old.solve(rot, None, None, held))
        _equal(new, new._previous, old._previous)
        np.testing.assert_array_equal(new._previous_alt, old._previous_alt)
        paths[_path(new)] += 1
        paths_held[_path(new)] += held is not None
        won_by_alt += bool(old._previous_alt.any())
        if _path(new) == "clamped":
            # the previous certificate: |a - mid| + |c - mid| + the first branch's misses
            # below 2 pi - half_a - half_c (less 1e-8) for every full joint
            d = new._check_d[full, 1:4]
            spread = d[:, 0] + d[:, 2] + np.maximum(d - half, 0.0).sum(axis=1)
            beyond_old_bound += bool(
                (spread >= 2 * np.pi - half[:, 0] - half[:, 2] - 1e-8).any())
    assert min(paths.values()) > 40, paths
    assert won_by_alt > 100
    assert beyond_old_bound > 50, beyond_old_bound
    assert paths_held["clamped"] > 10, paths_held
