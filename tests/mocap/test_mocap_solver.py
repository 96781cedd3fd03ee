"""The orientation solver and placement profiles on their own."""

import numpy as np
import pytest

from mocapd.animation.kinematics import forward_kinematics
from mocapd.mocap.alignment import TrackerAlignment, axes_matrix
from mocapd.mocap.placement import PlacementProfile, SensorPlacement, load_profile
from mocapd.mocap.solver import OrientationSolver, SolverError, _clamp

SEGMENTS = load_profile("default-12").segments


def _pose(skeleton, **angles_deg):
    dof = skeleton.rest_dof.copy()
    for name, deg in angles_deg.items():
        dof[skeleton.dof_index(name)] = np.radians(deg)
    return dof


def _solve(skeleton, solver, dof):
    g = forward_kinematics(skeleton, dof, skeleton.rest_gm)
    out = skeleton.rest_dof.copy()
    out[solver.scope_dof] = solver.solve(g[solver.nodes, :3, :3])
    return out


def test_arm_raised_past_ninety_degrees_takes_the_branch_within_limits(skeleton):
    solver = OrientationSolver(skeleton, SEGMENTS)
    dof = _pose(skeleton, l_shoulder_abduction=150, l_shoulder_flexion=20,
                l_elbow_flexion=90, r_shoulder_abduction=120)
    got = _solve(skeleton, solver, dof)
    for name in ("l_shoulder_abduction", "l_shoulder_flexion", "l_elbow_flexion",
                 "r_shoulder_abduction"):
        i = skeleton.dof_index(name)
        assert got[i] == pytest.approx(dof[i], abs=1e-9), name


def test_limits_clamp_to_the_nearer_end_around_the_circle():
    lo, hi = np.radians([[0.0]]), np.radians([[150.0]])
    got = _clamp(np.radians([[-170.0], [-5.0], [160.0], [70.0]]), lo, hi)
    np.testing.assert_allclose(np.degrees(got).ravel(), [150.0, 0.0, 150.0, 70.0])


def test_knee_beyond_its_limit_is_clamped(skeleton):
    solver = OrientationSolver(skeleton, SEGMENTS)
    i = skeleton.dof_index("l_knee_flexion")
    dof = skeleton.rest_dof.copy()
    dof[i] = np.radians(-20)            # hyperextension, outside [0, 150] degrees
    got = _solve(skeleton, solver, dof)
    assert got[i] == pytest.approx(0.0)


def test_multijoint_spine_puts_the_thorax_where_its_sensor_is(skeleton):
    solver = OrientationSolver(skeleton, SEGMENTS)
    dof = _pose(skeleton, lumbar_lower_flexion=20, lumbar_upper_flexion=10,
                lumbar_lower_lateral_bend=8, thoracic_lower_rotation=12,
                thoracic_upper_flexion=6)
    got = _solve(skeleton, solver, dof)
    want = forward_kinematics(skeleton, dof, skeleton.rest_gm)[solver.nodes, :3, :3]
    have = forward_kinematics(skeleton, got, skeleton.rest_gm)[solver.nodes, :3, :3]
    cos = (np.trace(np.swapaxes(want, -1, -2) @ have, axis1=-2, axis2=-1) - 1) / 2
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 0.2
    # The two lumbar joints share the bend: neither is left at rest.
    assert got[skeleton.dof_index("lumbar_lower_flexion")] > 0.05
    assert got[skeleton.dof_index("lumbar_upper_flexion")] > 0.05


def test_placement_errors_are_clear(skeleton):
    with pytest.raises(SolverError, match="unknown segment 'tail'"):
        OrientationSolver(skeleton, ["pelvis", "tail"])
    with pytest.raises(SolverError, match="two sensors on one segment"):
        OrientationSolver(skeleton, ["pelvis", "pelvis"])
    too_many = PlacementProfile("x", tuple(SensorPlacement("pelvis", i) for i in range(17)))
    with pytest.raises(ValueError, match="1 to 16"):
        too_many.check()
    twice = PlacementProfile("x", (SensorPlacement("pelvis", 0), SensorPlacement("head", 0)))
    with pytest.raises(ValueError, match="placed twice"):
        twice.check()
    with pytest.raises(ValueError, match="shipped ones are"):
        load_profile("no-such-profile")


def test_joints_sharing_past_three_are_refused(skeleton):
    shares = {name: 1.0 for name in ("pelvis", "lumbar_lower", "lumbar_upper",
                                     "thoracic_lower", "thoracic_upper")}
    with pytest.raises(SolverError, match="at most 3"):
        OrientationSolver(skeleton, ["thorax"], shares=shares, location_segment=None)


def test_tracker_axes(skeleton):
    m = axes_matrix(["+z", "-x", "-y"])
    np.testing.assert_array_equal(m @ [1, 0, 0], [0, 0, 1])      # tracker X -> world +Z
    np.testing.assert_array_equal(m @ [0, 0, 1], [0, -1, 0])     # tracker Z -> world down
    with pytest.raises(ValueError, match="right-handed"):
        axes_matrix(["+x", "+y", "-z"])
    with pytest.raises(ValueError, match="not one of"):
        axes_matrix(["+x", "+y", "+w"])
    align = TrackerAlignment.from_axes(["+z", "-x", "-y"], [0, 2, 0])
    pos, _ = align.apply(np.array([[1.0, 0.0, 1.0]]), np.array([[1.0, 0, 0, 0]]))
    np.testing.assert_allclose(pos, [[0.0, 1.0, 1.0]])
