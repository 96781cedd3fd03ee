"""Message schemas of the PUB stream: field names, types, the schema version, validation.

Every payload is a msgpack map with ``"v"`` = ``[major, minor]`` and ``"seq"``. Decoding
checks every field it uses and raises :class:`ProtocolError` naming the first bad field;
fields it does not know are ignored, so a newer minor version stays readable. An unknown
major version is refused. Float arrays are little-endian float32 ``bin`` fields
(``docs/protocol.md`` is the normative description).
"""

from __future__ import annotations

import itertools
import math
import re
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mocapd.rotations import quat_to_matrix, rigid_matrix

SCHEMA_MAJOR = 1
SCHEMA_MINOR = 1
SCHEMA_VERSION = (SCHEMA_MAJOR, SCHEMA_MINOR)

#: Wire dtype of every float array.
WIRE_FLOAT = np.dtype("<f4")
#: A published quaternion may be off unit length by float32 rounding, not more.
QUATERNION_NORM_TOLERANCE = 1e-3
UINT64_MAX = 2**64 - 1
#: Largest node, DOF or sensor count a message may declare.
MAX_COUNT = 1 << 16
#: dtype kinds of real numbers (floating, signed and unsigned integer; not bool)
_REAL_KINDS = frozenset("fiu")


class ProtocolError(ValueError):
    """A message that breaks the schema; ``field`` names the offending field (dotted path)."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.reason = message


# --------------------------------------------------------------------------- arrays


def pack_f32(array: Any, shape: tuple[int, ...], field: str, finite: bool = True) -> bytes:
    """``array`` as little-endian float32 bytes, after checking its shape (and finiteness)."""
    a = np.asarray(array)
    if a.shape != shape:
        raise ProtocolError(field, f"expected shape {shape}, got {a.shape}")
    if a.dtype.kind not in _REAL_KINDS:
        raise ProtocolError(field, f"expected real numbers, got dtype {a.dtype}")
    with np.errstate(over="ignore"):  # out-of-range values become inf, refused just below
        wire = np.ascontiguousarray(a, dtype=WIRE_FLOAT)
    if finite:
        # After the cast: a float64 beyond the float32 range becomes infinite too.
        _require_finite(wire, field)
    return wire.tobytes()


def unpack_f32(data: Any, shape: tuple[int, ...], field: str) -> np.ndarray:
    """A writable native float32 array of ``shape`` from a ``bin`` field."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise ProtocolError(field, f"expected bin (float32 array), got {type(data).__name__}")
    expected = 4 * math.prod(shape)
    if len(data) != expected:
        raise ProtocolError(
            field, f"expected {expected} bytes (float32 x {shape}), got {len(data)}"
        )
    return np.frombuffer(data, dtype=WIRE_FLOAT).astype(np.float32).reshape(shape)


def _require_finite(array: np.ndarray, field: str) -> None:
    if not np.isfinite(array).all():
        raise ProtocolError(field, "contains NaN or infinity")


def _require_unit(quaternions: np.ndarray, field: str) -> None:
    if quaternions.shape == (4,):  # one quaternion (every posture): Python floats
        w, x, y, z = quaternions.tolist()
        if not abs(math.sqrt(w * w + x * x + y * y + z * z) - 1.0) <= QUATERNION_NORM_TOLERANCE:
            raise ProtocolError(field, "quaternion is not of unit length")
        return
    q = quaternions.astype(np.float64)
    norms = np.sqrt((q * q).sum(axis=-1))
    if not (np.abs(norms - 1.0) <= QUATERNION_NORM_TOLERANCE).all():
        raise ProtocolError(field, "quaternion is not of unit length")


# --------------------------------------------------------------------------- field reader


class Fields:
    """Typed access to a decoded msgpack map; every failure is a ProtocolError naming the field."""

    def __init__(self, data: Any, path: str = "") -> None:
        if not isinstance(data, Mapping):
            raise ProtocolError(path or "payload", f"expected a map, got {type(data).__name__}")
        self.data = data
        self.path = path

    def name(self, key: str) -> str:
        """The dotted path of ``key`` for error messages."""
        return f"{self.path}.{key}" if self.path else key

    def has(self, key: str) -> bool:
        """Whether ``key`` is present and not nil."""
        return self.data.get(key) is not None

    def _get(self, key: str, optional: bool) -> Any:
        value = self.data.get(key)
        if value is None and not optional:
            raise ProtocolError(self.name(key), "missing" if key not in self.data else "is nil")
        return value

    def str(self, key: str, *, optional: bool = False) -> str | None:
        value = self._get(key, optional)
        if value is not None and not isinstance(value, str):
            raise ProtocolError(self.name(key), f"expected str, got {type(value).__name__}")
        return value

    def int(
        self, key: str, *, optional: bool = False, minimum: int | None = 0,
        maximum: int | None = UINT64_MAX,
    ) -> int | None:
        value = self._get(key, optional)
        if value is None:
            return None
        if not isinstance(value, int) or isinstance(value, bool):
            raise ProtocolError(self.name(key), f"expected int, got {type(value).__name__}")
        if minimum is not None and value < minimum:
            raise ProtocolError(self.name(key), f"{value} is below the minimum {minimum}")
        if maximum is not None and value > maximum:
            raise ProtocolError(self.name(key), f"{value} is above the maximum {maximum}")
        return value

    def float(
        self, key: str, *, optional: bool = False, minimum: float | None = None,
        maximum: float | None = None,
    ) -> float | None:
        value = self._get(key, optional)
        if value is None:
            return None
        if not isinstance(value, int | float) or isinstance(value, bool):
            raise ProtocolError(self.name(key), f"expected a number, got {type(value).__name__}")
        value = float(value)
        if not math.isfinite(value):
            raise ProtocolError(self.name(key), "is NaN or infinite")
        if minimum is not None and value < minimum:
            raise ProtocolError(self.name(key), f"{value} is below the minimum {minimum}")
        if maximum is not None and value > maximum:
            raise ProtocolError(self.name(key), f"{value} is above the maximum {maximum}")
        return value

    def bool(self, key: str, *, optional: bool = False) -> bool | None:
        value = self._get(key, optional)
        if value is not None and not isinstance(value, bool):
            raise ProtocolError(self.name(key), f"expected bool, got {type(value).__name__}")
        return value

    def list(self, key: str, *, optional: bool = False) -> list | None:
        value = self._get(key, optional)
        if value is not None and not isinstance(value, list | tuple):
            raise ProtocolError(self.name(key), f"expected an array, got {type(value).__name__}")
        return None if value is None else list(value)

    def map(self, key: str, *, optional: bool = False) -> Fields | None:
        value = self._get(key, optional)
        return None if value is None else Fields(value, self.name(key))

    def maps(self, key: str, *, optional: bool = False) -> Iterator[Fields]:
        """Each element of an array of maps, with paths ``key[i]``."""
        for i, item in enumerate(self.list(key, optional=optional) or ()):
            yield Fields(item, f"{self.name(key)}[{i}]")

    def str_list(self, key: str, length: int | None = None) -> list[str]:
        values = self.list(key)
        assert values is not None
        if length is not None and len(values) != length:
            raise ProtocolError(self.name(key), f"expected {length} entries, got {len(values)}")
        for i, v in enumerate(values):
            if not isinstance(v, str):
                raise ProtocolError(
                    f"{self.name(key)}[{i}]", f"expected str, got {type(v).__name__}"
                )
        return values

    def int_array(
        self, key: str, length: int | None = None, minimum: int | None = None,
        maximum: int | None = None,
    ) -> np.ndarray:
        """An array of ints (msgpack array) as int64, with an optional inclusive range."""
        values = self.list(key)
        assert values is not None
        if length is not None and len(values) != length:
            raise ProtocolError(self.name(key), f"expected {length} entries, got {len(values)}")
        for i, v in enumerate(values):
            if not isinstance(v, int) or isinstance(v, bool):
                raise ProtocolError(
                    f"{self.name(key)}[{i}]", f"expected int, got {type(v).__name__}"
                )
        out = np.array(values, dtype=np.int64) if values else np.zeros(0, dtype=np.int64)
        bad = np.zeros(out.shape, dtype=bool)
        if minimum is not None:
            bad |= out < minimum
        if maximum is not None:
            bad |= out > maximum
        if bad.any():
            i = int(np.argmax(bad))
            raise ProtocolError(
                f"{self.name(key)}[{i}]", f"{out[i]} is outside [{minimum}, {maximum}]"
            )
        return out

    def f32(self, key: str, shape: tuple[int, ...], *, optional: bool = False,
            finite: bool = True) -> np.ndarray | None:
        value = self._get(key, optional)
        if value is None:
            return None
        array = unpack_f32(value, shape, self.name(key))
        if finite:
            _require_finite(array, self.name(key))
        return array

    def count_map(self, key: str, *, optional: bool = False) -> dict[str, int]:
        """A map of str -> non-negative int (counters by kind)."""
        sub = self.map(key, optional=optional)
        if sub is None:
            return {}
        out = {}
        for k in sub.data:
            if not isinstance(k, str):
                raise ProtocolError(sub.path, f"key {k!r} is not a str")
            out[k] = sub.int(k)
        return out


def check_version(payload: Fields) -> tuple[int, int]:
    """The payload's ``(major, minor)``; an unknown major raises ProtocolError on ``v``."""
    v = payload.list("v")
    assert v is not None
    if len(v) != 2 or any(not isinstance(x, int) or isinstance(x, bool) or x < 0 for x in v):
        raise ProtocolError("v", f"expected [major, minor] non-negative ints, got {v!r}")
    if v[0] != SCHEMA_MAJOR:
        raise ProtocolError(
            "v", f"unsupported schema major version {v[0]} (this client reads {SCHEMA_MAJOR}.x)"
        )
    return v[0], v[1]


def _header(seq: int) -> dict[str, Any]:
    if not isinstance(seq, int | np.integer) or isinstance(seq, bool) or not 0 <= seq <= UINT64_MAX:
        raise ProtocolError("seq", f"expected an int in [0, 2**64), got {seq!r}")
    return {"v": list(SCHEMA_VERSION), "seq": int(seq)}


def _check_str(value: Any, field: str) -> str:
    if not isinstance(value, str):
        raise ProtocolError(field, f"expected str, got {type(value).__name__}")
    return value


def _check_number(value: Any, field: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ProtocolError(field, f"expected a number, got {type(value).__name__}")
    if not math.isfinite(float(value)):
        raise ProtocolError(field, "is NaN or infinite")
    return float(value)


#: Rounding slack allowed on an effective weight before it is refused (then clipped).
WEIGHT_TOLERANCE = 1e-6


def _check_weight(value: Any, field: str) -> float:
    weight = _check_number(value, field)
    if not -WEIGHT_TOLERANCE <= weight <= 1.0 + WEIGHT_TOLERANCE:
        raise ProtocolError(field, f"{weight} is outside [0, 1]")
    return min(max(weight, 0.0), 1.0)


def _check_int(value: Any, field: str, minimum: int | None = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ProtocolError(field, f"expected int, got {type(value).__name__}")
    if minimum is not None and value < minimum:
        raise ProtocolError(field, f"{value} is below the minimum {minimum}")
    if value > UINT64_MAX or value < -(2**63):
        raise ProtocolError(field, f"{value} does not fit in 64 bits")
    return int(value)


NAME_MAX_LENGTH = 64
NAME_PATTERN = re.compile(rf"[A-Za-z0-9_-]{{1,{NAME_MAX_LENGTH}}}")


#: names already found valid (every posture checks its agent's name two or three times)
_VALID_NAMES: set[str] = set()
_VALID_NAMES_MAX = 1024


def is_valid_name(name: object) -> bool:
    """Whether ``name`` may be an agent or device name on the wire (``[A-Za-z0-9_-]{1,64}``)."""
    if type(name) is str and name in _VALID_NAMES:
        return True
    valid = isinstance(name, str) and NAME_PATTERN.fullmatch(name) is not None
    if valid and type(name) is str and len(_VALID_NAMES) < _VALID_NAMES_MAX:
        _VALID_NAMES.add(name)
    return valid


def validate_name(name: object, field: str = "name") -> str:
    """``name`` itself, or a ``ProtocolError`` naming ``field`` if it breaks the charset."""
    if not is_valid_name(name):
        raise ProtocolError(
            field, f"{name!r} is not a valid name ([A-Za-z0-9_-], 1 to {NAME_MAX_LENGTH} chars)"
        )
    return name  # type: ignore[return-value]


_check_name = validate_name


# --------------------------------------------------------------------------- stamps


STAMP_FIELDS = (
    "sample_ns", "receive_ns", "decode_ns", "solve_ns", "blend_ns", "publish_ns",
    "publish_wall_ns",
)


@dataclass(slots=True)
class Stamps:
    """Where the time went: host ``time.monotonic_ns()`` stamps per stage, None if not applicable.

    ``sample_ns`` is the device's sample time mapped to the host monotonic clock when the
    device has a clock (else the receive time), ``publish_wall_ns`` is ``time.time_ns()``
    at publication (comparable across hosts only as far as their clocks agree).
    """

    sample_ns: int | None = None
    receive_ns: int | None = None
    decode_ns: int | None = None
    solve_ns: int | None = None
    blend_ns: int | None = None
    publish_ns: int | None = None
    publish_wall_ns: int | None = None

    def to_payload(self, field: str = "stamps") -> dict[str, int]:
        out = {}
        for name in STAMP_FIELDS:
            value = getattr(self, name)
            if value is not None:
                # A plain int in range (every stamp the daemon takes) needs no more checks.
                out[name] = value if type(value) is int and 0 <= value <= UINT64_MAX else (
                    _check_int(value, f"{field}.{name}"))
        return out

    @classmethod
    def from_fields(cls, f: Fields | None) -> Stamps:
        if f is None:
            return cls()
        data = f.data
        values = {}
        for name in STAMP_FIELDS:
            value = data.get(name)
            if value is None or (type(value) is int and 0 <= value <= UINT64_MAX):
                values[name] = value
            else:  # the general reader names the problem
                values[name] = f.int(name, optional=True)
        return cls(**values)


# --------------------------------------------------------------------------- posture


@dataclass(slots=True)
class ActionInfo:
    """One active action of an agent in a posture: name, kind, life-cycle state, weight."""

    name: str
    kind: str
    state: str
    weight: float

    def to_payload(self, field: str) -> dict[str, Any]:
        return {
            "name": _check_str(self.name, f"{field}.name"),
            "kind": _check_str(self.kind, f"{field}.kind"),
            "state": _check_str(self.state, f"{field}.state"),
            "weight": _check_weight(self.weight, f"{field}.weight"),
        }

    @classmethod
    def from_fields(cls, f: Fields) -> ActionInfo:
        return cls(
            name=f.str("name"), kind=f.str("kind"), state=f.str("state"),
            weight=f.float("weight", minimum=0.0, maximum=1.0),
        )


@dataclass(slots=True)
class PostureMessage:
    """One published posture of one agent.

    ``dof`` (n_dof,) radians (translational DOF, if any, in metres); ``gm_position`` (3,)
    metres and ``gm_quaternion`` (4,) w,x,y,z place the Global Motion node in the world
    (right-handed, Y up); ``joints`` (n_nodes, 3) world positions of every node, or None.
    """

    agent: str
    seq: int
    skeleton_version: int
    dof: np.ndarray
    gm_position: np.ndarray
    gm_quaternion: np.ndarray
    joints: np.ndarray | None = None
    actions: list[ActionInfo] = field(default_factory=list)
    stamps: Stamps = field(default_factory=Stamps)
    #: (n_bones, 4) w,x,y,z local rotation of each bone sent (schema 1.1, 4.1), or None
    bones: np.ndarray | None = None
    #: (3,) metres: world position of the root bone, with ``bones``
    bones_root: np.ndarray | None = None
    #: which bones of the skeleton's bone list ``bones`` holds (None: all of them)
    bone_indices: np.ndarray | None = None
    #: the rig map the bones are of (None: the skeleton's own bones)
    bones_rig: str | None = None
    #: SMPTE label ``HH:MM:SS:FF`` (``;`` drop-frame) of the posture (schema 1.1), or None
    timecode: str | None = None
    #: frame number of ``timecode``: frames at ``timecode_rate`` since 00:00:00:00
    frame: int | None = None
    #: the timecode's rate (``mocapd.timecode.RATES`` names: ``30``, ``29.97df``...)
    timecode_rate: str | None = None

    KIND = "posture"

    @property
    def name(self) -> str:
        return self.agent

    @property
    def gm(self) -> np.ndarray:
        """The Global Motion node as a 4x4 homogeneous matrix (float64, column vectors)."""
        return gm_matrix(self.gm_position, self.gm_quaternion)

    def to_payload(self) -> dict[str, Any]:
        dof = np.asarray(self.dof)
        if dof.ndim != 1:
            raise ProtocolError("dof", f"expected a 1-D array, got shape {dof.shape}")
        payload = _header(self.seq)
        payload["agent"] = _check_name(self.agent, "agent")
        payload["skeleton_version"] = _check_int(self.skeleton_version, "skeleton_version")
        payload["n_dof"] = int(dof.shape[0])
        if not _pack_posture_arrays_fast(payload, dof, self.gm_position, self.gm_quaternion,
                                         self.joints):
            _pack_posture_arrays(payload, dof, self.gm_position, self.gm_quaternion,
                                 self.joints)
        payload["actions"] = [a.to_payload(f"actions[{i}]") for i, a in enumerate(self.actions)]
        payload["stamps"] = self.stamps.to_payload()
        if self.bones is not None:
            _pack_bones(payload, self.bones, self.bones_root, self.bone_indices,
                        self.bones_rig)
        if self.timecode is not None:
            _pack_timecode(payload, self.timecode, self.frame, self.timecode_rate)
        return payload

    @classmethod
    def from_payload(cls, data: Any) -> PostureMessage:
        fast = _posture_fast_path(data)
        if fast is not None:
            if isinstance(data, Mapping) and data.get("bones") is not None:
                (fast.bones, fast.bones_root, fast.bone_indices,
                 fast.bones_rig) = _read_bones(Fields(data))
            if isinstance(data, Mapping) and data.get("timecode") is not None:
                fast.timecode, fast.frame, fast.timecode_rate = _read_timecode(Fields(data))
            return fast
        f = Fields(data)
        check_version(f)
        n_dof = f.int("n_dof", maximum=MAX_COUNT)
        joints = None
        if f.has("joints"):
            n_nodes = f.int("n_nodes", maximum=MAX_COUNT)
            joints = f.f32("joints", (n_nodes, 3))
        q = f.f32("gm_quaternion", (4,))
        _require_unit(q, "gm_quaternion")
        return cls(
            agent=_check_name(f.str("agent"), "agent"),
            seq=f.int("seq"),
            skeleton_version=f.int("skeleton_version"),
            dof=f.f32("dof", (n_dof,)),
            gm_position=f.f32("gm_position", (3,)),
            gm_quaternion=q,
            joints=joints,
            actions=[ActionInfo.from_fields(a) for a in f.maps("actions", optional=True)],
            stamps=Stamps.from_fields(f.map("stamps", optional=True)),
            **dict(zip(("bones", "bones_root", "bone_indices", "bones_rig"), _read_bones(f),
                       strict=True)),
            **dict(zip(("timecode", "frame", "timecode_rate"), _read_timecode(f),
                       strict=True)),
        )


#: an SMPTE label: ``HH:MM:SS:FF``, ``;`` before the frames at a drop-frame rate
TIMECODE_PATTERN = re.compile(r"^([01]\d|2[0-3]):[0-5]\d:[0-5]\d[:;]\d\d$")


def _pack_timecode(payload: dict[str, Any], timecode: Any, frame: Any, rate: Any) -> None:
    """The timecode fields (schema 1.1): label, frame number and rate, all three."""
    if not isinstance(timecode, str) or not TIMECODE_PATTERN.match(timecode):
        raise ProtocolError("timecode", f"expected HH:MM:SS:FF, got {timecode!r}")
    if frame is None:
        raise ProtocolError("frame", "missing (required with timecode)")
    if rate is None:
        raise ProtocolError("timecode_rate", "missing (required with timecode)")
    payload["timecode"] = timecode
    payload["frame"] = _check_int(frame, "frame")
    payload["timecode_rate"] = _check_str(rate, "timecode_rate")


def _read_timecode(f: Fields) -> tuple[Any, Any, Any]:
    """``(timecode, frame, timecode_rate)`` of a posture payload; Nones without one."""
    if not f.has("timecode"):
        return None, None, None
    timecode = f.str("timecode")
    if not TIMECODE_PATTERN.match(timecode):
        raise ProtocolError("timecode", f"expected HH:MM:SS:FF, got {timecode!r}")
    return timecode, f.int("frame"), f.str("timecode_rate")


def _pack_bones(payload: dict[str, Any], bones: Any, root: Any, indices: Any,
                rig: str | None = None) -> None:
    """The bones fields (schema 1.1): rotations, root position, the subset if one."""
    bones = np.asarray(bones)
    if bones.ndim != 2 or bones.shape[1] != 4:
        raise ProtocolError("bones", f"expected shape (n_bones, 4), got {bones.shape}")
    n = int(bones.shape[0])
    if root is None:
        raise ProtocolError("bones_root", "missing (required with bones)")
    packed = pack_f32(bones, (n, 4), "bones")
    _require_unit(np.frombuffer(packed, WIRE_FLOAT).reshape(n, 4), "bones")
    payload["n_bones"] = n
    payload["bones"] = packed
    payload["bones_root"] = pack_f32(root, (3,), "bones_root")
    if indices is not None:
        payload["bone_indices"] = _index_list(indices, n, "bone_indices")
    if rig is not None:
        payload["bones_rig"] = _check_str(rig, "bones_rig")


def _index_list(values: Any, length: int, field: str) -> list[int]:
    a = np.asarray(values)
    if a.shape != (length,) or (a.size and not np.issubdtype(a.dtype, np.integer)):
        raise ProtocolError(field, f"expected {length} ints, got {a.dtype} {a.shape}")
    out = [int(x) for x in a]
    if any(x < 0 for x in out) or any(b <= a for a, b in itertools.pairwise(out)):
        raise ProtocolError(field, "expected increasing non-negative bone indices")
    return out


def _read_bones(f: Fields) -> tuple[Any, Any, Any, Any]:
    """``(bones, bones_root, bone_indices, bones_rig)`` of a posture payload; Nones
    without bones."""
    if not f.has("bones"):
        return None, None, None, None
    n = f.int("n_bones", maximum=MAX_COUNT)
    bones = f.f32("bones", (n, 4))
    _require_unit(bones, "bones")
    root = f.f32("bones_root", (3,))
    indices = None
    if f.has("bone_indices"):
        indices = f.int_array("bone_indices", n, minimum=0, maximum=MAX_COUNT)
        if n > 1 and not (np.diff(indices) > 0).all():
            raise ProtocolError("bone_indices", "expected increasing bone indices")
    return bones, root, indices, f.str("bones_rig", optional=True)


def _pack_posture_arrays(payload: dict[str, Any], dof: np.ndarray, position: Any,
                         quaternion: Any, joints: Any) -> None:
    """The posture's float fields, each checked (the reference for the fast path)."""
    payload["dof"] = pack_f32(dof, dof.shape, "dof")
    payload["gm_position"] = pack_f32(position, (3,), "gm_position")
    q = np.asarray(quaternion, dtype=np.float64)
    if q.shape == (4,):
        _require_unit(q, "gm_quaternion")
    payload["gm_quaternion"] = pack_f32(q, (4,), "gm_quaternion")
    if joints is not None:
        joints = np.asarray(joints)
        if joints.ndim != 2 or joints.shape[1] != 3:
            raise ProtocolError("joints", f"expected shape (n_nodes, 3), got {joints.shape}")
        payload["n_nodes"] = int(joints.shape[0])
        payload["joints"] = pack_f32(joints, joints.shape, "joints")


def _pack_posture_arrays_fast(payload: dict[str, Any], dof: np.ndarray, position: Any,
                              quaternion: Any, joints: Any) -> bool:
    """The same fields as :func:`_pack_posture_arrays` with one cast and one finiteness
    test over all of them; False (nothing written) at the first doubt, for the general
    routine to name the problem."""
    position = np.asarray(position)
    quaternion = np.asarray(quaternion)
    arrays = [dof, position, quaternion]
    if joints is not None:
        joints = np.asarray(joints)
        if joints.ndim != 2 or joints.shape[1] != 3:
            return False
        arrays.append(joints.reshape(-1))
    if position.shape != (3,) or quaternion.shape != (4,) or not all(
            a.dtype.kind == "f" for a in arrays):
        return False
    w, x, y, z = quaternion.tolist()
    if not abs(math.sqrt(w * w + x * x + y * y + z * z) - 1.0) <= QUATERNION_NORM_TOLERANCE:
        return False
    with np.errstate(over="ignore"):
        wire = np.concatenate(arrays, dtype=WIRE_FLOAT, casting="same_kind")
    if not np.isfinite(wire).all():
        return False
    data = wire.tobytes()
    end = 4 * dof.shape[0]
    payload["dof"] = data[:end]
    payload["gm_position"] = data[end:end + 12]
    payload["gm_quaternion"] = data[end + 12:end + 28]
    if joints is not None:
        payload["n_nodes"] = int(joints.shape[0])
        payload["joints"] = data[end + 28:]
    return True


def _wire_uint(value: Any, maximum: int = UINT64_MAX) -> bool:
    return type(value) is int and 0 <= value <= maximum


def _posture_fast_path(data: Any) -> PostureMessage | None:
    """The posture of a well-formed payload in a few dozen operations, or None.

    Every posture a subscriber reads goes through here: the general reader
    (:class:`Fields`) costs some sixty Python calls per message. This accepts exactly
    the plain msgpack types (dict, list, str, int, float, bytes) of a valid message and
    returns None at the first doubt, leaving the general reader to accept the message
    all the same or to name the bad field.
    """
    if type(data) is not dict:
        return None
    get = data.get
    v = get("v")
    if (type(v) is not list or len(v) != 2 or v[0] != SCHEMA_MAJOR or type(v[0]) is not int
            or not _wire_uint(v[1])):
        return None
    n_dof, seq, version, agent = get("n_dof"), get("seq"), get("skeleton_version"), get("agent")
    if not (_wire_uint(n_dof, MAX_COUNT) and _wire_uint(seq) and _wire_uint(version)
            and type(agent) is str and is_valid_name(agent)):
        return None
    dof, position, quaternion = get("dof"), get("gm_position"), get("gm_quaternion")
    joints = get("joints")
    if not (type(dof) is bytes and len(dof) == 4 * n_dof and type(position) is bytes
            and len(position) == 12 and type(quaternion) is bytes and len(quaternion) == 16):
        return None
    parts = [dof, position, quaternion]
    n_nodes = 0
    if joints is not None:
        n_nodes = get("n_nodes")
        if not (_wire_uint(n_nodes, MAX_COUNT) and type(joints) is bytes
                and len(joints) == 12 * n_nodes):
            return None
        parts.append(joints)
    actions = get("actions")
    infos = []
    if actions is not None:
        if type(actions) is not list:
            return None
        for a in actions:
            if type(a) is not dict:
                return None
            name, kind, state, weight = a.get("name"), a.get("kind"), a.get("state"), a.get(
                "weight")
            if not (type(name) is str and type(kind) is str and type(state) is str
                    and type(weight) in (float, int) and math.isfinite(weight)
                    and 0.0 <= weight <= 1.0):
                return None
            infos.append(ActionInfo(name, kind, state, float(weight)))
    stamps = get("stamps")
    if stamps is None:
        stamps_obj = Stamps()
    else:
        if type(stamps) is not dict:
            return None
        values = {name: stamps.get(name) for name in STAMP_FIELDS}
        for value in values.values():
            if value is not None and not _wire_uint(value):
                return None
        stamps_obj = Stamps(**values)
    floats = np.frombuffer(b"".join(parts), dtype=WIRE_FLOAT).astype(np.float32)
    if not np.isfinite(floats).all():
        return None
    q = floats[n_dof + 3:n_dof + 7]
    w, x, y, z = q.tolist()
    if not abs(math.sqrt(w * w + x * x + y * y + z * z) - 1.0) <= QUATERNION_NORM_TOLERANCE:
        return None
    return PostureMessage(
        agent=agent, seq=seq, skeleton_version=version, dof=floats[:n_dof],
        gm_position=floats[n_dof:n_dof + 3], gm_quaternion=q,
        joints=None if joints is None else floats[n_dof + 7:].reshape(n_nodes, 3),
        actions=infos, stamps=stamps_obj,
    )


def gm_matrix(position: np.ndarray, quaternion: np.ndarray) -> np.ndarray:
    """4x4 float64 matrix from a position (3,) and a unit quaternion w,x,y,z (4,)."""
    q = np.asarray(quaternion, dtype=np.float64)
    q = q / np.linalg.norm(q)
    return rigid_matrix(quat_to_matrix(q), np.asarray(position, dtype=np.float64))


# --------------------------------------------------------------------------- sensors


@dataclass(slots=True)
class SensorsMessage:
    """The raw readings of one device (after the codec: SI units, tracker frame).

    ``positions`` (N, 3) metres or None for orientation-only devices; ``orientations``
    (N, 4) w,x,y,z; ``valid`` (N,) bool; positions/orientations of invalid sensors are
    meaningless (may be NaN). ``device_time`` seconds on the device's own clock, or None.
    """

    device: str
    seq: int
    orientations: np.ndarray
    valid: np.ndarray
    positions: np.ndarray | None = None
    device_time: float | None = None
    stamps: Stamps = field(default_factory=Stamps)

    KIND = "sensors"

    @property
    def name(self) -> str:
        return self.device

    @classmethod
    def from_sensor_frame(cls, frame: Any, seq: int | None = None,
                          stamps: Stamps | None = None) -> SensorsMessage:
        """Build from a ``mocapd.drivers.frame.SensorFrame`` (duck-typed: no drivers import)."""
        if stamps is None:
            stamps = Stamps(
                receive_ns=frame.received_ns or None, decode_ns=frame.decoded_ns or None
            )
        return cls(
            device=frame.device,
            seq=frame.sequence if seq is None else seq,
            orientations=frame.orientation,
            valid=frame.valid,
            positions=frame.position if frame.has_position else None,
            device_time=frame.device_time,
            stamps=stamps,
        )

    def to_payload(self) -> dict[str, Any]:
        valid = np.asarray(self.valid)
        if valid.ndim != 1:
            raise ProtocolError("valid", f"expected a 1-D array, got shape {valid.shape}")
        n = int(valid.shape[0])
        payload = _header(self.seq)
        payload["device"] = _check_name(self.device, "device")
        payload["n_sensors"] = n
        # Invalid sensors may carry NaN (a driver's "no reading"); valid ones may not.
        payload["orientations"] = pack_f32(self.orientations, (n, 4), "orientations", finite=False)
        payload["positions"] = (
            None if self.positions is None
            else pack_f32(self.positions, (n, 3), "positions", finite=False)
        )
        mask = valid.astype(bool)
        sent = np.frombuffer(payload["orientations"], WIRE_FLOAT).reshape(n, 4)[mask]
        _require_finite(sent, "orientations")
        _require_unit(sent, "orientations")
        if payload["positions"] is not None:
            sent = np.frombuffer(payload["positions"], WIRE_FLOAT).reshape(n, 3)[mask]
            _require_finite(sent, "positions")
        payload["valid"] = mask.astype(np.uint8).tobytes()
        payload["device_time"] = (
            None if self.device_time is None else _check_number(self.device_time, "device_time")
        )
        payload["stamps"] = self.stamps.to_payload()
        return payload

    @classmethod
    def from_payload(cls, data: Any) -> SensorsMessage:
        f = Fields(data)
        check_version(f)
        n = f.int("n_sensors", maximum=MAX_COUNT)
        raw_valid = f._get("valid", False)
        if not isinstance(raw_valid, bytes | bytearray) or len(raw_valid) != n:
            raise ProtocolError("valid", f"expected bin of {n} bytes (one 0/1 byte per sensor)")
        valid_bytes = np.frombuffer(raw_valid, dtype=np.uint8)
        if (valid_bytes > 1).any():
            raise ProtocolError("valid", "bytes must be 0 or 1")
        valid = valid_bytes.astype(bool)
        orientations = f.f32("orientations", (n, 4), finite=False)
        positions = f.f32("positions", (n, 3), optional=True, finite=False)
        # Only sensors flagged valid must carry real numbers.
        _require_finite(orientations[valid], "orientations")
        _require_unit(orientations[valid], "orientations")
        if positions is not None:
            _require_finite(positions[valid], "positions")
        return cls(
            device=_check_name(f.str("device"), "device"),
            seq=f.int("seq"),
            orientations=orientations,
            valid=valid,
            positions=positions,
            device_time=f.float("device_time", optional=True),
            stamps=Stamps.from_fields(f.map("stamps", optional=True)),
        )


# --------------------------------------------------------------------------- status


@dataclass(slots=True)
class DeviceStatus:
    """One device as the daemon sees it (states as in ``docs/devices.md``)."""

    name: str
    model: str
    state: str
    rate_hz: float
    frames: int
    faults: dict[str, int] = field(default_factory=dict)
    last_frame_age_s: float | None = None

    def to_payload(self, path: str) -> dict[str, Any]:
        return {
            "name": _check_str(self.name, f"{path}.name"),
            "model": _check_str(self.model, f"{path}.model"),
            "state": _check_str(self.state, f"{path}.state"),
            "rate_hz": _check_number(self.rate_hz, f"{path}.rate_hz"),
            "frames": _check_int(self.frames, f"{path}.frames"),
            "faults": {
                _check_str(k, f"{path}.faults"): _check_int(v, f"{path}.faults.{k}")
                for k, v in self.faults.items()
            },
            "last_frame_age_s": None if self.last_frame_age_s is None
            else _check_number(self.last_frame_age_s, f"{path}.last_frame_age_s"),
        }

    @classmethod
    def from_fields(cls, f: Fields) -> DeviceStatus:
        return cls(
            name=f.str("name"), model=f.str("model"), state=f.str("state"),
            rate_hz=f.float("rate_hz", minimum=0.0), frames=f.int("frames"),
            faults=f.count_map("faults", optional=True),
            last_frame_age_s=f.float("last_frame_age_s", optional=True, minimum=0.0),
        )


@dataclass(slots=True)
class ActionStatus:
    """One action of an agent: life-cycle state, effective weight, priority and mixing mode."""

    name: str
    kind: str
    state: str
    weight: float
    priority: int = 0
    mode: str = "blended"

    def to_payload(self, path: str) -> dict[str, Any]:
        return {
            "name": _check_str(self.name, f"{path}.name"),
            "kind": _check_str(self.kind, f"{path}.kind"),
            "state": _check_str(self.state, f"{path}.state"),
            "weight": _check_weight(self.weight, f"{path}.weight"),
            "priority": _check_int(self.priority, f"{path}.priority", minimum=None),
            "mode": _check_str(self.mode, f"{path}.mode"),
        }

    @classmethod
    def from_fields(cls, f: Fields) -> ActionStatus:
        return cls(
            name=f.str("name"), kind=f.str("kind"), state=f.str("state"),
            weight=f.float("weight", minimum=0.0, maximum=1.0),
            priority=f.int("priority", minimum=-(2**31), maximum=2**31 - 1),
            mode=f.str("mode"),
        )


@dataclass(slots=True)
class AgentStatus:
    """One agent and its actions."""

    name: str
    actions: list[ActionStatus] = field(default_factory=list)

    def to_payload(self, path: str) -> dict[str, Any]:
        return {
            "name": _check_name(self.name, f"{path}.name"),
            "actions": [a.to_payload(f"{path}.actions[{i}]") for i, a in enumerate(self.actions)],
        }

    @classmethod
    def from_fields(cls, f: Fields) -> AgentStatus:
        return cls(
            name=_check_name(f.str("name"), f.name("name")),
            actions=[ActionStatus.from_fields(a) for a in f.maps("actions")],
        )


@dataclass(slots=True)
class DaemonStatus:
    """The daemon loop: uptime, loop rate, messages published by kind, dropped and late
    counts, warm-ups run (``[daemon] warm_up``; 0 from a daemon that does not say)."""

    uptime_s: float
    loop_rate_hz: float
    published: dict[str, int] = field(default_factory=dict)
    dropped: int = 0
    late: int = 0
    warm_ups: int = 0

    def to_payload(self) -> dict[str, Any]:
        return {
            "uptime_s": _check_number(self.uptime_s, "daemon.uptime_s"),
            "loop_rate_hz": _check_number(self.loop_rate_hz, "daemon.loop_rate_hz"),
            "published": {
                _check_str(k, "daemon.published"): _check_int(v, f"daemon.published.{k}")
                for k, v in self.published.items()
            },
            "dropped": _check_int(self.dropped, "daemon.dropped"),
            "late": _check_int(self.late, "daemon.late"),
            "warm_ups": _check_int(self.warm_ups, "daemon.warm_ups"),
        }

    @classmethod
    def from_fields(cls, f: Fields) -> DaemonStatus:
        return cls(
            uptime_s=f.float("uptime_s", minimum=0.0),
            loop_rate_hz=f.float("loop_rate_hz", minimum=0.0),
            published=f.count_map("published", optional=True),
            dropped=f.int("dropped"),
            late=f.int("late"),
            warm_ups=f.int("warm_ups", optional=True) or 0,
        )


@dataclass(slots=True)
class StatusMessage:
    """The periodic ``status`` message (also the result of the ``status`` control op)."""

    seq: int
    devices: list[DeviceStatus]
    agents: list[AgentStatus]
    daemon: DaemonStatus
    stamps: Stamps = field(default_factory=Stamps)

    KIND = "status"

    @property
    def name(self) -> None:
        return None

    def to_payload(self) -> dict[str, Any]:
        payload = _header(self.seq)
        payload["devices"] = [d.to_payload(f"devices[{i}]") for i, d in enumerate(self.devices)]
        payload["agents"] = [a.to_payload(f"agents[{i}]") for i, a in enumerate(self.agents)]
        payload["daemon"] = self.daemon.to_payload()
        payload["stamps"] = self.stamps.to_payload()
        return payload

    @classmethod
    def from_payload(cls, data: Any) -> StatusMessage:
        f = Fields(data)
        check_version(f)
        return cls(
            seq=f.int("seq"),
            devices=[DeviceStatus.from_fields(d) for d in f.maps("devices")],
            agents=[AgentStatus.from_fields(a) for a in f.maps("agents")],
            daemon=DaemonStatus.from_fields(f.map("daemon")),
            stamps=Stamps.from_fields(f.map("stamps", optional=True)),
        )
