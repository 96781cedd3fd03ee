"""Equation 1 over (actions x slots): weight mixing by priority and the blend itself."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from mocapd.animation.blending import blend_values, mix_weights


def _present(own: np.ndarray) -> np.ndarray:
    """Every action fully in (presence 1) where it has a weight."""
    return (np.asarray(own) > 0.0).astype(float)


def test_a_lone_partial_weight_fully_in_drives_its_slot():
    # "their sum constantly equals 1.0": a desired weight counts against the others
    own = np.array([[0.3, 0.0, 1.0], [0.2, 0.5, 0.0]])
    eff, free = mix_weights(own, _present(own), np.array([0, 0]))
    np.testing.assert_allclose(eff, [[0.6, 0.0, 1.0], [0.4, 1.0, 0.0]])
    np.testing.assert_allclose(free, 0.0, atol=1e-15)


def test_fading_in_from_nothing_leaves_the_rest_free():
    own = np.array([[0.3, 0.0, 1.0], [0.2, 0.5, 0.0]])
    presence = np.array([[0.4, 0.0, 1.0], [0.1, 0.5, 0.0]])
    eff, free = mix_weights(own, presence, np.array([0, 0]))
    np.testing.assert_allclose(eff.sum(axis=0), [0.5, 0.5, 1.0])
    np.testing.assert_allclose(eff[:, 0], [0.3, 0.2])  # still in proportion to the weights
    np.testing.assert_allclose(free, [0.5, 0.5, 0.0])


def test_weights_above_one_are_normalised():
    own = np.array([[1.0, 0.6], [1.0, 0.6]])
    eff, free = mix_weights(own, _present(own), np.array([3, 3]))
    np.testing.assert_allclose(eff, [[0.5, 0.5], [0.5, 0.5]])
    np.testing.assert_allclose(free, 0.0)


def test_higher_priority_takes_its_share_first():
    # slot 0 shared, slot 1 only the low action's
    low = [1.0, 1.0]
    high = [0.25, 0.0]
    own = np.array([low, high])
    eff, free = mix_weights(own, _present(own), np.array([0, 5]))
    np.testing.assert_allclose(eff[1], [0.25, 0.0])
    np.testing.assert_allclose(eff[0], [0.75, 1.0])
    np.testing.assert_allclose(free, 0.0)


def test_three_levels_cascade():
    own = np.array([[1.0], [0.5], [0.5]])
    eff, free = mix_weights(own, _present(own), np.array([0, 1, 2]))
    np.testing.assert_allclose(eff[:, 0], [0.25, 0.25, 0.5])
    np.testing.assert_allclose(free, 0.0)


def test_no_actions_leaves_everything_free():
    eff, free = mix_weights(np.zeros((0, 4)), np.zeros((0, 4)), np.zeros(0, dtype=int))
    assert eff.shape == (0, 4)
    np.testing.assert_allclose(free, 1.0)


@settings(max_examples=200, deadline=None)
@given(
    own=arrays(float, (4, 6), elements=st.floats(0.0, 1.0)),
    presence=arrays(float, (4, 6), elements=st.floats(0.0, 1.0)),
    priority=arrays(int, (4,), elements=st.integers(0, 2)),
)
def test_mixed_weights_are_a_partition_of_one(own, presence, priority):
    presence = np.where(own > 0.0, presence, 0.0)
    eff, free = mix_weights(own, presence, priority)
    assert np.all(eff >= 0.0)
    assert np.all((free >= -1e-12) & (free <= 1.0 + 1e-12))
    np.testing.assert_allclose(eff.sum(axis=0) + free, 1.0)
    # the remainder is what is not yet (or no longer) present, nothing else
    some = own.sum(axis=0) > 1e-9  # (a negligible weight counts as none)
    np.testing.assert_allclose(free[some], 1.0 - np.minimum(presence.sum(axis=0), 1.0)[some],
                               atol=1e-12)
    # once an action is fully in, the actions sharing a slot sum to 1
    full = (presence >= 1.0).any(axis=0) & some
    np.testing.assert_allclose(eff.sum(axis=0)[full], 1.0)


@settings(max_examples=100, deadline=None)
@given(
    own=arrays(float, (3, 5), elements=st.floats(0.05, 1.0)),
    delta=arrays(float, (3, 5), elements=st.floats(-1e-5, 1e-5)),
    priority=arrays(int, (3,), elements=st.integers(0, 1)),
)
def test_mixed_weights_are_continuous(own, delta, priority):
    # own weights and presences moving together by a small step (a cubic transition)
    moved = np.clip(own + delta, 0.0, 1.0)
    a, _ = mix_weights(own, own, priority)
    b, _ = mix_weights(moved, moved, priority)
    assert np.max(np.abs(a - b)) <= 1e-3


def test_fade_in_from_nothing_keeps_the_held_value_for_the_remainder():
    held = np.array([0.4, -1.0])
    values = np.array([[1.0, 1.0]])
    own = np.array([[0.25, 0.0]])
    eff, free = mix_weights(own, own, np.array([0]))  # a fade-in to weight 1, a quarter in
    out = blend_values(held, values, eff, free)
    np.testing.assert_allclose(out, [0.75 * 0.4 + 0.25 * 1.0, -1.0])


def test_full_weights_ignore_the_held_value():
    held = np.array([10.0])
    values = np.array([[1.0], [3.0]])
    own = np.array([[0.25], [0.75]])
    eff, free = mix_weights(own, _present(own), np.array([0, 0]))
    np.testing.assert_allclose(blend_values(held, values, eff, free), [0.25 + 2.25])
