import numpy as np
import pytest

from mocapd.animation.kinematics import KinematicState, forward_kinematics, local_transforms
from mocapd.animation.skeleton import SkeletonBuilder
from mocapd.models.humanoid import build_humanoid
from mocapd.rotations import axis_angle_to_matrix, rigid_matrix, rotvec_to_matrix


@pytest.fixture(scope="module")
def human():
    return build_humanoid(1.75)


@pytest.fixture
def rng():
    return np.random.default_rng(5)


def _reference_fk(skel, dof, gm):
    """Node-by-node FK straight from the definition."""
    g = np.empty((skel.n_nodes, 4, 4))
    for i in range(skel.n_nodes):
        local = skel.local_offsets[i].copy()
        d = skel.node_dof[i]
        if d >= 0:
            rot = axis_angle_to_matrix(skel.dof_axes[d], dof[d])
            local = local @ rigid_matrix(rot, np.zeros(3))
        if i == skel.gm_node:
            local = local @ gm
        g[i] = local if skel.parents[i] < 0 else g[skel.parents[i]] @ local
    return g


def _random_gm(rng):
    return rigid_matrix(rotvec_to_matrix(rng.normal(size=3)), rng.normal(size=3))


def test_matches_reference_on_random_postures(human, rng):
    for _ in range(3):
        dof = rng.uniform(-2, 2, human.n_dof)
        gm = _random_gm(rng)
        np.testing.assert_allclose(forward_kinematics(human, dof, gm),
                                   _reference_fk(human, dof, gm), atol=1e-12)


def test_elbow_at_90_degrees_puts_wrist_where_trigonometry_says(human):
    dof = np.zeros(human.n_dof)
    dof[human.dof_index("l_elbow_flexion")] = np.pi / 2
    g = forward_kinematics(human, dof, np.eye(4))
    elbow = g[human.node_index("l_elbow_flexion"), :3, 3]
    wrist = g[human.node_index("l_wrist_flexion"), :3, 3]
    forearm = 0.146 * 1.75
    np.testing.assert_allclose(wrist - elbow, [0.0, 0.0, forearm], atol=1e-12)
    for angle in np.radians([30.0, 60.0, 120.0]):
        dof[human.dof_index("l_elbow_flexion")] = angle
        g = forward_kinematics(human, dof, np.eye(4))
        wrist = g[human.node_index("l_wrist_flexion"), :3, 3]
        np.testing.assert_allclose(
            wrist - elbow, [0.0, -forearm * np.cos(angle), forearm * np.sin(angle)], atol=1e-12)


def test_shoulder_and_elbow_chain(human):
    dof = np.zeros(human.n_dof)
    dof[human.dof_index("r_shoulder_abduction")] = np.pi / 2  # arm out sideways (-X)
    dof[human.dof_index("r_elbow_flexion")] = np.pi / 2       # forearm then points forward
    g = forward_kinematics(human, dof, np.eye(4))
    s = g[human.node_index("r_shoulder_flexion"), :3, 3]
    w = g[human.node_index("r_wrist_flexion"), :3, 3]
    np.testing.assert_allclose(w - s, [-0.186 * 1.75, 0.0, 0.146 * 1.75], atol=1e-12)


def test_gm_moves_everything_rigidly(human, rng):
    dof = rng.uniform(-0.5, 0.5, human.n_dof)
    base = forward_kinematics(human, dof, np.eye(4))
    gm = _random_gm(rng)
    moved = forward_kinematics(human, dof, gm)
    np.testing.assert_allclose(moved, gm @ base, atol=1e-12)
    pure_translation = rigid_matrix(np.eye(3), [1.0, 2.0, -3.0])
    shifted = forward_kinematics(human, dof, pure_translation)
    np.testing.assert_allclose(shifted[:, :3, 3] - base[:, :3, 3],
                               np.broadcast_to([1.0, 2.0, -3.0], (human.n_nodes, 3)), atol=1e-12)


@pytest.mark.parametrize("frames", [2, 7, 12, 100])  # small batches jump, large ones go by level
def test_batched_equals_unbatched(human, rng, frames):
    dof = rng.uniform(-1, 1, (frames, human.n_dof))
    gm = np.stack([_random_gm(rng) for _ in range(frames)])
    batched = forward_kinematics(human, dof, gm)
    assert batched.shape == (frames, human.n_nodes, 4, 4)
    for f in range(0, frames, max(1, frames // 7)):
        np.testing.assert_allclose(batched[f], forward_kinematics(human, dof[f], gm[f]), atol=1e-13)
    shared = forward_kinematics(human, dof, gm[0])  # one GM for all frames
    np.testing.assert_allclose(shared[1], forward_kinematics(human, dof[1], gm[0]), atol=1e-13)
    grid = forward_kinematics(human, dof.reshape(1, frames, -1), gm.reshape(1, frames, 4, 4))
    np.testing.assert_allclose(grid[0], batched, atol=1e-15)


def test_local_transforms(human, rng):
    dof = rng.uniform(-1, 1, human.n_dof)
    local = local_transforms(human, dof)
    d = human.dof_index("l_knee_flexion")
    node = human.dof_node[d]
    expected = human.local_offsets[node] @ rigid_matrix(
        axis_angle_to_matrix(human.dof_axes[d], dof[d]), np.zeros(3))
    np.testing.assert_allclose(local[node], expected, atol=1e-15)
    np.testing.assert_array_equal(local[human.gm_node], np.eye(4))


def test_general_axes_and_rotated_offsets():
    """The non-coordinate-axis path (objects may use any axis and rotated offsets)."""
    b = SkeletonBuilder("odd")
    root = b.add_gm()
    tilt = rigid_matrix(rotvec_to_matrix([0.3, -0.2, 0.1]), [0.1, 0.2, 0.3])
    b.add_joint("j1", root, tilt, [("a", [1.0, 1.0, 0.0], (-3, 3)), ("b", "z", (-3, 3))], "P")
    b.add_neutral("n", b.joint_node("j1"), [0.0, 0.5, 0.0])
    b.add_joint("j2", "n", None, [("c", [0.0, 0.6, 0.8], (-3, 3))], "P")
    skel = b.build()
    rng = np.random.default_rng(1)
    dof = rng.uniform(-3, 3, (10, 3))
    gm = np.stack([_random_gm(rng) for _ in range(10)])
    batched = forward_kinematics(skel, dof, gm)
    for f in range(10):
        expected = _reference_fk(skel, dof[f], gm[f])
        np.testing.assert_allclose(forward_kinematics(skel, dof[f], gm[f]), expected, atol=1e-12)
        np.testing.assert_allclose(batched[f], expected, atol=1e-12)


def test_kinematic_state_dit(human, rng):
    state = KinematicState(human)
    rest = forward_kinematics(human, human.rest_dof, human.rest_gm)
    # atol: entries that are zero but for rounding (the compiled kernel rounds differently)
    np.testing.assert_allclose(state.global_, rest, atol=1e-12)
    dof = rng.uniform(-1, 1, human.n_dof)
    gm = _random_gm(rng)
    state.update(dof, gm)
    g = forward_kinematics(human, dof, gm)
    np.testing.assert_allclose(state.global_, g, atol=1e-15)
    np.testing.assert_allclose(state.global_inverse @ g, np.broadcast_to(np.eye(4), g.shape),
                               atol=1e-12)
    np.testing.assert_allclose(state.local_inverse @ state.local,
                               np.broadcast_to(np.eye(4), g.shape), atol=1e-12)
    np.testing.assert_allclose(state.local[human.gm_node], gm)
    np.testing.assert_allclose(state.joint_positions(), g[:, :3, 3])
    np.testing.assert_allclose(state.node_global("l_wrist_flexion"),
                               g[human.node_index("l_wrist_flexion")])
    # inverses follow the next update
    first_inv = state.global_inverse.copy()
    state.update(human.rest_dof, human.rest_gm)
    assert not np.allclose(state.global_inverse, first_inv)
    np.testing.assert_allclose(state.global_inverse @ rest,
                               np.broadcast_to(np.eye(4), g.shape), atol=1e-12)


def test_bad_shapes_are_refused(human):
    with pytest.raises(ValueError, match="128"):
        forward_kinematics(human, np.zeros(127), np.eye(4))
    with pytest.raises(ValueError, match="gm"):
        forward_kinematics(human, np.zeros(128), np.eye(3))
    with pytest.raises(ValueError, match="one posture"):
        KinematicState(human).update(np.zeros((2, 128)), np.eye(4))
