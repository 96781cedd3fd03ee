"""The scope of an action (paper section 3.4, Scope).

A scope is the only place an action writes to. It holds, for the DOF the action drives,
their indices in the skeleton, the values the action's generator produced this frame,
and per DOF the desired weight (what the caller asked for), the action's own weight
(its cubic-step trajectory towards the desired one) and the effective weight (what the
agent's meta-controller actually used after priorities and normalisation).

An action may also drive the agent's location: then ``gm`` holds its Global Motion
contribution (a 4x4 homogeneous matrix) and the ``gm_*`` weights mirror the per-DOF ones.
"""

from __future__ import annotations

import numpy as np

from mocapd.animation.weights import WeightTrajectory


class Scope:
    """DOF indices, values and weights of one action (struct of arrays).

    ``dof`` is fixed at creation. ``values`` is written by the action's generator each
    frame; ``effective`` and ``gm_effective`` are written by the agent only.
    """

    __slots__ = (
        "dof",
        "drives_location",
        "effective",
        "gm",
        "gm_effective",
        "trajectory",
        "values",
    )

    def __init__(self, dof: np.ndarray, drives_location: bool = False) -> None:
        dof = np.asarray(dof, dtype=np.intp).reshape(-1)
        if len(np.unique(dof)) != len(dof):
            raise ValueError("a scope lists each DOF once")
        self.dof: np.ndarray = dof
        self.dof.flags.writeable = False
        self.drives_location = bool(drives_location)
        n = len(dof)
        self.values = np.zeros(n)
        self.effective = np.zeros(n)
        self.gm: np.ndarray | None = np.eye(4) if drives_location else None
        self.gm_effective = 0.0
        # One trajectory over the DOF slots plus, last, the location slot.
        self.trajectory = WeightTrajectory(n + (1 if drives_location else 0))

    @property
    def size(self) -> int:
        """How many DOF the scope drives."""
        return len(self.dof)

    @property
    def own(self) -> np.ndarray:
        """The action's own weights per DOF (its trajectory, before the agent's mixing)."""
        return self.trajectory.current[: self.size]

    @property
    def desired(self) -> np.ndarray:
        """The desired weight per DOF (the target of the current transition)."""
        return self.trajectory.target[: self.size]

    @property
    def gm_own(self) -> float:
        """The action's own weight on the location (0 if it does not drive it)."""
        return float(self.trajectory.current[-1]) if self.drives_location else 0.0

    @property
    def gm_desired(self) -> float:
        """The desired weight on the location (0 if it does not drive it)."""
        return float(self.trajectory.target[-1]) if self.drives_location else 0.0

    def clear_effective(self) -> None:
        """Zero the effective weights (the action is not mixed this frame)."""
        self.effective[:] = 0.0
        self.gm_effective = 0.0
