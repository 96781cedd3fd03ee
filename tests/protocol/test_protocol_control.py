"""Control request parsing, argument validation and reply framing (no sockets)."""

from __future__ import annotations

import contextlib

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocapd.protocol.control import (
    MAX_REQUEST_SIZE,
    OPS,
    ControlError,
    ErrorCode,
    error_reply,
    handle_request,
    make_error,
    make_reply,
    make_request,
    parse_reply,
    parse_request,
)


def raw(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def code_of(data: bytes, max_size: int = MAX_REQUEST_SIZE) -> ControlError:
    with pytest.raises(ControlError) as err:
        parse_request(data, max_size)
    return err.value


def test_valid_request_gets_defaults():
    req = parse_request(raw({"op": "start_action", "id": 17, "agent": "alice", "action": "nod",
                             "kind": "nod", "params": {"amplitude": 0.3}}))
    assert req.op == "start_action" and req.id == 17
    assert req.args == {"agent": "alice", "action": "nod", "kind": "nod",
                        "params": {"amplitude": 0.3}, "weight": 1.0, "duration": 0.5,
                        "priority": 0, "mode": None,  # None: the action's own mode
                        "location": None, "root": None, "after": None, "buffer": None}
    assert parse_request(raw({"op": "status", "id": "abc"})).args == {}


def test_every_op_has_a_working_minimal_request():
    minimal = {
        "list_devices": {}, "list_agents": {}, "list_actions": {}, "status": {},
        "start_action": {"agent": "a", "action": "b"}, "stop_action": {"agent": "a", "action": "b"},
        "modify_action": {"agent": "a", "action": "b", "weight": 0.5},
        "calibrate": {"agent": "a"}, "get_skeleton": {"agent": "a"},
        "start_recording": {"device": "flock", "path": "x.mcr"},
        "stop_recording": {"agent": "a"},
        "attach": {"agent": "box", "to": "a", "node": "r_hand"}, "detach": {"agent": "box"},
        "set_floor": {"agent": "a", "mode": "touch"},
        "set_bones": {"agent": "a", "enabled": True},
    }
    assert set(minimal) == set(OPS)
    for op, args in minimal.items():
        assert parse_request(make_request(op, 1, **args)).op == op


def test_garbage_bytes_are_bad_request():
    assert code_of(b"\xc1\xc1\xc1").code == ErrorCode.BAD_REQUEST
    assert code_of(b"").code == ErrorCode.BAD_REQUEST
    assert code_of(raw({"op": "status"}) + b"trailing").code == ErrorCode.BAD_REQUEST


def test_non_map_and_missing_op_are_bad_request():
    for obj in ([1, 2], "status", 5, None):
        assert code_of(raw(obj)).code == ErrorCode.BAD_REQUEST
    err = code_of(raw({"id": 4}))
    assert err.code == ErrorCode.BAD_REQUEST and err.request_id == 4  # still addressable
    assert code_of(raw({"op": 12, "id": 1})).code == ErrorCode.BAD_REQUEST


def test_unknown_op():
    err = code_of(raw({"op": "format_disk", "id": 9}))
    assert err.code == ErrorCode.UNKNOWN_OP and err.request_id == 9
    assert "start_action" in err.message  # lists the known ops


@pytest.mark.parametrize(
    ("args", "field"),
    [
        ({"agent": 5, "action": "nod"}, "agent"),
        ({"agent": "bad.name", "action": "nod"}, "agent"),
        ({"action": "nod"}, "agent"),
        ({"agent": "a", "action": "nod", "weight": 1.5}, "weight"),
        ({"agent": "a", "action": "nod", "weight": "1"}, "weight"),
        ({"agent": "a", "action": "nod", "weight": True}, "weight"),
        ({"agent": "a", "action": "nod", "duration": -0.1}, "duration"),
        ({"agent": "a", "action": "nod", "duration": float("nan")}, "duration"),
        ({"agent": "a", "action": "nod", "priority": 1.0}, "priority"),
        ({"agent": "a", "action": "nod", "mode": "mixed"}, "mode"),
        ({"agent": "a", "action": "nod", "params": [1]}, "params"),
        ({"agent": "a", "action": "nod", "params": {1: 2}}, "params"),
        ({"agent": "a", "action": "nod", "wieght": 0.5}, "wieght"),  # typo: refused
        ({"agent": "a", "action": "nod", "kind": ""}, "kind"),
    ],
)
def test_wrong_arguments_name_the_field(args, field):
    err = code_of(raw({"op": "start_action", "id": 3, **args}))
    assert err.code == ErrorCode.BAD_ARGUMENT
    assert err.field == field and field in err.message
    assert err.request_id == 3


def test_cross_argument_rules():
    err = code_of(raw({"op": "start_recording", "id": 1, "path": "a"}))
    assert err.code == ErrorCode.BAD_ARGUMENT and err.field == "device"
    err = code_of(raw({"op": "start_recording", "id": 1, "path": "a", "device": "d",
                       "agent": "a"}))
    assert err.code == ErrorCode.BAD_ARGUMENT
    err = code_of(raw({"op": "modify_action", "id": 1, "agent": "a", "action": "b"}))
    assert err.code == ErrorCode.BAD_ARGUMENT and err.field == "params"
    err = code_of(raw({"op": "start_recording", "id": 1, "path": "a\0b", "device": "d"}))
    assert err.field == "path"


@pytest.mark.parametrize("path", [
    "../../etc/x", "~/x.mcr", "/tmp/x.mcr", "a/b", "a\\b", "..", ".", ".hidden", "-rf",
    "x" * 129, "caf\u00e9", "a b", "C:x",
])
def test_a_recording_is_a_name_not_a_path(path):
    for op in ("start_recording", "stop_recording"):
        err = code_of(raw({"op": op, "id": 1, "path": path, "device": "d"}))
        assert err.code == ErrorCode.BAD_ARGUMENT and err.field == "path", path
    assert parse_request(raw({"op": "start_recording", "id": 1, "path": "take_2.v1-a.mcr",
                              "device": "d"})).args["path"] == "take_2.v1-a.mcr"


def test_huge_request_is_too_large_before_parsing():
    big = raw({"op": "start_action", "id": 1, "agent": "a", "action": "b",
               "params": {"data": "x" * 5000}})
    assert code_of(big, max_size=4096).code == ErrorCode.TOO_LARGE
    # Too large wins even over garbage: nothing of it is parsed.
    assert code_of(b"\xc1" * (MAX_REQUEST_SIZE + 1)).code == ErrorCode.TOO_LARGE


def test_make_request_validates_before_sending():
    with pytest.raises(ControlError) as err:
        make_request("stop_action", 1, agent="a", action="b", duration=-1)
    assert err.value.code == ErrorCode.BAD_ARGUMENT and err.value.field == "duration"
    with pytest.raises(ControlError) as err:
        make_request("nope", 1)
    assert err.value.code == ErrorCode.UNKNOWN_OP
    frame = make_request("stop_action", 5, agent="a", action="b", duration=None)
    assert msgpack.unpackb(frame) == {"op": "stop_action", "id": 5, "agent": "a", "action": "b"}


def test_replies_round_trip():
    reply = parse_reply(make_reply(7, {"n": np.int64(3), "v": np.array([1.5, 2.0])}))
    assert reply.ok and reply.id == 7 and reply.result == {"n": 3, "v": [1.5, 2.0]}
    reply = parse_reply(make_error("x", ErrorCode.NOT_FOUND, "no agent 'zed'"))
    assert not reply.ok and reply.id == "x"
    assert reply.error.code == "not_found" and reply.error.message == "no agent 'zed'"
    assert msgpack.unpackb(make_error(1, "conflict", "held")) == {
        "id": 1, "ok": False, "error": {"code": "conflict", "message": "held"}}


def test_error_reply_of_a_parse_failure_keeps_id_and_field():
    try:
        parse_request(raw({"op": "calibrate", "id": [1, "a"], "agent": 3}))
    except ControlError as exc:
        reply = msgpack.unpackb(error_reply(exc))
    assert reply["id"] == [1, "a"] and reply["ok"] is False
    assert reply["error"]["code"] == "bad_argument" and reply["error"]["field"] == "agent"


def test_unencodable_result_becomes_internal_error():
    reply = parse_reply(make_reply(2, {"thing": object()}))
    assert not reply.ok and reply.error.code == ErrorCode.INTERNAL and reply.id == 2


def test_malformed_replies_are_refused():
    for bad in (b"\xc1", raw([1]), raw({"id": 1}), raw({"id": 1, "ok": False}),
                raw({"id": 1, "ok": False, "error": {"code": 5, "message": "m"}})):
        with pytest.raises(ControlError):
            parse_reply(bad)


MSGPACK_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=8)
    | st.binary(max_size=8),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=8), inner,
                                                                max_size=3),
    max_leaves=8,
)


@settings(max_examples=300, deadline=None)
@given(op=st.sampled_from([*OPS, "nope"]), args=st.dictionaries(
    st.sampled_from(["agent", "action", "kind", "params", "weight", "duration", "priority",
                     "mode", "path", "device", "extra"]), MSGPACK_VALUES, max_size=6))
def test_any_request_is_parsed_or_refused_with_a_code(op, args):
    try:
        req = parse_request(raw({"op": op, "id": 1, **args}))
    except ControlError as exc:
        assert exc.code in {c.value for c in ErrorCode} and exc.request_id == 1
    else:
        assert req.op == op and set(req.args) == set(OPS[op].args)


@settings(max_examples=200, deadline=None)
@given(blob=st.binary(max_size=300))
def test_random_bytes_are_refused_with_a_code(blob):
    with contextlib.suppress(ControlError):
        parse_request(blob)


def test_handle_request_answers_everything():
    def handler(request):
        if request.op == "calibrate":
            raise ControlError(ErrorCode.CONFLICT, "live mocap not running")
        if request.op == "status":
            raise ZeroDivisionError("bug")
        return {"op": request.op}

    ok = parse_reply(handle_request(raw({"op": "list_agents", "id": 1}), handler))
    assert ok.ok and ok.result == {"op": "list_agents"}
    conflict = parse_reply(handle_request(raw({"op": "calibrate", "id": 2, "agent": "a"}),
                                          handler))
    assert conflict.id == 2 and conflict.error.code == "conflict"
    internal = parse_reply(handle_request(raw({"op": "status", "id": 3}), handler))
    assert internal.id == 3 and internal.error.code == "internal"
    assert "ZeroDivisionError" in internal.error.message
    garbage = parse_reply(handle_request(b"\xc1", handler))
    assert garbage.id is None and garbage.error.code == "bad_request"
    big = parse_reply(handle_request(raw({"op": "status", "id": 4}), handler, max_size=4))
    assert big.error.code == "too_large"


def test_a_start_names_a_location_mode_or_is_refused():
    req = parse_request(raw({"op": "start_action", "id": 1, "agent": "a", "action": "walk",
                             "location": "dynamic"}))
    assert req.args["location"] == "dynamic"
    with pytest.raises(ControlError, match="expected one of default, offset, dynamic"):
        parse_request(raw({"op": "start_action", "id": 2, "agent": "a", "action": "walk",
                           "location": "sideways"}))
