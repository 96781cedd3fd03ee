"""Equation 1 of the paper over arrays: (actions x slots) weights and values.

A *slot* is one DOF of the skeleton (the agent adds one more slot for the location,
whose values are blended by :mod:`mocapd.animation.gm_blending`). Every function here works on
all actions and all slots at once; the only Python loop is over priority levels.

Two forms of the same formula live here: the reference on dense (actions x slots)
matrices (:func:`mix_weights`, :func:`blend_values`: any number of priority levels), and
the fast path the agent runs when every blended action has the same priority
(:func:`blend_one_level`, on the scopes' concatenated vectors). Both give the same
result to the last bit (``tests/animation/test_perf_equivalence_core.py``).

The formula, its reasons and worked cases are in ``docs/blending.md``. In short, for
slot ``d`` with blended actions ``i`` (own weight ``r_i``, presence ``q_i``, priority
``p_i``) and added actions ``j`` (own weight ``a_j``):

- priority levels are taken from the highest down, with ``free = 1`` at the start;
  a level with own weights summing to ``R`` gets the share ``min(R, 1) * free``, split
  in proportion to the own weights (``w_i = free * r_i / max(R, 1)``), and
  ``free *= 1 - min(R, 1)``;
- the slot's occupancy ``O = min(sum_i q_i, 1)`` says how far actions have faded in
  from nothing (or out to nothing): the weights are scaled to sum to ``O``
  (``w_i *= O / sum_i w_i``) and ``free = 1 - O`` is left to the held value. While an
  action is fully in, the weights sharing the slot sum to 1, whatever their desired
  weights;
- ``base = free * held + sum_i w_i theta_i`` (Equation 1, blended mode; ``held`` is the
  value the DOF had when it was last fully driven, which the remainder keeps while
  actions fade in from nothing or out to nothing);
- ``theta = base + sum_j a_j theta_j`` (Equation 1, added mode; the agent adds each
  added-mode scope onto its DOF, as added actions are not mixed with anything).
"""

from __future__ import annotations

import numpy as np

#: mixed weights summing to less on a slot count as none there (their scale would overflow)
_NEGLIGIBLE = 1e-12


def priority_levels(priority: np.ndarray) -> tuple[np.ndarray, ...]:
    """The rows of each priority level, highest level first (one entry: a single level).

    What :func:`mix_weights` loops over; the agent computes it once per set of blended
    actions instead of every frame.
    """
    priority = np.asarray(priority)
    levels = sorted(set(priority.tolist()))
    if len(levels) <= 1:
        return (np.arange(priority.shape[0]),)
    return tuple(np.nonzero(priority == level)[0] for level in levels[::-1])


def mix_weights(own: np.ndarray, presence: np.ndarray, priority: np.ndarray,
                levels: tuple[np.ndarray, ...] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Effective blended weights from the actions' own weights and presences.

    ``own`` and ``presence`` are (A, S): each blended action's own weight and presence
    on each slot (0 where the slot is outside its scope). ``priority`` is (A,).
    ``levels``, if given, is ``priority_levels(priority)`` computed beforehand. Returns
    ``(effective (A, S), free (S,))`` where ``free = 1 - effective.sum(0)`` (to rounding)
    is the share left to the held value.
    """
    own = np.asarray(own, dtype=float)
    presence = np.asarray(presence, dtype=float)
    n_actions, n_slots = own.shape
    if n_actions == 0:
        return np.zeros((0, n_slots)), np.ones(n_slots)
    if levels is None:
        levels = priority_levels(priority)
    if len(levels) == 1:
        effective = own / np.maximum(own.sum(axis=0), 1.0)
    else:
        effective = np.empty_like(own)
        free = np.ones(n_slots)
        for rows in levels:
            layer = own[rows]
            total = layer.sum(axis=0)
            effective[rows] = layer * (free / np.maximum(total, 1.0))
            free = free * (1.0 - np.minimum(total, 1.0))
    scale, free = _occupancy(effective.sum(axis=0), presence.sum(axis=0))
    return effective * scale, free


def _occupancy(used: np.ndarray, presence: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(scale of the weights, free share) once the slots' occupancy is applied; ``used``
    is the sum of the weights mixed by priority (summed, not ``1 - free``, which would
    lose the digits of a small weight)."""
    some = used > _NEGLIGIBLE
    occupied = np.where(some, np.minimum(presence, 1.0), 0.0)
    return occupied / np.where(some, used, 1.0), 1.0 - occupied


def blend_values(
    held: np.ndarray,
    values: np.ndarray,
    effective: np.ndarray,
    free: np.ndarray,
) -> np.ndarray:
    """Blended mode of Equation 1: ``free * held + sum_i effective_i * values_i``.

    ``held`` (S,), ``values`` and ``effective`` (A, S), ``free`` (S,).
    """
    return free * held + np.einsum("as,as->s", effective, values)



def blend_one_level(
    own_flat: np.ndarray,
    presence_flat: np.ndarray,
    own_cols: np.ndarray,
    value_cols: np.ndarray,
    value_pos: np.ndarray,
    values: np.ndarray,
    held: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`mix_weights` then :func:`blend_values` for one priority level, on the
    scopes' concatenated vectors instead of dense (actions x slots) matrices.

    ``own_flat`` and ``presence_flat`` hold each scope's own weights and presences one
    after the other (its DOF slots, then its location slot if it drives the location),
    ``own_cols`` the slot of each entry (slot ``n`` the location, ``n = len(held)``);
    ``values`` the scopes' DOF values concatenated, ``value_cols`` their slots and
    ``value_pos`` their entries in ``own_flat``. Returns (effective weights in the
    ``own_flat`` layout, free share per slot (n + 1,), the blended DOF (n,)).

    ``np.bincount`` adds each slot's terms in action order, as the dense column sums do
    (the dense zeros add nothing), so the result equals the reference to the last bit
    with half the array operations.
    """
    flat, free = one_level_weights(own_flat, presence_flat, own_cols, held.shape[0])
    return flat, free, one_level_values(flat[value_pos], value_cols, values, held, free)


def one_level_weights(own_flat: np.ndarray, presence_flat: np.ndarray, own_cols: np.ndarray,
                      n: int) -> tuple[np.ndarray, np.ndarray]:
    """The weights half of :func:`blend_one_level`: (effective weights in the
    ``own_flat`` layout, free share per slot (n + 1,)). They change only when the own
    weights or presences do, so the agent keeps them while no transition runs."""
    total = np.bincount(own_cols, weights=own_flat, minlength=n + 1)
    present = np.bincount(own_cols, weights=presence_flat, minlength=n + 1)
    flat = own_flat / np.maximum(total, 1.0)[own_cols]
    scale, free = _occupancy(np.bincount(own_cols, weights=flat, minlength=n + 1), present)
    return flat * scale[own_cols], free


def one_level_values(value_weights: np.ndarray, value_cols: np.ndarray, values: np.ndarray,
                     held: np.ndarray, free: np.ndarray) -> np.ndarray:
    """The values half of :func:`blend_one_level`: the blended DOF (n,) from the
    effective weights of the DOF entries (``flat[value_pos]``) and their values."""
    n = held.shape[0]
    weighted = np.bincount(value_cols, weights=value_weights * values, minlength=n)
    return free[:n] * held + weighted


def one_level_values_held(weights: np.ndarray, cols: np.ndarray, gathered: np.ndarray,
                          n: int) -> np.ndarray:
    """:func:`one_level_values` as one weighted sum: the blended DOF (n,).

    ``gathered`` starts with the scopes' DOF values then the held DOF (n), ``cols`` is
    ``value_cols`` then ``0 .. n-1`` and ``weights`` the effective weights of the DOF
    entries then the free share of each DOF. ``np.bincount`` adds each DOF's value
    terms in action order, then its ``free * held`` term: the reference's
    ``free * held + sum`` to the last bit (one addition, which commutes), in two array
    operations instead of four.
    """
    return np.bincount(cols, weights=weights * gathered[: cols.shape[0]], minlength=n)
