"""BVH (Biovision Hierarchy) motion files: read any file, write the humanoid, retarget.

Conventions (see ``docs/skeleton.md``):

- A joint's local transform is ``T(offset + position channels) @ R``, where ``R`` is the
  product of its rotation channels in the order they are listed
  (``Zrotation Xrotation Yrotation`` -> ``Rz @ Rx @ Ry``), angles in degrees.
- :func:`write_bvh` writes centimetres by default (``unit_scale=100`` BVH units per
  metre): the usual unit of BVH tools. The GM node is the ROOT (``Xposition Yposition
  Zposition Zrotation Yrotation Xrotation``); every humanoid joint is one BVH JOINT whose
  first rotation channels are its DOF in chain order (a DOF about ``-x`` is written
  negated on ``Xrotation``), padded to three rotation channels with zeros so that tools
  that expect three channels load it; neutral leaf nodes are End Sites.
- :func:`clip_to_posture_frames` maps a mocapd humanoid clip DOF by name (exact round
  trip) and a foreign skeleton through a joint map (``mocapd/data/joint_maps/*.toml``),
  decomposing each mapped joint's rotation onto the humanoid joint's DOF axes.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mocapd.animation.joint_decomposition import decompose, decompose_within_limits
from mocapd.animation.kinematics import forward_kinematics
from mocapd.animation.skeleton import NodeType, Skeleton
from mocapd.rotations import axis_angle_to_matrix, rigid_inverse
from mocapd.shipped_toml import ShippedTomlError, read_shipped_toml

__all__ = [
    "BvhClip",
    "BvhError",
    "JointMap",
    "clip_to_posture_frames",
    "load_joint_map",
    "parse_bvh",
    "read_bvh",
    "write_bvh",
]

log = logging.getLogger(__name__)

_CHANNELS = {
    name.lower(): name
    for name in ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
}
_AXIS = {"X": np.array([1.0, 0.0, 0.0]), "Y": np.array([0.0, 1.0, 0.0]),
         "Z": np.array([0.0, 0.0, 1.0])}


class BvhError(ValueError):
    """A broken BVH file or a clip that cannot be mapped; names the file and line."""


@dataclass
class BvhClip:
    """The contents of a BVH file, in file units (lengths) and degrees (angles).

    Attributes:
        joint_names: every ROOT and JOINT in file order (parents first).
        parents: (J,) parent joint index, -1 for a root.
        offsets: (J, 3) OFFSET of each joint.
        channels: per joint the canonical channel names (``"Zrotation"``...), file order.
        end_sites: per joint the OFFSETs of its End Site children (usually 0 or 1).
        frame_time: seconds per frame.
        frames: (F, n_channels) float64, channel values of all joints in file order.
        path: the file read, if any.
    """

    joint_names: list[str]
    parents: np.ndarray
    offsets: np.ndarray
    channels: list[list[str]]
    end_sites: list[list[np.ndarray]]
    frame_time: float
    frames: np.ndarray
    path: str | None = None
    channel_start: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        counts = [len(c) for c in self.channels]
        self.channel_start = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(int)

    @property
    def n_joints(self) -> int:
        """Number of ROOT and JOINT entries."""
        return len(self.joint_names)

    @property
    def n_frames(self) -> int:
        """Number of frames."""
        return int(self.frames.shape[0])

    @property
    def n_channels(self) -> int:
        """Number of values per frame."""
        return int(sum(len(c) for c in self.channels))

    def joint_index(self, name: str) -> int:
        """Index of joint ``name`` (KeyError naming it if absent)."""
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise KeyError(f"{self.path or 'clip'}: no joint {name!r}") from None

    def joint_values(self, joint: int) -> np.ndarray:
        """(F, n) channel values of one joint."""
        start = self.channel_start[joint]
        return self.frames[:, start:start + len(self.channels[joint])]

    def local_rotations(self, joint: int) -> np.ndarray:
        """(F, 3, 3) rotation of one joint from its rotation channels."""
        values = self.joint_values(joint)
        r = np.broadcast_to(np.eye(3), (self.n_frames, 3, 3))
        for i, name in enumerate(self.channels[joint]):
            if name.endswith("rotation"):
                r = r @ axis_angle_to_matrix(_AXIS[name[0]], np.radians(values[:, i]))
        return np.ascontiguousarray(r)

    def local_translations(self, joint: int) -> np.ndarray:
        """(F, 3) translation of one joint: OFFSET plus its position channels."""
        values = self.joint_values(joint)
        t = np.broadcast_to(self.offsets[joint], (self.n_frames, 3)).copy()
        for i, name in enumerate(self.channels[joint]):
            if name.endswith("position"):
                t[:, "XYZ".index(name[0])] += values[:, i]
        return t

    def global_transforms(self, scale: float = 1.0) -> np.ndarray:
        """(F, J, 4, 4) world transforms of every joint; lengths times ``scale``."""
        g = np.empty((self.n_frames, self.n_joints, 4, 4))
        for j in range(self.n_joints):
            local = np.zeros((self.n_frames, 4, 4))
            local[:, :3, :3] = self.local_rotations(j)
            local[:, :3, 3] = self.local_translations(j) * scale
            local[:, 3, 3] = 1.0
            p = self.parents[j]
            g[:, j] = local if p < 0 else g[:, p] @ local
        return g

    def rest_positions(self) -> np.ndarray:
        """(J, 3) joint positions with every channel at zero (the file's rest pose)."""
        pos = np.zeros((self.n_joints, 3))
        for j in range(self.n_joints):
            p = self.parents[j]
            pos[j] = self.offsets[j] + (pos[p] if p >= 0 else 0.0)
        return pos


# ---------------------------------------------------------------------------- reading


class _Tokens:
    """Whitespace tokens with their 1-based line numbers."""

    def __init__(self, text: str, path: str) -> None:
        self.path = path
        self.items: list[tuple[str, int]] = []
        self.lines = text.splitlines()
        self.motion_line = -1
        for number, line in enumerate(self.lines, start=1):
            words = line.split()
            if words and words[0].upper() == "MOTION":
                self.items.append(("MOTION", number))
                self.motion_line = number
                break
            self.items.extend((w, number) for w in words)
        self.pos = 0

    def error(self, message: str, line: int | None = None) -> BvhError:
        if line is None:
            line = self.items[min(self.pos, len(self.items) - 1)][1] if self.items else 1
        return BvhError(f"{self.path}:{line}: {message}")

    def peek(self) -> tuple[str, int]:
        if self.pos >= len(self.items):
            last = self.items[-1][1] if self.items else 1
            raise BvhError(f"{self.path}:{last}: unexpected end of file")
        return self.items[self.pos]

    def next(self) -> tuple[str, int]:
        item = self.peek()
        self.pos += 1
        return item

    def expect(self, word: str) -> int:
        tok, line = self.next()
        if tok.upper() != word.upper():
            raise self.error(f"expected {word!r}, found {tok!r}", line)
        return line

    def number(self, what: str) -> float:
        tok, line = self.next()
        try:
            value = float(tok)
        except ValueError:
            raise self.error(f"{what}: expected a number, found {tok!r}", line) from None
        if not math.isfinite(value):
            raise self.error(f"{what}: value {tok!r} is not finite", line)
        return value

    def rest_of_line(self, line: int) -> str:
        words = []
        while self.pos < len(self.items) and self.items[self.pos][1] == line:
            tok = self.items[self.pos][0]
            if tok == "{":
                break
            words.append(tok)
            self.pos += 1
        return " ".join(words)


def _parse_joint(tk: _Tokens, parent: int, name: str, line: int, clip: dict) -> None:
    if not name:
        raise tk.error("joint without a name", line)
    if name in clip["names"]:
        raise tk.error(f"duplicate joint name {name!r}", line)
    index = len(clip["names"])
    clip["names"].append(name)
    clip["parents"].append(parent)
    clip["offsets"].append(np.zeros(3))
    clip["channels"].append([])
    clip["ends"].append([])
    tk.expect("{")
    seen_offset = False
    while True:
        tok, tline = tk.next()
        key = tok.upper()
        if key == "}":
            break
        if key == "OFFSET":
            clip["offsets"][index] = np.array([tk.number(f"OFFSET of {name}") for _ in range(3)])
            seen_offset = True
        elif key == "CHANNELS":
            count_tok, cline = tk.next()
            if not count_tok.isdigit():
                raise tk.error(f"CHANNELS of {name}: expected a count, found {count_tok!r}", cline)
            channels = []
            for _ in range(int(count_tok)):
                ctok, cl = tk.next()
                canonical = _CHANNELS.get(ctok.lower())
                if canonical is None:
                    raise tk.error(f"joint {name}: unknown channel {ctok!r}", cl)
                if canonical in channels:
                    raise tk.error(f"joint {name}: channel {canonical} listed twice", cl)
                channels.append(canonical)
            clip["channels"][index] = channels
        elif key == "JOINT":
            child = tk.rest_of_line(tline)
            _parse_joint(tk, index, child, tline, clip)
        elif key == "END":
            site_tok, sline = tk.next()
            if site_tok.upper() != "SITE":
                raise tk.error(f"expected 'End Site', found 'End {site_tok}'", sline)
            tk.expect("{")
            tk.expect("OFFSET")
            clip["ends"][index].append(np.array([tk.number("End Site OFFSET") for _ in range(3)]))
            tk.expect("}")
        elif key == "MOTION":
            raise tk.error(f"joint {name} is not closed before MOTION", tline)
        else:
            raise tk.error(f"unexpected {tok!r} in joint {name}", tline)
    if not seen_offset:
        raise tk.error(f"joint {name} has no OFFSET", line)


def _parse_motion(tk: _Tokens, n_channels: int) -> tuple[float, np.ndarray]:
    lines = tk.lines
    i = tk.motion_line  # index of the line after MOTION (0-based = 1-based MOTION line)

    def next_content() -> tuple[int, str]:
        nonlocal i
        while i < len(lines) and not lines[i].strip():
            i += 1
        if i >= len(lines):
            raise BvhError(f"{tk.path}:{len(lines)}: unexpected end of file in MOTION")
        i += 1
        return i, lines[i - 1].strip()

    number, text = next_content()
    head, _, value = text.partition(":")
    if head.strip().lower() != "frames":
        raise BvhError(f"{tk.path}:{number}: expected 'Frames: <count>', found {text!r}")
    try:
        n_frames = int(value.strip())
    except ValueError:
        raise BvhError(f"{tk.path}:{number}: bad frame count {value.strip()!r}") from None
    if n_frames < 0:
        raise BvhError(f"{tk.path}:{number}: negative frame count {n_frames}")
    number, text = next_content()
    head, _, value = text.partition(":")
    if " ".join(head.lower().split()) != "frame time":
        raise BvhError(f"{tk.path}:{number}: expected 'Frame Time: <seconds>', found {text!r}")
    try:
        frame_time = float(value.strip())
    except ValueError:
        raise BvhError(f"{tk.path}:{number}: bad frame time {value.strip()!r}") from None
    if not (math.isfinite(frame_time) and frame_time > 0):
        raise BvhError(f"{tk.path}:{number}: frame time must be positive, got {frame_time}")
    first = i
    data = [(k + 1, lines[k]) for k in range(first, len(lines)) if lines[k].strip()]
    if len(data) != n_frames:
        where = data[-1][0] if data else number
        raise BvhError(
            f"{tk.path}:{where}: the file declares {n_frames} frames, it holds {len(data)}")
    if n_frames == 0:
        return frame_time, np.zeros((0, n_channels))
    try:
        frames = np.array(" ".join(t for _, t in data).split(), dtype=np.float64)
        ok = frames.size == n_frames * n_channels and np.all(np.isfinite(frames))
    except ValueError:
        ok = False
    if not ok:
        for line_no, text in data:  # find the first bad line to report
            words = text.split()
            if len(words) != n_channels:
                raise BvhError(f"{tk.path}:{line_no}: expected {n_channels} values, "
                               f"found {len(words)}")
            for w in words:
                try:
                    v = float(w)
                except ValueError:
                    raise BvhError(f"{tk.path}:{line_no}: not a number: {w!r}") from None
                if not math.isfinite(v):
                    raise BvhError(f"{tk.path}:{line_no}: value {w!r} is not finite")
    return frame_time, frames.reshape(n_frames, n_channels)


def read_bvh(path: str | Path) -> BvhClip:
    """Read a BVH file: any hierarchy, any channel layout, CRLF, tabs, blank lines.

    Raises :class:`BvhError` (``path:line: what``) for a broken file.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise BvhError(f"{path}: cannot read: {exc.strerror or exc}") from None
    return parse_bvh(text, str(path))


def parse_bvh(text: str, path: str = "<bvh>") -> BvhClip:
    """Parse BVH text (see :func:`read_bvh`); ``path`` names it in errors."""
    tk = _Tokens(text.lstrip("\ufeff"), path)
    if not tk.items:
        raise BvhError(f"{path}:1: empty file")
    tk.expect("HIERARCHY")
    clip: dict = {"names": [], "parents": [], "offsets": [], "channels": [], "ends": []}
    while True:
        tok, line = tk.next()
        if tok.upper() == "MOTION":
            break
        if tok.upper() != "ROOT":
            raise tk.error(f"expected ROOT or MOTION, found {tok!r}", line)
        _parse_joint(tk, -1, tk.rest_of_line(line), line, clip)
    if not clip["names"]:
        raise tk.error("the hierarchy has no ROOT")
    n_channels = sum(len(c) for c in clip["channels"])
    frame_time, frames = _parse_motion(tk, n_channels)
    return BvhClip(
        joint_names=clip["names"],
        parents=np.array(clip["parents"], dtype=np.int32),
        offsets=np.array(clip["offsets"], dtype=np.float64).reshape(-1, 3),
        channels=clip["channels"],
        end_sites=clip["ends"],
        frame_time=frame_time,
        frames=frames,
        path=path,
    )


# ---------------------------------------------------------------------------- writing


@dataclass(frozen=True)
class _BvhJoint:
    name: str
    parent: int            # index into the BVH joint list, -1 for the root
    offset: np.ndarray     # (3,) metres
    dofs: np.ndarray       # DOF indices (empty for the root)
    channels: list[str]    # rotation channel names written
    signs: np.ndarray      # sign of each DOF on its channel
    end_sites: list[np.ndarray]


def _bvh_layout(skeleton: Skeleton) -> list[_BvhJoint]:
    """The BVH joints of a skeleton, or BvhError saying why it cannot be one."""
    gm = skeleton.gm_node
    if gm != 0 or skeleton.parents[0] != -1:
        raise BvhError(f"{skeleton.name}: BVH needs the Global Motion node as the root")
    rot = skeleton.local_offsets[:, :3, :3]
    if not np.allclose(rot, np.eye(3), atol=1e-12):
        raise BvhError(f"{skeleton.name}: BVH offsets are translations; some node offsets rotate")
    joint_of_node = np.full(skeleton.n_nodes, -1)
    joint_of_node[gm] = 0
    layout = [_BvhJoint(skeleton.node_names[gm], -1, skeleton.local_offsets[gm, :3, 3].copy(),
                        np.zeros(0, dtype=int), ["Zrotation", "Yrotation", "Xrotation"],
                        np.zeros(0), [])]
    for joint in skeleton.joints:
        nodes = skeleton.dof_node[joint.dofs]
        axes = skeleton.dof_axes[joint.dofs]
        letters = np.argmax(np.abs(axes), axis=1)
        if (len(nodes) > 3 or not np.allclose(np.abs(axes).max(axis=1), 1.0)
                or len(set(letters.tolist())) != len(letters)):
            raise BvhError(f"{skeleton.name}: joint {joint.name}: BVH needs at most 3 DOF about "
                           "distinct coordinate axes")
        if np.any(skeleton.local_offsets[nodes[1:], :3, 3] != 0.0):
            raise BvhError(f"{skeleton.name}: joint {joint.name}: its DOF nodes are not co-located")
        parent = joint_of_node[skeleton.parents[nodes[0]]]
        if parent < 0:
            raise BvhError(f"{skeleton.name}: joint {joint.name} hangs from a node that is "
                           "not a joint's last node")
        letter_names = ["XYZ"[k] for k in letters]
        padded = letter_names + [c for c in "ZXY" if c not in letter_names]
        joint_of_node[nodes[:-1]] = -2  # children must hang from the joint's last node
        joint_of_node[nodes[-1]] = len(layout)
        layout.append(_BvhJoint(
            joint.name, int(parent), skeleton.local_offsets[nodes[0], :3, 3].copy(),
            np.asarray(joint.dofs), [f"{c}rotation" for c in padded],
            axes[np.arange(len(letters)), letters], []))
    for node in range(skeleton.n_nodes):
        if joint_of_node[node] != -1 or node == gm:
            continue
        kind = skeleton.node_types[node]
        parent = joint_of_node[skeleton.parents[node]]
        if kind != NodeType.NEUTRAL or skeleton.children(node).size or parent < 0:
            raise BvhError(f"{skeleton.name}: node {skeleton.node_names[node]} cannot be "
                           "written as BVH (only leaf neutral nodes become End Sites)")
        layout[parent].end_sites.append(skeleton.local_offsets[node, :3, 3].copy())
    return layout


def _fmt(values: np.ndarray, precision: int) -> list[str]:
    return [f"{v:.{precision}g}" for v in (np.asarray(values, dtype=float) + 0.0)]


def write_bvh(path: str | Path, skeleton: Skeleton, dof: np.ndarray, gm: np.ndarray,
              frame_time: float, *, unit_scale: float = 100.0, precision: int = 12) -> None:
    """Write postures of ``skeleton`` as BVH.

    ``dof`` (F, n_dof) radians, ``gm`` (F, 4, 4) (or one (4, 4) for all frames),
    ``frame_time`` seconds. Lengths are written times ``unit_scale`` (100: centimetres),
    values with ``precision`` significant digits. Raises :class:`BvhError` if the
    skeleton's structure cannot be expressed in BVH.
    """
    dof = np.atleast_2d(np.asarray(dof, dtype=np.float64))
    if dof.shape[1] != skeleton.n_dof:
        raise ValueError(f"dof must be (F, {skeleton.n_dof}), got {dof.shape}")
    gm = np.broadcast_to(np.asarray(gm, dtype=np.float64), (dof.shape[0], 4, 4))
    if not (math.isfinite(frame_time) and frame_time > 0):
        raise ValueError(f"frame_time must be positive, got {frame_time}")
    if not (np.all(np.isfinite(dof)) and np.all(np.isfinite(gm))):
        raise ValueError("dof and gm must be finite")
    layout = _bvh_layout(skeleton)
    n_frames = dof.shape[0]

    columns = [gm[:, :3, 3] * unit_scale,
               np.degrees(decompose(gm[:, :3, :3], np.stack([_AXIS["Z"], _AXIS["Y"],
                                                               _AXIS["X"]])))]
    for bj in layout[1:]:
        values = np.zeros((n_frames, 3))
        values[:, : len(bj.dofs)] = np.degrees(dof[:, bj.dofs] * bj.signs)
        columns.append(values)
    table = np.concatenate(columns, axis=1)

    out: list[str] = ["HIERARCHY"]

    def emit(index: int, depth: int) -> None:
        bj = layout[index]
        pad = "\t" * depth
        out.append(f"{pad}{'ROOT' if bj.parent < 0 else 'JOINT'} {bj.name}")
        out.append(f"{pad}{{")
        out.append(f"{pad}\tOFFSET " + " ".join(_fmt(bj.offset * unit_scale, precision)))
        if bj.parent < 0:
            out.append(f"{pad}\tCHANNELS 6 Xposition Yposition Zposition " + " ".join(bj.channels))
        else:
            out.append(f"{pad}\tCHANNELS 3 " + " ".join(bj.channels))
        for child in (k for k, c in enumerate(layout) if c.parent == index):
            emit(child, depth + 1)
        for end in bj.end_sites:
            out.append(f"{pad}\tEnd Site")
            out.append(f"{pad}\t{{")
            out.append(f"{pad}\t\tOFFSET " + " ".join(_fmt(end * unit_scale, precision)))
            out.append(f"{pad}\t}}")
        out.append(f"{pad}}}")

    emit(0, 0)
    out.append("MOTION")
    out.append(f"Frames: {n_frames}")
    out.append(f"Frame Time: {frame_time:.{precision}g}")
    out.extend(" ".join(_fmt(row, precision)) for row in table)
    Path(path).write_text("\n".join(out) + "\n", encoding="utf-8")


# ---------------------------------------------------------------------------- joint maps


@dataclass(frozen=True)
class JointMap:
    """Foreign BVH joint -> humanoid joint; ``root`` is the joint that drives the GM."""

    name: str
    root: str
    joints: Mapping[str, str]
    source: str = "<dict>"


def load_joint_map(path_or_name: str | Path) -> JointMap:
    """A joint map from a TOML file or the name of a shipped one (``"cmu"``).

    Format: ``name = "..."``, ``root = "<foreign root joint>"`` and a ``[joints]``
    table of ``ForeignJoint = "humanoid_joint"``. Errors name the file and the key.
    """
    try:
        data, source = read_shipped_toml(path_or_name, "joint_maps", "joint map")
    except ShippedTomlError as exc:
        raise BvhError(str(exc)) from None
    for key in ("root", "joints"):
        if key not in data:
            raise BvhError(f"{source}: missing key {key!r}")
    if not isinstance(data["root"], str) or not data["root"]:
        raise BvhError(f"{source}: key 'root' must be a joint name")
    joints = data["joints"]
    if not isinstance(joints, dict):
        raise BvhError(f"{source}: key 'joints' must be a table")
    for foreign, target in joints.items():
        if not isinstance(target, str) or not target:
            raise BvhError(f"{source}: key 'joints.{foreign}' must be a humanoid joint name")
    unknown = set(data) - {"name", "description", "root", "joints"}
    if unknown:
        raise BvhError(f"{source}: unknown key {sorted(unknown)[0]!r}")
    name = str(data.get("name", Path(path_or_name).stem))
    return JointMap(name, data["root"], dict(joints), source)


# ---------------------------------------------------------------------------- mapping


def _minimal_rotation(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit ``u`` onto unit ``v``."""
    axis = np.cross(u, v)
    s = float(np.linalg.norm(axis))
    c = float(np.dot(u, v))
    if s < 1e-9:
        if c > 0:
            return np.eye(3)
        perp = np.cross(u, [1.0, 0.0, 0.0])
        if np.linalg.norm(perp) < 1e-6:
            perp = np.cross(u, [0.0, 1.0, 0.0])
        return axis_angle_to_matrix(perp / np.linalg.norm(perp), np.pi)
    return axis_angle_to_matrix(axis / s, math.atan2(s, c))


def _native_frames(clip: BvhClip, skeleton: Skeleton, scale: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    n_frames = clip.n_frames
    dof = np.broadcast_to(skeleton.rest_dof, (n_frames, skeleton.n_dof)).copy()
    root = int(np.nonzero(clip.parents < 0)[0][0])
    placement = np.zeros((n_frames, 4, 4))
    placement[:, :3, :3] = clip.local_rotations(root)
    placement[:, :3, 3] = clip.local_translations(root) * scale
    placement[:, 3, 3] = 1.0
    # The ROOT transform is the GM node's global one: its static offset, then gm.
    gm = rigid_inverse(skeleton.local_offsets[skeleton.gm_node]) @ placement
    for j, name in enumerate(clip.joint_names):
        if j == root:
            continue
        joint = skeleton.joint(name)
        axes = skeleton.dof_axes[joint.dofs]
        letters = ["XYZ"[k] for k in np.argmax(np.abs(axes), axis=1)]
        rot_channels = [c for c in clip.channels[j] if c.endswith("rotation")]
        if any(c.endswith("position") for c in clip.channels[j]):
            log.warning("%s: position channels of joint %s are ignored", clip.path, name)
        values = clip.joint_values(j)[:, [clip.channels[j].index(c) for c in rot_channels]]
        k = len(letters)
        direct = (len(rot_channels) >= k and [c[0] for c in rot_channels[:k]] == letters
                  and np.allclose(np.abs(axes).max(axis=1), 1.0)
                  and np.all(np.abs(values[:, k:]) < 1e-9))
        if direct:
            signs = axes[np.arange(k), np.argmax(np.abs(axes), axis=1)]
            dof[:, joint.dofs] = np.radians(values[:, :k]) * signs
        else:
            dof[:, joint.dofs] = decompose(clip.local_rotations(j), axes)
    return dof, gm


def _as_joint_map(joint_map: JointMap | Mapping[str, str] | str | Path) -> JointMap:
    if isinstance(joint_map, JointMap):
        return joint_map
    if isinstance(joint_map, Mapping):
        items = dict(joint_map)
        root = items.pop("__root__", None)
        if root is None:
            raise BvhError("a joint map given as a dict needs a '__root__' entry")
        return JointMap("dict", root, items)
    return load_joint_map(joint_map)


def _ancestors(parents: np.ndarray, node: int) -> list[int]:
    """``node``'s ancestors, nearest first."""
    out = []
    node = int(parents[node])
    while node >= 0:
        out.append(node)
        node = int(parents[node])
    return out


def _bone_alignments(clip: BvhClip, skeleton: Skeleton, pairs: dict[str, int],
                     human_rest: np.ndarray, foreign_rest: np.ndarray) -> dict[str, np.ndarray]:
    """Per mapped humanoid joint, the smallest rotation taking its rest bone direction
    onto the clip's rest bone direction (both in the world frame of the rest poses).

    A joint's bone points to the mean of its nearest mapped descendants (those without
    another mapped joint in between) that are also descendants of its clip joint; a
    joint without any points to the mean of its leaf nodes, and the clip joint to the
    mean of its children and End Sites.
    """
    mapped = {skeleton.joint(h).node: h for h in pairs}
    nearest: dict[str, list[str]] = {h: [] for h in pairs}
    for h in pairs:
        first = int(skeleton.dof_node[skeleton.joint(h).dofs[0]])
        up = next((mapped[a] for a in _ancestors(skeleton.parents, first) if a in mapped), None)
        if up is not None:
            nearest[up].append(h)
    leaves = np.nonzero(np.bincount(skeleton.parents[1:], minlength=skeleton.n_nodes) == 0)[0]
    out: dict[str, np.ndarray] = {}
    for h, f in pairs.items():
        node = skeleton.joint(h).node
        below = [d for d in nearest[h] if f in _ancestors(clip.parents, pairs[d])]
        if below:
            h_aim = np.mean([human_rest[skeleton.joint(d).node] for d in below], axis=0)
            f_aim = np.mean([foreign_rest[pairs[d]] for d in below], axis=0)
        else:
            h_points = [human_rest[v] for v in leaves if node in _ancestors(skeleton.parents, v)]
            f_points = [foreign_rest[c] for c in np.nonzero(clip.parents == f)[0]]
            f_points += [foreign_rest[f] + e for e in clip.end_sites[f]]
            if not h_points or not f_points:
                out[h] = np.eye(3)
                continue
            h_aim, f_aim = np.mean(h_points, axis=0), np.mean(f_points, axis=0)
        u, v = h_aim - human_rest[node], f_aim - foreign_rest[f]
        if np.linalg.norm(u) < 1e-9 or np.linalg.norm(v) < 1e-9:
            out[h] = np.eye(3)  # a zero-length bone on either side: nothing to align
        else:
            out[h] = _minimal_rotation(u / np.linalg.norm(u), v / np.linalg.norm(v))
    return out


def _mapped_frames(clip: BvhClip, skeleton: Skeleton, jmap: JointMap, scale: float,
                   fit_height: bool) -> tuple[np.ndarray, np.ndarray]:
    where = clip.path or "clip"
    if jmap.root not in clip.joint_names:
        raise BvhError(f"{where}: joint map {jmap.name}: root joint {jmap.root!r} is not in "
                       "the clip")
    unknown = sorted({h for h in jmap.joints.values() if not skeleton.has_joint(h)})
    if unknown:
        raise BvhError(f"joint map {jmap.name} ({jmap.source}): no joint(s) "
                       f"{', '.join(unknown)} in skeleton {skeleton.name}")
    pairs: dict[str, int] = {}  # humanoid joint -> foreign joint index
    for foreign, target in jmap.joints.items():
        if foreign not in clip.joint_names:
            continue
        if target in pairs:
            raise BvhError(f"{where}: joint map {jmap.name}: {clip.joint_names[pairs[target]]} "
                           f"and {foreign} both map to {target}")
        pairs[target] = clip.joint_names.index(foreign)
    if not pairs:
        raise BvhError(f"{where}: joint map {jmap.name}: none of its joints are in the clip")
    unmapped = [n for n in clip.joint_names if n not in jmap.joints and n != jmap.root]
    if unmapped:
        log.info("%s: joints without a humanoid counterpart follow their parent: %s",
                 where, ", ".join(unmapped))

    n_frames = clip.n_frames
    foreign_global = clip.global_transforms(scale)  # (F, J, 4, 4)
    foreign_rest = clip.rest_positions()
    rest_g = forward_kinematics(skeleton, skeleton.rest_dof, np.eye(4))
    human_rest = rest_g[:, :3, 3]
    human_rest_rot = rest_g[:, :3, :3]

    joint_of_node = np.full(skeleton.n_nodes, -1)
    for i, joint in enumerate(skeleton.joints):
        joint_of_node[skeleton.dof_node[joint.dofs]] = i
    alignment = _bone_alignments(clip, skeleton, pairs, human_rest, foreign_rest)

    # GM: the foreign root placement; its height optionally fitted to the skeleton's.
    root = clip.joint_names.index(jmap.root)
    gm = foreign_global[:, root].copy()  # the GM node's world placement
    if fit_height:
        lowest = float(foreign_rest[:, 1].min())
        for j, ends in enumerate(clip.end_sites):
            for e in ends:
                lowest = min(lowest, float((foreign_rest[j] + e)[1]))
        foreign_height = (foreign_rest[root, 1] - lowest) * scale
        human_height = skeleton.rest_gm[1, 3]
        if foreign_height > 1e-9 and human_height > 0:
            gm[:, :3, 3] *= human_height / foreign_height
    gm = rigid_inverse(skeleton.local_offsets[skeleton.gm_node]) @ gm  # remove its offset

    dof = np.broadcast_to(skeleton.rest_dof, (n_frames, skeleton.n_dof)).copy()
    achieved = np.empty((n_frames, skeleton.n_nodes, 3, 3))
    offset_rot = skeleton.local_offsets[:, :3, :3]
    for node in range(skeleton.n_nodes):
        p = skeleton.parents[node]
        base = offset_rot[node] if p < 0 else achieved[:, p] @ offset_rot[node]
        if node == skeleton.gm_node:
            achieved[:, node] = base @ gm[:, :3, :3]  # local_offsets[gm] @ gm
            continue
        j = joint_of_node[node]
        if j < 0:
            achieved[:, node] = base
            continue
        joint = skeleton.joints[j]
        if node != skeleton.dof_node[joint.dofs[0]]:
            continue  # filled in with the joint's first node below
        axes = skeleton.dof_axes[joint.dofs]
        if joint.name in pairs:
            target = foreign_global[:, pairs[joint.name], :3, :3] @ alignment[joint.name] \
                @ human_rest_rot[joint.node]
            # the DOF chain between the first node's parent side and the joint's last node
            local = np.swapaxes(base, -1, -2) @ target
            angles = decompose_within_limits(local, axes, skeleton.dof_limits[joint.dofs])
            dof[:, joint.dofs] = angles
        acc = base
        for d in joint.dofs:
            n = skeleton.dof_node[d]
            if n != node:
                acc = acc @ offset_rot[n]
            acc = acc @ axis_angle_to_matrix(skeleton.dof_axes[d], dof[:, d])
            achieved[:, n] = acc
    return dof, gm


def clip_to_posture_frames(clip: BvhClip, skeleton: Skeleton,
                           joint_map: JointMap | Mapping[str, str] | str | Path | None = None,
                           *, scale: float = 0.01, fit_height: bool = True
                           ) -> tuple[np.ndarray, np.ndarray]:
    """Postures (dof (F, n_dof), gm (F, 4, 4)) of ``skeleton`` playing ``clip``.

    ``scale`` is metres per file unit (0.01: centimetres, as :func:`write_bvh` writes).

    Without ``joint_map`` the clip must be of this skeleton: its ROOT is the GM node and
    its joints are skeleton joints (by name); DOF values are read back exactly. Any other
    clip is refused with a :class:`BvhError` naming the unmatched joints.

    With a ``joint_map`` (a :class:`JointMap`, a shipped map name such as ``"cmu"``, a
    TOML path, or a dict with a ``"__root__"`` entry) the map's root joint drives the GM
    and each mapped joint's world rotation is carried over, after removing the rest-pose
    difference of its bone direction, then decomposed onto the humanoid joint's DOF axes
    and clamped to their limits. Unmapped humanoid joints keep their rest values.
    ``fit_height`` scales the root trajectory so that the clip's rest hip height matches
    the skeleton's spine base height.
    """
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be positive, got {scale}")
    if joint_map is None:
        gm_name = skeleton.node_names[skeleton.gm_node] if skeleton.gm_node >= 0 else None
        roots = [clip.joint_names[j] for j in np.nonzero(clip.parents < 0)[0]]
        unmatched = [r for r in roots if r != gm_name]
        unmatched += [n for j, n in enumerate(clip.joint_names)
                      if clip.parents[j] >= 0 and not skeleton.has_joint(n)]
        if unmatched or len(roots) != 1:
            shown = ", ".join(unmatched[:12]) + (" ..." if len(unmatched) > 12 else "")
            raise BvhError(
                f"{clip.path or 'clip'}: not a {skeleton.name} clip: {len(unmatched)} joint(s) "
                f"without a {skeleton.name} counterpart: {shown}; pass a joint map "
                "(e.g. joint_map='cmu')")
        return _native_frames(clip, skeleton, scale)
    return _mapped_frames(clip, skeleton, _as_joint_map(joint_map), scale, fit_height)
