"""glTF 2.0 binary (GLB): the humanoid as a skinned skeleton with its animation.

The nodes are the bones of :mod:`mocapd.io.retarget_bones` (the BVH joints
:func:`mocapd.io.bvh.write_bvh` writes: the Global Motion node as root, then the
humanoid's 68 joints), each with its constant offset from its parent as translation and
its local rotation; the animation samples, per frame, the root's translation and every
bone's rotation (``LINEAR``, times in seconds). A ``skin`` over all bones (inverse bind
matrices of the rest posture) binds a stick-figure mesh, one thin double pyramid per
segment, each vertex on one bone, so engines import the file as a rigged character.

mocapd's world frame is glTF's (right-handed, Y up, metres, the humanoid facing +Z), so
no conversion is needed: a bone's world transform in the file is the one of
:class:`~mocapd.io.retarget_bones.BoneStream` (``docs/protocol.md`` 4.1).

The writer is hand-written (``docs/gltf.md`` says why): a GLB is a 12-byte header, a JSON
chunk and a BIN chunk, both padded to 4 bytes.
"""

from __future__ import annotations

import json
import math
import os
import struct
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mocapd import __version__
from mocapd.animation.skeleton import Skeleton
from mocapd.io.retarget_bones import BoneStream, bone_layout
from mocapd.rotations import quat_to_matrix_batch

__all__ = ["GltfSummary", "frames_from_postures", "gltf_bytes", "write_gltf"]

_GLB_MAGIC = 0x46546C67  # "glTF"
_CHUNK_JSON = 0x4E4F534A
_CHUNK_BIN = 0x004E4942
_FLOAT = 5126
_UNSIGNED_SHORT = 5123
_ARRAY_BUFFER = 34962

#: Colour of the stick figure (linear RGBA).
_COLOUR = [0.8, 0.55, 0.3, 1.0]


@dataclass(frozen=True)
class GltfSummary:
    """What :func:`write_gltf` wrote."""

    path: Path
    frames: int
    bones: int
    vertices: int
    duration: float
    size: int


class _Bin:
    """The BIN chunk being laid out: buffer views 4-byte aligned, accessors over them."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.length = 0
        self.views: list[dict[str, Any]] = []
        self.accessors: list[dict[str, Any]] = []

    def view(self, data: np.ndarray, target: int | None = None) -> int:
        raw = np.ascontiguousarray(data).tobytes()
        view: dict[str, Any] = {"buffer": 0, "byteOffset": self.length, "byteLength": len(raw)}
        if target is not None:
            view["target"] = target
        self.parts.append(raw)
        self.length += len(raw)
        pad = -self.length % 4
        if pad:
            self.parts.append(b"\0" * pad)
            self.length += pad
        self.views.append(view)
        return len(self.views) - 1

    def accessor(self, view: int, count: int, kind: str, component: int = _FLOAT,
                 offset: int = 0, bounds: np.ndarray | None = None) -> int:
        acc: dict[str, Any] = {"bufferView": view, "componentType": component,
                               "count": int(count), "type": kind}
        if offset:
            acc["byteOffset"] = int(offset)
        if bounds is not None:
            b = np.asarray(bounds, dtype=np.float32).reshape(count, -1)
            acc["min"] = [float(v) for v in b.min(axis=0)]
            acc["max"] = [float(v) for v in b.max(axis=0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def data(self) -> bytes:
        return b"".join(self.parts)


def _bone_motion(stream: BoneStream, dof: np.ndarray,
                 gm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F, 3) root translations and (F, B, 4) w,x,y,z rotations, sign-continuous in time
    (each quaternion on the side of the previous frame's, so LINEAR slerps the short way)."""
    n = len(dof)
    roots = np.empty((n, 3))
    quats = np.empty((n, stream.layout.n_bones, 4))
    for f in range(n):
        roots[f], quats[f] = stream.compute(dof[f], gm[f])
    quats /= np.linalg.norm(quats, axis=-1, keepdims=True)
    for f in range(1, n):
        flip = np.einsum("bi,bi->b", quats[f], quats[f - 1]) < 0.0
        quats[f, flip] *= -1.0
    return roots, quats


def _rest_worlds(parents: np.ndarray, offsets: np.ndarray, root: np.ndarray,
                 quats: np.ndarray) -> np.ndarray:
    """(B, 4, 4) world transforms of the bones for one posture (the module doc's FK)."""
    rot = quat_to_matrix_batch(quats)
    world = np.zeros((len(parents), 4, 4))
    world[:, 3, 3] = 1.0
    world[0, :3, :3], world[0, :3, 3] = rot[0], root
    for i in range(1, len(parents)):
        parent = world[parents[i]]
        world[i, :3, :3] = parent[:3, :3] @ rot[i]
        world[i, :3, 3] = parent[:3, :3] @ offsets[i] + parent[:3, 3]
    return world


def _pyramid(a: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """(24, 3) triangle corners of a thin double pyramid from ``a`` to ``b`` (None: too short)."""
    axis = b - a
    length = float(np.linalg.norm(axis))
    if length < 1e-4:
        return None
    u = axis / length
    helper = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    v = np.cross(u, helper)
    v /= np.linalg.norm(v)
    w = np.cross(u, v)
    radius = min(0.02, 0.12 * length)
    mid = a + 0.2 * axis
    ring = [mid + radius * (math.cos(k * math.pi / 2) * v + math.sin(k * math.pi / 2) * w)
            for k in range(4)]
    tris = []
    for k in range(4):
        r0, r1 = ring[k], ring[(k + 1) % 4]
        tris += [a, r1, r0, r0, r1, b]  # outward-facing (counter-clockwise seen from outside)
    return np.array(tris)


def _stick_mesh(stream: BoneStream, world: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                np.ndarray]:
    """Positions, flat normals and the bone of each vertex, in the rest posture."""
    lay = stream.layout
    pieces: list[tuple[np.ndarray, int]] = []
    for i in range(1, lay.n_bones):
        p = int(lay.parents[i])
        tri = _pyramid(world[p, :3, 3], world[i, :3, 3])
        if tri is not None:
            pieces.append((tri, p))
    for i, ends in enumerate(lay.end_sites):
        for end in ends:
            tip = world[i, :3, :3] @ end + world[i, :3, 3]
            tri = _pyramid(world[i, :3, 3], tip)
            if tri is not None:
                pieces.append((tri, i))
    positions = np.concatenate([t for t, _ in pieces])
    bones = np.concatenate([np.full(len(t), b) for t, b in pieces])
    corners = positions.reshape(-1, 3, 3)
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    normals = np.repeat(normal, 3, axis=0)
    return positions, normals, bones


def gltf_bytes(skeleton: Skeleton, dof: np.ndarray, gm: np.ndarray, times: np.ndarray, *,
               name: str = "mocapd", mesh: bool = True) -> bytes:
    """The GLB of ``skeleton`` moving through ``dof`` (F, n_dof) and ``gm`` (F, 4, 4) at
    ``times`` (F,) seconds (increasing). BvhError (a ValueError) for a skeleton without a
    bone tree; ValueError for no frames or times that do not increase."""
    return _build(skeleton, dof, gm, times, name, mesh)[0]


def _build(skeleton: Skeleton, dof: np.ndarray, gm: np.ndarray, times: np.ndarray,
           name: str, mesh: bool) -> tuple[bytes, int]:
    """The GLB and its mesh's vertex count."""
    dof = np.asarray(dof, dtype=np.float64).reshape(-1, skeleton.n_dof)
    gm = np.asarray(gm, dtype=np.float64).reshape(-1, 4, 4)
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    if not len(dof) or len(dof) != len(gm) or len(dof) != len(times):
        raise ValueError(f"glTF: {len(dof)} DOF rows, {len(gm)} GM matrices and "
                         f"{len(times)} times: need as many, at least one")
    t32 = times.astype(np.float32)
    if len(t32) > 1 and not np.all(np.diff(t32) > 0):
        raise ValueError("glTF: frame times must increase (as float32 seconds)")
    stream = BoneStream(skeleton)
    lay = stream.layout
    n_bones = lay.n_bones
    roots, quats = _bone_motion(stream, dof, gm)
    rest_root, rest_quats = stream.compute(np.asarray(skeleton.rest_dof),
                                           np.asarray(skeleton.rest_gm))
    rest_quats = rest_quats / np.linalg.norm(rest_quats, axis=-1, keepdims=True)
    rest_world = _rest_worlds(lay.parents, lay.offsets, rest_root, rest_quats)

    buf = _Bin()
    nodes: list[dict[str, Any]] = []
    children: list[list[int]] = [[] for _ in range(n_bones)]
    for i in range(1, n_bones):
        children[int(lay.parents[i])].append(i)
    for i in range(n_bones):
        q = rest_quats[i]
        node: dict[str, Any] = {
            "name": lay.names[i],
            "translation": [float(v) for v in (rest_root if i == 0 else lay.offsets[i])],
            "rotation": [float(q[1]), float(q[2]), float(q[3]), float(q[0])],
        }
        if children[i]:
            node["children"] = children[i]
        nodes.append(node)
    scene_nodes = [0]

    # animation: one shared time accessor, the root's translation, every bone's rotation
    time_view = buf.view(t32)
    t_acc = buf.accessor(time_view, len(t32), "SCALAR", bounds=t32)
    root_view = buf.view(roots.astype(np.float32))
    root_acc = buf.accessor(root_view, len(t32), "VEC3")
    xyzw = np.ascontiguousarray(np.moveaxis(quats[..., [1, 2, 3, 0]], 1, 0), dtype=np.float32)
    rot_view = buf.view(xyzw)  # bone-major: bone b's F rotations are one block
    samplers = [{"input": t_acc, "output": root_acc, "interpolation": "LINEAR"}]
    channels = [{"sampler": 0, "target": {"node": 0, "path": "translation"}}]
    for b in range(n_bones):
        acc = buf.accessor(rot_view, len(t32), "VEC4", offset=b * len(t32) * 16)
        samplers.append({"input": t_acc, "output": acc, "interpolation": "LINEAR"})
        channels.append({"sampler": len(samplers) - 1, "target": {"node": b, "path": "rotation"}})

    inverse_bind = np.linalg.inv(rest_world)
    ibm_view = buf.view(np.transpose(inverse_bind, (0, 2, 1)).astype(np.float32))  # columns
    skin: dict[str, Any] = {"name": f"{name} skeleton", "joints": list(range(n_bones)),
                            "skeleton": 0,
                            "inverseBindMatrices": buf.accessor(ibm_view, n_bones, "MAT4")}
    doc: dict[str, Any] = {
        "asset": {"version": "2.0", "generator": f"mocapd {__version__}"},
        "scene": 0,
        "nodes": nodes,
        "skins": [skin],
        "animations": [{"name": name, "samplers": samplers, "channels": channels}],
        "extras": {"mocapd": {"skeleton": skeleton.name, "frames": len(t32),
                              "frame": "right-handed, Y up, metres, facing +Z"}},
    }
    n_vertices = 0
    if mesh:
        positions, normals, vertex_bones = _stick_mesh(stream, rest_world)
        n_vertices = len(positions)
        joints = np.zeros((n_vertices, 4), dtype=np.uint16)
        joints[:, 0] = vertex_bones
        weights = np.zeros((n_vertices, 4), dtype=np.float32)
        weights[:, 0] = 1.0
        p32 = positions.astype(np.float32)
        attributes = {
            "POSITION": buf.accessor(buf.view(p32, _ARRAY_BUFFER), n_vertices, "VEC3",
                                     bounds=p32),
            "NORMAL": buf.accessor(buf.view(normals.astype(np.float32), _ARRAY_BUFFER),
                                   n_vertices, "VEC3"),
            "JOINTS_0": buf.accessor(buf.view(joints, _ARRAY_BUFFER), n_vertices, "VEC4",
                                     component=_UNSIGNED_SHORT),
            "WEIGHTS_0": buf.accessor(buf.view(weights, _ARRAY_BUFFER), n_vertices, "VEC4"),
        }
        doc["meshes"] = [{"name": f"{name} sticks",
                          "primitives": [{"attributes": attributes, "material": 0}]}]
        doc["materials"] = [{"name": "stick", "pbrMetallicRoughness": {
            "baseColorFactor": _COLOUR, "metallicFactor": 0.0, "roughnessFactor": 0.8}}]
        nodes.append({"name": f"{name} mesh", "mesh": 0, "skin": 0})
        scene_nodes.append(len(nodes) - 1)
    doc["scenes"] = [{"name": name, "nodes": scene_nodes}]
    doc["accessors"] = buf.accessors
    doc["bufferViews"] = buf.views
    binary = buf.data()
    doc["buffers"] = [{"byteLength": len(binary)}]
    return _glb(doc, binary), n_vertices


def _glb(doc: dict[str, Any], binary: bytes) -> bytes:
    text = json.dumps(doc, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    binary += b"\0" * (-len(binary) % 4)
    total = 12 + 8 + len(text) + 8 + len(binary)
    return b"".join([struct.pack("<III", _GLB_MAGIC, 2, total),
                     struct.pack("<II", len(text), _CHUNK_JSON), text,
                     struct.pack("<II", len(binary), _CHUNK_BIN), binary])


def write_gltf(path: str | os.PathLike[str], skeleton: Skeleton, dof: np.ndarray,
               gm: np.ndarray, times: np.ndarray, *, name: str = "mocapd",
               overwrite: bool = False) -> GltfSummary:
    """Write :func:`gltf_bytes` to ``path``, whole or not at all (a ``.part`` file renamed).

    FileExistsError if ``path`` exists and not ``overwrite``; OSError if it cannot be
    written; ValueError as :func:`gltf_bytes`.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(str(path))
    data, n_vertices = _build(skeleton, dof, gm, times, name, True)
    part = path.with_name(f".{path.name}.part")
    try:
        part.write_bytes(data)
        os.replace(part, path)
    finally:
        if part.exists():
            part.unlink()
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    return GltfSummary(path=path, frames=len(t), bones=bone_layout(skeleton).n_bones,
                       vertices=n_vertices, duration=float(t[-1] - t[0]), size=len(data))


def frames_from_postures(postures: Iterable[Any], skeleton_version: int, n_dof: int, *,
                         rate: float | None = None) -> tuple[np.ndarray, np.ndarray,
                                                              np.ndarray, dict[str, int]]:
    """``(times, dof, gm, counts)`` of one agent's posture messages for :func:`write_gltf`.

    A posture's time is its sequence number's step from the first one times the frame
    time (``1 / rate``, else observed from the stamps over sequence steps, else 1/100 s),
    so lost postures leave a gap the LINEAR samplers bridge instead of being repeated. A
    restarted publisher (sequence going back) continues one frame time after the last
    posture. Postures of another skeleton version are skipped. ``counts``: ``gaps``,
    ``restarts``, ``skipped_other_skeleton``.
    """
    seqs: list[int] = []
    stamps: list[int | None] = []
    dofs: list[np.ndarray] = []
    gms: list[np.ndarray] = []
    counts = {"gaps": 0, "restarts": 0, "skipped_other_skeleton": 0}
    for message in postures:
        if message.skeleton_version != skeleton_version:
            counts["skipped_other_skeleton"] += 1
            continue
        dof = np.asarray(message.dof, dtype=np.float64)
        if dof.shape != (n_dof,):
            counts["skipped_other_skeleton"] += 1
            continue
        seqs.append(int(message.seq))
        st = message.stamps
        stamps.append(st.sample_ns if st.sample_ns is not None else st.publish_ns)
        dofs.append(dof)
        gms.append(np.asarray(message.gm, dtype=np.float64))
    if not seqs:
        return np.empty(0), np.empty((0, n_dof)), np.empty((0, 4, 4)), counts
    frame_time = 1.0 / rate if rate else _observed_frame_time(seqs, stamps) or 0.01
    steps = np.empty(len(seqs))
    steps[0] = 0.0
    for k in range(1, len(seqs)):
        step = seqs[k] - seqs[k - 1]
        if step <= 0:
            counts["restarts"] += 1
            step = 1
        counts["gaps"] += step - 1
        steps[k] = steps[k - 1] + step
    return steps * frame_time, np.array(dofs), np.array(gms), counts


def _observed_frame_time(seqs: list[int], stamps: list[int | None]) -> float | None:
    """Seconds per sequence step over the run of postures since the last restart."""
    start = 0
    for k in range(1, len(seqs)):
        if seqs[k] <= seqs[k - 1]:
            start = k
    run = [(s, t) for s, t in zip(seqs[start:], stamps[start:], strict=True) if t is not None]
    if len(run) < 2 or run[-1][0] <= run[0][0] or run[-1][1] <= run[0][1]:
        return None
    return (run[-1][1] - run[0][1]) / (run[-1][0] - run[0][0]) / 1e9
