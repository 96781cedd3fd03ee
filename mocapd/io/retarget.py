"""Outbound retargeting: the humanoid's motion on another rig (Mixamo, Unity, Unreal, CMU).

A rig map (TOML, ``mocapd/data/rigs/*.toml`` or a user file; ``docs/outputs.md``) lists
the target rig's bones parents first, each with the humanoid bone it follows
(``source``, a name of :func:`mocapd.io.retarget_bones.bone_layout`) and an optional
rest-pose correction: the rotation (axis, degrees) that turns the humanoid's rest pose
(arms hanging) into the rig's (a T-pose or an A-pose) at that bone.

The target rig's rest pose is the humanoid's rest pose with the corrections applied,
every bone frame aligned with the world (as BVH and a normalised VRM/Unity humanoid
expect). Per posture a target bone's world rotation is its source bone's world rotation
relative to that rest, then turned by the smallest rotation that points the bone at its
first child's source joint (so that bone directions match even where the humanoid has
joints the rig lacks, e.g. two of its four spine joints).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mocapd.animation.joint_decomposition import decompose
from mocapd.animation.kinematics import forward_kinematics
from mocapd.animation.skeleton import Skeleton
from mocapd.io.bvh import BvhError
from mocapd.io.retarget_bones import BoneLayout, BoneStream, bone_layout
from mocapd.rotations import axis_angle_to_matrix
from mocapd.shipped_toml import ShippedTomlError, read_shipped_toml, shipped_names

__all__ = [
    "Retargeter",
    "RigBone",
    "RigMap",
    "bone_stream",
    "load_rig_map",
    "save_rig_map",
    "shipped_rigs",
    "write_bvh_target",
]

_RIG_KEYS = {"name", "description", "bones"}
_BONE_KEYS = {"name", "parent", "source", "rest_axis", "rest_angle"}


@dataclass(frozen=True)
class RigBone:
    """One bone of a target rig: its name, parent (None: the root), source humanoid bone
    and rest-pose correction (unit axis in the humanoid's rest frame, degrees)."""

    name: str
    parent: str | None
    source: str
    rest_axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    rest_angle: float = 0.0


@dataclass(frozen=True)
class RigMap:
    """A target rig: bones parents first, the first one the root."""

    name: str
    bones: tuple[RigBone, ...]
    description: str = ""
    source_file: str = field(default="<map>", compare=False)

    def bone(self, name: str) -> RigBone:
        """The bone called ``name`` (KeyError if absent)."""
        for b in self.bones:
            if b.name == name:
                return b
        raise KeyError(f"rig {self.name}: no bone {name!r}")


def shipped_rigs() -> list[str]:
    """Names of the rig maps shipped in ``mocapd/data/rigs``."""
    return shipped_names("rigs")


def load_rig_map(path_or_name: str | Path) -> RigMap:
    """A rig map from a TOML file or the name of a shipped one (``"mixamo"``).

    Raises :class:`BvhError` naming the file and the key for a bad map.
    """
    try:
        data, source = read_shipped_toml(path_or_name, "rigs", "rig map")
    except ShippedTomlError as exc:
        raise BvhError(str(exc)) from None
    return _rig_from_dict(data, source, Path(path_or_name).stem)


def _rig_from_dict(data: dict, source: str, default_name: str) -> RigMap:
    unknown = set(data) - _RIG_KEYS
    if unknown:
        raise BvhError(f"{source}: unknown key {sorted(unknown)[0]!r} (known: "
                       f"{', '.join(sorted(_RIG_KEYS))})")
    entries = data.get("bones")
    if not isinstance(entries, list) or not entries:
        raise BvhError(f"{source}: missing [[bones]] (the rig's bones, parents first)")
    bones: list[RigBone] = []
    seen: set[str] = set()
    for i, entry in enumerate(entries):
        where = f"{source}: bones[{i}]"
        if not isinstance(entry, dict):
            raise BvhError(f"{where}: expected a table")
        bad = set(entry) - _BONE_KEYS
        if bad:
            raise BvhError(f"{where}: unknown key {sorted(bad)[0]!r}")
        name, parent, src = entry.get("name"), entry.get("parent"), entry.get("source")
        if not isinstance(name, str) or not name or name in seen:
            raise BvhError(f"{where}.name: a new non-empty bone name is required, got {name!r}")
        if not isinstance(src, str) or not src:
            raise BvhError(f"{where}.source: the humanoid bone it follows is required")
        if i == 0 and parent is not None:
            raise BvhError(f"{where}.parent: the first bone is the root (no parent)")
        if i > 0 and parent not in seen:
            raise BvhError(f"{where}.parent: {parent!r} is not a bone listed before it")
        axis = entry.get("rest_axis", [0.0, 0.0, 1.0])
        angle = entry.get("rest_angle", 0.0)
        if (not isinstance(axis, list) or len(axis) != 3
                or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in axis)
                or not math.isfinite(sum(axis)) or np.linalg.norm(axis) < 1e-9):
            raise BvhError(f"{where}.rest_axis: expected three numbers, not all zero")
        if isinstance(angle, bool) or not isinstance(angle, int | float) or not math.isfinite(
                angle):
            raise BvhError(f"{where}.rest_angle: expected degrees")
        unit = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
        bones.append(RigBone(name, parent, src, tuple(float(v) for v in unit), float(angle)))
        seen.add(name)
    name = data.get("name", default_name)
    if not isinstance(name, str) or not name:
        raise BvhError(f"{source}: name must be a non-empty str")
    return RigMap(name, tuple(bones), str(data.get("description", "")), source)


def _toml_str(value: str) -> str:
    return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'


def save_rig_map(rig: RigMap, path: str | Path) -> None:
    """Write ``rig`` as TOML that :func:`load_rig_map` reads back equal."""
    lines = [f"name = {_toml_str(rig.name)}"]
    if rig.description:
        lines.append(f"description = {_toml_str(rig.description)}")
    for b in rig.bones:
        lines += ["", "[[bones]]", f"name = {_toml_str(b.name)}"]
        if b.parent is not None:
            lines.append(f"parent = {_toml_str(b.parent)}")
        lines.append(f"source = {_toml_str(b.source)}")
        if b.rest_angle:
            lines.append("rest_axis = [" + ", ".join(repr(v) for v in b.rest_axis) + "]")
            lines.append(f"rest_angle = {b.rest_angle!r}")
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


def _min_rotations(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(F, 3, 3) smallest rotations taking directions ``u`` onto ``v`` (both (F, 3))."""
    nu = np.linalg.norm(u, axis=-1, keepdims=True)
    nv = np.linalg.norm(v, axis=-1, keepdims=True)
    degenerate = (nu[:, 0] < 1e-9) | (nv[:, 0] < 1e-9)  # a zero-length bone: nothing to aim
    u = u / np.maximum(nu, 1e-12)
    v = v / np.maximum(nv, 1e-12)
    axis = np.cross(u, v)
    s = np.linalg.norm(axis, axis=-1)
    c = np.where(degenerate, 1.0, np.einsum("fi,fi->f", u, v))
    out = np.broadcast_to(np.eye(3), (u.shape[0], 3, 3)).copy()
    ok = (s > 1e-9) & ~degenerate
    if ok.any():
        out[ok] = axis_angle_to_matrix(axis[ok] / s[ok, None], np.arctan2(s[ok], c[ok]))
    for f in np.nonzero(~ok & ~degenerate & (c < 0))[0]:
        # opposite directions: half a turn about any perpendicular
        perp = np.cross(u[f], [1.0, 0.0, 0.0])
        if np.linalg.norm(perp) < 1e-6:
            perp = np.cross(u[f], [0.0, 1.0, 0.0])
        out[f] = axis_angle_to_matrix(perp / np.linalg.norm(perp), np.pi)
    return out


class Retargeter:
    """The humanoid's bone frames carried over to a target rig.

    Attributes:
        rest_positions: (T, 3) metres, the target's rest pose (world-aligned frames).
        offsets: (T, 3) each bone's rest translation from its parent (the root's: its
            rest position).
        end_sites: (T, 3) or NaN: for a bone without children in the rig, where its end
            is in its own rest frame (the mean of the humanoid bone's rigid children).
    """

    def __init__(self, skeleton: Skeleton, rig: RigMap) -> None:
        self.skeleton = skeleton
        self.rig = rig
        self.layout: BoneLayout = bone_layout(skeleton)
        names = [b.name for b in rig.bones]
        self.names = names
        self.parents = np.array([-1 if b.parent is None else names.index(b.parent)
                                 for b in rig.bones], dtype=np.int64)
        try:
            self.sources = np.array([self.layout.index(b.source) for b in rig.bones])
        except KeyError as exc:
            raise BvhError(f"rig {rig.name} ({rig.source_file}): {exc.args[0]} in skeleton "
                           f"{skeleton.name}") from None
        if len(set(self.sources.tolist())) != len(self.sources):
            raise BvhError(f"rig {rig.name}: two bones follow the same humanoid bone")
        children = [np.nonzero(self.parents == t)[0] for t in range(len(names))]
        self.first_child = np.array([c[0] if c.size else -1 for c in children])
        self._rest(rig)
        self._has_child = self.first_child >= 0
        #: rest vector of each bone with a child, from it to its first child
        self._rest_bones = (self.rest_positions[self.first_child[self._has_child]]
                            - self.rest_positions[self._has_child])

    def _rest(self, rig: RigMap) -> None:
        lay = self.layout
        correction = np.broadcast_to(np.eye(3), (lay.n_bones, 3, 3)).copy()
        for b, src in zip(rig.bones, self.sources, strict=True):
            if b.rest_angle:
                correction[src] = axis_angle_to_matrix(np.asarray(b.rest_axis),
                                                       np.radians(b.rest_angle))
        rot = np.empty((lay.n_bones, 3, 3))
        pos = np.empty((lay.n_bones, 3))
        for i in range(lay.n_bones):
            p = lay.parents[i]
            if p < 0:
                rot[i], pos[i] = correction[i], lay.offsets[i] + self.skeleton.rest_gm[:3, 3]
            else:
                rot[i] = rot[p] @ correction[i]
                pos[i] = pos[p] + rot[p] @ lay.offsets[i]
        self.rest_rotations = rot[self.sources]  # humanoid bone frames in the target rest
        self.rest_positions = pos[self.sources]
        self.offsets = self.rest_positions.copy()
        for t, p in enumerate(self.parents):
            if p >= 0:
                self.offsets[t] = self.rest_positions[t] - self.rest_positions[p]
        self.end_sites = np.full((len(self.names), 3), np.nan)
        for t in np.nonzero(self.first_child < 0)[0]:
            src = self.sources[t]
            rigid = [lay.offsets[c] for c in np.nonzero(lay.parents == src)[0]]
            rigid += list(lay.end_sites[src])
            if rigid:
                self.end_sites[t] = self.rest_rotations[t] @ np.mean(rigid, axis=0)

    def solve(self, bone_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Target world rotations (F, T, 3, 3) and source positions (F, T, 3).

        ``bone_world`` (F, B, 4, 4) or (B, 4, 4): world transforms of the humanoid's bones
        (:attr:`BoneLayout.nodes` of the node transforms).
        """
        world = np.asarray(bone_world, dtype=np.float64)
        if world.ndim == 3:
            world = world[None]
        chosen = world[:, self.sources]
        src_rot = chosen[..., :3, :3]
        src_pos = chosen[..., :3, 3]
        out = src_rot @ np.swapaxes(self.rest_rotations, -1, -2)
        has, kids = self._has_child, self.first_child[self._has_child]
        aimed = out[:, has]
        predicted = np.einsum("fkij,kj->fki", aimed, self._rest_bones)
        actual = src_pos[:, kids] - src_pos[:, has]
        n_frames, k = predicted.shape[:2]
        turn = _min_rotations(predicted.reshape(-1, 3), actual.reshape(-1, 3))
        out[:, has] = turn.reshape(n_frames, k, 3, 3) @ aimed
        return out, src_pos

    def locals(self, rotations: np.ndarray) -> np.ndarray:
        """(F, T, 3, 3) local rotations (parent frame) of target world rotations."""
        out = rotations.copy()
        has = self.parents >= 0
        out[:, has] = np.swapaxes(rotations[:, self.parents[has]], -1, -2) @ rotations[:, has]
        return out


def write_bvh_target(path: str | Path, skeleton: Skeleton, dof: np.ndarray, gm: np.ndarray,
                     frame_time: float, rig: RigMap | str | Path, *, unit_scale: float = 100.0,
                     precision: int = 12) -> None:
    """Write postures of ``skeleton`` as BVH of the target rig ``rig`` (see the module).

    The ROOT has ``Xposition Yposition Zposition Zrotation Xrotation Yrotation`` and OFFSET
    0 (its position channels are its world position), every JOINT ``Zrotation Xrotation
    Yrotation``; bones without children get an End Site.
    """
    if not isinstance(rig, RigMap):
        rig = load_rig_map(rig)
    dof = np.atleast_2d(np.asarray(dof, dtype=np.float64))
    gm = np.broadcast_to(np.asarray(gm, dtype=np.float64), (dof.shape[0], 4, 4))
    if not (math.isfinite(frame_time) and frame_time > 0):
        raise ValueError(f"frame_time must be positive, got {frame_time}")
    rt = Retargeter(skeleton, rig)
    nodes = forward_kinematics(skeleton, dof, gm)
    rotations, positions = rt.solve(nodes[:, rt.layout.nodes])
    local = rt.locals(rotations)
    zxy = np.stack([np.eye(3)[2], np.eye(3)[0], np.eye(3)[1]])
    angles = np.degrees(decompose(local, zxy))  # (F, T, 3)
    columns = [positions[:, 0] * unit_scale, angles[:, 0]]
    columns += [angles[:, t] for t in range(1, len(rt.names))]
    table = np.concatenate(columns, axis=1)

    def fmt(values: np.ndarray) -> str:
        return " ".join(f"{v:.{precision}g}" for v in np.asarray(values, dtype=float) + 0.0)

    out = ["HIERARCHY"]

    def emit(t: int, depth: int) -> None:
        pad = "\t" * depth
        out.append(f"{pad}{'ROOT' if t == 0 else 'JOINT'} {rt.names[t]}")
        out.append(f"{pad}{{")
        offset = np.zeros(3) if t == 0 else rt.offsets[t] * unit_scale
        out.append(f"{pad}\tOFFSET {fmt(offset)}")
        if t == 0:
            out.append(f"{pad}\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation "
                       "Yrotation")
        else:
            out.append(f"{pad}\tCHANNELS 3 Zrotation Xrotation Yrotation")
        for c in np.nonzero(rt.parents == t)[0]:
            emit(int(c), depth + 1)
        if rt.first_child[t] < 0 and np.isfinite(rt.end_sites[t]).all():
            out.extend([f"{pad}\tEnd Site", f"{pad}\t{{",
                        f"{pad}\t\tOFFSET {fmt(rt.end_sites[t] * unit_scale)}", f"{pad}\t}}"])
        out.append(f"{pad}}}")

    emit(0, 0)
    out.extend(["MOTION", f"Frames: {dof.shape[0]}", f"Frame Time: {frame_time:.{precision}g}"])
    out.extend(fmt(row) for row in table)
    Path(path).write_text("\n".join(out) + "\n", encoding="utf-8")


def bone_stream(skeleton: Skeleton, subset: list[str] | None = None,
                target: RigMap | str | Path | None = None) -> BoneStream:
    """The bones field of ``skeleton``'s postures: its own bones, or a target rig's
    (a :class:`RigMap`, a shipped rig name or a TOML path); a subset names bones of it."""
    if target is None:
        return BoneStream(skeleton, subset)
    rig = target if isinstance(target, RigMap) else load_rig_map(target)
    return BoneStream(skeleton, subset, Retargeter(skeleton, rig))
