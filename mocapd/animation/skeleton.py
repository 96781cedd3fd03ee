"""The articulated model an agent animates: nodes, DOF, joints, body parts, geometry.

A skeleton is a tree of nodes stored as arrays in parents-first order (paper section 2).
Node types follow the paper: a 1-DOF joint rotates about one fixed axis of its own frame,
the 6-DOF Global Motion (GM) node is placed by a 4x4 matrix, a neutral node is a static
offset, a geometry node only carries shapes. Every node has a static ``local_offsets``
transform from its parent frame, applied before the node's own DOF rotation:
``local(node) = local_offsets[node] @ R(dof_axes[d], dof[d])``.

A *joint* is a named group of consecutive co-located 1-DOF nodes (``l_shoulder`` =
flexion, abduction, medial rotation); a *body part* (paper Table 1) is a set of DOF.
Skeletons are built with :class:`SkeletonBuilder` and are immutable afterwards.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from types import MappingProxyType
from typing import Any, ClassVar

import numpy as np

__all__ = [
    "SHAPES",
    "Geometry",
    "Joint",
    "NodeType",
    "Posture",
    "Skeleton",
    "SkeletonBuilder",
    "SkeletonError",
]

SHAPES = ("sphere", "box", "capsule", "cylinder")


class SkeletonError(ValueError):
    """An inconsistent skeleton description (bad parent, duplicate name, bad limits...)."""


class NodeType(IntEnum):
    """The paper's node types."""

    NEUTRAL = 0
    JOINT_1DOF = 1
    JOINT_6DOF = 2
    GEOMETRY = 3


@dataclass(frozen=True)
class Joint:
    """A named anatomical joint made of consecutive 1-DOF nodes.

    Attributes:
        name: ``"l_shoulder"``.
        dofs: DOF indices in chain order (parent side first).
        node: the last node of the joint: the frame the child segment hangs from.
        body_part: the Table 1 part name, e.g. ``"L_U_ARM"``.
    """

    name: str
    dofs: np.ndarray
    node: int
    body_part: str


@dataclass(frozen=True)
class Geometry:
    """A display / collision shape attached to a node.

    ``size`` per shape: sphere ``(radius,)``; box ``(x, y, z)`` full extents; capsule and
    cylinder ``(radius, length)`` with the axis along the geometry frame's Y and the
    length of the cylindrical part (a capsule adds a hemisphere at each end).
    ``offset`` (4, 4) places the geometry frame (centre of the shape) in the node frame.
    """

    name: str
    shape: str
    node: int
    size: np.ndarray
    offset: np.ndarray


@dataclass
class Posture:
    """The state an agent publishes: DOF values and the Global Motion matrix.

    Attributes:
        dof: (n_dof,) float64 radians.
        gm: (4, 4) Global Motion matrix (world <- spine base).
    """

    dof: np.ndarray
    gm: np.ndarray = field(default_factory=lambda: np.eye(4))

    def copy(self) -> Posture:
        """A deep copy (arrays are copied)."""
        return Posture(self.dof.copy(), self.gm.copy())


class Skeleton:
    """An immutable articulated model in struct-of-arrays form (see module docstring).

    Attributes:
        name, version: identify the model (the version changes when the model does).
        node_names: (n_nodes) names, unique.
        parents: (n_nodes,) int32 parent index, -1 for the root; parents come first.
        node_types: (n_nodes,) int8 :class:`NodeType`.
        local_offsets: (n_nodes, 4, 4) static parent -> node transforms.
        node_dof: (n_nodes,) DOF index of a 1-DOF node, else -1.
        gm_node: index of the 6-DOF Global Motion node (-1 if none).
        dof_names, dof_node, dof_axes, dof_limits, rest_dof: per-DOF name, node, unit
            axis in the node frame, [min, max] radians, rest value.
        joints: every :class:`Joint` in node order.
        body_parts: part name -> sorted DOF indices; ``body_part_names`` their order and
            ``part_of_dof`` each DOF's index into it.
        segments: segment name -> the node whose frame is that segment's frame.
        geometries: the shapes attached to nodes.
        rest_gm: (4, 4) the GM matrix of the rest posture.
        extras: model-specific JSON-able facts (the humanoid's height, foot contacts).
    """

    def __init__(
        self,
        *,
        name: str,
        version: int,
        node_names: Sequence[str],
        parents: Sequence[int],
        node_types: Sequence[int],
        local_offsets: np.ndarray,
        node_dof: Sequence[int],
        gm_node: int,
        dof_names: Sequence[str],
        dof_axes: np.ndarray,
        dof_limits: np.ndarray,
        rest_dof: np.ndarray,
        joints: Sequence[Joint],
        body_part_names: Sequence[str],
        part_of_dof: Sequence[int],
        segments: Mapping[str, int],
        geometries: Sequence[Geometry],
        rest_gm: np.ndarray | None = None,
        extras: Mapping[str, Any] | None = None,
    ) -> None:
        self.name = str(name)
        self.version = int(version)
        self.node_names = tuple(node_names)
        self.parents = np.asarray(parents, dtype=np.int32)
        self.node_types = np.asarray(node_types, dtype=np.int8)
        self.local_offsets = np.asarray(local_offsets, dtype=np.float64).reshape(-1, 4, 4)
        self.node_dof = np.asarray(node_dof, dtype=np.int32)
        self.gm_node = int(gm_node)
        self.dof_names = tuple(dof_names)
        self.dof_axes = np.asarray(dof_axes, dtype=np.float64).reshape(-1, 3)
        self.dof_limits = np.asarray(dof_limits, dtype=np.float64).reshape(-1, 2)
        self.rest_dof = np.asarray(rest_dof, dtype=np.float64).reshape(-1)
        self.joints = tuple(_frozen_joint(j) for j in joints)
        self.body_part_names = tuple(body_part_names)
        self.part_of_dof = np.asarray(part_of_dof, dtype=np.int32)
        self.segments = MappingProxyType({str(k): int(v) for k, v in segments.items()})
        self.geometries = tuple(_frozen_geometry(g) for g in geometries)
        self.rest_gm = np.eye(4) if rest_gm is None else np.asarray(rest_gm, dtype=np.float64)
        self.extras = _freeze(dict(extras or {}))
        dof_node = np.full(len(self.dof_names), -1, dtype=np.int32)
        is_dof = self.node_dof >= 0
        dof_node[self.node_dof[is_dof]] = np.nonzero(is_dof)[0]
        self.dof_node = dof_node
        self.body_parts = {
            part: np.nonzero(self.part_of_dof == i)[0]
            for i, part in enumerate(self.body_part_names)
        }
        self._node_index = {n: i for i, n in enumerate(self.node_names)}
        self._dof_index = {n: i for i, n in enumerate(self.dof_names)}
        self._joint_index = {j.name: j for j in self.joints}
        self._validate()
        # Immutable, not merely read-only: arrays over bytes objects cannot be made
        # writable again (``setflags(write=True)`` raises), so no action can change
        # the model it was given.
        for attr in ("parents", "node_types", "local_offsets", "node_dof", "dof_node",
                     "dof_axes", "dof_limits", "rest_dof", "part_of_dof", "rest_gm"):
            setattr(self, attr, _frozen(getattr(self, attr)))
        self.body_parts = MappingProxyType(
            {part: _frozen(dofs) for part, dofs in self.body_parts.items()})
        self._node_index = MappingProxyType(self._node_index)
        self._dof_index = MappingProxyType(self._dof_index)
        self._joint_index = MappingProxyType(self._joint_index)
        self._sealed = True

    def __setattr__(self, name: str, value: Any) -> None:
        if getattr(self, "_sealed", False):
            raise AttributeError(f"{self.name}: a skeleton is immutable (cannot set {name!r}); "
                                 "build a new one with SkeletonBuilder")
        super().__setattr__(name, value)

    def __delattr__(self, name: str) -> None:
        raise AttributeError(f"{self.name}: a skeleton is immutable (cannot delete {name!r})")

    # ------------------------------------------------------------------ checks
    def _validate(self) -> None:
        n, k = len(self.node_names), len(self.dof_names)
        if len(self._node_index) != n:
            raise SkeletonError(f"{self.name}: duplicate node names")
        if len(self._dof_index) != k:
            raise SkeletonError(f"{self.name}: duplicate DOF names")
        for arr, label in ((self.parents, "parents"), (self.node_types, "node_types"),
                           (self.node_dof, "node_dof"), (self.local_offsets, "local_offsets")):
            if arr.shape[0] != n:
                raise SkeletonError(f"{self.name}: {label} has {arr.shape[0]} rows, {n} nodes")
        for arr, label in ((self.dof_axes, "dof_axes"), (self.dof_limits, "dof_limits"),
                           (self.rest_dof, "rest_dof"), (self.part_of_dof, "part_of_dof")):
            if arr.shape[0] != k:
                raise SkeletonError(f"{self.name}: {label} has {arr.shape[0]} rows, {k} DOF")
        if n and self.parents[0] != -1:
            raise SkeletonError(f"{self.name}: node 0 must be the root")
        bad = np.nonzero((self.parents >= np.arange(n)) | (self.parents < -1))[0]
        if bad.size:
            raise SkeletonError(
                f"{self.name}: nodes not in parents-first order: "
                + ", ".join(self.node_names[i] for i in bad[:5])
            )
        is_dof_node = self.node_types == NodeType.JOINT_1DOF
        if not np.array_equal(is_dof_node, self.node_dof >= 0):
            raise SkeletonError(f"{self.name}: node_dof must be set exactly on 1-DOF nodes")
        if np.any(self.dof_node < 0) or np.unique(self.node_dof[is_dof_node]).size != k:
            raise SkeletonError(f"{self.name}: every DOF needs exactly one 1-DOF node")
        six = np.nonzero(self.node_types == NodeType.JOINT_6DOF)[0]
        if six.size > 1 or (six.size == 1 and six[0] != self.gm_node) or (
            six.size == 0 and self.gm_node != -1
        ):
            raise SkeletonError(f"{self.name}: gm_node must be the one 6-DOF node")
        norms = np.linalg.norm(self.dof_axes, axis=1)
        if np.any(np.abs(norms - 1.0) > 1e-9):
            bad_axes = [self.dof_names[i] for i in np.nonzero(np.abs(norms - 1) > 1e-9)[0]]
            raise SkeletonError(f"{self.name}: axes not unit length: {bad_axes[:5]}")
        lo, hi = self.dof_limits[:, 0], self.dof_limits[:, 1]
        wrong = np.nonzero(~(lo <= hi) | ~(self.rest_dof >= lo) | ~(self.rest_dof <= hi))[0]
        if wrong.size:
            raise SkeletonError(
                f"{self.name}: limits empty or rest value outside them: "
                + ", ".join(self.dof_names[i] for i in wrong[:5])
            )
        n_parts = len(self.body_part_names)
        if k and (self.part_of_dof.min() < 0 or self.part_of_dof.max() >= n_parts):
            raise SkeletonError(f"{self.name}: every DOF must belong to a known body part")
        for seg, node in self.segments.items():
            if not 0 <= node < n:
                raise SkeletonError(f"{self.name}: segment {seg!r} names node {node}")
        for geo in self.geometries:
            if geo.shape not in SHAPES:
                raise SkeletonError(f"{self.name}: geometry {geo.name!r}: unknown shape")
            if not 0 <= geo.node < n:
                raise SkeletonError(f"{self.name}: geometry {geo.name!r} names node {geo.node}")

    # ------------------------------------------------------------------ sizes
    @property
    def n_nodes(self) -> int:
        """Number of nodes."""
        return len(self.node_names)

    @property
    def n_dof(self) -> int:
        """Number of 1-DOF joint values in a posture (the GM matrix is separate)."""
        return len(self.dof_names)

    # ------------------------------------------------------------------ lookups
    def node_index(self, name: str) -> int:
        """Index of the node called ``name`` (KeyError naming it if unknown)."""
        try:
            return self._node_index[name]
        except KeyError:
            raise KeyError(f"{self.name}: no node {name!r}") from None

    def dof_index(self, name: str) -> int:
        """Index of the DOF called ``name`` (KeyError naming it if unknown)."""
        try:
            return self._dof_index[name]
        except KeyError:
            raise KeyError(f"{self.name}: no DOF {name!r}") from None

    def joint(self, name: str) -> Joint:
        """The joint called ``name`` (KeyError naming it if unknown)."""
        try:
            return self._joint_index[name]
        except KeyError:
            raise KeyError(f"{self.name}: no joint {name!r}") from None

    def has_joint(self, name: str) -> bool:
        """Whether a joint called ``name`` exists."""
        return name in self._joint_index

    def resolve_node(self, name: str) -> int:
        """The node named by a joint (its last node), a segment or a node name; a
        ValueError naming it when there is none."""
        if not isinstance(name, str):
            raise ValueError(f"{self.name}: a node is named by a string, got {name!r}")
        if name in self._joint_index:
            return int(self._joint_index[name].node)
        if name in self.segments:
            return int(self.segments[name])
        if name in self._node_index:
            return self._node_index[name]
        raise ValueError(f"{self.name}: no joint, segment or node {name!r}")

    def segment_node(self, name: str) -> int:
        """The node whose frame is segment ``name`` (KeyError naming it if unknown)."""
        try:
            return self.segments[name]
        except KeyError:
            raise KeyError(f"{self.name}: no segment {name!r}") from None

    def body_part_mask(self, parts: Iterable[str]) -> np.ndarray:
        """(n_dof,) bool mask of the DOF of ``parts``; an unknown part raises ValueError."""
        if isinstance(parts, str):
            parts = [parts]
        mask = np.zeros(self.n_dof, dtype=bool)
        for part in parts:
            if part not in self.body_parts:
                raise ValueError(
                    f"{self.name}: unknown body part {part!r} "
                    f"(known: {', '.join(self.body_part_names)})"
                )
            mask[self.body_parts[part]] = True
        return mask

    def rest_posture(self) -> Posture:
        """The rest (reference) posture: ``rest_dof`` and the rest GM placement."""
        return Posture(self.rest_dof.copy(), self.rest_gm.copy())

    def children(self, node: int) -> np.ndarray:
        """Indices of the direct children of ``node``."""
        return np.nonzero(self.parents == node)[0]

    # ------------------------------------------------------------------ export
    def to_description(self) -> dict[str, Any]:
        """A plain JSON-able description of the whole model (CLI ``--json``, network)."""
        joint_of_node: dict[int, str] = {}
        for j in self.joints:
            for d in j.dofs:
                joint_of_node[int(self.dof_node[d])] = j.name
        return {
            "name": self.name,
            "version": self.version,
            "units": {"length": "m", "angle": "rad"},
            "frame": {"up": "+y", "forward": "+z", "left": "+x"},
            "gm_node": self.gm_node,
            "rest_gm": self.rest_gm.tolist(),
            "nodes": [
                {
                    "name": self.node_names[i],
                    "parent": int(self.parents[i]),
                    "type": NodeType(int(self.node_types[i])).name.lower(),
                    "offset": self.local_offsets[i].tolist(),
                    "dof": int(self.node_dof[i]),
                    "joint": joint_of_node.get(i),
                }
                for i in range(self.n_nodes)
            ],
            "dofs": [
                {
                    "name": self.dof_names[d],
                    "node": int(self.dof_node[d]),
                    "axis": self.dof_axes[d].tolist(),
                    "limits": self.dof_limits[d].tolist(),
                    "rest": float(self.rest_dof[d]),
                    "body_part": self.body_part_names[self.part_of_dof[d]],
                }
                for d in range(self.n_dof)
            ],
            "joints": [
                {
                    "name": j.name,
                    "dofs": [int(d) for d in j.dofs],
                    "node": int(j.node),
                    "body_part": j.body_part,
                }
                for j in self.joints
            ],
            "body_parts": [
                {"name": p, "dof_count": int(self.body_parts[p].size),
                 "dofs": [int(d) for d in self.body_parts[p]]}
                for p in self.body_part_names
            ],
            "segments": {s: int(n) for s, n in self.segments.items()},
            "extras": _thaw(self.extras),
            "geometries": [
                {
                    "name": g.name,
                    "shape": g.shape,
                    "node": int(g.node),
                    "size": np.asarray(g.size, dtype=float).tolist(),
                    "offset": np.asarray(g.offset, dtype=float).tolist(),
                }
                for g in self.geometries
            ],
        }

    def __repr__(self) -> str:
        return (
            f"Skeleton({self.name!r}, version={self.version}, nodes={self.n_nodes}, "
            f"dof={self.n_dof}, parts={len(self.body_part_names)})"
        )


def _frozen(array: np.ndarray) -> np.ndarray:
    """An immutable copy of ``array`` (its buffer is a ``bytes`` object)."""
    array = np.ascontiguousarray(array)
    return np.frombuffer(array.tobytes(), dtype=array.dtype).reshape(array.shape)


def _frozen_joint(joint: Joint) -> Joint:
    return Joint(joint.name, _frozen(np.asarray(joint.dofs, dtype=np.int64)), int(joint.node),
                 joint.body_part)


def _frozen_geometry(geo: Geometry) -> Geometry:
    return Geometry(geo.name, geo.shape, int(geo.node),
                    _frozen(np.asarray(geo.size, dtype=np.float64)),
                    _frozen(np.asarray(geo.offset, dtype=np.float64)))


def _freeze(value: Any) -> Any:
    """``value`` with every mapping read-only, every list a tuple, every array frozen."""
    if isinstance(value, Mapping):
        return MappingProxyType({k: _freeze(v) for k, v in value.items()})
    if isinstance(value, list | tuple):
        return tuple(_freeze(v) for v in value)
    if isinstance(value, np.ndarray):
        return _frozen(value)
    return value


def _thaw(value: Any) -> Any:
    """A frozen value as plain JSON-able Python (dicts, lists, floats)."""
    if isinstance(value, Mapping):
        return {k: _thaw(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_thaw(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def _as_offset(offset: np.ndarray | Sequence[float] | None) -> np.ndarray:
    """A (4,4) transform from None (identity), a 3-vector (translation) or a 4x4."""
    if offset is None:
        return np.eye(4)
    a = np.asarray(offset, dtype=np.float64)
    if a.shape == (3,):
        m = np.eye(4)
        m[:3, 3] = a
        return m
    if a.shape == (4, 4):
        return a.copy()
    raise SkeletonError(f"offset must be a 3-vector or a 4x4 matrix, got shape {a.shape}")


class SkeletonBuilder:
    """Builds a :class:`Skeleton` node by node, parents first.

    >>> b = SkeletonBuilder("arm")
    >>> root = b.add_gm("global_motion")
    >>> b.add_joint("elbow", root, [0.3, 0, 0], [("elbow_flexion", "+z", (0.0, 2.5))], "ARM")
    'elbow'
    >>> b.build().n_dof
    1
    """

    _AXES: ClassVar[dict[str, int]] = {"x": 0, "y": 1, "z": 2}

    def __init__(self, name: str, version: int = 1) -> None:
        self.name = name
        self.version = version
        self._names: list[str] = []
        self._parents: list[int] = []
        self._types: list[int] = []
        self._offsets: list[np.ndarray] = []
        self._node_dof: list[int] = []
        self._dof_names: list[str] = []
        self._dof_axes: list[np.ndarray] = []
        self._dof_limits: list[tuple[float, float]] = []
        self._rest: list[float] = []
        self._dof_part: list[str] = []
        self._joints: list[tuple[str, list[int], int, str]] = []
        self._parts: list[str] = []
        self._segments: dict[str, int] = {}
        self._geometries: list[Geometry] = []
        self._gm_node = -1
        self.rest_gm = np.eye(4)
        self.extras: dict[str, Any] = {}

    def declare_body_parts(self, parts: Sequence[str]) -> None:
        """Fix the order of ``body_part_names`` (parts first used later are appended)."""
        for part in parts:
            if part not in self._parts:
                self._parts.append(part)

    def _parent_index(self, parent: int | str | None) -> int:
        if parent is None:
            if self._names:
                raise SkeletonError(f"{self.name}: only the first node may be the root")
            return -1
        if isinstance(parent, str):
            if parent not in self._names:
                raise SkeletonError(f"{self.name}: unknown parent node {parent!r}")
            return self._names.index(parent)
        if not 0 <= parent < len(self._names):
            raise SkeletonError(f"{self.name}: unknown parent node index {parent}")
        return int(parent)

    def _add_node(self, name: str, parent: int | str | None, kind: NodeType,
                  offset: np.ndarray | Sequence[float] | None, dof: int = -1) -> int:
        if name in self._names:
            raise SkeletonError(f"{self.name}: duplicate node name {name!r}")
        p = self._parent_index(parent)
        self._names.append(name)
        self._parents.append(p)
        self._types.append(int(kind))
        self._offsets.append(_as_offset(offset))
        self._node_dof.append(dof)
        return len(self._names) - 1

    @classmethod
    def parse_axis(cls, axis: str | Sequence[float]) -> np.ndarray:
        """``"+x"``, ``"-z"``, ``"y"`` or a 3-vector to a unit axis."""
        if isinstance(axis, str):
            text = axis.strip().lower()
            sign = -1.0 if text.startswith("-") else 1.0
            letter = text.lstrip("+-")
            if letter not in cls._AXES:
                raise SkeletonError(f"axis must be [+-]x|y|z or a 3-vector, got {axis!r}")
            v = np.zeros(3)
            v[cls._AXES[letter]] = sign
            return v
        v = np.asarray(axis, dtype=np.float64)
        n = float(np.linalg.norm(v)) if v.shape == (3,) else 0.0
        if n < 1e-9:
            raise SkeletonError(f"axis must be a non-zero 3-vector, got {axis!r}")
        return v / n

    def add_gm(self, name: str = "global_motion", parent: int | str | None = None,
               offset: np.ndarray | Sequence[float] | None = None) -> int:
        """The 6-DOF Global Motion node (at most one)."""
        if self._gm_node >= 0:
            raise SkeletonError(f"{self.name}: only one Global Motion node")
        self._gm_node = self._add_node(name, parent, NodeType.JOINT_6DOF, offset)
        return self._gm_node

    def add_neutral(self, name: str, parent: int | str | None,
                    offset: np.ndarray | Sequence[float] | None = None) -> int:
        """A static offset node (organisation, end sites)."""
        return self._add_node(name, parent, NodeType.NEUTRAL, offset)

    def add_geometry_node(self, name: str, parent: int | str | None,
                          offset: np.ndarray | Sequence[float] | None = None) -> int:
        """A node that only carries geometry."""
        return self._add_node(name, parent, NodeType.GEOMETRY, offset)

    def add_joint(
        self,
        name: str,
        parent: int | str | None,
        offset: np.ndarray | Sequence[float] | None,
        dofs: Sequence[tuple[str, str | Sequence[float], tuple[float, float]]
                       | tuple[str, str | Sequence[float], tuple[float, float], float]],
        body_part: str,
        *,
        degrees: bool = False,
    ) -> str:
        """A joint of ``len(dofs)`` co-located 1-DOF nodes; returns its name.

        ``dofs`` lists ``(dof_name, axis, (min, max)[, rest])`` in chain order; the first
        node carries ``offset``, the others sit at the same place (identity offsets).
        Each node is named after its DOF. Angles in radians unless ``degrees``.
        """
        if not dofs:
            raise SkeletonError(f"{self.name}: joint {name!r} has no DOF")
        if any(j[0] == name for j in self._joints):
            raise SkeletonError(f"{self.name}: duplicate joint name {name!r}")
        if body_part not in self._parts:
            self._parts.append(body_part)
        scale = np.pi / 180.0 if degrees else 1.0
        dof_indices: list[int] = []
        node = parent
        for i, spec in enumerate(dofs):
            dof_name, axis, (lo, hi) = spec[0], spec[1], spec[2]
            rest = float(spec[3]) if len(spec) > 3 else 0.0
            d = len(self._dof_names)
            if dof_name in self._dof_names:
                raise SkeletonError(f"{self.name}: duplicate DOF name {dof_name!r}")
            self._dof_names.append(dof_name)
            self._dof_axes.append(self.parse_axis(axis))
            self._dof_limits.append((float(lo) * scale, float(hi) * scale))
            self._rest.append(rest * scale)
            self._dof_part.append(body_part)
            node = self._add_node(dof_name, node, NodeType.JOINT_1DOF,
                                  offset if i == 0 else None, dof=d)
            dof_indices.append(d)
        self._joints.append((name, dof_indices, int(node), body_part))
        return name

    def joint_node(self, joint: str) -> int:
        """The last node of an already added joint."""
        for name, _, node, _ in self._joints:
            if name == joint:
                return node
        raise SkeletonError(f"{self.name}: unknown joint {joint!r}")

    def has_node(self, name: str) -> bool:
        """Whether a node called ``name`` was already added."""
        return name in self._names

    def node(self, name: str) -> int:
        """Index of an already added node."""
        return self._parent_index(name)

    def add_segment(self, name: str, node: int | str) -> None:
        """Declare that segment ``name``'s frame is ``node``'s frame."""
        self._segments[name] = self._parent_index(node)

    def add_geometry(self, name: str, shape: str, node: int | str, size: Sequence[float],
                     offset: np.ndarray | Sequence[float] | None = None) -> None:
        """Attach a shape to a node (see :class:`Geometry` for ``size``)."""
        if shape not in SHAPES:
            raise SkeletonError(f"{self.name}: geometry {name!r}: shape must be one of {SHAPES}")
        size_a = np.asarray(size, dtype=np.float64).reshape(-1)
        expected = {"sphere": 1, "box": 3, "capsule": 2, "cylinder": 2}[shape]
        if size_a.size != expected or np.any(size_a <= 0) or not np.all(np.isfinite(size_a)):
            raise SkeletonError(
                f"{self.name}: geometry {name!r}: a {shape} needs {expected} positive size values"
            )
        size_a.setflags(write=False)
        off = _as_offset(offset)
        off.setflags(write=False)
        self._geometries.append(Geometry(name, shape, self._parent_index(node), size_a, off))

    def build(self) -> Skeleton:
        """The finished, validated :class:`Skeleton`."""
        parts = self._parts
        joints = []
        for name, dofs, node, part in self._joints:
            arr = np.asarray(dofs, dtype=np.int64)
            arr.setflags(write=False)
            joints.append(Joint(name, arr, node, part))
        return Skeleton(
            name=self.name,
            version=self.version,
            node_names=self._names,
            parents=self._parents,
            node_types=self._types,
            local_offsets=np.array(self._offsets).reshape(-1, 4, 4),
            node_dof=self._node_dof,
            gm_node=self._gm_node,
            dof_names=self._dof_names,
            dof_axes=np.array(self._dof_axes).reshape(-1, 3),
            dof_limits=np.array(self._dof_limits).reshape(-1, 2),
            rest_dof=np.array(self._rest),
            joints=joints,
            body_part_names=parts,
            part_of_dof=[parts.index(p) for p in self._dof_part],
            segments=self._segments,
            geometries=self._geometries,
            rest_gm=self.rest_gm,
            extras=self.extras,
        )
