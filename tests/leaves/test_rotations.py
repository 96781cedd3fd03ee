import numpy as np
import pytest

from mocapd import rotations as R


@pytest.fixture
def rng():
    return np.random.default_rng(7)


def test_quaternion_matrix_round_trip(rng):
    q = R.quat_normalize(rng.normal(size=(500, 4)))
    q = np.where(q[:, :1] < 0, -q, q)
    back = R.matrix_to_quat(R.quat_to_matrix(q))
    np.testing.assert_allclose(back, q, atol=1e-10)


def test_matrix_of_product_is_product_of_matrices(rng):
    a = R.quat_normalize(rng.normal(size=(50, 4)))
    b = R.quat_normalize(rng.normal(size=(50, 4)))
    np.testing.assert_allclose(
        R.quat_to_matrix(R.quat_multiply(a, b)), R.quat_to_matrix(a) @ R.quat_to_matrix(b),
        atol=1e-12,
    )


def test_rotvec_round_trip_and_known_rotation(rng):
    v = rng.uniform(-1, 1, size=(300, 3))
    v *= (rng.uniform(0, np.pi - 1e-6, size=300) / np.linalg.norm(v, axis=1))[:, None]
    np.testing.assert_allclose(R.matrix_to_rotvec(R.rotvec_to_matrix(v)), v, atol=1e-9)
    np.testing.assert_allclose(R.quat_to_rotvec(R.rotvec_to_quat(v)), v, atol=1e-9)
    # 90 degrees about z takes x to y.
    m = R.axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), np.pi / 2)
    np.testing.assert_allclose(m @ [1, 0, 0], [0, 1, 0], atol=1e-15)


def test_rigid_inverse(rng):
    m = R.rigid_matrix(R.rotvec_to_matrix(rng.normal(size=(20, 3))), rng.normal(size=(20, 3)))
    np.testing.assert_allclose(m @ R.rigid_inverse(m), np.broadcast_to(np.eye(4), m.shape),
                               atol=1e-12)


def test_zero_quaternion_normalises_to_identity():
    np.testing.assert_array_equal(R.quat_normalize(np.zeros(4)), [1, 0, 0, 0])


def test_zyx_euler_is_z_then_new_y_then_new_x():
    rng = np.random.default_rng(5)
    angles = rng.uniform(-np.pi, np.pi, size=(50, 3))
    z, y, x = (np.array([0, 0, 1.0]), np.array([0, 1.0, 0]), np.array([1.0, 0, 0]))
    expected = (R.axis_angle_to_matrix(z, angles[:, 0]) @ R.axis_angle_to_matrix(y, angles[:, 1])
                @ R.axis_angle_to_matrix(x, angles[:, 2]))
    np.testing.assert_allclose(R.quat_to_matrix(R.zyx_euler_to_quat(angles)), expected,
                               atol=1e-12)
    assert R.zyx_euler_to_quat(angles[0]).shape == (4,)
