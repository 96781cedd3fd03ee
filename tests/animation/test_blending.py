"""Equation 1 over (actions x slots): weight mixing by priority and the blend itself."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from mocapd.animation.blending import blend_values, mix_weights


def test_weights_below_one_are_kept_and_the_rest_is_free():
    own = np.array([[0.3, 0.0, 1.0], [0.2, 0.5, 0.0]])
    eff, free = mix_weights(own, np.array([0, 0]))
    np.testing.assert_allclose(eff, own)
    np.testing.assert_allclose(free, [0.5, 0.5, 0.0])


def test_weights_above_one_are_normalised():
    own = np.array([[1.0, 0.6], [1.0, 0.6]])
    eff, free = mix_weights(own, np.array([3, 3]))
    np.testing.assert_allclose(eff, [[0.5, 0.5], [0.5, 0.5]])
    np.testing.assert_allclose(free, 0.0)


def test_higher_priority_takes_its_share_first():
    # slot 0 shared, slot 1 only the low action's
    low = [1.0, 1.0]
    high = [0.25, 0.0]
    eff, free = mix_weights(np.array([low, high]), np.array([0, 5]))
    np.testing.assert_allclose(eff[1], [0.25, 0.0])
    np.testing.assert_allclose(eff[0], [0.75, 1.0])
    np.testing.assert_allclose(free, 0.0)


def test_three_levels_cascade():
    own = np.array([[1.0], [0.5], [0.5]])
    eff, free = mix_weights(own, np.array([0, 1, 2]))
    np.testing.assert_allclose(eff[:, 0], [0.25, 0.25, 0.5])
    np.testing.assert_allclose(free, 0.0)


def test_no_actions_leaves_everything_free():
    eff, free = mix_weights(np.zeros((0, 4)), np.zeros(0, dtype=int))
    assert eff.shape == (0, 4)
    np.testing.assert_allclose(free, 1.0)


@settings(max_examples=200, deadline=None)
@given(
    own=arrays(float, (4, 6), elements=st.floats(0.0, 1.0)),
    priority=arrays(int, (4,), elements=st.integers(0, 2)),
)
def test_mixed_weights_are_a_partition_of_one(own, priority):
    eff, free = mix_weights(own, priority)
    assert np.all(eff >= 0.0)
    assert np.all(eff <= own + 1e-12)  # mixing never raises an action above its own weight
    assert np.all((free >= -1e-12) & (free <= 1.0 + 1e-12))
    np.testing.assert_allclose(eff.sum(axis=0) + free, 1.0)
    # an action fully on at the top level takes the whole slot
    top = priority == priority.max()
    single_full = (own[top] >= 1.0).sum(axis=0) == 1
    if top.sum() == 1:
        np.testing.assert_allclose(eff[top][0][single_full], 1.0)


@settings(max_examples=100, deadline=None)
@given(
    own=arrays(float, (3, 5), elements=st.floats(0.0, 1.0)),
    delta=arrays(float, (3, 5), elements=st.floats(-1e-4, 1e-4)),
    priority=arrays(int, (3,), elements=st.integers(0, 1)),
)
def test_mixed_weights_are_continuous(own, delta, priority):
    moved = np.clip(own + delta, 0.0, 1.0)
    a, _ = mix_weights(own, priority)
    b, _ = mix_weights(moved, priority)
    # Lipschitz bound: a small change of own weights moves effective weights a little
    assert np.max(np.abs(a - b)) <= 1e-3


def test_fade_in_from_nothing_keeps_the_current_value_for_the_remainder():
    previous = np.array([0.4, -1.0])
    values = np.array([[1.0, 1.0]])
    eff, free = mix_weights(np.array([[0.25, 0.0]]), np.array([0]))
    out = blend_values(previous, values, eff, free)
    np.testing.assert_allclose(out, [0.75 * 0.4 + 0.25 * 1.0, -1.0])


def test_full_weights_ignore_the_previous_value():
    previous = np.array([10.0])
    values = np.array([[1.0], [3.0]])
    eff, free = mix_weights(np.array([[0.25], [0.75]]), np.array([0, 0]))
    np.testing.assert_allclose(blend_values(previous, values, eff, free), [0.25 + 2.25])

