"""Per-DOF availability of a live action: fades body parts out when their sensor is lost.

A live-mocap action's own weight (start, stop, modify) is one cubic-step transition over
its whole scope. A lost sensor must fade only the body parts it drives, and back in when
it returns, independently of that. :class:`AvailabilityTrajectory` is the action's weight
trajectory with a per-slot availability factor in [0, 1] multiplied in: every slot moves
towards its own target (0 or 1) along a cubic step of ``fade_s`` seconds, on its own
clock, so overlapping losses and returns of different sensors never disturb each other.
The agent sees the product as the action's own weight and blends as usual.

``generation`` counts every change of the products handed out (``current``,
``presence``): the agent caches its blend weights by it (``counts_changes``).
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from mocapd.animation.weights import WeightTrajectory, cubic_step


class AvailabilityTrajectory(WeightTrajectory):
    """A :class:`WeightTrajectory` times a per-slot availability (see module doc)."""

    __slots__ = ("_avail_factor", "_avail_moving", "_avail_progress", "_avail_t",
                 "_avail_target", "_current_view", "_of_own", "_of_presence",
                 "_presence_product", "_presence_view", "_product", "fade_s")

    #: ``generation`` also counts every replacement of the products (``value``)
    counts_changes: ClassVar[bool] = True

    def __init__(self, n: int, fade_s: float = 0.3) -> None:
        super().__init__(n)
        self.fade_s = float(fade_s)
        self._avail_progress = np.ones(n)
        self._avail_target = np.ones(n)
        self._avail_t: float | None = None
        self._product = np.zeros(n)
        self._presence_product = np.zeros(n)
        self._avail_factor = np.ones(n)   # cubic_step(_avail_progress)
        self._avail_moving = False        # some slot's progress differs from its target
        # The own weights and presence the products were made of (the parent class
        # replaces its arrays, never edits them), and read-only views of the products:
        # while neither changes the same views are handed out, so the agent sees by
        # their identity that the weights did not change (agent.py's weights cache).
        self._of_own: np.ndarray | None = None
        self._of_presence: np.ndarray | None = None
        self._current_view = self._product.view()
        self._current_view.flags.writeable = False
        self._presence_view = self._presence_product.view()
        self._presence_view.flags.writeable = False

    def set_available(self, available: np.ndarray) -> None:
        """The slots that should be (True) or not be (False) available from now on."""
        self._avail_target = np.asarray(available, dtype=float).copy()
        self._avail_moving = True

    @property
    def availability(self) -> np.ndarray:
        """Current availability per slot, in [0, 1]."""
        return cubic_step(self._avail_progress)

    def value(self, t: float) -> np.ndarray:
        # (the parent's value(t) only when it has something to do: at rest it hands
        # out the same array)
        own = super().value(t) if self._pending is not None or self._transitioning \
            else self._out
        changed = False
        if self._avail_moving and self._avail_t is not None and t > self._avail_t:
            dt = t - self._avail_t
            step = 1.0 if self.fade_s <= 0 else dt / self.fade_s
            delta = np.clip(self._avail_target - self._avail_progress, -step, step)
            self._avail_progress = self._avail_progress + delta
            self._avail_factor = cubic_step(self._avail_progress)
            self._avail_moving = not np.array_equal(self._avail_progress, self._avail_target)
            changed = True
        self._avail_t = t
        if changed or own is not self._of_own or self._p_out is not self._of_presence:
            self._product = own * self._avail_factor
            # A lost sensor fades its slots out to nothing (or to the other actions there).
            self._presence_product = self._p_out * self._avail_factor
            self._of_own, self._of_presence = own, self._p_out
            self._current_view = self._product.view()
            self._current_view.flags.writeable = False
            self._presence_view = self._presence_product.view()
            self._presence_view.flags.writeable = False
            self.generation += 1      # new arrays handed out (counts_changes)
        return self._product

    @property
    def presence(self) -> np.ndarray:
        return self._presence_view

    @property
    def current(self) -> np.ndarray:
        return self._current_view
