"""The ``skeleton.<agent>`` message: everything a client needs to interpret postures.

Sent by the daemon when an agent starts, whenever its skeleton changes (the version
increases) and on request (control op ``get_skeleton``, whose result is this payload).
Postures carry ``skeleton_version`` so that a client knows when its cached copy is stale.
Arrays follow the skeleton's struct-of-arrays layout (nodes parents-first).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mocapd.protocol.schema import (
    MAX_COUNT,
    Fields,
    ProtocolError,
    _check_int,
    _check_str,
    _header,
    check_version,
    pack_f32,
    validate_name,
)

#: Node types as in the paper (mocapd.animation.skeleton.NodeType values).
NODE_TYPES = {0: "neutral", 1: "joint_1dof", 2: "joint_6dof", 3: "geometry"}


@dataclass(slots=True)
class JointInfo:
    """A named anatomical joint: its DOF indices in chain order, its last node, its body part."""

    name: str
    dofs: np.ndarray
    node: int
    body_part: str


@dataclass(slots=True)
class GeometryInfo:
    """A display/collision shape on a node: ``size`` per shape, ``offset`` (4,4) node frame."""

    name: str
    shape: str
    node: int
    size: np.ndarray
    offset: np.ndarray


@dataclass(slots=True)
class BoneInfo:
    """The skeleton's bone tree (schema 1.1): what a posture's ``bones`` field rotates.

    ``names`` (B,), ``parents`` (B,) parent bone or -1 (parents first, bone 0 the root),
    ``offsets`` (B, 3) metres from the parent bone's frame (the root's: its rest
    position), ``nodes`` (B,) the node each bone's frame is (``docs/protocol.md`` 4.2).
    """

    names: list[str]
    parents: np.ndarray
    offsets: np.ndarray
    nodes: np.ndarray
    #: the rig map the tree is of (None: the skeleton's own bones)
    rig: str | None = None

    @property
    def n_bones(self) -> int:
        return len(self.names)


@dataclass(slots=True)
class SkeletonMessage:
    """The description of an agent's skeleton at one version.

    Node arrays have ``n_nodes`` entries, DOF arrays ``n_dof``. ``offsets`` (n_nodes, 4, 4)
    static parent->node transforms (metres) applied before the node's DOF rotation;
    ``dof_axes`` (n_dof, 3) unit axes in the node frame; ``dof_limits`` (n_dof, 2) radians
    [min, max]; ``rest_dof`` (n_dof,) the rest posture.
    """

    agent: str
    seq: int
    skeleton_version: int
    skeleton_name: str
    node_names: list[str]
    parents: np.ndarray
    node_types: np.ndarray
    node_dof: np.ndarray
    offsets: np.ndarray
    gm_node: int
    dof_names: list[str]
    dof_nodes: np.ndarray
    dof_axes: np.ndarray
    dof_limits: np.ndarray
    rest_dof: np.ndarray
    joints: list[JointInfo] = field(default_factory=list)
    body_parts: dict[str, np.ndarray] = field(default_factory=dict)
    segments: dict[str, int] = field(default_factory=dict)
    geometries: list[GeometryInfo] = field(default_factory=list)
    bones: BoneInfo | None = None

    KIND = "skeleton"

    @property
    def name(self) -> str:
        return self.agent

    @property
    def n_nodes(self) -> int:
        return len(self.node_names)

    @property
    def n_dof(self) -> int:
        return len(self.dof_names)

    @classmethod
    def from_skeleton(cls, skeleton: Any, agent: str, seq: int = 0,
                      bones: Any = None) -> SkeletonMessage:
        """Build from a ``mocapd.animation.skeleton.Skeleton`` (duck-typed, so this room
        imports no core); ``bones`` is its bone layout (``names``, ``parents``,
        ``offsets``, ``nodes``: ``mocapd.io.retarget_bones.BoneLayout``), if it has one."""
        return cls(
            bones=None if bones is None else BoneInfo(
                list(bones.names), np.asarray(bones.parents), np.asarray(bones.offsets),
                np.asarray(bones.nodes), getattr(bones, "rig", None)),
            agent=agent,
            seq=seq,
            skeleton_version=int(skeleton.version),
            skeleton_name=str(skeleton.name),
            node_names=list(skeleton.node_names),
            parents=np.asarray(skeleton.parents),
            node_types=np.asarray(skeleton.node_types),
            node_dof=np.asarray(skeleton.node_dof),
            offsets=np.asarray(skeleton.local_offsets),
            gm_node=int(skeleton.gm_node),
            dof_names=list(skeleton.dof_names),
            dof_nodes=np.asarray(skeleton.dof_node),
            dof_axes=np.asarray(skeleton.dof_axes),
            dof_limits=np.asarray(skeleton.dof_limits),
            rest_dof=np.asarray(skeleton.rest_dof),
            joints=[
                JointInfo(j.name, np.asarray(j.dofs), int(j.node), str(j.body_part))
                for j in skeleton.joints
            ],
            body_parts={k: np.asarray(v) for k, v in skeleton.body_parts.items()},
            segments={k: int(v) for k, v in skeleton.segments.items()},
            geometries=[
                GeometryInfo(g.name, g.shape, int(g.node), np.asarray(g.size), np.asarray(g.offset))
                for g in getattr(skeleton, "geometries", ())
            ],
        )

    def to_payload(self) -> dict[str, Any]:
        """The msgpack-ready map; validated like a decoded one, so nothing malformed is sent."""
        n, d = self.n_nodes, self.n_dof
        payload = _header(self.seq)
        payload.update(
            agent=validate_name(self.agent, "agent"),
            skeleton_version=_check_int(self.skeleton_version, "skeleton_version"),
            skeleton_name=_check_str(self.skeleton_name, "skeleton_name"),
            n_nodes=n,
            n_dof=d,
            node_names=[_check_str(s, f"node_names[{i}]") for i, s in enumerate(self.node_names)],
            parents=_int_list(self.parents, n, "parents"),
            node_types=_int_list(self.node_types, n, "node_types"),
            node_dof=_int_list(self.node_dof, n, "node_dof"),
            offsets=pack_f32(self.offsets, (n, 4, 4), "offsets"),
            gm_node=_check_int(self.gm_node, "gm_node", minimum=-1),
            dof_names=[_check_str(s, f"dof_names[{i}]") for i, s in enumerate(self.dof_names)],
            dof_nodes=_int_list(self.dof_nodes, d, "dof_nodes"),
            dof_axes=pack_f32(self.dof_axes, (d, 3), "dof_axes"),
            dof_limits=pack_f32(self.dof_limits, (d, 2), "dof_limits"),
            rest_dof=pack_f32(self.rest_dof, (d,), "rest_dof"),
            joints=[
                {
                    "name": _check_str(j.name, f"joints[{i}].name"),
                    "dofs": _int_list(j.dofs, None, f"joints[{i}].dofs"),
                    "node": _check_int(j.node, f"joints[{i}].node"),
                    "body_part": _check_str(j.body_part, f"joints[{i}].body_part"),
                }
                for i, j in enumerate(self.joints)
            ],
            body_parts={
                _check_str(k, "body_parts"): _int_list(v, None, f"body_parts.{k}")
                for k, v in self.body_parts.items()
            },
            segments={
                _check_str(k, "segments"): _check_int(v, f"segments.{k}")
                for k, v in self.segments.items()
            },
            geometries=[_geometry_payload(g, f"geometries[{i}]")
                        for i, g in enumerate(self.geometries)],
        )
        if self.bones is not None:
            b = self.bones
            payload.update(
                n_bones=b.n_bones,
                bone_names=[_check_str(s, f"bone_names[{i}]") for i, s in enumerate(b.names)],
                bone_parents=_int_list(b.parents, b.n_bones, "bone_parents"),
                bone_offsets=pack_f32(b.offsets, (b.n_bones, 3), "bone_offsets"),
                bone_nodes=_int_list(b.nodes, b.n_bones, "bone_nodes"),
            )
            if b.rig is not None:
                payload["bones_rig"] = _check_str(b.rig, "bones_rig")
        # Decoding what we are about to send enforces the index rules on both sides.
        SkeletonMessage.from_payload(payload)
        return payload

    @classmethod
    def from_payload(cls, data: Any) -> SkeletonMessage:
        """Validate and decode a skeleton payload; ProtocolError names the first bad field."""
        f = Fields(data)
        check_version(f)
        n = f.int("n_nodes", maximum=MAX_COUNT)
        d = f.int("n_dof", maximum=MAX_COUNT)
        parents = f.int_array("parents", n, minimum=-1, maximum=n - 1)
        # Parents-first order: every parent precedes its child, exactly one root.
        later = parents >= np.arange(n)
        if later.any():
            i = int(np.argmax(later))
            raise ProtocolError(f"parents[{i}]", f"parent {parents[i]} does not precede node {i}")
        if n and int((parents == -1).sum()) != 1:
            raise ProtocolError("parents", "expected exactly one root (parent -1)")
        node_types = f.int_array("node_types", n, minimum=min(NODE_TYPES), maximum=max(NODE_TYPES))
        node_dof = f.int_array("node_dof", n, minimum=-1, maximum=d - 1)
        dof_nodes = f.int_array("dof_nodes", d, minimum=0, maximum=n - 1)
        gm_node = f.int("gm_node", minimum=-1, maximum=n - 1)
        joints = []
        for j in f.maps("joints", optional=True):
            joints.append(JointInfo(
                name=j.str("name"),
                dofs=j.int_array("dofs", minimum=0, maximum=d - 1),
                node=j.int("node", maximum=n - 1),
                body_part=j.str("body_part"),
            ))
        parts = f.map("body_parts", optional=True)
        body_parts = {}
        if parts is not None:
            for key in parts.data:
                if not isinstance(key, str):
                    raise ProtocolError("body_parts", f"key {key!r} is not a str")
                body_parts[key] = parts.int_array(key, minimum=0, maximum=d - 1)
        segs = f.map("segments", optional=True)
        segments = {}
        if segs is not None:
            for key in segs.data:
                if not isinstance(key, str):
                    raise ProtocolError("segments", f"key {key!r} is not a str")
                segments[key] = segs.int(key, maximum=n - 1)
        geometries = []
        for g in f.maps("geometries", optional=True):
            size = g._get("size", False)
            if not isinstance(size, bytes) or len(size) % 4:
                raise ProtocolError(g.name("size"), "expected bin of float32 values")
            geometries.append(GeometryInfo(
                name=g.str("name"), shape=g.str("shape"), node=g.int("node", maximum=n - 1),
                size=g.f32("size", (len(size) // 4,)), offset=g.f32("offset", (4, 4)),
            ))
        bones = None
        if f.has("bone_names"):
            nb = f.int("n_bones", maximum=MAX_COUNT)
            bone_parents = f.int_array("bone_parents", nb, minimum=-1, maximum=nb - 1)
            if (bone_parents >= np.arange(nb)).any() or (nb and bone_parents[0] != -1) or (
                    (bone_parents[1:] < 0).any()):
                raise ProtocolError("bone_parents", "expected parents first, bone 0 the only root")
            bones = BoneInfo(f.str_list("bone_names", nb), bone_parents,
                             f.f32("bone_offsets", (nb, 3)),
                             f.int_array("bone_nodes", nb, minimum=0, maximum=n - 1),
                             f.str("bones_rig", optional=True))
        return cls(
            bones=bones,
            agent=validate_name(f.str("agent"), "agent"),
            seq=f.int("seq"),
            skeleton_version=f.int("skeleton_version"),
            skeleton_name=f.str("skeleton_name"),
            node_names=f.str_list("node_names", n),
            parents=parents,
            node_types=node_types,
            node_dof=node_dof,
            offsets=f.f32("offsets", (n, 4, 4)),
            gm_node=gm_node,
            dof_names=f.str_list("dof_names", d),
            dof_nodes=dof_nodes,
            dof_axes=f.f32("dof_axes", (d, 3)),
            dof_limits=f.f32("dof_limits", (d, 2)),
            rest_dof=f.f32("rest_dof", (d,)),
            joints=joints,
            body_parts=body_parts,
            segments=segments,
            geometries=geometries,
        )


def _int_list(values: Any, length: int | None, field: str) -> list[int]:
    a = np.asarray(values)
    if a.ndim != 1 or (a.size and not np.issubdtype(a.dtype, np.integer)):
        raise ProtocolError(field, f"expected a 1-D array of ints, got {a.dtype} {a.shape}")
    if length is not None and a.shape[0] != length:
        raise ProtocolError(field, f"expected {length} entries, got {a.shape[0]}")
    return [int(x) for x in a]


def _geometry_payload(g: GeometryInfo, path: str) -> dict[str, Any]:
    size = np.asarray(g.size)
    if size.ndim != 1:
        raise ProtocolError(f"{path}.size", f"expected a 1-D array, got shape {size.shape}")
    return {
        "name": _check_str(g.name, f"{path}.name"),
        "shape": _check_str(g.shape, f"{path}.shape"),
        "node": _check_int(g.node, f"{path}.node"),
        "size": pack_f32(size, size.shape, f"{path}.size"),
        "offset": pack_f32(g.offset, (4, 4), f"{path}.offset"),
    }
