"""Blending of the Global Motion matrix: deltas, unwrapped axis-angle, fixed order."""

from __future__ import annotations

import math

import numpy as np

from mocapd.animation.gm_blending import (
    LocationTrack,
    blend_gm,
    exp_rotations,
    log_rotations,
    unwrap_rotvec,
)
from mocapd.rotations import (
    axis_angle_to_matrix,
    matrix_to_rotvec,
    rigid_matrix,
    rotvec_to_matrix,
)

Y = np.array([0.0, 1.0, 0.0])


def yaw(angle: float, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    return rigid_matrix(axis_angle_to_matrix(Y, angle), np.asarray(t, dtype=float))


def yaw_angle(m: np.ndarray) -> float:
    return math.atan2(m[0, 2], m[0, 0])


def test_unwrap_recovers_angles_beyond_pi():
    for true in [0.5, 3.0, 3.5, 6.0, 7.0, -4.0, 13.0]:
        principal = matrix_to_rotvec(axis_angle_to_matrix(Y, true))
        prev = Y * (true - 0.05)
        np.testing.assert_allclose(unwrap_rotvec(principal, prev), Y * true, atol=1e-9)


def test_unwrap_of_identity_keeps_the_previous_axis():
    out = unwrap_rotvec(np.zeros(3), Y * (2 * math.pi - 0.01))
    np.testing.assert_allclose(out, Y * 2 * math.pi)


def test_fast_log_and_exp_agree_with_the_rotation_module():
    rng = np.random.default_rng(7)
    axes = rng.normal(size=(400, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([rng.uniform(0, math.pi, 394),
                             [0.0, 1e-8, 1e-5, math.pi - 0.05, math.pi - 1e-7, math.pi]])
    vecs = axes * angles[:, None]
    mats = rotvec_to_matrix(vecs)
    np.testing.assert_allclose(exp_rotations(vecs), mats, atol=1e-12)
    logs = log_rotations(mats)
    # same rotation (a half turn has two equal vectors), angle in [0, pi]
    np.testing.assert_allclose(rotvec_to_matrix(logs), mats, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(logs, axis=1), angles, atol=1e-9)


def test_single_full_contribution_is_reached():
    current = yaw(0.3, (1.0, 0.0, 2.0))
    target = yaw(-1.2, (0.0, 0.5, -1.0))
    out = blend_gm(current, target[None], np.array([1.0]), [LocationTrack()])
    np.testing.assert_allclose(out, target, atol=1e-12)


def test_partial_weight_moves_part_of_the_way():
    current = yaw(0.0, (0.0, 0.0, 0.0))
    target = yaw(1.0, (2.0, 0.0, 0.0))
    out = blend_gm(current, target[None], np.array([0.25]), [LocationTrack()])
    assert math.isclose(yaw_angle(out), 0.25, abs_tol=1e-12)
    np.testing.assert_allclose(out[:3, 3], [0.5, 0.0, 0.0])
    np.testing.assert_allclose(out[:3, :3] @ out[:3, :3].T, np.eye(3), atol=1e-12)


def test_no_contribution_keeps_the_current_matrix():
    current = yaw(0.7, (1.0, 2.0, 3.0))
    out = blend_gm(current, np.zeros((0, 4, 4)), np.zeros(0), [])
    np.testing.assert_allclose(out, current)


def _spin_against_hold(unwrap: bool, frames: int = 1500, dt: float = 1 / 60) -> np.ndarray:
    """A contribution spinning at 2 rad/s (weight 0.7) against one held still (0.3)."""
    tracks = [LocationTrack(), LocationTrack()]
    gm = np.eye(4)
    angles = []
    for k in range(frames):
        spin = yaw(2.0 * k * dt)
        if not unwrap:
            for tr in tracks:
                tr.reset()
        gm = blend_gm(gm, np.stack([spin, np.eye(4)]), np.array([0.7, 0.3]), tracks)
        angles.append(yaw_angle(gm))
    return np.unwrap(np.array(angles))


def test_partial_weight_spin_passes_two_pi_without_a_jump():
    angles = _spin_against_hold(unwrap=True)
    steps = np.abs(np.diff(angles))
    assert steps.max() < 0.7 * 2.0 / 60 * 1.01  # never faster than the weighted spin
    total = 2.0 * 1499 / 60
    assert total > 6 * math.pi  # several turns of the spinning contribution
    # the blend turns at the weighted rate: 0.7 of the spinning contribution
    assert math.isclose(angles[-1], 0.7 * total, rel_tol=1e-3)


def test_without_unwrapping_the_same_blend_jumps():
    # Shows what the unwrapping is for: principal angles jump when a delta passes pi.
    steps = np.abs(np.diff(_spin_against_hold(unwrap=False)))
    assert steps.max() > 0.5


def test_contributions_multiply_in_the_given_order():
    a = rigid_matrix(axis_angle_to_matrix(np.array([1.0, 0, 0]), 1.0), np.zeros(3))
    b = rigid_matrix(axis_angle_to_matrix(np.array([0, 0, 1.0]), 1.0), np.zeros(3))
    w = np.array([0.5, 0.5])
    ab = blend_gm(np.eye(4), np.stack([a, b]), w, [LocationTrack(), LocationTrack()])
    ba = blend_gm(np.eye(4), np.stack([b, a]), w[::-1], [LocationTrack(), LocationTrack()])
    expected_ab = (axis_angle_to_matrix(np.array([1.0, 0, 0]), 0.5)
                   @ axis_angle_to_matrix(np.array([0, 0, 1.0]), 0.5))
    np.testing.assert_allclose(ab[:3, :3], expected_ab, atol=1e-12)
    assert not np.allclose(ab, ba)  # the order matters, hence it is fixed


def test_identity_deltas_stay_finite_and_exact():
    tracks = [LocationTrack()]
    target = yaw(0.4, (1.0, 0.0, 0.0))
    gm = target.copy()
    for _ in range(5):  # the contribution is where the agent already is
        gm = blend_gm(gm, target[None], np.array([0.5]), tracks)
    np.testing.assert_allclose(gm, target, atol=1e-12)
    assert np.isfinite(tracks[0].rotvec).all()


def test_rotation_stays_orthonormal_over_long_runs():
    tracks = [LocationTrack(), LocationTrack()]
    axis_a = np.array([0.3, 0.9, 0.1]) / np.linalg.norm([0.3, 0.9, 0.1])
    axis_b = np.array([1.0, 0.0, 0.2]) / np.linalg.norm([1.0, 0.0, 0.2])
    gm = np.eye(4)
    for k in range(6000):
        a = rigid_matrix(axis_angle_to_matrix(axis_a, 0.013 * k), np.zeros(3))
        b = rigid_matrix(axis_angle_to_matrix(axis_b, -0.007 * k), np.zeros(3))
        gm = blend_gm(gm, np.stack([a, b]), np.array([0.6, 0.4]), tracks,
                      renormalise=k % 64 == 0)
        assert np.isfinite(gm).all()
    r = gm[:3, :3]
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(gm[3], [0, 0, 0, 1])


def test_full_weight_sole_contribution_then_partial_weight_stays_continuous():
    tracks = [LocationTrack()]
    gm = np.eye(4)
    angles = []
    for k in range(400):
        weight = 1.0 if k < 200 else 0.6  # drops below 1 past several half turns
        spin = yaw(0.1 * k)
        gm = blend_gm(gm, spin[None], np.array([weight]), tracks)
        if k < 200:
            np.testing.assert_allclose(gm, spin, atol=1e-12)
        angles.append(yaw_angle(gm))
    steps = np.diff(np.unwrap(angles))
    assert steps.min() > 0.0 and steps.max() < 0.1 + 1e-9
