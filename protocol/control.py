"""The control protocol: request and reply schema, the ops with their arguments, error codes.

Request: a msgpack map ``{"op": str, "id": any, ...arguments}``. Reply:
``{"id": <the request's id>, "ok": true, "result": ...}`` or
``{"id": ..., "ok": false, "error": {"code": str, "message": str}}`` (plus ``"field"``
for ``bad_argument``). The daemon and the clients share these definitions: the server
calls :func:`parse_request`, the client validates its arguments with the same table
before sending. Requests are strict (an unknown argument is an error, so a typo never
passes silently); the published messages are lenient (unknown fields are ignored).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import msgpack
import numpy as np

from mocapd.protocol.schema import is_valid_name

log = logging.getLogger(__name__)

#: Largest request the daemon parses; a larger one gets ``too_large``.
MAX_REQUEST_SIZE = 1024 * 1024
#: Largest reply a client accepts (the humanoid skeleton is about 24 KiB).
MAX_REPLY_SIZE = 16 * 1024 * 1024
MAX_PATH_LENGTH = 4096

MODES = ("blended", "added")
#: location modes of an action that drives the location (docs/fine-tuning.md)
LOCATION_MODES = ("default", "offset", "dynamic")
#: floor contact modes of the set_floor op ("off" removes it)
FLOOR_MODES = ("touch", "no_penetration", "off")
#: buffers between two actions started in sequence (docs/fine-tuning.md)
BUFFER_STRATEGIES = ("auto", "action", "frame", "off")


class ErrorCode(StrEnum):
    """The ``error.code`` values of a failed reply."""

    BAD_REQUEST = "bad_request"  # not msgpack, not a map, no op
    UNKNOWN_OP = "unknown_op"
    BAD_ARGUMENT = "bad_argument"  # names the field
    TOO_LARGE = "too_large"  # request over MAX_REQUEST_SIZE
    NOT_FOUND = "not_found"  # no such agent, action, device
    CONFLICT = "conflict"  # e.g. body parts held by another action
    FAILED = "failed"  # the operation was valid but did not succeed
    INTERNAL = "internal"  # a bug in the daemon
    BUSY = "busy"  # the client has too many requests waiting: not executed, send it again
    LIMIT = "limit"  # a configured cap (concurrent recordings, disk use) would be exceeded


class ControlError(Exception):
    """A control request that failed: ``code`` (an :class:`ErrorCode` value), ``message``.

    ``field`` names the argument for ``bad_argument``; ``request_id`` is the request's id
    when it could be read (so the server can still address its error reply).
    """

    def __init__(self, code: str, message: str, *, field: str | None = None,
                 request_id: Any = None) -> None:
        super().__init__(f"{code}: {message}")
        self.code = str(code)
        self.message = message
        self.field = field
        self.request_id = request_id


def _bad(name: str, message: str) -> ControlError:
    return ControlError(ErrorCode.BAD_ARGUMENT, f"{name}: {message}", field=name)


# --------------------------------------------------------------------------- argument types


def _type_name(value: Any) -> str:
    return "nil" if value is None else type(value).__name__


def arg_name(name: str, value: Any) -> str:
    if not is_valid_name(value):
        raise _bad(name, f"expected a name of [A-Za-z0-9_-] (1 to 64 chars), got {value!r}")
    return value


def arg_str(name: str, value: Any) -> str:
    if not isinstance(value, str) or not value:
        raise _bad(name, f"expected a non-empty str, got {_type_name(value)}")
    return value


def _number(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _bad(name, f"expected a number, got {_type_name(value)}")
    if not math.isfinite(value):
        raise _bad(name, "must be finite")
    return float(value)


def arg_weight(name: str, value: Any) -> float:
    value = _number(name, value)
    if not 0.0 <= value <= 1.0:
        raise _bad(name, f"{value} is outside [0, 1]")
    return value


def arg_duration(name: str, value: Any) -> float:
    value = _number(name, value)
    if value < 0.0:
        raise _bad(name, f"{value} is negative")
    return value


def arg_priority(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise _bad(name, f"expected int, got {_type_name(value)}")
    if not -(2**31) <= value < 2**31:
        raise _bad(name, f"{value} is outside the int32 range")
    return value


def arg_mode(name: str, value: Any) -> str:
    if value not in MODES:
        raise _bad(name, f"expected one of {', '.join(MODES)}, got {value!r}")
    return value


def arg_location(name: str, value: Any) -> str:
    if value not in LOCATION_MODES:
        raise _bad(name, f"expected one of {', '.join(LOCATION_MODES)}, got {value!r}")
    return value


def arg_floor_mode(name: str, value: Any) -> str:
    if value not in FLOOR_MODES:
        raise _bad(name, f"expected one of {', '.join(FLOOR_MODES)}, got {value!r}")
    return value


def arg_vec3(name: str, value: Any) -> list[float]:
    if not isinstance(value, list | tuple) or len(value) != 3:
        raise _bad(name, f"expected three numbers, got {value!r}")
    return [_number(name, v) for v in value]


def arg_bool(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise _bad(name, f"expected true or false, got {_type_name(value)}")
    return value


def arg_str_list(name: str, value: Any) -> list[str]:
    if not isinstance(value, list | tuple) or not value or not all(
            isinstance(v, str) and v for v in value):
        raise _bad(name, f"expected a non-empty array of non-empty str, got {value!r}")
    return list(value)


def arg_offset(name: str, value: Any) -> float:
    value = _number(name, value)
    if not -1.0 <= value <= 1.0:
        raise _bad(name, f"{value} m is outside [-1, 1]")
    return value


def arg_buffer(name: str, value: Any) -> str:
    if value not in BUFFER_STRATEGIES:
        raise _bad(name, f"expected one of {', '.join(BUFFER_STRATEGIES)}, got {value!r}")
    return value


def arg_params(name: str, value: Any) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise _bad(name, f"expected a map, got {_type_name(value)}")
    for key in value:
        if not isinstance(key, str) or not key:
            raise _bad(name, f"parameter names must be non-empty str, got {key!r}")
    return value


def arg_path(name: str, value: Any) -> str:
    value = arg_str(name, value)
    if "\0" in value or len(value) > MAX_PATH_LENGTH:
        raise _bad(name, "not a usable file path")
    return value


#: a recording name: a file name in the daemon's recordings directory, never a path
RECORDING_NAME_MAX = 128
_RECORDING_NAME_CHARS = frozenset(
    "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789._-")


def arg_recording_name(name: str, value: Any) -> str:
    """A recording name: 1 to 128 of ``[A-Za-z0-9._-]``, not starting with ``.`` or ``-``.

    No separator, no ``..``, no ``~``, nothing absolute: the daemon writes recordings in
    its configured recordings directory only.
    """
    value = arg_str(name, value)
    if len(value) > RECORDING_NAME_MAX or not set(value) <= _RECORDING_NAME_CHARS \
            or value[0] in ".-":
        raise _bad(name, f"expected a recording name (a file name of [A-Za-z0-9._-], 1 to "
                         f"{RECORDING_NAME_MAX} chars, not starting with '.' or '-'; it goes "
                         f"in the daemon's recordings directory), got {value[:80]!r}")
    return value


@dataclass(frozen=True)
class Arg:
    """One argument of an op: its checker, whether it is required, its default."""

    check: Callable[[str, Any], Any]
    required: bool = False
    default: Any = None


@dataclass(frozen=True)
class OpSpec:
    """An op: its arguments and an optional cross-argument rule."""

    args: dict[str, Arg] = field(default_factory=dict)
    rule: Callable[[dict[str, Any]], None] | None = None
    summary: str = ""


def _one_target(args: dict[str, Any]) -> None:
    if (args.get("device") is None) == (args.get("agent") is None):
        raise _bad("device", "give exactly one of device or agent")


def _something_to_modify(args: dict[str, Any]) -> None:
    if args.get("params") is None and args.get("weight") is None:
        raise _bad("params", "give params and/or weight")


OPS: dict[str, OpSpec] = {
    "list_devices": OpSpec(summary="every configured device with its state and counters"),
    "list_agents": OpSpec(summary="every agent with its skeleton version and actions"),
    "list_actions": OpSpec(
        {"agent": Arg(arg_name)},
        summary="an agent's actions, and the action kinds with their parameters",
    ),
    "start_action": OpSpec(
        {
            "agent": Arg(arg_name, required=True),
            "action": Arg(arg_name, required=True),
            "kind": Arg(arg_str),
            "params": Arg(arg_params, default={}),
            "weight": Arg(arg_weight, default=1.0),
            "duration": Arg(arg_duration, default=0.5),
            "priority": Arg(arg_priority, default=0),
            # Absent: the action's own default mode (breathing mixes in "added").
            "mode": Arg(arg_mode),
            "location": Arg(arg_location),
            "root": Arg(arg_str),
            "after": Arg(arg_name),
            "buffer": Arg(arg_buffer),
        },
        summary="create (if kind is given) and start an action",
    ),
    "attach": OpSpec(
        {
            "agent": Arg(arg_name, required=True),
            "to": Arg(arg_name, required=True),
            "node": Arg(arg_str, required=True),
        },
        summary="carry agent by a node of agent 'to' (paper 4.3), from where it is now",
    ),
    "detach": OpSpec(
        {"agent": Arg(arg_name, required=True)},
        summary="let a carried agent go where it is",
    ),
    "set_floor": OpSpec(
        {
            "agent": Arg(arg_name, required=True),
            "mode": Arg(arg_floor_mode, required=True),
            "point": Arg(arg_vec3, default=[0.0, 0.0, 0.0]),
            "normal": Arg(arg_vec3, default=[0.0, 1.0, 0.0]),
            "offset": Arg(arg_offset, default=0.0),
        },
        summary="floor contact for an agent (paper 4.4), or off",
    ),
    "stop_action": OpSpec(
        {
            "agent": Arg(arg_name, required=True),
            "action": Arg(arg_name, required=True),
            "duration": Arg(arg_duration, default=0.5),
        },
        summary="fade an action out over duration",
    ),
    "modify_action": OpSpec(
        {
            "agent": Arg(arg_name, required=True),
            "action": Arg(arg_name, required=True),
            "params": Arg(arg_params),
            "weight": Arg(arg_weight),
            "duration": Arg(arg_duration, default=0.5),
        },
        rule=_something_to_modify,
        summary="change a running action's parameters and/or desired weight",
    ),
    "calibrate": OpSpec(
        {"agent": Arg(arg_name, required=True)},
        summary="take the current sensor readings as the calibration posture",
    ),
    "set_bones": OpSpec(
        {"agent": Arg(arg_name, required=True), "enabled": Arg(arg_bool, required=True),
         "bones": Arg(arg_str_list), "target": Arg(arg_str)},
        summary="switch the bones field of an agent's postures on (all or some bones) or off",
    ),
    "get_skeleton": OpSpec(
        {"agent": Arg(arg_name, required=True)},
        summary="the agent's skeleton message payload (also republished on skeleton.<agent>)",
    ),
    "start_recording": OpSpec(
        {"device": Arg(arg_name), "agent": Arg(arg_name),
         "path": Arg(arg_recording_name, required=True)},
        rule=_one_target,
        summary="record a device's raw traffic or an agent's postures in the recordings "
                "directory, under the name path",
    ),
    "stop_recording": OpSpec(
        {"device": Arg(arg_name), "agent": Arg(arg_name), "path": Arg(arg_recording_name)},
        rule=_one_target,
        summary="stop a recording (path selects one if several run)",
    ),
    "status": OpSpec(summary="the status message payload"),
}


# --------------------------------------------------------------------------- requests


@dataclass(slots=True)
class Request:
    """A parsed, validated request: defaults filled in, unknown arguments refused."""

    op: str
    id: Any
    args: dict[str, Any]


def validate_args(op: Any, args: dict[str, Any], request_id: Any = None) -> dict[str, Any]:
    """The arguments of ``op`` checked and completed with defaults, or ControlError."""
    spec = OPS.get(op) if isinstance(op, str) else None
    if spec is None:
        raise ControlError(
            ErrorCode.UNKNOWN_OP, f"unknown op {op!r} (known: {', '.join(OPS)})",
            request_id=request_id,
        )
    try:
        out = {}
        for key in args:
            if key not in spec.args:
                known = ", ".join(spec.args) or "none"
                raise _bad(str(key), f"unknown argument for {op} (arguments: {known})")
        for name, arg in spec.args.items():
            value = args.get(name)
            if value is None:
                if arg.required:
                    raise _bad(name, "missing")
                out[name] = dict(arg.default) if isinstance(arg.default, dict) else arg.default
            else:
                out[name] = arg.check(name, value)
        if spec.rule is not None:
            spec.rule(out)
    except ControlError as exc:
        exc.request_id = request_id
        raise
    return out


def parse_request(raw: bytes, max_size: int = MAX_REQUEST_SIZE) -> Request:
    """Parse one request frame; every defect is a ControlError with its error code."""
    if len(raw) > max_size:
        raise ControlError(
            ErrorCode.TOO_LARGE, f"request of {len(raw)} bytes is over the limit of {max_size}"
        )
    try:
        data = msgpack.unpackb(raw, raw=False, strict_map_key=False)
    except (ValueError, TypeError, OverflowError) as exc:
        raise ControlError(ErrorCode.BAD_REQUEST, f"not a msgpack object ({exc})") from None
    if not isinstance(data, dict):
        raise ControlError(ErrorCode.BAD_REQUEST, f"expected a map, got {_type_name(data)}")
    request_id = data.get("id")
    if "op" not in data:
        raise ControlError(ErrorCode.BAD_REQUEST, "missing op", request_id=request_id)
    op = data["op"]
    if not isinstance(op, str):
        raise ControlError(
            ErrorCode.BAD_REQUEST, f"op must be a str, got {_type_name(op)}", request_id=request_id
        )
    args = {k: v for k, v in data.items() if k not in ("op", "id")}
    return Request(op=op, id=request_id, args=validate_args(op, args, request_id))


def make_request(op: str, request_id: Any, **args: Any) -> bytes:
    """A request frame; arguments are validated first (ControlError if wrong). None = omitted."""
    given = {k: v for k, v in args.items() if v is not None}
    validate_args(op, given, request_id)
    return _pack({"op": op, "id": request_id, **given})


def handle_request(raw: bytes, handler: Callable[[Request], Any],
                   max_size: int = MAX_REQUEST_SIZE) -> bytes:
    """The reply frame for one request frame: parse, call ``handler(request) -> result``.

    A ControlError (from parsing or raised by the handler) becomes its error reply; any
    other exception from the handler is logged with its traceback and answered with
    ``internal``, so a request can never go unanswered or take the server down.
    """
    try:
        request = parse_request(raw, max_size)
    except ControlError as exc:
        log.info("refused control request: %s", exc)
        return error_reply(exc)
    try:
        return make_reply(request.id, handler(request))
    except ControlError as exc:
        exc.request_id = request.id
        return error_reply(exc)
    except Exception as exc:
        log.exception("control op %s failed", request.op)
        return make_error(request.id, ErrorCode.INTERNAL, f"{type(exc).__name__}: {exc}")


# --------------------------------------------------------------------------- replies


def _default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"cannot encode {type(value).__name__}")


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True, default=_default)


class Prepacked(bytes):
    """A value already packed as msgpack: a reply splices it in instead of packing it again
    (the daemon keeps its large, rarely changing results, the skeleton and the action
    kinds, packed once per change)."""


def prepack(value: Any) -> Prepacked:
    """``value`` packed once, to be spliced into replies (TypeError if msgpack cannot
    carry it)."""
    return Prepacked(_pack(value))


def map_header(count: int) -> bytes:
    """The msgpack header of a map of ``count`` entries."""
    if count < 16:
        return bytes([0x80 | count])
    if count < 1 << 16:
        return b"\xde" + count.to_bytes(2, "big")
    return b"\xdf" + count.to_bytes(4, "big")


def _pack_result(result: Any) -> bytes:
    """``result`` packed, with :class:`Prepacked` values (the result itself or the values of
    a result map) spliced in as they are."""
    if isinstance(result, Prepacked):
        return bytes(result)
    if isinstance(result, dict) and any(isinstance(v, Prepacked) for v in result.values()):
        return map_header(len(result)) + b"".join(
            _pack(k) + (bytes(v) if isinstance(v, Prepacked) else _pack(v))
            for k, v in result.items())
    return _pack(result)


def make_reply(request_id: Any, result: Any) -> bytes:
    """A success reply. A result msgpack cannot carry becomes an ``internal`` error reply."""
    try:
        return (map_header(3) + _pack("id") + _pack(request_id) + _pack("ok") + _pack(True)
                + _pack("result") + _pack_result(result))
    except (TypeError, ValueError, OverflowError) as exc:
        log.error("control reply for id %r could not be encoded: %s", request_id, exc)
        return make_error(request_id, ErrorCode.INTERNAL, f"result could not be encoded: {exc}")


def make_error(request_id: Any, code: str, message: str, field: str | None = None) -> bytes:
    """A failure reply with ``error.code`` and ``error.message`` (and ``error.field``)."""
    error: dict[str, Any] = {"code": str(code), "message": message}
    if field is not None:
        error["field"] = field
    try:
        return _pack({"id": request_id, "ok": False, "error": error})
    except (TypeError, ValueError, OverflowError):
        # The id itself was unencodable (cannot happen for an id that came in as msgpack).
        return _pack({"id": None, "ok": False, "error": error})


def error_reply(exc: ControlError) -> bytes:
    """The reply frame for a ControlError raised while handling a request."""
    return make_error(exc.request_id, exc.code, exc.message, exc.field)


@dataclass(slots=True)
class Reply:
    """A parsed reply: ``ok`` with ``result``, or ``error`` as a ControlError."""

    id: Any
    ok: bool
    result: Any = None
    error: ControlError | None = None


def parse_reply(raw: bytes, max_size: int = MAX_REPLY_SIZE) -> Reply:
    """Parse a reply frame (client side). A malformed reply raises ControlError(bad_request)."""
    if len(raw) > max_size:
        raise ControlError(ErrorCode.TOO_LARGE, f"reply of {len(raw)} bytes is over {max_size}")
    try:
        data = msgpack.unpackb(raw, raw=False, strict_map_key=False)
    except (ValueError, TypeError, OverflowError) as exc:
        raise ControlError(ErrorCode.BAD_REQUEST, f"reply is not msgpack ({exc})") from None
    if not isinstance(data, dict) or not isinstance(data.get("ok"), bool):
        raise ControlError(ErrorCode.BAD_REQUEST, "reply is not a map with a bool 'ok'")
    if data["ok"]:
        return Reply(id=data.get("id"), ok=True, result=data.get("result"))
    error = data.get("error")
    if (not isinstance(error, dict) or not isinstance(error.get("code"), str)
            or not isinstance(error.get("message"), str)):
        raise ControlError(ErrorCode.BAD_REQUEST, "failed reply without error code and message")
    field_name = error.get("field") if isinstance(error.get("field"), str) else None
    exc = ControlError(error["code"], error["message"], field=field_name,
                       request_id=data.get("id"))
    return Reply(id=data.get("id"), ok=False, error=exc)
