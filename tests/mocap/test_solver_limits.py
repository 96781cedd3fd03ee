"""The solver's rotation limit: a joint that would turn beyond ``max_step`` between two
solved frames holds and is counted; a sustained new pose is published after
``step_confirm`` frames (docs/live-mocap.md#rotation-limit)."""

import numpy as np
import pytest

from mocapd.animation.kinematics import forward_kinematics
from mocapd.mocap.placement import load_profile
from mocapd.mocap.solver import DEFAULT_MAX_STEP_DEG, OrientationSolver, SolverError

SEGMENTS = load_profile("default-12").segments
LIMIT = np.radians(DEFAULT_MAX_STEP_DEG)


def _rot(skeleton, solver, **angles_deg):
    dof = skeleton.rest_dof.copy()
    for name, deg in angles_deg.items():
        dof[skeleton.dof_index(name)] = np.radians(deg)
    return forward_kinematics(skeleton, dof, skeleton.rest_gm)[solver.nodes, :3, :3]


def _dof(skeleton, solver, values, name):
    return float(np.degrees(values[list(solver.scope_dof).index(skeleton.dof_index(name))]))


def test_a_lone_spike_is_refused_held_and_counted(skeleton):
    solver = OrientationSolver(skeleton, SEGMENTS, max_step=LIMIT)
    knee = []
    elbow = []
    for deg in (10, 12, 14, 130, 16, 18):   # one frame with the knee 116 degrees off
        out = solver.solve(_rot(skeleton, solver, l_knee_flexion=deg, l_elbow_flexion=deg))
        knee.append(_dof(skeleton, solver, out, "l_knee_flexion"))
        elbow.append(_dof(skeleton, solver, out, "l_elbow_flexion"))
        if deg == 130:
            refused = [solver.step_joints[j] for j in np.flatnonzero(solver.refused_now)]
    np.testing.assert_allclose(knee, [10, 12, 14, 14, 16, 18], atol=1e-6)
    np.testing.assert_allclose(elbow, [10, 12, 14, 14, 16, 18], atol=1e-6)
    assert sorted(refused) == ["l_elbow", "l_knee"]
    assert solver.refused == 2
    assert not solver.refused_now.any()


def test_a_sustained_new_pose_is_published_after_confirm_frames(skeleton):
    solver = OrientationSolver(skeleton, SEGMENTS, max_step=LIMIT, step_confirm=3)
    got = []
    for deg in (0, 0, 100, 101, 102, 103):
        out = solver.solve(_rot(skeleton, solver, r_knee_flexion=deg))
        got.append(_dof(skeleton, solver, out, "r_knee_flexion"))
    np.testing.assert_allclose(got, [0, 0, 0, 0, 102, 103], atol=1e-6)
    assert solver.refused == 2


def test_the_same_input_again_neither_counts_nor_confirms(skeleton):
    solver = OrientationSolver(skeleton, SEGMENTS, max_step=LIMIT, step_confirm=2)
    solver.solve(_rot(skeleton, solver, r_knee_flexion=0))
    spike = _rot(skeleton, solver, r_knee_flexion=120)
    for _ in range(5):  # the loop solving one frame several times
        out = solver.solve(spike)
        assert _dof(skeleton, solver, out, "r_knee_flexion") == pytest.approx(0.0, abs=1e-6)
    assert solver.refused == 1


def test_limit_off_and_reset_publish_anything(skeleton):
    off = OrientationSolver(skeleton, SEGMENTS)
    off.solve(_rot(skeleton, off, r_knee_flexion=0))
    out = off.solve(_rot(skeleton, off, r_knee_flexion=120))
    assert _dof(skeleton, off, out, "r_knee_flexion") == pytest.approx(120.0)
    on = OrientationSolver(skeleton, SEGMENTS, max_step=LIMIT)
    on.solve(_rot(skeleton, on, r_knee_flexion=0))
    on.reset()  # a new start: the first frame is published as it is
    out = on.solve(_rot(skeleton, on, r_knee_flexion=120))
    assert _dof(skeleton, on, out, "r_knee_flexion") == pytest.approx(120.0)
    with pytest.raises(SolverError, match="step_confirm"):
        OrientationSolver(skeleton, SEGMENTS, step_confirm=1)


def test_fast_but_human_motion_is_never_refused(skeleton):
    """A knee and an elbow swinging 60 degrees at 25 rad/s (up to 26 rad/s), solved at
    60 Hz: up to 25 degrees a frame."""
    solver = OrientationSolver(skeleton, SEGMENTS, max_step=LIMIT)
    for k in range(60):
        deg = 70 + 60 * np.sin(25.0 * k / 60)
        solver.solve(_rot(skeleton, solver, l_knee_flexion=deg, l_elbow_flexion=deg))
    assert solver.refused == 0


def test_live_mocap_takes_the_limit_as_a_parameter(skeleton):
    from mocapd.animation.agent import Agent

    agent = Agent("a", skeleton)
    action = agent.create_action("live-mocap", "live")
    assert action.solver.max_step == pytest.approx(LIMIT)
    action.set_params(max_joint_step=10.0)
    assert action.solver.max_step == pytest.approx(np.radians(10.0))
    action.set_params(max_joint_step=0.0)
    assert not action.solver.max_step
    other = agent.create_action("live-mocap", "other", max_joint_step=90.0)
    assert other.solver.max_step == pytest.approx(np.radians(90.0))
    with pytest.raises(ValueError):
        agent.create_action("live-mocap", "bad", max_joint_step=-1.0)


def test_free_slots_are_not_limited_and_become_the_reference(skeleton):
    """A lost sensor's joints, held by the caller, come back without being refused."""
    solver = OrientationSolver(skeleton, SEGMENTS, max_step=LIMIT)
    solver.solve(_rot(skeleton, solver, l_knee_flexion=0))
    knee = [list(solver.scope_dof).index(d) for d in skeleton.joint("l_knee").dofs]
    free = np.zeros(len(solver.scope_dof), dtype=bool)
    free[knee] = True
    out = solver.solve(_rot(skeleton, solver, l_knee_flexion=120), free=free)
    assert _dof(skeleton, solver, out, "l_knee_flexion") == pytest.approx(120.0)
    assert solver.refused == 0
    out = solver.solve(_rot(skeleton, solver, l_knee_flexion=122))
    assert _dof(skeleton, solver, out, "l_knee_flexion") == pytest.approx(122.0)
