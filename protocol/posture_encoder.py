"""Posture (and sensors) frames from per-layout templates: the same bytes as ``codec.encode``.

A posture's msgpack layout is the same every frame for an agent (the same keys in the
same order, the same DOF, node and bone counts, the float32 ``bin`` fields of fixed
sizes), so :class:`PostureEncoder` packs the constant parts once per layout and per
posture only joins them with what changes: ``seq``, ``skeleton_version``, the float
bytes (one float32 cast of all arrays), the actions, the stamps and the timecode. Every
variable-width msgpack item (ints, strings, arrays) is packed per posture in its
smallest form, as msgpack itself packs it, so the frame stays byte for byte what
:func:`mocapd.protocol.codec.encode` gives. A message the fast path is unsure of
(another agent, an unusual type, NaN, a quaternion off unit length...) goes to the
general encoder, which encodes it or raises the ProtocolError naming the field.
The daemon's usual posture (:meth:`PostureEncoder.encode_live`: no message, no bones or
timecode) of the same shape as the last one is packed from that frame's template in one
struct call. :class:`SensorsEncoder` does the same for a device's ``sensors`` frames.
"""

from __future__ import annotations

import math
import struct
from itertools import chain
from operator import attrgetter, itemgetter
from typing import Any

import numpy as np

from mocapd.protocol import topics
from mocapd.protocol.codec import encode, pack
from mocapd.protocol.control import map_header
from mocapd.protocol.schema import (
    QUATERNION_NORM_TOLERANCE,
    SCHEMA_VERSION,
    STAMP_FIELDS,
    TIMECODE_PATTERN,
    UINT64_MAX,
    WIRE_FLOAT,
    ActionInfo,
    PostureMessage,
    SensorsMessage,
    Stamps,
    _index_list,
)
from mocapd.rotations import quat_of_floats

_DOUBLE = struct.Struct(">d")
#: the packed ``"key"`` of every stamp field
_STAMP_KEYS = tuple((name, pack(name)) for name in STAMP_FIELDS)
#: (name, kind, state) -> the packed action map up to the weight's value
_ACTION_HEADS_MAX = 256
#: layouts kept per agent (bones or timecode switched on and off keep theirs)
_LAYOUTS_MAX = 8


def pack_uint(value: int) -> bytes:
    """A non-negative int (< 2**64) in msgpack's smallest form, as ``msgpack.packb``."""
    if value < 0x80:
        return bytes((value,))
    if value < 0x100:
        return b"\xcc" + bytes((value,))
    if value < 0x10000:
        return b"\xcd" + value.to_bytes(2, "big")
    if value < 0x100000000:
        return b"\xce" + value.to_bytes(4, "big")
    return b"\xcf" + value.to_bytes(8, "big")


def array_header(count: int) -> bytes:
    """The msgpack header of an array of ``count`` items."""
    if count < 16:
        return bytes((0x90 | count,))
    if count < 1 << 16:
        return b"\xdc" + count.to_bytes(2, "big")
    return b"\xdd" + count.to_bytes(4, "big")


def bin_header(size: int) -> bytes:
    """The msgpack header of a ``bin`` of ``size`` bytes."""
    if size < 1 << 8:
        return b"\xc4" + bytes((size,))
    if size < 1 << 16:
        return b"\xc5" + size.to_bytes(2, "big")
    return b"\xc6" + size.to_bytes(4, "big")


#: array headers of up to 15 items (a posture's actions), packed
_FIXARRAY_HEADERS = tuple(bytes((0x90 | n,)) for n in range(16))


def _is_float_array(a: Any, ndim: int) -> bool:
    return type(a) is np.ndarray and a.ndim == ndim and a.dtype.kind == "f"


# errstate as a decorator: one call more per frame, not the three of a ``with`` block's
@np.errstate(over="ignore")  # beyond float32: inf, refused by the caller
def _wire(arrays: list[np.ndarray]) -> tuple[np.ndarray, bool]:
    """The float32 wire vector of ``arrays`` (cast ``same_kind``), and whether every value
    is finite: the sum of squares is finite only if every value is (NaN and inf stay so);
    a huge finite value may overflow it, which only costs the general path."""
    wire = np.concatenate(arrays, dtype=WIRE_FLOAT, casting="same_kind")
    return wire, math.isfinite(wire @ wire)


class PostureLayout:
    """The constant parts of one layout's payload, and where each float array sits."""

    def __init__(self, agent: str, n_dof: int, n_nodes: int | None,
                 bones: tuple[int, Any, str | None] | None, timecode_rate: str | None) -> None:
        fields = 10 + (2 if n_nodes is not None else 0) + (3 if timecode_rate is not None else 0)
        if bones is not None:
            fields += 3 + (bones[1] is not None) + (bones[2] is not None)
        self.head = (map_header(fields) + pack("v") + pack(list(SCHEMA_VERSION))
                     + pack("seq"))
        self.after_seq = pack("agent") + pack(agent) + pack("skeleton_version")
        self.n_dof = n_dof
        self.n_nodes = n_nodes
        #: the constant bytes before each float array of the wire vector, in order
        self.floats_heads = [
            pack("n_dof") + pack(n_dof) + pack("dof") + bin_header(4 * n_dof),
            pack("gm_position") + bin_header(12),
            pack("gm_quaternion") + bin_header(16),
        ]
        #: the float count of each array of the wire vector, in order
        self.floats_sizes = [n_dof, 3, 4]
        if n_nodes is not None:
            self.floats_heads.append(pack("n_nodes") + pack(n_nodes) + pack("joints")
                                     + bin_header(12 * n_nodes))
            self.floats_sizes.append(3 * n_nodes)
        #: (constant head, first byte, end byte in the wire bytes) of each float array,
        #: and the floats they hold together
        self.floats_slices: list[tuple[bytes, int, int]] = []
        self.floats_end = 0
        for head, size in zip(self.floats_heads, self.floats_sizes, strict=True):
            self.floats_slices.append(
                (head, 4 * self.floats_end, 4 * (self.floats_end + size)))
            self.floats_end += size
        self.before_actions = pack("actions")
        self.before_stamps = pack("stamps")
        self.n_bones = None
        self.bones_tail = b""
        if bones is not None:
            n_bones, indices, rig = bones
            self.n_bones = n_bones
            self.bones_heads = [pack("n_bones") + pack(n_bones) + pack("bones")
                                + bin_header(16 * n_bones), pack("bones_root") + bin_header(12)]
            if indices is not None:
                self.bones_tail += pack("bone_indices") + pack(list(indices))
            if rig is not None:
                self.bones_tail += pack("bones_rig") + pack(rig)
        self.timecode_rate = timecode_rate
        if timecode_rate is not None:
            self.before_label = pack("timecode")
            self.before_frame = pack("frame")
            self.timecode_tail = pack("timecode_rate") + pack(timecode_rate)


class _LiveLayout:
    """The constant parts of a layout without bones or timecode, as
    :meth:`PostureEncoder.encode_live` joins them, and the struct of the Global Motion
    position and quaternion with their heads."""

    def __init__(self, layout: PostureLayout) -> None:
        self.head = layout.head
        self.after_seq = layout.after_seq
        self.dof_head, self.position_head, self.quaternion_head = layout.floats_heads[:3]
        self.joints_head = layout.floats_heads[3] if layout.n_nodes is not None else b""
        self.gm = struct.Struct(f"<{len(self.position_head)}s3f{len(self.quaternion_head)}s4f")
        self.before_actions = layout.before_actions
        self.before_stamps = layout.before_stamps
        # The float32 wire vector of the DOF (and joints) that float64 arrays are cast
        # into, and its two parts as the frame joins them (its bytes are copied there).
        n_dof = layout.n_dof
        wire = np.empty(n_dof + (0 if layout.n_nodes is None else 3 * layout.n_nodes),
                        WIRE_FLOAT)
        self.dof_wire, self.joints_wire = wire[:n_dof], wire[n_dof:].reshape(-1, 3)
        view = memoryview(wire)
        self.dof_bytes, self.joints_bytes = view[:n_dof], view[n_dof:]


#: float64 arrays whose sum of squares is below this (so every value below 1e38, finite)
#: cast to float32 without overflow: no ``errstate`` needed around the cast
_SQUARES_MAX = 1e76
_F64 = np.dtype(np.float64)
#: ``vdot`` without its array-function dispatch (it flattens, and makes no floating-point
#: error check: an overflowed sum is only inf, no warning as ``ndarray.dot`` gives)
_vdot = getattr(np.vdot, "_implementation", np.vdot)


# errstate as a decorator, as _wire's
@np.errstate(over="ignore")
def _wire_of(array: np.ndarray) -> tuple[np.ndarray, bool]:
    """:func:`_wire` of one array (a cast, no concatenation)."""
    wire = array.astype(WIRE_FLOAT, casting="same_kind")
    return wire, math.isfinite(wire @ wire)


_ndarray = np.ndarray
_GM_SHAPE = (4, 4)
_INF = math.inf
#: per msgpack width of an unsigned int: (first value, end value, marker, struct code)
_UINT_FORMS = ((0, 0x80, b"", "B"), (0x80, 0x100, b"\xcc", "B"), (0x100, 0x10000, b"\xcd", "H"),
               (0x10000, 0x100000000, b"\xce", "I"), (0x100000000, UINT64_MAX + 1, b"\xcf", "Q"))


class _LiveTemplate:
    """One shape of :meth:`PostureEncoder.encode_live` frames: the frame as one big-endian
    struct of its constant parts and its values (``seq``, the actions' weights, the
    stamps), its float32 part a kept buffer in it that the Global Motion, the DOF and
    the joints are written into (``floats``, with numpy views of its DOF and joints).

    ``args`` are the struct's arguments: a constant, a value, a constant... (``seq`` at 1,
    ``floats`` at 3, then the weights, then the stamps, each value after a constant)."""

    def __init__(self, encoder: PostureEncoder, seq: int, version: int, n_dof: int,
                 n_nodes: int | None, action_keys: tuple[tuple[str, str, str], ...],
                 present: tuple[int, ...]) -> None:
        live = encoder._live[(n_dof, n_nodes)]
        self.seq_from, self.seq_to, marker, seq_code = next(
            form for form in _UINT_FORMS if seq < form[1])
        self.version = version
        self.dof_shape = (n_dof,)
        self.joints_shape = None if n_nodes is None else (n_nodes, 3)
        self.n_actions = len(action_keys)
        self.action_keys = action_keys
        self.present = present
        self.n_absent = len(STAMP_FIELDS) - len(present)
        # the float32 part: DOF, position and quaternion with their heads, joints
        self.position_head, self.quaternion_head = live.position_head, live.quaternion_head
        self.gm = struct.Struct(f"<{len(self.position_head)}s3f{len(self.quaternion_head)}s4f")
        self.gm_at = 4 * n_dof
        joints_at = self.gm_at + self.gm.size
        joints_head = live.joints_head
        self.floats = bytearray(joints_at + len(joints_head)
                                + (0 if n_nodes is None else 12 * n_nodes))
        self.floats[joints_at:joints_at + len(joints_head)] = joints_head
        self.dof_wire = np.frombuffer(self.floats, WIRE_FLOAT, n_dof, 0)
        self.joints_wire = None if n_nodes is None else np.frombuffer(
            self.floats, WIRE_FLOAT, 3 * n_nodes, joints_at + len(joints_head)).reshape(-1, 3)
        # constants and value codes, in frame order
        pieces: list[bytes | str] = [
            encoder.prefix + live.head + marker, seq_code,
            live.after_seq + pack_uint(version) + live.dof_head, f"{len(self.floats)}s",
            live.before_actions + array_header(len(action_keys))]
        for name, kind, state in action_keys:
            pieces += (b"\x84" + pack("name") + pack(name) + pack("kind") + pack(kind)
                       + pack("state") + pack(state) + pack("weight") + b"\xcb", "d")
        pieces.append(live.before_stamps + bytes((0x80 | len(present),)))
        for i in present:
            pieces += (_STAMP_KEYS[i][1] + b"\xcf", "Q")
        # adjacent constants joined: then every value follows exactly one constant
        merged: list[bytes | str] = []
        for piece in pieces:
            if type(piece) is bytes and merged and type(merged[-1]) is bytes:
                merged[-1] += piece
            else:
                merged.append(piece)
        self.frame = struct.Struct(">" + "".join(
            f"{len(piece)}s" if type(piece) is bytes else piece for piece in merged))
        self.args: list[Any] = [piece if type(piece) is bytes else None for piece in merged]
        self.args[3] = self.floats

    @classmethod
    def of(cls, encoder: PostureEncoder, seq: int, version: int, dof: np.ndarray,
           joints: np.ndarray | None, actions: list[ActionInfo],
           stamps: Stamps) -> _LiveTemplate | None:
        """The template of a posture :meth:`PostureEncoder._encode_live_parts` just
        encoded, None if the fast path could not take that shape."""
        if dof.dtype is not _F64 or (joints is not None and joints.dtype is not _F64):
            return None
        keys = tuple((a.name, a.kind, a.state) for a in actions)
        if not all(type(s) is str for key in keys for s in key):
            return None
        values = _STAMP_VALUES(stamps)
        present = tuple(i for i, value in enumerate(values) if value is not None)
        if not all(type(values[i]) is int and values[i] > 0xFFFFFFFF for i in present):
            return None
        return cls(encoder, seq, version, dof.shape[0],
                   None if joints is None else joints.shape[0], keys, present)


class _TemplateEncoder:
    """The frames of one topic: a template path (``_fast``: None at the first doubt)
    and :func:`codec.encode` for what it leaves; ``fast`` and ``general`` count the
    frames each encoded (a message the general encoder refused is counted in neither)."""

    def __init__(self, topic: str) -> None:
        topics.parse_topic(topic)
        #: the topic the frames are published on
        self.topic = topic
        self.prefix = topic.encode("ascii") + topics.TERMINATOR
        self.fast = 0
        self.general = 0

    def _fast(self, message: Any) -> bytes | None:
        raise NotImplementedError

    def encode(self, message: Any) -> bytes:
        """One ZeroMQ frame for ``message``; ProtocolError for a malformed message."""
        frame = self._fast(message)
        if frame is None:
            frame = encode(message)
            self.general += 1
        else:
            self.fast += 1
        return frame


class PostureEncoder(_TemplateEncoder):
    """Posture frames of one agent, byte-identical to :func:`codec.encode` of the message.

    ``fast`` and ``general`` count the frames each path encoded (a posture the fast path
    left to the general encoder that raised is counted in neither).
    """

    def __init__(self, agent: str) -> None:
        super().__init__(topics.posture_topic(agent))
        self.agent = agent
        self._layouts: dict[tuple[Any, ...], PostureLayout] = {}
        self._action_heads: dict[tuple[str, str, str], bytes] = {}
        #: the last skeleton version seen and its packed form
        self._version: int = -1
        self._packed_version = b""
        #: per (DOF count, node count or None), the constants of :meth:`encode_live`
        self._live: dict[tuple[int, int | None], _LiveLayout] = {}
        #: the shape of the last frame of encode_live, if it can take the next
        self._template: _LiveTemplate | None = None
        #: the last bone indices seen, as (dtype, bytes), and their validated tuple
        self._indices_key: tuple[str, bytes] | None = None
        self._indices: tuple[int, ...] | None = None

    # -- the fast path: None at the first doubt ------------------------------------------

    def _fast(self, m: PostureMessage) -> bytes | None:
        seq, version = m.seq, m.skeleton_version
        if (type(m) is not PostureMessage or m.agent != self.agent
                or type(seq) is not int or not 0 <= seq <= UINT64_MAX
                or type(version) is not int or not 0 <= version <= UINT64_MAX):
            return None
        dof, position, quaternion, joints = m.dof, m.gm_position, m.gm_quaternion, m.joints
        # _is_float_array(a, 1) of each, written out (every posture: no call per array)
        if not (type(dof) is np.ndarray and dof.ndim == 1 and dof.dtype.kind == "f"
                and type(position) is np.ndarray and position.shape == (3,)
                and position.dtype.kind == "f"
                and type(quaternion) is np.ndarray and quaternion.shape == (4,)
                and quaternion.dtype.kind == "f"):
            return None
        w, x, y, z = quaternion.tolist()
        if not abs(math.sqrt(w * w + x * x + y * y + z * z) - 1.0) <= QUATERNION_NORM_TOLERANCE:
            return None
        arrays = [dof, position, quaternion]
        n_nodes = None
        if joints is not None:
            if not (type(joints) is np.ndarray and joints.ndim == 2 and joints.shape[1] == 3
                    and joints.dtype.kind == "f"):
                return None
            n_nodes = joints.shape[0]
            arrays.append(joints.reshape(-1))
        bones_key = None
        if m.bones is not None:
            bones, root, rig = m.bones, m.bones_root, m.bones_rig
            if not (_is_float_array(bones, 2) and bones.shape[1] == 4
                    and _is_float_array(root, 1) and root.shape[0] == 3
                    and (rig is None or type(rig) is str)):
                return None
            indices = self._bone_indices(m.bone_indices, bones.shape[0])
            if indices is False:
                return None
            bones_key = (bones.shape[0], indices, rig)
            arrays.append(bones.reshape(-1))
            arrays.append(root)
        rate = None
        if m.timecode is not None:
            label, frame, rate = m.timecode, m.frame, m.timecode_rate
            if not (type(label) is str and TIMECODE_PATTERN.match(label)
                    and type(frame) is int and 0 <= frame <= UINT64_MAX and type(rate) is str):
                return None
        wire, finite = _wire(arrays)
        if not finite:
            return None
        actions = self._actions(m.actions)
        stamps = _stamps(m.stamps)
        if actions is None or stamps is None:
            return None
        key = (dof.shape[0], n_nodes, bones_key, rate)
        layout = self._layouts.get(key)
        if layout is None:
            if len(self._layouts) >= _LAYOUTS_MAX:
                self._layouts.clear()
            layout = self._layouts[key] = PostureLayout(self.agent, *key)
        if version != self._version:
            self._packed_version, self._version = pack_uint(version), version
        data = memoryview(wire.tobytes())
        parts = [self.prefix, layout.head, pack_uint(seq), layout.after_seq,
                 self._packed_version]
        for head, start, end in layout.floats_slices:
            parts += (head, data[start:end])
        at = layout.floats_end
        parts += (layout.before_actions, actions, layout.before_stamps, stamps)
        if bones_key is not None:
            n_bones = bones_key[0]
            q = wire[at:at + 4 * n_bones].reshape(n_bones, 4).astype(np.float64)
            if not (np.abs(np.sqrt((q * q).sum(axis=-1)) - 1.0)
                    <= QUATERNION_NORM_TOLERANCE).all():
                return None
            parts += (layout.bones_heads[0], data[4 * at:4 * (at + 4 * n_bones)],
                      layout.bones_heads[1], data[4 * (at + 4 * n_bones):],
                      layout.bones_tail)
        if rate is not None:
            parts += (layout.before_label, pack(label), layout.before_frame, pack_uint(frame),
                      layout.timecode_tail)
        return b"".join(parts)

    def encode_live(self, seq: int, version: int, dof: np.ndarray, gm: np.ndarray,
                    joints: np.ndarray | None, actions: Any, stamps: Any,
                    checked: bool = False) -> bytes | None:
        """The frame of the posture of these parts, ``gm`` (4, 4) giving its Global Motion
        position and quaternion (:func:`mocapd.rotations.matrix_to_quat_single` of its
        rotation), no bones and no timecode: :meth:`encode`'s bytes for that message,
        built without the message, its position and quaternion arrays or numpy calls on
        them. None when unsure (the caller then builds the message and encodes it);
        counted in ``fast`` when it gives a frame.

        A posture of the last frame's shape (the same DOF and node counts, float64
        arrays, the same actions by name, kind and state, the same stamps present, all
        8-byte, the same skeleton version and width of ``seq``) is packed from that
        frame's template (:class:`_LiveTemplate`) in one struct call; any other goes
        :meth:`_encode_live_parts`' way, and its frame, if any, makes the next template.

        ``checked``: the caller has made this path's test of the DOF and joints (their
        sum of squares below the bound of the float32 cast, so finite) on these very
        arrays, with a margin over any order of summation (the agent's usual frame
        kernel, ``mocapd.animation.agent.SQUARES_BELOW``): the template then skips its
        own. Without it, the template tests them itself.
        """
        t = self._template
        # Every check of _encode_live_parts that the template does not settle, in its
        # order of side effects (none before the struct call), written out: each call
        # and attribute lookup on this path costs several microseconds on a cold frame.
        if (t is None or type(seq) is not int or not t.seq_from <= seq < t.seq_to
                or type(version) is not int or version != t.version
                or type(dof) is not _ndarray or dof.dtype is not _F64
                or dof.shape != t.dof_shape
                or type(gm) is not _ndarray or gm.dtype is not _F64
                or gm.shape != _GM_SHAPE or type(stamps) is not Stamps
                or type(actions) is not list or len(actions) != t.n_actions):
            return self._encode_live_and_learn(seq, version, dof, gm, joints, actions, stamps)
        (m00, m01, m02, px), (m10, m11, m12, py), (m20, m21, m22, pz), _ = gm.tolist()
        quaternion = quat_of_floats(m00, m01, m02, m10, m11, m12, m20, m21, m22)
        # (no norm check: quat_of_floats' normalised quaternion is a unit one to a few
        # ulp, always inside QUATERNION_NORM_TOLERANCE; a non-finite sum fails both sides)
        if quaternion is None or not -_INF < px + py + pz < _INF:
            return self._encode_live_and_learn(seq, version, dof, gm, joints, actions, stamps)
        joints_shape = t.joints_shape
        if joints_shape is None:
            if joints is not None or not (checked or _vdot(dof, dof) < _SQUARES_MAX):
                return self._encode_live_and_learn(seq, version, dof, gm, joints, actions,
                                                   stamps)
        elif (type(joints) is not _ndarray or joints.dtype is not _F64
                or joints.shape != joints_shape
                or not (checked or _vdot(dof, dof) + _vdot(joints, joints) < _SQUARES_MAX)):
            return self._encode_live_and_learn(seq, version, dof, gm, joints, actions, stamps)
        args = t.args
        at = 5  # the first action's weight in ``args``; every value follows a constant
        for a, key in zip(actions, t.action_keys):  # noqa: B905 - lengths checked above
            if type(a) is not ActionInfo or (a.name, a.kind, a.state) != key:
                return self._encode_live_and_learn(seq, version, dof, gm, joints, actions,
                                                   stamps)
            weight = a.weight
            if type(weight) is not float or not 0.0 <= weight <= 1.0:
                return self._encode_live_and_learn(seq, version, dof, gm, joints, actions,
                                                   stamps)
            args[at] = weight
            at += 2
        values = (stamps.sample_ns, stamps.receive_ns, stamps.decode_ns, stamps.solve_ns,
                  stamps.blend_ns, stamps.publish_ns, stamps.publish_wall_ns)
        if t.n_absent and values.count(None) != t.n_absent:
            return self._encode_live_and_learn(seq, version, dof, gm, joints, actions, stamps)
        for i in t.present:
            value = values[i]
            if type(value) is not int or value <= 0xFFFFFFFF:  # (beyond 2**64: struct.error)
                return self._encode_live_and_learn(seq, version, dof, gm, joints, actions,
                                                   stamps)
            args[at] = value
            at += 2
        args[1] = seq
        try:
            # the position and quaternion, then the DOF and joints (cast as numpy casts:
            # no overflow below the sum of squares' bound), into the template's floats
            t.gm.pack_into(t.floats, t.gm_at, t.position_head, px, py, pz,
                           t.quaternion_head, *quaternion)
            t.dof_wire[...] = dof
            if joints_shape is not None:
                t.joints_wire[...] = joints
            frame = t.frame.pack(*args)
        except (OverflowError, struct.error):  # a coordinate beyond float32, a huge stamp
            return self._encode_live_and_learn(seq, version, dof, gm, joints, actions, stamps)
        self.fast += 1
        return frame

    def _encode_live_and_learn(self, seq: int, version: int, dof: Any, gm: Any, joints: Any,
                               actions: Any, stamps: Any) -> bytes | None:
        """:meth:`_encode_live_parts`; its frame, if any and of a shape the fast path can
        take, makes the next template (a posture it refused keeps the last one)."""
        frame = self._encode_live_parts(seq, version, dof, gm, joints, actions, stamps)
        if frame is not None:
            template = _LiveTemplate.of(self, seq, version, dof, joints, actions, stamps)
            if template is not None:
                self._template = template
        return frame

    def _encode_live_parts(self, seq: int, version: int, dof: np.ndarray, gm: np.ndarray,
                           joints: np.ndarray | None, actions: Any,
                           stamps: Any) -> bytes | None:
        """:meth:`encode_live` without the template: its frame from the parts, or None."""
        if (type(seq) is not int or not 0 <= seq <= UINT64_MAX
                or type(version) is not int or not 0 <= version <= UINT64_MAX
                or type(dof) is not np.ndarray or dof.ndim != 1 or dof.dtype.kind != "f"
                or type(gm) is not np.ndarray or gm.shape != (4, 4) or gm.dtype.kind != "f"):
            return None
        (m00, m01, m02, px), (m10, m11, m12, py), (m20, m21, m22, pz), _ = gm.tolist()
        quaternion = quat_of_floats(m00, m01, m02, m10, m11, m12, m20, m21, m22)
        if quaternion is None or not math.isfinite(px + py + pz):
            return None
        w, x, y, z = quaternion
        if not abs(math.sqrt(w * w + x * x + y * y + z * z) - 1.0) <= QUATERNION_NORM_TOLERANCE:
            return None
        n_dof = dof.shape[0]
        if joints is None:
            n_nodes = None
        elif (type(joints) is np.ndarray and joints.ndim == 2 and joints.shape[1] == 3
                and joints.dtype.kind == "f"):
            n_nodes = joints.shape[0]
        else:
            return None
        key = (n_dof, n_nodes)
        live = self._live.get(key)
        if live is None:
            if len(self._live) >= _LAYOUTS_MAX:
                self._live.clear()
            live = self._live[key] = _LiveLayout(PostureLayout(self.agent, n_dof, n_nodes,
                                                               None, None))
        # float64 arrays whose sum of squares says no value overflows float32 are cast
        # into the layout's wire vector (item assignment: no numpy function call, no new
        # array); the others as before
        if n_nodes is None:
            if dof.dtype is _F64 and _vdot(dof, dof) < _SQUARES_MAX:
                live.dof_wire[...] = dof
                dof_part = live.dof_bytes
            else:
                dof_part, finite = _wire_of(dof)
                if not finite:
                    return None
            joints_part = None
        else:
            if (dof.dtype is _F64 and joints.dtype is _F64
                    and _vdot(dof, dof) + _vdot(joints, joints) < _SQUARES_MAX):
                live.dof_wire[...] = dof
                live.joints_wire[...] = joints
                dof_part, joints_part = live.dof_bytes, live.joints_bytes
            else:
                wire, finite = _wire([dof, joints.reshape(-1)])
                if not finite:
                    return None
                floats = memoryview(wire)
                dof_part, joints_part = floats[:n_dof], floats[n_dof:]
        actions = self._actions(actions)
        if actions is None or type(stamps) is not Stamps:
            return None
        # _stamps' usual case written out (every stamp an 8-byte uint), else _stamps
        values = _STAMP_VALUES(stamps)
        shape = _STAMP_SHAPES.get(tuple(map(type, values)))
        if shape is not None and shape[0] is not None:
            wide, present, keys = shape
            ints = present(values)
            if min(ints) > 0xFFFFFFFF and max(ints) <= UINT64_MAX:
                stamps = wide.pack(*chain.from_iterable(zip(keys, ints, strict=True)))
            else:
                stamps = _stamps(stamps)
        else:
            stamps = _stamps(stamps)
        if stamps is None:
            return None
        try:  # the position and quaternion with their heads: float32 as numpy casts them
            gm_part = live.gm.pack(live.position_head, px, py, pz, live.quaternion_head,
                                   w, x, y, z)
        except OverflowError:  # a coordinate beyond float32: the general path says so
            return None
        if version != self._version:
            self._packed_version, self._version = pack_uint(version), version
        # pack_uint(seq) written out for the daemon's seq of up to 2**32
        if seq < 0x80:
            packed_seq = bytes((seq,))
        elif seq < 0x100:
            packed_seq = b"\xcc" + bytes((seq,))
        elif seq < 0x10000:
            packed_seq = b"\xcd" + seq.to_bytes(2, "big")
        else:
            packed_seq = pack_uint(seq)
        if joints_part is None:
            parts = (self.prefix, live.head, packed_seq, live.after_seq,
                     self._packed_version, live.dof_head, dof_part, gm_part,
                     live.before_actions, actions, live.before_stamps, stamps)
        else:
            parts = (self.prefix, live.head, packed_seq, live.after_seq,
                     self._packed_version, live.dof_head, dof_part, gm_part,
                     live.joints_head, joints_part, live.before_actions, actions,
                     live.before_stamps, stamps)
        self.fast += 1
        return b"".join(parts)

    def _bone_indices(self, indices: Any, n_bones: int) -> tuple[int, ...] | bool | None:
        """The validated bone indices (None: all bones), False to leave to the general path."""
        if indices is None:
            return None
        if type(indices) is not np.ndarray:
            return False
        key = (indices.dtype.str, indices.shape, indices.tobytes())
        if key != self._indices_key:
            try:
                self._indices = tuple(_index_list(indices, n_bones, "bone_indices"))
            except ValueError:
                self._indices_key = None
                return False
            self._indices_key = key
        return self._indices

    def _actions(self, actions: Any) -> bytes | None:
        """The packed ``actions`` array, or None for the general path."""
        if type(actions) is not list:
            return None
        count = len(actions)
        parts = [_FIXARRAY_HEADERS[count] if count < 16 else array_header(count)]
        heads = self._action_heads
        for a in actions:
            if type(a) is not ActionInfo:
                return None
            weight = a.weight
            if type(weight) is not float or not 0.0 <= weight <= 1.0:
                return None
            key = (a.name, a.kind, a.state)
            head = heads.get(key)
            if head is None:
                if not all(type(s) is str for s in key):
                    return None
                if len(heads) >= _ACTION_HEADS_MAX:
                    heads.clear()
                head = heads[key] = (b"\x84" + pack("name") + pack(a.name) + pack("kind")
                                     + pack(a.kind) + pack("state") + pack(a.state)
                                     + pack("weight") + b"\xcb")
            parts += (head, _DOUBLE.pack(weight))
        return b"".join(parts)


def _stamps(stamps: Any) -> bytes | None:
    """The packed ``stamps`` map, or None for the general path."""
    if type(stamps) is not Stamps:
        return None
    values = _STAMP_VALUES(stamps)
    shape = _STAMP_SHAPES.get(tuple(map(type, values)))
    if shape is None:
        shape = _stamp_shape(values)
        if shape is None:
            return None
    wide, present, keys = shape
    if wide is None:
        return b"\x80"
    ints = present(values)
    # monotonic_ns and time_ns stamps are past 2**32: all 8-byte uints, one struct call
    if min(ints) > 0xFFFFFFFF and max(ints) <= UINT64_MAX:
        return wide.pack(*chain.from_iterable(zip(keys, ints, strict=True)))
    parts = [bytes((0x80 | len(ints),))]
    for (_, packed_key), value in zip(_STAMP_KEYS, values, strict=True):
        if value is not None:
            if not 0 <= value <= UINT64_MAX:
                return None
            parts.append(packed_key)
            parts.append(pack_uint(value))
    return b"".join(parts)


#: the stamp values of a Stamps, in wire order
_STAMP_VALUES = attrgetter(*STAMP_FIELDS)
#: per pattern of present stamps (a tuple of int/NoneType): (struct of the map with every
#: value an 8-byte uint, the getter of the present values, their packed keys)
_STAMP_SHAPES: dict[tuple[type, ...], tuple[Any, Any, tuple[bytes, ...]]] = {}


def _stamp_shape(values: tuple[Any, ...]) -> tuple[Any, Any, tuple[bytes, ...]] | None:
    """The shape of a pattern of present stamps (cached), None if one is not a plain int."""
    types = tuple(map(type, values))
    if not all(t is int or t is type(None) for t in types):
        return None
    at = [i for i, t in enumerate(types) if t is int]
    if not at:
        shape: tuple[Any, Any, tuple[bytes, ...]] = (None, None, ())
    else:
        keys = tuple(_STAMP_KEYS[i][1] + b"\xcf" for i in at)
        # The map header goes in front of the first key (a fixmap: at most 7 stamps).
        keys = (bytes((0x80 | len(at),)) + keys[0], *keys[1:])
        wide = struct.Struct(">" + "".join(f"{len(k)}sQ" for k in keys))
        getter = itemgetter(*at) if len(at) > 1 else (lambda v, i=at[0]: (v[i],))
        shape = (wide, getter, keys)
    _STAMP_SHAPES[types] = shape
    return shape


class SensorsEncoder(_TemplateEncoder):
    """``sensors.<device>`` frames of one device, byte-identical to :func:`codec.encode`.

    The template covers the usual frame: every sensor valid (``valid`` a bool array),
    float orientations (and positions), ``device_time`` a float or None. A frame with an
    invalid sensor, or anything else unusual, goes to the general encoder.
    """

    #: inside the general check |sqrt(w^2+x^2+y^2+z^2) - 1| <= 1e-3 with float64 margin
    _NORM2_SLACK = 2 * QUATERNION_NORM_TOLERANCE - 1.1e-6

    def __init__(self, device: str) -> None:
        super().__init__(topics.sensors_topic(device))
        self.device = device
        self._layouts: dict[tuple[int, bool, bool], tuple[bytes, ...]] = {}

    def _fast(self, m: SensorsMessage) -> bytes | None:
        seq, valid, orientations, positions = m.seq, m.valid, m.orientations, m.positions
        device_time = m.device_time
        if (type(m) is not SensorsMessage or m.device != self.device
                or type(seq) is not int or not 0 <= seq <= UINT64_MAX
                or type(valid) is not np.ndarray or valid.dtype != np.bool_ or valid.ndim != 1
                or type(orientations) is not np.ndarray or orientations.dtype.kind != "f"
                or (device_time is not None and type(device_time) is not float)):
            return None
        n = valid.shape[0]
        if orientations.shape != (n, 4) or not valid.all():
            return None
        arrays = [orientations.reshape(-1)]
        if positions is not None:
            if (type(positions) is not np.ndarray or positions.dtype.kind != "f"
                    or positions.shape != (n, 3)):
                return None
            arrays.append(positions.reshape(-1))
        if device_time is not None and not math.isfinite(device_time):
            return None
        wire, finite = _wire(arrays)
        if not finite:
            return None
        if n:
            q = wire[:4 * n].reshape(n, 4)
            # squared norms (float64, as the general check) well inside its bounds; NaN fails
            norm2 = np.einsum("ij,ij->i", q, q, dtype=np.float64)
            if not (norm2.min() >= 1.0 - self._NORM2_SLACK
                    and norm2.max() <= 1.0 + self._NORM2_SLACK):
                return None
        stamps = _stamps(m.stamps)
        if stamps is None:
            return None
        key = (n, positions is not None, device_time is not None)
        layout = self._layouts.get(key)
        if layout is None:
            if len(self._layouts) >= _LAYOUTS_MAX:
                self._layouts.clear()
            layout = self._layouts[key] = self._layout(*key)
        head, after_seq, after_orientations, after_positions, before_stamps = layout
        data = wire.tobytes()
        return b"".join((
            self.prefix, head, pack_uint(seq), after_seq, data[:16 * n], after_orientations,
            data[16 * n:], after_positions,
            b"" if device_time is None else b"\xcb" + _DOUBLE.pack(device_time),
            before_stamps, stamps))

    def _layout(self, n: int, positions: bool, device_time: bool) -> tuple[bytes, ...]:
        head = map_header(9) + pack("v") + pack(list(SCHEMA_VERSION)) + pack("seq")
        after_seq = (pack("device") + pack(self.device) + pack("n_sensors") + pack(n)
                     + pack("orientations") + bin_header(16 * n))
        after_orientations = pack("positions") + (bin_header(12 * n) if positions else b"")
        after_positions = (b"" if positions else pack(None)) + pack("valid") + pack(
            b"\x01" * n) + pack("device_time") + (b"" if device_time else pack(None))
        return head, after_seq, after_orientations, after_positions, pack("stamps")
