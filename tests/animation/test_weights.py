"""Cubic-step weight trajectories."""

from __future__ import annotations

import numpy as np
import pytest

from mocapd.animation.weights import WeightTrajectory, cubic_step


def test_cubic_step_ends_midpoint_and_clipping():
    s = np.array([-1.0, 0.0, 0.25, 0.5, 1.0, 2.0])
    np.testing.assert_allclose(cubic_step(s), [0.0, 0.0, 0.15625, 0.5, 1.0, 1.0])
    assert cubic_step(0.5) == 0.5
    # symmetric: f(s) + f(1 - s) = 1
    u = np.linspace(0, 1, 11)
    np.testing.assert_allclose(cubic_step(u) + cubic_step(1 - u), 1.0)


def test_cubic_step_has_flat_ends():
    h = 1e-6
    assert cubic_step(h) / h < 1e-5
    assert (1.0 - cubic_step(1.0 - h)) / h < 1e-5


def test_trajectory_follows_cubic_step_to_target():
    tr = WeightTrajectory(3)
    tr.retarget(0.8, duration=2.0, t=10.0)
    for t in np.linspace(10.0, 12.0, 9):
        expected = 0.8 * cubic_step((t - 10.0) / 2.0)
        np.testing.assert_allclose(tr.value(t), expected)
    assert not tr.in_transition()
    np.testing.assert_allclose(tr.value(100.0), 0.8)


def test_retarget_mid_transition_starts_from_current_value():
    tr = WeightTrajectory(2)
    tr.retarget(1.0, 1.0, t=0.0)
    mid = tr.value(0.5).copy()
    tr.retarget(0.0, 1.0, t=0.5)
    np.testing.assert_allclose(tr.value(0.5), mid)  # no jump
    np.testing.assert_allclose(tr.value(1.0), mid * (1 - cubic_step(0.5)))
    np.testing.assert_allclose(tr.value(1.5), 0.0)


def test_pending_retarget_starts_at_first_value_call():
    tr = WeightTrajectory(1)
    tr.retarget(1.0, 1.0, t=None)
    assert tr.in_transition()
    assert tr.value(5.0)[0] == 0.0
    np.testing.assert_allclose(tr.value(5.5), 0.5)
    np.testing.assert_allclose(tr.target, 1.0)


def test_zero_duration_jumps():
    tr = WeightTrajectory(2)
    tr.retarget([0.3, 0.6], 0.0, t=1.0)
    np.testing.assert_allclose(tr.value(1.0), [0.3, 0.6])


@pytest.mark.parametrize("duration", [-0.1, float("nan"), float("inf")])
def test_bad_duration_is_refused(duration):
    with pytest.raises(ValueError, match="duration"):
        WeightTrajectory(1).retarget(1.0, duration, t=0.0)
