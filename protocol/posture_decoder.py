"""Posture (and sensors) frames read from per-layout templates: ``codec.decode``'s messages.

The inverse of :mod:`mocapd.protocol.posture_encoder`. An agent's posture frames have
the same layout every frame (the same keys in the same order, the same DOF and node
counts, the same actions, the same stamps present), so once the general decoder has
read one, :class:`FrameDecoder` keeps that frame's layout as a template: the constant
bytes (topic, keys, counts, ``bin`` headers, action names) and where the per-frame
parts sit (``seq``, ``skeleton_version``, the float bytes, the action weights, the
stamps). A later frame of that topic is read with one ``struct`` call after comparing
its constant bytes with the template's, and the same value checks as the general
decoder (finite floats, unit quaternion, weights in [0, 1]). Anything else (another
layout, an unusual msgpack form, a bad value, a truncated or mutated frame) goes to
:func:`mocapd.protocol.codec.decode`, which reads it or raises the ProtocolError naming
the field: the template only ever returns what the general decoder would have. A
device's ``sensors`` frames go the same way (the layout :class:`SensorsEncoder` packs:
every sensor valid).
"""

from __future__ import annotations

import math
import struct
from typing import Any

import numpy as np

from mocapd.protocol import topics
from mocapd.protocol.codec import MAX_FRAME_SIZE, Decoded, decode, pack
from mocapd.protocol.control import map_header
from mocapd.protocol.posture_encoder import PostureLayout, array_header, bin_header
from mocapd.protocol.schema import (
    QUATERNION_NORM_TOLERANCE,
    SCHEMA_VERSION,
    STAMP_FIELDS,
    WIRE_FLOAT,
    ActionInfo,
    PostureMessage,
    SensorsMessage,
    Stamps,
)

#: ufunc C entry points: ``ndarray.all`` would go through numpy's Python layer
_all = np.logical_and.reduce
_isfinite = np.isfinite
_U16 = struct.Struct(">H")
_U32 = struct.Struct(">I")
_U64 = struct.Struct(">Q")
#: a posture's quaternion (w, x, y, z) in the wire bytes (``WIRE_FLOAT``: little-endian)
_QUATERNION = struct.Struct("<4f")
_U32_LE = struct.Struct("<I")
#: the wire's floats are native float32 (a little-endian host)
_NATIVE_WIRE = np.dtype(np.float32) == WIRE_FLOAT
#: bytes joined into a (writeable) bytearray
_join = bytearray().join
_ndarray = np.ndarray
_F32 = np.dtype(np.float32)
#: templates kept (one per posture topic; more topics than this: the oldest dropped)
_TEMPLATES_MAX = 64
#: the struct code and the type byte of a msgpack uint of each width, as ``pack_uint``
_UINT_FORMS = ((0x100, "B", b"\xcc"), (0x10000, "H", b"\xcd"), (0x100000000, "I", b"\xce"),
               (1 << 64, "Q", b"\xcf"))


def _uint_form(value: int) -> tuple[bytes, str, bool]:
    """``(type byte, struct code, positive fixint?)`` of ``value`` packed as msgpack packs it."""
    if value < 0x80:
        return b"", "B", True
    for limit, code, head in _UINT_FORMS:
        if value < limit:
            return head, code, False
    raise ValueError(value)


def _read_uint(frame: bytes, at: int) -> tuple[int, int] | None:
    """``(value, next offset)`` of a msgpack non-negative int at ``at``, None if not one."""
    b = frame[at]
    if b < 0x80:
        return b, at + 1
    if b == 0xcd:
        return _U16.unpack_from(frame, at + 1)[0], at + 3
    if b == 0xce:
        return _U32.unpack_from(frame, at + 1)[0], at + 5
    if b == 0xcf:
        return _U64.unpack_from(frame, at + 1)[0], at + 9
    if b == 0xcc:
        return frame[at + 1], at + 2
    return None


class _Template:
    """One posture topic's layout: constant bytes, and one struct for everything after
    ``skeleton_version`` (float bytes, weights, stamps) alternating constant and variable
    items, so that ``values[0::2]`` are the constant bytes and ``values[1::2]`` the parts."""

    kind = topics.POSTURE

    def __init__(self, topic: str, message: PostureMessage) -> None:
        agent = message.agent
        n_dof = message.dof.shape[0]
        n_nodes = None if message.joints is None else message.joints.shape[0]
        layout = PostureLayout(agent, n_dof, n_nodes, None, None)
        self.topic = topic
        self.name = agent
        #: the frame's first bytes: topic, map header, ``v``, the ``seq`` key
        self.start = topic.encode("ascii") + topics.TERMINATOR + layout.head
        self.start_len = len(self.start)
        self.after_seq_len = len(layout.after_seq)
        self.after_seq = layout.after_seq
        self.n_dof = n_dof
        self.n_nodes = n_nodes
        self.n_arrays = len(layout.floats_sizes)
        n_floats = sum(layout.floats_sizes)
        #: the exponent bits of every float32 of the wire bytes (little-endian, read as
        #: one little-endian int), the lowest of them, and the sign bits (see :meth:`read`)
        self.exponents = int.from_bytes(_U32_LE.pack(0x7F800000) * n_floats, "little")
        self.exponent_ones = int.from_bytes(_U32_LE.pack(0x00800000) * n_floats, "little")
        self.signs = int.from_bytes(_U32_LE.pack(0x80000000) * n_floats, "little")
        #: where the quaternion's floats start in the wire bytes
        self.quaternion_at = 4 * (n_dof + 3)
        #: the shapes of the posture's arrays and where the last three start in those bytes
        self.dof_shape = (n_dof,)
        self.joints_shape = None if n_nodes is None else (n_nodes, 3)
        self.position_at = 4 * n_dof
        self.joints_at = 4 * (n_dof + 7)
        items: list[tuple[bytes, str]] = []  # (constant bytes, the struct code after them)
        for head, size in zip(layout.floats_heads, layout.floats_sizes, strict=True):
            items.append((head, f"{4 * size}s"))
        actions = message.actions
        #: (name, kind, state) of each action, in order
        self.actions = tuple((a.name, a.kind, a.state) for a in actions)
        self.n_actions = len(actions)
        tail = layout.before_actions + array_header(len(actions))
        for name, kind, state in self.actions:
            items.append((tail + b"\x84" + pack("name") + pack(name) + pack("kind") + pack(kind)
                          + pack("state") + pack(state) + pack("weight") + b"\xcb", "d"))
            tail = b""
        tail += layout.before_stamps
        self.stamp_names, self.all_stamps, self.small, tail = _stamp_items(
            message.stamps, tail, self.n_arrays + len(self.actions), items)
        self.struct, self.constants = _struct_of(items, tail)
        #: the identity of this layout (a message of another one makes a new template)
        self.key = layout_key(message)

    def read(self, frame: bytes) -> PostureMessage | None:
        """The posture in ``frame``, or None if the frame is not of this layout or any
        value needs the general decoder's checks (which then refuse or accept it). The
        caller has checked that ``frame`` starts with :attr:`start`."""
        at = self.start_len
        seq = frame[at]
        if seq < 0x80:  # a positive fixint, read inline (as skeleton_version's below)
            at += 1
        elif seq == 0xcd:  # a uint16 (the daemon's seq from 4 s to 17 minutes at 64 Hz)
            seq = (frame[at + 1] << 8) | frame[at + 2]
            at += 3
        elif seq == 0xce:  # and a uint32: after 17 minutes (inline too: a struct call less)
            seq = ((frame[at + 1] << 24) | (frame[at + 2] << 16) | (frame[at + 3] << 8)
                   | frame[at + 4])
            at += 5
        else:
            got = _read_uint(frame, at)
            if got is None:
                return None
            seq, at = got
        if not frame.startswith(self.after_seq, at):
            return None
        at += self.after_seq_len
        version = frame[at]
        if version < 0x80:
            at += 1
        else:
            got = _read_uint(frame, at)
            if got is None:
                return None
            version, at = got
        if len(frame) - at != self.struct.size:
            return None
        values = self.struct.unpack_from(frame, at)
        if values[0::2] != self.constants:
            return None
        parts = values[1::2]
        if self.small:  # (the daemon's stamps are never positive fixints: no loop started)
            for i in self.small:
                if parts[i] >= 0x80:
                    return None
        n_arrays = self.n_arrays
        data = _join(parts[:n_arrays])
        # Every float finite, without numpy: one whose exponent bits are all ones carries
        # into its sign bit when one is added to its exponent (no carry crosses floats).
        if ((int.from_bytes(data, "little") & self.exponents) + self.exponent_ones) & self.signs:
            return None
        w, x, y, z = _QUATERNION.unpack_from(data, self.quaternion_at)
        off = math.sqrt(w * w + x * x + y * y + z * z) - 1.0
        if not -QUATERNION_NORM_TOLERANCE <= off <= QUATERNION_NORM_TOLERANCE:  # NaN fails
            return None
        n_actions = self.n_actions
        infos = []
        for (name, kind, state), weight in zip(self.actions,
                                               parts[n_arrays:n_arrays + n_actions],
                                               strict=True):
            if not 0.0 <= weight <= 1.0:  # NaN fails too
                return None
            infos.append(ActionInfo(name, kind, state, weight))
        stamp_values = parts[n_arrays + n_actions:]
        stamps = Stamps(*stamp_values) if self.all_stamps else _stamps_of(self, stamp_values)
        # The floats as the general decoder's (a float32 copy of the wire's): on a
        # little-endian host the joined bytes are one already, so each array is made on
        # them in one numpy call (not a view of the whole sliced: two calls fewer).
        if _NATIVE_WIRE:
            joints_shape = self.joints_shape
            return PostureMessage(
                self.name, seq, version, _ndarray(self.dof_shape, _F32, data),
                _ndarray((3,), _F32, data, self.position_at),
                _ndarray((4,), _F32, data, self.quaternion_at),
                None if joints_shape is None else _ndarray(joints_shape, _F32, data,
                                                           self.joints_at),
                infos, stamps,
            )
        floats = np.frombuffer(data, WIRE_FLOAT).astype(np.float32)
        n_dof = self.n_dof
        return PostureMessage(
            self.name, seq, version, floats[:n_dof], floats[n_dof:n_dof + 3],
            floats[n_dof + 3:n_dof + 7],
            None if self.n_nodes is None else floats[n_dof + 7:].reshape(self.n_nodes, 3),
            infos, stamps,
        )


def _stamp_items(stamps: Stamps, tail: bytes, first: int,
                 items: list[tuple[bytes, str]]) -> tuple[tuple[str, ...], bool,
                                                         tuple[int, ...], bytes]:
    """Append the stamps map's items (after the constant ``tail``) to ``items``: ``(the
    stamp fields present, whether all are, the indices in the variable parts, counted
    from ``first``, of those packed as positive fixints, the constant tail left)``."""
    present = [(name, getattr(stamps, name)) for name in STAMP_FIELDS]
    present = [(name, value) for name, value in present if value is not None]
    tail += map_header(len(present))
    small = []
    for i, (name, value) in enumerate(present):
        head, code, fixint = _uint_form(value)
        if fixint:
            small.append(first + i)
        items.append((tail + pack(name) + head, code))
        tail = b""
    return (tuple(name for name, _ in present), len(present) == len(STAMP_FIELDS),
            tuple(small), tail)


def _struct_of(items: list[tuple[bytes, str]], tail: bytes) -> tuple[struct.Struct,
                                                                     tuple[bytes, ...]]:
    """The struct of ``items`` (constant bytes, then the code of a variable part) and a
    constant ``tail``, and the constants in order."""
    fmt = ">" + "".join(f"{len(const)}s{code}" for const, code in items)
    if tail:
        fmt += f"{len(tail)}s"
    return struct.Struct(fmt), tuple(const for const, _ in items) + ((tail,) if tail else ())


def _stamps_of(template: Any, values: tuple[Any, ...]) -> Stamps:
    """The Stamps of a template's stamp values (a subset of the fields)."""
    return Stamps(**dict(zip(template.stamp_names, values, strict=True)))


class _SensorsTemplate:
    """One ``sensors`` topic's layout, as :class:`SensorsEncoder` packs it: every sensor
    valid, positions present or not, ``device_time`` a float or nil."""

    kind = topics.SENSORS

    def __init__(self, topic: str, message: SensorsMessage) -> None:
        device = message.device
        n = message.valid.shape[0]
        self.topic = topic
        self.name = device
        self.n = n
        self.positions = message.positions is not None
        self.device_time = message.device_time is not None
        self.start = (topic.encode("ascii") + topics.TERMINATOR + map_header(9) + pack("v")
                      + pack(list(SCHEMA_VERSION)) + pack("seq"))
        self.start_len = len(self.start)
        items: list[tuple[bytes, str]] = [(
            pack("device") + pack(device) + pack("n_sensors") + pack(n) + pack("orientations")
            + bin_header(16 * n), f"{16 * n}s")]
        tail = pack("positions")
        if self.positions:
            items.append((tail + bin_header(12 * n), f"{12 * n}s"))
            tail = b""
        else:
            tail += pack(None)
        tail += pack("valid") + pack(b"\x01" * n) + pack("device_time")
        if self.device_time:
            items.append((tail + b"\xcb", "d"))
            tail = b""
        else:
            tail += pack(None)
        tail += pack("stamps")
        self.n_parts = len(items)
        self.stamp_names, self.all_stamps, self.small, tail = _stamp_items(
            message.stamps, tail, self.n_parts, items)
        self.struct, self.constants = _struct_of(items, tail)
        self.key = sensors_layout_key(message)

    def read(self, frame: bytes) -> SensorsMessage | None:
        """The sensors message in ``frame``, or None (as :meth:`_Template.read`)."""
        at = self.start_len
        seq = frame[at]
        if seq < 0x80:
            at += 1
        else:
            got = _read_uint(frame, at)
            if got is None:
                return None
            seq, at = got
        if len(frame) - at != self.struct.size:
            return None
        values = self.struct.unpack_from(frame, at)
        if values[0::2] != self.constants:
            return None
        parts = values[1::2]
        for i in self.small:
            if parts[i] >= 0x80:
                return None
        n = self.n
        orientations = np.frombuffer(parts[0], dtype=WIRE_FLOAT).astype(np.float32).reshape(
            n, 4)
        positions = None
        if self.positions:
            positions = np.frombuffer(parts[1], dtype=WIRE_FLOAT).astype(np.float32).reshape(
                n, 3)
            if not _all(_isfinite(positions), axis=None):
                return None
        if not _all(_isfinite(orientations), axis=None):
            return None
        # the general decoder's unit check, on the same float64 values
        q = orientations.astype(np.float64)
        norms = np.sqrt((q * q).sum(axis=-1))
        if not (np.abs(norms - 1.0) <= QUATERNION_NORM_TOLERANCE).all():
            return None
        device_time = None
        if self.device_time:
            device_time = parts[self.n_parts - 1]
            if not math.isfinite(device_time):
                return None
        stamp_values = parts[self.n_parts:]
        stamps = Stamps(*stamp_values) if self.all_stamps else _stamps_of(self, stamp_values)
        return SensorsMessage(
            device=self.name, seq=seq, orientations=orientations, valid=np.ones(n, dtype=bool),
            positions=positions, device_time=device_time, stamps=stamps,
        )


def sensors_layout_key(message: SensorsMessage) -> tuple[Any, ...] | None:
    """What makes a sensors frame's layout that of another; None for a layout no template
    covers (a sensor not valid)."""
    if not message.valid.all():
        return None
    stamps = [getattr(message.stamps, name) for name in STAMP_FIELDS]
    return (message.device, message.valid.shape[0], message.positions is None,
            message.device_time is None,
            tuple(None if v is None else _uint_form(v)[:2] for v in stamps))


def layout_key(message: PostureMessage) -> tuple[Any, ...]:
    """What makes a posture's layout (the template's constant bytes) that of another."""
    stamps = [getattr(message.stamps, name) for name in STAMP_FIELDS]
    return (message.agent, message.dof.shape[0],
            None if message.joints is None else message.joints.shape[0],
            tuple((a.name, a.kind, a.state) for a in message.actions),
            tuple(None if v is None else _uint_form(v)[:2] for v in stamps))


class FrameDecoder:
    """:func:`codec.decode` of every frame, posture and sensors frames through per-topic
    templates.

    ``fast`` and ``general`` count the frames each path decoded (a frame the general
    decoder refused is counted in neither). Not thread-safe.
    """

    def __init__(self, max_size: int = MAX_FRAME_SIZE) -> None:
        self.max_size = max_size
        self.fast = 0
        self.general = 0
        #: topic + NUL (bytes) -> the template of that posture or sensors topic
        self._templates: dict[bytes, _Template | _SensorsTemplate] = {}
        self._last: _Template | _SensorsTemplate | None = None

    def decode(self, frame: Any) -> Decoded:
        """The decoded frame, as :func:`codec.decode`; ProtocolError for a bad frame."""
        prefix = None
        if type(frame) is bytes and len(frame) <= self.max_size:
            template = self._last
            # the last frame's template (one agent: no topic look-up), else the topic's
            if template is None or not frame.startswith(template.start):
                end = frame.find(topics.TERMINATOR, 0, topics.TOPIC_MAX_LENGTH + 1)
                prefix = frame[:end + 1]
                template = self._templates.get(prefix)
                if template is not None and not frame.startswith(template.start):
                    template = None
            if template is not None:
                self._last = template
                try:
                    message = template.read(frame)
                except (IndexError, struct.error):  # cut short: the general decoder says so
                    message = None
                if message is not None:
                    self.fast += 1
                    return Decoded(template.topic, template.kind, template.name, message)
        decoded = decode(frame, self.max_size)
        self.general += 1
        if type(frame) is bytes and len(frame) <= self.max_size:
            if prefix is None:
                prefix = frame[:frame.find(topics.TERMINATOR) + 1]
            self._learn(prefix, decoded)
        return decoded

    def _learn(self, prefix: bytes, decoded: Decoded) -> None:
        """A template of the layout of the message in ``decoded`` for its topic, unless it
        has one already or no template covers that layout."""
        message = decoded.message
        if type(message) is PostureMessage:
            if message.bones is not None or message.timecode is not None:
                return
            key, make = layout_key(message), _Template
        elif type(message) is SensorsMessage:
            key, make = sensors_layout_key(message), _SensorsTemplate
            if key is None:
                return
        else:
            return
        old = self._templates.get(prefix)
        if old is not None and old.key == key:
            return
        template = make(decoded.topic, message)
        if old is None and len(self._templates) >= _TEMPLATES_MAX:
            del self._templates[next(iter(self._templates))]
        self._templates[prefix] = template
        self._last = None  # (it may be the one replaced or dropped)
