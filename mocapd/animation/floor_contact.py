"""Floor contact as an agent correction (paper section 4.4, Figure 15, Table 6).

Blending ignores velocity, gravity and phase, so a blended body can float above the floor
or sink into it (the paper's Figure 14). The paper's third solution works at the agent
level, after the blending: virtual sensors on each foot (here the heel and toe points
the skeleton declares) are measured against a floor plane, and the agent's location is
translated along the floor normal so that at least one sensor touches the floor and none
goes below it. Because the correction is applied to the posture the agent publishes,
state-dependent actions (those that read the agent's posture to make the next one) see
the corrected location on the next frame; the blending state itself is not corrected,
so the translation never accumulates from frame to frame.

Only the nodes between the skeleton's root and the sensor nodes are composed (a small
forward kinematics restricted to those chains, pointer jumping as in
:mod:`mocapd.animation.kinematics`), and every sensor is measured in one array pass.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from mocapd.animation.agent import Agent, Correction
from mocapd.animation.kinematics import coordinate_axis_layout, fk_plan
from mocapd.animation.skeleton import Posture, Skeleton

__all__ = ["FLOOR_MODES", "FloorContact", "FloorContactError", "foot_sensors"]

#: ``touch``: the lowest sensor is put on the floor every frame (a body in stance: it
#: neither floats nor sinks). ``no_penetration``: the body is only lifted when a sensor
#: is below the floor; a body above it (a jump, a foot swing of both feet) stays there.
FLOOR_MODES = ("touch", "no_penetration")

_EXTRAS_KEY = "foot_contacts"


class FloorContactError(ValueError):
    """The floor-contact correction cannot be set up for this skeleton or these options."""


def foot_sensors(skeleton: Skeleton, segments: Iterable[str] | None = None
                 ) -> tuple[list[str], np.ndarray, np.ndarray]:
    """The virtual floor sensors a skeleton declares in ``extras["foot_contacts"]``.

    The extras map a segment name to point names to (3,) points in that segment node's
    frame (metres). Returns ``(names, nodes, points)``: ``"segment.point"`` names, the
    (S,) node index of each sensor and its (S, 3) position in that node's frame.
    ``segments`` restricts the sensors to those segments. Raises
    :class:`FloorContactError` when the skeleton declares none (or none of ``segments``).
    """
    contacts = skeleton.extras.get(_EXTRAS_KEY) if hasattr(skeleton, "extras") else None
    if not isinstance(contacts, Mapping) or not contacts:
        raise FloorContactError(
            f"{skeleton.name}: the skeleton declares no foot contact points "
            f"(extras[{_EXTRAS_KEY!r}] maps a segment to its heel/toe points); floor "
            "contact needs at least one")
    wanted = None if segments is None else list(segments)
    if wanted is not None:
        unknown = sorted(set(wanted) - set(contacts))
        if unknown:
            raise FloorContactError(
                f"{skeleton.name}: no foot contact points on {', '.join(unknown)} "
                f"(segments with points: {', '.join(contacts)})")
    names: list[str] = []
    nodes: list[int] = []
    points: list[np.ndarray] = []
    for segment, entries in contacts.items():
        if wanted is not None and segment not in wanted:
            continue
        if segment not in skeleton.segments:
            raise FloorContactError(
                f"{skeleton.name}: foot contact segment {segment!r} is not a segment "
                f"of the skeleton")
        node = int(skeleton.segments[segment])
        for point_name, point in entries.items():
            p = np.asarray(point, dtype=np.float64).reshape(-1)
            if p.shape != (3,) or not np.all(np.isfinite(p)):
                raise FloorContactError(
                    f"{skeleton.name}: foot contact {segment}.{point_name} must be three "
                    f"finite numbers, got {point!r}")
            names.append(f"{segment}.{point_name}")
            nodes.append(node)
            points.append(p)
    if not names:
        raise FloorContactError(f"{skeleton.name}: the foot contact segments hold no points")
    return names, np.array(nodes, dtype=np.intp), np.array(points)


def _unit(vector: Sequence[float], what: str) -> np.ndarray:
    v = np.asarray(vector, dtype=np.float64).reshape(-1)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise FloorContactError(f"floor {what} must be three finite numbers, got {vector!r}")
    norm = float(np.linalg.norm(v))
    if norm < 1e-9:
        raise FloorContactError(f"floor {what} must not be zero, got {vector!r}")
    return v / norm


class _ChainFk:
    """Forward kinematics of the chains from the root to a few nodes only.

    The needed nodes (the targets and their ancestors) are renumbered parents-first;
    each frame writes their local transforms (offset, offset @ R(axis, dof) for a 1-DOF
    node, offset @ gm for the Global Motion node) and composes them by pointer jumping.
    """

    def __init__(self, skeleton: Skeleton, targets: np.ndarray) -> None:
        plan = fk_plan(skeleton)
        parents = skeleton.parents
        needed: set[int] = set()
        for node in np.unique(targets):
            i = int(node)
            while i >= 0 and i not in needed:
                needed.add(i)
                i = int(parents[i])
        nodes = np.array(sorted(needed), dtype=np.intp)  # parents-first order kept
        m = len(nodes)
        where = np.full(skeleton.n_nodes, -1, dtype=np.intp)
        where[nodes] = np.arange(m)
        self.targets = where[np.asarray(targets, dtype=np.intp)]
        self.offsets = np.concatenate([plan.offsets[nodes], np.eye(4)[None]])
        node_dof = skeleton.node_dof[nodes]
        is_dof = node_dof >= 0
        self.dof_slots = np.nonzero(is_dof)[0]
        self.dof_index = node_dof[is_dof].astype(np.intp)
        self.skew = plan.skew[self.dof_index]
        self.skew2 = plan.skew2[self.dof_index]
        self.offset_rot = self.offsets[self.dof_slots, :3, :3].copy()
        self.rotating_offsets = not np.allclose(self.offset_rot, np.eye(3), atol=0, rtol=0)
        self.coord_index = None if self.rotating_offsets else coordinate_axis_layout(
            skeleton.dof_axes[self.dof_index], self.dof_slots)
        self.gm_slot = int(where[skeleton.gm_node]) if skeleton.gm_node >= 0 else -1
        local_parent = np.where(parents[nodes] < 0, m, where[parents[nodes]]).astype(np.intp)
        anc = np.append(local_parent, m)
        rounds = []
        while np.any(anc[:m] != m):
            rounds.append(anc.copy())
            anc = anc[anc]
        self.rounds = tuple(rounds)
        self._eye3 = np.eye(3)

    def globals_(self, dof: np.ndarray, gm: np.ndarray) -> np.ndarray:
        """(m + 1, 4, 4) world transforms of the needed nodes (last: the identity)."""
        local = self.offsets.copy()
        if self.coord_index is not None:
            theta = dof[self.dof_index]
            s = np.sin(theta)
            c = np.cos(theta)
            local.reshape(-1)[self.coord_index] = np.concatenate((c, c, s, -s))
        elif len(self.dof_slots):
            theta = dof[self.dof_index]
            s = np.sin(theta)[:, None, None]
            c = np.cos(theta)[:, None, None]
            r = self._eye3 + s * self.skew + (1.0 - c) * self.skew2
            if self.rotating_offsets:
                r = self.offset_rot @ r
            local[self.dof_slots, :3, :3] = r
        if self.gm_slot >= 0:
            local[self.gm_slot] = self.offsets[self.gm_slot] @ gm
        g = local
        for ancestors in self.rounds:
            g = np.matmul(g.take(ancestors, axis=0), g)
        return g


class FloorContact(Correction):
    """Keeps the feet on a floor plane by translating the agent's location (paper 4.4).

    Sensors: the points of ``skeleton.extras["foot_contacts"]`` (for the humanoid the heel
    and toe of each foot and the tip of the toes), optionally restricted to ``segments``.
    Floor: the plane through ``point`` with unit ``normal`` (default y = 0, +Y up); a
    tilted plane is allowed. ``offset`` (metres) is the static floor offset of the paper:
    how far above the foot model's sole the sensors sit (positive: the sole is below the
    sensors, so the sensors are kept that high; negative: below). A sensor's height is
    ``normal . (x - point) - offset``.

    ``mode`` (see :data:`FLOOR_MODES`): ``"touch"`` puts the lowest sensor on the floor
    every frame (height 0: the body neither floats nor sinks, as for a body in stance);
    ``"no_penetration"`` only lifts the body when a sensor is below the floor, and leaves
    a body above it where it is.

    The correction adds ``shift * normal`` to the world position of the Global Motion
    node (a translation of the whole body along the normal: vertical for a horizontal
    floor) and changes nothing else. After each :meth:`apply`, ``last_shift`` holds that
    translation (metres) and ``last_heights`` the corrected height of every sensor
    (names in ``sensor_names``).
    """

    def __init__(
        self,
        skeleton: Skeleton,
        *,
        point: Sequence[float] = (0.0, 0.0, 0.0),
        normal: Sequence[float] = (0.0, 1.0, 0.0),
        offset: float = 0.0,
        mode: str = "touch",
        segments: Iterable[str] | None = None,
    ) -> None:
        if mode not in FLOOR_MODES:
            raise FloorContactError(
                f"floor contact mode must be one of {', '.join(FLOOR_MODES)}, got {mode!r}")
        if skeleton.gm_node < 0:
            raise FloorContactError(
                f"{skeleton.name}: floor contact moves the Global Motion node, and this "
                "skeleton has none")
        above = skeleton.parents[skeleton.gm_node]
        while above >= 0:
            if skeleton.node_dof[above] >= 0:
                raise FloorContactError(
                    f"{skeleton.name}: a DOF node ({skeleton.node_names[above]}) lies above "
                    "the Global Motion node; floor contact needs the GM node's parent "
                    "frame fixed in the world")
            above = skeleton.parents[above]
        try:
            offset = float(offset)
        except (TypeError, ValueError):
            raise FloorContactError(f"floor offset must be a number, got {offset!r}") from None
        if not np.isfinite(offset):
            raise FloorContactError(f"floor offset must be finite, got {offset!r}")
        names, nodes, points = foot_sensors(skeleton, segments)
        self.skeleton = skeleton
        self.mode = mode
        self.point = np.asarray(point, dtype=np.float64).reshape(-1)
        if self.point.shape != (3,) or not np.all(np.isfinite(self.point)):
            raise FloorContactError(f"floor point must be three finite numbers, got {point!r}")
        self.normal = _unit(normal, "normal")
        self.offset = offset
        self.sensor_names = tuple(names)
        self.sensor_nodes = nodes
        self.sensor_points = points
        self._points_h = np.concatenate([points, np.ones((len(points), 1))], axis=1)
        self._fk = _ChainFk(skeleton, nodes)
        self._slots = self._fk.targets
        # The GM node's parent frame is fixed: a world translation v of the body is a
        # translation R_pre^T v of the GM matrix, where pre = global(parent) @ offset(gm).
        pre = np.eye(4)
        chain = []
        i = int(skeleton.gm_node)
        while i >= 0:
            chain.append(i)
            i = int(skeleton.parents[i])
        for node in reversed(chain):
            pre = pre @ skeleton.local_offsets[node]
        self._gm_direction = pre[:3, :3].T @ self.normal
        self._level = float(self.normal @ self.point) + offset
        self.last_shift = 0.0
        self.last_heights = np.zeros(len(names))

    def heights(self, posture: Posture) -> np.ndarray:
        """(S,) height of every sensor above the floor for ``posture`` (uncorrected)."""
        g = self._fk.globals_(np.asarray(posture.dof, dtype=np.float64),
                              np.asarray(posture.gm, dtype=np.float64))
        # height = n . (R p + t) - level = (R^T n) . p + n . t - level, for all sensors
        at = g.take(self._slots, axis=0)
        lifted = self.normal @ at[:, :3, :]  # (S, 4): n^T [R | t] per sensor
        return (lifted * self._points_h).sum(axis=1) - self._level

    def shift_for(self, heights: np.ndarray) -> float:
        """The translation along the normal (metres) the mode asks for these heights."""
        lowest = float(heights.min())
        if self.mode == "touch":
            return -lowest
        return max(0.0, -lowest)

    def apply(self, agent: Agent, posture: Posture) -> Posture:
        """The posture with its location moved along the normal (see the class doc)."""
        if agent is not None and agent.skeleton is not self.skeleton:
            raise FloorContactError(
                f"this floor contact was made for skeleton {self.skeleton.name!r}, not for "
                f"agent {agent.name!r}'s")
        heights = self.heights(posture)
        shift = self.shift_for(heights)
        self.last_shift = shift
        self.last_heights = heights + shift
        if shift == 0.0:
            return posture
        gm = np.array(posture.gm, dtype=np.float64)
        gm[:3, 3] += shift * self._gm_direction
        return Posture(posture.dof, gm)

    def describe(self) -> dict[str, Any]:
        """A JSON-able summary of the settings and the last correction."""
        return {
            "mode": self.mode,
            "point": self.point.tolist(),
            "normal": self.normal.tolist(),
            "offset": self.offset,
            "sensors": list(self.sensor_names),
            "last_shift": self.last_shift,
        }


def read_floor_table(section: Any) -> dict[str, Any]:
    """The keyword arguments of :class:`FloorContact` from a TOML table (``mode``,
    ``point``, ``normal``, ``offset``; a :class:`mocapd.tomlsource.Section`), each bad
    value a located error; unknown keys are refused."""
    import math

    def vec3(key: str, default: tuple[float, float, float]) -> tuple[float, float, float]:
        value = section.get(key, list, list(default))
        if len(value) != 3 or not all(
                isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                for v in value):
            raise section.error(key, f"must be three finite numbers, got {value!r}")
        return (float(value[0]), float(value[1]), float(value[2]))

    options = {
        "mode": section.get("mode", str, "touch", choices=FLOOR_MODES),
        "point": vec3("point", (0.0, 0.0, 0.0)),
        "normal": vec3("normal", (0.0, 1.0, 0.0)),
        "offset": section.get("offset", float, 0.0, minimum=-1.0, maximum=1.0),
    }
    section.reject_unknown()
    return options
