"""Cubic-step weight trajectories (paper section 3.4, Figure 6).

An action's weight on each DOF of its scope moves from its current value to a desired
value over a transition duration, following the cubic step ``3 s^2 - 2 s^3`` (zero slope
at both ends, symmetric), where ``s`` is the elapsed fraction of the transition.

:class:`WeightTrajectory` holds that motion for all the DOF of one scope at once: one
start time and one duration (a start, stop or modify retargets the whole scope), and
per-DOF start and target weights.

Beside the weight, each slot has a *presence* in [0, 1]: 1 while the action is in
(starting towards, holding or modifying a non-zero weight), 0 when it is out, moving by
the same cubic step as the weight when a transition starts or ends the action's
presence on the slot. The weight says how much the action counts against the others
sharing a DOF; the presence says how far it has faded in from (or out to) nothing
(``docs/blending.md``).
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np


def cubic_step(s: np.ndarray | float) -> np.ndarray | float:
    """``3 s^2 - 2 s^3`` of ``s`` clipped to [0, 1]: 0 at 0, 1 at 1, flat at both ends."""
    if isinstance(s, float | int):
        s = min(max(float(s), 0.0), 1.0)
        return s * s * (3.0 - 2.0 * s)
    s = np.clip(np.asarray(s, dtype=float), 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def _read_only(a: np.ndarray) -> np.ndarray:
    view = a.view()
    view.flags.writeable = False
    return view


class WeightTrajectory:
    """Weights of ``n`` slots moving by a cubic step towards a target.

    ``retarget(target, duration, t)`` starts a transition from the weights at ``t`` to
    ``target``. With ``t=None`` the transition starts at the next :meth:`value` call (an
    action started before its agent's first frame). A zero duration jumps at once.
    """

    __slots__ = ("_duration", "_from", "_out", "_out_view", "_p_from", "_p_out", "_p_out_view",
                 "_p_to", "_pending", "_t0", "_to", "_transitioning", "generation")

    #: whether ``generation`` counts every change of what ``current`` and ``presence``
    #: hand out, so that a cache of anything computed from them holds while it stays the
    #: same (the agent's blend weights). A subclass is taken not to unless it says so
    #: itself (one that hands out other arrays, as the live-mocap availability does, must
    #: count those changes too before it may).
    counts_changes: ClassVar[bool] = True

    def __init_subclass__(cls, **kwargs: object) -> None:
        super().__init_subclass__(**kwargs)
        if "counts_changes" not in cls.__dict__:
            cls.counts_changes = False

    def __init__(self, n: int, initial: float = 0.0) -> None:
        self._from = np.full(n, float(initial))
        self._to = self._from.copy()
        self._out = self._from.copy()
        self._p_from = (self._from > 0.0).astype(float)
        self._p_to = self._p_from.copy()
        self._p_out = self._p_from.copy()
        self._t0 = 0.0
        self._duration = 0.0
        self._transitioning = False
        self._pending: tuple[np.ndarray, float] | None = None
        # (array, its read-only view): the views handed out, made again only when the
        # array is replaced (the arrays are never written in place once handed out)
        self._out_view: tuple[np.ndarray, np.ndarray] | None = None
        self._p_out_view: tuple[np.ndarray, np.ndarray] | None = None
        #: counts the changes of the weights or presences handed out (a cache of
        #: anything computed from them holds while it stays the same)
        self.generation = 0

    @property
    def target(self) -> np.ndarray:
        """The weights the trajectory is heading to (a copy)."""
        if self._pending is not None:
            return self._pending[0].copy()
        return self._to.copy()

    @property
    def current(self) -> np.ndarray:
        """The weights returned by the last :meth:`value` call (read-only view; the same
        object while the weights do not change)."""
        cached = self._out_view
        if cached is None or cached[0] is not self._out:
            cached = self._out_view = (self._out, _read_only(self._out))
        return cached[1]

    @property
    def presence(self) -> np.ndarray:
        """The presence of the last :meth:`value` call (read-only view, see module doc;
        the same object while the presence does not change)."""
        cached = self._p_out_view
        if cached is None or cached[0] is not self._p_out:
            cached = self._p_out_view = (self._p_out, _read_only(self._p_out))
        return cached[1]

    def retarget(self, target: np.ndarray | float, duration: float, t: float | None) -> None:
        """Move from the weights at ``t`` to ``target`` over ``duration`` seconds."""
        if not (duration >= 0.0 and math.isfinite(duration)):
            raise ValueError(f"transition duration must be finite and >= 0 s, got {duration!r}")
        goal = np.broadcast_to(np.asarray(target, dtype=float), self._to.shape).copy()
        if t is None:
            self._pending = (goal, float(duration))
            return
        self._pending = None
        self._from = self.value(t).copy()
        self._p_from = self._p_out.copy()
        self._p_to = (goal > 0.0).astype(float)
        self._to = goal
        self._t0 = float(t)
        self._duration = float(duration)
        self._transitioning = True
        self._out = self.value(t)

    def reset(self, value: float = 0.0) -> None:
        """Drop any transition and set every weight to ``value`` at once."""
        self._from = np.full_like(self._from, float(value))
        self._to = self._from.copy()
        self._out = self._from.copy()
        self._p_from = (self._from > 0.0).astype(float)
        self._p_to = self._p_from.copy()
        self._p_out = self._p_from.copy()
        self._transitioning = False
        self._pending = None
        self.generation += 1

    def value(self, t: float) -> np.ndarray:
        """The weights at time ``t`` (seconds); the returned array must not be modified."""
        if self._pending is not None:
            goal, duration = self._pending
            self._pending = None
            self.retarget(goal, duration, t)
        if not self._transitioning:
            return self._out
        if self._duration <= 0.0 or t >= self._t0 + self._duration:
            self._out = self._to.copy()
            self._p_out = self._p_to.copy()
            self._transitioning = False
            self.generation += 1
            return self._out
        s = (t - self._t0) / self._duration
        c = cubic_step(float(s))
        self._out = self._from + (self._to - self._from) * c
        self._p_out = self._p_from + (self._p_to - self._p_from) * c
        self.generation += 1
        return self._out

    def in_transition(self) -> bool:
        """Whether a transition is under way or pending."""
        return self._transitioning or self._pending is not None
