"""The simulated motion-flow root (paper section 4.2, Algorithm 1): any node as the root.

By default the motion flows from the Global Motion node down the tree: the spine base is
placed by the actions' location and the rest of the body hangs from it. Some motions are
rooted elsewhere: a hand on a horizontal bar stays where it is and the body swings
around it. Re-parenting the tree is not an option (actions may not change the
hierarchy, and two actions could ask for different roots), so the root is *simulated*:
the posture (DOF values) is left as it is and only the global placement changes. Each
frame :class:`MotionFlow` computes the correction ``D`` of the GM matrix that keeps the
root node where it was, ``GM' = D @ GM``.

An action asks for a root when it starts (``Agent.start(..., root="r_fist")``); the most
recently activated running action that asks for one decides (paper: "the most recently
activated action controls the MFS choice"). The switch is abrupt by default: the new root
is held from where it is at that frame, so nothing jumps, only which node stays still
changes; with ``fade`` seconds the correction moves from the old root's to the new
one's along a cubic step (the paper's "fade-in fade-out of the GM delta"). When no
action asks for a root any more, the correction in use stays: the body remains where the
last root left it.

``lock = "position"`` (default) keeps the root node's position: the body turns around it
as its actions turn it (a gymnast swinging about the bar). ``lock = "pose"`` keeps its
whole placement, orientation too (a hand flat on a table).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from mocapd.animation.correction import Correction
from mocapd.animation.kinematics import local_transforms
from mocapd.animation.skeleton import Posture, Skeleton
from mocapd.animation.weights import cubic_step
from mocapd.rotations import matrix_to_rotvec, rigid_inverse, rotvec_to_matrix

LOCKS = ("position", "pose")


class MotionFlow(Correction):
    """The sMFS correction of one agent (add it to ``agent.corrections``)."""

    def __init__(self, skeleton: Skeleton, lock: str = "position", fade: float = 0.0) -> None:
        if lock not in LOCKS:
            raise ValueError(f"unknown lock {lock!r}; locks are {', '.join(LOCKS)}")
        if not (math.isfinite(fade) and fade >= 0.0):
            raise ValueError(f"fade must be finite and >= 0 s, got {fade!r}")
        if skeleton.gm_node < 0:
            raise ValueError(f"{skeleton.name}: no Global Motion node to correct")
        if skeleton.parents[skeleton.gm_node] >= 0 or not np.array_equal(
                skeleton.local_offsets[skeleton.gm_node], np.eye(4)):
            # (every shipped model: the GM matrix is then the GM node's world placement)
            raise ValueError(f"{skeleton.name}: the motion-flow root needs the Global Motion "
                             "node at the top of the tree, without an offset")
        self.skeleton = skeleton
        self.lock = lock
        self.fade = float(fade)
        #: the correction in use (world, applied on the left of the GM matrix)
        self.correction = np.eye(4)
        #: the node held still, or None (the default flow from the GM node)
        self.root: int | None = None
        self._anchor: np.ndarray | None = None
        self._owner: object | None = None
        self._fade_from: np.ndarray | None = None
        self._fade_start = 0.0
        self._paths: dict[int, np.ndarray] = {}

    def describe(self) -> dict[str, object]:
        """What the correction does now (JSON-able)."""
        return {"root": None if self.root is None else self.skeleton.node_names[self.root],
                "lock": self.lock, "fade": self.fade,
                "correction": self.correction.tolist()}

    # -- the frame -----------------------------------------------------------------------

    def apply(self, agent: Any, posture: Posture) -> Posture:
        root, owner = self._wanted(agent)
        t = agent.time if agent.time is not None else 0.0
        if owner is not self._owner:
            self._switch(root, owner, posture, t)
        if self.root is not None:
            target = self._holding(posture)
            if self._fade_from is not None:
                s = (t - self._fade_start) / self.fade if self.fade > 0 else 1.0
                if s >= 1.0:
                    self._fade_from = None
                else:
                    target = _interpolate(self._fade_from, target, float(cubic_step(s)))
            self.correction = target
        if np.array_equal(self.correction, np.eye(4)):
            return posture
        return Posture(posture.dof, self.correction @ posture.gm)

    def _wanted(self, agent: Any) -> tuple[int | None, object | None]:
        """The root of the most recently activated running action that asks for one."""
        best, best_at = None, -math.inf
        for action in agent.actions.values():
            root = getattr(action, "flow_root", None)
            if root is None or not action.running or action.activated_at is None:
                continue
            if action.activated_at >= best_at:
                best, best_at = action, action.activated_at
        if best is None:
            return None, None
        return self.skeleton.resolve_node(best.flow_root), best

    def _switch(self, root: int | None, owner: object | None, posture: Posture,
                t: float) -> None:
        self._owner = owner
        self.root = root
        if root is None:
            self._anchor = None
            self._fade_from = None
            return  # the correction in use stays: the body stays where it is
        # Held from where it is now (with the correction in use): nothing jumps.
        self._anchor = self.correction @ posture.gm @ self._relative(root, posture.dof)
        self._fade_from = self.correction.copy() if self.fade > 0 else None
        self._fade_start = t

    def _holding(self, posture: Posture) -> np.ndarray:
        """The correction that puts the root back on its anchor for this posture."""
        assert self.root is not None and self._anchor is not None
        placed = posture.gm @ self._relative(self.root, posture.dof)
        if self.lock == "pose":
            return self._anchor @ rigid_inverse(placed)
        out = self.correction.copy()
        out[:3, 3] = self._anchor[:3, 3] - out[:3, :3] @ placed[:3, 3]
        return out

    def _relative(self, node: int, dof: np.ndarray) -> np.ndarray:
        """(4, 4) ``node``'s placement relative to the GM matrix (the chain of local
        transforms from below the GM node down to the node)."""
        path = self._paths.get(node)
        sk = self.skeleton
        if path is None:
            chain = []
            n = node
            while n >= 0 and n != sk.gm_node:
                chain.append(n)
                n = int(sk.parents[n])
            if n != sk.gm_node:
                raise ValueError(f"{sk.name}: node {sk.node_names[node]!r} is not below the "
                                 "Global Motion node")
            path = self._paths[node] = np.array(chain[::-1], dtype=np.intp)
        local = local_transforms(sk, dof)
        out = np.eye(4)
        for n in path:
            out = out @ local[n]
        return out


def _interpolate(a: np.ndarray, b: np.ndarray, s: float) -> np.ndarray:
    """The rigid transform a fraction ``s`` of the way from ``a`` to ``b``."""
    out = np.eye(4)
    delta = matrix_to_rotvec(a[:3, :3].T @ b[:3, :3])
    out[:3, :3] = a[:3, :3] @ rotvec_to_matrix(delta * s)
    out[:3, 3] = a[:3, 3] + (b[:3, 3] - a[:3, 3]) * s
    return out
