import itertools

import numpy as np
import pytest

from mocapd.animation.joint_decomposition import (
    clamp_to_limits,
    compose_angles,
    decompose,
    residual_angle,
    wrap_angle,
)
from mocapd.rotations import axis_angle_to_matrix

X, Y, Z = np.eye(3)
SIGNED = [s * a for a in (X, Y, Z) for s in (1.0, -1.0)]


def _orthogonal_orders():
    """Every ordered triple of mutually orthogonal signed coordinate axes (48)."""
    for a, b, c in itertools.product(SIGNED, repeat=3):
        if abs(a @ b) < 0.5 and abs(a @ c) < 0.5 and abs(b @ c) < 0.5:
            yield np.stack([a, b, c])


@pytest.fixture
def rng():
    return np.random.default_rng(11)


@pytest.mark.parametrize("axes", list(_orthogonal_orders()), ids=lambda a: str(a.tolist()))
def test_three_axes_recover_known_angles_in_every_order(rng, axes):
    angles = np.column_stack([
        rng.uniform(-np.pi + 1e-3, np.pi - 1e-3, 200),
        rng.uniform(-np.pi / 2 + 1e-3, np.pi / 2 - 1e-3, 200),
        rng.uniform(-np.pi + 1e-3, np.pi - 1e-3, 200),
    ])
    r = compose_angles(angles, axes)
    np.testing.assert_allclose(decompose(r, axes), angles, atol=1e-9)


def test_three_axes_general_orthonormal_frame(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    axes = q.T
    angles = rng.uniform(-1.2, 1.2, size=(50, 3))
    np.testing.assert_allclose(decompose(compose_angles(angles, axes), axes), angles, atol=1e-9)


def test_gimbal_lock_still_reproduces_the_rotation():
    axes = np.stack([X, Y, Z])
    angles = np.array([[0.4, np.pi / 2, 0.3], [-1.0, -np.pi / 2, 0.5]])
    r = compose_angles(angles, axes)
    back = decompose(r, axes)
    np.testing.assert_allclose(compose_angles(back, axes), r, atol=1e-9)
    np.testing.assert_allclose(back[:, 2], 0.0)


def test_one_axis_exact_and_best_fit(rng):
    t = rng.uniform(-3, 3, 100)
    np.testing.assert_allclose(decompose(axis_angle_to_matrix(-Y, t), [-Y])[:, 0], t, atol=1e-12)
    # A twist about Y followed by a small swing about X: the fit is the twist, and no
    # other angle about Y gets nearer to the rotation.
    r = axis_angle_to_matrix(Y, np.full(100, 0.7)) @ axis_angle_to_matrix(X, t * 0.1)
    fit = decompose(r, [Y])
    best = residual_angle(r, [Y], fit)
    for delta in (-0.02, -1e-3, 1e-3, 0.02):
        assert np.all(best <= residual_angle(r, [Y], fit + delta) + 1e-12)
    assert np.all(best > 0)  # the swing is out of the axis: residual is real


def test_two_axes_exact_when_in_the_span(rng):
    for a0, a1 in [(X, Z), (-X, Y), (Z, -Y), (Y, X)]:
        axes = np.stack([a0, a1])
        angles = rng.uniform(-np.pi + 1e-3, np.pi - 1e-3, size=(200, 2))
        r = compose_angles(angles, axes)
        back = decompose(r, axes)
        np.testing.assert_allclose(compose_angles(back, axes), r, atol=1e-9)
        inside = np.all(np.abs(angles) < np.pi / 2, axis=1)
        np.testing.assert_allclose(back[inside], angles[inside], atol=1e-9)


def test_two_axes_best_fit_beats_every_nearby_and_the_euler_guess(rng):
    axes = np.stack([-X, Z])
    full = np.stack([-X, Z, np.cross(-X, Z)])
    angles = rng.uniform(-1.0, 1.0, size=(300, 3))
    r = compose_angles(angles, full)  # has a component about the missing third axis
    fit = decompose(r, axes)
    best = residual_angle(r, axes, fit)
    for d in [(1e-3, 0), (-1e-3, 0), (0, 1e-3), (0, -1e-3), (0.05, -0.05), (-0.1, 0.1)]:
        assert np.all(best <= residual_angle(r, axes, fit + np.array(d)) + 1e-12)
    # Dropping the third Euler angle is a worse fit in general.
    euler = decompose(r, full)[:, :2]
    assert np.all(best <= residual_angle(r, axes, euler) + 1e-12)
    assert np.mean(best < residual_angle(r, axes, euler) - 1e-6) > 0.5


def test_vectorised_shapes(rng):
    r = compose_angles(rng.uniform(-1, 1, size=(4, 5, 3)), np.stack([X, Y, Z]))
    assert decompose(r, np.stack([X, Y, Z])).shape == (4, 5, 3)
    assert decompose(r, np.stack([X, Y])).shape == (4, 5, 2)
    assert decompose(r, X[None]).shape == (4, 5, 1)


def test_bad_axes_are_refused():
    with pytest.raises(ValueError, match="orthonormal"):
        decompose(np.eye(3), np.array([[1.0, 0, 0], [1.0, 1.0, 0]]))
    with pytest.raises(ValueError, match=r"k in 1\.\.3"):
        decompose(np.eye(3), np.eye(4)[:, :3])


def test_clamp_to_limits_wraps_then_clips():
    limits = np.radians([[0, 200], [-30, 30], [-10, 10]])
    angles = np.radians([-170.0, 50.0, 5.0])
    np.testing.assert_allclose(np.degrees(clamp_to_limits(angles, limits)), [190, 30, 5])
    batch = np.radians([[-170.0, -50.0, -15.0], [10.0, 0.0, 0.0]])
    np.testing.assert_allclose(np.degrees(clamp_to_limits(batch, limits)),
                               [[190, -30, -10], [10, 0, 0]])


def test_wrap_angle():
    np.testing.assert_allclose(wrap_angle([np.pi, -np.pi, 3 * np.pi, 0.5]),
                               [np.pi, np.pi, np.pi, 0.5])


def test_within_limits_takes_the_equivalent_angles_the_limits_allow():
    from mocapd.animation.joint_decomposition import decompose_within_limits

    rng = np.random.default_rng(11)
    axes = np.array([[-1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # a left-handed order
    limits = np.radians([[-60.0, 180.0], [-45.0, 180.0], [-90.0, 90.0]])  # a shoulder
    wanted = rng.uniform(limits[:, 0], limits[:, 1], size=(500, 3))
    rotation = compose_angles(wanted, axes)
    got = decompose_within_limits(rotation, axes, limits)
    assert np.all((got >= limits[:, 0] - 1e-9) & (got <= limits[:, 1] + 1e-9))
    # whichever of the two equivalent sets it took, it is the same rotation, unclipped
    np.testing.assert_allclose(compose_angles(got, axes), rotation, atol=1e-9)
    plain = decompose(rotation, axes)
    outside = np.any((plain < limits[:, 0]) | (plain > limits[:, 1]), axis=1)
    assert outside.sum() > 50  # the plain decomposition alone would have been clipped
