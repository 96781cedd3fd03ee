"""Where the tracker's transmitter sits in the world, and its axes (tracker -> world).

Magnetic trackers report in their transmitter's frame (for a Flock of Birds or a
Polhemus: X forward, Y right, Z down from the transmitter). The world of published
postures is right-handed with Y up. ``TrackerAlignment`` maps one to the other:
``p_world = R p_tracker + t`` and ``q_world = q_R * q_tracker``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from mocapd.rotations import matrix_to_quat, quat_to_matrix

_AXES = {"x": 0, "y": 1, "z": 2}


def axes_matrix(axes: Sequence[str]) -> np.ndarray:
    """The rotation whose columns are the tracker's x, y, z axes written in world axes.

    ``["+z", "-x", "-y"]`` says: tracker X points along world +Z, tracker Y along world
    -X, tracker Z along world -Y (a transmitter with Z down, X towards the performer's
    front). Raises ValueError for anything but a right-handed signed permutation.
    """
    if len(axes) != 3:
        raise ValueError(f"tracker axes need three entries, got {list(axes)!r}")
    m = np.zeros((3, 3))
    for column, text in enumerate(axes):
        t = str(text).strip().lower()
        if len(t) != 2 or t[0] not in "+-" or t[1] not in _AXES:
            raise ValueError(f"tracker axis {text!r} is not one of +x -x +y -y +z -z")
        m[_AXES[t[1]], column] = 1.0 if t[0] == "+" else -1.0
    if not np.allclose(m @ m.T, np.eye(3)) or np.linalg.det(m) < 0.5:
        raise ValueError(f"tracker axes {list(axes)!r} do not form a right-handed frame")
    return m


@dataclass(frozen=True)
class TrackerAlignment:
    """The tracker-to-world transform: rotation (w, x, y, z) and translation (metres)."""

    rotation: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        # The rotation matrix is used every frame: computed once (the class is frozen).
        rotation = np.asarray(self.rotation, dtype=float)
        object.__setattr__(self, "_matrix", quat_to_matrix(rotation))
        w, x, y, z = rotation
        # q_world = q_R * q as a matrix product: q_world = q @ _left.T
        object.__setattr__(self, "_left_t", np.array(
            [[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]]).T.copy())

    @classmethod
    def from_axes(cls, axes: Sequence[str], origin: Sequence[float] = (0.0, 0.0, 0.0)
                  ) -> TrackerAlignment:
        """From the tracker axes in world terms (see :func:`axes_matrix`) and the
        transmitter's position in the world."""
        return cls(matrix_to_quat(axes_matrix(axes)), np.asarray(origin, dtype=float))

    @property
    def rotation_matrix(self) -> np.ndarray:
        """The 3x3 world <- tracker rotation (the one ``apply`` uses; do not modify)."""
        return self._matrix  # type: ignore[attr-defined]

    @property
    def matrix(self) -> np.ndarray:
        """The 4x4 world <- tracker transform."""
        m = np.eye(4)
        m[:3, :3] = quat_to_matrix(self.rotation)
        m[:3, 3] = self.translation
        return m

    def apply(self, position: np.ndarray, orientation: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
        """World positions (N, 3) and orientations (N, 4) of tracker-frame readings."""
        world_pos = self.apply_position(np.asarray(position, dtype=float))
        world_rot = np.asarray(orientation, dtype=float) @ self._left_t
        return world_pos, world_rot

    def apply_position(self, position: np.ndarray) -> np.ndarray:
        """World positions (..., 3) of tracker-frame positions (..., 3)."""
        return position @ self._matrix.T + self.translation
